//! How predicted chunks become executed actions when inference takes time.
//!
//! A policy call takes `delay` control steps. In `sync` execution the world waits for it (a
//! robot that pauses at every chunk); in `async` execution the world keeps executing the current
//! chunk while the policy computes from the observation taken when it was asked, and the new
//! chunk takes over `delay` steps later, its first `delay` actions skipped because their time
//! has passed (real-time chunking's schedule, Black, Galliker and Levine 2025, without its
//! inpainting).
//!
//! The schedule, in the terms of that paper: a chunk holds `chunk_len` actions from the current
//! observation on (`policy.horizon - policy.n_obs_steps + 1`); the next policy call starts when
//! `horizon` actions of the current chunk are spent (the `delay` frozen ones of a new chunk
//! count as spent), so each cycle executes `horizon` actions, and needs `delay <= horizon` and
//! `horizon + delay <= chunk_len` (the old chunk must last until the new one arrives).

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::policy::RealtimeMode;

/// Whether the world waits for the policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ExecutionMode {
    /// The world waits while the policy computes (every chunk starts from a fresh observation).
    Sync,
    /// The world keeps executing the current chunk; the new chunk, computed from the observation
    /// taken when it was asked, takes over `delay` steps later.
    Async,
    /// As `async`, the new chunk pulled towards the rest of the current one while it is
    /// sampled (inference-time real-time chunking, [`crate::flow::guided`]).
    RtcGuided,
    /// As `async`, the new chunk sampled from a network trained to continue the `delay`
    /// committed actions (`train.realtime`).
    RtcTrained,
}

impl ExecutionMode {
    /// The mode called `name` (`sync` or `async`); the error names `--execution`.
    pub fn parse(name: &str) -> Result<Self> {
        match name {
            "sync" => Ok(Self::Sync),
            "async" => Ok(Self::Async),
            "rtc-guided" => Ok(Self::RtcGuided),
            "rtc-trained" => Ok(Self::RtcTrained),
            other => Err(Error::config(
                "execution",
                format!(
                    "`{other}` is not an execution mode; expected {}",
                    Self::NAMES
                ),
            )),
        }
    }

    /// The names [`ExecutionMode::parse`] reads.
    pub const NAMES: &'static str = "sync, async, rtc-guided or rtc-trained";

    /// The name, as [`ExecutionMode::parse`] reads it.
    pub fn name(self) -> &'static str {
        match self {
            Self::Sync => "sync",
            Self::Async => "async",
            Self::RtcGuided => "rtc-guided",
            Self::RtcTrained => "rtc-trained",
        }
    }

    /// Whether the world keeps moving while the policy computes (every mode but `sync`).
    pub fn is_async(self) -> bool {
        self != Self::Sync
    }

    /// How the new chunk continues the committed actions, for the real-time chunking modes.
    pub fn realtime(self) -> Option<RealtimeMode> {
        match self {
            Self::RtcGuided => Some(RealtimeMode::Guided),
            Self::RtcTrained => Some(RealtimeMode::Trained),
            Self::Sync | Self::Async => None,
        }
    }
}

/// How a rollout executes chunks: the mode and how many control steps a policy call takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Execution {
    /// Whether the world waits.
    pub mode: ExecutionMode,
    /// Control steps one policy call takes (0: instantaneous).
    pub delay: usize,
}

impl Default for Execution {
    /// Today's evaluation: the world waits, and the call takes no time.
    fn default() -> Self {
        Self {
            mode: ExecutionMode::Sync,
            delay: 0,
        }
    }
}

/// Longest delay accepted, in control steps (far beyond any chunk: a larger one is a typo, and
/// the step counts it adds must not overflow).
pub const MAX_DELAY: usize = 100_000;

/// Control steps a policy call of `latency_ms` takes in an environment running at `control_hz`
/// (rounded up: an action that is late by a fraction of a step is late).
pub fn delay_steps(latency_ms: f64, control_hz: f64) -> Result<usize> {
    if !(latency_ms.is_finite() && latency_ms >= 0.0) {
        return Err(Error::config(
            "delay-ms",
            format!("{latency_ms} is not a finite number of milliseconds >= 0"),
        ));
    }
    if !(control_hz.is_finite() && control_hz > 0.0) {
        return Err(Error::config(
            "delay-ms",
            format!("the environment's control rate {control_hz} Hz cannot convert milliseconds"),
        ));
    }
    Ok((latency_ms * control_hz / 1e3 - 1e-9).ceil().max(0.0) as usize)
}

/// The chunk schedule of one rollout: what each cycle executes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChunkPlan {
    /// Mode and delay.
    pub execution: Execution,
    /// Actions per chunk from the current observation on.
    pub chunk_len: usize,
    /// Actions spent of each chunk before the next call starts.
    pub horizon: usize,
}

impl ChunkPlan {
    /// The plan for chunks of `chunk_len` actions of which `n_action_steps` are executed. In
    /// async execution a delay longer than `n_action_steps` stretches the cycle to the delay
    /// (one call at a time); the chunk must outlast the call (`horizon + delay <= chunk_len`),
    /// else the error names `--delay` and the policy's sizes.
    pub fn new(execution: Execution, chunk_len: usize, n_action_steps: usize) -> Result<Self> {
        if execution.delay > MAX_DELAY {
            return Err(Error::config(
                "delay",
                format!("{} control steps; at most {MAX_DELAY}", execution.delay),
            ));
        }
        let horizon = match execution.mode {
            ExecutionMode::Sync => n_action_steps,
            _ => n_action_steps.max(execution.delay),
        };
        if execution.mode.is_async() && horizon + execution.delay > chunk_len {
            return Err(Error::config(
                "delay",
                format!(
                    "a delay of {} control steps with {horizon} actions per cycle needs chunks of \
                     at least {} actions from the current observation on; this policy's have \
                     {chunk_len} (policy.horizon - policy.n_obs_steps + 1): train with a longer \
                     policy.horizon or a shorter policy.n_action_steps",
                    execution.delay,
                    horizon + execution.delay
                ),
            ));
        }
        Ok(Self {
            execution,
            chunk_len,
            horizon,
        })
    }

    /// Index in a newly active chunk of the first action it executes: 0 for the first chunk of
    /// an episode and in sync execution, `delay` otherwise (the earlier ones ran from the old
    /// chunk while the policy computed).
    pub fn first_index(&self, first_of_episode: bool) -> usize {
        if self.execution.mode.is_async() && !first_of_episode {
            self.execution.delay
        } else {
            0
        }
    }

    /// Control steps the world waits for a call: every call in sync execution, only the first
    /// of an episode in async execution (nothing to execute yet).
    pub fn waits(&self, first_of_episode: bool) -> usize {
        if !self.execution.mode.is_async() || first_of_episode {
            self.execution.delay
        } else {
            0
        }
    }
}

/// How smooth an executed action sequence is: the jumps where one chunk hands over to the next
/// and the jerk over the whole sequence.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Smoothness {
    /// Euclidean distance between the last action executed from the old chunk and the first
    /// from the new one, at every handover.
    pub jumps: Vec<f64>,
    /// Per episode: the mean squared norm of the third difference of the executed actions
    /// (`a_t - 3 a_{t-1} + 3 a_{t-2} - a_{t-3}`); episodes of fewer than 4 steps have none.
    pub jerks: Vec<f64>,
}

/// Mean and largest handover jump, and the mean episode jerk (see [`Smoothness`]).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SmoothnessReport {
    /// Handovers measured.
    pub handovers: usize,
    /// Mean handover jump.
    pub mean_jump: f64,
    /// Largest handover jump.
    pub max_jump: f64,
    /// Mean over episodes of the mean squared third difference of the executed actions.
    pub mean_jerk: f64,
}

impl Smoothness {
    /// Records the handover from `last` (executed) to `first` (the new chunk's first).
    pub fn handover(&mut self, last: &[f32], first: &[f32]) {
        let d: f64 = last
            .iter()
            .zip(first)
            .map(|(a, b)| ((a - b) as f64).powi(2))
            .sum();
        self.jumps.push(d.sqrt());
    }

    /// Records the jerk of one episode's executed actions (nothing for fewer than 4).
    pub fn episode(&mut self, actions: &[Vec<f32>]) {
        if actions.len() < 4 {
            return;
        }
        let n = actions.len() - 3;
        let total: f64 = (3..actions.len())
            .map(|t| {
                (0..actions[t].len())
                    .map(|c| {
                        let a = |k: usize| actions[t - k][c] as f64;
                        (a(0) - 3.0 * a(1) + 3.0 * a(2) - a(3)).powi(2)
                    })
                    .sum::<f64>()
            })
            .sum();
        self.jerks.push(total / n as f64);
    }

    /// The summary written in the evaluation report.
    pub fn report(&self) -> SmoothnessReport {
        let mean = |v: &[f64]| {
            if v.is_empty() {
                0.0
            } else {
                v.iter().sum::<f64>() / v.len() as f64
            }
        };
        SmoothnessReport {
            handovers: self.jumps.len(),
            mean_jump: mean(&self.jumps),
            max_jump: self.jumps.iter().copied().fold(0.0, f64::max),
            mean_jerk: mean(&self.jerks),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn exec(mode: ExecutionMode, delay: usize) -> Execution {
        Execution { mode, delay }
    }

    #[test]
    fn plans_follow_the_real_time_chunking_constraints() {
        // Chunks of 15 actions from the observation on, 8 executed per cycle.
        let p = ChunkPlan::new(exec(ExecutionMode::Async, 4), 15, 8).unwrap();
        assert_eq!(
            (p.horizon, p.first_index(false), p.first_index(true)),
            (8, 4, 0)
        );
        assert_eq!((p.waits(true), p.waits(false)), (4, 0));
        // A delay beyond the executed actions stretches the cycle: 9 + 9 > 15 is refused.
        // A delay past the bound is refused before any arithmetic on it.
        for mode in [ExecutionMode::Sync, ExecutionMode::Async] {
            let e = ChunkPlan::new(exec(mode, usize::MAX), 15, 8)
                .unwrap_err()
                .to_string();
            assert!(e.contains("`delay`") && e.contains("at most"), "{e}");
        }
        let e = ChunkPlan::new(exec(ExecutionMode::Async, 9), 15, 8)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("`delay`") && e.contains("at least 18") && e.contains("15"),
            "{e}"
        );
        let p = ChunkPlan::new(exec(ExecutionMode::Async, 7), 15, 3).unwrap();
        assert_eq!(p.horizon, 7);
        // Sync execution takes any delay: the world waits for each call.
        let p = ChunkPlan::new(exec(ExecutionMode::Sync, 9), 3, 3).unwrap();
        assert_eq!((p.horizon, p.first_index(false), p.waits(false)), (3, 0, 9));
        // The paper configs' short chunks (horizon 4, 2 observations, 3 executed) allow no delay.
        assert!(ChunkPlan::new(exec(ExecutionMode::Async, 1), 3, 3).is_err());
        assert!(ChunkPlan::new(exec(ExecutionMode::Async, 0), 3, 3).is_ok());
    }

    #[test]
    fn milliseconds_round_up_to_control_steps() {
        assert_eq!(delay_steps(0.0, 10.0).unwrap(), 0);
        assert_eq!(delay_steps(100.0, 10.0).unwrap(), 1);
        assert_eq!(delay_steps(101.0, 10.0).unwrap(), 2);
        assert_eq!(delay_steps(35.0, 80.0).unwrap(), 3);
        assert!(delay_steps(f64::NAN, 10.0).is_err());
        assert!(delay_steps(10.0, 0.0).is_err());
    }

    #[test]
    fn modes_parse_by_name() {
        assert_eq!(ExecutionMode::parse("async").unwrap(), ExecutionMode::Async);
        assert_eq!(ExecutionMode::parse("sync").unwrap().name(), "sync");
        for m in ["rtc-guided", "rtc-trained"] {
            let mode = ExecutionMode::parse(m).unwrap();
            assert_eq!(mode.name(), m);
            assert!(mode.is_async() && mode.realtime().is_some());
        }
        assert!(!ExecutionMode::Sync.is_async() && ExecutionMode::Async.realtime().is_none());
        let e = ExecutionMode::parse("rtc").unwrap_err().to_string();
        assert!(
            e.contains("`execution`") && e.contains("rtc-guided or rtc-trained"),
            "{e}"
        );
    }

    #[test]
    fn jumps_and_jerk_match_hand_computation() {
        let mut s = Smoothness::default();
        s.handover(&[0.0, 0.0], &[3.0, 4.0]);
        s.handover(&[1.0, 1.0], &[1.0, 2.0]);
        // A quadratic path has zero third difference; a single spike of 1 at t = 3 in one
        // channel gives third differences 1, -3, 3, -1 at t = 3..6.
        let quad: Vec<Vec<f32>> = (0..6).map(|t| vec![(t * t) as f32, 0.0]).collect();
        s.episode(&quad);
        let mut spike = vec![vec![0.0f32]; 7];
        spike[3][0] = 1.0;
        s.episode(&spike);
        s.episode(&[vec![1.0], vec![2.0]]);
        let r = s.report();
        assert_eq!(r.handovers, 2);
        assert!((r.mean_jump - 3.0).abs() < 1e-12 && (r.max_jump - 5.0).abs() < 1e-12);
        // Episode jerks: 0 and (1 + 9 + 9 + 1) / 4 = 5; the 2-step episode has none.
        assert!((r.mean_jerk - 2.5).abs() < 1e-12, "{r:?}");
    }
}
