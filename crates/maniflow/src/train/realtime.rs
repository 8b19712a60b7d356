//! Training-time real-time chunking (`train.realtime`): each training window draws a delay d
//! in `0..=max_delay`, the first d actions from the observation's time on are handed to the
//! network clean, at flow time 1, as the committed prefix, and the loss covers only the rest.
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
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RealtimeConfig {
    /// Longest committed prefix trained for, in control steps (the delay the policy will be
    /// able to absorb at inference); each window draws its delay uniformly in
    /// `0..=max_delay`.
    pub max_delay: usize,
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
        Ok(())
    }
}

/// How the committed prefixes of a run's training windows are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PrefixDraw {
    /// Position in the chunk of the action at the observation's time (`n_obs_steps - 1`): the
    /// prefix starts there.
    pub offset: usize,
    /// Largest delay drawn.
    pub max_delay: usize,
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
            let d = rng.random_range(0..=self.max_delay);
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

    #[test]
    fn delays_are_uniform_from_zero_to_the_maximum_and_start_at_the_observation() {
        let device = Device::flex();
        let actions = Tensor::<3>::zeros([4000, 10, 2], &device);
        let draw = PrefixDraw {
            offset: 1,
            max_delay: 3,
        };
        let mask = draw
            .draw(&actions, 7)
            .mask
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let mut counts = [0usize; 4];
        for row in mask.chunks_exact(10) {
            // Never the past action at position 0, a contiguous run from position 1.
            assert_eq!(row[0], 0.0);
            let d = row.iter().filter(|m| **m == 1.0).count();
            assert!(row[1..=d].iter().all(|m| *m == 1.0), "{row:?}");
            counts[d] += 1;
        }
        for c in counts {
            assert!((850..1150).contains(&c), "{counts:?}");
        }
        // The same seed draws the same delays.
        let again = draw
            .draw(&actions, 7)
            .mask
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert_eq!(mask, again);
    }

    #[test]
    fn max_delay_must_be_positive_and_bounded() {
        for bad in [0, MAX_TRAINED_DELAY + 1] {
            let err = RealtimeConfig { max_delay: bad }.validate().unwrap_err();
            assert!(
                err.to_string().contains("train.realtime.max_delay"),
                "{err}"
            );
        }
        assert!(RealtimeConfig { max_delay: 4 }.validate().is_ok());
    }
}
