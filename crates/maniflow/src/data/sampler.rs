//! Sequence sampler (Diffusion Policy's `SequenceSampler`): every window of `horizon` frames
//! inside an episode, allowing `n_obs_steps - 1` padded frames before its start and
//! `n_action_steps - 1` after its end; padding repeats the first / last frame of the episode.

use rand::seq::SliceRandom;
use rand::SeedableRng;

/// One training sample: `horizon` buffer frame indices, already padded.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Window {
    /// Episode the window belongs to.
    pub episode: usize,
    /// Buffer frame index for each of the `horizon` positions.
    pub frames: Vec<usize>,
}

/// All windows of a set of episodes.
#[derive(Debug, Clone)]
pub struct SequenceSampler {
    /// Windows, in episode order.
    pub windows: Vec<Window>,
}

impl SequenceSampler {
    /// Builds the windows of the episodes in `episodes` (indices into `episode_ends`).
    pub fn new(
        episode_ends: &[usize],
        episodes: &[usize],
        horizon: usize,
        pad_before: usize,
        pad_after: usize,
    ) -> Self {
        let mut windows = Vec::new();
        for &ep in episodes {
            let start = if ep == 0 { 0 } else { episode_ends[ep - 1] };
            let end = episode_ends[ep];
            let len = (end - start) as i64;
            let min_start = -(pad_before as i64);
            let max_start = len - horizon as i64 + pad_after as i64;
            for s in min_start..=max_start {
                let frames = (0..horizon as i64)
                    .map(|k| (s + k).clamp(0, len - 1) as usize + start)
                    .collect();
                windows.push(Window {
                    episode: ep,
                    frames,
                });
            }
        }
        Self { windows }
    }

    /// Number of windows.
    pub fn len(&self) -> usize {
        self.windows.len()
    }

    /// Whether there are no windows.
    pub fn is_empty(&self) -> bool {
        self.windows.is_empty()
    }
}

/// Seeded episode split: returns (train episodes, validation episodes). At least one episode is
/// held out when `val_ratio > 0` and there are two or more; at most `max_train` are kept for
/// training (a seeded subset).
pub fn split_episodes(
    n_episodes: usize,
    val_ratio: f64,
    max_train: Option<usize>,
    seed: u64,
) -> (Vec<usize>, Vec<usize>) {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut order: Vec<usize> = (0..n_episodes).collect();
    order.shuffle(&mut rng);
    let n_val = if val_ratio <= 0.0 || n_episodes < 2 {
        0
    } else {
        ((n_episodes as f64 * val_ratio).round() as usize).clamp(1, n_episodes - 1)
    };
    let mut val: Vec<usize> = order[..n_val].to_vec();
    let mut train: Vec<usize> = order[n_val..].to_vec();
    if let Some(cap) = max_train {
        train.truncate(cap);
    }
    train.sort_unstable();
    val.sort_unstable();
    (train, val)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn windows_and_padding_on_two_episodes() {
        // Episode 0: frames 0..3 (len 3); episode 1: frames 3..8 (len 5). horizon 4,
        // pad_before 1 (n_obs 2), pad_after 2 (n_action 3).
        let s = SequenceSampler::new(&[3, 8], &[0, 1], 4, 1, 2);
        let ep0: Vec<Vec<usize>> = s
            .windows
            .iter()
            .filter(|w| w.episode == 0)
            .map(|w| w.frames.clone())
            .collect();
        // Starts -1..=1 (len 3 - 4 + 2 = 1).
        assert_eq!(
            ep0,
            vec![vec![0, 0, 1, 2], vec![0, 1, 2, 2], vec![1, 2, 2, 2]]
        );
        let ep1: Vec<Vec<usize>> = s
            .windows
            .iter()
            .filter(|w| w.episode == 1)
            .map(|w| w.frames.clone())
            .collect();
        // Starts -1..=3: 5 windows, never crossing into episode 0.
        assert_eq!(ep1.len(), 5);
        assert_eq!(ep1[0], vec![3, 3, 4, 5]);
        assert_eq!(ep1[4], vec![6, 7, 7, 7]);
        assert!(ep1.iter().flatten().all(|&f| (3..8).contains(&f)));
    }

    #[test]
    fn split_is_seeded_and_disjoint() {
        let (tr, va) = split_episodes(10, 0.2, None, 1);
        assert_eq!(va.len(), 2);
        assert_eq!(tr.len(), 8);
        assert!(tr.iter().all(|e| !va.contains(e)));
        assert_eq!(split_episodes(10, 0.2, None, 1), (tr.clone(), va.clone()));
        let (tr3, _) = split_episodes(10, 0.2, Some(3), 1);
        assert_eq!(tr3.len(), 3);
        assert_eq!(split_episodes(1, 0.5, None, 0), (vec![0], vec![]));
    }
}
