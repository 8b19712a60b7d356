//! Variability in the scripted demonstrations: a temporally correlated perturbation of the
//! expert's actions (an Ornstein-Uhlenbeck process per action dimension), recorded as the
//! executed action, as a human demonstrator's drift would be.
//!
//! The scripted experts are deterministic given the state, so a policy trained on them can
//! predict every action from the observation alone. Human demonstrations are not: the same
//! scene is solved along slightly different paths, and where the hand is heading is seen in the
//! last actions better than in the observation. This is what real-time chunking's committed
//! prefix carries (docs/notes/realtime.md, "Real-time chunking"), and `maniflow demos
//! --action-noise` records it.

use rand::rngs::StdRng;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};

/// A stationary Ornstein-Uhlenbeck perturbation of the expert's actions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActionNoise {
    /// Stationary standard deviation per action dimension, in action units (metres for the
    /// built-in tasks' position targets).
    pub std: f32,
    /// Correlation between consecutive steps, in `[0, 1)`: 0 is white noise, 0.9 keeps a
    /// drift for about 10 steps.
    pub correlation: f32,
}

impl ActionNoise {
    /// No perturbation: the expert as scripted.
    pub const NONE: Self = Self {
        std: 0.0,
        correlation: 0.0,
    };

    /// Checks the values, naming the command-line flags (`--action-noise`,
    /// `--noise-correlation`).
    pub fn validate(&self) -> Result<(), String> {
        if !(self.std.is_finite() && self.std >= 0.0) {
            return Err(format!(
                "--action-noise must be a finite standard deviation >= 0, got {}",
                self.std
            ));
        }
        if !(self.correlation.is_finite() && (0.0..1.0).contains(&self.correlation)) {
            return Err(format!(
                "--noise-correlation must be in [0, 1), got {}",
                self.correlation
            ));
        }
        Ok(())
    }

    /// The process of one episode, seeded from the episode's seed (the same episode records
    /// the same perturbation).
    pub(crate) fn process(&self, seed: u64, dims: usize) -> NoiseProcess {
        let mut rng = StdRng::seed_from_u64(seed ^ 0xD81F_7A3C_0E55_2B19);
        let state = (0..dims)
            .map(|_| {
                let e: f32 = StandardNormal.sample(&mut rng);
                self.std * e
            })
            .collect();
        NoiseProcess {
            noise: *self,
            rng,
            state,
        }
    }
}

/// The perturbation of one episode, advanced once per control step.
pub(crate) struct NoiseProcess {
    noise: ActionNoise,
    rng: StdRng,
    state: Vec<f32>,
}

impl NoiseProcess {
    /// `action` plus the current perturbation; then the perturbation moves one step.
    pub(crate) fn perturb(&mut self, action: &mut [f32]) {
        if self.noise.std == 0.0 {
            return;
        }
        let rho = self.noise.correlation;
        let innovation = self.noise.std * (1.0 - rho * rho).sqrt();
        for (a, n) in action.iter_mut().zip(self.state.iter_mut()) {
            *a += *n;
            let e: f32 = StandardNormal.sample(&mut self.rng);
            *n = rho * *n + innovation * e;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn series(noise: ActionNoise, seed: u64, steps: usize) -> Vec<f32> {
        let mut p = noise.process(seed, 1);
        (0..steps)
            .map(|_| {
                let mut a = [0.0f32];
                p.perturb(&mut a);
                a[0]
            })
            .collect()
    }

    #[test]
    fn the_process_has_the_asked_std_and_lag_one_correlation() {
        let noise = ActionNoise {
            std: 0.02,
            correlation: 0.9,
        };
        // Many short episodes: each starts from the stationary distribution.
        let mut xs = Vec::new();
        let (mut lag, mut var) = (0.0f64, 0.0f64);
        for seed in 0..400 {
            let s = series(noise, seed, 50);
            for w in s.windows(2) {
                lag += (w[0] * w[1]) as f64;
                var += (w[0] * w[0]) as f64;
            }
            xs.extend(s);
        }
        let std = (xs.iter().map(|x| (x * x) as f64).sum::<f64>() / xs.len() as f64).sqrt();
        assert!((std - 0.02).abs() < 0.001, "std {std}");
        let rho = lag / var;
        assert!((rho - 0.9).abs() < 0.02, "correlation {rho}");
        // Seeded: the same episode, the same perturbation; another episode, another.
        assert_eq!(series(noise, 3, 20), series(noise, 3, 20));
        assert_ne!(series(noise, 3, 20), series(noise, 4, 20));
    }

    #[test]
    fn no_noise_leaves_the_action_alone_and_bad_values_name_the_flag() {
        assert!(series(ActionNoise::NONE, 1, 10).iter().all(|x| *x == 0.0));
        let bad = |std, correlation| ActionNoise { std, correlation }.validate().unwrap_err();
        assert!(bad(-0.1, 0.5).contains("--action-noise"));
        assert!(bad(f32::NAN, 0.5).contains("--action-noise"));
        assert!(bad(0.1, 1.0).contains("--noise-correlation"));
        assert!(bad(0.1, -0.2).contains("--noise-correlation"));
        assert!(ActionNoise {
            std: 0.0,
            correlation: 0.0
        }
        .validate()
        .is_ok());
    }
}
