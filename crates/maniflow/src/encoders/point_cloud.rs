//! The point-cloud part: DP3's pointwise PointNet over one point cloud, with the
//! proprioception MLP's feature joined to every point token (`nn::pointnet::ObsEncoder`).

use burn::tensor::{Device, Tensor};

use super::{EncoderPart, FeatureTensors, PartSettings, PartSpec};
use crate::error::{Error, Result};
use crate::features::{Feature, FeatureKind, Features};
use crate::nn::pointnet::ObsEncoder;

/// The point-cloud encoder part (field `obs_encoder`, the reference's name).
pub struct PointCloudPart;

fn inputs(features: &Features) -> (&Feature, &Feature) {
    let cloud = features.of_kind(FeatureKind::PointCloud).next();
    let state = features.of_kind(FeatureKind::LowDim).next();
    (
        cloud.expect("a present point-cloud part has its cloud (checked at config load)"),
        state.expect("a present point-cloud part has its state (checked at config load)"),
    )
}

impl PartSpec for PointCloudPart {
    fn name(&self) -> &'static str {
        "point cloud"
    }

    fn present(&self, features: &Features) -> bool {
        features.of_kind(FeatureKind::PointCloud).next().is_some()
    }

    fn reads(&self, f: &Feature) -> bool {
        matches!(f.kind, FeatureKind::PointCloud | FeatureKind::LowDim)
    }

    /// The pooled token: `encoder.global_points`, or DP3's pooled encoder (one token a step).
    fn pooled_token(&self, s: &PartSettings<'_>) -> bool {
        s.encoder.global_points > 0 || !s.encoder.pointwise
    }

    fn check(&self, features: &Features, _s: &PartSettings<'_>) -> Result<()> {
        let count = |k| features.of_kind(k).count();
        if count(FeatureKind::PointCloud) != 1 || count(FeatureKind::LowDim) != 1 {
            return Err(Error::config(
                "features",
                format!(
                    "the point-cloud encoder needs exactly one point_cloud feature and one \
                     low_dim feature (joined to every point token); declared: {}",
                    features.names().join(", ")
                ),
            ));
        }
        Ok(())
    }

    fn layout(&self, _features: &Features, s: &PartSettings<'_>) -> (usize, usize) {
        (
            s.encoder.tokens_per_step() * s.n_obs_steps,
            s.encoder.token_dim(),
        )
    }
}

impl EncoderPart for PointCloudPart {
    type Net = ObsEncoder;

    fn build(features: &Features, s: &PartSettings<'_>, device: &Device) -> ObsEncoder {
        let (cloud, state) = inputs(features);
        ObsEncoder::new(
            (&cloud.name, cloud.channels()),
            (&state.name, state.channels()),
            s.encoder,
            device,
        )
    }

    fn tokens(net: &ObsEncoder, inputs: &FeatureTensors) -> Tensor<3> {
        net.tokens(inputs)
    }
}
