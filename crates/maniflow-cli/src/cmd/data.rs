//! `maniflow data`: inspect a dataset (in any format of `maniflow::data::source::SOURCES`),
//! view its episodes as a Rerun recording, or write the synthetic demo dataset.

use std::path::PathBuf;

use anyhow::Result;
use maniflow::data::loader::synthetic_buffer;
use maniflow::data::{describe_dataset, ReplayBuffer};

/// Dataset subcommands.
#[derive(clap::Subcommand, Debug)]
pub enum Command {
    /// Episodes, keys, shapes, dtypes and per-channel min/max of a dataset (a zarr replay
    /// buffer or a LeRobot v3.0 / v2.1 dataset).
    Inspect {
        /// The dataset folder.
        path: PathBuf,
    },
    /// Write episodes of a dataset as one Rerun recording (`.rrd`): every array per frame
    /// (point clouds in 3-D with their colours, images, state and actions as plots), the
    /// actions also in 3-D where the environment's action space allows, the instructions.
    View {
        /// The dataset folder.
        path: PathBuf,
        /// The recording to write (`.rrd`).
        #[arg(long)]
        out: PathBuf,
        /// Episodes to write, e.g. `0,3,7` (default: all).
        #[arg(long, value_delimiter = ',')]
        episodes: Vec<usize>,
        /// The environment the dataset was recorded in, which says how actions move the end
        /// effector (`sim:<task>`, `metaworld:<task>`; default: the dataset's `env` attribute,
        /// else `sim:`).
        #[arg(long)]
        env: Option<String>,
    },
    /// Convert between a LeRobot dataset and a zarr replay buffer. LeRobot (v3.0 or v2.1) to
    /// zarr: every numeric feature (`observation.state`, `action`, ...) under its LeRobot name,
    /// every camera decoded to uint8 frames, the episodes, each episode's task as its
    /// instruction. Zarr to LeRobot v3.0: `action` stays, `state` becomes `observation.state`,
    /// uint8 images `observation.images.<key>` (AV1 video), other arrays `observation.<key>`
    /// (`depth` with LeRobot's depth metadata and, where the dataset has it, its camera).
    Convert {
        /// The dataset folder to read: a LeRobot dataset (holding `meta/info.json`) or a zarr
        /// replay buffer.
        input: PathBuf,
        /// The folder to write (must not exist): zarr from LeRobot, LeRobot from zarr.
        output: PathBuf,
        /// Zarr to LeRobot: the recording's frames per second.
        #[arg(long, default_value_t = 10.0)]
        fps: f64,
        /// Zarr to LeRobot: the task of episodes without an instruction.
        #[arg(long, default_value = "")]
        task: String,
        /// Zarr to LeRobot: start a new data and video file once one holds this many frames
        /// (default: about LeRobot's 100 MB of parquet data).
        #[arg(long)]
        frames_per_file: Option<usize>,
    },
    /// Write the synthetic point-reaching dataset (a point cloud, the state and the velocity
    /// actions of a point moving to a goal; the tests and the `tiny` config use it).
    Synth {
        /// Output `.zarr` folder (must not exist).
        #[arg(long)]
        out: PathBuf,
        /// Episodes.
        #[arg(long, default_value_t = 12)]
        episodes: usize,
        /// Frames per episode.
        #[arg(long, default_value_t = 30)]
        length: usize,
        /// Points per cloud.
        #[arg(long, default_value_t = 48)]
        points: usize,
        /// Seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

/// Runs a `maniflow data` subcommand.
pub fn run(cmd: Command) -> Result<()> {
    match cmd {
        Command::Inspect { path } => inspect(&path),
        Command::View {
            path,
            out,
            episodes,
            env,
        } => crate::record::view_dataset(&path, &out, &episodes, env.as_deref()),
        Command::Convert {
            input,
            output,
            fps,
            task,
            frames_per_file,
        } => {
            use maniflow::data::source::DatasetSource;
            if maniflow::data::lerobot::LeRobotSource.recognises(&input) {
                convert(&input, &output)
            } else {
                to_lerobot(&input, &output, fps, &task, None, frames_per_file)
            }
        }
        Command::Synth {
            out,
            episodes,
            length,
            points,
            seed,
        } => {
            if episodes == 0 || length == 0 || points == 0 {
                anyhow::bail!("--episodes, --length and --points must be at least 1");
            }
            // Bounded before allocating: frames x points x 3 floats.
            const MAX_VALUES: usize = 1 << 30;
            let values = episodes
                .checked_mul(length)
                .and_then(|f| f.checked_mul(points))
                .and_then(|v| v.checked_mul(3));
            if values.is_none_or(|v| v > MAX_VALUES) {
                anyhow::bail!(
                    "--episodes x --length x --points x 3 = {episodes} x {length} x {points} x 3 \
                     exceeds the limit of {MAX_VALUES} point values"
                );
            }
            let ends: Vec<usize> = (1..=episodes).map(|i| i * length).collect();
            ReplayBuffer::write(
                &out,
                &ends,
                &synthetic_buffer(episodes, length, points, 2, 3, seed),
            )?;
            println!(
                "wrote {} ({episodes} episodes x {length} frames, {points} points)",
                out.display()
            );
            Ok(())
        }
    }
}

/// Writes the zarr replay buffer `input` as a LeRobot v3.0 dataset at `output`; `camera` is the
/// depth camera of its `depth` array, if known (else the root attribute `depth_camera`).
pub fn to_lerobot(
    input: &std::path::Path,
    output: &std::path::Path,
    fps: f64,
    task: &str,
    camera: Option<serde_json::Value>,
    frames_per_file: Option<usize>,
) -> Result<()> {
    use maniflow::data::lerobot::{all_features, write_lerobot};
    let t0 = std::time::Instant::now();
    // uint8 `[T, h, w, 3]` arrays are camera images (written as videos); the rest floats. The
    // store is read once: image arrays move over as the integers they were stored as.
    let mut buf = ReplayBuffer::open(input, &[])?;
    let image_keys: Vec<String> = buf
        .arrays
        .iter()
        .filter(|(_, a)| {
            a.stored_dtype.starts_with("uint8") && a.shape.len() == 4 && a.shape[3] == 3
        })
        .map(|(k, _)| k.clone())
        .collect();
    for key in image_keys {
        if let Some(a) = buf.arrays.remove(&key) {
            let data = a.data.iter().map(|&v| v as u8).collect();
            buf.images.insert(
                key,
                maniflow::data::ArrayU8 {
                    shape: a.shape,
                    data,
                },
            );
        }
    }
    let camera = camera.or_else(|| {
        std::fs::read_to_string(input.join(".zattrs"))
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
            .and_then(|a| a.get("depth_camera").cloned())
    });
    let mut features = all_features(&buf);
    for f in features.iter_mut().filter(|f| f.key == "depth") {
        let mut info = serde_json::json!({"is_depth_map": true, "unit": "m"});
        if let Some(c) = &camera {
            info["camera"] = c.clone();
        }
        f.info = Some(info);
    }
    write_lerobot(output, &buf, &features, fps, task, frames_per_file)?;
    println!(
        "wrote {} (LeRobot v3.0: {} episodes, {} frames, features {}; {:.1} s)",
        output.display(),
        buf.n_episodes(),
        buf.episode_ends.last().copied().unwrap_or(0),
        features
            .iter()
            .map(|f| format!("{} <- {}", f.name, f.key))
            .collect::<Vec<_>>()
            .join(", "),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

fn convert(input: &std::path::Path, output: &std::path::Path) -> Result<()> {
    use maniflow::data::lerobot::{camera_keys, LeRobotSource};
    use maniflow::data::source::DatasetSource;
    if !LeRobotSource.recognises(input) {
        anyhow::bail!(
            "{}: not a LeRobot dataset (no meta/info.json); `data convert` reads LeRobot \
             datasets and writes zarr",
            input.display()
        );
    }
    if output.exists() {
        anyhow::bail!("{} already exists; refusing to overwrite", output.display());
    }
    let t0 = std::time::Instant::now();
    let cams = camera_keys(input)?;
    let cam_refs: Vec<&str> = cams.iter().map(|s| s.as_str()).collect();
    let buf = LeRobotSource.read(input, &[], &cam_refs)?;
    let decoded: usize = buf.images.values().map(|a| a.shape[0]).sum();
    let secs = t0.elapsed().as_secs_f64();
    ReplayBuffer::write_with_images(
        output,
        &buf.episode_ends,
        &buf.arrays,
        &buf.images,
        &buf.instructions,
    )?;
    println!(
        "wrote {} ({} episodes, {} frames; {} arrays, {} cameras, {decoded} frames decoded in \
         {secs:.1} s: {:.0} frames/s)",
        output.display(),
        buf.n_episodes(),
        buf.episode_ends.last().copied().unwrap_or(0),
        buf.arrays.len(),
        buf.images.len(),
        decoded as f64 / secs.max(1e-9)
    );
    Ok(())
}

fn inspect(path: &std::path::Path) -> Result<()> {
    let summary = describe_dataset(path)?;
    let lens = &summary.episode_lengths;
    println!("{}", path.display());
    println!(
        "episodes: {}  frames: {}  length min/mean/max: {}/{:.1}/{}",
        lens.len(),
        summary.frames(),
        lens.iter().min().unwrap(),
        lens.iter().sum::<usize>() as f64 / lens.len() as f64,
        lens.iter().max().unwrap()
    );
    for arr in &summary.arrays {
        println!(
            "data/{}: shape {:?} dtype {}",
            arr.key, arr.shape, arr.dtype
        );
        let mm = &arr.channel_min_max;
        if mm.len() <= 32 {
            let fmt: Vec<String> = mm
                .iter()
                .map(|(a, b)| format!("[{a:.4}, {b:.4}]"))
                .collect();
            println!("  per-channel min/max: {}", fmt.join(" "));
        } else {
            println!(
                "  {} channels; overall min/max: [{:.4}, {:.4}]",
                mm.len(),
                mm.iter().map(|m| m.0).fold(f32::INFINITY, f32::min),
                mm.iter().map(|m| m.1).fold(f32::NEG_INFINITY, f32::max)
            );
        }
    }
    if !summary.instructions.is_empty() {
        println!("instructions: {} distinct", summary.instructions.len());
        for (text, n) in &summary.instructions {
            println!("  {text:?}: {n} episodes");
        }
    }
    for warning in &summary.warnings {
        eprintln!("warning: {warning}");
    }
    Ok(())
}
