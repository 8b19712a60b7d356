//! The training loop: encode the batch once, build flow-matching and consistency targets with
//! the EMA teacher, one backward pass, AdamW, EMA update; validation, checkpoints, metrics and
//! the loss plot at epoch ends; exact resume from the newest checkpoint.
//!
//! Every random draw of step `k` (noise, t, dt, dropout masks, proprioception masks, data order)
//! is a function of (seed, k), so a resumed run continues exactly as an uninterrupted one.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use burn::module::{Module, ModuleMapper, Param};
use burn::tensor::{Device, Tensor, TensorData};
use rayon::prelude::*;
use serde::Serialize;

use super::adamw::{AdamW, AdamWConfig};
use super::checkpoint::{
    self, check_moments, prune, read_index, recover_resume_point, CheckpointState, IndexEntry,
};
use super::config::WeightDecayScope;
use super::ema::{self, EmaSchedule};
use super::events::{StepLog, TrainEvent};
use super::metrics::{self, MetricsLine, MetricsWriter};
use super::schedule::cosine_with_warmup;
use crate::config::Config;
use crate::data::{Batch, BatchLoader, TrainingData};
use crate::error::{Error, Result};
use crate::features::text::{InstructionEmbedder, TextEncoder};
use crate::flow::{LossInputs, LossParts, Objective};
use crate::nn::trunk::Trunk;
use crate::plot::plot_losses;
use crate::policy::{FeatureTensors, Policy, PolicyNet};
use crate::rng::{stream_seed, Stream};
use crate::train::realtime::PrefixDraw;
use crate::weights::{load_into, HostTensor};

/// Closed-loop evaluation of a policy during training with the given number of Euler steps:
/// returns its success rate.
pub type Evaluator = Box<dyn FnMut(&Policy, usize) -> Result<f64>>;

/// Where and how to train.
pub struct TrainOptions {
    /// Replay buffers to train on (several: one training set, see
    /// [`TrainingData::from_buffers`]).
    pub data_paths: Vec<PathBuf>,
    /// Run folder (config, metrics, plot, checkpoints).
    pub out_dir: PathBuf,
    /// Continue from the newest checkpoint in `out_dir`.
    pub resume: bool,
    /// Plain (non-autodiff) device; autodiff is enabled on top of it for training.
    pub device: Device,
    /// Periodic closed-loop evaluation (`train.eval_every`), provided by the caller, who knows
    /// the environments.
    pub evaluator: Option<Evaluator>,
    /// The text encoder of a language policy (its feature's `encoder`): it embeds every
    /// distinct instruction of the data once, before training.
    pub text_encoder: Option<Arc<dyn TextEncoder>>,
}

impl std::fmt::Debug for TrainOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TrainOptions")
            .field("data_paths", &self.data_paths)
            .field("out_dir", &self.out_dir)
            .field("resume", &self.resume)
            .field("evaluator", &self.evaluator.is_some())
            .field("text_encoder", &self.text_encoder)
            .finish()
    }
}

/// Result of a training run.
#[derive(Debug, Clone)]
pub struct TrainSummary {
    /// The step this call started from (0, or the resumed checkpoint's).
    pub start_step: usize,
    /// Steps taken in total (those of earlier runs resumed from included).
    pub final_step: usize,
    /// Newest checkpoint.
    pub last_checkpoint: Option<PathBuf>,
    /// Best validation loss seen.
    pub best_val_loss: Option<f64>,
    /// Mean training loss of the last epoch (or partial epoch); `None` when this call took no
    /// step (a resume of a finished schedule).
    pub final_train_loss: Option<f64>,
    /// Seconds of training in total.
    pub elapsed_s: f64,
}

/// The batch as network inputs (each feature's host tensor, `[size, n_obs_steps, frame_len]`
/// or, for a language feature, `[size, tokens, width]`) and actions `[size, horizon,
/// action_dim]` on `device`.
fn batch_tensors(b: &Batch, device: &Device) -> (FeatureTensors, Tensor<3>) {
    let tensor = |t: &HostTensor| -> Tensor<3> {
        let dims: [usize; 3] = t.shape[..]
            .try_into()
            .expect("the loader builds rank-3 batch tensors (see Kind::sample_shape)");
        Tensor::from_data(TensorData::new(t.data.clone(), dims), device)
    };
    let inputs = b
        .features
        .iter()
        .map(|(name, t)| (name.clone(), tensor(t)))
        .collect();
    (inputs, tensor(&b.action))
}

/// Loss of one batch. `online` may be on the autodiff device (training) or plain (validation).
/// With `train.realtime`, each row's committed prefix is drawn from the same seed.
fn batch_loss(
    online: &PolicyNet,
    teacher: Trunk<'_>,
    objective: &dyn Objective,
    batch: &Batch,
    seed: u64,
    device: &Device,
    realtime: Option<PrefixDraw>,
) -> LossParts {
    let (inputs, actions) = batch_tensors(batch, device);
    let prefix = realtime.map(|draw| draw.draw(&actions, seed));
    objective.loss(LossInputs {
        online: online.trunk(),
        teacher,
        context: online.encode(&inputs).with_prefix(prefix),
        actions,
        seed,
    })
}

/// How `cfg`'s training windows draw their committed prefixes, if it trains real-time
/// chunking.
fn prefix_draw(cfg: &Config) -> Option<PrefixDraw> {
    cfg.train.realtime.map(|rt| PrefixDraw {
        offset: cfg.policy.n_obs_steps - 1,
        max_delay: rt.max_delay,
        plain_fraction: rt.plain_fraction,
    })
}

/// Online network, EMA network and optimiser: everything one training step updates.
pub struct TrainState {
    /// Online network on the autodiff device.
    pub online: PolicyNet,
    /// EMA network on the plain device (teacher and shipped policy).
    pub ema: PolicyNet,
    /// Optimiser state.
    pub opt: AdamW,
    objective: Box<dyn Objective>,
    ema_sched: EmaSchedule,
    cfg: Config,
    ad: Device,
}

/// Losses and gradient norm of one step.
#[derive(Debug, Clone, PartialEq)]
pub struct StepOutcome {
    /// The objective's named loss parts.
    pub losses: Vec<(&'static str, f64)>,
    /// Gradient norm before clipping.
    pub grad_norm: f64,
}

/// The first phase of a training step: gradients of every parameter by path (on the plain
/// device) and the loss parts. A data-parallel run sums `grads` over devices here, before
/// [`TrainState::apply`]; the loss parts carry their element counts for the global weighting
/// ([`LossParts::total_over`]).
#[derive(Debug)]
pub struct StepGradients {
    /// Gradient of each parameter, flat, by parameter path.
    pub grads: std::collections::BTreeMap<String, Tensor<1>>,
    /// The objective's named loss parts on this batch.
    pub losses: Vec<(&'static str, f64)>,
}

impl TrainState {
    /// Fresh networks (seeded by `train.seed`) on `device` (autodiff is enabled on top of it).
    pub fn new(cfg: &Config, device: &Device) -> Self {
        let t = &cfg.train;
        let ad = device.clone().inner().autodiff();
        ad.seed(stream_seed(t.seed, Stream::WeightInit, 0, 0));
        let online = PolicyNet::new(cfg, &ad);
        let ema = online.valid();
        Self {
            online,
            ema,
            opt: AdamW::new(AdamWConfig {
                betas: t.betas,
                eps: t.eps,
                weight_decay: t.weight_decay,
                decay_all: t.weight_decay_scope == WeightDecayScope::All,
            }),
            objective: cfg.objective.build(),
            ema_sched: EmaSchedule {
                inv_gamma: t.ema_inv_gamma,
                power: t.ema_power,
                max_decay: t.ema_max_decay,
            },
            cfg: cfg.clone(),
            ad,
        }
    }

    /// One optimiser step on `batch` as global step `step` with learning rate `lr`: encode the
    /// batch once, build targets with the EMA teacher, backward, AdamW, EMA update
    /// ([`TrainState::gradients`] then [`TrainState::apply`]).
    pub fn step(&mut self, batch: &Batch, step: usize, lr: f64) -> StepOutcome {
        let g = self.gradients(batch, step);
        self.apply(g, step, lr)
    }

    /// Phase 1: the loss of `batch` as global step `step` and its gradients. With
    /// `train.shards > 1` the batch is split and the shards run at the same time (see
    /// [`TrainState::sharded_gradients`]).
    pub fn gradients(&self, batch: &Batch, step: usize) -> StepGradients {
        let t = &self.cfg.train;
        let frozen;
        let teacher = if t.use_ema {
            &self.ema
        } else {
            frozen = self.online.valid();
            &frozen
        };
        if t.shards.min(batch.size) > 1 {
            return self.sharded_gradients(batch, step, teacher);
        }
        self.ad
            .seed(stream_seed(t.seed, Stream::Dropout, step as u64, 0));
        let loss = batch_loss(
            &self.online,
            teacher.trunk(),
            self.objective.as_ref(),
            batch,
            stream_seed(t.seed, Stream::Objective, step as u64, 0),
            &self.ad,
            prefix_draw(&self.cfg),
        );
        let backward = loss.total().backward();
        StepGradients {
            grads: AdamW::gradients(&self.online, &backward),
            losses: loss.values(),
        }
    }

    /// Phase 1 on `train.shards` parts of the batch at once on Rayon's workers: every shard has
    /// its own copy of the online network (fresh autodiff leaves with the same values, so the
    /// shards' graphs stay apart and their backward passes run in parallel), its own random
    /// draws (objective seed and dropout masks of shard `i` are streams `(step, i)`), and weights
    /// its loss by the global element counts, so the summed gradients are those of the whole
    /// batch's loss.
    fn sharded_gradients(&self, batch: &Batch, step: usize, teacher: &PolicyNet) -> StepGradients {
        let t = &self.cfg.train;
        let parts = batch.split(t.shards);
        // Shard 0 works on the online network's own leaves, every other shard on a copy.
        let copies: Vec<PolicyNet> = (1..parts.len())
            .map(|_| fresh_leaves(&self.online))
            .collect();
        let replicas: Vec<&PolicyNet> = std::iter::once(&self.online).chain(&copies).collect();
        let objective = self.objective.as_ref();
        let ad = &self.ad;
        let forward = |i: usize, part: &Batch, net: &PolicyNet| {
            let dropout_seed = stream_seed(t.seed, Stream::Dropout, step as u64, i as u64);
            crate::nn::dropout::with_seed(dropout_seed, || {
                batch_loss(
                    net,
                    teacher.trunk(),
                    objective,
                    part,
                    stream_seed(t.seed, Stream::Objective, step as u64, i as u64),
                    ad,
                    prefix_draw(&self.cfg),
                )
            })
        };
        // Rayon's workers run the shards, so the kernels inside each shard share the same
        // workers instead of queueing behind each other from outside the pool.
        let losses: Vec<LossParts> = parts
            .par_iter()
            .zip(&replicas)
            .enumerate()
            .map(|(i, (part, net))| forward(i, part, net))
            .collect();
        let global: Vec<usize> = (0..losses[0].parts.len())
            .map(|k| losses.iter().map(|l| l.parts[k].count).sum())
            .collect();
        let shard_grads: Vec<_> = losses
            .par_iter()
            .zip(&replicas)
            .map(|(loss, net)| AdamW::gradients(*net, &loss.total_over(&global).backward()))
            .collect();
        StepGradients {
            grads: sum_gradients(shard_grads),
            losses: weighted_values(&losses, &global),
        }
    }

    /// Phase 2: AdamW with learning rate `lr` on (possibly all-reduced) gradients, then the EMA
    /// update for global step `step`.
    pub fn apply(&mut self, g: StepGradients, step: usize, lr: f64) -> StepOutcome {
        let t = &self.cfg.train;
        let online = std::mem::replace(&mut self.online, self.ema.clone());
        let (next, grad_norm) = self.opt.apply(online, &g.grads, lr, t.grad_clip_norm);
        self.online = next;
        let ema = std::mem::replace(&mut self.ema, self.online.valid());
        if t.use_ema {
            self.ema = ema::update(ema, &self.online, self.ema_sched.decay(step));
        }
        StepOutcome {
            losses: g.losses,
            grad_norm,
        }
    }
}

/// A copy of `net` whose parameters are new autodiff leaves with the same values and ids.
fn fresh_leaves(net: &PolicyNet) -> PolicyNet {
    struct Fresh;
    impl ModuleMapper for Fresh {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            param.map(|p| {
                let required = p.is_require_grad();
                let leaf = p.inner().autodiff();
                if required {
                    leaf.require_grad()
                } else {
                    leaf
                }
            })
        }
    }
    net.clone().map(&mut Fresh)
}

/// The element-wise sum of the shards' gradients, by parameter path.
fn sum_gradients(shards: Vec<BTreeMap<String, Tensor<1>>>) -> BTreeMap<String, Tensor<1>> {
    let mut shards = shards.into_iter();
    let mut total = shards.next().unwrap_or_default();
    for grads in shards {
        for (path, g) in grads {
            let sum = match total.remove(&path) {
                Some(acc) => acc + g,
                None => g,
            };
            total.insert(path, sum);
        }
    }
    total
}

/// `(name, mean over the whole batch)` of every loss part from the shards' means and counts.
fn weighted_values(shards: &[LossParts], global: &[usize]) -> Vec<(&'static str, f64)> {
    let per_shard: Vec<Vec<(&'static str, f64)>> = shards.iter().map(LossParts::values).collect();
    global
        .iter()
        .enumerate()
        .map(|(k, &n)| {
            let name = per_shard[0][k].0;
            let sum: f64 = shards
                .iter()
                .zip(&per_shard)
                .map(|(l, v)| v[k].1 * l.parts[k].count as f64)
                .sum();
            (name, if n == 0 { 0.0 } else { sum / n as f64 })
        })
        .collect()
}

fn validation_loss(
    online: &PolicyNet,
    teacher: Trunk<'_>,
    objective: &dyn Objective,
    data: &TrainingData,
    cfg: &Config,
    device: &Device,
) -> Option<f64> {
    let batches = data.val_batches();
    if batches.is_empty() {
        return None;
    }
    let net = online.valid();
    let mut total = 0.0;
    let mut n = 0usize;
    for (i, b) in batches.iter().enumerate() {
        let parts = batch_loss(
            &net,
            teacher,
            objective,
            b,
            stream_seed(cfg.train.seed, Stream::Validation, i as u64, 0),
            device,
            prefix_draw(cfg),
        );
        total += parts.values().iter().map(|(_, v)| v).sum::<f64>() * b.size as f64;
        n += b.size;
    }
    Some(total / n as f64)
}

fn same_section<T: PartialEq + Serialize>(a: &T, b: &T, name: &str, ckpt: &Path) -> Result<()> {
    if a == b {
        Ok(())
    } else {
        Err(Error::Checkpoint {
            path: ckpt.to_path_buf(),
            reason: format!("config section [{name}] differs from the checkpoint's; resume with the run's own config.toml (only [train] and [data] may change)"),
        })
    }
}

/// Trains a ManiFlow policy. Reports progress through `on_event`.
pub fn train(
    cfg: &Config,
    opts: &mut TrainOptions,
    on_event: &mut dyn FnMut(TrainEvent),
) -> Result<TrainSummary> {
    cfg.validate()?;
    let features = cfg.observation_features();
    let language = match (features.text_encoded().next(), &opts.text_encoder) {
        (Some(f), Some(enc)) => Some(Arc::new(InstructionEmbedder::new(enc.clone(), f)?)),
        (Some(f), None) => {
            return Err(Error::Language {
                name: f.name.clone(),
                reason: format!(
                    "training a policy that reads text needs its text encoder \
                     (features.{}.encoder)",
                    f.name
                ),
            })
        }
        (None, _) => None,
    };
    let data = Arc::new(TrainingData::load_many(
        &opts.data_paths,
        cfg,
        language.as_deref(),
    )?);
    let out = &opts.out_dir;
    let ckpt_dir = out.join("checkpoints");
    let device = opts.device.clone().inner();
    let t = &cfg.train;

    let resume_from = if opts.resume {
        recover_resume_point(&ckpt_dir, on_event)?
    } else {
        None
    };
    if !opts.resume
        && (ckpt_dir.join("LATEST").exists()
            || !checkpoint::complete_checkpoints(&ckpt_dir)?.is_empty())
    {
        return Err(Error::Checkpoint { path: ckpt_dir, reason: "the run folder already has checkpoints; pass --resume to continue it, or choose a new --out".into() });
    }
    std::fs::create_dir_all(&ckpt_dir).map_err(|e| Error::io(&ckpt_dir, e))?;
    crate::weights::write_atomic(&out.join("config.toml"), cfg.to_toml_string().as_bytes())?;

    let mut state = TrainState::new(cfg, &device);
    let mut start_step = 0;
    let mut elapsed_before = 0.0;
    let mut normalizer = data.normalizer.clone();
    if let Some(ck) = &resume_from {
        same_section(&ck.config.policy, &cfg.policy, "policy", &ck.path)?;
        same_section(&ck.config.encoder, &cfg.encoder, "encoder", &ck.path)?;
        same_section(&ck.config.model, &cfg.model, "model", &ck.path)?;
        same_section(&ck.config.objective, &cfg.objective, "objective", &ck.path)?;
        state.online = load_into(state.online, &ck.model, &ck.path.join("model.safetensors"))?;
        state.ema = load_into(state.ema, &ck.ema, &ck.path.join("ema.safetensors"))?;
        check_moments(
            &ck.optimizer,
            &state.online,
            &ck.path.join("optimizer.safetensors"),
        )?;
        state.opt.load_state(ck.state.step, &ck.optimizer, &device);
        start_step = ck.state.step;
        elapsed_before = ck.state.elapsed_s;
        normalizer = ck.normalizer.clone();
    }
    let spe = data.steps_per_epoch();
    let total = spe.checked_mul(t.epochs).ok_or_else(|| {
        Error::config(
            "train.epochs",
            format!(
                "{} epochs x {spe} steps per epoch overflows the step counter",
                t.epochs
            ),
        )
    })?;
    let end_step = t.max_steps.map_or(total, |m| m.min(total));
    let objective = cfg.objective.build();
    let metrics_path = out.join("metrics.jsonl");
    let mut writer = MetricsWriter::open(&metrics_path, Some(start_step))?;
    let mut index = read_index(&ckpt_dir.join("index.json"))?;
    on_event(TrainEvent::Started {
        start_step,
        end_step,
        steps_per_epoch: spe,
        n_params: state.online.num_params(),
        n_train: data.train.len(),
        n_val: data.val.len(),
    });

    let started = Instant::now();
    let elapsed = || elapsed_before + started.elapsed().as_secs_f64();
    let mut summary = TrainSummary {
        start_step,
        final_step: start_step,
        last_checkpoint: resume_from.as_ref().map(|c| c.path.clone()),
        best_val_loss: None,
        final_train_loss: None,
        elapsed_s: elapsed_before,
    };
    let mut epoch_losses: Vec<f64> = Vec::new();
    let mut last_val: Option<f64> = None;
    let mut loader = BatchLoader::start(data.clone(), start_step, end_step)?;
    for step in start_step..end_step {
        let (epoch, index_in_epoch, batch) = loader.next_batch()?;
        let lr = cosine_with_warmup(t.lr, step, t.warmup_steps, total);
        let StepOutcome { losses, grad_norm } = state.step(&batch, step, lr);
        let total_loss = losses.iter().map(|(_, v)| v).sum::<f64>();
        if !total_loss.is_finite() {
            return Err(non_finite_loss(&batch, total_loss, step));
        }
        epoch_losses.push(total_loss);
        let log = StepLog {
            step: step + 1,
            epoch,
            loss: total_loss,
            losses,
            lr,
            grad_norm,
            elapsed_s: elapsed(),
        };
        if (step + 1) % t.log_every == 0 || step + 1 == end_step {
            writer.write(&MetricsLine {
                step: log.step,
                epoch,
                loss: Some(log.loss),
                parts: metrics::loss_parts(&log.losses),
                lr: Some(lr),
                grad_norm: Some(grad_norm),
                time: log.elapsed_s,
                ..Default::default()
            })?;
        }
        on_event(TrainEvent::Step(&log));
        summary.final_step = step + 1;

        let epoch_done = index_in_epoch + 1 == spe;
        let stopping = step + 1 == end_step;
        if !(epoch_done || stopping) {
            continue;
        }
        let completed = if epoch_done { epoch + 1 } else { epoch };
        let train_loss = epoch_losses.iter().sum::<f64>() / epoch_losses.len().max(1) as f64;
        summary.final_train_loss = Some(train_loss);
        epoch_losses.clear();
        if epoch_done && completed % t.val_every == 0 || stopping {
            if let Some(v) = validation_loss(
                &state.online,
                state.ema.trunk(),
                objective.as_ref(),
                &data,
                cfg,
                &device,
            ) {
                last_val = Some(v);
                summary.best_val_loss = Some(summary.best_val_loss.map_or(v, |b: f64| b.min(v)));
                writer.write(&MetricsLine {
                    step: step + 1,
                    epoch,
                    val_loss: Some(v),
                    time: elapsed(),
                    ..Default::default()
                })?;
                on_event(TrainEvent::Validation {
                    step: step + 1,
                    val_loss: v,
                });
            }
        }
        if let Some(evaluate) = opts.evaluator.as_mut() {
            if t.eval_every > 0 && (epoch_done && completed % t.eval_every == 0 || stopping) {
                let mut policy = Policy::new(cfg.clone(), normalizer.clone(), state.ema.clone());
                if let Some(l) = &language {
                    policy = policy.with_instruction_embedder(l.clone());
                }
                for &n in &t.eval_steps {
                    let rate = evaluate(&policy, n)?;
                    writer.write(&MetricsLine {
                        step: step + 1,
                        epoch,
                        success_rate: Some(rate),
                        eval_steps: Some(n),
                        time: elapsed(),
                        ..Default::default()
                    })?;
                    on_event(TrainEvent::Evaluation {
                        step: step + 1,
                        inference_steps: n,
                        success_rate: rate,
                    });
                }
            }
        }
        if epoch_done && completed % t.checkpoint_every == 0 || stopping {
            let name = checkpoint::checkpoint_name(step + 1);
            let dir = ckpt_dir.join(&name);
            // A folder already in place was written before an interruption: it is published
            // (LATEST, index) below all the same.
            if !dir.join("state.json").is_file() {
                let ck_state = CheckpointState {
                    format_version: checkpoint::FORMAT_VERSION,
                    step: step + 1,
                    epoch: completed,
                    val_loss: last_val,
                    train_loss: Some(train_loss),
                    elapsed_s: elapsed(),
                };
                checkpoint::save(
                    &dir,
                    cfg,
                    &normalizer,
                    &state.online.valid(),
                    &state.ema,
                    &state.opt.state_tensors(),
                    &ck_state,
                )?;
            }
            checkpoint::set_latest(&ckpt_dir, &name)?;
            index.retain(|e| e.name != name);
            index.push(IndexEntry {
                name: name.clone(),
                step: step + 1,
                val_loss: last_val,
                train_loss: Some(train_loss),
            });
            prune(&ckpt_dir, &mut index, &name, t.keep_best, t.keep_last)?;
            on_event(TrainEvent::Checkpoint(&dir));
            summary.last_checkpoint = Some(dir);
            plot_losses(&metrics::read(&metrics_path)?, &out.join("loss.png"))?;
        }
    }
    summary.elapsed_s = elapsed();
    plot_losses(&metrics::read(&metrics_path)?, &out.join("loss.png"))?;
    Ok(summary)
}

/// Why the loss of `step` is `loss` (not finite): a non-finite value in the batch (a feature, say
/// a text encoder's embedding, or the actions) is named; otherwise the optimisation diverged.
fn non_finite_loss(batch: &Batch, loss: f64, step: usize) -> Error {
    let inputs = batch
        .features
        .iter()
        .map(|(name, t)| (name.as_str(), t))
        .chain(std::iter::once(("action", &batch.action)));
    for (name, t) in inputs {
        if let Some(i) = t.data.iter().position(|v| !v.is_finite()) {
            return Error::NonFinite {
                name: name.to_string(),
                reason: format!(
                    "the batch of step {step} holds {} at flat index {i} of `{name}` {:?}, so the loss became {loss}; the data or the encoder that produced it is at fault, not the optimiser",
                    t.data[i], t.shape
                ),
            };
        }
    }
    Error::config(
        "train.lr",
        format!("the loss became {loss} at step {step}; lower the learning rate or enable train.grad_clip_norm"),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::loader::synthetic_buffer;

    fn setup(sets: &[&str]) -> (TrainState, Batch) {
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        let cfg = Config::load("tiny", &sets).unwrap();
        let buf = crate::data::ReplayBuffer {
            path: "mem".into(),
            episode_ends: vec![20, 40, 60, 80],
            arrays: synthetic_buffer(4, 20, 48, 2, 3, 7),
            ..Default::default()
        };
        let data = TrainingData::from_buffer(&buf, &cfg).unwrap();
        let batch = data.train_batch(0, 0);
        (TrainState::new(&cfg, &Device::flex()), batch)
    }

    fn max_abs_diff(a: &BTreeMap<String, Tensor<1>>, b: &BTreeMap<String, Tensor<1>>) -> f64 {
        assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
        a.iter()
            .map(|(k, x)| {
                let d = (x.clone() - b[k].clone()).abs().max().into_scalar::<f32>();
                d as f64
            })
            .fold(0.0, f64::max)
    }

    /// Without random draws (the regression objective, no dropout) the shards' summed
    /// gradients are the whole batch's, for an uneven split too: the losses are weighted by
    /// global counts, not averaged per shard.
    #[test]
    fn sharded_gradients_are_the_whole_batch_gradients() {
        let (mut state, batch) = setup(&[
            "objective.kind=\"regression\"",
            "model.p_drop_attn=0.0",
            "train.batch_size=7",
        ]);
        assert_eq!(batch.size, 7);
        let whole = state.gradients(&batch, 3);
        state.cfg.train.shards = 3;
        let sharded = state.gradients(&batch, 3);
        let scale = whole
            .grads
            .values()
            .map(|g| g.clone().abs().max().into_scalar::<f32>() as f64)
            .fold(0.0, f64::max);
        assert!(scale > 1e-3, "gradients vanish: {scale}");
        let d = max_abs_diff(&whole.grads, &sharded.grads);
        assert!(d <= 1e-5 * scale, "max difference {d} at scale {scale}");
        let (lw, ls) = (whole.losses[0].1, sharded.losses[0].1);
        assert!((lw - ls).abs() <= 1e-6 * lw.abs().max(1.0), "{lw} vs {ls}");
    }

    /// With the random objective and dropout, a sharded step is a function of (seed, step):
    /// the same twice, another at the next step.
    #[test]
    fn sharded_steps_are_reproducible() {
        let (state, batch) = setup(&["train.shards=2", "model.p_drop_attn=0.3"]);
        let a = state.gradients(&batch, 5);
        let b = state.gradients(&batch, 5);
        let c = state.gradients(&batch, 6);
        assert_eq!(max_abs_diff(&a.grads, &b.grads), 0.0);
        assert_eq!(a.losses, b.losses);
        assert!(max_abs_diff(&a.grads, &c.grads) > 0.0);
    }

    /// A NaN loss caused by the batch names the feature that holds the NaN; a finite batch
    /// keeps pointing at the learning rate.
    #[test]
    fn a_non_finite_loss_names_the_batch_feature_that_caused_it() {
        let (_, mut batch) = setup(&[]);
        let e = non_finite_loss(&batch, f64::NAN, 3).to_string();
        assert!(e.contains("train.lr"), "{e}");
        let name = batch.features.keys().next().unwrap().clone();
        batch.features.get_mut(&name).unwrap().data[1] = f32::NAN;
        let e = non_finite_loss(&batch, f64::NAN, 3).to_string();
        assert!(
            e.contains(&format!("`{name}`")) && e.contains("step 3") && !e.contains("train.lr"),
            "{e}"
        );
    }
}
