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
    let b = x0.dims()[0];
    let device = x0.device();
    let dt = 1.0 / steps as f64;
    let mut x = x0;
    let mut cached_kv = None;
    for i in 0..steps {
        let t_i = i as f64 / steps as f64;
        let dt_in = step_input(t_i, dt);
        let c = net.condition(
            Tensor::full([b], t_i, &device),
            Tensor::full([b], dt_in, &device),
            ctx,
        );
        let v = if net.context_depends_on_time() {
            let kv = net.context_kv(ctx, &c);
            net.forward_cached(x.clone(), c, &kv)
        } else {
            let kv = cached_kv.get_or_insert_with(|| net.context_kv(ctx, &c));
            net.forward_cached(x.clone(), c, kv)
        };
        x = x + v * dt;
    }
    x
}
