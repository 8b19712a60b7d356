//! What one kind of observation feature does at each seam: how its declaration is checked, how
//! a dataset holds it, how often a sample holds it and how it travels (a tensor per step, a text
//! per sample), how training and inference turn its values into network inputs, and how
//! requests must send it. Every kind implements [`Kind`] in its own file of this module and is
//! registered by one line of [`feature_kinds!`](crate::features) in `features/mod.rs`; the
//! dataset reader, the loader, the policy, checkpoints, the rollout and the server call these
//! methods instead of matching on the kind.

use rand::rngs::StdRng;

use super::frames::FeatureFrames;
use super::text::InstructionEmbedder;
use super::{Feature, FeatureSettings, FeatureValue};
use crate::data::{ChannelNormalizer, ReplayBuffer};
use crate::error::{Error, Result};
use crate::weights::HostTensor;

/// How a dataset holds a feature's frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Storage {
    /// A float array `[T, ...frame]` under `data/` (point clouds, vectors, depth).
    Values,
    /// A uint8 array `[T, ...frame]` under `data/`, kept as uint8 until a batch is built
    /// (camera images).
    Pixels,
    /// One text per episode in the dataset's attributes (instructions).
    Texts,
}

/// How observations, requests and environments carry a feature's value.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transport {
    /// A tensor `[batch, steps, ...frame]` of raw values.
    Tensor,
    /// Text: one for the whole batch or one per batch row (an instruction; an openpi request's
    /// `prompt`, an environment's [`instruction`](crate::rollout::Env::instruction)).
    Text,
}

/// How often one training sample holds a feature.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cadence {
    /// One frame per observation step: `[n_obs_steps, frame_len]` per sample.
    PerStep,
    /// One value per sample (an episode's instruction): the kind's own per-sample shape.
    PerSample,
}

/// What the network does with a feature's network input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// An encoder part reads it and makes context tokens of it (see [`crate::encoders`]).
    Encoded,
    /// It already is tokens, `[batch, tokens, width]`, which the trunk projects itself (DiT-X's
    /// language path, `lang_adaptor`).
    Tokens,
}

/// What the loader hands a kind to build its training frames.
pub struct FrameSource<'a> {
    /// The replay buffer (its arrays are read by `Feature::key`).
    pub buf: &'a ReplayBuffer,
    /// What the kinds need of the config.
    pub settings: &'a FeatureSettings<'a>,
    /// The text encoder of a feature sent as text.
    pub text: Option<&'a InstructionEmbedder>,
}

/// Per-sample state of a training batch under construction.
pub struct BatchContext<'a> {
    /// What the kinds need of the config.
    pub settings: &'a FeatureSettings<'a>,
    /// Whether this sample's proprioception is masked (`encoder.proprio_mask_prob`).
    pub masked: bool,
    /// Generator of the training augmentation; `None` for validation batches.
    pub augment: Option<&'a mut StdRng>,
}

/// What a kind needs to turn a request's value of one feature into its network input.
pub struct PreprocessContext<'a> {
    /// What the kinds need of the config.
    pub settings: &'a FeatureSettings<'a>,
    /// The feature's fitted normaliser, when the kind has one.
    pub normalizer: Option<&'a ChannelNormalizer>,
    /// The feature's text encoder, when it is sent as text.
    pub text: Option<&'a InstructionEmbedder>,
    /// Observation steps the network reads (the first this many of the value's steps).
    pub n_obs_steps: usize,
    /// Batch rows of the observation.
    pub batch: usize,
}

/// The behaviour of one feature kind. Defaults describe a float vector per observation step,
/// read from a dataset array, normalised per channel, sent as a tensor, read by an encoder part.
pub trait Kind: Send + Sync {
    /// Dimensions of one frame (`[dim]`: 1, `[points, channels]`: 2, `[h, w, 3]`: 3).
    fn frame_rank(&self) -> usize;

    /// Whether the first axis of a frame may be declared 0, meaning any length (point clouds:
    /// any number of points, reduced by FPS).
    fn any_length(&self) -> bool {
        false
    }

    /// Whether the feature may declare a depth camera (`features.<name>.camera`), which turns
    /// the depth images its dataset array and requests hold into its frames.
    fn takes_camera(&self) -> bool {
        false
    }

    /// Whether the feature names a text encoder (`features.<name>.encoder`).
    fn has_text_encoder(&self) -> bool {
        false
    }

    /// What only this kind requires of a declaration: on error, the field of
    /// `features.<name>` at fault and what was expected.
    fn check(&self, _f: &Feature) -> std::result::Result<(), (&'static str, String)> {
        Ok(())
    }

    /// How observations and requests carry it.
    fn transport(&self) -> Transport {
        Transport::Tensor
    }

    /// How often a training sample holds it.
    fn cadence(&self) -> Cadence {
        Cadence::PerStep
    }

    /// Whether an encoder part reads it or the trunk takes it as tokens.
    fn role(&self) -> Role {
        Role::Encoded
    }

    /// Shape of a typical raw frame, for synthetic observations (benchmarks): the declared
    /// shape by default.
    fn example_frame(&self, f: &Feature, _s: &FeatureSettings<'_>) -> Vec<usize> {
        f.shape.clone()
    }

    /// Values of one preprocessed frame, the network's input per observation step: the
    /// declared shape's by default.
    fn input_len(&self, f: &Feature, _s: &FeatureSettings<'_>) -> usize {
        f.shape.iter().product()
    }

    /// Shape of one sample's network input in a batch (the batch axis excluded):
    /// `[n_obs_steps, input_len]` per step, the declared frame shape per sample.
    fn sample_shape(&self, f: &Feature, n_obs_steps: usize, s: &FeatureSettings<'_>) -> Vec<usize> {
        match self.cadence() {
            Cadence::PerStep => vec![n_obs_steps, self.input_len(f, s)],
            Cadence::PerSample => f.shape.clone(),
        }
    }

    /// How a dataset holds the frames.
    fn storage(&self) -> Storage {
        Storage::Values
    }

    /// Channel counts a checkpoint's fitted normaliser of `f` may have, or `None` when the
    /// kind has no fitted normaliser (images are scaled by a fixed 1/255).
    fn normaliser_channels(&self, f: &Feature) -> Option<Vec<usize>> {
        Some(vec![f.channels()])
    }

    /// Whether `encoder.proprio_mask_prob` zeroes this feature in a masked training sample.
    fn maskable(&self) -> bool {
        false
    }

    /// `f` as requests and environments must send it, given its fitted normaliser.
    fn request_feature(&self, f: &Feature, _norm: Option<&ChannelNormalizer>) -> Feature {
        f.clone()
    }

    /// Every frame of the buffer preprocessed for training, and the normaliser fitted on them
    /// (stored under the feature's name).
    fn training_frames(
        &self,
        f: &Feature,
        src: &FrameSource<'_>,
    ) -> Result<(FeatureFrames, Option<ChannelNormalizer>)>;

    /// Appends frame `t`'s network input to a training batch (defaults: the preprocessed
    /// values, zeros when masked and [`maskable`](Kind::maskable)).
    fn batch_frame(
        &self,
        frames: &FeatureFrames,
        t: usize,
        ctx: &mut BatchContext<'_>,
        out: &mut Vec<f32>,
    ) {
        let len = frames.frame_len;
        if ctx.masked && self.maskable() {
            out.extend(std::iter::repeat_n(0.0, len));
        } else {
            out.extend_from_slice(&frames.data[t * len..(t + 1) * len]);
        }
    }

    /// Appends one training sample's network input, the sample's window covering buffer frames
    /// `window` (its first `n_obs_steps` are the observation): by default one
    /// [`batch_frame`](Kind::batch_frame) per observation step.
    fn batch_sample(
        &self,
        frames: &FeatureFrames,
        window: &[usize],
        n_obs_steps: usize,
        ctx: &mut BatchContext<'_>,
        out: &mut Vec<f32>,
    ) {
        for &t in &window[..n_obs_steps] {
            self.batch_frame(frames, t, ctx, out);
        }
    }

    /// The network input of one raw observation frame `raw` of shape `frame_shape` at
    /// inference, as [`training_frames`](Kind::training_frames) preprocesses a stored frame.
    /// `norm` is the fitted normaliser when the kind has one (see [`fitted`]).
    fn preprocess(
        &self,
        f: &Feature,
        raw: &[f32],
        frame_shape: &[usize],
        norm: Option<&ChannelNormalizer>,
        s: &FeatureSettings<'_>,
    ) -> Result<Vec<f32>>;

    /// The network input of a whole observation's value of `f`, `[batch, ...sample_shape]`
    /// (the value was checked against the declaration by the policy). By default the first
    /// `n_obs_steps` frames of each row of a tensor, each [`preprocess`](Kind::preprocess)ed.
    fn preprocess_value(
        &self,
        f: &Feature,
        value: &FeatureValue,
        ctx: &PreprocessContext<'_>,
    ) -> Result<HostTensor> {
        let FeatureValue::Tensor(t) = value else {
            return Err(Error::Shape {
                name: f.name.clone(),
                expected: "a tensor".into(),
                got: vec![],
            });
        };
        let (b, n_obs) = (ctx.batch, ctx.n_obs_steps);
        let steps = t.shape[1];
        let frame: usize = t.shape[2..].iter().product();
        let mut values = Vec::new();
        for i in 0..b {
            for s in 0..n_obs {
                let off = (i * steps + s) * frame;
                let raw = &t.data[off..off + frame];
                values.extend(self.preprocess(
                    f,
                    raw,
                    &t.shape[2..],
                    ctx.normalizer,
                    ctx.settings,
                )?);
            }
        }
        let len = values.len() / (b * n_obs).max(1);
        Ok(HostTensor::new(vec![b, n_obs, len], values))
    }
}

/// `norm`, or the error that feature `f` has no fitted normaliser (a policy whose normaliser
/// lacks a key it needs; checkpoints are checked for this when they load).
pub fn fitted<'a>(
    f: &Feature,
    norm: Option<&'a ChannelNormalizer>,
) -> Result<&'a ChannelNormalizer> {
    norm.ok_or_else(|| Error::Checkpoint {
        path: "normalizer".into(),
        reason: format!("no normaliser for feature `{}`", f.name),
    })
}

/// Generates [`FeatureKind`](super::FeatureKind) from the list of registered kinds: the enum
/// (named in configs by the string given), its config names and each kind's [`Kind`]
/// implementation. The order of the list is the order of the policy's encoders.
macro_rules! feature_kinds {
    ($( $(#[$doc:meta])* $variant:ident = $name:literal => $imp:path, )*) => {
        /// What kind of signal a feature is; it decides the encoder and the preprocessing
        /// (see [`Kind`](crate::features::kind::Kind)).
        #[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
        pub enum FeatureKind {
            $( $(#[$doc])* #[serde(rename = $name)] $variant, )*
        }

        impl FeatureKind {
            /// Every registered kind, in encoder order.
            pub const ALL: &'static [FeatureKind] = &[$(FeatureKind::$variant),*];

            /// The kind's name in configs.
            pub fn as_str(self) -> &'static str {
                match self {
                    $(FeatureKind::$variant => $name,)*
                }
            }

            /// The kind's behaviour at every seam.
            pub fn spec(self) -> &'static dyn $crate::features::kind::Kind {
                match self {
                    $(FeatureKind::$variant => &$imp,)*
                }
            }

            /// Rank of one frame of this kind.
            pub fn frame_rank(self) -> usize {
                self.spec().frame_rank()
            }
        }
    };
}
pub(crate) use feature_kinds;
