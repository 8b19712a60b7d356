//! The trainable network of a policy: one optional network per registered encoder part
//! ([`crate::encoders`]) and the trunk (DiT-X or DP3's U-Net).

use burn::module::Module;
use burn::tensor::{Device, Tensor};

use crate::config::{Config, Network};
use crate::encoders::{with_encoder_parts, ContextLayout, EncoderPart, FeatureTensors, PartSpec};
use crate::nn::ditx::Ditx;
use crate::nn::trunk::{Context, Trunk};
use crate::nn::unet::ConditionalUnet1d;

macro_rules! policy_net {
    ($( $(#[doc = $doc:literal])* $(#[cfg($cfg:meta)])? $field:ident : $net:ty => $part:path, )*) => {
        /// The trainable part of the policy. Parameter paths start with the encoder parts'
        /// field names (`obs_encoder.`, `image_encoder.`) and `model.` (or `unet.`), like the
        /// reference's state_dict.
        ///
        /// Encoders are parts ([`crate::encoders`]): each yields context tokens from its
        /// features, and [`PolicyNet::encode`] joins them along the token axis (DiT-X's learned
        /// positional embedding then gives every token of every part its own position). The
        /// fields of the parts are generated from their registration, so a new part adds its
        /// own field and the checkpoint paths of the existing parts stay as they are.
        #[derive(Module, Debug)]
        pub struct PolicyNet {
            $( $(#[doc = $doc])* $(#[cfg($cfg)])? pub $field: Option<$net>, )*
            /// DiT-X velocity network (`policy.network = "ditx"`).
            pub model: Option<Ditx>,
            /// DP3's conditional U-Net (`policy.network = "unet"`).
            pub unet: Option<ConditionalUnet1d>,
            /// Name of the feature the trunk reads as tokens (a language feature's
            /// instruction embeddings), if any.
            #[module(skip)]
            pub tokens_input: Option<String>,
            /// Where each part's tokens sit in the context.
            #[module(skip)]
            pub layout: ContextLayout,
        }

        impl PolicyNet {
            /// Builds a freshly initialised network for `cfg` on `device`.
            pub fn new(cfg: &Config, device: &Device) -> Self {
                let features = cfg.observation_features();
                let s = cfg.part_settings();
                let (model, unet) = Self::trunk_for(cfg, device);
                Self {
                    $( $(#[cfg($cfg)])? $field: $part
                        .present(&features)
                        .then(|| <$part as EncoderPart>::build(&features, &s, device)), )*
                    model,
                    unet,
                    tokens_input: features.tokens_input().map(|f| f.name.clone()),
                    layout: cfg.context_layout(),
                }
            }

            /// Context tokens of a batch of (normalised, preprocessed) observation histories:
            /// the tokens of every encoder part, joined as [`PolicyNet::layout`] says.
            ///
            /// # Shapes
            /// - inputs: see [`FeatureTensors`]
            /// - output: `[batch, context_len, token_dim]`
            pub fn encode_tokens(&self, inputs: &FeatureTensors) -> Tensor<3> {
                let mut parts = Vec::with_capacity(2);
                $( $(#[cfg($cfg)])? if let Some(net) = &self.$field {
                    parts.push(<$part as EncoderPart>::tokens(net, inputs));
                } )*
                self.layout.join(parts)
            }

            /// Number of encoder parts the policy has.
            pub fn part_count(&self) -> usize {
                let mut n = 0;
                $( $(#[cfg($cfg)])? { n += usize::from(self.$field.is_some()); } )*
                n
            }
        }
    };
}
with_encoder_parts!(policy_net);

impl PolicyNet {
    fn trunk_for(cfg: &Config, device: &Device) -> (Option<Ditx>, Option<ConditionalUnet1d>) {
        let p = &cfg.policy;
        let layout = cfg.context_layout();
        let (context_len, token_dim) = (layout.len(), layout.width());
        match p.network {
            Network::Ditx => {
                let mut model_cfg = cfg.model.clone();
                model_cfg.lang_feature_dim = cfg
                    .observation_features()
                    .tokens_input()
                    .map(|f| f.channels());
                let net = Ditx::new(
                    &model_cfg,
                    p.action_dim,
                    p.horizon,
                    token_dim,
                    context_len,
                    device,
                );
                let net = if cfg.model.global_cond {
                    net.with_global_cond(
                        p.n_obs_steps,
                        cfg.encoder.tokens_per_step(),
                        token_dim,
                        device,
                    )
                } else {
                    net
                };
                (Some(net), None)
            }
            Network::Unet => (
                None,
                Some(ConditionalUnet1d::new(
                    &cfg.unet,
                    p.action_dim,
                    context_len * token_dim,
                    device,
                )),
            ),
        }
    }

    /// Whether the network holds its velocity network (an acting policy's engine may have
    /// taken DiT-X out, see [`crate::Policy::with_inference`]).
    pub fn has_trunk(&self) -> bool {
        self.model.is_some() || self.unet.is_some()
    }

    /// The velocity / noise network the objective trains.
    pub fn trunk(&self) -> Trunk<'_> {
        match (&self.model, &self.unet) {
            (Some(net), _) => Trunk::Ditx(net),
            (None, Some(net)) => Trunk::Unet(net),
            (None, None) => unreachable!(
                "PolicyNet::new builds one trunk; only an acting engine takes it (see has_trunk)"
            ),
        }
    }

    /// The context of a batch: the encoders' tokens ([`PolicyNet::encode_tokens`]) and the
    /// tokens the trunk reads itself (a language feature's instruction embeddings
    /// `[batch, tokens, width]`, which DiT-X projects).
    pub fn encode(&self, inputs: &FeatureTensors) -> Context {
        Context {
            tokens: self.encode_tokens(inputs),
            lang: self
                .tokens_input
                .as_ref()
                .and_then(|name| inputs.get(name).cloned()),
            prefix: None,
        }
    }
}
