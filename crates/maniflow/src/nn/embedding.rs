//! Sinusoidal embedding of the flow time t and step size dt, and the MLP that lifts it to the
//! token width (SPEC section 3, "Time conditioning").

use burn::module::Module;
use burn::nn::Linear;
use burn::tensor::{Device, Tensor};

use super::{linear, Init};

/// Sinusoidal embedding `[sin(x f_i), cos(x f_i)]` with `f_i = exp(-ln(10000) i / (half - 1))`.
/// The input is used as is (t in [0, 1], unscaled, as in the reference).
///
/// # Shapes
/// - x: `[batch]` -> `[batch, dim]`
pub fn sinusoidal_embedding(x: Tensor<1>, dim: usize) -> Tensor<2> {
    let freqs = sinusoidal_freqs(dim, &x.device());
    let args = x.unsqueeze_dim::<2>(1) * freqs; // [batch, half]
    Tensor::cat(vec![args.clone().sin(), args.cos()], 1)
}

/// The frequencies `10000^(-i / (half - 1))` of [`sinusoidal_embedding`], `[1, dim / 2]`.
pub(crate) fn sinusoidal_freqs(dim: usize, device: &Device) -> Tensor<2> {
    let half = dim / 2;
    let step = (10000f64).ln() / (half as f64 - 1.0);
    let freqs: Vec<f32> = (0..half)
        .map(|i| (-(i as f64) * step).exp() as f32)
        .collect();
    Tensor::<1>::from_floats(freqs.as_slice(), device).unsqueeze_dim::<2>(0)
}

/// `sinusoidal(dim) -> Linear(dim -> 4 dim) -> Mish -> Linear(4 dim -> width)`.
#[derive(Module, Debug)]
pub struct TimestepEncoder {
    /// First linear layer (PyTorch index 1 of the Sequential).
    pub fc1: Linear,
    /// Second linear layer (PyTorch index 3).
    pub fc2: Linear,
    /// Width of the sinusoidal embedding.
    #[module(skip)]
    pub dim: usize,
}

impl TimestepEncoder {
    /// Builds the encoder; both linear layers start N(0, 0.02) with zero bias.
    pub fn new(dim: usize, width: usize, device: &Device) -> Self {
        Self {
            fc1: linear(dim, dim * 4, true, Init::Normal002, device),
            fc2: linear(dim * 4, width, true, Init::Normal002, device),
            dim,
        }
    }

    /// # Shapes
    /// - t: `[batch]` -> `[batch, width]`
    pub fn forward(&self, t: Tensor<1>) -> Tensor<2> {
        let h = self.fc1.forward(sinusoidal_embedding(t, self.dim));
        self.fc2.forward(burn::tensor::activation::mish(h))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sinusoidal_values_match_formula() {
        let device = Device::flex();
        let t = Tensor::<1>::from_floats([0.0, 0.5], &device);
        let e = sinusoidal_embedding(t, 8)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        // t = 0: sin = 0, cos = 1.
        assert_eq!(&e[0..8], &[0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0]);
        // t = 0.5, i = 1: f = exp(-ln(1e4) / 3).
        let f1 = (-(10000f64).ln() / 3.0).exp();
        assert!((e[8 + 1] as f64 - (0.5 * f1).sin()).abs() < 1e-6);
        assert!((e[8 + 4 + 1] as f64 - (0.5 * f1).cos()).abs() < 1e-6);
        assert!((e[8] as f64 - 0.5f64.sin()).abs() < 1e-6);
    }
}
