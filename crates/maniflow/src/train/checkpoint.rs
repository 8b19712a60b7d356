//! Checkpoints: a folder holding everything needed to act or to resume training.
//!
//! ```text
//! step_0000930/
//!   config.toml          the config that produced it
//!   model.safetensors    online network
//!   ema.safetensors      EMA network (the one that acts)
//!   optimizer.safetensors AdamW moments (m.<path>, v.<path>)
//!   normalizer.json      per-key normaliser
//!   state.json           step, epoch, losses, elapsed time
//! ```
//!
//! A checkpoint is written into a temporary folder next to its final place and renamed into
//! place, so a crash never leaves a half-written checkpoint under a valid name. The run folder's
//! `checkpoints/LATEST` names the newest one and is itself replaced atomically.
//!
//! Names are trusted only in the form `step_NNNNNNN` (see [`checkpoint_name`]): `LATEST` and
//! `index.json` entries of any other form are rejected, so a crafted run folder cannot make
//! pruning or loading reach outside it. Every file is read with a size bound.
//!
//! `checkpoints/index.json` lists a run's checkpoints with their losses; pruning keeps the
//! newest and the best of them, and a resumed run first repairs what a kill left behind
//! (see `recover_resume_point`).

use std::path::{Path, PathBuf};

use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::Device;
use serde::{Deserialize, Serialize};

use super::events::TrainEvent;
use crate::config::Config;
use crate::data::Normalizer;
use crate::error::{Error, Result};
use crate::features::keys;
use crate::policy::{Policy, PolicyNet};
use crate::weights::{
    load_into_owned, read_safetensors, read_text_bounded, to_safetensors_bytes, write_atomic,
    HostTensor,
};

/// Version of the checkpoint layout.
pub const FORMAT_VERSION: u32 = 1;

/// Training progress stored with a checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointState {
    /// Layout version.
    pub format_version: u32,
    /// Optimiser steps taken.
    pub step: usize,
    /// Epochs completed (the epoch index the next step belongs to may be the same epoch when a
    /// run stopped mid-epoch at `max_steps`).
    pub epoch: usize,
    /// Validation loss at this checkpoint, if computed.
    pub val_loss: Option<f64>,
    /// Mean training loss of the last epoch.
    pub train_loss: Option<f64>,
    /// Seconds of training before this checkpoint (summed over resumed runs).
    pub elapsed_s: f64,
}

/// A checkpoint read back from disk, with host copies of its tensors.
#[derive(Debug, Clone)]
pub struct Checkpoint {
    /// Its folder.
    pub path: PathBuf,
    /// Config.
    pub config: Config,
    /// Normaliser.
    pub normalizer: Normalizer,
    /// Progress.
    pub state: CheckpointState,
    /// Online weights.
    pub model: std::collections::BTreeMap<String, HostTensor>,
    /// EMA weights.
    pub ema: std::collections::BTreeMap<String, HostTensor>,
    /// Optimiser moments.
    pub optimizer: std::collections::BTreeMap<String, HostTensor>,
}

/// Largest text file of a checkpoint read (config, normaliser, state, LATEST, index).
const MAX_TEXT_BYTES: u64 = 16 << 20;

/// The folder name of the checkpoint after `step` optimiser steps: `step_0000930`.
pub fn checkpoint_name(step: usize) -> String {
    format!("step_{step:07}")
}

/// The step of a valid checkpoint name (`step_` and at least 7 ASCII digits), `None` for
/// anything else (`..`, paths, other folders).
pub fn parse_checkpoint_name(name: &str) -> Option<usize> {
    let digits = name.strip_prefix("step_")?;
    if digits.len() < 7 || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

fn ckpt_err(path: &Path, reason: impl Into<String>) -> Error {
    Error::Checkpoint {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// Writes a checkpoint folder at `dir` atomically. Fails if `dir` exists.
#[allow(clippy::too_many_arguments)]
pub fn save(
    dir: &Path,
    config: &Config,
    normalizer: &Normalizer,
    online: &PolicyNet,
    ema: &PolicyNet,
    optimizer: &std::collections::BTreeMap<String, HostTensor>,
    state: &CheckpointState,
) -> Result<()> {
    if dir.exists() {
        return Err(ckpt_err(dir, "already exists"));
    }
    let parent = dir.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
    let tmp = parent.join(format!(
        ".{}.partial",
        dir.file_name().unwrap_or_default().to_string_lossy()
    ));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;
    // A failed write (a full disk, say) leaves nothing behind: the partial folder goes.
    write_files(&tmp, |tmp| {
        let write = |name: &str, bytes: &[u8]| -> Result<()> {
            let p = tmp.join(name);
            std::fs::write(&p, bytes).map_err(|e| Error::io(&p, e))
        };
        let meta = |kind: &str| {
            Some(
                [
                    ("maniflow".to_string(), kind.to_string()),
                    ("format_version".to_string(), FORMAT_VERSION.to_string()),
                ]
                .into_iter()
                .collect(),
            )
        };
        // The networks go through burn-store, which streams each parameter to the file: about 3x
        // faster and 0.7 GB lighter at peak than collecting host copies first (paper config,
        // docs/notes/speed.md "Checkpoint weight files"). The tensor names are the same, and
        // loading keeps `read_safetensors` (bounded reads, errors naming file and tensor).
        let save_net = |name: &str, net: &PolicyNet, kind: &str| -> Result<()> {
            let p = tmp.join(name);
            let mut store = meta(kind)
                .into_iter()
                .flatten()
                .fold(SafetensorsStore::from_file(&p), |s, (k, v)| {
                    s.metadata(k, v)
                });
            net.save_into(&mut store)
                .map_err(|e| Error::io(&p, std::io::Error::other(e.to_string())))
        };
        write("config.toml", config.to_toml_string().as_bytes())?;
        save_net("model.safetensors", online, "online")?;
        save_net("ema.safetensors", ema, "ema")?;
        write(
            "optimizer.safetensors",
            &to_safetensors_bytes(optimizer, meta("adamw")),
        )?;
        write(
            "normalizer.json",
            serde_json::to_string_pretty(normalizer)
                .expect("normaliser json")
                .as_bytes(),
        )?;
        write(
            "state.json",
            serde_json::to_string_pretty(state)
                .expect("state json")
                .as_bytes(),
        )?;
        Ok(())
    })
    .and_then(|()| std::fs::rename(&tmp, dir).map_err(|e| Error::io(dir, e)))
    .inspect_err(|_| {
        let _ = std::fs::remove_dir_all(&tmp);
    })
}

/// Runs `write` to fill the temporary folder `tmp`, then makes every file in it durable (before
/// a rename publishes them).
fn write_files(tmp: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    write(tmp)?;
    for entry in std::fs::read_dir(tmp).map_err(|e| Error::io(tmp, e))? {
        let p = entry.map_err(|e| Error::io(tmp, e))?.path();
        std::fs::File::open(&p)
            .and_then(|f| f.sync_all())
            .map_err(|e| Error::io(&p, e))?;
    }
    Ok(())
}

/// Reads a checkpoint folder. Missing, truncated or inconsistent files give an error naming them.
pub fn load(dir: &Path) -> Result<Checkpoint> {
    let (config, normalizer) = read_config(dir)?;
    let state = read_state(dir)?;
    let (model, _) = read_safetensors(&dir.join("model.safetensors"))?;
    let (ema, _) = read_safetensors(&dir.join("ema.safetensors"))?;
    let (optimizer, _) = read_safetensors(&dir.join("optimizer.safetensors"))?;
    Ok(Checkpoint {
        path: dir.to_path_buf(),
        config,
        normalizer,
        state,
        model,
        ema,
        optimizer,
    })
}

/// A checkpoint's config and normaliser, checked against each other.
fn read_config(dir: &Path) -> Result<(Config, Normalizer)> {
    if !dir.join("state.json").is_file() {
        return Err(ckpt_err(dir, "not a checkpoint folder (no state.json)"));
    }
    let read_text =
        |name: &str| -> Result<String> { read_text_bounded(&dir.join(name), MAX_TEXT_BYTES) };
    let config = Config::from_toml_str(
        &read_text("config.toml")?,
        &dir.join("config.toml").display().to_string(),
        &[],
    )?;
    let normalizer: Normalizer = serde_json::from_str(&read_text("normalizer.json")?)
        .map_err(|e| ckpt_err(&dir.join("normalizer.json"), e.to_string()))?;
    let features = config.observation_features();
    // Every normalised feature (images are scaled by a fixed 1/255) and the actions.
    let channels: Vec<(String, Vec<usize>)> = features
        .iter()
        .filter_map(|f| Some((f.name.clone(), f.kind.spec().normaliser_channels(f)?)))
        .chain([(keys::ACTION.to_string(), vec![config.policy.action_dim])])
        .collect();
    let expected: Vec<(&str, &[usize])> = channels
        .iter()
        .map(|(k, c)| (k.as_str(), c.as_slice()))
        .collect();
    normalizer.validate(&expected, &dir.join("normalizer.json"))?;
    Ok((config, normalizer))
}

/// Reads only a checkpoint's `state.json` (step, losses), checking its format version.
pub fn read_state(dir: &Path) -> Result<CheckpointState> {
    let path = dir.join("state.json");
    let state: CheckpointState = serde_json::from_str(&read_text_bounded(&path, MAX_TEXT_BYTES)?)
        .map_err(|e| ckpt_err(&path, e.to_string()))?;
    if state.format_version != FORMAT_VERSION {
        return Err(ckpt_err(
            &path,
            format!(
                "format_version {} is not supported (expected {FORMAT_VERSION})",
                state.format_version
            ),
        ));
    }
    Ok(state)
}

/// Resolves `path` to a checkpoint folder: the folder itself, or the newest checkpoint of a run
/// folder (`<run>/checkpoints/LATEST`).
pub fn resolve(path: &Path) -> Result<PathBuf> {
    if path.join("state.json").is_file() {
        return Ok(path.to_path_buf());
    }
    for latest in [path.join("checkpoints/LATEST"), path.join("LATEST")] {
        // Anything named LATEST (also a symlink to a device) is read, with its bound.
        if latest.symlink_metadata().is_ok() {
            let name = read_latest(&latest)?;
            let dir = latest.parent().unwrap().join(&name);
            if dir.join("state.json").is_file() {
                return Ok(dir);
            }
            return Err(ckpt_err(
                &latest,
                format!("names `{name}`, which is not a checkpoint"),
            ));
        }
    }
    Err(ckpt_err(
        path,
        "neither a checkpoint folder (state.json) nor a run folder (checkpoints/LATEST)",
    ))
}

/// The checkpoint name in a `LATEST` file, which must be of the form `step_NNNNNNN` (a folder
/// beside it, never a path).
pub fn read_latest(latest: &Path) -> Result<String> {
    let text = read_text_bounded(latest, 256)?;
    let name = text.trim();
    if parse_checkpoint_name(name).is_none() {
        return Err(ckpt_err(
            latest,
            format!("names `{name}`; expected a checkpoint folder name like step_0000930"),
        ));
    }
    Ok(name.to_string())
}

/// The files of every checkpoint folder ([`save`] writes them all before the folder gets its
/// name).
pub const CHECKPOINT_FILES: [&str; 6] = [
    "config.toml",
    "model.safetensors",
    "ema.safetensors",
    "optimizer.safetensors",
    "normalizer.json",
    "state.json",
];

/// Whether `dir` is a real folder (not a link) holding every file of [`CHECKPOINT_FILES`].
fn is_complete(dir: &Path) -> bool {
    dir.is_dir() && !dir.is_symlink() && CHECKPOINT_FILES.iter().all(|f| dir.join(f).is_file())
}

/// Complete checkpoint folders (valid name, every file of [`CHECKPOINT_FILES`] present) in
/// `checkpoints`, by step.
pub fn complete_checkpoints(checkpoints: &Path) -> Result<Vec<(usize, String)>> {
    let mut found = Vec::new();
    let entries = match std::fs::read_dir(checkpoints) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(found),
        Err(e) => return Err(Error::io(checkpoints, e)),
    };
    for entry in entries {
        let entry = entry.map_err(|e| Error::io(checkpoints, e))?;
        let name = entry.file_name().to_string_lossy().to_string();
        if let Some(step) = parse_checkpoint_name(&name) {
            if is_complete(&entry.path()) {
                found.push((step, name));
            }
        }
    }
    found.sort();
    Ok(found)
}

/// Points `<checkpoints>/LATEST` at `name`, atomically.
pub fn set_latest(checkpoints: &Path, name: &str) -> Result<()> {
    write_atomic(&checkpoints.join("LATEST"), name.as_bytes())
}

/// Loads the acting policy (EMA weights) from a checkpoint or run folder. Only what acting
/// needs is read (config, normaliser, state, EMA weights), and the weights are moved into the
/// network rather than copied, so that loading holds them about once.
pub fn load_policy(path: &Path, device: &Device) -> Result<Policy> {
    let dir = resolve(path)?;
    let (config, normalizer) = read_config(&dir)?;
    read_state(&dir)?;
    let file = dir.join("ema.safetensors");
    let (ema, _) = read_safetensors(&file)?;
    let net = load_into_owned(PolicyNet::new(&config, device), ema, &file)?;
    Ok(Policy::new(config, normalizer, net))
}

/// One checkpoint of a run's `checkpoints/index.json`: its folder name, step and losses (what
/// pruning ranks by).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub(crate) struct IndexEntry {
    pub(crate) name: String,
    pub(crate) step: usize,
    pub(crate) val_loss: Option<f64>,
    pub(crate) train_loss: Option<f64>,
}

/// The entries of `index.json` at `path` (none when it does not exist); every name must be a
/// checkpoint folder name.
pub(crate) fn read_index(path: &Path) -> Result<Vec<IndexEntry>> {
    if !path.is_file() {
        return Ok(Vec::new());
    }
    let text = crate::weights::read_text_bounded(path, 16 << 20)?;
    let bad = |reason: String| Error::Checkpoint {
        path: path.to_path_buf(),
        reason,
    };
    let index: Vec<IndexEntry> = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
    for e in &index {
        if parse_checkpoint_name(&e.name).is_none() {
            return Err(bad(format!(
                "entry `{}` is not a checkpoint folder name (expected e.g. step_0000930)",
                e.name
            )));
        }
    }
    Ok(index)
}

/// Replaces `<ckpt_dir>/index.json` with `index`, atomically.
fn write_index(ckpt_dir: &Path, index: &[IndexEntry]) -> Result<()> {
    crate::weights::write_atomic(
        &ckpt_dir.join("index.json"),
        serde_json::to_string_pretty(index)
            .expect("index json")
            .as_bytes(),
    )
}

/// Keeps the newest `keep_last` checkpoints (by step; `latest` always) plus the best
/// `keep_best` by validation loss; deletes the rest. Only validated `step_NNNNNNN` names inside
/// `ckpt_dir` are ever deleted; a NaN validation loss ranks last.
pub(crate) fn prune(
    ckpt_dir: &Path,
    index: &mut Vec<IndexEntry>,
    latest: &str,
    keep_best: usize,
    keep_last: usize,
) -> Result<()> {
    let mut ranked: Vec<&IndexEntry> = index
        .iter()
        .filter(|e| e.val_loss.is_some_and(|v| !v.is_nan()))
        .collect();
    ranked.sort_by(|a, b| a.val_loss.unwrap().total_cmp(&b.val_loss.unwrap()));
    let mut keep: Vec<String> = ranked
        .iter()
        .take(keep_best)
        .map(|e| e.name.clone())
        .collect();
    let mut by_step: Vec<&IndexEntry> = index.iter().collect();
    by_step.sort_by_key(|e| std::cmp::Reverse(e.step));
    keep.extend(by_step.iter().take(keep_last).map(|e| e.name.clone()));
    keep.push(latest.to_string());
    let (kept, dropped): (Vec<IndexEntry>, Vec<IndexEntry>) =
        index.drain(..).partition(|e| keep.contains(&e.name));
    *index = kept;
    write_index(ckpt_dir, index)?;
    for e in dropped {
        if parse_checkpoint_name(&e.name).is_some() {
            delete_checkpoint(ckpt_dir, &e.name);
        }
    }
    Ok(())
}

/// The name a checkpoint folder is renamed to while it is deleted (hidden; a resume removes
/// what a kill left under it).
fn deleting_name(name: &str) -> String {
    format!(".{name}.deleting")
}

/// Deletes the checkpoint folder `name` of `ckpt_dir`: first renamed out of the `step_N`
/// names (one atomic step), then removed, so that a kill during the removal never leaves a
/// half-deleted folder under a checkpoint's name. Errors are ignored (what is left is hidden
/// and removed by the next resume).
fn delete_checkpoint(ckpt_dir: &Path, name: &str) {
    let doomed = ckpt_dir.join(deleting_name(name));
    let _ = std::fs::remove_dir_all(&doomed);
    if std::fs::rename(ckpt_dir.join(name), &doomed).is_ok() {
        let _ = std::fs::remove_dir_all(&doomed);
    }
}

/// Whether `name` is a leftover of an interrupted save or deletion in a checkpoints folder.
fn is_leftover(name: &str) -> bool {
    name.starts_with('.')
        && (name.ends_with(".partial") || name.ends_with(".deleting") || name.contains(".tmp-"))
}

/// The checkpoint a resumed run continues from, after repairing what a kill can leave behind:
/// a complete `step_N` folder that LATEST does not name yet (killed between the rename and the
/// LATEST update) is published; folders missing from `index.json` are indexed (so pruning sees
/// them); temporary files and partial folders are removed. `None` (with a note) when the run
/// was killed before its first checkpoint: training starts over.
pub(crate) fn recover_resume_point(
    ckpt_dir: &Path,
    on_event: &mut dyn FnMut(TrainEvent),
) -> Result<Option<Checkpoint>> {
    let complete = complete_checkpoints(ckpt_dir)?;
    let latest_file = ckpt_dir.join("LATEST");
    let named = if latest_file.symlink_metadata().is_ok() {
        Some(read_latest(&latest_file)?)
    } else {
        None
    };
    if let Ok(entries) = std::fs::read_dir(ckpt_dir) {
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().to_string();
            let p = entry.path();
            let broken = parse_checkpoint_name(&name).is_some() && p.is_dir() && !is_complete(&p);
            if broken {
                // A `step_N` folder with files missing: a deletion by an earlier version
                // killed half-way (a save never publishes an incomplete folder).
                on_event(TrainEvent::Note(format!(
                    "--resume: {} lacks some of {}; removed it",
                    p.display(),
                    CHECKPOINT_FILES.join(", ")
                )));
                delete_checkpoint(ckpt_dir, &name);
            } else if is_leftover(&name) {
                let _ = if p.is_dir() && !p.is_symlink() {
                    std::fs::remove_dir_all(&p)
                } else {
                    std::fs::remove_file(&p)
                };
            }
        }
    }
    let Some((_, newest)) = complete.last().cloned() else {
        on_event(TrainEvent::Note(format!(
            "--resume: no complete checkpoint in {}; starting over",
            ckpt_dir.display()
        )));
        return Ok(None);
    };
    if named.as_deref() != Some(newest.as_str()) {
        on_event(TrainEvent::Note(format!(
            "--resume: LATEST named {}, but {newest} is newer and complete; published it",
            named.as_deref().unwrap_or("nothing")
        )));
        set_latest(ckpt_dir, &newest)?;
    }
    let ck = load(&ckpt_dir.join(&newest))?;
    let mut index = read_index(&ckpt_dir.join("index.json"))?;
    index.retain(|e| complete.iter().any(|(_, n)| *n == e.name));
    for (step, name) in &complete {
        if !index.iter().any(|e| e.name == *name) {
            let state = read_state(&ckpt_dir.join(name)).ok();
            index.push(IndexEntry {
                name: name.clone(),
                step: *step,
                val_loss: state.as_ref().and_then(|s| s.val_loss),
                train_loss: state.as_ref().and_then(|s| s.train_loss),
            });
        }
    }
    index.sort_by_key(|e| e.step);
    write_index(ckpt_dir, &index)?;
    Ok(Some(ck))
}

/// Every AdamW moment (`m.<path>` / `v.<path>`) must belong to a parameter and hold as many
/// values (stored flat).
pub(crate) fn check_moments(
    moments: &std::collections::BTreeMap<String, crate::weights::HostTensor>,
    net: &PolicyNet,
    source: &Path,
) -> Result<()> {
    let params: std::collections::BTreeMap<String, Vec<usize>> = crate::weights::collect(net)
        .into_iter()
        .map(|(k, t)| (k, t.shape))
        .collect();
    let bad = |reason: String| Error::Checkpoint {
        path: source.to_path_buf(),
        reason,
    };
    for (key, t) in moments {
        let name = key
            .strip_prefix("m.")
            .or_else(|| key.strip_prefix("v."))
            .ok_or_else(|| {
                bad(format!(
                    "`{key}` is not an AdamW moment (m.<param> or v.<param>)"
                ))
            })?;
        // Moments are stored flat: `[numel]` of their parameter.
        match params.get(name) {
            Some(shape) if t.shape == [shape.iter().product::<usize>()] => {}
            Some(shape) => {
                return Err(bad(format!(
                    "`{key}` has shape {:?}, expected [{}] (the parameter's {shape:?}, flat)",
                    t.shape,
                    shape.iter().product::<usize>()
                )))
            }
            None => return Err(bad(format!("`{key}` names no parameter of the network"))),
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Prunes checkpoint folders of steps 10, 20, .., 50 (validation losses `vals`, the newest
    /// being LATEST) and returns the steps left, after checking that the folders on disk and
    /// the index agree.
    fn prune_steps(vals: [Option<f64>; 5], keep_best: usize, keep_last: usize) -> Vec<usize> {
        let dir = tempfile::tempdir().unwrap();
        let mut index: Vec<IndexEntry> = (1..=5)
            .zip(vals)
            .map(|(i, val_loss)| {
                let name = checkpoint_name(10 * i);
                std::fs::create_dir(dir.path().join(&name)).unwrap();
                IndexEntry {
                    name,
                    step: 10 * i,
                    val_loss,
                    train_loss: None,
                }
            })
            .collect();
        let latest = checkpoint_name(50);
        prune(dir.path(), &mut index, &latest, keep_best, keep_last).unwrap();
        let mut on_disk: Vec<usize> = std::fs::read_dir(dir.path())
            .unwrap()
            .filter_map(|e| parse_checkpoint_name(&e.unwrap().file_name().to_string_lossy()))
            .collect();
        on_disk.sort();
        // Nothing else is left: no folder under a temporary name.
        for e in std::fs::read_dir(dir.path()).unwrap() {
            let name = e.unwrap().file_name().to_string_lossy().to_string();
            assert!(
                name == "index.json" || parse_checkpoint_name(&name).is_some(),
                "left behind: {name}"
            );
        }
        let mut indexed: Vec<usize> = index.iter().map(|e| e.step).collect();
        indexed.sort();
        assert_eq!(on_disk, indexed);
        indexed
    }

    #[test]
    fn prune_keeps_the_newest_keep_last_and_the_best_keep_best() {
        // Without validation losses only the newest `keep_last` stay.
        assert_eq!(prune_steps([None; 5], 1, 1), vec![50]);
        assert_eq!(prune_steps([None; 5], 1, 3), vec![30, 40, 50]);
        // The best by validation loss are kept beside them; a NaN ranks last.
        let vals = [Some(0.1), Some(f64::NAN), Some(0.5), Some(0.05), Some(0.9)];
        assert_eq!(prune_steps(vals, 2, 2), vec![10, 40, 50]);
    }

    /// A deletion renames the folder out of the checkpoint names before removing anything, and
    /// a leftover of a killed deletion under the temporary name is replaced, not in the way.
    #[test]
    fn a_checkpoint_is_renamed_before_it_is_removed() {
        let dir = tempfile::tempdir().unwrap();
        let name = checkpoint_name(10);
        std::fs::create_dir(dir.path().join(&name)).unwrap();
        std::fs::write(dir.path().join(&name).join("state.json"), "{}").unwrap();
        let stale = dir.path().join(deleting_name(&name));
        std::fs::create_dir(&stale).unwrap();
        std::fs::write(stale.join("model.safetensors"), "x").unwrap();
        assert!(is_leftover(&deleting_name(&name)));
        delete_checkpoint(dir.path(), &name);
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }
}
