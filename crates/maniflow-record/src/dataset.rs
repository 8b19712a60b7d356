//! A dataset's episodes as one Rerun recording (`maniflow data view`).

use std::path::Path;

use maniflow::data::ReplayBuffer;
use maniflow::features::keys;

use crate::frame::{log_frame, log_path, ActionSpace, Shown};
use crate::{io_err, RecordError, Result};

/// Writes episodes `episodes` of `buffer` (every episode when empty) to `out` as one recording:
/// each under `episode_<k>/`, on a `frame` timeline from 0 at its first frame; every array
/// shown as its shape says (`action` as `action/<i>` and, in `space`, `action/target`), images
/// as RGB, the instruction as text. An episode beyond the dataset or an array a recording
/// cannot show is an error before anything is written; the file appears whole. Returns the
/// frames written.
pub fn record_dataset(
    buffer: &ReplayBuffer,
    episodes: &[usize],
    out: &Path,
    space: ActionSpace,
) -> Result<usize> {
    let n = buffer.n_episodes();
    let episodes: Vec<usize> = if episodes.is_empty() {
        (0..n).collect()
    } else {
        episodes.to_vec()
    };
    if let Some(&index) = episodes.iter().find(|&&e| e >= n) {
        return Err(RecordError::Episode {
            path: buffer.path.clone(),
            index,
            episodes: n,
        });
    }
    let mut arrays = Vec::new();
    for (key, arr) in &buffer.arrays {
        if key != keys::ACTION {
            arrays.push((key, Shown::of(key, &arr.shape[1..])?, arr));
        }
    }
    let action = buffer.arrays.get(keys::ACTION);
    let state = buffer
        .arrays
        .get(keys::DATA_STATE)
        .or_else(|| buffer.arrays.get(keys::AGENT_POS));
    for (key, img) in &buffer.images {
        if Shown::of(key, &img.shape[1..])? != Shown::Rgb {
            return Err(RecordError::Feature {
                name: key.clone(),
                shape: img.shape.clone(),
                expected: "uint8 images of [frames, height, width, 3]".into(),
            });
        }
    }
    if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| io_err(parent, e))?;
    }
    let partial = out.with_extension("rrd.partial");
    let rec = re_sdk::RecordingStreamBuilder::new("maniflow")
        .save(&partial)
        .map_err(|e| io_err(&partial, e))?;
    let err = |e: re_sdk::RecordingStreamError| io_err(out, e);
    let mut frames = 0;
    for &k in &episodes {
        let range = buffer.episode_range(k);
        let prefix = format!("episode_{k}");
        if let Some(text) = buffer.instructions.get(k) {
            rec.log_static(
                format!("{prefix}/instruction"),
                &re_sdk_types::archetypes::TextDocument::new(text.clone()),
            )
            .map_err(err)?;
        }
        for (i, t) in range.enumerate() {
            rec.set_time_sequence("frame", i as i64);
            for (key, shown, arr) in &arrays {
                let path = format!("{prefix}/observation/{key}");
                log_frame(&rec, out, &path, *shown, &arr.shape[1..], arr.frame(t))?;
            }
            for (key, img) in &buffer.images {
                let px: Vec<f32> = img.frame(t).iter().map(|&b| b as f32).collect();
                let path = format!("{prefix}/observation/{key}");
                log_frame(&rec, out, &path, Shown::Rgb, &img.shape[1..], &px)?;
            }
            if let Some(a) = action {
                let a = a.frame(t);
                for (j, v) in a.iter().enumerate() {
                    rec.log(
                        format!("{prefix}/action/{j}"),
                        &re_sdk_types::archetypes::Scalars::single(*v as f64),
                    )
                    .map_err(err)?;
                }
                let at = state.map(|s| s.frame(t));
                let path = format!("{prefix}/action/target");
                log_path(&rec, out, &path, space, &[a.to_vec()], at)?;
            }
            frames += 1;
        }
    }
    rec.flush_blocking().map_err(|e| io_err(out, e))?;
    drop(rec);
    std::fs::rename(&partial, out).map_err(|e| io_err(out, e))?;
    Ok(frames)
}
