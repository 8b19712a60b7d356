//! `maniflow predict`: run a checkpoint's EMA policy on observations from a safetensors file.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, Result};
use maniflow::features::{FeatureValue, Transport};
use maniflow::train::checkpoint;
use maniflow::weights::{read_safetensors, to_safetensors_bytes, write_atomic};
use maniflow::{Error, Observation};

/// Arguments of `maniflow predict`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Checkpoint folder, or a run folder (uses its newest checkpoint).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Observations: `point_cloud` [B, n_obs_steps, N, 3 or 6] and `agent_pos` [B, n_obs_steps, D],
    /// raw (unnormalised).
    #[arg(long)]
    pub obs: PathBuf,
    /// Initial noise [B, horizon, action_dim] (`noise`); makes the result deterministic.
    #[arg(long)]
    pub noise: Option<PathBuf>,
    /// Euler steps (default: policy.num_inference_steps of the checkpoint).
    #[arg(long)]
    pub steps: Option<usize>,
    /// The instruction of a language-conditioned policy (one for the whole batch; repeat the
    /// flag to give one per batch row).
    #[arg(long)]
    pub prompt: Vec<String>,
    /// Seed of the noise when --noise is not given.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output file: `action_pred` [B, horizon, action_dim] and `action` [B, n_action_steps, action_dim].
    #[arg(long)]
    pub out: PathBuf,
    /// Where the policy runs (`--inference`, `--device`).
    #[command(flatten)]
    pub runtime: super::Runtime,
}

fn take(
    map: &mut BTreeMap<String, maniflow::weights::HostTensor>,
    key: &str,
    file: &std::path::Path,
) -> Result<maniflow::weights::HostTensor> {
    map.remove(key).ok_or_else(|| {
        Error::TensorFile {
            path: file.to_path_buf(),
            reason: format!(
                "missing tensor `{key}` (found: {})",
                map.keys().cloned().collect::<Vec<_>>().join(", ")
            ),
        }
        .into()
    })
}

/// Runs `maniflow predict`.
pub fn run(args: Args) -> Result<()> {
    anyhow::ensure!(args.steps != Some(0), "--steps must be at least 1");
    let device = args.runtime.device.device.clone();
    let dir = checkpoint::resolve(&args.checkpoint)?;
    let mut policy = checkpoint::load_policy(&dir, &device)
        .and_then(|p| p.with_inference(args.runtime.inference))
        .with_context(|| format!("loading {}", dir.display()))?;
    if let Some(enc) = super::text_encoder(&policy.config, Some(&dir))? {
        policy = policy.with_text_encoder(enc)?;
    }
    let (mut obs, _) = read_safetensors(&args.obs)?;
    let mut features = BTreeMap::new();
    let mut reads_text = false;
    for f in policy.features().iter() {
        let value = match f.kind.spec().transport() {
            Transport::Tensor => FeatureValue::Tensor(take(&mut obs, &f.name, &args.obs)?),
            Transport::Text => {
                reads_text = true;
                FeatureValue::Text(args.prompt.clone())
            }
        };
        features.insert(f.name.clone(), value);
    }
    anyhow::ensure!(
        reads_text || args.prompt.is_empty(),
        "--prompt: this policy reads no instruction (it has no language feature); leave it out"
    );
    let obs = Observation { features };
    let noise = match &args.noise {
        Some(p) => Some(take(&mut read_safetensors(p)?.0, "noise", p)?),
        None => None,
    };
    let steps = args
        .steps
        .unwrap_or(policy.config.policy.num_inference_steps);
    let pred = policy
        .predict(&obs, noise.as_ref(), steps, args.seed, &device)
        .with_context(|| format!("predicting on {}", args.obs.display()))?;
    let mut out = BTreeMap::new();
    out.insert("action_pred".to_string(), pred.action_pred.clone());
    out.insert("action".to_string(), pred.action.clone());
    write_atomic(&args.out, &to_safetensors_bytes(&out, None))?;
    println!(
        "wrote {} (action_pred {:?}, action {:?}, {steps} steps)",
        args.out.display(),
        pred.action_pred.shape,
        pred.action.shape
    );
    Ok(())
}
