//! Depth cameras to point clouds, DP3's capture pipeline: a depth image (float metres or integer
//! millimetres) and the camera's pinhole intrinsics become a cloud by back-projection, an
//! optional camera-to-base transform puts it in the robot's frame, the workspace crop keeps the
//! points inside a box, and farthest-point sampling reduces it to the policy's context size.
//! The same [`DepthCamera::cloud`] runs when a dataset is loaded, in `predict`, and in the
//! server, so a policy sees at serving time exactly the clouds it was trained on.

use serde::{Deserialize, Serialize};

use super::pointcloud::{crop, farthest_point_indices, gather};

/// Unit of a depth image's values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum DepthUnit {
    /// Float metres (simulators, `mujoco.Renderer`).
    #[serde(rename = "m")]
    Metres,
    /// Integer millimetres (most RGB-D cameras' `uint16` images).
    #[serde(rename = "mm")]
    Millimetres,
}

impl DepthUnit {
    /// The unit's name in configs (`m`, `mm`).
    pub fn as_str(self) -> &'static str {
        match self {
            DepthUnit::Metres => "m",
            DepthUnit::Millimetres => "mm",
        }
    }

    /// Metres per stored unit.
    pub fn metres_per_unit(self) -> f64 {
        match self {
            DepthUnit::Metres => 1.0,
            DepthUnit::Millimetres => 1e-3,
        }
    }
}

/// A pinhole depth camera (`features.<name>.camera`): the image size, the intrinsics in pixels
/// (Open3D's convention: pixel column `u`, row `v`, top row first; a pixel of depth `d` is the
/// point `((u - cx) d / fx, (v - cy) d / fy, d)` in the camera frame), the depth unit, and the
/// camera-to-base transform.
///
/// ```toml
/// [features.point_cloud.camera]
/// width = 640
/// height = 480
/// fx = 605.0
/// fy = 605.0
/// cx = 319.5
/// cy = 239.5
/// depth_unit = "mm"
/// extrinsic = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
/// points = 512
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DepthCamera {
    /// Image width in pixels.
    pub width: usize,
    /// Image height in pixels.
    pub height: usize,
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Unit of the depth values.
    pub depth_unit: DepthUnit,
    /// Camera-to-base transform, a row-major 4 x 4 rigid transform (`[R t; 0 0 0 1]`, `R`
    /// orthonormal); identity when absent (the cloud stays in the camera frame).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub extrinsic: Option<[[f64; 4]; 4]>,
    /// Readings farther than this many metres are dropped (a camera's range); none when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_depth: Option<f64>,
    /// Points the capture keeps per frame by farthest-point sampling on raw xyz, as DP3 stores
    /// its clouds (512 on MetaWorld); the encoder's own FPS then reduces them to its context
    /// size, as for a stored cloud. Default: the encoder's context size, in one FPS.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub points: Option<usize>,
    /// Back-project every `decimation`-th pixel of every `decimation`-th row only (a depth
    /// camera's decimation filter): `decimation^2` times fewer points into farthest-point
    /// sampling, whose time grows with them (`maniflow bench`); 1 (the default) keeps every pixel,
    /// as DP3 does.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub decimation: Option<usize>,
}

impl DepthCamera {
    /// Checks the camera; on error the field at fault and what was expected.
    pub fn check(&self) -> Result<(), (&'static str, String)> {
        if self.width == 0 || self.height == 0 {
            return Err((
                "width",
                format!("image size {} x {} has no pixel", self.width, self.height),
            ));
        }
        for (field, v) in [("fx", self.fx), ("fy", self.fy)] {
            if !(v.is_finite() && v > 0.0) {
                return Err((field, format!("a focal length must be > 0 pixels, got {v}")));
            }
        }
        for (field, v) in [("cx", self.cx), ("cy", self.cy)] {
            if !v.is_finite() {
                return Err((field, format!("must be finite, got {v}")));
            }
        }
        if self.points == Some(0) {
            return Err(("points", "must be positive".into()));
        }
        if self.decimation == Some(0) {
            return Err((
                "decimation",
                "must be positive (1 keeps every pixel)".into(),
            ));
        }
        if let Some(d) = self.max_depth {
            if !(d.is_finite() && d > 0.0) {
                return Err(("max_depth", format!("must be > 0 metres, got {d}")));
            }
        }
        if let Some(m) = &self.extrinsic {
            if m.iter().flatten().any(|v| !v.is_finite()) {
                return Err(("extrinsic", "has a non-finite entry".into()));
            }
            if m[3] != [0.0, 0.0, 0.0, 1.0] {
                return Err((
                    "extrinsic",
                    format!("last row must be [0, 0, 0, 1], got {:?}", m[3]),
                ));
            }
            // Orthonormal rows: a rotation, or a rotation with an axis swap (observation
            // frames such as the built-in sim's (x, z, y) of a y-up world are left-handed).
            for i in 0..3 {
                for j in 0..3 {
                    let dot: f64 = (0..3).map(|k| m[i][k] * m[j][k]).sum();
                    let want = if i == j { 1.0 } else { 0.0 };
                    if (dot - want).abs() > 1e-4 {
                        return Err((
                            "extrinsic",
                            format!(
                                "the 3 x 3 part must be orthonormal (a rigid transform): row \
                                 {i} . row {j} = {dot:.6}, expected {want}"
                            ),
                        ));
                    }
                }
            }
        }
        Ok(())
    }

    /// Pixels of one image.
    pub fn pixels(&self) -> usize {
        self.width * self.height
    }

    /// Back-projects one depth image `[height, width]` (row-major, top row first, in
    /// `depth_unit`; every `decimation`-th pixel) into the base frame: `[n, 3]` xyz, or `[n, 6]`
    /// xyz + rgb (0-255) when
    /// `rgb` `[height, width, 3]` is given. Pixels without a reading (depth 0, or beyond
    /// `max_depth`) are dropped, as Open3D does; a NaN, infinite or negative depth is an error
    /// naming the pixel.
    pub fn back_project(&self, depth: &[f32], rgb: Option<&[u8]>) -> Result<Vec<f32>, String> {
        let (w, h) = (self.width, self.height);
        if depth.len() != w * h {
            return Err(format!(
                "depth image has {} values, the camera is {w} x {h} ({} pixels)",
                depth.len(),
                w * h
            ));
        }
        if let Some(c) = rgb {
            if c.len() != 3 * w * h {
                return Err(format!(
                    "colour image has {} values, expected {h} x {w} x 3",
                    c.len()
                ));
            }
        }
        let scale = self.depth_unit.metres_per_unit();
        let max = self.max_depth.unwrap_or(f64::INFINITY);
        let ident = [
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let m = self.extrinsic.unwrap_or(ident);
        let channels = if rgb.is_some() { 6 } else { 3 };
        let step = self.decimation.unwrap_or(1).max(1);
        let mut out = Vec::with_capacity(depth.len() / (step * step) * channels);
        for v in (0..h).step_by(step) {
            let ry = (v as f64 - self.cy) / self.fy;
            for u in (0..w).step_by(step) {
                let i = v * w + u;
                let raw = depth[i];
                if !raw.is_finite() || raw < 0.0 {
                    return Err(format!(
                        "depth {raw} at pixel (row {v}, column {u}): depth must be finite and >= 0 \
                         (0 = no reading)"
                    ));
                }
                let d = raw as f64 * scale;
                if d == 0.0 || d > max {
                    continue;
                }
                let p = [(u as f64 - self.cx) / self.fx * d, ry * d, d];
                for row in &m[..3] {
                    out.push((row[0] * p[0] + row[1] * p[1] + row[2] * p[2] + row[3]) as f32);
                }
                if let Some(c) = rgb {
                    out.extend(c[3 * i..3 * i + 3].iter().map(|&x| x as f32));
                }
            }
        }
        Ok(out)
    }

    /// DP3's pipeline on one frame: [`cropped`](Self::cropped), then farthest-point sampling
    /// on raw xyz to `points` (starting at the first point; a cloud with fewer points repeats
    /// them). Returns `[points, 3 or 6]`.
    pub fn cloud(
        &self,
        depth: &[f32],
        rgb: Option<&[u8]>,
        crop_box: Option<([f32; 3], [f32; 3])>,
        points: usize,
    ) -> Result<Vec<f32>, String> {
        let channels = if rgb.is_some() { 6 } else { 3 };
        let kept = self.cropped(depth, rgb, crop_box)?;
        let idx = farthest_point_indices(&kept, channels, points);
        Ok(gather(&kept, channels, &idx))
    }

    /// [`back_project`](Self::back_project) and the crop box `[lo, hi]` on xyz (inclusive;
    /// none keeps every point): the cloud before sampling, `[n, 3 or 6]`. A frame without a
    /// reading, or a crop that leaves no point, is an error, not a cloud of nothing.
    pub fn cropped(
        &self,
        depth: &[f32],
        rgb: Option<&[u8]>,
        crop_box: Option<([f32; 3], [f32; 3])>,
    ) -> Result<Vec<f32>, String> {
        let channels = if rgb.is_some() { 6 } else { 3 };
        let all = self.back_project(depth, rgb)?;
        if all.is_empty() {
            return Err(
                "the depth image has no reading (every pixel is 0 or beyond max_depth)".into(),
            );
        }
        let kept = match crop_box {
            Some((lo, hi)) => {
                let kept = crop(&all, channels, lo, hi);
                if kept.is_empty() {
                    return Err(format!(
                        "no point of the {} back-projected is inside the crop box {lo:?} .. {hi:?} \
                         (encoder.crop_min / crop_max)",
                        all.len() / channels
                    ));
                }
                kept
            }
            None => all,
        };
        Ok(kept)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera() -> DepthCamera {
        DepthCamera {
            width: 4,
            height: 3,
            fx: 2.0,
            fy: 4.0,
            cx: 1.5,
            cy: 1.0,
            depth_unit: DepthUnit::Millimetres,
            extrinsic: None,
            max_depth: None,
            points: None,
            decimation: None,
        }
    }

    #[test]
    fn a_pixel_back_projects_by_hand() {
        // Pixel (row 2, column 3) at 500 mm: x = (3 - 1.5) * 0.5 / 2 = 0.375,
        // y = (2 - 1) * 0.5 / 4 = 0.125, z = 0.5; every other pixel has no reading.
        let mut depth = vec![0.0; 12];
        depth[2 * 4 + 3] = 500.0;
        let cloud = camera().back_project(&depth, None).unwrap();
        assert_eq!(cloud, vec![0.375, 0.125, 0.5]);
    }

    #[test]
    fn the_extrinsic_moves_the_cloud_into_the_base_frame() {
        // A rotation of 90 degrees about z and a shift: camera (x, y, z) -> (-y + 1, x, z + 2).
        let mut cam = camera();
        cam.depth_unit = DepthUnit::Metres;
        cam.extrinsic = Some([
            [0.0, -1.0, 0.0, 1.0],
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 2.0],
            [0.0, 0.0, 0.0, 1.0],
        ]);
        let mut depth = vec![0.0; 12];
        depth[2 * 4 + 3] = 0.5;
        let rgb: Vec<u8> = (0..36).collect();
        let cloud = cam.back_project(&depth, Some(&rgb)).unwrap();
        assert_eq!(cloud, vec![0.875, 0.375, 2.5, 33.0, 34.0, 35.0]);
    }

    #[test]
    fn bad_depth_and_bad_cameras_are_named() {
        let mut depth = vec![1.0; 12];
        depth[5] = f32::NAN;
        let e = camera().back_project(&depth, None).unwrap_err();
        assert!(e.contains("row 1, column 1"), "{e}");
        let e = camera().back_project(&[1.0; 5], None).unwrap_err();
        assert!(e.contains("4 x 3"), "{e}");
        let mut cam = camera();
        cam.fx = 0.0;
        assert_eq!(cam.check().unwrap_err().0, "fx");
        cam.fx = 2.0;
        cam.extrinsic = Some([
            [2.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0; 4],
        ]);
        assert_eq!(cam.check().unwrap_err().0, "extrinsic");
        assert!(camera().check().is_ok());
    }

    #[test]
    fn cloud_crops_and_samples_to_the_context_size() {
        let mut cam = camera();
        cam.depth_unit = DepthUnit::Metres;
        let depth = vec![1.0; 12];
        let cloud = cam.cloud(&depth, None, None, 5).unwrap();
        assert_eq!(cloud.len(), 15);
        // The first point is pixel (0, 0): ((0 - 1.5) / 2, (0 - 1) / 4, 1).
        assert_eq!(&cloud[..3], &[-0.75, -0.25, 1.0]);
        // x > 0 keeps the two right columns only (6 pixels); all 6 fit in 8 with repeats.
        let cloud = cam
            .cloud(&depth, None, Some(([0.0, -9.0, -9.0], [9.0; 3])), 8)
            .unwrap();
        assert!(cloud.chunks(3).all(|p| p[0] > 0.0));
        let e = cam
            .cloud(&depth, None, Some(([5.0; 3], [9.0; 3])), 8)
            .unwrap_err();
        assert!(e.contains("crop box"), "{e}");
        let e = cam.cloud(&[0.0; 12], None, None, 8).unwrap_err();
        assert!(e.contains("no reading"), "{e}");
    }
}
