//! Checkpoint weight files: this crate's `weights` module (the `safetensors` crate, every
//! tensor's path, shape and dtype checked with errors naming the file and the tensor) against
//! burn-store's `SafetensorsStore` (issue 7: "use a maintained crate unless a measurement says
//! otherwise").
//!
//! ```bash
//! cargo bench -p maniflow --bench weights_io -- [CONFIG] [ROUNDS] [MODE]
//! ```
//!
//! CONFIG is a preset or file (default `metaworld`, the paper's 180 M-parameter network), MODE
//! `both` (default), `ours` or `store`; run one mode per process to compare the peak resident
//! memory each reports (`VmHWM`). Prints the median of ROUNDS (default 5) save and load times,
//! whether each reads the other's files, and what each says about a truncated file and a tensor
//! of the wrong shape.

use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::Device;
use maniflow::config::Config;
use maniflow::policy::PolicyNet;
use maniflow::weights::{collect, load_into_owned, read_safetensors, to_safetensors_bytes};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kib| kib / 1024.0)
}

type BenchResult<T> = Result<T, Box<dyn std::error::Error>>;

fn ours_save(net: &PolicyNet, path: &Path) -> BenchResult<()> {
    Ok(std::fs::write(
        path,
        to_safetensors_bytes(&collect(net), None),
    )?)
}

fn ours_load(net: PolicyNet, path: &Path) -> Result<PolicyNet, String> {
    let (tensors, _) = read_safetensors(path).map_err(|e| e.to_string())?;
    load_into_owned(net, tensors, path).map_err(|e| e.to_string())
}

fn store_save(net: &PolicyNet, path: &Path) -> BenchResult<()> {
    let mut store = SafetensorsStore::from_file(path).overwrite(true);
    Ok(net.save_into(&mut store)?)
}

fn store_load(net: &mut PolicyNet, path: &Path) -> Result<(), String> {
    let mut store = SafetensorsStore::from_file(path);
    let result = net.load_from(&mut store).map_err(|e| e.to_string())?;
    if result.errors.is_empty() && result.missing.is_empty() && result.unused.is_empty() {
        Ok(())
    } else {
        Err(format!(
            "applied {}, missing {:?}, unused {:?}, errors {:?}",
            result.applied.len(),
            result.missing.iter().take(2).collect::<Vec<_>>(),
            result.unused.iter().take(2).collect::<Vec<_>>(),
            result.errors.iter().take(2).collect::<Vec<_>>()
        ))
    }
}

/// Milliseconds `f` takes, with its result.
fn time<T>(f: impl FnOnce() -> T) -> (T, f64) {
    let t = Instant::now();
    let out = f();
    (out, t.elapsed().as_secs_f64() * 1e3)
}

fn main() -> BenchResult<()> {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with("--"))
        .collect();
    let config = args.first().map_or("metaworld", String::as_str);
    let rounds: usize = match args.get(1) {
        None => 5,
        Some(r) => r
            .parse()
            .ok()
            .filter(|&n| n > 0)
            .ok_or(format!("ROUNDS must be a positive integer, got {r:?}"))?,
    };
    let mode = args.get(2).map_or("both", String::as_str);
    if !["both", "ours", "store"].contains(&mode) {
        return Err(format!("MODE must be both, ours or store, got {mode:?}").into());
    }
    let cfg = Config::load(config, &[])?;
    let device = Device::flex();
    let mut net = PolicyNet::new(&cfg, &device);
    let params: usize = collect(&net).values().map(|t| t.data.len()).sum();
    let dir = tempfile::tempdir()?;
    let ours_file: PathBuf = dir.path().join("ours.safetensors");
    let store_file: PathBuf = dir.path().join("store.safetensors");
    println!(
        "config `{config}`: {params} parameters ({:.0} MB of f32), {rounds} rounds, mode {mode}",
        params as f64 * 4e-6
    );
    let base_rss = peak_rss_mib();
    let report = |path: &str, save: Vec<f64>, load: Vec<f64>| {
        println!(
            "{path}: save {:.0} ms, load {:.0} ms (median); peak RSS {:.0} MiB (net alone {base_rss:.0})",
            median(save),
            median(load),
            peak_rss_mib(),
        );
    };

    if mode != "store" {
        let (mut save, mut load) = (vec![], vec![]);
        for _ in 0..rounds {
            save.push(time(|| ours_save(&net, &ours_file)).1);
            let (loaded, ms) = time(|| ours_load(net, &ours_file));
            net = loaded?;
            load.push(ms);
        }
        report("weights.rs (safetensors crate)", save, load);
    }
    if mode != "ours" {
        let (mut save, mut load) = (vec![], vec![]);
        for _ in 0..rounds {
            let (saved, ms) = time(|| store_save(&net, &store_file));
            saved?;
            save.push(ms);
            let (loaded, ms) = time(|| store_load(&mut net, &store_file));
            loaded?;
            load.push(ms);
        }
        report("burn-store SafetensorsStore", save, load);
    }
    if mode != "both" {
        return Ok(());
    }
    // Each reads the other's file: are the tensor names the same? A failed load of ours
    // consumes the network, so each check below starts from the result or a fresh one.
    let ours_reads = |net: PolicyNet, file: &Path, what: &str| match ours_load(net, file) {
        Ok(n) => {
            println!("{what}: Ok");
            n
        }
        Err(e) => {
            println!("{what}: {e}");
            PolicyNet::new(&cfg, &device)
        }
    };
    println!(
        "burn-store reads weights.rs's file: {:?}",
        store_load(&mut net, &ours_file)
    );
    let mut net = ours_reads(net, &store_file, "weights.rs reads burn-store's file");
    // Bad input: a truncated file, and one tensor of the wrong shape.
    let truncated = dir.path().join("truncated.safetensors");
    let bytes = std::fs::read(&ours_file)?;
    std::fs::write(&truncated, &bytes[..bytes.len() / 2])?;
    println!(
        "truncated file, burn-store: {:?}",
        store_load(&mut net, &truncated)
    );
    let mut net = ours_reads(net, &truncated, "truncated file, weights.rs");
    let mut tensors = collect(&net);
    let Some((name, t)) = tensors.iter_mut().find(|(_, t)| t.shape.len() >= 2) else {
        return Err("the network has no matrix to reshape".into());
    };
    let name = name.clone();
    t.shape = vec![t.data.len()];
    let reshaped = dir.path().join("reshaped.safetensors");
    std::fs::write(&reshaped, to_safetensors_bytes(&tensors, None))?;
    println!(
        "`{name}` flattened, burn-store: {:?}",
        store_load(&mut net, &reshaped)
    );
    ours_reads(net, &reshaped, &format!("`{name}` flattened, weights.rs"));
    Ok(())
}
