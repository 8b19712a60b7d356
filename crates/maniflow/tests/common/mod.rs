//! What the whole-path training tests share: the generated dataset, the options of a CPU run,
//! the logged losses and the check that a trained policy acts like its demonstrations.
#![allow(dead_code)] // each test binary uses its own subset

use std::path::{Path, PathBuf};

use burn::tensor::Device;
use maniflow::data::loader::synthetic_buffer;
use maniflow::data::ReplayBuffer;
use maniflow::train::{checkpoint, metrics, TrainOptions};
use maniflow::weights::HostTensor;
use maniflow::Observation;

/// Burn's random generator (weight init, dropout masks) is process-global: training runs in one
/// test binary must not interleave, or their draws would mix.
pub static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

pub fn dataset(dir: &Path) -> PathBuf {
    let path = dir.join("demo.zarr");
    let ends: Vec<usize> = (1..=12).map(|i| i * 30).collect();
    ReplayBuffer::write(&path, &ends, &synthetic_buffer(12, 30, 48, 2, 3, 7)).unwrap();
    path
}

pub fn options(data: &Path, out: &Path, resume: bool) -> TrainOptions {
    TrainOptions {
        data_paths: vec![data.to_path_buf()],
        out_dir: out.to_path_buf(),
        resume,
        device: Device::flex(),
        evaluator: None,
        text_encoder: None,
    }
}

pub fn losses(out: &Path) -> Vec<(usize, f64)> {
    metrics::read(&out.join("metrics.jsonl"))
        .unwrap()
        .into_iter()
        .filter_map(|l| l.loss.map(|v| (l.step, v)))
        .collect()
}

/// Frames 1 and 2 of a sim demo buffer (48-point clouds, 3-dim state) as one observation.
pub fn demo_observation(buf: &ReplayBuffer) -> Observation {
    let (pc, st) = (buf.get("point_cloud").unwrap(), buf.get("state").unwrap());
    Observation::from_features([
        (
            "point_cloud",
            HostTensor::new(vec![1, 2, 48, 3], [pc.frame(1), pc.frame(2)].concat()),
        ),
        (
            "agent_pos",
            HostTensor::new(vec![1, 2, 3], [st.frame(1), st.frame(2)].concat()),
        ),
    ])
}

/// Loads the run in `out`, acts on frames 1-2 of the dataset's first episode at each step count
/// (the same actions from a second load of the checkpoint) and requires the first three actions
/// within a quarter of the data's action range of the recorded ones.
pub fn acts_like_the_demo(out: &Path, data: &Path, steps: &[usize], label: &str) {
    let device = Device::flex();
    let policy = checkpoint::load_policy(&checkpoint::resolve(out).unwrap(), &device).unwrap();
    let buf = ReplayBuffer::open(data, &[]).unwrap();
    let obs = demo_observation(&buf);
    let act = buf.get("action").unwrap();
    let span = act.data.iter().fold(0f32, |m, v| m.max(v.abs()));
    for &n in steps {
        let a = policy.predict(&obs, None, n, 7, &device).unwrap();
        let again = checkpoint::load_policy(out, &device)
            .unwrap()
            .predict(&obs, None, n, 7, &device)
            .unwrap();
        assert_eq!(a, again);
        let err: f32 = (0..3)
            .flat_map(|i| (0..2).map(move |c| (i, c)))
            .map(|(i, c)| (a.action.data[i * 2 + c] - act.frame(2 + i)[c]).abs())
            .fold(0.0, f32::max);
        eprintln!("{label}: max |action error| at {n} steps {err:.3} (largest |action| {span:.3})");
        assert!(
            err < 0.25 * span,
            "{label}, {n} steps: {err} vs range {span}"
        );
    }
}

/// The value of every element of reference parameter `name` in the image and training fixtures: the same
/// formula as `formula_values` of `fixtures/parity_image/make_image_fixture.py` (SplitMix64 of
/// FNV-1a(name) and the index, scaled, rounded to 2^-12), so the 88 MB of two ResNet-18s need
/// not be committed.
pub fn formula_values(name: &str, shape: &[usize]) -> Vec<f32> {
    let mut h: u64 = 0xCBF2_9CE4_8422_2325;
    for b in name.bytes() {
        h = (h ^ b as u64).wrapping_mul(0x100_0000_01B3);
    }
    let n: usize = shape.iter().product();
    (0..n as u64)
        .map(|i| {
            let x = h ^ i.wrapping_mul(0x9E37_79B9_7F4A_7C15);
            let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^= z >> 31;
            let u = (z >> 40) as f64 / (1u64 << 23) as f64 - 1.0;
            let v = if shape.len() >= 4 {
                u / (shape[1..].iter().product::<usize>() as f64).sqrt()
            } else if shape.len() >= 2 {
                u / (shape[shape.len() - 1] as f64).sqrt()
            } else if name.ends_with("weight") {
                1.0 + 0.1 * u
            } else {
                0.1 * u
            };
            ((v * 4096.0 + 0.5).floor() / 4096.0) as f32
        })
        .collect()
}

/// A generated reference state dict (`tests/fixtures/parity*/`): the fitted normaliser of
/// `dir/normalizer.safetensors` and, for every parameter listed in `dir/names.txt` with its
/// shape, `formula_values(prefix + name)` (the generators' weights; none are stored).
pub fn formula_state_dict(
    dir: &Path,
    prefix: &str,
) -> std::collections::BTreeMap<String, HostTensor> {
    let (mut sd, _) =
        maniflow::weights::read_safetensors(&dir.join("normalizer.safetensors")).unwrap();
    for line in std::fs::read_to_string(dir.join("names.txt"))
        .unwrap()
        .lines()
    {
        let mut it = line.split_whitespace();
        let name = it.next().unwrap();
        let shape: Vec<usize> = it.map(|d| d.parse().unwrap()).collect();
        let values = formula_values(&format!("{prefix}{name}"), &shape);
        sd.insert(name.to_string(), HostTensor::new(shape, values));
    }
    sd
}
