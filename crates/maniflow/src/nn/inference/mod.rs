//! A CPU inference engine for DiT-X: the velocity network's forward pass over weights taken out
//! of the Burn module once and packed for streaming, used by every sampler (Euler, DDIM, the
//! regression head) when a policy acts on the CPU.
//!
//! Batch-1 sampling multiplies a handful of action tokens by every weight matrix of the network,
//! so its time is the time to read the weights. The engine reads each weight once per step
//! ([`kernels::PackedLinear`]), optionally from bfloat16 copies (half the bytes), and computes
//! what depends only on the step schedule once: with the observation path off (`global_cond`),
//! the time condition and every block's nine AdaLN-Zero modulation vectors depend only on
//! (t, step input), so they are cached per policy and a step reads the attention and MLP weights
//! only. The context (encoder tokens, their embedding, every block's cross-attention keys and
//! values) is computed once per observation; for 1-2 steps at batch 1 the keys and values are
//! skipped and cross-attention goes through the weights ([`DitxEngine::context_from_tokens`]).
//!
//! It computes exactly what [`Ditx::forward_cached`] computes (the tests compare the two), in a
//! different summation order: f32 results agree to about 1e-6.

pub mod kernels;
pub mod pointnet;
pub mod team;

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use burn::module::Param;
use burn::nn::Linear;
use burn::tensor::Tensor;

use self::kernels::{
    gelu_tanh, layer_norm_rows, mish, rms_norm_rows, silu, softmax, PackedLinear, WeightPrecision,
};
use self::team::{Team, TeamPool};
use super::ditx::Ditx;
use super::embedding::TimestepEncoder;
use super::Mlp;
use crate::config::BlockKind;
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

pub(crate) fn host<const D: usize>(t: &Tensor<D>) -> Vec<f32> {
    crate::weights::HostTensor::from_tensor(t).data
}

pub(crate) fn pack(layer: &Linear, precision: WeightPrecision) -> PackedLinear {
    let [d_in, d_out] = layer.weight.dims();
    PackedLinear::new(
        &host(&layer.weight.val()),
        d_in,
        d_out,
        layer.bias.as_ref().map(|b| host(&b.val())),
        precision,
    )
}

pub(crate) fn param1(p: &Param<Tensor<1>>) -> Vec<f32> {
    host(&p.val())
}

/// A two-layer MLP with an activation between its layers.
#[derive(Debug, Clone)]
struct HostMlp {
    fc1: PackedLinear,
    fc2: PackedLinear,
}

impl HostMlp {
    fn new(mlp: &Mlp, precision: WeightPrecision) -> Self {
        Self {
            fc1: pack(&mlp.fc1, precision),
            fc2: pack(&mlp.fc2, precision),
        }
    }

    fn forward(&self, x: &[f32], rows: usize, act: fn(&mut [f32]), team: &Team) -> Vec<f32> {
        let h = self.fc1.forward_team_then(x, rows, team, act);
        self.fc2.forward_team(&h, rows, team)
    }

    fn weight_bytes(&self) -> usize {
        self.fc1.weight_bytes() + self.fc2.weight_bytes()
    }
}

/// A LayerNorm's affine parameters.
#[derive(Debug, Clone)]
pub(crate) struct Affine {
    gamma: Vec<f32>,
    beta: Option<Vec<f32>>,
}

/// One DiT-X block's weights.
#[derive(Debug, Clone)]
struct Block {
    in_proj: PackedLinear,
    out_proj: PackedLinear,
    q: PackedLinear,
    q_norm: Option<Affine>,
    /// Where the keys and values of the observation tokens come from.
    observation_kv: ObservationKv,
    k_norm: Option<Affine>,
    /// Attention through the weights (no `k_norm`): `Wk^T` (width -> width, no bias) and `Wv`
    /// (width -> width, with the value bias).
    through: Option<(PackedLinear, PackedLinear)>,
    proj: PackedLinear,
    mlp: HostMlp,
    adaln: PackedLinear,
}

/// Where one block's cross-attention keys and values of the observation tokens come from.
#[derive(Debug, Clone)]
enum ObservationKv {
    /// The key/value projection (width -> 2 width) of the embedded tokens: for tokens at
    /// least as wide as the width (shared with [`LanguageContext::kv`] in language policies).
    Embedded(Arc<PackedLinear>),
    /// Straight from the raw tokens: for tokens narrower than the width.
    FromTokens(TokenKv),
}

/// One block's key/value projection of the observation tokens computed from the tokens as the
/// encoder gives them, `X (We Wkv) + ((P + be) Wkv + bkv)` (as `Ditx::context_kv` does in
/// training): for tokens narrower than the width, fewer multiply-adds and weight bytes than
/// embedding them first and projecting the embedded tokens.
#[derive(Debug, Clone)]
struct TokenKv {
    /// `We Wkv`: token_dim -> 2 width, no bias.
    weight: PackedLinear,
    /// `(P + be) Wkv + bkv` for every context position, `[max_context_len, 2 width]`.
    offset: Vec<f32>,
}

impl TokenKv {
    /// Keys and values `[rows, 2 width]` of `rows` raw tokens `[rows, token_dim]`, each batch
    /// row's `obs_len` tokens at context positions 0, 1, ...
    fn forward(&self, tokens: &[f32], rows: usize, obs_len: usize, team: &Team) -> Vec<f32> {
        let mut kv = self.weight.forward_team(tokens, rows, team);
        let two_w = self.weight.d_out();
        for (r, row) in kv.chunks_exact_mut(two_w).enumerate() {
            let offset = &self.offset[(r % obs_len) * two_w..][..two_w];
            for (x, o) in row.iter_mut().zip(offset) {
                *x += o;
            }
        }
        kv
    }
}

/// What a language policy's instruction tokens go through: the adaptor to the width, then
/// every block's key/value projection of embedded tokens.
#[derive(Debug)]
struct LanguageContext {
    /// `lang_adaptor` (instruction token embeddings -> width).
    adaptor: HostMlp,
    /// Per block: the key/value projection (width -> 2 width), the very weights of the
    /// block's [`ObservationKv::Embedded`] where it has them.
    kv: Vec<Arc<PackedLinear>>,
}

impl Block {
    /// Packs one of Burn's DiT-X blocks of `net`; where tokens are narrower than the width,
    /// the observation tokens' keys and values come from the raw tokens. Also returns the
    /// block's key/value projection of embedded tokens when `language` asks for it (the
    /// instruction tokens go through it), packed once: where the observation tokens go
    /// through it as well, both hold the same weights.
    fn new(
        b: &super::ditx::DitxBlock,
        precision: WeightPrecision,
        net: &Ditx,
        language: bool,
    ) -> (Self, Option<Arc<PackedLinear>>) {
        let [token_dim, width] = net.vis_cond_obs_emb.weight.dims();
        let embedded_kv = || Arc::new(pack(&b.cross_attn.kv, precision));
        let (observation_kv, language_kv) = if token_dim < width {
            let max_len = net.vis_cond_pos_embed.dims()[1];
            let (fused, offset) = net.token_kv_weights(&b.cross_attn.kv, max_len);
            let [d, two_w] = fused.dims();
            let tokens = TokenKv {
                weight: PackedLinear::new(&host(&fused), d, two_w, None, precision),
                offset: host(&offset),
            };
            (
                ObservationKv::FromTokens(tokens),
                language.then(embedded_kv),
            )
        } else {
            let kv = embedded_kv();
            (
                ObservationKv::Embedded(Arc::clone(&kv)),
                language.then_some(kv),
            )
        };
        let block = Block {
            in_proj: pack(&b.self_attn.in_proj, precision),
            out_proj: pack(&b.self_attn.out_proj, precision),
            q: pack(&b.cross_attn.q, precision),
            q_norm: b.cross_attn.q_norm.as_ref().map(|n| Affine {
                gamma: param1(&n.gamma),
                beta: n.beta.as_ref().map(param1),
            }),
            observation_kv,
            k_norm: b.cross_attn.k_norm.as_ref().map(|n| Affine {
                gamma: param1(&n.gamma),
                beta: n.beta.as_ref().map(param1),
            }),
            through: b
                .cross_attn
                .k_norm
                .is_none()
                .then(|| through_weights(&b.cross_attn.kv, precision)),
            proj: pack(&b.cross_attn.proj, precision),
            mlp: HostMlp::new(&b.mlp, precision),
            adaln: pack(&b.adaln_modulation, precision),
        };
        (block, language_kv)
    }
}

/// Attention heads of `net`'s blocks.
fn n_heads(net: &Ditx) -> usize {
    net.blocks.first().map_or(1, |b| b.self_attn.n_head)
}

/// The context of one observation as the engine reads it: every block's cross-attention keys
/// and values, and the observation part of the condition.
#[derive(Debug, Clone)]
pub struct HostContext {
    /// Per block: keys and values, each `[batch, heads, context_len, head_dim]` (empty when
    /// attending through the weights).
    kv: Vec<(Vec<f32>, Vec<f32>)>,
    /// The embedded tokens `X` of a batch-1 context as two linear layers, `X^T` (width ->
    /// len) and `X` (len -> width), when attending through the weights: the scores are
    /// `(q Wk^T) X^T` and the output `(P X) Wv`, with no keys or values computed.
    tokens: Option<(PackedLinear, PackedLinear)>,
    /// Context tokens per batch row.
    len: usize,
    /// Batch rows.
    batch: usize,
    /// Observation part of the condition (`global_cond`), `[batch, width]`.
    global: Option<Vec<f32>>,
}

/// The engine of a whole policy: DiT-X, and the point-cloud encoder where the policy has one
/// (an image policy's ResNet runs on Burn's ops and hands its tokens over).
#[derive(Debug)]
pub struct PolicyEngine {
    /// The velocity network.
    pub ditx: DitxEngine,
    obs: Option<pointnet::HostObsEncoder>,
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

    fn obs_encoder(
        net: &PolicyNet,
        precision: WeightPrecision,
    ) -> Option<pointnet::HostObsEncoder> {
        match (&net.obs_encoder, &net.image_encoder) {
            (Some(enc), None) => Some(pointnet::HostObsEncoder::new(enc, precision)),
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
            .language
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
        TeamPool::global().run(self.ditx.solo, |team| {
            let (tokens, _) = enc.tokens(&points, &state, b, steps, team);
            let ctx = self
                .ditx
                .context_from_tokens(&tokens, lang, b, len, steps, team);
            team.is_leader().then_some(ctx)
        })
    }
}

/// Modulation vectors of every block, `[n_layer, rows, 9 width]`, for the rows they were
/// computed for (one row serves every batch row when they do not depend on the observation).
type Modulations = Arc<(usize, Vec<f32>)>;

/// Bytes of weights per sampling step below which a pass runs on one thread (measured on the
/// project's 2-core Xeon: the 0.7 MB `sim` network is fastest alone, the 15 MB `small` one on
/// both cores).
const TEAM_MIN_STEP_BYTES: usize = 4 << 20;

/// Most (t, step input) pairs whose modulation vectors a policy keeps (a few step schedules).
const MODULATION_CACHE: usize = 1024;

/// DiT-X's forward pass on the CPU over packed weights (see the module documentation).
#[derive(Debug)]
pub struct DitxEngine {
    width: usize,
    n_head: usize,
    horizon: usize,
    action_dim: usize,
    time_dim: usize,
    input_emb: PackedLinear,
    /// `[horizon, width]`.
    pos_emb: Vec<f32>,
    context_emb: PackedLinear,
    /// `[max_context_len, width]`.
    context_pos_emb: Vec<f32>,
    /// `global_cond` and its (observation steps, tokens per step).
    global_cond: Option<(PackedLinear, (usize, usize))>,
    /// The instruction tokens' path, for language policies.
    language: Option<LanguageContext>,
    time_encoders: [HostMlp; 2],
    time_adaptor: PackedLinear,
    blocks: Vec<Block>,
    final_gamma: Vec<f32>,
    final_eps: f32,
    final_mlp: HostMlp,
    has_global: bool,
    /// Whether passes run on the calling thread alone: a network this small gains nothing from
    /// a second thread and loses the time to wake and meet it.
    solo: bool,
    modulations: Mutex<HashMap<(u64, u64), Modulations>>,
}

/// `Wk^T` and `Wv` of a fused key/value projection `[width, 2 width]` (keys first).
fn through_weights(kv: &Linear, precision: WeightPrecision) -> (PackedLinear, PackedLinear) {
    let [w, two_w] = kv.weight.dims();
    let weight = host(&kv.weight.val());
    let k_t: Vec<f32> = (0..two_w / 2)
        .flat_map(|j| (0..w).map(move |c| (j, c)))
        .map(|(j, c)| weight[c * two_w + j])
        .collect();
    let v: Vec<f32> = (0..w)
        .flat_map(|c| {
            weight[c * two_w + two_w / 2..(c + 1) * two_w]
                .iter()
                .copied()
        })
        .collect();
    let v_bias = kv
        .bias
        .as_ref()
        .map(|b| host(&b.val())[two_w / 2..].to_vec());
    (
        PackedLinear::new(&k_t, two_w / 2, w, None, precision),
        PackedLinear::new(&v, w, two_w / 2, v_bias, precision),
    )
}

/// Sampling steps per context token below which attending through the weights costs less than
/// computing the keys and values of every token once (measured on the project's 2-core Xeon:
/// with 128 tokens, 1 and 2 steps are faster through the weights, 3 and more with keys/values).
const THROUGH_WEIGHTS_TOKENS_PER_STEP: usize = 48;

fn time_mlp(enc: &TimestepEncoder, precision: WeightPrecision) -> HostMlp {
    HostMlp {
        fc1: pack(&enc.fc1, precision),
        fc2: pack(&enc.fc2, precision),
    }
}

impl DitxEngine {
    /// Copies and packs the weights of `net` (`precision` says how they are stored).
    pub fn new(net: &Ditx, precision: WeightPrecision) -> Self {
        let language = net.lang_adaptor.is_some();
        let blocks = net
            .blocks
            .iter()
            .map(|b| Block::new(b, precision, net, language))
            .unzip();
        Self::with_blocks(net, blocks, n_heads(net), precision)
    }

    /// Packs the weights of `net` and drops each of Burn's blocks once it is packed, so that
    /// building the engine holds little more than one copy of the weights at any time.
    pub fn from_owned(mut net: Ditx, precision: WeightPrecision) -> Self {
        let n_head = n_heads(&net);
        let language = net.lang_adaptor.is_some();
        let blocks = std::mem::take(&mut net.blocks)
            .into_iter()
            .map(|b| Block::new(&b, precision, &net, language))
            .unzip();
        Self::with_blocks(&net, blocks, n_head, precision)
    }

    /// The engine of `net` with its blocks already packed (`net.blocks` is not read), and
    /// their key/value projections for instruction tokens where `net` has a language adaptor.
    fn with_blocks(
        net: &Ditx,
        (blocks, language_kv): (Vec<Block>, Vec<Option<Arc<PackedLinear>>>),
        n_head: usize,
        precision: WeightPrecision,
    ) -> Self {
        let width = net.timestep_target_t_adaptor.weight.dims()[1];
        let mut engine = Self {
            solo: false,
            width,
            n_head,
            horizon: net.horizon,
            action_dim: net.input_emb.weight.dims()[0],
            time_dim: net.flow_timestep_encoder.dim,
            input_emb: pack(&net.input_emb, precision),
            pos_emb: host(&net.pos_emb.val()),
            context_emb: pack(&net.vis_cond_obs_emb, precision),
            context_pos_emb: host(&net.vis_cond_pos_embed.val()),
            global_cond: net
                .global_cond
                .as_ref()
                .zip(net.global_layout)
                .map(|(l, layout)| (pack(l, precision), layout)),
            language: net.lang_adaptor.as_ref().map(|m| LanguageContext {
                adaptor: HostMlp::new(m, precision),
                kv: language_kv.into_iter().flatten().collect(),
            }),
            time_encoders: [
                time_mlp(&net.flow_timestep_encoder, precision),
                time_mlp(&net.flow_target_t_encoder, precision),
            ],
            time_adaptor: pack(&net.timestep_target_t_adaptor, precision),
            blocks,
            final_gamma: param1(&net.final_layer.norm_final.gamma),
            final_eps: net.final_layer.norm_final.epsilon as f32,
            final_mlp: HostMlp::new(&net.final_layer.ffn_final, precision),
            has_global: net.global_cond.is_some(),
            modulations: Mutex::new(HashMap::new()),
        };
        engine.solo = engine.step_weight_bytes() < TEAM_MIN_STEP_BYTES;
        engine
    }

    /// Whether every pass runs on the calling thread alone (a network under 4 MB of weights per
    /// step): several passes may then run side by side on different threads.
    pub fn is_single_threaded(&self) -> bool {
        self.solo
    }

    /// Whether the engine computes this network: not with `pre_norm_modality`, whose context
    /// keys/values depend on t, and not the `mdt` / `dit` block ablations (those run on Burn's
    /// ops).
    pub fn supports(net: &Ditx) -> bool {
        !net.context_depends_on_time() && net.blocks.iter().all(|b| b.kind == BlockKind::Ditx)
    }

    /// Everything sampling with `steps` network calls needs from one observation's context
    /// tokens: the observation part of the condition, and either the embedded tokens' keys and
    /// values of every block (as [`Ditx::embed_context`] then [`Ditx::context_kv`]) or, for few
    /// steps at batch 1, the embedded tokens themselves to attend through the weights. A
    /// language policy's instruction embeddings (`lang`, with their token count) go through
    /// `lang_adaptor` and follow the observation tokens, without positional embedding.
    ///
    /// # Shapes
    /// - tokens: `[batch, len, token_dim]`, lang: `[batch, lang_len, lang_width]`
    pub fn context_from_tokens(
        &self,
        tokens: &[f32],
        lang: Option<(&[f32], usize)>,
        batch: usize,
        len: usize,
        steps: usize,
        team: &Team,
    ) -> HostContext {
        let (w, hd) = (self.width, self.width / self.n_head);
        let token_dim = self.context_emb.d_in();
        let global = self.global_cond.as_ref().map(|(layer, (steps, per_step))| {
            let pooled: Vec<f32> = (0..batch)
                .flat_map(|b| {
                    (0..*steps).flat_map(move |s| {
                        let tok = (b * len + s * per_step + per_step - 1) * token_dim;
                        tokens[tok..tok + token_dim].iter().copied()
                    })
                })
                .collect();
            layer.forward_team(&pooled, batch, team)
        });
        let lang = match (lang, &self.language) {
            (Some((lang, lang_len)), Some(language)) => Some((
                language
                    .adaptor
                    .forward(lang, batch * lang_len, gelu_tanh, team),
                lang_len,
                &language.kv,
            )),
            _ => None,
        };
        let lang_len = lang.as_ref().map_or(0, |(_, n, _)| *n);
        let obs_len = len;
        let len = obs_len + lang_len;
        // Row b of `first` (`first_len` rows each) followed by row b of `then` (`then_len`).
        let interleave = |first: &[f32], first_len: usize, then: &[f32], then_len: usize, d| {
            (0..batch)
                .flat_map(|b| {
                    first[b * first_len * d..(b + 1) * first_len * d]
                        .iter()
                        .chain(&then[b * then_len * d..(b + 1) * then_len * d])
                        .copied()
                })
                .collect::<Vec<f32>>()
        };
        // The observation tokens embedded to the width, with their positional embedding.
        let embed = || {
            let mut vis = self.context_emb.forward_team(tokens, batch * obs_len, team);
            for (r, row) in vis.chunks_exact_mut(w).enumerate() {
                for (v, p) in row
                    .iter_mut()
                    .zip(&self.context_pos_emb[(r % obs_len) * w..])
                {
                    *v += p;
                }
            }
            vis
        };
        let through = batch == 1
            && steps * THROUGH_WEIGHTS_TOKENS_PER_STEP <= len
            && self.blocks.iter().all(|b| b.through.is_some());
        if through {
            let vis = match &lang {
                Some((l, _, _)) => interleave(&embed(), obs_len, l, lang_len, w),
                None => embed(),
            };
            let x_t: Vec<f32> = (0..w)
                .flat_map(|c| vis.iter().skip(c).step_by(w).copied())
                .collect();
            let as_linear = |m: &[f32], d_in, d_out| {
                PackedLinear::new(m, d_in, d_out, None, WeightPrecision::F32)
            };
            return HostContext {
                kv: Vec::new(),
                tokens: Some((as_linear(&x_t, w, len), as_linear(&vis, len, w))),
                len,
                batch,
                global,
            };
        }
        // Embedded once, by the first block that projects the embedded tokens.
        let mut embedded: Option<Vec<f32>> = None;
        let kv = self
            .blocks
            .iter()
            .enumerate()
            .map(|(l, block)| {
                let obs = match &block.observation_kv {
                    ObservationKv::Embedded(kv) => {
                        let vis = embedded.get_or_insert_with(embed);
                        kv.forward_team(vis, batch * obs_len, team)
                    }
                    ObservationKv::FromTokens(tk) => {
                        tk.forward(tokens, batch * obs_len, obs_len, team)
                    }
                };
                let kv = match &lang {
                    Some((lang, _, lang_kv)) => {
                        let lang = lang_kv[l].forward_team(lang, batch * lang_len, team);
                        interleave(&obs, obs_len, &lang, lang_len, 2 * w)
                    }
                    None => obs,
                };
                // [batch, len, (k | v), heads, head_dim] -> k, v: [batch, heads, len, head_dim]
                let mut k = vec![0f32; batch * len * w];
                let mut v = vec![0f32; batch * len * w];
                for b in 0..batch {
                    for i in 0..len {
                        let row = &kv[(b * len + i) * 2 * w..][..2 * w];
                        for head in 0..self.n_head {
                            let dst = ((b * self.n_head + head) * len + i) * hd;
                            k[dst..dst + hd].copy_from_slice(&row[head * hd..][..hd]);
                            v[dst..dst + hd].copy_from_slice(&row[w + head * hd..][..hd]);
                        }
                    }
                }
                if let Some(norm) = &block.k_norm {
                    self.head_norm(&mut k, norm);
                }
                (k, v)
            })
            .collect();
        HostContext {
            kv,
            tokens: None,
            len,
            batch,
            global,
        }
    }

    /// As [`DitxEngine::context_from_tokens`], on the engine's threads.
    pub fn context(
        &self,
        tokens: &[f32],
        lang: Option<(&[f32], usize)>,
        batch: usize,
        len: usize,
        steps: usize,
    ) -> HostContext {
        TeamPool::global().run(self.solo, |team| {
            let ctx = self.context_from_tokens(tokens, lang, batch, len, steps, team);
            team.is_leader().then_some(ctx)
        })
    }

    /// Bytes of weights one sampling step reads once the modulation vectors are cached (the
    /// action-token path: embedding, self-attention, cross-attention queries and output, MLPs,
    /// output head).
    pub fn step_weight_bytes(&self) -> usize {
        let blocks: usize = self
            .blocks
            .iter()
            .map(|b| {
                b.in_proj.weight_bytes()
                    + b.out_proj.weight_bytes()
                    + b.q.weight_bytes()
                    + b.proj.weight_bytes()
                    + b.mlp.weight_bytes()
            })
            .sum();
        blocks + self.input_emb.weight_bytes() + self.final_mlp.weight_bytes()
    }

    /// One observation's context from Burn's cross-attention keys/values
    /// ([`Ditx::context_kv`]) and observation condition (for checking the engine against Burn).
    #[cfg(test)]
    pub fn context_from_burn(
        &self,
        kv: &[super::attention::CrossKv],
        global: Option<&Tensor<2>>,
    ) -> HostContext {
        let [batch, _, len, _] = kv.first().map_or([0; 4], |kv| kv.k.dims());
        HostContext {
            kv: kv.iter().map(|kv| (host(&kv.k), host(&kv.v))).collect(),
            tokens: None,
            len,
            batch,
            global: global.map(host),
        }
    }

    /// The time condition c for one (t, step input), `[width]`.
    fn time_condition(&self, t: f64, step: f64, team: &Team) -> Vec<f32> {
        let emb = |x: f64, enc: &HostMlp| {
            let half = self.time_dim / 2;
            let step = (10000f64).ln() / (half as f64 - 1.0);
            let x = x as f32;
            let args: Vec<f32> = (0..half)
                .map(|i| x * (-(i as f64) * step).exp() as f32)
                .collect();
            let sincos: Vec<f32> = args
                .iter()
                .map(|a| a.sin())
                .chain(args.iter().map(|a| a.cos()))
                .collect();
            enc.forward(&sincos, 1, mish, team)
        };
        let mut both = emb(t, &self.time_encoders[0]);
        both.extend(emb(step, &self.time_encoders[1]));
        self.time_adaptor.forward_team(&both, 1, team)
    }

    /// Every block's modulation vectors at (t, step input) for this context: one row, or one
    /// per batch row with the observation part of the condition.
    fn compute_modulations(
        &self,
        t: f64,
        step: f64,
        ctx: &HostContext,
        team: &Team,
    ) -> Modulations {
        let c = self.time_condition(t, step, team);
        let (mut c, rows) = match &ctx.global {
            Some(global) => (
                global
                    .chunks_exact(self.width)
                    .flat_map(|g| g.iter().zip(&c).map(|(g, c)| g + c))
                    .collect(),
                ctx.batch,
            ),
            None => (c, 1),
        };
        silu(&mut c);
        let mut all = Vec::with_capacity(self.blocks.len() * rows * 9 * self.width);
        for b in &self.blocks {
            all.extend(b.adaln.forward_team(&c, rows, team));
        }
        Arc::new((rows, all))
    }

    fn lock_cache(&self) -> std::sync::MutexGuard<'_, HashMap<(u64, u64), Modulations>> {
        // The cache holds only values computed from the weights: a panic elsewhere cannot leave
        // it inconsistent.
        self.modulations
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// The velocity `v(x, t, step | context)`.
    ///
    /// # Shapes
    /// - x: `[batch, horizon, action_dim]` -> `[batch, horizon, action_dim]`
    pub fn velocity(&self, x: &[f32], t: f64, step: f64, ctx: &HostContext) -> Vec<f32> {
        let hz = self.horizon;
        let batch = ctx.batch;
        assert!(
            !self.has_global || ctx.global.is_some(),
            "a DiT-X with global_cond needs the context's observation condition"
        );
        assert_eq!(
            x.len(),
            batch * hz * self.action_dim,
            "x is not [batch, horizon, action_dim]"
        );
        // Without the observation path, the modulation vectors depend on (t, step) only.
        let key = (t.to_bits(), step.to_bits());
        let cached = match ctx.global {
            None => self.lock_cache().get(&key).cloned(),
            Some(_) => None,
        };
        let (v, mods) = TeamPool::global().run(self.solo, |team| {
            let mods = match &cached {
                Some(m) => m.clone(),
                None => self.compute_modulations(t, step, ctx, team),
            };
            let v = self.forward_on(x, &mods, ctx, team);
            team.is_leader().then_some((v, mods))
        });
        if cached.is_none() && ctx.global.is_none() {
            let mut cache = self.lock_cache();
            if cache.len() >= MODULATION_CACHE {
                cache.clear();
            }
            cache.insert(key, mods);
        }
        v
    }

    /// One thread's part of the forward pass with the modulation vectors `mods`.
    fn forward_on(
        &self,
        x: &[f32],
        mods: &Modulations,
        ctx: &HostContext,
        team: &Team,
    ) -> Vec<f32> {
        let (w, hz, batch) = (self.width, self.horizon, ctx.batch);
        let rows = batch * hz;
        let (mod_rows, mods) = (mods.0, &mods.1);
        // Modulation chunk `k` (shift, scale, gate x self-attention, cross-attention, MLP) of
        // block `l` for token row `r`.
        let chunk = |l: usize, r: usize, k: usize| -> &[f32] {
            let b = if mod_rows == 1 { 0 } else { r / hz };
            &mods[((l * mod_rows + b) * 9 + k) * w..][..w]
        };
        let mut h = self.input_emb.forward_team(x, rows, team);
        for (r, row) in h.chunks_exact_mut(w).enumerate() {
            for (v, p) in row.iter_mut().zip(&self.pos_emb[(r % hz) * w..]) {
                *v += p;
            }
        }
        let modulate = |h: &[f32], l: usize, k: usize| -> Vec<f32> {
            let mut a = h.to_vec();
            layer_norm_rows(&mut a, w, 1e-6);
            for (r, row) in a.chunks_exact_mut(w).enumerate() {
                let (shift, scale) = (chunk(l, r, k), chunk(l, r, k + 1));
                for ((v, sh), sc) in row.iter_mut().zip(shift).zip(scale) {
                    *v = *v * (1.0 + sc) + sh;
                }
            }
            a
        };
        let add_gated = |h: &mut [f32], y: &[f32], l: usize, k: usize| {
            for (r, (row, y)) in h.chunks_exact_mut(w).zip(y.chunks_exact(w)).enumerate() {
                for ((v, y), g) in row.iter_mut().zip(y).zip(chunk(l, r, k)) {
                    *v += g * y;
                }
            }
        };
        for (l, block) in self.blocks.iter().enumerate() {
            let a = modulate(&h, l, 0);
            let qkv = block.in_proj.forward_team(&a, rows, team);
            let att = self.self_attention(&qkv, batch);
            add_gated(&mut h, &block.out_proj.forward_team(&att, rows, team), l, 2);

            let a = modulate(&h, l, 3);
            let mut q = block.q.forward_team(&a, rows, team);
            if let Some(norm) = &block.q_norm {
                self.head_norm(&mut q, norm);
            }
            let att = match (&ctx.tokens, &block.through) {
                (Some((x_t, x)), Some((k_t, v))) => {
                    self.attend_through_weights(&q, k_t, v, x_t, x, team)
                }
                _ => {
                    let (k, v) = &ctx.kv[l];
                    self.cross_attention(&q, k, v, batch, ctx.len)
                }
            };
            add_gated(&mut h, &block.proj.forward_team(&att, rows, team), l, 5);

            let a = modulate(&h, l, 6);
            add_gated(&mut h, &block.mlp.forward(&a, rows, gelu_tanh, team), l, 8);
        }
        rms_norm_rows(&mut h, &self.final_gamma, self.final_eps);
        self.final_mlp.forward(&h, rows, gelu_tanh, team)
    }

    /// Per-head LayerNorm of queries `[rows, width]` (eps 1e-5, as `CrossAttention`'s).
    fn head_norm(&self, q: &mut [f32], norm: &Affine) {
        let hd = self.width / self.n_head;
        for head in q.chunks_exact_mut(hd) {
            layer_norm_rows(head, hd, 1e-5);
            for (i, v) in head.iter_mut().enumerate() {
                *v = *v * norm.gamma[i] + norm.beta.as_ref().map_or(0.0, |b| b[i]);
            }
        }
    }

    /// Cross-attention of batch-1 queries `[horizon, width]` without keys or values: per head,
    /// scores `(q_h Wk_h^T) X^T / sqrt(head_dim)` and output `(P_h X) Wv_h + bv_h` (the key bias
    /// shifts every score of a query alike, which the softmax ignores). Heads merged back:
    /// `[horizon, width]`.
    fn attend_through_weights(
        &self,
        q: &[f32],
        k_t: &PackedLinear,
        v: &PackedLinear,
        x_t: &PackedLinear,
        x: &PackedLinear,
        team: &Team,
    ) -> Vec<f32> {
        let (w, hz) = (self.width, self.horizon);
        let hd = w / self.n_head;
        let heads = 0..self.n_head;
        let qk: Vec<f32> = heads
            .clone()
            .flat_map(|h| k_t.forward_team_part(q, hz, h * hd..(h + 1) * hd, 0..w, team, |_| {}))
            .collect();
        let mut p = x_t.forward_team(&qk, self.n_head * hz, team);
        let scale = 1.0 / (hd as f32).sqrt();
        for row in p.chunks_exact_mut(x_t.d_out()) {
            row.iter_mut().for_each(|s| *s *= scale);
            softmax(row);
        }
        let px = x.forward_team(&p, self.n_head * hz, team);
        let mut out = vec![0f32; hz * w];
        for h in heads {
            let cols = h * hd..(h + 1) * hd;
            let y = v.forward_team_part(
                &px[h * hz * w..(h + 1) * hz * w],
                hz,
                0..w,
                cols.clone(),
                team,
                |_| {},
            );
            for i in 0..hz {
                out[i * w + cols.start..i * w + cols.end]
                    .copy_from_slice(&y[i * w + cols.start..i * w + cols.end]);
            }
        }
        out
    }

    /// Self-attention of the action tokens from fused q/k/v rows `[batch * horizon, 3 width]`,
    /// heads merged back: `[batch * horizon, width]`.
    fn self_attention(&self, qkv: &[f32], batch: usize) -> Vec<f32> {
        let (w, hz) = (self.width, self.horizon);
        let hd = w / self.n_head;
        let scale = 1.0 / (hd as f32).sqrt();
        let mut out = vec![0f32; batch * hz * w];
        let mut p = vec![0f32; hz];
        for b in 0..batch {
            for head in 0..self.n_head {
                let at = |i: usize, part: usize| {
                    &qkv[(b * hz + i) * 3 * w + part * w + head * hd..][..hd]
                };
                for i in 0..hz {
                    let o = &mut out[(b * hz + i) * w + head * hd..][..hd];
                    attend(at(i, 0), |j| at(j, 1), |j| at(j, 2), scale, &mut p, o);
                }
            }
        }
        out
    }

    /// Cross-attention of queries `[batch * horizon, width]` to keys/values `[batch, heads,
    /// len, head_dim]`, heads merged back: `[batch * horizon, width]`.
    fn cross_attention(
        &self,
        q: &[f32],
        k: &[f32],
        v: &[f32],
        batch: usize,
        len: usize,
    ) -> Vec<f32> {
        let (w, hz) = (self.width, self.horizon);
        let hd = w / self.n_head;
        let scale = 1.0 / (hd as f32).sqrt();
        let mut out = vec![0f32; batch * hz * w];
        let mut p = vec![0f32; len];
        for b in 0..batch {
            for head in 0..self.n_head {
                let base = (b * self.n_head + head) * len * hd;
                let (k, v) = (&k[base..base + len * hd], &v[base..base + len * hd]);
                for i in 0..hz {
                    let q = &q[(b * hz + i) * w + head * hd..][..hd];
                    let o = &mut out[(b * hz + i) * w + head * hd..][..hd];
                    let (key, value) = (
                        |j: usize| &k[j * hd..(j + 1) * hd],
                        |j: usize| &v[j * hd..(j + 1) * hd],
                    );
                    attend(q, key, value, scale, &mut p, o);
                }
            }
        }
        out
    }
}

/// `o = sum_j softmax_j(scale q . key(j)) value(j)` over the `p.len()` keys (`p` is scratch).
fn attend<'a>(
    q: &[f32],
    key: impl Fn(usize) -> &'a [f32],
    value: impl Fn(usize) -> &'a [f32],
    scale: f32,
    p: &mut [f32],
    o: &mut [f32],
) {
    for (j, p) in p.iter_mut().enumerate() {
        *p = dot(q, key(j)) * scale;
    }
    softmax(p);
    for (j, p) in p.iter().enumerate() {
        axpy(*p, value(j), o);
    }
}

/// Dot product over 16 independent partial sums (so that it vectorises).
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 16];
    let (ca, cb) = (a.chunks_exact(16), b.chunks_exact(16));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(a, b)| a * b)
        .sum();
    for (a, b) in ca.zip(cb) {
        for i in 0..16 {
            acc[i] += a[i] * b[i];
        }
    }
    acc.iter().sum::<f32>() + tail
}

fn axpy(a: f32, x: &[f32], y: &mut [f32]) {
    for (y, x) in y.iter_mut().zip(x) {
        *y += a * x;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::DitxConfig;
    use burn::module::Module;
    use burn::tensor::{Device, Distribution};

    /// Context tokens: enough for one step through the weights.
    const LEN: usize = THROUGH_WEIGHTS_TOKENS_PER_STEP;
    /// Instruction tokens of the language networks.
    const LANG_LEN: usize = 5;

    fn net(cfg: &DitxConfig, global: bool, seed: u64) -> Ditx {
        net_with(cfg, global, seed, 0.1)
    }

    fn net_with(cfg: &DitxConfig, global: bool, seed: u64, std: f64) -> Ditx {
        let device = Device::flex();
        let mut net = Ditx::new(cfg, 3, 4, 10, LEN, &device);
        if global {
            net = net.with_global_cond(2, LEN / 2, 10, &device);
        }
        net.map(&mut crate::weights::tests_support::Perturb { std, seed })
    }

    /// The engine and Burn's cached forward pass on the same inputs, batch 2 (keys and values
    /// computed once).
    fn compare(net: &Ditx, precision: WeightPrecision) -> (f32, f32) {
        compare_with(net, precision, 2, 10)
    }

    /// As [`compare`] for `batch` rows and a context prepared for `steps` calls (1 row and few
    /// steps: attention through the weights).
    fn compare_with(
        net: &Ditx,
        precision: WeightPrecision,
        batch: usize,
        steps: usize,
    ) -> (f32, f32) {
        let device = Device::flex();
        let mut engine = DitxEngine::new(net, precision);
        // The test networks are small enough to run alone: make them run on the whole team.
        engine.solo = false;
        let x = Tensor::<3>::random([batch, 4, 3], Distribution::Normal(0.0, 1.0), &device);
        let vis = Tensor::<3>::random([batch, LEN, 10], Distribution::Normal(0.0, 1.0), &device);
        // Instruction tokens when the network has a language projection.
        let lang = net.lang_adaptor.as_ref().map(|a| {
            let d = a.fc1.weight.dims()[0];
            Tensor::<3>::random(
                [batch, LANG_LEN, d],
                Distribution::Normal(0.0, 1.0),
                &device,
            )
        });
        let ctx = net.embed_context(vis.clone(), lang.clone());
        let (t, step) = (0.3, 0.5);
        let c = net.condition(
            Tensor::full([batch], t, &device),
            Tensor::full([batch], step, &device),
            &ctx,
        );
        let kv = net.context_kv(&ctx, &c);
        let want = host(&net.forward_cached(x.clone(), c, &kv));
        // The engine's own context from the tokens, against Burn's.
        let lang_host = lang.as_ref().map(host);
        let host_ctx = engine.context(
            &host(&vis),
            lang_host.as_deref().map(|l| (l, LANG_LEN)),
            batch,
            LEN,
            steps,
        );
        assert_eq!(
            host_ctx.tokens.is_some(),
            batch == 1 && steps == 1 && !net.blocks.iter().any(|b| b.cross_attn.k_norm.is_some()),
            "attention through the weights exactly for batch 1, few steps, no k_norm"
        );
        let burn_ctx = engine.context_from_burn(&kv, ctx.global.as_ref());
        let pairs = || {
            host_ctx
                .kv
                .iter()
                .zip(&burn_ctx.kv)
                .flat_map(|(a, b)| a.0.iter().zip(&b.0).chain(a.1.iter().zip(&b.1)))
                .chain(
                    host_ctx
                        .global
                        .iter()
                        .flatten()
                        .zip(burn_ctx.global.iter().flatten()),
                )
        };
        let ctx_err = pairs().map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
        let ctx_size = pairs().map(|(_, b)| b.abs()).fold(0.0, f32::max);
        if precision == WeightPrecision::F32 && host_ctx.tokens.is_none() {
            assert!(
                ctx_err < 1e-5 * ctx_size.max(1.0),
                "context from tokens: {ctx_err}"
            );
        }
        let got = engine.velocity(&host(&x), t, step, &host_ctx);
        // Twice: the second call reads the cached modulation vectors.
        assert_eq!(got, engine.velocity(&host(&x), t, step, &host_ctx));
        let err = want
            .iter()
            .zip(&got)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        let size = want.iter().map(|v| v.abs()).fold(0.0, f32::max);
        (err, size)
    }

    fn cfg() -> DitxConfig {
        DitxConfig {
            n_layer: 2,
            n_head: 2,
            n_emb: 80,
            time_embed_dim: 8,
            ..DitxConfig::default()
        }
    }

    #[test]
    fn engine_equals_burn_forward() {
        let net = net(&cfg(), false, 3);
        // Tokens 10 wide, width 80: keys and values straight from the raw tokens.
        assert!(DitxEngine::new(&net, WeightPrecision::F32)
            .blocks
            .iter()
            .all(|b| matches!(b.observation_kv, ObservationKv::FromTokens(_))));
        let (err, size) = compare(&net, WeightPrecision::F32);
        assert!(
            size > 1e-2,
            "the perturbed network should not be near zero: {size}"
        );
        assert!(err < 1e-5 * size.max(1.0), "{err} (output size {size})");
    }

    #[test]
    fn engine_equals_burn_forward_with_qk_norm_bias_and_global_cond() {
        let cfg = DitxConfig {
            qk_norm: true,
            qkv_bias: true,
            ..cfg()
        };
        let (err, size) = compare(&net(&cfg, true, 4), WeightPrecision::F32);
        assert!(size > 1e-2, "{size}");
        assert!(err < 1e-5 * size.max(1.0), "{err} (output size {size})");
    }

    #[test]
    fn attention_through_the_weights_equals_burn_forward() {
        let cfg = DitxConfig {
            qkv_bias: true,
            ..cfg()
        };
        let (err, size) = compare_with(&net(&cfg, false, 6), WeightPrecision::F32, 1, 1);
        assert!(size > 1e-2, "{size}");
        assert!(err < 1e-5 * size.max(1.0), "{err} (output size {size})");
        // With k_norm the keys must be computed: the engine falls back to them.
        let cfg = DitxConfig {
            qk_norm: true,
            ..cfg
        };
        let (err, size) = compare_with(&net(&cfg, true, 7), WeightPrecision::F32, 1, 1);
        assert!(err < 1e-5 * size.max(1.0), "{err} (output size {size})");
    }

    #[test]
    fn engine_equals_burn_forward_with_language_tokens() {
        let cfg = DitxConfig {
            lang_feature_dim: Some(12),
            ..cfg()
        };
        // Keys/values (batch 2) and attention through the weights (batch 1, one step).
        for (batch, steps, seed) in [(2, 10, 8), (1, 1, 9)] {
            let net = net(&cfg, true, seed);
            let (err, size) = compare_with(&net, WeightPrecision::F32, batch, steps);
            assert!(size > 1e-2, "{size}");
            assert!(
                err < 1e-5 * size.max(1.0),
                "batch {batch}: {err} (size {size})"
            );
        }
    }

    #[test]
    fn engine_equals_burn_forward_with_tokens_wider_than_the_width() {
        // Tokens 10 wide, width 8: the keys and values come from the embedded tokens, with and
        // without instruction tokens, computed (batch 2) and through the weights (batch 1).
        for lang_feature_dim in [None, Some(12)] {
            let cfg = DitxConfig {
                n_emb: 8,
                lang_feature_dim,
                ..cfg()
            };
            for (batch, steps, seed) in [(2, 10, 10), (1, 1, 11)] {
                let net = net(&cfg, true, seed);
                let engine = DitxEngine::new(&net, WeightPrecision::F32);
                for (l, block) in engine.blocks.iter().enumerate() {
                    let ObservationKv::Embedded(kv) = &block.observation_kv else {
                        panic!("block {l}: expected the embedded tokens' projection");
                    };
                    // The instruction tokens use the very same packed weights, not a copy.
                    if let Some(language) = &engine.language {
                        assert!(Arc::ptr_eq(kv, &language.kv[l]), "block {l}");
                    }
                }
                assert_eq!(engine.language.is_some(), lang_feature_dim.is_some());
                let (err, size) = compare_with(&net, WeightPrecision::F32, batch, steps);
                assert!(size > 1e-2, "{size}");
                assert!(
                    err < 1e-5 * size.max(1.0),
                    "language {lang_feature_dim:?}, batch {batch}: {err} (size {size})"
                );
            }
        }
    }

    #[test]
    fn bf16_weights_stay_close_to_f32() {
        // Weights of the size of a trained network's (a network perturbed by 0.3 everywhere is
        // chaotic enough that any rounding changes its output by tens of percent).
        let (err, size) = compare(&net_with(&cfg(), false, 5, 0.05), WeightPrecision::Bf16);
        // bf16 keeps 8 mantissa bits: measured below 0.5% of the output over 30 networks.
        assert!(err > 0.0, "bf16 gave the f32 result exactly");
        assert!(err < 2e-2 * size, "{err} (output size {size})");
    }
}
