//! What one kind of observation feature does at each seam: how its declaration is checked, how
//! a dataset holds it, how training and inference turn its frames into network inputs, and how
//! requests must send it. Every kind implements [`Kind`] in its own file of this module and is
//! registered by one line of [`feature_kinds!`](crate::features) in `features/mod.rs`; the
//! dataset reader, the loader, the policy, checkpoints and the server call these methods instead
//! of matching on the kind.

use rand::rngs::StdRng;

use super::Feature;
use crate::config::Config;
use crate::data::loader::FeatureFrames;
use crate::data::{ChannelNormalizer, ReplayBuffer};
use crate::error::{Error, Result};
use crate::language::InstructionEmbedder;

/// How a dataset holds a feature's frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Storage {
    /// A float array `[T, ...frame]` under `data/` (point clouds, vectors).
    Values,
    /// A uint8 array `[T, ...frame]` under `data/`, kept as uint8 until a batch is built
    /// (camera images).
    Pixels,
    /// One text per episode in the dataset's attributes, embedded by the policy's text encoder;
    /// never part of a request's tensors (instructions arrive as the request's prompt).
    Instructions,
}

/// Which of the policy's encoders reads a feature.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EncoderPart {
    /// The PointNet (`nn::pointnet`): one point cloud, each point a token (or pooled).
    PointNet,
    /// The image encoder (`nn::image_encoder`): every camera, ResNet-18 feature tokens.
    Image,
    /// The state MLP of whichever encoder the policy has (joined to its tokens).
    State,
    /// DiT-X's language cross-attention: the instruction's token embeddings.
    Text,
}

/// What the loader hands a kind to build its training frames.
pub struct FrameSource<'a> {
    /// The replay buffer (its arrays are read by `Feature::key`).
    pub buf: &'a ReplayBuffer,
    /// The policy's config.
    pub cfg: &'a Config,
    /// The text encoder of a language policy.
    pub language: Option<&'a InstructionEmbedder>,
}

/// Per-sample state of a training batch under construction.
pub struct BatchContext<'a> {
    /// The policy's config.
    pub cfg: &'a Config,
    /// Whether this sample's proprioception is masked (`encoder.proprio_mask_prob`).
    pub masked: bool,
    /// Generator of the training augmentation; `None` for validation batches.
    pub augment: Option<&'a mut StdRng>,
}

/// The behaviour of one feature kind. Defaults describe a float vector read from a dataset
/// array, normalised per channel, sent as is by requests.
pub trait Kind: Send + Sync {
    /// Dimensions of one frame (`[dim]`: 1, `[points, channels]`: 2, `[h, w, 3]`: 3).
    fn frame_rank(&self) -> usize;

    /// The encoder that reads it (`None`: no encoder yet; [`check`](Kind::check) refuses it).
    fn encoder(&self) -> Option<EncoderPart>;

    /// Whether the first axis of a frame may be declared 0, meaning any length (point clouds:
    /// any number of points, reduced by FPS).
    fn any_length(&self) -> bool {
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

    /// Shape of a typical raw frame, for synthetic observations (benchmarks): the declared
    /// shape by default.
    fn example_frame(&self, f: &Feature, _cfg: &Config) -> Vec<usize> {
        f.shape.clone()
    }

    /// Values of one preprocessed frame, the network's input per observation step: the
    /// declared shape's by default.
    fn input_len(&self, f: &Feature, _cfg: &Config) -> usize {
        f.shape.iter().product()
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

    /// The network input of one raw observation frame `raw` of shape `frame_shape` at
    /// inference, as [`training_frames`](Kind::training_frames) preprocesses a stored frame.
    /// `norm` is the fitted normaliser when the kind has one (see [`fitted`]).
    fn preprocess(
        &self,
        f: &Feature,
        raw: &[f32],
        frame_shape: &[usize],
        norm: Option<&ChannelNormalizer>,
        cfg: &Config,
    ) -> Result<Vec<f32>>;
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
