//! Typed errors of the library. Every variant carries the file, key or shape that was wrong.

use std::path::PathBuf;

/// Everything that can go wrong in the library, with the offending input named.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A configuration key holds a value that is out of range or inconsistent.
    #[error("invalid config value for `{key}`: {reason}")]
    Config {
        /// Dotted key, e.g. `model.n_head`.
        key: String,
        /// What was expected.
        reason: String,
    },
    /// A TOML file or `--set` override could not be parsed into the config.
    #[error("cannot parse config {source_name}: {message}")]
    ConfigParse {
        /// File path or `--set` expression.
        source_name: String,
        /// Parser message (names the key).
        message: String,
    },
    /// A dataset on disk is malformed: missing key, wrong dtype, wrong shape, NaN.
    #[error("dataset {path}: {reason}")]
    Dataset {
        /// The dataset (or array inside it).
        path: PathBuf,
        /// What was wrong and what was expected.
        reason: String,
    },
    /// A tensor file (weights, observations, noise) is malformed or does not match.
    #[error("tensor file {path}: {reason}")]
    TensorFile {
        /// The safetensors file.
        path: PathBuf,
        /// What was wrong and what was expected.
        reason: String,
    },
    /// A training metrics file (`metrics.jsonl`) holds something other than metrics records.
    #[error("metrics file {path}: {reason}")]
    Metrics {
        /// The file.
        path: PathBuf,
        /// Which line, and what is wrong with it.
        reason: String,
    },
    /// A checkpoint folder is incomplete or inconsistent.
    #[error("checkpoint {path}: {reason}")]
    Checkpoint {
        /// The checkpoint folder or a file in it.
        path: PathBuf,
        /// What was wrong.
        reason: String,
    },
    /// A shape did not match what the config requires.
    #[error("shape mismatch for `{name}`: expected {expected}, got {got:?}")]
    Shape {
        /// Name of the input (e.g. `point_cloud`).
        name: String,
        /// Expected shape, in words.
        expected: String,
        /// Actual shape.
        got: Vec<usize>,
    },
    /// A closed-loop evaluation could not run.
    #[error("evaluation in `{env}` failed: {reason}")]
    Evaluation {
        /// Environment name.
        env: String,
        /// What went wrong.
        reason: String,
    },
    /// A value that must be finite is not (NaN noise or weights, a degenerate normaliser): the
    /// result is refused rather than sent to a robot.
    #[error("non-finite `{name}`: {reason}")]
    NonFinite {
        /// What holds the value, e.g. `action` or `noise`.
        name: String,
        /// Where, and the likely cause.
        reason: String,
    },
    /// The background data thread could not produce a batch.
    #[error("data loader thread failed: {reason}")]
    Loader {
        /// Its panic message or why it stopped.
        reason: String,
    },
    /// A language feature cannot get its instruction embedding: no instruction given, no
    /// text encoder attached, or one whose width does not match the feature.
    #[error("language feature `{name}`: {reason}")]
    Language {
        /// The feature name (e.g. `instruction`).
        name: String,
        /// What is missing or wrong.
        reason: String,
    },
    /// A chart to draw holds a value it cannot show (a non-finite bar, an interval that does
    /// not contain its value, no bars at all).
    #[error("chart field `{field}`: {reason}")]
    Chart {
        /// The field, e.g. `bars[2].hi`.
        field: String,
        /// What is wrong and what was expected.
        reason: String,
    },
    /// An I/O error on a named path.
    #[error("{path}: {source}")]
    Io {
        /// The path being read or written.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
}

impl Error {
    /// Wraps an I/O error with the path it happened on.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }

    /// A config error naming `key`.
    pub fn config(key: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::Config {
            key: key.into(),
            reason: reason.into(),
        }
    }
}

/// Result type of the library.
pub type Result<T, E = Error> = std::result::Result<T, E>;
