//! Forward-mode derivatives of DiT-X: the Jacobian-vector product of the velocity network along
//! a direction in (x, t, step input), for objectives whose target needs the total time
//! derivative of the network's output (MeanFlow's `du/dt = v . du/dx + du/dt`).
//!
//! Burn's autodiff is reverse mode only and cannot differentiate a backward pass, so the
//! derivative is propagated forward by hand: every layer maps a value and its tangent to the
//! output value and tangent, with the layer's derivative written out (linear maps, LayerNorm,
//! RMSNorm, SiLU, Mish, tanh-GELU, softmax attention, the sinusoidal time embedding, AdaLN
//! modulation). This is exact up to float rounding, checked against central finite differences
//! in the tests. Dropout is off (the derivative is that of the network in evaluation mode).

use burn::nn::{LayerNorm, Linear, RmsNorm};
use burn::tensor::activation::{sigmoid, softmax, softplus};
use burn::tensor::Tensor;

use super::attention::{merge_heads, split_heads, CrossAttention, SelfAttention, QK_NORM_EPS};
use super::ditx::{AdaptiveLayerNorm, Ditx, DitxBlock};
use super::embedding::{sinusoidal_freqs, TimestepEncoder};
use super::trunk::Context;
use super::Mlp;
use crate::nn::ditx::BlockKind;

/// A value and its tangent (directional derivative), same shape.
#[derive(Debug, Clone)]
pub struct Dual<const D: usize> {
    /// The value.
    pub value: Tensor<D>,
    /// Its derivative along the chosen direction.
    pub tangent: Tensor<D>,
}

impl<const D: usize> Dual<D> {
    fn new(value: Tensor<D>, tangent: Tensor<D>) -> Self {
        Self { value, tangent }
    }

    /// A value that does not depend on the direction (tangent zero).
    fn constant(value: Tensor<D>) -> Self {
        let tangent = value.zeros_like();
        Self { value, tangent }
    }

    fn add(self, other: Self) -> Self {
        Self::new(self.value + other.value, self.tangent + other.tangent)
    }

    /// Elementwise product (product rule), with broadcasting.
    fn mul(self, other: Self) -> Self {
        Self::new(
            self.value.clone() * other.value.clone(),
            self.tangent * other.value + self.value * other.tangent,
        )
    }

    fn map<const E: usize>(self, f: impl Fn(Tensor<D>) -> Tensor<E>) -> Dual<E> {
        Dual::new(f(self.value), f(self.tangent))
    }
}

fn linear<const D: usize>(layer: &Linear, x: Dual<D>) -> Dual<D> {
    let tangent = burn::tensor::module::linear(x.tangent, layer.weight.val(), None);
    Dual::new(layer.forward(x.value), tangent)
}

fn silu<const D: usize>(x: Dual<D>) -> Dual<D> {
    let s = sigmoid(x.value.clone());
    let d = s.clone() * ((s.clone().neg() + 1.0) * x.value.clone() + 1.0);
    Dual::new(x.value * s, x.tangent * d)
}

fn mish<const D: usize>(x: Dual<D>) -> Dual<D> {
    // mish = x tanh(softplus(x)); d/dx = tanh(sp) + x (1 - tanh(sp)^2) sigmoid(x).
    let th = softplus(x.value.clone(), 1.0).tanh();
    let d =
        th.clone() + x.value.clone() * (th.clone().square().neg() + 1.0) * sigmoid(x.value.clone());
    Dual::new(x.value * th, x.tangent * d)
}

fn gelu_tanh<const D: usize>(x: Dual<D>) -> Dual<D> {
    // 0.5 x (1 + tanh(u)), u = sqrt(2/pi) (x + 0.044715 x^3).
    let k = (2.0 / std::f64::consts::PI).sqrt();
    let x2 = x.value.clone().square();
    let u = (x2.clone() * 0.044715 + 1.0) * x.value.clone() * k;
    let th = u.tanh();
    let du = (x2 * (3.0 * 0.044715) + 1.0) * k;
    let d =
        (th.clone() + 1.0) * 0.5 + x.value.clone() * (th.clone().square().neg() + 1.0) * du * 0.5;
    Dual::new(x.value * (th + 1.0) * 0.5, x.tangent * d)
}

fn mlp<const D: usize>(m: &Mlp, x: Dual<D>) -> Dual<D> {
    linear(&m.fc2, gelu_tanh(linear(&m.fc1, x)))
}

/// LayerNorm without affine parameters over the last dimension, and its derivative
/// `(x' - mean(x') - y mean(y x')) / sigma`.
fn layer_norm_plain<const D: usize>(x: Dual<D>, eps: f64) -> Dual<D> {
    let mean = x.value.clone().mean_dim(D - 1);
    let centred = x.value - mean;
    let sigma = (centred.clone().square().mean_dim(D - 1) + eps).sqrt();
    let y = centred / sigma.clone();
    let t = x.tangent.clone()
        - x.tangent.clone().mean_dim(D - 1)
        - y.clone() * (y.clone() * x.tangent).mean_dim(D - 1);
    Dual::new(y, t / sigma)
}

fn layer_norm<const D: usize>(norm: &LayerNorm, x: Dual<D>) -> Dual<D> {
    let gamma = norm.gamma.val().unsqueeze::<D>();
    let value = norm.forward(x.value.clone());
    let plain = layer_norm_plain(x, QK_NORM_EPS);
    Dual::new(value, plain.tangent * gamma)
}

fn rms_norm<const D: usize>(norm: &RmsNorm, x: Dual<D>) -> Dual<D> {
    // y = x / r * gamma, r = sqrt(mean(x^2) + eps); y' = gamma (x' / r - x mean(x x') / r^3).
    let gamma = norm.gamma.val().unsqueeze::<D>();
    let r = (x.value.clone().square().mean_dim(D - 1) + norm.epsilon).sqrt();
    let proj = (x.value.clone() * x.tangent.clone()).mean_dim(D - 1);
    let t =
        (x.tangent / r.clone() - x.value.clone() * proj / r.clone().powi_scalar(3)) * gamma.clone();
    Dual::new(x.value / r * gamma, t)
}

/// `LN(x) (1 + scale) + shift`, the AdaLN modulation.
fn modulate(x: Dual<3>, shift: Dual<3>, scale: Dual<3>) -> Dual<3> {
    let scale = Dual::new(scale.value + 1.0, scale.tangent);
    layer_norm_plain(x, 1e-6).mul(scale).add(shift)
}

/// `softmax(q k^T / sqrt(d)) v` and its derivative; `P' = P (S' - sum(P S'))`.
fn attention(q: Dual<4>, k: Dual<4>, v: Dual<4>) -> Dual<4> {
    let scale = 1.0 / (q.value.dims()[3] as f64).sqrt();
    let kt = k.map(|t| t.swap_dims(2, 3));
    let s_dot = (q.tangent.matmul(kt.value.clone()) + q.value.clone().matmul(kt.tangent)) * scale;
    let s = q.value.matmul(kt.value) * scale;
    let p = softmax(s, 3);
    let p_dot = p.clone() * (s_dot.clone() - (p.clone() * s_dot).sum_dim(3));
    Dual::new(
        p.clone().matmul(v.value.clone()),
        p_dot.matmul(v.value) + p.matmul(v.tangent),
    )
}

fn self_attention(attn: &SelfAttention, x: Dual<3>) -> Dual<3> {
    let qkv = linear(&attn.in_proj, x);
    let parts = |t: Tensor<3>| -> Vec<Tensor<4>> {
        t.chunk(3, 2)
            .into_iter()
            .map(|p| split_heads(p, attn.n_head))
            .collect()
    };
    let (vals, tans) = (parts(qkv.value), parts(qkv.tangent));
    let mut it = vals.into_iter().zip(tans).map(|(v, t)| Dual::new(v, t));
    let (q, k, v) = (it.next(), it.next(), it.next());
    let out = match (q, k, v) {
        (Some(q), Some(k), Some(v)) => attention(q, k, v),
        _ => unreachable!("in_proj has 3 chunks"),
    };
    linear(&attn.out_proj, out.map(merge_heads))
}

/// Cross-attention keys and values of the context, with tangents (non-zero only when the
/// context depends on the time condition).
fn cross_kv(attn: &CrossAttention, context: Dual<3>) -> (Dual<4>, Dual<4>) {
    let kv = linear(&attn.kv, context);
    let half = |t: Tensor<3>, i: usize| {
        let w = t.dims()[2] / 2;
        split_heads(t.narrow(2, i * w, w), attn.n_head)
    };
    let mut k = Dual::new(half(kv.value.clone(), 0), half(kv.tangent.clone(), 0));
    if let Some(norm) = &attn.k_norm {
        k = layer_norm(norm, k);
    }
    let v = Dual::new(half(kv.value, 1), half(kv.tangent, 1));
    (k, v)
}

fn cross_attention(attn: &CrossAttention, x: Dual<3>, kv: &(Dual<4>, Dual<4>)) -> Dual<3> {
    let mut q = linear(&attn.q, x).map(|t| split_heads(t, attn.n_head));
    if let Some(norm) = &attn.q_norm {
        q = layer_norm(norm, q);
    }
    let out = attention(q, kv.0.clone(), kv.1.clone());
    linear(&attn.proj, out.map(merge_heads))
}

fn timestep(enc: &TimestepEncoder, t: Dual<1>) -> Dual<2> {
    // emb = [sin(w t), cos(w t)]; emb' = [w cos(w t), -w sin(w t)] t'.
    let freqs = sinusoidal_freqs(enc.dim, &t.value.device());
    let args = t.value.unsqueeze_dim::<2>(1) * freqs.clone();
    let args_dot = t.tangent.unsqueeze_dim::<2>(1) * freqs;
    let (sin, cos) = (args.clone().sin(), args.cos());
    let emb = Dual::new(
        Tensor::cat(vec![sin.clone(), cos.clone()], 1),
        Tensor::cat(vec![cos * args_dot.clone(), sin.neg() * args_dot], 1),
    );
    linear(&enc.fc2, mish(linear(&enc.fc1, emb)))
}

/// `c`: one condition per row, `[batch, 1, width]` (config validation keeps a committed prefix,
/// whose tokens have their own times, from the pre-norm modality).
fn adaptive_norm(norm: &AdaptiveLayerNorm, x: Tensor<3>, c: &Dual<3>) -> Dual<3> {
    let gb = linear(&norm.cond_linear, silu(c.clone()));
    let w = gb.value.dims()[2] / 2;
    let part = |d: &Dual<3>, i: usize| {
        Dual::new(
            d.value.clone().narrow(2, i * w, w),
            d.tangent.clone().narrow(2, i * w, w),
        )
    };
    let (gamma, beta) = (part(&gb, 0), part(&gb, 1));
    Dual::constant(super::layer_norm_plain(x, 1e-5))
        .mul(gamma)
        .add(beta)
}

/// One block (`kv`: the cross-attention keys and values, `None` for `dit`, which has none).
/// `c`: the condition of every action token, `[batch, horizon or 1, width]`.
fn block(b: &DitxBlock, x: Dual<3>, c: &Dual<3>, kv: Option<&(Dual<4>, Dual<4>)>) -> Dual<3> {
    let m = linear(&b.adaln_modulation, silu(c.clone()));
    let w = m.value.dims()[2] / 9;
    let chunk = |i: usize| {
        Dual::new(
            m.value.clone().narrow(2, i * w, w),
            m.tangent.clone().narrow(2, i * w, w),
        )
    };
    let h = self_attention(&b.self_attn, modulate(x.clone(), chunk(0), chunk(1)));
    let x = x.add(chunk(2).mul(h));
    let x = match (b.kind, kv) {
        (BlockKind::Ditx, Some(kv)) => {
            let h = cross_attention(&b.cross_attn, modulate(x.clone(), chunk(3), chunk(4)), kv);
            x.add(chunk(5).mul(h))
        }
        (BlockKind::Mdt, Some(kv)) => {
            let h = cross_attention(&b.cross_attn, layer_norm_plain(x.clone(), 1e-6), kv);
            x.add(h)
        }
        // `dit` has no cross-attention; its callers pass no keys and values.
        (BlockKind::Dit, _) | (_, None) => x,
    };
    let h = mlp(&b.mlp, modulate(x.clone(), chunk(6), chunk(7)));
    x.add(chunk(8).mul(h))
}

impl Ditx {
    /// The velocity and its directional derivative along `(x_dot, t_dot, step_dot)`, the
    /// observation held fixed: `(v(x, t, s), dv/de)` for `(x, t, s) = (x, t, s) + e (x_dot,
    /// t_dot, step_dot)`. Evaluation mode (no dropout); the same value as [`Ditx::forward`]
    /// (through the context's committed prefix, if any: its tokens stay fixed).
    ///
    /// # Shapes
    /// - x, x_dot: `[batch, horizon, action_dim]`; t, step, t_dot, step_dot: `[batch]`;
    ///   context: see [`Context`] -> two `[batch, horizon, action_dim]`
    #[allow(clippy::too_many_arguments)]
    pub fn jvp(
        &self,
        x: Tensor<3>,
        t: Tensor<1>,
        step: Tensor<1>,
        context: Context,
        x_dot: Tensor<3>,
        t_dot: Tensor<1>,
        step_dot: Tensor<1>,
    ) -> Dual<3> {
        let b = t.dims()[0];
        // Each action token's time: with a committed prefix, its tokens are clean actions at
        // time 1 that do not move along the direction.
        let (x, x_dot, t, t_dot, n) = match &context.prefix {
            Some(prefix) => {
                let keep = prefix.mask.clone().neg() + 1.0;
                let n = keep.dims()[1];
                (
                    prefix.apply(x),
                    x_dot * prefix.mask3().neg().add_scalar(1.0),
                    prefix.token_times(t),
                    t_dot.reshape([b, 1]) * keep,
                    n,
                )
            }
            None => (x, x_dot, t.reshape([b, 1]), t_dot.reshape([b, 1]), 1),
        };
        let per_token = |s: Tensor<1>| s.reshape([b, 1]).expand([b, n]).reshape([b * n]);
        let ctx = self.embed_context(context.tokens, context.lang);
        let te = timestep(
            &self.flow_timestep_encoder,
            Dual::new(t.reshape([b * n]), t_dot.reshape([b * n])),
        );
        let de = timestep(
            &self.flow_target_t_encoder,
            Dual::new(per_token(step), per_token(step_dot)),
        );
        let both = Dual::new(
            Tensor::cat(vec![te.value, de.value], 1),
            Tensor::cat(vec![te.tangent, de.tangent], 1),
        );
        let mut c = linear(&self.timestep_target_t_adaptor, both).map(|c| {
            let w = c.dims()[1];
            c.reshape([b, n, w])
        });
        if let Some(g) = &ctx.global {
            c = c.add(Dual::constant(g.clone().unsqueeze_dim(1)));
        }
        let vis = self.embed_vis(ctx.tokens.clone());
        let mut context = match &self.vis_norm {
            Some(norm) => adaptive_norm(norm, vis, &c),
            None => Dual::constant(vis),
        };
        // The instruction tokens follow the observation tokens, as in `Ditx::context_kv`.
        if let Some(lang) = ctx.lang {
            let lang = match &self.lang_norm {
                Some(norm) => adaptive_norm(norm, lang, &c),
                None => Dual::constant(lang),
            };
            context = Dual::new(
                Tensor::cat(vec![context.value, lang.value], 1),
                Tensor::cat(vec![context.tangent, lang.tangent], 1),
            );
        }
        let mut h =
            linear(&self.input_emb, Dual::new(x, x_dot)).add(Dual::constant(self.pos_emb.val()));
        for b in &self.blocks {
            let kv = (b.kind != BlockKind::Dit).then(|| cross_kv(&b.cross_attn, context.clone()));
            h = block(b, h, &c, kv.as_ref());
        }
        mlp(
            &self.final_layer.ffn_final,
            rms_norm(&self.final_layer.norm_final, h),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::ditx::DitxConfig;
    use crate::weights::tests_support::Perturb;
    use burn::module::Module;
    use burn::tensor::{Device, Distribution};

    fn net(cfg: DitxConfig, device: &Device) -> Ditx {
        Ditx::new(&cfg, 3, 4, 10, 12, device)
            .with_global_cond(2, 6, 10, device)
            .map(&mut Perturb { std: 0.3, seed: 7 })
    }

    fn max_abs(t: Tensor<3>) -> f32 {
        t.abs().max().into_scalar::<f32>()
    }

    /// The JVP equals a (Richardson-extrapolated) central finite difference of `Ditx::forward`
    /// along the same direction, for every part of the input direction and with the optional
    /// layers on; its value is the forward pass.
    #[test]
    fn jvp_matches_central_finite_differences() {
        let device = Device::flex();
        let base = DitxConfig {
            n_layer: 2,
            n_head: 2,
            n_emb: 16,
            time_embed_dim: 8,
            p_drop_attn: 0.0,
            ..DitxConfig::default()
        };
        let variants = [
            base.clone(),
            DitxConfig {
                qk_norm: true,
                qkv_bias: true,
                pre_norm_modality: true,
                ..base.clone()
            },
            DitxConfig {
                block: crate::nn::ditx::BlockKind::Mdt,
                ..base.clone()
            },
            DitxConfig {
                block: crate::nn::ditx::BlockKind::Dit,
                ..base
            },
        ];
        for (i, cfg) in variants.into_iter().enumerate() {
            let net = net(cfg, &device);
            let normal = |shape: [usize; 3]| {
                Tensor::<3>::random(shape, Distribution::Normal(0.0, 1.0), &device)
            };
            let x = normal([2, 4, 3]);
            let ctx = normal([2, 12, 10]);
            let t = Tensor::<1>::from_floats([0.2, 0.7], &device);
            let s = Tensor::<1>::from_floats([0.5, 0.1], &device);
            // Directions: along x only, along t only, along the step only, all together.
            let dirs = [
                (normal([2, 4, 3]), [0.0f32, 0.0], [0.0f32, 0.0]),
                (normal([2, 4, 3]) * 0.0, [1.0, 1.0], [0.0, 0.0]),
                (normal([2, 4, 3]) * 0.0, [0.0, 0.0], [1.0, -1.0]),
                (normal([2, 4, 3]), [1.0, 1.0], [-1.0, -1.0]),
            ];
            for (x_dot, t_dot, s_dot) in dirs {
                let t_dot = Tensor::<1>::from_floats(t_dot, &device);
                let s_dot = Tensor::<1>::from_floats(s_dot, &device);
                let out = net.jvp(
                    x.clone(),
                    t.clone(),
                    s.clone(),
                    Context::from_tokens(ctx.clone()),
                    x_dot.clone(),
                    t_dot.clone(),
                    s_dot.clone(),
                );
                let at = |e: f64| {
                    net.forward(
                        x.clone() + x_dot.clone() * e,
                        t.clone() + t_dot.clone() * e,
                        s.clone() + s_dot.clone() * e,
                        ctx.clone(),
                        None,
                    )
                };
                let value_err = max_abs(out.value.clone() - at(0.0));
                assert!(
                    value_err < 1e-5,
                    "variant {i}: value differs by {value_err}"
                );
                // A central difference is off by O(eps^2) times the third derivative, which
                // perturbed weights can make large (a LayerNorm over nearly equal features);
                // Richardson extrapolation of two step sizes cancels that term.
                let central = |eps: f64| (at(eps) - at(-eps)) / (2.0 * eps);
                let eps = 2e-3;
                let fd = (central(eps / 2.0) * 4.0 - central(eps)) / 3.0;
                let scale = max_abs(fd.clone()).max(1e-3);
                let err = max_abs(out.tangent - fd);
                assert!(
                    scale > 1e-2,
                    "variant {i}: a direction that changes nothing"
                );
                assert!(
                    err < 0.02 * scale,
                    "variant {i}: JVP off by {err} (derivative scale {scale})"
                );
            }
        }
    }

    /// With instruction tokens and a committed prefix in the context, the JVP is still the
    /// derivative of the trunk's forward pass: the prefix tokens stay clean at time 1, so
    /// moving x or t there changes nothing, and the instruction is read.
    #[test]
    fn jvp_through_a_committed_prefix_and_instruction_tokens_matches_finite_differences() {
        use crate::nn::trunk::{CommittedPrefix, Trunk};
        let device = Device::flex();
        let cfg = DitxConfig {
            n_layer: 2,
            n_head: 2,
            n_emb: 16,
            time_embed_dim: 8,
            p_drop_attn: 0.0,
            lang_feature_dim: Some(6),
            ..DitxConfig::default()
        };
        let net = net(cfg, &device);
        let normal =
            |shape: [usize; 3]| Tensor::<3>::random(shape, Distribution::Normal(0.0, 1.0), &device);
        let (x, x_dot) = (normal([2, 4, 3]), normal([2, 4, 3]));
        let mask = Tensor::<2>::from_floats([[1.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]], &device);
        let ctx = Context {
            tokens: normal([2, 12, 10]),
            lang: Some(normal([2, 5, 6])),
            prefix: Some(CommittedPrefix {
                actions: normal([2, 4, 3]),
                mask,
            }),
        };
        let t = Tensor::<1>::from_floats([0.2, 0.7], &device);
        let s = Tensor::<1>::from_floats([0.5, 0.1], &device);
        let (t_dot, s_dot) = (
            Tensor::<1>::ones([2], &device),
            -Tensor::<1>::ones([2], &device),
        );
        let out = net.jvp(
            x.clone(),
            t.clone(),
            s.clone(),
            ctx.clone(),
            x_dot.clone(),
            t_dot.clone(),
            s_dot.clone(),
        );
        let at = |e: f64| {
            Trunk::Ditx(&net).forward(
                x.clone() + x_dot.clone() * e,
                t.clone() + t_dot.clone() * e,
                s.clone() + s_dot.clone() * e,
                &ctx,
            )
        };
        assert!(max_abs(out.value.clone() - at(0.0)) < 1e-5);
        let central = |eps: f64| (at(eps) - at(-eps)) / (2.0 * eps);
        let fd = (central(1e-3) * 4.0 - central(2e-3)) / 3.0;
        let scale = max_abs(fd.clone());
        let err = max_abs(out.tangent - fd);
        assert!(scale > 1e-2 && err < 0.02 * scale, "{err} of {scale}");
        // The instruction is read: other instruction tokens give another velocity.
        let other = Context {
            lang: Some(normal([2, 5, 6])),
            ..ctx.clone()
        };
        let moved = Trunk::Ditx(&net).forward(x.clone(), t.clone(), s.clone(), &other);
        assert!(max_abs(moved - at(0.0)) > 1e-4);
    }
}
