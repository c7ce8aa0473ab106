//! The one table of messages shared by the SmoothRL controller and host.
//!
//! `no_std` and allocation-free, so the real-time controller can link it as it is.
#![no_std]

pub mod config;
pub mod messages;

pub use config::{ConfigError, LoopConfig};
pub use messages::*;
