//! The committed corpora of the `zarr_metadata` and `checkpoint_loader` fuzz targets (`fuzz/`,
//! see fuzz/README.md) replayed on stable Rust: every input is refused with an error or
//! accepted, without a panic.

use std::path::{Path, PathBuf};

use burn::tensor::Device;
use maniflow::data::loader::synthetic_buffer;
use maniflow::data::ReplayBuffer;
use maniflow::train::{checkpoint, train, TrainOptions};
use maniflow::Config;

fn corpus(target: &str) -> Vec<Vec<u8>> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../fuzz/corpus")
        .join(target);
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    assert!(!files.is_empty(), "empty corpus {}", dir.display());
    files.iter().map(|p| std::fs::read(p).unwrap()).collect()
}

#[test]
fn zarr_metadata_corpus_is_refused_or_read_without_panic() {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("d.zarr");
    ReplayBuffer::write(&store, &[10, 20], &synthetic_buffer(2, 10, 4, 2, 3, 0)).unwrap();
    for bytes in corpus("zarr_metadata") {
        std::fs::write(store.join("data/action/.zarray"), bytes).unwrap();
        let _ = ReplayBuffer::open(&store, &[]);
    }
}

#[test]
fn checkpoint_loader_corpus_is_refused_or_loaded_without_panic() {
    const FILES: [&str; 6] = [
        "config.toml",
        "normalizer.json",
        "model.safetensors",
        "ema.safetensors",
        "optimizer.safetensors",
        "state.json",
    ];
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d.zarr");
    ReplayBuffer::write(&data, &[30, 60], &synthetic_buffer(2, 30, 8, 2, 3, 0)).unwrap();
    let overrides: Vec<String> = [
        "train.max_steps=1",
        "model.n_layer=1",
        "model.n_emb=8",
        "model.n_head=2",
        "model.time_embed_dim=4",
        "encoder.output_dim=8",
        "encoder.context_points=4",
        "encoder.state_mlp=[8, 8]",
    ]
    .map(String::from)
    .to_vec();
    let cfg = Config::load("tiny", &overrides).unwrap();
    let mut options = TrainOptions {
        data_path: data,
        out_dir: dir.path().join("run"),
        resume: false,
        device: Device::flex(),
        evaluator: None,
    };
    train(&cfg, &mut options, &mut |_| {}).unwrap();
    let seed = checkpoint::resolve(&dir.path().join("run")).unwrap();
    let originals: Vec<Vec<u8>> = FILES
        .iter()
        .map(|f| std::fs::read(seed.join(f)).unwrap())
        .collect();
    let ck = dir.path().join("fuzzed");
    std::fs::create_dir_all(&ck).unwrap();
    for input in corpus("checkpoint_loader") {
        let Some((&pick, content)) = input.split_first() else {
            continue;
        };
        let target = pick as usize % FILES.len();
        for (i, (name, original)) in FILES.iter().zip(&originals).enumerate() {
            let data = if i == target {
                content
            } else {
                original.as_slice()
            };
            std::fs::write(ck.join(name), data).unwrap();
        }
        let _ = checkpoint::load_policy(&ck, &Device::flex());
    }
}
