//! The image part: one ResNet-18 with GroupNorm per camera (or one shared), the authors'
//! `TimmObsEncoder`, with the proprioception joined (`nn::image_encoder::ImageEncoder`).

use burn::tensor::{Device, Tensor};

use super::{EncoderPart, FeatureTensors, PartSettings, PartSpec};
use crate::error::{Error, Result};
use crate::features::{Feature, FeatureKind, Features};
use crate::nn::image_encoder::ImageEncoder;

/// The image encoder part (field `image_encoder`).
pub struct ImagePart;

impl PartSpec for ImagePart {
    fn name(&self) -> &'static str {
        "image"
    }

    fn present(&self, features: &Features) -> bool {
        features.of_kind(FeatureKind::Rgb).next().is_some()
    }

    fn reads(&self, f: &Feature) -> bool {
        matches!(f.kind, FeatureKind::Rgb | FeatureKind::LowDim)
    }

    fn check(&self, features: &Features, s: &PartSettings<'_>) -> Result<()> {
        s.image.validate()?;
        if features.of_kind(FeatureKind::LowDim).count() > 1 {
            return Err(Error::config(
                "features",
                format!(
                    "the image encoder reads rgb features and at most one low_dim feature; \
                     declared: {}",
                    features.names().join(", ")
                ),
            ));
        }
        let rgb: Vec<&Feature> = features.of_kind(FeatureKind::Rgb).collect();
        if let Some(f) = rgb.iter().find(|f| f.shape != rgb[0].shape) {
            return Err(Error::config(
                format!("features.{}.shape", f.name),
                format!(
                    "every camera must have the same image size: {:?} vs `{}` {:?}",
                    f.shape, rgb[0].name, rgb[0].shape
                ),
            ));
        }
        Ok(())
    }

    fn layout(&self, features: &Features, s: &PartSettings<'_>) -> (usize, usize) {
        let cams: Vec<&Feature> = features.of_kind(FeatureKind::Rgb).collect();
        let state = features.of_kind(FeatureKind::LowDim).next();
        s.image.layout(
            cams.len(),
            [cams[0].shape[0], cams[0].shape[1]],
            s.n_obs_steps,
            state.map_or(0, |l| l.channels()),
        )
    }
}

impl EncoderPart for ImagePart {
    type Net = ImageEncoder;

    fn build(features: &Features, s: &PartSettings<'_>, device: &Device) -> ImageEncoder {
        let cams: Vec<&str> = features
            .of_kind(FeatureKind::Rgb)
            .map(|f| f.name.as_str())
            .collect();
        let first = features
            .of_kind(FeatureKind::Rgb)
            .next()
            .expect("a present image part has a camera");
        let state = features.of_kind(FeatureKind::LowDim).next();
        ImageEncoder::new(
            &cams,
            [first.shape[0], first.shape[1]],
            state.map(|f| f.name.as_str()),
            s.image,
            device,
        )
    }

    fn tokens(net: &ImageEncoder, inputs: &FeatureTensors) -> Tensor<3> {
        net.tokens(inputs)
    }
}
