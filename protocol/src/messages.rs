//! Every message between the controller (robot side) and the host (learner side).
//!
//! This module is the one table both sides share (postcard-rpc's habit). Sizes are const
//! generics so other robots fit; the `S1*` aliases are the paper's reference platform.
//! All messages are encoded with postcard (see `WIRE.md` beside this crate).

use crate::auth::{Nonce, Tag};
use crate::config::LoopConfig;
use serde::{Deserialize, Serialize};
use serde_big_array::BigArray;

/// Wire protocol version, checked in the handshake.
pub const PROTOCOL_VERSION: u16 = 2;

/// S1 action dimensions ([`crate::s1::ACTION_DIMS`]).
pub const S1_ACTION_DIMS: usize = crate::s1::ACTION_DIMS;
/// S1 state dimensions sent with each chunk request ([`crate::s1::STATE_DIMS`]).
pub const S1_STATE_DIMS: usize = crate::s1::STATE_DIMS;
/// S1 latency budget `n` in frames ([`crate::s1::BUDGET`]).
pub const S1_BUDGET: usize = crate::s1::BUDGET;
/// S1 base chunk horizon `H` in frames ([`crate::s1::HORIZON`]).
pub const S1_HORIZON: usize = crate::s1::HORIZON;

/// One frame's action: a target for every action dimension.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Action<const D: usize>(#[serde(with = "BigArray")] pub [f32; D]);

impl<const D: usize> Action<D> {
    /// All dimensions zero.
    pub const ZERO: Self = Self([0.0; D]);

    /// Whether every dimension is a finite number (no NaN, no infinity).
    pub fn is_finite(&self) -> bool {
        self.0.iter().all(|x| x.is_finite())
    }
}

/// Proprioceptive state observed at a decision step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct State<const S: usize>(#[serde(with = "BigArray")] pub [f32; S]);

/// Per-dimension smoothness and range limits the executor enforces near the bus.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Limits<const D: usize> {
    /// Lowest allowed position per dimension.
    pub position_min: Action<D>,
    /// Highest allowed position per dimension.
    pub position_max: Action<D>,
    /// Largest |velocity| per dimension, units per second.
    pub velocity_max: Action<D>,
    /// Largest |acceleration| per dimension, units per second².
    pub acceleration_max: Action<D>,
    /// Largest |jerk| per dimension, units per second³.
    pub jerk_max: Action<D>,
}

/// Controller -> host, first message on a connection: who I am and how my loop runs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Hello<const D: usize> {
    /// [`PROTOCOL_VERSION`] of the sender.
    pub version: u16,
    /// The loop timing and shape the controller runs.
    pub config: LoopConfig,
    /// The limits it enforces.
    pub limits: Limits<D>,
    /// The controller's fresh nonce of this connection (the host's challenge answer binds it).
    pub nonce: Nonce,
}

/// Host -> controller, answer to [`Hello`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum HelloReply {
    /// The host runs the same version and configuration.
    Accepted {
        /// [`PROTOCOL_VERSION`] of the host.
        version: u16,
        /// The host's fresh nonce: the controller answers it with its
        /// [`crate::auth::hello_tag`] in [`ControllerMessage::Auth`].
        nonce: Nonce,
    },
    /// The host cannot serve this controller.
    Rejected(HandshakeError),
}

/// Why a handshake failed: a mismatch found at connect, not a wrong number later.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum HandshakeError {
    /// Protocol versions differ.
    VersionMismatch {
        /// The version the host speaks.
        host: u16,
        /// The version the controller sent.
        controller: u16,
    },
    /// The loop configurations differ (dims, budget, horizon or rate).
    ConfigMismatch {
        /// The host's configuration.
        host: LoopConfig,
    },
    /// The controller's configuration is invalid on its own.
    InvalidConfig,
    /// The controller's handshake tag did not verify: it does not hold the host's key.
    Unauthenticated,
    /// The host already serves a controller.
    Busy,
}

/// Controller -> host at decision frame `t_k = k·n`: "send chunk `seq` before frame
/// `frame + n`". `committed` are the `N` actions the controller will issue over
/// `[t_k, t_k + n)` whatever the host answers.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct ChunkRequest<const D: usize, const S: usize, const N: usize> {
    /// Episode the request belongs to.
    pub episode: u32,
    /// Decision step `k`.
    pub seq: u32,
    /// Episode frame `t_k` of the request.
    pub frame: u32,
    /// State observed at `t_k`.
    pub state: State<S>,
    /// The committed region `ã[0, n)`.
    #[serde(with = "BigArray")]
    pub committed: [Action<D>; N],
}

/// How a chunk's execution region was produced.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Intervention {
    /// The policy (base plus actor) alone.
    None,
    /// A human's chunk replaced the policy's.
    Absolute,
    /// A human's delta was added to the policy's chunk.
    Residual,
}

/// Host -> controller: chunk `seq`, `H` frames; frame `i` is episode frame `first_frame + i`.
/// Frames `[0, n)` are committed (already issued), `[n, 2n)` executed, `[2n, H)` the tail.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Chunk<const D: usize, const H: usize> {
    /// Episode the chunk belongs to.
    pub episode: u32,
    /// Decision step `k` this chunk answers.
    pub seq: u32,
    /// Episode frame of chunk frame 0 (`t_k`).
    pub first_frame: u32,
    /// The `H` frames.
    #[serde(with = "BigArray")]
    pub frames: [Action<D>; H],
    /// Whether (and how) a human intervened on this chunk.
    pub intervention: Intervention,
}

/// How many times each limit changed what was commanded over a window.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct ClampCounts {
    /// Position range clamps.
    pub position: u16,
    /// Velocity clamps.
    pub velocity: u16,
    /// Acceleration clamps.
    pub acceleration: u16,
    /// Jerk clamps.
    pub jerk: u16,
}

/// What happened to the chunk a report is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct ReportFlags {
    /// The chunk was not there at its handover frame.
    pub late: bool,
    /// The window was issued from the previous chunk's tail, not from this chunk.
    pub fallback: bool,
    /// The chunk arrived but was rejected (bad input).
    pub rejected: bool,
}

/// Controller -> host after the execution window of chunk `seq`: the `N` actions that
/// were really put on the bus (after limits), so the learner records executed actions.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct ExecReport<const D: usize, const N: usize> {
    /// Episode of the window.
    pub episode: u32,
    /// Decision step `k` whose window `[t_k + n, t_k + 2n)` this reports.
    pub seq: u32,
    /// The issued actions over the window.
    #[serde(with = "BigArray")]
    pub issued: [Action<D>; N],
    /// Clamps applied while issuing them.
    pub clamps: ClampCounts,
    /// Late / fallback / rejected.
    pub flags: ReportFlags,
}

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Outcome {
    /// The task succeeded.
    Success,
    /// The task failed.
    Failure,
    /// The episode was cut short (safe stop, operator, fault).
    Aborted,
}

/// Host -> controller: start an episode; the executor holds until its first chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct EpisodeStart {
    /// New episode number.
    pub episode: u32,
}

/// Either side: the episode is over.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct EpisodeEnd {
    /// Episode that ended.
    pub episode: u32,
    /// Frame at which it ended.
    pub frame: u32,
    /// How it ended.
    pub outcome: Outcome,
}

/// Controller -> host: counters since the controller started.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Telemetry {
    /// Frames issued.
    pub frames: u32,
    /// Chunks handed over on schedule.
    pub handovers: u32,
    /// Chunks that missed their handover frame.
    pub late_chunks: u32,
    /// Chunks rejected as bad input.
    pub rejected_chunks: u32,
    /// Safe stops.
    pub safe_stops: u32,
    /// Clamps of every kind.
    pub clamps: u32,
}

/// What went wrong, reported by the controller.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum FaultKind {
    /// The previous chunk's tail ran out before a new chunk came: safe stop.
    TailExhausted,
    /// Motor feedback stopped or was inconsistent.
    BusFault,
    /// The host's connection was lost.
    HostLost,
}

/// Controller -> host: a fault and the frame it happened at.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Fault {
    /// Episode during which it happened.
    pub episode: u32,
    /// Episode frame.
    pub frame: u32,
    /// What happened.
    pub kind: FaultKind,
}

/// Controller -> host: how late the real-time loop's ticks started against their deadlines,
/// since the controller started. Sent when an episode stops and when the controller exits.
///
/// Lateness of a tick is the time from its deadline on the monotonic clock to the moment
/// its work starts (the loop wakes). Quantiles come from a log-linear histogram, so each is
/// within 1/32 of the true value (exact below 64 µs) and never below it; `max_us` is exact.
/// Values saturate at `u32::MAX`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Lateness {
    /// The loop's tick rate, Hz.
    pub tick_rate_hz: u32,
    /// Ticks measured.
    pub ticks: u32,
    /// Median lateness, µs.
    pub p50_us: u32,
    /// 99th percentile, µs.
    pub p99_us: u32,
    /// 99.9th percentile, µs.
    pub p999_us: u32,
    /// Largest lateness seen, µs.
    pub max_us: u32,
    /// Missed deadlines: ticks that started at or after the next tick's deadline (lateness
    /// of at least one tick period).
    pub missed: u32,
    /// Ticks never run because the loop fell too far behind and skipped ahead.
    pub skipped: u32,
}

/// Every message the controller sends.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum ControllerMessage<const D: usize, const S: usize, const N: usize> {
    /// Handshake.
    Hello(Hello<D>),
    /// Request for the next chunk.
    ChunkRequest(ChunkRequest<D, S, N>),
    /// What was issued over a window.
    ExecReport(ExecReport<D, N>),
    /// Episode over (from the controller's side: safe stop, fault).
    EpisodeEnd(EpisodeEnd),
    /// Counters.
    Telemetry(Telemetry),
    /// A fault.
    Fault(Fault),
    /// Handshake: the controller's proof of the key, answering the host's nonce.
    Auth(Tag),
    /// How late the controller's loop ticks ran (at episode end and at exit).
    Lateness(Lateness),
}

/// Every message the host sends.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum HostMessage<const D: usize, const H: usize> {
    /// Handshake answer.
    HelloReply(HelloReply),
    /// Start an episode.
    EpisodeStart(EpisodeStart),
    /// A chunk.
    Chunk(Chunk<D, H>),
    /// End the episode (task outcome decided by the host).
    EpisodeEnd(EpisodeEnd),
    /// Handshake: the host's proof of the key, after the controller's.
    Auth(Tag),
}

/// [`ChunkRequest`] on the S1 platform.
pub type S1ChunkRequest = ChunkRequest<S1_ACTION_DIMS, S1_STATE_DIMS, S1_BUDGET>;
/// [`Chunk`] on the S1 platform.
pub type S1Chunk = Chunk<S1_ACTION_DIMS, S1_HORIZON>;
/// [`ExecReport`] on the S1 platform.
pub type S1ExecReport = ExecReport<S1_ACTION_DIMS, S1_BUDGET>;
/// [`ControllerMessage`] on the S1 platform.
pub type S1ControllerMessage = ControllerMessage<S1_ACTION_DIMS, S1_STATE_DIMS, S1_BUDGET>;
/// [`HostMessage`] on the S1 platform.
pub type S1HostMessage = HostMessage<S1_ACTION_DIMS, S1_HORIZON>;
