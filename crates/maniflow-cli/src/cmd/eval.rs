//! `maniflow eval`: closed-loop evaluation of a checkpoint in an environment, with a JSON report.

use std::path::PathBuf;

use anyhow::{Context, Result};
use maniflow::rollout::execution::{delay_steps, Execution, ExecutionMode, MAX_DELAY};
use maniflow::rollout::{evaluate, EpisodeResult, EvalReport, EvalSettings, RolloutObserver};
use maniflow::weights::write_atomic;
use maniflow::Policy;

/// Arguments of `maniflow eval`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Checkpoint folder, or a run folder (uses its newest checkpoint).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Environment: `sim:<task>`, or `metaworld:<task>` (served over the openpi protocol to the
    /// project's Python client; needs scripts/setup_python.sh). Repeat it to evaluate one
    /// policy on several tasks: one report with every task's success (95% interval) and
    /// latency, and the mean success over tasks, with a bar chart of them beside it (the
    /// report's name with `.png`).
    #[arg(long, required = true)]
    pub env: Vec<String>,
    /// Episodes.
    #[arg(long, default_value_t = 20)]
    pub episodes: usize,
    /// Euler steps per policy call (default: the checkpoint's policy.num_inference_steps).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Seed of the first episode.
    #[arg(long, default_value_t = 100_000)]
    pub seed: u64,
    /// JSON report.
    #[arg(long)]
    pub out: PathBuf,
    /// `sync`: the world waits while the policy computes; `async`: it keeps executing the
    /// current chunk for `--delay` steps, then the new chunk (computed from the observation
    /// taken when it was asked) takes over, its first `--delay` actions skipped;
    /// `rtc-guided`: as async, the new chunk guided towards the rest of the current one while
    /// it is sampled (Black et al.'s inference-time real-time chunking; runs DiT-X on Burn's
    /// ops); `rtc-trained`: as async, the new chunk sampled by a policy trained with
    /// `train.realtime` from the `--delay` committed actions. MetaWorld's client runs the same
    /// schedule.
    #[arg(long, default_value = "sync")]
    pub execution: String,
    /// Control steps one policy call takes (in sync execution: steps the world waits).
    #[arg(long, conflicts_with = "delay_ms")]
    pub delay: Option<usize>,
    /// The delay as a latency in milliseconds, converted with the environment's control rate
    /// (rounded up to whole control steps).
    #[arg(long)]
    pub delay_ms: Option<f64>,
    /// Where the policy runs (`--inference`, `--device`).
    #[command(flatten)]
    pub runtime: super::Runtime,
    /// Rerun recordings and GIFs of the first episodes (`--record`, `--record-episodes`).
    #[command(flatten)]
    pub recording: crate::record::RecordArgs,
}

impl Args {
    /// The evaluation settings of these flags, with `steps` per policy call and `execution`
    /// (see [`Args::execution`]).
    fn settings(&self, steps: usize, execution: Execution) -> EvalSettings {
        EvalSettings {
            episodes: self.episodes,
            seed: self.seed,
            steps,
            max_steps: None,
            execution,
        }
    }

    /// The execution mode and delay of these flags in environment `env`. A delay in
    /// milliseconds needs the environment's control rate: a built-in one says it, the MetaWorld
    /// client (whose control loop runs in Python) does not.
    fn execution(&self, env: &str) -> Result<Execution> {
        let mode = ExecutionMode::parse(&self.execution).map_err(|_| {
            anyhow::anyhow!(
                "--execution `{}`: expected {}",
                self.execution,
                ExecutionMode::NAMES
            )
        })?;
        let delay = match (self.delay, self.delay_ms) {
            (Some(d), _) => d,
            (None, Some(_)) if env.starts_with("metaworld:") => anyhow::bail!(
                "--env {env}: --delay-ms needs the environment's control rate, which the \
                 MetaWorld client does not report; pass --delay in control steps"
            ),
            (None, Some(ms)) => {
                let hz = crate::envs::make(env, crate::envs::SimView::Cloud { rgb: false })?
                    .spec()
                    .control_hz
                    .ok_or_else(|| {
                        anyhow::anyhow!("--delay-ms: {env} has no known control rate; pass --delay in control steps")
                    })?;
                delay_steps(ms, hz).map_err(|e| anyhow::anyhow!("--delay-ms: {e}"))?
            }
            (None, None) => 0,
        };
        anyhow::ensure!(
            delay <= MAX_DELAY,
            "--delay {delay}: at most {MAX_DELAY} control steps"
        );
        Ok(Execution { mode, delay })
    }

    /// The acting policy for `execution` and its step count: guidance (`rtc-guided`) runs
    /// DiT-X on Burn's ops whatever `--inference` says; a real-time mode the checkpoint cannot
    /// run (or a delay beyond its trained maximum) is refused before any episode.
    fn acting_policy(&self, execution: Execution) -> Result<(Policy, usize)> {
        let inference = match execution.mode {
            ExecutionMode::RtcGuided => maniflow::policy::InferencePath::Burn,
            _ => self.runtime.inference,
        };
        let (policy, steps) = super::load_acting_policy(
            &self.checkpoint,
            self.steps,
            inference,
            &self.runtime.device.device,
        )?;
        if let Some(mode) = execution.mode.realtime() {
            policy
                .check_realtime(mode, execution.delay)
                .with_context(|| format!("--execution {}", execution.mode.name()))?;
        }
        Ok((policy, steps))
    }
}

/// Prints one line per finished episode of `episodes`.
pub struct EpisodeLines {
    /// Episodes in the evaluation.
    pub episodes: usize,
}

impl RolloutObserver for EpisodeLines {
    fn episode_end(&mut self, i: usize, r: &EpisodeResult) {
        eprintln!(
            "  episode {:>3}/{}: seed {} {} after {} steps",
            i + 1,
            self.episodes,
            r.seed,
            if r.success { "success" } else { "failure" },
            r.length
        );
    }
}

/// Evaluates `policy` in the built-in `env_name`; `observer` sees every step.
pub fn run_eval(
    policy: &Policy,
    env_name: &str,
    settings: &EvalSettings,
    device: &burn::tensor::Device,
    observer: &mut dyn RolloutObserver,
) -> Result<EvalReport> {
    // The simulator shows what the policy was trained on (images, or clouds with RGB or not).
    crate::envs::check_sim_camera(policy)?;
    let mut env = crate::envs::make(env_name, crate::envs::view_for(policy))?;
    Ok(evaluate(env.as_mut(), policy, settings, device, observer)?)
}

/// The recording of an evaluation of `policy` in the built-in `env` into `dir` (see
/// [`crate::record::Recording`]).
fn recording(
    args: &crate::record::RecordArgs,
    dir: Option<std::path::PathBuf>,
    env: &str,
    policy: &Policy,
) -> Result<Option<crate::record::Recording>> {
    let args = crate::record::RecordArgs {
        record: dir,
        record_episodes: args.record_episodes,
    };
    let spec = crate::envs::make(env, crate::envs::view_for(policy))?.spec();
    crate::record::Recording::start(&args, env, &spec)
}

/// `eval --env metaworld:<task>`: serves the checkpoint on a free loopback port and runs the
/// project's MetaWorld client against it.
fn run_metaworld(args: &Args, task: &str) -> Result<()> {
    let execution = args.execution(&format!("metaworld:{task}"))?;
    let device = args.runtime.device.device.clone();
    let (policy, steps) = args.acting_policy(execution)?;
    let mut evaluator = crate::metaworld::MetaWorldEvaluator::start(policy, steps, device)?;
    evaluator.set_execution(execution);
    evaluator.set_recording(
        args.recording
            .record
            .clone()
            .map(|d| (d, args.recording.record_episodes)),
    );
    let report = evaluator.run(task, args.episodes, args.seed, &args.out, false)?;
    println!(
        "metaworld:{task}: success rate {} over {} episodes ({steps} steps) -> {}",
        report["success_rate"],
        report["episodes"],
        args.out.display()
    );
    Ok(())
}

/// `eval` with several `--env`: every task with the same policy (the MetaWorld tasks through
/// one policy server), one report.
fn run_tasks(args: &Args) -> Result<()> {
    let mut seen = std::collections::BTreeSet::new();
    // Each task's execution (its delay in milliseconds converted at its control rate), checked
    // before anything runs.
    let mut executions = Vec::with_capacity(args.env.len());
    for env in &args.env {
        anyhow::ensure!(seen.insert(env), "--env {env} is given twice");
        if !env.starts_with("metaworld:") {
            crate::envs::make(env, crate::envs::SimView::Cloud { rgb: false })?;
        }
        executions.push(args.execution(env)?);
    }
    let device = args.runtime.device.device.clone();
    let (policy, steps) = args.acting_policy(executions[0])?;
    for e in &executions[1..] {
        if let Some(mode) = e.mode.realtime() {
            policy
                .check_realtime(mode, e.delay)
                .with_context(|| format!("--execution {}", e.mode.name()))?;
        }
    }
    // Every built-in task must produce what the policy reads before any task runs.
    for env in args.env.iter().filter(|e| !e.starts_with("metaworld:")) {
        let sim = crate::envs::make(env, crate::envs::view_for(&policy))?;
        maniflow::rollout::check_compatible(&sim.spec(), &policy)
            .with_context(|| format!("--env {env}"))?;
        crate::envs::check_sim_camera(&policy).with_context(|| format!("--env {env}"))?;
    }
    let mut metaworld = None;
    let mut tasks = Vec::new();
    let mut recordings = Vec::new();
    for (env, &execution) in args.env.iter().zip(&executions) {
        let report = match env.strip_prefix("metaworld:") {
            Some(task) => {
                let evaluator = match &mut metaworld {
                    Some(e) => e,
                    None => metaworld.insert(crate::metaworld::MetaWorldEvaluator::start(
                        policy.clone(),
                        steps,
                        device.clone(),
                    )?),
                };
                evaluator.set_execution(execution);
                evaluator.set_recording(args.recording.record.as_ref().map(|d| {
                    (
                        d.join(env.replace(':', "_")),
                        args.recording.record_episodes,
                    )
                }));
                let task_out = args.out.with_extension(format!("{task}.json"));
                evaluator.run(task, args.episodes, args.seed, &task_out, true)?
            }
            None => {
                // Each task's recordings in a folder of its own, e.g. `DIR/sim_push`.
                let dir = args
                    .recording
                    .record
                    .as_ref()
                    .map(|d| d.join(env.replace(':', "_")));
                let mut rec = recording(&args.recording, dir, env, &policy)?;
                let report = run_eval(
                    &policy,
                    env,
                    &args.settings(steps, execution),
                    &device,
                    &mut rec,
                )
                .with_context(|| format!("evaluating in {env}"))?;
                recordings.extend(rec);
                serde_json::to_value(report)?
            }
        };
        let field = |k: &str| report.get(k).cloned().unwrap_or(serde_json::Value::Null);
        let rate = field("success_rate").as_f64().unwrap_or(0.0);
        let ci = field("success_ci95");
        let latency = report["latency_ms"]["median"].as_f64().unwrap_or(f64::NAN);
        println!(
            "{env}: success {} / {} = {:.1}% (95% CI {:.1}-{:.1}%), latency median {latency:.2} ms",
            field("successes"),
            field("episodes"),
            100.0 * rate,
            100.0 * ci[0].as_f64().unwrap_or(0.0),
            100.0 * ci[1].as_f64().unwrap_or(1.0),
        );
        tasks.push(report);
    }
    let rates: Vec<f64> = tasks
        .iter()
        .map(|r| r["success_rate"].as_f64().unwrap_or(0.0))
        .collect();
    let mean = rates.iter().sum::<f64>() / rates.len() as f64;
    let summary: Vec<serde_json::Value> = tasks
        .iter()
        .map(|r| {
            serde_json::json!({
                "env": r["env"], "episodes": r["episodes"], "successes": r["successes"],
                "success_rate": r["success_rate"], "success_ci95": r["success_ci95"],
                "latency_ms": r["latency_ms"], "execution": r["execution"],
                "smoothness": r["smoothness"],
            })
        })
        .collect();
    let report = serde_json::json!({
        "checkpoint": args.checkpoint.display().to_string(),
        "steps": steps,
        "episodes_per_task": args.episodes,
        "seed": args.seed,
        "mean_success_rate": mean,
        "summary": summary,
        "tasks": tasks,
    });
    write_atomic(&args.out, serde_json::to_string_pretty(&report)?.as_bytes())?;
    println!(
        "{} tasks: mean success {:.1}% ({steps} steps) -> {}",
        rates.len(),
        100.0 * mean,
        args.out.display()
    );
    let chart_path = args.out.with_extension("png");
    success_chart(&summary, mean, steps, args.episodes)
        .write_png(&chart_path)
        .with_context(|| {
            format!(
                "drawing the success chart (the report {} is written)",
                args.out.display()
            )
        })?;
    println!("bar chart -> {}", chart_path.display());
    for rec in recordings {
        rec.finish()?;
    }
    Ok(())
}

/// The bar chart of a multi-task evaluation: each task's success rate with its 95% Wilson
/// interval, and the mean over tasks.
fn success_chart(
    summary: &[serde_json::Value],
    mean: f64,
    steps: usize,
    episodes: usize,
) -> maniflow::plot::BarChart {
    use maniflow::plot::{Bar, BarChart};
    let series = format!("{steps} step{}", if steps == 1 { "" } else { "s" });
    let mut bars: Vec<Bar> = summary
        .iter()
        .map(|r| {
            let env = r["env"].as_str().unwrap_or("?");
            Bar {
                group: env.split_once(':').map_or(env, |(_, t)| t).to_string(),
                series: series.clone(),
                value: r["success_rate"].as_f64().unwrap_or(0.0),
                lo: r["success_ci95"][0].as_f64(),
                hi: r["success_ci95"][1].as_f64(),
            }
        })
        .collect();
    bars.push(Bar {
        group: "mean".into(),
        series: series.clone(),
        value: mean,
        lo: None,
        hi: None,
    });
    BarChart {
        title: format!("success, {episodes} episodes per task, 95% interval"),
        y_label: "success".into(),
        percent: true,
        bars,
    }
}

/// Runs `maniflow eval`.
pub fn run(args: Args) -> Result<()> {
    anyhow::ensure!(args.steps != Some(0), "--steps must be at least 1");
    anyhow::ensure!(args.episodes >= 1, "--episodes must be at least 1");
    if args.env.len() > 1 {
        return run_tasks(&args);
    }
    let env = args.env[0].clone();
    if let Some(task) = env.strip_prefix("metaworld:") {
        return run_metaworld(&args, task);
    }
    let device = args.runtime.device.device.clone();
    // Resolve the environment before loading anything, so a typo fails fast.
    crate::envs::make(&env, crate::envs::SimView::Cloud { rgb: false })?;
    let execution = args.execution(&env)?;
    let (policy, steps) = args.acting_policy(execution)?;
    let settings = args.settings(steps, execution);
    let mut rec = recording(
        &args.recording,
        args.recording.record.clone(),
        &env,
        &policy,
    )?;
    let mut lines = EpisodeLines {
        episodes: settings.episodes,
    };
    let report = run_eval(
        &policy,
        &env,
        &settings,
        &device,
        &mut (&mut lines, &mut rec),
    )
    .with_context(|| format!("evaluating {} in {env}", args.checkpoint.display()))?;
    write_atomic(&args.out, serde_json::to_string_pretty(&report)?.as_bytes())?;
    let smooth = &report.smoothness;
    println!(
        "{}: success {}/{} = {:.1}% (95% CI {:.1}-{:.1}%), mean length {:.1}, time to success {}, \
         handover jump mean {:.4} max {:.4}, jerk {:.5} ({} execution, delay {}), latency median \
         {:.2} ms p95 {:.2} ms ({} steps) -> {}",
        report.env,
        report.successes,
        report.episodes,
        100.0 * report.success_rate,
        100.0 * report.success_ci95[0],
        100.0 * report.success_ci95[1],
        report.mean_episode_length,
        report
            .mean_time_to_success
            .map_or("n/a".into(), |t| format!("{t:.1} steps")),
        smooth.mean_jump,
        smooth.max_jump,
        smooth.mean_jerk,
        report.execution.mode.name(),
        report.execution.delay,
        report.latency_ms.median,
        report.latency_ms.p95,
        steps,
        args.out.display()
    );
    if let Some(rec) = rec {
        rec.finish()?;
    }
    Ok(())
}
