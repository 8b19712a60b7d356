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

impl Trunk<'_> {
    /// Full forward pass.
    ///
    /// # Shapes
    /// - x: `[batch, horizon, action_dim]`, t / step: `[batch]`, context: `[batch, tokens,
    ///   token_dim]`, lang: `[batch, lang_len, lang_feature_dim]` (DiT-X only) ->
    ///   `[batch, horizon, action_dim]`
    pub fn forward(
        &self,
        x: Tensor<3>,
        t: Tensor<1>,
        step: Tensor<1>,
        context: Tensor<3>,
        lang: Option<Tensor<3>>,
    ) -> Tensor<3> {
        match self {
            Trunk::Ditx(net) => net.forward(x, t, step, context, lang),
            Trunk::Unet(net) => net.forward(x, t, context),
        }
    }
}
