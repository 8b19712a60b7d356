//! Depth images, `[height, width]`: declared, so configs and datasets can name them, but no
//! encoder reads them in this version; a config that uses one is refused at load.

use super::kind::{EncoderPart, FrameSource, Kind};
use super::Feature;
use crate::config::Config;
use crate::data::loader::FeatureFrames;
use crate::data::ChannelNormalizer;
use crate::error::{Error, Result};

/// The `depth` kind.
pub struct Depth;

const NO_ENCODER: &str = "`depth` features have no encoder in this version yet (supported: \
                          point_cloud, rgb, low_dim, language)";

impl Depth {
    fn unsupported(f: &Feature) -> Error {
        Error::config(format!("features.{}.kind", f.name), NO_ENCODER)
    }
}

impl Kind for Depth {
    fn frame_rank(&self) -> usize {
        2
    }

    fn encoder(&self) -> Option<EncoderPart> {
        None
    }

    fn check(&self, _f: &Feature) -> std::result::Result<(), (&'static str, String)> {
        Err(("kind", NO_ENCODER.into()))
    }

    fn training_frames(
        &self,
        f: &Feature,
        _src: &FrameSource<'_>,
    ) -> Result<(FeatureFrames, Option<ChannelNormalizer>)> {
        Err(Self::unsupported(f))
    }

    fn preprocess(
        &self,
        f: &Feature,
        _raw: &[f32],
        _frame_shape: &[usize],
        _norm: Option<&ChannelNormalizer>,
        _cfg: &Config,
    ) -> Result<Vec<f32>> {
        Err(Self::unsupported(f))
    }
}
