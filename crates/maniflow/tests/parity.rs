//! Parity against the authors' PyTorch policy: the fixtures under `tests/fixtures/parity/` were
//! generated once with their code (see `tests/fixtures/README.md`). On the same weights,
//! observations and noise, our `predict` must match their `action_pred` to 1e-4.

use std::path::{Path, PathBuf};

use burn::tensor::Device;
use maniflow::weights::read_safetensors;
use maniflow::{Config, Observation};

mod common;
use common::formula_state_dict;

fn fixture(case: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/parity")
        .join(case)
}

/// Runs `policy` at 1, 2 and 10 steps on the fixture's observation and noise and checks
/// `action_pred` and `action` against the reference to 1e-4; returns the worst difference.
fn compare_with_reference(
    case: &str,
    policy: &maniflow::Policy,
    obs: &Observation,
    noise: &maniflow::weights::HostTensor,
    expected: &std::collections::BTreeMap<String, maniflow::weights::HostTensor>,
) -> f32 {
    let device = Device::flex();
    let mut worst = 0f32;
    for steps in [1usize, 2, 10] {
        let pred = policy.predict(obs, Some(noise), steps, 0, &device).unwrap();
        for (name, got) in [("action_pred", &pred.action_pred), ("action", &pred.action)] {
            let want = &expected[&format!("{name}_steps{steps}")];
            assert_eq!(got.shape, want.shape, "{case} {name} steps {steps}");
            let err = got
                .data
                .iter()
                .zip(&want.data)
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            eprintln!("{case}: {name} steps={steps}: max |diff| = {err:.3e}");
            assert!(
                err < 1e-4,
                "{case} {name} steps {steps}: max abs diff {err}"
            );
            worst = worst.max(err);
        }
    }
    worst
}

fn check_case(case: &str) -> f32 {
    check_case_in(&fixture(""), case)
}

/// [`compare_with_reference`] on the fixture in `root/case` (state dict, observation, noise and
/// expected outputs of the reference).
fn check_case_in(root: &Path, case: &str) -> f32 {
    let dir = root.join(case);
    let device = Device::flex();
    let config = Config::load(dir.join("config.toml").to_str().unwrap(), &[]).unwrap();
    let (sd, _) = read_safetensors(&dir.join("state_dict.safetensors")).unwrap();
    let policy = maniflow::reference::policy_from_state_dict(&sd, &config, &dir, &device).unwrap();
    let (obs, _) = read_safetensors(&dir.join("obs.safetensors")).unwrap();
    let (noise, _) = read_safetensors(&dir.join("noise.safetensors")).unwrap();
    let (expected, _) = read_safetensors(&dir.join("expected.safetensors")).unwrap();
    let obs = Observation::from_features([
        ("point_cloud", obs["point_cloud"].clone()),
        ("agent_pos", obs["agent_pos"].clone()),
    ]);
    compare_with_reference(case, &policy, &obs, &noise["noise"], &expected)
}

#[test]
fn xyz_policy_matches_reference() {
    check_case("xyz");
}

#[test]
fn rgb_prenorm_qknorm_policy_matches_reference() {
    check_case("rgb");
}

/// Issue 7: the image policy (two cameras, ResNet-18 with GroupNorm per camera, `avg` tokens,
/// proprioception) matches the authors' `ManiFlowTransformerImagePolicy` with their
/// `TimmObsEncoder` to 1e-4 at 1, 2 and 10 steps.
#[test]
fn image_policy_matches_reference() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/parity_image/avg");
    let device = Device::flex();
    let config = Config::load(dir.join("config.toml").to_str().unwrap(), &[]).unwrap();
    let sd = formula_state_dict(&dir, "");
    let policy = maniflow::reference::policy_from_state_dict(&sd, &config, &dir, &device).unwrap();
    let (obs, _) = read_safetensors(&dir.join("obs.safetensors")).unwrap();
    let (noise, _) = read_safetensors(&dir.join("noise.safetensors")).unwrap();
    let (expected, _) = read_safetensors(&dir.join("expected.safetensors")).unwrap();
    let obs = Observation::from_features(obs);
    compare_with_reference("image", &policy, &obs, &noise["noise"], &expected);
}

/// Issue 9: the authors' DP3 policy (max-pooled PointNet encoder, ConditionalUnet1D with FiLM,
/// DDIM with `prediction_type = "sample"`) matches to 1e-4 at 1, 2 and 10 DDIM steps.
#[test]
fn dp3_policy_matches_reference() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/parity_dp3");
    check_case_in(&dir, "film");
}
