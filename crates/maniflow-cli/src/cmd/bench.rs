//! `maniflow bench`: wall time of batch-1 inference (`Policy::predict`: preprocessing, encoding
//! and N sampling steps, on the inference path `--inference` picks) and of one training step
//! (encode, EMA teacher, forward, backward, AdamW, EMA update), on random data of the config's
//! shapes; the machine's memory read bandwidth, the bytes of weights one sampling step reads and
//! the time of one step against that bound (the roofline); peak resident memory of inference
//! (measured before any training) and of training; and depth-to-cloud (back-projection, crop,
//! farthest-point sampling) of a 640 x 480 depth frame to 512 points.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;
use maniflow::data::depth_camera::{DepthCamera, DepthUnit};
use maniflow::data::{Batch, Normalizer};
use maniflow::features::keys;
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
    /// Pause between inference calls, in ms, as a robot's control loop leaves between them
    /// (0: back to back; with a pause, idle worker threads have gone to sleep by the next call).
    #[arg(long, default_value_t = 0)]
    pub period_ms: u64,
    /// Timed depth-to-cloud conversions of one 640 x 480 frame to 512 points (0: skip).
    #[arg(long, default_value_t = 20)]
    pub depth_iters: usize,
    /// Write the results as JSON here.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Where the policy runs (`--inference`, `--device`).
    #[command(flatten)]
    pub runtime: super::Runtime,
}

/// Sums `data` with 16 independent partial sums (so that it streams at full speed).
fn stream_sum(data: &[f32]) -> f32 {
    let mut acc = [0f32; 16];
    for c in data.chunks_exact(16) {
        for i in 0..16 {
            acc[i] += c[i];
        }
    }
    acc.iter().sum()
}

/// Read bandwidth in GB/s of `threads` threads each streaming its share of a `bytes`-long
/// buffer (median of 5 passes after one warm-up pass).
fn read_bandwidth(bytes: usize, threads: usize) -> f64 {
    let data: Vec<f32> = (0..bytes / 4).map(|i| (i % 7) as f32).collect();
    let share = data.len().div_ceil(threads);
    let mut times = Vec::new();
    let mut sink = 0.0;
    for pass in 0..6 {
        let t0 = Instant::now();
        sink += std::thread::scope(|s| {
            let handles: Vec<_> = data
                .chunks(share)
                .map(|c| s.spawn(move || stream_sum(c)))
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().unwrap_or(0.0))
                .sum::<f32>()
        });
        if pass > 0 {
            times.push(t0.elapsed().as_secs_f64());
        }
    }
    std::hint::black_box(sink);
    bytes as f64 / stats(times).0 / 1e9
}

/// Peak resident memory of this process in MiB since start or the last [`reset_peak_rss`]
/// (Linux `VmHWM`; `None` elsewhere).
fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

/// Restarts the peak-memory count at the current resident size (Linux).
fn reset_peak_rss() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

fn mib(v: Option<f64>) -> String {
    v.map_or("-".into(), |m| format!("{m:.0} MiB"))
}

fn stats(mut xs: Vec<f64>) -> (f64, f64) {
    xs.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let median = xs[xs.len() / 2];
    let p90 = xs[((xs.len() as f64 * 0.9) as usize).min(xs.len() - 1)];
    (median, p90)
}

/// A synthetic depth frame of `cam` (in its unit): a table plane tilted away from the camera at
/// 0.8-1.1 m with a few boxes standing on it at 0.6-0.7 m, and 2% of pixels without a reading.
fn synthetic_depth(cam: &DepthCamera) -> Vec<f32> {
    let (w, h) = (cam.width, cam.height);
    let per_unit = cam.depth_unit.metres_per_unit() as f32;
    (0..w * h)
        .map(|i| {
            let (v, u) = ((i / w) as f32 / h as f32, (i % w) as f32 / w as f32);
            let boxed = [(0.2f32, 0.3f32), (0.5, 0.6), (0.7, 0.4)]
                .iter()
                .position(|&(bu, bv)| (u - bu).abs() < 0.06 && (v - bv).abs() < 0.08);
            let metres = match boxed {
                _ if (i * 7919).is_multiple_of(50) => 0.0,
                Some(k) => 0.6 + 0.05 * k as f32,
                None => 1.1 - 0.3 * v,
            };
            metres / per_unit
        })
        .collect()
}

/// Median milliseconds of `f` over `iters` calls after one warm-up call.
fn time_ms(iters: usize, mut f: impl FnMut()) -> f64 {
    f();
    stats(
        (0..iters)
            .map(|_| {
                let t0 = Instant::now();
                f();
                t0.elapsed().as_secs_f64() * 1e3
            })
            .collect(),
    )
    .0
}

/// Depth-to-cloud on a 640 x 480 frame (a RealSense D435's depth stream, millimetres) to 512
/// points: back-projection, crop and FPS, with no crop (every reading into FPS) and with a
/// crop that keeps the objects and part of the table.
fn bench_depth_to_cloud(iters: usize) -> Result<serde_json::Value> {
    let cam = DepthCamera {
        width: 640,
        height: 480,
        fx: 605.0,
        fy: 605.0,
        cx: 319.5,
        cy: 239.5,
        depth_unit: DepthUnit::Millimetres,
        extrinsic: None,
        max_depth: None,
        points: None,
        decimation: None,
    };
    let depth = synthetic_depth(&cam);
    let mut rows = Vec::new();
    let crop = Some(([-1.0f32, -1.0, 0.1], [1.0f32, 1.0, 1.0]));
    for (label, crop, decimation) in [
        ("no crop", None, 1),
        ("crop z < 1.0 m", crop, 1),
        ("crop z < 1.0 m, decimation 2", crop, 2),
        ("crop z < 1.0 m, decimation 4", crop, 4),
    ] {
        let cam = DepthCamera {
            decimation: Some(decimation),
            ..cam.clone()
        };
        let n = cam
            .cropped(&depth, None, crop)
            .map_err(anyhow::Error::msg)?
            .len()
            / 3;
        let project = time_ms(iters, || {
            std::hint::black_box(cam.cropped(&depth, None, crop).ok());
        });
        let total = time_ms(iters, || {
            std::hint::black_box(cam.cloud(&depth, None, crop, 512).ok());
        });
        println!(
            "depth to cloud, 640 x 480 -> 512 points, {label} ({n} points into FPS): {total:.2} ms per frame ({project:.2} ms back-projection + crop, {:.2} ms FPS)",
            total - project
        );
        rows.push(
            serde_json::json!({"frame": [640, 480], "points": 512, "case": label,
            "decimation": decimation, "points_into_fps": n, "total_ms": total, "back_projection_ms": project,
            "fps_ms": total - project}),
        );
    }
    Ok(serde_json::Value::Array(rows))
}

/// Runs `maniflow bench`.
pub fn run(args: Args) -> Result<()> {
    anyhow::ensure!(args.train_iters >= 1, "--train-iters must be at least 1");
    anyhow::ensure!(args.infer_iters >= 1, "--infer-iters must be at least 1");
    anyhow::ensure!(
        !args.steps.is_empty() && !args.steps.contains(&0),
        "--steps must list Euler step counts of at least 1, e.g. 1,2,10"
    );
    let device = args.runtime.device.device.clone();
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let mut results = Vec::new();
    println!(
        "device {}, {threads} hardware threads, features: x86-v4={} mimalloc={}, engine SIMD {:?}, inference {}",
        args.runtime.device,
        cfg!(feature = "x86-v4"),
        cfg!(feature = "mimalloc"),
        maniflow::nn::inference::kernels::Simd::detect(),
        args.runtime.inference,
    );
    let workers = rayon::current_num_threads();
    let bandwidth = [
        (32usize << 20, 1),
        (32 << 20, workers),
        (1 << 30, 1),
        (1 << 30, workers),
    ]
    .map(|(bytes, n)| {
        let gbs = read_bandwidth(bytes, n);
        println!(
            "memory read bandwidth, {} MiB buffer, {n} thread(s): {gbs:.1} GB/s",
            bytes >> 20
        );
        serde_json::json!({"buffer_mib": bytes >> 20, "threads": n, "gb_per_s": gbs})
    });
    let depth_to_cloud = if args.depth_iters > 0 {
        bench_depth_to_cloud(args.depth_iters)?
    } else {
        serde_json::Value::Null
    };
    // Main-memory bandwidth with every worker: the bound of a step whose weights do not fit in
    // the caches.
    let dram_gbs = bandwidth[3]["gb_per_s"].as_f64().unwrap_or(f64::NAN);
    for name in &args.configs {
        let cfg = Config::load(
            name,
            &args
                .batch
                .map(|b| vec![format!("train.batch_size={b}")])
                .unwrap_or_default(),
        )?;
        let p = &cfg.policy;
        let b = cfg.train.batch_size;
        let mut rng = rand::rngs::StdRng::seed_from_u64(0);
        let mut rand_vec =
            |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect() };
        let features = cfg.observation_features();
        let settings = cfg.feature_settings();
        // Each feature's network input per sample (point clouds after FPS).
        let batch = Batch {
            size: b,
            features: features
                .iter()
                .map(|f| {
                    let mut shape = f.kind.spec().sample_shape(f, p.n_obs_steps, &settings);
                    shape.insert(0, b);
                    let values = rand_vec(shape.iter().product());
                    (f.name.clone(), HostTensor::new(shape, values))
                })
                .collect(),
            action: HostTensor::new(
                vec![b, p.horizon, p.action_dim],
                rand_vec(b * p.horizon * p.action_dim),
            ),
        };
        // Inference first, in a process that has not trained: its peak RSS is the policy's.
        reset_peak_rss();
        let net = maniflow::policy::PolicyNet::new(&cfg, &device);
        let n_params = burn::module::Module::num_params(&net);

        let normalizer = Normalizer::identity(
            features
                .iter()
                .map(|f| (f.name.as_str(), f.channels()))
                .chain([(keys::ACTION, p.action_dim)]),
        );
        let policy =
            Policy::new(cfg.clone(), normalizer, net).with_inference(args.runtime.inference)?;
        // One observation of every feature (point clouds of exactly `fps_points` points).
        let obs = Observation::from_features(features.iter().map(|f| {
            let mut shape = vec![1, p.n_obs_steps];
            shape.extend(f.kind.spec().example_frame(f, &settings));
            let n = shape.iter().product();
            // A depth camera's feature gets depth images (the cloud is built in the call).
            let values = match &f.camera {
                Some(cam) => synthetic_depth(cam).repeat(n / cam.pixels()),
                None => rand_vec(n),
            };
            (f.name.clone(), HostTensor::new(shape, values))
        }));
        let mut infer = Vec::new();
        for &steps in &args.steps {
            for _ in 0..3 {
                policy.predict(&obs, None, steps, 0, &device)?;
            }
            let mut times = Vec::new();
            for i in 0..args.infer_iters {
                std::thread::sleep(std::time::Duration::from_millis(args.period_ms));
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
        let infer_rss = peak_rss_mib();
        println!(
            "{name}: inference ({}) peak RSS {}",
            args.runtime.inference,
            mib(infer_rss)
        );
        // The roofline of one sampling step: the weights it reads, at the measured bandwidth,
        // against the median time of one engine step (keys/values precomputed, modulation
        // vectors cached: a step of a 10-step call).
        let engine = policy.engine(&device);
        let step_bytes = engine.map(|e| e.ditx.step_weight_bytes());
        let per_step_ms = match engine {
            Some(engine) => {
                let ctx = engine.context(policy.net(), &policy.preprocess(&obs, &device)?, 10);
                let x = rand_vec(p.horizon * p.action_dim);
                let mut times = Vec::new();
                for i in 0..args.infer_iters + 3 {
                    let t0 = Instant::now();
                    std::hint::black_box(engine.ditx.velocity(&x, 0.1, 0.1, &ctx));
                    if i >= 3 {
                        times.push(t0.elapsed().as_secs_f64() * 1e3);
                    }
                }
                Some(stats(times).0)
            }
            None => None,
        };
        let roofline = step_bytes.map(|bytes| {
            let bound_ms = bytes as f64 / (dram_gbs * 1e9) * 1e3;
            let achieved = per_step_ms.map(|ms| bytes as f64 / (ms * 1e-3) / 1e9);
            println!(
                "{name}: one sampling step reads {:.1} MB of weights: bound {bound_ms:.2} ms at {dram_gbs:.1} GB/s; measured {} per step ({} GB/s)",
                bytes as f64 / 1e6,
                per_step_ms.map_or("-".into(), |ms| format!("{ms:.2} ms")),
                achieved.map_or("-".into(), |g| format!("{g:.1}")),
            );
            serde_json::json!({"step_weight_bytes": bytes, "bound_ms": bound_ms,
                "per_step_ms": per_step_ms, "achieved_gb_per_s": achieved})
        });
        drop(policy);
        reset_peak_rss();
        let mut state = TrainState::new(&cfg, &device);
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
        let train_rss = peak_rss_mib();
        println!(
            "{name}: {n_params} parameters; training step (batch {b}): median {:.3} s, p90 {:.3} s, peak RSS {}",
            train_med, train_p90, mib(train_rss)
        );
        results.push(serde_json::json!({
            "config": name, "parameters": n_params, "train_batch": b,
            "train_step_median_s": train_med, "train_step_p90_s": train_p90, "inference": infer,
            "train_peak_rss_mib": train_rss, "inference_peak_rss_mib": infer_rss,
            "inference_path": args.runtime.inference.to_string(), "roofline": roofline,
        }));
    }
    if let Some(out) = &args.out {
        let doc = serde_json::json!({"device": args.runtime.device.name, "threads": threads,
            "bandwidth": bandwidth, "depth_to_cloud": depth_to_cloud, "results": results});
        std::fs::write(out, serde_json::to_string_pretty(&doc)?)?;
        println!("wrote {}", out.display());
    }
    Ok(())
}
