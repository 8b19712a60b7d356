//! How an acting policy computes on the CPU: [`InferencePath`] (the `--inference` option) and
//! [`PolicyEngine`], the inference engine of a whole policy (DiT-X on
//! [`DitxEngine`], the point-cloud encoder on [`HostObsEncoder`]), built from the policy's
//! network and handed what it computes.

use crate::nn::inference::kernels::WeightPrecision;
use crate::nn::inference::pointnet::HostObsEncoder;
use crate::nn::inference::team::TeamPool;
use crate::nn::inference::{host, DitxEngine, HostContext};
use crate::policy::{FeatureTensors, PolicyNet};

/// How a policy runs DiT-X on the CPU.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum InferencePath {
    /// The engine with f32 weights (the default): Burn's results up to summation order.
    #[default]
    Engine,
    /// The engine with bfloat16 weights: half the bytes per step, about 3 significant digits.
    EngineBf16,
    /// Burn's own tensor ops (as training computes the network).
    Burn,
}

impl InferencePath {
    /// The names `--inference` takes.
    pub const NAMES: &'static str = "engine, engine-bf16, burn";

    /// The engine's weight precision, or `None` for Burn's ops.
    pub fn precision(self) -> Option<WeightPrecision> {
        match self {
            InferencePath::Engine => Some(WeightPrecision::F32),
            InferencePath::EngineBf16 => Some(WeightPrecision::Bf16),
            InferencePath::Burn => None,
        }
    }
}

impl std::str::FromStr for InferencePath {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "engine" => Ok(InferencePath::Engine),
            "engine-bf16" => Ok(InferencePath::EngineBf16),
            "burn" => Ok(InferencePath::Burn),
            other => Err(format!(
                "unknown inference path `{other}` (expected one of {})",
                Self::NAMES
            )),
        }
    }
}

impl std::fmt::Display for InferencePath {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            InferencePath::Engine => "engine",
            InferencePath::EngineBf16 => "engine-bf16",
            InferencePath::Burn => "burn",
        })
    }
}

/// The engine of a whole policy: DiT-X, and the point-cloud encoder where the policy has one
/// (an image policy's ResNet runs on Burn's ops and hands its tokens over).
#[derive(Debug)]
pub struct PolicyEngine {
    /// The velocity network.
    pub ditx: DitxEngine,
    obs: Option<HostObsEncoder>,
}

impl PolicyEngine {
    /// Packs the weights of `net`, or `None` when the engine does not compute this network
    /// (DP3's U-Net or its pooled point encoder, and what [`DitxEngine::supports`] refuses).
    pub fn new(net: &PolicyNet, precision: WeightPrecision) -> Option<Self> {
        let model = net.model.as_ref().filter(|_| Self::computes(net))?;
        Some(Self {
            ditx: DitxEngine::new(model, precision),
            obs: Self::obs_encoder(net, precision),
        })
    }

    /// The engine of `net`, taking its DiT-X out of it (Burn's copy is dropped block by block
    /// as it is packed, so acting holds the weights once), or `None` with `net` untouched when
    /// the engine does not compute this network. The point-cloud encoder is copied and stays
    /// in `net`.
    pub fn take(net: &mut PolicyNet, precision: WeightPrecision) -> Option<Self> {
        if !Self::computes(net) {
            return None;
        }
        let model = net.model.take()?;
        Some(Self {
            ditx: DitxEngine::from_owned(model, precision),
            obs: Self::obs_encoder(net, precision),
        })
    }

    /// Whether the engine computes `net`'s velocity network.
    fn computes(net: &PolicyNet) -> bool {
        let pooled = net.obs_encoder.as_ref().is_some_and(|e| !e.pointwise);
        net.model.as_ref().is_some_and(DitxEngine::supports) && !pooled
    }

    /// The point-cloud encoder on the engine, when it is the policy's only encoder part (other
    /// parts, and several parts side by side, run on Burn's ops and hand their tokens over).
    fn obs_encoder(net: &PolicyNet, precision: WeightPrecision) -> Option<HostObsEncoder> {
        match &net.obs_encoder {
            Some(enc) if net.part_count() == 1 => Some(HostObsEncoder::new(enc, precision)),
            _ => None,
        }
    }

    /// One observation's context for sampling with `steps` network calls
    /// ([`DitxEngine::context_from_tokens`]).
    ///
    /// # Shapes
    /// - inputs: preprocessed features ([`FeatureTensors`]), batch `b`
    pub fn context(&self, net: &PolicyNet, inputs: &FeatureTensors, steps: usize) -> HostContext {
        let lang = net
            .tokens_input
            .as_ref()
            .and_then(|name| inputs.get(name))
            .map(|l| (host(l), l.dims()[1]));
        let lang = lang.as_ref().map(|(v, n)| (&v[..], *n));
        let Some(enc) = &self.obs else {
            let tokens = net.encode_tokens(inputs);
            let [b, len, _] = tokens.dims();
            return self.ditx.context(&host(&tokens), lang, b, len, steps);
        };
        let (points, state) = (&inputs[&enc.inputs.0], &inputs[&enc.inputs.1]);
        let [b, steps, frame] = points.dims();
        let n_in = frame / enc.point_channels();
        let len = steps * enc.tokens_per_step(n_in);
        let (points, state) = (host(points), host(state));
        TeamPool::global().run(self.ditx.is_single_threaded(), |team| {
            let (tokens, _) = enc.tokens(&points, &state, b, steps, team);
            let ctx = self
                .ditx
                .context_from_tokens(&tokens, lang, b, len, steps, team);
            team.is_leader().then_some(ctx)
        })
    }
}
