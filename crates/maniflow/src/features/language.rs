//! Language instructions, `[tokens, width]`: one text per episode in the dataset's attributes
//! (or the request's prompt), embedded once by a frozen text encoder (see
//! [`crate::language`]); one embedding per sample, not per observation step.

use super::kind::{EncoderPart, FrameSource, Kind, Storage};
use super::Feature;
use crate::config::Config;
use crate::data::loader::{language_frames, FeatureFrames};
use crate::data::ChannelNormalizer;
use crate::error::{Error, Result};

/// The `language` kind.
pub struct Language;

impl Kind for Language {
    fn frame_rank(&self) -> usize {
        2
    }

    fn encoder(&self) -> Option<EncoderPart> {
        Some(EncoderPart::Text)
    }

    fn has_text_encoder(&self) -> bool {
        true
    }

    fn check(&self, f: &Feature) -> std::result::Result<(), (&'static str, String)> {
        if f.shape[0] > 512 {
            return Err((
                "shape",
                format!(
                    "[tokens, width]: at most 512 tokens per instruction, got {}",
                    f.shape[0]
                ),
            ));
        }
        Ok(())
    }

    fn storage(&self) -> Storage {
        Storage::Instructions
    }

    fn normaliser_channels(&self, _f: &Feature) -> Option<Vec<usize>> {
        None
    }

    fn training_frames(
        &self,
        f: &Feature,
        src: &FrameSource<'_>,
    ) -> Result<(FeatureFrames, Option<ChannelNormalizer>)> {
        Ok((language_frames(src.buf, f, src.language)?, None))
    }

    /// Instructions are embedded by the policy's text encoder from the request's prompt
    /// (`Policy::preprocess`), never sent as a frame.
    fn preprocess(
        &self,
        f: &Feature,
        _raw: &[f32],
        _frame_shape: &[usize],
        _norm: Option<&ChannelNormalizer>,
        _cfg: &Config,
    ) -> Result<Vec<f32>> {
        Err(Error::Language {
            name: f.name.clone(),
            reason: "an instruction is embedded from the request's prompt, not sent as a frame"
                .into(),
        })
    }
}
