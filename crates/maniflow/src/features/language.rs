//! Language instructions, `[tokens, width]`: one text per episode in the dataset's attributes
//! (or the request's prompt, or the environment's instruction), embedded once by a frozen text
//! encoder (see [`super::text`]); one embedding per sample, not per observation step, given to
//! the trunk as tokens.

use super::frames::FeatureFrames;
use super::kind::{
    BatchContext, Cadence, FrameSource, Kind, PreprocessContext, Role, Storage, Transport,
};
use super::text::InstructionEmbedder;
use super::{Feature, FeatureSettings, FeatureValue};
use crate::data::{ChannelNormalizer, ReplayBuffer};
use crate::error::{Error, Result};
use crate::weights::HostTensor;

/// The `language` kind.
pub struct Language;

impl Kind for Language {
    fn frame_rank(&self) -> usize {
        2
    }

    fn has_text_encoder(&self) -> bool {
        true
    }

    fn check(&self, f: &Feature) -> std::result::Result<(), (&'static str, String)> {
        if f.shape[0] > 512 {
            return Err((
                "shape",
                format!(
                    "[tokens, width]: at most 512 tokens per instruction, got {}",
                    f.shape[0]
                ),
            ));
        }
        Ok(())
    }

    fn transport(&self) -> Transport {
        Transport::Text
    }

    fn cadence(&self) -> Cadence {
        Cadence::PerSample
    }

    fn role(&self) -> Role {
        Role::Tokens
    }

    fn storage(&self) -> Storage {
        Storage::Texts
    }

    fn normaliser_channels(&self, _f: &Feature) -> Option<Vec<usize>> {
        None
    }

    fn training_frames(
        &self,
        f: &Feature,
        src: &FrameSource<'_>,
    ) -> Result<(FeatureFrames, Option<ChannelNormalizer>)> {
        Ok((language_frames(src.buf, f, src.text)?, None))
    }

    /// One embedding per sample: the instruction of the window's episode.
    fn batch_sample(
        &self,
        frames: &FeatureFrames,
        window: &[usize],
        _n_obs_steps: usize,
        _ctx: &mut BatchContext<'_>,
        out: &mut Vec<f32>,
    ) {
        let len = frames.frame_len;
        let row = frames.rows[window[0]] as usize;
        out.extend_from_slice(&frames.data[row * len..(row + 1) * len]);
    }

    /// Instructions are embedded by the policy's text encoder from the observation's text
    /// ([`preprocess_value`](Kind::preprocess_value)), never sent as a frame.
    fn preprocess(
        &self,
        f: &Feature,
        _raw: &[f32],
        _frame_shape: &[usize],
        _norm: Option<&ChannelNormalizer>,
        _s: &FeatureSettings<'_>,
    ) -> Result<Vec<f32>> {
        Err(Error::Language {
            name: f.name.clone(),
            reason: "an instruction is embedded from the request's prompt, not sent as a frame"
                .into(),
        })
    }

    /// The embeddings `[batch, tokens, width]` of the observation's instruction (one for the
    /// batch, or one per row).
    fn preprocess_value(
        &self,
        f: &Feature,
        value: &FeatureValue,
        ctx: &PreprocessContext<'_>,
    ) -> Result<HostTensor> {
        let err = |reason: String| Error::Language {
            name: f.name.clone(),
            reason,
        };
        let Some(embedder) = ctx.text else {
            return Err(err(format!(
                "no text encoder is attached to the policy (it reads instructions with `{}`)",
                f.encoder.as_deref().unwrap_or("?")
            )));
        };
        let texts = match value {
            FeatureValue::Text(texts) if !texts.is_empty() => texts,
            FeatureValue::Text(_) => {
                return Err(err(
                    "the policy is language-conditioned: send the instruction (`prompt` in a \
                     request)"
                        .into(),
                ))
            }
            FeatureValue::Tensor(_) => {
                return Err(err(
                    "an instruction is text (`prompt` in a request), not a tensor".into(),
                ))
            }
        };
        let b = ctx.batch;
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
        let [tokens, width] = embedder.shape();
        Ok(HostTensor::new(vec![b, tokens, width], values))
    }
}

/// The instruction embeddings of language feature `f`: one row per distinct instruction of
/// the buffer, and the row of every frame.
fn language_frames(
    buf: &ReplayBuffer,
    f: &Feature,
    language: Option<&InstructionEmbedder>,
) -> Result<FeatureFrames> {
    let Some(embedder) = language else {
        return Err(Error::Language {
            name: f.name.clone(),
            reason: format!(
                "no text encoder was given to embed the instructions (features.{}.encoder)",
                f.name
            ),
        });
    };
    if buf.instructions.len() != buf.n_episodes() {
        return Err(Error::Dataset {
            path: buf.path.clone(),
            reason: format!(
                "feature `{}` is language but the dataset has no instructions: its root \
                 .zattrs needs `instruction` (one for every episode) or \
                 `episode_instructions` (a list, one per episode)",
                f.name
            ),
        });
    }
    let mut distinct: Vec<&str> = Vec::new();
    let mut data = Vec::new();
    let mut rows = Vec::with_capacity(buf.episode_ends.last().copied().unwrap_or(0));
    for (e, text) in buf.instructions.iter().enumerate() {
        let row = match distinct.iter().position(|d| d == text) {
            Some(r) => r,
            None => {
                data.extend_from_slice(&embedder.embed(text)?);
                distinct.push(text);
                distinct.len() - 1
            }
        };
        rows.extend(std::iter::repeat_n(row as u32, buf.episode_range(e).len()));
    }
    let mut frames = FeatureFrames::values(f.kind, embedder.frame_len(), data);
    frames.rows = rows;
    Ok(frames)
}
