//! Everything that can go wrong talking to a policy server, one variant each.

use crate::msgpack::WireError;
use host_core::PolicyError;
use thiserror::Error;

/// Why an inference through the server gave no chunk.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum OpenpiError {
    /// The configuration or URL cannot work.
    #[error("{0}")]
    Config(String),
    /// No TCP connection, or the websocket upgrade failed.
    #[error("cannot connect to {url}: {why}")]
    Connect {
        /// The server.
        url: String,
        /// What failed.
        why: String,
    },
    /// Waiting before the next connection attempt (backoff after a loss).
    #[error("reconnecting to the policy server in {wait_ms} ms")]
    Backoff {
        /// Time left before the next attempt.
        wait_ms: u64,
    },
    /// The server's first frame (its metadata) did not come, or is not msgpack.
    #[error("policy server metadata: {0}")]
    Metadata(String),
    /// The server sent a text frame: openpi's server sends the policy's traceback so,
    /// then closes the connection with code 1011.
    #[error("policy server error:\n{text}")]
    Server {
        /// The server's text (a Python traceback from openpi's server).
        text: String,
    },
    /// The server closed the connection.
    #[error("policy server closed the connection (code {code:?}{})", if reason.is_empty() { String::new() } else { format!(": {reason}") })]
    Closed {
        /// The close code, if the server sent one.
        code: Option<u16>,
        /// The close reason.
        reason: String,
    },
    /// No reply within the deadline (the latency budget); it is not used when it comes.
    #[error("no reply within the {deadline_ms} ms deadline (late; not used)")]
    Late {
        /// The deadline.
        deadline_ms: u64,
    },
    /// Earlier requests are still unanswered: the server has stopped answering, and the
    /// connection is dropped.
    #[error("the policy server left {0} requests unanswered; connection dropped")]
    Unresponsive(u32),
    /// A reply frame above the configured size cap.
    #[error("reply frame larger than {max} bytes")]
    TooLarge {
        /// The cap (`max_reply_bytes`).
        max: usize,
    },
    /// Reading or writing the socket failed.
    #[error("policy server connection: {0}")]
    Io(String),
    /// The reply is not msgpack, not a map, or has a malformed numpy value.
    #[error("reply is malformed: {0}")]
    Malformed(String),
    /// A numpy value in the reply is malformed (length, shape, dtype string).
    #[error("reply `{key}`: {error}")]
    BadArray {
        /// The reply key.
        key: String,
        /// What is wrong.
        error: WireError,
    },
    /// The reply has no actions.
    #[error("reply has no `{key}`")]
    MissingActions {
        /// The configured actions key.
        key: String,
    },
    /// A value that must be a numpy array is something else.
    #[error("reply `{key}` is not a numpy array")]
    NotAnArray {
        /// The reply key.
        key: String,
    },
    /// An array of a dtype that is not a float.
    #[error("reply `{key}` has dtype {dtype}; a float array is needed")]
    WrongDtype {
        /// The reply key.
        key: String,
        /// Its dtype string.
        dtype: String,
    },
    /// An array of the wrong shape.
    #[error("reply `{key}` has shape {shape:?}; expected {expected}")]
    WrongShape {
        /// The reply key.
        key: String,
        /// Its shape.
        shape: Vec<usize>,
        /// What was expected.
        expected: String,
    },
    /// A NaN or infinite value (after the configured scale and offset, for actions).
    #[error("reply `{key}` has a non-finite value at element {index}")]
    NonFinite {
        /// The reply key.
        key: String,
        /// Row-major element index.
        index: usize,
    },
}

impl OpenpiError {
    /// Whether the server answered, but with something unusable (as opposed to not
    /// answering usefully at all).
    pub fn is_bad_reply(&self) -> bool {
        matches!(
            self,
            Self::Malformed(_)
                | Self::BadArray { .. }
                | Self::MissingActions { .. }
                | Self::NotAnArray { .. }
                | Self::WrongDtype { .. }
                | Self::WrongShape { .. }
                | Self::NonFinite { .. }
                | Self::TooLarge { .. }
        )
    }
}

impl From<OpenpiError> for PolicyError {
    fn from(e: OpenpiError) -> Self {
        if e.is_bad_reply() {
            PolicyError::BadReply(e.to_string())
        } else {
            PolicyError::Unavailable(e.to_string())
        }
    }
}
