//! Real-time chunking end to end: a policy trained with `train.realtime` continues the actions
//! committed to it (on Burn's ops and on the inference engine alike), guidance pulls any
//! velocity policy towards them, and every bad request names its field.

use burn::module::Module;
use burn::tensor::Device;
use maniflow::data::loader::synthetic_buffer;
use maniflow::data::{ReplayBuffer, TrainingData};
use maniflow::policy::{Committed, InferencePath, RealtimeMode};
use maniflow::train::TrainState;
use maniflow::weights::HostTensor;
use maniflow::{Config, Observation, Policy};

const HORIZON: usize = 8;

fn config(extra: &str) -> Config {
    let tiny = include_str!("../../../configs/tiny.toml").replace("horizon = 4", "horizon = 8");
    Config::from_toml_str(
        &format!("{tiny}\n{extra}"),
        "realtime.toml",
        &["train.batch_size=8".into()],
    )
    .unwrap()
}

/// A policy of `cfg` after a few training steps on synthetic demonstrations.
fn trained(cfg: &Config) -> Policy {
    let (episodes, len) = (4, 16);
    let buf = ReplayBuffer {
        path: "mem".into(),
        episode_ends: (1..=episodes).map(|e| e * len).collect(),
        arrays: synthetic_buffer(episodes, len, 24, 2, 3, 0),
        ..Default::default()
    };
    let data = TrainingData::from_buffer(&buf, cfg).unwrap();
    let device = Device::flex();
    let mut state = TrainState::new(cfg, &device);
    for step in 1..=30 {
        let batch = data.train_batch(0, step % 4);
        let out = state.step(&batch, step, 3e-3);
        assert!(out.losses.iter().all(|(_, v)| v.is_finite()), "{out:?}");
    }
    Policy::new(cfg.clone(), data.normalizer.clone(), state.online.valid())
}

fn observation() -> Observation {
    Observation::from_features([
        (
            "point_cloud",
            HostTensor::new(
                vec![1, 2, 24, 3],
                (0..144).map(|i| (i % 7) as f32 * 0.1).collect(),
            ),
        ),
        ("agent_pos", HostTensor::new(vec![1, 2, 3], vec![0.2; 6])),
    ])
}

/// `len` committed actions from the observation's time on.
fn committed(len: usize, delay: usize, mode: RealtimeMode) -> Committed {
    Committed {
        actions: HostTensor::new(
            vec![1, len, 2],
            (0..2 * len).map(|i| 0.3 - 0.05 * i as f32).collect(),
        ),
        delay,
        mode,
    }
}

fn distance(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).powi(2))
        .sum::<f32>()
        .sqrt()
}

#[test]
fn a_policy_trained_with_committed_prefixes_continues_them() {
    let cfg = config("[train.realtime]\nmax_delay = 3\n");
    let base = trained(&cfg);
    let burn = base.clone().with_inference(InferencePath::Burn).unwrap();
    let engine = base.with_inference(InferencePath::Engine).unwrap();
    assert_eq!(
        burn.realtime_modes(),
        vec![RealtimeMode::Trained, RealtimeMode::Guided]
    );
    assert_eq!(engine.realtime_modes(), vec![RealtimeMode::Trained]);
    let device = Device::flex();
    let obs = observation();
    let c = committed(5, 3, RealtimeMode::Trained);
    let offset = cfg.policy.n_obs_steps - 1;
    let mut chunks = Vec::new();
    for policy in [&burn, &engine] {
        let plain = policy.predict(&obs, None, 2, 9, &device).unwrap();
        let cont = policy
            .predict_continuing(&obs, None, Some(&c), 2, 9, &device)
            .unwrap();
        let a = &cont.action_pred.data;
        assert_eq!(cont.action_pred.shape, vec![1, HORIZON, 2]);
        // The committed actions stand, the rest is sampled from them.
        for (got, want) in a[offset * 2..][..6].iter().zip(&c.actions.data[..6]) {
            assert!((got - want).abs() < 1e-4, "{a:?}");
        }
        let rest = (offset + 3) * 2;
        assert!(distance(&a[rest..], &plain.action_pred.data[rest..]) > 1e-4);
        // A delay of 0 is the plain prediction.
        let none = policy
            .predict_continuing(
                &obs,
                None,
                Some(&committed(5, 0, RealtimeMode::Trained)),
                2,
                9,
                &device,
            )
            .unwrap();
        assert_eq!(none.action_pred.data, plain.action_pred.data);
        chunks.push(a.clone());
    }
    // The engine's per-token modulation computes what Burn's does.
    assert!(distance(&chunks[0], &chunks[1]) < 1e-4, "{chunks:?}");
}

#[test]
fn bad_committed_actions_name_their_field() {
    let cfg = config("[train.realtime]\nmax_delay = 3\n");
    let policy = trained(&cfg).with_inference(InferencePath::Engine).unwrap();
    let device = Device::flex();
    let obs = observation();
    let err = |c: Committed| {
        policy
            .predict_continuing(&obs, None, Some(&c), 2, 0, &device)
            .unwrap_err()
            .to_string()
    };
    let e = err(committed(5, 4, RealtimeMode::Trained));
    assert!(
        e.contains("delay") && e.contains("train.realtime.max_delay = 3"),
        "{e}"
    );
    let e = err(committed(2, 3, RealtimeMode::Trained));
    assert!(
        e.contains("delay") && e.contains("2 committed actions"),
        "{e}"
    );
    // The chunk holds horizon - n_obs_steps + 1 = 7 actions from the observation on.
    let e = err(committed(8, 2, RealtimeMode::Trained));
    assert!(e.contains("prev_actions") && e.contains("1..=7"), "{e}");
    let mut wrong_dim = committed(4, 2, RealtimeMode::Trained);
    wrong_dim.actions = HostTensor::new(vec![1, 4, 3], vec![0.0; 12]);
    let e = err(wrong_dim);
    assert!(
        e.contains("prev_actions") && e.contains("action dimension 2"),
        "{e}"
    );
    let mut nan = committed(4, 2, RealtimeMode::Trained);
    nan.actions.data[5] = f32::NAN;
    let e = err(nan);
    assert!(e.contains("prev_actions") && e.contains("NaN"), "{e}");
    let e = err(committed(4, 2, RealtimeMode::Guided));
    assert!(
        e.contains("rtc-guided") && e.contains("--inference burn"),
        "{e}"
    );
    // A policy trained without committed prefixes does not pretend to read them.
    let plain = trained(&config(""));
    let e = plain
        .predict_continuing(
            &obs,
            None,
            Some(&committed(4, 2, RealtimeMode::Trained)),
            2,
            0,
            &device,
        )
        .unwrap_err()
        .to_string();
    assert!(e.contains("not trained with train.realtime"), "{e}");
}

#[test]
fn guidance_pulls_the_chunk_towards_the_committed_actions() {
    let policy = trained(&config(""))
        .with_inference(InferencePath::Burn)
        .unwrap();
    assert_eq!(policy.realtime_modes(), vec![RealtimeMode::Guided]);
    let device = Device::flex();
    let obs = observation();
    let c = committed(5, 2, RealtimeMode::Guided);
    let offset = policy.config.policy.n_obs_steps - 1;
    let plain = policy.predict(&obs, None, 10, 4, &device).unwrap();
    let guided = policy
        .predict_continuing(&obs, None, Some(&c), 10, 4, &device)
        .unwrap();
    let at = |p: &maniflow::policy::Prediction| p.action_pred.data[offset * 2..][..4].to_vec();
    let want = &c.actions.data[..4];
    let (before, after) = (distance(&at(&plain), want), distance(&at(&guided), want));
    assert!(after < 0.5 * before, "guided {after} vs plain {before}");
}

#[test]
fn realtime_training_is_refused_where_it_cannot_work() {
    let tiny = include_str!("../../../configs/tiny.toml").replace("horizon = 4", "horizon = 8");
    let load = |extra: &str| {
        Config::from_toml_str(&format!("{tiny}\n{extra}"), "bad.toml", &[])
            .unwrap_err()
            .to_string()
    };
    let e = load("[objective]\nkind = \"ddim\"\n[train.realtime]\nmax_delay = 2\n");
    assert!(e.contains("train.realtime") && e.contains("ddim"), "{e}");
    let e = load("[train.realtime]\nmax_delay = 7\n");
    assert!(
        e.contains("train.realtime.max_delay") && e.contains("holds 7"),
        "{e}"
    );
    let e = load("[train.realtime]\nmax_delay = 0\n");
    assert!(e.contains("train.realtime.max_delay"), "{e}");
    let e = load("[train.realtime]\nmax_delay = 2\nmystery = 1\n");
    assert!(e.contains("mystery"), "{e}");
}
