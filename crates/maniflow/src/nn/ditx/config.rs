//! DiT-X's settings (`[model]`) and their checks.

use serde::{Deserialize, Serialize};

use crate::checks::{all_finite, bounded, positive, positive_f64, unit_interval};
use crate::error::{Error, Result};

/// DiT-X velocity network (SPEC section 3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DitxConfig {
    /// Number of DiT-X blocks.
    pub n_layer: usize,
    /// Attention heads.
    pub n_head: usize,
    /// Token width.
    pub n_emb: usize,
    /// MLP hidden width as a multiple of `n_emb`.
    pub mlp_ratio: f64,
    /// Width of the sinusoidal embedding of t and of dt.
    pub time_embed_dim: usize,
    /// Attention-weight dropout in self-attention during training.
    pub p_drop_attn: f64,
    /// Bias on the cross-attention q / kv projections.
    pub qkv_bias: bool,
    /// Per-head LayerNorm of cross-attention queries and keys.
    pub qk_norm: bool,
    /// Adaptive LayerNorm of the context tokens, modulated by the time condition.
    pub pre_norm_modality: bool,
    /// Width of language token features appended to the context (`None`: no language).
    pub lang_feature_dim: Option<usize>,
    /// Initialisation of the observation-token embedding `vis_cond_obs_emb`: `normal` is the
    /// reference's N(0, 0.02); `xavier` starts with unit-scale context tokens, so that the
    /// cross-attention can tell tokens apart from the first step (an option, see
    /// docs/notes/metaworld.md, MetaWorld diagnosis).
    pub context_init: ContextInit,
    /// Also feed the pooled observation token of each step (`encoder.global_points`, or the
    /// one token of DP3's pooled encoder, `encoder.pointwise = false`) into the
    /// condition c of every block, FiLM-style as DP3 conditions its U-Net, instead of only as
    /// one context token among many (an option, see docs/notes/metaworld.md, MetaWorld
    /// diagnosis).
    pub global_cond: bool,
    /// Which transformer block (the paper's ablation "DiT-X vs DiT vs MDT"): `ditx` (the
    /// paper's: AdaLN-Zero modulates self-attention, cross-attention and MLP), `mdt` (plain
    /// pre-LayerNorm cross-attention without modulation, as MDT) or `dit` (self-attention and
    /// MLP only; the observation reaches the network through c alone, so it needs
    /// `model.global_cond`). The variants keep DiT-X's parameter layout (unused weights get no
    /// gradient) and act on Burn's ops, not the inference engine.
    pub block: BlockKind,
}

/// The transformer block of DiT-X and its ablations (`model.block`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum BlockKind {
    /// Modulated self-attention, modulated cross-attention, modulated MLP (the paper's DiT-X).
    #[default]
    Ditx,
    /// Modulated self-attention, plain cross-attention `x + CA(LN(x))`, modulated MLP (MDT).
    Mdt,
    /// Modulated self-attention and MLP, no cross-attention (DiT).
    Dit,
}

/// Initialisation of the observation-token embedding (`model.context_init`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum ContextInit {
    /// N(0, 0.02) weights, zero bias (the reference).
    #[default]
    Normal,
    /// Xavier-uniform weights, zero bias.
    Xavier,
}

impl Default for DitxConfig {
    fn default() -> Self {
        Self {
            n_layer: 12,
            n_head: 8,
            n_emb: 768,
            mlp_ratio: 4.0,
            time_embed_dim: 128,
            p_drop_attn: 0.1,
            qkv_bias: false,
            qk_norm: false,
            pre_norm_modality: false,
            lang_feature_dim: None,
            context_init: ContextInit::Normal,
            global_cond: false,
            block: BlockKind::Ditx,
        }
    }
}

impl DitxConfig {
    /// Checks the `[model]` section on its own, naming the `model.<key>` at fault (what depends
    /// on other sections, such as `global_cond` needing a pooled token, is checked by
    /// `Config::validate`).
    pub fn validate(&self) -> Result<()> {
        all_finite([
            ("model.mlp_ratio", self.mlp_ratio),
            ("model.p_drop_attn", self.p_drop_attn),
        ])?;
        bounded("model.n_layer", self.n_layer, 256)?;
        bounded("model.n_emb", self.n_emb, 16_384)?;
        bounded("model.n_head", self.n_head, 1024)?;
        bounded("model.time_embed_dim", self.time_embed_dim, 8192)?;
        if let Some(l) = self.lang_feature_dim {
            bounded("model.lang_feature_dim", l, 16_384)?;
        }
        let hidden = self.n_emb as f64 * self.mlp_ratio;
        if !(1.0..=262_144.0).contains(&hidden) {
            return Err(Error::config(
                "model.mlp_ratio",
                format!(
                    "gives an MLP width of {hidden} (n_emb {} x {}); it must be in [1, 262144]",
                    self.n_emb, self.mlp_ratio
                ),
            ));
        }
        positive("model.n_layer", self.n_layer)?;
        positive("model.n_head", self.n_head)?;
        positive("model.n_emb", self.n_emb)?;
        if !self.n_emb.is_multiple_of(self.n_head) {
            return Err(Error::config(
                "model.n_head",
                format!(
                    "n_emb = {} must be divisible by n_head = {}",
                    self.n_emb, self.n_head
                ),
            ));
        }
        if self.time_embed_dim < 4 || !self.time_embed_dim.is_multiple_of(2) {
            return Err(Error::config(
                "model.time_embed_dim",
                "must be an even number >= 4",
            ));
        }
        positive_f64("model.mlp_ratio", self.mlp_ratio)?;
        unit_interval("model.p_drop_attn", self.p_drop_attn, false)?;
        if self.block == BlockKind::Dit && !self.global_cond {
            return Err(Error::config(
                "model.block",
                "\"dit\" has no cross-attention, so the observation reaches it only through the \
                 condition c: set model.global_cond = true (with encoder.global_points, or \
                 encoder.pointwise = false)",
            ));
        }
        Ok(())
    }
}
