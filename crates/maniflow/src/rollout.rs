//! Closed-loop execution: the environment interface, the observation history, chunked action
//! execution (synchronous, or with the world moving while the policy thinks: [`execution`]) and
//! evaluation statistics. Nothing outside this module knows whether an environment is simulated
//! in-process, remote, or a real robot.

pub mod execution;

use std::collections::{BTreeMap, VecDeque};
use std::time::Instant;

use burn::tensor::Device;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::features::{FeatureKind, Transport};
use crate::policy::{Committed, Observation, Policy};
use crate::weights::HostTensor;
use execution::{ChunkPlan, Execution, Smoothness, SmoothnessReport};

/// One observation feature an environment produces (see [`crate::features`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvFeature {
    /// Feature name, e.g. `point_cloud`.
    pub name: String,
    /// Kind.
    pub kind: FeatureKind,
    /// Shape of one frame, e.g. `[512, 3]`.
    pub shape: Vec<usize>,
}

impl EnvFeature {
    /// A feature of `kind` called `name` with frames of `shape`.
    pub fn new(name: &str, kind: FeatureKind, shape: Vec<usize>) -> Self {
        Self {
            name: name.into(),
            kind,
            shape,
        }
    }
}

/// Shapes and limits of an environment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvSpec {
    /// Name, e.g. `sim:push`.
    pub name: String,
    /// The observation features of every frame.
    pub features: Vec<EnvFeature>,
    /// Action dimension.
    pub action_dim: usize,
    /// Episode length limit in control steps.
    pub max_steps: usize,
    /// Control steps per second, where known (converts a latency in milliseconds into control
    /// steps of delay).
    #[serde(default)]
    pub control_hz: Option<f64>,
}

impl EnvSpec {
    /// The feature called `name`.
    pub fn feature(&self, name: &str) -> Option<&EnvFeature> {
        self.features.iter().find(|f| f.name == name)
    }
}

/// One observation of an environment: one frame of each feature, by name.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct EnvObs {
    /// Frames by feature name (point clouds `[points, channels]`, vectors `[dim]`).
    pub features: BTreeMap<String, HostTensor>,
}

impl EnvObs {
    /// An observation of the given `(feature name, frame)` pairs.
    pub fn from_features<S: Into<String>>(
        pairs: impl IntoIterator<Item = (S, HostTensor)>,
    ) -> Self {
        Self {
            features: pairs.into_iter().map(|(k, v)| (k.into(), v)).collect(),
        }
    }

    /// The frame of feature `name`.
    pub fn get(&self, name: &str) -> Option<&HostTensor> {
        self.features.get(name)
    }
}

/// What one control step returns.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvStep {
    /// Observation after the step.
    pub obs: EnvObs,
    /// Whether the task is solved now.
    pub success: bool,
    /// Whether the episode cannot continue (e.g. a forbidden contact).
    pub failed: bool,
}

/// A seeded, episodic manipulation environment.
pub trait Env {
    /// Shapes and limits.
    fn spec(&self) -> EnvSpec;
    /// Starts an episode; the same seed gives the same episode.
    fn reset(&mut self, seed: u64) -> EnvObs;
    /// Applies one action (an end-effector target) and advances one control step.
    fn step(&mut self, action: &[f32]) -> EnvStep;
    /// The current episode's instruction (e.g. "push the block to the left target"), for
    /// language-conditioned policies; `None` for an environment without one.
    fn instruction(&self) -> Option<String> {
        None
    }
}

/// The last `n_obs_steps` observations; at the start of an episode the first observation is
/// repeated, as the training windows pad with the first frame.
#[derive(Debug, Clone)]
pub struct ObsHistory {
    n: usize,
    frames: VecDeque<EnvObs>,
}

impl ObsHistory {
    /// An empty history of length `n`.
    pub fn new(n: usize) -> Self {
        Self {
            n,
            frames: VecDeque::with_capacity(n),
        }
    }

    /// Clears the history and fills it with `obs`.
    pub fn reset(&mut self, obs: EnvObs) {
        self.frames.clear();
        for _ in 0..self.n {
            self.frames.push_back(obs.clone());
        }
    }

    /// Appends the newest observation, dropping the oldest.
    pub fn push(&mut self, obs: EnvObs) {
        if self.frames.is_empty() {
            return self.reset(obs);
        }
        if self.frames.len() == self.n {
            self.frames.pop_front();
        }
        self.frames.push_back(obs);
    }

    /// Appends several observations, oldest first.
    pub fn extend(&mut self, frames: impl IntoIterator<Item = EnvObs>) {
        for f in frames {
            self.push(f);
        }
    }

    /// Replaces the history by `frames` (oldest first): as a reset with the first, then a push
    /// of each of the others, so it keeps the newest `n` (an empty `frames` clears it).
    pub fn replace(&mut self, frames: Vec<EnvObs>) {
        self.frames.clear();
        self.extend(frames);
    }

    /// The newest observation, if any.
    pub fn latest(&self) -> Option<&EnvObs> {
        self.frames.back()
    }

    /// Number of stored frames (equal to `n` once reset).
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// Whether the history is empty.
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// The history as a batch-1 policy input: each feature `[1, n, ...frame shape]`, oldest
    /// frame first (the frames of one history share their shapes; see [`check_frame`]).
    pub fn to_observation(&self) -> Observation {
        let Some(first) = self.frames.front() else {
            return Observation::default();
        };
        Observation::from_features(first.features.iter().map(|(name, frame)| {
            let mut shape = vec![1, self.n];
            shape.extend(&frame.shape);
            let data = self
                .frames
                .iter()
                .flat_map(|f| {
                    f.features
                        .get(name)
                        .map_or(&[][..], |t| &t.data[..])
                        .iter()
                        .copied()
                })
                .collect();
            (name.clone(), HostTensor::new(shape, data))
        }))
    }
}

/// An environment's observation must hold every feature of its spec, in the spec's shape, and
/// keep the shapes of the episode's earlier frames for the whole episode.
pub fn check_frame(obs: &EnvObs, previous: Option<&EnvObs>, spec: &EnvSpec) -> Result<()> {
    for f in &spec.features {
        let expected = previous
            .and_then(|p| p.get(&f.name))
            .map_or(&f.shape, |t| &t.shape);
        let problem = match obs.get(&f.name) {
            None => Some("it is missing".to_string()),
            Some(t)
                if t.shape != *expected || t.data.len() != t.shape.iter().product::<usize>() =>
            {
                Some(format!("shape {:?} with {} values", t.shape, t.data.len()))
            }
            Some(_) => None,
        };
        if let Some(problem) = problem {
            return Err(Error::Evaluation {
                env: spec.name.clone(),
                reason: format!(
                    "observation feature `{}` must be {expected:?} for the whole episode, but \
                     {problem}",
                    f.name
                ),
            });
        }
    }
    Ok(())
}

/// Checks that an environment produces what a policy was trained on: every feature the policy
/// reads, of its kind and frame shape, and the action dimension.
pub fn check_compatible(spec: &EnvSpec, policy: &Policy) -> Result<()> {
    let p = &policy.config.policy;
    let mut problems = Vec::new();
    for f in policy.features().iter() {
        if f.kind.spec().transport() == Transport::Text {
            // Texts come from `Env::instruction` at every reset.
            continue;
        }
        let want = policy.input_feature(f);
        match spec.feature(&f.name) {
            None => problems.push(format!("`{}`: the env does not produce it", f.name)),
            Some(e) if e.kind != f.kind || want.check_frame_shape(&e.shape).is_err() => problems
                .push(format!(
                    "`{}`: env {} {:?} vs checkpoint {} {}",
                    f.name,
                    e.kind.as_str(),
                    e.shape,
                    f.kind.as_str(),
                    want.shape_text()
                )),
            Some(_) => {}
        }
    }
    if spec.action_dim != p.action_dim {
        problems.push(format!(
            "action_dim: env {} vs checkpoint {}",
            spec.action_dim, p.action_dim
        ));
    }
    if problems.is_empty() {
        Ok(())
    } else {
        Err(Error::Shape {
            name: format!("observation of env `{}`", spec.name),
            expected: format!("the checkpoint's shapes ({})", problems.join("; ")),
            got: vec![spec.action_dim],
        })
    }
}

/// How to evaluate.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalSettings {
    /// Episodes.
    pub episodes: usize,
    /// Seed of the first episode; episode i uses `seed + i`.
    pub seed: u64,
    /// Euler steps per policy call.
    pub steps: usize,
    /// Episode length limit (default: the env's).
    pub max_steps: Option<usize>,
    /// Whether the world waits for the policy, and how many control steps a call takes.
    pub execution: Execution,
}

/// Result of one episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeResult {
    /// Episode seed.
    pub seed: u64,
    /// Solved within the limit.
    pub success: bool,
    /// Control steps taken.
    pub length: usize,
    /// Control steps the world stood still waiting for the policy.
    #[serde(default)]
    pub waited_steps: usize,
}

/// Latency statistics of policy calls, in milliseconds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Latency {
    /// Median.
    pub median: f64,
    /// 95th percentile.
    pub p95: f64,
    /// Mean.
    pub mean: f64,
}

/// The evaluation report written as JSON (`maniflow eval --out`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// Environment, e.g. `sim:push`.
    pub env: String,
    /// Episodes run.
    pub episodes: usize,
    /// Episodes solved.
    pub successes: usize,
    /// `successes / episodes`.
    pub success_rate: f64,
    /// Wilson score 95% interval of the success rate.
    pub success_ci95: [f64; 2],
    /// Mean control steps per episode.
    pub mean_episode_length: f64,
    /// Mean over the successful episodes of the control steps to success, the steps the world
    /// waited for the policy included (the time to success); `None` without a success.
    #[serde(default)]
    pub mean_time_to_success: Option<f64>,
    /// Mode and delay of chunk execution.
    #[serde(default)]
    pub execution: Execution,
    /// Handover jumps between chunks and the jerk of the executed actions.
    #[serde(default)]
    pub smoothness: SmoothnessReport,
    /// Latency of one policy call (preprocessing, encoding, sampling).
    pub latency_ms: Latency,
    /// Policy calls made.
    pub policy_calls: usize,
    /// Seed of the first episode.
    pub seed: u64,
    /// Euler steps per call.
    pub steps: usize,
    /// Per-episode results.
    pub per_episode: Vec<EpisodeResult>,
}

/// Wilson score interval for `k` successes in `n` trials at 95% (z = 1.96).
pub fn wilson_interval(k: usize, n: usize) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let z = 1.96f64;
    let n_f = n as f64;
    let p = k as f64 / n_f;
    let denom = 1.0 + z * z / n_f;
    let centre = (p + z * z / (2.0 * n_f)) / denom;
    let half = z * (p * (1.0 - p) / n_f + z * z / (4.0 * n_f * n_f)).sqrt() / denom;
    [(centre - half).max(0.0), (centre + half).min(1.0)]
}

/// Median, 95th percentile and mean of `xs`.
pub fn latency_stats(xs: &[f64]) -> Latency {
    if xs.is_empty() {
        return Latency {
            median: 0.0,
            p95: 0.0,
            mean: 0.0,
        };
    }
    let mut v = xs.to_vec();
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let q = |f: f64| v[((v.len() - 1) as f64 * f).round() as usize];
    Latency {
        median: q(0.5),
        p95: q(0.95),
        mean: v.iter().sum::<f64>() / v.len() as f64,
    }
}

/// What a rollout shows as it runs: each episode's observations, policy calls and executed
/// actions, in order (for recordings and progress lines). Every method defaults to ignoring
/// what it is given; `()` ignores everything. An observer cannot stop the rollout: one that
/// can fail (a recording) keeps its error for later, so that the evaluation is not lost.
pub trait RolloutObserver {
    /// Episode `index` starts from `seed`; `instruction` is the environment's, if it has one.
    fn episode_start(&mut self, index: usize, seed: u64, instruction: Option<&str>) {
        let _ = (index, seed, instruction);
    }
    /// The observation at control step `step` (0: after the reset; `step`: after `step`
    /// actions).
    fn observation(&mut self, step: usize, obs: &EnvObs) {
        let _ = (step, obs);
    }
    /// A policy call asked at control step `step` returned `chunk` (the actions from the
    /// observation's time on, `[len][action_dim]`) after `latency_ms`.
    fn policy_call(&mut self, step: usize, chunk: &[Vec<f32>], latency_ms: f64) {
        let _ = (step, chunk, latency_ms);
    }
    /// `action` was executed at control step `step`; `success`: the task is solved after it.
    fn action(&mut self, step: usize, action: &[f32], success: bool) {
        let _ = (step, action, success);
    }
    /// Episode `index` ended with `result`.
    fn episode_end(&mut self, index: usize, result: &EpisodeResult) {
        let _ = (index, result);
    }
}

impl RolloutObserver for () {}

/// The observer behind the reference.
impl<T: RolloutObserver + ?Sized> RolloutObserver for &mut T {
    fn episode_start(&mut self, index: usize, seed: u64, instruction: Option<&str>) {
        (**self).episode_start(index, seed, instruction);
    }
    fn observation(&mut self, step: usize, obs: &EnvObs) {
        (**self).observation(step, obs);
    }
    fn policy_call(&mut self, step: usize, chunk: &[Vec<f32>], latency_ms: f64) {
        (**self).policy_call(step, chunk, latency_ms);
    }
    fn action(&mut self, step: usize, action: &[f32], success: bool) {
        (**self).action(step, action, success);
    }
    fn episode_end(&mut self, index: usize, result: &EpisodeResult) {
        (**self).episode_end(index, result);
    }
}

/// The observer, if there is one.
impl<T: RolloutObserver> RolloutObserver for Option<T> {
    fn episode_start(&mut self, index: usize, seed: u64, instruction: Option<&str>) {
        if let Some(o) = self {
            o.episode_start(index, seed, instruction);
        }
    }
    fn observation(&mut self, step: usize, obs: &EnvObs) {
        if let Some(o) = self {
            o.observation(step, obs);
        }
    }
    fn policy_call(&mut self, step: usize, chunk: &[Vec<f32>], latency_ms: f64) {
        if let Some(o) = self {
            o.policy_call(step, chunk, latency_ms);
        }
    }
    fn action(&mut self, step: usize, action: &[f32], success: bool) {
        if let Some(o) = self {
            o.action(step, action, success);
        }
    }
    fn episode_end(&mut self, index: usize, result: &EpisodeResult) {
        if let Some(o) = self {
            o.episode_end(index, result);
        }
    }
}

/// Both observers, the first first.
impl<A: RolloutObserver, B: RolloutObserver> RolloutObserver for (A, B) {
    fn episode_start(&mut self, index: usize, seed: u64, instruction: Option<&str>) {
        self.0.episode_start(index, seed, instruction);
        self.1.episode_start(index, seed, instruction);
    }
    fn observation(&mut self, step: usize, obs: &EnvObs) {
        self.0.observation(step, obs);
        self.1.observation(step, obs);
    }
    fn policy_call(&mut self, step: usize, chunk: &[Vec<f32>], latency_ms: f64) {
        self.0.policy_call(step, chunk, latency_ms);
        self.1.policy_call(step, chunk, latency_ms);
    }
    fn action(&mut self, step: usize, action: &[f32], success: bool) {
        self.0.action(step, action, success);
        self.1.action(step, action, success);
    }
    fn episode_end(&mut self, index: usize, result: &EpisodeResult) {
        self.0.episode_end(index, result);
        self.1.episode_end(index, result);
    }
}

/// Runs `settings.episodes` closed-loop episodes: keeps the observation history, executes
/// each predicted chunk as `settings.execution` says (the world waiting for every call, or
/// moving on while the policy computes: [`execution`]), re-plans, stops at success, failure or
/// the length limit. `observer` sees every observation, call and action as they happen.
pub fn evaluate(
    env: &mut dyn Env,
    policy: &Policy,
    settings: &EvalSettings,
    device: &Device,
    observer: &mut dyn RolloutObserver,
) -> Result<EvalReport> {
    let spec = env.spec();
    check_compatible(&spec, policy)?;
    if settings.episodes == 0 {
        return Err(Error::config("episodes", "must be at least 1"));
    }
    let p = &policy.config.policy;
    let plan = ChunkPlan::new(
        settings.execution,
        p.horizon - p.n_obs_steps + 1,
        p.executed_actions(),
    )?;
    let max_steps = settings.max_steps.unwrap_or(spec.max_steps);
    let mut history = ObsHistory::new(p.n_obs_steps);
    let mut latencies = Vec::new();
    let mut smoothness = Smoothness::default();
    let mut results = Vec::with_capacity(settings.episodes);
    for i in 0..settings.episodes {
        let seed = settings.seed + i as u64;
        let first = env.reset(seed);
        check_frame(&first, None, &spec)?;
        observer.episode_start(i, seed, env.instruction().as_deref());
        observer.observation(0, &first);
        history.reset(first);
        // Features sent as text get the episode's instruction.
        let mut texts = Vec::new();
        for f in policy.features().texts() {
            let text = env.instruction().ok_or_else(|| Error::Evaluation {
                env: spec.name.clone(),
                reason: format!(
                    "the policy reads an instruction (feature `{}`) but the environment gives \
                     none",
                    f.name
                ),
            })?;
            texts.push((f.name.clone(), text));
        }
        // The active chunk (actions from the observation it was computed from on) and the
        // index of its next action; a chunk computed but not arrived yet, with the step it
        // arrives at.
        let mut chunk: Vec<Vec<f32>> = Vec::new();
        let mut next = 0;
        let mut pending: Option<(Vec<Vec<f32>>, usize)> = None;
        let mut executed: Vec<Vec<f32>> = Vec::new();
        let (mut success, mut length, mut waited) = (false, 0, 0);
        while length < max_steps {
            if pending.as_ref().is_some_and(|(_, at)| *at == length) {
                let (new, _) = pending.take().expect("pending chunk");
                next = plan.first_index(false);
                if let Some(last) = executed.last() {
                    smoothness.handover(last, &new[next]);
                }
                chunk = new;
            }
            let first_call = chunk.is_empty();
            if first_call || (next == plan.horizon && pending.is_none()) {
                let mut obs = history.to_observation();
                for (name, text) in &texts {
                    obs = obs.with_text(name.clone(), text.clone());
                }
                // In real-time chunking the new chunk continues the rest of the current one.
                let committed = match plan.execution.mode.realtime() {
                    Some(mode) if !first_call && next < chunk.len() => Some(Committed {
                        actions: HostTensor::new(
                            vec![1, chunk.len() - next, spec.action_dim],
                            chunk[next..].concat(),
                        ),
                        delay: plan.execution.delay,
                        mode,
                    }),
                    _ => None,
                };
                let t0 = Instant::now();
                let pred = policy.predict_continuing(
                    &obs,
                    None,
                    committed.as_ref(),
                    settings.steps,
                    seed.wrapping_mul(1_000_003).wrapping_add(length as u64),
                    device,
                )?;
                let latency_ms = t0.elapsed().as_secs_f64() * 1e3;
                latencies.push(latency_ms);
                waited += plan.waits(first_call);
                // The actions from the observation's time on.
                let new: Vec<Vec<f32>> = pred
                    .action_pred
                    .data
                    .chunks(spec.action_dim)
                    .skip(p.n_obs_steps - 1)
                    .map(|c| c.to_vec())
                    .collect();
                observer.policy_call(length, &new, latency_ms);
                let start = plan.first_index(first_call);
                if start == 0 {
                    if let Some(last) = executed.last() {
                        smoothness.handover(last, &new[0]);
                    }
                    chunk = new;
                    next = 0;
                } else {
                    // The world executes the old chunk while the policy computes.
                    pending = Some((new, length + start));
                }
            }
            let action = chunk[next].clone();
            next += 1;
            let step = env.step(&action);
            observer.action(length, &action, step.success);
            executed.push(action);
            length += 1;
            check_frame(&step.obs, history.latest(), &spec)?;
            observer.observation(length, &step.obs);
            history.push(step.obs);
            if step.success {
                success = true;
                break;
            }
            if step.failed {
                break;
            }
        }
        smoothness.episode(&executed);
        let r = EpisodeResult {
            seed,
            success,
            length,
            waited_steps: waited,
        };
        observer.episode_end(i, &r);
        results.push(r);
    }
    let successes = results.iter().filter(|r| r.success).count();
    let n = results.len();
    let to_success: Vec<f64> = results
        .iter()
        .filter(|r| r.success)
        .map(|r| (r.length + r.waited_steps) as f64)
        .collect();
    Ok(EvalReport {
        env: spec.name,
        episodes: n,
        successes,
        success_rate: successes as f64 / n as f64,
        success_ci95: wilson_interval(successes, n),
        mean_episode_length: results.iter().map(|r| r.length as f64).sum::<f64>() / n as f64,
        mean_time_to_success: (!to_success.is_empty())
            .then(|| to_success.iter().sum::<f64>() / to_success.len() as f64),
        execution: settings.execution,
        smoothness: smoothness.report(),
        latency_ms: latency_stats(&latencies),
        policy_calls: latencies.len(),
        seed: settings.seed,
        steps: settings.steps,
        per_episode: results,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_known_values() {
        // 18 / 20: Wilson 95% interval is [0.699, 0.972].
        let [lo, hi] = wilson_interval(18, 20);
        assert!(
            (lo - 0.6990).abs() < 1e-3 && (hi - 0.9721).abs() < 1e-3,
            "{lo} {hi}"
        );
        let [lo, hi] = wilson_interval(0, 10);
        assert_eq!(lo, 0.0);
        assert!((hi - 0.2775).abs() < 1e-3);
    }

    fn frame(points: usize, v: f32) -> EnvObs {
        EnvObs::from_features([
            (
                "point_cloud",
                HostTensor::new(vec![points, 3], vec![v; points * 3]),
            ),
            ("agent_pos", HostTensor::new(vec![1], vec![v])),
        ])
    }

    #[test]
    fn history_pads_with_first_frame_then_slides() {
        let mut h = ObsHistory::new(2);
        h.reset(frame(1, 1.0));
        assert_eq!(
            h.to_observation().get("agent_pos").unwrap().data,
            vec![1.0, 1.0]
        );
        h.push(frame(1, 2.0));
        h.push(frame(1, 3.0));
        let obs = h.to_observation();
        assert_eq!(obs.get("agent_pos").unwrap().data, vec![2.0, 3.0]);
        assert_eq!(obs.get("agent_pos").unwrap().shape, vec![1, 2, 1]);
        assert_eq!(obs.get("point_cloud").unwrap().shape, vec![1, 2, 1, 3]);
    }

    /// Issue 10, class 2: an env whose cloud changes size mid-episode, or that leaves out a
    /// feature of its spec, is an error, not a panic.
    #[test]
    fn a_frame_that_changes_shape_is_an_error() {
        let spec = EnvSpec {
            name: "sim:test".into(),
            features: vec![
                EnvFeature::new("point_cloud", FeatureKind::PointCloud, vec![2, 3]),
                EnvFeature::new("agent_pos", FeatureKind::LowDim, vec![1]),
            ],
            action_dim: 1,
            max_steps: 5,
            control_hz: None,
        };
        assert!(check_frame(&frame(2, 0.0), None, &spec).is_ok());
        assert!(check_frame(&frame(2, 0.0), Some(&frame(2, 0.0)), &spec).is_ok());
        let e = check_frame(&frame(3, 0.0), Some(&frame(2, 0.0)), &spec)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("sim:test") && e.contains("point_cloud") && e.contains("whole episode"),
            "{e}"
        );
        let mut missing = frame(2, 0.0);
        missing.features.remove("agent_pos");
        let e = check_frame(&missing, None, &spec).unwrap_err().to_string();
        assert!(e.contains("agent_pos") && e.contains("missing"), "{e}");
    }

    #[test]
    fn latency_quantiles() {
        let xs: Vec<f64> = (1..=100).map(|i| i as f64).collect();
        let l = latency_stats(&xs);
        assert_eq!(l.median, 51.0);
        assert_eq!(l.p95, 95.0);
        assert!((l.mean - 50.5).abs() < 1e-12);
    }

    /// A point that moves by 0.1 x each action, observed as a cloud around it and its
    /// position with the step count; records every observation and action.
    struct Walk {
        pos: [f32; 2],
        t: usize,
        observations: Vec<EnvObs>,
        actions: Vec<Vec<f32>>,
    }

    impl Walk {
        fn new() -> Self {
            Self {
                pos: [0.0; 2],
                t: 0,
                observations: Vec::new(),
                actions: Vec::new(),
            }
        }

        fn observe(&mut self) -> EnvObs {
            let (x, y, t) = (self.pos[0], self.pos[1], self.t as f32 * 0.05);
            let cloud: Vec<f32> = (0..48)
                .flat_map(|k| {
                    let k = k as f32;
                    [x + 0.01 * k, y - 0.02 * k, t + 0.003 * k]
                })
                .collect();
            let obs = EnvObs::from_features([
                ("point_cloud", HostTensor::new(vec![48, 3], cloud)),
                ("agent_pos", HostTensor::new(vec![3], vec![x, y, t])),
            ]);
            self.observations.push(obs.clone());
            obs
        }
    }

    impl Env for Walk {
        fn spec(&self) -> EnvSpec {
            EnvSpec {
                name: "test:walk".into(),
                features: vec![
                    EnvFeature::new("point_cloud", FeatureKind::PointCloud, vec![48, 3]),
                    EnvFeature::new("agent_pos", FeatureKind::LowDim, vec![3]),
                ],
                action_dim: 2,
                max_steps: 20,
                control_hz: Some(10.0),
            }
        }

        fn reset(&mut self, _seed: u64) -> EnvObs {
            *self = Self::new();
            self.observe()
        }

        fn step(&mut self, action: &[f32]) -> EnvStep {
            self.pos[0] += 0.1 * action[0];
            self.pos[1] += 0.1 * action[1];
            self.t += 1;
            self.actions.push(action.to_vec());
            EnvStep {
                obs: self.observe(),
                success: false,
                failed: false,
            }
        }
    }

    /// The tiny policy with chunks of 8 actions (7 from the current observation on), identity
    /// normalisers and non-trivial weights.
    fn walker_policy() -> Policy {
        walker_policy_with(&[])
    }

    /// [`walker_policy`] with more config overrides.
    fn walker_policy_with(sets: &[&str]) -> Policy {
        use burn::module::Module;
        let mut sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        sets.insert(0, "policy.horizon=8".into());
        let config = crate::Config::load("tiny", &sets).unwrap();
        let normalizer = crate::data::Normalizer::identity([
            ("point_cloud", 3),
            ("agent_pos", 3),
            ("action", 2),
        ]);
        let net = crate::PolicyNet::new(&config, &Device::flex())
            .map(&mut crate::weights::tests_support::Perturb { std: 0.3, seed: 4 });
        Policy::new(config, normalizer, net)
    }

    /// One 1-step episode from seed 7, executed as `execution` says.
    fn one_episode(execution: Execution) -> EvalSettings {
        EvalSettings {
            episodes: 1,
            seed: 7,
            steps: 1,
            max_steps: None,
            execution,
        }
    }

    fn run(policy: &Policy, execution: Execution) -> (EvalReport, Walk) {
        let mut env = Walk::new();
        let settings = one_episode(execution);
        let report = evaluate(&mut env, policy, &settings, &Device::flex(), &mut ()).unwrap();
        (report, env)
    }

    /// The chunk a call at step `t` computes: from the observations up to step `t`, with the
    /// rollout's seed for that step (actions from the observation's time on).
    fn chunk_at(policy: &Policy, env: &Walk, t: usize) -> Vec<Vec<f32>> {
        let mut h = ObsHistory::new(2);
        h.reset(env.observations[0].clone());
        for obs in &env.observations[1..=t] {
            h.push(obs.clone());
        }
        let seed = 7u64.wrapping_mul(1_000_003).wrapping_add(t as u64);
        let pred = policy
            .predict(&h.to_observation(), None, 1, seed, &Device::flex())
            .unwrap();
        pred.action_pred
            .data
            .chunks(2)
            .skip(1)
            .map(|c| c.to_vec())
            .collect()
    }

    /// Issue 28: in async execution the world keeps executing the old chunk for `delay` steps
    /// while the policy computes from the observation taken when it was asked; the new chunk
    /// then takes over at its action `delay`. Sync execution is the old schedule (3 actions
    /// per call, each chunk from a fresh observation); with a delay the world waits instead.
    #[test]
    fn async_execution_runs_the_old_chunk_while_the_policy_computes() {
        use execution::ExecutionMode;
        let policy = walker_policy();
        let sync = |delay| Execution {
            mode: ExecutionMode::Sync,
            delay,
        };
        let (report, walk) = run(&policy, sync(0));
        // Calls at steps 0, 3, .., 18; each chunk executed from its start.
        assert_eq!((report.policy_calls, report.per_episode[0].length), (7, 20));
        assert_eq!(report.per_episode[0].waited_steps, 0);
        assert_eq!(report.smoothness.handovers, 6);
        for t in [0, 3, 6] {
            let chunk = chunk_at(&policy, &walk, t);
            assert_eq!(
                &walk.actions[t..t + 3],
                &chunk[..3],
                "sync chunk of step {t}"
            );
        }
        let (waiting, _) = run(&policy, sync(2));
        assert_eq!(waiting.per_episode[0].waited_steps, 14);
        let (report, walk) = run(
            &policy,
            Execution {
                mode: ExecutionMode::Async,
                delay: 2,
            },
        );
        // Still one call per 3 steps; only the first waits.
        assert_eq!(
            (report.policy_calls, report.per_episode[0].waited_steps),
            (7, 2)
        );
        // The call of step 18 would arrive at step 20, after the episode's end.
        assert_eq!(report.smoothness.handovers, 5);
        let a = chunk_at(&policy, &walk, 0);
        let b = chunk_at(&policy, &walk, 3);
        let c = chunk_at(&policy, &walk, 6);
        // Steps 0-4 from the first chunk (3 and 4 while the second is computed), step 5-7 from
        // the second from its action 2 on, steps 8.. from the third from its action 2 on.
        assert_eq!(&walk.actions[0..5], &a[0..5]);
        assert_eq!(&walk.actions[5..8], &b[2..5]);
        assert_eq!(&walk.actions[8..11], &c[2..5]);
        assert_ne!(walk.actions[3], b[0], "the second chunk's start is skipped");
        // The handover jump at step 5 is between the first chunk's action 4 and the second's 2.
        let jump = |x: &[f32], y: &[f32]| {
            x.iter()
                .zip(y)
                .map(|(p, q)| ((p - q) as f64).powi(2))
                .sum::<f64>()
                .sqrt()
        };
        assert!(report.smoothness.max_jump >= jump(&a[4], &b[2]) - 1e-9);
        // A delay the chunks cannot cover is refused, naming the flag.
        let mut env = Walk::new();
        let settings = one_episode(Execution {
            mode: ExecutionMode::Async,
            delay: 4,
        });
        let e = evaluate(&mut env, &policy, &settings, &Device::flex(), &mut ())
            .unwrap_err()
            .to_string();
        assert!(e.contains("`delay`") && e.contains("at least 8"), "{e}");
    }

    /// Issue 29: an observer sees every observation, call and executed action of the episode,
    /// in order: what a recording logs.
    #[test]
    fn an_observer_sees_every_step_of_the_episode() {
        #[derive(Default)]
        struct Seen {
            starts: Vec<(usize, u64)>,
            observations: Vec<usize>,
            calls: Vec<(usize, usize)>,
            actions: Vec<(usize, Vec<f32>)>,
            ends: Vec<EpisodeResult>,
        }
        impl RolloutObserver for Seen {
            fn episode_start(&mut self, index: usize, seed: u64, _: Option<&str>) {
                self.starts.push((index, seed));
            }
            fn observation(&mut self, step: usize, _: &EnvObs) {
                self.observations.push(step);
            }
            fn policy_call(&mut self, step: usize, chunk: &[Vec<f32>], latency_ms: f64) {
                assert!(latency_ms >= 0.0);
                self.calls.push((step, chunk.len()));
            }
            fn action(&mut self, step: usize, action: &[f32], _: bool) {
                self.actions.push((step, action.to_vec()));
            }
            fn episode_end(&mut self, _: usize, result: &EpisodeResult) {
                self.ends.push(result.clone());
            }
        }
        let policy = walker_policy();
        let mut env = Walk::new();
        let settings = one_episode(Execution::default());
        let mut seen = Seen::default();
        let report = evaluate(&mut env, &policy, &settings, &Device::flex(), &mut seen).unwrap();
        assert_eq!(seen.starts, vec![(0, 7)]);
        assert_eq!(seen.ends, report.per_episode);
        let len = report.per_episode[0].length;
        assert_eq!(seen.observations, (0..=len).collect::<Vec<_>>());
        // Calls every 3 steps, each with the 7 actions from the observation on.
        assert_eq!(seen.calls.len(), report.policy_calls);
        assert_eq!(seen.calls[..3], [(0, 7), (3, 7), (6, 7)]);
        let executed: Vec<Vec<f32>> = seen.actions.iter().map(|(_, a)| a.clone()).collect();
        assert_eq!(executed, env.actions);
        assert!(seen.actions.iter().enumerate().all(|(i, (t, _))| *t == i));
    }

    /// `n_action_steps` may reach past the chunk from the observation on (8 of a horizon of 8
    /// with 2 observations: 7 executed): the rollout executes what the chunk holds.
    #[test]
    fn a_chunk_shorter_than_n_action_steps_is_executed_whole() {
        let policy = walker_policy_with(&["policy.n_action_steps=8"]);
        let (report, walk) = run(&policy, Execution::default());
        // Calls at steps 0, 7 and 14 of the 20.
        assert_eq!(report.policy_calls, 3);
        let chunk = chunk_at(&policy, &walk, 7);
        assert_eq!(&walk.actions[7..14], &chunk[..7]);
    }
}
