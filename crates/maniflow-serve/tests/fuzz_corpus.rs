//! The committed corpus of the `request_decoder` fuzz target (`fuzz/`, see fuzz/README.md)
//! replayed on stable Rust, then a short seeded fuzz run over mutants of it: every input decodes
//! to a request or an error, without a panic.

use std::path::Path;

use maniflow_serve::wire::{self, NdArray};

include!("../../../fuzz/common/mutate.rs");

/// What the `request_decoder` fuzz target does with one input; whether it decoded.
fn decode(bytes: &[u8]) -> bool {
    let Ok(req) = wire::parse_request(bytes) else {
        return false;
    };
    for (key, value) in &req {
        if let Ok(arr) = NdArray::from_value(value, key) {
            let _ = arr.to_f32(key);
        }
    }
    true
}

#[test]
fn request_decoder_corpus_decodes_without_panic() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz/corpus/request_decoder");
    let mut seeds = Vec::new();
    for entry in std::fs::read_dir(&dir).unwrap() {
        let bytes = std::fs::read(entry.unwrap().path()).unwrap();
        assert!(decode(&bytes), "a corpus seed must be a valid request");
        seeds.push(bytes);
    }
    assert!(
        seeds.len() >= 3,
        "corpus of {} inputs in {}",
        seeds.len(),
        dir.display()
    );
    // The short fuzz run: 20,000 mutants per seed, half of them mutants of mutants.
    let mut mutator = Mutator::new(10);
    let (mut decoded, mut refused) = (0, 0);
    for seed in &seeds {
        let mut current = seed.clone();
        for i in 0..20_000 {
            let base = if i % 2 == 0 { seed } else { &current };
            current = mutator.mutate(base);
            if decode(&current) {
                decoded += 1;
            } else {
                refused += 1;
            }
        }
    }
    // Both outcomes occur, so the mutants reach past the first check.
    assert!(
        decoded > 100 && refused > 100,
        "{decoded} decoded, {refused} refused"
    );
}
