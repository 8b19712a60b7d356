//! A test-only encoder part, registered by one line in [`with_encoder_parts!`](super): every
//! row of a depth image at every observation step becomes one token (a linear map of the row's
//! normalised values). It shows what adding an encoder takes (this file and that line) and
//! lets the tests train and act with a policy whose features no built-in part reads.

use burn::module::Module;
use burn::nn::Linear;
use burn::tensor::{Device, Tensor};

use super::{EncoderPart, FeatureTensors, PartSettings, PartSpec};
use crate::error::{Error, Result};
use crate::features::{Feature, FeatureKind, Features};
use crate::nn::{linear, Init};

/// Tokens from depth rows.
pub struct DepthRowsPart;

/// The network of [`DepthRowsPart`]: one linear map of each depth row.
#[derive(Module, Debug)]
pub struct RowEncoder {
    /// Row values -> token (width -> width).
    pub row: Linear,
    /// The depth feature it reads.
    #[module(skip)]
    pub input: String,
    /// `[height, width]` of its images.
    #[module(skip)]
    pub hw: [usize; 2],
}

impl PartSpec for DepthRowsPart {
    fn name(&self) -> &'static str {
        "test depth rows"
    }

    fn present(&self, features: &Features) -> bool {
        features.of_kind(FeatureKind::Depth).next().is_some()
    }

    fn reads(&self, f: &Feature) -> bool {
        f.kind == FeatureKind::Depth
    }

    fn check(&self, features: &Features, _s: &PartSettings<'_>) -> Result<()> {
        if features.of_kind(FeatureKind::Depth).count() != 1 {
            return Err(Error::config(
                "features",
                "the test part reads one depth feature",
            ));
        }
        Ok(())
    }

    fn layout(&self, features: &Features, s: &PartSettings<'_>) -> (usize, usize) {
        let f = features
            .of_kind(FeatureKind::Depth)
            .next()
            .expect("present");
        (s.n_obs_steps * f.shape[0], f.shape[1])
    }
}

impl EncoderPart for DepthRowsPart {
    type Net = RowEncoder;

    fn build(features: &Features, _s: &PartSettings<'_>, device: &Device) -> RowEncoder {
        let f = features
            .of_kind(FeatureKind::Depth)
            .next()
            .expect("present");
        let w = f.shape[1];
        RowEncoder {
            row: linear(w, w, true, Init::TorchDefault, device),
            input: f.name.clone(),
            hw: [f.shape[0], f.shape[1]],
        }
    }

    fn tokens(net: &RowEncoder, inputs: &FeatureTensors) -> Tensor<3> {
        let x = inputs[&net.input].clone(); // [b, steps, h * w]
        let [b, steps, _] = x.dims();
        let [h, w] = net.hw;
        net.row.forward(x.reshape([b, steps * h, w]))
    }
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use super::*;
    use crate::config::Config;
    use crate::data::{ArrayF32, ReplayBuffer, TrainingData};
    use crate::policy::{Observation, Policy};
    use crate::train::TrainState;
    use crate::weights::HostTensor;

    /// A policy that sees only a `[4, 5]` depth image: no built-in part reads it.
    fn config() -> Config {
        Config::from_toml_str(
            "[features.depth]\nkind = \"depth\"\nshape = [4, 5]\n\
             [policy]\nhorizon = 4\nn_obs_steps = 2\nn_action_steps = 3\naction_dim = 2\n\
             [model]\nn_layer = 1\nn_head = 2\nn_emb = 16\ntime_embed_dim = 8\n\
             [train]\nbatch_size = 8\n[data]\nval_ratio = 0.0\n",
            "depth.toml",
            &[],
        )
        .unwrap()
    }

    #[test]
    fn a_registered_part_trains_and_acts_through_the_whole_path() {
        let cfg = config();
        let layout = cfg.context_layout();
        assert_eq!(layout.parts, vec![("test depth rows", 8, 5, 0)]);
        // A buffer of 3 episodes x 10 frames: depth [T, 4, 5] and actions [T, 2].
        let t = 30;
        let arr = |shape: Vec<usize>| ArrayF32 {
            data: (0..shape.iter().product::<usize>())
                .map(|i| (i % 7) as f32 * 0.1)
                .collect(),
            shape,
            stored_dtype: "float32".into(),
        };
        let arrays = BTreeMap::from([
            ("depth".to_string(), arr(vec![t, 4, 5])),
            ("action".to_string(), arr(vec![t, 2])),
        ]);
        let buf = ReplayBuffer {
            path: "mem".into(),
            episode_ends: vec![10, 20, 30],
            arrays,
            ..Default::default()
        };
        let data = TrainingData::from_buffer(&buf, &cfg).unwrap();
        let batch = data.train_batch(0, 0);
        assert_eq!(batch.features["depth"].shape, vec![8, 2, 20]);
        let device = Device::flex();
        let mut state = TrainState::new(&cfg, &device);
        // AdaLN-Zero starts DiT-X at zero output, so the encoder's first gradient is zero; after
        // a few steps the part's weights get a gradient: its tokens reach the loss.
        for step in 1..=3 {
            let out = state.step(&batch, step, 1e-2);
            assert!(out.losses.iter().all(|(_, v)| v.is_finite()));
        }
        let g = state.gradients(&batch, 4);
        let row = &g.grads["test_depth.row.weight"];
        let norm = crate::weights::HostTensor::from_tensor(row)
            .data
            .iter()
            .map(|v| v * v)
            .sum::<f32>();
        assert!(norm > 0.0 && norm.is_finite(), "{norm}");
        let out = state.apply(g, 4, 1e-2);
        assert!(out.losses.iter().all(|(_, v)| v.is_finite()));
        // The policy acts on a raw depth observation.
        let policy = Policy::new(cfg.clone(), data.normalizer.clone(), state.ema.clone());
        let obs = Observation::from_features([(
            "depth",
            HostTensor::new(vec![1, 2, 4, 5], vec![0.3; 40]),
        )]);
        let pred = policy.predict(&obs, None, 2, 0, &device).unwrap();
        assert_eq!(pred.action_pred.shape, vec![1, 4, 2]);
        assert!(pred.action_pred.data.iter().all(|v| v.is_finite()));
        // A depth frame of the wrong size is refused, naming the feature.
        let bad = Observation::from_features([(
            "depth",
            HostTensor::new(vec![1, 2, 4, 4], vec![0.3; 32]),
        )]);
        let e = policy
            .predict(&bad, None, 2, 0, &device)
            .unwrap_err()
            .to_string();
        assert!(e.contains("depth"), "{e}");
    }
}
