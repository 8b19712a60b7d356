//! DP3's diffusion objective on the same network and encoder: DDPM training with noise (epsilon)
//! prediction over `num_train_timesteps` steps of a squared-cosine beta schedule, sampled with
//! DDIM (eta = 0) in any number of steps (the authors' `dp3.py` with diffusers'
//! `DDIMScheduler`: `squaredcos_cap_v2`, `clip_sample`, `set_alpha_to_one`, `steps_offset = 0`,
//! "leading" timestep spacing).
//!
//! Notation here: `a` is the normalised clean action chunk, `e ~ N(0, I)` the noise,
//! `x_k = sqrt(abar_k) a + sqrt(1 - abar_k) e` the noised chunk at step k. The network sees
//! `t = k / num_train_timesteps` and a step input of 0 (its dt input is unused by diffusion).

use burn::tensor::{Tensor, TensorData};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use super::standard_normal;
use super::CachedNetwork;
use super::{
    column, mse_part, regress, LossInputs, LossParts, Objective, ObjectiveSettings, ObjectiveSpec,
    Regression,
};
use crate::checks::positive;
use crate::error::{Error, Result};

/// The beta schedule of the forward process.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BetaSchedule {
    /// `abar(s) = cos((s + 0.008) / 1.008 * pi / 2)^2`, betas capped at 0.999 (DP3).
    SquaredcosCapV2,
    /// Betas linear from `beta_start` to `beta_end`.
    Linear,
}

/// What the network predicts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Prediction {
    /// The noise e (DP3).
    Epsilon,
    /// The clean chunk a.
    Sample,
}

/// Settings of the diffusion objective (`[objective]` with `kind = "ddim"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DdimConfig {
    /// Diffusion steps of training (DP3: 100).
    pub num_train_timesteps: usize,
    /// Beta schedule.
    pub beta_schedule: BetaSchedule,
    /// First beta of the linear schedule.
    pub beta_start: f64,
    /// Last beta of the linear schedule.
    pub beta_end: f64,
    /// Network target.
    pub prediction: Prediction,
    /// Clip the predicted clean chunk to [-1, 1] in each DDIM step (DP3: true).
    pub clip_sample: bool,
}

impl Default for DdimConfig {
    fn default() -> Self {
        Self {
            num_train_timesteps: 100,
            beta_schedule: BetaSchedule::SquaredcosCapV2,
            beta_start: 1e-4,
            beta_end: 0.02,
            prediction: Prediction::Epsilon,
            clip_sample: true,
        }
    }
}

impl ObjectiveSettings for DdimConfig {
    fn validate(&self) -> Result<()> {
        positive("objective.num_train_timesteps", self.num_train_timesteps)?;
        if self.num_train_timesteps > 100_000 {
            return Err(Error::config(
                "objective.num_train_timesteps",
                "exceeds the limit of 100000",
            ));
        }
        for (key, v) in [
            ("objective.beta_start", self.beta_start),
            ("objective.beta_end", self.beta_end),
        ] {
            if !(v.is_finite() && v > 0.0 && v < 1.0) {
                return Err(Error::config(key, format!("must be in (0, 1), got {v}")));
            }
        }
        Ok(())
    }
}

/// The diffusion objective with its cumulative alphas.
#[derive(Debug, Clone)]
pub struct DdimObjective {
    cfg: DdimConfig,
    /// `abar_k` for k = 0..num_train_timesteps.
    alphas_cumprod: Vec<f64>,
}

/// Betas of `cfg`'s schedule (diffusers' `betas_for_alpha_bar` for the cosine one).
pub fn betas(cfg: &DdimConfig) -> Vec<f64> {
    let n = cfg.num_train_timesteps;
    match cfg.beta_schedule {
        BetaSchedule::SquaredcosCapV2 => {
            let abar = |s: f64| {
                ((s + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2)
                    .cos()
                    .powi(2)
            };
            (0..n)
                .map(|i| {
                    let (t1, t2) = (i as f64 / n as f64, (i + 1) as f64 / n as f64);
                    (1.0 - abar(t2) / abar(t1)).min(0.999)
                })
                .collect()
        }
        BetaSchedule::Linear => (0..n)
            .map(|i| {
                let f = if n > 1 {
                    i as f64 / (n - 1) as f64
                } else {
                    0.0
                };
                cfg.beta_start + f * (cfg.beta_end - cfg.beta_start)
            })
            .collect(),
    }
}

impl DdimObjective {
    /// `abar_k`.
    pub fn alpha_bar(&self, k: usize) -> f64 {
        self.alphas_cumprod[k]
    }

    /// The DDIM timesteps of an `steps`-step sampler, from the noisiest: `(S - 1 - i) * (T / S)`
    /// (diffusers' "leading" spacing, `steps_offset = 0`); more steps than T (refused by
    /// `check_steps`) are capped at T.
    pub fn timesteps(&self, steps: usize) -> Vec<usize> {
        let t = self.cfg.num_train_timesteps;
        let s = steps.clamp(1, t);
        let ratio = t / s;
        (0..s).rev().map(|i| i * ratio).collect()
    }

    /// Noise `[batch * chunk_len]` and steps k `[batch]` for one batch, from `seed`.
    pub fn draw(&self, seed: u64, batch: usize, chunk_len: usize) -> (Vec<f32>, Vec<usize>) {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let k = (0..batch)
            .map(|_| rng.random_range(0..self.cfg.num_train_timesteps))
            .collect();
        let noise = standard_normal(&mut rng, batch * chunk_len);
        (noise, k)
    }
}

impl Objective for DdimObjective {
    fn kind(&self) -> &'static str {
        "ddim"
    }

    fn loss_names(&self) -> &'static [&'static str] {
        &["mse"]
    }

    /// `|net(x_k, k / T, 0) - target|^2` with target e (epsilon) or a (sample).
    fn loss(&self, inputs: LossInputs<'_>) -> LossParts {
        let (pred, target, ()) = regress(inputs, |batch| {
            let [b, h, a] = batch.dims();
            let (noise, k) = self.draw(batch.seed, b, h * a);
            let clean = batch.actions;
            let plain = clean.device();
            let e = Tensor::<3>::from_data(TensorData::new(noise, [b, h, a]), &plain);
            let col = |f: &dyn Fn(usize) -> f64| {
                column(&k.iter().map(|&k| f(k) as f32).collect::<Vec<_>>(), &plain)
            };
            let sa = col(&|k| self.alpha_bar(k).sqrt()).reshape([b, 1, 1]);
            let sn = col(&|k| (1.0 - self.alpha_bar(k)).sqrt()).reshape([b, 1, 1]);
            let x = clean.clone() * sa + e.clone() * sn;
            let t = col(&|k| k as f64 / self.cfg.num_train_timesteps as f64);
            let step = Tensor::zeros([b], &plain);
            let target = match self.cfg.prediction {
                Prediction::Epsilon => e,
                Prediction::Sample => clean,
            };
            (Regression { x, t, step, target }, ())
        });
        mse_part("mse", pred, target)
    }

    fn check_steps(&self, steps: usize) -> std::result::Result<(), String> {
        let t = self.cfg.num_train_timesteps;
        super::within_step_limit(steps)?;
        if steps == 0 || steps > t {
            return Err(format!(
                "DDIM samples with 1 to objective.num_train_timesteps = {t} steps, got {steps}"
            ));
        }
        Ok(())
    }

    fn reads_step_input(&self) -> bool {
        false
    }

    /// DDIM (eta = 0) from `x0` ~ N(0, I) over [`DdimObjective::timesteps`].
    fn sample(&self, net: &mut CachedNetwork<'_>, x0: Tensor<3>, steps: usize) -> Tensor<3> {
        let ts = self.timesteps(steps);
        let ratio = self.cfg.num_train_timesteps / ts.len();
        let mut x = x0;
        for &k in &ts {
            let t = k as f64 / self.cfg.num_train_timesteps as f64;
            let out = net.forward(x.clone(), t, 0.0);
            let at = self.alpha_bar(k);
            // set_alpha_to_one: the step before k = 0 is the clean chunk.
            let ap = if k >= ratio {
                self.alpha_bar(k - ratio)
            } else {
                1.0
            };
            let (sa, sn) = (at.sqrt(), (1.0 - at).sqrt());
            let (mut a_hat, e_hat) = match self.cfg.prediction {
                Prediction::Epsilon => ((x.clone() - out.clone() * sn) / sa, out),
                Prediction::Sample => {
                    let e = (x.clone() - out.clone() * sa) / sn.max(1e-12);
                    (out, e)
                }
            };
            if self.cfg.clip_sample {
                a_hat = a_hat.clamp(-1.0, 1.0);
            }
            x = a_hat * ap.sqrt() + e_hat * (1.0 - ap).sqrt();
        }
        x
    }
}

impl ObjectiveSpec for DdimObjective {
    type Settings = DdimConfig;

    fn new(settings: &DdimConfig) -> Self {
        let mut abar = 1.0;
        let alphas_cumprod = betas(settings)
            .into_iter()
            .map(|b| {
                abar *= 1.0 - b;
                abar
            })
            .collect();
        Self {
            cfg: settings.clone(),
            alphas_cumprod,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::flow::test_nets::{constant_velocity_net, loss_on, sampled, two_chunks};
    use burn::tensor::Device;

    #[test]
    fn schedule_and_timesteps_match_diffusers() {
        let obj = DdimObjective::new(&DdimConfig::default());
        // diffusers 0.31 DDIMScheduler(100, squaredcos_cap_v2, set_alpha_to_one, steps_offset 0):
        // betas[0] = 6.3128158e-4, betas[99] = 0.999 (capped), alphas_cumprod[0] = 0.99936873,
        // alphas_cumprod[99] = 2.4285407e-7; set_timesteps(10) = [90, 80, ..., 0],
        // set_timesteps(3) = [66, 33, 0].
        let b = betas(&DdimConfig::default());
        assert!((b[0] - 6.3128158e-4).abs() < 1e-9, "{}", b[0]);
        assert!((b[99] - 0.999).abs() < 1e-12);
        assert!((obj.alpha_bar(0) - 0.99936873).abs() < 1e-7);
        assert!((obj.alpha_bar(99) - 2.4285407e-7).abs() < 1e-11);
        assert_eq!(
            obj.timesteps(10),
            vec![90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
        );
        assert_eq!(obj.timesteps(3), vec![66, 33, 0]);
        assert_eq!(obj.timesteps(1), vec![0]);
        assert_eq!(obj.timesteps(1000).len(), 100);
        assert!(obj.check_steps(100).is_ok());
        let e = obj.check_steps(101).unwrap_err();
        assert!(
            e.contains("num_train_timesteps = 100") && e.contains("101"),
            "{e}"
        );
    }

    /// One DDIM step from k = 0 lands on the predicted clean chunk (abar_prev = 1):
    /// `(x - sqrt(1 - abar_0) v) / sqrt(abar_0)`, clipped to [-1, 1].
    #[test]
    fn one_step_sampling_matches_hand_computation() {
        let device = Device::flex();
        let v = [0.5f32, -1.0];
        let net = constant_velocity_net(v, &device);
        let obj = DdimObjective::new(&DdimConfig::default());
        let got = sampled(&obj, &net, [0.3, 3.0], 1);
        let a0 = obj.alpha_bar(0);
        let want0 = ((0.3 - (1.0 - a0).sqrt() * 0.5) / a0.sqrt()) as f32;
        assert!((got[0] - want0).abs() < 1e-5, "{got:?} vs {want0}");
        assert_eq!(got[1], 1.0, "clipped");
        // Training: the loss of a network predicting the constant v is |v - e|^2.
        let actions = two_chunks([0.1, -0.2, 0.4, 0.9], &device);
        let (noise, _) = obj.draw(5, 2, 2);
        let want: f64 = (0..4)
            .map(|i| ((v[i % 2] - noise[i]) as f64).powi(2))
            .sum::<f64>()
            / 4.0;
        let parts = loss_on(&obj, &net, actions, 5);
        assert!((parts.values()[0].1 - want).abs() < 1e-5);
    }
}
