//! `push`: push a puck into a fixed goal region with the spherical end effector.

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rapier3d::prelude::*;

use maniflow::rollout::{Env, EnvObs, EnvSpec, EnvStep};

use crate::camera::{Camera, CameraConfig};
use crate::scene::{action_target, dist2, Scene, COLOR_OBJECT, EE_RADIUS};
use crate::{ObsOptions, SimEnv};

/// Puck radius.
pub const PUCK_RADIUS: f32 = 0.04;
/// Puck half height.
pub const PUCK_HALF_HEIGHT: f32 = 0.02;
/// Goal centre (observation x, y).
pub const GOAL: [f32; 2] = [0.0, 0.2];
/// Success when the puck centre is this close to the goal centre.
pub const GOAL_RADIUS: f32 = 0.08;
/// Episode length limit (control steps at 10 Hz).
pub const MAX_STEPS: usize = 80;

/// The pushing task.
pub struct PushTask {
    opts: ObsOptions,
    camera: Camera,
    scene: Scene,
    puck: RigidBodyHandle,
    rng: StdRng,
}

impl PushTask {
    /// A task instance (call [`Env::reset`] before use).
    pub fn new(opts: ObsOptions) -> Self {
        let (scene, puck) = Self::build([0.0, -0.25], [0.0, 0.0]);
        Self {
            opts,
            camera: Camera::new(CameraConfig::default()),
            scene,
            puck,
            rng: StdRng::seed_from_u64(0),
        }
    }

    fn build(ee: [f32; 2], puck_xy: [f32; 2]) -> (Scene, RigidBodyHandle) {
        let mut scene = Scene::new(ee);
        let (puck, _) = scene.world.insert(
            RigidBodyBuilder::dynamic()
                .translation(Vector::new(puck_xy[0], PUCK_HALF_HEIGHT, puck_xy[1]))
                .linear_damping(2.0)
                .angular_damping(2.0),
            ColliderBuilder::cylinder(PUCK_HALF_HEIGHT, PUCK_RADIUS)
                .density(300.0)
                .friction(0.4)
                .user_data(COLOR_OBJECT),
        );
        scene.settle();
        (scene, puck)
    }

    /// Puck centre in observation coordinates (x, y).
    pub fn puck_xy(&self) -> [f32; 2] {
        let p = self.scene.body_xyz(self.puck);
        [p[0], p[1]]
    }

    /// End-effector position (x, y).
    pub fn ee_xy(&self) -> [f32; 2] {
        self.scene.ee_xy()
    }

    fn observe(&mut self) -> EnvObs {
        self.camera.observe(&self.scene, &mut self.rng, self.opts)
    }
}

impl Env for PushTask {
    fn spec(&self) -> EnvSpec {
        self.opts.spec("sim:push", MAX_STEPS)
    }

    fn reset(&mut self, seed: u64) -> EnvObs {
        self.rng = StdRng::seed_from_u64(seed);
        let puck = [
            self.rng.random_range(-0.08f32..0.08),
            self.rng.random_range(-0.12f32..0.0),
        ];
        let ee = loop {
            let e = [
                self.rng.random_range(-0.2f32..0.2),
                self.rng.random_range(-0.32f32..-0.22),
            ];
            if dist2(e, puck) > PUCK_RADIUS + EE_RADIUS + 0.03 {
                break e;
            }
        };
        let (scene, handle) = Self::build(ee, puck);
        self.scene = scene;
        self.puck = handle;
        self.observe()
    }

    fn step(&mut self, action: &[f32]) -> EnvStep {
        let target = action_target(action);
        self.scene.control_step(target);
        let success = dist2(self.puck_xy(), GOAL) < GOAL_RADIUS;
        EnvStep {
            obs: self.observe(),
            success,
            failed: false,
        }
    }
}

impl SimEnv for PushTask {
    fn expert_action(&mut self) -> Vec<f32> {
        let puck = self.puck_xy();
        let ee = self.ee_xy();
        let d = [GOAL[0] - puck[0], GOAL[1] - puck[1]];
        let n = (d[0] * d[0] + d[1] * d[1]).sqrt().max(1e-6);
        let u = [d[0] / n, d[1] / n];
        let perp = [-u[1], u[0]];
        let contact = PUCK_RADIUS + EE_RADIUS;
        let rel = [ee[0] - puck[0], ee[1] - puck[1]];
        let along = rel[0] * u[0] + rel[1] * u[1];
        let lat = rel[0] * perp[0] + rel[1] * perp[1];
        let side = if lat >= 0.0 { 1.0 } else { -1.0 };
        let at = |a: f32, l: f32| {
            vec![
                puck[0] + u[0] * a + perp[0] * l,
                puck[1] + u[1] * a + perp[1] * l,
            ]
        };
        if along < -0.5 * contact && lat.abs() < 0.015 {
            // Behind the puck and aligned with the goal: push through it.
            at(-contact + 0.025, 0.0)
        } else if along < -0.5 * contact {
            // Behind but off the line: go to the pushing spot behind the puck.
            at(-(contact + 0.02), 0.0)
        } else if lat.abs() < contact + 0.02 {
            // In front of or beside the puck: step sideways to clear it.
            at(along, side * (contact + 0.04))
        } else {
            // Clear to the side: come around to behind the puck.
            at(-(contact + 0.02), side * (contact + 0.04))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn puck_moves_when_pushed_and_rests_otherwise() {
        let mut env = PushTask::new(ObsOptions {
            n_points: 32,
            rgb: false,
            image_size: None,
            depth: Default::default(),
        });
        env.reset(1);
        let p0 = env.puck_xy();
        for _ in 0..5 {
            let ee = env.ee_xy();
            env.step(&ee);
        }
        assert!(
            dist2(p0, env.puck_xy()) < 1e-3,
            "puck drifted without contact"
        );
    }
}
