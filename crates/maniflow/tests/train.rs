//! Whole-path tests: train the tiny config on a generated dataset, checkpoint, load, act,
//! resume.

use std::path::Path;

use burn::tensor::Device;
use maniflow::data::loader::synthetic_buffer;
use maniflow::data::ReplayBuffer;
use maniflow::train::{checkpoint, train, TrainEvent};
use maniflow::weights::HostTensor;
use maniflow::{Config, Observation};

mod common;
use common::*;

#[test]
fn tiny_policy_learns_saves_loads_and_acts() {
    let _guard = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path());
    let out = dir.path().join("run");
    let cfg = Config::load("tiny", &["train.epochs=40".into()]).unwrap();
    let mut steps = 0;
    let summary = train(&cfg, &mut options(&data, &out, false), &mut |e| {
        if let TrainEvent::Step(_) = e {
            steps += 1
        }
    })
    .unwrap();
    assert_eq!(steps, summary.final_step);
    let l = losses(&out);
    let first: f64 = l[..5].iter().map(|x| x.1).sum::<f64>() / 5.0;
    let last: f64 = l[l.len() - 5..].iter().map(|x| x.1).sum::<f64>() / 5.0;
    eprintln!(
        "steps {} loss {first:.4} -> {last:.4}, val {:?}",
        summary.final_step, summary.best_val_loss
    );
    // Flow matching on normalised actions starts near E|x1 - x0|^2 ~ 2; the tiny policy must
    // learn well below it.
    assert!(first > 1.0, "initial loss {first}");
    assert!(last < 0.5, "final loss {last} (from {first})");
    assert!(out.join("loss.png").is_file());

    // Load the checkpoint and act; the same noise gives the same actions, and a second load
    // gives identical results.
    let ckpt = checkpoint::resolve(&out).unwrap();
    let device = Device::flex();
    let policy = checkpoint::load_policy(&ckpt, &device).unwrap();
    let buf = ReplayBuffer::open(&data, &[]).unwrap();
    let pc = buf.get("point_cloud").unwrap();
    let st = buf.get("state").unwrap();
    let frames = [1usize, 2];
    let obs = Observation::from_features([
        (
            "point_cloud",
            HostTensor::new(
                vec![1, 2, 48, 3],
                frames.iter().flat_map(|&f| pc.frame(f).to_vec()).collect(),
            ),
        ),
        (
            "agent_pos",
            HostTensor::new(
                vec![1, 2, 3],
                frames.iter().flat_map(|&f| st.frame(f).to_vec()).collect(),
            ),
        ),
    ]);
    let noise = HostTensor::new(
        vec![1, 4, 2],
        vec![0.3, -0.2, 0.1, 0.0, -0.5, 0.4, 0.2, -0.1],
    );
    let a = policy.predict(&obs, Some(&noise), 1, 0, &device).unwrap();
    let again = checkpoint::load_policy(&out, &device)
        .unwrap()
        .predict(&obs, Some(&noise), 1, 0, &device)
        .unwrap();
    assert_eq!(a, again);
    assert_eq!(a.action.shape, vec![1, 3, 2]);
    // The CPU inference engine (the default) computes what Burn's ops compute; its bfloat16
    // weights stay within a percent of the action range. At 1 and at 10 steps.
    use maniflow::policy::InferencePath;
    for steps in [1, 10] {
        let act = |path| {
            policy
                .clone()
                .with_inference(path)
                .unwrap()
                .predict(&obs, Some(&noise), steps, 0, &device)
                .unwrap()
                .action_pred
                .data
        };
        let (engine, burn, bf16) = (
            act(InferencePath::Engine),
            act(InferencePath::Burn),
            act(InferencePath::EngineBf16),
        );
        let max_diff = |a: &[f32], b: &[f32]| {
            a.iter()
                .zip(b)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max)
        };
        let range = burn.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-3);
        assert!(
            max_diff(&engine, &burn) < 1e-4 * range.max(1.0),
            "{steps} steps: engine {engine:?} vs burn {burn:?}"
        );
        assert!(
            max_diff(&bf16, &burn) < 1e-2 * range,
            "{steps} steps: bf16 {bf16:?} vs burn {burn:?}"
        );
    }
    // An acting policy's engine takes DiT-X out of the network (the weights are held once):
    // the same actions as the engine built beside Burn's copy, and no way back to Burn's ops.
    let acting = policy
        .clone()
        .with_inference(InferencePath::Engine)
        .unwrap();
    assert!(!acting.net().has_trunk() && policy.net().has_trunk());
    assert_eq!(
        acting.predict(&obs, Some(&noise), 2, 0, &device).unwrap(),
        policy.predict(&obs, Some(&noise), 2, 0, &device).unwrap()
    );
    let acting = acting.with_inference(InferencePath::Engine).unwrap();
    let e = acting.with_inference(InferencePath::Burn).unwrap_err();
    assert!(e.to_string().contains("inference"), "{e}");
    // Issue 10, class 5: NaN noise, NaN weights or a degenerate normaliser never yield an action.
    let mut nan_noise = noise.clone();
    nan_noise.data[3] = f32::NAN;
    let e = policy
        .predict(&obs, Some(&nan_noise), 1, 0, &device)
        .unwrap_err();
    assert!(e.to_string().contains("noise"), "{e}");
    let mut w = maniflow::weights::collect(policy.net());
    for t in w.values_mut() {
        t.data.iter_mut().for_each(|x| *x = f32::NAN);
    }
    let net =
        maniflow::weights::load_into(policy.clone().into_net(), &w, Path::new("nan")).unwrap();
    let broken = maniflow::Policy::new(policy.config.clone(), policy.normalizer.clone(), net);
    let e = broken
        .predict(&obs, Some(&noise), 1, 0, &device)
        .unwrap_err();
    assert!(e.to_string().contains("non-finite `action`"), "{e}");
    let norm_path = ckpt.join("normalizer.json");
    let good = std::fs::read_to_string(&norm_path).unwrap();
    let mut n: serde_json::Value = serde_json::from_str(&good).unwrap();
    n["keys"]["action"]["scale"][0] = serde_json::json!(0.0);
    std::fs::write(&norm_path, n.to_string()).unwrap();
    let e = checkpoint::load(&ckpt).unwrap_err().to_string();
    assert!(
        e.contains("action.scale[0]") && e.contains("normalizer.json"),
        "{e}"
    );
    n["keys"]["action"]["scale"] = serde_json::json!([1.0, 1.0, 1.0]);
    std::fs::write(&norm_path, n.to_string()).unwrap();
    let e = checkpoint::load(&ckpt).unwrap_err().to_string();
    assert!(e.contains("3 channels"), "{e}");
    std::fs::write(&norm_path, good).unwrap();
    // Across many observations, the executed action must be much closer to the demonstrated one
    // than the best constant guess (the mean action) is.
    let actions = buf.get("action").unwrap();
    let mean: Vec<f32> = (0..2)
        .map(|c| {
            actions.data.iter().skip(c).step_by(2).sum::<f32>() / (actions.data.len() / 2) as f32
        })
        .collect();
    let (mut err_policy, mut err_mean) = (0f32, 0f32);
    for ep in 0..12 {
        for t in [1usize, 3, 5] {
            let f = ep * 30 + t;
            let obs = Observation::from_features([
                (
                    "point_cloud",
                    HostTensor::new(
                        vec![1, 2, 48, 3],
                        [f - 1, f]
                            .iter()
                            .flat_map(|&f| pc.frame(f).to_vec())
                            .collect(),
                    ),
                ),
                (
                    "agent_pos",
                    HostTensor::new(
                        vec![1, 2, 3],
                        [f - 1, f]
                            .iter()
                            .flat_map(|&f| st.frame(f).to_vec())
                            .collect(),
                    ),
                ),
            ]);
            let pred = policy.predict(&obs, None, 2, f as u64, &device).unwrap();
            let demo = actions.frame(f);
            err_policy += pred.action.data[..2]
                .iter()
                .zip(demo)
                .map(|(a, b)| (a - b).abs())
                .sum::<f32>();
            err_mean += mean
                .iter()
                .zip(demo)
                .map(|(a, b)| (a - b).abs())
                .sum::<f32>();
        }
    }
    eprintln!("mean abs action error: policy {err_policy:.4}, constant mean {err_mean:.4}");
    assert!(
        err_policy < 0.5 * err_mean,
        "policy error {err_policy} vs constant {err_mean}"
    );
}

/// Resume is exact with one shard and with data-parallel shards (whose dropout masks come from
/// per-shard streams, not Burn's global generator).
#[test]
fn resume_continues_exactly() {
    let _guard = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path());
    for shards in [1, 2] {
        let sets = |extra: &[String]| {
            let mut v = vec![
                "train.epochs=4".to_string(),
                "train.checkpoint_every=1".to_string(),
                format!("train.shards={shards}"),
            ];
            v.extend_from_slice(extra);
            Config::load("tiny", &v).unwrap()
        };
        let cfg = sets(&[]);
        let full = dir.path().join(format!("full{shards}"));
        train(&cfg, &mut options(&data, &full, false), &mut |_| {}).unwrap();
        let reference = losses(&full);

        let part = dir.path().join(format!("part{shards}"));
        let stop_at = reference.len() / 2 + 1; // mid-epoch
        let cfg_stop = sets(&[format!("train.max_steps={stop_at}")]);
        train(&cfg_stop, &mut options(&data, &part, false), &mut |_| {}).unwrap();
        // Without --resume an existing run is refused and left alone.
        assert!(train(&cfg, &mut options(&data, &part, false), &mut |_| {}).is_err());
        train(&cfg, &mut options(&data, &part, true), &mut |_| {}).unwrap();
        let resumed = losses(&part);
        assert_eq!(resumed.len(), reference.len());
        for ((s1, a), (s2, b)) in reference.iter().zip(&resumed) {
            assert_eq!(s1, s2);
            assert!(
                (a - b).abs() <= 1e-6 * a.abs().max(1.0),
                "shards {shards}, step {s1}: {a} vs {b}"
            );
        }
    }
}

/// Issue 32: a kill during pruning left a half-deleted `step_N` folder under its final name,
/// never indexed nor removed. Deletions now rename first; a resume removes such a folder (left
/// by an earlier version) and what a killed deletion leaves under its temporary name.
#[test]
fn a_resume_removes_what_a_kill_during_pruning_left_behind() {
    let _guard = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path());
    let cfg = |epochs: usize| {
        Config::load(
            "tiny",
            &[
                format!("train.epochs={epochs}"),
                "train.checkpoint_every=1".into(),
                "train.keep_best=0".into(),
            ],
        )
        .unwrap()
    };
    let run = dir.path().join("run");
    train(&cfg(2), &mut options(&data, &run, false), &mut |_| {}).unwrap();
    let ckpts = run.join("checkpoints");
    // A folder whose deletion was killed after state.json went (an earlier version deleted in
    // place), and one killed under the temporary name.
    let half = ckpts.join(checkpoint::checkpoint_name(0));
    std::fs::create_dir(&half).unwrap();
    std::fs::write(half.join("config.toml"), "x").unwrap();
    let hidden = ckpts.join(format!(".{}.deleting", checkpoint::checkpoint_name(2)));
    std::fs::create_dir(&hidden).unwrap();
    std::fs::write(hidden.join("ema.safetensors"), "x").unwrap();
    let mut notes = Vec::new();
    train(&cfg(3), &mut options(&data, &run, true), &mut |e| {
        if let TrainEvent::Note(n) = e {
            notes.push(n)
        }
    })
    .unwrap();
    assert!(!half.exists() && !hidden.exists());
    assert!(
        notes
            .iter()
            .any(|n| n.contains("step_0000000") && n.contains("removed")),
        "{notes:?}"
    );
    let mut left: Vec<String> = std::fs::read_dir(&ckpts)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .collect();
    left.sort();
    let newest = checkpoint::complete_checkpoints(&ckpts).unwrap();
    assert_eq!(newest.len(), 1, "{left:?}");
    assert_eq!(
        left,
        vec![
            "LATEST".to_string(),
            "index.json".into(),
            newest[0].1.clone()
        ]
    );
}

/// Issue 10, defects 1 and 4: a crafted run folder cannot make resume delete or read outside
/// it, a checkpoint renamed into place but not yet published is published on resume (and
/// pruned normally afterwards), and a run killed before its first checkpoint starts over.
#[test]
fn resume_trusts_only_checkpoint_names_and_recovers_interrupted_runs() {
    let _guard = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path());
    let victim = dir.path().join("victim");
    std::fs::create_dir_all(&victim).unwrap();
    std::fs::write(victim.join("keep.txt"), "important").unwrap();
    let cfg = |epochs: usize| {
        Config::load(
            "tiny",
            &[
                format!("train.epochs={epochs}"),
                "train.checkpoint_every=1".into(),
                "train.keep_best=0".into(),
            ],
        )
        .unwrap()
    };
    let run = dir.path().join("run");
    train(&cfg(2), &mut options(&data, &run, false), &mut |_| {}).unwrap();
    let ckpts = run.join("checkpoints");
    let index_path = ckpts.join("index.json");
    let good_index = std::fs::read_to_string(&index_path).unwrap();

    // 1. An index entry naming a folder outside the run is refused before anything is deleted.
    let evil: serde_json::Value = serde_json::json!([{"name": "../../victim", "step": 1,
        "val_loss": 9.0, "train_loss": 9.0}]);
    std::fs::write(&index_path, evil.to_string()).unwrap();
    let err = train(&cfg(3), &mut options(&data, &run, true), &mut |_| {})
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("index.json") && err.contains("../../victim"),
        "{err}"
    );
    assert!(
        victim.join("keep.txt").is_file(),
        "nothing outside the run is touched"
    );
    std::fs::write(&index_path, &good_index).unwrap();

    // LATEST naming a path is refused; so is a LATEST that is a device (read without bound).
    let latest = ckpts.join("LATEST");
    let good_latest = std::fs::read_to_string(&latest).unwrap();
    std::fs::write(&latest, "../../victim").unwrap();
    let err = checkpoint::resolve(&run).unwrap_err().to_string();
    assert!(
        err.contains("step_0000930") || err.contains("expected a checkpoint"),
        "{err}"
    );
    #[cfg(unix)]
    {
        std::fs::remove_file(&latest).unwrap();
        std::os::unix::fs::symlink("/dev/zero", &latest).unwrap();
        let err = checkpoint::resolve(&run).unwrap_err().to_string();
        assert!(err.contains("not a regular file"), "{err}");
        std::fs::remove_file(&latest).unwrap();
    }

    // 2. Optimizer moments of the wrong shape are refused on resume, naming the file and key.
    let newest_dir = ckpts.join(
        &checkpoint::complete_checkpoints(&ckpts)
            .unwrap()
            .last()
            .unwrap()
            .1,
    );
    let opt_path = newest_dir.join("optimizer.safetensors");
    let good_opt = std::fs::read(&opt_path).unwrap();
    let (mut moments, _) = maniflow::weights::read_safetensors(&opt_path).unwrap();
    let (key, t) = moments.iter_mut().next().unwrap();
    let key = key.clone();
    // Moments are stored flat; one with a wrong length is refused.
    t.data.pop();
    t.shape = vec![t.data.len()];
    std::fs::write(
        &opt_path,
        maniflow::weights::to_safetensors_bytes(&moments, None),
    )
    .unwrap();
    let err = train(&cfg(3), &mut options(&data, &run, true), &mut |_| {})
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("optimizer.safetensors") && err.contains(&key),
        "{err}"
    );
    std::fs::write(&opt_path, good_opt).unwrap();
    // (That resume already repaired LATEST; take it away again for the next case.)
    let _ = std::fs::remove_file(&latest);

    // 4. Killed after the rename of the newest checkpoint, before LATEST moved: LATEST names an
    // older one (here: none of them) and a temporary file is left over.
    let newest = checkpoint::complete_checkpoints(&ckpts)
        .unwrap()
        .last()
        .unwrap()
        .1
        .clone();
    std::fs::write(ckpts.join(".LATEST.tmp-999"), "x").unwrap();
    let mut notes = Vec::new();
    let summary = train(&cfg(2), &mut options(&data, &run, true), &mut |e| {
        if let TrainEvent::Note(n) = e {
            notes.push(n)
        }
    })
    .unwrap();
    assert_eq!(std::fs::read_to_string(&latest).unwrap().trim(), newest);
    assert_eq!(good_latest.trim(), newest);
    assert!(notes.iter().any(|n| n.contains("published")), "{notes:?}");
    assert!(
        !ckpts.join(".LATEST.tmp-999").exists(),
        "temporary files are removed"
    );
    assert_eq!(
        summary
            .last_checkpoint
            .unwrap()
            .file_name()
            .unwrap()
            .to_string_lossy(),
        newest
    );
    // Training on after the recovery prunes as usual: only the newest checkpoint stays.
    train(&cfg(3), &mut options(&data, &run, true), &mut |_| {}).unwrap();
    assert_eq!(checkpoint::complete_checkpoints(&ckpts).unwrap().len(), 1);

    // Killed before the first checkpoint: --resume starts over and says so.
    let early = dir.path().join("early");
    std::fs::create_dir_all(early.join("checkpoints")).unwrap();
    let mut notes = Vec::new();
    train(&cfg(1), &mut options(&data, &early, true), &mut |e| {
        if let TrainEvent::Note(n) = e {
            notes.push(n)
        }
    })
    .unwrap();
    assert!(
        notes.iter().any(|n| n.contains("starting over")),
        "{notes:?}"
    );
    assert!(checkpoint::resolve(&early).is_ok());
}

/// Issue 7: the observation is what the `[features]` table declares. Features with other names
/// and dataset keys train, checkpoint and act under those names, identically to the same
/// policy declared the old way; a missing feature is an error naming it.
#[test]
fn declared_features_drive_data_policy_and_checkpoint() {
    let _guard = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    // The synthetic buffer under other array names.
    let path = dir.path().join("renamed.zarr");
    let mut arrays = synthetic_buffer(12, 30, 48, 2, 3, 7);
    let pc = arrays.remove("point_cloud").unwrap();
    let st = arrays.remove("state").unwrap();
    arrays.insert("cloud_arr".into(), pc);
    arrays.insert("proprio_arr".into(), st);
    let ends: Vec<usize> = (1..=12).map(|i| i * 30).collect();
    ReplayBuffer::write(&path, &ends, &arrays).unwrap();
    let tiny = include_str!("../../../configs/tiny.toml")
        .replace("point_channels = 3\n", "")
        .replace("agent_pos_dim = 3\n", "");
    let text = format!(
        "{tiny}\n[features.cloud]\nkind = \"point_cloud\"\nshape = [48, 3]\nkey = \"cloud_arr\"\n\
         [features.proprio]\nkind = \"low_dim\"\nshape = [3]\nkey = \"proprio_arr\"\n"
    );
    let cfg = Config::from_toml_str(&text, "features.toml", &["train.epochs=2".into()]).unwrap();
    let out = dir.path().join("run");
    train(&cfg, &mut options(&path, &out, false), &mut |_| {}).unwrap();
    let device = Device::flex();
    let policy = checkpoint::load_policy(&out, &device).unwrap();
    assert_eq!(policy.features().names(), vec!["cloud", "proprio"]);
    assert!(policy.normalizer.get("cloud").is_ok() && policy.normalizer.get("proprio").is_ok());

    // The same data and settings declared the old way give the same losses.
    let plain = dataset(dir.path());
    let old = Config::load("tiny", &["train.epochs=2".into()]).unwrap();
    let out_old = dir.path().join("run_old");
    train(&old, &mut options(&plain, &out_old, false), &mut |_| {}).unwrap();
    assert_eq!(losses(&out), losses(&out_old));

    let buf = ReplayBuffer::open(&path, &[]).unwrap();
    let frames = [1usize, 2];
    let cloud = HostTensor::new(
        vec![1, 2, 48, 3],
        frames
            .iter()
            .flat_map(|&f| buf.get("cloud_arr").unwrap().frame(f).to_vec())
            .collect(),
    );
    let proprio = HostTensor::new(
        vec![1, 2, 3],
        frames
            .iter()
            .flat_map(|&f| buf.get("proprio_arr").unwrap().frame(f).to_vec())
            .collect(),
    );
    let obs = Observation::from_features([("cloud", cloud.clone()), ("proprio", proprio)]);
    let pred = policy.predict(&obs, None, 2, 0, &device).unwrap();
    assert_eq!(pred.action.shape, vec![1, 3, 2]);
    let e = policy
        .predict(
            &Observation::from_features([("cloud", cloud.clone())]),
            None,
            2,
            0,
            &device,
        )
        .unwrap_err()
        .to_string();
    assert!(e.contains("proprio") && e.contains("missing"), "{e}");
    // A tensor whose values do not fill its shape is an error, not a slice panic.
    let short = HostTensor {
        shape: vec![1, 2, 3],
        data: vec![0.0; 5],
    };
    let e = policy
        .predict(
            &Observation::from_features([("cloud", cloud), ("proprio", short)]),
            None,
            2,
            0,
            &device,
        )
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("proprio") && e.contains("values for its shape"),
        "{e}"
    );
}
