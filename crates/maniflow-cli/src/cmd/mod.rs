//! One module per subcommand.

pub mod bench;
pub mod convert;
pub mod data;
pub mod demos;
pub mod eval;
pub mod plot;
pub mod predict;
pub mod quickstart;
pub mod serve;
pub mod sim;
pub mod text;
pub mod train;

use anyhow::Context;
use maniflow::policy::InferencePath;
use maniflow::train::checkpoint;
use maniflow::{Error, Policy};

/// Where a command runs a policy: the DiT-X inference path and the device (flattened into
/// `eval`, `predict`, `serve` and `bench`).
#[derive(clap::Args, Debug)]
pub struct Runtime {
    /// DiT-X on the CPU: `engine` (f32 weights, the default), `engine-bf16` (bfloat16 weights:
    /// about half the time per step, about 3 significant digits) or `burn` (Burn's own ops).
    #[arg(long, default_value_t = maniflow::policy::InferencePath::Engine)]
    pub inference: maniflow::policy::InferencePath,
    /// Device: cpu or cuda[:N].
    #[arg(long, default_value = "cpu")]
    pub device: crate::device::DeviceArg,
}

impl Runtime {
    /// The acting policy of `checkpoint` on this device and inference path, with its step
    /// count ([`load_acting_policy`]).
    pub fn acting_policy(
        &self,
        checkpoint: &std::path::Path,
        steps: Option<usize>,
    ) -> anyhow::Result<(Policy, usize)> {
        load_acting_policy(checkpoint, steps, self.inference, &self.device.device)
    }
}

/// The acting (EMA) policy of a checkpoint or run folder, and the Euler step count to use:
/// `steps`, or the checkpoint's `policy.num_inference_steps`; DiT-X runs on `inference` on the
/// CPU.
pub fn load_acting_policy(
    path: &std::path::Path,
    steps: Option<usize>,
    inference: InferencePath,
    device: &burn::tensor::Device,
) -> anyhow::Result<(Policy, usize)> {
    let dir = checkpoint::resolve(path)?;
    let policy = checkpoint::load_policy(&dir, device)
        .and_then(|p| p.with_inference(inference))
        .with_context(|| format!("loading {}", dir.display()))?;
    let policy = match text_encoder(&policy.config, Some(&dir))? {
        Some(enc) => policy
            .with_text_encoder(enc)
            .with_context(|| format!("the text encoder of {}", dir.display()))?,
        None => policy,
    };
    let steps = steps.unwrap_or(policy.config.policy.num_inference_steps);
    // Refuse a step count the checkpoint's objective cannot sample with before anything runs.
    policy
        .config
        .objective
        .build()
        .check_steps(steps)
        .map_err(|r| Error::config("steps", r))
        .with_context(|| format!("--steps {steps} with the objective of {}", dir.display()))?;
    Ok((policy, steps))
}

/// The text encoder a language policy's config names (`features.<name>.encoder`: a folder
/// inside `checkpoint` (a converted reference checkpoint carries its own), a model folder, or
/// an installed encoder's name), loaded once; `None` for a policy without language.
pub fn text_encoder(
    cfg: &maniflow::Config,
    checkpoint: Option<&std::path::Path>,
) -> anyhow::Result<Option<std::sync::Arc<dyn maniflow::features::text::TextEncoder>>> {
    let features = cfg.observation_features();
    let Some(f) = features.text_encoded().next() else {
        return Ok(None);
    };
    let name = f.encoder.as_deref().unwrap_or_default();
    let inside = checkpoint
        .map(|dir| dir.join(name))
        .filter(|p| p.is_dir() && !std::path::Path::new(name).is_absolute());
    let enc = match inside {
        Some(dir) => maniflow_text::TextEncoder::load(&dir),
        None => maniflow_text::install::load(name),
    }
    .with_context(|| {
        format!(
            "loading text encoder `{name}` (features.{}.encoder)",
            f.name
        )
    })?;
    Ok(Some(std::sync::Arc::new(enc)))
}

/// The names of the built-in config presets (`maniflow::config::PRESETS`), comma-separated.
pub fn preset_names() -> String {
    maniflow::config::PRESETS
        .iter()
        .map(|(name, _)| *name)
        .collect::<Vec<_>>()
        .join(", ")
}

/// A one-line fix for the errors users commonly hit.
pub fn hint(err: &anyhow::Error) -> Option<String> {
    let lib = err.chain().find_map(|e| e.downcast_ref::<Error>())?;
    Some(match lib {
        // `steps` is the command's --steps, not a config key.
        Error::Config { key, .. } if key == "steps" => "pass --steps with a step count the checkpoint's objective accepts (the message says which)".into(),
        Error::Config { key, .. } if key == "delay" => "pass a smaller --delay (or --delay-ms), or evaluate a policy trained with longer chunks".into(),
        Error::Config { key, .. } => format!("fix `{key}` in the config file or pass --set {key}=VALUE"),
        Error::ConfigParse { .. } => format!(
            "see configs/*.toml for every key and its default; presets: {}",
            preset_names()
        ),
        Error::Dataset { .. } => "`maniflow data inspect PATH` lists the episodes, keys and shapes of a replay buffer".into(),
        Error::Shape { .. } => "the checkpoint's config.toml gives the expected shapes (policy.* and encoder.*)".into(),
        Error::Checkpoint { .. } => "pass a checkpoint folder (with state.json) or a run folder (with checkpoints/LATEST)".into(),
        Error::TensorFile { .. } => "the file must be a complete safetensors file with the named tensors".into(),
        Error::Evaluation { .. } => "check train.eval_env (e.g. sim:push) and that the environment matches the config's shapes".into(),
        Error::NonFinite { .. } => "the NaN or infinite value was refused where it appeared (the message names it): nothing computed from it was used, sent or saved".into(),
        Error::Metrics { .. } => "metrics.jsonl is written by `maniflow train`: remove or repair the named line, or train into a new --out".into(),
        Error::Loader { .. } => "the data thread stopped; the message above says why".into(),
        Error::Language { .. } => "a language policy needs its instruction (`prompt` in a request, `episode_instructions` in a dataset) and its text encoder (`maniflow text-encoder install`)".into(),
        Error::Chart { .. } => "a chart's bars need finite values, intervals that contain them and, with \"percent\": true, fractions in [0, 1] (`maniflow plot bars --help`)".into(),
        Error::Io { .. } => return None,
    })
}
