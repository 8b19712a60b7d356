//! The shared scene: a table, a velocity-controlled spherical end effector, and the physics
//! stepping at 100 Hz under a 10 Hz controller.

use rapier3d::prelude::*;

/// Physics steps per control step.
pub const SUBSTEPS: usize = 10;
/// Control period in seconds.
pub const CONTROL_DT: f32 = 0.1;
/// End-effector radius.
pub const EE_RADIUS: f32 = 0.02;
/// End-effector centre height above the table.
pub const EE_HEIGHT: f32 = 0.025;
/// End-effector speed limit (m/s).
pub const EE_MAX_SPEED: f32 = 0.5;
/// Half-size of the square workspace (x and y in observation coordinates).
pub const WORKSPACE: f32 = 0.35;

/// Colours by collider `user_data`.
pub const COLOR_TABLE: u128 = 0;
/// End effector.
pub const COLOR_EE: u128 = 1;
/// Manipulated object.
pub const COLOR_OBJECT: u128 = 2;
/// Obstacle.
pub const COLOR_OBSTACLE: u128 = 3;

/// RGB (0-1) of a collider colour id.
pub fn rgb(id: u128) -> [f32; 3] {
    match id {
        COLOR_EE => [0.2, 0.3, 0.9],
        COLOR_OBJECT => [0.9, 0.2, 0.2],
        COLOR_OBSTACLE => [0.2, 0.8, 0.3],
        _ => [0.6, 0.6, 0.6],
    }
}

/// Physics world with a table and an end effector.
pub struct Scene {
    /// The rapier world.
    pub world: PhysicsWorld,
    /// End-effector body.
    pub ee: RigidBodyHandle,
    /// End-effector target in the table plane (observation x, y).
    pub target: [f32; 2],
}

impl Scene {
    /// A table (top at world y = 0) and the end effector at observation position `ee_xy`.
    pub fn new(ee_xy: [f32; 2]) -> Self {
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::new(0.0, -9.81, 0.0);
        world.integration_parameters.dt = CONTROL_DT / SUBSTEPS as f32;
        let table =
            world.insert_body(RigidBodyBuilder::fixed().translation(Vector::new(0.0, -0.02, 0.0)));
        world.insert_collider(
            ColliderBuilder::cuboid(0.6, 0.02, 0.6)
                .friction(0.5)
                .user_data(COLOR_TABLE),
            Some(table),
        );
        let (ee, _) = world.insert(
            RigidBodyBuilder::dynamic()
                .translation(Vector::new(ee_xy[0], EE_HEIGHT, ee_xy[1]))
                .gravity_scale(0.0)
                .locked_axes(LockedAxes::TRANSLATION_LOCKED_Y | LockedAxes::ROTATION_LOCKED)
                .can_sleep(false)
                .ccd_enabled(true),
            ColliderBuilder::ball(EE_RADIUS)
                .density(2000.0)
                .friction(0.2)
                .user_data(COLOR_EE),
        );
        Self {
            world,
            ee,
            target: ee_xy,
        }
    }

    /// One physics substep (10 ms, end effector at rest) after building the scene, so that the
    /// query structures see every collider before the first observation.
    pub fn settle(&mut self) {
        self.world.step();
    }

    /// End-effector position in observation coordinates (x, y).
    pub fn ee_xy(&self) -> [f32; 2] {
        let t = self.world.bodies[self.ee].translation();
        [t.x, t.z]
    }

    /// Position of `body` in observation coordinates (x, y, z).
    pub fn body_xyz(&self, body: RigidBodyHandle) -> [f32; 3] {
        let t = self.world.bodies[body].translation();
        [t.x, t.z, t.y]
    }

    /// Sets the end-effector target (clipped to the workspace) and advances one control step;
    /// the end effector follows with a proportional velocity controller under a speed limit.
    pub fn control_step(&mut self, target: [f32; 2]) {
        let clip = |v: f32| {
            if v.is_finite() {
                v.clamp(-WORKSPACE, WORKSPACE)
            } else {
                0.0
            }
        };
        self.target = [clip(target[0]), clip(target[1])];
        for _ in 0..SUBSTEPS {
            let p = self.ee_xy();
            let gain = 1.0 / CONTROL_DT * 2.0;
            let mut v = [
                (self.target[0] - p[0]) * gain,
                (self.target[1] - p[1]) * gain,
            ];
            let speed = (v[0] * v[0] + v[1] * v[1]).sqrt();
            if speed > EE_MAX_SPEED {
                v = [v[0] / speed * EE_MAX_SPEED, v[1] / speed * EE_MAX_SPEED];
            }
            self.world.bodies[self.ee].set_linvel(Vector::new(v[0], 0.0, v[1]), true);
            self.world.step();
        }
    }
}

/// The end-effector target (x, y) of an action; missing entries count as 0.
pub fn action_target(action: &[f32]) -> [f32; 2] {
    [
        action.first().copied().unwrap_or(0.0),
        action.get(1).copied().unwrap_or(0.0),
    ]
}

/// Euclidean distance in the plane.
pub fn dist2(a: [f32; 2], b: [f32; 2]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// The end-effector target one control step from `ee` towards `goal`, moving at most `max_step`
/// (the scripted experts' straight-line motion).
pub fn step_towards(ee: [f32; 2], goal: [f32; 2], max_step: f32) -> Vec<f32> {
    let d = [goal[0] - ee[0], goal[1] - ee[1]];
    let n = (d[0] * d[0] + d[1] * d[1]).sqrt();
    let k = if n > max_step { max_step / n } else { 1.0 };
    vec![ee[0] + d[0] * k, ee[1] + d[1] * k]
}
