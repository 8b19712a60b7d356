//! Replay buffers in the Diffusion Policy / DP3 layout, in memory: arrays concatenated over time
//! along axis 0 and the cumulative end index of every episode. Reading and writing them as zarr
//! v2 folders (`data/<key>`, `meta/episode_ends`) is in the modules `zarr_read` and
//! `zarr_write`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// A dense float array read from the buffer, `[T, ...]` in C order.
#[derive(Debug, Clone, PartialEq)]
pub struct ArrayF32 {
    /// Shape, time first.
    pub shape: Vec<usize>,
    /// Values, C order.
    pub data: Vec<f32>,
    /// The dtype stored on disk (`float32`, `float64`, ...).
    pub stored_dtype: String,
}

impl ArrayF32 {
    /// Number of values per frame (product of the non-time dimensions).
    pub fn frame_len(&self) -> usize {
        self.shape[1..].iter().product()
    }

    /// The values of frame `t`.
    pub fn frame(&self, t: usize) -> &[f32] {
        let n = self.frame_len();
        &self.data[t * n..(t + 1) * n]
    }

    /// Per-channel (last dimension) minimum and maximum.
    pub fn channel_min_max(&self) -> Vec<(f32, f32)> {
        let c = *self.shape.last().unwrap_or(&1);
        let mut out = vec![(f32::INFINITY, f32::NEG_INFINITY); c];
        for (i, v) in self.data.iter().enumerate() {
            let e = &mut out[i % c];
            e.0 = e.0.min(*v);
            e.1 = e.1.max(*v);
        }
        out
    }
}

/// A `uint8` array read as stored (camera images `[T, h, w, 3]`), so that images are not
/// inflated to f32 in memory.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ArrayU8 {
    /// Shape, time first.
    pub shape: Vec<usize>,
    /// Values, C order.
    pub data: Vec<u8>,
}

impl ArrayU8 {
    /// The values of frame `t`.
    pub fn frame(&self, t: usize) -> &[u8] {
        let n: usize = self.shape[1..].iter().product();
        &self.data[t * n..(t + 1) * n]
    }
}

/// A replay buffer loaded into memory.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ReplayBuffer {
    /// Where it was read from.
    pub path: PathBuf,
    /// Cumulative episode end indices.
    pub episode_ends: Vec<usize>,
    /// Loaded arrays by key.
    pub arrays: BTreeMap<String, ArrayF32>,
    /// Loaded `uint8` image arrays by key.
    pub images: BTreeMap<String, ArrayU8>,
    /// The instruction of every episode (language-conditioned datasets), from the root
    /// `.zattrs`: `"instruction"` (one for all episodes) or `"episode_instructions"` (a list,
    /// one per episode); empty when the dataset has none.
    pub instructions: Vec<String>,
}

/// A dataset error naming `path`.
pub(super) fn dataset_err(path: &Path, reason: impl Into<String>) -> Error {
    Error::Dataset {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

impl ReplayBuffer {
    /// Number of episodes.
    pub fn n_episodes(&self) -> usize {
        self.episode_ends.len()
    }

    /// The buffers one after the other, as one buffer (for a policy trained on several
    /// datasets): episodes keep their order, the first buffer's path names the result. Every
    /// buffer must hold the same arrays with the same frame shapes; a difference is an error
    /// naming the buffer and the array.
    pub fn concat(buffers: Vec<ReplayBuffer>) -> Result<ReplayBuffer> {
        let mut iter = buffers.into_iter();
        let Some(mut out) = iter.next() else {
            return Err(dataset_err(Path::new("."), "no datasets given"));
        };
        for b in iter {
            let same_keys =
                b.arrays.keys().eq(out.arrays.keys()) && b.images.keys().eq(out.images.keys());
            if !same_keys {
                return Err(dataset_err(
                    &b.path,
                    format!(
                        "holds arrays {:?}, {} holds {:?}: datasets trained together need the same arrays",
                        b.arrays.keys().chain(b.images.keys()).collect::<Vec<_>>(),
                        out.path.display(),
                        out.arrays.keys().chain(out.images.keys()).collect::<Vec<_>>()
                    ),
                ));
            }
            let shapes = |r: &ReplayBuffer| -> Vec<(String, Vec<usize>)> {
                r.arrays
                    .iter()
                    .map(|(k, a)| (k.clone(), a.shape.clone()))
                    .chain(r.images.iter().map(|(k, a)| (k.clone(), a.shape.clone())))
                    .collect()
            };
            for ((key, a), (_, o)) in shapes(&b).into_iter().zip(shapes(&out)) {
                if a.get(1..) != o.get(1..) {
                    return Err(dataset_err(
                        &b.path.join("data").join(&key),
                        format!(
                            "frames of shape {:?}, {} has {:?}",
                            &a[1.min(a.len())..],
                            out.path.display(),
                            &o[1.min(o.len())..]
                        ),
                    ));
                }
            }
            if b.instructions.is_empty() != out.instructions.is_empty() {
                let (with, without) = if b.instructions.is_empty() {
                    (&out.path, &b.path)
                } else {
                    (&b.path, &out.path)
                };
                return Err(dataset_err(
                    without,
                    format!(
                        "has no instructions (root .zattrs `instruction`) but {} has: datasets \
                         trained together either all carry instructions or none do",
                        with.display()
                    ),
                ));
            }
            out.instructions.extend(b.instructions);
            let offset = out.episode_ends.last().copied().unwrap_or(0);
            out.episode_ends
                .extend(b.episode_ends.iter().map(|e| e + offset));
            // Same keys (checked above), so the maps iterate in the same order.
            for (o, a) in out.arrays.values_mut().zip(b.arrays.into_values()) {
                o.shape[0] += a.shape[0];
                o.data.extend(a.data);
            }
            for (o, a) in out.images.values_mut().zip(b.images.into_values()) {
                o.shape[0] += a.shape[0];
                o.data.extend(a.data);
            }
        }
        Ok(out)
    }

    /// `[start, end)` frame range of episode `i`.
    pub fn episode_range(&self, i: usize) -> std::ops::Range<usize> {
        let start = if i == 0 { 0 } else { self.episode_ends[i - 1] };
        start..self.episode_ends[i]
    }

    /// The image array of `key`, or an error naming it.
    pub fn get_u8(&self, key: &str) -> Result<&ArrayU8> {
        self.images.get(key).ok_or_else(|| {
            dataset_err(&self.path, format!("image key `data/{key}` was not loaded"))
        })
    }

    /// The array of `key`, or an error naming it.
    pub fn get(&self, key: &str) -> Result<&ArrayF32> {
        self.arrays
            .get(key)
            .ok_or_else(|| dataset_err(&self.path, format!("key `data/{key}` was not loaded")))
    }
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;

    /// A float32 array of `shape` whose flat element `i` is `f(i)`.
    pub(in crate::data) fn arr(shape: Vec<usize>, f: impl Fn(usize) -> f32) -> ArrayF32 {
        let n: usize = shape.iter().product();
        ArrayF32 {
            shape,
            data: (0..n).map(f).collect(),
            stored_dtype: "float32".into(),
        }
    }
}
