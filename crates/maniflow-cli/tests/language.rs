//! Language-conditioned policies end to end through the `maniflow` binary: demonstrations that
//! carry their instructions, training with a text encoder, evaluation on `sim:target` (where
//! only the instruction says which pad to reach), `predict --prompt`, and the errors for a
//! missing instruction, a dataset without instructions and a missing encoder.
//!
//! The encoder is the tiny random BERT of maniflow-text's parity fixtures (32 wide): random
//! weights, but different words give different token embeddings, which is all the policy needs.

use std::path::{Path, PathBuf};

use maniflow::data::ReplayBuffer;
use maniflow::weights::{read_safetensors, to_safetensors_bytes, HostTensor};

mod common;
use common::{fails, maniflow, ok, s};

fn encoder_fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../maniflow-text/tests/fixtures/bert")
}

/// `--set` overrides pointing the `sim_language` config at the fixture encoder.
fn fixture_encoder_sets() -> Vec<String> {
    vec![
        "--set".into(),
        format!(
            "features.instruction.encoder=\"{}\"",
            encoder_fixture().display()
        ),
        "--set".into(),
        "features.instruction.shape=[8, 32]".into(),
    ]
}

/// Trains `config` on `data` into `out` with the test's short schedule (30 epochs of 14 steps).
fn train_command(config: &str, data: &Path, out: &Path, extra: &[String]) -> Vec<String> {
    let mut args: Vec<String> = [
        "train",
        "--config",
        config,
        "--data",
        s(data),
        "--out",
        s(out),
        "--set",
        "train.epochs=30",
        "--set",
        "train.lr=1e-3",
    ]
    .iter()
    .map(|a| a.to_string())
    .collect();
    args.extend(extra.iter().cloned());
    args
}

/// Successes of `run` on 20 `sim:target` episodes at 10 steps.
fn successes(run: &Path, report: &Path) -> u64 {
    ok(&[
        "eval",
        "--checkpoint",
        s(run),
        "--env",
        "sim:target",
        "--episodes",
        "20",
        "--steps",
        "10",
        "--out",
        s(report),
    ]);
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(report).unwrap()).unwrap();
    r["successes"].as_u64().unwrap()
}

#[test]
fn the_instruction_decides_the_target_only_for_a_language_policy() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("target.zarr");
    ok(&[
        "demos",
        "--env",
        "sim:target",
        "--episodes",
        "100",
        "--out",
        s(&data),
    ]);
    // Every episode's instruction is in the dataset's root attributes.
    let attrs: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data.join(".zattrs")).unwrap()).unwrap();
    let instructions = attrs["episode_instructions"].as_array().unwrap();
    assert_eq!(instructions.len(), 100);
    for side in ["reach the left target", "reach the right target"] {
        assert!(instructions.iter().filter(|i| *i == side).count() >= 30);
    }

    let inspect = ok(&["data", "inspect", s(&data)]);
    assert!(
        inspect.contains("instructions: 2 distinct")
            && inspect.contains("\"reach the left target\""),
        "{inspect}"
    );

    // Both policies train at once (each keeps about one core busy).
    let (lang, plain) = (dir.path().join("lang"), dir.path().join("plain"));
    let jobs = [
        train_command("sim_language", &data, &lang, &fixture_encoder_sets()),
        train_command("sim", &data, &plain, &[]),
    ]
    .map(|args| {
        std::thread::spawn(move || maniflow(&args.iter().map(String::as_str).collect::<Vec<_>>()))
    });
    for job in jobs {
        let out = job.join().unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let with_language = successes(&lang, &dir.path().join("lang.json"));
    let without = successes(&plain, &dir.path().join("plain.json"));
    // The instruction is the only cue: a policy without it reaches the named pad about half
    // the time (the expected 10 of 20, at most 14 with a 2% chance of more), one with it almost
    // always (measured 20 of 20 at 10 steps, also 20 of 20 with 60 epochs).
    assert!(with_language >= 17, "language policy: {with_language}/20");
    assert!(without <= 14, "policy without language: {without}/20");

    // predict: the prompt changes the action for the same observation; leaving it out is an
    // error that names the feature and the prompt.
    // The first frame of the first demonstration, as a two-step history.
    let obs = dir.path().join("obs.safetensors");
    let buf = ReplayBuffer::open(&data, &["point_cloud", "state"]).unwrap();
    let frame = |key: &str| buf.get(key).unwrap().frame(0).to_vec();
    let (cloud, pos) = (frame("point_cloud"), frame("state"));
    let map = [
        (
            "point_cloud".to_string(),
            HostTensor::new(
                vec![1, 2, cloud.len() / 3, 3],
                [&cloud[..], &cloud[..]].concat(),
            ),
        ),
        (
            "agent_pos".to_string(),
            HostTensor::new(vec![1, 2, 2], [&pos[..], &pos[..]].concat()),
        ),
    ]
    .into_iter()
    .collect();
    std::fs::write(&obs, to_safetensors_bytes(&map, None)).unwrap();
    let mut first_x = Vec::new();
    for (prompt, out) in [
        ("reach the left target", "l"),
        ("reach the right target", "r"),
    ] {
        let out = dir.path().join(format!("{out}.safetensors"));
        ok(&[
            "predict",
            "--checkpoint",
            s(&lang),
            "--obs",
            s(&obs),
            "--prompt",
            prompt,
            "--out",
            s(&out),
        ]);
        let (t, _) = read_safetensors(&out).unwrap();
        first_x.push(t["action"].data[0]);
    }
    assert!(
        first_x[0] < first_x[1],
        "left must move left of right: {first_x:?}"
    );
    let e = fails(&[
        "predict",
        "--checkpoint",
        s(&lang),
        "--obs",
        s(&obs),
        "--out",
        s(&dir.path().join("none.safetensors")),
    ]);
    assert!(e.contains("instruction") && e.contains("prompt"), "{e}");

    // A dataset without instructions cannot train a language policy: the error names the
    // dataset and what it lacks.
    let push = dir.path().join("push.zarr");
    ok(&[
        "demos",
        "--env",
        "sim:push",
        "--episodes",
        "2",
        "--out",
        s(&push),
    ]);
    let mut args = train_command(
        "sim_language",
        &push,
        &dir.path().join("bad"),
        &fixture_encoder_sets(),
    );
    args.extend(["--set".into(), "train.epochs=1".into()]);
    let e = fails(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(e.contains("push.zarr") && e.contains("instruction"), "{e}");
    // An encoder folder with a file missing is named.
    let broken = dir.path().join("encoder");
    std::fs::create_dir(&broken).unwrap();
    for f in ["config.json", "model.safetensors"] {
        std::fs::copy(encoder_fixture().join(f), broken.join(f)).unwrap();
    }
    let e = fails(&[
        "train",
        "--config",
        "sim_language",
        "--data",
        s(&data),
        "--out",
        s(&dir.path().join("bad2")),
        "--set",
        &format!("features.instruction.encoder=\"{}\"", broken.display()),
        "--set",
        "features.instruction.shape=[8, 32]",
    ]);
    assert!(e.contains("tokenizer.json"), "{e}");
}
