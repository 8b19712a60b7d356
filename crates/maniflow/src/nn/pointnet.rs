//! DP3-style observation encoder (SPEC section 4): a pointwise PointNet (no max pooling, every
//! point stays a token) and a proprioception MLP whose feature is concatenated to every point.

use burn::module::Module;
use burn::nn::{LayerNorm, LayerNormConfig, Linear};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::{linear, Init};
use crate::checks::{all_finite, bounded, positive, unit_interval};
use crate::error::{Error, Result};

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
    /// (see docs/notes/metaworld.md, MetaWorld diagnosis).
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

impl EncoderConfig {
    /// Checks the `[encoder]` section, naming the `encoder.<key>` at fault.
    pub fn validate(&self) -> Result<()> {
        let mut floats = vec![(
            "encoder.proprio_mask_prob".to_string(),
            self.proprio_mask_prob,
        )];
        for (name, corner) in [
            ("encoder.crop_min", self.crop_min),
            ("encoder.crop_max", self.crop_max),
        ] {
            for (i, v) in corner.iter().flatten().enumerate() {
                floats.push((format!("{name}[{i}]"), *v as f64));
            }
        }
        all_finite(floats)?;
        bounded("encoder.context_points", self.context_points, 65_536)?;
        bounded("encoder.global_points", self.global_points, 65_536)?;
        bounded("encoder.output_dim", self.output_dim, 8192)?;
        for &w in &self.state_mlp {
            bounded("encoder.state_mlp", w, 8192)?;
        }
        positive("encoder.context_points", self.context_points)?;
        positive("encoder.output_dim", self.output_dim)?;
        if self.state_mlp.is_empty() || self.state_mlp.contains(&0) {
            return Err(Error::config(
                "encoder.state_mlp",
                "must be a non-empty list of positive widths",
            ));
        }
        unit_interval("encoder.proprio_mask_prob", self.proprio_mask_prob, true)?;
        match (self.crop_min, self.crop_max) {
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
        if !self.pointwise && self.global_points > 0 {
            return Err(Error::config(
                "encoder.global_points",
                "must be 0 with encoder.pointwise = false (that encoder is already one pooled \
                 token per step)",
            ));
        }
        Ok(())
    }
}

/// One PointNet stage: `Linear`, optional LayerNorm, optional ReLU.
#[derive(Module, Debug)]
pub struct PointStage {
    /// The linear layer.
    pub linear: Linear,
    /// LayerNorm after it (`use_layernorm`).
    pub norm: Option<LayerNorm>,
    /// Whether a ReLU follows.
    #[module(skip)]
    pub relu: bool,
}

impl PointStage {
    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let mut x = self.linear.forward(x);
        if let Some(norm) = &self.norm {
            x = norm.forward(x);
        }
        if self.relu {
            x = relu(x);
        }
        x
    }
}

/// Pointwise PointNet: xyz uses stages (64, 128, 256) each with LN + ReLU; xyz+rgb uses
/// (64, 128, 256) with LN + ReLU and a fourth plain stage to 512. Then a projection to
/// `output_dim` with optional LayerNorm.
#[derive(Module, Debug)]
pub struct PointNet {
    /// The MLP stages (PyTorch `extractor.mlp.*`).
    pub stages: Vec<PointStage>,
    /// Final projection (PyTorch `extractor.final_projection.0`, or `.final_projection`).
    pub final_projection: Linear,
    /// LayerNorm after the projection (PyTorch `extractor.final_projection.1`).
    pub final_norm: Option<LayerNorm>,
}

impl PointNet {
    /// Builds the encoder for 3 (xyz) or 6 (xyz+rgb) input channels with PyTorch's default init.
    pub fn new(in_channels: usize, cfg: &EncoderConfig, device: &Device) -> Self {
        let mut widths = vec![64, 128, 256];
        if in_channels == 6 {
            widths.push(512);
        }
        let mut stages = Vec::new();
        let mut d_in = in_channels;
        for (i, &w) in widths.iter().enumerate() {
            let hidden = i < 3;
            stages.push(PointStage {
                linear: linear(d_in, w, true, Init::TorchDefault, device),
                norm: (hidden && cfg.use_layernorm).then(|| LayerNormConfig::new(w).init(device)),
                relu: hidden,
            });
            d_in = w;
        }
        Self {
            stages,
            final_projection: linear(d_in, cfg.output_dim, true, Init::TorchDefault, device),
            final_norm: (cfg.final_norm == FinalNorm::Layernorm)
                .then(|| LayerNormConfig::new(cfg.output_dim).init(device)),
        }
    }

    /// # Shapes
    /// - points: `[frames, points, channels]` -> `[frames, points, output_dim]`
    pub fn forward(&self, points: Tensor<3>) -> Tensor<3> {
        self.project(self.features(points))
    }

    /// DP3's global feature (`pointwise = False` in the reference): the stages, the max over
    /// the points, then the projection.
    ///
    /// # Shapes
    /// - points: `[frames, points, channels]` -> `[frames, 1, output_dim]`
    pub fn forward_pooled(&self, points: Tensor<3>) -> Tensor<3> {
        self.project(self.features(points).max_dim(1))
    }

    /// The MLP stages alone.
    ///
    /// # Shapes
    /// - points: `[frames, points, channels]` -> `[frames, points, last stage width]`
    fn features(&self, points: Tensor<3>) -> Tensor<3> {
        let mut x = points;
        for stage in &self.stages {
            x = stage.forward(x);
        }
        x
    }

    /// The final projection and its norm.
    fn project(&self, x: Tensor<3>) -> Tensor<3> {
        let x = self.final_projection.forward(x);
        match &self.final_norm {
            Some(norm) => norm.forward(x),
            None => x,
        }
    }
}

/// Point cloud + proprioception encoder producing one context token per point.
#[derive(Module, Debug)]
pub struct ObsEncoder {
    /// Pointwise PointNet.
    pub extractor: PointNet,
    /// Proprioception MLP (ReLU between layers, none after the last).
    pub state_mlp: Vec<Linear>,
    /// Point tokens per step (the first this many of the given points).
    #[module(skip)]
    pub context_points: usize,
    /// Append the max over all given points' features of each step as one more token.
    #[module(skip)]
    pub global_token: bool,
    /// Names of the point-cloud and the proprioception features it reads.
    #[module(skip)]
    pub inputs: (String, String),
    /// Channels per point it reads (3 or 6).
    #[module(skip)]
    pub point_channels: usize,
    /// One token per point; `false`: one max-pooled token per step (DP3's encoder).
    #[module(skip)]
    pub pointwise: bool,
}

impl ObsEncoder {
    /// Builds the encoder for the point-cloud input `points` = (name, 3 or 6 channels) and the
    /// proprioception input `state` = (name, dimension), the names being their keys in the
    /// input map of [`ObsEncoder::tokens`].
    pub fn new(
        points: (&str, usize),
        state: (&str, usize),
        cfg: &EncoderConfig,
        device: &Device,
    ) -> Self {
        let (point_channels, agent_pos_dim) = (points.1, state.1);
        let mut state_mlp = Vec::new();
        let mut d_in = agent_pos_dim;
        for &w in &cfg.state_mlp {
            state_mlp.push(linear(d_in, w, true, Init::TorchDefault, device));
            d_in = w;
        }
        Self {
            extractor: PointNet::new(point_channels, cfg, device),
            state_mlp,
            context_points: cfg.context_points,
            global_token: cfg.global_points > 0,
            inputs: (points.0.to_string(), state.0.to_string()),
            point_channels,
            pointwise: cfg.pointwise,
        }
    }

    /// Context tokens from its two features in `inputs` (see [`ObsEncoder::forward`]).
    ///
    /// # Shapes
    /// - inputs: point cloud `[batch, n_obs_steps, points * channels]`, proprioception
    ///   `[batch, n_obs_steps, agent_pos_dim]`
    pub fn tokens(&self, inputs: &BTreeMap<String, Tensor<3>>) -> Tensor<3> {
        let points = inputs[&self.inputs.0].clone();
        let [b, to, len] = points.dims();
        let c = self.point_channels;
        self.forward(
            points.reshape([b, to, len / c, c]),
            inputs[&self.inputs.1].clone(),
        )
    }

    /// Encodes a batch of observation histories into context tokens.
    ///
    /// # Shapes
    /// - points: `[batch, n_obs_steps, points, channels]` (normalised)
    /// - agent_pos: `[batch, n_obs_steps, agent_pos_dim]` (normalised)
    /// - output: `[batch, n_obs_steps * tokens, output_dim + state_width]` with `tokens =
    ///   min(points, context_points)` (+ 1 token pooled over all points, last in each step, with
    ///   `global_token`), or `tokens = 1` (DP3's pooled feature) when not `pointwise`
    pub fn forward(&self, points: Tensor<4>, agent_pos: Tensor<3>) -> Tensor<3> {
        let [b, to, n_in, ch] = points.dims();
        let points = points.reshape([b * to, n_in, ch]);
        let (pn, n) = if self.pointwise {
            let all = self.extractor.forward(points); // [b*to, n_in, f]
            let mut n = n_in.min(self.context_points);
            let mut pn = if n < n_in {
                all.clone().narrow(1, 0, n)
            } else {
                all.clone()
            };
            if self.global_token {
                let pooled = all.max_dim(1); // [b*to, 1, f]
                pn = Tensor::cat(vec![pn, pooled], 1);
                n += 1;
            }
            (pn, n)
        } else {
            (self.extractor.forward_pooled(points), 1)
        };
        let d = agent_pos.dims()[2];
        let mut s = agent_pos.reshape([b * to, d]);
        let last = self.state_mlp.len() - 1;
        for (i, layer) in self.state_mlp.iter().enumerate() {
            s = layer.forward(s);
            if i < last {
                s = relu(s);
            }
        }
        let sw = s.dims()[1];
        let s = s.unsqueeze_dim::<3>(1).expand([b * to, n, sw]);
        let feat = Tensor::cat(vec![pn, s], 2); // [b*to, n, f + sw]
        let f = feat.dims()[2];
        feat.reshape([b, to * n, f])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    fn features(channels: usize, dim: usize) -> ((&'static str, usize), (&'static str, usize)) {
        (("point_cloud", channels), ("agent_pos", dim))
    }

    #[test]
    fn tokens_per_point_and_state_feature_repeated() {
        let device = Device::flex();
        let cfg = EncoderConfig {
            output_dim: 8,
            state_mlp: vec![4, 4],
            ..EncoderConfig::default()
        };
        let (pc, st) = features(3, 5);
        let enc = ObsEncoder::new(pc, st, &cfg, &device);
        let pts = Tensor::<4>::random([2, 2, 7, 3], Distribution::Normal(0.0, 1.0), &device);
        let pos = Tensor::<3>::random([2, 2, 5], Distribution::Normal(0.0, 1.0), &device);
        let out = enc.forward(pts, pos);
        assert_eq!(out.dims(), [2, 14, 12]);
        // The state part is the same for all 7 points of one frame.
        let state = out.narrow(2, 8, 4).narrow(1, 0, 7);
        let first = state.clone().narrow(1, 0, 1).repeat_dim(1, 7);
        assert!((state - first).abs().max().into_scalar::<f32>() < 1e-7);
    }

    #[test]
    fn global_token_is_the_max_over_each_steps_points() {
        let device = Device::flex();
        let cfg = EncoderConfig {
            output_dim: 8,
            state_mlp: vec![4, 4],
            context_points: 7,
            global_points: 7,
            ..EncoderConfig::default()
        };
        let (pc, st) = features(3, 5);
        let enc = ObsEncoder::new(pc, st, &cfg, &device);
        let pts = Tensor::<4>::random([2, 2, 7, 3], Distribution::Normal(0.0, 1.0), &device);
        let pos = Tensor::<3>::random([2, 2, 5], Distribution::Normal(0.0, 1.0), &device);
        let out = enc.forward(pts.clone(), pos);
        assert_eq!(
            out.dims(),
            [2, 16, 12],
            "7 point tokens + 1 pooled token per step"
        );
        let feats = enc.extractor.forward(pts.clone().reshape([4, 7, 3])); // [b*to, 7, 8]
        let want = feats.clone().max_dim(1).reshape([2, 2, 8]);
        let got = out
            .reshape([2, 2, 8, 12])
            .narrow(2, 7, 1)
            .narrow(3, 0, 8)
            .reshape([2, 2, 8]);
        assert!((got - want).abs().max().into_scalar::<f32>() < 1e-6);
        // The pooled token does not depend on the order of the points.
        let perm = Tensor::<4>::cat(
            vec![pts.clone().narrow(2, 3, 4), pts.clone().narrow(2, 0, 3)],
            2,
        );
        let a = enc.extractor.forward(perm.reshape([4, 7, 3])).max_dim(1);
        assert!(
            (a - feats.clone().max_dim(1))
                .abs()
                .max()
                .into_scalar::<f32>()
                < 1e-6
        );
        // Pooling over more points than there are point tokens: the first 3 points are the
        // tokens, the pooled token covers all 7.
        let mut few = enc.clone();
        few.context_points = 3;
        let out = few.forward(pts, Tensor::<3>::zeros([2, 2, 5], &device));
        assert_eq!(out.dims(), [2, 8, 12]);
        let out = out.reshape([2, 2, 4, 12]).narrow(3, 0, 8);
        let tokens = out.clone().narrow(2, 0, 3).reshape([4, 3, 8]);
        assert!(
            (tokens - feats.clone().narrow(1, 0, 3))
                .abs()
                .max()
                .into_scalar::<f32>()
                < 1e-6
        );
        let pooled = out.narrow(2, 3, 1).reshape([4, 1, 8]);
        assert!((pooled - feats.max_dim(1)).abs().max().into_scalar::<f32>() < 1e-6);
    }

    #[test]
    fn pooled_encoder_is_dp3s_global_feature() {
        let device = Device::flex();
        let cfg = EncoderConfig {
            output_dim: 8,
            state_mlp: vec![4, 4],
            pointwise: false,
            ..EncoderConfig::default()
        };
        let (pc, st) = features(3, 5);
        let enc = ObsEncoder::new(pc, st, &cfg, &device);
        let pts = Tensor::<4>::random([2, 2, 7, 3], Distribution::Normal(0.0, 1.0), &device);
        let pos = Tensor::<3>::random([2, 2, 5], Distribution::Normal(0.0, 1.0), &device);
        let out = enc.forward(pts.clone(), pos);
        assert_eq!(out.dims(), [2, 2, 12], "one token per step");
        // Max over the points before the projection (and its LayerNorm), as DP3 does.
        let mut x = pts.clone().reshape([4, 7, 3]);
        for stage in &enc.extractor.stages {
            x = stage.forward(x);
        }
        let x = enc.extractor.final_projection.forward(x.max_dim(1));
        let want = enc.extractor.final_norm.as_ref().unwrap().forward(x);
        let got = out.clone().narrow(2, 0, 8).reshape([4, 1, 8]);
        assert!((got - want).abs().max().into_scalar::<f32>() < 1e-6);
        // Permuting the points changes nothing.
        let perm = Tensor::<4>::cat(vec![pts.clone().narrow(2, 3, 4), pts.narrow(2, 0, 3)], 2);
        let again = enc.forward(perm, Tensor::<3>::zeros([2, 2, 5], &device));
        let d = (again.narrow(2, 0, 8) - out.narrow(2, 0, 8)).abs().max();
        assert!(d.into_scalar::<f32>() < 1e-6);
    }

    #[test]
    fn rgb_variant_has_four_stages() {
        let device = Device::flex();
        let enc = PointNet::new(6, &EncoderConfig::default(), &device);
        assert_eq!(enc.stages.len(), 4);
        assert!(enc.stages[3].norm.is_none() && !enc.stages[3].relu);
    }
}
