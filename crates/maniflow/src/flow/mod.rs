//! Generative side of the policy (SPEC section 2): the [`Objective`] trait, its implementations
//! (ManiFlow's consistency flow training; DDIM, flow matching, consistency flow matching,
//! shortcut and regression baselines), time
//! samplers and the Euler ODE sampler. Independent of the observation encoder: an objective sees only a velocity network,
//! context tokens and normalised action chunks.
//!
//! To add an objective: write one module with its config struct (implementing
//! [`ObjectiveSettings`]) and its objective (implementing [`Objective`] and [`ObjectiveSpec`]),
//! then add one line to the `objectives!` list in [`registry`].

pub mod consistency_flow;
pub mod consistency_fm;
pub mod ddim;
pub mod flow_matching;
pub mod guided;
pub mod meanflow;
pub mod registry;
pub mod regression;
pub mod sampling;
pub mod shortcut;
pub mod time_sampler;

use burn::tensor::{Device, Tensor};
use serde::de::DeserializeOwned;
use serde::Serialize;

pub use consistency_flow::{ConsistencyFlowConfig, ConsistencyFlowObjective, ConsistencyTarget};
pub use registry::ObjectiveConfig;
pub use regression::{RegressionConfig, RegressionObjective};
pub use sampling::{euler_sample, CachedNetwork, DtMode};
pub use time_sampler::{TimeSampler, TimeSamplerKind};

use crate::error::Result;
use crate::nn::trunk::{CommittedPrefix, Context, Trunk};

/// One named part of a training loss: the mean over `count` elements.
#[derive(Debug, Clone)]
pub struct LossPart {
    /// Name shown in metrics (`loss_<name>`), the progress bar and the plot.
    pub name: &'static str,
    /// Mean over this device's elements, a scalar tensor (zero when `count` is 0).
    pub mean: Tensor<1>,
    /// Number of elements averaged on this device.
    pub count: usize,
}

/// The loss of one batch, as named parts. The total is the sum of the parts' means; with data
/// parallelism each device weights its part by `count / global_count` (see
/// [`LossParts::total_over`]), so 1 and N devices give the same loss and gradients.
#[derive(Debug, Clone)]
pub struct LossParts {
    /// The parts, in the objective's [`Objective::loss_names`] order.
    pub parts: Vec<LossPart>,
}

impl LossParts {
    /// The differentiable total over this device alone: the sum of the parts' means.
    pub fn total(&self) -> Tensor<1> {
        let counts: Vec<usize> = self.parts.iter().map(|p| p.count).collect();
        self.total_over(&counts)
    }

    /// The differentiable total when the batch is split across devices and `global_counts[i]`
    /// elements of part `i` exist over all of them: `sum_i mean_i * count_i / global_i`.
    pub fn total_over(&self, global_counts: &[usize]) -> Tensor<1> {
        let mut total: Option<Tensor<1>> = None;
        for (p, &global) in self.parts.iter().zip(global_counts) {
            if p.count == 0 || global == 0 {
                continue;
            }
            let term = if p.count == global {
                p.mean.clone()
            } else {
                p.mean.clone() * (p.count as f64 / global as f64)
            };
            total = Some(match total {
                Some(acc) => acc + term,
                None => term,
            });
        }
        total.unwrap_or_else(|| match self.parts.first() {
            Some(p) => p.mean.clone() * 0.0,
            None => Tensor::zeros([1], &Device::flex()),
        })
    }

    /// `(name, mean)` of every part, read back to the host (0 for empty parts).
    pub fn values(&self) -> Vec<(&'static str, f64)> {
        self.parts
            .iter()
            .map(|p| {
                let v = if p.count == 0 {
                    0.0
                } else {
                    p.mean.clone().inner().into_scalar::<f32>() as f64
                };
                (p.name, v)
            })
            .collect()
    }
}

/// The squared error of `pred` vs `target` as two named parts: the mean over the first
/// `n_first` rows and the mean over the rest (an empty part is 0 with count 0).
///
/// # Shapes
/// - pred, target: `[batch, horizon, action_dim]`
pub fn two_part_mse(
    pred: Tensor<3>,
    target: Tensor<3>,
    names: [&'static str; 2],
    n_first: usize,
) -> LossParts {
    let [b, h, a] = pred.dims();
    let sq = (pred - target).square();
    let parts = names
        .into_iter()
        .zip([(0, n_first), (n_first, b - n_first)])
        .map(|(name, (start, len))| LossPart {
            name,
            mean: if len == 0 {
                sq.clone().sum() * 0.0
            } else {
                sq.clone().narrow(0, start, len).mean()
            },
            count: len * h * a,
        })
        .collect();
    LossParts { parts }
}

/// The squared error of `pred` vs `target` as one part named `name`: the mean over every
/// element.
///
/// # Shapes
/// - pred, target: `[batch, horizon, action_dim]`
pub fn mse_part(name: &'static str, pred: Tensor<3>, target: Tensor<3>) -> LossParts {
    let [b, h, a] = pred.dims();
    LossParts {
        parts: vec![LossPart {
            name,
            mean: (pred - target).square().mean(),
            count: b * h * a,
        }],
    }
}

/// What an objective needs to compute the training loss of one batch.
#[derive(Debug)]
pub struct LossInputs<'a> {
    /// The online velocity network, on the training device (autodiff while training).
    pub online: Trunk<'a>,
    /// A frozen network for targets (the EMA network), on the plain device.
    pub teacher: Trunk<'a>,
    /// Context from the online encoder (tokens `[batch, context_len, token_dim]`, instruction
    /// embeddings for language policies), on the training device (gradients flow into the
    /// encoder through the tokens).
    pub context: Context,
    /// Normalised action chunks, `[batch, horizon, action_dim]`, on the training device.
    pub actions: Tensor<3>,
    /// Seed of every random draw of this loss (noise, t, dt).
    pub seed: u64,
}

/// A training objective and its sampler: how the velocity network is trained, and how action
/// chunks are drawn from it at inference. Built once from the config
/// ([`ObjectiveConfig::build`]).
pub trait Objective: std::fmt::Debug + Send + Sync {
    /// The config `kind` of this objective (e.g. `maniflow`).
    fn kind(&self) -> &'static str;

    /// Names of the loss parts [`Objective::loss`] returns, in order.
    fn loss_names(&self) -> &'static [&'static str];

    /// The loss of one batch.
    fn loss(&self, inputs: LossInputs<'_>) -> LossParts;

    /// Action chunks from noise `x0` with `steps` integration steps.
    ///
    /// # Shapes
    /// - ctx: embedded context of batch `b`, x0: `[b, horizon, action_dim]` ->
    ///   `[b, horizon, action_dim]` (normalised actions)
    fn sample(&self, net: &mut CachedNetwork<'_>, x0: Tensor<3>, steps: usize) -> Tensor<3>;

    /// Whether [`Objective::sample`] reads the noise and the step count (a regression baseline
    /// does not).
    fn is_generative(&self) -> bool {
        true
    }

    /// Whether the network's step input (dt, or the shortcut's step size) carries information
    /// in this objective; a trunk without one (DP3's U-Net) can only train objectives that
    /// answer `false`.
    fn reads_step_input(&self) -> bool {
        true
    }

    /// Whether this objective trains with a committed prefix (`train.realtime`): its loss
    /// goes through [`regress`], whose masking keeps the committed positions out of every
    /// part.
    fn trains_with_prefix(&self) -> bool {
        false
    }

    /// Whether [`Objective::sample`] integrates the network's output as a velocity from
    /// t = 0 to 1 with Euler steps (what inference-time real-time chunking guides).
    fn samples_velocity(&self) -> bool {
        false
    }

    /// Refuses a step count the sampler cannot use, saying why (the caller names the key or
    /// flag: `Policy::predict`, the CLI before evaluating or serving, and config validation for
    /// `policy.num_inference_steps` and `train.eval_steps`).
    fn check_steps(&self, steps: usize) -> std::result::Result<(), String> {
        if steps == 0 {
            return Err("must be at least 1".into());
        }
        within_step_limit(steps)
    }
}

/// The most integration steps any sampler accepts (the paper samples with 1 to 10; DP3's DDIM
/// with 10 of 100): a larger count is a mistake that would run for hours, not a setting.
pub const MAX_SAMPLING_STEPS: usize = 10_000;

/// Refuses more than [`MAX_SAMPLING_STEPS`]; every [`Objective::check_steps`] applies it.
pub fn within_step_limit(steps: usize) -> std::result::Result<(), String> {
    if steps > MAX_SAMPLING_STEPS {
        return Err(format!(
            "{steps} exceeds the limit of {MAX_SAMPLING_STEPS} integration steps"
        ));
    }
    Ok(())
}

/// One batch of [`LossInputs`] as an objective builds its regression from it: the actions
/// moved off the autodiff graph onto the plain device, the networks, the online context (take
/// [`Context::detached`] for targets) and the seed.
#[derive(Debug)]
pub(crate) struct Batch<'a> {
    /// The online network (on the training device).
    pub online: Trunk<'a>,
    /// The frozen teacher (the EMA network), on the plain device.
    pub teacher: Trunk<'a>,
    /// The online encoder's context, on the training device.
    pub context: &'a Context,
    /// Normalised action chunks `[batch, horizon, action_dim]` on the plain device.
    pub actions: Tensor<3>,
    /// Seed of every random draw of this loss.
    pub seed: u64,
}

impl Batch<'_> {
    /// `[batch, horizon, action_dim]` of the actions.
    pub fn dims(&self) -> [usize; 3] {
        self.actions.dims()
    }
}

/// What the online network is trained on in one batch, on the plain device: its inputs
/// (points `x`, times `t`, step input `step`) and the regression target (no gradient).
#[derive(Debug)]
pub(crate) struct Regression {
    /// Points on the path, `[batch, horizon, action_dim]`.
    pub x: Tensor<3>,
    /// Times, `[batch]`.
    pub t: Tensor<1>,
    /// Step input (dt, step size, or 0), `[batch]`.
    pub step: Tensor<1>,
    /// Target, `[batch, horizon, action_dim]`.
    pub target: Tensor<3>,
}

/// The frame of every regressing objective's loss: `build` makes the draws, inputs and
/// targets of the batch on the plain device (and anything the loss parts need, `E`); the
/// online network's prediction at those inputs is returned with the target, both on the
/// training device, for the objective to split into its loss parts.
pub(crate) fn regress<E>(
    inputs: LossInputs<'_>,
    build: impl FnOnce(Batch<'_>) -> (Regression, E),
) -> (Tensor<3>, Tensor<3>, E) {
    let device = inputs.actions.device();
    let plain = device.clone().inner();
    let LossInputs {
        online,
        teacher,
        context,
        actions,
        seed,
    } = inputs;
    let (r, extra) = build(Batch {
        online,
        teacher,
        context: &context,
        actions: actions.inner().to_device(&plain),
        seed,
    });
    let pred = online.forward(
        lift(r.x, &device),
        lift(r.t, &device),
        lift(r.step, &device),
        &context,
    );
    let target = lift(r.target, &device);
    let pred = match &context.prefix {
        Some(prefix) => outside_prefix(pred, target.clone(), prefix),
        None => pred,
    };
    (pred, target, extra)
}

/// The prediction as the loss should see it when the chunk is conditioned on a committed
/// prefix: equal to the target at the committed positions (no error, no gradient), and off by
/// `sqrt(horizon / free)` times its error elsewhere, so that every squared-error mean over a row
/// becomes the mean over its `free` uncommitted positions (each row counts as much as without
/// a prefix).
///
/// # Shapes
/// - pred, target: `[batch, horizon, action_dim]`
pub(crate) fn outside_prefix(
    pred: Tensor<3>,
    target: Tensor<3>,
    prefix: &CommittedPrefix,
) -> Tensor<3> {
    let h = prefix.mask.dims()[1] as f64;
    let keep = prefix.mask.clone().detach().neg() + 1.0;
    let free = keep.clone().sum_dim(1).clamp_min(1.0);
    let scale = (free.recip() * h).sqrt() * keep;
    target.clone() + (pred - target) * scale.unsqueeze_dim(2)
}

/// The settings table of one objective kind: parsed from `[objective]` (unknown keys rejected)
/// and validated with errors that name the key.
pub trait ObjectiveSettings:
    Default + Clone + PartialEq + std::fmt::Debug + Serialize + DeserializeOwned
{
    /// Checks the values serde cannot (ranges, finiteness), naming `objective.<key>`.
    fn validate(&self) -> Result<()>;
}

/// How the registry builds an objective from its settings.
pub trait ObjectiveSpec: Objective + Sized + 'static {
    /// The settings table of this kind.
    type Settings: ObjectiveSettings;
    /// Builds the objective.
    fn new(settings: &Self::Settings) -> Self;
}

/// `(1 - t) x0 + t x1` with t broadcast over `[batch, horizon, action_dim]` (the straight path
/// from noise x0 to actions x1 that every flow objective trains on).
pub(crate) fn interpolate(x0: Tensor<3>, x1: Tensor<3>, t: Tensor<3>) -> Tensor<3> {
    x0 * (t.clone().neg() + 1.0) + x1 * t
}

/// `n` draws of N(0, 1) from `rng`, in order (every objective's noise).
pub(crate) fn standard_normal<R: rand::Rng + ?Sized>(rng: &mut R, n: usize) -> Vec<f32> {
    use rand_distr::Distribution;
    (0..n)
        .map(|_| rand_distr::StandardNormal.sample(rng))
        .collect()
}

/// A `[len]` tensor of `values` on `device`.
pub(crate) fn column(values: &[f32], device: &Device) -> Tensor<1> {
    Tensor::from_data(
        burn::tensor::TensorData::new(values.to_vec(), [values.len()]),
        device,
    )
}

/// The noise x0 (`noise`, `[batch * horizon * action_dim]`) as `[batch, horizon, action_dim]`,
/// the times `t` as `[batch]`, and the points `x_t = (1 - t) x0 + t x1` on the straight path to
/// `actions` (x1), all on `actions`' device.
pub(crate) fn straight_path(
    noise: &[f32],
    t: &[f32],
    actions: &Tensor<3>,
) -> (Tensor<3>, Tensor<1>, Tensor<3>) {
    let [b, h, a] = actions.dims();
    let device = actions.device();
    let x0 = Tensor::<3>::from_data(
        burn::tensor::TensorData::new(noise.to_vec(), [b, h, a]),
        &device,
    );
    let t = column(t, &device);
    let x_t = interpolate(x0.clone(), actions.clone(), t.clone().reshape([b, 1, 1]));
    (x0, t, x_t)
}

/// Moves a plain tensor onto `device`'s autodiff graph when it has one (as a constant leaf).
pub(crate) fn lift<const D: usize>(x: Tensor<D>, device: &Device) -> Tensor<D> {
    if device.is_autodiff() {
        x.autodiff()
    } else {
        x
    }
}

/// Networks with known outputs for the objectives' unit tests.
#[cfg(test)]
pub(crate) mod test_nets {
    use burn::module::Param;
    use burn::tensor::{Device, Tensor};

    use super::{CachedNetwork, LossInputs, LossParts, Objective};
    use crate::nn::ditx::Ditx;
    use crate::nn::ditx::DitxConfig;
    use crate::nn::trunk::{Context, Trunk};

    /// A network whose output is the constant velocity `v` everywhere (action dim 2, horizon 1,
    /// token dim 3, one context token): zero weights except the last bias.
    pub(crate) fn constant_velocity_net(v: [f32; 2], device: &Device) -> Ditx {
        let cfg = DitxConfig {
            n_layer: 1,
            n_head: 1,
            n_emb: 4,
            time_embed_dim: 4,
            ..DitxConfig::default()
        };
        let mut net = Ditx::new(&cfg, 2, 1, 3, 1, device);
        net.final_layer.ffn_final.fc2.bias =
            Some(Param::from_tensor(Tensor::from_floats(v, device)));
        net
    }

    /// A small DiT-X (action dim 2, horizon 1, token dim 3, one context token, width 8) with
    /// every weight perturbed (std 0.3, `seed`), so that its output depends on all its inputs.
    pub(crate) fn perturbed_net(seed: u64, device: &Device) -> Ditx {
        use burn::module::Module;
        let cfg = DitxConfig {
            n_layer: 1,
            n_head: 1,
            n_emb: 8,
            time_embed_dim: 4,
            p_drop_attn: 0.0,
            ..DitxConfig::default()
        };
        Ditx::new(&cfg, 2, 1, 3, 1, device)
            .map(&mut crate::weights::tests_support::Perturb { std: 0.3, seed })
    }

    /// Two chunks of horizon 1 and action dim 2, `[2, 1, 2]`, from `values` in C order.
    pub(crate) fn two_chunks(values: [f32; 4], device: &Device) -> Tensor<3> {
        Tensor::from_data(
            burn::tensor::TensorData::new(values.to_vec(), [2, 1, 2]),
            device,
        )
    }

    /// The loss of `obj` on `actions` (`[batch, 1, 2]`) with `net` as both the online and the
    /// teacher network and one zero context token per row.
    pub(crate) fn loss_on(
        obj: &dyn Objective,
        net: &Ditx,
        actions: Tensor<3>,
        seed: u64,
    ) -> LossParts {
        let b = actions.dims()[0];
        obj.loss(LossInputs {
            online: Trunk::Ditx(net),
            teacher: Trunk::Ditx(net),
            context: Context::from_tokens(Tensor::zeros([b, 1, 3], &actions.device())),
            actions,
            seed,
        })
    }

    /// What `obj` samples from the noise `x0` (one chunk, `[1, 1, 2]`) in `steps` steps of
    /// `net` with a zero context token, as values.
    pub(crate) fn sampled(obj: &dyn Objective, net: &Ditx, x0: [f32; 2], steps: usize) -> Vec<f32> {
        let device = Device::flex();
        let ctx = net.embed_context(Tensor::zeros([1, 1, 3], &device), None);
        let x0 = Tensor::<3>::from_data(
            burn::tensor::TensorData::new(x0.to_vec(), [1, 1, 2]),
            &device,
        );
        obj.sample(&mut CachedNetwork::new(net, &ctx), x0, steps)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::TensorData;

    /// Row 0 commits its first position, row 1 nothing: the squared error of the masked
    /// prediction is 0 at the committed position and the row means are the means over the
    /// free positions.
    #[test]
    fn outside_prefix_averages_each_row_over_its_free_positions() {
        let device = Device::flex();
        let t3 = |v: Vec<f32>| Tensor::<3>::from_data(TensorData::new(v, [2, 2, 1]), &device);
        let pred = t3(vec![1.0, 2.0, 3.0, 4.0]);
        let target = t3(vec![0.0; 4]);
        let prefix = CommittedPrefix {
            actions: target.clone(),
            mask: Tensor::from_data(
                TensorData::new(vec![1.0f32, 0.0, 0.0, 0.0], [2, 2]),
                &device,
            ),
        };
        let sq = (outside_prefix(pred, target.clone(), &prefix) - target).square();
        let rows = sq.mean_dim(1).into_data().try_to_vec::<f32>().unwrap();
        // Row 0: only position 1 (error 2, squared 4) counts; row 1: (9 + 16) / 2.
        assert!(
            (rows[0] - 4.0).abs() < 1e-5 && (rows[1] - 12.5).abs() < 1e-5,
            "{rows:?}"
        );
    }
}
