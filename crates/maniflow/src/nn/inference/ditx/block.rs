//! One DiT-X block's packed weights for the engine, and where its cross-attention keys and
//! values come from (the embedded tokens, the raw tokens through `We Wkv`, or the weights
//! themselves for 1-2 steps at batch 1).

use std::sync::Arc;

use burn::nn::Linear;

use super::super::kernels::{PackedLinear, WeightPrecision};
use super::super::team::Team;
use super::super::{host, pack, param1, Affine, HostMlp};
use crate::nn::ditx::{Ditx, DitxBlock};

/// One DiT-X block's weights.
#[derive(Debug, Clone)]
pub(super) struct Block {
    pub(super) in_proj: PackedLinear,
    pub(super) out_proj: PackedLinear,
    pub(super) q: PackedLinear,
    pub(super) q_norm: Option<Affine>,
    /// Where the keys and values of the observation tokens come from.
    pub(super) observation_kv: ObservationKv,
    pub(super) k_norm: Option<Affine>,
    /// Attention through the weights (no `k_norm`): `Wk^T` (width -> width, no bias) and `Wv`
    /// (width -> width, with the value bias).
    pub(super) through: Option<(PackedLinear, PackedLinear)>,
    pub(super) proj: PackedLinear,
    pub(super) mlp: HostMlp,
    pub(super) adaln: PackedLinear,
}

/// Where one block's cross-attention keys and values of the observation tokens come from.
#[derive(Debug, Clone)]
pub(super) enum ObservationKv {
    /// The key/value projection (width -> 2 width) of the embedded tokens: for tokens at
    /// least as wide as the width (shared with [`LanguageContext::kv`] in language policies).
    Embedded(Arc<PackedLinear>),
    /// Straight from the raw tokens: for tokens narrower than the width.
    FromTokens(TokenKv),
}

/// One block's key/value projection of the observation tokens computed from the tokens as the
/// encoder gives them, `X (We Wkv) + ((P + be) Wkv + bkv)` (as `Ditx::context_kv` does in
/// training): for tokens narrower than the width, fewer multiply-adds and weight bytes than
/// embedding them first and projecting the embedded tokens.
#[derive(Debug, Clone)]
pub(super) struct TokenKv {
    /// `We Wkv`: token_dim -> 2 width, no bias.
    pub(super) weight: PackedLinear,
    /// `(P + be) Wkv + bkv` for every context position, `[max_context_len, 2 width]`.
    pub(super) offset: Vec<f32>,
}

impl TokenKv {
    /// Keys and values `[rows, 2 width]` of `rows` raw tokens `[rows, token_dim]`, each batch
    /// row's `obs_len` tokens at context positions 0, 1, ...
    pub(super) fn forward(
        &self,
        tokens: &[f32],
        rows: usize,
        obs_len: usize,
        team: &Team,
    ) -> Vec<f32> {
        let mut kv = self.weight.forward_team(tokens, rows, team);
        let two_w = self.weight.d_out();
        for (r, row) in kv.chunks_exact_mut(two_w).enumerate() {
            let offset = &self.offset[(r % obs_len) * two_w..][..two_w];
            for (x, o) in row.iter_mut().zip(offset) {
                *x += o;
            }
        }
        kv
    }
}

/// What a language policy's instruction tokens go through: the adaptor to the width, then
/// every block's key/value projection of embedded tokens.
#[derive(Debug)]
pub(super) struct LanguageContext {
    /// `lang_adaptor` (instruction token embeddings -> width).
    pub(super) adaptor: HostMlp,
    /// Per block: the key/value projection (width -> 2 width), the very weights of the
    /// block's [`ObservationKv::Embedded`] where it has them.
    pub(super) kv: Vec<Arc<PackedLinear>>,
}

impl Block {
    /// Packs one of Burn's DiT-X blocks of `net`; where tokens are narrower than the width,
    /// the observation tokens' keys and values come from the raw tokens. Also returns the
    /// block's key/value projection of embedded tokens when `language` asks for it (the
    /// instruction tokens go through it), packed once: where the observation tokens go
    /// through it as well, both hold the same weights.
    pub(super) fn new(
        b: &DitxBlock,
        precision: WeightPrecision,
        net: &Ditx,
        language: bool,
    ) -> (Self, Option<Arc<PackedLinear>>) {
        let [token_dim, width] = net.vis_cond_obs_emb.weight.dims();
        let embedded_kv = || Arc::new(pack(&b.cross_attn.kv, precision));
        let (observation_kv, language_kv) = if token_dim < width {
            let max_len = net.vis_cond_pos_embed.dims()[1];
            let (fused, offset) = net.token_kv_weights(&b.cross_attn.kv, max_len);
            let [d, two_w] = fused.dims();
            let tokens = TokenKv {
                weight: PackedLinear::new(&host(&fused), d, two_w, None, precision),
                offset: host(&offset),
            };
            (
                ObservationKv::FromTokens(tokens),
                language.then(embedded_kv),
            )
        } else {
            let kv = embedded_kv();
            (
                ObservationKv::Embedded(Arc::clone(&kv)),
                language.then_some(kv),
            )
        };
        let block = Block {
            in_proj: pack(&b.self_attn.in_proj, precision),
            out_proj: pack(&b.self_attn.out_proj, precision),
            q: pack(&b.cross_attn.q, precision),
            q_norm: b.cross_attn.q_norm.as_ref().map(|n| Affine {
                gamma: param1(&n.gamma),
                beta: n.beta.as_ref().map(param1),
            }),
            observation_kv,
            k_norm: b.cross_attn.k_norm.as_ref().map(|n| Affine {
                gamma: param1(&n.gamma),
                beta: n.beta.as_ref().map(param1),
            }),
            through: b
                .cross_attn
                .k_norm
                .is_none()
                .then(|| through_weights(&b.cross_attn.kv, precision)),
            proj: pack(&b.cross_attn.proj, precision),
            mlp: HostMlp::new(&b.mlp, precision),
            adaln: pack(&b.adaln_modulation, precision),
        };
        (block, language_kv)
    }
}

/// Attention heads of `net`'s blocks.
pub(super) fn n_heads(net: &Ditx) -> usize {
    net.blocks.first().map_or(1, |b| b.self_attn.n_head)
}

/// `Wk^T` and `Wv` of a fused key/value projection `[width, 2 width]` (keys first).
pub(super) fn through_weights(
    kv: &Linear,
    precision: WeightPrecision,
) -> (PackedLinear, PackedLinear) {
    let [w, two_w] = kv.weight.dims();
    let weight = host(&kv.weight.val());
    let k_t: Vec<f32> = (0..two_w / 2)
        .flat_map(|j| (0..w).map(move |c| (j, c)))
        .map(|(j, c)| weight[c * two_w + j])
        .collect();
    let v: Vec<f32> = (0..w)
        .flat_map(|c| {
            weight[c * two_w + two_w / 2..(c + 1) * two_w]
                .iter()
                .copied()
        })
        .collect();
    let v_bias = kv
        .bias
        .as_ref()
        .map(|b| host(&b.val())[two_w / 2..].to_vec());
    (
        PackedLinear::new(&k_t, two_w / 2, w, None, precision),
        PackedLinear::new(&v, w, two_w / 2, v_bias, precision),
    )
}
