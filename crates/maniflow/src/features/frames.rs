//! The preprocessed frames of one feature over a whole replay buffer, as the loader keeps them
//! between batches, and the shape check every kind applies to the arrays it reads.

use std::path::Path;

use super::FeatureKind;
use crate::error::{Error, Result};

/// The preprocessed frames of one feature over the whole buffer.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureFrames {
    /// Kind of the feature.
    pub kind: FeatureKind,
    /// Values per frame in a batch (images: `3 * h * w`).
    pub frame_len: usize,
    /// `[T, frame_len]`, normalised (empty for images).
    pub data: Vec<f32>,
    /// Images: `[T, h, w, 3]` pixels as stored, decoded (and augmented) per batch.
    pub pixels: Vec<u8>,
    /// Images: `[h, w]`.
    pub image_hw: [usize; 2],
    /// Language: the row of `data` (one embedding per distinct instruction) of every frame.
    pub rows: Vec<u32>,
}

impl FeatureFrames {
    /// Float frames `[T, frame_len]` of a feature of `kind`.
    pub fn values(kind: FeatureKind, frame_len: usize, data: Vec<f32>) -> Self {
        Self {
            kind,
            frame_len,
            data,
            pixels: Vec::new(),
            image_hw: [0, 0],
            rows: Vec::new(),
        }
    }
}

/// Checks a dataset array's shape `[T, ...]` against `expected` (`None`: any size), naming the
/// array and `what` was expected.
pub fn check_shape(
    path: &Path,
    key: &str,
    shape: &[usize],
    expected: &[Option<usize>],
    what: &str,
) -> Result<()> {
    let ok = shape.len() == expected.len() + 1
        && expected
            .iter()
            .zip(&shape[1..])
            .all(|(e, s)| e.is_none_or(|e| e == *s));
    if ok {
        Ok(())
    } else {
        Err(Error::Dataset {
            path: path.join("data").join(key),
            reason: format!("shape {shape:?} does not match the config: expected [T, {what}]"),
        })
    }
}
