//! ResNet-18 (He et al. 2016) with GroupNorm instead of BatchNorm, trained from scratch, as the
//! authors' image policies build it (`timm_obs_encoder.py`: `use_group_norm` replaces every
//! `BatchNorm2d(c)` by `GroupNorm(c / 16, c)`; the classifier and global pool are removed, so the
//! output is the last feature map). Parameter names follow torchvision / timm (`conv1`, `bn1`,
//! `layer1.0.conv1`, `layer2.0.downsample.0`, ...).

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::nn::{GroupNorm, GroupNormConfig, Initializer, PaddingConfig2d};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

/// Channels of the last feature map.
pub const RESNET18_CHANNELS: usize = 512;

/// `GroupNorm(c / 16, c)` (or `c / 8` groups when 16 does not divide c), the authors' rule.
fn group_norm(channels: usize, device: &Device) -> GroupNorm {
    let groups = if channels.is_multiple_of(16) {
        channels / 16
    } else {
        (channels / 8).max(1)
    };
    GroupNormConfig::new(groups, channels)
        .with_epsilon(1e-5)
        .init(device)
}

/// A bias-free convolution with He (fan-out) initialisation, as torchvision initialises ResNets.
fn conv(c_in: usize, c_out: usize, k: usize, stride: usize, pad: usize, device: &Device) -> Conv2d {
    Conv2dConfig::new([c_in, c_out], [k, k])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(pad, pad, pad, pad))
        .with_bias(false)
        .with_initializer(Initializer::KaimingNormal {
            gain: 2f64.sqrt(),
            fan_out_only: true,
        })
        .init(device)
}

/// The 1x1 projection of a residual branch that changes width or resolution.
#[derive(Module, Debug)]
pub struct Downsample {
    /// `downsample.0`: 1x1 convolution with the block's stride.
    pub conv: Conv2d,
    /// `downsample.1`: its GroupNorm.
    pub norm: GroupNorm,
}

/// Two 3x3 convolutions with a residual connection (ResNet's `BasicBlock`).
#[derive(Module, Debug)]
pub struct BasicBlock {
    /// First 3x3 convolution (carries the stride).
    pub conv1: Conv2d,
    /// Its GroupNorm.
    pub bn1: GroupNorm,
    /// Second 3x3 convolution.
    pub conv2: Conv2d,
    /// Its GroupNorm.
    pub bn2: GroupNorm,
    /// Projection of the residual when the shape changes.
    pub downsample: Option<Downsample>,
}

impl BasicBlock {
    fn new(c_in: usize, c_out: usize, stride: usize, device: &Device) -> Self {
        Self {
            conv1: conv(c_in, c_out, 3, stride, 1, device),
            bn1: group_norm(c_out, device),
            conv2: conv(c_out, c_out, 3, 1, 1, device),
            bn2: group_norm(c_out, device),
            downsample: (stride != 1 || c_in != c_out).then(|| Downsample {
                conv: conv(c_in, c_out, 1, stride, 0, device),
                norm: group_norm(c_out, device),
            }),
        }
    }

    /// # Shapes
    /// - x: `[n, c_in, h, w]` -> `[n, c_out, h / stride, w / stride]`
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let y = relu(self.bn1.forward(self.conv1.forward(x.clone())));
        let y = self.bn2.forward(self.conv2.forward(y));
        let skip = match &self.downsample {
            Some(d) => d.norm.forward(d.conv.forward(x)),
            None => x,
        };
        relu(y + skip)
    }
}

/// ResNet-18 without its pool and classifier: `[n, 3, H, W]` images in, the `[n, 512, H/32,
/// W/32]` feature map out (rounded as the strided convolutions round).
#[derive(Module, Debug)]
pub struct ResNet18 {
    /// 7x7 stride-2 stem convolution.
    pub conv1: Conv2d,
    /// Its GroupNorm.
    pub bn1: GroupNorm,
    /// 3x3 stride-2 max pool.
    pub maxpool: MaxPool2d,
    /// Stage 1: 64 channels.
    pub layer1: Vec<BasicBlock>,
    /// Stage 2: 128 channels, stride 2.
    pub layer2: Vec<BasicBlock>,
    /// Stage 3: 256 channels, stride 2.
    pub layer3: Vec<BasicBlock>,
    /// Stage 4: 512 channels, stride 2.
    pub layer4: Vec<BasicBlock>,
}

impl ResNet18 {
    /// A freshly initialised network (He-normal convolutions, unit GroupNorm).
    pub fn new(device: &Device) -> Self {
        let stage = |c_in: usize, c_out: usize, stride: usize| {
            vec![
                BasicBlock::new(c_in, c_out, stride, device),
                BasicBlock::new(c_out, c_out, 1, device),
            ]
        };
        Self {
            conv1: conv(3, 64, 7, 2, 3, device),
            bn1: group_norm(64, device),
            maxpool: MaxPool2dConfig::new([3, 3])
                .with_strides([2, 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(),
            layer1: stage(64, 64, 1),
            layer2: stage(64, 128, 2),
            layer3: stage(128, 256, 2),
            layer4: stage(256, 512, 2),
        }
    }

    /// # Shapes
    /// - images: `[n, 3, h, w]` -> `[n, 512, feature_size(h), feature_size(w)]`
    pub fn forward(&self, images: Tensor<4>) -> Tensor<4> {
        let mut x = relu(self.bn1.forward(self.conv1.forward(images)));
        x = self.maxpool.forward(x);
        for block in self
            .layer1
            .iter()
            .chain(&self.layer2)
            .chain(&self.layer3)
            .chain(&self.layer4)
        {
            x = block.forward(x);
        }
        x
    }

    /// Side of the output feature map for an input side of `n` pixels (the stem, the pool and
    /// three stride-2 stages each halve it, rounding up).
    pub fn feature_size(n: usize) -> usize {
        let half = |n: usize, k: usize, p: usize| (n + 2 * p - k) / 2 + 1;
        let mut s = half(n, 7, 3);
        s = half(s, 3, 1);
        for _ in 0..3 {
            s = half(s, 3, 1);
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    #[test]
    fn feature_map_is_512_channels_at_a_32nd_of_the_input() {
        let device = Device::flex();
        let net = ResNet18::new(&device);
        assert_eq!(ResNet18::feature_size(84), 3);
        assert_eq!(ResNet18::feature_size(224), 7);
        let x = Tensor::<4>::random([2, 3, 84, 84], Distribution::Uniform(0.0, 1.0), &device);
        let y = net.forward(x);
        assert_eq!(y.dims(), [2, 512, 3, 3]);
        // ReLU output, and not all zero.
        let v = y.into_data().try_to_vec::<f32>().unwrap();
        assert!(v.iter().all(|x| *x >= 0.0) && v.iter().any(|x| *x > 0.0));
        // 11.18 M parameters in torchvision's resnet18 without fc (11,176,512).
        assert_eq!(net.num_params(), 11_176_512);
    }
}
