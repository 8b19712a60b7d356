//! Observation features as data, as Diffusion Policy's `shape_meta` and LeRobot's
//! `PolicyFeature` describe them: each feature has a name (its key in observations, requests and
//! the normaliser), a kind, a per-frame shape and the dataset array it is read from. The
//! dataset reader, the loader, the policy, the server's metadata and request validation and the
//! environments all follow this one declaration, and [`keys`] is the one place that names the
//! standard keys.
//!
//! A config declares features in a `[features.<name>]` table:
//!
//! ```toml
//! [features.point_cloud]
//! kind = "point_cloud"
//! shape = [512, 3]      # [points, channels]; 0 points means any number (FPS reduces them)
//! [features.agent_pos]
//! kind = "low_dim"
//! shape = [9]
//! key = "state"         # array under data/ (default: the feature's name)
//! ```
//!
//! A config without the table means what it always meant: a point cloud of
//! `policy.point_channels` channels from `data.point_cloud_key` and a proprioception vector of
//! `policy.agent_pos_dim` from `data.state_key` (`Config::observation_features`).
//!
//! A feature's value travels as its kind says ([`kind::Transport`]): a tensor per observation
//! step, or a text (an instruction) per sample; [`FeatureValue`] is either, and observations,
//! batches, requests and environments carry every feature, language included, by its name.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::data::depth_camera::DepthCamera;
use crate::error::{Error, Result};
use crate::nn::image_encoder::ImageEncoderConfig;
use crate::weights::HostTensor;

/// The standard names of observation features, actions and dataset arrays.
pub mod keys {
    /// Point-cloud observation feature.
    pub const POINT_CLOUD: &str = "point_cloud";
    /// Proprioception observation feature.
    pub const AGENT_POS: &str = "agent_pos";
    /// Camera image observation feature (one camera).
    pub const IMAGE: &str = "image";
    /// Actions (normaliser key and dataset array).
    pub const ACTION: &str = "action";
    /// Dataset array of the point clouds (DP3 layout).
    pub const DATA_POINT_CLOUD: &str = "point_cloud";
    /// Dataset array of the proprioception (DP3 layout).
    pub const DATA_STATE: &str = "state";
    /// Dataset array of the actions.
    pub const DATA_ACTION: &str = "action";
    /// Dataset array of the camera images (DP3 / ManiFlow layout, uint8 `[T, h, w, 3]`).
    pub const DATA_IMAGE: &str = "img";

    /// The dataset array a recorder writes observation feature `feature` to: `state` for
    /// `agent_pos` and `img` for `image` (the DP3 / ManiFlow layout), the feature's own name
    /// otherwise.
    pub fn data_key_of(feature: &str) -> &str {
        match feature {
            AGENT_POS => DATA_STATE,
            IMAGE => DATA_IMAGE,
            other => other,
        }
    }
}

pub mod frames;
pub mod kind;
pub mod text;

mod depth;
mod language;
mod low_dim;
mod point_cloud;
mod rgb;

pub use frames::FeatureFrames;
use kind::feature_kinds;
pub use kind::{Cadence, Kind, Role, Storage, Transport};

// The registered feature kinds, in encoder order: `Variant = "name in configs" => its
// `kind::Kind` implementation`. A new kind is its own file in this folder plus one line here.
feature_kinds! {
    /// `[points, 3 or 6]` xyz (+ rgb) points: cropped, normalised, reduced by FPS, PointNet.
    PointCloud = "point_cloud" => point_cloud::PointCloud,
    /// `[height, width, 3]` RGB camera image.
    Rgb = "rgb" => rgb::Rgb,
    /// `[height, width]` depth image.
    Depth = "depth" => depth::Depth,
    /// `[dim]` vector, e.g. proprioception: normalised, joined to the other features' tokens.
    LowDim = "low_dim" => low_dim::LowDim,
    /// `[tokens, width]` instruction embedding: the token embeddings of a frozen text encoder
    /// (see [`text`]).
    Language = "language" => language::Language,
}

/// What the feature kinds need of the rest of a config to build their frames
/// (`Config::feature_settings`).
#[derive(Debug, Clone, Copy)]
pub struct FeatureSettings<'a> {
    /// How fitted normalisers map values (`data.normalizer`).
    pub normalizer: crate::data::normalizer::NormalizerMode,
    /// Point-cloud preprocessing (`[encoder]`).
    pub points: PointSettings,
    /// Image preprocessing and augmentation (`[image_encoder]`).
    pub image: &'a ImageEncoderConfig,
}

/// How point clouds are reduced before the encoder (`[encoder]`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointSettings {
    /// Points farthest-point sampling keeps per frame (`EncoderConfig::fps_points`).
    pub fps_points: usize,
    /// The workspace box `(min, max)` of raw xyz that points are cropped to, if any.
    pub crop: Option<([f32; 3], [f32; 3])>,
}

/// The value of one feature in an observation or a request, as its kind's
/// [`Transport`] says.
#[derive(Debug, Clone, PartialEq)]
pub enum FeatureValue {
    /// Raw values `[batch, steps, ...frame]`.
    Tensor(HostTensor),
    /// Texts: one for the whole batch, or one per batch row (empty: none was given).
    Text(Vec<String>),
}

impl FeatureValue {
    /// The tensor, if the value is one.
    pub fn tensor(&self) -> Option<&HostTensor> {
        match self {
            FeatureValue::Tensor(t) => Some(t),
            FeatureValue::Text(_) => None,
        }
    }

    /// The texts, if the value is text.
    pub fn texts(&self) -> Option<&[String]> {
        match self {
            FeatureValue::Text(t) => Some(t),
            FeatureValue::Tensor(_) => None,
        }
    }
}

/// One recorded array of a dataset, as a feature of its kind is stored
/// ([`Kind::storage`]): float values, or pixels as uint8.
#[derive(Debug, Clone, PartialEq)]
pub enum StoredArray {
    /// A float array `[T, ...frame]`.
    Values(crate::data::ArrayF32),
    /// A uint8 array `[T, ...frame]` (values rounded and clamped to 0-255).
    Pixels(crate::data::ArrayU8),
}

impl StoredArray {
    /// Recorded frames `[T, ...frame]` (`shape`) of a feature of `kind`, as its kind stores
    /// them (rendered pixels are integers in 0-255: uint8, as the DP3 layout stores images);
    /// `None` for a kind stored as texts in the dataset's attributes, not as an array.
    pub fn of(kind: FeatureKind, shape: Vec<usize>, data: Vec<f32>) -> Option<Self> {
        Some(match kind.spec().storage() {
            Storage::Texts => return None,
            Storage::Pixels => StoredArray::Pixels(crate::data::ArrayU8 {
                shape,
                data: data
                    .iter()
                    .map(|v| v.round().clamp(0.0, 255.0) as u8)
                    .collect(),
            }),
            Storage::Values => StoredArray::Values(crate::data::ArrayF32 {
                shape,
                data,
                stored_dtype: "float32".into(),
            }),
        })
    }
}

/// One `[features.<name>]` table of a config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FeatureSpec {
    /// Kind of the feature.
    pub kind: FeatureKind,
    /// Shape of one frame (see [`FeatureKind`]); for point clouds `[points, channels]` with 0
    /// points meaning any number.
    pub shape: Vec<usize>,
    /// Array under the dataset's `data/` holding it (default: the feature's name).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub key: Option<String>,
    /// Language features: the text encoder, an installed encoder's name (e.g.
    /// `all-MiniLM-L6-v2`, see `maniflow text-encoder install`) or a model folder.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub encoder: Option<String>,
    /// Point clouds from a depth camera: the dataset array and requests hold depth images
    /// `[height, width]`, which this camera turns into clouds (DP3's pipeline, see
    /// [`DepthCamera`]) when the dataset is loaded and when a request is served.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera: Option<DepthCamera>,
}

/// A resolved observation feature.
#[derive(Debug, Clone, PartialEq)]
pub struct Feature {
    /// Key in observations, requests, environments and the normaliser.
    pub name: String,
    /// Kind.
    pub kind: FeatureKind,
    /// Shape of one frame (point clouds: `[points or 0, channels]`).
    pub shape: Vec<usize>,
    /// Dataset array under `data/` (language features: unused; instructions are dataset
    /// attributes, see [`crate::data::ReplayBuffer::instructions`]).
    pub key: String,
    /// Language features: the text encoder's name or folder.
    pub encoder: Option<String>,
    /// Point clouds made from depth images by this camera (see [`FeatureSpec::camera`]).
    pub camera: Option<DepthCamera>,
}

impl Feature {
    /// A feature called `name` of `kind` with frames of `shape`, read from the dataset array of
    /// the same name.
    pub fn new(name: &str, kind: FeatureKind, shape: Vec<usize>) -> Self {
        Self {
            name: name.into(),
            kind,
            shape,
            key: name.into(),
            encoder: None,
            camera: None,
        }
    }

    /// Channels of the last axis (point channels, image channels, vector width).
    pub fn channels(&self) -> usize {
        self.shape.last().copied().unwrap_or(0)
    }

    /// Checks the shape of one frame, returning what was expected on mismatch. Point clouds
    /// declared with 0 points accept any positive number of points.
    pub fn check_frame_shape(&self, got: &[usize]) -> std::result::Result<(), String> {
        let ok = got.len() == self.shape.len()
            && got.iter().zip(&self.shape).enumerate().all(|(i, (g, e))| {
                if i == 0 && self.kind.spec().any_length() {
                    *g > 0 && (*e == 0 || g == e)
                } else {
                    g == e
                }
            });
        if ok {
            Ok(())
        } else {
            Err(self.shape_text())
        }
    }

    /// The declared frame shape in words, e.g. `[points, 3]`.
    pub fn shape_text(&self) -> String {
        let dims: Vec<String> = self
            .shape
            .iter()
            .enumerate()
            .map(|(i, d)| {
                if i == 0 && *d == 0 && self.kind.spec().any_length() {
                    "points".to_string()
                } else {
                    d.to_string()
                }
            })
            .collect();
        format!("[{}]", dims.join(", "))
    }
}

/// The observation features of a policy, in encoder order: point clouds, images, vectors,
/// language, each group by name.
#[derive(Debug, Clone, PartialEq)]
pub struct Features {
    list: Vec<Feature>,
}

impl Features {
    /// A point cloud of `point_channels` channels read from dataset array `cloud_key` and a
    /// proprioception vector of `state_dim` read from `state_key`, as `point_cloud` and
    /// `agent_pos` (what a config without a `[features]` table declares).
    pub fn point_cloud_and_state(
        point_channels: usize,
        cloud_key: &str,
        state_dim: usize,
        state_key: &str,
    ) -> Self {
        let mut cloud = Feature::new(
            keys::POINT_CLOUD,
            FeatureKind::PointCloud,
            vec![0, point_channels],
        );
        cloud.key = cloud_key.into();
        let mut state = Feature::new(keys::AGENT_POS, FeatureKind::LowDim, vec![state_dim]);
        state.key = state_key.into();
        Self {
            list: vec![cloud, state],
        }
    }

    /// Resolves declared tables (no validation; see [`Features::validate`]).
    pub fn from_specs(specs: &BTreeMap<String, FeatureSpec>) -> Self {
        let mut list = Vec::new();
        for &kind in FeatureKind::ALL {
            for (name, s) in specs.iter().filter(|(_, s)| s.kind == kind) {
                list.push(Feature {
                    name: name.clone(),
                    kind,
                    shape: s.shape.clone(),
                    key: s.key.clone().unwrap_or_else(|| name.clone()),
                    encoder: s.encoder.clone(),
                    camera: s.camera.clone(),
                });
            }
        }
        Self { list }
    }

    /// Checks the declaration against what the encoders of this build support, naming the
    /// `features.<name>.<field>` key of the first problem.
    pub fn validate(&self) -> Result<()> {
        for f in &self.list {
            let key = |field: &str| format!("features.{}.{field}", f.name);
            if f.name.is_empty() || f.name == keys::ACTION {
                return Err(Error::config(
                    format!("features.{}", f.name),
                    "a feature name must be non-empty and not `action`",
                ));
            }
            if f.shape.len() != f.kind.frame_rank() {
                return Err(Error::config(
                    key("shape"),
                    format!(
                        "a {} frame has {} dimensions, got {:?}",
                        f.kind.as_str(),
                        f.kind.frame_rank(),
                        f.shape
                    ),
                ));
            }
            let spec = f.kind.spec();
            if f.encoder.is_some() != spec.has_text_encoder() {
                return Err(Error::config(
                    key("encoder"),
                    if spec.has_text_encoder() {
                        "a language feature names its text encoder (e.g. \
                         encoder = \"all-MiniLM-L6-v2\", see `maniflow text-encoder install`)"
                    } else {
                        "only language features have a text encoder"
                    },
                ));
            }
            if let Some(cam) = &f.camera {
                if !spec.takes_camera() {
                    return Err(Error::config(
                        key("camera"),
                        "only point-cloud features take a depth camera (their dataset arrays \
                         and requests then hold depth images)",
                    ));
                }
                cam.check().map_err(|(field, reason)| {
                    Error::config(format!("features.{}.camera.{field}", f.name), reason)
                })?;
            }
            let zero_ok = spec.any_length();
            if f.shape
                .iter()
                .enumerate()
                .any(|(i, d)| *d == 0 && !(zero_ok && i == 0))
            {
                return Err(Error::config(
                    key("shape"),
                    format!("dimensions must be positive, got {:?}", f.shape),
                ));
            }
            let elements = f
                .shape
                .iter()
                .try_fold(1usize, |acc, d| acc.checked_mul(*d.max(&1)));
            if elements.is_none_or(|n| n > 1 << 26) {
                return Err(Error::config(
                    key("shape"),
                    format!(
                        "{:?} exceeds the limit of {} values per frame",
                        f.shape,
                        1u64 << 26
                    ),
                ));
            }
            if f.shape.iter().any(|d| *d > 1 << 20) {
                return Err(Error::config(
                    key("shape"),
                    format!("{:?} exceeds the limit of 1048576 per dimension", f.shape),
                ));
            }
            spec.check(f)
                .map_err(|(field, reason)| Error::config(key(field), reason))?;
        }
        let tokens: Vec<&Feature> = self.tokens_inputs().collect();
        if tokens.len() > 1 {
            return Err(Error::config(
                "features",
                format!(
                    "a policy reads at most one language feature; declared: {}",
                    self.names().join(", ")
                ),
            ));
        }
        Ok(())
    }

    /// The features of `kind`, in encoder order.
    pub fn of_kind(&self, kind: FeatureKind) -> impl Iterator<Item = &Feature> {
        self.list.iter().filter(move |f| f.kind == kind)
    }

    /// All features, in encoder order.
    pub fn iter(&self) -> impl Iterator<Item = &Feature> {
        self.list.iter()
    }

    /// The feature called `name`.
    pub fn get(&self, name: &str) -> Option<&Feature> {
        self.list.iter().find(|f| f.name == name)
    }

    /// The feature the trunk reads as tokens ([`Role::Tokens`]: a language feature's
    /// instruction embeddings), if any (at most one in a validated config).
    pub fn tokens_input(&self) -> Option<&Feature> {
        self.tokens_inputs().next()
    }

    fn tokens_inputs(&self) -> impl Iterator<Item = &Feature> {
        self.list
            .iter()
            .filter(|f| f.kind.spec().role() == Role::Tokens)
    }

    /// The features read by an encoder part ([`Role::Encoded`]), in encoder order.
    pub fn encoded(&self) -> impl Iterator<Item = &Feature> {
        self.list
            .iter()
            .filter(|f| f.kind.spec().role() == Role::Encoded)
    }

    /// The features that name a text encoder (`features.<name>.encoder`: a language
    /// feature), which a policy or a training run must load.
    pub fn text_encoded(&self) -> impl Iterator<Item = &Feature> {
        self.list.iter().filter(|f| f.encoder.is_some())
    }

    /// The features whose values travel as text ([`Transport::Text`]: instructions).
    pub fn texts(&self) -> impl Iterator<Item = &Feature> {
        self.list
            .iter()
            .filter(|f| f.kind.spec().transport() == Transport::Text)
    }

    /// The dataset arrays the features are read from: `(float arrays, uint8 arrays)` (texts
    /// come from the dataset's attributes).
    pub fn dataset_arrays(&self) -> (Vec<&str>, Vec<&str>) {
        let stored = |storage: Storage| -> Vec<&str> {
            self.list
                .iter()
                .filter(|f| f.kind.spec().storage() == storage)
                .map(|f| f.key.as_str())
                .collect()
        };
        (stored(Storage::Values), stored(Storage::Pixels))
    }

    /// Feature names, in encoder order.
    pub fn names(&self) -> Vec<String> {
        self.list.iter().map(|f| f.name.clone()).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;

    #[test]
    fn every_registered_kind_is_named_once_and_parses_back() {
        let names: Vec<&str> = FeatureKind::ALL.iter().map(|k| k.as_str()).collect();
        assert_eq!(
            names,
            vec!["point_cloud", "rgb", "depth", "low_dim", "language"]
        );
        for &kind in FeatureKind::ALL {
            let text = format!("\"{}\"", kind.as_str());
            let back: FeatureKind = serde_json::from_str(&text).unwrap();
            assert_eq!(back, kind);
            assert_eq!(serde_json::to_string(&kind).unwrap(), text);
        }
        // Kinds without a fitted normaliser are the ones not stored as float values.
        let f = |kind| Feature::new("x", kind, vec![4, 4, 3]);
        for &kind in FeatureKind::ALL {
            let spec = kind.spec();
            let fitted = spec.normaliser_channels(&f(kind)).is_some();
            assert_eq!(fitted, spec.storage() == Storage::Values, "{kind:?}");
        }
    }

    #[test]
    fn a_config_without_features_means_point_cloud_and_proprioception() {
        let cfg = Config::load("tiny", &[]).unwrap();
        let f = cfg.observation_features();
        assert_eq!(f.names(), vec!["point_cloud", "agent_pos"]);
        assert_eq!(
            f.of_kind(FeatureKind::PointCloud).next().unwrap().shape,
            vec![0, 3]
        );
        assert_eq!(
            f.of_kind(FeatureKind::PointCloud).next().unwrap().key,
            "point_cloud"
        );
        assert_eq!(f.of_kind(FeatureKind::LowDim).next().unwrap().key, "state");
        assert_eq!(
            f.of_kind(FeatureKind::LowDim).next().unwrap().shape,
            vec![cfg.policy.agent_pos_dim.unwrap()]
        );
    }

    #[test]
    fn declared_features_are_ordered_by_kind_and_checked() {
        let text = "[features.wrist]\nkind = \"low_dim\"\nshape = [4]\nkey = \"state\"\n\
                    [features.cloud]\nkind = \"point_cloud\"\nshape = [0, 6]\n";
        let cfg = Config::from_toml_str(text, "f.toml", &[]).unwrap();
        let f = cfg.observation_features();
        assert_eq!(f.names(), vec!["cloud", "wrist"]);
        let (pc, ld) = (
            f.of_kind(FeatureKind::PointCloud).next().unwrap(),
            f.of_kind(FeatureKind::LowDim).next().unwrap(),
        );
        assert_eq!(pc.key, "cloud");
        assert!(pc.check_frame_shape(&[17, 6]).is_ok());
        assert_eq!(pc.check_frame_shape(&[17, 3]).unwrap_err(), "[points, 6]");
        assert!(ld.check_frame_shape(&[5]).is_err());
        for (bad, key) in [
            ("[features.a]\nkind = \"low_dim\"\nshape = [0]\n", "features.a.shape"),
            (
                "[features.cam]\nkind = \"rgb\"\nshape = [1000000, 1000000, 3]\n",
                "features.cam.shape",
            ),
            (
                "[features.pc]\nkind = \"point_cloud\"\nshape = [0, 4]\n[features.s]\nkind = \"low_dim\"\nshape = [2]\n",
                "features.pc.shape",
            ),
            (
                "[features.pc]\nkind = \"point_cloud\"\nshape = [0, 3]\n[features.s]\nkind = \"low_dim\"\nshape = [2]\n[features.l]\nkind = \"language\"\nshape = [8, 32]\n",
                "features.l.encoder",
            ),
            (
                "[features.pc]\nkind = \"point_cloud\"\nshape = [0, 3]\nencoder = \"x\"\n[features.s]\nkind = \"low_dim\"\nshape = [2]\n",
                "features.pc.encoder",
            ),
            (
                "[features.pc]\nkind = \"point_cloud\"\nshape = [0, 3]\n[features.s]\nkind = \"low_dim\"\nshape = [2]\n[features.l]\nkind = \"language\"\nshape = [32]\nencoder = \"x\"\n",
                "features.l.shape",
            ),
            (
                "[features.pc]\nkind = \"point_cloud\"\nshape = [0, 3]\n[features.s]\nkind = \"low_dim\"\nshape = [2]\n[features.l]\nkind = \"language\"\nshape = [8, 32]\nencoder = \"x\"\n[model]\nlang_feature_dim = 16\n",
                "model.lang_feature_dim",
            ),
            (
                "[features.pc]\nkind = \"point_cloud\"\nshape = [0, 3]\n[features.s]\nkind = \"low_dim\"\nshape = [2]\n[features.l]\nkind = \"language\"\nshape = [8, 32]\nencoder = \"x\"\n[policy]\nnetwork = \"unet\"\n[encoder]\npointwise = false\ncontext_points = 512\n",
                "features.l.kind",
            ),
            ("[features.cam]\nkind = \"rgb\"\nshape = [84, 84, 4]\n", "features.cam.shape"),
            ("[features.s]\nkind = \"low_dim\"\nshape = [2]\n", "features"),
            (
                "[features.pc]\nkind = \"point_cloud\"\nshape = [0, 3]\n[features.s]\nkind = \"low_dim\"\nshape = [2]\n[policy]\nagent_pos_dim = 2\n",
                "policy.agent_pos_dim",
            ),
        ] {
            let e = Config::from_toml_str(bad, "bad.toml", &[]).unwrap_err().to_string();
            assert!(e.contains(key), "{bad}: {e}");
        }
        let e = Config::from_toml_str(
            "[features.a]\nkind = \"video\"\nshape = [1]\n",
            "k.toml",
            &[],
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("video") && e.contains("k.toml"), "{e}");
    }
}
