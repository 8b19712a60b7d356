//! # maniflow-sim
//!
//! Rust-native manipulation tasks for ManiFlow, simulated with the rapier3d physics engine and
//! observed like the real benchmarks: a ray-cast depth camera gives points on the visible
//! surfaces, with sensor noise, cropped to the workspace and reduced by farthest point sampling;
//! proprioception is the end-effector position; actions are end-effector position targets.
//!
//! Tasks (see [`TASKS`]):
//! - `push`: push a puck into a goal region with a spherical pusher;
//! - `avoid`: reach a goal behind an obstacle, passing it on either side. The scripted expert
//!   picks a side at random, so the demonstrations are bimodal and their average runs into the
//!   obstacle;
//! - `target`: reach the left or the right of two identical pads, as the episode's instruction
//!   says ([`maniflow::rollout::Env::instruction`]): only a language-conditioned policy can
//!   tell which.
//!
//! Every task is seeded and deterministic, and has a scripted expert
//! ([`SimEnv::expert_action`]) that solves at least 95% of seeded episodes.
//!
//! World frame: rapier's y axis is up; observations and actions use (x, y, z) with z up, i.e.
//! observation `(x, y, z)` = world `(x, z, y)`.

mod avoid;
mod camera;
mod expert_noise;
mod push;
mod scene;
mod target;

use maniflow::features::{keys, FeatureKind};
use maniflow::rollout::{Env, EnvFeature, EnvObs, EnvSpec, EnvStep};

pub use avoid::AvoidTask;
pub use camera::{Camera, CameraConfig};
pub use expert_noise::ActionNoise;
pub use push::PushTask;
pub use target::TargetTask;

/// The tasks this crate provides, with a one-line description each.
pub const TASKS: &[(&str, &str)] = &[
    (
        "push",
        "push a puck into the goal region with a spherical pusher",
    ),
    (
        "avoid",
        "reach the goal behind an obstacle, passing it on the left or the right (bimodal demos)",
    ),
    (
        "target",
        "reach the left or right target pad, as the instruction says (needs a language policy)",
    ),
];

/// Errors of this crate.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The task name is not one of [`TASKS`].
    #[error("unknown task `{name}` (known tasks: {known})")]
    UnknownTask {
        /// The name asked for.
        name: String,
        /// The known names.
        known: String,
    },
}

/// A simulated task: an [`Env`] with a scripted expert.
pub trait SimEnv: Env {
    /// The expert's action for the current state (it may use privileged state, e.g. the puck
    /// position); deterministic given the episode seed.
    fn expert_action(&mut self) -> Vec<f32>;
}

/// Name of the depth-image feature a task observes beside its cloud ([`DepthView::Beside`]).
pub const DEPTH: &str = "depth";

/// Where a task's depth image goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DepthView {
    /// No depth image.
    #[default]
    None,
    /// A feature [`DEPTH`] `[resolution, resolution]` (metres, 0 = no hit) beside the point
    /// cloud, from the same rays: demonstrations that train cloud and depth policies alike.
    Beside,
    /// The `point_cloud` feature carries the depth image `[resolution, resolution]` instead of
    /// the cloud: what a policy whose cloud comes from a depth camera reads.
    AsCloud,
}

/// Observation options shared by the tasks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObsOptions {
    /// Points per cloud after farthest point sampling.
    pub n_points: usize,
    /// Append RGB (0-1) to every point (6 channels instead of 3).
    pub rgb: bool,
    /// Observe an `n x n` RGB camera image (feature `image`) instead of the point cloud.
    pub image_size: Option<usize>,
    /// The camera's depth image (ignored with `image_size`).
    pub depth: DepthView,
}

impl ObsOptions {
    /// The spec of a task observed with these options (end-effector xy in and out).
    pub(crate) fn spec(&self, name: &str, max_steps: usize) -> EnvSpec {
        EnvSpec {
            name: name.to_string(),
            features: self.features(),
            action_dim: 2,
            max_steps,
            control_hz: Some(1.0 / scene::CONTROL_DT as f64),
        }
    }

    fn features(&self) -> Vec<EnvFeature> {
        let side = camera::CameraConfig::default().resolution;
        let cloud = || {
            EnvFeature::new(
                keys::POINT_CLOUD,
                FeatureKind::PointCloud,
                vec![self.n_points, self.point_channels()],
            )
        };
        let mut features = match (self.image_size, self.depth) {
            (Some(n), _) => vec![EnvFeature::new(
                keys::IMAGE,
                FeatureKind::Rgb,
                vec![n, n, 3],
            )],
            (None, DepthView::None) => vec![cloud()],
            (None, DepthView::Beside) => vec![
                cloud(),
                EnvFeature::new(DEPTH, FeatureKind::Depth, vec![side, side]),
            ],
            (None, DepthView::AsCloud) => vec![EnvFeature::new(
                keys::POINT_CLOUD,
                FeatureKind::PointCloud,
                vec![side, side],
            )],
        };
        features.push(EnvFeature::new(
            keys::AGENT_POS,
            FeatureKind::LowDim,
            vec![2],
        ));
        features
    }

    /// Channels per point: 3 (xyz) or 6 (xyz + rgb).
    pub fn point_channels(&self) -> usize {
        if self.rgb {
            6
        } else {
            3
        }
    }
}

impl Default for ObsOptions {
    fn default() -> Self {
        Self {
            n_points: 256,
            rgb: false,
            image_size: None,
            depth: DepthView::None,
        }
    }
}

/// The tasks' depth camera as maniflow's [`DepthCamera`](maniflow::data::depth_camera::DepthCamera)
/// (every task uses [`CameraConfig::default`]), with clouds sampled to `points`.
pub fn depth_camera(points: usize) -> maniflow::data::depth_camera::DepthCamera {
    Camera::new(CameraConfig::default()).depth_camera(points)
}

/// Builds the task called `name`.
pub fn make_env(name: &str, opts: ObsOptions) -> Result<Box<dyn SimEnv>, SimError> {
    match name {
        "push" => Ok(Box::new(PushTask::new(opts))),
        "avoid" => Ok(Box::new(AvoidTask::new(opts))),
        "target" => Ok(Box::new(TargetTask::new(opts))),
        other => Err(SimError::UnknownTask {
            name: other.to_string(),
            known: TASKS.iter().map(|t| t.0).collect::<Vec<_>>().join(", "),
        }),
    }
}

/// A recorded expert episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Demo {
    /// Observations, one per step (before the action).
    pub obs: Vec<EnvObs>,
    /// Expert actions.
    pub actions: Vec<Vec<f32>>,
    /// Whether the expert solved the episode.
    pub success: bool,
}

/// Runs the scripted expert for one episode, recording observations and actions until success,
/// failure or the length limit.
pub fn record_expert(env: &mut dyn SimEnv, seed: u64) -> Demo {
    record_noisy_expert(env, seed, ActionNoise::NONE)
}

/// [`record_expert`] with the expert's actions perturbed by `noise` (the perturbed action is
/// executed and recorded).
pub fn record_noisy_expert(env: &mut dyn SimEnv, seed: u64, noise: ActionNoise) -> Demo {
    let spec: EnvSpec = env.spec();
    let mut perturbation = noise.process(seed, spec.action_dim);
    let mut obs = env.reset(seed);
    let mut demo = Demo {
        obs: Vec::new(),
        actions: Vec::new(),
        success: false,
    };
    for _ in 0..spec.max_steps {
        let mut action = env.expert_action();
        perturbation.perturb(&mut action);
        let EnvStep {
            obs: next,
            success,
            failed,
        } = env.step(&action);
        demo.obs.push(obs);
        demo.actions.push(action);
        obs = next;
        if success {
            demo.success = true;
            break;
        }
        if failed {
            break;
        }
    }
    demo
}
