//! Training: AdamW with decay groups, cosine schedule with warm-up, EMA of the weights,
//! checkpoints written atomically, metrics and plots, and the loop that ties them together.

pub mod adamw;
pub mod checkpoint;
pub mod config;
pub mod ema;
pub mod metrics;
pub mod plot;
pub mod protocol;
pub mod schedule;
pub mod trainer;

pub use checkpoint::{Checkpoint, CheckpointState};
pub use trainer::{
    train, StepLog, StepOutcome, TrainEvent, TrainOptions, TrainState, TrainSummary,
};
