//! Consistency Flow Matching (Yang et al. 2024, "Consistency Flow Matching: Defining Straight
//! Flows with Velocity Consistency") on the same network and encoder, multi-segment, as their
//! reference code (`consistency_flow_matching`, the paper's baseline).
//!
//! For t ~ U(0, 1) and r = min(t + delta, 1) on one straight path (same noise, same actions),
//! with `s` the end of t's segment (`segments` equal segments of [0, 1]) and
//! `f(x, t) = x + (s - t) v(x, t)` the segment-end prediction:
//! - `loss_f = |f_online(x_t, t) - f_ema(x_r, r)|^2`, where for `r >= boundary` the EMA side is
//!   the exact segment end `x_s` of the path;
//! - `loss_v = |v_online(x_t, t) - v_ema(x_r, r)|^2` on rows with `t < boundary` and
//!   `s - t > 1.01 delta`, weighted by `alpha` (reported weighted, as it enters the total).
//!
//! The network always sees a step input of 0; sampling is Euler with `steps` steps.

use burn::tensor::{Tensor, TensorData};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use super::sampling::euler_sample_with;
use super::standard_normal;
use super::CachedNetwork;
use super::{
    column, interpolate, lift, regress, LossInputs, LossPart, LossParts, Objective,
    ObjectiveSettings, ObjectiveSpec, Regression,
};
use crate::checks::{finite, positive};
use crate::error::{Error, Result};

/// Settings of Consistency Flow Matching (`[objective]` with `kind = "consistency_fm"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ConsistencyFmConfig {
    /// Number of equal time segments (their default 2).
    pub segments: usize,
    /// Gap between the two times compared (their default 1e-3).
    pub delta: f64,
    /// Weight of the velocity-consistency term (their default 1e-5).
    pub alpha: f64,
    /// At and above this time the target is the exact segment end (their first phase: 0.9).
    pub boundary: f64,
}

impl Default for ConsistencyFmConfig {
    fn default() -> Self {
        Self {
            segments: 2,
            delta: 1e-3,
            alpha: 1e-5,
            boundary: 0.9,
        }
    }
}

impl ObjectiveSettings for ConsistencyFmConfig {
    fn validate(&self) -> Result<()> {
        positive("objective.segments", self.segments)?;
        if self.segments > 1024 {
            return Err(Error::config(
                "objective.segments",
                "exceeds the limit of 1024",
            ));
        }
        for (key, v) in [
            ("objective.delta", self.delta),
            ("objective.alpha", self.alpha),
            ("objective.boundary", self.boundary),
        ] {
            finite(key, v)?;
        }
        if !(self.delta > 0.0 && self.delta < 1.0) {
            return Err(Error::config("objective.delta", "must be in (0, 1)"));
        }
        if self.alpha < 0.0 {
            return Err(Error::config("objective.alpha", "must be >= 0"));
        }
        if !(0.0..=1.0).contains(&self.boundary) {
            return Err(Error::config("objective.boundary", "must be in [0, 1]"));
        }
        Ok(())
    }
}

/// The Consistency Flow Matching objective.
#[derive(Debug, Clone)]
pub struct ConsistencyFmObjective {
    cfg: ConsistencyFmConfig,
}

impl ConsistencyFmObjective {
    /// Noise `[batch * chunk_len]` and t `[batch]` for one batch, from `seed`.
    pub fn draw(&self, seed: u64, batch: usize, chunk_len: usize) -> (Vec<f32>, Vec<f32>) {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let t = (0..batch).map(|_| rng.random::<f32>()).collect();
        let noise = standard_normal(&mut rng, batch * chunk_len);
        (noise, t)
    }

    /// End of the segment holding `t` (a segment is `(a, b]`, t = 0 belongs to the first).
    pub fn segment_end(&self, t: f32) -> f32 {
        let k = self.cfg.segments as f32;
        ((t * k).ceil().max(1.0) / k).min(1.0)
    }
}

impl Objective for ConsistencyFmObjective {
    fn kind(&self) -> &'static str {
        "consistency_fm"
    }

    fn loss_names(&self) -> &'static [&'static str] {
        &["f", "v"]
    }

    /// The online velocity `v_t` regresses the EMA velocity `v_r` (the `v` part); the `f` part
    /// compares the segment-end predictions made from them.
    fn loss(&self, inputs: LossInputs<'_>) -> LossParts {
        let device = inputs.actions.device();
        let [b, h, a] = inputs.actions.dims();
        let delta = self.cfg.delta as f32;
        // Online side: v_t; its target is the EMA side's v_r (masked below).
        let (v_t, v_r, (x_t, s_minus_t, f_r, keep, n_keep)) = regress(inputs, |batch| {
            let (noise, t) = self.draw(batch.seed, b, h * a);
            let r: Vec<f32> = t.iter().map(|t| (t + delta).min(1.0)).collect();
            let s: Vec<f32> = t.iter().map(|&t| self.segment_end(t)).collect();
            let x1 = batch.actions;
            let plain = x1.device();
            let col = |v: &[f32]| column(v, &plain);
            let x0 = Tensor::<3>::from_data(TensorData::new(noise, [b, h, a]), &plain);
            let at = |v: &[f32]| interpolate(x0.clone(), x1.clone(), col(v).reshape([b, 1, 1]));
            let (x_t, x_r, x_s) = (at(&t), at(&r), at(&s));
            let zeros = Tensor::<1>::zeros([b], &plain);
            // EMA side, no gradient: f at r (or the exact segment end at and past the boundary).
            let v_r = batch.teacher.forward(
                x_r.clone(),
                col(&r),
                zeros.clone(),
                &batch.context.detached(),
            );
            let boundary = self.cfg.boundary as f32;
            let past: Vec<f32> = r.iter().map(|r| f32::from(*r >= boundary)).collect();
            let past3 = col(&past).reshape([b, 1, 1]);
            let s_minus_r: Vec<f32> = s.iter().zip(&r).map(|(s, r)| s - r).collect();
            let f_r_euler = x_r + v_r.clone() * col(&s_minus_r).reshape([b, 1, 1]);
            let f_r = f_r_euler * (past3.clone().neg() + 1.0) + x_s * past3;
            // Velocity term only well inside a segment and before the boundary.
            let keep: Vec<f32> = t
                .iter()
                .zip(&s)
                .map(|(t, s)| f32::from(*t < boundary && s - t > 1.01 * delta))
                .collect();
            let n_keep = keep.iter().filter(|k| **k > 0.0).count();
            let s_minus_t: Vec<f32> = s.iter().zip(&t).map(|(s, t)| s - t).collect();
            let online = Regression {
                x: x_t.clone(),
                t: col(&t),
                step: zeros,
                target: v_r,
            };
            let s_minus_t = col(&s_minus_t).reshape([b, 1, 1]);
            let keep3 = col(&keep).reshape([b, 1, 1]);
            (online, (x_t, s_minus_t, f_r, keep3, n_keep))
        });
        let f_t = lift(x_t, &device) + v_t.clone() * lift(s_minus_t, &device);
        let loss_f = (f_t - lift(f_r, &device)).square().mean();
        let keep3 = lift(keep, &device);
        let sq_v = (v_t - v_r).square() * keep3;
        let loss_v = if n_keep == 0 {
            sq_v.sum() * 0.0
        } else {
            sq_v.sum() * (self.cfg.alpha / (n_keep * h * a) as f64)
        };
        LossParts {
            parts: vec![
                LossPart {
                    name: "f",
                    mean: loss_f,
                    count: b * h * a,
                },
                LossPart {
                    name: "v",
                    mean: loss_v,
                    count: n_keep * h * a,
                },
            ],
        }
    }

    fn reads_step_input(&self) -> bool {
        false
    }

    fn sample(&self, net: &mut CachedNetwork<'_>, x0: Tensor<3>, steps: usize) -> Tensor<3> {
        euler_sample_with(net, x0, steps, |_, _| 0.0)
    }
}

impl ObjectiveSpec for ConsistencyFmObjective {
    type Settings = ConsistencyFmConfig;

    fn new(settings: &ConsistencyFmConfig) -> Self {
        Self {
            cfg: settings.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::flow::test_nets::{constant_velocity_net, loss_on, two_chunks};
    use burn::tensor::Device;

    #[test]
    fn segments_end_where_they_should() {
        let obj = ConsistencyFmObjective::new(&ConsistencyFmConfig::default());
        assert_eq!(obj.segment_end(0.0), 0.5);
        assert_eq!(obj.segment_end(0.3), 0.5);
        assert_eq!(obj.segment_end(0.5), 0.5);
        assert_eq!(obj.segment_end(0.51), 1.0);
        assert_eq!(obj.segment_end(1.0), 1.0);
    }

    /// With the same constant velocity v online and EMA, f_t - f_r = (x_t - x_r) + (r - t) v
    /// for rows before the boundary (a hand-checkable number), and the velocity term is 0.
    #[test]
    fn loss_matches_hand_computation() {
        let device = Device::flex();
        let v = [0.5f32, -1.0];
        let net = constant_velocity_net(v, &device);
        let cfg = ConsistencyFmConfig {
            boundary: 1.0,
            ..ConsistencyFmConfig::default()
        };
        let obj = ConsistencyFmObjective::new(&cfg);
        let actions = two_chunks([0.1, -0.2, 0.4, 0.9], &device);
        let (noise, t) = obj.draw(9, 2, 2);
        let x1 = [0.1f32, -0.2, 0.4, 0.9];
        let mut want = 0f64;
        for i in 0..4 {
            let row = i / 2;
            let r = (t[row] + 1e-3).min(1.0);
            // x_t - x_r = (t - r) (x1 - x0); plus (r - t) v.
            let d = (t[row] - r) * (x1[i] - noise[i]) + (r - t[row]) * v[i % 2];
            want += (d as f64).powi(2) / 4.0;
        }
        let parts = loss_on(&obj, &net, actions, 9);
        let got = parts.values();
        assert_eq!(got[0].0, "f");
        assert!(
            (got[0].1 - want).abs() < 1e-9 + 1e-3 * want,
            "{got:?} vs {want}"
        );
        assert!(got[1].1.abs() < 1e-12);
    }
}
