//! The `[data]` section of a config: where the demonstrations are, which arrays hold what,
//! how several datasets are mixed and how episodes are split for validation.

use serde::{Deserialize, Serialize};

use super::normalizer::NormalizerMode;
use crate::checks::finite;
use crate::error::{Error, Result};
use crate::features::keys;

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

impl DataConfig {
    /// Checks the `[data]` section, naming the `data.<key>` at fault.
    pub fn validate(&self) -> Result<()> {
        finite("data.val_ratio", self.val_ratio)?;
        if self.path.is_some() && !self.paths.is_empty() {
            return Err(Error::config(
                "data.paths",
                "set either data.path (one dataset) or data.paths (several), not both",
            ));
        }
        if !(0.0..1.0).contains(&self.val_ratio) {
            return Err(Error::config(
                "data.val_ratio",
                format!("must be in [0, 1), got {}", self.val_ratio),
            ));
        }
        Ok(())
    }
}
