//! Determinism and scripted-expert success of every task.

use maniflow_sim::{make_env, record_expert, record_noisy_expert, ActionNoise, ObsOptions, TASKS};

#[test]
fn same_seed_same_trajectory() {
    for (name, _) in TASKS {
        let mut a = make_env(name, ObsOptions::default()).unwrap();
        let mut b = make_env(name, ObsOptions::default()).unwrap();
        let da = record_expert(a.as_mut(), 11);
        let db = record_expert(b.as_mut(), 11);
        assert_eq!(da, db, "{name}: same seed must give the same episode");
        let dc = record_expert(a.as_mut(), 12);
        assert_ne!(
            da.obs[0], dc.obs[0],
            "{name}: another seed must give another episode"
        );
        assert_eq!(da.obs[0].get("point_cloud").unwrap().shape, vec![256, 3]);
    }
}

#[test]
fn experts_succeed_at_least_95_percent() {
    for (name, _) in TASKS {
        let mut env = make_env(
            name,
            ObsOptions {
                n_points: 64,
                rgb: false,
                image_size: None,
                depth: Default::default(),
            },
        )
        .unwrap();
        let n = 40;
        let mut ok = 0;
        let mut lengths = Vec::new();
        for seed in 0..n {
            let d = record_expert(env.as_mut(), 1000 + seed);
            ok += d.success as usize;
            lengths.push(d.actions.len());
        }
        eprintln!(
            "{name}: expert {ok}/{n}, mean length {:.1}",
            lengths.iter().sum::<usize>() as f64 / n as f64
        );
        assert!(
            ok as f64 >= 0.95 * n as f64,
            "{name}: expert solved {ok}/{n}"
        );
    }
}

/// A perturbed expert records the actions it executed: they differ from the scripted ones by a
/// drift of about the asked size, the episode is still seeded, and the tasks are still mostly
/// solved.
#[test]
fn noisy_experts_vary_by_the_asked_drift_and_still_succeed() {
    let noise = ActionNoise {
        std: 0.01,
        correlation: 0.9,
    };
    for (name, _) in TASKS {
        let mut env = make_env(name, ObsOptions::default()).unwrap();
        let clean = record_expert(env.as_mut(), 5);
        assert_eq!(
            record_noisy_expert(env.as_mut(), 5, ActionNoise::NONE),
            clean
        );
        let noisy = record_noisy_expert(env.as_mut(), 5, noise);
        assert_eq!(record_noisy_expert(env.as_mut(), 5, noise), noisy, "{name}");
        assert_eq!(noisy.obs[0], clean.obs[0], "{name}: the same scene");
        let first = (noisy.actions[0][0] - clean.actions[0][0]).abs();
        assert!(
            first > 1e-5 && first < 0.05,
            "{name}: first action moved by {first}"
        );
        let mut ok = 0;
        for seed in 0..20 {
            ok += record_noisy_expert(env.as_mut(), 2000 + seed, noise).success as usize;
        }
        // avoid brushes its obstacle now and then (16 of 20 at this drift).
        assert!(ok >= 14, "{name}: noisy expert solved {ok}/20");
    }
}

#[test]
fn unknown_task_lists_known_ones() {
    let err = make_env("stack", ObsOptions::default())
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("push") && err.contains("avoid"), "{err}");
}
