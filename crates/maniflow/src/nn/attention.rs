//! Multi-head attention layers of a DiT-X block: self-attention over the action tokens (PyTorch
//! `nn.MultiheadAttention` semantics, biased projections, attention dropout) and cross-attention
//! from action tokens to context tokens whose keys/values can be computed once per observation.

use burn::module::Module;
use burn::nn::{Dropout, DropoutConfig, LayerNorm, LayerNormConfig, Linear};
use burn::tensor::activation::softmax;
use burn::tensor::{Device, Tensor};

use super::{linear, Init};

/// Splits `[batch, tokens, heads * head_dim]` into `[batch, heads, tokens, head_dim]`.
/// Epsilon of the optional query / key LayerNorms (`qk_norm`).
pub(crate) const QK_NORM_EPS: f64 = 1e-5;

pub(crate) fn split_heads(x: Tensor<3>, n_head: usize) -> Tensor<4> {
    let [b, n, w] = x.dims();
    x.reshape([b, n, n_head, w / n_head]).swap_dims(1, 2)
}

/// Inverse of [`split_heads`].
pub(crate) fn merge_heads(x: Tensor<4>) -> Tensor<3> {
    let [b, h, n, d] = x.dims();
    x.swap_dims(1, 2).reshape([b, n, h * d])
}

/// `softmax(q k^T / sqrt(d)) v`, with dropout on the attention weights when `dropout` is active.
///
/// # Shapes
/// - q: `[batch, heads, n_q, d]`, k / v: `[batch, heads, n_k, d]` -> `[batch, heads, n_q, d]`
fn scaled_dot_product(
    q: Tensor<4>,
    k: Tensor<4>,
    v: Tensor<4>,
    dropout: Option<&Dropout>,
) -> Tensor<4> {
    let d = q.dims()[3];
    let scores = q.matmul(k.swap_dims(2, 3)) * (1.0 / (d as f64).sqrt());
    let mut weights = softmax(scores, 3);
    if let Some(dropout) = dropout {
        weights = super::dropout::apply(dropout, weights);
    }
    weights.matmul(v)
}

/// Self-attention with a fused input projection `in_proj: width -> 3 width` (q, k, v in that
/// order) and an output projection, both biased, as `torch.nn.MultiheadAttention`.
#[derive(Module, Debug)]
pub struct SelfAttention {
    /// q/k/v projection (`in_proj_weight` / `in_proj_bias` in PyTorch).
    pub in_proj: Linear,
    /// Output projection.
    pub out_proj: Linear,
    /// Dropout on the attention weights (active only while training with autodiff).
    pub dropout: Dropout,
    /// Number of heads.
    #[module(skip)]
    pub n_head: usize,
}

impl SelfAttention {
    /// Xavier-uniform weights, zero biases.
    pub fn new(width: usize, n_head: usize, p_drop: f64, device: &Device) -> Self {
        Self {
            in_proj: linear(width, 3 * width, true, Init::Xavier, device),
            out_proj: linear(width, width, true, Init::Xavier, device),
            dropout: DropoutConfig::new(p_drop).init(),
            n_head,
        }
    }

    /// # Shapes
    /// - x: `[batch, tokens, width]` -> `[batch, tokens, width]`
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let qkv = self.in_proj.forward(x).chunk(3, 2);
        let [q, k, v]: [Tensor<3>; 3] = qkv.try_into().expect("three chunks");
        let out = scaled_dot_product(
            split_heads(q, self.n_head),
            split_heads(k, self.n_head),
            split_heads(v, self.n_head),
            Some(&self.dropout),
        );
        self.out_proj.forward(merge_heads(out))
    }
}

/// Keys and values of the context tokens for one cross-attention layer.
#[derive(Debug, Clone)]
pub struct CrossKv {
    /// Keys, `[batch, heads, context_len, head_dim]`.
    pub k: Tensor<4>,
    /// Values, `[batch, heads, context_len, head_dim]`.
    pub v: Tensor<4>,
}

/// Cross-attention: queries from the action tokens, keys/values from the context tokens
/// (`kv: width -> 2 width`, keys first), optional per-head LayerNorm of q and k.
#[derive(Module, Debug)]
pub struct CrossAttention {
    /// Query projection.
    pub q: Linear,
    /// Key/value projection.
    pub kv: Linear,
    /// Per-head LayerNorm of the queries (`qk_norm`).
    pub q_norm: Option<LayerNorm>,
    /// Per-head LayerNorm of the keys (`qk_norm`).
    pub k_norm: Option<LayerNorm>,
    /// Output projection (always biased).
    pub proj: Linear,
    /// Number of heads.
    #[module(skip)]
    pub n_head: usize,
}

impl CrossAttention {
    /// Xavier-uniform weights, zero biases; `qkv_bias` puts biases on `q` and `kv`.
    pub fn new(
        width: usize,
        n_head: usize,
        qkv_bias: bool,
        qk_norm: bool,
        device: &Device,
    ) -> Self {
        let head_dim = width / n_head;
        let norm = || {
            qk_norm.then(|| {
                LayerNormConfig::new(head_dim)
                    .with_epsilon(QK_NORM_EPS)
                    .init(device)
            })
        };
        Self {
            q: linear(width, width, qkv_bias, Init::Xavier, device),
            kv: linear(width, 2 * width, qkv_bias, Init::Xavier, device),
            q_norm: norm(),
            k_norm: norm(),
            proj: linear(width, width, true, Init::Xavier, device),
            n_head,
        }
    }

    /// Keys and values of the context; depends only on the context, so it can be computed once
    /// per observation and reused for every sampling step.
    ///
    /// # Shapes
    /// - context: `[batch, context_len, width]`
    pub fn context_kv(&self, context: Tensor<3>) -> CrossKv {
        self.split_kv(self.kv.forward(context))
    }

    /// Keys and values from the context's `kv` projection, however it was computed.
    ///
    /// # Shapes
    /// - projected: `[batch, context_len, 2 width]` (keys first)
    pub fn split_kv(&self, projected: Tensor<3>) -> CrossKv {
        let kv = projected.chunk(2, 2);
        let [k, v]: [Tensor<3>; 2] = kv.try_into().expect("two chunks");
        let mut k = split_heads(k, self.n_head);
        if let Some(norm) = &self.k_norm {
            k = norm.forward(k);
        }
        CrossKv {
            k,
            v: split_heads(v, self.n_head),
        }
    }

    /// # Shapes
    /// - x: `[batch, tokens, width]` -> `[batch, tokens, width]`
    pub fn forward(&self, x: Tensor<3>, kv: &CrossKv) -> Tensor<3> {
        let mut q = split_heads(self.q.forward(x), self.n_head);
        if let Some(norm) = &self.q_norm {
            q = norm.forward(q);
        }
        let out = scaled_dot_product(q, kv.k.clone(), kv.v.clone(), None);
        self.proj.forward(merge_heads(out))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    #[test]
    fn cross_attention_on_identical_context_tokens_returns_their_value() {
        // With all context tokens equal, attention weights are uniform and the output is
        // proj(v) of that token, whatever the queries are.
        let device = Device::flex();
        let attn = CrossAttention::new(8, 2, false, false, &device);
        let x = Tensor::<3>::random([1, 3, 8], Distribution::Normal(0.0, 1.0), &device);
        let token = Tensor::<3>::random([1, 1, 8], Distribution::Normal(0.0, 1.0), &device);
        let ctx = token.clone().repeat_dim(1, 5);
        let out = attn.forward(x, &attn.context_kv(ctx));
        let kv = attn.kv.forward(token);
        let v = kv.narrow(2, 8, 8);
        let expected = attn.proj.forward(v).repeat_dim(1, 3);
        let diff = (out - expected).abs().max().into_scalar::<f32>();
        assert!(diff < 1e-5, "{diff}");
    }

    #[test]
    fn self_attention_shapes() {
        let device = Device::flex();
        let attn = SelfAttention::new(16, 4, 0.1, &device);
        let x = Tensor::<3>::random([2, 5, 16], Distribution::Normal(0.0, 1.0), &device);
        assert_eq!(attn.forward(x).dims(), [2, 5, 16]);
    }
}
