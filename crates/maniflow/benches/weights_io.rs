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

fn ours_save(net: &PolicyNet, path: &Path) {
    let bytes = to_safetensors_bytes(&collect(net), None);
    std::fs::write(path, bytes).expect("write");
}

fn ours_load(net: PolicyNet, path: &Path) -> Result<PolicyNet, String> {
    let (tensors, _) = read_safetensors(path).map_err(|e| e.to_string())?;
    load_into_owned(net, tensors, path).map_err(|e| e.to_string())
}

fn store_save(net: &PolicyNet, path: &Path) {
    let mut store = SafetensorsStore::from_file(path).overwrite(true);
    net.save_into(&mut store).expect("burn-store save");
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

fn time<T>(f: impl FnOnce() -> T) -> (T, f64) {
    let t = Instant::now();
    let out = f();
    (out, t.elapsed().as_secs_f64() * 1e3)
}

fn main() {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with("--"))
        .collect();
    let config = args.first().map_or("metaworld", String::as_str);
    let rounds: usize = args.get(1).and_then(|r| r.parse().ok()).unwrap_or(5);
    let mode = args.get(2).map_or("both", String::as_str);
    let cfg = Config::load(config, &[]).expect("config");
    let device = Device::flex();
    let net = PolicyNet::new(&cfg, &device);
    let params: usize = collect(&net).values().map(|t| t.data.len()).sum();
    let dir = tempfile::tempdir().expect("tempdir");
    let ours_file: PathBuf = dir.path().join("ours.safetensors");
    let store_file: PathBuf = dir.path().join("store.safetensors");
    println!(
        "config `{config}`: {params} parameters ({:.0} MB of f32), {rounds} rounds, mode {mode}",
        params as f64 * 4e-6
    );
    let base_rss = peak_rss_mib();

    let mut net = Some(net);
    if mode != "store" {
        let (mut save, mut load) = (vec![], vec![]);
        for _ in 0..rounds {
            let n = net.take().expect("net");
            save.push(time(|| ours_save(&n, &ours_file)).1);
            let (loaded, ms) = time(|| ours_load(n, &ours_file));
            net = Some(loaded.expect("our own file loads"));
            load.push(ms);
        }
        println!(
            "weights.rs (safetensors crate): save {:.0} ms, load {:.0} ms (median); peak RSS {:.0} MiB (net alone {:.0})",
            median(save),
            median(load),
            peak_rss_mib(),
            base_rss
        );
    }
    if mode != "ours" {
        let (mut save, mut load) = (vec![], vec![]);
        let mut n = net.take().expect("net");
        for _ in 0..rounds {
            save.push(time(|| store_save(&n, &store_file)).1);
            let (r, ms) = time(|| store_load(&mut n, &store_file));
            r.expect("burn-store reads its own file");
            load.push(ms);
        }
        net = Some(n);
        println!(
            "burn-store SafetensorsStore: save {:.0} ms, load {:.0} ms (median); peak RSS {:.0} MiB (net alone {:.0})",
            median(save),
            median(load),
            peak_rss_mib(),
            base_rss
        );
    }
    if mode != "both" {
        return;
    }
    // Each reads the other's file: are the tensor names the same?
    let mut n = net.take().expect("net");
    println!(
        "burn-store reads weights.rs's file: {:?}",
        store_load(&mut n, &ours_file)
    );
    let n = match ours_load(n, &store_file) {
        Ok(n) => {
            println!("weights.rs reads burn-store's file: Ok");
            n
        }
        Err(e) => {
            println!("weights.rs reads burn-store's file: Err({e})");
            PolicyNet::new(&cfg, &device)
        }
    };
    // Bad input: a truncated file, and one tensor of the wrong shape.
    let truncated = dir.path().join("truncated.safetensors");
    let bytes = std::fs::read(&ours_file).expect("read");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).expect("write");
    let mut n = n;
    println!(
        "truncated file, burn-store: {:?}",
        store_load(&mut n, &truncated)
    );
    let n = match ours_load(n, &truncated) {
        Ok(n) => n,
        Err(e) => {
            println!("truncated file, weights.rs: {e}");
            PolicyNet::new(&cfg, &device)
        }
    };
    let mut tensors = collect(&n);
    let (name, t) = tensors
        .iter_mut()
        .find(|(_, t)| t.shape.len() >= 2)
        .expect("a matrix");
    let name = name.clone();
    t.shape = vec![t.data.len()];
    let reshaped = dir.path().join("reshaped.safetensors");
    std::fs::write(&reshaped, to_safetensors_bytes(&tensors, None)).expect("write");
    let mut n = n;
    println!(
        "`{name}` flattened, burn-store: {:?}",
        store_load(&mut n, &reshaped)
    );
    if let Err(e) = ours_load(n, &reshaped) {
        println!("`{name}` flattened, weights.rs: {e}");
    }
}
