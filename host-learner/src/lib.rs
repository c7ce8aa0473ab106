//! The SmoothRL host learner: base-policy clients, actor–critic ensemble, replay, training.
//!
//! The `smoothrl` binary only parses arguments and calls into this library.

pub mod cli;
pub mod device;
pub mod episode;
pub mod learner;
pub mod report;
pub mod serve;
pub mod train;

pub use device::{DeviceChoice, libtorch_summary};
