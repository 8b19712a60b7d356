//! Environment names on the command line: `sim:<task>` for the built-in simulator.

use anyhow::{bail, Result};
use maniflow::rollout::Env;
use maniflow_sim::{make_env, ObsOptions, SimEnv};

/// Points per simulated cloud (before the policy's own FPS to its context length).
pub const SIM_POINTS: usize = 256;

/// What a simulated task observes besides the end-effector position.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SimView {
    /// A point cloud of `SIM_POINTS` points, with RGB per point when `rgb`.
    Cloud {
        /// 6 channels instead of 3.
        rgb: bool,
    },
    /// An `n x n` RGB camera image.
    Image(usize),
}

/// Side of the simulated camera images (the authors' image configs use 84 x 84).
pub const SIM_IMAGE: usize = 84;

/// The simulated task of `sim:<task>` observed as `view`.
pub fn sim_task(env: &str, view: SimView) -> Result<Box<dyn SimEnv>> {
    let Some(task) = env.strip_prefix("sim:") else {
        bail!(
            "unknown environment `{env}`: expected sim:<task> (tasks: {})",
            task_names()
        )
    };
    Ok(make_env(
        task,
        ObsOptions {
            n_points: SIM_POINTS,
            rgb: view == SimView::Cloud { rgb: true },
            image_size: match view {
                SimView::Image(n) => Some(n),
                SimView::Cloud { .. } => None,
            },
        },
    )?)
}

/// A closed-loop environment by name.
pub fn make(env: &str, view: SimView) -> Result<Box<dyn Env>> {
    Ok(sim_task(env, view)?)
}

/// What a policy needs the simulator to show it: its camera's image size, or a cloud with the
/// channel count it was trained on.
pub fn view_for(policy: &maniflow::Policy) -> SimView {
    let features = policy.features();
    let camera = features
        .of_kind(maniflow::features::FeatureKind::Rgb)
        .next()
        .map(|cam| cam.shape[0]);
    match camera {
        Some(n) => SimView::Image(n),
        None => SimView::Cloud {
            rgb: features
                .of_kind(maniflow::features::FeatureKind::PointCloud)
                .next()
                .is_some_and(|pc| policy.input_feature(pc).channels() == 6),
        },
    }
}

/// Known simulated task names, comma-separated.
pub fn task_names() -> String {
    maniflow_sim::TASKS
        .iter()
        .map(|t| t.0)
        .collect::<Vec<_>>()
        .join(", ")
}
