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
    /// libtorch reported an error. Its display is the first line of libtorch's message:
    /// the C++ backtrace that follows is dropped (and the error carries no source, so
    /// an error chain does not print it either).
    #[error("libtorch: {}", first_line(&.0.to_string()))]
    Torch(tch::TchError),
    /// A value that must be finite is NaN or infinite (a transition's field, a weight).
    #[error("non-finite value {value} in {what}")]
    NonFinite {
        /// Where it was found.
        what: String,
        /// The value (NaN or an infinity).
        value: f32,
    },
    /// A file's SHA-256 is not the one its manifest records.
    #[error("{}: SHA-256 {actual} does not match the recorded {expected}", path.display())]
    Checksum {
        /// The file.
        path: PathBuf,
        /// The digest the manifest records (hex).
        expected: String,
        /// The digest of the file's bytes (hex).
        actual: String,
    },
    /// The replay store's database is damaged (its integrity check failed); nothing is
    /// appended to it.
    #[error("replay store {} is damaged: {report}", path.display())]
    ReplayDamaged {
        /// The database file.
        path: PathBuf,
        /// What SQLite's integrity check reported (its first lines).
        report: String,
    },
    /// A value in the replay store is not what its checksum says (or an episode's rows
    /// are inconsistent): the store is refused and nothing is appended to it.
    #[error("replay store {} is damaged: {place}: {report}; nothing is appended to it", path.display())]
    ReplayContent {
        /// The database file.
        path: PathBuf,
        /// The episode (or row) involved.
        place: crate::learner::replay::Place,
        /// What does not match.
        report: String,
    },
    /// The replay store was written without checksums (before format 2): its contents
    /// cannot be proven, so it is not appended to.
    #[error(
        "replay store {} was written without checksums (an earlier format): it is not \
         appended to; exports still read it, and a new run folder starts a new store",
        path.display()
    )]
    ReplayUnverifiable {
        /// The database file.
        path: PathBuf,
    },
    /// A checkpoint is malformed or does not fit this learner.
    #[error("checkpoint {}: {reason}", path.display())]
    Checkpoint {
        /// The checkpoint file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
}

impl From<host_core::transition::TransitionError> for LearnerError {
    fn from(e: host_core::transition::TransitionError) -> Self {
        use host_core::transition::TransitionError as T;
        match e {
            T::InvalidShape { field, reason } => Self::InvalidConfig { field, reason },
            T::Shape {
                what,
                expected,
                actual,
            } => Self::Shape {
                what,
                expected,
                actual,
            },
            T::Record(reason) => Self::Record(reason),
            T::NonFinite { what, value } => Self::NonFinite { what, value },
        }
    }
}

impl From<tch::TchError> for LearnerError {
    fn from(e: tch::TchError) -> Self {
        Self::Torch(e)
    }
}

/// The first non-empty line of a (libtorch) message, without the C++ backtrace frames
/// libtorch appends.
pub fn first_line(message: &str) -> &str {
    let line = message
        .lines()
        .map(str::trim)
        .find(|l| !l.is_empty())
        .unwrap_or("");
    // libtorch's backtrace sometimes follows on the same line.
    match line.find(" Exception raised from ") {
        Some(at) => line[..at].trim_end(),
        None => line,
    }
}

/// Shorthand for results of learner operations.
pub type Result<T, E = LearnerError> = std::result::Result<T, E>;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_libtorch_error_shows_its_first_line_only() {
        let message = "PytorchStreamReader failed reading zip archive: failed finding central \
                       directory\nException raised from valid at ../caffe2/serialize/inline_container.cc:236 \
                       (most recent call first):\nframe #0: c10::Error::Error(...) + 0x9c \
                       (0x7f in libc10.so)\nframe #1: ...";
        let err = LearnerError::from(tch::TchError::Torch(message.to_owned()));
        let shown = err.to_string();
        assert_eq!(
            shown,
            "libtorch: Internal torch error: PytorchStreamReader failed reading zip archive: failed finding central \
             directory"
        );
        assert!(std::error::Error::source(&err).is_none());
    }
}
