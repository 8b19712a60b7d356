//! Typed configuration of a ManiFlow run: policy shapes, encoder, DiT-X, objective, data and
//! training. Defaults are the paper's (SPEC sections 1-5); named presets live in `configs/*.toml`
//! and are embedded in the binary. Unknown keys are rejected when the TOML is parsed, and
//! [`Config::validate`] names the offending key of any inconsistent value.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::checks::{bounded, positive};
use crate::encoders::{ContextLayout, PartSettings};
use crate::error::{Error, Result};
use crate::features::{FeatureSettings, FeatureSpec, Features, PointSettings};

// Each section's type lives beside the code it configures; they are named here too, as the
// parts of [`Config`].
pub use crate::data::config::{DataConfig, DataSampling};
pub use crate::data::normalizer::NormalizerMode;
pub use crate::flow::{DtMode, ObjectiveConfig, TimeSamplerKind};
pub use crate::nn::ditx::{BlockKind, ContextInit, DitxConfig};
pub use crate::nn::image_encoder::{ImageEncoderConfig, ImageTokens};
pub use crate::nn::pointnet::{EncoderConfig, FinalNorm};
pub use crate::nn::unet::UnetConfig;
pub use crate::train::config::TrainConfig;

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

    /// Checks the `[policy]` section, naming the `policy.<key>` at fault.
    pub fn validate(&self) -> Result<()> {
        bounded("policy.horizon", self.horizon, 4096)?;
        bounded("policy.n_obs_steps", self.n_obs_steps, 64)?;
        bounded("policy.action_dim", self.action_dim, 4096)?;
        bounded(
            "policy.agent_pos_dim",
            self.agent_pos_dim.unwrap_or(0),
            4096,
        )?;
        bounded(
            "policy.num_inference_steps",
            self.num_inference_steps,
            10_000,
        )?;
        positive("policy.horizon", self.horizon)?;
        positive("policy.n_obs_steps", self.n_obs_steps)?;
        positive("policy.n_action_steps", self.n_action_steps)?;
        positive("policy.action_dim", self.action_dim)?;
        positive("policy.num_inference_steps", self.num_inference_steps)?;
        if self.n_obs_steps > self.horizon || self.n_action_steps > self.horizon {
            return Err(Error::config(
                "policy.n_action_steps",
                format!(
                    "n_obs_steps = {} and n_action_steps = {} must not exceed horizon = {}",
                    self.n_obs_steps, self.n_action_steps, self.horizon
                ),
            ));
        }
        if let Some(c) = self.point_channels.filter(|c| *c != 3 && *c != 6) {
            return Err(Error::config(
                "policy.point_channels",
                format!("must be 3 (xyz) or 6 (xyz+rgb), got {c}"),
            ));
        }
        if self.agent_pos_dim == Some(0) {
            return Err(Error::config("policy.agent_pos_dim", "must be at least 1"));
        }
        Ok(())
    }
}

/// Named presets shipped in `configs/` and embedded in the binary.
pub const PRESETS: &[(&str, &str)] = &[
    ("tiny", include_str!("../../../configs/tiny.toml")),
    ("small", include_str!("../../../configs/small.toml")),
    ("sim", include_str!("../../../configs/sim.toml")),
    ("sim_image", include_str!("../../../configs/sim_image.toml")),
    ("sim_depth", include_str!("../../../configs/sim_depth.toml")),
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

    /// Checks every value that serde cannot check, naming the key on failure: each section
    /// checks itself (`PolicyConfig::validate`, `EncoderConfig::validate`, ...), then the rules
    /// that join sections (features against the networks, the objective against the trunk
    /// and the step counts).
    pub fn validate(&self) -> Result<()> {
        self.objective.validate()?;
        self.policy.validate()?;
        self.check_features()?;
        self.encoder.validate()?;
        if self.policy.network == Network::Unet {
            self.check_unet()?;
        }
        self.model.validate()?;
        self.check_model_inputs()?;
        self.data.validate()?;
        self.train.validate()?;
        let objective = self.objective.build();
        self.check_realtime(objective.as_ref())?;
        for &n in &self.train.eval_steps {
            objective
                .check_steps(n)
                .map_err(|r| Error::config("train.eval_steps", r))?;
        }
        objective
            .check_steps(self.policy.num_inference_steps)
            .map_err(|r| Error::config("policy.num_inference_steps", r))?;
        Ok(())
    }

    /// `train.realtime` against the trunk, the objective and the chunk: a committed prefix
    /// needs DiT-X's per-token time, an objective whose loss masks it, the row condition of
    /// the context (no pre-norm modality), and room left in the chunk.
    fn check_realtime(&self, objective: &dyn crate::flow::Objective) -> Result<()> {
        let Some(rt) = &self.train.realtime else {
            return Ok(());
        };
        let key = "train.realtime";
        if self.policy.network != Network::Ditx {
            return Err(Error::config(
                key,
                "real-time chunking needs DiT-X's per-token time (policy.network = \"ditx\")",
            ));
        }
        if !objective.trains_with_prefix() {
            return Err(Error::config(
                key,
                format!(
                    "objective.kind = \"{}\" cannot train with a committed prefix; use \
                     maniflow, flow or meanflow",
                    objective.kind()
                ),
            ));
        }
        if self.model.pre_norm_modality {
            return Err(Error::config(
                key,
                "model.pre_norm_modality conditions the context on one time per row; a \
                 committed prefix gives each action token its own",
            ));
        }
        let p = &self.policy;
        let free = p.horizon - (p.n_obs_steps - 1);
        if rt.max_delay >= free {
            return Err(Error::config(
                "train.realtime.max_delay",
                format!(
                    "{} committed actions leave nothing to predict: the chunk holds {free} \
                     from the observation on (policy.horizon - policy.n_obs_steps + 1)",
                    rt.max_delay
                ),
            ));
        }
        Ok(())
    }

    /// The observation features this config declares (see [`Features::from_specs`]), or,
    /// without a `[features]` table, the point cloud and proprioception of
    /// `policy.point_channels` / `policy.agent_pos_dim` (the meaning of every config written
    /// before the table existed).
    pub fn observation_features(&self) -> Features {
        if self.features.is_empty() {
            let p = &self.policy;
            return Features::point_cloud_and_state(
                p.point_channels.unwrap_or(3),
                &self.data.point_cloud_key,
                p.agent_pos_dim.unwrap_or(9),
                &self.data.state_key,
            );
        }
        Features::from_specs(&self.features)
    }

    /// What the feature kinds need of the rest of the config to build their frames.
    pub fn feature_settings(&self) -> FeatureSettings<'_> {
        FeatureSettings {
            normalizer: self.data.normalizer,
            points: PointSettings {
                fps_points: self.encoder.fps_points(),
                crop: self.encoder.crop_min.zip(self.encoder.crop_max),
            },
            image: &self.image_encoder,
        }
    }

    /// The `[features]` table against the legacy keys it replaces and the encoders of this
    /// build.
    fn check_features(&self) -> Result<()> {
        let p = &self.policy;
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
        let features = self.observation_features();
        features.validate()?;
        crate::encoders::check(&features, &self.part_settings())?;
        Ok(())
    }

    /// DiT-X's options against what the encoders give it: language tokens for its language
    /// path, a pooled token for `global_cond`, cross-attention for the instruction.
    fn check_model_inputs(&self) -> Result<()> {
        let m = &self.model;
        let features = self.observation_features();
        match (features.tokens_input(), m.lang_feature_dim) {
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
        if m.block == BlockKind::Dit {
            if let Some(f) = features.tokens_input() {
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
        if m.global_cond && !crate::encoders::has_pooled_token(&features, &self.part_settings()) {
            return Err(Error::config(
                "model.global_cond",
                "needs a pooled token from the policy's only encoder part: with a point cloud, \
                 set encoder.global_points (e.g. 512) or use DP3's pooled encoder \
                 (encoder.pointwise = false); an image policy (or several parts) has none",
            ));
        }
        Ok(())
    }

    /// The U-Net trunk's constraints: its own settings, a global feature of bounded size, no
    /// language tokens, and an objective that does not feed a step input it lacks.
    fn check_unet(&self) -> Result<()> {
        self.unet.validate(self.policy.horizon)?;
        let layout = self.context_layout();
        let (len, width) = (layout.len(), layout.width());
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
        if let Some(f) = self.observation_features().tokens_input() {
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

    /// Where the encoder parts' tokens sit in the trunk's context (`len()` tokens of
    /// `width()`): the point-cloud encoder's `n_obs_steps * tokens_per_step` tokens of
    /// `token_dim`, the image encoder's layout, or several parts side by side
    /// ([`crate::encoders::layout`]).
    pub fn context_layout(&self) -> ContextLayout {
        crate::encoders::layout(&self.observation_features(), &self.part_settings())
    }

    /// What the encoder parts need of the config.
    pub fn part_settings(&self) -> PartSettings<'_> {
        PartSettings {
            n_obs_steps: self.policy.n_obs_steps,
            encoder: &self.encoder,
            image: &self.image_encoder,
        }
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

    /// Issue 32: the CPU presets checkpointed every 400 epochs against 20-160, so a killed
    /// MetaWorld run resumed from nothing. Every preset now checkpoints at least twice, so a run
    /// killed in its second half resumes from a checkpoint.
    #[test]
    fn every_preset_checkpoints_before_the_end_of_its_training() {
        for (name, _) in PRESETS {
            let t = Config::load(name, &[]).unwrap().train;
            assert!(
                2 * t.checkpoint_every <= t.epochs,
                "{name}: train.checkpoint_every = {} with train.epochs = {}",
                t.checkpoint_every,
                t.epochs
            );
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
