//! Real-time chunking at inference: a chunk that continues the actions already committed from
//! the previous one (they run while the policy computes), so that the robot does not jump at
//! the handover.
//!
//! Two ways, as the request or `maniflow eval --execution` names them:
//! - `rtc-trained`: a policy trained with `train.realtime` reads the first `delay` committed
//!   actions clean, at flow time 1, and samples the rest in its usual 1-2 steps;
//! - `rtc-guided`: any policy whose sampler integrates a velocity is pulled towards the
//!   committed actions (soft mask over the whole rest of the old chunk) at every step by a
//!   vector-Jacobian product through DiT-X ([`crate::flow::guided`]): for multi-step sampling.

use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::flow::guided::{soft_mask, GuidedNetwork};
use crate::nn::trunk::CommittedPrefix;
use crate::weights::HostTensor;

use super::Policy;

/// How a chunk is made to continue the committed actions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RealtimeMode {
    /// The committed prefix goes into a network trained for it (`train.realtime`).
    Trained,
    /// Inference-time guidance towards the committed actions (Black et al. 2025).
    Guided,
}

impl RealtimeMode {
    /// The name as requests and `--execution` spell it.
    pub fn name(self) -> &'static str {
        match self {
            Self::Trained => "rtc-trained",
            Self::Guided => "rtc-guided",
        }
    }

    /// The mode called `name`, if any.
    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "rtc-trained" => Some(Self::Trained),
            "rtc-guided" => Some(Self::Guided),
            _ => None,
        }
    }
}

/// The actions a new chunk must continue, in the action units of the environment.
#[derive(Debug, Clone, PartialEq)]
pub struct Committed {
    /// The rest of the previous chunk from the new observation's time on,
    /// `[batch, len, action_dim]`: its first `delay` run while the policy computes.
    pub actions: HostTensor,
    /// Actions that run before the new chunk takes over (`delay <= len`).
    pub delay: usize,
    /// How the chunk is made to continue them.
    pub mode: RealtimeMode,
}

/// The committed prefixes a policy accepts ([`Policy::realtime_limits`]).
#[derive(Debug, Clone, PartialEq)]
pub struct RealtimeLimits {
    /// The modes the policy supports, `rtc-trained` first.
    pub modes: Vec<RealtimeMode>,
    /// The longest delay of `rtc-trained` (`train.realtime.max_delay`).
    pub max_delay: Option<usize>,
    /// Actions a chunk holds from the observation's time on: the longest committed prefix.
    pub chunk_length: usize,
    /// Action dimension.
    pub action_dim: usize,
}

impl RealtimeLimits {
    /// Checks the committed actions of a batch of `batch` rows: shape `[batch, 1..=chunk_length,
    /// action_dim]`, finite values, a delay within them, a supported mode and, for
    /// `rtc-trained`, a delay within the trained maximum. Errors name `prev_actions`, `delay`
    /// or `realtime`.
    pub fn check(&self, committed: &Committed, batch: usize) -> Result<()> {
        let (chunk, dim) = (self.chunk_length, self.action_dim);
        let a = &committed.actions;
        let shape_ok = a.shape.len() == 3
            && a.shape[0] == batch
            && a.shape[2] == dim
            && (1..=chunk).contains(&a.shape[1]);
        if !shape_ok {
            return Err(Error::Shape {
                name: "prev_actions".into(),
                expected: format!(
                    "[{batch}, 1..={chunk}, {dim}] (the rest of the previous chunk from the \
                     observation's time on: at most the {chunk} actions a chunk holds from \
                     there, metadata `chunk_length`, of action dimension {dim})"
                ),
                got: a.shape.clone(),
            });
        }
        if let Some(i) = a.data.iter().position(|v| !v.is_finite()) {
            return Err(Error::NonFinite {
                name: "prev_actions".into(),
                reason: format!(
                    "value {i} is {}; committed actions must be finite",
                    a.data[i]
                ),
            });
        }
        if committed.delay > a.shape[1] {
            return Err(Error::config(
                "delay",
                format!(
                    "{} exceeds the {} committed actions sent in prev_actions",
                    committed.delay, a.shape[1]
                ),
            ));
        }
        if !self.modes.contains(&committed.mode) {
            return Err(Error::config(
                "realtime",
                format!("`{}`: {}", committed.mode.name(), self.supported()),
            ));
        }
        self.check_delay(committed.mode, committed.delay)
    }

    /// A delay beyond the trained maximum of `rtc-trained`, naming `delay`.
    pub fn check_delay(&self, mode: RealtimeMode, delay: usize) -> Result<()> {
        match (mode, self.max_delay) {
            (RealtimeMode::Trained, Some(max)) if delay > max => Err(Error::config(
                "delay",
                format!(
                    "{delay} control steps exceed the trained maximum \
                     train.realtime.max_delay = {max} (metadata `max_delay`)"
                ),
            )),
            _ => Ok(()),
        }
    }

    fn supported(&self) -> String {
        let names: Vec<&str> = self.modes.iter().map(|m| m.name()).collect();
        format!(
            "this policy supports [{}] (metadata `realtime_modes`)",
            names.join(", ")
        )
    }
}

/// Where the committed actions go in the network's chunk, in normalised units: a committed
/// prefix for a network trained with one (`rtc-trained`), or guidance towards them
/// (`rtc-guided`); exactly one is set.
pub(super) type Conditioning = (Option<CommittedPrefix>, Option<Box<GuidedNetwork>>);

impl Policy {
    /// The real-time modes this policy can serve: `rtc-trained` when trained with
    /// `train.realtime`, `rtc-guided` when its sampler integrates a velocity of DiT-X on
    /// Burn's ops (not on the inference engine, which has no reverse mode).
    pub fn realtime_modes(&self) -> Vec<RealtimeMode> {
        let objective = self.config.objective.build();
        let mut modes = Vec::new();
        if self.config.train.realtime.is_some() {
            modes.push(RealtimeMode::Trained);
        }
        if objective.samples_velocity() && self.guidable() {
            modes.push(RealtimeMode::Guided);
        }
        modes
    }

    /// The longest delay a committed prefix may have in `rtc-trained`.
    pub fn trained_delay(&self) -> Option<usize> {
        self.config.train.realtime.map(|rt| rt.max_delay)
    }

    fn guidable(&self) -> bool {
        matches!(
            self.net.model.as_ref().map(|_| self.net.trunk()),
            Some(crate::nn::trunk::Trunk::Ditx(_))
        )
    }

    /// What this policy accepts of a committed prefix, as plain values (a server checks
    /// requests against them without holding the policy).
    pub fn realtime_limits(&self) -> RealtimeLimits {
        let p = &self.config.policy;
        RealtimeLimits {
            modes: self.realtime_modes(),
            max_delay: self.trained_delay(),
            chunk_length: p.horizon - (p.n_obs_steps - 1),
            action_dim: p.action_dim,
        }
    }

    /// Checks `committed` against this policy and a batch of `batch` rows, naming the field at
    /// fault (`prev_actions`, `delay`, `realtime`).
    pub fn check_committed(&self, committed: &Committed, batch: usize) -> Result<()> {
        self.check_realtime(committed.mode, committed.delay)?;
        self.realtime_limits().check(committed, batch)
    }

    /// Whether this policy can continue `delay` committed actions in `mode`, naming
    /// `realtime` (a mode it does not support, and why) or `delay` (beyond the trained
    /// maximum).
    pub fn check_realtime(&self, mode: RealtimeMode, delay: usize) -> Result<()> {
        let limits = self.realtime_limits();
        if !limits.modes.contains(&mode) {
            let why = match mode {
                RealtimeMode::Trained => {
                    "this checkpoint was not trained with train.realtime".to_string()
                }
                RealtimeMode::Guided if self.guidable() => format!(
                    "objective.kind = \"{}\" does not sample by integrating a velocity",
                    self.config.objective.kind()
                ),
                RealtimeMode::Guided => format!(
                    "guidance differentiates DiT-X through Burn's ops, and this policy runs on \
                     the `{}` engine (use --inference burn)",
                    self.inference
                ),
            };
            return Err(Error::config(
                "realtime",
                format!("`{}`: {why}; {}", mode.name(), limits.supported()),
            ));
        }
        limits.check_delay(mode, delay)
    }

    /// The committed actions as the network reads them: normalised, placed in the chunk from
    /// the observation's position (`n_obs_steps - 1`) on.
    pub(super) fn conditioning(
        &self,
        committed: &Committed,
        context: impl FnOnce() -> crate::nn::trunk::Context,
        steps: usize,
        device: &Device,
    ) -> Result<Conditioning> {
        let p = &self.config.policy;
        let [b, len, a] = [
            committed.actions.shape[0],
            committed.actions.shape[1],
            committed.actions.shape[2],
        ];
        let (h, offset) = (p.horizon, p.n_obs_steps - 1);
        let mut values = committed.actions.data.clone();
        self.normalizer
            .get(crate::features::keys::ACTION)?
            .normalize_in_place(&mut values, a);
        let mut target = vec![0f32; b * h * a];
        for row in 0..b {
            let src = &values[row * len * a..][..len * a];
            target[(row * h + offset) * a..][..len * a].copy_from_slice(src);
        }
        let target = Tensor::<3>::from_data(TensorData::new(target, [b, h, a]), device);
        let per_position = |w: &[f32]| {
            let mut row = vec![0f32; h];
            row[offset..offset + len].copy_from_slice(w);
            row.repeat(b)
        };
        Ok(match committed.mode {
            RealtimeMode::Trained => {
                let mask = per_position(&soft_mask(len, committed.delay, committed.delay));
                let prefix = CommittedPrefix {
                    actions: target,
                    mask: Tensor::from_data(TensorData::new(mask, [b, h]), device),
                };
                (Some(prefix), None)
            }
            RealtimeMode::Guided => {
                let w = per_position(&soft_mask(len, committed.delay, len));
                let weights = Tensor::from_data(TensorData::new(w, [b, h, 1]), device);
                let crate::nn::trunk::Trunk::Ditx(net) = self.net.trunk() else {
                    unreachable!("check_committed refuses guidance without DiT-X on Burn")
                };
                let guided = GuidedNetwork::new(net, &context(), target, weights, steps);
                (None, Some(Box::new(guided)))
            }
        })
    }
}
