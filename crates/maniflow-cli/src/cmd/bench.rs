//! `maniflow bench`: wall time of one training step (encode, EMA teacher, forward, backward,
//! AdamW, EMA update) and of batch-1 inference (`Policy::predict`: preprocessing, encoding and N
//! Euler steps with cached cross-attention keys/values), on random data of the config's shapes.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;
use maniflow::data::{Batch, ChannelNormalizer, Normalizer};
use maniflow::features::{keys, FeatureKind, Features};
use maniflow::train::TrainState;
use maniflow::weights::HostTensor;
use maniflow::{Config, Observation, Policy};
use rand::{Rng, SeedableRng};

/// Arguments of `maniflow bench`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Configs (files or presets) to measure.
    #[arg(long, value_delimiter = ',', default_value = "small,metaworld")]
    pub configs: Vec<String>,
    /// Training batch size (default: the config's train.batch_size).
    #[arg(long)]
    pub batch: Option<usize>,
    /// Timed training steps per config.
    #[arg(long, default_value_t = 10)]
    pub train_iters: usize,
    /// Timed inference calls per step count.
    #[arg(long, default_value_t = 50)]
    pub infer_iters: usize,
    /// Euler step counts to measure.
    #[arg(long, value_delimiter = ',', default_value = "1,2,10")]
    pub steps: Vec<usize>,
    /// Write the results as JSON here.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Device: cpu or cuda[:N].
    #[arg(long, default_value = "cpu")]
    pub device: String,
}

fn stats(mut xs: Vec<f64>) -> (f64, f64) {
    xs.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let median = xs[xs.len() / 2];
    let p90 = xs[((xs.len() as f64 * 0.9) as usize).min(xs.len() - 1)];
    (median, p90)
}

fn identity_normalizer(channels: usize) -> ChannelNormalizer {
    ChannelNormalizer {
        scale: vec![1.0; channels],
        offset: vec![0.0; channels],
        min: vec![-1.0; channels],
        max: vec![1.0; channels],
        mean: vec![0.0; channels],
        std: vec![1.0; channels],
    }
}

/// Runs `maniflow bench`.
pub fn run(args: Args) -> Result<()> {
    anyhow::ensure!(args.train_iters >= 1, "--train-iters must be at least 1");
    anyhow::ensure!(args.infer_iters >= 1, "--infer-iters must be at least 1");
    anyhow::ensure!(
        !args.steps.is_empty() && !args.steps.contains(&0),
        "--steps must list Euler step counts of at least 1, e.g. 1,2,10"
    );
    let device = crate::device::parse(&args.device)?;
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let mut results = Vec::new();
    println!(
        "device {}, {threads} hardware threads, features: x86-v4={} mimalloc={}",
        args.device,
        cfg!(feature = "x86-v4"),
        cfg!(feature = "mimalloc")
    );
    for name in &args.configs {
        let cfg = Config::load(
            name,
            &args
                .batch
                .map(|b| vec![format!("train.batch_size={b}")])
                .unwrap_or_default(),
        )?;
        let p = &cfg.policy;
        let k = cfg.encoder.fps_points();
        let b = cfg.train.batch_size;
        let mut rng = rand::rngs::StdRng::seed_from_u64(0);
        let mut rand_vec =
            |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect() };
        let features = Features::from_config(&cfg);
        // Values per preprocessed frame of each feature (point clouds after FPS).
        let frame_len = |f: &maniflow::features::Feature| match f.kind {
            FeatureKind::PointCloud => k * f.channels(),
            _ => f.shape.iter().product(),
        };
        let batch = Batch {
            size: b,
            features: features
                .iter()
                .map(|f| (f.name.clone(), rand_vec(b * p.n_obs_steps * frame_len(f))))
                .collect(),
            action: rand_vec(b * p.horizon * p.action_dim),
        };
        let mut state = TrainState::new(&cfg, &device);
        let n_params = burn::module::Module::num_params(&state.online);
        // Warm-up steps (allocations, kernel selection), then timed steps.
        for i in 0..2 {
            state.step(&batch, i, 1e-4);
        }
        let mut train_times = Vec::new();
        for i in 0..args.train_iters {
            let t0 = Instant::now();
            state.step(&batch, 2 + i, 1e-4);
            train_times.push(t0.elapsed().as_secs_f64());
        }
        let (train_med, train_p90) = stats(train_times);
        println!(
            "{name}: {n_params} parameters; training step (batch {b}): median {:.3} s, p90 {:.3} s",
            train_med, train_p90
        );

        let mut normalizer = Normalizer::default();
        for f in features.iter() {
            normalizer
                .keys
                .insert(f.name.clone(), identity_normalizer(f.channels()));
        }
        normalizer
            .keys
            .insert(keys::ACTION.into(), identity_normalizer(p.action_dim));
        let policy = Policy {
            config: cfg.clone(),
            normalizer,
            net: state.ema.clone(),
        };
        // One observation of every feature (point clouds of exactly `fps_points` points).
        let obs = Observation::from_features(features.iter().map(|f| {
            let mut shape = vec![1, p.n_obs_steps];
            shape.extend(&f.shape);
            if f.kind == FeatureKind::PointCloud {
                shape[2] = k;
            }
            let n = shape.iter().product();
            (f.name.clone(), HostTensor::new(shape, rand_vec(n)))
        }));
        let mut infer = Vec::new();
        for &steps in &args.steps {
            for _ in 0..3 {
                policy.predict(&obs, None, steps, 0, &device)?;
            }
            let mut times = Vec::new();
            for i in 0..args.infer_iters {
                let t0 = Instant::now();
                policy.predict(&obs, None, steps, i as u64, &device)?;
                times.push(t0.elapsed().as_secs_f64() * 1e3);
            }
            let (med, p90) = stats(times);
            println!(
                "{name}: batch-1 inference, {steps:>2} steps: median {med:.2} ms, p90 {p90:.2} ms"
            );
            infer.push(serde_json::json!({"steps": steps, "median_ms": med, "p90_ms": p90}));
        }
        results.push(serde_json::json!({
            "config": name, "parameters": n_params, "train_batch": b,
            "train_step_median_s": train_med, "train_step_p90_s": train_p90, "inference": infer,
        }));
    }
    if let Some(out) = &args.out {
        let doc =
            serde_json::json!({"device": args.device, "threads": threads, "results": results});
        std::fs::write(out, serde_json::to_string_pretty(&doc)?)?;
        println!("wrote {}", out.display());
    }
    Ok(())
}
