//! MeanFlow (Geng et al. 2025): the network learns the *average* velocity over an interval,
//! `u(x_t, t, s) = 1/s * integral of v(x_tau, tau) over [t, t + s]`, so that one step
//! `x1 = x0 + u(x0, 0, 1)` follows the flow map from noise to data (which can stay multimodal),
//! not the conditional mean that a one-step ManiFlow target converges to.
//!
//! In this crate's convention (t = 0 noise, t = 1 data, `x_t = (1 - t) x0 + t x1`,
//! `v = x1 - x0`, step input `s = r - t`), differentiating `s u = integral` along the path with
//! r fixed gives the MeanFlow identity `u = v + s du/dt`, where the total derivative
//! `du/dt = v . du/dx + du/dt - du/ds` is a Jacobian-vector product of the network along
//! `(x, t, s)` direction `(v, 1, -1)`, computed exactly by forward-mode propagation
//! ([`Ditx::jvp`](crate::nn::ditx::Ditx::jvp), `nn/jvp.rs`) on the online network with its
//! current weights, without gradient (the target is a stop-gradient, as in the paper).
//! Rows with `s = 0` are plain flow matching. The loss is MeanFlow's adaptive weighting of the
//! per-row squared error, `sg(1 / (err + eps)^p) * err`.
//!
//! Sampling is Euler with the step size as step input (`x <- x + h u(x, t_i, h)`), as ManiFlow's.

use burn::module::Module;
use burn::tensor::Tensor;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use super::sampling::euler_sample;
use super::standard_normal;
use super::time_sampler::{TimeSampler, TimeSamplerKind, TimeSamplerParams};
use super::{
    column, regress, straight_path, CachedNetwork, DtMode, LossInputs, LossPart, LossParts,
    Objective, ObjectiveSettings, ObjectiveSpec, Regression,
};
use crate::error::{Error, Result};
use crate::nn::ditx::Ditx;
use crate::nn::trunk::{Context, Trunk};

/// Settings of MeanFlow (`[objective]` with `kind = "meanflow"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MeanFlowConfig {
    /// Fraction of rows trained on an interval (`r > t`); the rest are flow matching (`r = t`).
    /// The paper's best: 0.25.
    pub mean_ratio: f64,
    /// Logit-normal location of both time draws; t and r are their minimum and maximum. The
    /// paper's (-0.4, 1.0) mirrored into this crate's time direction (t = 1 is data here).
    pub lognorm_m: f64,
    /// Logit-normal scale.
    pub lognorm_s: f64,
    /// Power p of the adaptive loss weight `1 / (err + eps)^p` (0 = plain squared error; the
    /// paper uses 1).
    pub weight_power: f64,
    /// eps of the adaptive loss weight (the paper's 1e-3).
    pub weight_eps: f64,
}

impl Default for MeanFlowConfig {
    fn default() -> Self {
        Self {
            mean_ratio: 0.25,
            lognorm_m: 0.4,
            lognorm_s: 1.0,
            weight_power: 1.0,
            weight_eps: 1e-3,
        }
    }
}

impl MeanFlowConfig {
    fn sampler_params(&self) -> TimeSamplerParams {
        TimeSamplerParams {
            beta_alpha: 1.0,
            beta_beta: 1.0,
            beta_scale: 1.0,
            lognorm_m: self.lognorm_m,
            lognorm_s: self.lognorm_s,
            mode_s: 1.0,
            discrete_steps: 1,
        }
    }
}

impl ObjectiveSettings for MeanFlowConfig {
    fn validate(&self) -> Result<()> {
        if !(0.0..=1.0).contains(&self.mean_ratio) {
            return Err(Error::config(
                "objective.mean_ratio",
                format!("must be in [0, 1], got {}", self.mean_ratio),
            ));
        }
        self.sampler_params().validate()?;
        if !(self.weight_power.is_finite() && (0.0..=2.0).contains(&self.weight_power)) {
            return Err(Error::config(
                "objective.weight_power",
                format!("must be in [0, 2], got {}", self.weight_power),
            ));
        }
        if !(self.weight_eps.is_finite() && self.weight_eps > 0.0) {
            return Err(Error::config(
                "objective.weight_eps",
                format!("must be positive, got {}", self.weight_eps),
            ));
        }
        Ok(())
    }
}

/// The random draws of one MeanFlow batch: flow rows first, then interval rows.
#[derive(Debug, Clone, PartialEq)]
pub struct MeanFlowDraws {
    /// Noise x0, `[batch * chunk_len]`.
    pub noise: Vec<f32>,
    /// Start time t of each row.
    pub t: Vec<f32>,
    /// Interval length s = r - t of each row (0 on the first `n_flow` rows).
    pub s: Vec<f32>,
    /// Rows trained by flow matching.
    pub n_flow: usize,
}

/// Where the rows of an interval target start and how long they are: the points `x_t`, times
/// `t`, the network's step input `step` and the interval lengths `s` of the whole batch
/// (`[batch, horizon, action_dim]` / `[batch]`), and the derivative of the step input along the
/// path with the interval's end fixed (`-1` when the step input is the length, `0` when it is
/// the end time).
pub(crate) struct Interval<'a> {
    pub x_t: &'a Tensor<3>,
    pub t: &'a Tensor<1>,
    pub step: &'a Tensor<1>,
    pub s: &'a Tensor<1>,
    pub step_dot: f64,
}

/// MeanFlow's regression targets: `v` on the first `from` rows (flow matching), and on the rest
/// the average velocity over their interval, `v + s du/dt`, with `du/dt` the JVP of `net`
/// (no gradient) along `(x, t, step input)` direction `(v, 1, step_dot)`. Used by MeanFlow
/// and by ManiFlow's `consistency_target = "meanflow"`.
///
/// # Shapes
/// - v: `[batch, horizon, action_dim]` -> `[batch, horizon, action_dim]`
pub(crate) fn interval_targets(
    net: &Ditx,
    context: &Context,
    at: Interval<'_>,
    v: Tensor<3>,
    from: usize,
) -> Tensor<3> {
    let b = v.dims()[0];
    if from >= b {
        return v;
    }
    let m = b - from;
    let rows3 = |x: &Tensor<3>| x.clone().narrow(0, from, m);
    let rows1 = |x: &Tensor<1>| x.clone().narrow(0, from, m);
    let ones = Tensor::<1>::ones([m], &v.device());
    let dudt = net
        .jvp(
            rows3(at.x_t),
            rows1(at.t),
            rows1(at.step),
            context.rows(from, m),
            rows3(&v),
            ones.clone(),
            ones * at.step_dot,
        )
        .tangent;
    let interval = rows3(&v) + dudt * rows1(at.s).reshape([m, 1, 1]);
    Tensor::cat(vec![v.narrow(0, 0, from), interval], 0)
}

/// The MeanFlow objective.
#[derive(Debug, Clone)]
pub struct MeanFlowObjective {
    cfg: MeanFlowConfig,
    time: TimeSampler,
}

impl MeanFlowObjective {
    /// The draws of a batch of `batch` rows of `chunk_len` action values, from `seed`.
    pub fn draw(&self, seed: u64, batch: usize, chunk_len: usize) -> MeanFlowDraws {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let n_mean = (batch as f64 * self.cfg.mean_ratio).round() as usize;
        let n_flow = batch - n_mean.min(batch);
        let (mut t, mut s) = (Vec::with_capacity(batch), Vec::with_capacity(batch));
        for row in 0..batch {
            let a = self.time.sample(&mut rng);
            if row < n_flow {
                t.push(a as f32);
                s.push(0.0);
            } else {
                let b = self.time.sample(&mut rng);
                let (lo, hi) = if a <= b { (a, b) } else { (b, a) };
                t.push(lo as f32);
                s.push((hi - lo) as f32);
            }
        }
        // Keep the noise stream independent of how many time draws were made.
        let mut noise_rng = rand::rngs::StdRng::seed_from_u64(rng.random());
        let noise = standard_normal(&mut noise_rng, batch * chunk_len);
        MeanFlowDraws {
            noise,
            t,
            s,
            n_flow,
        }
    }

    /// Network inputs and targets of one batch on the plain device: `(x_t, t, s, target)`.
    /// The interval rows' target `v + s du/dt` comes from the JVP of `net` (no gradient).
    ///
    /// # Shapes
    /// - context: `[batch, context_len, token_dim]`, actions: `[batch, horizon, action_dim]`
    pub fn inputs_and_targets(
        &self,
        net: Trunk<'_>,
        context: Context,
        actions: Tensor<3>,
        draws: &MeanFlowDraws,
    ) -> (Tensor<3>, Tensor<1>, Tensor<1>, Tensor<3>) {
        let device = actions.device();
        let (x0, t, x_t) = straight_path(&draws.noise, &draws.t, &actions);
        let s = column(&draws.s, &device);
        let v = actions - x0;
        let target = if draws.n_flow == v.dims()[0] {
            v
        } else {
            let Trunk::Ditx(net) = net else {
                unreachable!("config validation refuses MeanFlow on a network without a step input")
            };
            let interval = Interval {
                x_t: &x_t,
                t: &t,
                step: &s,
                s: &s,
                step_dot: -1.0,
            };
            interval_targets(net, &context, interval, v, draws.n_flow)
        };
        (x_t, t, s, target)
    }

    /// The adaptively weighted loss parts `flow` (rows with s = 0) and `mean` (intervals) of
    /// predictions against targets; each row's error is its mean squared error.
    pub fn loss_parts(&self, pred: Tensor<3>, target: Tensor<3>, n_flow: usize) -> LossParts {
        let [b, h, a] = pred.dims();
        let err = (pred - target).square().reshape([b, h * a]).mean_dim(1);
        let weight =
            (err.clone().detach() + self.cfg.weight_eps).powf_scalar(-self.cfg.weight_power);
        let weighted = (err * weight).reshape([b]);
        let part = |name: &'static str, from: usize, n: usize| LossPart {
            name,
            mean: if n == 0 {
                weighted.zeros_like().sum()
            } else {
                weighted.clone().narrow(0, from, n).mean()
            },
            count: n * h * a,
        };
        LossParts {
            parts: vec![part("flow", 0, n_flow), part("mean", n_flow, b - n_flow)],
        }
    }
}

impl Objective for MeanFlowObjective {
    fn kind(&self) -> &'static str {
        "meanflow"
    }

    fn loss_names(&self) -> &'static [&'static str] {
        &["flow", "mean"]
    }

    /// Draws noise, t and s from `seed`, builds the targets with the online network's JVP
    /// (current weights, no gradient), and regresses the online network onto them.
    fn loss(&self, inputs: LossInputs<'_>) -> LossParts {
        let (pred, target, n_flow) = regress(inputs, |batch| {
            let [b, h, a] = batch.dims();
            let draws = self.draw(batch.seed, b, h * a);
            // The online network's current weights, off the autodiff graph.
            let frozen = match batch.online {
                Trunk::Ditx(net) => net.valid(),
                Trunk::Unet(_) => {
                    unreachable!(
                        "config validation refuses MeanFlow on a network without a step input"
                    )
                }
            };
            let (x, t, step, target) = self.inputs_and_targets(
                Trunk::Ditx(&frozen),
                batch.context.detached(),
                batch.actions,
                &draws,
            );
            (Regression { x, t, step, target }, draws.n_flow)
        });
        self.loss_parts(pred, target, n_flow)
    }

    fn trains_with_prefix(&self) -> bool {
        true
    }

    fn samples_velocity(&self) -> bool {
        true
    }

    fn sample(&self, net: &mut CachedNetwork<'_>, x0: Tensor<3>, steps: usize) -> Tensor<3> {
        euler_sample(net, x0, steps, DtMode::Relative)
    }
}

impl ObjectiveSpec for MeanFlowObjective {
    type Settings = MeanFlowConfig;

    fn new(s: &MeanFlowConfig) -> Self {
        Self {
            cfg: s.clone(),
            time: TimeSampler::from_params(TimeSamplerKind::Lognorm, &s.sampler_params()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Device;
    use burn::tensor::TensorData;

    fn objective(mean_ratio: f64) -> MeanFlowObjective {
        MeanFlowObjective::new(&MeanFlowConfig {
            mean_ratio,
            ..MeanFlowConfig::default()
        })
    }

    #[test]
    fn draws_put_flow_rows_first_and_intervals_inside_the_unit_interval() {
        let d = objective(0.25).draw(3, 8, 5);
        assert_eq!(d.n_flow, 6);
        assert_eq!(d.noise.len(), 40);
        assert!(d.s[..6].iter().all(|&s| s == 0.0));
        for i in 6..8 {
            assert!(
                d.s[i] > 0.0 && d.t[i] >= 0.0 && d.t[i] + d.s[i] <= 1.0,
                "{d:?}"
            );
        }
        assert_eq!(d, objective(0.25).draw(3, 8, 5), "draws are seeded");
    }

    /// Flow rows get `v = x1 - x0`; interval rows get `v + s du/dt`, checked against the total
    /// derivative of a perturbed DiT-X computed independently, by central differences of its
    /// forward pass along (x, t, s) direction (v, 1, -1).
    #[test]
    fn interval_targets_are_v_plus_s_times_the_total_derivative() {
        let device = Device::flex();
        let net = crate::flow::test_nets::perturbed_net(2, &device);
        let draws = MeanFlowDraws {
            noise: vec![0.5, -1.0, 1.5, 0.2],
            t: vec![0.3, 0.2],
            s: vec![0.0, 0.6],
            n_flow: 1,
        };
        let actions = Tensor::<3>::from_data(
            TensorData::new(vec![1.0f32, 0.0, -1.0, 2.0], [2, 1, 2]),
            &device,
        );
        let ctx = Tensor::<3>::ones([2, 1, 3], &device);
        let (x_t, t, s, target) = objective(0.5).inputs_and_targets(
            Trunk::Ditx(&net),
            Context::from_tokens(ctx.clone()),
            actions,
            &draws,
        );
        let target = target.into_data().try_to_vec::<f32>().unwrap();
        // Flow row: target v = x1 - x0.
        assert!((target[0] - 0.5).abs() < 1e-6 && (target[1] - 1.0).abs() < 1e-6);
        // Interval row: v = (-2.5, 1.8); d/de u(x_t + e v, t + e, s - e) by central differences.
        let v = Tensor::<3>::from_floats([[[-2.5f32, 1.8]]], &device);
        let row = |x: Tensor<3>| x.narrow(0, 1, 1);
        let at = |e: f64| {
            net.forward(
                row(x_t.clone()) + v.clone() * e,
                t.clone().narrow(0, 1, 1) + e,
                s.clone().narrow(0, 1, 1) - e,
                row(ctx.clone()),
                None,
            )
        };
        let eps = 1e-3;
        let dudt = ((at(eps) - at(-eps)) / (2.0 * eps))
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        for (k, v_k) in [-2.5f32, 1.8].into_iter().enumerate() {
            let want = v_k + 0.6 * dudt[k];
            assert!(
                (target[2 + k] - want).abs() < 2e-3,
                "channel {k}: {} vs {want}",
                target[2 + k]
            );
        }
    }

    #[test]
    fn adaptive_weight_divides_each_rows_error() {
        let device = Device::flex();
        let obj = MeanFlowObjective::new(&MeanFlowConfig {
            weight_power: 1.0,
            weight_eps: 1.0,
            ..MeanFlowConfig::default()
        });
        let pred = Tensor::<3>::from_data(
            TensorData::new(vec![1.0f32, 1.0, 3.0, 3.0], [2, 1, 2]),
            &device,
        );
        let parts = obj.loss_parts(pred, Tensor::zeros([2, 1, 2], &device), 1);
        // Row errors 1 and 9: weighted 1 / (1 + 1) and 9 / (9 + 1).
        let values = parts.values();
        assert_eq!(values[0].0, "flow");
        assert!((values[0].1 - 0.5).abs() < 1e-6, "{values:?}");
        assert!((values[1].1 - 0.9).abs() < 1e-6, "{values:?}");
        let plain = MeanFlowObjective::new(&MeanFlowConfig {
            weight_power: 0.0,
            ..MeanFlowConfig::default()
        });
        let pred = Tensor::<3>::from_data(
            TensorData::new(vec![1.0f32, 1.0, 3.0, 3.0], [2, 1, 2]),
            &device,
        );
        let values = plain
            .loss_parts(pred, Tensor::zeros([2, 1, 2], &device), 1)
            .values();
        assert!((values[0].1 - 1.0).abs() < 1e-6 && (values[1].1 - 9.0).abs() < 1e-6);
    }

    #[test]
    fn bad_settings_name_their_key() {
        for (cfg, key) in [
            (
                MeanFlowConfig {
                    mean_ratio: 1.5,
                    ..MeanFlowConfig::default()
                },
                "objective.mean_ratio",
            ),
            (
                MeanFlowConfig {
                    weight_power: f64::NAN,
                    ..MeanFlowConfig::default()
                },
                "objective.weight_power",
            ),
            (
                MeanFlowConfig {
                    weight_eps: 0.0,
                    ..MeanFlowConfig::default()
                },
                "objective.weight_eps",
            ),
        ] {
            let e = cfg.validate().unwrap_err().to_string();
            assert!(e.contains(key), "{e}");
        }
    }
}
