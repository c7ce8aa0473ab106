//! The real-time executor that sits next to the robot's CAN bus.
//!
//! `no_std`, allocation-free, and driven by time passed in: it never reads a clock. Every
//! size is a const generic checked once at construction ([`Executor::new`]); after that
//! nothing panics on input: bad chunks are refused with a typed [`RejectReason`] and a
//! counter, and the executor carries on with what it has.
//!
//! - [`executor`]: the budgeted handover schedule of the timing model (`docs/timing.md`) at the frame rate, the tail
//!   fallback and the safe stop; [`S1Executor`] for the paper's platform.
//! - [`limiter`] and [`braking`]: position, velocity, acceleration and jerk limits that
//!   hold for any command sequence, at a cost bounded by the code (closed forms and a
//!   fixed number of Newton steps); `reference` (feature `reference`) the bisecting
//!   algorithm it replaced, for the tests and benchmarks.
//! - [`servo`], [`interpolate`], [`can_out`]: servo-rate interpolation, limiting and CAN
//!   packing; [`S1ServoExecutor`].
//! - [`counters`]: telemetry; [`time`]: `Instant`, `Duration` and the fixed-rate clock.
//! - `adversary` (feature `adversary`): a hostile host that drives the executor, the
//!   stream its worst ticks are measured on, on a workstation and on a microcontroller.
#![no_std]
#![warn(clippy::indexing_slicing, clippy::expect_used, clippy::panic)]
#![cfg_attr(test, allow(clippy::unwrap_used, clippy::indexing_slicing))]

// A deliberate std leak, compiled only by the canary build of `cargo xtask test`, which
// checks that the no_std proof really fails when std creeps into this crate.
#[cfg(smoothrl_nostd_canary)]
extern crate std;

#[cfg(feature = "adversary")]
pub mod adversary;
pub mod braking;
pub mod can_out;
pub mod counters;
pub mod executor;
mod fmath;
pub mod interpolate;
pub mod limiter;
#[cfg(any(test, feature = "reference"))]
pub mod reference;
pub mod reject;
pub mod servo;
pub mod time;

pub use can_out::CanOutput;
pub use counters::Counters;
pub use executor::{Event, Executor, Issued, Output, Phase, S1Executor, Source};
pub use limiter::{Clamp, Kinematics, Limiter, LimitsError};
pub use protocol::LoopConfig;
pub use reject::{RejectReason, SetupError};
pub use servo::{S1ServoExecutor, ServoExecutor, ServoOutput};
pub use time::{Duration, Instant, Ticker};

/// Episode frame at which decision step `k` requests its chunk: `t_k = k·n` (`docs/timing.md`).
pub const fn request_frame(config: &LoopConfig, decision: u32) -> u32 {
    decision.saturating_mul(config.budget_frames as u32)
}
