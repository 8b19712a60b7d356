//! Row-major f32 building blocks of the text encoders: PyTorch weights taken by name into the
//! inference engine's linear layers, norms and softmax (`maniflow::nn::inference::kernels`),
//! exact activations, self-attention over a handful of tokens.

use std::collections::BTreeMap;

use maniflow::nn::inference::kernels::{layer_norm_rows, softmax, WeightPrecision};
use maniflow::weights::HostTensor;

use crate::{Error, Result};

/// A linear layer: the inference engine's packed layer (weights `[d_in, d_out]` in panels,
/// one streaming kernel), built from PyTorch's `[d_out, d_in]` weights by [`Weights::linear`].
pub use maniflow::nn::inference::kernels::PackedLinear as Linear;

/// The tensors of a checkpoint, taken by name with their shapes checked.
pub struct Weights {
    tensors: BTreeMap<String, HostTensor>,
    source: std::path::PathBuf,
}

impl Weights {
    /// Wraps the tensors read from `source` (named in errors).
    pub fn new(tensors: BTreeMap<String, HostTensor>, source: &std::path::Path) -> Self {
        Self {
            tensors,
            source: source.to_path_buf(),
        }
    }

    fn missing(&self, name: &str, expected: String) -> Error {
        Error::Weights {
            path: self.source.clone(),
            reason: format!("missing tensor `{name}` (expected shape {expected})"),
        }
    }

    /// The first of `names` present, with shape `shape`.
    pub fn take(&mut self, names: &[&str], shape: &[usize]) -> Result<Vec<f32>> {
        let Some(name) = names.iter().find(|n| self.tensors.contains_key(**n)) else {
            return Err(self.missing(names[0], format!("{shape:?}")));
        };
        let t = self
            .tensors
            .remove(*name)
            .unwrap_or_else(|| HostTensor::new(vec![0], vec![]));
        if t.shape != shape {
            return Err(Error::Weights {
                path: self.source.clone(),
                reason: format!(
                    "tensor `{name}` has shape {:?}, the config says {shape:?}",
                    t.shape
                ),
            });
        }
        if let Some(i) = t.data.iter().position(|v| !v.is_finite()) {
            return Err(Error::Weights {
                path: self.source.clone(),
                reason: format!(
                    "tensor `{name}` holds a non-finite value ({} at flat index {i})",
                    t.data[i]
                ),
            });
        }
        Ok(t.data)
    }

    /// Whether a tensor is present.
    pub fn has(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }

    /// A linear layer `prefix.weight` `[d_out, d_in]` (and `prefix.bias` when `bias`).
    pub fn linear(
        &mut self,
        prefix: &str,
        d_in: usize,
        d_out: usize,
        bias: bool,
    ) -> Result<Linear> {
        if d_in == 0 || d_out == 0 {
            return Err(Error::Config {
                key: prefix.into(),
                reason: format!("a {d_in} -> {d_out} layer has no width"),
            });
        }
        let w = self.take(&[&format!("{prefix}.weight")], &[d_out, d_in])?;
        let bias = if bias {
            Some(self.take(&[&format!("{prefix}.bias")], &[d_out])?)
        } else {
            None
        };
        // PyTorch's [d_out, d_in] to the engine's [d_in, d_out].
        let mut t = vec![0.0f32; w.len()];
        for (o, row) in w.chunks_exact(d_in).enumerate() {
            for (i, v) in row.iter().enumerate() {
                t[i * d_out + o] = *v;
            }
        }
        Ok(Linear::new(&t, d_in, d_out, bias, WeightPrecision::F32))
    }
}

/// LayerNorm over each row of width `gamma.len()` with its affine parameters, in place.
pub fn layer_norm(x: &mut [f32], gamma: &[f32], beta: &[f32], eps: f32) {
    layer_norm_rows(x, gamma.len(), eps);
    for row in x.chunks_exact_mut(gamma.len()) {
        for ((v, g), b) in row.iter_mut().zip(gamma).zip(beta) {
            *v = *v * g + b;
        }
    }
}

/// An activation by its Hugging Face name (`hidden_act` / `dense_act_fn`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    /// `gelu`: exact, with erf.
    Gelu,
    /// `gelu_new` / `gelu_pytorch_tanh`: the tanh approximation.
    GeluTanh,
    /// `relu`.
    Relu,
}

impl Activation {
    /// The activation named `name`, or `None`.
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "gelu" => Some(Self::Gelu),
            "gelu_new" | "gelu_pytorch_tanh" | "gelu_fast" => Some(Self::GeluTanh),
            "relu" => Some(Self::Relu),
            _ => None,
        }
    }

    /// Applies it to every value, in place.
    pub fn apply(self, x: &mut [f32]) {
        for v in x.iter_mut() {
            let a = *v as f64;
            *v = match self {
                Self::Gelu => 0.5 * a * (1.0 + erf(a / std::f64::consts::SQRT_2)),
                Self::GeluTanh => {
                    0.5 * a
                        * (1.0
                            + ((2.0 / std::f64::consts::PI).sqrt() * (a + 0.044715 * a * a * a))
                                .tanh())
                }
                Self::Relu => a.max(0.0),
            } as f32;
        }
    }
}

/// The error function in f64 (for exact GELU): its Taylor series below 2.5, the continued
/// fraction of erfc above; within 1e-12 of the true value.
fn erf(x: f64) -> f64 {
    let ax = x.abs();
    let r = if ax < 2.5 {
        let mut term = ax;
        let mut sum = ax;
        let x2 = ax * ax;
        // Below 2.5 the terms fall under 1e-17 of the sum well before 120.
        for n in 1..120 {
            let n = n as f64;
            term *= -x2 / n;
            let add = term / (2.0 * n + 1.0);
            sum += add;
            if add.abs() <= 1e-17 * sum.abs() {
                break;
            }
        }
        2.0 / std::f64::consts::PI.sqrt() * sum
    } else {
        // erfc(x) = exp(-x^2) / sqrt(pi) / (x + (1/2) / (x + 1 / (x + (3/2) / (x + ...)))).
        let mut f = ax;
        let mut k = 60.0;
        while k > 0.0 {
            f = ax + k / 2.0 / f;
            k -= 1.0;
        }
        1.0 - (-ax * ax).exp() / (std::f64::consts::PI.sqrt() * f)
    };
    r.copysign(x)
}

/// Multi-head attention of `n` tokens on themselves, with an optional additive bias per head
/// (`[heads, n, n]`) and a scale on the scores.
///
/// # Shapes
/// - q, k, v: `[n, heads * head_dim]`; output `[n, heads * head_dim]`
pub fn self_attention(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    heads: usize,
    head_dim: usize,
    scale: f32,
    bias: Option<&[f32]>,
) -> Vec<f32> {
    let w = heads * head_dim;
    let n = q.len() / w;
    let mut out = vec![0.0f32; n * w];
    let mut scores = vec![0.0f32; n * n];
    for h in 0..heads {
        let off = h * head_dim;
        for i in 0..n {
            for j in 0..n {
                let qi = &q[i * w + off..i * w + off + head_dim];
                let kj = &k[j * w + off..j * w + off + head_dim];
                let s: f32 = qi.iter().zip(kj).map(|(a, b)| a * b).sum();
                scores[i * n + j] = s * scale + bias.map_or(0.0, |b| b[(h * n + i) * n + j]);
            }
        }
        scores.chunks_exact_mut(n).for_each(softmax);
        for i in 0..n {
            let o = &mut out[i * w + off..i * w + off + head_dim];
            for j in 0..n {
                let p = scores[i * n + j];
                for (od, vd) in o.iter_mut().zip(&v[j * w + off..j * w + off + head_dim]) {
                    *od += p * vd;
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn erf_matches_known_values() {
        for (x, want) in [
            (0.0, 0.0),
            (0.5, 0.520_499_877_813_046_5),
            (1.0, 0.842_700_792_949_714_9),
            (-2.0, -0.995_322_265_018_952_7),
            (3.0, 0.999_977_909_503_001_4),
        ] {
            assert!(
                (erf(x) - want).abs() < 1e-12,
                "erf({x}) = {} vs {want}",
                erf(x)
            );
        }
    }

    #[test]
    fn layer_norm_and_attention_on_hand_computed_rows() {
        let mut x = vec![1.0, 3.0];
        layer_norm(&mut x, &[1.0, 2.0], &[0.0, 1.0], 0.0);
        assert!(
            (x[0] + 1.0).abs() < 1e-6 && (x[1] - 3.0).abs() < 1e-6,
            "{x:?}"
        );
        // Two tokens, one head of width 1: scores q k^T = [[0, ln 2], [0, ln 2]].
        let (q, k, v) = ([1.0, 1.0], [0.0, (2.0f32).ln()], [3.0, 6.0]);
        let out = self_attention(&q, &k, &v, 1, 1, 1.0, None);
        // Softmax [1/3, 2/3]: 3/3 + 12/3 = 5 for both.
        assert!(out.iter().all(|o| (o - 5.0).abs() < 1e-5), "{out:?}");
    }

    #[test]
    fn linear_takes_pytorch_layout() {
        let tensors = BTreeMap::from([
            (
                "l.weight".to_string(),
                HostTensor::new(vec![2, 3], vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]),
            ),
            (
                "l.bias".to_string(),
                HostTensor::new(vec![2], vec![0.5, -0.5]),
            ),
        ]);
        let mut w = Weights::new(tensors, std::path::Path::new("w"));
        let l = w.linear("l", 3, 2, true).unwrap();
        assert_eq!(
            l.forward(&[1.0, 0.0, -1.0], 1),
            vec![-2.0 + 0.5, -2.0 - 0.5]
        );
        let mut none = Weights::new(BTreeMap::new(), std::path::Path::new("w"));
        assert!(none
            .linear("l", 0, 2, true)
            .unwrap_err()
            .to_string()
            .contains("`l`"));
    }
}
