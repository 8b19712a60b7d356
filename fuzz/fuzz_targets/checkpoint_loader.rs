//! The checkpoint loader on a checkpoint with one file replaced by arbitrary bytes (the first
//! byte picks which): an error naming the file, never a panic or a huge allocation. The valid
//! checkpoint is trained at start-up (one step of a tiny policy on synthetic demonstrations).
#![no_main]

use burn::tensor::Device;
use libfuzzer_sys::fuzz_target;
use maniflow::data::loader::synthetic_buffer;
use maniflow::data::ReplayBuffer;
use maniflow::train::{checkpoint, train, TrainOptions};
use maniflow::Config;

/// The files of a checkpoint a fuzz input may replace.
const FILES: [&str; 6] = [
    "config.toml",
    "normalizer.json",
    "model.safetensors",
    "ema.safetensors",
    "optimizer.safetensors",
    "state.json",
];

/// A tiny trained checkpoint's files: (folder to write fuzzed copies in, original contents).
fn seed_checkpoint() -> (tempfile::TempDir, Vec<Vec<u8>>) {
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
    let ck = checkpoint::resolve(&dir.path().join("run")).unwrap();
    let files = FILES
        .iter()
        .map(|f| std::fs::read(ck.join(f)).unwrap())
        .collect();
    (dir, files)
}

fuzz_target!(|bytes: &[u8]| {
    let Some((&pick, content)) = bytes.split_first() else {
        return;
    };
    thread_local! {
        static SEED: (tempfile::TempDir, Vec<Vec<u8>>) = seed_checkpoint();
    }
    SEED.with(|(dir, files)| {
        let ck = dir.path().join("fuzzed");
        std::fs::create_dir_all(&ck).unwrap();
        let target = pick as usize % FILES.len();
        for (i, (name, original)) in FILES.iter().zip(files).enumerate() {
            let data = if i == target { content } else { original.as_slice() };
            std::fs::write(ck.join(name), data).unwrap();
        }
        let _ = checkpoint::load_policy(&ck, &Device::flex());
    });
});
