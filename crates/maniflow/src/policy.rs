//! The policy: observation encoder + DiT-X velocity network + normaliser + config. A checkpoint
//! holds all four, so a checkpoint alone is enough to act.

use std::collections::BTreeMap;
use std::sync::{Arc, OnceLock};

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};

use crate::config::{Config, Network};
use crate::data::Normalizer;
use crate::error::{Error, Result};
use crate::features::{keys, Feature, Features, Storage};
use crate::flow::CachedNetwork;
use crate::language::{InstructionEmbedder, TextEncoder};
use crate::nn::ditx::Ditx;
use crate::nn::image_encoder::ImageEncoder;
use crate::nn::inference::{InferencePath, PolicyEngine};
use crate::nn::pointnet::ObsEncoder;
use crate::nn::trunk::{Context, Trunk};
use crate::nn::unet::ConditionalUnet1d;
use crate::weights::HostTensor;

/// Network inputs: every observation feature, normalised and preprocessed, as
/// `[batch, n_obs_steps, frame_len]` by feature name (point clouds: `frame_len = fps_points *
/// point_channels`; vectors: their width); a language feature as `[batch, tokens, width]`.
pub type FeatureTensors = BTreeMap<String, Tensor<3>>;

/// The trainable part of the policy. Parameter paths start with `obs_encoder.` and `model.`,
/// like the reference's state_dict.
///
/// Encoders are parts: each yields context tokens from its features, and [`PolicyNet::encode`]
/// concatenates them along the token axis (DiT-X's learned positional embedding then gives every
/// token of every part its own position). A new encoder part is one more `Option` field here,
/// so that the checkpoint paths of the existing parts stay as they are.
#[derive(Module, Debug)]
pub struct PolicyNet {
    /// Point cloud + proprioception encoder (DP3's, pointwise), for point-cloud policies.
    pub obs_encoder: Option<ObsEncoder>,
    /// ResNet-18 image encoder (+ proprioception), for image policies.
    pub image_encoder: Option<ImageEncoder>,
    /// DiT-X velocity network (`policy.network = "ditx"`).
    pub model: Option<Ditx>,
    /// DP3's conditional U-Net (`policy.network = "unet"`).
    pub unet: Option<ConditionalUnet1d>,
    /// Name of the language feature whose instruction embeddings DiT-X reads, if any.
    #[module(skip)]
    pub language: Option<String>,
}

impl PolicyNet {
    /// Builds a freshly initialised network for `cfg` on `device`.
    pub fn new(cfg: &Config, device: &Device) -> Self {
        let p = &cfg.policy;
        let features = Features::from_config(cfg);
        let (context_len, token_dim) = cfg.context_layout();
        let cameras: Vec<&Feature> = features.cameras().collect();
        let (obs_encoder, image_encoder) = match (features.point_cloud(), features.low_dim()) {
            (Some(pc), Some(state)) if cameras.is_empty() => {
                (Some(ObsEncoder::new(pc, state, &cfg.encoder, device)), None)
            }
            (_, state) => (
                None,
                Some(ImageEncoder::new(
                    &cameras,
                    state,
                    &cfg.image_encoder,
                    device,
                )),
            ),
        };
        let language = features.language();
        let (model, unet) = match p.network {
            Network::Ditx => {
                let mut model_cfg = cfg.model.clone();
                model_cfg.lang_feature_dim = language.map(|f| f.channels());
                let net = Ditx::new(
                    &model_cfg,
                    p.action_dim,
                    p.horizon,
                    token_dim,
                    context_len,
                    device,
                );
                let net = if cfg.model.global_cond {
                    net.with_global_cond(
                        p.n_obs_steps,
                        cfg.encoder.tokens_per_step(),
                        token_dim,
                        device,
                    )
                } else {
                    net
                };
                (Some(net), None)
            }
            Network::Unet => (
                None,
                Some(ConditionalUnet1d::new(
                    &cfg.unet,
                    p.action_dim,
                    context_len * token_dim,
                    device,
                )),
            ),
        };
        Self {
            obs_encoder,
            image_encoder,
            model,
            unet,
            language: language.map(|f| f.name.clone()),
        }
    }

    /// Whether the network holds its velocity network (an acting policy's engine may have
    /// taken DiT-X out, see [`Policy::with_inference`]).
    pub fn has_trunk(&self) -> bool {
        self.model.is_some() || self.unet.is_some()
    }

    /// The velocity / noise network the objective trains.
    pub fn trunk(&self) -> Trunk<'_> {
        match (&self.model, &self.unet) {
            (Some(net), _) => Trunk::Ditx(net),
            (None, Some(net)) => Trunk::Unet(net),
            (None, None) => unreachable!(
                "PolicyNet::new builds one trunk; only an acting engine takes it (see has_trunk)"
            ),
        }
    }

    /// Context tokens of a batch of (normalised, preprocessed) observation histories: the
    /// tokens of every encoder part, concatenated.
    ///
    /// # Shapes
    /// - inputs: see [`FeatureTensors`]
    /// - output: `[batch, context_len, token_dim]` (`context_len = n_obs_steps *
    ///   tokens_per_step`)
    pub fn encode_tokens(&self, inputs: &FeatureTensors) -> Tensor<3> {
        let mut parts = Vec::with_capacity(2);
        if let Some(e) = &self.obs_encoder {
            parts.push(e.tokens(inputs));
        }
        if let Some(e) = &self.image_encoder {
            parts.push(e.tokens(inputs));
        }
        Tensor::cat(parts, 1)
    }

    /// The context of a batch: the encoders' tokens ([`PolicyNet::encode_tokens`]) and, for a
    /// language-conditioned policy, the instruction embeddings `[batch, tokens, width]` of its
    /// language feature, which DiT-X projects itself.
    pub fn encode(&self, inputs: &FeatureTensors) -> Context {
        Context {
            tokens: self.encode_tokens(inputs),
            lang: self
                .language
                .as_ref()
                .and_then(|name| inputs.get(name).cloned()),
        }
    }
}

/// A batch of raw (unnormalised) observation histories: one tensor per feature, each
/// `[batch, steps, ...frame shape]` (point clouds `[batch, steps, points, 3 or 6]`, vectors
/// `[batch, steps, dim]`), with `steps >= n_obs_steps` (the first `n_obs_steps` are used).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Observation {
    /// Tensors by feature name.
    pub features: BTreeMap<String, HostTensor>,
    /// The instruction of a language-conditioned policy: one for the whole batch, or one per
    /// batch row (empty for a policy without language).
    pub instructions: Vec<String>,
}

impl Observation {
    /// An observation of the given `(feature name, tensor)` pairs.
    pub fn from_features<S: Into<String>>(
        pairs: impl IntoIterator<Item = (S, HostTensor)>,
    ) -> Self {
        Self {
            features: pairs.into_iter().map(|(k, v)| (k.into(), v)).collect(),
            instructions: Vec::new(),
        }
    }

    /// The same observation with `instruction` for every batch row.
    pub fn with_instruction(mut self, instruction: impl Into<String>) -> Self {
        self.instructions = vec![instruction.into()];
        self
    }

    /// The tensor of feature `name`.
    pub fn get(&self, name: &str) -> Option<&HostTensor> {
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
/// On the CPU, DiT-X runs on the inference engine ([`crate::nn::inference`]) built from the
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
    /// Instruction embeddings of a language policy (see [`Policy::with_text_encoder`]).
    language: Option<Arc<InstructionEmbedder>>,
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
            language: None,
        }
    }

    /// The same policy reading its instructions through `encoder` (a language policy needs one
    /// to act; the feature's `encoder` key says which). Its width must be the feature's.
    pub fn with_text_encoder(self, encoder: Arc<dyn TextEncoder>) -> Result<Self> {
        let features = self.features();
        let Some(f) = features.language() else {
            return Ok(self);
        };
        let embedder = Arc::new(InstructionEmbedder::new(encoder, f)?);
        Ok(self.with_instruction_embedder(embedder))
    }

    /// The same policy with a shared instruction cache (the trainer hands its own to the
    /// policies it evaluates).
    pub fn with_instruction_embedder(mut self, embedder: Arc<InstructionEmbedder>) -> Self {
        self.language = Some(embedder);
        self
    }

    /// The language feature's instruction embeddings, if a text encoder is attached.
    pub fn instruction_embedder(&self) -> Option<&Arc<InstructionEmbedder>> {
        self.language.as_ref()
    }

    /// The instruction embeddings of `obs`'s batch of `b`, `[b, tokens, width]` flattened:
    /// the language feature `f` needs an instruction (one for the batch or one per row) and a
    /// text encoder.
    fn instruction_values(&self, f: &Feature, obs: &Observation, b: usize) -> Result<Vec<f32>> {
        let err = |reason: String| Error::Language {
            name: f.name.clone(),
            reason,
        };
        let Some(embedder) = &self.language else {
            return Err(err(format!(
                "no text encoder is attached to the policy (it reads instructions with `{}`)",
                f.encoder.as_deref().unwrap_or("?")
            )));
        };
        let texts = &obs.instructions;
        if texts.is_empty() {
            return Err(err(
                "the policy is language-conditioned: send the instruction (`prompt` in a \
                 request)"
                    .into(),
            ));
        }
        if texts.len() != 1 && texts.len() != b {
            return Err(err(format!(
                "{} instructions for a batch of {b}: send one, or one per row",
                texts.len()
            )));
        }
        let mut values = Vec::with_capacity(b * embedder.frame_len());
        for i in 0..b {
            values.extend_from_slice(&embedder.embed(&texts[i.min(texts.len() - 1)])?);
        }
        Ok(values)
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
        Features::from_config(&self.config)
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
            if f.kind.spec().storage() == Storage::Instructions {
                // An instruction, not a tensor (see `Policy::preprocess`).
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
        let b = self.check_observation(obs)?;
        let n_obs = self.config.policy.n_obs_steps;
        let mut out = FeatureTensors::new();
        for f in self.features().iter() {
            let spec = f.kind.spec();
            if spec.storage() == Storage::Instructions {
                let values = self.instruction_values(f, obs, b)?;
                let [tokens, width] = [f.shape[0], f.shape[1]];
                out.insert(
                    f.name.clone(),
                    Tensor::from_data(TensorData::new(values, [b, tokens, width]), device),
                );
                continue;
            }
            let t = &obs.features[&f.name];
            let norm = match spec.normaliser_channels(f) {
                Some(_) => Some(self.normalizer.get(&f.name)?),
                None => None,
            };
            let steps = t.shape[1];
            let frame: usize = t.shape[2..].iter().product();
            let mut values = Vec::new();
            for i in 0..b {
                for s in 0..n_obs {
                    let off = (i * steps + s) * frame;
                    let raw = &t.data[off..off + frame];
                    values.extend(spec.preprocess(f, raw, &t.shape[2..], norm, &self.config)?);
                }
            }
            let len = values.len() / (b * n_obs);
            out.insert(
                f.name.clone(),
                Tensor::from_data(TensorData::new(values, [b, n_obs, len]), device),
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
        let x = match self.engine(device) {
            Some(engine) => {
                let calls = if objective.is_generative() { steps } else { 1 };
                let ctx = engine.context(&self.net, &inputs, calls);
                objective.sample(&mut CachedNetwork::on_engine(&engine.ditx, ctx), x0, steps)
            }
            None if !self.net.has_trunk() => {
                return Err(Error::config(
                    "device",
                    format!(
                        "this policy's DiT-X runs on the CPU `{}` engine, not on {device:?}",
                        self.inference
                    ),
                ))
            }
            None => {
                let context = self.net.encode(&inputs);
                let mut net = CachedNetwork::from_context(self.net.trunk(), context);
                objective.sample(&mut net, x0, steps)
            }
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
