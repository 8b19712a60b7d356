//! The committed corpus of the `request_decoder` fuzz target (`fuzz/`, see fuzz/README.md)
//! replayed on stable Rust: every input decodes to a request or an error, without a panic.

use std::path::Path;

use maniflow_serve::wire::{self, NdArray};

#[test]
fn request_decoder_corpus_decodes_without_panic() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz/corpus/request_decoder");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let bytes = std::fs::read(entry.unwrap().path()).unwrap();
        if let Ok(req) = wire::parse_request(&bytes) {
            for (key, value) in &req {
                if let Ok(arr) = NdArray::from_value(value, key) {
                    let _ = arr.to_f32(key);
                }
            }
        }
        n += 1;
    }
    assert!(n >= 3, "corpus of {n} inputs in {}", dir.display());
}
