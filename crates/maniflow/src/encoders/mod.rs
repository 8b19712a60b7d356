//! Encoder parts: each turns some of the observation features into context tokens for the
//! trunk. A part declares which features it reads, the rules its features must satisfy, and
//! its context layout `(tokens, width)`; it builds its network and produces its tokens. The
//! policy holds one optional network per registered part ([`with_encoder_parts!`], which
//! also generates `PolicyNet`'s fields, so that checkpoint paths are the parts' field names:
//! `obs_encoder.*`, `image_encoder.*`), and its context is every present part's tokens
//! one after the other ([`ContextLayout`]).
//!
//! Adding an encoder (a depth encoder, a second kind of image encoder) is one file here with a
//! unit struct implementing [`PartSpec`] and [`EncoderPart`], and one line in
//! [`with_encoder_parts!`]; the tests register one (`test_part.rs`).

pub mod image;
pub mod point_cloud;
#[cfg(test)]
pub mod test_part;

use std::collections::BTreeMap;

use burn::module::{Module, ModuleDisplay};
use burn::tensor::{Device, Tensor};

use crate::error::{Error, Result};
use crate::features::{Feature, Features};
use crate::nn::image_encoder::ImageEncoderConfig;
use crate::nn::pointnet::EncoderConfig;

/// Network inputs: every observation feature, normalised and preprocessed, as
/// `[batch, n_obs_steps, frame_len]` by feature name (point clouds: `frame_len = fps_points *
/// point_channels`; vectors: their width); a language feature as `[batch, tokens, width]`.
pub type FeatureTensors = BTreeMap<String, Tensor<3>>;

/// What the parts need of the config (`Config::part_settings`).
#[derive(Debug, Clone, Copy)]
pub struct PartSettings<'a> {
    /// Observation steps per sample.
    pub n_obs_steps: usize,
    /// The point-cloud encoder's settings (`[encoder]`).
    pub encoder: &'a EncoderConfig,
    /// The image encoder's settings (`[image_encoder]`).
    pub image: &'a ImageEncoderConfig,
}

/// What a part is, as configs and messages see it (object-safe: the registry lists these).
pub trait PartSpec: Sync {
    /// Name in messages (e.g. `point cloud`).
    fn name(&self) -> &'static str;

    /// Whether a policy with `features` has this part.
    fn present(&self, features: &Features) -> bool;

    /// Whether this part, when present, reads feature `f`.
    fn reads(&self, f: &Feature) -> bool;

    /// What the part requires of the features and of its own settings when present, naming
    /// the key at fault.
    fn check(&self, features: &Features, s: &PartSettings<'_>) -> Result<()>;

    /// Whether the part's tokens include one pooled token per observation step, last in each
    /// step's group, that `model.global_cond` can feed into the condition c.
    fn pooled_token(&self, _s: &PartSettings<'_>) -> bool {
        false
    }

    /// `(context tokens, token width)` the part gives when present.
    fn layout(&self, features: &Features, s: &PartSettings<'_>) -> (usize, usize);
}

/// A part's network: how it is built and how it makes tokens.
pub trait EncoderPart: PartSpec {
    /// The Burn module (its parameter paths start with the part's field name).
    type Net: Module + ModuleDisplay + std::fmt::Debug + Clone;

    /// A freshly initialised network for `features`.
    fn build(features: &Features, s: &PartSettings<'_>, device: &Device) -> Self::Net;

    /// Context tokens of a batch, `[batch, tokens, width]` as [`PartSpec::layout`] says.
    fn tokens(net: &Self::Net, inputs: &FeatureTensors) -> Tensor<3>;
}

/// Expands `$callback!` with the list of registered encoder parts: `field: Network => Part`,
/// in context order. The list is the one place that registers a part; `PolicyNet` gets one
/// `Option<Network>` field per entry (so checkpoint paths are the field names) and
/// [`registered`] lists them for validation and layout.
macro_rules! with_encoder_parts {
    ($callback:ident) => {
        $callback! {
            /// Point cloud + proprioception encoder (DP3's, pointwise), for point-cloud policies.
            obs_encoder: $crate::nn::pointnet::ObsEncoder => $crate::encoders::point_cloud::PointCloudPart,
            /// ResNet-18 image encoder (+ proprioception), for image policies.
            image_encoder: $crate::nn::image_encoder::ImageEncoder => $crate::encoders::image::ImagePart,
            /// A test-only part reading depth images (shows what adding an encoder takes).
            #[cfg(test)]
            test_depth: $crate::encoders::test_part::RowEncoder => $crate::encoders::test_part::DepthRowsPart,
        }
    };
}
pub(crate) use with_encoder_parts;

macro_rules! part_list {
    ($( $(#[doc = $doc:literal])* $(#[cfg($cfg:meta)])? $field:ident : $net:ty => $part:path, )*) => {
        /// Every registered part, in context order.
        // One push per entry, so that an entry may carry a `#[cfg(...)]`.
        #[allow(clippy::vec_init_then_push)]
        pub fn registered() -> Vec<&'static dyn PartSpec> {
            let mut parts: Vec<&'static dyn PartSpec> = Vec::new();
            $( $(#[cfg($cfg)])? parts.push(&$part); )*
            parts
        }
    };
}
with_encoder_parts!(part_list);

/// Where each present part's tokens sit in the context: `len` tokens of `width` columns; with
/// several parts the token width is the sum of theirs and each part fills its own block of
/// columns (zeros elsewhere), so that the trunk's shared token embedding acts as one embedding
/// per part. With one part the context is that part's tokens unchanged.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct ContextLayout {
    /// Per present part, in context order: `(name, tokens, width, first column)`.
    pub parts: Vec<(&'static str, usize, usize, usize)>,
}

impl ContextLayout {
    /// Context tokens per sample.
    pub fn len(&self) -> usize {
        self.parts.iter().map(|p| p.1).sum()
    }

    /// Whether no part gives tokens.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Width of every context token.
    pub fn width(&self) -> usize {
        self.parts.iter().map(|p| p.2).sum()
    }

    /// The parts' token tensors (`[batch, tokens_i, width_i]`, in context order) as one
    /// context `[batch, len, width]`.
    pub fn join(&self, tokens: Vec<Tensor<3>>) -> Tensor<3> {
        if tokens.len() == 1 {
            return tokens.into_iter().next().expect("one part");
        }
        let width = self.width();
        let placed = tokens
            .into_iter()
            .zip(&self.parts)
            .map(|(t, &(_, _, w, start))| {
                let [b, n, _] = t.dims();
                let device = t.device();
                let mut cols = Vec::with_capacity(3);
                if start > 0 {
                    cols.push(Tensor::zeros([b, n, start], &device));
                }
                cols.push(t);
                if start + w < width {
                    cols.push(Tensor::zeros([b, n, width - start - w], &device));
                }
                Tensor::cat(cols, 2)
            })
            .collect();
        Tensor::cat(placed, 1)
    }
}

/// The context layout of a policy with `features`: the present parts of `parts`, in order.
pub fn layout_with(
    parts: &[&dyn PartSpec],
    features: &Features,
    s: &PartSettings<'_>,
) -> ContextLayout {
    let mut start = 0;
    let mut out = ContextLayout::default();
    for p in parts.iter().filter(|p| p.present(features)) {
        let (len, width) = p.layout(features, s);
        out.parts.push((p.name(), len, width, start));
        start += width;
    }
    out
}

/// The context layout of a policy with `features` under the registered parts.
pub fn layout(features: &Features, s: &PartSettings<'_>) -> ContextLayout {
    layout_with(&registered(), features, s)
}

/// Checks that the features make at least one part, satisfy every present part's rules, and
/// that every feature an encoder must read is read by a present part.
pub fn check_with(
    parts: &[&dyn PartSpec],
    features: &Features,
    s: &PartSettings<'_>,
) -> Result<()> {
    let present: Vec<&&dyn PartSpec> = parts.iter().filter(|p| p.present(features)).collect();
    let names = || {
        parts
            .iter()
            .map(|p| p.name())
            .collect::<Vec<_>>()
            .join(", ")
    };
    if present.is_empty() {
        return Err(Error::config(
            "features",
            format!(
                "no encoder part reads these features (declared: {}); the parts of this build: \
                 {} (a point cloud needs exactly one point_cloud feature and one low_dim \
                 feature, joined to every point token; images are rgb features with at most \
                 one low_dim)",
                features.names().join(", "),
                names()
            ),
        ));
    }
    for p in &present {
        p.check(features, s)?;
    }
    if let Some(f) = features
        .encoded()
        .find(|f| !present.iter().any(|p| p.reads(f)))
    {
        return Err(Error::config(
            format!("features.{}.kind", f.name),
            format!(
                "no encoder part of this policy reads `{}` features (parts of this build: {}; \
                 present: {})",
                f.kind.as_str(),
                names(),
                present
                    .iter()
                    .map(|p| p.name())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        ));
    }
    Ok(())
}

/// [`check_with`] under the registered parts.
pub fn check(features: &Features, s: &PartSettings<'_>) -> Result<()> {
    check_with(&registered(), features, s)
}

/// Whether the policy's context offers `model.global_cond` its pooled token: one present part
/// only, and that part gives one per step.
pub fn has_pooled_token(features: &Features, s: &PartSettings<'_>) -> bool {
    let parts = registered();
    let mut present = parts.iter().filter(|p| p.present(features));
    matches!((present.next(), present.next()), (Some(p), None) if p.pooled_token(s))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;

    fn cfg(text: &str) -> Result<Config> {
        Config::from_toml_str(text, "t.toml", &[])
    }

    #[test]
    fn registered_parts_are_listed_in_context_order() {
        let names: Vec<&str> = registered().iter().map(|p| p.name()).collect();
        assert_eq!(names, vec!["point cloud", "image", "test depth rows"]);
    }

    #[test]
    fn a_kind_no_part_reads_is_refused_naming_the_feature() {
        let c = cfg("[features.cam]\nkind = \"depth\"\nshape = [8, 6]\n").unwrap();
        let f = c.observation_features();
        // Without the test part (as in a release build), depth has no reader.
        let built_in: Vec<&dyn PartSpec> = registered()
            .into_iter()
            .filter(|p| p.name() != "test depth rows")
            .collect();
        let s = c.part_settings();
        let e = check_with(&built_in, &f, &s).unwrap_err().to_string();
        assert!(e.contains("features"), "{e}");
        // A point cloud policy with an extra depth feature: the depth feature is named.
        let c = cfg("[features.pc]\nkind = \"point_cloud\"\nshape = [0, 3]\n\
                     [features.s]\nkind = \"low_dim\"\nshape = [2]\n\
                     [features.cam]\nkind = \"depth\"\nshape = [8, 6]\n")
        .unwrap();
        let e = check_with(&built_in, &c.observation_features(), &c.part_settings())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("features.cam.kind") && e.contains("depth"),
            "{e}"
        );
        assert!(check(&c.observation_features(), &c.part_settings()).is_ok());
    }

    #[test]
    fn the_layout_is_a_sum_over_present_parts() {
        let c = cfg("[features.pc]\nkind = \"point_cloud\"\nshape = [0, 3]\n\
                     [features.s]\nkind = \"low_dim\"\nshape = [2]\n\
                     [features.cam]\nkind = \"depth\"\nshape = [8, 6]\n\
                     [policy]\nn_obs_steps = 2\nhorizon = 4\n\
                     [encoder]\ncontext_points = 16\noutput_dim = 32\nstate_mlp = [8]\n")
        .unwrap();
        let l = c.context_layout();
        // 2 steps x 16 point tokens of 32 + 8, then 2 steps x 8 depth rows of 6 values.
        assert_eq!(
            l.parts,
            vec![("point cloud", 32, 40, 0), ("test depth rows", 16, 6, 40)]
        );
        assert_eq!((l.len(), l.width()), (48, 46));
        let device = Device::flex();
        let a = Tensor::<3>::ones([2, 32, 40], &device);
        let b = Tensor::<3>::ones([2, 16, 6], &device) * 2.0;
        let joined = crate::weights::HostTensor::from_tensor(&l.join(vec![a, b]));
        assert_eq!(joined.shape, vec![2, 48, 46]);
        let at = |r: usize, t: usize, c: usize| joined.data[(r * 48 + t) * 46 + c];
        assert_eq!((at(1, 0, 0), at(1, 0, 39), at(1, 0, 40)), (1.0, 1.0, 0.0));
        assert_eq!(
            (at(1, 32, 39), at(1, 32, 40), at(1, 47, 45)),
            (0.0, 2.0, 2.0)
        );
    }
}
