//! Everything that can go wrong talking to a policy server, one variant each.

use crate::msgpack::WireError;
use host_core::PolicyError;
use thiserror::Error;

/// The step of opening a connection that its timeout ran out in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OpenStage {
    /// Looking up the server's name.
    Resolve,
    /// The TCP connection.
    Tcp,
    /// The websocket's HTTP upgrade.
    Upgrade,
    /// The server's first frame, its metadata.
    Metadata,
}

impl core::fmt::Display for OpenStage {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(match self {
            Self::Resolve => "name lookup",
            Self::Tcp => "TCP connection",
            Self::Upgrade => "websocket upgrade",
            Self::Metadata => "metadata frame",
        })
    }
}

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
    /// Opening the connection (name lookup, TCP, upgrade and metadata together) took
    /// longer than the connect timeout; `stage` is where it was.
    #[error("policy server: no {stage} within the {timeout_ms} ms connect timeout")]
    OpenTimeout {
        /// Where the time ran out.
        stage: OpenStage,
        /// The connect timeout.
        timeout_ms: u64,
    },
    /// The server's first frame (its metadata) is not msgpack.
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
    /// The server sent a reply while none was owed: it answers out of step with the
    /// requests (two replies to one, say), and the connection is dropped, since no later
    /// reply could be matched to its request.
    #[error(
        "the policy server sent a reply no request was waiting for (out of step); connection dropped"
    )]
    OutOfStep,
    /// A reply split into more websocket frames than the cap.
    #[error("reply split into more than {max} websocket frames")]
    TooFragmented {
        /// The cap ([`crate::stream::MAX_FRAGMENTS`]).
        max: u32,
    },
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
    /// A value beyond the configured magnitude limit (after the configured scale and
    /// offset, for actions): no joint position, no embedding is that large, and such a
    /// value would overflow the learner's arithmetic.
    #[error("reply `{key}` has {value:e} at element {index}, beyond the limit of ±{limit:e}")]
    OutOfRange {
        /// The reply key.
        key: String,
        /// Row-major element index.
        index: usize,
        /// The value.
        value: f32,
        /// The configured limit.
        limit: f32,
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
                | Self::OutOfRange { .. }
                | Self::TooLarge { .. }
                | Self::TooFragmented { .. }
                | Self::OutOfStep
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
