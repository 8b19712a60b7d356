//! Environment names on the command line: `sim:<task>` for the built-in simulator.

use anyhow::{bail, Result};
use maniflow::rollout::Env;
use maniflow_sim::{make_env, DepthView, ObsOptions, SimEnv};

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
    /// The xyz cloud and, beside it, the camera's depth image (`depth`).
    CloudWithDepth,
    /// The camera's depth image as the `point_cloud` feature (a policy with a depth camera).
    DepthImage,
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
                _ => None,
            },
            depth: match view {
                SimView::CloudWithDepth => DepthView::Beside,
                SimView::DepthImage => DepthView::AsCloud,
                _ => DepthView::None,
            },
        },
    )?)
}

/// A closed-loop environment by name.
pub fn make(env: &str, view: SimView) -> Result<Box<dyn Env>> {
    Ok(sim_task(env, view)?)
}

/// What a policy needs the simulator to show it: its camera's image size, the depth image of
/// its depth camera, or a cloud with the channel count it was trained on.
pub fn view_for(policy: &maniflow::Policy) -> SimView {
    let features = policy.features();
    if features
        .of_kind(maniflow::features::FeatureKind::PointCloud)
        .any(|f| f.camera.is_some())
    {
        return SimView::DepthImage;
    }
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

/// Checks that a policy with a depth camera was trained with the simulator's own camera (its
/// clouds would be wrong from another camera's intrinsics); `Ok` for other policies.
pub fn check_sim_camera(policy: &maniflow::Policy) -> Result<()> {
    let sim = maniflow_sim::depth_camera(SIM_POINTS);
    let features = policy.features();
    for (f, cam) in features
        .iter()
        .filter_map(|f| f.camera.as_ref().map(|c| (f, c)))
    {
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-4 * (1.0 + b.abs());
        let same = cam.width == sim.width
            && cam.height == sim.height
            && cam.depth_unit == sim.depth_unit
            && [cam.fx, cam.fy, cam.cx, cam.cy]
                .iter()
                .zip([sim.fx, sim.fy, sim.cx, sim.cy])
                .all(|(&a, b)| close(a, b))
            && match (&cam.extrinsic, &sim.extrinsic) {
                (Some(a), Some(b)) => a
                    .iter()
                    .flatten()
                    .zip(b.iter().flatten())
                    .all(|(&x, &y)| close(x, y)),
                _ => false,
            };
        if !same {
            bail!(
                "features.{}.camera is not the built-in simulator's depth camera; the sim's \
                 is {}",
                f.name,
                serde_json::to_string(&sim).unwrap_or_default()
            );
        }
    }
    Ok(())
}
