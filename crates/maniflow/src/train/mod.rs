//! Training: its config section, AdamW with decay groups, cosine schedule with warm-up, EMA of
//! the weights, checkpoints written atomically (with their index and pruning), metrics, plots
//! and progress events, and the loop that ties them together.

pub mod adamw;
pub mod checkpoint;
pub mod config;
pub mod ema;
pub mod events;
pub mod metrics;
pub mod protocol;
pub mod realtime;
pub mod schedule;
pub mod trainer;

pub use checkpoint::{Checkpoint, CheckpointState};
pub use events::{StepLog, TrainEvent};
pub use trainer::{train, StepOutcome, TrainOptions, TrainState, TrainSummary};
