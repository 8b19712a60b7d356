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

/// Actions of a chunk that are already committed (they will run while the policy computes):
/// real-time chunking conditions the rest of the chunk on them. At the committed positions the
/// network reads the clean action at time 1 ("done"), whatever point of the path it is handed
/// there; the loss and the sampler ignore its output at those positions.
#[derive(Debug, Clone)]
pub struct CommittedPrefix {
    /// Normalised actions, `[batch, horizon, action_dim]`; only the committed positions are
    /// read.
    pub actions: Tensor<3>,
    /// 1 at committed positions, 0 elsewhere, `[batch, horizon]`.
    pub mask: Tensor<2>,
}

impl CommittedPrefix {
    /// `x` with the committed positions replaced by the committed actions.
    ///
    /// # Shapes
    /// - x: `[batch, horizon, action_dim]` -> `[batch, horizon, action_dim]`
    pub fn apply(&self, x: Tensor<3>) -> Tensor<3> {
        let m = self.mask3();
        x * (m.clone().neg() + 1.0) + self.actions.clone() * m
    }

    /// Each token's time: 1 at committed positions, the row's `t` elsewhere.
    ///
    /// # Shapes
    /// - t: `[batch]` -> `[batch, horizon]`
    pub fn token_times(&self, t: Tensor<1>) -> Tensor<2> {
        let b = t.dims()[0];
        let m = self.mask.clone();
        t.reshape([b, 1]) * (m.clone().neg() + 1.0) + m
    }

    /// The mask as `[batch, horizon, 1]`, to broadcast over action values.
    pub fn mask3(&self) -> Tensor<3> {
        self.mask.clone().unsqueeze_dim(2)
    }

    fn map(
        &self,
        f2: impl Fn(Tensor<2>) -> Tensor<2>,
        f3: impl Fn(Tensor<3>) -> Tensor<3>,
    ) -> Self {
        Self {
            actions: f3(self.actions.clone()),
            mask: f2(self.mask.clone()),
        }
    }
}

/// What the velocity network conditions on for a batch: the encoders' observation tokens and,
/// for a language-conditioned policy, the instruction's token embeddings (DiT-X projects them
/// with its `lang_adaptor` and appends them to the cross-attention context), and the committed
/// prefix of the chunk in real-time chunking.
#[derive(Debug, Clone)]
pub struct Context {
    /// Observation tokens, `[batch, context_len, token_dim]`.
    pub tokens: Tensor<3>,
    /// Instruction token embeddings, `[batch, lang_tokens, lang_width]`.
    pub lang: Option<Tensor<3>>,
    /// Committed actions the chunk is conditioned on (DiT-X only; config validation and
    /// the policy keep it from the U-Net).
    pub prefix: Option<CommittedPrefix>,
}

impl Context {
    /// A context of observation tokens only.
    ///
    /// # Shapes
    /// - tokens: `[batch, context_len, token_dim]`
    pub fn from_tokens(tokens: Tensor<3>) -> Self {
        Self {
            tokens,
            lang: None,
            prefix: None,
        }
    }

    /// The same context conditioned on a committed prefix.
    pub fn with_prefix(self, prefix: Option<CommittedPrefix>) -> Self {
        Self { prefix, ..self }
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
            prefix: self
                .prefix
                .as_ref()
                .map(|p| p.map(|t| t.detach().inner(), |t| t.detach().inner())),
        }
    }

    /// Rows `start .. start + len` of the batch.
    pub fn rows(&self, start: usize, len: usize) -> Self {
        Self {
            tokens: self.tokens.clone().narrow(0, start, len),
            lang: self.lang.clone().map(|l| l.narrow(0, start, len)),
            prefix: self
                .prefix
                .as_ref()
                .map(|p| p.map(|t| t.narrow(0, start, len), |t| t.narrow(0, start, len))),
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
        match (self, &ctx.prefix) {
            (Trunk::Ditx(net), None) => {
                net.forward(x, t, step, ctx.tokens.clone(), ctx.lang.clone())
            }
            (Trunk::Ditx(net), Some(prefix)) => net.forward_tokens(
                prefix.apply(x),
                t.clone(),
                prefix.token_times(t),
                step,
                ctx.tokens.clone(),
                ctx.lang.clone(),
            ),
            (Trunk::Unet(net), _) => net.forward(x, t, ctx.tokens.clone()),
        }
    }
}
