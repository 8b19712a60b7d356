//! Dataset sources: the formats demonstrations are read from. Each source reads the arrays a
//! config needs (one per observation feature, plus the actions) and the episode boundaries into
//! a [`ReplayBuffer`], so the loader never knows the format on disk; and each describes a
//! dataset as a [`DatasetSummary`], so `maniflow data inspect` never knows it either.
//!
//! To add a format: write one module with a type implementing [`DatasetSource`] (as
//! [`super::lerobot`] does for LeRobot datasets), then add it to [`SOURCES`].

use std::path::Path;

use super::replay_buffer::ReplayBuffer;
use crate::error::{Error, Result};

/// A format demonstrations can be read from.
pub trait DatasetSource: Sync {
    /// Name of the format, e.g. `zarr`.
    fn name(&self) -> &'static str;

    /// Whether `path` holds a dataset of this format (a cheap check of its layout).
    fn recognises(&self, path: &Path) -> bool;

    /// Reads the arrays `keys` (every array when empty), the `uint8` image arrays
    /// `image_keys` and the episode ends of `path`.
    fn read(&self, path: &Path, keys: &[&str], image_keys: &[&str]) -> Result<ReplayBuffer>;

    /// Describes the dataset at `path` (what `maniflow data inspect` prints). By default every
    /// array is read ([`read`](Self::read) with no keys) and summarised; a source that can
    /// describe a dataset more cheaply, or that passes arrays over (saying so in
    /// [`DatasetSummary::warnings`]), overrides it.
    fn describe(&self, path: &Path) -> Result<DatasetSummary> {
        Ok(DatasetSummary::of_buffer(&self.read(path, &[], &[])?))
    }
}

/// A dataset described for people: its episodes, its arrays with their shapes, dtypes and
/// per-channel ranges, and its instructions.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct DatasetSummary {
    /// Frames of every episode, in order.
    pub episode_lengths: Vec<usize>,
    /// Every array, in key order.
    pub arrays: Vec<ArraySummary>,
    /// The distinct instructions, in order of first appearance, with how many episodes carry
    /// each; empty when the dataset has none.
    pub instructions: Vec<(String, usize)>,
    /// What the source passed over or doubts, for the user to see.
    pub warnings: Vec<String>,
}

/// One array of a [`DatasetSummary`].
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ArraySummary {
    /// The array's key (`data/<key>` in a zarr buffer).
    pub key: String,
    /// Shape, time first.
    pub shape: Vec<usize>,
    /// The dtype stored on disk (`float32`, `float64`, ...).
    pub dtype: String,
    /// Minimum and maximum of every channel (last dimension).
    pub channel_min_max: Vec<(f32, f32)>,
}

impl DatasetSummary {
    /// The summary of a buffer holding every array of its dataset.
    pub fn of_buffer(buf: &ReplayBuffer) -> Self {
        let mut instructions: Vec<(String, usize)> = Vec::new();
        for text in &buf.instructions {
            match instructions.iter_mut().find(|(t, _)| t == text) {
                Some((_, n)) => *n += 1,
                None => instructions.push((text.clone(), 1)),
            }
        }
        DatasetSummary {
            episode_lengths: (0..buf.n_episodes())
                .map(|i| buf.episode_range(i).len())
                .collect(),
            arrays: buf
                .arrays
                .iter()
                .map(|(key, arr)| ArraySummary {
                    key: key.clone(),
                    shape: arr.shape.clone(),
                    dtype: arr.stored_dtype.clone(),
                    channel_min_max: arr.channel_min_max(),
                })
                .collect(),
            instructions,
            warnings: Vec::new(),
        }
    }

    /// Frames of all episodes together.
    pub fn frames(&self) -> usize {
        self.episode_lengths.iter().sum()
    }
}

/// Zarr v2 replay buffers in the Diffusion Policy / DP3 layout (`data/<key>`,
/// `meta/episode_ends`).
#[derive(Debug, Clone, Copy, Default)]
pub struct ZarrSource;

impl DatasetSource for ZarrSource {
    fn name(&self) -> &'static str {
        "zarr"
    }

    fn recognises(&self, path: &Path) -> bool {
        path.join(".zgroup").is_file() || path.join("meta").join(".zgroup").is_file()
    }

    fn read(&self, path: &Path, keys: &[&str], image_keys: &[&str]) -> Result<ReplayBuffer> {
        ReplayBuffer::open_with_images(path, keys, image_keys)
    }

    /// Every readable array, and a warning for each entry of `data/` passed over (a zarr v3
    /// array, a link loop, a folder that is not an array).
    fn describe(&self, path: &Path) -> Result<DatasetSummary> {
        let mut summary = DatasetSummary::of_buffer(&self.read(path, &[], &[])?);
        let (_, skipped) = super::zarr_read::scan_data(path)?;
        summary.warnings.extend(
            skipped
                .into_iter()
                .map(|(name, why)| format!("data/{name} {why}; passed over")),
        );
        Ok(summary)
    }
}

/// Every registered format, tried in order.
pub const SOURCES: &[&dyn DatasetSource] = &[&ZarrSource, &super::lerobot::LeRobotSource];

/// Reads the dataset at `path` (arrays `keys`, image arrays `image_keys`) with the first source
/// that recognises it. A path no source recognises is read as zarr, whose reader names what is
/// missing.
pub fn open_dataset(path: &Path, keys: &[&str], image_keys: &[&str]) -> Result<ReplayBuffer> {
    if !path.exists() {
        return Err(Error::Dataset {
            path: path.to_path_buf(),
            reason: format!(
                "does not exist (expected a dataset in one of the formats: {})",
                SOURCES
                    .iter()
                    .map(|s| s.name())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        });
    }
    source_for(path).read(path, keys, image_keys)
}

/// Describes the dataset at `path` (see [`DatasetSource::describe`]) with the first source that
/// recognises it; a path no source recognises is described as zarr, whose reader names what is
/// missing.
pub fn describe_dataset(path: &Path) -> Result<DatasetSummary> {
    source_for(path).describe(path)
}

/// The first source that recognises `path`, else zarr.
fn source_for(path: &Path) -> &'static dyn DatasetSource {
    SOURCES
        .iter()
        .find(|s| s.recognises(path))
        .copied()
        .unwrap_or(&ZarrSource)
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use super::*;
    use crate::data::replay_buffer::tests::arr;

    #[test]
    fn a_zarr_buffer_is_described_through_its_source() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("demo.zarr");
        let mut arrays = BTreeMap::new();
        arrays.insert("action".to_string(), arr(vec![5, 2], |i| i as f32));
        let instructions: Vec<String> = ["push", "pull", "push"].map(String::from).to_vec();
        ReplayBuffer::write_with_images(
            &path,
            &[2, 3, 5],
            &arrays,
            &BTreeMap::new(),
            &instructions,
        )
        .unwrap();
        let summary = describe_dataset(&path).unwrap();
        assert_eq!(summary.episode_lengths, vec![2, 1, 2]);
        assert_eq!(summary.frames(), 5);
        assert_eq!(
            summary.arrays,
            vec![ArraySummary {
                key: "action".into(),
                shape: vec![5, 2],
                dtype: "float32".into(),
                channel_min_max: vec![(0.0, 8.0), (1.0, 9.0)],
            }]
        );
        assert_eq!(
            summary.instructions,
            vec![("push".to_string(), 2), ("pull".to_string(), 1)]
        );
        assert!(summary.warnings.is_empty());
    }

    /// Issue 32: `data inspect` passed over a zarr v3 array and a link loop without a word. Each
    /// is now a warning saying why, and asking for such an array names the reason too.
    #[cfg(unix)]
    #[test]
    fn entries_of_data_that_are_not_v2_arrays_are_named_with_the_reason() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("demo.zarr");
        let mut arrays = BTreeMap::new();
        arrays.insert("action".to_string(), arr(vec![5, 2], |i| i as f32));
        ReplayBuffer::write_with_images(&path, &[5], &arrays, &BTreeMap::new(), &[]).unwrap();
        let v3 = path.join("data/state");
        std::fs::create_dir(&v3).unwrap();
        std::fs::write(v3.join("zarr.json"), r#"{"zarr_format": 3}"#).unwrap();
        std::os::unix::fs::symlink("loop", path.join("data/loop")).unwrap();
        let summary = describe_dataset(&path).unwrap();
        assert_eq!(summary.arrays.len(), 1);
        assert_eq!(summary.warnings.len(), 2, "{:?}", summary.warnings);
        assert!(
            summary.warnings[0].starts_with("data/loop cannot be followed"),
            "{:?}",
            summary.warnings
        );
        assert!(
            summary.warnings[1].starts_with("data/state is a zarr v3 array"),
            "{:?}",
            summary.warnings
        );
        let e = open_dataset(&path, &["state"], &[])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("missing key `data/state`") && e.contains("zarr v3"),
            "{e}"
        );
    }

    #[test]
    fn a_missing_dataset_names_the_formats() {
        let e = open_dataset(Path::new("/nonexistent/demo.zarr"), &[], &[])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("/nonexistent/demo.zarr") && e.contains("zarr"),
            "{e}"
        );
    }
}
