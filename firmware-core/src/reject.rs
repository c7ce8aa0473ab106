//! Typed errors: why the executor could not be built, and why it refused an input.

use crate::limiter::LimitsError;
use protocol::ConfigError;

/// Why an input (a chunk, an episode start or end) was refused. The executor carries on
/// with what it has; each reason has its counter in [`crate::Counters`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum RejectReason {
    /// No episode is running (none started, ended, or aborted by a safe stop).
    NoEpisode,
    /// The input names another episode.
    WrongEpisode {
        /// The running episode.
        expected: u32,
        /// The episode named.
        got: u32,
    },
    /// An episode start names the episode already running.
    SameEpisode(u32),
    /// A chunk value is NaN or infinite.
    NonFinite {
        /// Chunk frame of the first bad value.
        frame: u16,
        /// Dimension of the first bad value.
        dim: u16,
    },
    /// The chunk answers a decision not requested yet.
    FutureSeq {
        /// The latest requested decision (`None` before the first request).
        requested: Option<u32>,
        /// The chunk's decision.
        got: u32,
    },
    /// The chunk's handover frame has passed: it was dropped as late.
    Stale {
        /// The latest requested decision.
        requested: u32,
        /// The chunk's decision.
        got: u32,
    },
    /// A chunk for this decision is already waiting for its handover.
    Duplicate(u32),
    /// `first_frame` is not `seq·n`.
    WrongFirstFrame {
        /// `seq·n`.
        expected: u32,
        /// The chunk's `first_frame`.
        got: u32,
    },
}

/// Why an executor cannot be built. Checked once at construction; nothing after fails.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum SetupError {
    /// The loop configuration is invalid on its own.
    Config(ConfigError),
    /// The configuration's shape differs from the executor's const sizes.
    ShapeMismatch {
        /// Which field differs.
        field: ShapeField,
        /// The configuration's value.
        config: u16,
        /// The executor's const size.
        executor: usize,
    },
    /// The limits or the initial position are unusable.
    Limits(LimitsError),
    /// The servo ratio is zero, or the servo rate overflows.
    ServoRatio,
    /// The CAN output cannot hold one tick's frames.
    CanCapacity {
        /// Frames per tick the layout needs.
        needed: usize,
        /// Frames the output holds.
        capacity: usize,
    },
}

/// A field of [`protocol::LoopConfig`] checked against a const size.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum ShapeField {
    /// `action_dims` vs `D`.
    ActionDims,
    /// `budget_frames` vs `N`.
    Budget,
    /// `horizon_frames` vs `H`.
    Horizon,
}

impl From<ConfigError> for SetupError {
    fn from(e: ConfigError) -> Self {
        Self::Config(e)
    }
}

impl From<LimitsError> for SetupError {
    fn from(e: LimitsError) -> Self {
        Self::Limits(e)
    }
}
