//! Depth images, `[height, width]` float values (metres): read from a dataset array, normalised
//! as one channel, a frame per observation step. No built-in encoder part reads them in this
//! version (an encoder part that does is one file in `encoders/` and one registration line;
//! the tests register one); a config that declares one without such a part is refused at load.

use super::frames::{check_shape, FeatureFrames};
use super::kind::{fitted, FrameSource, Kind};
use super::{Feature, FeatureSettings};
use crate::data::ChannelNormalizer;
use crate::error::{Error, Result};

/// The `depth` kind.
pub struct Depth;

impl Kind for Depth {
    fn frame_rank(&self) -> usize {
        2
    }

    /// One channel: the depth value of every pixel.
    fn normaliser_channels(&self, _f: &Feature) -> Option<Vec<usize>> {
        Some(vec![1])
    }

    fn training_frames(
        &self,
        f: &Feature,
        src: &FrameSource<'_>,
    ) -> Result<(FeatureFrames, Option<ChannelNormalizer>)> {
        let arr = src.buf.get(&f.key)?;
        let [h, w] = [f.shape[0], f.shape[1]];
        check_shape(
            &src.buf.path,
            &f.key,
            &arr.shape,
            &[Some(h), Some(w)],
            &format!("{h}, {w} (feature `{}`)", f.name),
        )?;
        let norm = ChannelNormalizer::fit(&arr.data, 1, src.settings.normalizer);
        norm.check_fitted().map_err(|reason| Error::Dataset {
            path: src.buf.path.join("data").join(&f.key),
            reason,
        })?;
        let mut values = arr.data.clone();
        norm.normalize_in_place(&mut values, 1);
        Ok((FeatureFrames::values(f.kind, h * w, values), Some(norm)))
    }

    fn preprocess(
        &self,
        f: &Feature,
        raw: &[f32],
        _frame_shape: &[usize],
        norm: Option<&ChannelNormalizer>,
        _s: &FeatureSettings<'_>,
    ) -> Result<Vec<f32>> {
        let mut v = raw.to_vec();
        fitted(f, norm)?.normalize_in_place(&mut v, 1);
        Ok(v)
    }
}
