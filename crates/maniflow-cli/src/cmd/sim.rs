//! Scripted-expert demonstrations from the built-in simulator (`maniflow demos --env
//! sim:<task>`, and the quickstart's data).

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use maniflow::data::{ArrayF32, ReplayBuffer};
use maniflow::features::{keys, StoredArray};

use crate::envs::SimView;
use maniflow_sim::{record_noisy_expert, ActionNoise};

/// The visual observation of recorded demonstrations.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum Modality {
    /// Ray-cast depth point clouds (DP3's input).
    #[value(name = "point_cloud")]
    PointCloud,
    /// RGB camera images (uint8, `img` in the zarr).
    Image,
    /// Point clouds and, from the same camera, its depth images (`data/depth`, metres): the
    /// data a policy with a depth camera (`features.<name>.camera`) trains on.
    Depth,
}

impl Modality {
    /// The simulator view for this modality.
    pub fn view(self, rgb: bool) -> SimView {
        match self {
            Modality::PointCloud => SimView::Cloud { rgb },
            Modality::Image => SimView::Image(crate::envs::SIM_IMAGE),
            Modality::Depth => SimView::CloudWithDepth,
        }
    }
}

/// What writing demonstrations took.
pub struct DemoStats {
    /// Frames written.
    pub frames: usize,
    /// Episodes attempted (failed ones are discarded).
    pub attempts: usize,
}

/// Records `episodes` successful expert episodes of `task` (its actions perturbed by `noise`)
/// into a new replay buffer at `out`.
pub fn write_demos(
    task: &str,
    episodes: usize,
    seed: u64,
    out: &Path,
    view: SimView,
    noise: ActionNoise,
    progress: bool,
) -> Result<DemoStats> {
    if episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    if out.exists() {
        bail!("{} already exists; refusing to overwrite", out.display());
    }
    let mut env = crate::envs::sim_task(&format!("sim:{task}"), view)?;
    let spec = env.spec();
    let mut values: BTreeMap<String, Vec<f32>> = BTreeMap::new();
    let (mut ac, mut ends) = (Vec::new(), Vec::new());
    let mut instructions = Vec::new();
    let mut attempts = 0usize;
    let mut kept = 0usize;
    while kept < episodes {
        if attempts >= 3 * episodes + 10 {
            bail!("the scripted expert of `{task}` solved only {kept} of {attempts} episodes");
        }
        let demo = record_noisy_expert(env.as_mut(), seed + attempts as u64, noise);
        attempts += 1;
        if !demo.success {
            continue;
        }
        for (o, a) in demo.obs.iter().zip(&demo.actions) {
            for f in &spec.features {
                let frame = o
                    .get(&f.name)
                    .with_context(|| format!("`{task}` observations lack `{}`", f.name))?;
                values
                    .entry(f.name.clone())
                    .or_default()
                    .extend_from_slice(&frame.data);
            }
            ac.extend_from_slice(a);
        }
        ends.push(ends.last().copied().unwrap_or(0) + demo.actions.len());
        // The episode's instruction, for tasks that have one (`record_expert` reset the env).
        instructions.extend(env.instruction());
        kept += 1;
        if progress && (kept.is_multiple_of(10) || kept == episodes) {
            eprintln!("  {task}: {kept}/{episodes} demonstrations ({attempts} attempts)");
        }
    }
    let t = *ends.last().unwrap();
    let mut arrays = BTreeMap::new();
    let arr = |shape: Vec<usize>, data: Vec<f32>| ArrayF32 {
        shape,
        data,
        stored_dtype: "float32".into(),
    };
    let mut images = BTreeMap::new();
    for f in &spec.features {
        let mut shape = vec![t];
        shape.extend(&f.shape);
        let data = values.remove(&f.name).unwrap_or_default();
        let key = keys::data_key_of(&f.name).to_string();
        match StoredArray::of(f.kind, shape, data) {
            Some(StoredArray::Pixels(a)) => {
                images.insert(key, a);
            }
            Some(StoredArray::Values(a)) => {
                arrays.insert(key, a);
            }
            // Texts are the episodes' instructions, written to the attributes below.
            None => {}
        }
    }
    arrays.insert(
        keys::DATA_ACTION.to_string(),
        arr(vec![t, spec.action_dim], ac),
    );
    ReplayBuffer::write_with_images(out, &ends, &arrays, &images, &instructions)?;
    Ok(DemoStats {
        frames: t,
        attempts,
    })
}
