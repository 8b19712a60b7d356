//! Point clouds, `[points, 3 or 6]` xyz (+ rgb): cropped to the workspace box, normalised per
//! channel, reduced by farthest-point sampling to `encoder.fps_points()`, then the PointNet.
//!
//! With a depth camera (`features.<name>.camera`) the dataset array and requests hold depth
//! images `[height, width]` instead: each frame becomes a cloud of `fps_points` points by
//! [`DepthCamera::cloud`] (back-projection, crop, FPS on raw xyz: what DP3 stores), in training
//! and at serving alike, and then takes the path above.

use super::frames::FeatureFrames;
use super::kind::{fitted, FrameSource, Kind};
use super::{Feature, FeatureSettings};
use crate::data::depth_camera::DepthCamera;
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

    fn takes_camera(&self) -> bool {
        true
    }

    fn check(&self, f: &Feature) -> std::result::Result<(), (&'static str, String)> {
        if f.camera.is_some() && f.channels() != 3 {
            return Err((
                "shape",
                format!(
                    "a cloud from a depth camera has 3 channels (xyz), got {}",
                    f.channels()
                ),
            ));
        }
        match f.channels() {
            3 | 6 => Ok(()),
            c => Err((
                "shape",
                format!("point channels must be 3 (xyz) or 6 (xyz+rgb), got {c}"),
            )),
        }
    }

    /// A cloud of exactly the points FPS keeps (a depth image with a camera).
    fn example_frame(&self, f: &Feature, s: &FeatureSettings<'_>) -> Vec<usize> {
        match &f.camera {
            Some(cam) => vec![cam.height, cam.width],
            None => vec![s.points.fps_points, f.channels()],
        }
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
    /// With a camera, requests send its depth images `[height, width]`.
    fn request_feature(&self, f: &Feature, norm: Option<&ChannelNormalizer>) -> Feature {
        let mut out = f.clone();
        if let Some(cam) = &f.camera {
            out.shape = vec![cam.height, cam.width];
            return out;
        }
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
        let from_depth;
        let pc = match &f.camera {
            Some(cam) => {
                from_depth = clouds_from_depth(f, cam, src)?;
                &from_depth
            }
            None => src.buf.get(&f.key)?,
        };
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
        let cloud;
        let (raw, c_in) = match &f.camera {
            Some(cam) => {
                cloud = cam
                    .cloud(raw, None, s.points.crop, cam.points.unwrap_or(k))
                    .map_err(|reason| Error::Shape {
                        name: f.name.clone(),
                        expected: format!("a depth image that gives a cloud: {reason}"),
                        got: frame_shape.to_vec(),
                    })?;
                (&cloud[..], 3)
            }
            None => (raw, frame_shape[1]),
        };
        Ok(preprocess_points(
            raw,
            c_in,
            f.channels(),
            k,
            s.points.crop,
            fitted(f, norm)?,
        ))
    }
}

/// The clouds `[T, fps_points, 3]` of a dataset's depth images `[T, height, width]` (the
/// feature's array) through `cam`: what the point-cloud path reads instead of a stored cloud.
fn clouds_from_depth(
    f: &Feature,
    cam: &DepthCamera,
    src: &FrameSource<'_>,
) -> Result<crate::data::ArrayF32> {
    let path = src.buf.path.join("data").join(&f.key);
    let depth = src.buf.get(&f.key)?;
    if depth.shape.len() != 3 || depth.shape[1..] != [cam.height, cam.width] {
        return Err(Error::Dataset {
            path,
            reason: format!(
                "shape {:?}: feature `{}` has a depth camera of {} x {} pixels and expects \
                 depth images [T, {}, {}]",
                depth.shape, f.name, cam.width, cam.height, cam.height, cam.width
            ),
        });
    }
    let k = cam.points.unwrap_or(src.settings.points.fps_points);
    let crop = src.settings.points.crop;
    let t = depth.shape[0];
    let frames: Vec<Result<Vec<f32>>> = {
        use rayon::prelude::*;
        (0..t)
            .into_par_iter()
            .map(|i| {
                cam.cloud(depth.frame(i), None, crop, k)
                    .map_err(|reason| Error::Dataset {
                        path: path.clone(),
                        reason: format!("frame {i}: {reason}"),
                    })
            })
            .collect()
    };
    let mut data = Vec::with_capacity(t * k * 3);
    for frame in frames {
        data.extend(frame?);
    }
    Ok(crate::data::ArrayF32 {
        shape: vec![t, k, 3],
        data,
        stored_dtype: "float32 (from depth)".into(),
    })
}
