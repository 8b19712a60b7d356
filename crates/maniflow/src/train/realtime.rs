//! Training-time real-time chunking (`train.realtime`): each training window draws a delay d
//! in `0..=max_delay` (0 for a `plain_fraction` of the windows, uniform in `1..=max_delay` for
//! the rest), the first d actions from the observation's time on are handed to the network
//! clean, at flow time 1, as the committed prefix, and the loss covers only the rest.
//!
//! Why not uniform in `0..=max_delay`: position i of the chunk is trained only in windows with
//! d <= i, so a uniform draw trains the first actions (those a robot runs at the start of an
//! episode and in synchronous execution) on a 1 / (max_delay + 1) share of the windows. On
//! `sim:push` with `max_delay = 8` that cost 26 points of success at delay 0
//! (docs/notes/realtime.md, "Real-time chunking"); half the windows without a prefix keeps every
//! position trained on at least half of them.
//! At inference the actions that will run while the policy computes go in there, and 1 or 2
//! steps produce a chunk that continues them (see [`crate::policy::realtime`]).

use burn::tensor::{Tensor, TensorData};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::nn::trunk::CommittedPrefix;

/// The most control steps a delay may be trained for (far beyond any chunk: a larger value
/// is a typo).
pub const MAX_TRAINED_DELAY: usize = 1000;

/// `[train.realtime]`: training with committed prefixes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RealtimeConfig {
    /// Longest committed prefix trained for, in control steps (the delay the policy will be
    /// able to absorb at inference).
    pub max_delay: usize,
    /// Share of the training windows without a committed prefix (delay 0); the others draw
    /// their delay uniformly in `1..=max_delay`.
    #[serde(default = "default_plain_fraction")]
    pub plain_fraction: f64,
}

fn default_plain_fraction() -> f64 {
    0.5
}

impl RealtimeConfig {
    /// Checks the section on its own, naming `train.realtime.max_delay`.
    pub fn validate(&self) -> Result<()> {
        if self.max_delay == 0 || self.max_delay > MAX_TRAINED_DELAY {
            return Err(Error::config(
                "train.realtime.max_delay",
                format!(
                    "must be in 1..={MAX_TRAINED_DELAY} control steps, got {}",
                    self.max_delay
                ),
            ));
        }
        if !(0.0..=1.0).contains(&self.plain_fraction) {
            return Err(Error::config(
                "train.realtime.plain_fraction",
                format!("must be in [0, 1], got {}", self.plain_fraction),
            ));
        }
        Ok(())
    }
}

/// How the committed prefixes of a run's training windows are drawn.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PrefixDraw {
    /// Position in the chunk of the action at the observation's time (`n_obs_steps - 1`): the
    /// prefix starts there.
    pub offset: usize,
    /// Largest delay drawn.
    pub max_delay: usize,
    /// Share of the windows drawn without a prefix.
    pub plain_fraction: f64,
}

impl PrefixDraw {
    /// The committed prefix of a batch of normalised action chunks, the delays drawn from
    /// `seed`: row i commits positions `offset .. offset + d_i`.
    ///
    /// # Shapes
    /// - actions: `[batch, horizon, action_dim]`
    pub fn draw(&self, actions: &Tensor<3>, seed: u64) -> CommittedPrefix {
        let [b, h, _] = actions.dims();
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed ^ 0x5EA1_7153_C0FF_EE00);
        let mut mask = vec![0f32; b * h];
        for row in mask.chunks_exact_mut(h) {
            let d = if rng.random::<f64>() < self.plain_fraction {
                0
            } else {
                rng.random_range(1..=self.max_delay.max(1))
            };
            let end = (self.offset + d).min(h);
            row[self.offset.min(end)..end].fill(1.0);
        }
        CommittedPrefix {
            actions: actions.clone().detach(),
            mask: Tensor::from_data(TensorData::new(mask, [b, h]), &actions.device()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Device;

    fn values(t: Tensor<3>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap()
    }

    #[test]
    fn delays_are_zero_for_the_plain_share_then_uniform_and_start_at_the_observation() {
        let device = Device::flex();
        let actions = Tensor::<3>::zeros([4000, 10, 2], &device);
        let draw = PrefixDraw {
            offset: 1,
            max_delay: 3,
            plain_fraction: 0.25,
        };
        let prefix = draw.draw(&actions, 7);
        assert_eq!(values(prefix.actions), values(actions.clone()));
        let mask = prefix.mask.into_data().try_to_vec::<f32>().unwrap();
        let mut counts = [0usize; 4];
        for row in mask.chunks_exact(10) {
            // Never the past action at position 0, a contiguous run from position 1.
            assert_eq!(row[0], 0.0);
            let d = row.iter().filter(|m| **m == 1.0).count();
            assert!(row[1..=d].iter().all(|m| *m == 1.0), "{row:?}");
            counts[d] += 1;
        }
        // A quarter without a prefix, the rest evenly over 1..=3.
        for c in counts {
            assert!((850..1150).contains(&c), "{counts:?}");
        }
        // The same seed draws the same delays.
        let again = draw.draw(&actions, 7).mask.into_data();
        assert_eq!(mask, again.try_to_vec::<f32>().unwrap());
    }

    #[test]
    fn settings_are_checked_by_key() {
        let cfg = |max_delay, plain_fraction| RealtimeConfig {
            max_delay,
            plain_fraction,
        };
        for bad in [0, MAX_TRAINED_DELAY + 1] {
            let err = cfg(bad, 0.5).validate().unwrap_err();
            assert!(
                err.to_string().contains("train.realtime.max_delay"),
                "{err}"
            );
        }
        for bad in [-0.1, 1.5, f64::NAN] {
            let err = cfg(4, bad).validate().unwrap_err();
            assert!(err.to_string().contains("plain_fraction"), "{err}");
        }
        assert!(cfg(4, 0.5).validate().is_ok());
    }
}
