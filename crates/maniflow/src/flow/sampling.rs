//! Euler integration of the learned velocity field from noise (t = 0) to actions (t = 1).

use burn::tensor::{Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::nn::attention::CrossKv;
use crate::nn::ditx::{Ditx, EmbeddedContext};
use crate::nn::inference::{DitxEngine, HostContext};
use crate::nn::trunk::{CommittedPrefix, Context, Trunk};
use crate::nn::unet::{flatten_context, ConditionalUnet1d};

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
    net: &mut CachedNetwork<'_>,
    x0: Tensor<3>,
    steps: usize,
    dt_mode: DtMode,
) -> Tensor<3> {
    euler_sample_with(net, x0, steps, |t_i, dt| match dt_mode {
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
    net: &mut CachedNetwork<'_>,
    x0: Tensor<3>,
    steps: usize,
    step_input: impl Fn(f64, f64) -> f64,
) -> Tensor<3> {
    integrate(net, x0, steps, step_input, |v, _, _| v)
}

/// As [`euler_sample_with`] for a network that outputs the clean chunk `x1_hat` instead of the
/// velocity (`prediction = "sample"`): each step follows the velocity it implies on the
/// straight path, `x <- x + dt (x1_hat - x) / (1 - t_i)`. `t_i <= 1 - dt`, so the factor is at
/// most 1, and the last step lands on that step's `x1_hat`.
///
/// # Shapes
/// - x0: `[batch, horizon, action_dim]` -> `[batch, horizon, action_dim]`
pub fn euler_sample_predicted_chunks(
    net: &mut CachedNetwork<'_>,
    x0: Tensor<3>,
    steps: usize,
    step_input: impl Fn(f64, f64) -> f64,
) -> Tensor<3> {
    integrate(net, x0, steps, step_input, |x1_hat, x, t_i| {
        (x1_hat - x.clone()) / (1.0 - t_i)
    })
}

/// Euler steps `x <- x + dt velocity(out, x, t_i)` with `out` the network's output at
/// `(x, t_i, step_input(t_i, dt))`, `t_i = i / steps`.
fn integrate(
    net: &mut CachedNetwork<'_>,
    x0: Tensor<3>,
    steps: usize,
    step_input: impl Fn(f64, f64) -> f64,
    velocity: impl Fn(Tensor<3>, &Tensor<3>, f64) -> Tensor<3>,
) -> Tensor<3> {
    let dt = 1.0 / steps as f64;
    let mut x = x0;
    for i in 0..steps {
        let t_i = i as f64 / steps as f64;
        let out = net.forward(x.clone(), t_i, step_input(t_i, dt));
        x = velocity(out, &x, t_i) * dt + x;
    }
    x
}

/// The network's output for one observation at any (x, t, step input) during sampling: what
/// every sampler (Euler, DDIM, the regression head) calls. The observation's context is
/// prepared once: on Burn, DiT-X's cross-attention keys/values are computed at the first call
/// (unless the context depends on t, with `pre_norm_modality`) and the U-Net's global feature
/// before it; on the CPU inference engine, the whole context was computed before sampling.
///
/// With a committed prefix ([`CachedNetwork::with_prefix`], real-time chunking trained into the
/// network), every call reads the committed actions at time 1 at their positions; with
/// guidance ([`CachedNetwork::guided`]), every call adds the pull towards the committed actions
/// of Black et al.'s inference-time real-time chunking.
pub struct CachedNetwork<'a> {
    inner: Inner<'a>,
    prefix: Option<CommittedPrefix>,
}

enum Inner<'a> {
    Burn {
        net: &'a Ditx,
        ctx: Box<EmbeddedContext>,
        kv: Option<Vec<CrossKv>>,
    },
    Unet {
        net: &'a ConditionalUnet1d,
        global: Tensor<2>,
    },
    Engine {
        engine: &'a DitxEngine,
        ctx: HostContext,
    },
    Guided(Box<super::guided::GuidedNetwork>),
}

impl<'a> CachedNetwork<'a> {
    /// DiT-X on Burn's ops with an embedded context; nothing is computed until the first call.
    pub fn new(net: &'a Ditx, ctx: &EmbeddedContext) -> Self {
        Self {
            inner: Inner::Burn {
                net,
                ctx: Box::new(ctx.clone()),
                kv: None,
            },
            prefix: None,
        }
    }

    /// Either trunk on Burn's ops, from an observation's context (the encoders' output).
    pub fn from_context(trunk: Trunk<'a>, ctx: Context) -> Self {
        match trunk {
            Trunk::Ditx(net) => Self::new(net, &net.embed_context(ctx.tokens, ctx.lang)),
            Trunk::Unet(net) => Self {
                inner: Inner::Unet {
                    net,
                    global: flatten_context(ctx.tokens),
                },
                prefix: None,
            },
        }
    }

    /// DiT-X on the CPU inference engine with an observation's context
    /// ([`crate::nn::inference::PolicyEngine::context`]).
    pub fn on_engine(engine: &'a DitxEngine, ctx: HostContext) -> Self {
        Self {
            inner: Inner::Engine { engine, ctx },
            prefix: None,
        }
    }

    /// DiT-X on Burn's ops pulled towards committed actions at every call (inference-time
    /// real-time chunking, [`super::guided`]).
    pub fn guided(net: super::guided::GuidedNetwork) -> Self {
        Self {
            inner: Inner::Guided(Box::new(net)),
            prefix: None,
        }
    }

    /// The same network reading `prefix`'s committed actions at time 1 at their positions at
    /// every call (a DiT-X trained with `train.realtime`; callers keep it from the U-Net).
    pub fn with_prefix(self, prefix: Option<CommittedPrefix>) -> Self {
        Self { prefix, ..self }
    }

    /// The network at `x` with time `t` and step input `step` for every row.
    ///
    /// # Shapes
    /// - x: `[batch, horizon, action_dim]` -> `[batch, horizon, action_dim]`
    pub fn forward(&mut self, x: Tensor<3>, t: f64, step: f64) -> Tensor<3> {
        let dims = x.dims();
        let device = x.device();
        let prefix = self.prefix.as_ref();
        let x = match prefix {
            Some(p) => p.apply(x),
            None => x,
        };
        match &mut self.inner {
            Inner::Engine { engine, ctx } => {
                let x = crate::weights::HostTensor::from_tensor(&x).data;
                let committed = prefix.map(|p| {
                    let mask = crate::weights::HostTensor::from_tensor(&p.mask).data;
                    mask.iter().map(|m| *m > 0.5).collect::<Vec<bool>>()
                });
                let v = engine.velocity_committed(&x, t, step, ctx, committed.as_deref());
                Tensor::from_data(TensorData::new(v, dims), &device)
            }
            Inner::Unet { net, global } => {
                let cond = net.condition(Tensor::full([dims[0]], t, &device), global.clone());
                net.forward_cond(x, &cond)
            }
            Inner::Guided(net) => net.forward(x, t, step),
            Inner::Burn { net, ctx, kv } => {
                let t_rows = Tensor::full([dims[0]], t, &device);
                let steps = Tensor::full([dims[0]], step, &device);
                let c = net.condition(t_rows.clone(), steps.clone(), ctx);
                let fresh;
                let kv = if net.context_depends_on_time() {
                    fresh = net.context_kv(ctx, &c);
                    &fresh
                } else {
                    kv.get_or_insert_with(|| net.context_kv(ctx, &c))
                };
                match prefix {
                    None => net.forward_cached(x, c, kv),
                    Some(p) => {
                        let c = net.token_condition(p.token_times(t_rows), steps, ctx);
                        net.forward_cached_tokens(x, c, kv)
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::flow::test_nets::constant_velocity_net;
    use burn::tensor::Device;

    #[test]
    fn euler_integrates_a_constant_velocity_exactly_and_shows_each_step_its_input() {
        let device = Device::flex();
        let net = constant_velocity_net([0.5, -2.0], &device);
        let ctx = net.embed_context(Tensor::zeros([1, 1, 3], &device), None);
        let x0 = Tensor::<3>::from_floats([[[1.0, 1.0]]], &device);
        for steps in [1, 2, 10] {
            let x = euler_sample(
                &mut CachedNetwork::new(&net, &ctx),
                x0.clone(),
                steps,
                DtMode::Relative,
            );
            let x = x.into_data().try_to_vec::<f32>().unwrap();
            assert!(
                (x[0] - 1.5).abs() < 1e-6 && (x[1] + 1.0).abs() < 1e-6,
                "{steps}: {x:?}"
            );
        }
        // The times and step sizes the network is asked at: t_i = i / N, dt = 1 / N; in
        // absolute mode the step input is t_i + dt.
        let seen = std::cell::RefCell::new(Vec::new());
        euler_sample_with(
            &mut CachedNetwork::new(&net, &ctx),
            x0.clone(),
            4,
            |t, dt| {
                seen.borrow_mut().push((t, dt));
                0.0
            },
        );
        assert_eq!(
            seen.into_inner(),
            vec![(0.0, 0.25), (0.25, 0.25), (0.5, 0.25), (0.75, 0.25)]
        );
        let absolute = euler_sample(
            &mut CachedNetwork::new(&net, &ctx),
            x0.clone(),
            4,
            DtMode::Absolute,
        );
        let relative = euler_sample(&mut CachedNetwork::new(&net, &ctx), x0, 4, DtMode::Relative);
        // A constant network ignores its step input: both modes land on the same point.
        let d = (absolute - relative).abs().max().into_scalar::<f32>();
        assert!(d < 1e-6);
    }
}
