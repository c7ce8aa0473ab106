//! Real-time mode: the controller, the motor nodes and the host as three processes.
//!
//! ```text
//!  hil-host / smoothrl serve     hil-controller (controller::run)          hil-motors
//!  host_core::session       <-TCP->  firmware-core executor at 30 Hz  <-CAN->  5 motor nodes
//!  + the simulated world     framing  or servo executor at 600 Hz     vcan0   at 600 Hz
//! ```
//!
//! * **Link.** TCP with the `protocol` framing ([`host_core::session::link`]). The controller connects and sends
//!   `Hello`; the host answers with `protocol::answer_hello`; anything but `Accepted` ends
//!   the connection with a typed error on both sides. Then the host sends `EpisodeStart`,
//!   `Chunk` and `EpisodeEnd`; the controller sends `ChunkRequest`, `ExecReport`, `Fault`,
//!   `EpisodeEnd` (safe stop), `Telemetry` and `Lateness` (its loop's tick lateness, when an
//!   episode stops and at exit).
//! * **Controller** ([`controller`]): one std thread on a monotonic deadline loop at the
//!   frame rate (frame-rate executor, one CAN tick per frame) or at the servo rate (servo
//!   executor, CAN FD or classic); the executor gets the loop's deadline as `now`. It
//!   drives the motor nodes only through CAN frames and learns where the robot is only from
//!   their feedback frames.
//! * **What the controller knows.** Only what it measures: each `ChunkRequest`'s state has
//!   the proprioceptive part filled in ([`PROPRIO_DIMS`]: measured poses from the feedback
//!   frames, end-effector velocities from their differences over a frame) and the rest zero.
//!   The scene (what the cameras see) is the base policy's alone: the simulated policy's
//!   cameras look at the host's plant ([`world::PlantPolicy`]), and what it perceives
//!   reaches the actor and the critic only through its RL token. The request the learner
//!   sees keeps the controller's proprioception.
//! * **Plant** ([`world`]): the task's physics runs host-side, in a world the simulated
//!   base policy (its cameras) and the simulated operator (who watches and labels the
//!   outcome, [`world::PlantWatcher`]) share; the host itself is `host_core::session`. It
//!   is stepped frame by frame
//!   with the actions the controller reports as issued: the hold window `[0, n)` from the
//!   first request's committed region (confirmed by the next request), then every
//!   `ExecReport`'s window. It therefore trails the robot by up to two budgets, which
//!   only delays the host's verdict: the outcome is decided on the plant and sent as
//!   `EpisodeEnd`. The scene part merged into a request is the plant's at the last reported
//!   frame.
//! * **Reset.** Before each episode the host moves the robot to the task's start pose with
//!   a short reset episode (a minimum-jerk move planned from the measured pose), so every
//!   episode starts where its plant does whatever the previous one left.

pub mod controller;
pub mod rt;
pub mod world;

pub use host_core::session::RESET_EPISODE_BASE;

pub use crate::layout::{PROPRIO_DIMS, proprio_state};
