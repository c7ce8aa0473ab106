//! The one table of messages shared by the SmoothRL controller and host, their framing on
//! byte streams, the versioned handshake and the CAN layout of joint setpoints and feedback.
//!
//! `no_std` and allocation-free, so the real-time controller can link it as it is. Nothing
//! here panics on input: every decoder returns a typed error. The wire format is specified
//! in `WIRE.md` beside this crate.
#![no_std]

pub mod auth;
pub mod can;
pub mod config;
pub mod framing;
pub mod handshake;
pub mod messages;
pub mod s1;

pub use auth::{AuthError, Key, Nonce, Role, SessionKeys, Tag};
pub use can::{CanFrame, CanLayout, CanMode, SequenceTracker};
pub use config::{ConfigError, LoopConfig};
pub use framing::{FrameDecoder, FrameError, decode_frame, encode};
pub use handshake::{answer_hello, check_reply};
pub use messages::*;
