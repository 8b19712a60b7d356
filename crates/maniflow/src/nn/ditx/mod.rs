//! DiT-X, the velocity network of ManiFlow (paper section "DiT-X", SPEC section 3).
//!
//! Action tokens attend to themselves, then to the context tokens (point cloud, image, language),
//! then pass an MLP; each of the three sub-layers is scaled, shifted and gated by AdaLN-Zero
//! modulation vectors computed from the time condition `c = f(t, dt)`. A fresh network predicts
//! exactly zero, and every block starts as the identity.
//!
//! For fast sampling, the context embedding and every block's cross-attention keys/values depend
//! only on the observation: [`Ditx::embed_context`] and [`Ditx::context_kv`] compute them once per
//! observation, [`Ditx::forward_cached`] reuses them at every Euler step (unless
//! `pre_norm_modality` makes the context depend on t).

use burn::module::{Module, Param};
use burn::nn::{Linear, RmsNorm, RmsNormConfig};
use burn::tensor::{Device, Tensor};

mod block;
mod config;

pub use self::block::{AdaptiveLayerNorm, DitxBlock, Modulation};
pub use self::config::{BlockKind, ContextInit, DitxConfig};
use super::attention::CrossKv;
use super::embedding::TimestepEncoder;
use super::{linear, Init, Mlp};

/// RMSNorm then MLP(width -> width -> action_dim); the last linear starts at zero.
#[derive(Module, Debug)]
pub struct FinalLayer {
    /// RMSNorm with learned scale, eps 1e-6.
    pub norm_final: RmsNorm,
    /// Output MLP (`ffn_final.fc1`, `ffn_final.fc2`).
    pub ffn_final: Mlp,
}

/// The context of one batch as DiT-X reads it: the observation tokens as the encoders give
/// them (embedded to the width with [`Ditx::embed_vis`], or projected straight to keys and
/// values by [`Ditx::context_kv`]), the embedded language tokens and the global condition.
#[derive(Debug, Clone)]
pub struct EmbeddedContext {
    /// Observation tokens, `[batch, context_len, token_dim]`.
    pub tokens: Tensor<3>,
    /// Language tokens, `[batch, lang_len, width]`.
    pub lang: Option<Tensor<3>>,
    /// Observation part of the condition c (`model.global_cond`), `[batch, width]`.
    pub global: Option<Tensor<2>>,
}

/// Whether projecting the observation tokens to cross-attention keys and values through the
/// product of the embedding and `kv` weights ([`Ditx::context_kv`]) needs fewer multiply-adds
/// than embedding them first, for `rows` tokens in all (batch x `len`), tokens of `token_dim`,
/// width `width` and `blocks` cross-attention blocks. Embedding first costs
/// `rows d w + blocks rows w 2w`; the product costs, per block, `d w 2w` for the weights,
/// `len w 2w` for the offset and `rows d 2w` for the tokens. Training batches (many rows) take
/// the product, batch-1 sampling does not.
pub fn fused_kv_pays(
    rows: usize,
    len: usize,
    token_dim: usize,
    width: usize,
    blocks: usize,
) -> bool {
    let (r, l, d, w, n) = (
        rows as f64,
        len as f64,
        token_dim as f64,
        width as f64,
        blocks as f64,
    );
    let embed_first = r * d * w + n * r * 2.0 * w * w;
    let through_weights = n * (2.0 * w * (d * w + l * w + r * d));
    through_weights < embed_first
}

/// The DiT-X velocity network `v(x_t, t, dt | context)`.
#[derive(Module, Debug)]
pub struct Ditx {
    /// `Linear(action_dim -> width)` on noisy actions.
    pub input_emb: Linear,
    /// Learned positional embedding of action tokens, `[1, horizon, width]`.
    pub pos_emb: Param<Tensor<3>>,
    /// `Linear(token_dim -> width)` on observation tokens.
    pub vis_cond_obs_emb: Linear,
    /// Learned positional embedding of observation tokens, `[1, max_context_len, width]`.
    pub vis_cond_pos_embed: Param<Tensor<3>>,
    /// Pre-norm of observation tokens (`pre_norm_modality`).
    pub vis_norm: Option<AdaptiveLayerNorm>,
    /// 2-layer GELU MLP on language token features.
    pub lang_adaptor: Option<Mlp>,
    /// Pre-norm of language tokens (`pre_norm_modality` with language).
    pub lang_norm: Option<AdaptiveLayerNorm>,
    /// Embedding of t.
    pub flow_timestep_encoder: TimestepEncoder,
    /// Embedding of dt (or t + dt in absolute mode).
    pub flow_target_t_encoder: TimestepEncoder,
    /// `Linear(2 width -> width)` merging the two time embeddings into c.
    pub timestep_target_t_adaptor: Linear,
    /// The DiT-X blocks.
    pub blocks: Vec<DitxBlock>,
    /// Output head.
    pub final_layer: FinalLayer,
    /// `Linear(n_obs_steps x token_dim -> width)` from the pooled token of each step into c
    /// (`model.global_cond`, FiLM-style as DP3 conditions its U-Net), if enabled.
    pub global_cond: Option<Linear>,
    /// (observation steps, tokens per step) of the context, for `global_cond`: the pooled
    /// token is the last of each step.
    #[module(skip)]
    pub global_layout: Option<(usize, usize)>,
    /// Horizon (number of action tokens).
    #[module(skip)]
    pub horizon: usize,
}

impl Ditx {
    /// Builds DiT-X with the reference initialisation: Xavier-uniform linear weights and zero
    /// biases, zero AdaLN modulation, zero last output layer, N(0, 0.02) action / time / context
    /// embeddings and action positional embedding. The context positional embedding starts at zero,
    /// as in the reference (it is never re-initialised there).
    ///
    /// `token_dim` is the width of an observation token, `context_len` the maximal number of
    /// observation tokens (points per step x n_obs_steps).
    pub fn new(
        cfg: &DitxConfig,
        action_dim: usize,
        horizon: usize,
        token_dim: usize,
        context_len: usize,
        device: &Device,
    ) -> Self {
        let w = cfg.n_emb;
        let lang_adaptor = cfg
            .lang_feature_dim
            .map(|d| Mlp::new(d, w, w, Init::Normal002, Init::Normal002, device));
        let prenorm = |on: bool| on.then(|| AdaptiveLayerNorm::new(w, device));
        Self {
            input_emb: linear(action_dim, w, true, Init::Normal002, device),
            pos_emb: Param::from_tensor(Tensor::random(
                [1, horizon, w],
                burn::tensor::Distribution::Normal(0.0, 0.02),
                device,
            )),
            vis_cond_obs_emb: linear(
                token_dim,
                w,
                true,
                match cfg.context_init {
                    ContextInit::Normal => Init::Normal002,
                    ContextInit::Xavier => Init::Xavier,
                },
                device,
            ),
            vis_cond_pos_embed: Param::from_tensor(Tensor::zeros([1, context_len, w], device)),
            vis_norm: prenorm(cfg.pre_norm_modality),
            lang_norm: prenorm(cfg.pre_norm_modality && cfg.lang_feature_dim.is_some()),
            lang_adaptor,
            flow_timestep_encoder: TimestepEncoder::new(cfg.time_embed_dim, w, device),
            flow_target_t_encoder: TimestepEncoder::new(cfg.time_embed_dim, w, device),
            timestep_target_t_adaptor: linear(2 * w, w, true, Init::Normal002, device),
            blocks: (0..cfg.n_layer)
                .map(|_| DitxBlock::new(cfg, device))
                .collect(),
            final_layer: FinalLayer {
                norm_final: RmsNormConfig::new(w).with_epsilon(1e-6).init(device),
                ffn_final: Mlp::new(w, w, action_dim, Init::Xavier, Init::Zeros, device),
            },
            global_cond: None,
            global_layout: None,
            horizon,
        }
    }

    /// Adds the observation path into c: the pooled token (last of each of `steps` groups of
    /// `tokens_per_step` context tokens, `token_dim` wide) goes through a Xavier-initialised
    /// linear layer and is added to the time condition.
    pub fn with_global_cond(
        mut self,
        steps: usize,
        tokens_per_step: usize,
        token_dim: usize,
        device: &Device,
    ) -> Self {
        let w = self.timestep_target_t_adaptor.weight.dims()[1];
        self.global_cond = Some(linear(steps * token_dim, w, true, Init::Xavier, device));
        self.global_layout = Some((steps, tokens_per_step));
        self
    }

    /// The condition c of every block: the time condition, plus the observation part when
    /// `global_cond` is on.
    ///
    /// # Shapes
    /// - t / dt: `[batch]` -> `[batch, width]`
    pub fn condition(&self, t: Tensor<1>, dt: Tensor<1>, ctx: &EmbeddedContext) -> Tensor<2> {
        let c = self.time_condition(t, dt);
        match &ctx.global {
            Some(g) => c + g.clone(),
            None => c,
        }
    }

    /// The condition of every action token when each token has its own time (a committed
    /// prefix is at t = 1, the rest at the row's t; real-time chunking), plus the observation
    /// part when `global_cond` is on.
    ///
    /// # Shapes
    /// - t: `[batch, horizon]`, dt: `[batch]` -> `[batch, horizon, width]`
    pub fn token_condition(&self, t: Tensor<2>, dt: Tensor<1>, ctx: &EmbeddedContext) -> Tensor<3> {
        let [b, h] = t.dims();
        let dt = dt.reshape([b, 1]).expand([b, h]).reshape([b * h]);
        let c = self.time_condition(t.reshape([b * h]), dt);
        let w = c.dims()[1];
        let c = c.reshape([b, h, w]);
        match &ctx.global {
            Some(g) => c + g.clone().unsqueeze_dim(1),
            None => c,
        }
    }

    /// The time condition c from t and the step-size input (dt, or t + dt in absolute mode).
    ///
    /// # Shapes
    /// - t, dt: `[batch]` -> `[batch, width]`
    pub fn time_condition(&self, t: Tensor<1>, dt: Tensor<1>) -> Tensor<2> {
        let te = self.flow_timestep_encoder.forward(t);
        let de = self.flow_target_t_encoder.forward(dt);
        self.timestep_target_t_adaptor
            .forward(Tensor::cat(vec![te, de], 1))
    }

    /// Embeds observation tokens (and language token features) into width-wide context tokens.
    ///
    /// # Shapes
    /// - vis_cond: `[batch, context_len, token_dim]`, lang: `[batch, lang_len, lang_feature_dim]`
    pub fn embed_context(&self, vis_cond: Tensor<3>, lang: Option<Tensor<3>>) -> EmbeddedContext {
        let [b, _, token_dim] = vis_cond.dims();
        let global = match (&self.global_cond, self.global_layout) {
            (Some(layer), Some((steps, per_step))) => {
                let pooled = vis_cond
                    .clone()
                    .reshape([b, steps, per_step, token_dim])
                    .narrow(2, per_step - 1, 1)
                    .reshape([b, steps * token_dim]);
                Some(layer.forward(pooled))
            }
            _ => None,
        };
        let lang = match (lang, &self.lang_adaptor) {
            (Some(l), Some(adaptor)) => Some(adaptor.forward(l)),
            _ => None,
        };
        EmbeddedContext {
            tokens: vis_cond,
            lang,
            global,
        }
    }

    /// The observation tokens embedded to the width, with their positional embedding.
    ///
    /// # Shapes
    /// - tokens: `[batch, context_len, token_dim]` -> `[batch, context_len, width]`
    pub fn embed_vis(&self, tokens: Tensor<3>) -> Tensor<3> {
        let len = tokens.dims()[1];
        self.vis_cond_obs_emb.forward(tokens) + self.vis_cond_pos_embed.val().narrow(1, 0, len)
    }

    /// The two parts of [`Ditx::fused_vis_kv`] for a block's `kv` projection: the weight
    /// `We Wkv` (`[token_dim, 2 width]`) and the offset `(P + be) Wkv + bkv` of the first `len`
    /// context positions (`[len, 2 width]`).
    pub fn token_kv_weights(&self, kv: &Linear, len: usize) -> (Tensor<2>, Tensor<2>) {
        let wkv = kv.weight.val();
        let fused = self.vis_cond_obs_emb.weight.val().matmul(wkv.clone());
        let mut offset = self
            .vis_cond_pos_embed
            .val()
            .narrow(1, 0, len)
            .squeeze_dim::<2>(0);
        if let Some(b) = &self.vis_cond_obs_emb.bias {
            offset = offset + b.val().unsqueeze::<2>();
        }
        let mut offset = offset.matmul(wkv);
        if let Some(b) = &kv.bias {
            offset = offset + b.val().unsqueeze::<2>();
        }
        (fused, offset)
    }

    /// The `kv` projection of the embedded observation tokens, computed without embedding
    /// them: `(X We + be + P) Wkv + bkv = X (We Wkv) + ((be + P) Wkv + bkv)`. With many
    /// tokens and a token narrower than the width this needs far fewer operations, forward
    /// and backward (see [`fused_kv_pays`]).
    ///
    /// # Shapes
    /// - tokens: `[batch, context_len, token_dim]` -> `[batch, context_len, 2 width]`
    fn fused_vis_kv(&self, kv: &Linear, tokens: Tensor<3>) -> Tensor<3> {
        let (fused, offset) = self.token_kv_weights(kv, tokens.dims()[1]);
        tokens.matmul(fused.unsqueeze::<3>()) + offset.unsqueeze::<3>()
    }

    /// Whether the cross-attention keys/values depend on the time condition (pre-norm modality),
    /// in which case they must be recomputed at every sampling step.
    pub fn context_depends_on_time(&self) -> bool {
        self.vis_norm.is_some()
    }

    /// Cross-attention keys/values of every block. `c` is only used with pre-norm modality.
    ///
    /// # Shapes
    /// - c: `[batch, width]`
    pub fn context_kv(&self, ctx: &EmbeddedContext, c: &Tensor<2>) -> Vec<CrossKv> {
        let [batch, len, token_dim] = ctx.tokens.dims();
        let width = self.vis_cond_pos_embed.dims()[2];
        let cross = self.blocks.iter().filter(|b| b.kind != BlockKind::Dit);
        let fuse = self.vis_norm.is_none()
            && fused_kv_pays(batch * len, len, token_dim, width, cross.count());
        self.context_kv_with(ctx, c, fuse)
    }

    /// [`Ditx::context_kv`] with the way the observation tokens' keys and values are computed
    /// chosen by the caller: through the embedded tokens, or from the raw tokens through the
    /// product of the two weight matrices (`fuse`; not with pre-norm modality, whose norm sits
    /// between the two).
    fn context_kv_with(&self, ctx: &EmbeddedContext, c: &Tensor<2>, fuse: bool) -> Vec<CrossKv> {
        let fuse = fuse && self.vis_norm.is_none();
        let lang = ctx.lang.as_ref().map(|lang| match &self.lang_norm {
            Some(norm) => norm.forward(lang.clone(), c.clone()),
            None => lang.clone(),
        });
        let tokens = (!fuse).then(|| {
            let mut vis = self.embed_vis(ctx.tokens.clone());
            if let Some(norm) = &self.vis_norm {
                vis = norm.forward(vis, c.clone());
            }
            match &lang {
                Some(lang) => Tensor::cat(vec![vis, lang.clone()], 1),
                None => vis,
            }
        });
        let batch = ctx.tokens.dims()[0];
        self.blocks
            .iter()
            .map(|b| {
                let attn = &b.cross_attn;
                match (b.kind, &tokens) {
                    // No cross-attention: empty keys and values, never read.
                    (BlockKind::Dit, _) => {
                        let empty = Tensor::zeros([batch, 1, 0, 1], &ctx.tokens.device());
                        CrossKv {
                            k: empty.clone(),
                            v: empty,
                        }
                    }
                    (_, Some(tokens)) => attn.context_kv(tokens.clone()),
                    (_, None) => {
                        let vis = self.fused_vis_kv(&attn.kv, ctx.tokens.clone());
                        attn.split_kv(match &lang {
                            Some(lang) => Tensor::cat(vec![vis, attn.kv.forward(lang.clone())], 1),
                            None => vis,
                        })
                    }
                }
            })
            .collect()
    }

    /// Velocity from precomputed time condition and context keys/values.
    ///
    /// # Shapes
    /// - x: `[batch, horizon, action_dim]`, c: `[batch, width]` -> `[batch, horizon, action_dim]`
    pub fn forward_cached(&self, x: Tensor<3>, c: Tensor<2>, kv: &[CrossKv]) -> Tensor<3> {
        self.forward_cached_tokens(x, c.unsqueeze_dim(1), kv)
    }

    /// [`Ditx::forward_cached`] with a condition per action token ([`Ditx::token_condition`])
    /// or one broadcast row.
    ///
    /// # Shapes
    /// - x: `[batch, horizon, action_dim]`, c: `[batch, horizon or 1, width]` ->
    ///   `[batch, horizon, action_dim]`
    pub fn forward_cached_tokens(&self, x: Tensor<3>, c: Tensor<3>, kv: &[CrossKv]) -> Tensor<3> {
        let mut h = self.input_emb.forward(x) + self.pos_emb.val();
        for (block, kv) in self.blocks.iter().zip(kv) {
            h = block.forward_tokens(h, c.clone(), kv);
        }
        self.final_layer
            .ffn_final
            .forward(self.final_layer.norm_final.forward(h))
    }

    /// Full forward pass.
    ///
    /// # Shapes
    /// - x: `[batch, horizon, action_dim]`, t / dt: `[batch]`,
    ///   vis_cond: `[batch, context_len, token_dim]` -> `[batch, horizon, action_dim]`
    pub fn forward(
        &self,
        x: Tensor<3>,
        t: Tensor<1>,
        dt: Tensor<1>,
        vis_cond: Tensor<3>,
        lang: Option<Tensor<3>>,
    ) -> Tensor<3> {
        let (_, c, kv) = self.prepare(t, dt, vis_cond, lang);
        self.forward_cached(x, c, &kv)
    }

    /// What both full forward passes compute before the action tokens: the embedded context,
    /// the row condition c at `(t, dt)` and the cross-attention keys/values read at it.
    fn prepare(
        &self,
        t: Tensor<1>,
        dt: Tensor<1>,
        vis_cond: Tensor<3>,
        lang: Option<Tensor<3>>,
    ) -> (EmbeddedContext, Tensor<2>, Vec<CrossKv>) {
        let ctx = self.embed_context(vis_cond, lang);
        let c = self.condition(t, dt, &ctx);
        let kv = self.context_kv(&ctx, &c);
        (ctx, c, kv)
    }

    /// Full forward pass with a time per action token: the context is read as at the row's
    /// time `t`, each token is modulated at its own time `t_tokens`.
    ///
    /// # Shapes
    /// - x: `[batch, horizon, action_dim]`, t / dt: `[batch]`, t_tokens: `[batch, horizon]`,
    ///   vis_cond: `[batch, context_len, token_dim]` -> `[batch, horizon, action_dim]`
    pub fn forward_tokens(
        &self,
        x: Tensor<3>,
        t: Tensor<1>,
        t_tokens: Tensor<2>,
        dt: Tensor<1>,
        vis_cond: Tensor<3>,
        lang: Option<Tensor<3>>,
    ) -> Tensor<3> {
        let (ctx, _, kv) = self.prepare(t, dt.clone(), vis_cond, lang);
        let c_tokens = self.token_condition(t_tokens, dt, &ctx);
        self.forward_cached_tokens(x, c_tokens, &kv)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    fn cfg() -> DitxConfig {
        DitxConfig {
            n_layer: 2,
            n_head: 2,
            n_emb: 16,
            time_embed_dim: 8,
            ..DitxConfig::default()
        }
    }

    /// Keys and values through the product of the weights equal those of the embedded tokens,
    /// with and without language tokens and key bias, for every block that reads the context.
    #[test]
    fn fused_context_keys_and_values_equal_the_embedded_ones() {
        use crate::weights::tests_support::Perturb;
        use burn::module::Module;
        let device = Device::flex();
        for (lang, qkv_bias) in [(false, false), (true, true)] {
            let cfg = DitxConfig {
                qkv_bias,
                lang_feature_dim: lang.then_some(6),
                ..cfg()
            };
            let net = Ditx::new(&cfg, 3, 4, 5, 12, &device).map(&mut Perturb { std: 0.3, seed: 3 });
            let tokens = Tensor::<3>::random([3, 12, 5], Distribution::Normal(0.0, 1.0), &device);
            let lang = lang
                .then(|| Tensor::<3>::random([3, 4, 6], Distribution::Normal(0.0, 1.0), &device));
            let ctx = net.embed_context(tokens, lang);
            let c = Tensor::<2>::zeros([3, 16], &device);
            let plain = net.context_kv_with(&ctx, &c, false);
            let fused = net.context_kv_with(&ctx, &c, true);
            assert_eq!(plain.len(), 2);
            for (a, b) in plain.into_iter().zip(fused) {
                assert_eq!(a.k.dims(), b.k.dims());
                for (x, y) in [(a.k, b.k), (a.v, b.v)] {
                    let scale = x.clone().abs().max().into_scalar::<f32>();
                    let err = (x - y).abs().max().into_scalar::<f32>();
                    assert!(
                        scale > 0.1 && err < 1e-5 * scale.max(1.0),
                        "{err} of {scale}"
                    );
                }
            }
        }
    }

    /// The product of the weights is chosen for training batches and not for batch-1 sampling,
    /// at the paper's MetaWorld sizes (128 tokens of 192 features, width 768, 12 blocks) and at
    /// `small`'s (width 256, 4 blocks); tokens twice as wide as the width do not pay.
    #[test]
    fn the_product_of_the_weights_pays_for_many_tokens_only() {
        assert!(fused_kv_pays(64 * 128, 128, 192, 768, 12));
        assert!(!fused_kv_pays(128, 128, 192, 768, 12));
        assert!(fused_kv_pays(64 * 128, 128, 192, 256, 4));
        assert!(!fused_kv_pays(128, 128, 192, 256, 4));
        assert!(!fused_kv_pays(64 * 128, 128, 512, 256, 4));
    }

    /// The block ablations: with AdaLN-Zero's zero modulation a DiT-X block and a DiT block are
    /// the identity, while an MDT block adds its plain cross-attention `CA(LN(x))`; a DiT block
    /// never reads the context.
    #[test]
    fn block_ablations_route_the_cross_attention_as_named() {
        use burn::tensor::Distribution;
        let device = Device::flex();
        let base = DitxConfig {
            n_layer: 1,
            n_head: 2,
            n_emb: 8,
            time_embed_dim: 4,
            p_drop_attn: 0.0,
            ..DitxConfig::default()
        };
        let x = Tensor::<3>::random([2, 3, 8], Distribution::Normal(0.0, 1.0), &device);
        let c = Tensor::<2>::random([2, 8], Distribution::Normal(0.0, 1.0), &device);
        let ctx =
            |scale: f64| Tensor::<3>::random([2, 5, 8], Distribution::Normal(0.0, scale), &device);
        let diff = |a: Tensor<3>, b: Tensor<3>| (a - b).abs().max().into_scalar::<f32>();
        for kind in [BlockKind::Ditx, BlockKind::Mdt, BlockKind::Dit] {
            let block = DitxBlock::new(
                &DitxConfig {
                    block: kind,
                    ..base.clone()
                },
                &device,
            );
            let (ctx_a, ctx_b) = (ctx(1.0), ctx(3.0));
            let kv_a = block.cross_attn.context_kv(ctx_a);
            let kv_b = block.cross_attn.context_kv(ctx_b);
            let out_a = block.forward(x.clone(), c.clone(), &kv_a);
            match kind {
                BlockKind::Ditx | BlockKind::Dit => {
                    assert!(diff(out_a.clone(), x.clone()) < 1e-6, "{kind:?}")
                }
                BlockKind::Mdt => {
                    let want = x.clone()
                        + block
                            .cross_attn
                            .forward(crate::nn::layer_norm_plain(x.clone(), 1e-6), &kv_a);
                    assert!(diff(out_a.clone(), want) < 1e-5);
                    assert!(diff(out_a.clone(), x.clone()) > 1e-3);
                }
            }
            // Once the modulation is non-zero, DiT-X and MDT read the context, DiT does not.
            let mut block = block;
            block.adaln_modulation = linear(8, 72, true, Init::Xavier, &device);
            let out_a = block.forward(x.clone(), c.clone(), &kv_a);
            let out_b = block.forward(x.clone(), c.clone(), &kv_b);
            let reads = diff(out_a, out_b) > 1e-4;
            assert_eq!(reads, kind != BlockKind::Dit, "{kind:?}");
        }
    }

    #[test]
    fn fresh_network_outputs_exactly_zero() {
        let device = Device::flex();
        let net = Ditx::new(&cfg(), 3, 4, 10, 12, &device);
        let x = Tensor::<3>::random([2, 4, 3], Distribution::Normal(0.0, 1.0), &device);
        let t = Tensor::<1>::from_floats([0.1, 0.7], &device);
        let dt = Tensor::<1>::from_floats([0.0, 0.3], &device);
        let ctx = Tensor::<3>::random([2, 12, 10], Distribution::Normal(0.0, 1.0), &device);
        let out = net
            .forward(x, t, dt, ctx, None)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert!(out.iter().all(|v| *v == 0.0));
        assert_eq!(out.len(), 2 * 4 * 3);
    }

    #[test]
    fn fresh_blocks_are_identity() {
        let device = Device::flex();
        let net = Ditx::new(&cfg(), 3, 4, 10, 12, &device);
        let h = Tensor::<3>::random([2, 4, 16], Distribution::Normal(0.0, 1.0), &device);
        let c = Tensor::<2>::random([2, 16], Distribution::Normal(0.0, 1.0), &device);
        let ctx = net.embed_context(
            Tensor::random([2, 12, 10], Distribution::Normal(0.0, 1.0), &device),
            None,
        );
        let kv = net.context_kv(&ctx, &c);
        let out = net.blocks[0].forward(h.clone(), c, &kv[0]);
        let diff = (out - h).abs().max().into_scalar::<f32>();
        assert_eq!(diff, 0.0);
    }

    #[test]
    fn modulation_chunk_order_is_shift_scale_gate_per_sublayer() {
        let device = Device::flex();
        let mut net = Ditx::new(&cfg(), 3, 4, 10, 12, &device);
        let w = 16;
        // Bias chunk k filled with the value k, zero weight: chunk k of the output is exactly k.
        let bias: Vec<f32> = (0..9 * w).map(|i| (i / w) as f32).collect();
        net.blocks[0].adaln_modulation.bias = Some(Param::from_tensor(Tensor::from_floats(
            bias.as_slice(),
            &device,
        )));
        let m = net.blocks[0].modulation(Tensor::zeros([1, w], &device));
        let all = [m.msa, m.cross, m.mlp];
        for (i, triple) in all.iter().enumerate() {
            for (j, t) in triple.iter().enumerate() {
                let v = t.clone().into_data().try_to_vec::<f32>().unwrap();
                assert!(
                    v.iter().all(|x| *x == (3 * i + j) as f32),
                    "chunk {i},{j}: {v:?}"
                );
            }
        }
    }

    #[test]
    fn global_cond_reads_the_last_token_of_each_step_into_c() {
        let device = Device::flex();
        // 2 steps x 6 tokens, the pooled token last in each step.
        let net = Ditx::new(&cfg(), 3, 4, 10, 12, &device).with_global_cond(2, 6, 10, &device);
        let net = net.map(&mut crate::weights::tests_support::Perturb { std: 0.3, seed: 5 });
        let x = Tensor::<3>::random([1, 4, 3], Distribution::Normal(0.0, 1.0), &device);
        let t = Tensor::<1>::from_floats([0.3], &device);
        let dt = Tensor::<1>::from_floats([0.5], &device);
        let vis = Tensor::<3>::random([1, 12, 10], Distribution::Normal(0.0, 1.0), &device);
        let ctx = net.embed_context(vis.clone(), None);
        let c = net.condition(t.clone(), dt.clone(), &ctx);
        let want = net.time_condition(t.clone(), dt.clone())
            + net.global_cond.as_ref().unwrap().forward(
                Tensor::cat(
                    vec![vis.clone().narrow(1, 5, 1), vis.clone().narrow(1, 11, 1)],
                    2,
                )
                .reshape([1, 20]),
            );
        assert!((c.clone() - want).abs().max().into_scalar::<f32>() < 1e-5);
        // The cached path (used by the sampler) equals the full forward pass.
        let kv = net.context_kv(&ctx, &c);
        let cached = net.forward_cached(x.clone(), c, &kv);
        let full = net.forward(x, t, dt, vis, None);
        assert!((full - cached).abs().max().into_scalar::<f32>() < 1e-6);
    }

    #[test]
    fn cached_forward_equals_full_forward() {
        let device = Device::flex();
        let mut net = Ditx::new(&cfg(), 3, 4, 10, 12, &device);
        // Make the network non-trivial.
        net = net.map(&mut crate::weights::tests_support::Perturb { std: 0.3, seed: 3 });
        let x = Tensor::<3>::random([2, 4, 3], Distribution::Normal(0.0, 1.0), &device);
        let t = Tensor::<1>::from_floats([0.1, 0.7], &device);
        let dt = Tensor::<1>::from_floats([0.5, 0.5], &device);
        let vis = Tensor::<3>::random([2, 12, 10], Distribution::Normal(0.0, 1.0), &device);
        let full = net.forward(x.clone(), t.clone(), dt.clone(), vis.clone(), None);
        let c = net.time_condition(t, dt);
        let kv = net.context_kv(&net.embed_context(vis, None), &c);
        let cached = net.forward_cached(x, c, &kv);
        let diff = (full.clone() - cached).abs().max().into_scalar::<f32>();
        assert!(diff < 1e-6);
        assert!(full.abs().max().into_scalar::<f32>() > 1e-3);
    }
}
