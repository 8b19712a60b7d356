//! Euler integration of the learned velocity field from noise (t = 0) to actions (t = 1).

use burn::tensor::Tensor;
use serde::{Deserialize, Serialize};

use crate::nn::ditx::{Ditx, EmbeddedContext};

/// How the step size dt is shown to the network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DtMode {
    /// The network sees dt (paper default).
    Relative,
    /// The network sees t + dt (ablation).
    Absolute,
}

/// Integrates `x <- x + dt v(x, t_i, dt)` for `t_i = i / steps`, starting from `x0`.
/// Cross-attention keys/values are computed once unless the context depends on t.
///
/// # Shapes
/// - x0: `[batch, horizon, action_dim]` -> `[batch, horizon, action_dim]`
pub fn euler_sample(
    net: &Ditx,
    ctx: &EmbeddedContext,
    x0: Tensor<3>,
    steps: usize,
    dt_mode: DtMode,
) -> Tensor<3> {
    euler_sample_with(net, ctx, x0, steps, |t_i, dt| match dt_mode {
        DtMode::Relative => dt,
        DtMode::Absolute => t_i + dt,
    })
}

/// As [`euler_sample`], with the network's step-size input given by `step_input(t_i, dt)` (a
/// flow-matching network, trained at dt = 0 only, gets `0`).
///
/// # Shapes
/// - x0: `[batch, horizon, action_dim]` -> `[batch, horizon, action_dim]`
pub fn euler_sample_with(
    net: &Ditx,
    ctx: &EmbeddedContext,
    x0: Tensor<3>,
    steps: usize,
    step_input: impl Fn(f64, f64) -> f64,
) -> Tensor<3> {
    let dt = 1.0 / steps as f64;
    let mut net_at = CachedNetwork::new(net, ctx);
    let mut x = x0;
    for i in 0..steps {
        let t_i = i as f64 / steps as f64;
        let v = net_at.forward(x.clone(), t_i, step_input(t_i, dt));
        x = x + v * dt;
    }
    x
}

/// The network's output for one observation at any (x, t, step input) during sampling, with the
/// cross-attention keys/values of the context computed once (unless the context depends on t,
/// with `pre_norm_modality`). Every sampler (Euler, DDIM) goes through it.
pub struct CachedNetwork<'a> {
    net: &'a Ditx,
    ctx: &'a EmbeddedContext,
    kv: Option<Vec<crate::nn::attention::CrossKv>>,
}

impl<'a> CachedNetwork<'a> {
    /// Nothing is computed until the first call.
    pub fn new(net: &'a Ditx, ctx: &'a EmbeddedContext) -> Self {
        Self { net, ctx, kv: None }
    }

    /// The network at `x` with time `t` and step input `step` for every row.
    ///
    /// # Shapes
    /// - x: `[batch, horizon, action_dim]` -> `[batch, horizon, action_dim]`
    pub fn forward(&mut self, x: Tensor<3>, t: f64, step: f64) -> Tensor<3> {
        let b = x.dims()[0];
        let device = x.device();
        let c = self.net.condition(
            Tensor::full([b], t, &device),
            Tensor::full([b], step, &device),
            self.ctx,
        );
        if self.net.context_depends_on_time() {
            let kv = self.net.context_kv(self.ctx, &c);
            self.net.forward_cached(x, c, &kv)
        } else {
            let (net, ctx) = (self.net, self.ctx);
            let kv = self.kv.get_or_insert_with(|| net.context_kv(ctx, &c));
            net.forward_cached(x, c, kv)
        }
    }
}
