//! Low-dimensional vectors, `[dim]` (proprioception): normalised per channel and joined to the
//! other features' tokens; zeroed in the samples that proprioception masking picks.

use super::frames::{check_shape, FeatureFrames};
use super::kind::{fitted, FrameSource, Kind};
use super::{Feature, FeatureSettings};
use crate::data::ChannelNormalizer;
use crate::error::{Error, Result};

/// The `low_dim` kind.
pub struct LowDim;

impl Kind for LowDim {
    fn frame_rank(&self) -> usize {
        1
    }

    fn maskable(&self) -> bool {
        true
    }

    fn training_frames(
        &self,
        f: &Feature,
        src: &FrameSource<'_>,
    ) -> Result<(FeatureFrames, Option<ChannelNormalizer>)> {
        let dim = f.channels();
        let st = src.buf.get(&f.key)?;
        check_shape(
            &src.buf.path,
            &f.key,
            &st.shape,
            &[Some(dim)],
            &format!("{dim} (feature `{}`)", f.name),
        )?;
        let norm = ChannelNormalizer::fit(&st.data, dim, src.settings.normalizer);
        norm.check_fitted().map_err(|reason| Error::Dataset {
            path: src.buf.path.join("data").join(&f.key),
            reason,
        })?;
        let mut values = st.data.clone();
        norm.normalize_in_place(&mut values, dim);
        Ok((FeatureFrames::values(f.kind, dim, values), Some(norm)))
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
        fitted(f, norm)?.normalize_in_place(&mut v, f.channels());
        Ok(v)
    }
}
