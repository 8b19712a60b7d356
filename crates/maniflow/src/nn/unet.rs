//! DP3's noise / velocity network: the conditional 1-D U-Net of Diffusion Policy
//! (`ConditionalUnet1D` in the authors' `conditional_unet1d.py`, FiLM conditioning on the
//! global observation feature). It convolves over the horizon of the action chunk; every
//! residual block scales and shifts its features by a linear map of `[time embedding,
//! observation feature]`.
//!
//! Parameter names follow the PyTorch module tree where Burn allows (the name map is
//! [`crate::reference::map_unet_name`]).

use burn::module::Module;
use burn::nn::conv::{Conv1d, Conv1dConfig, ConvTranspose1d, ConvTranspose1dConfig};
use burn::nn::{GroupNorm, GroupNormConfig, Linear, PaddingConfig1d};
use burn::tensor::activation::mish;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use super::embedding::TimestepEncoder;
use super::{linear, Init};
use crate::error::{Error, Result};

/// GroupNorm groups of the U-Net's last convolution block (the reference builds it with
/// `Conv1dBlock`'s default, whatever `n_groups` says).
const FINAL_BLOCK_GROUPS: usize = 8;

/// Settings of DP3's U-Net (`[unet]`, used when `policy.network = "unet"`); defaults are
/// DP3's (`dp3.yaml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UnetConfig {
    /// Channels of each level, from the finest (DP3: `[512, 1024, 2048]`). Each level but the
    /// last halves the horizon.
    pub down_dims: Vec<usize>,
    /// Width of the diffusion-step embedding (DP3: 128).
    pub diffusion_step_embed_dim: usize,
    /// Kernel of the temporal convolutions, odd (DP3: 5).
    pub kernel_size: usize,
    /// GroupNorm groups of the residual blocks (DP3: 8).
    pub n_groups: usize,
    /// The network's time input is `t * time_scale`: with DDIM's `t = k /
    /// num_train_timesteps` and the default 100, the embedding sees DP3's integer step `k`.
    pub time_scale: f64,
}

impl Default for UnetConfig {
    fn default() -> Self {
        Self {
            down_dims: vec![512, 1024, 2048],
            diffusion_step_embed_dim: 128,
            kernel_size: 5,
            n_groups: 8,
            time_scale: 100.0,
        }
    }
}

impl UnetConfig {
    /// Checks the settings against the action horizon, naming `unet.<key>`.
    pub fn validate(&self, horizon: usize) -> Result<()> {
        if self.down_dims.is_empty() || self.down_dims.contains(&0) {
            return Err(Error::config(
                "unet.down_dims",
                "must be a non-empty list of positive widths",
            ));
        }
        if self.down_dims.iter().any(|&d| d > 1 << 14) {
            return Err(Error::config(
                "unet.down_dims",
                "a width exceeds the limit of 16384",
            ));
        }
        if self.down_dims.len() > 8 {
            return Err(Error::config("unet.down_dims", "at most 8 levels"));
        }
        if self.n_groups == 0 {
            return Err(Error::config("unet.n_groups", "must be at least 1"));
        }
        if let Some(d) = self
            .down_dims
            .iter()
            .find(|d| !d.is_multiple_of(self.n_groups))
        {
            return Err(Error::config(
                "unet.n_groups",
                format!("must divide every width of unet.down_dims ({d} is not a multiple)"),
            ));
        }
        if !self.down_dims[0].is_multiple_of(FINAL_BLOCK_GROUPS) {
            return Err(Error::config(
                "unet.down_dims",
                format!(
                    "the first width must be a multiple of {FINAL_BLOCK_GROUPS} (the groups of \
                     the output block)"
                ),
            ));
        }
        if self.kernel_size.is_multiple_of(2) || self.kernel_size > 63 {
            return Err(Error::config(
                "unet.kernel_size",
                format!("must be odd and at most 63, got {}", self.kernel_size),
            ));
        }
        let d = self.diffusion_step_embed_dim;
        if !(4..=4096).contains(&d) || !d.is_multiple_of(2) {
            return Err(Error::config(
                "unet.diffusion_step_embed_dim",
                "must be an even number in [4, 4096]",
            ));
        }
        if !(self.time_scale.is_finite() && self.time_scale > 0.0) {
            return Err(Error::config("unet.time_scale", "must be positive"));
        }
        let factor = 1usize << (self.down_dims.len() - 1);
        if !horizon.is_multiple_of(factor) {
            return Err(Error::config(
                "unet.down_dims",
                format!(
                    "{} levels halve the horizon {} times: policy.horizon = {horizon} must be \
                     a multiple of {factor}",
                    self.down_dims.len(),
                    self.down_dims.len() - 1
                ),
            ));
        }
        Ok(())
    }
}

/// `Conv1d -> GroupNorm -> Mish` (the reference's `Conv1dBlock`, `block.0` / `block.1`).
#[derive(Module, Debug)]
pub struct ConvBlock {
    /// The convolution (same length: padding `kernel / 2`).
    pub conv: Conv1d,
    /// Its GroupNorm.
    pub norm: GroupNorm,
}

impl ConvBlock {
    fn new(c_in: usize, c_out: usize, kernel: usize, groups: usize, device: &Device) -> Self {
        Self {
            conv: Conv1dConfig::new(c_in, c_out, kernel)
                .with_padding(PaddingConfig1d::Explicit(kernel / 2, kernel / 2))
                .init(device),
            norm: GroupNormConfig::new(groups, c_out).init(device),
        }
    }

    /// # Shapes
    /// - x: `[batch, c_in, len]` -> `[batch, c_out, len]`
    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        mish(self.norm.forward(self.conv.forward(x)))
    }
}

/// Two convolution blocks with a FiLM modulation between them and a residual connection (the
/// reference's `ConditionalResidualBlock1D` with `condition_type = "film"`).
#[derive(Module, Debug)]
pub struct ResidualBlock {
    /// `blocks.0` and `blocks.1`.
    pub blocks: Vec<ConvBlock>,
    /// `Linear(cond_dim -> 2 c_out)` after a Mish: per-channel scale, then shift.
    pub cond_encoder: Linear,
    /// 1x1 convolution on the residual path when the width changes.
    pub residual_conv: Option<Conv1d>,
}

impl ResidualBlock {
    fn new(c_in: usize, c_out: usize, cond_dim: usize, cfg: &UnetConfig, device: &Device) -> Self {
        let (k, g) = (cfg.kernel_size, cfg.n_groups);
        Self {
            blocks: vec![
                ConvBlock::new(c_in, c_out, k, g, device),
                ConvBlock::new(c_out, c_out, k, g, device),
            ],
            cond_encoder: linear(cond_dim, 2 * c_out, true, Init::TorchDefault, device),
            residual_conv: (c_in != c_out).then(|| Conv1dConfig::new(c_in, c_out, 1).init(device)),
        }
    }

    /// `cond` is Mish of the condition (the reference applies the Mish inside every block; it
    /// is computed once per pass here).
    ///
    /// # Shapes
    /// - x: `[batch, c_in, len]`, cond: `[batch, cond_dim]` -> `[batch, c_out, len]`
    fn forward(&self, x: Tensor<3>, cond: &Tensor<2>) -> Tensor<3> {
        let out = self.blocks[0].forward(x.clone());
        let [b, c, _] = out.dims();
        let film = self
            .cond_encoder
            .forward(cond.clone())
            .reshape([b, 2, c, 1]);
        let scale = film.clone().narrow(1, 0, 1).reshape([b, c, 1]);
        let shift = film.narrow(1, 1, 1).reshape([b, c, 1]);
        let out = self.blocks[1].forward(out * scale + shift);
        let residual = match &self.residual_conv {
            Some(conv) => conv.forward(x),
            None => x,
        };
        out + residual
    }
}

/// One level on the way down: two residual blocks, then a stride-2 convolution (except the
/// coarsest level).
#[derive(Module, Debug)]
pub struct DownLevel {
    /// Reference index 0.
    pub res1: ResidualBlock,
    /// Reference index 1.
    pub res2: ResidualBlock,
    /// Reference index 2 (`Downsample1d.conv`): kernel 3, stride 2, padding 1.
    pub downsample: Option<Conv1d>,
}

/// One level on the way up: the skip connection concatenated, two residual blocks, then a
/// transposed convolution that doubles the length.
#[derive(Module, Debug)]
pub struct UpLevel {
    /// Reference index 0.
    pub res1: ResidualBlock,
    /// Reference index 1.
    pub res2: ResidualBlock,
    /// Reference index 2 (`Upsample1d.conv`): kernel 4, stride 2, padding 1.
    pub upsample: ConvTranspose1d,
}

/// DP3's conditional U-Net `eps(x_k, k | observation)` (or a velocity, with a flow
/// objective). The observation enters as one global feature: the context tokens flattened.
#[derive(Module, Debug)]
pub struct ConditionalUnet1d {
    /// Sinusoidal embedding of the time input, then `Linear -> Mish -> Linear`.
    pub diffusion_step_encoder: TimestepEncoder,
    /// Levels from the finest to the coarsest.
    pub down_modules: Vec<DownLevel>,
    /// Two residual blocks at the coarsest level.
    pub mid_modules: Vec<ResidualBlock>,
    /// Levels from the coarsest back to the finest.
    pub up_modules: Vec<UpLevel>,
    /// `final_conv.0`: a convolution block at the finest width.
    pub final_block: ConvBlock,
    /// `final_conv.1`: 1x1 convolution back to the action dimension.
    pub final_conv: Conv1d,
    /// `t` is multiplied by this before the embedding.
    #[module(skip)]
    pub time_scale: f64,
}

impl ConditionalUnet1d {
    /// Builds the U-Net with PyTorch's default initialisation, for chunks of `action_dim`
    /// channels and a global condition of `global_cond_dim` values.
    pub fn new(
        cfg: &UnetConfig,
        action_dim: usize,
        global_cond_dim: usize,
        device: &Device,
    ) -> Self {
        let dsed = cfg.diffusion_step_embed_dim;
        let cond_dim = dsed + global_cond_dim;
        let mut dims = vec![action_dim];
        dims.extend(&cfg.down_dims);
        let pairs: Vec<(usize, usize)> = dims.windows(2).map(|w| (w[0], w[1])).collect();
        let block = |c_in, c_out| ResidualBlock::new(c_in, c_out, cond_dim, cfg, device);
        let down_modules = pairs
            .iter()
            .enumerate()
            .map(|(i, &(c_in, c_out))| DownLevel {
                res1: block(c_in, c_out),
                res2: block(c_out, c_out),
                downsample: (i + 1 < pairs.len()).then(|| {
                    Conv1dConfig::new(c_out, c_out, 3)
                        .with_stride(2)
                        .with_padding(PaddingConfig1d::Explicit(1, 1))
                        .init(device)
                }),
            })
            .collect();
        let mid = *dims.last().expect("down_dims is not empty");
        let up_modules = pairs[1..]
            .iter()
            .rev()
            .map(|&(c_in, c_out)| UpLevel {
                res1: block(2 * c_out, c_in),
                res2: block(c_in, c_in),
                upsample: ConvTranspose1dConfig::new([c_in, c_in], 4)
                    .with_stride(2)
                    .with_padding(1)
                    .init(device),
            })
            .collect();
        let start = cfg.down_dims[0];
        Self {
            diffusion_step_encoder: TimestepEncoder {
                fc1: linear(dsed, 4 * dsed, true, Init::TorchDefault, device),
                fc2: linear(4 * dsed, dsed, true, Init::TorchDefault, device),
                dim: dsed,
            },
            down_modules,
            mid_modules: vec![block(mid, mid), block(mid, mid)],
            up_modules,
            final_block: ConvBlock::new(start, start, cfg.kernel_size, FINAL_BLOCK_GROUPS, device),
            final_conv: Conv1dConfig::new(start, action_dim, 1).init(device),
            time_scale: cfg.time_scale,
        }
    }

    /// Mish of the condition of every residual block: `[time embedding, global feature]`.
    ///
    /// # Shapes
    /// - t: `[batch]`, global: `[batch, global_cond_dim]` -> `[batch, cond_dim]`
    pub fn condition(&self, t: Tensor<1>, global: Tensor<2>) -> Tensor<2> {
        let temb = self.diffusion_step_encoder.forward(t * self.time_scale);
        mish(Tensor::cat(vec![temb, global], 1))
    }

    /// The output from a condition of [`ConditionalUnet1d::condition`].
    ///
    /// # Shapes
    /// - x: `[batch, horizon, action_dim]`, cond: `[batch, cond_dim]` ->
    ///   `[batch, horizon, action_dim]`
    pub fn forward_cond(&self, x: Tensor<3>, cond: &Tensor<2>) -> Tensor<3> {
        let mut x = x.swap_dims(1, 2);
        let mut skips = Vec::with_capacity(self.down_modules.len());
        for level in &self.down_modules {
            x = level.res1.forward(x, cond);
            x = level.res2.forward(x, cond);
            skips.push(x.clone());
            if let Some(down) = &level.downsample {
                x = down.forward(x);
            }
        }
        for block in &self.mid_modules {
            x = block.forward(x, cond);
        }
        for level in &self.up_modules {
            let skip = skips.pop().expect("one skip per down level");
            x = level.res1.forward(Tensor::cat(vec![x, skip], 1), cond);
            x = level.res2.forward(x, cond);
            x = level.upsample.forward(x);
        }
        self.final_conv
            .forward(self.final_block.forward(x))
            .swap_dims(1, 2)
    }

    /// Full forward pass; the context tokens are flattened into the global feature.
    ///
    /// # Shapes
    /// - x: `[batch, horizon, action_dim]`, t: `[batch]`, context: `[batch, tokens, width]` ->
    ///   `[batch, horizon, action_dim]`
    pub fn forward(&self, x: Tensor<3>, t: Tensor<1>, context: Tensor<3>) -> Tensor<3> {
        let cond = self.condition(t, flatten_context(context));
        self.forward_cond(x, &cond)
    }
}

/// The global feature of DP3: the context tokens of every observation step, concatenated.
///
/// # Shapes
/// - context: `[batch, tokens, width]` -> `[batch, tokens * width]`
pub fn flatten_context(context: Tensor<3>) -> Tensor<2> {
    let [b, n, w] = context.dims();
    context.reshape([b, n * w])
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    fn small() -> UnetConfig {
        UnetConfig {
            down_dims: vec![16, 32, 64],
            diffusion_step_embed_dim: 8,
            kernel_size: 3,
            n_groups: 4,
            time_scale: 100.0,
        }
    }

    #[test]
    fn output_has_the_chunk_shape_and_levels_mirror() {
        let device = Device::flex();
        let net = ConditionalUnet1d::new(&small(), 4, 10, &device);
        assert_eq!(net.down_modules.len(), 3);
        assert!(net.down_modules[2].downsample.is_none());
        assert_eq!(net.up_modules.len(), 2);
        let x = Tensor::<3>::random([2, 8, 4], Distribution::Normal(0.0, 1.0), &device);
        let t = Tensor::<1>::from_floats([0.1, 0.9], &device);
        let ctx = Tensor::<3>::random([2, 2, 5], Distribution::Normal(0.0, 1.0), &device);
        let out = net.forward(x, t, ctx);
        assert_eq!(out.dims(), [2, 8, 4]);
        assert!(out.abs().max().into_scalar::<f32>() > 0.0);
    }

    #[test]
    fn rows_are_independent_and_the_condition_matters() {
        let device = Device::flex();
        let net = ConditionalUnet1d::new(&small(), 3, 6, &device);
        let x = Tensor::<3>::random([2, 4, 3], Distribution::Normal(0.0, 1.0), &device);
        let t = Tensor::<1>::from_floats([0.3, 0.3], &device);
        let ctx = Tensor::<3>::random([2, 1, 6], Distribution::Normal(0.0, 1.0), &device);
        let both = net.forward(x.clone(), t.clone(), ctx.clone());
        let first = net.forward(
            x.clone().narrow(0, 0, 1),
            t.clone().narrow(0, 0, 1),
            ctx.clone().narrow(0, 0, 1),
        );
        let d = (both.clone().narrow(0, 0, 1) - first).abs().max();
        assert!(d.into_scalar::<f32>() < 1e-5, "GroupNorm must not mix rows");
        // Same x and t, the other row's observation: a different output.
        let swapped = net.forward(
            x.clone().narrow(0, 0, 1),
            t.narrow(0, 0, 1),
            ctx.narrow(0, 1, 1),
        );
        let d = (both.narrow(0, 0, 1) - swapped).abs().max();
        assert!(d.into_scalar::<f32>() > 1e-4);
    }

    #[test]
    fn validation_names_the_key() {
        let bad = |f: fn(&mut UnetConfig), horizon: usize| {
            let mut c = small();
            f(&mut c);
            c.validate(horizon).unwrap_err().to_string()
        };
        assert!(small().validate(8).is_ok());
        assert!(bad(|_| {}, 6).contains("policy.horizon = 6 must be a multiple of 4"));
        assert!(bad(|c| c.kernel_size = 4, 8).contains("unet.kernel_size"));
        assert!(bad(|c| c.n_groups = 3, 8).contains("unet.n_groups"));
        assert!(bad(|c| c.down_dims.clear(), 8).contains("unet.down_dims"));
        assert!(bad(|c| c.time_scale = f64::NAN, 8).contains("unet.time_scale"));
    }
}
