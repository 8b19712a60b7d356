//! T5's encoder (Hugging Face `T5EncoderModel`, the stack the authors use through
//! `load_T5_encoder`): token embeddings, then layers of pre-norm self-attention with bucketed
//! relative position biases (computed in the first layer, shared by all) and a pre-norm
//! feed-forward (ReLU, or gated GELU as in T5 v1.1 / FLAN-T5), RMS layer norms without bias, a
//! final norm. T5 does not scale attention scores by `1/sqrt(head_dim)`.

use serde::Deserialize;

use maniflow::nn::inference::kernels::rms_norm_rows;

use crate::ops::{self_attention, Activation, Linear, Weights};
use crate::{Error, Result};

/// The fields of a T5 `config.json` the encoder reads.
#[derive(Debug, Clone, Deserialize)]
pub struct T5Config {
    /// Vocabulary size.
    pub vocab_size: usize,
    /// Width of every token.
    pub d_model: usize,
    /// Width of one attention head.
    pub d_kv: usize,
    /// Feed-forward width.
    pub d_ff: usize,
    /// Encoder layers.
    pub num_layers: usize,
    /// Attention heads.
    pub num_heads: usize,
    /// Relative position buckets.
    #[serde(default = "buckets")]
    pub relative_attention_num_buckets: usize,
    /// Distance beyond which relative positions share the last bucket.
    #[serde(default = "max_distance")]
    pub relative_attention_max_distance: usize,
    /// Layer norm epsilon.
    #[serde(default = "eps")]
    pub layer_norm_epsilon: f64,
    /// `relu` (T5), `gated-gelu` (T5 v1.1, FLAN-T5) or `gated-<act>` / `<act>`.
    #[serde(default = "relu")]
    pub feed_forward_proj: String,
}

fn buckets() -> usize {
    32
}
fn max_distance() -> usize {
    128
}
fn eps() -> f64 {
    1e-6
}
fn relu() -> String {
    "relu".into()
}

#[derive(Debug, Clone)]
enum FeedForward {
    Plain {
        wi: Linear,
        wo: Linear,
    },
    Gated {
        wi_0: Linear,
        wi_1: Linear,
        wo: Linear,
    },
}

#[derive(Debug, Clone)]
struct Layer {
    attn_norm: Vec<f32>,
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    ff_norm: Vec<f32>,
    ff: FeedForward,
}

/// A T5 encoder with its weights.
#[derive(Debug, Clone)]
pub struct T5Encoder {
    /// Its config.
    pub config: T5Config,
    embed: Vec<f32>,
    /// `[buckets, heads]`.
    relative_bias: Vec<f32>,
    layers: Vec<Layer>,
    final_norm: Vec<f32>,
    act: Activation,
}

impl T5Encoder {
    /// The encoder of `config` from a checkpoint's tensors (a `T5EncoderModel` or a whole
    /// `T5ForConditionalGeneration`, whose decoder is ignored).
    pub fn new(config: T5Config, w: &mut Weights) -> Result<Self> {
        let (gated, act_name) = match config.feed_forward_proj.strip_prefix("gated-") {
            Some(act) => (true, act),
            None => (false, config.feed_forward_proj.as_str()),
        };
        // Hugging Face maps `gated-gelu` to the tanh approximation (`gelu_new`).
        let act_name = if gated && act_name == "gelu" {
            "gelu_new"
        } else {
            act_name
        };
        let act = Activation::from_name(act_name).ok_or_else(|| Error::Config {
            key: "feed_forward_proj".into(),
            reason: format!(
                "`{}` is not one of relu, gated-gelu, gated-relu",
                config.feed_forward_proj
            ),
        })?;
        let positive = |key: &str, v: usize| {
            if v == 0 {
                Err(Error::Config {
                    key: key.into(),
                    reason: "must be at least 1".into(),
                })
            } else {
                Ok(())
            }
        };
        positive("d_model", config.d_model)?;
        positive("num_heads", config.num_heads)?;
        positive("d_kv", config.d_kv)?;
        if !(config.layer_norm_epsilon.is_finite() && config.layer_norm_epsilon >= 0.0) {
            return Err(Error::Config {
                key: "layer_norm_epsilon".into(),
                reason: format!("{} is not a finite number >= 0", config.layer_norm_epsilon),
            });
        }
        // Buckets: half per direction, half of those exact, the rest logarithmic up to
        // max_distance (which must lie beyond the exact ones).
        let exact = config.relative_attention_num_buckets / 4;
        if exact == 0 || config.relative_attention_max_distance <= exact {
            return Err(Error::Config {
                key: "relative_attention_num_buckets".into(),
                reason: format!(
                    "{} buckets with relative_attention_max_distance {}: need at least 4 buckets and a distance beyond a quarter of them",
                    config.relative_attention_num_buckets, config.relative_attention_max_distance
                ),
            });
        }
        let inner = config
            .num_heads
            .checked_mul(config.d_kv)
            .ok_or_else(|| Error::Config {
                key: "d_kv".into(),
                reason: format!(
                    "num_heads {} x d_kv {} overflows",
                    config.num_heads, config.d_kv
                ),
            })?;
        let (d, f) = (config.d_model, config.d_ff);
        let embed = w.take(
            &["shared.weight", "encoder.embed_tokens.weight"],
            &[config.vocab_size, d],
        )?;
        let relative_bias = w.take(
            &["encoder.block.0.layer.0.SelfAttention.relative_attention_bias.weight"],
            &[config.relative_attention_num_buckets, config.num_heads],
        )?;
        let mut layers = Vec::new();
        for i in 0..config.num_layers {
            let b = format!("encoder.block.{i}.layer");
            let ff = if gated {
                FeedForward::Gated {
                    wi_0: w.linear(&format!("{b}.1.DenseReluDense.wi_0"), d, f, false)?,
                    wi_1: w.linear(&format!("{b}.1.DenseReluDense.wi_1"), d, f, false)?,
                    wo: w.linear(&format!("{b}.1.DenseReluDense.wo"), f, d, false)?,
                }
            } else {
                FeedForward::Plain {
                    wi: w.linear(&format!("{b}.1.DenseReluDense.wi"), d, f, false)?,
                    wo: w.linear(&format!("{b}.1.DenseReluDense.wo"), f, d, false)?,
                }
            };
            layers.push(Layer {
                attn_norm: w.take(&[&format!("{b}.0.layer_norm.weight")], &[d])?,
                q: w.linear(&format!("{b}.0.SelfAttention.q"), d, inner, false)?,
                k: w.linear(&format!("{b}.0.SelfAttention.k"), d, inner, false)?,
                v: w.linear(&format!("{b}.0.SelfAttention.v"), d, inner, false)?,
                o: w.linear(&format!("{b}.0.SelfAttention.o"), inner, d, false)?,
                ff_norm: w.take(&[&format!("{b}.1.layer_norm.weight")], &[d])?,
                ff,
            });
        }
        let final_norm = w.take(&["encoder.final_layer_norm.weight"], &[d])?;
        Ok(Self {
            config,
            embed,
            relative_bias,
            layers,
            final_norm,
            act,
        })
    }

    /// The bucket of a relative position `memory - query` (bidirectional, as the encoder uses):
    /// exact buckets for small distances, logarithmic ones up to `max_distance`, half of the
    /// buckets for positive offsets.
    pub fn relative_bucket(relative: i64, num_buckets: usize, max_distance: usize) -> usize {
        let half = (num_buckets / 2) as i64;
        let mut bucket = if relative > 0 { half } else { 0 };
        let distance = relative.abs();
        let max_exact = half / 2;
        if distance < max_exact {
            bucket += distance;
        } else {
            let large = max_exact
                + ((distance as f32 / max_exact as f32).ln()
                    / (max_distance as f32 / max_exact as f32).ln()
                    * (half - max_exact) as f32) as i64;
            bucket += large.min(half - 1);
        }
        bucket as usize
    }

    /// The last hidden state of one sequence of token ids (no padding).
    ///
    /// # Shapes
    /// - output: `[ids.len(), d_model]`
    pub fn forward(&self, ids: &[u32]) -> Vec<f32> {
        let c = &self.config;
        let (d, n, heads) = (c.d_model, ids.len(), c.num_heads);
        let eps = c.layer_norm_epsilon as f32;
        let mut x: Vec<f32> = ids
            .iter()
            .flat_map(|&id| {
                self.embed[id as usize * d..(id as usize + 1) * d]
                    .iter()
                    .copied()
            })
            .collect();
        // `[heads, n, n]` position bias, shared by every layer.
        let mut bias = vec![0.0f32; heads * n * n];
        for i in 0..n {
            for j in 0..n {
                let bucket = Self::relative_bucket(
                    j as i64 - i as i64,
                    c.relative_attention_num_buckets,
                    c.relative_attention_max_distance,
                );
                for h in 0..heads {
                    bias[(h * n + i) * n + j] = self.relative_bias[bucket * heads + h];
                }
            }
        }
        for l in &self.layers {
            let mut hn = x.clone();
            rms_norm_rows(&mut hn, &l.attn_norm, eps);
            let (q, k, v) = (
                l.q.forward(&hn, n),
                l.k.forward(&hn, n),
                l.v.forward(&hn, n),
            );
            let ctx = self_attention(&q, &k, &v, heads, c.d_kv, 1.0, Some(&bias));
            x.iter_mut()
                .zip(l.o.forward(&ctx, n))
                .for_each(|(x, a)| *x += a);
            let mut hn = x.clone();
            rms_norm_rows(&mut hn, &l.ff_norm, eps);
            let y = match &l.ff {
                FeedForward::Plain { wi, wo } => {
                    let mut h = wi.forward(&hn, n);
                    self.act.apply(&mut h);
                    wo.forward(&h, n)
                }
                FeedForward::Gated { wi_0, wi_1, wo } => {
                    let mut g = wi_0.forward(&hn, n);
                    self.act.apply(&mut g);
                    let lin = wi_1.forward(&hn, n);
                    g.iter_mut().zip(lin).for_each(|(g, l)| *g *= l);
                    wo.forward(&g, n)
                }
            };
            x.iter_mut().zip(y).for_each(|(x, y)| *x += y);
        }
        rms_norm_rows(&mut x, &self.final_norm, eps);
        x
    }
}

#[cfg(test)]
mod tests {
    use super::T5Encoder;

    #[test]
    fn relative_buckets_match_hugging_face() {
        // transformers' T5Attention._relative_position_bucket(rp, bidirectional=True,
        // num_buckets=32, max_distance=128) for these relative positions.
        let cases = [
            (0, 0),
            (1, 17),
            (-1, 1),
            (7, 23),
            (-7, 7),
            (8, 24),
            (-8, 8),
            (12, 25),
            (-20, 10),
            (60, 29),
            (127, 31),
            (-500, 15),
        ];
        for (rp, want) in cases {
            assert_eq!(
                T5Encoder::relative_bucket(rp, 32, 128),
                want,
                "relative {rp}"
            );
        }
    }
}
