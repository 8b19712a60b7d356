//! Recordings of evaluations (`maniflow eval --record`) and of datasets (`maniflow data view`):
//! Rerun `.rrd` files through `maniflow-record` (the `record` cargo feature, on by default), and
//! an animated GIF per recorded episode of the built-in simulator, replayed from its actions
//! through the simulator's camera. MetaWorld episodes run in the Python client, which records
//! them with the same entities (`python/maniflow_envs/recording.py`).

use std::path::{Path, PathBuf};

use anyhow::{bail, Result};
#[cfg(feature = "record")]
use maniflow::rollout::{EnvObs, EpisodeResult};
use maniflow::rollout::{EnvSpec, RolloutObserver};

/// The `--record` flags of `maniflow eval`.
#[derive(clap::Args, Debug, Clone)]
pub struct RecordArgs {
    /// Write a Rerun recording (`.rrd`) of each of the first `--record-episodes` episodes into
    /// this folder: what the policy saw, the chunks it predicted (drawn in 3-D), the executed
    /// actions, success, latency and the instruction; for the built-in simulator also an
    /// animated GIF of each from its camera. A recording that fails does not stop the
    /// evaluation: its report is still written, and the command then fails naming the folder.
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Episodes to record (the first ones).
    #[arg(long, default_value_t = 3, requires = "record")]
    pub record_episodes: usize,
}

/// Side of the GIFs' frames.
#[cfg(feature = "record")]
const GIF_SIZE: usize = 160;

/// An evaluation's recorder (nothing when `--record` is not given).
pub struct Recording {
    dir: PathBuf,
    env: String,
    spec: EnvSpec,
    #[cfg(feature = "record")]
    recorder: maniflow_record::EpisodeRecorder,
}

impl Recording {
    /// The recorder of `args` for an evaluation in `env` (`spec`); `None` without `--record`.
    /// A folder that cannot be written is reported at once on stderr, and the evaluation goes
    /// on (see [`finish`](Self::finish)).
    pub fn start(args: &RecordArgs, env: &str, spec: &EnvSpec) -> Result<Option<Self>> {
        let Some(dir) = &args.record else {
            return Ok(None);
        };
        if !env.starts_with("sim:") {
            bail!(
                "--record {}: {env} is not a built-in task (MetaWorld records in its Python \
                 client)",
                dir.display()
            );
        }
        #[cfg(feature = "record")]
        {
            let recorder = maniflow_record::EpisodeRecorder::new(dir, args.record_episodes, spec);
            if let Some(e) = recorder.error() {
                eprintln!(
                    "warning: --record {}: {e}; the evaluation runs and its report is written",
                    dir.display()
                );
            }
            Ok(Some(Self {
                dir: dir.clone(),
                env: env.to_string(),
                spec: spec.clone(),
                recorder,
            }))
        }
        #[cfg(not(feature = "record"))]
        {
            let _ = spec;
            bail!(
                "--record {}: this maniflow was built without the `record` feature (cargo build \
                 -p maniflow-cli --features record)",
                dir.display()
            )
        }
    }

    /// Ends the recording: the GIFs of the recorded episodes, then the recording's error if
    /// one stopped it (the caller has written the evaluation's report before). Prints what was
    /// written.
    pub fn finish(self) -> Result<()> {
        #[cfg(feature = "record")]
        {
            let episodes = self.recorder.finish().map_err(|e| {
                anyhow::anyhow!(
                    "--record {}: {e} (the evaluation's report was written)",
                    self.dir.display()
                )
            })?;
            let period_ms = self.spec.control_hz.map_or(100.0, |hz| 1000.0 / hz);
            for ep in &episodes {
                let gif = ep.path.with_extension("gif");
                sim_gif(&self.env, ep, &gif, period_ms)?;
                eprintln!(
                    "recorded episode {} (seed {}): {} and {}",
                    ep.index,
                    ep.seed,
                    ep.path.display(),
                    gif.display()
                );
            }
            Ok(())
        }
        #[cfg(not(feature = "record"))]
        {
            let _ = (&self.dir, &self.env, &self.spec);
            Ok(())
        }
    }
}

impl RolloutObserver for Recording {
    #[cfg(feature = "record")]
    fn episode_start(&mut self, index: usize, seed: u64, instruction: Option<&str>) {
        self.recorder.episode_start(index, seed, instruction);
    }
    #[cfg(feature = "record")]
    fn observation(&mut self, step: usize, obs: &EnvObs) {
        self.recorder.observation(step, obs);
    }
    #[cfg(feature = "record")]
    fn policy_call(&mut self, step: usize, chunk: &[Vec<f32>], latency_ms: f64) {
        self.recorder.policy_call(step, chunk, latency_ms);
    }
    #[cfg(feature = "record")]
    fn action(&mut self, step: usize, action: &[f32], success: bool) {
        self.recorder.action(step, action, success);
    }
    #[cfg(feature = "record")]
    fn episode_end(&mut self, index: usize, result: &EpisodeResult) {
        self.recorder.episode_end(index, result);
    }
}

/// The RGB bytes of an observation's `image` (values 0-255).
#[cfg(feature = "record")]
fn image_bytes(obs: &EnvObs) -> Result<Vec<u8>> {
    let img = obs
        .get(maniflow::features::keys::IMAGE)
        .ok_or_else(|| anyhow::anyhow!("the simulator's camera view has no `image`"))?;
    Ok(img
        .data
        .iter()
        .map(|v| v.round().clamp(0.0, 255.0) as u8)
        .collect())
}

/// Replays episode `ep` of `env` from its seed and executed actions through the simulator's
/// camera and writes the frames as a GIF at `path`, one per control step. The replay must
/// retrace the recorded end-effector path (the simulator is deterministic given the seed and
/// the actions); a replay that does not is an error rather than a GIF of another episode.
#[cfg(feature = "record")]
fn sim_gif(
    env: &str,
    ep: &maniflow_record::RecordedEpisode,
    path: &Path,
    period_ms: f64,
) -> Result<()> {
    let mut sim = crate::envs::sim_task(env, crate::envs::SimView::Image(GIF_SIZE))?;
    let first = sim.reset(ep.seed);
    let pos = |obs: &EnvObs| {
        obs.get(maniflow::features::keys::AGENT_POS)
            .map(|p| p.data.clone())
    };
    let mut frames = vec![image_bytes(&first)?];
    let mut path_seen = vec![pos(&first)];
    for a in &ep.actions {
        let step = sim.step(a);
        frames.push(image_bytes(&step.obs)?);
        path_seen.push(pos(&step.obs));
    }
    for (t, (seen, recorded)) in path_seen.iter().zip(&ep.agent_pos).enumerate() {
        let same = seen.as_ref().is_some_and(|s| {
            s.len() == recorded.len() && s.iter().zip(recorded).all(|(a, b)| (a - b).abs() < 1e-4)
        });
        if !same {
            bail!(
                "{}: replaying episode {} (seed {}) of {env} left the recorded path at step {t} \
                 ({seen:?} against {recorded:?}); no GIF written",
                path.display(),
                ep.index,
                ep.seed
            );
        }
    }
    maniflow_record::write_gif(
        path,
        &frames,
        GIF_SIZE as u16,
        GIF_SIZE as u16,
        period_ms.round() as u32,
    )?;
    Ok(())
}

/// `maniflow data view`: episodes of the dataset at `data` as one recording at `out`; actions
/// are drawn in 3-D as the environment `env` moves its end effector (default: the dataset's
/// own `env` attribute, as `maniflow demos --env metaworld:..` writes it, else `sim:`).
pub fn view_dataset(data: &Path, out: &Path, episodes: &[usize], env: Option<&str>) -> Result<()> {
    #[cfg(feature = "record")]
    {
        let buffer = maniflow::data::source::open_dataset(data, &[], &[])?;
        let recorded_in = std::fs::read_to_string(data.join(".zattrs"))
            .ok()
            .and_then(|s| serde_json::from_str::<serde_json::Value>(&s).ok())
            .and_then(|v| v.get("env").and_then(|e| e.as_str()).map(str::to_string));
        let env = env
            .map(str::to_string)
            .or(recorded_in)
            .unwrap_or("sim:".into());
        let space = maniflow_record::ActionSpace::for_env(&env);
        let frames = maniflow_record::record_dataset(&buffer, episodes, out, space)?;
        let n = if episodes.is_empty() {
            buffer.n_episodes()
        } else {
            episodes.len()
        };
        println!(
            "wrote {}: {n} episodes, {frames} frames of {} (actions drawn as in {env})",
            out.display(),
            data.display()
        );
        Ok(())
    }
    #[cfg(not(feature = "record"))]
    {
        let _ = (data, episodes, env);
        bail!(
            "data view --out {}: this maniflow was built without the `record` feature",
            out.display()
        )
    }
}
