//! Inference-time real-time chunking (Black, Galliker and Levine 2025, "Real-Time Execution of
//! Action Chunking Flow Policies", Algorithm 1): while a chunk is sampled, every velocity call
//! is pulled towards the actions already committed from the previous chunk, so the new chunk
//! continues them instead of jumping.
//!
//! At flow time t (0 noise, 1 data) the network's velocity `v` implies the clean chunk
//! `x1_hat = x + (1 - t) v`. Its weighted error against the committed actions `Y`,
//! `e = W (Y - x1_hat)` (the soft mask `W`: 1 on the actions that run while the policy
//! computes, decaying over the rest of the old chunk, 0 beyond it), is pulled back through the
//! network by a vector-Jacobian product, `g = e^T d x1_hat / d x`, and added to the velocity with
//! the weight `min(beta, (1 - t) / (t r^2))`, `r^2 = (1 - t)^2 / (t^2 + (1 - t)^2)` (the
//! paper's, with its clip `beta = 5`), and at most `1 / dt`: one Euler step of size dt then
//! moves `x1_hat` at most onto the committed actions, never past them (the paper samples with
//! 5 or more steps, where `beta dt <= 1` already; with 1-2 steps the unclipped pull
//! overshoots). The product is Burn's reverse mode through DiT-X, so each
//! call costs about one forward and one backward pass: this is for multi-step sampling; a
//! 1-2 step policy gets the trained form (`train.realtime`) instead.

use burn::module::{Module, ModuleMapper, Param};
use burn::tensor::Tensor;

use crate::nn::ditx::Ditx;
use crate::nn::trunk::{Context, Trunk};

/// Largest guidance weight (the paper's beta).
pub const MAX_GUIDANCE_WEIGHT: f64 = 5.0;

/// The soft mask of Black et al. over a chunk's positions from the observation's time on:
/// 1 on the first `delay` (committed: they run while the policy computes), then
/// `c (e^c - 1) / (e - 1)` with `c = (overlap - i) / (overlap - delay + 1)` up to `overlap`
/// (the rest of the old chunk), 0 beyond.
pub fn soft_mask(len: usize, delay: usize, overlap: usize) -> Vec<f32> {
    let e = std::f64::consts::E;
    (0..len)
        .map(|i| {
            if i < delay {
                1.0
            } else if i < overlap {
                let c = (overlap - i) as f64 / (overlap - delay + 1) as f64;
                (c * (c.exp() - 1.0) / (e - 1.0)) as f32
            } else {
                0.0
            }
        })
        .collect()
}

/// The guidance weight at flow time `t` (see the module docs).
pub fn guidance_weight(t: f64, max_weight: f64) -> f64 {
    if t <= 0.0 {
        return max_weight;
    }
    let r2 = (1.0 - t).powi(2) / (t * t + (1.0 - t).powi(2));
    ((1.0 - t) / (t * r2)).min(max_weight)
}

/// DiT-X on Burn's reverse-mode device with the committed actions it is pulled towards.
#[derive(Debug)]
pub struct GuidedNetwork {
    /// The network, its parameters autodiff constants (no gradient is kept for them).
    net: Ditx,
    /// The observation's context on the autodiff device.
    ctx: Context,
    /// Committed actions `Y` (normalised), `[batch, horizon, action_dim]`, plain device.
    target: Tensor<3>,
    /// Soft mask `W`, `[batch, horizon, 1]`, plain device.
    weights: Tensor<3>,
    /// The clip of the guidance weight: `min(beta, 1 / dt)`.
    max_weight: f64,
}

impl GuidedNetwork {
    /// Guidance of `net` (on the plain device) for the observation's `ctx` (plain) towards
    /// `target` with the soft mask `weights`, for sampling in `steps` Euler steps.
    ///
    /// # Shapes
    /// - target: `[batch, horizon, action_dim]`, weights: `[batch, horizon, 1]`
    pub fn new(
        net: &Ditx,
        ctx: &Context,
        target: Tensor<3>,
        weights: Tensor<3>,
        steps: usize,
    ) -> Self {
        struct Lift;
        impl ModuleMapper for Lift {
            fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
                p.map(|t| t.inner().autodiff())
            }
        }
        let lift = |t: Tensor<3>| t.inner().autodiff();
        Self {
            net: net.clone().map(&mut Lift),
            ctx: Context {
                tokens: lift(ctx.tokens.clone()),
                lang: ctx.lang.clone().map(lift),
                prefix: None,
            },
            target,
            weights,
            max_weight: MAX_GUIDANCE_WEIGHT.min(steps.max(1) as f64),
        }
    }

    /// The guided velocity at `x` (plain device), flow time `t` and step input `step`.
    ///
    /// # Shapes
    /// - x: `[batch, horizon, action_dim]` -> `[batch, horizon, action_dim]`
    pub fn forward(&self, x: Tensor<3>, t: f64, step: f64) -> Tensor<3> {
        let b = x.dims()[0];
        let device = self.ctx.tokens.device();
        let xa = x.inner().autodiff().require_grad();
        let v = Trunk::Ditx(&self.net).forward(
            xa.clone(),
            Tensor::full([b], t, &device),
            Tensor::full([b], step, &device),
            &self.ctx,
        );
        let x1_hat = xa.clone() + v.clone() * (1.0 - t);
        let err = (self.target.clone() - x1_hat.clone().detach().inner()) * self.weights.clone();
        let grads = (x1_hat * err.autodiff()).sum().backward();
        let v = v.detach().inner();
        match xa.grad(&grads) {
            Some(g) => v + g * guidance_weight(t, self.max_weight),
            // No path from x to the output (a network that ignores its input): nothing to pull.
            None => v,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, TensorData};

    #[test]
    fn soft_mask_is_one_on_the_committed_actions_then_decays_to_zero() {
        let w = soft_mask(8, 2, 6);
        assert_eq!(&w[..2], &[1.0, 1.0]);
        assert!(w[2] < 1.0 && w[2] > w[3] && w[3] > w[4] && w[4] > w[5] && w[5] > 0.0);
        assert_eq!(&w[6..], &[0.0, 0.0]);
        // c = (6 - 2) / (6 - 2 + 1) = 0.8 at the first decaying position.
        let want = 0.8 * (0.8f64.exp() - 1.0) / (std::f64::consts::E - 1.0);
        assert!((w[2] as f64 - want).abs() < 1e-6);
    }

    #[test]
    fn guidance_weight_is_clipped_at_both_ends_and_smallest_midway() {
        // (1 - t) / (t r^2) = (t^2 + (1 - t)^2) / (t (1 - t)): infinite at 0 and 1, 2 at 0.5.
        assert_eq!(guidance_weight(0.0, 5.0), 5.0);
        assert_eq!(guidance_weight(0.1, 5.0), 5.0);
        assert!((guidance_weight(0.5, 5.0) - 2.0).abs() < 1e-12);
        // t = 0.25: (1/16 + 9/16) / (3/16) = 10/3.
        assert!((guidance_weight(0.25, 5.0) - 10.0 / 3.0).abs() < 1e-12);
        assert_eq!(guidance_weight(0.99, 5.0), 5.0);
    }

    /// With a network that outputs a constant velocity, `x1_hat = x + (1 - t) v` has the
    /// Jacobian `I`, so the guidance adds exactly `w(t) W (Y - x1_hat)`.
    #[test]
    fn guidance_adds_the_weighted_error_through_the_jacobian() {
        let device = Device::flex();
        let net = crate::flow::test_nets::constant_velocity_net([0.5, -1.0], &device);
        let ctx = Context::from_tokens(Tensor::zeros([1, 1, 3], &device));
        let target = Tensor::<3>::from_data(TensorData::new(vec![2.0f32, 2.0], [1, 1, 2]), &device);
        let weights = Tensor::<3>::ones([1, 1, 1], &device) * 0.5;
        let guided = GuidedNetwork::new(&net, &ctx, target.clone(), weights.clone(), 10);
        let x = Tensor::<3>::from_data(TensorData::new(vec![0.0f32, 1.0], [1, 1, 2]), &device);
        let t = 0.5;
        let v = guided
            .forward(x, t, 0.5)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        // x1_hat = (0.25, 0.5); W (Y - x1_hat) = (0.875, 0.75); weight 2.
        let want = [0.5 + 2.0 * 0.875, -1.0 + 2.0 * 0.75];
        for (a, b) in v.iter().zip(want) {
            assert!((a - b).abs() < 1e-5, "{v:?} vs {want:?}");
        }
        // Sampling in 1 step clips the weight at 1 / dt = 1: x1_hat lands no further than Y.
        let one = GuidedNetwork::new(&net, &ctx, target, weights, 1);
        let x = Tensor::<3>::from_data(TensorData::new(vec![0.0f32, 1.0], [1, 1, 2]), &device);
        let v = one
            .forward(x, 0.0, 1.0)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        // t = 0: x1_hat = (0.5, 0); W (Y - x1_hat) = (0.75, 1); weight min(5, 1).
        let want = [0.5 + 0.75, -1.0 + 1.0];
        for (a, b) in v.iter().zip(want) {
            assert!((a - b).abs() < 1e-5, "{v:?} vs {want:?}");
        }
    }
}
