//! `maniflow serve`: serve a checkpoint over the openpi WebSocket protocol.

use std::net::TcpListener;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use maniflow_serve::{Execution, PolicyServer, ServerConfig};

/// Arguments of `maniflow serve`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Checkpoint folder, or a run folder (uses its newest checkpoint).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Address to bind.
    #[arg(long, default_value = "127.0.0.1")]
    pub host: String,
    /// Port (0 picks a free one and prints it).
    #[arg(long, default_value_t = 8000)]
    pub port: u16,
    /// Euler steps per inference (default: the checkpoint's policy.num_inference_steps).
    #[arg(long)]
    pub steps: Option<usize>,
    /// `chunk`: reply with the n_action_steps actions of each chunk; `ensemble`: one temporally
    /// ensembled action per request.
    #[arg(long, default_value = "chunk")]
    pub execution: String,
    /// Decay of the ensembling weights exp(-k i).
    #[arg(long, default_value_t = 0.01)]
    pub ensemble_k: f64,
    /// Points per cloud the clients send, for the metadata (-1: any).
    #[arg(long, default_value_t = -1, allow_hyphen_values = true)]
    pub points: i64,
    /// Largest accepted request, in MiB (a 100k-point xyz+rgb float64 history is 9.6 MiB).
    #[arg(long, default_value_t = 16)]
    pub max_message_mib: usize,
    /// Most requests of different clients run as one batched forward pass (8: on the CPU a
    /// bigger batch only makes its requests wait for each other; a GPU may want more).
    #[arg(long, default_value_t = 8)]
    pub max_batch: usize,
    /// How long a request waits for others to batch with, in milliseconds.
    #[arg(long, default_value_t = 2.0)]
    pub batch_window_ms: f64,
    /// Most requests waiting for inference; beyond it a request is answered "busy".
    #[arg(long, default_value_t = 256)]
    pub max_queue: usize,
    /// Inference threads, each running its own batches, for a policy small enough to run on
    /// one thread (0: one per core); larger policies use one thread, which uses every core.
    #[arg(long, default_value_t = 0)]
    pub inference_workers: usize,
    /// Most open connections (further ones get HTTP 503); also capped by `ulimit -n`.
    #[arg(long, default_value_t = 256)]
    pub max_connections: usize,
    /// Most open connections from one client address (further ones get HTTP 503).
    #[arg(long, default_value_t = 64)]
    pub max_per_client: usize,
    /// Seconds a new connection has to send its first request before the server closes it.
    #[arg(long, default_value_t = 30.0)]
    pub first_request_timeout_s: f64,
    /// Seconds a connection that has sent requests may then stay silent before the server
    /// closes it (a control loop asks several times a second; a scene reset pauses minutes).
    #[arg(long, default_value_t = 300.0)]
    pub idle_timeout_s: f64,
    /// The robot's control rate in Hz, said in the metadata (`fps`) so that a client can turn
    /// its measured latency into a delay in control steps (default: the rate of the built-in
    /// environment the checkpoint was evaluated in during training, if any).
    #[arg(long)]
    pub fps: Option<f64>,
    /// Where the policy runs (`--inference`, `--device`; `--inference burn` also serves
    /// `rtc-guided` requests).
    #[command(flatten)]
    pub runtime: super::Runtime,
}

/// The control rate for the metadata: `--fps`, or that of the built-in environment of
/// `train.eval_env` (one task).
fn control_rate(args: &Args, policy: &maniflow::Policy) -> Result<Option<f64>> {
    if let Some(f) = args.fps {
        anyhow::ensure!(
            f.is_finite() && f > 0.0 && f <= 10_000.0,
            "--fps must be in (0, 10000] Hz, got {f}"
        );
        return Ok(Some(f));
    }
    Ok(policy
        .config
        .train
        .eval_env
        .as_deref()
        .filter(|e| e.starts_with("sim:") && !e.contains(','))
        .and_then(|e| crate::envs::make(e, crate::envs::SimView::Cloud { rgb: false }).ok())
        .and_then(|env| env.spec().control_hz))
}

/// Builds the server for `args` (shared with `eval --env metaworld:...`).
pub fn build(args: &Args) -> Result<PolicyServer> {
    anyhow::ensure!(args.steps != Some(0), "--steps must be at least 1");
    let device = args.runtime.device.device.clone();
    let execution = match args.execution.as_str() {
        "chunk" => Execution::Chunk,
        "ensemble" => Execution::Ensemble { k: args.ensemble_k },
        other => bail!("unknown --execution `{other}` (expected chunk or ensemble)"),
    };
    let (policy, steps) = args.runtime.acting_policy(&args.checkpoint, args.steps)?;
    anyhow::ensure!(args.max_batch >= 1, "--max-batch must be at least 1");
    anyhow::ensure!(args.max_queue >= 1, "--max-queue must be at least 1");
    anyhow::ensure!(
        args.max_connections >= 1,
        "--max-connections must be at least 1"
    );
    anyhow::ensure!(
        args.max_per_client >= 1,
        "--max-per-client must be at least 1"
    );
    anyhow::ensure!(
        args.max_message_mib >= 1 && args.max_message_mib <= 4096,
        "--max-message-mib must be in [1, 4096]"
    );
    let seconds = |flag: &str, v: f64, max: f64| -> Result<std::time::Duration> {
        anyhow::ensure!(
            v.is_finite() && v > 0.0 && v <= max,
            "{flag} must be in (0, {max}], got {v}"
        );
        Ok(std::time::Duration::from_secs_f64(v))
    };
    let cfg = ServerConfig {
        max_message_bytes: args.max_message_mib << 20,
        n_points: args.points,
        batch: maniflow_serve::BatchConfig {
            max_batch: args.max_batch,
            window: seconds("--batch-window-ms", args.batch_window_ms / 1e3, 1.0)?,
            max_queue: args.max_queue,
            workers: args.inference_workers,
        },
        max_connections: args.max_connections,
        max_per_client: args.max_per_client,
        first_request_timeout: seconds(
            "--first-request-timeout-s",
            args.first_request_timeout_s,
            86_400.0,
        )?,
        idle_timeout: seconds("--idle-timeout-s", args.idle_timeout_s, 86_400.0)?,
        fps: control_rate(args, &policy)?,
        ..ServerConfig::new(steps, execution)
    };
    Ok(PolicyServer::new(policy, device, cfg))
}

/// Set by SIGTERM / SIGINT.
static SIGNALLED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    SIGNALLED.store(true, Ordering::SeqCst);
}

/// Runs `maniflow serve` until SIGTERM or SIGINT; then stops accepting, finishes the requests
/// in flight, closes every connection with code 1001 and returns.
pub fn run(args: Args) -> Result<()> {
    let server = Arc::new(build(&args)?);
    let listener = TcpListener::bind((args.host.as_str(), args.port))
        .with_context(|| format!("binding {}:{}", args.host, args.port))?;
    let addr = listener.local_addr()?;
    let stop = Arc::new(AtomicBool::new(false));
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
    }
    let watch = stop.clone();
    std::thread::spawn(move || {
        while !SIGNALLED.load(Ordering::SeqCst) {
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
        watch.store(true, Ordering::SeqCst);
    });
    println!(
        "serving {} on ws://{addr}/ (health: http://{addr}/healthz, metrics: \
         http://{addr}/metrics)",
        args.checkpoint.display()
    );
    server.clone().serve(listener, stop);
    println!(
        "stopped: {} requests served, {} refused, {} busy",
        server.stats.served.load(Ordering::Relaxed),
        server.stats.refused.load(Ordering::Relaxed),
        server.stats.busy.load(Ordering::Relaxed)
    );
    Ok(())
}
