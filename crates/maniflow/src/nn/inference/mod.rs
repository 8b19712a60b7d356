//! A CPU inference engine for DiT-X: the velocity network's forward pass over weights taken out
//! of the Burn module once and packed for streaming, used by every sampler (Euler, DDIM, the
//! regression head) when a policy acts on the CPU.
//!
//! Batch-1 sampling multiplies a handful of action tokens by every weight matrix of the network,
//! so its time is the time to read the weights. The engine reads each weight once per step
//! ([`kernels::PackedLinear`]), optionally from bfloat16 copies (half the bytes), and computes
//! what depends only on the step schedule once: with the observation path off (`global_cond`),
//! the time condition and every block's nine AdaLN-Zero modulation vectors depend only on
//! (t, step input), so they are cached per policy and a step reads the attention and MLP weights
//! only. The context (encoder tokens, their embedding, every block's cross-attention keys and
//! values) is computed once per observation; for 1-2 steps at batch 1 the keys and values are
//! skipped and cross-attention goes through the weights ([`DitxEngine::context_from_tokens`]).
//!
//! It computes exactly what [`Ditx::forward_cached`] computes (the tests compare the two), in a
//! different summation order: f32 results agree to about 1e-6.

pub mod ditx;
pub mod kernels;
pub mod pointnet;
pub mod team;

use burn::module::Param;
use burn::nn::Linear;
use burn::tensor::Tensor;

pub use self::ditx::{DitxEngine, HostContext};
use self::kernels::{PackedLinear, WeightPrecision};
use self::team::Team;
use super::Mlp;

pub(crate) fn host<const D: usize>(t: &Tensor<D>) -> Vec<f32> {
    crate::weights::HostTensor::from_tensor(t).data
}

pub(crate) fn pack(layer: &Linear, precision: WeightPrecision) -> PackedLinear {
    let [d_in, d_out] = layer.weight.dims();
    PackedLinear::new(
        &host(&layer.weight.val()),
        d_in,
        d_out,
        layer.bias.as_ref().map(|b| host(&b.val())),
        precision,
    )
}

pub(crate) fn param1(p: &Param<Tensor<1>>) -> Vec<f32> {
    host(&p.val())
}

/// A two-layer MLP with an activation between its layers.
#[derive(Debug, Clone)]
struct HostMlp {
    fc1: PackedLinear,
    fc2: PackedLinear,
}

impl HostMlp {
    fn new(mlp: &Mlp, precision: WeightPrecision) -> Self {
        Self {
            fc1: pack(&mlp.fc1, precision),
            fc2: pack(&mlp.fc2, precision),
        }
    }

    fn forward(&self, x: &[f32], rows: usize, act: fn(&mut [f32]), team: &Team) -> Vec<f32> {
        let h = self.fc1.forward_team_then(x, rows, team, act);
        self.fc2.forward_team(&h, rows, team)
    }

    fn weight_bytes(&self) -> usize {
        self.fc1.weight_bytes() + self.fc2.weight_bytes()
    }
}

/// A LayerNorm's affine parameters.
#[derive(Debug, Clone)]
pub(crate) struct Affine {
    gamma: Vec<f32>,
    beta: Option<Vec<f32>>,
}
