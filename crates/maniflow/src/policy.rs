//! The policy: observation encoder + DiT-X velocity network + normaliser + config. A checkpoint
//! holds all four, so a checkpoint alone is enough to act.

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};

use crate::config::Config;
use crate::data::loader::preprocess_points;
use crate::data::Normalizer;
use crate::error::{Error, Result};
use crate::nn::ditx::Ditx;
use crate::nn::pointnet::ObsEncoder;
use crate::weights::HostTensor;

/// The trainable part of the policy. Parameter paths start with `obs_encoder.` and `model.`,
/// like the reference's state_dict.
#[derive(Module, Debug)]
pub struct PolicyNet {
    /// Point cloud + proprioception encoder.
    pub obs_encoder: ObsEncoder,
    /// DiT-X velocity network.
    pub model: Ditx,
}

impl PolicyNet {
    /// Builds a freshly initialised network for `cfg` on `device`.
    pub fn new(cfg: &Config, device: &Device) -> Self {
        let p = &cfg.policy;
        let token_dim = cfg.encoder.token_dim();
        let context_len = cfg.encoder.tokens_per_step() * p.n_obs_steps;
        Self {
            obs_encoder: ObsEncoder::new(p.point_channels, p.agent_pos_dim, &cfg.encoder, device),
            model: {
                let net = Ditx::new(
                    &cfg.model,
                    p.action_dim,
                    p.horizon,
                    token_dim,
                    context_len,
                    device,
                );
                if cfg.model.global_cond {
                    net.with_global_cond(
                        p.n_obs_steps,
                        cfg.encoder.tokens_per_step(),
                        token_dim,
                        device,
                    )
                } else {
                    net
                }
            },
        }
    }

    /// Context tokens of a batch of (normalised) observation histories.
    ///
    /// # Shapes
    /// - points: `[batch, n_obs_steps, fps_points, point_channels]`
    /// - agent_pos: `[batch, n_obs_steps, agent_pos_dim]`
    /// - output: `[batch, n_obs_steps * tokens_per_step, token_dim]`
    pub fn encode(&self, points: Tensor<4>, agent_pos: Tensor<3>) -> Tensor<3> {
        self.obs_encoder.forward(points, agent_pos)
    }
}

/// A batch of raw (unnormalised) observation histories.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// `[batch, steps, points, 3 or 6]`.
    pub point_cloud: HostTensor,
    /// `[batch, steps, agent_pos_dim]`.
    pub agent_pos: HostTensor,
}

/// What the policy predicts for a batch of observations.
#[derive(Debug, Clone, PartialEq)]
pub struct Prediction {
    /// The whole chunk, `[batch, horizon, action_dim]`, unnormalised.
    pub action_pred: HostTensor,
    /// The executed actions `action_pred[:, n_obs_steps - 1 ..][.. n_action_steps]`,
    /// `[batch, n_action_steps, action_dim]`.
    pub action: HostTensor,
}

/// A policy ready to act: the network on a plain (non-autodiff) device, its normaliser and config.
#[derive(Debug, Clone)]
pub struct Policy {
    /// The config that produced it.
    pub config: Config,
    /// Normaliser fitted on its training data.
    pub normalizer: Normalizer,
    /// Network (the EMA weights when loaded from a checkpoint).
    pub net: PolicyNet,
}

fn shape_err(name: &str, expected: String, got: &[usize]) -> Error {
    Error::Shape {
        name: name.to_string(),
        expected,
        got: got.to_vec(),
    }
}

impl Policy {
    /// Checks an observation batch against the config and normaliser; returns (batch, points per
    /// step, stored channels).
    pub fn check_observation(&self, obs: &Observation) -> Result<(usize, usize, usize)> {
        let p = &self.config.policy;
        let pc = &obs.point_cloud.shape;
        let c_norm = self.normalizer.get("point_cloud")?.channels();
        if pc.len() != 4 || pc[1] < p.n_obs_steps || pc[3] != c_norm || pc[2] == 0 || pc[0] == 0 {
            return Err(shape_err(
                "point_cloud",
                format!("[batch, >= n_obs_steps = {}, points, {c_norm}] (channels of the training data)", p.n_obs_steps),
                pc,
            ));
        }
        let ap = &obs.agent_pos.shape;
        if ap.len() != 3 || ap[0] != pc[0] || ap[1] < p.n_obs_steps || ap[2] != p.agent_pos_dim {
            return Err(shape_err(
                "agent_pos",
                format!(
                    "[batch = {}, >= n_obs_steps = {}, agent_pos_dim = {}]",
                    pc[0], p.n_obs_steps, p.agent_pos_dim
                ),
                ap,
            ));
        }
        if let Some(v) = obs
            .point_cloud
            .data
            .iter()
            .chain(&obs.agent_pos.data)
            .find(|v| !v.is_finite())
        {
            return Err(Error::Shape {
                name: "observation".into(),
                expected: format!("finite values, found {v}"),
                got: pc.clone(),
            });
        }
        Ok((pc[0], pc[2], pc[3]))
    }

    /// Normalises and reduces raw observations to network inputs (the first `n_obs_steps`
    /// steps are used, as in the reference).
    ///
    /// # Shapes
    /// - returns points `[batch, n_obs_steps, fps_points, point_channels]` and agent_pos
    ///   `[batch, n_obs_steps, agent_pos_dim]`
    pub fn preprocess(&self, obs: &Observation, device: &Device) -> Result<(Tensor<4>, Tensor<3>)> {
        let (b, n, c_in) = self.check_observation(obs)?;
        let p = &self.config.policy;
        let k = self.config.encoder.fps_points();
        let pc_norm = self.normalizer.get("point_cloud")?;
        let steps_pc = obs.point_cloud.shape[1];
        let steps_ap = obs.agent_pos.shape[1];
        let mut points = Vec::with_capacity(b * p.n_obs_steps * k * p.point_channels);
        let mut agent_pos = Vec::with_capacity(b * p.n_obs_steps * p.agent_pos_dim);
        let frame = n * c_in;
        let ap_norm = self.normalizer.get("agent_pos")?;
        for i in 0..b {
            for s in 0..p.n_obs_steps {
                let off = (i * steps_pc + s) * frame;
                points.extend(preprocess_points(
                    &obs.point_cloud.data[off..off + frame],
                    c_in,
                    p.point_channels,
                    k,
                    &self.config,
                    pc_norm,
                ));
                let off = (i * steps_ap + s) * p.agent_pos_dim;
                let mut ap = obs.agent_pos.data[off..off + p.agent_pos_dim].to_vec();
                ap_norm.normalize_in_place(&mut ap, p.agent_pos_dim);
                agent_pos.extend(ap);
            }
        }
        Ok((
            Tensor::from_data(
                TensorData::new(points, [b, p.n_obs_steps, k, p.point_channels]),
                device,
            ),
            Tensor::from_data(
                TensorData::new(agent_pos, [b, p.n_obs_steps, p.agent_pos_dim]),
                device,
            ),
        ))
    }

    /// Predicts action chunks with `steps` integration steps of the config's objective.
    /// `noise` (`[batch, horizon, action_dim]`) makes the result deterministic; without it,
    /// noise is drawn from `seed`. A non-generative objective (regression) ignores noise and
    /// steps.
    pub fn predict(
        &self,
        obs: &Observation,
        noise: Option<&HostTensor>,
        steps: usize,
        seed: u64,
        device: &Device,
    ) -> Result<Prediction> {
        let p = &self.config.policy;
        let (points, agent_pos) = self.preprocess(obs, device)?;
        let b = points.dims()[0];
        let expected = vec![b, p.horizon, p.action_dim];
        let x0 = match noise {
            Some(n) if n.shape != expected => {
                return Err(shape_err(
                    "noise",
                    format!("{expected:?} ([batch, horizon, action_dim])"),
                    &n.shape,
                ))
            }
            Some(n) if n.data.iter().any(|v| !v.is_finite()) => {
                return Err(Error::NonFinite {
                    name: "noise".into(),
                    reason: "the given noise holds NaN or infinite values".into(),
                })
            }
            Some(n) => n.clone(),
            None => {
                let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
                HostTensor::new(
                    expected.clone(),
                    (0..b * p.horizon * p.action_dim)
                        .map(|_| StandardNormal.sample(&mut rng))
                        .collect(),
                )
            }
        };
        if steps == 0 {
            return Err(Error::config("steps", "must be at least 1"));
        }
        let ctx_tokens = self.net.encode(points, agent_pos);
        let ctx = self.net.model.embed_context(ctx_tokens, None);
        let x = self.config.objective.build().sample(
            &self.net.model,
            &ctx,
            x0.to_tensor(device),
            steps,
        );
        let mut pred = HostTensor::from_tensor(&x);
        self.normalizer
            .get("action")?
            .unnormalize_in_place(&mut pred.data);
        if let Some(i) = pred.data.iter().position(|v| !v.is_finite()) {
            return Err(Error::NonFinite {
                name: "action".into(),
                reason: format!(
                    "predicted action {} of {} is {} (check the checkpoint's weights and \
                     normalizer.json, and the observation's values)",
                    i,
                    pred.data.len(),
                    pred.data[i]
                ),
            });
        }
        let start = p.n_obs_steps - 1;
        let n_act = p.executed_actions();
        let a = p.action_dim;
        let mut action = Vec::with_capacity(b * n_act * a);
        for i in 0..b {
            let off = (i * p.horizon + start) * a;
            action.extend_from_slice(&pred.data[off..off + n_act * a]);
        }
        Ok(Prediction {
            action: HostTensor::new(vec![b, n_act, a], action),
            action_pred: pred,
        })
    }
}
