//! `maniflow convert-reference`: a checkpoint from the authors' PyTorch state_dict.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, Result};
use burn::tensor::Device;
use maniflow::train::checkpoint::{self, CheckpointState};
use maniflow::weights::read_safetensors;
use maniflow::Config;

/// Arguments of `maniflow convert-reference`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The reference policy's `state_dict()` saved with safetensors under its PyTorch names.
    #[arg(long)]
    pub state_dict: PathBuf,
    /// maniflow config describing the same architecture (file or preset).
    #[arg(long)]
    pub config: String,
    /// Override a config key (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Output checkpoint folder (must not exist).
    #[arg(long)]
    pub out: PathBuf,
}

/// Runs `maniflow convert-reference`.
pub fn run(args: Args) -> Result<()> {
    let cfg = Config::load(&args.config, &args.set)?;
    let device = Device::flex();
    let (sd, _) = read_safetensors(&args.state_dict)?;
    let policy = maniflow::reference::policy_from_state_dict(&sd, &cfg, &args.state_dict, &device)
        .with_context(|| format!("converting {}", args.state_dict.display()))?;
    let state = CheckpointState {
        format_version: checkpoint::FORMAT_VERSION,
        step: 0,
        epoch: 0,
        val_loss: None,
        train_loss: None,
        elapsed_s: 0.0,
    };
    // The reference's weights serve as both the online and the EMA network; no optimiser state.
    checkpoint::save(
        &args.out,
        &cfg,
        &policy.normalizer,
        policy.net(),
        policy.net(),
        &BTreeMap::new(),
        &state,
    )?;
    println!(
        "wrote checkpoint {} from {} tensors",
        args.out.display(),
        sd.len()
    );
    Ok(())
}
