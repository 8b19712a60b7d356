//! A ray-cast depth camera: one ray per pixel against the scene's colliders gives points on the
//! visible surfaces; depth noise, workspace crop and farthest point sampling follow, as in the
//! DP3 point-cloud pipeline.

use rand::Rng;
use rand_distr::{Distribution, Normal};
use rapier3d::prelude::*;

use maniflow::data::pointcloud::{farthest_point_indices, gather};

use maniflow::features::keys;
use maniflow::rollout::EnvObs;
use maniflow::weights::HostTensor;

use crate::scene::{rgb, Scene};
use crate::ObsOptions;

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
        let eye = Vector::new(cfg.eye[0], cfg.eye[1], cfg.eye[2]);
        let forward =
            (Vector::new(cfg.look_at[0], cfg.look_at[1], cfg.look_at[2]) - eye).normalize();
        let right = forward.cross(Vector::new(0.0, 1.0, 0.0)).normalize();
        let up = right.cross(forward);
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
        let visual = match opts.image_size {
            Some(n) => (
                keys::IMAGE,
                HostTensor::new(vec![n, n, 3], self.render_rgb(&scene.world, n)),
            ),
            None => (
                keys::POINT_CLOUD,
                HostTensor::new(
                    vec![opts.n_points, opts.point_channels()],
                    self.capture(&scene.world, rng, opts.n_points, opts.rgb),
                ),
            ),
        };
        EnvObs::from_features([
            visual,
            (
                keys::AGENT_POS,
                HostTensor::new(vec![2], scene.ee_xy().to_vec()),
            ),
        ])
    }

    /// Renders an `n x n` RGB image of `world` (values 0-255, `[n, n, 3]` row-major, top row
    /// first): one ray per pixel centre, each collider in its colour with Lambert shading from
    /// a fixed light, a grey-blue background where nothing is hit.
    pub fn render_rgb(&self, world: &PhysicsWorld, n: usize) -> Vec<f32> {
        let c = self.cfg;
        let eye = Vector::new(c.eye[0], c.eye[1], c.eye[2]);
        let forward = (Vector::new(c.look_at[0], c.look_at[1], c.look_at[2]) - eye).normalize();
        let right = forward.cross(Vector::new(0.0, 1.0, 0.0)).normalize();
        let up = right.cross(forward);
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
        let c = self.cfg;
        let eye = Vector::new(c.eye[0], c.eye[1], c.eye[2]);
        let noise = Normal::new(0.0f32, c.depth_noise.max(1e-9)).expect("valid noise");
        let channels = if with_rgb { 6 } else { 3 };
        let mut pts: Vec<f32> = Vec::new();
        for dir in &self.dirs {
            let ray = Ray::new(eye, *dir);
            if let Some((handle, toi)) = world.cast_ray(&ray, 4.0, true, QueryFilter::default()) {
                let p = ray.point_at(toi + noise.sample(rng));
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
