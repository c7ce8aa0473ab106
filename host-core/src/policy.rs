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

/// What [`BasePolicy::submit`] did with a request.
#[derive(Debug, Clone, PartialEq)]
#[allow(
    clippy::large_enum_variant,
    reason = "one per request, moved once: boxing it would buy nothing"
)]
pub enum Submitted {
    /// Answered in the call (a policy that infers in place).
    Done(Result<Inference, PolicyError>),
    /// On its way (a policy server's request is out): the answer comes from
    /// [`BasePolicy::poll`].
    Pending,
}

/// The frozen base policy.
///
/// [`Self::infer`] answers in the call. A policy whose inference is out of process (a
/// policy server) also offers [`Self::submit`] and [`Self::poll`], so that the real-time
/// host session keeps serving its controller (its faults, its safe stop, the chunks of
/// other requests) while a request is out; by default they run [`Self::infer`].
pub trait BasePolicy {
    /// A new episode starts (a simulated policy reseeds; a server may ignore it).
    fn begin(&mut self, _episode: &EpisodeInfo) {}

    /// One inference for `request`.
    fn infer(&mut self, request: &S1ChunkRequest) -> Result<Inference, PolicyError>;

    /// Starts an inference for `request` without waiting for it. At most one is out at a
    /// time: the caller polls it to its answer (or abandons it) before submitting another.
    fn submit(&mut self, request: &S1ChunkRequest) -> Submitted {
        Submitted::Done(self.infer(request))
    }

    /// The answer to the submitted request, once it is there (`None`: still out). A policy
    /// with a deadline answers by it (with its late error past it), so polling ends.
    fn poll(&mut self) -> Option<Result<Inference, PolicyError>> {
        None
    }

    /// The submitted request is not waited for any more (its episode ended): its answer,
    /// if one comes, is discarded.
    fn abandon(&mut self) {}
}

/// A borrowed BasePolicy is one too (a loop can hold the caller's for an episode).
impl<T: BasePolicy + ?Sized> BasePolicy for &mut T {
    fn begin(&mut self, episode: &EpisodeInfo) {
        (**self).begin(episode)
    }
    fn infer(&mut self, request: &S1ChunkRequest) -> Result<Inference, PolicyError> {
        (**self).infer(request)
    }
    fn submit(&mut self, request: &S1ChunkRequest) -> Submitted {
        (**self).submit(request)
    }
    fn poll(&mut self) -> Option<Result<Inference, PolicyError>> {
        (**self).poll()
    }
    fn abandon(&mut self) {
        (**self).abandon()
    }
}
