//! One DiT-X block: AdaLN-Zero modulated self-attention, cross-attention to the context and
//! MLP (or one of the paper's ablations, `model.block`), and the time-conditioned LayerNorm of
//! the pre-norm modality.

use burn::module::{Module, Param};
use burn::nn::Linear;
use burn::tensor::activation::silu;
use burn::tensor::{Device, Tensor};

use super::config::{BlockKind, DitxConfig};
use crate::nn::attention::{CrossAttention, CrossKv, SelfAttention};
use crate::nn::{layer_norm_plain, linear, modulate, Init, Mlp};

/// AdaLN-Zero modulation vectors of one block, in the reference's chunk order.
#[derive(Debug, Clone)]
pub struct Modulation {
    /// Shift, scale, gate of self-attention, each `[batch, 1, width]` (one condition per row)
    /// or `[batch, horizon, width]` (one per action token, with a committed prefix).
    pub msa: [Tensor<3>; 3],
    /// Shift, scale, gate of cross-attention.
    pub cross: [Tensor<3>; 3],
    /// Shift, scale, gate of the MLP.
    pub mlp: [Tensor<3>; 3],
}

/// One DiT-X block: modulated self-attention, modulated cross-attention, modulated MLP.
#[derive(Module, Debug)]
pub struct DitxBlock {
    /// Self-attention over action tokens.
    pub self_attn: SelfAttention,
    /// Cross-attention to the context tokens.
    pub cross_attn: CrossAttention,
    /// Feed-forward network (width -> mlp_ratio width -> width).
    pub mlp: Mlp,
    /// `SiLU -> Linear(width -> 9 width)`, zero-initialised (PyTorch `adaLN_modulation.1`).
    pub adaln_modulation: Linear,
    /// DiT-X, or one of the ablations (`model.block`).
    #[module(skip)]
    pub kind: BlockKind,
}

impl DitxBlock {
    pub(super) fn new(cfg: &DitxConfig, device: &Device) -> Self {
        let w = cfg.n_emb;
        Self {
            self_attn: SelfAttention::new(w, cfg.n_head, cfg.p_drop_attn, device),
            cross_attn: CrossAttention::new(w, cfg.n_head, cfg.qkv_bias, cfg.qk_norm, device),
            mlp: Mlp::new(
                w,
                (w as f64 * cfg.mlp_ratio) as usize,
                w,
                Init::Xavier,
                Init::Xavier,
                device,
            ),
            adaln_modulation: linear(w, 9 * w, true, Init::Zeros, device),
            kind: cfg.block,
        }
    }

    /// The nine modulation vectors from the time condition, chunked in the order
    /// (shift, scale, gate) x (self-attention, cross-attention, MLP).
    ///
    /// # Shapes
    /// - c: `[batch, width]`
    pub fn modulation(&self, c: Tensor<2>) -> Modulation {
        self.token_modulation(c.unsqueeze_dim(1))
    }

    /// [`DitxBlock::modulation`] from a condition per action token (or one broadcast row).
    ///
    /// # Shapes
    /// - c: `[batch, horizon or 1, width]` -> chunks of `[batch, horizon or 1, width]`
    pub fn token_modulation(&self, c: Tensor<3>) -> Modulation {
        let chunks: Vec<Tensor<3>> = self.adaln_modulation.forward(silu(c)).chunk(9, 2);
        let mut it = chunks.into_iter();
        let mut next3 = || [it.next().unwrap(), it.next().unwrap(), it.next().unwrap()];
        Modulation {
            msa: next3(),
            cross: next3(),
            mlp: next3(),
        }
    }

    /// # Shapes
    /// - x: `[batch, horizon, width]`, c: `[batch, width]` -> `[batch, horizon, width]`
    pub fn forward(&self, x: Tensor<3>, c: Tensor<2>, kv: &CrossKv) -> Tensor<3> {
        self.forward_tokens(x, c.unsqueeze_dim(1), kv)
    }

    /// [`DitxBlock::forward`] with a condition per action token (or one broadcast row).
    ///
    /// # Shapes
    /// - x: `[batch, horizon, width]`, c: `[batch, horizon or 1, width]` ->
    ///   `[batch, horizon, width]`
    pub fn forward_tokens(&self, x: Tensor<3>, c: Tensor<3>, kv: &CrossKv) -> Tensor<3> {
        let m = self.token_modulation(c);
        let [shift, scale, gate] = m.msa;
        let h = self.self_attn.forward(modulate(x.clone(), shift, scale));
        let x = x + gate * h;
        let x = match self.kind {
            BlockKind::Ditx => {
                let [shift, scale, gate] = m.cross;
                let h = self
                    .cross_attn
                    .forward(modulate(x.clone(), shift, scale), kv);
                x + gate * h
            }
            BlockKind::Mdt => {
                let h = self
                    .cross_attn
                    .forward(layer_norm_plain(x.clone(), 1e-6), kv);
                x + h
            }
            BlockKind::Dit => x,
        };
        let [shift, scale, gate] = m.mlp;
        let h = self.mlp.forward(modulate(x.clone(), shift, scale));
        x + gate * h
    }
}

/// Adaptive LayerNorm of context tokens: `LN(x) * gamma(c) + beta(c)` (pre-norm modality).
#[derive(Module, Debug)]
pub struct AdaptiveLayerNorm {
    /// `SiLU -> Linear(width -> 2 width)`: zero weight, bias 1 for gamma and 0 for beta.
    pub cond_linear: Linear,
}

impl AdaptiveLayerNorm {
    pub(super) fn new(width: usize, device: &Device) -> Self {
        let mut cond_linear = linear(width, 2 * width, true, Init::Zeros, device);
        let bias = Tensor::cat(
            vec![
                Tensor::<1>::ones([width], device),
                Tensor::zeros([width], device),
            ],
            0,
        );
        cond_linear.bias = Some(Param::from_tensor(bias));
        Self { cond_linear }
    }

    /// # Shapes
    /// - x: `[batch, tokens, width]`, c: `[batch, width]` -> `[batch, tokens, width]`
    pub fn forward(&self, x: Tensor<3>, c: Tensor<2>) -> Tensor<3> {
        let gb: Vec<Tensor<3>> = self
            .cond_linear
            .forward(silu(c))
            .unsqueeze_dim::<3>(1)
            .chunk(2, 2);
        let [gamma, beta]: [Tensor<3>; 2] = gb.try_into().expect("two chunks");
        layer_norm_plain(x, 1e-5) * gamma + beta
    }
}
