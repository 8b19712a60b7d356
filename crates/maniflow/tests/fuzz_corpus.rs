//! The committed corpora of the `zarr_metadata` and `checkpoint_loader` fuzz targets (`fuzz/`,
//! see fuzz/README.md) replayed on stable Rust, then a short seeded fuzz run over mutants of
//! them: every input is refused with an error or accepted, without a panic.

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
    let meta = store.join("data/action/.zarray");
    let open = |bytes: &[u8]| {
        std::fs::write(&meta, bytes).unwrap();
        ReplayBuffer::open(&store, &[]).is_ok()
    };
    // The store's own metadata opens; the corpus seeds (from other stores) need not.
    let own = std::fs::read(&meta).unwrap();
    let mut seeds = corpus("zarr_metadata");
    for bytes in &seeds {
        open(bytes);
    }
    assert!(open(&own), "the store's own metadata opens");
    seeds.push(own);
    // The short fuzz run: 2,000 mutants per seed.
    let mut mutator = Mutator::new(11);
    let opened = seeds
        .iter()
        .flat_map(|seed| (0..2_000).map(|_| mutator.mutate(seed)).collect::<Vec<_>>())
        .filter(|mutant| open(mutant))
        .count();
    assert!(
        opened > 10 && opened < 2_000 * seeds.len(),
        "{opened} opened"
    );
}

include!("../../../fuzz/common/mutate.rs");

include!("../../../fuzz/common/checkpoint_seed.rs");

#[test]
fn checkpoint_loader_corpus_is_refused_or_loaded_without_panic() {
    let (dir, files) = seed_checkpoint();
    for input in corpus("checkpoint_loader") {
        load_fuzzed(dir.path(), &files, &input);
    }
    // The short fuzz run: 100 mutants of each file of the valid checkpoint.
    let mut mutator = Mutator::new(12);
    for (i, file) in files.iter().enumerate() {
        for _ in 0..100 {
            let mut input = vec![i as u8];
            input.extend(mutator.mutate(file));
            load_fuzzed(dir.path(), &files, &input);
        }
    }
}
