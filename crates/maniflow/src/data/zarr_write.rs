//! Writing replay buffers as zarr v2 folders in the DP3 layout: Blosc zstd level 3 with byte
//! shuffle, chunks of 100 frames, float32 data, `uint8` images, int64 `meta/episode_ends` and
//! the instructions in the root `.zattrs`. A buffer is written under a temporary name and
//! renamed into place, so a failure leaves nothing at its path.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use zarrs::array::{Array, ArrayMetadata, ArrayMetadataV2};
use zarrs::filesystem::FilesystemStore;

use super::replay_buffer::{dataset_err, ArrayF32, ArrayU8, ReplayBuffer};
use crate::error::{Error, Result};

/// Writes the buffer at `path` (see [`super::ReplayBuffer::write_with_images`]).
pub(super) fn write(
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
        write_instructions(&tmp, instructions)?;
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
    })()
    .and_then(|()| std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e)));
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    result
}

/// Writes one instruction per episode into the root `.zattrs` of the buffer at `root`:
/// `instruction` when they are all the same, else `episode_instructions`; nothing when there
/// are none.
fn write_instructions(root: &Path, instructions: &[String]) -> Result<()> {
    let Some(first) = instructions.first() else {
        return Ok(());
    };
    let attrs = if instructions.iter().all(|i| i == first) {
        serde_json::json!({ "instruction": first })
    } else {
        serde_json::json!({ "episode_instructions": instructions })
    };
    let file = root.join(".zattrs");
    std::fs::write(&file, format!("{attrs:#}")).map_err(|e| Error::io(&file, e))
}

/// Writes one whole array `key` of `shape` and zarr v2 `dtype` (chunks of 100 frames, Blosc zstd).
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

impl ReplayBuffer {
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
        write(path, episode_ends, arrays, images, instructions)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::replay_buffer::tests::arr;
    use crate::data::ReplayBuffer;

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
}
