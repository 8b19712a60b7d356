//! Regression baseline on the same velocity network and encoder: the network's output at
//! x = 0, t = 0, dt = 0 is trained with MSE to the normalised action chunk. It is a one-step
//! deterministic policy, so on multimodal demonstrations it predicts the mean of the modes.

use burn::tensor::Tensor;

use super::objective::LossParts;
use crate::nn::ditx::{Ditx, EmbeddedContext};

/// The direct-regression objective.
#[derive(Debug, Clone, Copy, Default)]
pub struct RegressionObjective;

impl RegressionObjective {
    /// The chunk predicted from context tokens.
    ///
    /// # Shapes
    /// - ctx: embedded context of batch `b` -> `[b, horizon, action_dim]`
    pub fn predict(net: &Ditx, ctx: &EmbeddedContext, action_dim: usize) -> Tensor<3> {
        let b = ctx.vis.dims()[0];
        let device = ctx.vis.device();
        let zeros = Tensor::<1>::zeros([b], &device);
        let c = net.condition(zeros.clone(), zeros, ctx);
        let kv = net.context_kv(ctx, &c);
        net.forward_cached(Tensor::zeros([b, net.horizon, action_dim], &device), c, &kv)
    }

    /// MSE of the predicted chunk to `actions`; reported as the `flow` part (ct is 0).
    ///
    /// # Shapes
    /// - vis_cond: `[batch, context_len, token_dim]`, actions: `[batch, horizon, action_dim]`
    pub fn loss(net: &Ditx, vis_cond: Tensor<3>, actions: Tensor<3>) -> LossParts {
        let a = actions.dims()[2];
        let ctx = net.embed_context(vis_cond, None);
        let pred = Self::predict(net, &ctx, a);
        let total = (pred - actions).square().mean();
        let flow = total.clone().inner().into_scalar::<f32>() as f64;
        LossParts {
            total,
            flow,
            ct: 0.0,
        }
    }
}
