//! Point clouds, `[points, 3 or 6]` xyz (+ rgb): cropped to the workspace box, normalised per
//! channel, reduced by farthest-point sampling to `encoder.fps_points()`, then the PointNet.

use super::frames::FeatureFrames;
use super::kind::{fitted, FrameSource, Kind};
use super::{Feature, FeatureSettings};
use crate::data::pointcloud::preprocess_points;
use crate::data::ChannelNormalizer;
use crate::error::{Error, Result};

/// The `point_cloud` kind.
pub struct PointCloud;

impl Kind for PointCloud {
    fn frame_rank(&self) -> usize {
        2
    }

    fn any_length(&self) -> bool {
        true
    }

    fn check(&self, f: &Feature) -> std::result::Result<(), (&'static str, String)> {
        match f.channels() {
            3 | 6 => Ok(()),
            c => Err((
                "shape",
                format!("point channels must be 3 (xyz) or 6 (xyz+rgb), got {c}"),
            )),
        }
    }

    /// A cloud of exactly the points FPS keeps.
    fn example_frame(&self, f: &Feature, s: &FeatureSettings<'_>) -> Vec<usize> {
        vec![s.points.fps_points, f.channels()]
    }

    /// `[fps_points, channels]` after FPS.
    fn input_len(&self, f: &Feature, s: &FeatureSettings<'_>) -> usize {
        s.points.fps_points * f.channels()
    }

    /// The model may read xyz of a 6-channel cloud: the normaliser keeps the stored channels.
    fn normaliser_channels(&self, f: &Feature) -> Option<Vec<usize>> {
        Some(vec![f.channels(), 6])
    }

    /// Requests send the channel count of the training data (the normaliser's), which may
    /// exceed the model's.
    fn request_feature(&self, f: &Feature, norm: Option<&ChannelNormalizer>) -> Feature {
        let mut out = f.clone();
        if let (Some(n), Some(c)) = (norm, out.shape.last_mut()) {
            *c = n.channels();
        }
        out
    }

    fn training_frames(
        &self,
        f: &Feature,
        src: &FrameSource<'_>,
    ) -> Result<(FeatureFrames, Option<ChannelNormalizer>)> {
        let path = src.buf.path.join("data").join(&f.key);
        let bad = |reason: String| Error::Dataset {
            path: path.clone(),
            reason,
        };
        let pc = src.buf.get(&f.key)?;
        let c_in = *pc.shape.last().unwrap_or(&0);
        if pc.shape.len() == 3 && pc.shape[1] == 0 {
            return Err(bad(format!(
                "shape {:?}: the clouds have 0 points",
                pc.shape
            )));
        }
        let channels = f.channels();
        if pc.shape.len() != 3 || c_in < channels || (c_in != 3 && c_in != 6) {
            return Err(bad(format!(
                "shape {:?}: feature `{}` expects [T, N, 3] or [T, N, 6] with at least \
                 {channels} channels",
                pc.shape, f.name
            )));
        }
        if f.shape[0] != 0 && pc.shape[1] != f.shape[0] {
            return Err(bad(format!(
                "shape {:?}: feature `{}` declares {} points per frame",
                pc.shape, f.name, f.shape[0]
            )));
        }
        let norm = ChannelNormalizer::fit(&pc.data, c_in, src.settings.normalizer);
        norm.check_fitted().map_err(&bad)?;
        let k = src.settings.points.fps_points;
        let mut points = Vec::with_capacity(pc.shape[0] * k * channels);
        for t in 0..pc.shape[0] {
            points.extend(preprocess_points(
                pc.frame(t),
                c_in,
                channels,
                k,
                src.settings.points.crop,
                &norm,
            ));
        }
        Ok((
            FeatureFrames::values(f.kind, k * channels, points),
            Some(norm),
        ))
    }

    fn preprocess(
        &self,
        f: &Feature,
        raw: &[f32],
        frame_shape: &[usize],
        norm: Option<&ChannelNormalizer>,
        s: &FeatureSettings<'_>,
    ) -> Result<Vec<f32>> {
        let k = s.points.fps_points;
        Ok(preprocess_points(
            raw,
            frame_shape[1],
            f.channels(),
            k,
            s.points.crop,
            fitted(f, norm)?,
        ))
    }
}
