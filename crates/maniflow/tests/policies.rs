//! Whole-path tests of the other inputs, trunks and objectives: an image policy, DP3's U-Net
//! and MeanFlow (and ManiFlow with the MeanFlow target) train, save, load and act.

use std::path::{Path, PathBuf};

use burn::tensor::Device;
use maniflow::data::ReplayBuffer;
use maniflow::train::{checkpoint, train};
use maniflow::weights::HostTensor;
use maniflow::{Config, Observation};

mod common;
use common::*;

/// A small image dataset: a bright square moves towards the image centre; the action is its
/// velocity, the state its position. Images are uint8 `[T, 32, 32, 3]` under `img`.
fn image_dataset(dir: &Path, dtype_u16: bool) -> PathBuf {
    use maniflow::data::{ArrayF32, ArrayU8};
    use std::collections::BTreeMap;
    let (eps, len, n) = (6usize, 10usize, 32usize);
    let (mut img, mut st, mut ac) = (Vec::new(), Vec::new(), Vec::new());
    for e in 0..eps {
        let mut p = [4.0 + 4.0 * e as f32, 26.0 - 3.0 * e as f32];
        for _ in 0..len {
            let v = [(16.0 - p[0]) * 0.2, (16.0 - p[1]) * 0.2];
            for y in 0..n {
                for x in 0..n {
                    let inside = (x as f32 - p[0]).abs() < 3.0 && (y as f32 - p[1]).abs() < 3.0;
                    img.extend(if inside {
                        [230u8, 40, 40]
                    } else {
                        [90, 90, 100]
                    });
                }
            }
            st.extend(p.map(|c| c / n as f32));
            ac.extend(v);
            p = [p[0] + v[0], p[1] + v[1]];
        }
    }
    let t = eps * len;
    let ends: Vec<usize> = (1..=eps).map(|i| i * len).collect();
    let f32a = |shape: Vec<usize>, data: Vec<f32>| ArrayF32 {
        shape,
        data,
        stored_dtype: "float32".into(),
    };
    let mut arrays = BTreeMap::new();
    arrays.insert("state".to_string(), f32a(vec![t, 2], st));
    arrays.insert("action".to_string(), f32a(vec![t, 2], ac));
    let path = dir.join(if dtype_u16 { "img16.zarr" } else { "img.zarr" });
    if dtype_u16 {
        // The same pixels stored as float32: not uint8, which image features must be.
        arrays.insert(
            "img".to_string(),
            f32a(vec![t, n, n, 3], img.iter().map(|&v| v as f32).collect()),
        );
        ReplayBuffer::write(&path, &ends, &arrays).unwrap();
    } else {
        let mut images = BTreeMap::new();
        images.insert(
            "img".to_string(),
            ArrayU8 {
                shape: vec![t, n, n, 3],
                data: img,
            },
        );
        ReplayBuffer::write_with_images(&path, &ends, &arrays, &images, &[]).unwrap();
    }
    path
}

fn image_config(extra: &[&str]) -> Config {
    let text = "name = \"tiny-image\"\n[policy]\nhorizon = 4\nn_obs_steps = 2\nn_action_steps = 3\n\
                action_dim = 2\n[features.image]\nkind = \"rgb\"\nshape = [32, 32, 3]\nkey = \"img\"\n\
                [features.agent_pos]\nkind = \"low_dim\"\nshape = [2]\nkey = \"state\"\n\
                [model]\nn_layer = 1\nn_head = 2\nn_emb = 32\ntime_embed_dim = 16\n\
                [data]\nval_ratio = 0.0\n[train]\nbatch_size = 8\nepochs = 2\nlr = 1.0e-3\n\
                warmup_steps = 2\nval_every = 1\ncheckpoint_every = 1\n";
    let extra: Vec<String> = extra.iter().map(|s| s.to_string()).collect();
    Config::from_toml_str(text, "tiny-image.toml", &extra).unwrap()
}

/// Issue 7: an image policy (uint8 images kept as bytes, augmented per batch, ResNet-18 with
/// GroupNorm) trains, checkpoints, loads and acts; bad image inputs are errors that name the
/// feature.
#[test]
fn image_policy_trains_saves_loads_and_acts() {
    let _guard = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let data = image_dataset(dir.path(), false);
    let out = dir.path().join("run");
    let cfg = image_config(&[]);
    let summary = train(&cfg, &mut options(&data, &out, false), &mut |_| {}).unwrap();
    assert_eq!(summary.final_step, 2 * (60 / 8));
    assert!(losses(&out).iter().all(|(_, l)| l.is_finite()));
    let device = Device::flex();
    let policy = checkpoint::load_policy(&out, &device).unwrap();
    assert!(policy.net().image_encoder.is_some() && policy.net().obs_encoder.is_none());
    let buf = ReplayBuffer::open_with_images(&data, &["state"], &["img"]).unwrap();
    let frames = [3usize, 4];
    let image: Vec<f32> = frames
        .iter()
        .flat_map(|&f| {
            buf.get_u8("img")
                .unwrap()
                .frame(f)
                .iter()
                .map(|&v| v as f32)
                .collect::<Vec<_>>()
        })
        .collect();
    let state: Vec<f32> = frames
        .iter()
        .flat_map(|&f| buf.get("state").unwrap().frame(f).to_vec())
        .collect();
    let obs = Observation::from_features([
        (
            "image",
            HostTensor::new(vec![1, 2, 32, 32, 3], image.clone()),
        ),
        ("agent_pos", HostTensor::new(vec![1, 2, 2], state.clone())),
    ]);
    let a = policy.predict(&obs, None, 2, 0, &device).unwrap();
    assert_eq!(a.action.shape, vec![1, 3, 2]);
    assert_eq!(a, policy.predict(&obs, None, 2, 0, &device).unwrap());

    // Wrong image size, a missing camera: errors naming the feature.
    let small = Observation::from_features([
        (
            "image",
            HostTensor::new(vec![1, 2, 16, 16, 3], vec![0.0; 2 * 16 * 16 * 3]),
        ),
        ("agent_pos", HostTensor::new(vec![1, 2, 2], state.clone())),
    ]);
    let e = policy
        .predict(&small, None, 2, 0, &device)
        .unwrap_err()
        .to_string();
    assert!(e.contains("image") && e.contains("32, 32, 3"), "{e}");
    let blind = Observation::from_features([("agent_pos", HostTensor::new(vec![1, 2, 2], state))]);
    let e = policy
        .predict(&blind, None, 2, 0, &device)
        .unwrap_err()
        .to_string();
    assert!(e.contains("image") && e.contains("missing"), "{e}");

    // Images stored in another dtype, a declared image size the data does not have, and a
    // camera the dataset lacks.
    let f32_images = image_dataset(dir.path(), true);
    let e = train(
        &cfg,
        &mut options(&f32_images, &dir.path().join("r2"), false),
        &mut |_| {},
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("img") && e.contains("uint8"), "{e}");
    let wrong = image_config(&["features.image.shape=[48, 48, 3]"]);
    let e = train(
        &wrong,
        &mut options(&data, &dir.path().join("r3"), false),
        &mut |_| {},
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("img") && e.contains("48, 48"), "{e}");
    let extra_cam = image_config(&[
        "features.wrist.kind=\"rgb\"",
        "features.wrist.shape=[32, 32, 3]",
    ]);
    let e = train(
        &extra_cam,
        &mut options(&data, &dir.path().join("r4"), false),
        &mut |_| {},
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("wrist"), "{e}");
}

/// Issue 9: DP3 (its pooled PointNet encoder, the conditional U-Net and the DDIM objective)
/// trains on the same loop, round-trips through a checkpoint and acts; the U-Net refuses an
/// objective that feeds it a step size.
#[test]
fn dp3_policy_trains_saves_loads_and_acts() {
    let _guard = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path());
    let out = dir.path().join("dp3");
    let dp3: Vec<String> = [
        "train.epochs=30",
        "policy.network=\"unet\"",
        "encoder.pointwise=false",
        "unet.down_dims=[16, 32]",
        "unet.diffusion_step_embed_dim=16",
        "objective.kind=\"ddim\"",
        "objective.prediction=\"sample\"",
    ]
    .map(String::from)
    .to_vec();
    let cfg = Config::load("tiny", &dp3).unwrap();
    let summary = train(&cfg, &mut options(&data, &out, false), &mut |_| {}).unwrap();
    let l = losses(&out);
    let first: f64 = l[..5].iter().map(|x| x.1).sum::<f64>() / 5.0;
    let last: f64 = l[l.len() - 5..].iter().map(|x| x.1).sum::<f64>() / 5.0;
    eprintln!(
        "dp3: {} steps, loss {first:.4} -> {last:.4}",
        summary.final_step
    );
    assert!(last < 0.5 * first, "loss {first} -> {last}");

    let device = Device::flex();
    let policy = checkpoint::load_policy(&checkpoint::resolve(&out).unwrap(), &device).unwrap();
    assert!(policy.net().unet.is_some() && policy.net().model.is_none());
    assert!(
        policy.engine(&device).is_none(),
        "the U-Net runs on Burn's ops"
    );
    let buf = ReplayBuffer::open(&data, &[]).unwrap();
    let obs = demo_observation(&buf);
    let a = policy.predict(&obs, None, 10, 7, &device).unwrap();
    let again = checkpoint::load_policy(&out, &device)
        .unwrap()
        .predict(&obs, None, 10, 7, &device)
        .unwrap();
    assert_eq!(a, again);
    assert_eq!(a.action.shape, vec![1, 3, 2]);
    // The executed actions (frames 2..5, after observations 1 and 2) are near the recorded ones.
    let act = buf.get("action").unwrap();
    let got = &a.action.data;
    let err: f32 = (0..3)
        .flat_map(|i| (0..2).map(move |c| (i, c)))
        .map(|(i, c)| (got[i * 2 + c] - act.frame(2 + i)[c]).abs())
        .fold(0.0, f32::max);
    let span = act.data.iter().fold(0f32, |m, v| m.max(v.abs()));
    eprintln!("dp3: max |action error| {err:.3} (largest |action| {span:.3})");
    assert!(err < 0.5 * span, "{err} vs range {span}");

    let mut bad = dp3.clone();
    bad.retain(|s| !s.starts_with("objective."));
    let e = Config::load("tiny", &bad).unwrap_err().to_string();
    assert!(
        e.contains("objective.kind") && e.contains("step size"),
        "{e}"
    );
}

/// Issue 9: a tiny MeanFlow policy trains (loss falls), saves, loads and acts near the recorded
/// actions at 1, 2 and 10 steps alike; MeanFlow on the U-Net (no step input) is refused naming
/// `objective.kind`.
#[test]
fn meanflow_policy_trains_saves_loads_and_acts() {
    let _guard = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path());
    let out = dir.path().join("meanflow");
    let sets: Vec<String> = [
        "train.epochs=80",
        "objective.kind=\"meanflow\"",
        "objective.weight_power=0.0",
    ]
    .map(String::from)
    .to_vec();
    let cfg = Config::load("tiny", &sets).unwrap();
    train(&cfg, &mut options(&data, &out, false), &mut |_| {}).unwrap();
    let l = losses(&out);
    let first: f64 = l[..5].iter().map(|x| x.1).sum::<f64>() / 5.0;
    let last: f64 = l[l.len() - 5..].iter().map(|x| x.1).sum::<f64>() / 5.0;
    eprintln!("meanflow: loss {first:.4} -> {last:.4}");
    // Plain squared error (weight_power = 0): at this tiny budget MeanFlow's adaptive weight
    // (p = 1) learns far slower (error 0.028 against 0.004 at 1 step after 80 epochs).
    assert!(last < 0.2 * first, "loss {first} -> {last}");

    let device = Device::flex();
    let policy = checkpoint::load_policy(&checkpoint::resolve(&out).unwrap(), &device).unwrap();
    assert_eq!(policy.config.objective.kind(), "meanflow");
    acts_like_the_demo(&out, &data, &[1, 2, 10], "meanflow");

    let mut unet = sets.clone();
    unet.extend(
        [
            "policy.network=\"unet\"",
            "encoder.pointwise=false",
            "unet.down_dims=[16, 32]",
        ]
        .map(String::from),
    );
    let e = Config::load("tiny", &unet).unwrap_err().to_string();
    assert!(e.contains("objective.kind"), "{e}");
}

/// ManiFlow with MeanFlow's consistency target, trained with two data-parallel shards: the loss
/// falls, the key survives the checkpoint, and the reloaded policy acts the same.
#[test]
fn maniflow_with_the_meanflow_target_trains_sharded_saves_loads_and_acts() {
    let _guard = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path());
    let out = dir.path().join("mfv");
    let sets: Vec<String> = [
        "train.epochs=80",
        "train.shards=2",
        "objective.consistency_target=\"meanflow\"",
    ]
    .map(String::from)
    .to_vec();
    let cfg = Config::load("tiny", &sets).unwrap();
    train(&cfg, &mut options(&data, &out, false), &mut |_| {}).unwrap();
    let l = losses(&out);
    let first: f64 = l[..5].iter().map(|x| x.1).sum::<f64>() / 5.0;
    let last: f64 = l[l.len() - 5..].iter().map(|x| x.1).sum::<f64>() / 5.0;
    assert!(last < 0.2 * first, "loss {first} -> {last}");

    let device = Device::flex();
    let policy = checkpoint::load_policy(&checkpoint::resolve(&out).unwrap(), &device).unwrap();
    assert_eq!(
        policy
            .config
            .objective
            .maniflow()
            .map(|m| m.consistency_target),
        Some(maniflow::flow::ConsistencyTarget::Meanflow)
    );
    assert_eq!(policy.config.train.shards, 2);
    acts_like_the_demo(&out, &data, &[1, 10], "maniflow, meanflow target");
}
