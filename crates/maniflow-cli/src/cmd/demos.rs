//! `maniflow demos`: expert demonstrations from any supported environment, in the DP3 zarr
//! layout (`sim:<task>` in-process, `metaworld:<task>` through the project's Python package).

use std::path::PathBuf;

use anyhow::{bail, Result};

/// Arguments of `maniflow demos`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Environment: `sim:<task>` or `metaworld:<task>` (e.g. metaworld:button-press).
    #[arg(long)]
    pub env: String,
    /// Successful episodes to record.
    #[arg(long)]
    pub episodes: usize,
    /// Seed of the first episode (episode seeds are consecutive; failed sim episodes are
    /// skipped).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output `.zarr` folder (must not exist).
    #[arg(long)]
    pub out: PathBuf,
    /// Record xyz + rgb points.
    #[arg(long)]
    pub rgb: bool,
    /// What the demonstrations observe: `point_cloud`, `image` (84 x 84 RGB camera), or
    /// `depth` (the cloud and, beside it, the camera's depth images as `data/depth`; MetaWorld
    /// also stores its camera as the root attribute `depth_camera`).
    #[arg(long, value_enum, default_value_t = super::sim::Modality::PointCloud)]
    pub modality: super::sim::Modality,
    /// Built-in sim only: standard deviation (action units, metres) of a temporally
    /// correlated perturbation of the expert's actions, executed and recorded, so that the
    /// demonstrations vary as human ones do (0: the expert as scripted).
    #[arg(long, default_value_t = 0.0)]
    pub action_noise: f32,
    /// Built-in sim only: step-to-step correlation of that perturbation, in [0, 1).
    #[arg(long, default_value_t = 0.9)]
    pub noise_correlation: f32,
    /// The dataset format: `zarr` (the DP3 layout) or `lerobot` (a LeRobot v3.0 dataset at the
    /// environment's control rate, cameras as AV1 videos, depth with LeRobot's depth metadata
    /// and the camera).
    #[arg(long, value_enum, default_value_t = DemoFormat::Zarr)]
    pub format: DemoFormat,
}

/// The format `maniflow demos` writes.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum DemoFormat {
    /// A zarr replay buffer in the DP3 / ManiFlow layout.
    Zarr,
    /// A LeRobot v3.0 dataset.
    Lerobot,
}

/// MetaWorld's control rate: 5 physics steps of 2.5 ms per action.
const METAWORLD_FPS: f64 = 80.0;

/// Runs `maniflow demos`.
pub fn run(a: Args) -> Result<()> {
    if a.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    if a.format == DemoFormat::Lerobot {
        // Recorded as zarr beside the output, then written as LeRobot and removed.
        if a.out.exists() {
            bail!("{} already exists; refusing to overwrite", a.out.display());
        }
        let name = a
            .out
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("demos");
        let tmp = a
            .out
            .with_file_name(format!(".{name}.zarr-tmp-{}", std::process::id()));
        let (fps, camera) = match a.env.strip_prefix("sim:") {
            Some(_) => {
                let spec = crate::envs::sim_task(&a.env, a.modality.view(a.rgb))?.spec();
                let camera = (a.modality == super::sim::Modality::Depth).then(|| {
                    serde_json::to_value(maniflow_sim::depth_camera(crate::envs::SIM_POINTS))
                        .unwrap_or_default()
                });
                // The control rate, rounded off its f32 step (0.1 s -> 10 fps).
                let hz = spec.control_hz.unwrap_or(10.0);
                ((hz * 1e6).round() / 1e6, camera)
            }
            None => (METAWORLD_FPS, None),
        };
        let zarr = Args {
            out: tmp.clone(),
            format: DemoFormat::Zarr,
            env: a.env.clone(),
            ..a
        };
        let task = a.env.split(':').nth(1).unwrap_or("").to_string();
        let result =
            run(zarr).and_then(|_| super::data::to_lerobot(&tmp, &a.out, fps, &task, camera, None));
        let _ = std::fs::remove_dir_all(&tmp);
        return result;
    }
    if let Some(task) = a.env.strip_prefix("sim:") {
        let view = a.modality.view(a.rgb);
        let noise = maniflow_sim::ActionNoise {
            std: a.action_noise,
            correlation: a.noise_correlation,
        };
        noise.validate().map_err(anyhow::Error::msg)?;
        let stats = super::sim::write_demos(task, a.episodes, a.seed, &a.out, view, noise, true)?;
        println!(
            "wrote {} ({} episodes, {} frames; expert solved {}/{} attempts)",
            a.out.display(),
            a.episodes,
            stats.frames,
            a.episodes,
            stats.attempts
        );
        Ok(())
    } else if let Some(task) = a.env.strip_prefix("metaworld:") {
        if a.action_noise != 0.0 {
            bail!(
                "--action-noise perturbs the built-in sim's experts only, not `{}`",
                a.env
            );
        }
        let mut args = vec![
            "--task".into(),
            task.into(),
            "--episodes".into(),
            a.episodes.to_string(),
            "--seed".into(),
            a.seed.to_string(),
            "--out".into(),
            a.out.display().to_string(),
        ];
        if a.rgb {
            args.push("--rgb".into());
        }
        if a.modality == super::sim::Modality::Depth {
            args.push("--depth".into());
        }
        if a.modality == super::sim::Modality::Image {
            // The authors' image configs use 84 x 84 camera images.
            args.extend(["--image-size".into(), crate::envs::SIM_IMAGE.to_string()]);
        }
        crate::python::run_module("maniflow_envs.demos", &args)
    } else {
        bail!(
            "unknown environment `{}`: expected sim:<task> ({}) or metaworld:<task>",
            a.env,
            crate::envs::task_names()
        )
    }
}
