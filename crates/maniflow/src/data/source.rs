//! Dataset sources: the formats demonstrations are read from. Each source reads the arrays a
//! config needs (one per observation feature, plus the actions) and the episode boundaries into
//! a [`ReplayBuffer`], so the loader never knows the format on disk.
//!
//! To add a format (e.g. LeRobot v3): write one module with a type implementing
//! [`DatasetSource`], then add it to [`SOURCES`].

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
}

/// Every registered format, tried in order.
pub const SOURCES: &[&dyn DatasetSource] = &[&ZarrSource];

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
    let source = SOURCES
        .iter()
        .find(|s| s.recognises(path))
        .copied()
        .unwrap_or(&ZarrSource);
    source.read(path, keys, image_keys)
}

#[cfg(test)]
mod tests {
    use super::*;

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
