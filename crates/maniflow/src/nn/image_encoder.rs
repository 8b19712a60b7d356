//! The image encoder part of the policy, as the authors' image policies build it
//! (`maniflow_image_timm_policy.yaml`, `TimmObsEncoder`): one ResNet-18 with GroupNorm per camera
//! (or one shared), trained from scratch. Two token layouts:
//!
//! - `avg` (the authors'): each camera's feature map is averaged to a 512-vector per step; the
//!   vectors of every camera and step and the proprioception of every step are concatenated into
//!   **one** context token, `[batch, 1, n_obs_steps * (512 * cameras + state_dim)]`, exactly as
//!   `TimmObsEncoder.forward` concatenates its features and the policy reshapes them.
//! - `spatial`: no pooling; every cell of every camera's feature map at every step is a token,
//!   with that step's proprioception appended (as the point-cloud encoder appends it to every
//!   point), `[batch, n_obs_steps * cameras * h * w, 512 + state_dim]`.

use std::collections::BTreeMap;

use burn::module::Module;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use super::resnet::{ResNet18, RESNET18_CHANNELS};
use crate::checks::all_finite;
use crate::error::{Error, Result};

/// How the feature maps become context tokens.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ImageTokens {
    /// Spatial mean per camera and step, everything in one token (the authors').
    Avg,
    /// One token per feature-map cell, camera and step.
    Spatial,
}

/// Settings of the image encoder and its training-time augmentation (`[image_encoder]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImageEncoderConfig {
    /// Token layout.
    pub tokens: ImageTokens,
    /// One ResNet for all cameras instead of one each (`share_rgb_model`).
    pub share_backbone: bool,
    /// Random crop to this fraction of the side, resized back (training); centre crop of the
    /// same size at inference.
    pub crop_ratio: f64,
    /// Random rotation in `[-rotation_degrees, rotation_degrees]` (training).
    pub rotation_degrees: f64,
    /// Colour jitter: brightness factor in `[1 - b, 1 + b]` (training).
    pub brightness: f64,
    /// Contrast factor in `[1 - c, 1 + c]`.
    pub contrast: f64,
    /// Saturation factor in `[1 - s, 1 + s]`.
    pub saturation: f64,
    /// Hue shift in `[-h, h]` turns (at most 0.5).
    pub hue: f64,
    /// Apply the augmentation while training (`false`: the inference preprocessing only).
    pub augment: bool,
}

impl Default for ImageEncoderConfig {
    fn default() -> Self {
        Self {
            tokens: ImageTokens::Avg,
            share_backbone: false,
            crop_ratio: 0.95,
            rotation_degrees: 5.0,
            brightness: 0.3,
            contrast: 0.4,
            saturation: 0.5,
            hue: 0.08,
            augment: true,
        }
    }
}

impl ImageEncoderConfig {
    /// Checks the `[image_encoder]` section (of an image policy), naming the
    /// `image_encoder.<key>` at fault.
    pub fn validate(&self) -> Result<()> {
        all_finite([
            ("image_encoder.crop_ratio", self.crop_ratio),
            ("image_encoder.rotation_degrees", self.rotation_degrees),
        ])?;
        if !(self.crop_ratio > 0.0 && self.crop_ratio <= 1.0) {
            return Err(Error::config(
                "image_encoder.crop_ratio",
                "must be in (0, 1]",
            ));
        }
        for (key, v, max) in [
            (
                "image_encoder.rotation_degrees",
                self.rotation_degrees,
                180.0,
            ),
            ("image_encoder.brightness", self.brightness, 1.0),
            ("image_encoder.contrast", self.contrast, 1.0),
            ("image_encoder.saturation", self.saturation, 1.0),
            ("image_encoder.hue", self.hue, 0.5),
        ] {
            if !(v.is_finite() && (0.0..=max).contains(&v)) {
                return Err(Error::config(
                    key,
                    format!("must be in [0, {max}], got {v}"),
                ));
            }
        }
        Ok(())
    }

    /// `(tokens per observation history, token width)` for `cameras` image features of
    /// `[h, w, 3]`, `n_obs_steps` steps and a proprioception of `state_dim` (0: none).
    pub fn layout(
        &self,
        cameras: usize,
        image_hw: [usize; 2],
        n_obs_steps: usize,
        state_dim: usize,
    ) -> (usize, usize) {
        match self.tokens {
            ImageTokens::Avg => (1, n_obs_steps * (RESNET18_CHANNELS * cameras + state_dim)),
            ImageTokens::Spatial => {
                let cells =
                    ResNet18::feature_size(image_hw[0]) * ResNet18::feature_size(image_hw[1]);
                (n_obs_steps * cameras * cells, RESNET18_CHANNELS + state_dim)
            }
        }
    }
}

/// ResNet-18 feature extractors for the image features, plus the proprioception they are joined
/// with.
#[derive(Module, Debug)]
pub struct ImageEncoder {
    /// One backbone per camera (in feature order), or one shared by all.
    pub backbones: Vec<ResNet18>,
    /// Names of the image features, in encoder order.
    #[module(skip)]
    pub cameras: Vec<String>,
    /// `[height, width]` of every camera's images.
    #[module(skip)]
    pub image_hw: [usize; 2],
    /// Name of the proprioception feature, if any.
    #[module(skip)]
    pub state: Option<String>,
    /// Token layout.
    #[module(skip)]
    pub tokens: ImageTokens,
}

impl ImageEncoder {
    /// Builds the encoder for the image inputs `cameras` (their keys in the input map of
    /// [`ImageEncoder::tokens`], every one `[image_hw, 3]`) and the proprioception input
    /// `state` (optional).
    pub fn new(
        cameras: &[&str],
        image_hw: [usize; 2],
        state: Option<&str>,
        cfg: &ImageEncoderConfig,
        device: &Device,
    ) -> Self {
        let n = if cfg.share_backbone { 1 } else { cameras.len() };
        Self {
            backbones: (0..n).map(|_| ResNet18::new(device)).collect(),
            cameras: cameras.iter().map(|c| c.to_string()).collect(),
            image_hw,
            state: state.map(str::to_string),
            tokens: cfg.tokens,
        }
    }

    /// Context tokens from the image features (each `[batch, n_obs_steps, 3 * h * w]`,
    /// channel-first values in [0, 1]) and the proprioception (`[batch, n_obs_steps, d]`).
    ///
    /// # Shapes
    /// - output: `[batch, tokens, width]`, see [`ImageEncoderConfig::layout`]
    pub fn tokens(&self, inputs: &BTreeMap<String, Tensor<3>>) -> Tensor<3> {
        let [h, w] = self.image_hw;
        let mut maps = Vec::with_capacity(self.cameras.len());
        let (mut b, mut to) = (0, 0);
        for (i, name) in self.cameras.iter().enumerate() {
            let x = inputs[name].clone();
            [b, to, _] = x.dims();
            let backbone = &self.backbones[i.min(self.backbones.len() - 1)];
            maps.push(backbone.forward(x.reshape([b * to, 3, h, w]))); // [b*to, 512, fh, fw]
        }
        let state = self.state.as_ref().map(|s| inputs[s].clone()); // [b, to, d]
        let c = RESNET18_CHANNELS;
        match self.tokens {
            ImageTokens::Avg => {
                // TimmObsEncoder: per camera [b*to, 512] -> [b, to*512]; then the
                // proprioception [b, to*d]; concatenated and reshaped to one token.
                let mut parts: Vec<Tensor<2>> = maps
                    .into_iter()
                    .map(|m| {
                        let [n, _, fh, fw] = m.dims();
                        m.reshape([n, c, fh * fw]).mean_dim(2).reshape([b, to * c])
                    })
                    .collect();
                if let Some(s) = state {
                    let d = s.dims()[2];
                    parts.push(s.reshape([b, to * d]));
                }
                let token = Tensor::cat(parts, 1);
                let width = token.dims()[1];
                token.reshape([b, 1, width])
            }
            ImageTokens::Spatial => {
                // [b*to, 512, fh, fw] -> [b, to, cells, 512] per camera, cameras side by side.
                let cells: Vec<Tensor<4>> = maps
                    .into_iter()
                    .map(|m| {
                        let [n, _, fh, fw] = m.dims();
                        m.reshape([n, c, fh * fw])
                            .swap_dims(1, 2)
                            .reshape([b, to, fh * fw, c])
                    })
                    .collect();
                let mut x = Tensor::cat(cells, 2); // [b, to, k, 512]
                let k = x.dims()[2];
                if let Some(s) = state {
                    let d = s.dims()[2];
                    let s = s.reshape([b, to, 1, d]).expand([b, to, k, d]);
                    x = Tensor::cat(vec![x, s], 3);
                }
                let width = x.dims()[3];
                x.reshape([b, to * k, width])
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    #[test]
    fn token_layouts_match_their_declared_sizes() {
        let device = Device::flex();
        let cams = ["front", "wrist"];
        let mut inputs = BTreeMap::new();
        for c in cams {
            inputs.insert(
                c.to_string(),
                Tensor::<3>::random(
                    [2, 2, 3 * 32 * 32],
                    Distribution::Uniform(0.0, 1.0),
                    &device,
                ),
            );
        }
        inputs.insert(
            "agent_pos".to_string(),
            Tensor::<3>::random([2, 2, 5], Distribution::Normal(0.0, 1.0), &device),
        );
        for tokens in [ImageTokens::Avg, ImageTokens::Spatial] {
            let cfg = ImageEncoderConfig {
                tokens,
                share_backbone: true,
                ..ImageEncoderConfig::default()
            };
            let enc = ImageEncoder::new(&cams, [32, 32], Some("agent_pos"), &cfg, &device);
            let (n, width) = cfg.layout(2, [32, 32], 2, 5);
            let out = enc.tokens(&inputs);
            assert_eq!(out.dims(), [2, n, width], "{tokens:?}");
            // The proprioception is carried as given: the last 5 values of the avg token are
            // step 1's state.
            if tokens == ImageTokens::Avg {
                let tail = out.narrow(2, width - 5, 5).reshape([2, 5]);
                let want = inputs["agent_pos"].clone().narrow(1, 1, 1).reshape([2, 5]);
                assert!((tail - want).abs().max().into_scalar::<f32>() < 1e-6);
            }
        }
    }
}
