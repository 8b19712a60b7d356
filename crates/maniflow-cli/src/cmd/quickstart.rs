//! `maniflow quickstart`: the main job on an embedded default. Writes a small synthetic
//! reaching dataset, trains the `tiny` ManiFlow policy on it with a progress bar, then predicts
//! on held-out style observations at 1 and 10 Euler steps and compares with the demonstrations.

use std::path::PathBuf;

use anyhow::{Context, Result};
use maniflow::data::loader::synthetic_buffer;
use maniflow::data::ReplayBuffer;
use maniflow::train::{checkpoint, TrainOptions};
use maniflow::weights::HostTensor;
use maniflow::{Config, Observation};

/// Arguments of `maniflow quickstart`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Run folder (dataset, checkpoints, metrics, plot).
    #[arg(long, default_value = "runs/quickstart")]
    pub out: PathBuf,
    /// Override a config key of the `tiny` preset (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Device: cpu or cuda[:N].
    #[arg(long, default_value = "cpu")]
    pub device: String,
}

/// Runs `maniflow quickstart`.
pub fn run(args: Args) -> Result<()> {
    let device = crate::device::parse(&args.device)?;
    let mut overrides = vec!["train.epochs=40".to_string()];
    overrides.extend(args.set.iter().cloned());
    let cfg = Config::load("tiny", &overrides)?;
    let (episodes, length, points) = (24, 30, 48);
    let data = args.out.join("demos.zarr");
    if !data.exists() {
        let ends: Vec<usize> = (1..=episodes).map(|i| i * length).collect();
        ReplayBuffer::write(
            &data,
            &ends,
            &synthetic_buffer(
                episodes,
                length,
                points,
                cfg.policy.action_dim,
                cfg.policy.agent_pos_dim,
                0,
            ),
        )?;
        eprintln!(
            "1/3 wrote {episodes} synthetic reaching demonstrations to {}",
            data.display()
        );
    } else {
        eprintln!("1/3 reusing demonstrations in {}", data.display());
    }
    let run_dir = args.out.join("run");
    let resume = run_dir.join("checkpoints/LATEST").exists();
    eprintln!(
        "2/3 training the `tiny` ManiFlow policy{}",
        if resume { " (resuming)" } else { "" }
    );
    let summary = super::train::train_with_progress(
        &cfg,
        &TrainOptions {
            data_path: data.clone(),
            out_dir: run_dir.clone(),
            resume,
            device: device.clone(),
        },
    )?;
    eprintln!("3/3 predicting with the EMA policy on fresh episodes");
    let policy =
        checkpoint::load_policy(&run_dir, &device).context("loading the trained policy")?;
    // Fresh episodes (a different seed): the policy has never seen these goals.
    let test = synthetic_buffer(
        8,
        length,
        points,
        cfg.policy.action_dim,
        cfg.policy.agent_pos_dim,
        99,
    );
    let (pc, st, ac) = (&test["point_cloud"], &test["state"], &test["action"]);
    let mean: Vec<f32> = (0..cfg.policy.action_dim)
        .map(|c| {
            ac.data
                .iter()
                .skip(c)
                .step_by(cfg.policy.action_dim)
                .sum::<f32>()
                / ac.shape[0] as f32
        })
        .collect();
    println!();
    println!(
        "{:<8} {:>6} {:>22} {:>14}",
        "method", "steps", "mean |action error|", "latency (ms)"
    );
    let mut baseline = 0f32;
    let mut n = 0;
    let mut rows = Vec::new();
    for steps in [1usize, 10] {
        let (mut err, mut ms) = (0f32, 0f64);
        n = 0;
        baseline = 0.0;
        for ep in 0..8 {
            for t in [1usize, 4, 8] {
                let f = ep * length + t;
                let frames = [f - 1, f];
                let obs = Observation {
                    point_cloud: HostTensor::new(
                        vec![1, 2, points, 3],
                        frames.iter().flat_map(|&f| pc.frame(f).to_vec()).collect(),
                    ),
                    agent_pos: HostTensor::new(
                        vec![1, 2, cfg.policy.agent_pos_dim],
                        frames.iter().flat_map(|&f| st.frame(f).to_vec()).collect(),
                    ),
                };
                let t0 = std::time::Instant::now();
                let pred = policy.predict(&obs, None, steps, f as u64, &device)?;
                ms += t0.elapsed().as_secs_f64() * 1e3;
                let demo = ac.frame(f);
                err += pred.action.data[..demo.len()]
                    .iter()
                    .zip(demo)
                    .map(|(a, b)| (a - b).abs())
                    .sum::<f32>();
                baseline += mean
                    .iter()
                    .zip(demo)
                    .map(|(a, b)| (a - b).abs())
                    .sum::<f32>();
                n += 1;
            }
        }
        rows.push((steps, err / n as f32, ms / n as f64));
    }
    for (steps, err, ms) in rows {
        println!("{:<8} {:>6} {:>22.4} {:>14.2}", "ManiFlow", steps, err, ms);
    }
    println!(
        "{:<8} {:>6} {:>22.4} {:>14}",
        "mean",
        "-",
        baseline / n as f32,
        "-"
    );
    println!();
    println!(
        "trained {} steps in {:.0} s (final train loss {:.4})",
        summary.final_step, summary.elapsed_s, summary.final_train_loss
    );
    println!(
        "run folder: {}  (metrics.jsonl, loss.png, checkpoints/)",
        run_dir.display()
    );
    Ok(())
}
