//! ManiFlow's consistency flow training objective (paper section "Consistency Flow Training").
//!
//! Notation: x0 ~ N(0, I) noise, x1 the normalised action chunk, x_t = (1 - t) x0 + t x1.
//! The first `flow_batch_ratio` of each batch trains instantaneous velocity by flow matching
//! (dt = 0, target x1 - x0); the rest trains self-consistency: the EMA teacher predicts the
//! average velocity from t1 = min(t + dt, 1) over dt, extrapolates to x1_hat = x_t1 + (1 - t1) v1,
//! and the online network at (x_t, t, dt) regresses (x1_hat - x_t) / (1 - t).
//!
//! With `prediction = "sample"` the networks output the chunk a step lands on instead of the
//! average velocity (`u = (out - x_t) / (1 - t)`): flow rows regress x1 itself, consistency rows
//! the teacher's `x1_hat` (its output, or `x_t1 = x1` where `t1 = 1`), and sampling follows the
//! implied velocity. The same targets, weighted by `(1 - t)^2`: at high noise a regression
//! target, which makes DiT-X read the object's position (docs/notes/metaworld.md, issue 12).

use burn::module::Module;
use burn::tensor::Tensor;
use rand::{Rng, SeedableRng};

use serde::{Deserialize, Serialize};

use super::flow_matching::FlowPrediction;
use super::meanflow::{interval_targets, Interval};
use super::sampling::{euler_sample, euler_sample_predicted_chunks, DtMode};
use super::standard_normal;
use super::time_sampler::{sampler_settings, TimeSampler, TimeSamplerKind, TimeSamplerParams};
use super::CachedNetwork;
use super::{
    column, interpolate, regress, straight_path, two_part_mse, LossInputs, LossParts, Objective,
    ObjectiveSettings, ObjectiveSpec, Regression,
};
use crate::checks::{finite, positive, unit_interval};
use crate::error::{Error, Result};
use crate::nn::trunk::{Context, Trunk};

sampler_settings! {
    /// Settings of the ManiFlow objective (`[objective]` with `kind = "maniflow"`, SPEC section
    /// 2).
    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields, default)]
    pub struct ConsistencyFlowConfig {
        /// Fraction of each batch used for flow matching (the first rows).
        pub flow_batch_ratio: f64,
        /// Fraction used for consistency training (the last rows).
        pub consistency_batch_ratio: f64,
        /// T of the discrete consistency time grid.
        pub denoise_timesteps: usize,
        /// Time sampler of the flow-matching part.
        pub t_sampler_flow: TimeSamplerKind,
        /// Time sampler of the consistency part.
        pub t_sampler_consistency: TimeSamplerKind,
        /// How dt is fed to the network.
        pub dt_mode: DtMode,
    } {
        /// Target of the consistency rows: `teacher` (ManiFlow's, the paper's) or `meanflow`.
        pub consistency_target: ConsistencyTarget,
        /// What the network outputs: the average velocity (the paper's) or the chunk it leads
        /// to (`sample`; with the `teacher` target only).
        pub prediction: FlowPrediction,
    }
}

/// Where the consistency rows of a ManiFlow batch get their regression target.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ConsistencyTarget {
    /// ManiFlow's (the paper's): the EMA teacher's average velocity from `t1 = min(t + dt, 1)`,
    /// extrapolated to `x1_hat`, regressed as `(x1_hat - x_t) / (1 - t)`. At one step (t = 0,
    /// dt = 1) its optimum is the conditional mean of the actions.
    Teacher,
    /// MeanFlow's (Geng et al. 2025): the average velocity over `[t, t + s]` with
    /// `s = min(dt, 1 - t)`, through the identity `u = v + s du/dt`; `du/dt` is the total
    /// derivative along the path with the interval's end fixed, a Jacobian-vector product of the
    /// online network's current weights (no gradient). Its optimum is the flow map, which can
    /// keep several modes at one step. Needs DiT-X.
    Meanflow,
}

impl Default for ConsistencyFlowConfig {
    fn default() -> Self {
        sampler_settings!(@defaults Self {
            flow_batch_ratio: 0.75,
            consistency_batch_ratio: 0.25,
            denoise_timesteps: 10,
            t_sampler_flow: TimeSamplerKind::Beta,
            t_sampler_consistency: TimeSamplerKind::Discrete,
            dt_mode: DtMode::Relative,
            consistency_target: ConsistencyTarget::Teacher,
            prediction: FlowPrediction::Velocity,
        })
    }
}

impl ConsistencyFlowConfig {
    /// The parameters of both time samplers.
    pub fn sampler_params(&self) -> TimeSamplerParams {
        self.time_sampler_params(self.denoise_timesteps)
    }
}

impl ObjectiveSettings for ConsistencyFlowConfig {
    fn validate(&self) -> Result<()> {
        finite("objective.flow_batch_ratio", self.flow_batch_ratio)?;
        finite(
            "objective.consistency_batch_ratio",
            self.consistency_batch_ratio,
        )?;
        self.sampler_params().validate()?;
        unit_interval("objective.flow_batch_ratio", self.flow_batch_ratio, true)?;
        unit_interval(
            "objective.consistency_batch_ratio",
            self.consistency_batch_ratio,
            true,
        )?;
        if (self.flow_batch_ratio + self.consistency_batch_ratio - 1.0).abs() > 1e-9 {
            return Err(Error::config(
                "objective.consistency_batch_ratio",
                format!(
                    "flow_batch_ratio + consistency_batch_ratio must be 1, got {}",
                    self.flow_batch_ratio + self.consistency_batch_ratio
                ),
            ));
        }
        positive("objective.denoise_timesteps", self.denoise_timesteps)?;
        if self.prediction == FlowPrediction::Sample
            && self.consistency_target == ConsistencyTarget::Meanflow
        {
            return Err(Error::config(
                "objective.prediction",
                "\"sample\" works with consistency_target = \"teacher\" only (MeanFlow's \
                 target is an average velocity)",
            ));
        }
        Ok(())
    }
}

/// Random draws of one training step, made on the CPU from a seeded RNG.
#[derive(Debug, Clone)]
pub struct ObjectiveDraws {
    /// Noise x0 for every row, `[batch * horizon * action_dim]`.
    pub noise: Vec<f32>,
    /// t of every row (flow rows first, then consistency rows).
    pub t: Vec<f32>,
    /// dt of every row (0 for flow rows).
    pub dt: Vec<f32>,
    /// Number of flow-matching rows.
    pub n_flow: usize,
}

/// The ManiFlow objective: flow matching on part of the batch, consistency training on the rest.
#[derive(Debug, Clone)]
pub struct ConsistencyFlowObjective {
    /// Objective settings.
    pub cfg: ConsistencyFlowConfig,
    flow_t: TimeSampler,
    ct_t: TimeSampler,
}

impl ConsistencyFlowObjective {
    /// Builds the objective from its settings.
    pub fn new(cfg: &ConsistencyFlowConfig) -> Self {
        Self {
            cfg: cfg.clone(),
            flow_t: TimeSampler::from_config(cfg.t_sampler_flow, cfg),
            ct_t: TimeSampler::from_config(cfg.t_sampler_consistency, cfg),
        }
    }

    /// Number of flow-matching rows in a batch of `batch` (the rest are consistency rows).
    pub fn flow_rows(&self, batch: usize) -> usize {
        ((batch as f64) * self.cfg.flow_batch_ratio).floor() as usize
    }

    /// Draws noise, t and dt for a batch.
    pub fn draw<R: Rng>(&self, rng: &mut R, batch: usize, chunk_len: usize) -> ObjectiveDraws {
        let n_flow = self.flow_rows(batch);
        let mut t: Vec<f32> = self
            .flow_t
            .sample_n(rng, n_flow)
            .into_iter()
            .map(|x| x as f32)
            .collect();
        t.extend(
            self.ct_t
                .sample_n(rng, batch - n_flow)
                .into_iter()
                .map(|x| x as f32),
        );
        let mut dt = vec![0.0f32; n_flow];
        dt.extend((n_flow..batch).map(|_| rng.random::<f32>()));
        let noise = standard_normal(rng, batch * chunk_len);
        ObjectiveDraws {
            noise,
            t,
            dt,
            n_flow,
        }
    }

    /// The step-size input the teacher sees at (t1, dt): dt, or t1 + dt in absolute mode
    /// (unclipped, as the reference's target_t_next).
    fn dt_input(&self, t: f32, dt: f32) -> f32 {
        match self.cfg.dt_mode {
            DtMode::Relative => dt,
            DtMode::Absolute => t + dt,
        }
    }

    /// Network inputs and regression targets for a batch (no gradient flows into the targets).
    ///
    /// `actions` are the normalised chunks `[batch, horizon, action_dim]` on the plain (inner)
    /// device; `teacher_ctx` the context tokens for the teacher on that device.
    ///
    /// Returns `(x_t, t, dt_input, target)`, all on the plain device.
    pub fn inputs_and_targets(
        &self,
        teacher: Trunk<'_>,
        teacher_ctx: Context,
        actions: Tensor<3>,
        draws: &ObjectiveDraws,
    ) -> (Tensor<3>, Tensor<1>, Tensor<1>, Tensor<3>) {
        let b = actions.dims()[0];
        let device = actions.device();
        let nf = draws.n_flow;
        let nc = b - nf;
        let (x0, t, x_t) = straight_path(&draws.noise, &draws.t, &actions);
        let t3 = t.clone().reshape([b, 1, 1]);

        // The online network's step input: dt, or in absolute mode the clipped end time
        // min(t + dt, 1) (the reference feeds its clipped t_next; for flow rows dt = 0, so t).
        let dt_in: Vec<f32> = (0..b)
            .map(|i| match self.cfg.dt_mode {
                DtMode::Relative => draws.dt[i],
                DtMode::Absolute => (draws.t[i] + draws.dt[i]).min(1.0),
            })
            .collect();
        let sample = self.cfg.prediction == FlowPrediction::Sample;
        let mut targets = Vec::new();
        if nf > 0 {
            let x1 = actions.clone().narrow(0, 0, nf);
            targets.push(if sample {
                x1
            } else {
                x1 - x0.clone().narrow(0, 0, nf)
            });
        }
        if nc > 0 {
            // Consistency rows: teacher step from t1 = min(t + dt, 1) with the same dt.
            let t_ct = &draws.t[nf..];
            let dt_ct = &draws.dt[nf..];
            let t1: Vec<f32> = t_ct
                .iter()
                .zip(dt_ct)
                .map(|(t, d)| (t + d).min(1.0))
                .collect();
            let teacher_dt: Vec<f32> = t1
                .iter()
                .zip(dt_ct)
                .map(|(t1, d)| self.dt_input(*t1, *d))
                .collect();
            let t1_col = column(&t1, &device);
            let x0c = x0.narrow(0, nf, nc);
            let x1c = actions.narrow(0, nf, nc);
            let x_t1 = interpolate(x0c, x1c, t1_col.clone().reshape([nc, 1, 1]));
            let out = teacher.forward(
                x_t1.clone(),
                t1_col.clone(),
                column(&teacher_dt, &device),
                &teacher_ctx.rows(nf, nc),
            );
            let one_minus_t1 = t1_col.neg().add_scalar(1.0).reshape([nc, 1, 1]);
            if sample {
                // The teacher's landing point, or x_t1 itself (= x1) where t1 = 1, as the
                // velocity form's `x_t1 + 0 * v1`.
                let inside = one_minus_t1.greater_elem(0.0).float();
                let x1_hat = out * inside.clone() + x_t1 * inside.neg().add_scalar(1.0);
                targets.push(x1_hat);
            } else {
                let x1_hat = x_t1 + out * one_minus_t1;
                let x_tc = x_t.clone().narrow(0, nf, nc);
                let one_minus_t = t3.narrow(0, nf, nc).neg().add_scalar(1.0).clamp_min(1e-4);
                targets.push((x1_hat - x_tc) / one_minus_t);
            }
        }
        (x_t, t, column(&dt_in, &device), Tensor::cat(targets, 0))
    }

    /// As [`inputs_and_targets`](Self::inputs_and_targets) with the MeanFlow target on the
    /// consistency rows ([`ConsistencyTarget::Meanflow`]): their interval is `s = min(dt, 1 - t)`
    /// (so that it ends inside the unit interval, as every inference step does), fed as the step
    /// input (`t + s` in absolute mode), and their target is `v + s du/dt`, the JVP of `net`
    /// along `(x, t, step input)` direction `(v, 1, -1)` (`(v, 1, 0)` in absolute mode, where
    /// the step input is the end time itself).
    ///
    /// `net` is the online network's current weights on the plain device.
    pub fn meanflow_inputs_and_targets(
        &self,
        net: &crate::nn::ditx::Ditx,
        context: Context,
        actions: Tensor<3>,
        draws: &ObjectiveDraws,
    ) -> (Tensor<3>, Tensor<1>, Tensor<1>, Tensor<3>) {
        let b = actions.dims()[0];
        let device = actions.device();
        let nf = draws.n_flow;
        let (x0, t, x_t) = straight_path(&draws.noise, &draws.t, &actions);
        let v = actions - x0;
        let s: Vec<f32> = (0..b)
            .map(|i| draws.dt[i].min(1.0 - draws.t[i]).max(0.0))
            .collect();
        let step_in: Vec<f32> = (0..b)
            .map(|i| match self.cfg.dt_mode {
                DtMode::Relative => s[i],
                DtMode::Absolute => draws.t[i] + s[i],
            })
            .collect();
        let step_in = column(&step_in, &device);
        let step_dot = match self.cfg.dt_mode {
            DtMode::Relative => -1.0,
            DtMode::Absolute => 0.0,
        };
        let target = interval_targets(
            net,
            &context,
            Interval {
                x_t: &x_t,
                t: &t,
                step: &step_in,
                s: &column(&s, &device),
                step_dot,
            },
            v,
            nf,
        );
        (x_t, t, step_in, target)
    }

    /// The loss of one batch on given draws (the seam the training-parity fixtures inject the
    /// reference's draws through): builds the targets with the teacher (or, with the MeanFlow
    /// target, the online network's JVP; no gradient either way) and regresses the online
    /// network's output onto them. Returns the loss parts and the regression target
    /// `[batch, horizon, action_dim]` on the training device.
    ///
    /// # Panics
    /// If `draws` was not made for this batch (its lengths differ from the batch's rows and
    /// chunk size).
    pub fn loss_with_draws(
        &self,
        inputs: LossInputs<'_>,
        draws: &ObjectiveDraws,
    ) -> (LossParts, Tensor<3>) {
        let [b, h, a] = inputs.actions.dims();
        assert!(
            draws.t.len() == b
                && draws.dt.len() == b
                && draws.noise.len() == b * h * a
                && draws.n_flow <= b,
            "objective draws for another batch shape (batch {b}, chunk {h} x {a})"
        );
        let (pred, target, n_flow) = regress(inputs, |batch| {
            let context = batch.context.detached();
            let (x, t, step, target) = match self.cfg.consistency_target {
                ConsistencyTarget::Teacher => {
                    self.inputs_and_targets(batch.teacher, context, batch.actions, draws)
                }
                ConsistencyTarget::Meanflow => {
                    // The online network's current weights, off the autodiff graph.
                    let Trunk::Ditx(online) = batch.online else {
                        unreachable!(
                            "config validation refuses ManiFlow on a network without a step input"
                        )
                    };
                    self.meanflow_inputs_and_targets(&online.valid(), context, batch.actions, draws)
                }
            };
            (Regression { x, t, step, target }, draws.n_flow)
        });
        (self.loss_parts(pred, target.clone(), n_flow), target)
    }

    /// The flow and consistency parts: the mean squared error of `pred` vs `target` over the
    /// first `n_flow` rows and over the rest.
    ///
    /// # Shapes
    /// - pred, target: `[batch, horizon, action_dim]`
    pub fn loss_parts(&self, pred: Tensor<3>, target: Tensor<3>, n_flow: usize) -> LossParts {
        two_part_mse(pred, target, ["flow", "ct"], n_flow)
    }
}

impl Objective for ConsistencyFlowObjective {
    fn kind(&self) -> &'static str {
        "maniflow"
    }

    fn loss_names(&self) -> &'static [&'static str] {
        &["flow", "ct"]
    }

    /// Draws noise, t and dt from `seed` and computes [`ConsistencyFlowObjective::loss_with_draws`].
    fn loss(&self, inputs: LossInputs<'_>) -> LossParts {
        let [b, h, a] = inputs.actions.dims();
        let mut rng = rand::rngs::StdRng::seed_from_u64(inputs.seed);
        let draws = self.draw(&mut rng, b, h * a);
        self.loss_with_draws(inputs, &draws).0
    }

    fn trains_with_prefix(&self) -> bool {
        true
    }

    fn samples_velocity(&self) -> bool {
        self.cfg.prediction == FlowPrediction::Velocity
    }

    fn sample(&self, net: &mut CachedNetwork<'_>, x0: Tensor<3>, steps: usize) -> Tensor<3> {
        match self.cfg.prediction {
            FlowPrediction::Velocity => euler_sample(net, x0, steps, self.cfg.dt_mode),
            FlowPrediction::Sample => {
                let mode = self.cfg.dt_mode;
                euler_sample_predicted_chunks(net, x0, steps, move |t_i, dt| match mode {
                    DtMode::Relative => dt,
                    DtMode::Absolute => t_i + dt,
                })
            }
        }
    }
}

impl ObjectiveSpec for ConsistencyFlowObjective {
    type Settings = ConsistencyFlowConfig;

    fn new(settings: &ConsistencyFlowConfig) -> Self {
        ConsistencyFlowObjective::new(settings)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::flow::test_nets::constant_velocity_net;
    use burn::module::Module;
    use burn::tensor::Device;
    use burn::tensor::TensorData;

    /// With `consistency_target = "meanflow"` the consistency rows' target is `v + s du/dt`
    /// with `s = min(dt, 1 - t)`, checked against central differences of a perturbed DiT-X's
    /// forward pass along (x, t, step input) direction (v, 1, -1) in relative mode and (v, 1, 0)
    /// in absolute mode; flow rows keep `v`.
    #[test]
    fn meanflow_consistency_targets_are_v_plus_s_times_the_total_derivative() {
        let device = Device::flex();
        let net = crate::flow::test_nets::perturbed_net(4, &device);
        // Row 0: flow. Row 1: consistency at t = 0.2 with dt = 0.9, so s = 0.8.
        let draws = ObjectiveDraws {
            noise: vec![0.5, -1.0, 1.5, 0.2],
            t: vec![0.3, 0.2],
            dt: vec![0.0, 0.9],
            n_flow: 1,
        };
        let actions = || {
            Tensor::<3>::from_data(
                TensorData::new(vec![1.0f32, 0.0, -1.0, 2.0], [2, 1, 2]),
                &device,
            )
        };
        let ctx = Tensor::<3>::ones([2, 1, 3], &device);
        for (mode, step_in, step_dot) in
            [(DtMode::Relative, 0.8, -1.0), (DtMode::Absolute, 1.0, 0.0)]
        {
            let obj = ConsistencyFlowObjective::new(&ConsistencyFlowConfig {
                flow_batch_ratio: 0.5,
                consistency_batch_ratio: 0.5,
                dt_mode: mode,
                consistency_target: ConsistencyTarget::Meanflow,
                ..ConsistencyFlowConfig::default()
            });
            let (x_t, t, step, target) = obj.meanflow_inputs_and_targets(
                &net,
                Context::from_tokens(ctx.clone()),
                actions(),
                &draws,
            );
            let step = step.into_data().try_to_vec::<f32>().unwrap();
            assert!((step[1] - step_in).abs() < 1e-6, "{mode:?}: {step:?}");
            let target = target.into_data().try_to_vec::<f32>().unwrap();
            assert!((target[0] - 0.5).abs() < 1e-6 && (target[1] - 1.0).abs() < 1e-6);
            let v = Tensor::<3>::from_floats([[[-2.5f32, 1.8]]], &device);
            let at = |e: f64| {
                net.forward(
                    x_t.clone().narrow(0, 1, 1) + v.clone() * e,
                    t.clone().narrow(0, 1, 1) + e,
                    Tensor::<1>::from_floats([step_in + step_dot * e as f32], &device),
                    ctx.clone().narrow(0, 1, 1),
                    None,
                )
            };
            let eps = 1e-3;
            let dudt = ((at(eps) - at(-eps)) / (2.0 * eps))
                .into_data()
                .try_to_vec::<f32>()
                .unwrap();
            for (k, v_k) in [-2.5f32, 1.8].into_iter().enumerate() {
                let want = v_k + 0.8 * dudt[k];
                assert!(
                    (target[2 + k] - want).abs() < 2e-3,
                    "{mode:?} channel {k}: {} vs {want}",
                    target[2 + k]
                );
            }
            // The derivative is not negligible, so the check can tell the targets apart.
            assert!(dudt.iter().any(|d| d.abs() > 0.05), "{dudt:?}");
        }
    }

    #[test]
    fn consistency_target_matches_hand_computation() {
        let device = Device::flex();
        let v = [0.5f32, -1.0];
        let teacher = constant_velocity_net(v, &device);
        let obj = ConsistencyFlowObjective::new(&ConsistencyFlowConfig {
            flow_batch_ratio: 0.5,
            consistency_batch_ratio: 0.5,
            ..ConsistencyFlowConfig::default()
        });
        // Row 0: flow. Row 1: consistency with t = 0.2, dt = 0.5 -> t1 = 0.7.
        let draws = ObjectiveDraws {
            noise: vec![1.0, 2.0, -1.0, 0.5],
            t: vec![0.3, 0.2],
            dt: vec![0.0, 0.5],
            n_flow: 1,
        };
        let actions = Tensor::<3>::from_data(
            TensorData::new(vec![0.0f32, 1.0, 2.0, -2.0], [2, 1, 2]),
            &device,
        );
        let ctx = Tensor::<3>::zeros([2, 1, 3], &device);
        let (x_t, t, dt_in, target) = obj.inputs_and_targets(
            Trunk::Ditx(&teacher),
            Context::from_tokens(ctx),
            actions,
            &draws,
        );
        let x_t = x_t.into_data().try_to_vec::<f32>().unwrap();
        let target = target.into_data().try_to_vec::<f32>().unwrap();
        // Flow row: x_t = 0.7 x0 + 0.3 x1, target x1 - x0.
        assert!((x_t[0] - 0.7).abs() < 1e-6 && (x_t[1] - (1.4 + 0.3)).abs() < 1e-6);
        assert!((target[0] - -1.0).abs() < 1e-6 && (target[1] - -1.0).abs() < 1e-6);
        // Consistency row, channel 0: x0 = -1, x1 = 2.
        // x_t = 0.8*-1 + 0.2*2 = -0.4; x_t1 = 0.3*-1 + 0.7*2 = 1.1; x1_hat = 1.1 + 0.3*0.5 = 1.25;
        // target = (1.25 - -0.4) / 0.8 = 2.0625.
        assert!((x_t[2] - -0.4).abs() < 1e-6);
        assert!((target[2] - 2.0625).abs() < 1e-5, "{}", target[2]);
        // Channel 1: x0 = 0.5, x1 = -2. x_t = 0.4 - 0.4 = 0.0; x_t1 = 0.15 - 1.4 = -1.25;
        // x1_hat = -1.25 + 0.3*-1 = -1.55; target = -1.55 / 0.8 = -1.9375.
        assert!((target[3] - -1.9375).abs() < 1e-5, "{}", target[3]);
        assert_eq!(t.into_data().try_to_vec::<f32>().unwrap(), vec![0.3, 0.2]);
        assert_eq!(
            dt_in.into_data().try_to_vec::<f32>().unwrap(),
            vec![0.0, 0.5]
        );
        let _ = teacher.num_params();
    }

    /// With sample prediction the flow rows regress x1 and the consistency rows the teacher's
    /// output (its landing point), or x1 where `t + dt` reaches 1; sample prediction with the
    /// MeanFlow target is refused by name.
    #[test]
    fn sample_prediction_targets_are_landing_points() {
        let device = Device::flex();
        let c = [0.5f32, -1.0];
        let teacher = constant_velocity_net(c, &device);
        let cfg = ConsistencyFlowConfig {
            flow_batch_ratio: 1.0 / 3.0,
            consistency_batch_ratio: 2.0 / 3.0,
            prediction: FlowPrediction::Sample,
            ..ConsistencyFlowConfig::default()
        };
        let obj = ConsistencyFlowObjective::new(&cfg);
        // Row 0: flow. Row 1: t = 0.2, dt = 0.5 -> t1 = 0.7. Row 2: t = 0.6, dt = 0.5 -> t1 = 1.
        let draws = ObjectiveDraws {
            noise: vec![1.0, 2.0, -1.0, 0.5, 0.3, 0.3],
            t: vec![0.3, 0.2, 0.6],
            dt: vec![0.0, 0.5, 0.5],
            n_flow: 1,
        };
        let x1 = vec![0.0f32, 1.0, 2.0, -2.0, 4.0, -3.0];
        let actions = Tensor::<3>::from_data(TensorData::new(x1.clone(), [3, 1, 2]), &device);
        let (_, _, _, target) = obj.inputs_and_targets(
            Trunk::Ditx(&teacher),
            Context::from_tokens(Tensor::zeros([3, 1, 3], &device)),
            actions,
            &draws,
        );
        let target = target.into_data().try_to_vec::<f32>().unwrap();
        let want = [x1[0], x1[1], c[0], c[1], x1[4], x1[5]];
        for (got, want) in target.iter().zip(want) {
            assert!((got - want).abs() < 1e-5, "{target:?} vs {want:?}");
        }
        let err = ConsistencyFlowConfig {
            consistency_target: ConsistencyTarget::Meanflow,
            ..cfg
        }
        .validate()
        .unwrap_err()
        .to_string();
        assert!(err.contains("objective.prediction"), "{err}");
    }

    #[test]
    fn loss_parts_are_means_of_each_half() {
        let device = Device::flex();
        let obj = ConsistencyFlowObjective::new(&ConsistencyFlowConfig::default());
        let pred = Tensor::<3>::from_data(
            TensorData::new(vec![1.0f32, 1.0, 3.0, 3.0], [2, 1, 2]),
            &device,
        );
        let target = Tensor::<3>::zeros([2, 1, 2], &device);
        let parts = obj.loss_parts(pred, target, 1);
        assert_eq!(parts.values(), vec![("flow", 1.0), ("ct", 9.0)]);
        assert_eq!(
            parts.parts.iter().map(|p| p.count).collect::<Vec<_>>(),
            vec![2, 2]
        );
        assert!((parts.total().into_scalar::<f32>() - 10.0).abs() < 1e-6);
        // Split over two devices with 4 flow and 4 consistency elements in all, this device's
        // share is half of each mean.
        assert!((parts.total_over(&[4, 4]).into_scalar::<f32>() - 5.0).abs() < 1e-6);
    }

    #[test]
    fn draws_follow_the_split() {
        use rand::SeedableRng;
        let obj = ConsistencyFlowObjective::new(&ConsistencyFlowConfig::default());
        let mut rng = rand::rngs::StdRng::seed_from_u64(0);
        let d = obj.draw(&mut rng, 8, 6);
        assert_eq!(d.n_flow, 6);
        assert!(d.dt[..6].iter().all(|x| *x == 0.0));
        assert!(d.t[6..]
            .iter()
            .all(|t| ((t * 10.0).round() - t * 10.0).abs() < 1e-5));
        assert_eq!(d.noise.len(), 48);
    }
}
