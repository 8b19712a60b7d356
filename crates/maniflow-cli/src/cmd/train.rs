//! `maniflow train`: train a policy with a progress bar (loss, lr, ETA).

use std::path::PathBuf;

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use maniflow::train::{train, TrainEvent, TrainOptions, TrainSummary};
use maniflow::Config;

/// Arguments of `maniflow train`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Config file or preset name (tiny, small, metaworld, adroit, dexart, robotwin1, robotwin2).
    /// With --resume, defaults to the run folder's config.toml.
    #[arg(long)]
    pub config: Option<String>,
    /// Override a config key, e.g. --set model.n_layer=4 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Replay buffer (zarr); defaults to data.path of the config.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Run folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Continue from the newest checkpoint in --out.
    #[arg(long)]
    pub resume: bool,
    /// Device: cpu or cuda[:N].
    #[arg(long, default_value = "cpu")]
    pub device: String,
}

/// Trains with a progress bar; shared with `quickstart`.
pub fn train_with_progress(cfg: &Config, opts: &mut TrainOptions) -> Result<TrainSummary> {
    use std::io::IsTerminal;
    let bar = ProgressBar::hidden();
    // Without a terminal (logs, CI), print a plain line every 5% instead of drawing a bar.
    let plain = !std::io::stderr().is_terminal();
    let mut range = (0usize, 1usize);
    let started = std::time::Instant::now();
    let summary = train(cfg, opts, &mut |event| match event {
        TrainEvent::Started {
            start_step,
            end_step,
            steps_per_epoch,
            n_params,
            n_train,
            n_val,
        } => {
            eprintln!(
                "training `{}`: {n_params} parameters, {n_train} training / {n_val} validation windows, {steps_per_epoch} steps per epoch, steps {start_step}..{end_step}",
                cfg.name
            );
            range = (start_step, end_step);
            if !plain {
                bar.set_draw_target(indicatif::ProgressDrawTarget::stderr());
            }
            bar.set_length(end_step as u64);
            bar.set_position(start_step as u64);
            bar.reset_eta();
            bar.set_style(
                ProgressStyle::with_template(
                    "{bar:30} {pos}/{len} steps  {msg}  [{elapsed_precise} < {eta_precise}]",
                )
                .expect("template"),
            );
        }
        TrainEvent::Step(log) => {
            let every = ((range.1 - range.0) / 20).max(1);
            if plain && ((log.step - range.0).is_multiple_of(every) || log.step == range.1) {
                let done = (log.step - range.0) as f64;
                let eta =
                    started.elapsed().as_secs_f64() / done.max(1.0) * (range.1 - log.step) as f64;
                eprintln!(
                    "step {}/{} epoch {} loss {:.4} (flow {:.4}, ct {:.4}) lr {:.2e} eta {:.0} s",
                    log.step, range.1, log.epoch, log.loss, log.loss_flow, log.loss_ct, log.lr, eta
                );
            }
            bar.set_position(log.step as u64);
            bar.set_message(format!(
                "epoch {} loss {:.4} (flow {:.4}, ct {:.4}) lr {:.2e}",
                log.epoch, log.loss, log.loss_flow, log.loss_ct, log.lr
            ));
        }
        TrainEvent::Validation { step, val_loss } => {
            report(&bar, plain, format!("step {step}: val_loss {val_loss:.4}"))
        }
        TrainEvent::Evaluation { step, success_rate } => report(
            &bar,
            plain,
            format!("step {step}: success rate {:.1}%", 100.0 * success_rate),
        ),
        TrainEvent::Checkpoint(path) => {
            report(&bar, plain, format!("checkpoint {}", path.display()))
        }
    });
    bar.finish_and_clear();
    Ok(summary?)
}

fn report(bar: &ProgressBar, plain: bool, line: String) {
    if plain {
        eprintln!("{line}");
    } else {
        bar.println(line);
    }
}

/// The closed-loop evaluation asked for by `train.eval_every` / `train.eval_env`.
pub fn periodic_evaluator(
    cfg: &Config,
    device: &burn::tensor::Device,
) -> Result<Option<maniflow::train::trainer::Evaluator>> {
    let (Some(env), true) = (cfg.train.eval_env.clone(), cfg.train.eval_every > 0) else {
        return Ok(None);
    };
    crate::envs::make(&env, false)?;
    let settings = maniflow::rollout::EvalSettings {
        episodes: cfg.train.eval_episodes,
        seed: 1_000_000,
        steps: cfg.train.eval_steps,
        max_steps: None,
    };
    let device = device.clone();
    Ok(Some(Box::new(move |policy: &maniflow::Policy| {
        crate::cmd::eval::run_eval(policy, &env, &settings, &device, false)
            .map(|r| r.success_rate)
            .map_err(|e| maniflow::Error::Evaluation {
                env: env.clone(),
                reason: format!("{e:#}"),
            })
    })))
}

/// Runs `maniflow train`.
pub fn run(args: Args) -> Result<()> {
    let config_src = match (&args.config, args.resume) {
        (Some(c), _) => c.clone(),
        (None, true) => args.out.join("config.toml").display().to_string(),
        (None, false) => {
            anyhow::bail!("--config is required (a file or a preset such as `tiny` or `metaworld`)")
        }
    };
    let cfg = Config::load(&config_src, &args.set)
        .with_context(|| format!("loading config {config_src}"))?;
    let data = match (&args.data, &cfg.data.path) {
        (Some(d), _) => d.clone(),
        (None, Some(p)) => PathBuf::from(p),
        (None, None) => {
            anyhow::bail!("no dataset: pass --data PATH or set data.path in the config")
        }
    };
    let device = crate::device::parse(&args.device)?;
    let evaluator = periodic_evaluator(&cfg, &device)?;
    let mut opts = TrainOptions {
        data_path: data.clone(),
        out_dir: args.out.clone(),
        resume: args.resume,
        device,
        evaluator,
    };
    let summary = train_with_progress(&cfg, &mut opts)
        .with_context(|| format!("training on {}", data.display()))?;
    println!(
        "trained {} steps in {:.1} s: final train loss {:.4}, best val loss {}",
        summary.final_step,
        summary.elapsed_s,
        summary.final_train_loss,
        summary
            .best_val_loss
            .map_or("n/a".into(), |v| format!("{v:.4}"))
    );
    if let Some(c) = summary.last_checkpoint {
        println!("checkpoint: {}", c.display());
    }
    println!(
        "metrics: {}  plot: {}",
        args.out.join("metrics.jsonl").display(),
        args.out.join("loss.png").display()
    );
    Ok(())
}
