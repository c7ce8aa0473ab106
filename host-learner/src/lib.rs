//! The SmoothRL host learner: actor–critic ensemble, replay, training and serving, written
//! against the host seam (`host-core`), never against a particular robot or simulator.
//!
//! The `smoothrl` binary (its own crate) chooses the environment and calls this library.

pub mod device;
pub mod episode;
pub mod export;
pub mod learner;
pub mod report;
pub mod serve;
pub mod study;
pub mod train;

pub use device::{DeviceChoice, libtorch_summary};
