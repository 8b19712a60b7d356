//! Regression baseline on the same velocity network and encoder: the network's output at
//! x = 0, t = 0, dt = 0 is trained with MSE to the normalised action chunk. It is a one-step
//! deterministic policy, so on multimodal demonstrations it predicts the mean of the modes.

use burn::tensor::Tensor;
use serde::{Deserialize, Serialize};

use super::CachedNetwork;
use super::{mse_part, LossInputs, LossParts, Objective, ObjectiveSettings, ObjectiveSpec};
use crate::error::Result;

/// Settings of the regression baseline (`[objective]` with `kind = "regression"`): none.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RegressionConfig {}

impl ObjectiveSettings for RegressionConfig {
    fn validate(&self) -> Result<()> {
        Ok(())
    }
}

/// The direct-regression objective.
#[derive(Debug, Clone, Copy, Default)]
pub struct RegressionObjective;

impl RegressionObjective {
    /// The network's output at t = 0, step input 0 and a zero input `x` (the regressed chunk).
    ///
    /// # Shapes
    /// - x: zeros `[b, horizon, action_dim]` -> `[b, horizon, action_dim]`
    fn head(net: &mut CachedNetwork<'_>, x: Tensor<3>) -> Tensor<3> {
        net.forward(x, 0.0, 0.0)
    }
}

impl Objective for RegressionObjective {
    fn kind(&self) -> &'static str {
        "regression"
    }

    fn loss_names(&self) -> &'static [&'static str] {
        &["mse"]
    }

    /// MSE of the predicted chunk to the actions (no random draws, no teacher).
    fn loss(&self, inputs: LossInputs<'_>) -> LossParts {
        let x = inputs.actions.zeros_like();
        let pred = Self::head(
            &mut CachedNetwork::from_context(inputs.online, inputs.context),
            x,
        );
        mse_part("mse", pred, inputs.actions)
    }

    /// The regressed chunk; `x0` only gives the shape, `steps` is ignored.
    fn sample(&self, net: &mut CachedNetwork<'_>, x0: Tensor<3>, _steps: usize) -> Tensor<3> {
        Self::head(net, x0.zeros_like())
    }

    fn is_generative(&self) -> bool {
        false
    }

    fn reads_step_input(&self) -> bool {
        false
    }
}

impl ObjectiveSpec for RegressionObjective {
    type Settings = RegressionConfig;

    fn new(_settings: &RegressionConfig) -> Self {
        RegressionObjective
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::flow::test_nets::{constant_velocity_net, loss_on, sampled};
    use burn::tensor::Device;

    #[test]
    fn loss_is_the_mse_to_the_actions_and_sampling_ignores_noise_and_steps() {
        let device = Device::flex();
        let net = constant_velocity_net([0.5, -1.0], &device);
        let actions = Tensor::<3>::from_floats([[[1.5, 0.0]], [[0.5, -2.0]]], &device);
        let parts = loss_on(&RegressionObjective, &net, actions, 0);
        // Errors (1, 1), (0, 1): mean of the squares over 4 values = 3 / 4.
        let values = parts.values();
        assert_eq!(values.len(), 1);
        assert!((values[0].1 - 0.75).abs() < 1e-6, "{values:?}");
        for (noise, steps) in [(3.0f32, 1), (-7.0, 10)] {
            let a = sampled(&RegressionObjective, &net, [noise, noise], steps);
            assert_eq!(a, vec![0.5, -1.0]);
        }
        assert!(!RegressionObjective.is_generative());
    }
}
