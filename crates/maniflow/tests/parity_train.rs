//! Training parity against the authors' PyTorch code: the fixtures under
//! `tests/fixtures/parity_train/` were generated with their `compute_loss`, `loss.backward()`,
//! their workspace's `torch.optim.AdamW` and their `EMAModel` (see `tests/fixtures/README.md`),
//! with every random draw recorded. Given the same weights, batch and draws (injected through
//! [`ConsistencyFlowObjective::loss_with_draws`]), our objective must reproduce both loss terms,
//! the flow and consistency targets and the gradient of every parameter to 1e-4 relative; our
//! AdamW step and EMA update, given their gradients, must land on their weights to 1e-6.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use maniflow::data::image::preprocess_image;
use maniflow::flow::consistency_flow::ObjectiveDraws;
use maniflow::flow::{ConsistencyFlowObjective, LossInputs};
use maniflow::reference::{map_state_dict, policy_from_state_dict};
use maniflow::train::adamw::{AdamW, AdamWConfig};
use maniflow::train::config::WeightDecayScope;
use maniflow::train::ema::{self, EmaSchedule};
use maniflow::weights::{collect, read_safetensors, HostTensor};
use maniflow::{Config, PolicyNet};

mod common;
use common::formula_state_dict as state_dict;

fn fixture(case: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/parity_train")
        .join(case)
}

/// The expected tensors under `group/` renamed to maniflow's parameter paths.
fn mapped_group(
    expected: &BTreeMap<String, HostTensor>,
    group: &str,
    config: &Config,
    dir: &Path,
) -> BTreeMap<String, HostTensor> {
    let prefix = format!("{group}/");
    let torch: BTreeMap<String, HostTensor> = expected
        .iter()
        .filter_map(|(k, v)| k.strip_prefix(&prefix).map(|n| (n.to_string(), v.clone())))
        .collect();
    assert!(!torch.is_empty(), "no `{group}/` tensors in the fixture");
    map_state_dict(&torch, config, dir).unwrap()
}

fn tensor3(t: &HostTensor, dims: [usize; 3], device: &Device) -> Tensor<3> {
    assert_eq!(t.data.len(), dims.iter().product::<usize>());
    Tensor::from_data(TensorData::new(t.data.clone(), dims), device)
}

fn host(t: Tensor<3>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_to_vec::<f32>().unwrap()
}

fn scalar(expected: &BTreeMap<String, HostTensor>, name: &str) -> f64 {
    expected[name].data[0] as f64
}

/// max |a - b| / max(max |b|, floor): the error relative to the tensor's scale.
fn relative_error(got: &[f32], want: &[f32], floor: f32) -> f32 {
    assert_eq!(got.len(), want.len());
    let scale = want.iter().fold(floor, |m, v| m.max(v.abs()));
    got.iter()
        .zip(want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max)
        / scale
}

fn max_abs_diff(got: &[f32], want: &[f32]) -> f32 {
    assert_eq!(got.len(), want.len());
    got.iter()
        .zip(want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max)
}

/// The elements of `got` the reference stored in `want`: all of them, or for a large ResNet
/// tensor the generator's `N_SAMPLE` elements at flat index `k * (numel / N_SAMPLE)`.
fn at_samples(got: &[f32], want: &HostTensor) -> Vec<f32> {
    let n = want.data.len();
    if n == got.len() {
        return got.to_vec();
    }
    assert_eq!(want.shape, vec![N_SAMPLE], "neither whole nor sampled");
    sample_indices(got.len()).map(|i| got[i]).collect()
}

/// The generator's samples of large ResNet tensors (`make_train_fixture.py` `sampled`).
const N_SAMPLE: usize = 512;

fn sample_indices(numel: usize) -> impl Iterator<Item = usize> {
    (0..N_SAMPLE).map(move |k| k * (numel / N_SAMPLE))
}

/// Compares every parameter of `got` with `want` (same paths, both ways) by `err`; returns the
/// worst error and its path.
fn compare_params(
    label: &str,
    got: &BTreeMap<String, HostTensor>,
    want: &BTreeMap<String, HostTensor>,
    err: impl Fn(&[f32], &[f32]) -> f32,
    tolerance: f32,
) -> (f32, String) {
    let ours: Vec<&String> = got.keys().collect();
    let theirs: Vec<&String> = want.keys().collect();
    assert_eq!(ours, theirs, "{label}: parameter sets differ");
    let mut worst = (0f32, String::new());
    for (name, w) in want {
        let g = at_samples(&got[name].data, w);
        let e = err(&g, &w.data);
        assert!(
            e <= tolerance,
            "{label} `{name}`: error {e:.3e} > {tolerance:.0e}"
        );
        if e > worst.0 {
            worst = (e, name.clone());
        }
    }
    eprintln!(
        "{label}: {} tensors, worst {:.3e} at `{}`",
        want.len(),
        worst.0,
        worst.1
    );
    worst
}

/// One training step of the case in `dir`, checked term by term against the reference.
fn check_training_step(case: &str) {
    let dir = fixture(case);
    let config = Config::load(dir.join("config.toml").to_str().unwrap(), &[]).unwrap();
    let plain = Device::flex();
    let ad = plain.clone().inner().autodiff();
    let online: PolicyNet = policy_from_state_dict(&state_dict(&dir, ""), &config, &dir, &ad)
        .unwrap()
        .net()
        .clone();
    let teacher: PolicyNet =
        policy_from_state_dict(&state_dict(&dir, "ema/"), &config, &dir, &plain)
            .unwrap()
            .net()
            .clone();
    let (batch, _) = read_safetensors(&dir.join("batch.safetensors")).unwrap();
    let (draws, _) = read_safetensors(&dir.join("draws.safetensors")).unwrap();
    let (expected, _) = read_safetensors(&dir.join("expected.safetensors")).unwrap();

    // The batch, normalised by the reference (`compute_loss` normalises it first).
    let b = batch["n_action"].shape[0];
    let p = &config.policy;
    let (h, a, to) = (p.horizon, p.action_dim, p.n_obs_steps);
    let mut inputs = BTreeMap::new();
    if let Some(pc) = batch.get("n_point_cloud") {
        let frame = pc.data.len() / (b * to);
        inputs.insert("point_cloud".to_string(), tensor3(pc, [b, to, frame], &ad));
    }
    // Cameras: raw `[batch, n_obs, h, w, 3]` pixels through the inference preprocessing
    // (crop_ratio 1: channel-first values / 255, as their TimmObsEncoder without transforms).
    for (name, spec) in &config.features {
        if spec.kind.as_str() != "rgb" {
            continue;
        }
        let (hh, ww) = (spec.shape[0], spec.shape[1]);
        let raw = &batch[name.as_str()];
        assert_eq!(raw.shape, vec![b, to, hh, ww, 3], "{case}: camera `{name}`");
        let frame = hh * ww * 3;
        let data: Vec<f32> = raw
            .data
            .chunks(frame)
            .flat_map(|px| preprocess_image(px, hh, ww, &config.image_encoder))
            .collect();
        let t = HostTensor::new(vec![b, to, frame], data);
        inputs.insert(name.clone(), tensor3(&t, [b, to, frame], &ad));
    }
    let pos = &batch["n_agent_pos"];
    inputs.insert(
        "agent_pos".to_string(),
        tensor3(pos, [b, to, pos.data.len() / (b * to)], &ad),
    );
    if let Some(emb) = batch.get("instruction") {
        let dims: [usize; 3] = emb.shape[..].try_into().unwrap();
        inputs.insert("instruction".to_string(), tensor3(emb, dims, &ad));
    }
    let actions = tensor3(&batch["n_action"], [b, h, a], &ad);

    // The reference's draws: flow rows first, then consistency rows (dt = 0 on flow rows).
    let n_flow = draws["t_flow"].data.len();
    let mut noise = draws["noise_flow"].data.clone();
    noise.extend(&draws["noise_ct"].data);
    let mut t = draws["t_flow"].data.clone();
    t.extend(&draws["t_ct"].data);
    let mut dt = vec![0f32; n_flow];
    dt.extend(&draws["dt_ct"].data);
    let draws = ObjectiveDraws {
        noise,
        t,
        dt,
        n_flow,
    };
    let objective = ConsistencyFlowObjective::new(config.objective.maniflow().unwrap());
    assert_eq!(objective.flow_rows(b), n_flow, "share of flow rows");

    // Loss terms and targets.
    let context = online.encode(&inputs);
    let (parts, target) = objective.loss_with_draws(
        LossInputs {
            online: online.trunk(),
            teacher: teacher.trunk(),
            context,
            actions,
            seed: 0,
        },
        &draws,
    );
    let values: BTreeMap<&str, f64> = parts.values().into_iter().collect();
    for (ours, theirs) in [("flow", "loss_flow"), ("ct", "loss_ct")] {
        let (got, want) = (values[ours], scalar(&expected, theirs));
        eprintln!("{case}: loss {ours} = {got:.7} (reference {want:.7})");
        assert!(
            (got - want).abs() <= 1e-4 * want.abs(),
            "{case}: loss {ours} {got} vs {want}"
        );
    }
    let total = parts.total();
    let got_total = total.clone().inner().into_scalar::<f32>() as f64;
    assert!((got_total - scalar(&expected, "loss")).abs() <= 1e-4 * got_total.abs());
    let target = host(target.inner());
    let mut want_target = expected["v_target_flow"].data.clone();
    want_target.extend(&expected["v_target_ct"].data);
    let e = relative_error(&target, &want_target, 1e-6);
    eprintln!("{case}: targets (flow and consistency rows) relative error {e:.3e}");
    assert!(e <= 1e-4, "{case}: targets differ by {e}");
    let split = n_flow * h * a;
    let e_ct = relative_error(&target[split..], &want_target[split..], 1e-6);
    assert!(e_ct <= 1e-4, "{case}: consistency targets differ by {e_ct}");

    // The gradient of every parameter.
    let backward = total.backward();
    let grads = AdamW::gradients(&online, &backward);
    let ours: BTreeMap<String, HostTensor> = grads
        .iter()
        .map(|(k, g)| {
            let data = g
                .clone()
                .into_data()
                .convert::<f32>()
                .try_to_vec::<f32>()
                .unwrap();
            (k.clone(), HostTensor::new(vec![data.len()], data))
        })
        .collect();
    let want_grads = mapped_group(&expected, "grad", &config, &dir);
    let flat = |m: &BTreeMap<String, HostTensor>| -> BTreeMap<String, HostTensor> {
        m.iter()
            .map(|(k, v)| {
                (
                    k.clone(),
                    HostTensor::new(vec![v.data.len()], v.data.clone()),
                )
            })
            .collect()
    };
    compare_params(
        &format!("{case}: gradients"),
        &ours,
        &flat(&want_grads),
        // The floor: a gradient that is ~0 everywhere (the image case's cross-attention query
        // weights, ~1e-10 on both sides) is compared in absolute terms, at 1e-9.
        |g, w| relative_error(g, w, 1e-5),
        1e-4,
    );

    // One AdamW step of the workspace's optimiser on the reference's gradients.
    let t = &config.train;
    assert_eq!(t.weight_decay_scope, WeightDecayScope::All);
    let mut opt = AdamW::new(AdamWConfig {
        betas: t.betas,
        eps: t.eps,
        weight_decay: t.weight_decay,
        decay_all: true,
    });
    // AdamW and the EMA are elementwise: where the reference stored only samples of a
    // gradient, the other elements take ours and only the sampled ones are compared.
    let their_grads: BTreeMap<String, Tensor<1>> = flat(&want_grads)
        .into_iter()
        .map(|(k, v)| {
            let mut data = ours[&k].data.clone();
            if v.data.len() == data.len() {
                data = v.data;
            } else {
                for (j, i) in sample_indices(data.len()).enumerate() {
                    data[i] = v.data[j];
                }
            }
            let n = data.len();
            (k, Tensor::from_data(TensorData::new(data, [n]), &plain))
        })
        .collect();
    let (stepped, _) = opt.apply(online, &their_grads, t.lr, None);
    compare_params(
        &format!("{case}: AdamW step"),
        &collect(&stepped),
        &mapped_group(&expected, "adamw", &config, &dir),
        max_abs_diff,
        1e-6,
    );

    // One EMA update of the teacher towards the stepped weights.
    let schedule = EmaSchedule {
        inv_gamma: t.ema_inv_gamma,
        power: t.ema_power,
        max_decay: t.ema_max_decay,
    };
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
    let k = info["ema"]["optimization_step"].as_u64().unwrap() as usize;
    let decay = schedule.decay(k);
    let their_decay = info["ema"]["decay"].as_f64().unwrap();
    assert!(
        (decay - their_decay).abs() < 1e-12,
        "EMA decay {decay} vs {their_decay}"
    );
    let updated = ema::update(teacher, &stepped.valid(), decay);
    compare_params(
        &format!("{case}: EMA update"),
        &collect(&updated),
        &mapped_group(&expected, "ema", &config, &dir),
        max_abs_diff,
        1e-6,
    );
}

/// Issue 31: the paper's MetaWorld settings (xyz cloud, relative dt, beta / discrete times,
/// 75 / 25 split) at a small width.
#[test]
fn xyz_training_step_matches_reference() {
    check_training_step("xyz");
}

/// The same with language conditioning: the frozen T5's token embeddings go through DiT-X's
/// language adaptor into the context, for the online network and the teacher.
#[test]
fn language_training_step_matches_reference() {
    check_training_step("lang");
}

/// The image policy: ResNet-18 (GroupNorm) on one camera, `avg` tokens, and proprioception;
/// the ResNet's larger tensors are compared at the generator's samples.
#[test]
fn image_training_step_matches_reference() {
    check_training_step("image");
}
