//! Hardware-in-the-loop simulator: the robot, its CAN bus and the frozen base policy.
//!
//! The plant, motor nodes, tasks and simulated policy are built on top of this crate's
//! bus and clock; see DESIGN §5.

pub use firmware_core;
pub use protocol;
