//! AdamW (decoupled weight decay, PyTorch semantics) with parameter groups by name: linear
//! weights decay, biases, norm scales/shifts and positional embeddings do not (SPEC section 1).
//! The moment estimates are kept by parameter path, so they can be saved in a checkpoint and
//! restored exactly.

use std::collections::BTreeMap;

use burn::module::{Module, Param};
use burn::tensor::{Device, Gradients, Tensor};

use crate::weights::{map_paths, visit_paths, HostTensor, MapPath, VisitPath};

/// AdamW hyperparameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamWConfig {
    /// (beta1, beta2).
    pub betas: [f64; 2],
    /// Denominator epsilon.
    pub eps: f64,
    /// Decoupled weight decay of decaying parameters.
    pub weight_decay: f64,
    /// Apply weight decay to every parameter (the reference workspace's plain AdamW) instead of
    /// linear weights only.
    pub decay_all: bool,
}

/// Whether the parameter at `path` gets weight decay: linear weights (`*.weight`) do; biases,
/// norm parameters (`gamma`, `beta`) and positional embeddings (`pos_emb`, `vis_cond_pos_embed`)
/// do not.
pub fn decays(path: &str) -> bool {
    path == "weight" || path.ends_with(".weight")
}

/// Moment estimates and step count.
#[derive(Debug, Clone)]
pub struct AdamW {
    /// Hyperparameters.
    pub cfg: AdamWConfig,
    /// Number of steps taken.
    pub step: usize,
    m: BTreeMap<String, Tensor<1>>,
    v: BTreeMap<String, Tensor<1>>,
}

struct GradGrab<'a> {
    grads: &'a Gradients,
    out: BTreeMap<String, Tensor<1>>,
}

impl VisitPath for GradGrab<'_> {
    fn visit<const D: usize>(&mut self, path: &str, param: &Param<Tensor<D>>) {
        if let Some(g) = param.val().grad(self.grads) {
            let n = g.shape().num_elements();
            self.out.insert(path.to_string(), g.reshape([n]));
        }
    }
}

struct Step<'a> {
    grads: &'a BTreeMap<String, Tensor<1>>,
    opt: &'a mut AdamW,
    lr: f64,
    grad_scale: f64,
}

impl MapPath for Step<'_> {
    fn map<const D: usize>(&mut self, path: &str, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let name = path.to_string();
        let Some(g) = self.grads.get(&name).cloned() else {
            return param;
        };
        let g = if self.grad_scale != 1.0 {
            g * self.grad_scale
        } else {
            g
        };
        let c = self.opt.cfg;
        let [b1, b2] = c.betas;
        let t = self.opt.step as i32 + 1;
        let m = match self.opt.m.remove(&name) {
            Some(m) => m * b1 + g.clone() * (1.0 - b1),
            None => g.clone() * (1.0 - b1),
        };
        let v = match self.opt.v.remove(&name) {
            Some(v) => v * b2 + g.square() * (1.0 - b2),
            None => g.square() * (1.0 - b2),
        };
        let bc1 = 1.0 - b1.powi(t);
        let bc2 = 1.0 - b2.powi(t);
        let update = (m.clone() / bc1) / ((v.clone() / bc2).sqrt() + c.eps);
        let wd = if c.decay_all || decays(&name) {
            c.weight_decay
        } else {
            0.0
        };
        let lr = self.lr;
        self.opt.m.insert(name.clone(), m);
        self.opt.v.insert(name, v);
        param.map(|p| {
            let req = p.is_require_grad();
            let dims = p.dims();
            let plain = p.inner();
            let decayed = if wd > 0.0 {
                plain.clone() * (1.0 - lr * wd)
            } else {
                plain
            };
            let new = decayed - update.reshape(dims) * lr;
            let new = new.autodiff();
            if req {
                new.require_grad()
            } else {
                new
            }
        })
    }
}

impl AdamW {
    /// A fresh optimiser.
    pub fn new(cfg: AdamWConfig) -> Self {
        Self {
            cfg,
            step: 0,
            m: BTreeMap::new(),
            v: BTreeMap::new(),
        }
    }

    /// Gradients of every parameter of `module`, by path, on the plain device.
    pub fn gradients<M: Module>(module: &M, grads: &Gradients) -> BTreeMap<String, Tensor<1>> {
        visit_paths(
            module,
            GradGrab {
                grads,
                out: BTreeMap::new(),
            },
        )
        .out
    }

    /// Global L2 norm of a set of gradients.
    pub fn global_norm(grads: &BTreeMap<String, Tensor<1>>) -> f64 {
        grads
            .values()
            .map(|g| g.clone().square().sum().into_scalar::<f32>() as f64)
            .sum::<f64>()
            .sqrt()
    }

    /// One AdamW step with learning rate `lr` from a backward pass's gradients; see
    /// [`AdamW::apply`].
    pub fn step<M: Module>(
        &mut self,
        module: M,
        grads: &Gradients,
        lr: f64,
        clip_norm: Option<f64>,
    ) -> (M, f64) {
        let g = Self::gradients(&module, grads);
        self.apply(module, &g, lr, clip_norm)
    }

    /// One AdamW step with learning rate `lr` from gradients by parameter path (as
    /// [`AdamW::gradients`] returns them, possibly summed over devices first); `clip_norm`
    /// rescales them so that their global norm is at most that value. Returns the updated
    /// module and the gradient norm before clipping.
    pub fn apply<M: Module>(
        &mut self,
        module: M,
        grads: &BTreeMap<String, Tensor<1>>,
        lr: f64,
        clip_norm: Option<f64>,
    ) -> (M, f64) {
        let norm = Self::global_norm(grads);
        let grad_scale = match clip_norm {
            Some(max) if norm > max => max / (norm + 1e-6),
            _ => 1.0,
        };
        let module = map_paths(
            module,
            Step {
                grads,
                opt: self,
                lr,
                grad_scale,
            },
        );
        self.step += 1;
        (module, norm)
    }

    /// Moment estimates as named host tensors (`m.<path>`, `v.<path>`), for checkpoints.
    pub fn state_tensors(&self) -> BTreeMap<String, HostTensor> {
        let mut out = BTreeMap::new();
        for (prefix, map) in [("m", &self.m), ("v", &self.v)] {
            for (k, t) in map {
                out.insert(format!("{prefix}.{k}"), HostTensor::from_tensor(t));
            }
        }
        out
    }

    /// Restores moment estimates saved by [`state_tensors`](Self::state_tensors).
    pub fn load_state(
        &mut self,
        step: usize,
        tensors: &BTreeMap<String, HostTensor>,
        device: &Device,
    ) {
        self.step = step;
        self.m.clear();
        self.v.clear();
        for (k, t) in tensors {
            if let Some(rest) = k.strip_prefix("m.") {
                self.m.insert(rest.to_string(), t.to_tensor(device));
            } else if let Some(rest) = k.strip_prefix("v.") {
                self.v.insert(rest.to_string(), t.to_tensor(device));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::{Linear, LinearConfig};

    #[test]
    fn decay_groups() {
        assert!(decays("model.blocks.0.mlp.fc1.weight"));
        assert!(!decays("model.blocks.0.mlp.fc1.bias"));
        assert!(!decays("model.pos_emb"));
        assert!(!decays("obs_encoder.extractor.stages.0.norm.gamma"));
    }

    #[test]
    fn first_step_matches_hand_computation() {
        // One parameter vector, loss = sum(w * x) so grad = x. First Adam step moves each
        // coordinate by lr * sign(grad) (bias-corrected m / sqrt(v) = g / |g|), plus decay.
        let device = Device::flex().autodiff();
        let lin: Linear = LinearConfig::new(2, 1).with_bias(false).init(&device);
        let w0 = lin
            .weight
            .val()
            .inner()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let x = Tensor::<2>::from_floats([[2.0, -3.0]], &device);
        let loss = lin.forward(x).sum();
        let grads = loss.backward();
        let mut opt = AdamW::new(AdamWConfig {
            betas: [0.9, 0.95],
            eps: 1e-8,
            weight_decay: 0.1,
            decay_all: false,
        });
        let (lin, norm) = opt.step(lin, &grads, 0.01, None);
        assert!((norm - 13f64.sqrt()).abs() < 1e-5);
        let w1 = lin
            .weight
            .val()
            .inner()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let expect = [w0[0] * (1.0 - 0.001) - 0.01, w0[1] * (1.0 - 0.001) + 0.01];
        assert!(
            (w1[0] - expect[0]).abs() < 1e-6 && (w1[1] - expect[1]).abs() < 1e-6,
            "{w1:?} vs {expect:?}"
        );
        assert!(lin.weight.val().is_require_grad());
        assert_eq!(opt.step, 1);
        assert_eq!(opt.state_tensors().len(), 2);
    }
}
