//! The policy: encoder parts + trunk (DiT-X or DP3's U-Net) + normaliser + config. A
//! checkpoint holds all four, so a checkpoint alone is enough to act. [`net`] holds the
//! trainable network, [`engine`] how an acting policy computes on the CPU.

pub mod engine;
pub mod net;
pub mod realtime;

use std::collections::BTreeMap;
use std::sync::{Arc, OnceLock};

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};

pub use self::engine::{InferencePath, PolicyEngine};
pub use self::net::PolicyNet;
pub use self::realtime::{Committed, RealtimeLimits, RealtimeMode};
use crate::config::Config;
use crate::data::Normalizer;
pub use crate::encoders::FeatureTensors;
use crate::error::{Error, Result};
use crate::features::kind::PreprocessContext;
use crate::features::text::{InstructionEmbedder, TextEncoder};
use crate::features::{keys, Feature, FeatureValue, Features, Transport};
use crate::flow::CachedNetwork;
use crate::weights::HostTensor;

/// A batch of raw (unnormalised) observation histories: one value per feature, by name. A
/// tensor feature is `[batch, steps, ...frame shape]` (point clouds `[batch, steps, points, 3
/// or 6]`, vectors `[batch, steps, dim]`) with `steps >= n_obs_steps` (the first
/// `n_obs_steps` are used); a text feature (a language policy's instruction) is one text for
/// the whole batch or one per row.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Observation {
    /// Values by feature name.
    pub features: BTreeMap<String, FeatureValue>,
}

impl Observation {
    /// An observation of the given `(feature name, tensor)` pairs.
    pub fn from_features<S: Into<String>>(
        pairs: impl IntoIterator<Item = (S, HostTensor)>,
    ) -> Self {
        Self {
            features: pairs
                .into_iter()
                .map(|(k, v)| (k.into(), FeatureValue::Tensor(v)))
                .collect(),
        }
    }

    /// The same observation with text feature `name` set to `text` for every batch row.
    pub fn with_text(mut self, name: impl Into<String>, text: impl Into<String>) -> Self {
        self.features
            .insert(name.into(), FeatureValue::Text(vec![text.into()]));
        self
    }

    /// Sets feature `name` to the tensor `t`.
    pub fn insert_tensor(&mut self, name: impl Into<String>, t: HostTensor) {
        self.features.insert(name.into(), FeatureValue::Tensor(t));
    }

    /// The tensor of feature `name`, if it has a tensor value.
    pub fn get(&self, name: &str) -> Option<&HostTensor> {
        self.features.get(name).and_then(FeatureValue::tensor)
    }

    /// The value of feature `name`.
    pub fn value(&self, name: &str) -> Option<&FeatureValue> {
        self.features.get(name)
    }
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
///
/// On the CPU, DiT-X runs on the inference engine ([`crate::nn::inference`], see [`engine`]) built from the
/// network on first use (see [`Policy::with_inference`]); the network is read-only after
/// construction so that the engine never goes stale.
#[derive(Debug, Clone)]
pub struct Policy {
    /// The config that produced it.
    pub config: Config,
    /// Normaliser fitted on its training data.
    pub normalizer: Normalizer,
    /// Network (the EMA weights when loaded from a checkpoint).
    net: PolicyNet,
    /// How DiT-X runs on the CPU.
    inference: InferencePath,
    /// The engine built from `net` for `inference` once needed (`None`: the engine does not
    /// compute this network), shared by clones: `net` never changes.
    engine: Arc<OnceLock<Option<PolicyEngine>>>,
    /// The text encoder of each feature sent as text, by feature name (see
    /// [`Policy::with_text_encoder`]).
    text: BTreeMap<String, Arc<InstructionEmbedder>>,
}

fn shape_err(name: &str, expected: String, got: &[usize]) -> Error {
    Error::Shape {
        name: name.to_string(),
        expected,
        got: got.to_vec(),
    }
}

impl Policy {
    /// A policy from its config, normaliser and network; on the CPU it runs DiT-X on the f32
    /// inference engine.
    pub fn new(config: Config, normalizer: Normalizer, net: PolicyNet) -> Self {
        Self {
            config,
            normalizer,
            net,
            inference: InferencePath::default(),
            engine: Arc::new(OnceLock::new()),
            text: BTreeMap::new(),
        }
    }

    /// The same policy reading its instructions through `encoder` (a language policy needs one
    /// to act; the feature's `encoder` key says which): every feature that names a text
    /// encoder gets one. Its width must be the feature's.
    pub fn with_text_encoder(mut self, encoder: Arc<dyn TextEncoder>) -> Result<Self> {
        for f in self.features().text_encoded() {
            let embedder = Arc::new(InstructionEmbedder::new(encoder.clone(), f)?);
            self.text.insert(f.name.clone(), embedder);
        }
        Ok(self)
    }

    /// The same policy with a shared instruction cache for the feature it was made for (the
    /// trainer hands its own to the policies it evaluates).
    pub fn with_instruction_embedder(mut self, embedder: Arc<InstructionEmbedder>) -> Self {
        self.text.insert(embedder.feature().to_string(), embedder);
        self
    }

    /// The instruction embeddings of feature `name`, if a text encoder is attached for it.
    pub fn instruction_embedder(&self, name: &str) -> Option<&Arc<InstructionEmbedder>> {
        self.text.get(name)
    }

    /// The same policy with DiT-X running on `path` on the CPU (Burn's own ops, or the engine
    /// with f32 or bfloat16 weights).
    ///
    /// With an engine path and the network on the CPU, the engine is built now and takes
    /// DiT-X out of the network (Burn's copy is dropped as it is packed), so that an acting
    /// policy holds its weights once; [`Policy::net`] then holds the encoders only. Such a
    /// policy cannot change its path again: that is an error naming `inference`.
    pub fn with_inference(mut self, path: InferencePath) -> Result<Self> {
        if !self.net.has_trunk() {
            if path == self.inference {
                return Ok(self);
            }
            return Err(Error::config(
                "inference",
                format!(
                    "this policy's DiT-X was handed to the `{}` engine; load the checkpoint \
                     again to run it on `{path}`",
                    self.inference
                ),
            ));
        }
        self.inference = path;
        self.engine = Arc::new(OnceLock::new());
        let on_cpu = self.net.devices().iter().all(|d| *d == Device::flex());
        if let (Some(precision), true) = (path.precision(), on_cpu) {
            if let Some(engine) = PolicyEngine::take(&mut self.net, precision) {
                self.engine = Arc::new(OnceLock::from(Some(engine)));
            }
        }
        Ok(self)
    }

    /// How DiT-X runs on the CPU.
    pub fn inference(&self) -> InferencePath {
        self.inference
    }

    /// The network (without DiT-X once [`Policy::with_inference`] handed it to the engine).
    pub fn net(&self) -> &PolicyNet {
        &self.net
    }

    /// The network, for a caller that keeps it (the policy's engine is dropped; without DiT-X
    /// once [`Policy::with_inference`] handed it to the engine).
    pub fn into_net(self) -> PolicyNet {
        self.net
    }

    /// The inference engine on `device`: on the CPU unless the policy runs on Burn's ops or
    /// the engine does not compute its network (built on the first call).
    pub fn engine(&self, device: &Device) -> Option<&PolicyEngine> {
        let precision = self.inference.precision()?;
        if *device != Device::flex() {
            return None;
        }
        self.engine
            .get_or_init(|| PolicyEngine::new(&self.net, precision))
            .as_ref()
    }

    /// The observation features this policy reads.
    pub fn features(&self) -> Features {
        self.config.observation_features()
    }

    /// `feature` as a request or environment must send it: point clouds with the channel
    /// count of the training data (the normaliser's), which may exceed the model's.
    pub fn input_feature(&self, feature: &Feature) -> Feature {
        feature
            .kind
            .spec()
            .request_feature(feature, self.normalizer.get(&feature.name).ok())
    }

    /// Checks an observation batch against the declared features and the normaliser: every
    /// feature present, `[batch, >= n_obs_steps, ...frame]` with one batch size, finite values.
    /// Returns the batch size.
    pub fn check_observation(&self, obs: &Observation) -> Result<usize> {
        let p = &self.config.policy;
        let mut batch: Option<usize> = None;
        for f in self.features().iter() {
            if f.kind.spec().transport() == Transport::Text {
                // Text, checked where it is embedded (see `Policy::preprocess`).
                continue;
            }
            // The frame as a request must send it (point clouds with the data's channels).
            let want = self.input_feature(f);
            let expected = || {
                let mut text = want.shape_text();
                text.insert_str(1, &format!("batch, >= n_obs_steps = {}, ", p.n_obs_steps));
                text
            };
            let t = obs.get(&f.name).ok_or_else(|| Error::Shape {
                name: f.name.clone(),
                expected: format!("feature `{}` {} (missing)", f.name, expected()),
                got: vec![],
            })?;
            let sh = &t.shape;
            let ok_frame =
                sh.len() == want.shape.len() + 2 && want.check_frame_shape(&sh[2..]).is_ok();
            if !ok_frame || sh[1] < p.n_obs_steps || sh[0] == 0 || batch.is_some_and(|b| b != sh[0])
            {
                return Err(shape_err(&f.name, expected(), sh));
            }
            if sh.iter().product::<usize>() != t.data.len() {
                return Err(Error::Shape {
                    name: f.name.clone(),
                    expected: format!("{} values for its shape", sh.iter().product::<usize>()),
                    got: vec![t.data.len()],
                });
            }
            batch = Some(sh[0]);
            if let Some(v) = t.data.iter().find(|v| !v.is_finite()) {
                return Err(Error::Shape {
                    name: f.name.clone(),
                    expected: format!("finite values, found {v}"),
                    got: sh.clone(),
                });
            }
        }
        batch.ok_or_else(|| Error::config("features", "the policy declares no features"))
    }

    /// Normalises and reduces raw observations to network inputs (the first `n_obs_steps`
    /// steps are used, as in the reference).
    ///
    /// # Shapes
    /// - returns [`FeatureTensors`]: point clouds `[batch, n_obs_steps, fps_points *
    ///   point_channels]`, images `[batch, n_obs_steps, 3 * h * w]` (channel first, [0, 1]),
    ///   vectors `[batch, n_obs_steps, dim]`, the instruction's embedding `[batch, tokens,
    ///   width]`
    pub fn preprocess(&self, obs: &Observation, device: &Device) -> Result<FeatureTensors> {
        let batch = self.check_observation(obs)?;
        let settings = self.config.feature_settings();
        let no_text = FeatureValue::Text(Vec::new());
        let mut out = FeatureTensors::new();
        for f in self.features().iter() {
            let spec = f.kind.spec();
            let normalizer = match spec.normaliser_channels(f) {
                Some(_) => Some(self.normalizer.get(&f.name)?),
                None => None,
            };
            let ctx = PreprocessContext {
                settings: &settings,
                normalizer,
                text: self.text.get(&f.name).map(|e| &**e),
                n_obs_steps: self.config.policy.n_obs_steps,
                batch,
            };
            // A tensor feature is present (checked above); a missing text is an empty one.
            let value = obs.value(&f.name).unwrap_or(&no_text);
            let t = spec.preprocess_value(f, value, &ctx)?;
            let dims: [usize; 3] = t.shape[..].try_into().map_err(|_| Error::Shape {
                name: f.name.clone(),
                expected: "a network input of rank 3 ([batch, steps or tokens, values])".into(),
                got: t.shape.clone(),
            })?;
            out.insert(
                f.name.clone(),
                Tensor::from_data(TensorData::new(t.data, dims), device),
            );
        }
        Ok(out)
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
        self.predict_continuing(obs, noise, None, steps, seed, device)
    }

    /// [`Policy::predict`] for a chunk that continues `committed` actions (real-time chunking,
    /// [`realtime`]); `None` (or a delay of 0 in `rtc-trained`) is [`Policy::predict`].
    pub fn predict_continuing(
        &self,
        obs: &Observation,
        noise: Option<&HostTensor>,
        committed: Option<&Committed>,
        steps: usize,
        seed: u64,
        device: &Device,
    ) -> Result<Prediction> {
        let p = &self.config.policy;
        let inputs = self.preprocess(obs, device)?;
        // `preprocess` checked the observation: every input is `[batch, n_obs_steps, ...]`.
        let b = inputs.values().next().map_or(0, |t| t.dims()[0]);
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
        let objective = self.config.objective.build();
        objective
            .check_steps(steps)
            .map_err(|r| Error::config("steps", r))?;
        let x0 = x0.to_tensor(device);
        if let Some(c) = committed {
            self.check_committed(c, b)?;
        }
        let (prefix, guided) = match committed {
            Some(c) if c.delay > 0 || c.mode == RealtimeMode::Guided => {
                self.conditioning(c, || self.net.encode(&inputs), steps, device)?
            }
            _ => (None, None),
        };
        let x = match (self.engine(device), guided) {
            (_, Some(guided)) => objective.sample(&mut CachedNetwork::guided(*guided), x0, steps),
            (Some(engine), None) => {
                let calls = if objective.is_generative() { steps } else { 1 };
                let ctx = engine.context(&self.net, &inputs, calls);
                let mut net =
                    CachedNetwork::on_engine(&engine.ditx, ctx).with_prefix(prefix.clone());
                objective.sample(&mut net, x0, steps)
            }
            (None, None) if !self.net.has_trunk() => {
                return Err(Error::config(
                    "device",
                    format!(
                        "this policy's DiT-X runs on the CPU `{}` engine, not on {device:?}",
                        self.inference
                    ),
                ))
            }
            (None, None) => {
                let context = self.net.encode(&inputs);
                let mut net = CachedNetwork::from_context(self.net.trunk(), context)
                    .with_prefix(prefix.clone());
                objective.sample(&mut net, x0, steps)
            }
        };
        // The committed actions stand as they were sent.
        let x = match &prefix {
            Some(p) => p.apply(x),
            None => x,
        };
        let mut pred = HostTensor::from_tensor(&x);
        self.normalizer
            .get(keys::ACTION)?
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
