//! Environment names on the command line: `sim:<task>` for the built-in simulator.

use anyhow::{bail, Result};
use maniflow::rollout::Env;
use maniflow_sim::{make_env, ObsOptions, SimEnv};

/// Points per simulated cloud (before the policy's own FPS to its context length).
pub const SIM_POINTS: usize = 256;

/// The simulated task of `sim:<task>`, with RGB when `rgb`.
pub fn sim_task(env: &str, rgb: bool) -> Result<Box<dyn SimEnv>> {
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
            rgb,
        },
    )?)
}

/// A closed-loop environment by name.
pub fn make(env: &str, rgb: bool) -> Result<Box<dyn Env>> {
    Ok(sim_task(env, rgb)?)
}

/// Known simulated task names, comma-separated.
pub fn task_names() -> String {
    maniflow_sim::TASKS
        .iter()
        .map(|t| t.0)
        .collect::<Vec<_>>()
        .join(", ")
}
