//! The objective registry: one line per objective kind. The `[objective]` table's `kind` picks
//! the variant; the rest of the table is that kind's settings struct, which rejects unknown keys.
//! Switching `kind` with `--set objective.kind=...` starts the table from that kind's defaults.

use serde::{Deserialize, Serialize};

use super::{Objective, ObjectiveSettings, ObjectiveSpec};
use crate::error::Result;

macro_rules! objectives {
    ($( $(#[$doc:meta])* $variant:ident = $name:literal => $objective:ty, )*) => {
        /// The objective of a run and its settings (`[objective]`, selected by `kind`).
        #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
        #[serde(tag = "kind")]
        pub enum ObjectiveConfig {
            $( $(#[$doc])* #[serde(rename = $name)]
               $variant(<$objective as ObjectiveSpec>::Settings), )*
        }

        impl ObjectiveConfig {
            /// Every registered `kind`, in registry order.
            pub const KINDS: &'static [&'static str] = &[$($name),*];

            /// This config's `kind`.
            pub fn kind(&self) -> &'static str {
                match self { $(Self::$variant(_) => $name,)* }
            }

            /// Builds the objective.
            pub fn build(&self) -> Box<dyn Objective> {
                match self { $(Self::$variant(s) => Box::new(<$objective>::new(s)),)* }
            }

            /// Validates the settings, naming `objective.<key>` on failure.
            pub fn validate(&self) -> Result<()> {
                match self { $(Self::$variant(s) => s.validate(),)* }
            }
        }
    };
}

objectives! {
    /// ManiFlow: flow matching + continuous-time consistency training (the paper).
    Maniflow = "maniflow" => super::ConsistencyFlowObjective,
    /// Baseline: the same network regresses the action chunk directly with MSE.
    Regression = "regression" => super::RegressionObjective,
    /// Baseline: plain conditional flow matching / rectified flow (dt = 0 everywhere).
    Flow = "flow" => super::flow_matching::FlowMatchingObjective,
    /// Baseline: shortcut models (flow rows + two-half-step self-consistency rows).
    Shortcut = "shortcut" => super::shortcut::ShortcutObjective,
    /// Baseline: DP3's diffusion (DDPM training with epsilon prediction, DDIM sampling).
    Ddim = "ddim" => super::ddim::DdimObjective,
    /// Baseline: Consistency Flow Matching (multi-segment velocity consistency).
    ConsistencyFm = "consistency_fm" => super::consistency_fm::ConsistencyFmObjective,
    /// One-step objective: MeanFlow's average velocity over an interval (JVP target).
    Meanflow = "meanflow" => super::meanflow::MeanFlowObjective,
}

impl Default for ObjectiveConfig {
    fn default() -> Self {
        Self::Maniflow(Default::default())
    }
}

impl ObjectiveConfig {
    /// The ManiFlow settings, if this is the ManiFlow objective.
    pub fn maniflow(&self) -> Option<&super::ConsistencyFlowConfig> {
        match self {
            Self::Maniflow(s) => Some(s),
            _ => None,
        }
    }
}

#[cfg(test)]
mod step_limit_tests {
    use super::*;
    use crate::flow::MAX_SAMPLING_STEPS;

    /// Issue 10: a step count past the limit is refused by every objective (a mistyped
    /// `--steps 1000000000000` ran for ever), and one step stays accepted.
    #[test]
    fn every_objective_refuses_more_than_the_step_limit() {
        for kind in ObjectiveConfig::KINDS {
            let cfg: ObjectiveConfig = toml::from_str(&format!("kind = \"{kind}\"")).unwrap();
            let objective = cfg.build();
            assert!(objective.check_steps(1).is_ok(), "{kind}");
            for steps in [MAX_SAMPLING_STEPS + 1, 1 << 40] {
                let e = objective.check_steps(steps).unwrap_err();
                assert!(e.contains("limit of 10000"), "{kind}: {e}");
            }
        }
    }
}
