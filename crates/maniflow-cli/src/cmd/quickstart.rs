//! `maniflow quickstart`: the main job on the embedded default, with no Python and no download.
//! Records scripted-expert demonstrations in the built-in simulator, trains ManiFlow on the
//! pushing task and evaluates it at 1 and 10 Euler steps, then trains ManiFlow and the regression
//! baseline on the bimodal obstacle task and evaluates both; prints a table.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use maniflow::rollout::{EvalReport, EvalSettings};
use maniflow::train::{checkpoint, TrainOptions};
use maniflow::weights::write_atomic;
use maniflow::Config;

/// Arguments of `maniflow quickstart`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Output folder (demonstrations, runs, reports).
    #[arg(long, default_value = "runs/quickstart")]
    pub out: PathBuf,
    /// Demonstrations per task.
    #[arg(long, default_value_t = 150)]
    pub demos: usize,
    /// Evaluation episodes per row of the table.
    #[arg(long, default_value_t = 50)]
    pub episodes: usize,
    /// Override a key of the config for every run (repeatable), e.g. --set train.epochs=5.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Device: cpu or cuda[:N].
    #[arg(long, default_value = "cpu")]
    pub device: crate::device::DeviceArg,
    /// What the policies observe: `point_cloud` (config `sim`), `image` (84 x 84 RGB camera,
    /// ResNet-18 encoder, config `sim_image`) or `depth` (clouds made from the camera's depth
    /// images, config `sim_depth`).
    #[arg(long, value_enum, default_value_t = super::sim::Modality::PointCloud)]
    pub modality: super::sim::Modality,
}

impl Args {
    /// The preset of the chosen modality.
    fn preset(&self) -> &'static str {
        match self.modality {
            super::sim::Modality::PointCloud => "sim",
            super::sim::Modality::Image => "sim_image",
            super::sim::Modality::Depth => "sim_depth",
        }
    }
}

struct Row {
    task: &'static str,
    method: &'static str,
    steps: String,
    report: EvalReport,
}

fn train_run(
    name: &str,
    task: &str,
    extra: &[&str],
    args: &Args,
    data: &Path,
    device: &burn::tensor::Device,
) -> Result<PathBuf> {
    let mut overrides: Vec<String> = extra.iter().map(|s| s.to_string()).collect();
    overrides.extend(args.set.iter().cloned());
    overrides.push(format!("name=\"quickstart-{name}\""));
    let cfg = Config::load(args.preset(), &overrides)?;
    let run = args.out.join(name);
    let resume = run.join("checkpoints/LATEST").exists();
    eprintln!(
        "== training {name} on {task} ({} epochs){}",
        cfg.train.epochs,
        if resume { ", resuming" } else { "" }
    );
    let mut opts = TrainOptions {
        data_paths: vec![data.to_path_buf()],
        out_dir: run.clone(),
        resume,
        device: device.clone(),
        evaluator: None,
        text_encoder: super::text_encoder(&cfg, None)?,
    };
    let summary = super::train::train_with_progress(&cfg, &mut opts)
        .with_context(|| format!("training {name}"))?;
    eprintln!("   {}", super::train::summary_line(&summary));
    Ok(run)
}

/// Runs `maniflow quickstart`.
pub fn run(args: Args) -> Result<()> {
    let started = Instant::now();
    let device = args.device.device.clone();
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let mut datasets = Vec::new();
    let suffix = match args.modality {
        super::sim::Modality::PointCloud => "",
        super::sim::Modality::Image => "_image",
        super::sim::Modality::Depth => "_depth",
    };
    for task in ["push", "avoid"] {
        let path = args.out.join(format!("{task}{suffix}_demos.zarr"));
        if path.exists() {
            eprintln!("== reusing demonstrations {}", path.display());
        } else {
            eprintln!(
                "== recording {} expert demonstrations of sim:{task}",
                args.demos
            );
            let view = args.modality.view(false);
            super::sim::write_demos(
                task,
                args.demos,
                0,
                &path,
                view,
                maniflow_sim::ActionNoise::NONE,
                true,
            )?;
        }
        datasets.push(path);
    }
    let push_run = train_run(
        &format!("push-maniflow{suffix}"),
        "sim:push",
        &[],
        &args,
        &datasets[0],
        &device,
    )?;
    let avoid_run = train_run(
        &format!("avoid-maniflow{suffix}"),
        "sim:avoid",
        &[],
        &args,
        &datasets[1],
        &device,
    )?;
    let avoid_reg = train_run(
        &format!("avoid-regression{suffix}"),
        "sim:avoid",
        &["objective.kind=\"regression\""],
        &args,
        &datasets[1],
        &device,
    )?;

    let mut rows = Vec::new();
    let evals: [(&'static str, &'static str, &PathBuf, &str, usize); 5] = [
        ("push", "ManiFlow", &push_run, "sim:push", 1),
        ("push", "ManiFlow", &push_run, "sim:push", 10),
        ("avoid", "ManiFlow", &avoid_run, "sim:avoid", 1),
        ("avoid", "ManiFlow", &avoid_run, "sim:avoid", 10),
        ("avoid", "regression", &avoid_reg, "sim:avoid", 1),
    ];
    for (task, method, run, env, steps) in evals {
        let policy = checkpoint::load_policy(run, &device)?;
        eprintln!(
            "== evaluating {method} on {env} ({} episodes, {steps} step{})",
            args.episodes,
            if steps == 1 { "" } else { "s" }
        );
        let settings = EvalSettings {
            episodes: args.episodes,
            seed: 100_000,
            steps,
            max_steps: None,
            execution: Default::default(),
        };
        let report = super::eval::run_eval(&policy, env, &settings, &device, &mut ())?;
        let file = args.out.join(format!(
            "eval_{task}_{}_{steps}.json",
            method.to_lowercase()
        ));
        write_atomic(&file, serde_json::to_string_pretty(&report)?.as_bytes())?;
        let steps = if method == "regression" {
            "1 (direct)".to_string()
        } else {
            steps.to_string()
        };
        rows.push(Row {
            task,
            method,
            steps,
            report,
        });
    }
    println!();
    println!(
        "{:<7} {:<11} {:>10} {:>9} {:>15} {:>13} {:>11}",
        "task", "method", "steps", "success", "95% CI", "latency p50", "latency p95"
    );
    for r in &rows {
        println!(
            "{:<7} {:<11} {:>10} {:>8.0}% {:>6.0}%-{:>4.0}% {:>10.2} ms {:>8.2} ms",
            r.task,
            r.method,
            r.steps,
            100.0 * r.report.success_rate,
            100.0 * r.report.success_ci95[0],
            100.0 * r.report.success_ci95[1],
            r.report.latency_ms.median,
            r.report.latency_ms.p95
        );
    }
    println!();
    println!(
        "total wall time: {:.1} min",
        started.elapsed().as_secs_f64() / 60.0
    );
    println!(
        "runs (metrics.jsonl, loss.png, checkpoints/): {}, {}, {}",
        push_run.display(),
        avoid_run.display(),
        avoid_reg.display()
    );
    println!("evaluation reports: {}/eval_*.json", args.out.display());
    Ok(())
}
