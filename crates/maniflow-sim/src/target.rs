//! `target`: two identical target pads lie left and right of the end effector, and the
//! instruction ("reach the left target" / "reach the right target") says which one to reach.
//! The observation cannot tell: both pads look the same and the episode's side is drawn at
//! random, so a policy without language succeeds at best half the time (its average of the two
//! modes reaches neither), and one that reads the instruction can always succeed. Touching the
//! other pad ends the episode as a failure.

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rapier3d::prelude::*;

use maniflow::rollout::{Env, EnvObs, EnvSpec, EnvStep};

use crate::camera::{Camera, CameraConfig};
use crate::scene::{action_target, dist2, step_towards, Scene, COLOR_OBJECT};
use crate::{ObsOptions, SimEnv};

/// Target pad centres (observation x, y): left, right.
pub const TARGETS: [[f32; 2]; 2] = [[-0.15, 0.12], [0.15, 0.12]];
/// Half extent of a square pad in the table plane.
pub const PAD_HALF: f32 = 0.04;
/// Pad height (a thin plate the end effector passes over).
const PAD_HEIGHT: f32 = 0.01;
/// Success (and failure, for the other pad) radius.
pub const TARGET_RADIUS: f32 = 0.03;
/// Episode length limit.
pub const MAX_STEPS: usize = 30;
/// Instructions, by side (left, right).
pub const INSTRUCTIONS: [&str; 2] = ["reach the left target", "reach the right target"];

/// The instructed-target task.
pub struct TargetTask {
    opts: ObsOptions,
    camera: Camera,
    scene: Scene,
    rng: StdRng,
    /// 0: left, 1: right.
    side: usize,
}

impl TargetTask {
    /// A task instance (call [`Env::reset`] before use).
    pub fn new(opts: ObsOptions) -> Self {
        Self {
            opts,
            camera: Camera::new(CameraConfig::default()),
            scene: Self::build([0.0, -0.2]),
            rng: StdRng::seed_from_u64(0),
            side: 0,
        }
    }

    fn build(ee: [f32; 2]) -> Scene {
        let mut scene = Scene::new(ee);
        for t in TARGETS {
            // Sensors: seen by the camera, never in the end effector's way.
            let body = scene
                .world
                .insert_body(RigidBodyBuilder::fixed().translation(Vector::new(
                    t[0],
                    PAD_HEIGHT / 2.0,
                    t[1],
                )));
            scene.world.insert_collider(
                ColliderBuilder::cuboid(PAD_HALF, PAD_HEIGHT / 2.0, PAD_HALF)
                    .sensor(true)
                    .user_data(COLOR_OBJECT),
                Some(body),
            );
        }
        scene.settle();
        scene
    }

    /// The side the instruction names in this episode (0 left, 1 right).
    pub fn side(&self) -> usize {
        self.side
    }

    fn observe(&mut self) -> EnvObs {
        self.camera.observe(&self.scene, &mut self.rng, self.opts)
    }
}

impl Env for TargetTask {
    fn spec(&self) -> EnvSpec {
        self.opts.spec("sim:target", MAX_STEPS)
    }

    fn reset(&mut self, seed: u64) -> EnvObs {
        self.rng = StdRng::seed_from_u64(seed);
        self.side = self.rng.random_range(0..2);
        let ee = [
            self.rng.random_range(-0.05..0.05),
            self.rng.random_range(-0.22..-0.16),
        ];
        self.scene = Self::build(ee);
        self.observe()
    }

    fn step(&mut self, action: &[f32]) -> EnvStep {
        self.scene.control_step(action_target(action));
        let ee = self.scene.ee_xy();
        let success = dist2(ee, TARGETS[self.side]) < TARGET_RADIUS;
        let failed = dist2(ee, TARGETS[1 - self.side]) < TARGET_RADIUS;
        EnvStep {
            obs: self.observe(),
            success,
            failed,
        }
    }

    fn instruction(&self) -> Option<String> {
        Some(INSTRUCTIONS[self.side].to_string())
    }
}

impl SimEnv for TargetTask {
    fn expert_action(&mut self) -> Vec<f32> {
        // Straight to the named pad, at most 4 cm per control step.
        step_towards(self.scene.ee_xy(), TARGETS[self.side], 0.04)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::record_expert;

    #[test]
    fn the_instruction_names_the_side_and_the_expert_follows_it() {
        let mut env = TargetTask::new(ObsOptions {
            n_points: 64,
            ..ObsOptions::default()
        });
        let mut sides = [0usize; 2];
        for seed in 0..20 {
            let demo = record_expert(&mut env, seed);
            assert!(demo.success, "seed {seed}");
            let side = env.side();
            sides[side] += 1;
            assert_eq!(env.instruction().unwrap(), INSTRUCTIONS[side]);
            // The last action points at the named pad's side.
            let last = demo.actions.last().unwrap();
            assert_eq!(last[0] > 0.0, side == 1, "seed {seed}");
        }
        assert!(sides[0] >= 5 && sides[1] >= 5, "{sides:?}");
    }

    #[test]
    fn both_pads_are_seen_and_the_average_reaches_neither() {
        let mut env = TargetTask::new(ObsOptions {
            n_points: 256,
            ..ObsOptions::default()
        });
        let obs = env.reset(1);
        let pc = obs.get("point_cloud").unwrap();
        // Points on each pad's top surface (above the table, within the pad's square).
        for t in TARGETS {
            let on_pad = pc
                .data
                .chunks(3)
                .filter(|p| {
                    (p[0] - t[0]).abs() < PAD_HALF && (p[1] - t[1]).abs() < PAD_HALF && p[2] > 0.004
                })
                .count();
            assert!(on_pad > 0, "pad at {t:?} not in the cloud");
        }
        // Heading straight up the middle (the mean of the two modes) never succeeds.
        let mut solved = false;
        for _ in 0..MAX_STEPS {
            let ee = env.scene.ee_xy();
            let s = env.step(&[0.0, ee[1] + 0.04]);
            solved |= s.success;
            if s.failed {
                break;
            }
        }
        assert!(!solved);
    }
}
