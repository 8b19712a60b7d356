//! Named random streams of a training run. Every random draw of training (weight
//! initialisation, shuffling, proprioception masking, augmentation, the objective's noise and
//! times, dropout, validation) takes its seed from [`stream_seed`] with its own [`Stream`], so
//! that no two purposes ever receive the same seed, whatever the step and batch numbers.

/// What a random draw is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stream {
    /// The network's initial weights.
    WeightInit = 1,
    /// The order of the training windows in an epoch (`i` = epoch).
    Shuffle = 2,
    /// Which samples get their proprioception zeroed (`i` = epoch, `j` = batch in the epoch).
    ProprioMask = 3,
    /// Image augmentation (`i` = epoch, `j` = batch in the epoch).
    Augment = 4,
    /// The objective's noise, times and step sizes (`i` = global step).
    Objective = 5,
    /// Burn's generator during a step: dropout masks (`i` = global step).
    Dropout = 6,
    /// The objective's draws on validation batch `i`.
    Validation = 7,
}

/// Largest `i` and `j` kept apart (2^30 steps, epochs or batches); larger ones wrap.
const INDEX_BITS: u32 = 30;

/// The seed of draw `(i, j)` of `stream` in a run seeded with `run_seed`. For one run seed,
/// distinct `(stream, i, j)` (with `i, j < 2^30`) give distinct seeds: they are packed into
/// one key without overlap, and the key is mixed with the run seed by a bijection.
pub fn stream_seed(run_seed: u64, stream: Stream, i: u64, j: u64) -> u64 {
    let mask = (1u64 << INDEX_BITS) - 1;
    let key = ((stream as u64) << (2 * INDEX_BITS)) | ((i & mask) << INDEX_BITS) | (j & mask);
    finalize(finalize(run_seed) ^ key)
}

/// SplitMix64's finaliser: a bijection of u64 that spreads every input bit over the output.
fn finalize(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashSet;

    #[test]
    fn streams_never_meet() {
        // The collisions of the old scheme: the mask stream of (epoch e, batch 0) against the
        // objective stream of step e (an epoch of one step), validation batch i against step
        // 0x7a1. Here every purpose over many indices gives distinct seeds.
        let streams = [
            Stream::WeightInit,
            Stream::Shuffle,
            Stream::ProprioMask,
            Stream::Augment,
            Stream::Objective,
            Stream::Dropout,
            Stream::Validation,
        ];
        let mut seen = HashSet::new();
        for s in streams {
            for i in (0..3000).chain([1 << 29, (1 << 30) - 1]) {
                for j in 0..3 {
                    assert!(seen.insert(stream_seed(42, s, i, j)), "{s:?} {i} {j}");
                }
            }
        }
        assert_ne!(
            stream_seed(42, Stream::ProprioMask, 5, 0),
            stream_seed(42, Stream::Objective, 5, 0)
        );
        // Another run seed gives other seeds.
        assert_ne!(
            stream_seed(1, Stream::Objective, 0, 0),
            stream_seed(2, Stream::Objective, 0, 0)
        );
    }

    #[test]
    fn finalize_is_a_bijection_on_a_sample() {
        let outs: HashSet<u64> = (0..100_000u64).map(finalize).collect();
        assert_eq!(outs.len(), 100_000);
    }
}
