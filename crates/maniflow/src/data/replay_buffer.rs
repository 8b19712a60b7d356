//! Zarr v2 replay buffers in the Diffusion Policy / DP3 layout: a group `data/` with one array per
//! key, all concatenated over time along axis 0, and `meta/episode_ends` (cumulative int64 end
//! indices). Written with Blosc-zstd compression in chunks of 100 frames.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use zarrs::array::{Array, ArrayMetadata, ArrayMetadataV2};
use zarrs::filesystem::FilesystemStore;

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

/// Most bytes of a root `.zattrs` read (instructions are short; this is not a data file).
const MAX_ATTRS_BYTES: u64 = 16 << 20;

/// The per-episode instructions of the buffer at `root` (see [`ReplayBuffer::instructions`]).
fn read_instructions(root: &Path, n_episodes: usize) -> Result<Vec<String>> {
    let path = root.join(".zattrs");
    if !path.is_file() {
        return Ok(Vec::new());
    }
    let text = crate::weights::read_text_bounded(&path, MAX_ATTRS_BYTES)?;
    let attrs: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| dataset_err(&path, format!("not JSON: {e}")))?;
    let bad = |reason: String| dataset_err(&path, reason);
    match (attrs.get("instruction"), attrs.get("episode_instructions")) {
        (Some(_), Some(_)) => Err(bad(
            "has both `instruction` and `episode_instructions`; keep one".into(),
        )),
        (Some(one), None) => match one.as_str() {
            Some(t) if !t.trim().is_empty() => Ok(vec![t.to_string(); n_episodes]),
            _ => Err(bad(format!(
                "`instruction` must be a non-empty string, got {one}"
            ))),
        },
        (None, Some(list)) => {
            let items = list
                .as_array()
                .ok_or_else(|| bad("`episode_instructions` must be a list of strings".into()))?;
            if items.len() != n_episodes {
                return Err(bad(format!(
                    "`episode_instructions` has {} entries for {n_episodes} episodes",
                    items.len()
                )));
            }
            items
                .iter()
                .enumerate()
                .map(|(i, v)| match v.as_str() {
                    Some(t) if !t.trim().is_empty() => Ok(t.to_string()),
                    _ => Err(bad(format!(
                        "`episode_instructions[{i}]` must be a non-empty string, got {v}"
                    ))),
                })
                .collect()
        }
        (None, None) => Ok(Vec::new()),
    }
}

fn dataset_err(path: &Path, reason: impl Into<String>) -> Error {
    Error::Dataset {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

fn open_store(path: &Path) -> Result<Arc<FilesystemStore>> {
    if !path.is_dir() {
        return Err(dataset_err(
            path,
            "not a directory (expected a zarr v2 replay buffer folder)",
        ));
    }
    Ok(Arc::new(
        FilesystemStore::new(path).map_err(|e| dataset_err(path, e.to_string()))?,
    ))
}

/// Most elements one array may declare (16 GiB as f32), checked before anything is allocated.
const MAX_ELEMENTS: u64 = 1 << 32;
/// Most frames (and episodes) a buffer may declare.
const MAX_FRAMES: u64 = 1 << 30;

/// Opens an array and checks what its metadata declares before any data is read: the number of
/// frames (`expect_frames`, from `meta/episode_ends`), a bounded element count, and that every
/// chunk exists (a missing chunk would silently read as the fill value).
fn open_checked(
    store: &Arc<FilesystemStore>,
    root: &Path,
    key: &str,
    expect_frames: Option<usize>,
) -> Result<(Array<FilesystemStore>, Vec<usize>)> {
    let apath = root.join(key.trim_start_matches('/'));
    let array = Array::open(store.clone(), key)
        .map_err(|e| dataset_err(&apath, format!("cannot open array: {e}")))?;
    let dims = array.shape().to_vec();
    let elements = dims.iter().try_fold(1u64, |acc, &d| acc.checked_mul(d));
    match elements {
        Some(n) if n <= MAX_ELEMENTS && dims.first().is_none_or(|&f| f <= MAX_FRAMES) => {}
        _ => {
            return Err(dataset_err(
                &apath,
                format!(
                    "declares shape {dims:?}, more than the limit of {MAX_ELEMENTS} elements \
                     ({MAX_FRAMES} frames)"
                ),
            ))
        }
    }
    let shape: Vec<usize> = dims.iter().map(|&d| d as usize).collect();
    if let Some(total) = expect_frames {
        if shape.first() != Some(&total) {
            return Err(dataset_err(
                &apath,
                format!(
                    "has {} frames (shape {shape:?}) but meta/episode_ends ends at {total}",
                    shape.first().unwrap_or(&0)
                ),
            ));
        }
    }
    let grid = array.chunk_grid_shape().to_vec();
    let mut index = vec![0u64; grid.len()];
    if grid.iter().all(|&g| g > 0) {
        loop {
            let chunk = array.chunk_key(&index);
            if !root.join(chunk.as_str()).is_file() {
                return Err(dataset_err(
                    &apath,
                    format!(
                        "chunk `{}` is missing: every chunk of a replay-buffer array must exist \
                         (a missing one would read as the fill value)",
                        chunk.as_str()
                    ),
                ));
            }
            // Next chunk index, last dimension fastest.
            let mut d = grid.len();
            loop {
                if d == 0 {
                    break;
                }
                d -= 1;
                index[d] += 1;
                if index[d] < grid[d] {
                    break;
                }
                index[d] = 0;
            }
            if index.iter().all(|&i| i == 0) {
                break;
            }
        }
    }
    Ok((array, shape))
}

/// Reads `meta/episode_ends` as integers (an f32 round trip is wrong above 2^24 frames).
fn read_episode_ends(store: &Arc<FilesystemStore>, root: &Path) -> Result<Vec<i64>> {
    let key = "/meta/episode_ends";
    let apath = root.join("meta/episode_ends");
    let (array, shape) = open_checked(store, root, key, None)?;
    if shape.len() != 1 {
        return Err(dataset_err(
            &apath,
            format!("expected a 1-D array, got shape {shape:?}"),
        ));
    }
    let dtype = array.data_type().to_string();
    let subset = array.subset_all();
    let read_err = |e: zarrs::array::ArrayError| dataset_err(&apath, format!("cannot decode: {e}"));
    match dtype.split_whitespace().next().unwrap_or("") {
        "int64" => array
            .retrieve_array_subset::<Vec<i64>>(&subset)
            .map_err(read_err),
        "int32" => Ok(array
            .retrieve_array_subset::<Vec<i32>>(&subset)
            .map_err(read_err)?
            .into_iter()
            .map(i64::from)
            .collect()),
        "uint64" => array
            .retrieve_array_subset::<Vec<u64>>(&subset)
            .map_err(read_err)?
            .into_iter()
            .map(|v| {
                i64::try_from(v).map_err(|_| dataset_err(&apath, format!("entry {v} is too large")))
            })
            .collect(),
        other => Err(dataset_err(
            &apath,
            format!("dtype {other}: episode ends must be integers (int64, int32 or uint64)"),
        )),
    }
}

/// Reads one whole array as f32, whatever its numeric dtype.
fn read_array(
    store: &Arc<FilesystemStore>,
    root: &Path,
    key: &str,
    expect_frames: Option<usize>,
) -> Result<ArrayF32> {
    let apath = root.join(key.trim_start_matches('/'));
    let (array, shape) = open_checked(store, root, key, expect_frames)?;
    let dtype_full = array.data_type().to_string();
    let dtype = dtype_full
        .split_whitespace()
        .next()
        .unwrap_or("")
        .to_string();
    let subset = array.subset_all();
    let read_err =
        |e: zarrs::array::ArrayError| dataset_err(&apath, format!("cannot decode ({dtype}): {e}"));
    let data: Vec<f32> = match dtype.as_str() {
        "float32" => array
            .retrieve_array_subset::<Vec<f32>>(&subset)
            .map_err(read_err)?,
        "float64" => array
            .retrieve_array_subset::<Vec<f64>>(&subset)
            .map_err(read_err)?
            .into_iter()
            .map(|v| v as f32)
            .collect(),
        "int64" => array
            .retrieve_array_subset::<Vec<i64>>(&subset)
            .map_err(read_err)?
            .into_iter()
            .map(|v| v as f32)
            .collect(),
        "int32" => array
            .retrieve_array_subset::<Vec<i32>>(&subset)
            .map_err(read_err)?
            .into_iter()
            .map(|v| v as f32)
            .collect(),
        "uint8" => array
            .retrieve_array_subset::<Vec<u8>>(&subset)
            .map_err(read_err)?
            .into_iter()
            .map(|v| v as f32)
            .collect(),
        other => {
            return Err(dataset_err(
                &apath,
                format!(
                    "unsupported dtype {other} (expected float32, float64, int64, int32 or uint8)"
                ),
            ))
        }
    };
    Ok(ArrayF32 {
        shape,
        data,
        stored_dtype: dtype,
    })
}

/// Reads one whole `uint8` array as stored.
fn read_u8_array(
    store: &Arc<FilesystemStore>,
    root: &Path,
    key: &str,
    expect_frames: Option<usize>,
) -> Result<ArrayU8> {
    let apath = root.join(key.trim_start_matches('/'));
    let (array, shape) = open_checked(store, root, key, expect_frames)?;
    let dtype = array.data_type().to_string();
    if dtype.split_whitespace().next() != Some("uint8") {
        return Err(dataset_err(
            &apath,
            format!("dtype {dtype}: image arrays must be uint8 (T x height x width x 3)"),
        ));
    }
    let data = array
        .retrieve_array_subset::<Vec<u8>>(&array.subset_all())
        .map_err(|e| dataset_err(&apath, format!("cannot decode (uint8): {e}")))?;
    Ok(ArrayU8 { shape, data })
}

impl ReplayBuffer {
    /// Names of the arrays under `data/` (folders holding a `.zarray`).
    pub fn list_keys(path: &Path) -> Result<Vec<String>> {
        let data = path.join("data");
        let entries = std::fs::read_dir(&data)
            .map_err(|e| dataset_err(path, format!("no `data/` group: {e}")))?;
        let mut keys: Vec<String> = entries
            .filter_map(|e| e.ok())
            .filter(|e| e.path().join(".zarray").is_file())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect();
        keys.sort();
        Ok(keys)
    }

    /// Opens the buffer at `path` and loads `keys` (all of `data/` when empty). Checks that
    /// `meta/episode_ends` exists and is increasing, that every array has as many frames as the
    /// last episode end, and that no value is NaN or infinite.
    pub fn open(path: &Path, keys: &[&str]) -> Result<Self> {
        Self::open_with_images(path, keys, &[])
    }

    /// As [`open`](Self::open), also loading the `uint8` image arrays `image_keys` as stored
    /// (an image array of another dtype is an error naming it).
    pub fn open_with_images(path: &Path, keys: &[&str], image_keys: &[&str]) -> Result<Self> {
        let store = open_store(path)?;
        if !path.join("meta/episode_ends/.zarray").is_file() {
            return Err(dataset_err(
                path,
                "missing `meta/episode_ends` (not a DP3 / Diffusion Policy replay buffer?)",
            ));
        }
        let ends = read_episode_ends(&store, path)?;
        let mut episode_ends = Vec::with_capacity(ends.len());
        let mut prev = 0usize;
        for (i, &v) in ends.iter().enumerate() {
            if v <= 0 || (v as usize) <= prev && i > 0 || v as u64 > MAX_FRAMES {
                return Err(dataset_err(
                    &path.join("meta/episode_ends"),
                    format!("entry {i} = {v} is not a strictly increasing positive index"),
                ));
            }
            prev = v as usize;
            episode_ends.push(prev);
        }
        if episode_ends.is_empty() {
            return Err(dataset_err(&path.join("meta/episode_ends"), "no episodes"));
        }
        let available = Self::list_keys(path)?;
        let wanted: Vec<String> = if keys.is_empty() {
            available.clone()
        } else {
            keys.iter().map(|k| k.to_string()).collect()
        };
        let total = *episode_ends.last().unwrap();
        let mut arrays = BTreeMap::new();
        for key in wanted {
            if !available.contains(&key) {
                return Err(dataset_err(
                    path,
                    format!(
                        "missing key `data/{key}` (available: {})",
                        available.join(", ")
                    ),
                ));
            }
            let arr = read_array(&store, path, &format!("/data/{key}"), Some(total))?;
            if let Some(i) = arr.data.iter().position(|v| !v.is_finite()) {
                let frame = i / arr.frame_len().max(1);
                return Err(dataset_err(
                    &path.join("data").join(&key),
                    format!(
                        "non-finite value {} at frame {frame} (flat index {i})",
                        arr.data[i]
                    ),
                ));
            }
            arrays.insert(key, arr);
        }
        let mut images = BTreeMap::new();
        for &key in image_keys {
            if !available.iter().any(|k| k == key) {
                return Err(dataset_err(
                    path,
                    format!(
                        "missing image key `data/{key}` (available: {})",
                        available.join(", ")
                    ),
                ));
            }
            let arr = read_u8_array(&store, path, &format!("/data/{key}"), Some(total))?;
            images.insert(key.to_string(), arr);
        }
        let instructions = read_instructions(path, episode_ends.len())?;
        Ok(Self {
            path: path.to_path_buf(),
            episode_ends,
            arrays,
            images,
            instructions,
        })
    }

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

    /// Writes a buffer in the DP3 layout (zarr v2, Blosc zstd level 3 with byte shuffle, chunks of
    /// 100 frames, float32 data, int64 `meta/episode_ends`). The folder is written under a
    /// temporary name and renamed into place, so a failure leaves nothing at `path`.
    pub fn write(
        path: &Path,
        episode_ends: &[usize],
        arrays: &BTreeMap<String, ArrayF32>,
    ) -> Result<()> {
        Self::write_with_images(path, episode_ends, arrays, &BTreeMap::new(), &[])
    }

    /// As [`write`](Self::write), plus `uint8` image arrays stored as `|u1` and, when
    /// `instructions` is not empty, one instruction per episode in the root `.zattrs`
    /// (`instruction` when they are all the same, else `episode_instructions`).
    pub fn write_with_images(
        path: &Path,
        episode_ends: &[usize],
        arrays: &BTreeMap<String, ArrayF32>,
        images: &BTreeMap<String, ArrayU8>,
        instructions: &[String],
    ) -> Result<()> {
        if !instructions.is_empty() && instructions.len() != episode_ends.len() {
            return Err(dataset_err(
                path,
                format!(
                    "{} instructions for {} episodes",
                    instructions.len(),
                    episode_ends.len()
                ),
            ));
        }
        let total = *episode_ends
            .last()
            .ok_or_else(|| dataset_err(path, "no episodes to write"))?;
        if path.exists() {
            return Err(dataset_err(path, "already exists; refusing to overwrite"));
        }
        let parent = path
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
        let tmp = parent.join(format!(
            ".{}.tmp-{}",
            path.file_name().unwrap_or_default().to_string_lossy(),
            std::process::id()
        ));
        let _ = std::fs::remove_dir_all(&tmp);
        let result = (|| -> Result<()> {
            for group in ["", "data", "meta"] {
                let dir = tmp.join(group);
                std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
                std::fs::write(dir.join(".zgroup"), "{\n    \"zarr_format\": 2\n}")
                    .map_err(|e| Error::io(&dir, e))?;
            }
            if let Some(first) = instructions.first() {
                let attrs = if instructions.iter().all(|i| i == first) {
                    serde_json::json!({ "instruction": first })
                } else {
                    serde_json::json!({ "episode_instructions": instructions })
                };
                let file = tmp.join(".zattrs");
                std::fs::write(&file, format!("{attrs:#}")).map_err(|e| Error::io(&file, e))?;
            }
            let store =
                Arc::new(FilesystemStore::new(&tmp).map_err(|e| dataset_err(&tmp, e.to_string()))?);
            let ends: Vec<i64> = episode_ends.iter().map(|&e| e as i64).collect();
            write_array(
                &store,
                &tmp,
                "/meta/episode_ends",
                &[ends.len()],
                "<i8",
                &ends,
            )?;
            let frames = |key: &str, shape: &[usize]| -> Result<()> {
                if shape.first() == Some(&total) {
                    Ok(())
                } else {
                    Err(dataset_err(
                        path,
                        format!("array `{key}` has shape {shape:?}, expected {total} frames"),
                    ))
                }
            };
            for (key, arr) in arrays {
                frames(key, &arr.shape)?;
                write_array(
                    &store,
                    &tmp,
                    &format!("/data/{key}"),
                    &arr.shape,
                    "<f4",
                    &arr.data,
                )?;
            }
            for (key, arr) in images {
                frames(key, &arr.shape)?;
                write_array(
                    &store,
                    &tmp,
                    &format!("/data/{key}"),
                    &arr.shape,
                    "|u1",
                    &arr.data,
                )?;
            }
            Ok(())
        })();
        if let Err(e) = result {
            let _ = std::fs::remove_dir_all(&tmp);
            return Err(e);
        }
        std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
    }
}

fn write_array<T: zarrs::array::Element>(
    store: &Arc<FilesystemStore>,
    root: &Path,
    key: &str,
    shape: &[usize],
    dtype: &str,
    data: &[T],
) -> Result<()> {
    let apath = root.join(key.trim_start_matches('/'));
    let mut chunks: Vec<usize> = shape.to_vec();
    chunks[0] = shape[0].clamp(1, 100);
    let meta = serde_json::json!({
        "zarr_format": 2,
        "shape": shape,
        "chunks": chunks,
        "dtype": dtype,
        "compressor": {"id": "blosc", "cname": "zstd", "clevel": 3, "shuffle": 1, "blocksize": 0},
        "fill_value": 0,
        "order": "C",
        "filters": null,
    });
    let meta: ArrayMetadataV2 =
        serde_json::from_value(meta).map_err(|e| dataset_err(&apath, e.to_string()))?;
    let array = Array::new_with_metadata(store.clone(), key, ArrayMetadata::V2(meta))
        .map_err(|e| dataset_err(&apath, e.to_string()))?;
    array
        .store_metadata()
        .map_err(|e| dataset_err(&apath, e.to_string()))?;
    array
        .store_array_subset(&array.subset_all(), data)
        .map_err(|e| dataset_err(&apath, e.to_string()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn arr(shape: Vec<usize>, f: impl Fn(usize) -> f32) -> ArrayF32 {
        let n: usize = shape.iter().product();
        ArrayF32 {
            shape,
            data: (0..n).map(f).collect(),
            stored_dtype: "float32".into(),
        }
    }

    #[test]
    fn write_then_read_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("buf.zarr");
        let mut arrays = BTreeMap::new();
        arrays.insert("action".to_string(), arr(vec![250, 2], |i| i as f32 * 0.5));
        arrays.insert(
            "point_cloud".to_string(),
            arr(vec![250, 4, 3], |i| (i % 17) as f32),
        );
        ReplayBuffer::write(&path, &[100, 180, 250], &arrays).unwrap();
        let buf = ReplayBuffer::open(&path, &[]).unwrap();
        assert_eq!(buf.episode_ends, vec![100, 180, 250]);
        assert_eq!(
            buf.arrays,
            arrays
                .into_iter()
                .map(|(k, mut v)| {
                    v.stored_dtype = "float32".into();
                    (k, v)
                })
                .collect()
        );
        assert_eq!(buf.episode_range(1), 100..180);
        let zarray = std::fs::read_to_string(path.join("data/action/.zarray")).unwrap();
        assert!(
            zarray.contains("\"zstd\"") && zarray.contains("100"),
            "{zarray}"
        );
    }

    #[test]
    fn instructions_round_trip_and_bad_attributes_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let mut arrays = BTreeMap::new();
        arrays.insert("action".to_string(), arr(vec![30, 2], |i| i as f32));
        let ends = [10, 20, 30];
        let write = |name: &str, instructions: &[&str]| {
            let path = dir.path().join(name);
            let texts: Vec<String> = instructions.iter().map(|s| s.to_string()).collect();
            ReplayBuffer::write_with_images(&path, &ends, &arrays, &BTreeMap::new(), &texts)
                .map(|_| path)
        };
        // One instruction for all episodes is stored once; different ones as a list.
        let same = write("same.zarr", &["open the drawer"; 3]).unwrap();
        let attrs = std::fs::read_to_string(same.join(".zattrs")).unwrap();
        assert!(attrs.contains("\"instruction\""), "{attrs}");
        let buf = ReplayBuffer::open(&same, &[]).unwrap();
        assert_eq!(buf.instructions, vec!["open the drawer"; 3]);
        let mixed = write("mixed.zarr", &["a", "b", "a"]).unwrap();
        let buf = ReplayBuffer::open(&mixed, &[]).unwrap();
        assert_eq!(buf.instructions, vec!["a", "b", "a"]);
        // Concatenated datasets keep each episode's instruction.
        let both = ReplayBuffer::concat(vec![
            ReplayBuffer::open(&same, &[]).unwrap(),
            ReplayBuffer::open(&mixed, &[]).unwrap(),
        ])
        .unwrap();
        assert_eq!(both.instructions.len(), 6);
        assert_eq!(both.instructions[3], "a");
        assert!(write("short.zarr", &["a"]).is_err());
        // A dataset without instructions has none; mixing it with one that has is an error.
        let plain = dir.path().join("plain.zarr");
        ReplayBuffer::write(&plain, &ends, &arrays).unwrap();
        let none = ReplayBuffer::open(&plain, &[]).unwrap();
        assert!(none.instructions.is_empty());
        let e = ReplayBuffer::concat(vec![none, ReplayBuffer::open(&same, &[]).unwrap()])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("plain.zarr") && e.contains("instructions"),
            "{e}"
        );
        for (attrs, needle) in [
            (
                "{\"episode_instructions\": [\"a\", \"b\"]}",
                "2 entries for 3 episodes",
            ),
            ("{\"instruction\": 3}", "non-empty string"),
            (
                "{\"instruction\": \"a\", \"episode_instructions\": []}",
                "keep one",
            ),
            ("not json", "not JSON"),
        ] {
            std::fs::write(plain.join(".zattrs"), attrs).unwrap();
            let e = ReplayBuffer::open(&plain, &[]).unwrap_err().to_string();
            assert!(e.contains(".zattrs") && e.contains(needle), "{attrs}: {e}");
        }
    }

    #[test]
    fn missing_episode_ends_and_keys_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("buf.zarr");
        let mut arrays = BTreeMap::new();
        arrays.insert("action".to_string(), arr(vec![10, 2], |i| i as f32));
        ReplayBuffer::write(&path, &[10], &arrays).unwrap();
        let err = ReplayBuffer::open(&path, &["state"])
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("data/state") && err.contains("action"),
            "{err}"
        );
        std::fs::remove_dir_all(path.join("meta/episode_ends")).unwrap();
        let err = ReplayBuffer::open(&path, &[]).unwrap_err().to_string();
        assert!(err.contains("meta/episode_ends"), "{err}");
    }

    /// Issue 10, classes 3 and 6: a missing chunk is an error naming it (not zeros), and a
    /// declared shape is checked before anything is allocated.
    #[test]
    fn missing_chunks_and_huge_declared_shapes_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("b.zarr");
        let mut arrays = BTreeMap::new();
        arrays.insert("action".to_string(), arr(vec![250, 4], |i| i as f32));
        ReplayBuffer::write(&path, &[100, 250], &arrays).unwrap();
        assert!(ReplayBuffer::open(&path, &[]).is_ok());
        let chunk = path.join("data/action/1.0");
        let saved = std::fs::read(&chunk).unwrap();
        std::fs::remove_file(&chunk).unwrap();
        let err = ReplayBuffer::open(&path, &[]).unwrap_err().to_string();
        assert!(err.contains("chunk `data/action/1.0` is missing"), "{err}");
        std::fs::write(&chunk, saved).unwrap();
        let meta = path.join("data/action/.zarray");
        let text = std::fs::read_to_string(&meta).unwrap();
        let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
        v["shape"] = serde_json::json!([1u64 << 40, 4]);
        std::fs::write(&meta, v.to_string()).unwrap();
        let err = ReplayBuffer::open(&path, &[]).unwrap_err().to_string();
        assert!(err.contains("declares shape"), "{err}");
        v["shape"] = serde_json::json!([260, 4]);
        std::fs::write(&meta, v.to_string()).unwrap();
        let err = ReplayBuffer::open(&path, &[]).unwrap_err().to_string();
        assert!(
            err.contains("260 frames") && err.contains("ends at 250"),
            "{err}"
        );
    }

    #[test]
    fn nan_and_frame_mismatch_are_rejected() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("nan.zarr");
        let mut arrays = BTreeMap::new();
        arrays.insert(
            "action".to_string(),
            arr(vec![10, 2], |i| if i == 7 { f32::NAN } else { 0.0 }),
        );
        ReplayBuffer::write(&path, &[10], &arrays).unwrap();
        let err = ReplayBuffer::open(&path, &[]).unwrap_err().to_string();
        assert!(
            err.contains("non-finite") && err.contains("frame 3"),
            "{err}"
        );
        let path2 = dir.path().join("short.zarr");
        assert!(ReplayBuffer::write(&path2, &[12], &arrays).is_err());
        assert!(!path2.exists(), "a failed write leaves nothing behind");
    }
}
