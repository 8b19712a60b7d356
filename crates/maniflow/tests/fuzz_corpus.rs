//! The committed corpora of the `zarr_metadata` and `checkpoint_loader` fuzz targets (`fuzz/`,
//! see fuzz/README.md) replayed on stable Rust: every input is refused with an error or
//! accepted, without a panic.

use std::path::{Path, PathBuf};

use maniflow::data::loader::synthetic_buffer;
use maniflow::data::ReplayBuffer;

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

include!("../../../fuzz/common/checkpoint_seed.rs");

#[test]
fn checkpoint_loader_corpus_is_refused_or_loaded_without_panic() {
    let (dir, files) = seed_checkpoint();
    for input in corpus("checkpoint_loader") {
        load_fuzzed(dir.path(), &files, &input);
    }
}
