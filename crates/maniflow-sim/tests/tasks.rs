//! Determinism and scripted-expert success of every task.

use maniflow_sim::{make_env, record_expert, ObsOptions, TASKS};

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

#[test]
fn unknown_task_lists_known_ones() {
    let err = make_env("stack", ObsOptions::default())
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("push") && err.contains("avoid"), "{err}");
}
