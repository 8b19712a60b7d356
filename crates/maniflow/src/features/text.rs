//! Text encoders for features sent as text: an instruction ("open the drawer") becomes the
//! token embeddings of a frozen text encoder, which DiT-X projects (`lang_adaptor`) and appends
//! to its cross-attention context, as the authors' language-conditioned policies do.
//!
//! A policy declares a `language` feature of shape `[tokens, width]`; the encoder's output for
//! one instruction (`[n, width]`) is cut or zero-padded to `tokens` rows, so that every
//! instruction gives a context of the same length. The text encoder runs once per distinct
//! instruction ([`InstructionEmbedder`] caches the result): never inside a training step, once
//! per task in evaluation and serving.
//!
//! The encoders themselves live in the `maniflow-text` crate; this module only defines what the
//! policy needs from one ([`TextEncoder`]).

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use super::Feature;
use crate::error::{Error, Result};
use crate::weights::HostTensor;

/// A frozen text encoder, as the policy sees it.
pub trait TextEncoder: Send + Sync + std::fmt::Debug {
    /// Width of every token embedding.
    fn width(&self) -> usize;

    /// The token embeddings of `text`, `[n_tokens, width]`, and whether the text was longer
    /// than the encoder accepts (and was cut); an error says what went wrong in words.
    fn encode_tokens(&self, text: &str) -> std::result::Result<(HostTensor, bool), String>;

    /// What it is, for messages (e.g. its folder).
    fn describe(&self) -> String;
}

/// A language feature's instruction embeddings: each distinct instruction encoded once and
/// shaped to the feature's `[tokens, width]`.
#[derive(Debug)]
pub struct InstructionEmbedder {
    encoder: Arc<dyn TextEncoder>,
    feature: String,
    tokens: usize,
    width: usize,
    cache: Mutex<HashMap<String, Arc<[f32]>>>,
}

impl InstructionEmbedder {
    /// The embedder of language feature `feature` (shape `[tokens, width]`) on `encoder`, whose
    /// width must be the feature's.
    pub fn new(encoder: Arc<dyn TextEncoder>, feature: &Feature) -> Result<Self> {
        let (tokens, width) = match feature.shape[..] {
            [t, w] => (t, w),
            _ => {
                return Err(Error::Language {
                    name: feature.name.clone(),
                    reason: format!("shape must be [tokens, width], got {:?}", feature.shape),
                })
            }
        };
        if encoder.width() != width {
            return Err(Error::Language {
                name: feature.name.clone(),
                reason: format!(
                    "the feature is {width} wide (features.{}.shape) but the text encoder {} \
                     gives {}-wide tokens",
                    feature.name,
                    encoder.describe(),
                    encoder.width()
                ),
            });
        }
        Ok(Self {
            encoder,
            feature: feature.name.clone(),
            tokens,
            width,
            cache: Mutex::new(HashMap::new()),
        })
    }

    /// Values of one instruction's embedding, `[tokens * width]`.
    pub fn frame_len(&self) -> usize {
        self.tokens * self.width
    }

    /// Name of the feature it embeds for.
    pub fn feature(&self) -> &str {
        &self.feature
    }

    /// `[tokens, width]` of the feature.
    pub fn shape(&self) -> [usize; 2] {
        [self.tokens, self.width]
    }

    /// The embedding of `text`, `[tokens, width]` flattened: the encoder's token embeddings,
    /// zero-padded or cut to `tokens` rows (a cut is reported on stderr, once per instruction,
    /// as tokenizers report truncation). An empty instruction is an error.
    pub fn embed(&self, text: &str) -> Result<Arc<[f32]>> {
        if let Some(hit) = self.lock().get(text) {
            return Ok(hit.clone());
        }
        if text.trim().is_empty() {
            return Err(Error::Language {
                name: self.feature.clone(),
                reason: "the instruction is empty".into(),
            });
        }
        let (tokens, cut_by_encoder) =
            self.encoder
                .encode_tokens(text)
                .map_err(|reason| Error::Language {
                    name: self.feature.clone(),
                    reason: format!(
                        "encoding {text:?} with {}: {reason}",
                        self.encoder.describe()
                    ),
                })?;
        let n = tokens.shape.first().copied().unwrap_or(0);
        if tokens.shape != [n, self.width] || tokens.data.len() != n * self.width {
            return Err(Error::Language {
                name: self.feature.clone(),
                reason: format!(
                    "the text encoder {} returned shape {:?} for {text:?}, expected [tokens, {}]",
                    self.encoder.describe(),
                    tokens.shape,
                    self.width
                ),
            });
        }
        if cut_by_encoder || n > self.tokens {
            eprintln!(
                "warning: instruction {text:?} has {n}{} tokens; feature `{}` keeps the first {}",
                if cut_by_encoder { "+" } else { "" },
                self.feature,
                self.tokens.min(n)
            );
        }
        let keep = n.min(self.tokens) * self.width;
        let mut values = vec![0.0f32; self.frame_len()];
        values[..keep].copy_from_slice(&tokens.data[..keep]);
        let values: Arc<[f32]> = values.into();
        self.lock().insert(text.to_string(), values.clone());
        Ok(values)
    }

    /// Number of distinct instructions encoded so far.
    pub fn cached(&self) -> usize {
        self.lock().len()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<String, Arc<[f32]>>> {
        // A panic while holding the lock cannot leave a half-written entry: insert is atomic.
        self.cache.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// Text encoders for tests: token `i` of a text is a fixed function of its `i`-th word.
pub mod testing {
    use super::*;

    /// Encodes each whitespace-separated word as a `width`-wide vector derived from its bytes
    /// (different words give different, well-separated vectors); at most `max_tokens` words.
    #[derive(Debug, Clone)]
    pub struct WordHashEncoder {
        /// Token width.
        pub width: usize,
        /// Most tokens per text.
        pub max_tokens: usize,
    }

    impl TextEncoder for WordHashEncoder {
        fn width(&self) -> usize {
            self.width
        }

        fn encode_tokens(&self, text: &str) -> std::result::Result<(HostTensor, bool), String> {
            let words: Vec<&str> = text.split_whitespace().collect();
            let n = words.len().min(self.max_tokens);
            let mut data = Vec::with_capacity(n * self.width);
            for w in &words[..n] {
                let mut h: u64 = 0xcbf2_9ce4_8422_2325;
                for b in w.bytes() {
                    h = (h ^ b as u64).wrapping_mul(0x100_0000_01b3);
                }
                for i in 0..self.width {
                    let x = h.wrapping_add(i as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15);
                    data.push(((x >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0);
                }
            }
            Ok((HostTensor::new(vec![n, self.width], data), words.len() > n))
        }

        fn describe(&self) -> String {
            format!("word-hash({})", self.width)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::testing::WordHashEncoder;
    use super::*;
    use crate::features::FeatureKind;

    fn embedder(tokens: usize, width: usize, max: usize) -> InstructionEmbedder {
        let enc = Arc::new(WordHashEncoder {
            width,
            max_tokens: max,
        });
        let f = Feature::new("instruction", FeatureKind::Language, vec![tokens, width]);
        InstructionEmbedder::new(enc, &f).unwrap()
    }

    #[test]
    fn embeddings_are_padded_cut_and_cached() {
        let e = embedder(3, 4, 8);
        let two = e.embed("push left").unwrap();
        assert_eq!(two.len(), 12);
        assert!(two[..8].iter().all(|v| *v != 0.0));
        assert!(two[8..].iter().all(|v| *v == 0.0), "padding rows are zero");
        let four = e.embed("push the block left").unwrap();
        // Cut to the first 3 words: the first token is the same word as above.
        assert_eq!(four[..4], two[..4]);
        assert_ne!(four[4..8], two[4..8]);
        assert_eq!(e.cached(), 2);
        assert!(Arc::ptr_eq(&e.embed("push left").unwrap(), &two));
        let err = e.embed("  ").unwrap_err().to_string();
        assert!(
            err.contains("instruction") && err.contains("empty"),
            "{err}"
        );
    }

    #[test]
    fn width_mismatch_names_the_feature_key() {
        let enc = Arc::new(WordHashEncoder {
            width: 5,
            max_tokens: 4,
        });
        let f = Feature::new("goal", FeatureKind::Language, vec![2, 4]);
        let err = InstructionEmbedder::new(enc, &f).unwrap_err().to_string();
        assert!(
            err.contains("features.goal.shape") && err.contains("5-wide"),
            "{err}"
        );
    }
}
