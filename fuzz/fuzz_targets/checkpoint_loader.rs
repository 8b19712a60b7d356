//! The checkpoint loader on a checkpoint with one file replaced by arbitrary bytes (the first
//! byte picks which): an error naming the file, never a panic or a huge allocation. The valid
//! checkpoint is trained at start-up (one step of a tiny policy on synthetic demonstrations).
#![no_main]

use libfuzzer_sys::fuzz_target;

include!("../common/checkpoint_seed.rs");

fuzz_target!(|input: &[u8]| {
    thread_local! {
        static SEED: (tempfile::TempDir, Vec<Vec<u8>>) = seed_checkpoint();
    }
    SEED.with(|(dir, files)| load_fuzzed(dir.path(), files, input));
});
