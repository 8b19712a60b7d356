//! BERT's encoder (Hugging Face `BertModel`, post-norm), as in sentence-transformers'
//! all-MiniLM-L6-v2: token + position + segment embeddings, LayerNorm, then layers of
//! self-attention and a GELU MLP, each followed by a residual LayerNorm.

use serde::Deserialize;

use crate::ops::{layer_norm, self_attention, Activation, Linear, Weights};
use crate::{Error, Result};

/// The fields of a BERT `config.json` the encoder reads.
#[derive(Debug, Clone, Deserialize)]
pub struct BertConfig {
    /// Vocabulary size.
    pub vocab_size: usize,
    /// Width of every token.
    pub hidden_size: usize,
    /// Layers.
    pub num_hidden_layers: usize,
    /// Attention heads.
    pub num_attention_heads: usize,
    /// MLP width.
    pub intermediate_size: usize,
    /// Longest input in tokens.
    pub max_position_embeddings: usize,
    /// Segment (token type) vocabulary.
    #[serde(default = "two")]
    pub type_vocab_size: usize,
    /// MLP activation.
    #[serde(default = "gelu")]
    pub hidden_act: String,
    /// LayerNorm epsilon.
    #[serde(default = "eps")]
    pub layer_norm_eps: f64,
}

fn two() -> usize {
    2
}
fn gelu() -> String {
    "gelu".into()
}
fn eps() -> f64 {
    1e-12
}

#[derive(Debug, Clone)]
struct Norm {
    gamma: Vec<f32>,
    beta: Vec<f32>,
}

#[derive(Debug, Clone)]
struct Layer {
    query: Linear,
    key: Linear,
    value: Linear,
    attn_out: Linear,
    attn_norm: Norm,
    intermediate: Linear,
    output: Linear,
    out_norm: Norm,
}

/// A BERT encoder with its weights.
#[derive(Debug, Clone)]
pub struct Bert {
    /// Its config.
    pub config: BertConfig,
    word: Vec<f32>,
    position: Vec<f32>,
    segment: Vec<f32>,
    emb_norm: Norm,
    layers: Vec<Layer>,
    act: Activation,
}

impl Bert {
    /// The encoder of `config` from a checkpoint's tensors (with or without a `bert.` prefix;
    /// LayerNorm parameters named `weight`/`bias` or `gamma`/`beta`).
    pub fn new(config: BertConfig, w: &mut Weights) -> Result<Self> {
        let act = Activation::from_name(&config.hidden_act).ok_or_else(|| Error::Config {
            key: "hidden_act".into(),
            reason: format!("`{}` is not one of gelu, gelu_new, relu", config.hidden_act),
        })?;
        if config.num_attention_heads == 0
            || !config
                .hidden_size
                .is_multiple_of(config.num_attention_heads)
        {
            return Err(Error::Config {
                key: "num_attention_heads".into(),
                reason: format!(
                    "{} heads do not divide hidden_size {}",
                    config.num_attention_heads, config.hidden_size
                ),
            });
        }
        for (key, v) in [
            ("hidden_size", config.hidden_size),
            ("type_vocab_size", config.type_vocab_size),
            ("max_position_embeddings", config.max_position_embeddings),
        ] {
            if v == 0 {
                return Err(Error::Config {
                    key: key.into(),
                    reason: "must be at least 1".into(),
                });
            }
        }
        if !(config.layer_norm_eps.is_finite() && config.layer_norm_eps >= 0.0) {
            return Err(Error::Config {
                key: "layer_norm_eps".into(),
                reason: format!("{} is not a finite number >= 0", config.layer_norm_eps),
            });
        }
        let h = config.hidden_size;
        let p = if w.has("bert.embeddings.word_embeddings.weight") {
            "bert."
        } else {
            ""
        };
        let norm = |w: &mut Weights, prefix: String| -> Result<Norm> {
            Ok(Norm {
                gamma: w.take(
                    &[&format!("{prefix}.weight"), &format!("{prefix}.gamma")],
                    &[h],
                )?,
                beta: w.take(
                    &[&format!("{prefix}.bias"), &format!("{prefix}.beta")],
                    &[h],
                )?,
            })
        };
        let word = w.take(
            &[&format!("{p}embeddings.word_embeddings.weight")],
            &[config.vocab_size, h],
        )?;
        let position = w.take(
            &[&format!("{p}embeddings.position_embeddings.weight")],
            &[config.max_position_embeddings, h],
        )?;
        let segment = w.take(
            &[&format!("{p}embeddings.token_type_embeddings.weight")],
            &[config.type_vocab_size, h],
        )?;
        let emb_norm = norm(w, format!("{p}embeddings.LayerNorm"))?;
        let mut layers = Vec::new();
        for i in 0..config.num_hidden_layers {
            let l = format!("{p}encoder.layer.{i}");
            let f = config.intermediate_size;
            layers.push(Layer {
                query: w.linear(&format!("{l}.attention.self.query"), h, h, true)?,
                key: w.linear(&format!("{l}.attention.self.key"), h, h, true)?,
                value: w.linear(&format!("{l}.attention.self.value"), h, h, true)?,
                attn_out: w.linear(&format!("{l}.attention.output.dense"), h, h, true)?,
                attn_norm: norm(w, format!("{l}.attention.output.LayerNorm"))?,
                intermediate: w.linear(&format!("{l}.intermediate.dense"), h, f, true)?,
                output: w.linear(&format!("{l}.output.dense"), f, h, true)?,
                out_norm: norm(w, format!("{l}.output.LayerNorm"))?,
            });
        }
        Ok(Self {
            config,
            word,
            position,
            segment,
            emb_norm,
            layers,
            act,
        })
    }

    /// Longest input in tokens.
    pub fn max_tokens(&self) -> usize {
        self.config.max_position_embeddings
    }

    /// The last hidden state of one sequence of token ids (all in segment 0, no padding).
    ///
    /// # Shapes
    /// - output: `[ids.len(), hidden_size]`
    pub fn forward(&self, ids: &[u32]) -> Vec<f32> {
        let (h, n) = (self.config.hidden_size, ids.len());
        let eps = self.config.layer_norm_eps as f32;
        let mut x = Vec::with_capacity(ids.len() * h);
        for (pos, &id) in ids.iter().enumerate() {
            let id = id as usize;
            for c in 0..h {
                x.push(self.word[id * h + c] + self.position[pos * h + c] + self.segment[c]);
            }
        }
        layer_norm(&mut x, &self.emb_norm.gamma, &self.emb_norm.beta, eps);
        let heads = self.config.num_attention_heads;
        let hd = h / heads;
        for l in &self.layers {
            let (q, k, v) = (
                l.query.forward(&x, n),
                l.key.forward(&x, n),
                l.value.forward(&x, n),
            );
            let ctx = self_attention(&q, &k, &v, heads, hd, 1.0 / (hd as f32).sqrt(), None);
            let mut a = l.attn_out.forward(&ctx, n);
            a.iter_mut().zip(&x).for_each(|(a, x)| *a += x);
            layer_norm(&mut a, &l.attn_norm.gamma, &l.attn_norm.beta, eps);
            let mut i = l.intermediate.forward(&a, n);
            self.act.apply(&mut i);
            let mut o = l.output.forward(&i, n);
            o.iter_mut().zip(&a).for_each(|(o, a)| *o += a);
            layer_norm(&mut o, &l.out_norm.gamma, &l.out_norm.beta, eps);
            x = o;
        }
        x
    }
}
