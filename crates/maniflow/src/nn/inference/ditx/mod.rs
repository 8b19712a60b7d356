//! DiT-X's forward pass on the engine: packing the network ([`DitxEngine::new`]), one
//! observation's context ([`DitxEngine::context_from_tokens`]) and the velocity at (x, t, step)
//! ([`DitxEngine::velocity`]); the blocks' weights are in [`block`], the attention in
//! [`attention`].

mod attention;
mod block;

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use self::block::{n_heads, Block, LanguageContext, ObservationKv};
use super::kernels::{
    gelu_tanh, layer_norm_rows, mish, rms_norm_rows, silu, PackedLinear, WeightPrecision,
};
use super::team::{Team, TeamPool};
use super::{host, pack, param1, HostMlp};
use crate::nn::ditx::{BlockKind, Ditx};
use crate::nn::embedding::TimestepEncoder;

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
        kv: &[crate::nn::attention::CrossKv],
        global: Option<&burn::tensor::Tensor<2>>,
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
        self.velocity_committed(x, t, step, ctx, None)
    }

    /// [`DitxEngine::velocity`] where some action tokens are committed (real-time chunking):
    /// `committed[r]` (one per token row, `[batch * horizon]`) marks the tokens modulated at
    /// time 1 instead of `t` (the caller puts the committed actions into `x` there).
    ///
    /// # Shapes
    /// - x: `[batch, horizon, action_dim]` -> `[batch, horizon, action_dim]`
    pub fn velocity_committed(
        &self,
        x: &[f32],
        t: f64,
        step: f64,
        ctx: &HostContext,
        committed: Option<&[bool]>,
    ) -> Vec<f32> {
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
        if let Some(c) = committed {
            assert_eq!(c.len(), batch * hz, "committed is not [batch * horizon]");
        }
        // Without the observation path, the modulation vectors depend on (t, step) only.
        let lookup = |t: f64| {
            let key = (t.to_bits(), step.to_bits());
            let cached = match ctx.global {
                None => self.lock_cache().get(&key).cloned(),
                Some(_) => None,
            };
            (key, cached)
        };
        let (key, cached) = lookup(t);
        let done = committed.map(|c| (lookup(1.0), c));
        let (v, mods, done_mods) = TeamPool::global().run(self.solo, |team| {
            let mods = match &cached {
                Some(m) => m.clone(),
                None => self.compute_modulations(t, step, ctx, team),
            };
            let done_mods = done.as_ref().map(|((_, cached), c)| {
                let m = match cached {
                    Some(m) => m.clone(),
                    None => self.compute_modulations(1.0, step, ctx, team),
                };
                (m, *c)
            });
            let v = self.forward_on(x, &mods, done_mods.as_ref(), ctx, team);
            team.is_leader()
                .then_some((v, mods, done_mods.map(|(m, _)| m)))
        });
        if ctx.global.is_none() {
            let mut fresh = Vec::new();
            if cached.is_none() {
                fresh.push((key, mods));
            }
            if let (Some(((key, None), _)), Some(m)) = (done, done_mods) {
                fresh.push((key, m));
            }
            if !fresh.is_empty() {
                let mut cache = self.lock_cache();
                if cache.len() + fresh.len() > MODULATION_CACHE {
                    cache.clear();
                }
                cache.extend(fresh);
            }
        }
        v
    }

    /// One thread's part of the forward pass with the modulation vectors `mods`.
    /// `done`: the modulation vectors at time 1 and which token rows read them (committed
    /// actions), if any.
    fn forward_on(
        &self,
        x: &[f32],
        mods: &Modulations,
        done: Option<&(Modulations, &[bool])>,
        ctx: &HostContext,
        team: &Team,
    ) -> Vec<f32> {
        let (w, hz, batch) = (self.width, self.horizon, ctx.batch);
        let rows = batch * hz;
        // Modulation chunk `k` (shift, scale, gate x self-attention, cross-attention, MLP) of
        // block `l` for token row `r`.
        let chunk = |l: usize, r: usize, k: usize| -> &[f32] {
            let m = match done {
                Some((done, committed)) if committed[r] => done,
                _ => mods,
            };
            let (mod_rows, mods) = (m.0, &m.1);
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
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::ditx::DitxConfig;
    use burn::module::Module;
    use burn::tensor::{Device, Distribution, Tensor};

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

    /// With committed tokens (real-time chunking), the engine modulates them at time 1 as
    /// Burn's per-token condition does, with and without the observation path in c.
    #[test]
    fn committed_tokens_are_modulated_at_time_one_as_on_burn() {
        use crate::nn::trunk::{CommittedPrefix, Context, Trunk};
        let device = Device::flex();
        for global in [false, true] {
            let net = net(&cfg(), global, 5);
            let mut engine = DitxEngine::new(&net, WeightPrecision::F32);
            engine.solo = false;
            let x = Tensor::<3>::random([2, 4, 3], Distribution::Normal(0.0, 1.0), &device);
            let vis = Tensor::<3>::random([2, LEN, 10], Distribution::Normal(0.0, 1.0), &device);
            let mask = [1.0f32, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0];
            let prefix = CommittedPrefix {
                actions: Tensor::random([2, 4, 3], Distribution::Normal(0.0, 1.0), &device),
                mask: Tensor::from_data(
                    burn::tensor::TensorData::new(mask.to_vec(), [2, 4]),
                    &device,
                ),
            };
            let (t, step) = (0.3, 0.5);
            let ctx = Context::from_tokens(vis.clone()).with_prefix(Some(prefix.clone()));
            let want = host(&Trunk::Ditx(&net).forward(
                x.clone(),
                Tensor::full([2], t, &device),
                Tensor::full([2], step, &device),
                &ctx,
            ));
            let host_ctx = engine.context(&host(&vis), None, 2, LEN, 10);
            let committed: Vec<bool> = mask.iter().map(|m| *m > 0.5).collect();
            let x = host(&prefix.apply(x));
            for _ in 0..2 {
                // The second call reads both sets of modulation vectors from the cache.
                let got = engine.velocity_committed(&x, t, step, &host_ctx, Some(&committed));
                let err = want
                    .iter()
                    .zip(&got)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f32::max);
                assert!(err < 1e-4, "global {global}: {err}");
            }
            // Not the plain velocity: the committed tokens' time matters.
            let plain = engine.velocity(&x, t, step, &host_ctx);
            assert!(want.iter().zip(&plain).any(|(a, b)| (a - b).abs() > 1e-3));
        }
    }
}
