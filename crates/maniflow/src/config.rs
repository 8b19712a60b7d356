//! Typed configuration of a ManiFlow run: policy shapes, encoder, DiT-X, objective, data and
//! training. Defaults are the paper's (SPEC sections 1-5); named presets live in `configs/*.toml`
//! and are embedded in the binary. Unknown keys are rejected when the TOML is parsed, and
//! [`Config::validate`] names the offending key of any inconsistent value.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::features::{keys, FeatureSpec, Features};
pub use crate::flow::{DtMode, ObjectiveConfig, TimeSamplerKind};
pub use crate::nn::image_encoder::{ImageEncoderConfig, ImageTokens};
pub use crate::nn::unet::UnetConfig;

/// The whole configuration of a run; serialised into every checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Free-form name of the setup (e.g. `metaworld`).
    pub name: String,
    /// Observation / action shapes and the control loop.
    pub policy: PolicyConfig,
    /// Observation features by name (`[features.<name>]`, see [`crate::features`]); empty
    /// means a point cloud and a proprioception vector shaped by `policy.point_channels` and
    /// `policy.agent_pos_dim`.
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub features: BTreeMap<String, FeatureSpec>,
    /// Point-cloud + proprioception encoder.
    pub encoder: EncoderConfig,
    /// Image encoder (ResNet-18 with GroupNorm) and its augmentation, for rgb features.
    pub image_encoder: ImageEncoderConfig,
    /// DiT-X velocity network (`policy.network = "ditx"`).
    pub model: DitxConfig,
    /// DP3's conditional U-Net (`policy.network = "unet"`).
    pub unet: UnetConfig,
    /// Training objective: `kind` (one of [`ObjectiveConfig::KINDS`], default `maniflow`) and
    /// that kind's settings.
    pub objective: ObjectiveConfig,
    /// Demonstration data.
    pub data: DataConfig,
    /// Optimiser, schedule, EMA, logging and checkpoints.
    pub train: TrainConfig,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            name: "custom".into(),
            policy: PolicyConfig::default(),
            features: BTreeMap::new(),
            encoder: EncoderConfig::default(),
            image_encoder: ImageEncoderConfig::default(),
            model: DitxConfig::default(),
            unet: UnetConfig::default(),
            objective: ObjectiveConfig::default(),
            data: DataConfig::default(),
            train: TrainConfig::default(),
        }
    }
}

/// Shapes of what goes in and out of the policy (the Diffusion Policy glossary).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyConfig {
    /// Length of the predicted action chunk.
    pub horizon: usize,
    /// Number of past observations the policy sees.
    pub n_obs_steps: usize,
    /// Actions executed per chunk, starting at index `n_obs_steps - 1`; like the reference, the
    /// executed slice is cut at the end of the horizon (see [`PolicyConfig::executed_actions`]).
    pub n_action_steps: usize,
    /// Action dimension.
    pub action_dim: usize,
    /// Proprioception (`agent_pos`) dimension when the config has no `[features]` table
    /// (default 9); with the table, the low_dim feature's shape says it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub agent_pos_dim: Option<usize>,
    /// Channels per point, 3 (xyz) or 6 (xyz + rgb), when the config has no `[features]` table
    /// (default 3); with the table, the point_cloud feature's shape says it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub point_channels: Option<usize>,
    /// Default number of Euler steps at inference.
    pub num_inference_steps: usize,
    /// The network the objective trains: `ditx` (ManiFlow's DiT-X, `[model]`) or `unet`
    /// (DP3's conditional U-Net, `[unet]`).
    pub network: Network,
}

/// Which trunk a policy uses (`policy.network`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Network {
    /// DiT-X with cross-attention to the context tokens (the paper).
    #[default]
    Ditx,
    /// DP3's conditional 1-D U-Net with FiLM on the flattened context (the DP3 baseline).
    Unet,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        Self {
            horizon: 4,
            n_obs_steps: 2,
            n_action_steps: 3,
            action_dim: 4,
            agent_pos_dim: None,
            point_channels: None,
            num_inference_steps: 10,
            network: Network::Ditx,
        }
    }
}

impl PolicyConfig {
    /// Number of actions returned per chunk: `n_action_steps`, cut at the end of the horizon.
    pub fn executed_actions(&self) -> usize {
        self.n_action_steps.min(self.horizon + 1 - self.n_obs_steps)
    }
}

/// Normalisation applied in the final projection of the point encoder.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FinalNorm {
    /// Linear projection followed by LayerNorm (paper default).
    Layernorm,
    /// Plain linear projection.
    None,
}

/// DP3-style pointwise PointNet encoder with a proprioception MLP (SPEC section 4).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EncoderConfig {
    /// Point tokens per observation step; clouds with more points are reduced by FPS. With
    /// `pointwise = false`, the points pooled into the step's one token.
    pub context_points: usize,
    /// Width of each point feature.
    pub output_dim: usize,
    /// Hidden and output widths of the proprioception MLP (ReLU between layers).
    pub state_mlp: Vec<usize>,
    /// LayerNorm after each PointNet linear layer.
    pub use_layernorm: bool,
    /// Normalisation after the final projection.
    pub final_norm: FinalNorm,
    /// Probability of zeroing the proprioception of a training sample.
    pub proprio_mask_prob: f64,
    /// Lower corner of the workspace crop box (raw xyz); `None` disables cropping.
    pub crop_min: Option<[f32; 3]>,
    /// Upper corner of the workspace crop box (raw xyz).
    pub crop_max: Option<[f32; 3]>,
    /// Points of each step pooled into one extra, permutation-invariant token (0: none, the
    /// paper's setting): FPS keeps `max(context_points, global_points)` points, the first
    /// `context_points` of them are the point tokens (FPS is greedy, so they are exactly the
    /// FPS-`context_points` selection), and the max over all their PointNet features, with the
    /// proprioception feature, is appended as one token (DP3's global feature). Point tokens
    /// chosen by FPS change order and position from frame to frame; the pooled token does not
    /// (see docs/BENCHMARKS.md, MetaWorld diagnosis).
    pub global_points: usize,
    /// Every point is a token (ManiFlow, the default); `false` is DP3's encoder: the PointNet
    /// features of the step's `context_points` points are max-pooled, then projected, into one
    /// token per step.
    pub pointwise: bool,
}

impl Default for EncoderConfig {
    fn default() -> Self {
        Self {
            context_points: 64,
            output_dim: 128,
            state_mlp: vec![64, 64],
            use_layernorm: true,
            final_norm: FinalNorm::Layernorm,
            proprio_mask_prob: 0.0,
            crop_min: None,
            crop_max: None,
            global_points: 0,
            pointwise: true,
        }
    }
}

impl EncoderConfig {
    /// Context tokens per observation step: the point tokens, plus the pooled one if enabled
    /// (one pooled token alone when not `pointwise`).
    pub fn tokens_per_step(&self) -> usize {
        if !self.pointwise {
            return 1;
        }
        self.context_points + usize::from(self.global_points > 0)
    }

    /// Points FPS keeps per step: the point tokens, or more for the pooled token.
    pub fn fps_points(&self) -> usize {
        self.context_points.max(self.global_points)
    }

    /// Width of one context token: point feature + proprioception feature.
    pub fn token_dim(&self) -> usize {
        self.output_dim + self.state_mlp.last().copied().unwrap_or(0)
    }
}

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
    /// docs/BENCHMARKS.md, MetaWorld diagnosis).
    pub context_init: ContextInit,
    /// Also feed the pooled observation token of each step (`encoder.global_points`, or the
    /// one token of DP3's pooled encoder, `encoder.pointwise = false`) into the
    /// condition c of every block, FiLM-style as DP3 conditions its U-Net, instead of only as
    /// one context token among many (an option, see docs/BENCHMARKS.md, MetaWorld diagnosis).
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

/// Normaliser fitted on the replay buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NormalizerMode {
    /// Each channel's [min, max] to [-1, 1].
    Limits,
    /// Each channel to zero mean, unit variance.
    Gaussian,
}

/// How training batches draw from several datasets (`data.sampling`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DataSampling {
    /// Every training window equally likely: datasets in proportion to their size (the
    /// authors' multi-task loader).
    #[default]
    Proportional,
    /// Every dataset equally likely: a smaller dataset's windows are repeated, in order, up to
    /// the largest dataset's count in each epoch.
    Balanced,
}

impl DataSampling {
    fn is_default(&self) -> bool {
        *self == Self::default()
    }
}

/// Where the demonstrations are and how they are split.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DataConfig {
    /// Path of the zarr replay buffer (may be given on the CLI instead).
    pub path: Option<String>,
    /// Several datasets trained on together (one normaliser over all of them), instead of
    /// `path`; `--data A --data B` on the CLI.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub paths: Vec<String>,
    /// How batches draw from several datasets.
    #[serde(skip_serializing_if = "DataSampling::is_default")]
    pub sampling: DataSampling,
    /// Array under `data/` holding the point clouds (without a `[features]` table; with it,
    /// `features.<name>.key`).
    pub point_cloud_key: String,
    /// Array under `data/` holding the proprioception (without a `[features]` table).
    pub state_key: String,
    /// Array under `data/` holding the actions.
    pub action_key: String,
    /// Fraction of episodes held out for validation.
    pub val_ratio: f64,
    /// Cap on training episodes (`None`: all).
    pub max_train_episodes: Option<usize>,
    /// Normaliser mode.
    pub normalizer: NormalizerMode,
    /// Seed of the episode split.
    pub seed: u64,
}

impl Default for DataConfig {
    fn default() -> Self {
        Self {
            path: None,
            paths: Vec::new(),
            sampling: DataSampling::Proportional,
            point_cloud_key: keys::DATA_POINT_CLOUD.into(),
            state_key: keys::DATA_STATE.into(),
            action_key: keys::DATA_ACTION.into(),
            val_ratio: 0.02,
            max_train_episodes: None,
            normalizer: NormalizerMode::Limits,
            seed: 42,
        }
    }
}

/// Optimiser, schedule, EMA, validation and checkpointing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Batch size.
    pub batch_size: usize,
    /// Number of epochs.
    pub epochs: usize,
    /// Stop after this many optimiser steps (`None`: run all epochs).
    pub max_steps: Option<usize>,
    /// Peak learning rate.
    pub lr: f64,
    /// AdamW betas.
    pub betas: [f64; 2],
    /// AdamW epsilon.
    pub eps: f64,
    /// Weight decay of linear weights (none on biases, norms, embeddings).
    pub weight_decay: f64,
    /// Linear warm-up steps before the cosine decay.
    pub warmup_steps: usize,
    /// Keep an EMA of the weights (the teacher and the shipped policy).
    pub use_ema: bool,
    /// EMA warm-up inverse gamma.
    pub ema_inv_gamma: f64,
    /// EMA warm-up power.
    pub ema_power: f64,
    /// Upper bound of the EMA decay.
    pub ema_max_decay: f64,
    /// Clip the global gradient norm to this value (`None`: no clipping).
    pub grad_clip_norm: Option<f64>,
    /// Data-parallel shards of each batch on the CPU: the batch is split into this many parts,
    /// whose losses and gradients are computed at the same time on Rayon's workers (each on
    /// its own copy of the autodiff graph) and summed before AdamW. The loss is weighted by
    /// global counts, so it is the same function of the batch for every value; the random draws
    /// (noise, times, dropout masks) are per shard, so runs with different values are not
    /// bit-identical. 1 computes the whole batch on one graph, as before.
    pub shards: usize,
    /// Validation loss every this many epochs.
    pub val_every: usize,
    /// Checkpoint every this many epochs (the last epoch is always saved).
    pub checkpoint_every: usize,
    /// Keep the best k checkpoints by validation loss (plus the newest `keep_last`).
    pub keep_best: usize,
    /// Keep the newest k checkpoints (at least 1: the one `--resume` starts from), e.g. to
    /// evaluate every checkpoint of a run after training.
    pub keep_last: usize,
    /// Write a metrics line every this many steps.
    pub log_every: usize,
    /// Closed-loop evaluation of the EMA policy every this many epochs (0: never); needs
    /// `eval_env`.
    pub eval_every: usize,
    /// Environment for periodic evaluation, e.g. `sim:push`; several separated by commas
    /// (`"metaworld:button-press,metaworld:reach"`), scored by their mean success rate.
    pub eval_env: Option<String>,
    /// Episodes per periodic evaluation.
    pub eval_episodes: usize,
    /// Euler steps per policy call in periodic evaluation: one evaluation per entry, e.g.
    /// `[1, 10]` (a single integer is accepted too).
    #[serde(deserialize_with = "one_or_many")]
    pub eval_steps: Vec<usize>,
    /// Seed of the first periodic-evaluation episode (episode i uses `eval_seed + i`): fixed
    /// across evaluations and disjoint from the demonstration seeds (which start at 0).
    pub eval_seed: u64,
    /// Seed of the weights, data order and every training random draw.
    pub seed: u64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            batch_size: 384,
            epochs: 3010,
            max_steps: None,
            lr: 1e-4,
            betas: [0.9, 0.95],
            eps: 1e-8,
            weight_decay: 1e-3,
            warmup_steps: 500,
            use_ema: true,
            ema_inv_gamma: 1.0,
            ema_power: 0.75,
            ema_max_decay: 0.9999,
            grad_clip_norm: None,
            shards: 1,
            val_every: 50,
            checkpoint_every: 500,
            keep_best: 1,
            keep_last: 1,
            log_every: 1,
            eval_every: 0,
            eval_env: None,
            eval_episodes: 20,
            eval_steps: vec![1],
            eval_seed: 1_000_000,
            seed: 42,
        }
    }
}

/// Named presets shipped in `configs/` and embedded in the binary.
pub const PRESETS: &[(&str, &str)] = &[
    ("tiny", include_str!("../../../configs/tiny.toml")),
    ("small", include_str!("../../../configs/small.toml")),
    ("sim", include_str!("../../../configs/sim.toml")),
    ("sim_image", include_str!("../../../configs/sim_image.toml")),
    (
        "sim_language",
        include_str!("../../../configs/sim_language.toml"),
    ),
    ("metaworld", include_str!("../../../configs/metaworld.toml")),
    (
        "metaworld_cpu",
        include_str!("../../../configs/metaworld_cpu.toml"),
    ),
    (
        "metaworld_image_cpu",
        include_str!("../../../configs/metaworld_image_cpu.toml"),
    ),
    (
        "metaworld_cpu_multitask",
        include_str!("../../../configs/metaworld_cpu_multitask.toml"),
    ),
    ("adroit", include_str!("../../../configs/adroit.toml")),
    ("dexart", include_str!("../../../configs/dexart.toml")),
    ("robotwin1", include_str!("../../../configs/robotwin1.toml")),
    ("robotwin2", include_str!("../../../configs/robotwin2.toml")),
    (
        "dp3_metaworld",
        include_str!("../../../configs/dp3_metaworld.toml"),
    ),
    (
        "dp3_metaworld_cpu",
        include_str!("../../../configs/dp3_metaworld_cpu.toml"),
    ),
];

impl Config {
    /// Parses a TOML document and applies `key=value` overrides (value in TOML syntax; a bare word
    /// is taken as a string), then validates. `source_name` is used in error messages.
    pub fn from_toml_str(text: &str, source_name: &str, overrides: &[String]) -> Result<Self> {
        let mut value: toml::Table = toml::from_str(text).map_err(|e| Error::ConfigParse {
            source_name: source_name.to_string(),
            message: e.message().to_string() + &span_hint(text, e.span()),
        })?;
        default_objective_kind(&mut value);
        for expr in overrides {
            apply_override(&mut value, expr)?;
        }
        let config: Config = value
            .try_into()
            .map_err(|e: toml::de::Error| Error::ConfigParse {
                source_name: if overrides.is_empty() {
                    source_name.to_string()
                } else {
                    format!("{source_name} with --set {}", overrides.join(" --set "))
                },
                message: e.message().to_string(),
            })?;
        config.validate()?;
        Ok(config)
    }

    /// Loads a config from a TOML file path, or from a preset name (`tiny`, `metaworld`, ...).
    pub fn load(path_or_preset: &str, overrides: &[String]) -> Result<Self> {
        if let Some((_, text)) = PRESETS.iter().find(|(name, _)| *name == path_or_preset) {
            return Self::from_toml_str(text, &format!("preset `{path_or_preset}`"), overrides);
        }
        let text = std::fs::read_to_string(path_or_preset).map_err(|e| Error::ConfigParse {
            source_name: path_or_preset.to_string(),
            message: format!(
                "{e} (not a file, and not a preset; presets: {})",
                PRESETS
                    .iter()
                    .map(|(n, _)| *n)
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        })?;
        Self::from_toml_str(&text, path_or_preset, overrides)
    }

    /// The config as TOML text (what a checkpoint stores).
    pub fn to_toml_string(&self) -> String {
        toml::to_string_pretty(self).expect("config serialises to TOML")
    }

    /// Checks every value that serde cannot check, naming the key on failure.
    pub fn validate(&self) -> Result<()> {
        self.check_finite()?;
        self.check_sizes()?;
        let p = &self.policy;
        positive("policy.horizon", p.horizon)?;
        positive("policy.n_obs_steps", p.n_obs_steps)?;
        positive("policy.n_action_steps", p.n_action_steps)?;
        positive("policy.action_dim", p.action_dim)?;
        positive("policy.num_inference_steps", p.num_inference_steps)?;
        if p.n_obs_steps > p.horizon || p.n_action_steps > p.horizon {
            return Err(Error::config(
                "policy.n_action_steps",
                format!(
                    "n_obs_steps = {} and n_action_steps = {} must not exceed horizon = {}",
                    p.n_obs_steps, p.n_action_steps, p.horizon
                ),
            ));
        }
        if let Some(c) = p.point_channels.filter(|c| *c != 3 && *c != 6) {
            return Err(Error::config(
                "policy.point_channels",
                format!("must be 3 (xyz) or 6 (xyz+rgb), got {c}"),
            ));
        }
        if p.agent_pos_dim == Some(0) {
            return Err(Error::config("policy.agent_pos_dim", "must be at least 1"));
        }
        if !self.features.is_empty() {
            let twice = |key: &str| {
                Error::config(
                    key,
                    "the [features] table declares the observation; remove this key (or the \
                     table)",
                )
            };
            if p.point_channels.is_some() {
                return Err(twice("policy.point_channels"));
            }
            if p.agent_pos_dim.is_some() {
                return Err(twice("policy.agent_pos_dim"));
            }
            let d = DataConfig::default();
            if self.data.point_cloud_key != d.point_cloud_key {
                return Err(twice("data.point_cloud_key"));
            }
            if self.data.state_key != d.state_key {
                return Err(twice("data.state_key"));
            }
        }
        let features = Features::from_config(self);
        features.validate()?;
        match (features.language(), self.model.lang_feature_dim) {
            (Some(f), Some(d)) if d != f.channels() => {
                return Err(Error::config(
                    "model.lang_feature_dim",
                    format!(
                        "is {d} but language feature `{}` is {} wide; leave it out (the \
                         feature sets it)",
                        f.name,
                        f.channels()
                    ),
                ))
            }
            (None, Some(_)) => {
                return Err(Error::config(
                    "model.lang_feature_dim",
                    "language tokens come from a language feature; declare one \
                     ([features.instruction] kind = \"language\", shape = [tokens, width], \
                     encoder = ...) instead",
                ))
            }
            _ => {}
        }
        if features.is_image_policy() {
            if self.model.global_cond {
                return Err(Error::config(
                    "model.global_cond",
                    "feeds the pooled point-cloud token into c; an image policy has none",
                ));
            }
            let ie = &self.image_encoder;
            if !(ie.crop_ratio > 0.0 && ie.crop_ratio <= 1.0) {
                return Err(Error::config(
                    "image_encoder.crop_ratio",
                    "must be in (0, 1]",
                ));
            }
            for (key, v, max) in [
                ("image_encoder.rotation_degrees", ie.rotation_degrees, 180.0),
                ("image_encoder.brightness", ie.brightness, 1.0),
                ("image_encoder.contrast", ie.contrast, 1.0),
                ("image_encoder.saturation", ie.saturation, 1.0),
                ("image_encoder.hue", ie.hue, 0.5),
            ] {
                if !(v.is_finite() && (0.0..=max).contains(&v)) {
                    return Err(Error::config(
                        key,
                        format!("must be in [0, {max}], got {v}"),
                    ));
                }
            }
        }
        let e = &self.encoder;
        positive("encoder.context_points", e.context_points)?;
        positive("encoder.output_dim", e.output_dim)?;
        if e.state_mlp.is_empty() || e.state_mlp.contains(&0) {
            return Err(Error::config(
                "encoder.state_mlp",
                "must be a non-empty list of positive widths",
            ));
        }
        unit_interval("encoder.proprio_mask_prob", e.proprio_mask_prob, true)?;
        match (e.crop_min, e.crop_max) {
            (Some(lo), Some(hi)) => {
                if (0..3).any(|i| lo[i] >= hi[i]) {
                    return Err(Error::config(
                        "encoder.crop_min",
                        format!("each of {lo:?} must be below crop_max {hi:?}"),
                    ));
                }
            }
            (None, None) => {}
            _ => {
                return Err(Error::config(
                    "encoder.crop_max",
                    "crop_min and crop_max must be given together",
                ))
            }
        }
        if !e.pointwise && e.global_points > 0 {
            return Err(Error::config(
                "encoder.global_points",
                "must be 0 with encoder.pointwise = false (that encoder is already one pooled \
                 token per step)",
            ));
        }
        if p.network == Network::Unet {
            self.check_unet()?;
        }
        let m = &self.model;
        positive("model.n_layer", m.n_layer)?;
        positive("model.n_head", m.n_head)?;
        positive("model.n_emb", m.n_emb)?;
        if !m.n_emb.is_multiple_of(m.n_head) {
            return Err(Error::config(
                "model.n_head",
                format!(
                    "n_emb = {} must be divisible by n_head = {}",
                    m.n_emb, m.n_head
                ),
            ));
        }
        if m.time_embed_dim < 4 || !m.time_embed_dim.is_multiple_of(2) {
            return Err(Error::config(
                "model.time_embed_dim",
                "must be an even number >= 4",
            ));
        }
        if not_positive(m.mlp_ratio) {
            return Err(Error::config("model.mlp_ratio", "must be positive"));
        }
        unit_interval("model.p_drop_attn", m.p_drop_attn, false)?;
        if m.block == BlockKind::Dit && !m.global_cond {
            return Err(Error::config(
                "model.block",
                "\"dit\" has no cross-attention, so the observation reaches it only through the \
                 condition c: set model.global_cond = true (with encoder.global_points, or \
                 encoder.pointwise = false)",
            ));
        }
        if m.block == BlockKind::Dit {
            if let Some(f) = Features::from_config(self).language() {
                return Err(Error::config(
                    "model.block",
                    format!(
                        "\"dit\" has no cross-attention for the language tokens of features.{}; \
                         use \"ditx\" or \"mdt\"",
                        f.name
                    ),
                ));
            }
        }
        if m.global_cond && e.pointwise && e.global_points == 0 {
            return Err(Error::config(
                "model.global_cond",
                "needs a pooled token: set encoder.global_points (e.g. 512), or use DP3's pooled \
                 encoder (encoder.pointwise = false)",
            ));
        }
        let d = &self.data;
        if d.path.is_some() && !d.paths.is_empty() {
            return Err(Error::config(
                "data.paths",
                "set either data.path (one dataset) or data.paths (several), not both",
            ));
        }
        if !(0.0..1.0).contains(&d.val_ratio) {
            return Err(Error::config(
                "data.val_ratio",
                format!("must be in [0, 1), got {}", d.val_ratio),
            ));
        }
        let t = &self.train;
        positive("train.batch_size", t.batch_size)?;
        positive("train.epochs", t.epochs)?;
        if not_positive(t.lr) {
            return Err(Error::config("train.lr", "must be positive"));
        }
        for (i, b) in t.betas.iter().enumerate() {
            if !(0.0..1.0).contains(b) {
                return Err(Error::config(
                    format!("train.betas[{i}]"),
                    "must be in [0, 1)",
                ));
            }
        }
        if not_positive(t.eps) {
            return Err(Error::config("train.eps", "must be positive"));
        }
        if t.weight_decay < 0.0 {
            return Err(Error::config("train.weight_decay", "must be >= 0"));
        }
        if !(0.0..1.0).contains(&t.ema_max_decay) {
            return Err(Error::config("train.ema_max_decay", "must be in [0, 1)"));
        }
        if not_positive(t.ema_inv_gamma) {
            return Err(Error::config("train.ema_inv_gamma", "must be positive"));
        }
        if let Some(c) = t.grad_clip_norm {
            if not_positive(c) {
                return Err(Error::config("train.grad_clip_norm", "must be positive"));
            }
        }
        positive("train.shards", t.shards)?;
        if t.shards > t.batch_size {
            return Err(Error::config(
                "train.shards",
                format!(
                    "must be at most train.batch_size ({}): each shard needs a sample",
                    t.batch_size
                ),
            ));
        }
        positive("train.val_every", t.val_every)?;
        positive("train.checkpoint_every", t.checkpoint_every)?;
        positive("train.keep_last", t.keep_last)?;
        positive("train.log_every", t.log_every)?;
        positive("train.eval_episodes", t.eval_episodes)?;
        if t.eval_steps.is_empty() {
            return Err(Error::config(
                "train.eval_steps",
                "needs at least one step count, e.g. [1, 10]",
            ));
        }
        let objective = self.objective.build();
        for &n in &t.eval_steps {
            positive("train.eval_steps", n)?;
            objective
                .check_steps(n)
                .map_err(|r| Error::config("train.eval_steps", r))?;
        }
        objective
            .check_steps(p.num_inference_steps)
            .map_err(|r| Error::config("policy.num_inference_steps", r))?;
        if t.eval_every > 0 && t.eval_env.is_none() {
            return Err(Error::config(
                "train.eval_env",
                "train.eval_every > 0 needs an environment, e.g. \"sim:push\"",
            ));
        }
        Ok(())
    }
}

impl Config {
    /// The U-Net trunk's constraints: its own settings, a global feature of bounded size, no
    /// language tokens, and an objective that does not feed a step input it lacks.
    fn check_unet(&self) -> Result<()> {
        self.unet.validate(self.policy.horizon)?;
        let (len, width) = self.context_layout();
        let global = len * width;
        if global > 1 << 16 {
            return Err(Error::config(
                "policy.network",
                format!(
                    "the U-Net flattens the {len} context tokens of width {width} into one \
                     global feature of {global} values (limit 65536); use a pooled encoder \
                     (encoder.pointwise = false, as DP3)"
                ),
            ));
        }
        if let Some(f) = Features::from_config(self).language() {
            return Err(Error::config(
                format!("features.{}.kind", f.name),
                "language tokens need DiT-X (policy.network = \"ditx\")",
            ));
        }
        let objective = self.objective.build();
        if objective.reads_step_input() {
            return Err(Error::config(
                "objective.kind",
                format!(
                    "`{}` feeds the network a step size, which the U-Net has no input for; \
                     with policy.network = \"unet\" use ddim, flow, consistency_fm or \
                     regression",
                    objective.kind()
                ),
            ));
        }
        Ok(())
    }

    /// `(context tokens, token width)` the encoder parts give DiT-X: the point-cloud encoder's
    /// `n_obs_steps * tokens_per_step` tokens of `token_dim`, or the image encoder's layout.
    pub fn context_layout(&self) -> (usize, usize) {
        let f = Features::from_config(self);
        let n_obs = self.policy.n_obs_steps;
        let cams: Vec<_> = f.cameras().collect();
        match cams.first() {
            Some(c) => self.image_encoder.layout(
                cams.len(),
                [c.shape[0], c.shape[1]],
                n_obs,
                f.low_dim().map_or(0, |l| l.channels()),
            ),
            None => (
                self.encoder.tokens_per_step() * n_obs,
                self.encoder.token_dim(),
            ),
        }
    }

    /// Every float of the config is finite (NaN and infinities are named by key, never blamed
    /// on another key later).
    fn check_finite(&self) -> Result<()> {
        let (e, m, t, d) = (&self.encoder, &self.model, &self.train, &self.data);
        let mut floats: Vec<(String, f64)> = vec![
            ("encoder.proprio_mask_prob".into(), e.proprio_mask_prob),
            ("model.mlp_ratio".into(), m.mlp_ratio),
            ("model.p_drop_attn".into(), m.p_drop_attn),
            ("data.val_ratio".into(), d.val_ratio),
            ("train.lr".into(), t.lr),
            ("train.betas[0]".into(), t.betas[0]),
            ("train.betas[1]".into(), t.betas[1]),
            ("train.eps".into(), t.eps),
            ("train.weight_decay".into(), t.weight_decay),
            ("train.ema_inv_gamma".into(), t.ema_inv_gamma),
            ("train.ema_power".into(), t.ema_power),
            ("train.ema_max_decay".into(), t.ema_max_decay),
        ];
        if let Some(c) = t.grad_clip_norm {
            floats.push(("train.grad_clip_norm".into(), c));
        }
        for (name, corner) in [
            ("encoder.crop_min", e.crop_min),
            ("encoder.crop_max", e.crop_max),
        ] {
            for (i, v) in corner.iter().flatten().enumerate() {
                floats.push((format!("{name}[{i}]"), *v as f64));
            }
        }
        for (key, v) in floats {
            if !v.is_finite() {
                return Err(Error::config(
                    key,
                    format!("must be a finite number, got {v}"),
                ));
            }
        }
        if t.ema_power <= 0.0 {
            return Err(Error::config("train.ema_power", "must be positive"));
        }
        self.objective.validate()
    }

    /// Sizes are bounded before anything is allocated, with the limit named.
    fn check_sizes(&self) -> Result<()> {
        let (p, e, m) = (&self.policy, &self.encoder, &self.model);
        let bounded = |key: &str, v: usize, max: usize| -> Result<()> {
            if v > max {
                Err(Error::config(
                    key,
                    format!("{v} exceeds the limit of {max}"),
                ))
            } else {
                Ok(())
            }
        };
        bounded("policy.horizon", p.horizon, 4096)?;
        bounded("policy.n_obs_steps", p.n_obs_steps, 64)?;
        bounded("policy.action_dim", p.action_dim, 4096)?;
        bounded("policy.agent_pos_dim", p.agent_pos_dim.unwrap_or(0), 4096)?;
        bounded("policy.num_inference_steps", p.num_inference_steps, 10_000)?;
        bounded("encoder.context_points", e.context_points, 65_536)?;
        bounded("encoder.global_points", e.global_points, 65_536)?;
        bounded("encoder.output_dim", e.output_dim, 8192)?;
        for &w in &e.state_mlp {
            bounded("encoder.state_mlp", w, 8192)?;
        }
        bounded("model.n_layer", m.n_layer, 256)?;
        bounded("model.n_emb", m.n_emb, 16_384)?;
        bounded("model.n_head", m.n_head, 1024)?;
        bounded("model.time_embed_dim", m.time_embed_dim, 8192)?;
        if let Some(l) = m.lang_feature_dim {
            bounded("model.lang_feature_dim", l, 16_384)?;
        }
        let hidden = m.n_emb as f64 * m.mlp_ratio;
        if m.mlp_ratio.is_finite() && !(1.0..=262_144.0).contains(&hidden) {
            return Err(Error::config(
                "model.mlp_ratio",
                format!(
                    "gives an MLP width of {hidden} (n_emb {} x {}); it must be in [1, 262144]",
                    m.n_emb, m.mlp_ratio
                ),
            ));
        }
        bounded("train.batch_size", self.train.batch_size, 1 << 20)?;
        Ok(())
    }
}

/// Accepts `n` or `[n, m, ...]` for a list of counts.
fn one_or_many<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> std::result::Result<Vec<usize>, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum OneOrMany {
        One(usize),
        Many(Vec<usize>),
    }
    Ok(match OneOrMany::deserialize(d)? {
        OneOrMany::One(n) => vec![n],
        OneOrMany::Many(v) => v,
    })
}

/// True for zero, negative, NaN and infinite values.
pub(crate) fn not_positive(x: f64) -> bool {
    !(x.is_finite() && x > 0.0)
}

/// `key` must be a finite number.
pub(crate) fn finite(key: &str, v: f64) -> Result<()> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(Error::config(
            key,
            format!("must be a finite number, got {v}"),
        ))
    }
}

/// `key` must be at least 1.
pub(crate) fn positive(key: &str, v: usize) -> Result<()> {
    if v == 0 {
        Err(Error::config(key, "must be at least 1"))
    } else {
        Ok(())
    }
}

/// `key` must lie in [0, 1] (or [0, 1)).
pub(crate) fn unit_interval(key: &str, v: f64, inclusive_one: bool) -> Result<()> {
    let ok = v >= 0.0 && if inclusive_one { v <= 1.0 } else { v < 1.0 };
    if ok {
        Ok(())
    } else {
        Err(Error::config(
            key,
            format!(
                "must be in [0, 1{}, got {v}",
                if inclusive_one { "]" } else { ")" }
            ),
        ))
    }
}

fn span_hint(text: &str, span: Option<std::ops::Range<usize>>) -> String {
    match span {
        Some(r) => {
            let line = text[..r.start.min(text.len())].matches('\n').count() + 1;
            format!(" (line {line})")
        }
        None => String::new(),
    }
}

/// A config without `objective.kind` means the ManiFlow objective (configs written before the
/// objective registry have no `kind`).
fn default_objective_kind(table: &mut toml::Table) {
    let objective = table
        .entry("objective")
        .or_insert_with(|| toml::Value::Table(toml::Table::new()));
    if let Some(o) = objective.as_table_mut() {
        o.entry("kind")
            .or_insert_with(|| toml::Value::String("maniflow".into()));
    }
}

/// Applies one `a.b.c=value` override to a parsed TOML table. The key must already exist in the
/// table or be a known config key (checked later by deserialisation, which rejects unknown keys).
fn apply_override(table: &mut toml::Table, expr: &str) -> Result<()> {
    let bad = |message: String| Error::ConfigParse {
        source_name: format!("--set {expr}"),
        message,
    };
    let (key, raw) = expr
        .split_once('=')
        .ok_or_else(|| bad("expected key=value".into()))?;
    let key = key.trim();
    let raw = raw.trim();
    let parts: Vec<&str> = key.split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        return Err(bad(format!("malformed key `{key}`")));
    }
    let value: toml::Value = match toml::from_str::<toml::Table>(&format!("v = {raw}")) {
        Ok(mut t) => t.remove("v").expect("parsed key"),
        Err(_) => toml::Value::String(raw.to_string()),
    };
    if parts == ["objective", "kind"] {
        // A different kind starts its table from that kind's defaults: the old kind's settings
        // mean nothing to it (and would be rejected as unknown keys).
        let current = table.get("objective").and_then(|o| o.get("kind")).cloned();
        if current.as_ref() != Some(&value) {
            table.insert("objective".into(), toml::Value::Table(toml::Table::new()));
        }
    }
    let mut cur = table;
    for part in &parts[..parts.len() - 1] {
        let entry = cur
            .entry(part.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        cur = entry
            .as_table_mut()
            .ok_or_else(|| bad(format!("`{part}` is not a section")))?;
    }
    cur.insert(parts[parts.len() - 1].to_string(), value);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_parse_and_validate() {
        for (name, _) in PRESETS {
            let c = Config::load(name, &[]).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(&c.name, name);
        }
    }

    #[test]
    fn paper_defaults() {
        let c = Config::default();
        assert_eq!(
            (c.model.n_layer, c.model.n_head, c.model.n_emb),
            (12, 8, 768)
        );
        assert_eq!(c.train.betas, [0.9, 0.95]);
        assert_eq!(c.encoder.token_dim(), 192);
    }

    #[test]
    fn dit_block_needs_global_cond_and_no_language() {
        let e = Config::load(
            "metaworld_cpu",
            &[
                "model.block=\"dit\"".into(),
                "model.global_cond=false".into(),
            ],
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("model.block") && e.contains("global_cond"),
            "{e}"
        );
        let ok = Config::load("metaworld_cpu", &["model.block=\"dit\"".into()]).unwrap();
        assert_eq!(ok.model.block, BlockKind::Dit);
        assert!(Config::load("metaworld_cpu", &["model.block=\"mdt\"".into()]).is_ok());
        let e = Config::load("sim_language", &["model.block=\"dit\"".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("model.block"), "{e}");
        let e = Config::load("tiny", &["model.block=\"unet\"".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("block"), "{e}");
    }

    #[test]
    fn global_cond_needs_a_pooled_token() {
        let load = |sets: &[&str]| {
            let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
            Config::load("metaworld_cpu", &sets)
        };
        let e = load(&["encoder.global_points=0"]).unwrap_err().to_string();
        assert!(e.contains("model.global_cond"), "{e}");
        // DP3's pooled encoder is one pooled token per step: global_cond takes it.
        let c = load(&[
            "encoder.global_points=0",
            "encoder.pointwise=false",
            "encoder.context_points=512",
        ])
        .unwrap();
        assert_eq!(c.encoder.tokens_per_step(), 1);
        let e = load(&["encoder.pointwise=false"]).unwrap_err().to_string();
        assert!(e.contains("encoder.global_points"), "{e}");
    }

    #[test]
    fn unknown_key_is_rejected_with_its_name() {
        let err = Config::from_toml_str("[model]\nn_layers = 3\n", "x.toml", &[]).unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("n_layers"), "{msg}");
        assert!(msg.contains("x.toml"), "{msg}");
    }

    #[test]
    fn override_sets_value_and_bad_value_names_key() {
        let c =
            Config::from_toml_str("", "x", &["model.n_layer=3".into(), "name=abc".into()]).unwrap();
        assert_eq!(c.model.n_layer, 3);
        assert_eq!(c.name, "abc");
        let err = Config::from_toml_str("", "x", &["model.n_head=5".into()]).unwrap_err();
        assert!(err.to_string().contains("model.n_head"), "{err}");
        let err = Config::from_toml_str("", "x", &["train.lr=-1".into()]).unwrap_err();
        assert!(err.to_string().contains("train.lr"), "{err}");
        let err = Config::from_toml_str("", "x", &["train.nope=1".into()]).unwrap_err();
        assert!(err.to_string().contains("nope"), "{err}");
    }

    /// Issue 10, class 7 and the size aborts of class 3: each bad float or size is refused with
    /// its own key, before anything is allocated.
    #[test]
    fn non_finite_floats_and_huge_sizes_name_their_key() {
        for (set, key) in [
            ("objective.beta_alpha=inf", "objective.beta_alpha"),
            ("train.weight_decay=inf", "train.weight_decay"),
            ("objective.mode_s=nan", "objective.mode_s"),
            ("train.ema_power=nan", "train.ema_power"),
            ("encoder.crop_min=[nan, 0.0, 0.0]", "encoder.crop_min[0]"),
            ("model.mlp_ratio=inf", "model.mlp_ratio"),
            ("model.mlp_ratio=1e-9", "model.mlp_ratio"),
            ("model.n_emb=1099511627776", "model.n_emb"),
            (
                "encoder.context_points=1000000000",
                "encoder.context_points",
            ),
        ] {
            let msg = Config::load("tiny", &[set.to_string()])
                .unwrap_err()
                .to_string();
            assert!(msg.contains(key), "{set}: {msg}");
            assert!(
                !msg.contains("train.lr"),
                "{set} must not be blamed on train.lr: {msg}"
            );
        }
        let cfg = Config::load("tiny", &["train.eval_steps=[1, 10]".into()]).unwrap();
        assert_eq!(cfg.train.eval_steps, vec![1, 10]);
        let cfg = Config::load("tiny", &["train.eval_steps=4".into()]).unwrap();
        assert_eq!(cfg.train.eval_steps, vec![4]);
        assert!(Config::load("tiny", &["train.eval_steps=[]".into()]).is_err());
    }

    /// Issue 7: `[objective]` picks an objective by `kind`; each kind's table rejects the other
    /// kinds' keys; a table without `kind` is ManiFlow (older configs and checkpoints); switching
    /// the kind on the command line starts from that kind's defaults.
    #[test]
    fn objective_tables_follow_their_kind() {
        let old = Config::from_toml_str(
            "[objective]\nflow_batch_ratio = 0.5\nconsistency_batch_ratio = 0.5\n",
            "old.toml",
            &[],
        )
        .unwrap();
        assert_eq!(old.objective.kind(), "maniflow");
        assert_eq!(old.objective.maniflow().unwrap().flow_batch_ratio, 0.5);
        let err = Config::from_toml_str(
            "[objective]\nkind = \"regression\"\nflow_batch_ratio = 0.5\n",
            "r.toml",
            &[],
        )
        .unwrap_err()
        .to_string();
        assert!(
            err.contains("flow_batch_ratio") && err.contains("r.toml"),
            "{err}"
        );
        let err = Config::from_toml_str("[objective]\nkind = \"nope\"\n", "k.toml", &[])
            .unwrap_err()
            .to_string();
        assert!(err.contains("nope") && err.contains("maniflow"), "{err}");
        let reg = Config::load("sim", &["objective.kind=\"regression\"".into()]).unwrap();
        assert_eq!(
            reg.objective,
            ObjectiveConfig::Regression(Default::default())
        );
        let same = Config::load("sim", &["objective.kind=\"maniflow\"".into()]).unwrap();
        assert_eq!(same, Config::load("sim", &[]).unwrap());
        let back = Config::from_toml_str(&reg.to_toml_string(), "rt", &[]).unwrap();
        assert_eq!(back, reg);
    }

    /// Issue 9: a step count the objective cannot sample with is refused at load, naming the key.
    #[test]
    fn step_counts_are_checked_against_the_objective() {
        let shortcut = "objective.kind=\"shortcut\"".to_string();
        let e = Config::load("sim", std::slice::from_ref(&shortcut))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("policy.num_inference_steps") && e.contains("power of two"),
            "{e}"
        );
        let ok = [shortcut.clone(), "policy.num_inference_steps=8".into()];
        assert!(Config::load("sim", &ok).is_ok());
        let bad_eval = [
            shortcut,
            "policy.num_inference_steps=8".into(),
            "train.eval_steps=[1, 10]".into(),
        ];
        let e = Config::load("sim", &bad_eval).unwrap_err().to_string();
        assert!(e.contains("train.eval_steps") && e.contains("10"), "{e}");
        let ddim = [
            "objective.kind=\"ddim\"".into(),
            "policy.num_inference_steps=200".into(),
        ];
        let e = Config::load("sim", &ddim).unwrap_err().to_string();
        assert!(
            e.contains("policy.num_inference_steps") && e.contains("200"),
            "{e}"
        );
    }

    #[test]
    fn toml_round_trip() {
        let c = Config::load("tiny", &[]).unwrap();
        let back = Config::from_toml_str(&c.to_toml_string(), "rt", &[]).unwrap();
        assert_eq!(c, back);
    }
}
