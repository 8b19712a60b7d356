//! Encoder parts side by side: a policy that reads a point cloud and a camera image trains and
//! acts, its context laid out as the sum of the two parts (each part in its own block of the
//! token's columns), and its checkpoint paths are the parts' own.

use std::collections::BTreeMap;

use burn::tensor::Device;
use maniflow::data::loader::synthetic_buffer;
use maniflow::data::{ArrayU8, ReplayBuffer, TrainingData};
use maniflow::train::TrainState;
use maniflow::weights::HostTensor;
use maniflow::{Config, Observation, Policy};

fn config() -> Config {
    let tiny = include_str!("../../../configs/tiny.toml")
        .replace("agent_pos_dim = 3\n", "")
        .replace("point_channels = 3\n", "");
    let text = format!(
        "{tiny}\n[features.point_cloud]\nkind = \"point_cloud\"\nshape = [0, 3]\n\
         [features.agent_pos]\nkind = \"low_dim\"\nshape = [3]\nkey = \"state\"\n\
         [features.wrist]\nkind = \"rgb\"\nshape = [16, 16, 3]\n\
         [image_encoder]\naugment = false\n"
    );
    Config::from_toml_str(
        &text,
        "cloud_and_camera.toml",
        &["train.batch_size=4".into()],
    )
    .unwrap()
}

#[test]
fn a_point_cloud_and_a_camera_feed_one_policy() {
    let cfg = config();
    let layout = cfg.context_layout();
    // The point-cloud part: 2 steps x 16 tokens of 32 + 16; the image part (`avg`): one token of
    // 2 steps x (512 + 3).
    assert_eq!(
        layout.parts,
        vec![("point cloud", 32, 48, 0), ("image", 1, 1030, 48)]
    );
    assert_eq!((layout.len(), layout.width()), (33, 1078));

    let (episodes, len) = (4, 12);
    let arrays = synthetic_buffer(episodes, len, 24, 2, 3, 0);
    let t = episodes * len;
    let images = BTreeMap::from([(
        "wrist".to_string(),
        ArrayU8 {
            shape: vec![t, 16, 16, 3],
            data: (0..t * 16 * 16 * 3).map(|i| (i * 7 % 251) as u8).collect(),
        },
    )]);
    let buf = ReplayBuffer {
        path: "mem".into(),
        episode_ends: (1..=episodes).map(|e| e * len).collect(),
        arrays,
        images,
        ..Default::default()
    };
    let data = TrainingData::from_buffer(&buf, &cfg).unwrap();
    let batch = data.train_batch(0, 0);
    assert_eq!(batch.features["wrist"].shape, vec![4, 2, 3 * 16 * 16]);
    assert_eq!(batch.features["point_cloud"].shape, vec![4, 2, 16 * 3]);

    let device = Device::flex();
    let mut state = TrainState::new(&cfg, &device);
    for step in 1..=2 {
        let out = state.step(&batch, step, 1e-3);
        assert!(out.losses.iter().all(|(_, v)| v.is_finite()), "{out:?}");
    }
    // Each part keeps its own checkpoint prefix.
    let paths: Vec<String> = maniflow::weights::collect(&state.ema).into_keys().collect();
    assert!(paths
        .iter()
        .any(|p| p.starts_with("obs_encoder.extractor.")));
    assert!(paths
        .iter()
        .any(|p| p.starts_with("image_encoder.backbones.0.")));
    assert!(paths.iter().any(|p| p.starts_with("model.blocks.0.")));

    let policy = Policy::new(cfg.clone(), data.normalizer.clone(), state.ema.clone());
    let obs = Observation::from_features([
        (
            "point_cloud",
            HostTensor::new(vec![1, 2, 24, 3], vec![0.1; 144]),
        ),
        ("agent_pos", HostTensor::new(vec![1, 2, 3], vec![0.0; 6])),
        (
            "wrist",
            HostTensor::new(vec![1, 2, 16, 16, 3], vec![128.0; 1536]),
        ),
    ]);
    let pred = policy.predict(&obs, None, 2, 0, &device).unwrap();
    assert_eq!(pred.action_pred.shape, vec![1, 4, 2]);
    assert!(pred.action_pred.data.iter().all(|v| v.is_finite()));
    // The camera is read: another image gives another chunk (same noise seed).
    let mut other = obs.clone();
    other.insert_tensor(
        "wrist",
        HostTensor::new(vec![1, 2, 16, 16, 3], vec![10.0; 1536]),
    );
    let pred2 = policy.predict(&other, None, 2, 0, &device).unwrap();
    assert_ne!(pred.action_pred.data, pred2.action_pred.data);
}
