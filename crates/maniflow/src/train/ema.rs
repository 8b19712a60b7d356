//! Exponential moving average of the weights with the warm-up of Diffusion Policy's `EMAModel`:
//! `decay(k) = 1 - (1 + (k - 1) / inv_gamma)^(-power)`, 0 for the first two updates (k = 0, 1),
//! clipped to [0, max_decay]. The EMA network is the consistency teacher and the shipped policy.

use std::collections::BTreeMap;

use burn::module::{Module, Param};
use burn::tensor::Tensor;

use crate::weights::{map_paths, visit_paths, MapPath, VisitPath};

/// EMA warm-up settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EmaSchedule {
    /// Inverse multiplicative factor of the warm-up.
    pub inv_gamma: f64,
    /// Exponent of the warm-up.
    pub power: f64,
    /// Upper bound.
    pub max_decay: f64,
}

impl EmaSchedule {
    /// Decay used at the update after optimiser step number `k` (0-based).
    pub fn decay(&self, k: usize) -> f64 {
        let step = k.saturating_sub(1) as f64;
        if step <= 0.0 {
            return 0.0;
        }
        let value = 1.0 - (1.0 + step / self.inv_gamma).powf(-self.power);
        value.clamp(0.0, self.max_decay)
    }
}

/// Collects a module's float parameters (on the plain device) by path.
struct Grab(BTreeMap<String, Tensor<1>>);

impl VisitPath for Grab {
    fn visit<const D: usize>(&mut self, path: &str, param: &Param<Tensor<D>>) {
        let t = param.val().inner();
        let n = t.shape().num_elements();
        self.0.insert(path.to_string(), t.reshape([n]));
    }
}

struct Blend<'a> {
    online: &'a BTreeMap<String, Tensor<1>>,
    decay: f64,
}

impl MapPath for Blend<'_> {
    fn map<const D: usize>(&mut self, name: &str, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let online = self
            .online
            .get(name)
            .unwrap_or_else(|| panic!("EMA and online networks differ at `{name}`"))
            .clone();
        let decay = self.decay;
        param.map(|ema| {
            let dims = ema.dims();
            ema * decay + online.reshape(dims) * (1.0 - decay)
        })
    }
}

/// `ema <- decay * ema + (1 - decay) * online`, parameter by parameter (matched by path).
/// `ema` lives on the plain device; `online` may be on the autodiff device.
pub fn update<M: Module>(ema: M, online: &M, decay: f64) -> M {
    let grab = visit_paths(online, Grab(BTreeMap::new()));
    map_paths(
        ema,
        Blend {
            online: &grab.0,
            decay,
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::{Linear, LinearConfig};
    use burn::tensor::Device;

    #[test]
    fn decay_at_steps_0_1_10_1000() {
        let s = EmaSchedule {
            inv_gamma: 1.0,
            power: 0.75,
            max_decay: 0.9999,
        };
        assert_eq!(s.decay(0), 0.0);
        assert_eq!(s.decay(1), 0.0);
        assert!((s.decay(10) - (1.0 - 10f64.powf(-0.75))).abs() < 1e-12);
        assert!((s.decay(1000) - (1.0 - 1000f64.powf(-0.75))).abs() < 1e-12);
        assert!((s.decay(1000) - 0.994_377).abs() < 1e-6);
        assert_eq!(s.decay(usize::MAX / 2), 0.9999);
    }

    #[test]
    fn update_blends_parameters() {
        let device = Device::flex();
        let a: Linear = LinearConfig::new(2, 2).init(&device);
        let b: Linear = LinearConfig::new(2, 2).init(&device);
        let wa = a.weight.val();
        let wb = b.weight.val();
        let mixed = update(a, &b, 0.25);
        let expected = wa * 0.25 + wb * 0.75;
        assert!(
            (mixed.weight.val() - expected)
                .abs()
                .max()
                .into_scalar::<f32>()
                < 1e-7
        );
    }
}
