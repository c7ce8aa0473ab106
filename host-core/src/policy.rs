//! The frozen base policy as the host sees it: a request in, a reference chunk out.

use crate::episode_log::EpisodeInfo;
use core::fmt;
use core::time::Duration;
use protocol::{S1Chunk, S1ChunkRequest};

/// One inference: the base policy's chunk `ā`, its RL token and how long it took.
#[derive(Debug, Clone, PartialEq)]
pub struct Inference {
    /// The reference chunk `ā` (frame 0 is the request's frame); its intervention flag is
    /// `None`.
    pub reference: S1Chunk,
    /// The RL token `z`: a fixed-size embedding of what the policy perceives. Empty for a
    /// policy that returns none; the actor and critic then run without it.
    pub token: Vec<f32>,
    /// Time from the request to the answer. A real policy measures it; a simulated one
    /// draws it, and the loop realises it (as a wait or in simulated time).
    pub latency: Duration,
}

/// Why an inference gave no chunk. The controller then goes on with what it has (the
/// previous chunk's tail, then a safe stop).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PolicyError {
    /// The policy answered with something unusable (wrong shape, NaN, a wrong dtype).
    BadReply(String),
    /// The policy is unreachable or did not answer.
    Unavailable(String),
}

impl fmt::Display for PolicyError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::BadReply(why) => write!(f, "base policy reply unusable: {why}"),
            Self::Unavailable(why) => write!(f, "base policy unavailable: {why}"),
        }
    }
}

impl std::error::Error for PolicyError {}

/// The frozen base policy.
pub trait BasePolicy {
    /// A new episode starts (a simulated policy reseeds; a server may ignore it).
    fn begin(&mut self, _episode: &EpisodeInfo) {}

    /// One inference for `request`.
    fn infer(&mut self, request: &S1ChunkRequest) -> Result<Inference, PolicyError>;
}

/// A borrowed BasePolicy is one too (a loop can hold the caller's for an episode).
impl<T: BasePolicy + ?Sized> BasePolicy for &mut T {
    fn begin(&mut self, episode: &EpisodeInfo) {
        (**self).begin(episode)
    }
    fn infer(&mut self, request: &S1ChunkRequest) -> Result<Inference, PolicyError> {
        (**self).infer(request)
    }
}
