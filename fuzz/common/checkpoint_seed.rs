// Shared by the `checkpoint_loader` fuzz target and its corpus replay
// (`crates/maniflow/tests/fuzz_corpus.rs`), through `include!`.

/// The files of a checkpoint a fuzz input may replace; its first byte picks one.
const FILES: [&str; 6] = [
    "config.toml",
    "normalizer.json",
    "model.safetensors",
    "ema.safetensors",
    "optimizer.safetensors",
    "state.json",
];

/// A tiny trained checkpoint (one step on synthetic demonstrations): the folder its fuzzed
/// copies are written in, and the original contents of [`FILES`].
fn seed_checkpoint() -> (tempfile::TempDir, Vec<Vec<u8>>) {
    use maniflow::data::loader::synthetic_buffer;
    use maniflow::data::ReplayBuffer;
    use maniflow::train::{checkpoint, train, TrainOptions};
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
    let cfg = maniflow::Config::load("tiny", &overrides).unwrap();
    let mut options = TrainOptions {
        data_paths: vec![data],
        out_dir: dir.path().join("run"),
        resume: false,
        device: burn::tensor::Device::flex(),
        evaluator: None,
        text_encoder: None,
    };
    train(&cfg, &mut options, &mut |_| {}).unwrap();
    let ck = checkpoint::resolve(&dir.path().join("run")).unwrap();
    let files = FILES
        .iter()
        .map(|f| std::fs::read(ck.join(f)).unwrap())
        .collect();
    (dir, files)
}

/// Writes the seed checkpoint into `dir/fuzzed` with the file `input[0]` picks replaced by
/// the rest of `input`, and loads it for acting and for resuming (any result but a panic is
/// fine).
fn load_fuzzed(dir: &std::path::Path, files: &[Vec<u8>], input: &[u8]) {
    let Some((&pick, content)) = input.split_first() else {
        return;
    };
    let ck = dir.join("fuzzed");
    std::fs::create_dir_all(&ck).unwrap();
    let target = pick as usize % FILES.len();
    for (i, (name, original)) in FILES.iter().zip(files).enumerate() {
        let data = if i == target {
            content
        } else {
            original.as_slice()
        };
        std::fs::write(ck.join(name), data).unwrap();
    }
    // Acting (config, normaliser, state, EMA weights, streamed) and resuming (every file).
    let _ = maniflow::train::checkpoint::load_policy(&ck, &burn::tensor::Device::flex());
    let _ = maniflow::train::checkpoint::load(&ck);
}
