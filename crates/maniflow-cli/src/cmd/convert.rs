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
    /// Language-conditioned policies: the text-encoder folder the reference loaded (e.g.
    /// t5-small's: `config.json`, `tokenizer.json`). The encoder's weights are taken from the
    /// state_dict (`model.language_encoder.*`), not from this folder: the authors' DiT-X
    /// re-initialises every linear layer of its "pretrained" T5 in `initialize_weights` and
    /// keeps it frozen, so only the state_dict holds the encoder the policy was trained with.
    #[arg(long)]
    pub text_encoder: Option<PathBuf>,
}

/// The folder inside a converted checkpoint holding its text encoder.
const TEXT_ENCODER_DIR: &str = "text_encoder";

/// The state_dict's own text encoder (`model.language_encoder.*`) as a model folder at `dir`:
/// its weights under Hugging Face's names, with `config.json` and `tokenizer.json` from
/// `source`. Written under a temporary name, checked to load, and renamed into place.
fn write_text_encoder(
    sd: &BTreeMap<String, maniflow::weights::HostTensor>,
    source: &std::path::Path,
    dir: &std::path::Path,
) -> Result<()> {
    let weights: BTreeMap<String, maniflow::weights::HostTensor> = sd
        .iter()
        .filter_map(|(k, v)| {
            k.strip_prefix("model.language_encoder.")
                .map(|name| (name.to_string(), v.clone()))
        })
        .collect();
    let tmp = dir.with_extension("partial");
    let _ = std::fs::remove_dir_all(&tmp);
    let written = (|| -> Result<()> {
        std::fs::create_dir_all(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        for f in ["config.json", "tokenizer.json"] {
            std::fs::copy(source.join(f), tmp.join(f))
                .with_context(|| format!("--text-encoder: copying {}", source.join(f).display()))?;
        }
        std::fs::write(
            tmp.join("model.safetensors"),
            maniflow::weights::to_safetensors_bytes(&weights, None),
        )
        .with_context(|| format!("writing {}", dir.display()))?;
        maniflow_text::TextEncoder::load(&tmp).context("the converted text encoder")?;
        std::fs::rename(&tmp, dir).with_context(|| format!("writing {}", dir.display()))
    })();
    // A failure leaves nothing behind under the temporary name.
    if written.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    written
}

/// Runs `maniflow convert-reference`.
pub fn run(args: Args) -> Result<()> {
    let mut cfg = Config::load(&args.config, &args.set)?;
    let device = Device::flex();
    let (sd, _) = read_safetensors(&args.state_dict)?;
    let features = cfg.observation_features();
    let language = features.text_encoded().next().map(|f| f.name.clone());
    let carries_encoder = sd.keys().any(|k| k.starts_with("model.language_encoder."));
    let encoder_source = match (&language, carries_encoder, &args.text_encoder) {
        (Some(name), true, Some(source)) => {
            // The checkpoint reads the encoder it carries.
            if let Some(spec) = cfg.features.get_mut(name) {
                spec.encoder = Some(TEXT_ENCODER_DIR.into());
            }
            Some(source.clone())
        }
        (Some(name), true, None) => anyhow::bail!(
            "{} carries its text encoder (model.language_encoder.*); pass --text-encoder with \
             the folder it was loaded from (config.json, tokenizer.json) so that feature `{name}` \
             reads those weights",
            args.state_dict.display()
        ),
        (None, true, _) => anyhow::bail!(
            "{} is language-conditioned (model.language_encoder.*): declare a language feature \
             in the config ([features.instruction] kind = \"language\")",
            args.state_dict.display()
        ),
        (_, false, Some(_)) => anyhow::bail!(
            "--text-encoder: {} has no text encoder weights (model.language_encoder.*)",
            args.state_dict.display()
        ),
        _ => None,
    };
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
    if let Some(source) = encoder_source {
        if let Err(e) = write_text_encoder(&sd, &source, &args.out.join(TEXT_ENCODER_DIR)) {
            // Nothing half-written is left behind (the folder did not exist before).
            let _ = std::fs::remove_dir_all(&args.out);
            return Err(e);
        }
    }
    println!(
        "wrote checkpoint {} from {} tensors",
        args.out.display(),
        sd.len()
    );
    Ok(())
}
