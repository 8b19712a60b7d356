//! Plain conditional flow matching / rectified flow (Lipman et al. 2023, Liu et al. 2023) on the
//! same network and encoder: every row trains the instantaneous velocity at dt = 0 with target
//! `x1 - x0`, and sampling integrates it with Euler steps, the network always seeing dt = 0. It
//! is ManiFlow without the consistency rows (the paper's "Flow Matching" baseline).
//!
//! With `prediction = "sample"` the network outputs the clean chunk `x1` instead of the
//! velocity, trained by `|x1_hat - x1|^2`, and sampling uses the velocity it implies on the
//! straight path, `v = (x1_hat - x_t) / (1 - t)` (the "x-prediction" parameterisation; DP3's
//! DDIM with `prediction = "sample"` is the diffusion counterpart). At high noise its target is
//! the action itself, a regression target, rather than the noise-laden `x1 - x0`.

use burn::tensor::Tensor;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

use super::sampling::{euler_sample_predicted_chunks, euler_sample_with};
use super::standard_normal;
use super::time_sampler::{sampler_settings, TimeSampler, TimeSamplerKind, TimeSamplerParams};
use super::CachedNetwork;
use super::{
    mse_part, regress, straight_path, LossInputs, LossParts, Objective, ObjectiveSettings,
    ObjectiveSpec, Regression,
};
use crate::error::{Error, Result};

/// What the flow network outputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FlowPrediction {
    /// The velocity `x1 - x0` (rectified flow; the default).
    Velocity,
    /// The clean chunk `x1`; the velocity is derived from it.
    Sample,
}

sampler_settings! {
    /// Settings of flow matching (`[objective]` with `kind = "flow"`).
    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields, default)]
    pub struct FlowMatchingConfig {
        /// Distribution of t (default: ManiFlow's flow-row sampler, so that the comparison
        /// isolates the consistency rows).
        pub t_sampler: TimeSamplerKind,
    } {
        /// T of the `discrete` sampler's grid.
        pub discrete_steps: usize,
        /// What the network outputs: the velocity, or the clean chunk.
        pub prediction: FlowPrediction,
    }
}

impl Default for FlowMatchingConfig {
    fn default() -> Self {
        sampler_settings!(@defaults Self {
            t_sampler: TimeSamplerKind::Beta,
            discrete_steps: 10,
            prediction: FlowPrediction::Velocity,
        })
    }
}

impl FlowMatchingConfig {
    /// The parameters of the time sampler.
    pub fn sampler_params(&self) -> TimeSamplerParams {
        self.time_sampler_params(self.discrete_steps)
    }
}

impl ObjectiveSettings for FlowMatchingConfig {
    fn validate(&self) -> Result<()> {
        self.sampler_params().validate()?;
        if self.discrete_steps == 0 {
            return Err(Error::config(
                "objective.discrete_steps",
                "must be at least 1",
            ));
        }
        Ok(())
    }
}

/// The flow-matching objective.
#[derive(Debug, Clone)]
pub struct FlowMatchingObjective {
    t: TimeSampler,
    prediction: FlowPrediction,
}

impl FlowMatchingObjective {
    /// Noise `[batch * chunk_len]` and t `[batch]` for one batch, from `seed`.
    pub fn draw(&self, seed: u64, batch: usize, chunk_len: usize) -> (Vec<f32>, Vec<f32>) {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let t = self
            .t
            .sample_n(&mut rng, batch)
            .into_iter()
            .map(|x| x as f32)
            .collect();
        let noise = standard_normal(&mut rng, batch * chunk_len);
        (noise, t)
    }
}

impl Objective for FlowMatchingObjective {
    fn kind(&self) -> &'static str {
        "flow"
    }

    fn loss_names(&self) -> &'static [&'static str] {
        &["flow"]
    }

    /// `|v(x_t, t, 0) - (x1 - x0)|^2` averaged over the batch, `x_t = (1 - t) x0 + t x1`; with
    /// sample prediction `|x1_hat(x_t, t, 0) - x1|^2`.
    fn loss(&self, inputs: LossInputs<'_>) -> LossParts {
        let (pred, target, ()) = regress(inputs, |batch| {
            let [b, h, a] = batch.dims();
            let (noise, t) = self.draw(batch.seed, b, h * a);
            let x1 = batch.actions;
            let (x0, t, x) = straight_path(&noise, &t, &x1);
            let step = Tensor::zeros([b], &x1.device());
            let target = match self.prediction {
                FlowPrediction::Velocity => x1 - x0,
                FlowPrediction::Sample => x1,
            };
            (Regression { x, t, step, target }, ())
        });
        mse_part("flow", pred, target)
    }

    fn reads_step_input(&self) -> bool {
        false
    }

    fn trains_with_prefix(&self) -> bool {
        true
    }

    fn samples_velocity(&self) -> bool {
        self.prediction == FlowPrediction::Velocity
    }

    fn sample(&self, net: &mut CachedNetwork<'_>, x0: Tensor<3>, steps: usize) -> Tensor<3> {
        match self.prediction {
            FlowPrediction::Velocity => euler_sample_with(net, x0, steps, |_, _| 0.0),
            FlowPrediction::Sample => euler_sample_predicted_chunks(net, x0, steps, |_, _| 0.0),
        }
    }
}

impl ObjectiveSpec for FlowMatchingObjective {
    type Settings = FlowMatchingConfig;

    fn new(s: &FlowMatchingConfig) -> Self {
        Self {
            t: TimeSampler::from_params(s.t_sampler, &s.sampler_params()),
            prediction: s.prediction,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::flow::test_nets::{constant_velocity_net, loss_on, sampled, two_chunks};
    use burn::tensor::Device;

    #[test]
    fn loss_is_the_velocity_error_against_x1_minus_x0() {
        let device = Device::flex();
        let v = [0.5f32, -1.0];
        let net = constant_velocity_net(v, &device);
        let obj = FlowMatchingObjective::new(&FlowMatchingConfig::default());
        let actions = two_chunks([0.0, 1.0, 2.0, -2.0], &device);
        let (noise, t) = obj.draw(7, 2, 2);
        assert!(t.iter().all(|t| (0.0..=0.999).contains(t)));
        let x1 = [0.0f32, 1.0, 2.0, -2.0];
        let want: f64 = (0..4)
            .map(|i| ((v[i % 2] - (x1[i] - noise[i])) as f64).powi(2))
            .sum::<f64>()
            / 4.0;
        let parts = loss_on(&obj, &net, actions, 7);
        let got = parts.values();
        assert_eq!(got[0].0, "flow");
        assert!((got[0].1 - want).abs() < 1e-5, "{got:?} vs {want}");
        assert_eq!(parts.parts[0].count, 4);
    }

    #[test]
    fn sampling_integrates_the_velocity_over_unit_time() {
        let device = Device::flex();
        let net = constant_velocity_net([0.5, -1.0], &device);
        let obj = FlowMatchingObjective::new(&FlowMatchingConfig::default());
        for steps in [1, 4] {
            let x = sampled(&obj, &net, [1.0, 2.0], steps);
            assert!(
                (x[0] - 1.5).abs() < 1e-5 && (x[1] - 1.0).abs() < 1e-5,
                "{x:?}"
            );
        }
    }

    /// A network that always predicts the chunk `[0.5, -1]`, and flow matching with sample
    /// prediction.
    fn sample_predicting(device: &Device) -> (crate::nn::ditx::Ditx, FlowMatchingObjective) {
        let net = constant_velocity_net([0.5, -1.0], device);
        let obj = FlowMatchingObjective::new(&FlowMatchingConfig {
            prediction: FlowPrediction::Sample,
            ..FlowMatchingConfig::default()
        });
        (net, obj)
    }

    /// With sample prediction the loss is the error of the network's output against the clean
    /// chunk itself, whatever the noise and t.
    #[test]
    fn sample_prediction_loss_is_the_error_against_x1() {
        let device = Device::flex();
        let (net, obj) = sample_predicting(&device);
        let x1 = [0.0f32, 1.0, 2.0, -2.0];
        let actions = two_chunks(x1, &device);
        // (0.5 - 0)^2 + (-1 - 1)^2 + (0.5 - 2)^2 + (-1 + 2)^2 = 0.25 + 4 + 2.25 + 1, over 4.
        let want = 7.5 / 4.0;
        let parts = loss_on(&obj, &net, actions, 7);
        let got = parts.values();
        assert!((got[0].1 - want).abs() < 1e-5, "{got:?} vs {want}");
    }

    /// Sampling with sample prediction follows the implied velocity `(x1_hat - x) / (1 - t)`:
    /// a network that always predicts `c` moves x a fraction `dt / (1 - t)` of the way to `c`
    /// per step, so every step count ends exactly at `c` (where the velocity sampler would add
    /// `c` to x0 once).
    #[test]
    fn sample_prediction_sampling_lands_on_the_predicted_chunk() {
        let device = Device::flex();
        let (net, obj) = sample_predicting(&device);
        for steps in [1, 2, 4, 10] {
            let x = sampled(&obj, &net, [1.0, 2.0], steps);
            assert!(
                (x[0] - 0.5).abs() < 1e-5 && (x[1] + 1.0).abs() < 1e-5,
                "{steps} steps: {x:?}"
            );
        }
    }
}
