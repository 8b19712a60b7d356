//! One module per subcommand.

pub mod bench;
pub mod convert;
pub mod data;
pub mod demos;
pub mod eval;
pub mod predict;
pub mod quickstart;
pub mod serve;
pub mod sim;
pub mod train;

use maniflow::Error;

/// A one-line fix for the errors users commonly hit.
pub fn hint(err: &anyhow::Error) -> Option<String> {
    let lib = err.chain().find_map(|e| e.downcast_ref::<Error>())?;
    Some(match lib {
        Error::Config { key, .. } => format!("fix `{key}` in the config file or pass --set {key}=VALUE"),
        Error::ConfigParse { .. } => "see configs/*.toml for every key and its default; presets: tiny, small, metaworld, adroit, dexart, robotwin1, robotwin2".into(),
        Error::Dataset { .. } => "`maniflow data inspect PATH` lists the episodes, keys and shapes of a replay buffer".into(),
        Error::Shape { .. } => "the checkpoint's config.toml gives the expected shapes (policy.* and encoder.*)".into(),
        Error::Checkpoint { .. } => "pass a checkpoint folder (with state.json) or a run folder (with checkpoints/LATEST)".into(),
        Error::TensorFile { .. } => "the file must be a complete safetensors file with the named tensors".into(),
        Error::Evaluation { .. } => "check train.eval_env (e.g. sim:push) and that the environment matches the config's shapes".into(),
        Error::NonFinite { .. } => "nothing was sent: a NaN or infinite action never leaves maniflow".into(),
        Error::Io { .. } => return None,
    })
}
