//! The policy server's request decoder: any bytes a client can send in a WebSocket frame must
//! give a request or a `WireError`, never a panic or an unbounded allocation.
#![no_main]

use libfuzzer_sys::fuzz_target;
use maniflow_serve::wire::{self, NdArray};

fuzz_target!(|bytes: &[u8]| {
    if let Ok(req) = wire::parse_request(bytes) {
        for (key, value) in &req {
            if let Ok(arr) = NdArray::from_value(value, key) {
                let _ = arr.to_f32(key);
            }
        }
    }
});
