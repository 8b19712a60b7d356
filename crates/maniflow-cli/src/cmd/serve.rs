//! `maniflow serve`: serve a checkpoint over the openpi WebSocket protocol.

use std::net::TcpListener;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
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
    /// Largest accepted request, in MiB.
    #[arg(long, default_value_t = 64)]
    pub max_message_mib: usize,
    /// DiT-X on the CPU: `engine` (f32 weights, the default), `engine-bf16` (bfloat16 weights:
    /// about half the time per step, about 3 significant digits) or `burn` (Burn's own ops).
    #[arg(long, default_value_t = maniflow::nn::inference::InferencePath::Engine)]
    pub inference: maniflow::nn::inference::InferencePath,
    /// Device: cpu or cuda[:N].
    #[arg(long, default_value = "cpu")]
    pub device: crate::device::DeviceArg,
}

/// Builds the server for `args` (shared with `eval --env metaworld:...`).
pub fn build(args: &Args) -> Result<PolicyServer> {
    anyhow::ensure!(args.steps != Some(0), "--steps must be at least 1");
    let device = args.device.device.clone();
    let execution = match args.execution.as_str() {
        "chunk" => Execution::Chunk,
        "ensemble" => Execution::Ensemble { k: args.ensemble_k },
        other => bail!("unknown --execution `{other}` (expected chunk or ensemble)"),
    };
    let (policy, steps) =
        super::load_acting_policy(&args.checkpoint, args.steps, args.inference, &device)?;
    let cfg = ServerConfig {
        steps,
        execution,
        max_message_bytes: args.max_message_mib << 20,
        n_points: args.points,
    };
    Ok(PolicyServer::new(policy, device, cfg))
}

/// Runs `maniflow serve` until killed.
pub fn run(args: Args) -> Result<()> {
    let server = Arc::new(build(&args)?);
    let listener = TcpListener::bind((args.host.as_str(), args.port))
        .with_context(|| format!("binding {}:{}", args.host, args.port))?;
    let addr = listener.local_addr()?;
    println!(
        "serving {} on ws://{addr}/ (health: http://{addr}/healthz)",
        args.checkpoint.display()
    );
    server.serve(listener, Arc::new(AtomicBool::new(false)));
    Ok(())
}
