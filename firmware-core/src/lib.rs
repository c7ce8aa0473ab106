//! The real-time executor that sits next to the robot's CAN bus.
//!
//! `no_std`, allocation-free, and driven by time passed in: it never reads a clock.
#![no_std]

// A deliberate std leak, compiled only by the canary build of `cargo xtask test`, which
// checks that the no_std proof really fails when std creeps into this crate.
#[cfg(smoothrl_nostd_canary)]
extern crate std;

pub use protocol::LoopConfig;

/// Episode frame at which decision step `k` requests its chunk: `t_k = k·n` (DESIGN §3).
pub const fn request_frame(config: &LoopConfig, decision: u32) -> u32 {
    decision.saturating_mul(config.budget_frames as u32)
}
