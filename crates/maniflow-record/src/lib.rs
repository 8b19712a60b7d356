//! Recordings people watch instead of reading JSON: one Rerun `.rrd` file per evaluated
//! episode ([`EpisodeRecorder`], fed by the rollout as a
//! [`maniflow::rollout::RolloutObserver`]), one for a dataset's episodes ([`record_dataset`]),
//! and animated GIFs from camera frames ([`write_gif`]) for people without the viewer.
//!
//! Entity layout (the same for rollouts and datasets, under `episode_<k>/` in a dataset file):
//! `observation/<feature>` (a point cloud as `Points3D` with its colours, an image as `Image`, a
//! vector as one `Scalars` series per component, `observation/<feature>/<i>`),
//! `action/<i>` (executed or recorded actions), `action/target` (where the action sends the
//! end effector, in 3-D, where the action space allows: [`ActionSpace`]), `policy/chunk` (the
//! predicted chunk drawn as a 3-D path), `policy/latency_ms`, `success`, `instruction`; the
//! timeline is `step` (control steps; `frame` in a dataset).

mod dataset;
mod episode;
mod frame;
mod gif;

pub use dataset::record_dataset;
pub use episode::{EpisodeRecorder, RecordedEpisode};
pub use frame::ActionSpace;
pub use gif::write_gif;

use std::path::PathBuf;

/// Why a recording could not be written.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// A file or folder could not be created or written.
    #[error("{path}: {reason}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// What failed.
        reason: String,
    },
    /// A feature has a shape the recording cannot show.
    #[error("feature `{name}` has shape {shape:?}, which a recording cannot show ({expected})")]
    Feature {
        /// Feature (dataset key) name.
        name: String,
        /// Its shape (one frame, or the whole array for a dataset).
        shape: Vec<usize>,
        /// What a recording shows.
        expected: String,
    },
    /// An episode that is not there.
    #[error("episode {index} is beyond the dataset {path}, which holds {episodes} episodes (0..={last})", last = .episodes.saturating_sub(1))]
    Episode {
        /// The dataset.
        path: PathBuf,
        /// The episode asked for.
        index: usize,
        /// Episodes in the dataset.
        episodes: usize,
    },
}

/// Result of this crate.
pub type Result<T> = std::result::Result<T, RecordError>;

/// An I/O error naming `path`.
pub(crate) fn io_err(path: impl Into<PathBuf>, e: impl std::fmt::Display) -> RecordError {
    RecordError::Io {
        path: path.into(),
        reason: e.to_string(),
    }
}
