//! The replay-buffer reader on a store whose `data/action/.zarray` is arbitrary bytes (the rest
//! of the store valid): an error naming the array, never a panic or a huge allocation.
#![no_main]

use libfuzzer_sys::fuzz_target;
use maniflow::data::loader::synthetic_buffer;
use maniflow::data::ReplayBuffer;

fuzz_target!(|bytes: &[u8]| {
    thread_local! {
        static STORE: tempfile::TempDir = {
            let dir = tempfile::tempdir().unwrap();
            let ends = [10usize, 20];
            ReplayBuffer::write(&dir.path().join("d.zarr"), &ends, &synthetic_buffer(2, 10, 4, 2, 3, 0))
                .unwrap();
            dir
        };
    }
    STORE.with(|dir| {
        let store = dir.path().join("d.zarr");
        std::fs::write(store.join("data/action/.zarray"), bytes).unwrap();
        let _ = ReplayBuffer::open(&store, &[]);
    });
});
