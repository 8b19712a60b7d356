//! Per-connection state: the observation history and, for smooth execution, temporal ensembling
//! of overlapping action chunks (ACT-style exponential weights).

use std::collections::VecDeque;

use maniflow::rollout::ObsHistory;

/// How a reply's actions are chosen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Execution {
    /// Reply with the `n_action_steps` actions of each chunk; the client plays them open-loop.
    Chunk,
    /// Reply with one action per request: the weighted mean of every stored chunk's prediction
    /// for the current step, weight `exp(-k * i)` with i = 0 for the oldest chunk.
    Ensemble {
        /// Decay k of the weights (ACT uses 0.01).
        k: f64,
    },
}

/// Overlapping chunks predicted at earlier steps.
#[derive(Debug, Clone, Default)]
pub struct Ensembler {
    /// (step the chunk starts at, actions from that step on).
    chunks: VecDeque<(u64, Vec<Vec<f32>>)>,
}

impl Ensembler {
    /// Stores the chunk predicted at `step` (its first action is for `step`).
    pub fn add(&mut self, step: u64, actions: Vec<Vec<f32>>) {
        self.chunks.push_back((step, actions));
        // Drop chunks that no longer cover the current step.
        while let Some((s, a)) = self.chunks.front() {
            if s + (a.len() as u64) <= step {
                self.chunks.pop_front();
            } else {
                break;
            }
        }
    }

    /// The ensembled action for `step`.
    pub fn action(&self, step: u64, k: f64) -> Option<Vec<f32>> {
        let mut acc: Option<Vec<f64>> = None;
        let mut total = 0.0;
        for (i, (s, a)) in self
            .chunks
            .iter()
            .filter(|(s, a)| *s <= step && step < s + a.len() as u64)
            .enumerate()
        {
            let w = (-k * i as f64).exp();
            let act = &a[(step - s) as usize];
            let acc = acc.get_or_insert_with(|| vec![0.0; act.len()]);
            for (x, v) in acc.iter_mut().zip(act) {
                *x += w * *v as f64;
            }
            total += w;
        }
        acc.map(|a| a.into_iter().map(|x| (x / total) as f32).collect())
    }
}

/// State of one client connection.
#[derive(Debug, Clone)]
pub struct Session {
    /// Observation history.
    pub history: ObsHistory,
    /// Requests served so far (the step index of the next action).
    pub step: u64,
    /// Chunks for temporal ensembling.
    pub ensembler: Ensembler,
    /// The latest `prompt` this connection sent (a language policy keeps acting on it until
    /// a request brings another).
    pub prompt: Option<String>,
}

impl Session {
    /// A fresh session keeping `n_obs_steps` observations.
    pub fn new(n_obs_steps: usize) -> Self {
        Self {
            history: ObsHistory::new(n_obs_steps),
            step: 0,
            ensembler: Ensembler::default(),
            prompt: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ensemble_weights_oldest_most() {
        let mut e = Ensembler::default();
        e.add(0, vec![vec![0.0], vec![0.0], vec![0.0]]);
        e.add(1, vec![vec![10.0], vec![10.0], vec![10.0]]);
        // Step 1: chunk 0 (weight 1) says 0, chunk 1 (weight e^-k) says 10.
        let k = 0.5f64;
        let w = (-k).exp();
        let got = e.action(1, k).unwrap()[0] as f64;
        assert!((got - 10.0 * w / (1.0 + w)).abs() < 1e-5, "{got}");
        // Step 3: only chunk 1 covers it.
        assert_eq!(e.action(3, k).unwrap(), vec![10.0]);
        assert!(e.action(4, k).is_none());
        e.add(4, vec![vec![1.0]]);
        assert_eq!(e.chunks.len(), 1, "chunks that ended are dropped");
    }
}
