//! # maniflow
//!
//! A Rust implementation of ManiFlow ("ManiFlow: A General Robot Manipulation Policy via
//! Consistency Flow Training", CoRL 2025) on Burn: a DiT-X transformer velocity network trained
//! jointly by flow matching and continuous-time consistency, so that 1-2 Euler steps give good
//! action chunks.
//!
//! Modules, in the order data flows through them:
//! - [`features`]: the observation features a config declares (name, kind, shape, dataset key);
//! - [`data`]: zarr replay buffers, sequence windows, normaliser, point-cloud preprocessing,
//!   background batches;
//! - [`nn`]: DiT-X and its blocks, embeddings, the point-cloud encoder;
//! - [`flow`]: time samplers, the consistency flow objective, Euler sampling;
//! - [`policy`]: encoder + network + normaliser + config, `predict`;
//! - [`rollout`]: the environment interface, observation history, closed-loop evaluation;
//! - [`train`]: AdamW with decay groups, cosine warm-up schedule, EMA, checkpoints, metrics, the
//!   training loop;
//! - [`weights`] and [`reference`]: named tensors in safetensors, and the conversion of the
//!   authors' PyTorch state_dict.
//!
//! Everything is backend-independent: the device (`Device::flex()` on CPU, `Device::cuda(0)`
//! with the `cuda` feature) is chosen at run time.

pub mod checks;
pub mod config;
pub mod data;
pub mod encoders;
pub mod error;
pub mod features;
pub mod flow;
pub mod nn;
pub mod plot;
pub mod policy;
pub mod reference;
pub mod rng;
pub mod rollout;
pub mod train;
pub mod weights;

pub use config::Config;
pub use error::{Error, Result};
pub use policy::{Observation, Policy, PolicyNet, Prediction};
