//! `maniflow train`: train a policy with a progress bar (loss, lr, ETA).

use std::path::PathBuf;

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use maniflow::train::protocol::{score_run, summarize_seeds, RunScore};
use maniflow::train::{train, TrainEvent, TrainOptions, TrainSummary};
use maniflow::weights::write_atomic;
use maniflow::Config;

/// The help of `train --config`, listing the presets.
fn config_help() -> String {
    format!(
        "Config file or preset name ({}). With --resume, defaults to the run folder's config.toml",
        super::preset_names()
    )
}

/// Arguments of `maniflow train`.
#[derive(clap::Args, Debug)]
pub struct Args {
    // The help names every preset of `maniflow::config::PRESETS`.
    #[arg(long, value_name = "FILE|PRESET", help = config_help())]
    pub config: Option<String>,
    /// Override a config key, e.g. --set model.n_layer=4 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Replay buffer (zarr); defaults to data.path (or data.paths) of the config. Repeat it to
    /// train one policy on several datasets (one normaliser over all; `data.sampling` says how
    /// batches draw from them).
    #[arg(long)]
    pub data: Vec<PathBuf>,
    /// Run folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Continue from the newest checkpoint in --out.
    #[arg(long)]
    pub resume: bool,
    /// Device: cpu or cuda[:N].
    #[arg(long, default_value = "cpu")]
    pub device: crate::device::DeviceArg,
    /// Train one run per seed (`train.seed`), in `--out/seed_N`, then write `--out/summary.json`
    /// with the protocol scores' mean and std over seeds, e.g. `--seeds 0,1,2`.
    #[arg(long)]
    pub seeds: Option<String>,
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
                    "step {}/{} epoch {} loss {:.4} ({}) lr {:.2e} eta {:.0} s",
                    log.step,
                    range.1,
                    log.epoch,
                    log.loss,
                    parts_text(&log.losses),
                    log.lr,
                    eta
                );
            }
            bar.set_position(log.step as u64);
            bar.set_message(format!(
                "epoch {} loss {:.4} ({}) lr {:.2e}",
                log.epoch,
                log.loss,
                parts_text(&log.losses),
                log.lr
            ));
        }
        TrainEvent::Validation { step, val_loss } => {
            report(&bar, plain, format!("step {step}: val_loss {val_loss:.4}"))
        }
        TrainEvent::Evaluation {
            step,
            inference_steps,
            success_rate,
        } => report(
            &bar,
            plain,
            format!(
                "step {step}: success rate {:.1}% ({inference_steps} steps)",
                100.0 * success_rate
            ),
        ),
        TrainEvent::Checkpoint(path) => {
            report(&bar, plain, format!("checkpoint {}", path.display()))
        }
        TrainEvent::Note(text) => report(&bar, plain, text),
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

/// The closed-loop evaluation asked for by `train.eval_every` / `train.eval_env`: the built-in
/// simulator in-process, or MetaWorld through one policy server kept for the whole run; with
/// several environments the mean success rate (each evaluation's report is kept under
/// `<run>/evals/`).
pub fn periodic_evaluator(
    cfg: &Config,
    out_dir: &std::path::Path,
    device: &burn::tensor::Device,
) -> Result<Option<maniflow::train::trainer::Evaluator>> {
    let (Some(env), true) = (cfg.train.eval_env.clone(), cfg.train.eval_every > 0) else {
        return Ok(None);
    };
    let episodes = cfg.train.eval_episodes;
    let seed = cfg.train.eval_seed;
    let to_error = {
        let env = env.clone();
        move |e: anyhow::Error| maniflow::Error::Evaluation {
            env: env.clone(),
            reason: format!("{e:#}"),
        }
    };
    // Several environments (a multi-task policy): `train.eval_env = "A,B,..."`, scored by the
    // mean of their success rates; each one's report is kept.
    let envs: Vec<String> = env.split(',').map(|e| e.trim().to_string()).collect();
    let tasks: Vec<Option<String>> = envs
        .iter()
        .map(|e| e.strip_prefix("metaworld:").map(str::to_string))
        .collect();
    if tasks.iter().any(Option::is_some) {
        let Some(tasks) = tasks.into_iter().collect::<Option<Vec<String>>>() else {
            anyhow::bail!(
                "train.eval_env = {env:?}: MetaWorld tasks and other environments cannot be \
                 evaluated together"
            );
        };
        crate::python::interpreter().context("train.eval_env = metaworld:...")?;
        let reports = out_dir.join("evals");
        let device = device.clone();
        let mut server: Option<crate::metaworld::MetaWorldEvaluator> = None;
        let mut count = 0usize;
        return Ok(Some(Box::new(move |policy: &maniflow::Policy, steps| {
            let mut run = || -> Result<f64> {
                let s = match server.take() {
                    Some(s) => {
                        s.swap(policy.clone(), steps);
                        s
                    }
                    None => crate::metaworld::MetaWorldEvaluator::start(
                        policy.clone(),
                        steps,
                        device.clone(),
                    )?,
                };
                let s = server.insert(s);
                count += 1;
                let mut total = 0.0;
                for task in &tasks {
                    let name = if tasks.len() == 1 {
                        format!("eval_{count:03}_steps{steps}.json")
                    } else {
                        format!("eval_{count:03}_steps{steps}_{task}.json")
                    };
                    let report = s.run(task, episodes, seed, &reports.join(name), true)?;
                    total += report["success_rate"]
                        .as_f64()
                        .context("the client report has no success_rate")?;
                }
                Ok(total / tasks.len() as f64)
            };
            run().map_err(&to_error)
        })));
    }
    for e in &envs {
        crate::envs::make(e, crate::envs::SimView::Cloud { rgb: false })?;
    }
    let device = device.clone();
    let reports = out_dir.join("evals");
    let mut count = 0usize;
    Ok(Some(Box::new(move |policy: &maniflow::Policy, steps| {
        let settings = maniflow::rollout::EvalSettings {
            episodes,
            seed,
            steps,
            max_steps: None,
            execution: Default::default(),
        };
        count += 1;
        let mut total = 0.0;
        for e in &envs {
            let report = crate::cmd::eval::run_eval(policy, e, &settings, &device, &mut ())
                .map_err(&to_error)?;
            let name = format!(
                "eval_{count:03}_steps{steps}_{}.json",
                e.trim_start_matches("sim:")
            );
            let write = || -> Result<()> {
                std::fs::create_dir_all(&reports)?;
                maniflow::weights::write_atomic(
                    &reports.join(name),
                    serde_json::to_string_pretty(&report)?.as_bytes(),
                )?;
                Ok(())
            };
            write().map_err(&to_error)?;
            total += report.success_rate;
        }
        Ok(total / envs.len() as f64)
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
    let data: Vec<PathBuf> = if !args.data.is_empty() {
        args.data.clone()
    } else if let Some(p) = &cfg.data.path {
        vec![PathBuf::from(p)]
    } else if !cfg.data.paths.is_empty() {
        cfg.data.paths.iter().map(PathBuf::from).collect()
    } else {
        anyhow::bail!("no dataset: pass --data PATH or set data.path in the config")
    };
    let data_text = data
        .iter()
        .map(|d| d.display().to_string())
        .collect::<Vec<_>>()
        .join(", ");
    let device = args.device.device.clone();
    let Some(seeds) = parse_seeds(args.seeds.as_deref())? else {
        let scores = train_one(&cfg, &data, &args.out, args.resume, &device)?;
        print_scores(&scores);
        return Ok(());
    };
    // Several training seeds: one run folder each, then the summary over seeds.
    let mut runs = Vec::new();
    for &seed in &seeds {
        let mut cfg = cfg.clone();
        cfg.train.seed = seed;
        let out = args.out.join(format!("seed_{seed}"));
        eprintln!("== training seed {seed} -> {}", out.display());
        let resume = args.resume && out.join("checkpoints").is_dir();
        runs.push((seed, train_one(&cfg, &data, &out, resume, &device)?));
    }
    let summary = summarize_seeds(&runs);
    let json = serde_json::json!({
        "config": cfg.name,
        "data": data_text,
        "seeds": seeds,
        "per_seed": runs.iter().map(|(s, r)| serde_json::json!({"seed": s, "scores": r})).collect::<Vec<_>>(),
        "summary": summary,
    });
    let path = args.out.join("summary.json");
    write_atomic(&path, serde_json::to_string_pretty(&json)?.as_bytes())?;
    for s in &summary {
        println!(
            "{} seeds, {} steps: top-5 mean {:.1} +- {:.1}%, final {:.1} +- {:.1}%, best {:.1} +- {:.1}%",
            s.seeds.len(),
            s.inference_steps,
            100.0 * s.top5_mean.mean,
            100.0 * s.top5_mean.std,
            100.0 * s.final_rate.mean,
            100.0 * s.final_rate.std,
            100.0 * s.best.mean,
            100.0 * s.best.std
        );
    }
    println!("summary over seeds: {}", path.display());
    Ok(())
}

/// `--seeds 0,1,2` -> `[0, 1, 2]`.
fn parse_seeds(text: Option<&str>) -> Result<Option<Vec<u64>>> {
    let Some(text) = text else { return Ok(None) };
    let seeds = text
        .split(',')
        .map(|s| {
            s.trim()
                .parse::<u64>()
                .with_context(|| format!("--seeds: `{s}` is not a seed (expected e.g. 0,1,2)"))
        })
        .collect::<Result<Vec<_>>>()?;
    let mut unique = seeds.clone();
    unique.sort_unstable();
    unique.dedup();
    if unique.len() != seeds.len() {
        anyhow::bail!("--seeds: `{text}` repeats a seed");
    }
    Ok(Some(seeds))
}

/// Trains one run and returns its protocol scores (empty without periodic evaluation), also
/// written to `<out>/eval_summary.json`.
fn train_one(
    cfg: &Config,
    data: &[PathBuf],
    out: &std::path::Path,
    resume: bool,
    device: &burn::tensor::Device,
) -> Result<Vec<RunScore>> {
    let evaluator = periodic_evaluator(cfg, out, device)?;
    let mut opts = TrainOptions {
        data_paths: data.to_vec(),
        out_dir: out.to_path_buf(),
        resume,
        device: device.clone(),
        evaluator,
        text_encoder: super::text_encoder(cfg, None)?,
    };
    let summary = train_with_progress(cfg, &mut opts).with_context(|| {
        let names: Vec<String> = data.iter().map(|d| d.display().to_string()).collect();
        format!("training on {}", names.join(", "))
    })?;
    println!("{}", summary_line(&summary));
    if let Some(c) = &summary.last_checkpoint {
        println!("checkpoint: {}", c.display());
    }
    println!(
        "metrics: {}  plot: {}",
        out.join("metrics.jsonl").display(),
        out.join("loss.png").display()
    );
    let lines = maniflow::train::metrics::read(&out.join("metrics.jsonl"))?;
    let default_steps = cfg.train.eval_steps[0];
    let scores = score_run(&lines, default_steps);
    if !scores.is_empty() {
        let path = out.join("eval_summary.json");
        write_atomic(&path, serde_json::to_string_pretty(&scores)?.as_bytes())?;
    }
    Ok(scores)
}

fn print_scores(scores: &[RunScore]) {
    for s in scores {
        println!(
            "{} evaluations at {} steps: final {:.1}%, best {:.1}%, top-5 mean {:.1}%",
            s.evaluations,
            s.inference_steps,
            100.0 * s.final_rate,
            100.0 * s.best,
            100.0 * s.top5_mean
        );
    }
}

/// What a training call did, in one line: the steps it took (not those of the runs it resumed),
/// or that the schedule was already complete.
pub(crate) fn summary_line(summary: &maniflow::train::TrainSummary) -> String {
    let taken = summary.final_step - summary.start_step;
    match summary.final_train_loss {
        Some(loss) if taken > 0 => {
            let resumed = if summary.start_step > 0 {
                format!(
                    " (steps {}..{}; {:.1} s of training with the resumed run)",
                    summary.start_step, summary.final_step, summary.elapsed_s
                )
            } else {
                format!(" in {:.1} s", summary.elapsed_s)
            };
            format!(
                "trained {taken} steps{resumed}: final train loss {loss:.4}, best val loss {}",
                summary
                    .best_val_loss
                    .map_or("n/a".into(), |v| format!("{v:.4}"))
            )
        }
        _ => format!(
            "nothing to train: the run is at step {} and its schedule ends there (raise \
             train.epochs to train on)",
            summary.final_step
        ),
    }
}

/// `flow 0.1234, ct 0.0123`: the objective's loss parts for the progress line.
fn parts_text(parts: &[(&str, f64)]) -> String {
    parts
        .iter()
        .map(|(name, v)| format!("{name} {v:.4}"))
        .collect::<Vec<_>>()
        .join(", ")
}
