//! A ray-cast depth camera: one ray per pixel against the scene's colliders gives points on the
//! visible surfaces; depth noise, workspace crop and farthest point sampling follow, as in the
//! DP3 point-cloud pipeline. The same rays also give the camera's depth image, which maniflow's
//! [`DepthCamera`] (see [`Camera::depth_camera`]) turns back into the same cloud.

use rand::Rng;
use rand_distr::{Distribution, Normal};
use rapier3d::prelude::*;

use maniflow::data::depth_camera::{DepthCamera, DepthUnit};
use maniflow::data::pointcloud::{farthest_point_indices, gather};

use maniflow::features::keys;
use maniflow::rollout::EnvObs;
use maniflow::weights::HostTensor;

use crate::scene::{rgb, Scene};
use crate::{DepthView, ObsOptions};

/// Camera placement and sensor model (world frame, y up).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraConfig {
    /// Camera position.
    pub eye: [f32; 3],
    /// Point the camera looks at.
    pub look_at: [f32; 3],
    /// Vertical field of view in degrees.
    pub fov_deg: f32,
    /// Image width and height in pixels (rays).
    pub resolution: usize,
    /// Standard deviation of the depth noise along each ray (m).
    pub depth_noise: f32,
    /// Crop box minimum in observation coordinates (x, y, z up).
    pub crop_min: [f32; 3],
    /// Crop box maximum.
    pub crop_max: [f32; 3],
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self {
            eye: [0.0, 0.75, -0.55],
            look_at: [0.0, 0.0, 0.0],
            fov_deg: 52.0,
            resolution: 72,
            depth_noise: 0.002,
            // The table top (z = 0) is cropped away, as MetaWorld's crop removes the table.
            crop_min: [-0.45, -0.45, 0.008],
            crop_max: [0.45, 0.45, 0.3],
        }
    }
}

/// A camera with precomputed ray directions.
#[derive(Debug, Clone)]
pub struct Camera {
    cfg: CameraConfig,
    dirs: Vec<Vector>,
}

impl Camera {
    /// Builds the ray bundle of `cfg`.
    pub fn new(cfg: CameraConfig) -> Self {
        let (_, forward, right, up) = camera_frame(&cfg);
        let half = (cfg.fov_deg.to_radians() / 2.0).tan();
        let n = cfg.resolution;
        let mut dirs = Vec::with_capacity(n * n);
        for row in 0..n {
            for col in 0..n {
                let u = ((col as f32 + 0.5) / n as f32 * 2.0 - 1.0) * half;
                let v = (1.0 - (row as f32 + 0.5) / n as f32 * 2.0) * half;
                dirs.push((forward + right * u + up * v).normalize());
            }
        }
        Self { cfg, dirs }
    }

    /// The observation of `scene`: its point cloud (or its RGB image, with
    /// `opts.image_size`) and the end-effector position.
    pub(crate) fn observe<R: Rng>(&self, scene: &Scene, rng: &mut R, opts: ObsOptions) -> EnvObs {
        let n = self.cfg.resolution;
        let mut features = Vec::new();
        match (opts.image_size, opts.depth) {
            (Some(size), _) => features.push((
                keys::IMAGE.to_string(),
                HostTensor::new(vec![size, size, 3], self.render_rgb(&scene.world, size)),
            )),
            (None, DepthView::AsCloud) => {
                let hits = self.cast(&scene.world, rng);
                features.push((
                    keys::POINT_CLOUD.to_string(),
                    HostTensor::new(vec![n, n], self.depth_image(&hits)),
                ));
            }
            (None, depth) => {
                let hits = self.cast(&scene.world, rng);
                let cloud = self.cloud_of(&scene.world, &hits, opts.n_points, opts.rgb);
                features.push((
                    keys::POINT_CLOUD.to_string(),
                    HostTensor::new(vec![opts.n_points, opts.point_channels()], cloud),
                ));
                if depth == DepthView::Beside {
                    features.push((
                        crate::DEPTH.to_string(),
                        HostTensor::new(vec![n, n], self.depth_image(&hits)),
                    ));
                }
            }
        }
        features.push((
            keys::AGENT_POS.to_string(),
            HostTensor::new(vec![2], scene.ee_xy().to_vec()),
        ));
        EnvObs::from_features(features)
    }

    /// Side of the depth image in pixels (one ray per pixel).
    pub fn resolution(&self) -> usize {
        self.cfg.resolution
    }

    /// This camera as maniflow's [`DepthCamera`]: the pinhole intrinsics of its ray bundle
    /// (pixel centres at `(col + 0.5, row + 0.5)`), depth in metres along the optical axis,
    /// and the transform from the camera frame (x right, y down, z forward) to observation
    /// coordinates (x, z up, y: the world's x, z, y), so that back-projecting
    /// [`depth_image`](Self::depth_image) gives the points of [`capture`](Self::capture)
    /// before the crop. `points`: the cloud size the capture samples to.
    pub fn depth_camera(&self, points: usize) -> DepthCamera {
        let c = self.cfg;
        let n = c.resolution;
        let (_, forward, right, up) = self.frame();
        // The rays are built in f32 with `half = tan(fov / 2)`: the same value here.
        let half = (c.fov_deg.to_radians() / 2.0).tan() as f64;
        let f = n as f64 / (2.0 * half);
        let cols = [right, -up, forward];
        // Observation coordinates are the world's (x, z, y).
        let world_rows = [0usize, 2, 1];
        let mut m = [[0.0f64; 4]; 4];
        for (i, &w) in world_rows.iter().enumerate() {
            for (j, col) in cols.iter().enumerate() {
                m[i][j] = col[w] as f64;
            }
            m[i][3] = c.eye[w] as f64;
        }
        m[3][3] = 1.0;
        DepthCamera {
            width: n,
            height: n,
            fx: f,
            fy: f,
            cx: n as f64 / 2.0 - 0.5,
            cy: n as f64 / 2.0 - 0.5,
            depth_unit: DepthUnit::Metres,
            extrinsic: Some(m),
            max_depth: None,
            points: Some(points),
            decimation: None,
        }
    }

    /// The camera's position and its forward, right and up unit vectors.
    fn frame(&self) -> (Vector, Vector, Vector, Vector) {
        camera_frame(&self.cfg)
    }

    /// One ray per pixel: the collider hit and the distance along the ray with the sensor's
    /// depth noise, `None` where nothing is hit within 4 m.
    fn cast<R: Rng>(
        &self,
        world: &PhysicsWorld,
        rng: &mut R,
    ) -> Vec<Option<(ColliderHandle, f32)>> {
        let eye = Vector::new(self.cfg.eye[0], self.cfg.eye[1], self.cfg.eye[2]);
        let noise = Normal::new(0.0f32, self.cfg.depth_noise.max(1e-9)).expect("valid noise");
        self.dirs
            .iter()
            .map(|dir| {
                let ray = Ray::new(eye, *dir);
                world
                    .cast_ray(&ray, 4.0, true, QueryFilter::default())
                    .map(|(handle, toi)| (handle, toi + noise.sample(rng)))
            })
            .collect()
    }

    /// The depth image `[resolution, resolution]` of `hits` (row-major, top row first): metres
    /// along the optical axis, 0 where nothing is hit.
    fn depth_image(&self, hits: &[Option<(ColliderHandle, f32)>]) -> Vec<f32> {
        let (_, forward, _, _) = self.frame();
        hits.iter()
            .zip(&self.dirs)
            .map(|(hit, dir)| hit.map_or(0.0, |(_, toi)| (toi * dir.dot(forward)).max(0.0)))
            .collect()
    }

    /// Renders an `n x n` RGB image of `world` (values 0-255, `[n, n, 3]` row-major, top row
    /// first): one ray per pixel centre, each collider in its colour with Lambert shading from
    /// a fixed light, a grey-blue background where nothing is hit.
    pub fn render_rgb(&self, world: &PhysicsWorld, n: usize) -> Vec<f32> {
        let c = self.cfg;
        let (eye, forward, right, up) = camera_frame(&c);
        let half = (c.fov_deg.to_radians() / 2.0).tan();
        let light = Vector::new(0.3, 1.0, -0.4).normalize();
        let mut px = Vec::with_capacity(n * n * 3);
        for row in 0..n {
            for col in 0..n {
                let u = ((col as f32 + 0.5) / n as f32 * 2.0 - 1.0) * half;
                let v = (1.0 - (row as f32 + 0.5) / n as f32 * 2.0) * half;
                let ray = Ray::new(eye, (forward + right * u + up * v).normalize());
                let colour =
                    match world.cast_ray_and_get_normal(&ray, 4.0, true, QueryFilter::default()) {
                        Some((handle, hit)) => {
                            let shade = 0.35 + 0.65 * hit.normal.dot(light).max(0.0);
                            rgb(world.colliders[handle].user_data).map(|x| x * shade)
                        }
                        None => [0.55, 0.6, 0.7],
                    };
                px.extend(colour.map(|x| (x * 255.0).round().clamp(0.0, 255.0)));
            }
        }
        px
    }

    /// Renders the visible surface points of `world`: `[n_points, 3 or 6]` in observation
    /// coordinates, reduced by farthest point sampling (cycling if fewer points survive the crop).
    pub fn capture<R: Rng>(
        &self,
        world: &PhysicsWorld,
        rng: &mut R,
        n_points: usize,
        with_rgb: bool,
    ) -> Vec<f32> {
        let hits = self.cast(world, rng);
        self.cloud_of(world, &hits, n_points, with_rgb)
    }

    /// The cropped, sampled cloud of `hits` (see [`capture`](Self::capture)).
    fn cloud_of(
        &self,
        world: &PhysicsWorld,
        hits: &[Option<(ColliderHandle, f32)>],
        n_points: usize,
        with_rgb: bool,
    ) -> Vec<f32> {
        let c = self.cfg;
        let eye = Vector::new(c.eye[0], c.eye[1], c.eye[2]);
        let channels = if with_rgb { 6 } else { 3 };
        let mut pts: Vec<f32> = Vec::new();
        for (hit, dir) in hits.iter().zip(&self.dirs) {
            if let Some((handle, toi)) = *hit {
                let p = Ray::new(eye, *dir).point_at(toi);
                let obs = [p.x, p.z, p.y];
                if (0..3).all(|i| obs[i] >= c.crop_min[i] && obs[i] <= c.crop_max[i]) {
                    pts.extend(obs);
                    if with_rgb {
                        pts.extend(rgb(world.colliders[handle].user_data));
                    }
                }
            }
        }
        if pts.is_empty() {
            // Nothing above the table: report points at the origin rather than no tokens.
            return vec![0.0; n_points * channels];
        }
        let idx = farthest_point_indices(&pts, channels, n_points);
        gather(&pts, channels, &idx)
    }
}

/// The position and the forward, right and up unit vectors of a camera at `cfg.eye` looking at
/// `cfg.look_at` (world frame, y up).
fn camera_frame(cfg: &CameraConfig) -> (Vector, Vector, Vector, Vector) {
    let eye = Vector::new(cfg.eye[0], cfg.eye[1], cfg.eye[2]);
    let forward = (Vector::new(cfg.look_at[0], cfg.look_at[1], cfg.look_at[2]) - eye).normalize();
    let right = forward.cross(Vector::new(0.0, 1.0, 0.0)).normalize();
    let up = right.cross(forward);
    (eye, forward, right, up)
}
