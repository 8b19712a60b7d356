//! What a training run reports while it runs: one [`StepLog`] per optimiser step and the
//! [`TrainEvent`]s the CLI draws its progress bar from (also sent by the checkpoint recovery of
//! a resume).

use std::path::Path;

/// Values logged for one optimiser step.
#[derive(Debug, Clone, PartialEq)]
pub struct StepLog {
    /// Steps taken (after this one).
    pub step: usize,
    /// Epoch of the step (0-based).
    pub epoch: usize,
    /// Total loss.
    pub loss: f64,
    /// The objective's named loss parts (e.g. `flow`, `ct`), in its order.
    pub losses: Vec<(&'static str, f64)>,
    /// Learning rate used.
    pub lr: f64,
    /// Gradient norm before clipping.
    pub grad_norm: f64,
    /// Seconds of training so far.
    pub elapsed_s: f64,
}

/// Progress reported to the caller (the CLI draws a progress bar from it).
#[derive(Debug)]
pub enum TrainEvent<'a> {
    /// Training starts (or resumes at `start_step`).
    Started {
        /// First step of this run.
        start_step: usize,
        /// Last step (exclusive).
        end_step: usize,
        /// Steps per epoch.
        steps_per_epoch: usize,
        /// Trainable parameters.
        n_params: usize,
        /// Training windows.
        n_train: usize,
        /// Validation windows.
        n_val: usize,
    },
    /// A step finished.
    Step(&'a StepLog),
    /// A validation loss was computed.
    Validation {
        /// Step.
        step: usize,
        /// Mean validation loss.
        val_loss: f64,
    },
    /// A closed-loop evaluation finished.
    Evaluation {
        /// Step.
        step: usize,
        /// Euler steps per policy call.
        inference_steps: usize,
        /// Success rate of the EMA policy.
        success_rate: f64,
    },
    /// A checkpoint was written.
    Checkpoint(&'a Path),
    /// Something the user should know, e.g. how a resume recovered an interrupted run.
    Note(String),
}
