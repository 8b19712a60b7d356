//! The `maniflow` binary end to end: data -> train -> predict, reference conversion, and the
//! errors users get for bad input (with nothing already written lost).

use std::path::Path;

use maniflow::weights::{read_safetensors, to_safetensors_bytes, HostTensor};

mod common;
use common::{convert_fixture, convert_fixture_with, fails, fixture, maniflow, ok, s};
use std::process::Command;

fn write_tensors(path: &Path, tensors: &[(&str, HostTensor)]) {
    let map = tensors
        .iter()
        .map(|(k, v)| (k.to_string(), v.clone()))
        .collect();
    std::fs::write(path, to_safetensors_bytes(&map, None)).unwrap();
}

/// The help says what each command does: quickstart's main job, every preset `train --config`
/// takes (from `maniflow::config::PRESETS`), and one command for demonstrations (`demos`; the
/// old `sim demos` is gone).
#[test]
fn help_describes_the_commands_and_lists_every_preset() {
    let top = ok(&["--help"]);
    assert!(
        top.contains("regression baseline") && !top.contains("tiny policy"),
        "{top}"
    );
    assert!(!top.contains("\n  sim "), "{top}");
    let train = ok(&["train", "--help"]);
    for (name, _) in maniflow::config::PRESETS {
        assert!(train.contains(name), "`{name}` missing from:\n{train}");
    }
    fails(&["sim", "demos", "--task", "push"]);
    let demos = ok(&["demos", "--help"]);
    assert!(demos.contains("sim:<task>"), "{demos}");
}

/// `--action-noise` is checked by flag, and refused where it cannot apply.
#[test]
fn demo_action_noise_is_checked() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("d.zarr");
    let base = [
        "demos",
        "--env",
        "sim:push",
        "--episodes",
        "2",
        "--out",
        s(&out),
    ];
    let err = fails(&[&base[..], &["--action-noise=-0.1"]].concat());
    assert!(err.contains("--action-noise"), "{err}");
    let err = fails(
        &[
            &base[..],
            &["--action-noise", "0.01", "--noise-correlation", "1"],
        ]
        .concat(),
    );
    assert!(err.contains("--noise-correlation"), "{err}");
    assert!(!out.exists());
    let err = fails(&[
        "demos",
        "--env",
        "metaworld:reach",
        "--episodes",
        "1",
        "--out",
        s(&out),
        "--action-noise",
        "0.01",
    ]);
    assert!(err.contains("built-in sim"), "{err}");
    ok(&[&base[..], &["--action-noise", "0.01"]].concat());
    assert!(out.join("data/action").exists());
}

#[test]
fn synth_train_predict_and_bad_inputs() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("demo.zarr");
    let run = dir.path().join("run");
    ok(&["data", "synth", "--out", s(&data), "--episodes", "6"]);
    let inspect = ok(&["data", "inspect", s(&data)]);
    assert!(
        inspect.contains("episodes: 6") && inspect.contains("data/point_cloud: shape [180, 48, 3]"),
        "{inspect}"
    );
    ok(&[
        "train",
        "--config",
        "tiny",
        "--set",
        "train.epochs=3",
        "--data",
        s(&data),
        "--out",
        s(&run),
    ]);
    assert!(run.join("metrics.jsonl").is_file() && run.join("loss.png").is_file());
    let latest = std::fs::read_to_string(run.join("checkpoints/LATEST")).unwrap();
    // Issue 32: a resume with nothing left to train says so (it claimed "trained N steps" with
    // a NaN loss), and leaves the run as it was.
    let metrics_before = std::fs::read(run.join("metrics.jsonl")).unwrap();
    let resumed = ok(&[
        "train",
        "--config",
        "tiny",
        "--set",
        "train.epochs=3",
        "--data",
        s(&data),
        "--out",
        s(&run),
        "--resume",
    ]);
    assert!(
        resumed.contains("nothing to train") && !resumed.contains("NaN"),
        "{resumed}"
    );
    assert_eq!(
        std::fs::read(run.join("metrics.jsonl")).unwrap(),
        metrics_before
    );

    // Predict: deterministic with --noise, shapes as documented.
    let obs = dir.path().join("obs.safetensors");
    let noise = dir.path().join("noise.safetensors");
    let pc: Vec<f32> = (0..2 * 2 * 48 * 3)
        .map(|i| ((i * 37) % 100) as f32 / 200.0 - 0.25)
        .collect();
    write_tensors(
        &obs,
        &[
            ("point_cloud", HostTensor::new(vec![2, 2, 48, 3], pc)),
            ("agent_pos", HostTensor::new(vec![2, 2, 3], vec![0.1; 12])),
        ],
    );
    write_tensors(
        &noise,
        &[(
            "noise",
            HostTensor::new(
                vec![2, 4, 2],
                (0..16).map(|i| i as f32 / 8.0 - 1.0).collect(),
            ),
        )],
    );
    let out1 = dir.path().join("a1.safetensors");
    let out2 = dir.path().join("a2.safetensors");
    for out in [&out1, &out2] {
        ok(&[
            "predict",
            "--checkpoint",
            s(&run),
            "--obs",
            s(&obs),
            "--noise",
            s(&noise),
            "--steps",
            "2",
            "--out",
            s(out),
        ]);
    }
    let (a1, _) = read_safetensors(&out1).unwrap();
    let (a2, _) = read_safetensors(&out2).unwrap();
    assert_eq!(a1, a2);
    assert_eq!(a1["action_pred"].shape, vec![2, 4, 2]);
    assert_eq!(a1["action"].shape, vec![2, 3, 2]);

    // Bad inputs: each names what is wrong, and the run folder is untouched.
    let e = fails(&[
        "train",
        "--config",
        "tiny",
        "--set",
        "model.n_layers=2",
        "--data",
        s(&data),
        "--out",
        s(&run),
    ]);
    assert!(e.contains("n_layers"), "{e}");
    let e = fails(&[
        "train",
        "--config",
        "tiny",
        "--data",
        s(&data),
        "--out",
        s(&run),
    ]);
    assert!(e.contains("--resume"), "{e}");
    let e = fails(&[
        "train",
        "--config",
        "tiny",
        "--set",
        "policy.action_dim=5",
        "--data",
        s(&data),
        "--out",
        s(&dir.path().join("r2")),
    ]);
    assert!(
        e.contains("data/action") && e.contains("action_dim = 5"),
        "{e}"
    );
    let no_ends = dir.path().join("broken.zarr");
    ok(&["data", "synth", "--out", s(&no_ends), "--episodes", "2"]);
    std::fs::remove_dir_all(no_ends.join("meta/episode_ends")).unwrap();
    let e = fails(&["data", "inspect", s(&no_ends)]);
    assert!(e.contains("meta/episode_ends"), "{e}");
    let bad_obs = dir.path().join("bad_obs.safetensors");
    write_tensors(
        &bad_obs,
        &[
            (
                "point_cloud",
                HostTensor::new(vec![2, 2, 48, 6], vec![0.0; 2 * 2 * 48 * 6]),
            ),
            ("agent_pos", HostTensor::new(vec![2, 2, 3], vec![0.0; 12])),
        ],
    );
    let e = fails(&[
        "predict",
        "--checkpoint",
        s(&run),
        "--obs",
        s(&bad_obs),
        "--out",
        s(&dir.path().join("x.safetensors")),
    ]);
    assert!(
        e.contains("point_cloud") && e.contains("[2, 2, 48, 6]"),
        "{e}"
    );
    let e = fails(&[
        "predict",
        "--checkpoint",
        s(&run),
        "--obs",
        s(&noise),
        "--out",
        s(&dir.path().join("x.safetensors")),
    ]);
    assert!(e.contains("missing tensor `point_cloud`"), "{e}");
    // Issue 32: an output into a missing folder names the output and the folder (it named a
    // temporary file).
    let e = fails(&[
        "predict",
        "--checkpoint",
        s(&run),
        "--obs",
        s(&obs),
        "--out",
        s(&dir.path().join("nowhere/x.safetensors")),
    ]);
    assert!(
        e.contains("nowhere/x.safetensors") && e.contains("does not exist") && !e.contains(".tmp-"),
        "{e}"
    );
    // An instruction for a policy that reads none is refused, not ignored.
    let e = fails(&[
        "predict",
        "--checkpoint",
        s(&run),
        "--obs",
        s(&obs),
        "--prompt",
        "push left",
        "--out",
        s(&dir.path().join("x.safetensors")),
    ]);
    assert!(
        e.contains("--prompt") && e.contains("no language feature"),
        "{e}"
    );
    // A truncated weights file in a copy of the checkpoint.
    let copy = dir.path().join("ckpt_copy");
    std::fs::create_dir(&copy).unwrap();
    for f in std::fs::read_dir(run.join("checkpoints").join(latest.trim())).unwrap() {
        let f = f.unwrap().path();
        std::fs::copy(&f, copy.join(f.file_name().unwrap())).unwrap();
    }
    let ema = std::fs::read(copy.join("ema.safetensors")).unwrap();
    std::fs::write(copy.join("ema.safetensors"), &ema[..ema.len() / 2]).unwrap();
    let e = fails(&[
        "predict",
        "--checkpoint",
        s(&copy),
        "--obs",
        s(&obs),
        "--out",
        s(&dir.path().join("x.safetensors")),
    ]);
    assert!(e.contains("ema.safetensors"), "{e}");
    assert!(!dir.path().join("x.safetensors").exists());
    assert_eq!(
        std::fs::read_to_string(run.join("checkpoints/LATEST")).unwrap(),
        latest
    );
    let e = fails(&[
        "train",
        "--config",
        "no_such_preset",
        "--data",
        s(&data),
        "--out",
        s(&dir.path().join("r3")),
    ]);
    assert!(e.contains("presets"), "{e}");
}

#[test]
fn converted_reference_predicts_like_pytorch() {
    let dir = tempfile::tempdir().unwrap();
    for case in ["xyz", "rgb", "dp3", "lang"] {
        let fx = match case {
            // The authors' DP3 (U-Net + pooled PointNet + DDIM), issue 9.
            "dp3" => fixture("../parity_dp3/film"),
            _ => fixture(case),
        };
        let ckpt = dir.path().join(format!("ref_{case}"));
        // The language case: the authors' T5 path with the tiny T5 fixture, one instruction
        // per batch row.
        let t5 =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../maniflow-text/tests/fixtures/t5_gated");
        let mut prompts: Vec<String> = Vec::new();
        if case == "lang" {
            // The encoder's weights come from the state_dict (the authors re-initialise their
            // T5's linear layers), its config and tokenizer from the folder it was loaded from.
            convert_fixture_with(&fx, &ckpt, &["--text-encoder", s(&t5)]);
            assert!(ckpt.join("text_encoder/model.safetensors").is_file());
            let meta: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(fx.join("config.json")).unwrap())
                    .unwrap();
            for text in meta["instructions"].as_array().unwrap() {
                prompts.extend(["--prompt".to_string(), text.as_str().unwrap().to_string()]);
            }
            assert_eq!(prompts.len(), 6);
        } else {
            convert_fixture(&fx, &ckpt);
        }
        let (expected, _) = read_safetensors(&fx.join("expected.safetensors")).unwrap();
        let (obs, noise) = (fx.join("obs.safetensors"), fx.join("noise.safetensors"));
        for steps in ["1", "10"] {
            let out = dir.path().join(format!("{case}_{steps}.safetensors"));
            let mut args: Vec<&str> = vec![
                "predict",
                "--checkpoint",
                s(&ckpt),
                "--obs",
                s(&obs),
                "--noise",
                s(&noise),
                "--steps",
                steps,
                "--out",
                s(&out),
            ];
            args.extend(prompts.iter().map(String::as_str));
            ok(&args);
            let (got, _) = read_safetensors(&out).unwrap();
            for key in ["action_pred", "action"] {
                let want = &expected[&format!("{key}_steps{steps}")];
                let err = got[key]
                    .data
                    .iter()
                    .zip(&want.data)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0f32, f32::max);
                assert!(err < 1e-4, "{case} {key} steps {steps}: {err}");
            }
        }
    }
    // A language checkpoint carries its own (re-initialised) text encoder: converting it
    // without naming the folder it was loaded from is refused, and nothing is written.
    let fx = fixture("lang");
    let e = fails(&[
        "convert-reference",
        "--state-dict",
        s(&fx.join("state_dict.safetensors")),
        "--config",
        s(&fx.join("config.toml")),
        "--out",
        s(&dir.path().join("bad_lang")),
    ]);
    assert!(
        e.contains("--text-encoder") && e.contains("model.language_encoder"),
        "{e}"
    );
    assert!(!dir.path().join("bad_lang").exists());
    // A config that does not match the weights is refused with the tensor named.
    let fx = fixture("xyz");
    let e = fails(&[
        "convert-reference",
        "--state-dict",
        s(&fx.join("state_dict.safetensors")),
        "--config",
        s(&fx.join("config.toml")),
        "--set",
        "model.n_emb=32",
        "--set",
        "model.n_head=4",
        "--out",
        s(&dir.path().join("bad")),
    ]);
    assert!(e.contains("shape"), "{e}");
    assert!(!dir.path().join("bad").exists());
}

#[test]
fn sim_demos_train_eval_smoke() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("push.zarr");
    let run = dir.path().join("run");
    ok(&[
        "demos",
        "--env",
        "sim:push",
        "--episodes",
        "12",
        "--out",
        s(&data),
    ]);
    // The demonstrations are a DP3-layout replay buffer that `train` reads unchanged.
    let inspect = ok(&["data", "inspect", s(&data)]);
    assert!(
        inspect.contains("episodes: 12")
            && inspect.contains("256, 3]")
            && inspect.contains("data/state"),
        "{inspect}"
    );
    ok(&[
        "train",
        "--config",
        "sim",
        "--set",
        "train.epochs=4",
        "--set",
        "train.eval_every=2",
        "--set",
        "train.eval_env=\"sim:push,sim:avoid\"",
        "--set",
        "train.eval_episodes=3",
        "--set",
        "train.eval_steps=[1, 2]",
        "--seeds",
        "0,1",
        "--data",
        s(&data),
        "--out",
        s(&run),
    ]);
    // The protocol: per seed, every evaluation is logged with its step count; the summary over
    // seeds is the mean / population std of each seed's top-5 mean (here: of its 2 evaluations).
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("summary.json")).unwrap()).unwrap();
    for (j, steps) in [1u64, 2].into_iter().enumerate() {
        let mut top5 = Vec::new();
        for seed in 0..2 {
            let metrics =
                std::fs::read_to_string(run.join(format!("seed_{seed}/metrics.jsonl"))).unwrap();
            let rates: Vec<f64> = metrics
                .lines()
                .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
                .filter(|v| v["eval_steps"].as_u64() == Some(steps))
                .map(|v| v["success_rate"].as_f64().unwrap())
                .collect();
            assert_eq!(rates.len(), 2, "evaluations after epochs 2 and 4");
            // Two environments: each evaluation is the mean of their reports.
            for (k, rate) in rates.iter().enumerate() {
                let n = 2 * k + j + 1;
                let mut mean = 0.0;
                for env in ["push", "avoid"] {
                    let path = run.join(format!(
                        "seed_{seed}/evals/eval_{n:03}_steps{steps}_{env}.json"
                    ));
                    let r: serde_json::Value =
                        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
                    assert_eq!(r["env"], format!("sim:{env}"));
                    mean += r["success_rate"].as_f64().unwrap() / 2.0;
                }
                assert!((mean - rate).abs() < 1e-12, "{mean} vs {rate}");
            }
            let mean = rates.iter().sum::<f64>() / 2.0;
            let per_run: serde_json::Value = serde_json::from_str(
                &std::fs::read_to_string(run.join(format!("seed_{seed}/eval_summary.json")))
                    .unwrap(),
            )
            .unwrap();
            assert!((per_run[j]["top5_mean"].as_f64().unwrap() - mean).abs() < 1e-12);
            assert_eq!(per_run[j]["final_rate"].as_f64().unwrap(), rates[1]);
            top5.push(mean);
        }
        let row = &summary["summary"][j];
        assert_eq!(row["inference_steps"].as_u64(), Some(steps));
        let mean = (top5[0] + top5[1]) / 2.0;
        let std = ((top5[0] - mean).powi(2) + (top5[1] - mean).powi(2)).sqrt() / 2f64.sqrt();
        assert!((row["top5_mean"]["mean"].as_f64().unwrap() - mean).abs() < 1e-12);
        assert!((row["top5_mean"]["std"].as_f64().unwrap() - std).abs() < 1e-12);
    }
    let run = run.join("seed_0");
    assert!(run.join("loss.png").is_file());
    let report = dir.path().join("report.json");
    ok(&[
        "eval",
        "--checkpoint",
        s(&run),
        "--env",
        "sim:push",
        "--episodes",
        "3",
        "--steps",
        "1",
        "--out",
        s(&report),
    ]);
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(r["episodes"], 3);
    assert_eq!(r["env"], "sim:push");
    assert!(r["success_ci95"][0].as_f64().unwrap() <= r["success_rate"].as_f64().unwrap());
    assert!(r["latency_ms"]["median"].as_f64().unwrap() > 0.0);
    assert_eq!(r["per_episode"].as_array().unwrap().len(), 3);
    assert_eq!(r["execution"]["mode"], "sync");
    assert!(r["smoothness"]["mean_jump"].as_f64().unwrap() >= 0.0);
    // Issue 28: async execution with no delay is the synchronous schedule; a delay in sync
    // execution makes the world wait (time to success grows, the episodes do not change); a
    // delay the policy's chunks cannot cover, an unknown mode and both delay flags are refused.
    let eval_with = |extra: &[&str], out: &std::path::Path| {
        let mut args = vec![
            "eval",
            "--checkpoint",
            s(&run),
            "--env",
            "sim:push",
            "--episodes",
            "3",
            "--steps",
            "1",
            "--out",
            s(out),
        ];
        args.extend_from_slice(extra);
        args.into_iter().map(String::from).collect::<Vec<_>>()
    };
    let read = |p: &std::path::Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
    };
    let same = dir.path().join("async0.json");
    let args = eval_with(&["--execution", "async", "--delay", "0"], &same);
    ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(read(&same)["per_episode"], r["per_episode"]);
    let waiting = dir.path().join("sync2.json");
    let args = eval_with(&["--delay-ms", "150"], &waiting);
    ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let w = read(&waiting);
    // 150 ms at the simulator's 10 Hz: 2 control steps per call.
    assert_eq!(w["execution"]["delay"], 2);
    for (a, b) in w["per_episode"]
        .as_array()
        .unwrap()
        .iter()
        .zip(r["per_episode"].as_array().unwrap())
    {
        assert_eq!((&a["length"], &a["success"]), (&b["length"], &b["success"]));
        assert!(a["waited_steps"].as_u64().unwrap() >= 2);
    }
    for (extra, expect) in [
        (
            vec!["--execution", "async", "--delay", "1"],
            "policy.horizon",
        ),
        (vec!["--execution", "rtc"], "--execution"),
        (vec!["--delay", "1", "--delay-ms", "5"], "--delay-ms"),
    ] {
        let args = eval_with(&extra, &report);
        let e = fails(&args.iter().map(String::as_str).collect::<Vec<_>>());
        assert!(e.contains(expect), "{extra:?}: {e}");
    }
    // Several tasks in one evaluation: one report, each task's success and latency, the mean;
    // an unknown task fails before anything runs, a repeated one is refused.
    let multi = dir.path().join("tasks.json");
    let out = ok(&[
        "eval",
        "--checkpoint",
        s(&run),
        "--env",
        "sim:push",
        "--env",
        "sim:avoid",
        "--episodes",
        "2",
        "--steps",
        "1",
        "--out",
        s(&multi),
    ]);
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&multi).unwrap()).unwrap();
    let rates: Vec<f64> = (0..2)
        .map(|i| m["summary"][i]["success_rate"].as_f64().unwrap())
        .collect();
    assert_eq!(m["summary"][0]["env"], "sim:push");
    assert_eq!(m["summary"][1]["env"], "sim:avoid");
    assert_eq!(m["tasks"][1]["per_episode"].as_array().unwrap().len(), 2);
    assert!(m["summary"][1]["latency_ms"]["median"].as_f64().unwrap() > 0.0);
    assert!((m["mean_success_rate"].as_f64().unwrap() - (rates[0] + rates[1]) / 2.0).abs() < 1e-12);
    assert!(out.contains("2 tasks: mean success"), "{out}");
    // The bar chart beside the report: a PNG of the chart's fixed height (350 pixels).
    let png = std::fs::read(multi.with_extension("png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    assert_eq!(u32::from_be_bytes(png[20..24].try_into().unwrap()), 350);
    // `maniflow plot bars` draws a chart from JSON and names a bad field.
    let chart = dir.path().join("chart.json");
    std::fs::write(
        &chart,
        r#"{"percent": true, "bars": [{"group": "push", "value": 0.5, "lo": 0.3, "hi": 0.7}]}"#,
    )
    .unwrap();
    let chart_png = dir.path().join("chart.png");
    ok(&["plot", "bars", "--input", s(&chart), "--out", s(&chart_png)]);
    assert_eq!(&std::fs::read(&chart_png).unwrap()[..4], b"\x89PNG");
    std::fs::write(
        &chart,
        r#"{"percent": true, "bars": [{"group": "push", "value": 0.5, "lo": 0.6}]}"#,
    )
    .unwrap();
    let e = fails(&["plot", "bars", "--input", s(&chart), "--out", s(&chart_png)]);
    assert!(e.contains("bars[0].lo") && e.contains("chart.json"), "{e}");
    for envs in [["sim:push", "sim:stack"], ["sim:push", "sim:push"]] {
        let e = fails(&[
            "eval",
            "--checkpoint",
            s(&run),
            "--env",
            envs[0],
            "--env",
            envs[1],
            "--out",
            s(&multi),
        ]);
        assert!(e.contains(envs[1].trim_start_matches("sim:")), "{e}");
    }
    // Flags out of range are named as flags (not as config keys to --set).
    for (args, flag) in [
        (
            vec![
                "eval",
                "--checkpoint",
                s(&run),
                "--env",
                "sim:push",
                "--episodes",
                "0",
                "--out",
                s(&report),
            ],
            "--episodes",
        ),
        (
            vec![
                "eval",
                "--checkpoint",
                s(&run),
                "--env",
                "sim:push",
                "--steps",
                "0",
                "--out",
                s(&report),
            ],
            "--steps",
        ),
        (
            vec!["serve", "--checkpoint", s(&run), "--steps", "0"],
            "--steps",
        ),
        (
            vec!["bench", "--configs", "tiny", "--train-iters", "0"],
            "--train-iters",
        ),
        (
            vec![
                "data",
                "synth",
                "--points",
                "1000000000000",
                "--out",
                s(&report),
            ],
            "--points",
        ),
    ] {
        let e = fails(&args);
        assert!(e.contains(flag) && !e.contains("--set"), "{args:?}: {e}");
    }

    // Bad input: unknown task (known ones listed), zero episodes, mismatched observation shapes.
    let e = fails(&[
        "demos",
        "--env",
        "sim:stack",
        "--episodes",
        "3",
        "--out",
        s(&dir.path().join("x.zarr")),
    ]);
    assert!(e.contains("push") && e.contains("avoid"), "{e}");
    let e = fails(&[
        "demos",
        "--env",
        "sim:push",
        "--episodes",
        "0",
        "--out",
        s(&dir.path().join("y.zarr")),
    ]);
    assert!(e.contains("at least 1"), "{e}");
    assert!(!dir.path().join("x.zarr").exists() && !dir.path().join("y.zarr").exists());
    let e = fails(&[
        "eval",
        "--checkpoint",
        s(&run),
        "--env",
        "sim:nope",
        "--episodes",
        "1",
        "--out",
        s(&report),
    ]);
    assert!(e.contains("push"), "{e}");
    let fx = fixture("xyz");
    let other = dir.path().join("ref");
    convert_fixture(&fx, &other);
    let e = fails(&[
        "eval",
        "--checkpoint",
        s(&other),
        "--env",
        "sim:push",
        "--episodes",
        "1",
        "--out",
        s(&dir.path().join("r2.json")),
    ]);
    assert!(e.contains("agent_pos") && e.contains("action_dim"), "{e}");
    assert!(!dir.path().join("r2.json").exists());
}

#[test]
fn a_bad_device_is_refused_with_the_command_line_before_anything_runs() {
    // Issue 10, CLI edges: `--device` is one typed argument of every command that takes it, so a
    // bad name is a usage error (exit code 2) naming the flag, before any file is read.
    for cmd in [
        vec![
            "predict",
            "--checkpoint",
            "nowhere",
            "--obs",
            "nowhere.safetensors",
            "--out",
            "x",
        ],
        vec![
            "eval",
            "--checkpoint",
            "nowhere",
            "--env",
            "sim:push",
            "--out",
            "x",
        ],
        vec!["serve", "--checkpoint", "nowhere"],
        vec![
            "train",
            "--config",
            "tiny",
            "--data",
            "nowhere.zarr",
            "--out",
            "x",
        ],
        vec!["bench", "--configs", "tiny"],
        vec!["quickstart", "--out", "x"],
    ] {
        let mut args = cmd.clone();
        args.extend(["--device", "tpu"]);
        let out = maniflow(&args);
        let text = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {text}");
        assert!(
            text.contains("--device") && text.contains("unknown device `tpu`"),
            "{args:?}: {text}"
        );
    }
    let text = fails(&["bench", "--configs", "tiny", "--device", "cuda:1"]);
    assert!(text.contains("--features cuda"), "{text}");
}

#[test]
fn text_encode_writes_tokens_and_sentence_and_names_a_missing_encoder() {
    let dir = tempfile::tempdir().unwrap();
    let encoder =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../maniflow-text/tests/fixtures/bert");
    let out = dir.path().join("emb.safetensors");
    ok(&[
        "text-encode",
        "--encoder",
        s(&encoder),
        "--text",
        "push the block to the left target",
        "--out",
        s(&out),
    ]);
    let (t, meta) = read_safetensors(&out).unwrap();
    let (expected, _) = read_safetensors(&encoder.join("expected.safetensors")).unwrap();
    assert_eq!(t["tokens"].shape, expected["tokens_0"].shape);
    assert_eq!(t["ids"].data, expected["ids_0"].data);
    assert_eq!(t["sentence"].shape, vec![32]);
    assert_eq!(meta["text"], "push the block to the left target");
    // An encoder name that is not installed: the missing files and the install command.
    let e = Command::new(env!("CARGO_BIN_EXE_maniflow"))
        .args([
            "text-encode",
            "--encoder",
            "no-such-encoder",
            "--text",
            "x",
            "--out",
            s(&out),
        ])
        .env("MANIFLOW_HOME", dir.path())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&e.stderr);
    assert!(!e.status.success());
    assert!(
        err.contains("no-such-encoder")
            && err.contains("config.json")
            && err.contains("text-encoder install"),
        "{err}"
    );
}

#[test]
fn train_takes_several_datasets_with_one_normaliser() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a.zarr"), dir.path().join("b.zarr"));
    ok(&[
        "data",
        "synth",
        "--out",
        s(&a),
        "--episodes",
        "3",
        "--seed",
        "1",
    ]);
    ok(&[
        "data",
        "synth",
        "--out",
        s(&b),
        "--episodes",
        "2",
        "--seed",
        "2",
        "--length",
        "20",
    ]);
    let run = dir.path().join("run");
    let out = ok(&[
        "train",
        "--config",
        "tiny",
        "--set",
        "train.epochs=1",
        "--set",
        "data.val_ratio=0.0",
        "--set",
        "data.sampling=\"balanced\"",
        "--data",
        s(&a),
        "--data",
        s(&b),
        "--out",
        s(&run),
    ]);
    // a: 3 episodes x 30 windows, b: 2 x 20; balanced repeats b's 40 windows up to a's 90
    // (proportional sampling would give 130).
    assert!(out.contains("180 training / 0 validation windows"), "{out}");
    let latest = std::fs::read_to_string(run.join("checkpoints/LATEST")).unwrap();
    let config = std::fs::read_to_string(
        run.join("checkpoints")
            .join(latest.trim())
            .join("config.toml"),
    )
    .unwrap();
    assert!(config.contains("sampling = \"balanced\""), "{config}");
    // A dataset list and a single path together name the key.
    let e = fails(&[
        "train",
        "--config",
        "tiny",
        "--set",
        "data.path=\"x.zarr\"",
        "--set",
        "data.paths=[\"y.zarr\"]",
        "--out",
        s(&run),
    ]);
    assert!(e.contains("data.paths"), "{e}");
    // A sampling mode that does not exist names the key.
    let e = fails(&[
        "train",
        "--config",
        "tiny",
        "--set",
        "data.sampling=\"uniform\"",
        "--data",
        s(&a),
        "--out",
        s(&dir.path().join("run2")),
    ]);
    assert!(e.contains("sampling"), "{e}");
}
