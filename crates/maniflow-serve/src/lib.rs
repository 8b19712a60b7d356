//! # maniflow-serve
//!
//! A policy server speaking the openpi WebSocket protocol, so that a ManiFlow policy can drive a
//! real robot, a Python simulator or any existing openpi client: a metadata frame on connect,
//! then one msgpack observation step in, one msgpack reply (`actions` and `server_timing`) out.
//! Every connection keeps its own observation history; replies carry either the executed part of
//! each chunk or, with temporal ensembling, one smoothed action per request. Requests of many
//! clients are batched into one forward pass ([`batcher`]); `/metrics` exposes the counters.

mod admission;
pub mod batcher;
mod http;
pub mod metrics;
pub mod realtime;
pub mod server;
pub mod session;
pub mod wire;

pub use batcher::BatchConfig;
pub use metrics::Metrics;
pub use server::{PolicyServer, ServerConfig};
pub use session::{Execution, Session};
