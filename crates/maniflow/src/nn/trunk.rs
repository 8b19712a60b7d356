//! The network an objective trains and samples from, whichever it is: DiT-X (ManiFlow's) or
//! DP3's conditional U-Net. Objectives see only this, context tokens and action chunks.

use burn::tensor::Tensor;

use super::ditx::Ditx;
use super::unet::ConditionalUnet1d;

/// A borrowed velocity (or noise) network `f(x, t, step | context)`.
#[derive(Debug, Clone, Copy)]
pub enum Trunk<'a> {
    /// DiT-X: cross-attention to the context tokens, AdaLN-Zero conditioning on t and the step
    /// input.
    Ditx(&'a Ditx),
    /// DP3's U-Net: the context tokens flattened into one global feature, FiLM conditioning on
    /// it and t. It has no step input (`step` is ignored).
    Unet(&'a ConditionalUnet1d),
}

/// What the velocity network conditions on for a batch: the encoders' observation tokens and,
/// for a language-conditioned policy, the instruction's token embeddings (DiT-X projects them
/// with its `lang_adaptor` and appends them to the cross-attention context).
#[derive(Debug, Clone)]
pub struct Context {
    /// Observation tokens, `[batch, context_len, token_dim]`.
    pub tokens: Tensor<3>,
    /// Instruction token embeddings, `[batch, lang_tokens, lang_width]`.
    pub lang: Option<Tensor<3>>,
}

impl Context {
    /// A context of observation tokens only.
    ///
    /// # Shapes
    /// - tokens: `[batch, context_len, token_dim]`
    pub fn from_tokens(tokens: Tensor<3>) -> Self {
        Self { tokens, lang: None }
    }

    /// Batch size.
    pub fn batch(&self) -> usize {
        self.tokens.dims()[0]
    }

    /// The same values off the autodiff graph, on the plain device (for a frozen teacher).
    pub fn detached(&self) -> Self {
        Self {
            tokens: self.tokens.clone().detach().inner(),
            lang: self.lang.clone().map(|l| l.detach().inner()),
        }
    }

    /// Rows `start .. start + len` of the batch.
    pub fn rows(&self, start: usize, len: usize) -> Self {
        Self {
            tokens: self.tokens.clone().narrow(0, start, len),
            lang: self.lang.clone().map(|l| l.narrow(0, start, len)),
        }
    }
}

impl Trunk<'_> {
    /// Full forward pass.
    ///
    /// # Shapes
    /// - x: `[batch, horizon, action_dim]`, t / step: `[batch]`, context: see [`Context`]
    ///   (language tokens are read by DiT-X only; config validation keeps them from the
    ///   U-Net) -> `[batch, horizon, action_dim]`
    pub fn forward(&self, x: Tensor<3>, t: Tensor<1>, step: Tensor<1>, ctx: &Context) -> Tensor<3> {
        match self {
            Trunk::Ditx(net) => net.forward(x, t, step, ctx.tokens.clone(), ctx.lang.clone()),
            Trunk::Unet(net) => net.forward(x, t, ctx.tokens.clone()),
        }
    }
}
