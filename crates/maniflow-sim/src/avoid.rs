//! `avoid`: reach a goal behind an obstacle. Passing on the left and on the right are equally
//! good; the expert approaches the obstacle head-on, then passes it on a side picked at random, so
//! the demonstrations split into two modes from the same states and their average runs straight
//! into the obstacle (touching it ends the episode as a failure).

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rapier3d::prelude::*;

use maniflow::rollout::{Env, EnvObs, EnvSpec, EnvStep};

use crate::camera::{Camera, CameraConfig};
use crate::scene::{action_target, dist2, step_towards, Scene, COLOR_OBSTACLE, EE_RADIUS};
use crate::{ObsOptions, SimEnv};

/// Obstacle half extents in the table plane (x, y) and its height.
pub const OBSTACLE_HALF: [f32; 2] = [0.08, 0.04];
/// Obstacle height.
pub const OBSTACLE_HEIGHT: f32 = 0.05;
/// Goal (observation x, y).
pub const GOAL: [f32; 2] = [0.0, 0.22];
/// Success radius.
pub const GOAL_RADIUS: f32 = 0.03;
/// Episode length limit.
pub const MAX_STEPS: usize = 60;
/// Lateral offset of the expert's detour.
const DETOUR_X: f32 = 0.17;
/// End-effector start (observation x, y).
pub const START: [f32; 2] = [0.0, -0.26];
/// Where the expert's approach ends and its detour begins (just below the obstacle).
const BRANCH_Y: f32 = -0.1;

/// The obstacle-avoidance task.
pub struct AvoidTask {
    opts: ObsOptions,
    camera: Camera,
    scene: Scene,
    rng: StdRng,
    side: f32,
    waypoint: usize,
    start_x: f32,
}

impl AvoidTask {
    /// A task instance (call [`Env::reset`] before use).
    pub fn new(opts: ObsOptions) -> Self {
        Self {
            opts,
            camera: Camera::new(CameraConfig::default()),
            scene: Self::build([0.0, -0.25]),
            rng: StdRng::seed_from_u64(0),
            side: 1.0,
            waypoint: 0,
            start_x: 0.0,
        }
    }

    fn build(ee: [f32; 2]) -> Scene {
        let mut scene = Scene::new(ee);
        let body = scene
            .world
            .insert_body(RigidBodyBuilder::fixed().translation(Vector::new(
                0.0,
                OBSTACLE_HEIGHT / 2.0,
                0.0,
            )));
        scene.world.insert_collider(
            ColliderBuilder::cuboid(OBSTACLE_HALF[0], OBSTACLE_HEIGHT / 2.0, OBSTACLE_HALF[1])
                .user_data(COLOR_OBSTACLE),
            Some(body),
        );
        scene.settle();
        scene
    }

    /// Distance from the end-effector surface to the obstacle in the table plane.
    pub fn obstacle_clearance(&self) -> f32 {
        let p = self.scene.ee_xy();
        let dx = (p[0].abs() - OBSTACLE_HALF[0]).max(0.0);
        let dy = (p[1].abs() - OBSTACLE_HALF[1]).max(0.0);
        (dx * dx + dy * dy).sqrt() - EE_RADIUS
    }

    /// The side the expert passes on in this episode (+1 right, -1 left).
    pub fn expert_side(&self) -> f32 {
        self.side
    }

    fn observe(&mut self) -> EnvObs {
        self.camera.observe(&self.scene, &mut self.rng, self.opts)
    }
}

impl Env for AvoidTask {
    fn spec(&self) -> EnvSpec {
        self.opts.spec("sim:avoid", MAX_STEPS)
    }

    fn reset(&mut self, seed: u64) -> EnvObs {
        self.rng = StdRng::seed_from_u64(seed);
        // Every episode starts at the same place: the two modes then leave from identical states
        // (up to sensor noise), which a deterministic policy can only average.
        let ee = START;
        self.side = if self.rng.random::<bool>() { 1.0 } else { -1.0 };
        self.waypoint = 0;
        self.start_x = ee[0];
        self.scene = Self::build(ee);
        self.observe()
    }

    fn step(&mut self, action: &[f32]) -> EnvStep {
        let target = action_target(action);
        self.scene.control_step(target);
        let failed = self.obstacle_clearance() < 0.002;
        let success = !failed && dist2(self.scene.ee_xy(), GOAL) < GOAL_RADIUS;
        EnvStep {
            obs: self.observe(),
            success,
            failed,
        }
    }
}

impl SimEnv for AvoidTask {
    fn expert_action(&mut self) -> Vec<f32> {
        let ee = self.scene.ee_xy();
        // Head-on towards the obstacle first, so that both modes pass through the same states;
        // then around it on this episode's side.
        let waypoints = [
            [self.start_x, BRANCH_Y],
            [self.side * DETOUR_X, -0.05],
            [self.side * DETOUR_X, 0.09],
            GOAL,
        ];
        while self.waypoint < 3 && dist2(ee, waypoints[self.waypoint]) < 0.02 {
            self.waypoint += 1;
        }
        // Move towards the waypoint at most 4 cm per control step.
        step_towards(ee, waypoints[self.waypoint], 0.04)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::record_expert;

    #[test]
    fn both_sides_are_demonstrated() {
        let mut env = AvoidTask::new(ObsOptions::default());
        let mut sides = [0usize; 2];
        for seed in 0..20 {
            env.reset(seed);
            sides[(env.expert_side() > 0.0) as usize] += 1;
        }
        assert!(sides[0] >= 5 && sides[1] >= 5, "{sides:?}");
    }

    #[test]
    fn straight_line_hits_the_obstacle() {
        // The average of the two modes: head straight for the goal.
        let mut env = AvoidTask::new(ObsOptions {
            n_points: 32,
            rgb: false,
            image_size: None,
            depth: Default::default(),
        });
        env.reset(3);
        let mut failed = false;
        for _ in 0..MAX_STEPS {
            let ee = env.scene.ee_xy();
            let step = env.step(&[ee[0], ee[1] + 0.04]);
            if step.failed {
                failed = true;
                break;
            }
            assert!(!step.success);
        }
        assert!(failed, "going straight must touch the obstacle");
        let _ = record_expert;
    }
}
