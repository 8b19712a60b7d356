//! Demonstration data: dataset sources (zarr replay buffers as DP3 / ManiFlow write them), the sequence sampler
//! with its padding rules, the normaliser, point-cloud preprocessing and the background batch
//! loader (SPEC section 5).

pub mod config;
pub mod depth_camera;
pub mod image;
pub mod lerobot;
pub mod loader;
pub mod normalizer;
pub mod pointcloud;
pub mod replay_buffer;
pub mod sampler;
pub mod source;
mod zarr_read;
mod zarr_write;

pub use loader::{Batch, BatchLoader, TrainingData};
pub use normalizer::{ChannelNormalizer, Normalizer};
pub use replay_buffer::{ArrayF32, ArrayU8, ReplayBuffer};
pub use sampler::{SequenceSampler, Window};
pub use source::{
    describe_dataset, open_dataset, ArraySummary, DatasetSource, DatasetSummary, ZarrSource,
};
