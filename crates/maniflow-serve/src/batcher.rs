//! Dynamic batching: connection threads hand their observation to the inference threads, which
//! run every request that arrives within a short window (or until a batch fills) as one
//! batched forward pass and hand each connection its own rows back. A policy whose passes run
//! on one thread (a small DiT-X on the CPU engine) gets one inference thread per core by
//! default ([`BatchConfig::workers`]), each forming its own batches; any other policy gets one,
//! which runs on every core itself.
//!
//! Each request's noise is drawn from its own seed exactly as a batch-1 `Policy::predict`
//! draws it, so a reply does not depend on which other requests shared its batch (up to the
//! rounding of a batched matrix product).

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, Instant};

use burn::tensor::Device;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};

use maniflow::features::FeatureValue;
use maniflow::policy::{Committed, RealtimeMode};
use maniflow::weights::HostTensor;
use maniflow::{Observation, Policy, Prediction};

use crate::metrics::Metrics;

/// How requests are grouped into batches.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BatchConfig {
    /// Most requests in one forward pass. On the CPU a batch costs about as much per request as
    /// one request alone, so a big batch only makes its requests wait for each other: 8 keeps
    /// the 64-client p99 under 100 ms at the same throughput as 64 (docs/notes/server.md,
    /// "Batch size and tail latency").
    pub max_batch: usize,
    /// How long the first request of a batch waits for others. It waits only while fewer
    /// requests are gathered than connections are open: a lone client never waits.
    pub window: Duration,
    /// Most requests waiting for the inference thread; beyond it a request is refused as busy.
    pub max_queue: usize,
    /// Inference threads for a policy whose passes run on one thread (0, the default: one per
    /// core); other policies use one, which runs on every core itself.
    pub workers: usize,
}

impl Default for BatchConfig {
    fn default() -> Self {
        Self {
            max_batch: 8,
            window: Duration::from_millis(2),
            max_queue: 256,
            workers: 0,
        }
    }
}

/// One observation to act on, with the seed of its noise and its step count (`None`: the
/// server's), and when it was submitted.
struct Job {
    obs: Observation,
    seed: u64,
    steps: Option<usize>,
    /// The committed actions the chunk continues (real-time chunking), batch 1.
    committed: Option<Committed>,
    submitted: Instant,
    reply: SyncSender<Result<(Prediction, Timing), String>>,
}

/// Where a request's time went on the server, in milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Timing {
    /// From submission to the start of its batch (the batching window and the batches ahead).
    pub queue_ms: f64,
    /// The batch's inference.
    pub infer_ms: f64,
}

/// Why a request got no prediction.
#[derive(Debug, thiserror::Error)]
pub enum SubmitError {
    /// The queue is full (back-pressure): the client should retry later.
    #[error("server busy: {queued} requests are waiting for inference (limit {limit}); retry")]
    Busy {
        /// Requests queued when this one arrived.
        queued: usize,
        /// `max_queue`.
        limit: usize,
    },
    /// Inference failed for this observation.
    #[error("inference failed: {0}")]
    Failed(String),
    /// The inference thread has stopped (server shutting down).
    #[error("the server is shutting down")]
    Stopped,
}

/// The handle connection threads submit to. Cloning is cheap; the inference thread ends when
/// every handle is dropped.
#[derive(Clone)]
pub struct Batcher {
    tx: SyncSender<Job>,
    queued: Arc<AtomicUsize>,
    limit: usize,
}

impl Batcher {
    /// Starts the inference threads for `policy` (shared with the server, which may swap it),
    /// sampling with `steps` Euler steps (read at every batch).
    pub fn start(
        policy: Arc<RwLock<Policy>>,
        steps: Arc<AtomicUsize>,
        device: Device,
        cfg: BatchConfig,
        metrics: Arc<Metrics>,
    ) -> Self {
        let (tx, rx) = mpsc::sync_channel(cfg.max_queue.max(1));
        let rx = Arc::new(Mutex::new(rx));
        let queued = Arc::new(AtomicUsize::new(0));
        let running = Arc::new(AtomicUsize::new(0));
        let single = {
            let p = policy.read().unwrap_or_else(|e| e.into_inner());
            p.engine(&device)
                .is_some_and(|e| e.ditx.is_single_threaded())
        };
        let workers = match (single, cfg.workers) {
            (false, _) => 1,
            (true, 0) => std::thread::available_parallelism().map_or(1, |n| n.get()),
            (true, n) => n,
        };
        for i in 0..workers {
            let (rx, policy, steps, device) =
                (rx.clone(), policy.clone(), steps.clone(), device.clone());
            let load = Load {
                queued: queued.clone(),
                running: running.clone(),
                metrics: metrics.clone(),
            };
            std::thread::Builder::new()
                .name(format!("maniflow-infer-{i}"))
                .spawn(move || run(&rx, &policy, &steps, &device, cfg, &load))
                .expect("an inference thread starts (a few threads at server start)");
        }
        Self {
            tx,
            queued,
            limit: cfg.max_queue,
        }
    }

    /// Predicts for `obs` (batch 1) with noise drawn from `seed` and `steps` sampling steps
    /// (`None`: the server's current count), waiting for the reply.
    pub fn predict(
        &self,
        obs: Observation,
        seed: u64,
        steps: Option<usize>,
        committed: Option<Committed>,
    ) -> Result<(Prediction, Timing), SubmitError> {
        let (reply, answer) = mpsc::sync_channel(1);
        let queued = self.queued.fetch_add(1, Ordering::SeqCst);
        if queued >= self.limit {
            self.queued.fetch_sub(1, Ordering::SeqCst);
            return Err(SubmitError::Busy {
                queued,
                limit: self.limit,
            });
        }
        let job = Job {
            obs,
            seed,
            steps,
            committed,
            submitted: Instant::now(),
            reply,
        };
        match self.tx.try_send(job) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                self.queued.fetch_sub(1, Ordering::SeqCst);
                return Err(SubmitError::Busy {
                    queued,
                    limit: self.limit,
                });
            }
            Err(TrySendError::Disconnected(_)) => {
                self.queued.fetch_sub(1, Ordering::SeqCst);
                return Err(SubmitError::Stopped);
            }
        }
        match answer.recv() {
            Ok(Ok(p)) => Ok(p),
            Ok(Err(e)) => Err(SubmitError::Failed(e)),
            Err(_) => Err(SubmitError::Stopped),
        }
    }
}

/// What the inference threads share about the requests in the system.
struct Load {
    /// Submitted, not yet taken into a batch.
    queued: Arc<AtomicUsize>,
    /// Taken into a batch that is running.
    running: Arc<AtomicUsize>,
    /// Open connections (`active`) and the batch-size histogram.
    metrics: Arc<Metrics>,
}

/// One inference thread: wait for a first job, gather more for up to `window`, run them. The
/// receiver is held while a batch is gathered, so that threads take turns forming batches.
fn run(
    rx: &Mutex<Receiver<Job>>,
    policy: &RwLock<Policy>,
    steps: &AtomicUsize,
    device: &Device,
    cfg: BatchConfig,
    load: &Load,
) {
    loop {
        let jobs = {
            let rx = rx.lock().unwrap_or_else(|e| e.into_inner());
            match gather(&rx, cfg, load) {
                Some(jobs) => jobs,
                None => return,
            }
        };
        let n = jobs.len();
        load.queued.fetch_sub(n, Ordering::SeqCst);
        {
            let policy = policy.read().unwrap_or_else(|e| e.into_inner());
            let default_steps = steps.load(Ordering::Relaxed);
            for (steps, group) in group_by_steps_and_shape(jobs, default_steps) {
                load.metrics.batch(group.len());
                let started = Instant::now();
                let results = predict_group(&policy, &group, steps, device);
                let infer_ms = started.elapsed().as_secs_f64() * 1e3;
                for (job, result) in group.into_iter().zip(results) {
                    let timing = Timing {
                        queue_ms: started.duration_since(job.submitted).as_secs_f64() * 1e3,
                        infer_ms,
                    };
                    let _ = job.reply.send(result.map(|p| (p, timing)));
                }
            }
        }
        load.running.fetch_sub(n, Ordering::SeqCst);
    }
}

/// The next batch: a first job (waiting for it), then every job already waiting, then more for
/// up to `window` while some open connection could still send one (each connection has at most
/// one request in flight, so connections whose request runs in another batch cannot). `None`
/// once every sender is gone.
fn gather(rx: &Receiver<Job>, cfg: BatchConfig, load: &Load) -> Option<Vec<Job>> {
    let mut jobs = vec![rx.recv().ok()?];
    let deadline = Instant::now() + cfg.window;
    loop {
        while jobs.len() < cfg.max_batch {
            match rx.try_recv() {
                Ok(job) => jobs.push(job),
                Err(_) => break,
            }
        }
        let open = load.metrics.active.load(Ordering::Relaxed);
        let elsewhere = load.running.load(Ordering::SeqCst);
        if jobs.len() >= cfg.max_batch.min(open.saturating_sub(elsewhere)) {
            break;
        }
        let left = deadline.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left) {
            Ok(job) => jobs.push(job),
            Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => break,
        }
    }
    load.running.fetch_add(jobs.len(), Ordering::SeqCst);
    Some(jobs)
}

/// What decides whether two requests run as one batch: the step count, every feature's
/// name and its tensor's shape (`None` for a text, which stacks whatever it says), and the
/// committed prefix's mode, delay and length.
type StackKey = (
    usize,
    Vec<(String, Option<Vec<usize>>)>,
    Option<(RealtimeMode, usize, usize)>,
);

/// Jobs that run as one batch (same step count, same feature shapes), in arrival order, with
/// their step count (`default_steps` for jobs that ask for none).
fn group_by_steps_and_shape(jobs: Vec<Job>, default_steps: usize) -> Vec<(usize, Vec<Job>)> {
    let mut groups: BTreeMap<StackKey, Vec<Job>> = BTreeMap::new();
    for job in jobs {
        let shapes = job
            .obs
            .features
            .iter()
            .map(|(k, v)| (k.clone(), v.tensor().map(|t| t.shape.clone())))
            .collect();
        let steps = job.steps.unwrap_or(default_steps);
        let committed = job
            .committed
            .as_ref()
            .map(|c| (c.mode, c.delay, c.actions.shape[1]));
        groups
            .entry((steps, shapes, committed))
            .or_default()
            .push(job);
    }
    groups
        .into_iter()
        .map(|((steps, _, _), jobs)| (steps, jobs))
        .collect()
}

/// One prediction per job: the group as one batch, or each job alone when the batch fails (so
/// that one bad observation fails only its own request).
fn predict_group(
    policy: &Policy,
    group: &[Job],
    steps: usize,
    device: &Device,
) -> Vec<Result<Prediction, String>> {
    let one = |job: &Job| {
        let noise = noise_of(policy, job.seed);
        policy
            .predict_continuing(
                &job.obs,
                Some(&noise),
                job.committed.as_ref(),
                steps,
                job.seed,
                device,
            )
            .map_err(|e| e.to_string())
    };
    if group.len() == 1 {
        return vec![one(&group[0])];
    }
    let obs = stack(group.iter().map(|j| &j.obs));
    let noise = stack_tensors(group.iter().map(|j| noise_of(policy, j.seed)));
    // The group shares the committed prefix's mode, delay and length (its stack key).
    let committed = group[0].committed.as_ref().map(|first| Committed {
        actions: stack_tensors(
            group
                .iter()
                .filter_map(|j| j.committed.as_ref().map(|c| c.actions.clone())),
        ),
        ..first.clone()
    });
    match policy.predict_continuing(&obs, Some(&noise), committed.as_ref(), steps, 0, device) {
        Ok(pred) => split(&pred, group.len()).into_iter().map(Ok).collect(),
        Err(_) => group.iter().map(one).collect(),
    }
}

/// The noise batch-1 `Policy::predict` draws from `seed`, `[1, horizon, action_dim]`.
fn noise_of(policy: &Policy, seed: u64) -> HostTensor {
    let p = &policy.config.policy;
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    HostTensor::new(
        vec![1, p.horizon, p.action_dim],
        (0..p.horizon * p.action_dim)
            .map(|_| StandardNormal.sample(&mut rng))
            .collect(),
    )
}

/// Concatenates batch-1 observations with equal shapes along the batch axis. Texts
/// (instructions) are concatenated too: one per row when every observation carries one (a mix
/// fails the batch, and each job is then predicted alone with its own error).
fn stack<'a>(obs: impl Iterator<Item = &'a Observation>) -> Observation {
    let mut out: BTreeMap<String, FeatureValue> = BTreeMap::new();
    for o in obs {
        for (name, v) in &o.features {
            match (out.get_mut(name), v) {
                (Some(FeatureValue::Tensor(acc)), FeatureValue::Tensor(t)) => {
                    acc.shape[0] += t.shape[0];
                    acc.data.extend_from_slice(&t.data);
                }
                (Some(FeatureValue::Text(acc)), FeatureValue::Text(t)) => {
                    acc.extend(t.iter().cloned());
                }
                // Grouping keeps values of one name alike; a mix is left as the first came.
                (Some(_), _) => {}
                (None, v) => {
                    out.insert(name.clone(), v.clone());
                }
            }
        }
    }
    Observation { features: out }
}

/// Concatenates tensors along their first axis.
fn stack_tensors(ts: impl Iterator<Item = HostTensor>) -> HostTensor {
    let mut acc: Option<HostTensor> = None;
    for t in ts {
        match &mut acc {
            Some(a) => {
                a.shape[0] += t.shape[0];
                a.data.extend_from_slice(&t.data);
            }
            None => acc = Some(t),
        }
    }
    acc.expect("a group has at least one job")
}

/// The batch's prediction as `n` batch-1 predictions.
fn split(pred: &Prediction, n: usize) -> Vec<Prediction> {
    let rows = |t: &HostTensor| -> Vec<HostTensor> {
        let per = t.data.len() / n;
        let mut shape = t.shape.clone();
        shape[0] = 1;
        t.data
            .chunks(per)
            .map(|c| HostTensor::new(shape.clone(), c.to_vec()))
            .collect()
    };
    rows(&pred.action_pred)
        .into_iter()
        .zip(rows(&pred.action))
        .map(|(action_pred, action)| Prediction {
            action_pred,
            action,
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stacking_and_splitting_are_inverse() {
        let a = Observation::from_features([("x", HostTensor::new(vec![1, 2], vec![1.0, 2.0]))]);
        let b = Observation::from_features([("x", HostTensor::new(vec![1, 2], vec![3.0, 4.0]))]);
        let s = stack([&a, &b].into_iter());
        assert_eq!(s.get("x").unwrap().shape, vec![2, 2]);
        assert_eq!(s.get("x").unwrap().data, vec![1.0, 2.0, 3.0, 4.0]);
        let pred = Prediction {
            action_pred: HostTensor::new(vec![2, 1, 2], vec![1.0, 2.0, 3.0, 4.0]),
            action: HostTensor::new(vec![2, 1, 1], vec![5.0, 6.0]),
        };
        let rows = split(&pred, 2);
        assert_eq!(rows[1].action_pred.data, vec![3.0, 4.0]);
        assert_eq!(rows[1].action.data, vec![6.0]);
        assert_eq!(rows[0].action.shape, vec![1, 1, 1]);
    }
}
