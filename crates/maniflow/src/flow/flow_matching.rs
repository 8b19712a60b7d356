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
use super::time_sampler::{TimeSampler, TimeSamplerKind, TimeSamplerParams};
use super::CachedNetwork;
use super::{
    lift, straight_path, LossInputs, LossPart, LossParts, Objective, ObjectiveSettings,
    ObjectiveSpec,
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

/// Settings of flow matching (`[objective]` with `kind = "flow"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FlowMatchingConfig {
    /// Distribution of t (default: ManiFlow's flow-row sampler, so that the comparison isolates
    /// the consistency rows).
    pub t_sampler: TimeSamplerKind,
    /// Beta sampler alpha.
    pub beta_alpha: f64,
    /// Beta sampler beta.
    pub beta_beta: f64,
    /// Beta sampler scale (cut-off below 1).
    pub beta_scale: f64,
    /// Logit-normal location.
    pub lognorm_m: f64,
    /// Logit-normal scale.
    pub lognorm_s: f64,
    /// Mode sampler scale.
    pub mode_s: f64,
    /// T of the `discrete` sampler's grid.
    pub discrete_steps: usize,
    /// What the network outputs: the velocity, or the clean chunk.
    pub prediction: FlowPrediction,
}

impl Default for FlowMatchingConfig {
    fn default() -> Self {
        Self {
            t_sampler: TimeSamplerKind::Beta,
            beta_alpha: 1.0,
            beta_beta: 1.5,
            beta_scale: 0.999,
            lognorm_m: 0.0,
            lognorm_s: 1.0,
            mode_s: 1.29,
            discrete_steps: 10,
            prediction: FlowPrediction::Velocity,
        }
    }
}

impl FlowMatchingConfig {
    /// The parameters of the time sampler.
    pub fn sampler_params(&self) -> TimeSamplerParams {
        TimeSamplerParams {
            beta_alpha: self.beta_alpha,
            beta_beta: self.beta_beta,
            beta_scale: self.beta_scale,
            lognorm_m: self.lognorm_m,
            lognorm_s: self.lognorm_s,
            mode_s: self.mode_s,
            discrete_steps: self.discrete_steps,
        }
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
        let device = inputs.actions.device();
        let plain = device.clone().inner();
        let [b, h, a] = inputs.actions.dims();
        let (noise, t) = self.draw(inputs.seed, b, h * a);
        let x1 = inputs.actions.inner().to_device(&plain);
        let (x0, t, x_t) = straight_path(&noise, &t, &x1);
        let target = match self.prediction {
            FlowPrediction::Velocity => x1 - x0,
            FlowPrediction::Sample => x1,
        };
        let pred = inputs.online.forward(
            lift(x_t, &device),
            lift(t, &device),
            lift(Tensor::zeros([b], &plain), &device),
            &inputs.context,
        );
        LossParts {
            parts: vec![LossPart {
                name: "flow",
                mean: (pred - lift(target, &device)).square().mean(),
                count: b * h * a,
            }],
        }
    }

    fn reads_step_input(&self) -> bool {
        false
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
    use crate::flow::test_nets::constant_velocity_net;
    use crate::nn::trunk::{Context, Trunk};
    use burn::tensor::{Device, TensorData};

    #[test]
    fn loss_is_the_velocity_error_against_x1_minus_x0() {
        let device = Device::flex();
        let v = [0.5f32, -1.0];
        let net = constant_velocity_net(v, &device);
        let obj = FlowMatchingObjective::new(&FlowMatchingConfig::default());
        let actions = Tensor::<3>::from_data(
            TensorData::new(vec![0.0f32, 1.0, 2.0, -2.0], [2, 1, 2]),
            &device,
        );
        let (noise, t) = obj.draw(7, 2, 2);
        assert!(t.iter().all(|t| (0.0..=0.999).contains(t)));
        let x1 = [0.0f32, 1.0, 2.0, -2.0];
        let want: f64 = (0..4)
            .map(|i| ((v[i % 2] - (x1[i] - noise[i])) as f64).powi(2))
            .sum::<f64>()
            / 4.0;
        let parts = obj.loss(LossInputs {
            online: Trunk::Ditx(&net),
            teacher: Trunk::Ditx(&net),
            context: Context::from_tokens(Tensor::zeros([2, 1, 3], &device)),
            actions,
            seed: 7,
        });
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
        let ctx = net.embed_context(Tensor::zeros([1, 1, 3], &device), None);
        let x0 = Tensor::<3>::from_data(TensorData::new(vec![1.0f32, 2.0], [1, 1, 2]), &device);
        for steps in [1, 4] {
            let x = obj
                .sample(&mut CachedNetwork::new(&net, &ctx), x0.clone(), steps)
                .into_data()
                .try_to_vec::<f32>()
                .unwrap();
            assert!(
                (x[0] - 1.5).abs() < 1e-5 && (x[1] - 1.0).abs() < 1e-5,
                "{x:?}"
            );
        }
    }

    /// With sample prediction the loss is the error of the network's output against the clean
    /// chunk itself, whatever the noise and t.
    #[test]
    fn sample_prediction_loss_is_the_error_against_x1() {
        let device = Device::flex();
        let c = [0.5f32, -1.0];
        let net = constant_velocity_net(c, &device);
        let obj = FlowMatchingObjective::new(&FlowMatchingConfig {
            prediction: FlowPrediction::Sample,
            ..FlowMatchingConfig::default()
        });
        let x1 = [0.0f32, 1.0, 2.0, -2.0];
        let actions = Tensor::<3>::from_data(TensorData::new(x1.to_vec(), [2, 1, 2]), &device);
        // (0.5 - 0)^2 + (-1 - 1)^2 + (0.5 - 2)^2 + (-1 + 2)^2 = 0.25 + 4 + 2.25 + 1, over 4.
        let want = 7.5 / 4.0;
        let parts = obj.loss(LossInputs {
            online: Trunk::Ditx(&net),
            teacher: Trunk::Ditx(&net),
            context: Context::from_tokens(Tensor::zeros([2, 1, 3], &device)),
            actions,
            seed: 7,
        });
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
        let c = [0.5f32, -1.0];
        let net = constant_velocity_net(c, &device);
        let obj = FlowMatchingObjective::new(&FlowMatchingConfig {
            prediction: FlowPrediction::Sample,
            ..FlowMatchingConfig::default()
        });
        let ctx = net.embed_context(Tensor::zeros([1, 1, 3], &device), None);
        let x0 = Tensor::<3>::from_data(TensorData::new(vec![1.0f32, 2.0], [1, 1, 2]), &device);
        for steps in [1, 2, 4, 10] {
            let x = obj
                .sample(&mut CachedNetwork::new(&net, &ctx), x0.clone(), steps)
                .into_data()
                .try_to_vec::<f32>()
                .unwrap();
            assert!(
                (x[0] - 0.5).abs() < 1e-5 && (x[1] + 1.0).abs() < 1e-5,
                "{steps} steps: {x:?}"
            );
        }
    }
}
