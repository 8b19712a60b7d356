//! Shortcut models (Frans et al. 2024, "One Step Diffusion via Shortcut Models") on the same
//! network and encoder: the network is conditioned on the step size d and trained so that one
//! step of size 2d equals two steps of size d of itself.
//!
//! - Flow rows (the first `1 - bootstrap_ratio` of the batch): t on the grid
//!   `{0, 1/T, ..., (T-1)/T}`, the finest step d = 1/T, target `x1 - x0` (flow matching; their
//!   code trains the empirical velocity at the smallest step size).
//! - Self-consistency rows: a step size `2d = 2^-k` with k drawn evenly from
//!   `{0, ..., log2(T) - 1}` (as their `targets_shortcut.py` spreads the rows over the
//!   levels), t on the grid of multiples of `2d`; the teacher (the EMA network) takes two steps of
//!   size d from `x_t`: `v1 = v(x_t, t, d)`, `v2 = v(x_t + d v1, t + d, d)`; the online network at
//!   `(x_t, t, 2d)` regresses `(v1 + v2) / 2`, clipped to `[-clip_target, clip_target]`.
//!
//! Sampling is Euler with `steps` steps of size `1 / steps`, the network seeing that size; the
//! powers of two up to T are the sizes it was trained on. Unlike ManiFlow's one-step consistency
//! target, the two-half-step target is the flow map of the model itself, whose optimum can stay
//! multimodal at one step.

use burn::tensor::Tensor;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use super::sampling::euler_sample_with;
use super::standard_normal;
use super::CachedNetwork;
use super::{
    column, regress, straight_path, two_part_mse, LossInputs, LossParts, Objective,
    ObjectiveSettings, ObjectiveSpec, Regression,
};
use crate::checks::{finite, unit_interval};
use crate::error::{Error, Result};
use crate::nn::trunk::{Context, Trunk};

/// Settings of the shortcut objective (`[objective]` with `kind = "shortcut"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ShortcutConfig {
    /// Fraction of each batch used for self-consistency (the last rows; their default 1/8).
    pub bootstrap_ratio: f64,
    /// T: the finest step is 1/T; a power of two.
    pub denoise_timesteps: usize,
    /// Self-consistency targets are clipped to this magnitude (their default 4).
    pub clip_target: f64,
}

impl Default for ShortcutConfig {
    fn default() -> Self {
        Self {
            bootstrap_ratio: 0.125,
            denoise_timesteps: 128,
            clip_target: 4.0,
        }
    }
}

impl ObjectiveSettings for ShortcutConfig {
    fn validate(&self) -> Result<()> {
        finite("objective.bootstrap_ratio", self.bootstrap_ratio)?;
        finite("objective.clip_target", self.clip_target)?;
        unit_interval("objective.bootstrap_ratio", self.bootstrap_ratio, true)?;
        let t = self.denoise_timesteps;
        if t < 2 || !t.is_power_of_two() || t > 1 << 16 {
            return Err(Error::config(
                "objective.denoise_timesteps",
                format!("must be a power of two in [2, 65536], got {t}"),
            ));
        }
        if self.clip_target <= 0.0 {
            return Err(Error::config("objective.clip_target", "must be positive"));
        }
        Ok(())
    }
}

/// Random draws of one shortcut training step.
#[derive(Debug, Clone, PartialEq)]
pub struct ShortcutDraws {
    /// Noise x0 for every row, `[batch * chunk_len]`.
    pub noise: Vec<f32>,
    /// t of every row (flow rows first).
    pub t: Vec<f32>,
    /// The online network's step size: `1/T` for flow rows, `2d` for self-consistency rows.
    pub step: Vec<f32>,
    /// Number of flow rows.
    pub n_flow: usize,
}

/// The shortcut objective.
#[derive(Debug, Clone)]
pub struct ShortcutObjective {
    cfg: ShortcutConfig,
}

impl ShortcutObjective {
    /// Number of self-consistency rows in a batch of `batch`.
    pub fn bootstrap_rows(&self, batch: usize) -> usize {
        ((batch as f64) * self.cfg.bootstrap_ratio).floor() as usize
    }

    /// Draws noise, t and step sizes for a batch from `seed`.
    pub fn draw(&self, seed: u64, batch: usize, chunk_len: usize) -> ShortcutDraws {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let nb = self.bootstrap_rows(batch);
        let n_flow = batch - nb;
        let t_grid = self.cfg.denoise_timesteps;
        let levels = t_grid.trailing_zeros() as usize; // log2(T)
        let mut t = Vec::with_capacity(batch);
        let mut step = Vec::with_capacity(batch);
        for _ in 0..n_flow {
            t.push(rng.random_range(0..t_grid) as f32 / t_grid as f32);
            step.push(1.0 / t_grid as f32);
        }
        for i in 0..nb {
            // Step 2d = 2^-k, spread evenly over k = 0..levels-1; t on its grid.
            let k = i * levels / nb.max(1);
            let sections = 1usize << k;
            t.push(rng.random_range(0..sections) as f32 / sections as f32);
            step.push(1.0 / sections as f32);
        }
        let noise = standard_normal(&mut rng, batch * chunk_len);
        ShortcutDraws {
            noise,
            t,
            step,
            n_flow,
        }
    }

    /// Network inputs and regression targets (no gradient into the targets), on the plain
    /// device: `(x_t, t, step, target)`.
    pub fn inputs_and_targets(
        &self,
        teacher: Trunk<'_>,
        teacher_ctx: Context,
        actions: Tensor<3>,
        draws: &ShortcutDraws,
    ) -> (Tensor<3>, Tensor<1>, Tensor<1>, Tensor<3>) {
        let b = actions.dims()[0];
        let device = actions.device();
        let (nf, nb) = (draws.n_flow, b - draws.n_flow);
        let (x0, t, x_t) = straight_path(&draws.noise, &draws.t, &actions);
        let mut targets = Vec::new();
        if nf > 0 {
            targets.push(actions.narrow(0, 0, nf) - x0.narrow(0, 0, nf));
        }
        if nb > 0 {
            let half: Vec<f32> = draws.step[nf..].iter().map(|s| s / 2.0).collect();
            let t_b = &draws.t[nf..];
            let ctx = teacher_ctx.rows(nf, nb);
            let d = column(&half, &device);
            let x = x_t.clone().narrow(0, nf, nb);
            let v1 = teacher.forward(x.clone(), column(t_b, &device), d.clone(), &ctx);
            let d3 = d.clone().reshape([nb, 1, 1]);
            let x2 = x + v1.clone() * d3;
            let t2: Vec<f32> = t_b.iter().zip(&half).map(|(t, d)| t + d).collect();
            let v2 = teacher.forward(x2, column(&t2, &device), d, &ctx);
            let clip = self.cfg.clip_target;
            targets.push(((v1 + v2) / 2.0).clamp(-clip, clip));
        }
        (
            x_t,
            t,
            column(&draws.step, &device),
            Tensor::cat(targets, 0),
        )
    }
}

impl Objective for ShortcutObjective {
    fn kind(&self) -> &'static str {
        "shortcut"
    }

    fn loss_names(&self) -> &'static [&'static str] {
        &["flow", "shortcut"]
    }

    fn loss(&self, inputs: LossInputs<'_>) -> LossParts {
        let (pred, target, n_flow) = regress(inputs, |batch| {
            let [b, h, a] = batch.dims();
            let draws = self.draw(batch.seed, b, h * a);
            let (x, t, step, target) = self.inputs_and_targets(
                batch.teacher,
                batch.context.detached(),
                batch.actions,
                &draws,
            );
            (Regression { x, t, step, target }, draws.n_flow)
        });
        two_part_mse(pred, target, ["flow", "shortcut"], n_flow)
    }

    fn sample(&self, net: &mut CachedNetwork<'_>, x0: Tensor<3>, steps: usize) -> Tensor<3> {
        euler_sample_with(net, x0, steps, |_, dt| dt)
    }

    /// The trained step sizes are 1, 1/2, ..., 1/T: a step count must be a power of two up to T.
    fn check_steps(&self, steps: usize) -> std::result::Result<(), String> {
        super::within_step_limit(steps)?;
        let t = self.cfg.denoise_timesteps;
        if steps == 0 || !steps.is_power_of_two() || steps > t {
            return Err(format!(
                "a shortcut model samples with a power of two of steps up to \
                 objective.denoise_timesteps = {t} (the step sizes it was trained on), got {steps}"
            ));
        }
        Ok(())
    }
}

impl ObjectiveSpec for ShortcutObjective {
    type Settings = ShortcutConfig;

    fn new(settings: &ShortcutConfig) -> Self {
        Self {
            cfg: settings.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::flow::test_nets::{constant_velocity_net, sampled, two_chunks};
    use burn::tensor::Device;

    #[test]
    fn draws_put_steps_on_powers_of_two_and_t_on_their_grid() {
        let obj = ShortcutObjective::new(&ShortcutConfig {
            bootstrap_ratio: 0.5,
            denoise_timesteps: 8,
            ..ShortcutConfig::default()
        });
        // Step counts: powers of two up to T only.
        assert!(obj.check_steps(1).is_ok() && obj.check_steps(8).is_ok());
        for bad in [0, 3, 10, 16] {
            let e = obj.check_steps(bad).unwrap_err();
            assert!(
                e.contains("power of two") && e.contains(&bad.to_string()),
                "{e}"
            );
        }
        let d = obj.draw(3, 12, 2);
        assert_eq!(d.n_flow, 6);
        assert!(d.step[..6].iter().all(|s| *s == 0.125));
        assert!(d.t[..6].iter().all(|t| (t * 8.0).fract() == 0.0));
        // 6 rows over 3 levels: steps 1, 1/2, 1/4, two rows each.
        assert_eq!(&d.step[6..], &[1.0, 1.0, 0.5, 0.5, 0.25, 0.25]);
        for (t, s) in d.t[6..].iter().zip(&d.step[6..]) {
            assert!((t / s).fract() == 0.0 && *t < 1.0, "t {t} step {s}");
        }
        assert_eq!(d, obj.draw(3, 12, 2));
    }

    /// With a constant-velocity teacher v, both half steps see v, so the self-consistency
    /// target is v itself; flow rows target x1 - x0.
    #[test]
    fn targets_match_hand_computation() {
        let device = Device::flex();
        let v = [0.5f32, -1.0];
        let teacher = constant_velocity_net(v, &device);
        let obj = ShortcutObjective::new(&ShortcutConfig {
            bootstrap_ratio: 0.5,
            denoise_timesteps: 4,
            clip_target: 0.75,
        });
        let draws = ShortcutDraws {
            noise: vec![1.0, 2.0, -1.0, 0.5],
            t: vec![0.25, 0.5],
            step: vec![0.25, 0.5],
            n_flow: 1,
        };
        let actions = two_chunks([0.0, 1.0, 2.0, -2.0], &device);
        let ctx = Context::from_tokens(Tensor::<3>::zeros([2, 1, 3], &device));
        let (x_t, _t, step, target) =
            obj.inputs_and_targets(Trunk::Ditx(&teacher), ctx, actions, &draws);
        let x_t = x_t.into_data().try_to_vec::<f32>().unwrap();
        let target = target.into_data().try_to_vec::<f32>().unwrap();
        // Flow row: x_t = 0.75 x0 + 0.25 x1; target x1 - x0.
        assert!((x_t[0] - 0.75).abs() < 1e-6 && (x_t[1] - 1.75).abs() < 1e-6);
        assert_eq!(&target[..2], &[-1.0, -1.0]);
        // Self-consistency row: target v, clipped to +-0.75.
        assert!((target[2] - 0.5).abs() < 1e-6 && (target[3] - -0.75).abs() < 1e-6);
        assert_eq!(
            step.into_data().try_to_vec::<f32>().unwrap(),
            vec![0.25, 0.5]
        );
        // Sampling integrates the constant field over unit time at any step count.
        for steps in [1, 2, 8] {
            let x = sampled(&obj, &teacher, [1.0, 2.0], steps);
            assert!(
                (x[0] - 1.5).abs() < 1e-5 && (x[1] - 1.0).abs() < 1e-5,
                "{x:?}"
            );
        }
    }
}
