//! One Rerun recording per evaluated episode, written as the rollout runs.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use maniflow::features::keys;
use maniflow::rollout::{EnvObs, EnvSpec, EpisodeResult, RolloutObserver};
use re_sdk::RecordingStream;

use crate::frame::{log_path, log_tensor, ActionSpace, Shown};
use crate::{io_err, RecordError, Result};

/// An episode written to a recording.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedEpisode {
    /// Episode index in the evaluation.
    pub index: usize,
    /// Its seed.
    pub seed: u64,
    /// The `.rrd` file.
    pub path: PathBuf,
    /// The executed actions, `[length][action_dim]` (to replay the episode, e.g. for a GIF).
    pub actions: Vec<Vec<f32>>,
    /// The observed `agent_pos` of every step, `[length + 1][dim]` (empty without one).
    pub agent_pos: Vec<Vec<f32>>,
    /// Whether it succeeded.
    pub success: bool,
}

/// The episode being recorded.
struct Current {
    rec: RecordingStream,
    partial: PathBuf,
    path: PathBuf,
    index: usize,
    seed: u64,
    actions: Vec<Vec<f32>>,
    agent_pos: Vec<Vec<f32>>,
}

/// Records the first `episodes` episodes of an evaluation, one `DIR/episode_<k>_seed_<s>.rrd`
/// each (see the crate docs for the entities). A [`RolloutObserver`]: a recording that fails
/// (a folder that cannot be written, a full disk) stops recording and keeps the error for
/// [`finish`](Self::finish), and the evaluation runs on. Each file appears whole: it is written
/// as `.rrd.partial` and renamed when its episode ends.
pub struct EpisodeRecorder {
    dir: PathBuf,
    episodes: usize,
    env: String,
    space: ActionSpace,
    shown: BTreeMap<String, Shown>,
    current: Option<Current>,
    recorded: Vec<RecordedEpisode>,
    error: Option<RecordError>,
}

impl EpisodeRecorder {
    /// A recorder of the first `episodes` episodes in the environment of `spec` into `dir`
    /// (created if missing). A folder that cannot be created, or a feature a recording cannot
    /// show, is kept as [`error`](Self::error) and nothing is recorded.
    pub fn new(dir: &Path, episodes: usize, spec: &EnvSpec) -> Self {
        let mut shown = BTreeMap::new();
        let mut error = std::fs::create_dir_all(dir)
            .err()
            .map(|e| io_err(dir, format!("cannot create the recording folder: {e}")));
        if error.is_none() {
            error = probe_writable(dir).err();
        }
        for f in &spec.features {
            match Shown::of(&f.name, &f.shape) {
                Ok(s) => {
                    shown.insert(f.name.clone(), s);
                }
                Err(e) => {
                    error.get_or_insert(e);
                }
            }
        }
        Self {
            dir: dir.to_path_buf(),
            episodes,
            env: spec.name.clone(),
            space: ActionSpace::for_env(&spec.name),
            shown,
            current: None,
            recorded: Vec::new(),
            error,
        }
    }

    /// Why recording stopped, if it did.
    pub fn error(&self) -> Option<&RecordError> {
        self.error.as_ref()
    }

    /// The episodes recorded, or the error that stopped recording.
    pub fn finish(mut self) -> Result<Vec<RecordedEpisode>> {
        if let Some(c) = self.current.take() {
            drop(c.rec);
            let _ = std::fs::remove_file(&c.partial);
        }
        match self.error {
            Some(e) => Err(e),
            None => Ok(self.recorded),
        }
    }

    /// Runs `f` on the current recording; the first error stops recording.
    fn with(
        &mut self,
        f: impl FnOnce(&mut Current, &Path, &BTreeMap<String, Shown>, ActionSpace) -> Result<()>,
    ) {
        if self.error.is_some() {
            return;
        }
        let Some(c) = self.current.as_mut() else {
            return;
        };
        let file = c.path.clone();
        if let Err(e) = f(c, &file, &self.shown, self.space) {
            self.error = Some(e);
            if let Some(c) = self.current.take() {
                drop(c.rec);
                let _ = std::fs::remove_file(&c.partial);
            }
        }
    }
}

/// Creates and removes a file in `dir`, so that an unwritable folder is found before the
/// first episode.
fn probe_writable(dir: &Path) -> Result<()> {
    let probe = dir.join(".maniflow-record-probe");
    std::fs::write(&probe, b"")
        .map_err(|e| io_err(dir, format!("cannot write in the recording folder: {e}")))?;
    let _ = std::fs::remove_file(&probe);
    Ok(())
}

fn log_err(file: &Path) -> impl Fn(re_sdk::RecordingStreamError) -> RecordError + '_ {
    move |e| io_err(file, e)
}

impl RolloutObserver for EpisodeRecorder {
    fn episode_start(&mut self, index: usize, seed: u64, instruction: Option<&str>) {
        if self.error.is_some() || index >= self.episodes {
            return;
        }
        let path = self.dir.join(format!("episode_{index:03}_seed_{seed}.rrd"));
        let partial = path.with_extension("rrd.partial");
        let opened = re_sdk::RecordingStreamBuilder::new("maniflow")
            .recording_id(format!("{}-episode-{index}-seed-{seed}", self.env))
            .save(&partial)
            .map_err(|e| io_err(&partial, e));
        match opened {
            Ok(rec) => {
                self.current = Some(Current {
                    rec,
                    partial,
                    path,
                    index,
                    seed,
                    actions: Vec::new(),
                    agent_pos: Vec::new(),
                })
            }
            Err(e) => {
                self.error = Some(e);
                return;
            }
        }
        let env = self.env.clone();
        let instruction = instruction.map(str::to_string);
        self.with(|c, file, _, _| {
            let about = format!("{env}, episode {index}, seed {seed}");
            c.rec
                .log_static(
                    "episode",
                    &re_sdk_types::archetypes::TextDocument::new(about),
                )
                .map_err(log_err(file))?;
            if let Some(text) = instruction {
                c.rec
                    .log_static(
                        "instruction",
                        &re_sdk_types::archetypes::TextDocument::new(text),
                    )
                    .map_err(log_err(file))?;
            }
            Ok(())
        });
    }

    fn observation(&mut self, step: usize, obs: &EnvObs) {
        self.with(|c, file, shown, _| {
            c.rec.set_time_sequence("step", step as i64);
            for (name, frame) in &obs.features {
                if let Some(&s) = shown.get(name) {
                    log_tensor(&c.rec, file, &format!("observation/{name}"), s, frame)?;
                }
            }
            if let Some(pos) = obs.get(keys::AGENT_POS) {
                c.agent_pos.push(pos.data.clone());
            }
            Ok(())
        });
    }

    fn policy_call(&mut self, step: usize, chunk: &[Vec<f32>], latency_ms: f64) {
        self.with(|c, file, _, space| {
            c.rec.set_time_sequence("step", step as i64);
            c.rec
                .log(
                    "policy/latency_ms",
                    &re_sdk_types::archetypes::Scalars::single(latency_ms),
                )
                .map_err(log_err(file))?;
            let at = c.agent_pos.last().map(|p| p.as_slice());
            log_path(&c.rec, file, "policy/chunk", space, chunk, at)
        });
    }

    fn action(&mut self, step: usize, action: &[f32], success: bool) {
        self.with(|c, file, _, space| {
            c.rec.set_time_sequence("step", step as i64);
            for (i, v) in action.iter().enumerate() {
                c.rec
                    .log(
                        format!("action/{i}"),
                        &re_sdk_types::archetypes::Scalars::single(*v as f64),
                    )
                    .map_err(log_err(file))?;
            }
            let at = c.agent_pos.last().map(|p| p.as_slice());
            log_path(&c.rec, file, "action/target", space, &[action.to_vec()], at)?;
            // Success is a property of the state after the action.
            c.rec.set_time_sequence("step", step as i64 + 1);
            c.rec
                .log(
                    "success",
                    &re_sdk_types::archetypes::Scalars::single(success as u8 as f64),
                )
                .map_err(log_err(file))?;
            c.actions.push(action.to_vec());
            Ok(())
        });
    }

    fn episode_end(&mut self, index: usize, result: &EpisodeResult) {
        let summary = format!(
            "{}: {} after {} steps ({} waited)",
            self.env,
            if result.success { "success" } else { "failure" },
            result.length,
            result.waited_steps
        );
        self.with(|c, file, _, _| {
            c.rec
                .log_static(
                    "result",
                    &re_sdk_types::archetypes::TextDocument::new(summary),
                )
                .map_err(log_err(file))?;
            c.rec.flush_blocking().map_err(|e| io_err(file, e))
        });
        let Some(c) = self.current.take() else {
            return;
        };
        debug_assert_eq!(c.index, index);
        drop(c.rec);
        match std::fs::rename(&c.partial, &c.path) {
            Ok(()) => self.recorded.push(RecordedEpisode {
                index,
                seed: c.seed,
                path: c.path,
                actions: c.actions,
                agent_pos: c.agent_pos,
                success: result.success,
            }),
            Err(e) => self.error = Some(io_err(&c.path, e)),
        }
    }
}

#[cfg(test)]
mod tests {
    use maniflow::features::FeatureKind;
    use maniflow::rollout::EnvFeature;
    use maniflow::weights::HostTensor;

    use super::*;

    fn spec() -> EnvSpec {
        EnvSpec {
            name: "sim:push".into(),
            features: vec![
                EnvFeature::new("point_cloud", FeatureKind::PointCloud, vec![4, 3]),
                EnvFeature::new("agent_pos", FeatureKind::LowDim, vec![2]),
            ],
            action_dim: 2,
            max_steps: 10,
            control_hz: Some(10.0),
        }
    }

    fn obs(t: f32) -> EnvObs {
        EnvObs::from_features([
            ("point_cloud", HostTensor::new(vec![4, 3], vec![t; 12])),
            ("agent_pos", HostTensor::new(vec![2], vec![t, -t])),
        ])
    }

    /// Drives `rec` through `episodes` episodes of 3 steps.
    fn drive(rec: &mut EpisodeRecorder, episodes: usize) {
        for i in 0..episodes {
            rec.episode_start(i, 40 + i as u64, Some("push it"));
            rec.observation(0, &obs(0.0));
            rec.policy_call(0, &[vec![0.1, 0.2], vec![0.3, 0.4]], 1.5);
            for t in 0..3 {
                rec.action(t, &[0.1 * t as f32, 0.0], t == 2);
                rec.observation(t + 1, &obs(t as f32 + 1.0));
            }
            rec.episode_end(
                i,
                &EpisodeResult {
                    seed: 40 + i as u64,
                    success: true,
                    length: 3,
                    waited_steps: 0,
                },
            );
        }
    }

    #[test]
    fn the_first_episodes_are_recorded_whole() {
        let dir = tempfile::tempdir().unwrap();
        let mut rec = EpisodeRecorder::new(&dir.path().join("rec"), 2, &spec());
        assert!(rec.error().is_none());
        drive(&mut rec, 3);
        let eps = rec.finish().unwrap();
        assert_eq!(eps.len(), 2);
        assert_eq!(eps[1].seed, 41);
        assert_eq!(
            eps[0].actions,
            vec![vec![0.0, 0.0], vec![0.1, 0.0], vec![0.2, 0.0]]
        );
        assert_eq!(eps[0].agent_pos.len(), 4);
        let mut names: Vec<String> = std::fs::read_dir(dir.path().join("rec"))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        assert_eq!(
            names,
            ["episode_000_seed_40.rrd", "episode_001_seed_41.rrd"]
        );
        // An .rrd file starts with Rerun's magic bytes.
        let bytes = std::fs::read(&eps[0].path).unwrap();
        assert_eq!(&bytes[..4], b"RRF2", "{:?}", &bytes[..8.min(bytes.len())]);
    }

    #[test]
    fn an_unwritable_folder_is_kept_as_the_error_and_nothing_fails_meanwhile() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("a-file");
        std::fs::write(&file, b"x").unwrap();
        let mut rec = EpisodeRecorder::new(&file.join("rec"), 2, &spec());
        let e = rec.error().expect("an error").to_string();
        assert!(
            e.contains("a-file") && e.contains("recording folder"),
            "{e}"
        );
        drive(&mut rec, 2);
        let e = rec.finish().unwrap_err().to_string();
        assert!(e.contains("a-file"), "{e}");
        // A feature a recording cannot show is named.
        let mut s = spec();
        s.features[0].shape = vec![2, 2, 2, 2];
        let rec = EpisodeRecorder::new(&dir.path().join("ok"), 1, &s);
        let e = rec.error().expect("an error").to_string();
        assert!(e.contains("`point_cloud`"), "{e}");
    }
}
