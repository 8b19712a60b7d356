//! The `[train]` section of a config: optimiser, schedule, EMA, sharding, validation,
//! checkpoints, logging and periodic closed-loop evaluation.

use serde::{Deserialize, Serialize};

use crate::checks::{all_finite, bounded, positive, positive_f64};
use crate::error::{Error, Result};
pub use crate::train::realtime::RealtimeConfig;

/// Optimiser, schedule, EMA, validation and checkpointing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Batch size.
    pub batch_size: usize,
    /// Number of epochs.
    pub epochs: usize,
    /// Stop after this many optimiser steps (`None`: run all epochs).
    pub max_steps: Option<usize>,
    /// Peak learning rate.
    pub lr: f64,
    /// AdamW betas.
    pub betas: [f64; 2],
    /// AdamW epsilon.
    pub eps: f64,
    /// AdamW's decoupled weight decay.
    pub weight_decay: f64,
    /// Which parameters `weight_decay` applies to.
    pub weight_decay_scope: WeightDecayScope,
    /// Linear warm-up steps before the cosine decay.
    pub warmup_steps: usize,
    /// Keep an EMA of the weights (the teacher and the shipped policy).
    pub use_ema: bool,
    /// EMA warm-up inverse gamma.
    pub ema_inv_gamma: f64,
    /// EMA warm-up power.
    pub ema_power: f64,
    /// Upper bound of the EMA decay.
    pub ema_max_decay: f64,
    /// Clip the global gradient norm to this value (`None`: no clipping).
    pub grad_clip_norm: Option<f64>,
    /// Data-parallel shards of each batch on the CPU: the batch is split into this many parts,
    /// whose losses and gradients are computed at the same time on Rayon's workers (each on
    /// its own copy of the autodiff graph) and summed before AdamW. The loss is weighted by
    /// global counts, so it is the same function of the batch for every value; the random draws
    /// (noise, times, dropout masks) are per shard, so runs with different values are not
    /// bit-identical. 1 computes the whole batch on one graph, as before.
    pub shards: usize,
    /// Validation loss every this many epochs.
    pub val_every: usize,
    /// Checkpoint every this many epochs (the last epoch is always saved).
    pub checkpoint_every: usize,
    /// Keep the best k checkpoints by validation loss (plus the newest `keep_last`).
    pub keep_best: usize,
    /// Keep the newest k checkpoints (at least 1: the one `--resume` starts from), e.g. to
    /// evaluate every checkpoint of a run after training.
    pub keep_last: usize,
    /// Write a metrics line every this many steps.
    pub log_every: usize,
    /// Closed-loop evaluation of the EMA policy every this many epochs (0: never); needs
    /// `eval_env`.
    pub eval_every: usize,
    /// Environment for periodic evaluation, e.g. `sim:push`; several separated by commas
    /// (`"metaworld:button-press,metaworld:reach"`), scored by their mean success rate.
    pub eval_env: Option<String>,
    /// Episodes per periodic evaluation.
    pub eval_episodes: usize,
    /// Euler steps per policy call in periodic evaluation: one evaluation per entry, e.g.
    /// `[1, 10]` (a single integer is accepted too).
    #[serde(deserialize_with = "one_or_many")]
    pub eval_steps: Vec<usize>,
    /// Seed of the first periodic-evaluation episode (episode i uses `eval_seed + i`): fixed
    /// across evaluations and disjoint from the demonstration seeds (which start at 0).
    pub eval_seed: u64,
    /// Seed of the weights, data order and every training random draw.
    pub seed: u64,
    /// Real-time chunking trained into the policy (`realtime = { max_delay = 4 }`): the chunk
    /// learns to continue up to `max_delay` committed actions (see [`RealtimeConfig`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub realtime: Option<RealtimeConfig>,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            batch_size: 384,
            epochs: 3010,
            max_steps: None,
            lr: 1e-4,
            betas: [0.9, 0.95],
            eps: 1e-8,
            weight_decay: 1e-3,
            weight_decay_scope: WeightDecayScope::Weights,
            warmup_steps: 500,
            use_ema: true,
            ema_inv_gamma: 1.0,
            ema_power: 0.75,
            ema_max_decay: 0.9999,
            grad_clip_norm: None,
            shards: 1,
            val_every: 50,
            checkpoint_every: 500,
            keep_best: 1,
            keep_last: 1,
            log_every: 1,
            eval_every: 0,
            eval_env: None,
            eval_episodes: 20,
            eval_steps: vec![1],
            eval_seed: 1_000_000,
            seed: 42,
            realtime: None,
        }
    }
}

/// Which parameters get AdamW's weight decay (`train.weight_decay_scope`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WeightDecayScope {
    /// Linear weights only, none on biases, norms and positional embeddings: the paper's
    /// setting (SPEC section 1) and the authors' `get_optim_groups`.
    #[default]
    Weights,
    /// Every parameter: what the authors' training workspaces actually run
    /// (`torch.optim.AdamW(model.parameters(), weight_decay=...)`, one group).
    All,
}

/// Accepts `n` or `[n, m, ...]` for a list of counts.
fn one_or_many<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> std::result::Result<Vec<usize>, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum OneOrMany {
        One(usize),
        Many(Vec<usize>),
    }
    Ok(match OneOrMany::deserialize(d)? {
        OneOrMany::One(n) => vec![n],
        OneOrMany::Many(v) => v,
    })
}

impl TrainConfig {
    /// Checks the `[train]` section on its own, naming the `train.<key>` at fault (the step
    /// counts of `eval_steps` are checked against the objective by `Config::validate`).
    pub fn validate(&self) -> Result<()> {
        let mut floats = vec![
            ("train.lr", self.lr),
            ("train.betas[0]", self.betas[0]),
            ("train.betas[1]", self.betas[1]),
            ("train.eps", self.eps),
            ("train.weight_decay", self.weight_decay),
            ("train.ema_inv_gamma", self.ema_inv_gamma),
            ("train.ema_power", self.ema_power),
            ("train.ema_max_decay", self.ema_max_decay),
        ];
        if let Some(c) = self.grad_clip_norm {
            floats.push(("train.grad_clip_norm", c));
        }
        all_finite(floats)?;
        if self.ema_power <= 0.0 {
            return Err(Error::config("train.ema_power", "must be positive"));
        }
        bounded("train.batch_size", self.batch_size, 1 << 20)?;
        positive("train.batch_size", self.batch_size)?;
        positive("train.epochs", self.epochs)?;
        positive_f64("train.lr", self.lr)?;
        for (i, b) in self.betas.iter().enumerate() {
            if !(0.0..1.0).contains(b) {
                return Err(Error::config(
                    format!("train.betas[{i}]"),
                    "must be in [0, 1)",
                ));
            }
        }
        positive_f64("train.eps", self.eps)?;
        if self.weight_decay < 0.0 {
            return Err(Error::config("train.weight_decay", "must be >= 0"));
        }
        if !(0.0..1.0).contains(&self.ema_max_decay) {
            return Err(Error::config("train.ema_max_decay", "must be in [0, 1)"));
        }
        positive_f64("train.ema_inv_gamma", self.ema_inv_gamma)?;
        if let Some(c) = self.grad_clip_norm {
            positive_f64("train.grad_clip_norm", c)?;
        }
        positive("train.shards", self.shards)?;
        if self.shards > self.batch_size {
            return Err(Error::config(
                "train.shards",
                format!(
                    "must be at most train.batch_size ({}): each shard needs a sample",
                    self.batch_size
                ),
            ));
        }
        positive("train.val_every", self.val_every)?;
        positive("train.checkpoint_every", self.checkpoint_every)?;
        positive("train.keep_last", self.keep_last)?;
        positive("train.log_every", self.log_every)?;
        positive("train.eval_episodes", self.eval_episodes)?;
        if self.eval_steps.is_empty() {
            return Err(Error::config(
                "train.eval_steps",
                "needs at least one step count, e.g. [1, 10]",
            ));
        }
        for &n in &self.eval_steps {
            positive("train.eval_steps", n)?;
        }
        if let Some(rt) = &self.realtime {
            rt.validate()?;
        }
        if self.eval_every > 0 && self.eval_env.is_none() {
            return Err(Error::config(
                "train.eval_env",
                "train.eval_every > 0 needs an environment, e.g. \"sim:push\"",
            ));
        }
        Ok(())
    }
}
