//! Reading zarr v2 replay buffers in the Diffusion Policy / DP3 layout: a group `data/` with one
//! array per key, all concatenated over time along axis 0, `meta/episode_ends` (cumulative
//! integer end indices) and, for language-conditioned datasets, the instructions in the root
//! `.zattrs`. Everything a file declares is checked before it is allocated or trusted.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use zarrs::array::{Array, ArrayError, ElementOwned};
use zarrs::filesystem::FilesystemStore;

use super::replay_buffer::{dataset_err, ArrayF32, ArrayU8, ReplayBuffer};
use crate::error::Result;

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

/// The store of the buffer folder at `path` (an error when it is not a folder).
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

/// An array whose metadata [`open_checked`] has checked, not yet read.
struct CheckedArray {
    array: Array<FilesystemStore>,
    /// Shape, time first.
    shape: Vec<usize>,
    /// The stored dtype's name (`float32`, `uint8`, ...), without its configuration.
    dtype: String,
    /// Where the array lies, for errors.
    path: PathBuf,
}

impl CheckedArray {
    /// Decodes the whole array as `T` (its stored dtype) and converts every value with `f`; a
    /// failure is an error naming the array, after `what`.
    fn decode<T: ElementOwned, U>(&self, what: &str, f: impl Fn(T) -> U) -> Result<Vec<U>> {
        let values = self
            .array
            .retrieve_array_subset::<Vec<T>>(&self.array.subset_all())
            .map_err(|e: ArrayError| dataset_err(&self.path, format!("{what}: {e}")))?;
        Ok(values.into_iter().map(f).collect())
    }
}

/// Opens an array and checks what its metadata declares before any data is read: the number of
/// frames (`expect_frames`, from `meta/episode_ends`), a bounded element count, and that every
/// chunk exists (a missing chunk would silently read as the fill value).
fn open_checked(
    store: &Arc<FilesystemStore>,
    root: &Path,
    key: &str,
    expect_frames: Option<usize>,
) -> Result<CheckedArray> {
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
    let dtype = array
        .data_type()
        .to_string()
        .split_whitespace()
        .next()
        .unwrap_or("")
        .to_string();
    Ok(CheckedArray {
        array,
        shape,
        dtype,
        path: apath,
    })
}

/// Reads `meta/episode_ends` as integers (an f32 round trip is wrong above 2^24 frames).
fn read_episode_ends(store: &Arc<FilesystemStore>, root: &Path) -> Result<Vec<i64>> {
    let checked = open_checked(store, root, "/meta/episode_ends", None)?;
    if checked.shape.len() != 1 {
        return Err(dataset_err(
            &checked.path,
            format!("expected a 1-D array, got shape {:?}", checked.shape),
        ));
    }
    let what = "cannot decode";
    match checked.dtype.as_str() {
        "int64" => checked.decode(what, |v: i64| v),
        "int32" => checked.decode(what, |v: i32| i64::from(v)),
        "uint64" => checked
            .decode(what, |v: u64| v)?
            .into_iter()
            .map(|v| {
                i64::try_from(v)
                    .map_err(|_| dataset_err(&checked.path, format!("entry {v} is too large")))
            })
            .collect(),
        other => Err(dataset_err(
            &checked.path,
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
    let checked = open_checked(store, root, key, expect_frames)?;
    let what = format!("cannot decode ({})", checked.dtype);
    let data: Vec<f32> = match checked.dtype.as_str() {
        "float32" => checked.decode(&what, |v: f32| v)?,
        "float64" => checked.decode(&what, |v: f64| v as f32)?,
        "int64" => checked.decode(&what, |v: i64| v as f32)?,
        "int32" => checked.decode(&what, |v: i32| v as f32)?,
        "uint8" => checked.decode(&what, |v: u8| v as f32)?,
        other => {
            return Err(dataset_err(
                &checked.path,
                format!(
                    "unsupported dtype {other} (expected float32, float64, int64, int32 or uint8)"
                ),
            ))
        }
    };
    Ok(ArrayF32 {
        shape: checked.shape,
        data,
        stored_dtype: checked.dtype,
    })
}

/// Reads one whole `uint8` array as stored.
fn read_u8_array(
    store: &Arc<FilesystemStore>,
    root: &Path,
    key: &str,
    expect_frames: Option<usize>,
) -> Result<ArrayU8> {
    let checked = open_checked(store, root, key, expect_frames)?;
    if checked.dtype != "uint8" {
        return Err(dataset_err(
            &checked.path,
            format!(
                "dtype {}: image arrays must be uint8 (T x height x width x 3)",
                checked.array.data_type()
            ),
        ));
    }
    let data = checked.decode("cannot decode (uint8)", |v: u8| v)?;
    Ok(ArrayU8 {
        shape: checked.shape,
        data,
    })
}

/// Names of the arrays under `data/` of the buffer at `path` (folders holding a `.zarray`).
pub(super) fn list_keys(path: &Path) -> Result<Vec<String>> {
    Ok(scan_data(path)?.0)
}

/// The array names under `data/`, and the entries passed over with the reason.
pub(super) type DataListing = (Vec<String>, Vec<(String, String)>);

/// The arrays under `data/` of the buffer at `path` (folders holding a `.zarray`), sorted, and
/// for every other entry that is not a hidden file why it is passed over: a zarr v3 array
/// (`zarr.json`), a link that cannot be followed (a loop, a dangling target), a folder that is
/// not an array.
pub(super) fn scan_data(path: &Path) -> Result<DataListing> {
    let data = path.join("data");
    let entries = std::fs::read_dir(&data)
        .map_err(|e| dataset_err(path, format!("no `data/` group: {e}")))?;
    let (mut keys, mut skipped) = (Vec::new(), Vec::new());
    for entry in entries {
        let entry = entry.map_err(|e| dataset_err(&data, format!("cannot list: {e}")))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        let p = entry.path();
        if p.join(".zarray").is_file() {
            keys.push(name);
            continue;
        }
        if name.starts_with('.') {
            continue;
        }
        let why = match std::fs::metadata(&p) {
            Err(e) => format!("cannot be followed ({e})"),
            Ok(_) if p.join("zarr.json").is_file() => {
                "is a zarr v3 array (zarr.json); maniflow reads zarr v2 arrays (.zarray): \
                 write it in v2 format (zarr-python: `zarr_format=2`)"
                    .to_string()
            }
            Ok(m) if m.is_dir() => "holds no .zarray (not a zarr v2 array)".to_string(),
            Ok(_) => "is a file, not an array folder".to_string(),
        };
        skipped.push((name, why));
    }
    keys.sort();
    skipped.sort();
    Ok((keys, skipped))
}

/// Opens the buffer at `path` and loads `keys` (all of `data/` when empty) and the `uint8` image
/// arrays `image_keys` (see [`ReplayBuffer::open_with_images`]).
pub(super) fn open(path: &Path, keys: &[&str], image_keys: &[&str]) -> Result<ReplayBuffer> {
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
    let (available, skipped) = scan_data(path)?;
    let wanted: Vec<String> = if keys.is_empty() {
        available.clone()
    } else {
        keys.iter().map(|k| k.to_string()).collect()
    };
    let total = *episode_ends.last().unwrap();
    let mut arrays = BTreeMap::new();
    let missing = |kind: &str, key: &str| {
        let why = skipped
            .iter()
            .find(|(name, _)| name == key)
            .map_or(String::new(), |(_, why)| format!("; `data/{key}` {why}"));
        dataset_err(
            path,
            format!(
                "missing {kind}`data/{key}` (available: {}){why}",
                available.join(", ")
            ),
        )
    };
    for key in wanted {
        if !available.contains(&key) {
            return Err(missing("key ", &key));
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
            return Err(missing("image key ", key));
        }
        let arr = read_u8_array(&store, path, &format!("/data/{key}"), Some(total))?;
        images.insert(key.to_string(), arr);
    }
    let instructions = read_instructions(path, episode_ends.len())?;
    Ok(ReplayBuffer {
        path: path.to_path_buf(),
        episode_ends,
        arrays,
        images,
        instructions,
    })
}

impl ReplayBuffer {
    /// Names of the arrays under `data/` (folders holding a `.zarray`).
    pub fn list_keys(path: &Path) -> Result<Vec<String>> {
        list_keys(path)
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
        open(path, keys, image_keys)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::replay_buffer::tests::arr;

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
