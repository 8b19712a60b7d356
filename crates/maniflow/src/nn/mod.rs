//! Neural-network building blocks: the DiT-X velocity network (SPEC section 3), its attention
//! layers and embeddings, DP3's conditional U-Net (a second trunk, [`trunk::Trunk`]), the DP3-style point-cloud encoder (SPEC section 4), and the
//! ResNet-18 image encoder of the authors' image policies.
//!
//! Parameter names follow the authors' PyTorch module tree where it can, so that the name map
//! of [`crate::reference`] stays short.

pub mod attention;
pub mod ditx;
pub mod dropout;
pub mod embedding;
pub mod image_encoder;
pub mod inference;
pub mod jvp;
pub mod pointnet;
pub mod resnet;
pub mod trunk;
pub mod unet;

use burn::module::Param;
use burn::nn::{Initializer, Linear, LinearConfig};
use burn::tensor::{Device, Tensor};

/// How a linear layer's weight is initialised (biases always start at zero, except `TorchDefault`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Init {
    /// Xavier (Glorot) uniform, as in DiT.
    Xavier,
    /// N(0, 0.02), for the embeddings.
    Normal002,
    /// All zeros (AdaLN-Zero modulation and the last output layer).
    Zeros,
    /// PyTorch's default `nn.Linear` init: U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weight and bias.
    TorchDefault,
}

/// Builds a `Linear(d_in -> d_out)` with the given initialisation.
pub(crate) fn linear(d_in: usize, d_out: usize, bias: bool, init: Init, device: &Device) -> Linear {
    let initializer = match init {
        Init::Xavier => Initializer::XavierUniform { gain: 1.0 },
        Init::Normal002 => Initializer::Normal {
            mean: 0.0,
            std: 0.02,
        },
        Init::Zeros => Initializer::Zeros,
        Init::TorchDefault => Initializer::KaimingUniform {
            gain: 1.0 / 3f64.sqrt(),
            fan_out_only: false,
        },
    };
    let mut layer = LinearConfig::new(d_in, d_out)
        .with_bias(bias)
        .with_initializer(initializer)
        .init(device);
    if init != Init::TorchDefault && bias {
        layer.bias = Some(Param::from_tensor(Tensor::zeros([d_out], device)));
    }
    layer
}

/// LayerNorm over the last dimension without affine parameters.
///
/// # Shapes
/// - x: `[..., d]` -> `[..., d]`
pub(crate) fn layer_norm_plain<const D: usize>(x: Tensor<D>, eps: f64) -> Tensor<D> {
    let d = x.dims()[D - 1];
    let gamma = Tensor::ones([d], &x.device());
    burn::tensor::module::layer_norm(x, gamma, None, eps)
}

/// `LN(x) * (1 + scale) + shift`, the AdaLN modulation of DiT.
///
/// # Shapes
/// - x: `[batch, tokens, width]`, shift / scale: `[batch, 1, width]`
pub(crate) fn modulate(x: Tensor<3>, shift: Tensor<3>, scale: Tensor<3>) -> Tensor<3> {
    layer_norm_plain(x, 1e-6) * (scale + 1.0) + shift
}

/// Two linear layers with tanh-approximated GELU between them (timm's `Mlp`).
#[derive(burn::module::Module, Debug)]
pub struct Mlp {
    /// First layer.
    pub fc1: Linear,
    /// Second layer.
    pub fc2: Linear,
}

impl Mlp {
    /// Builds `Linear(d_in -> d_hidden) -> GELU(tanh) -> Linear(d_hidden -> d_out)`.
    pub(crate) fn new(
        d_in: usize,
        d_hidden: usize,
        d_out: usize,
        init1: Init,
        init2: Init,
        device: &Device,
    ) -> Self {
        Self {
            fc1: linear(d_in, d_hidden, true, init1, device),
            fc2: linear(d_hidden, d_out, true, init2, device),
        }
    }

    /// # Shapes
    /// - x: `[..., d_in]` -> `[..., d_out]`
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        self.fc2.forward(burn::tensor::activation::gelu_approximate(
            self.fc1.forward(x),
        ))
    }
}
