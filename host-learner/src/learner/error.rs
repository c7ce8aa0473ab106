//! The learner's one error type: every fallible path that input (a TOML file, a replay
//! database, a checkpoint, a message) can reach returns it instead of panicking.

use std::path::PathBuf;

/// Why a learner operation failed.
#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    /// A hyper-parameter or shape is out of its valid range.
    #[error("invalid learner setting `{field}`: {reason}")]
    InvalidConfig {
        /// The setting's name as written in the TOML file.
        field: &'static str,
        /// What is wrong with its value.
        reason: String,
    },
    /// The TOML text does not parse into a configuration (unknown keys included).
    #[error("learner configuration {}: {source}", path.display())]
    Toml {
        /// The file, or `<string>` for in-memory text.
        path: PathBuf,
        /// The parser's message, with line and column.
        source: toml::de::Error,
    },
    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file involved.
        path: PathBuf,
        /// The operating system's error.
        source: std::io::Error,
    },
    /// A tensor's or record's size does not match the configured shapes.
    #[error("shape mismatch in {what}: expected {expected} values, got {actual}")]
    Shape {
        /// What was being checked.
        what: String,
        /// The size the shapes imply.
        expected: usize,
        /// The size received.
        actual: usize,
    },
    /// A per-decision record arrived out of order, twice, or off the decision grid.
    #[error("transition record: {0}")]
    Record(String),
    /// The replay store's SQLite database failed.
    #[error("replay store: {0}")]
    Sqlite(#[from] rusqlite::Error),
    /// The replay store holds data this build cannot use (other shapes, a bad blob).
    #[error("replay store: {0}")]
    Replay(String),
    /// libtorch reported an error.
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    /// A checkpoint is malformed or does not fit this learner.
    #[error("checkpoint {}: {reason}", path.display())]
    Checkpoint {
        /// The checkpoint file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
}

/// Shorthand for results of learner operations.
pub type Result<T, E = LearnerError> = std::result::Result<T, E>;
