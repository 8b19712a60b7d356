//! `maniflow plot`: PNG charts from files a run or a script wrote, with the library's own
//! plotting (no Python plotting package needed).

use std::path::PathBuf;

use anyhow::{Context, Result};
use maniflow::plot::BarChart;

/// Chart kinds.
#[derive(clap::Subcommand, Debug)]
pub enum Command {
    /// A grouped bar chart with interval whiskers from a JSON chart:
    /// `{"title": .., "y_label": .., "percent": true, "bars": [{"group": "push",
    /// "series": "1 step", "value": 0.8, "lo": 0.7, "hi": 0.9}, ..]}`.
    Bars(BarsArgs),
    /// The training plot (loss parts, validation loss, success per step count) from a run's
    /// `metrics.jsonl`.
    Losses(LossesArgs),
}

/// Arguments of `maniflow plot bars`.
#[derive(clap::Args, Debug)]
pub struct BarsArgs {
    /// The chart as JSON.
    #[arg(long)]
    pub input: PathBuf,
    /// The PNG to write.
    #[arg(long)]
    pub out: PathBuf,
}

/// Arguments of `maniflow plot losses`.
#[derive(clap::Args, Debug)]
pub struct LossesArgs {
    /// A run folder (holding `metrics.jsonl`) or the metrics file itself.
    pub metrics: PathBuf,
    /// The PNG to write (default: `loss.png` beside the metrics).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Runs `maniflow plot`.
pub fn run(cmd: Command) -> Result<()> {
    match cmd {
        Command::Bars(a) => {
            let text = std::fs::read_to_string(&a.input)
                .with_context(|| format!("reading {}", a.input.display()))?;
            let chart: BarChart = serde_json::from_str(&text)
                .with_context(|| format!("{} is not a bar chart", a.input.display()))?;
            chart
                .write_png(&a.out)
                .with_context(|| format!("drawing the chart of {}", a.input.display()))?;
            println!("wrote {}", a.out.display());
        }
        Command::Losses(a) => {
            let metrics = if a.metrics.is_dir() {
                a.metrics.join("metrics.jsonl")
            } else {
                a.metrics.clone()
            };
            let out = a.out.unwrap_or_else(|| {
                metrics
                    .parent()
                    .unwrap_or(std::path::Path::new("."))
                    .join("loss.png")
            });
            let lines = maniflow::train::metrics::read(&metrics)?;
            maniflow::plot::plot_losses(&lines, &out)?;
            println!("wrote {} ({} metrics lines)", out.display(), lines.len());
        }
    }
    Ok(())
}
