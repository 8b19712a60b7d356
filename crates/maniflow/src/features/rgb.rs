//! Camera images, `[height, width, 3]` uint8 RGB: kept as uint8 until a batch is built, scaled
//! by a fixed 1/255 (no fitted normaliser), augmented while training (random crop, rotation,
//! colour jitter; centre crop at inference), then the ResNet-18 image encoder.

use super::frames::FeatureFrames;
use super::kind::{BatchContext, FrameSource, Kind, Storage};
use super::{Feature, FeatureSettings};
use crate::data::image::{augment_image, preprocess_image};
use crate::data::ChannelNormalizer;
use crate::error::{Error, Result};

/// The `rgb` kind.
pub struct Rgb;

impl Kind for Rgb {
    fn frame_rank(&self) -> usize {
        3
    }

    fn check(&self, f: &Feature) -> std::result::Result<(), (&'static str, String)> {
        if f.channels() == 3 {
            Ok(())
        } else {
            Err((
                "shape",
                format!("rgb frames are [height, width, 3], got {:?}", f.shape),
            ))
        }
    }

    fn storage(&self) -> Storage {
        Storage::Pixels
    }

    fn normaliser_channels(&self, _f: &Feature) -> Option<Vec<usize>> {
        None
    }

    fn training_frames(
        &self,
        f: &Feature,
        src: &FrameSource<'_>,
    ) -> Result<(FeatureFrames, Option<ChannelNormalizer>)> {
        let img = src.buf.get_u8(&f.key)?;
        if img.shape.len() != 4 || img.shape[1..] != f.shape[..] {
            return Err(Error::Dataset {
                path: src.buf.path.join("data").join(&f.key),
                reason: format!(
                    "shape {:?}: feature `{}` expects [T, {}, {}, 3] (uint8 RGB)",
                    img.shape, f.name, f.shape[0], f.shape[1]
                ),
            });
        }
        let frames = FeatureFrames {
            kind: f.kind,
            frame_len: 3 * f.shape[0] * f.shape[1],
            data: Vec::new(),
            pixels: img.data.clone(),
            image_hw: [f.shape[0], f.shape[1]],
            rows: Vec::new(),
        };
        Ok((frames, None))
    }

    fn batch_frame(
        &self,
        frames: &FeatureFrames,
        t: usize,
        ctx: &mut BatchContext<'_>,
        out: &mut Vec<f32>,
    ) {
        let [h, w] = frames.image_hw;
        let len = frames.frame_len;
        let px = &frames.pixels[t * len..(t + 1) * len];
        let ie = ctx.settings.image;
        out.extend(match ctx.augment.as_deref_mut() {
            Some(rng) if ie.augment => augment_image(px, h, w, ie, rng),
            _ => preprocess_image(px, h, w, ie),
        });
    }

    fn preprocess(
        &self,
        f: &Feature,
        raw: &[f32],
        _frame_shape: &[usize],
        _norm: Option<&ChannelNormalizer>,
        s: &FeatureSettings<'_>,
    ) -> Result<Vec<f32>> {
        Ok(preprocess_image(raw, f.shape[0], f.shape[1], s.image))
    }
}
