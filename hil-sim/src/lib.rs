//! Hardware-in-the-loop simulator: the robot, its tasks and the frozen base policy.
//!
//! The simulated robot, from its physics up to its CAN bus, implementing the host's seam
//! (`host-core`): [`SimBasePolicy`](base_policy::SimBasePolicy) is a
//! [`host_core::BasePolicy`], [`operator::SimOperator`] a [`host_core::Operator`],
//! [`oracle::OracleActor`] a [`host_core::Actor`], and [`environment::SimEnvironment`] (in
//! process) and the real-time mode ([`realtime`]) are where episodes run:
//!
//! * [`rng`], [`clock`]: deterministic randomness from a `u64` seed, simulated time.
//! * [`layout`]: the S1 action / state layout and the 20 trainable dims.
//! * [`geometry`]: vectors, orientations and poses (`nalgebra`); the 6D rotation dims.
//! * [`body`], [`trajectory`]: how the end effectors follow issued frames; keyframed motion.
//! * [`tasks`]: `toss`, `pen-cap`, `box-open` — plants, evaluation sets, success rules.
//! * [`base_policy`]: chunks with the paper's systematic errors and a flow-matching VLA's
//!   sampling faults ([`base_policy::vla_faults`]: spread, roughness, seam mismatch),
//!   latency, the RL token.
//! * [`operator`]: simulated human interventions and their settings; [`oracle`]: the two
//!   ceilings as actors, the ideal bounded correction and the smoothing a residual can do.
//! * [`episode`]: what an episode produced ([`episode::EpisodeRecord`], its seam log) and
//!   success over an evaluation set.
//! * [`environment`]: a task as the learner's environment; [`contextual`]: a one-decision
//!   task with a known best correction, the first check a learner must pass.
//! * [`metrics`]: smoothness per chunk window.
//! * [`bus`], [`motors`]: the CAN bus (in-process, SocketCAN, fault injection) and the
//!   simulated motor nodes on it; the `hil-motors` binary runs the nodes on SocketCAN.
//! * [`reference_loop`]: an idealised in-process schedule (asynchronous or synchronous),
//!   without CAN or limits: the yardstick the real stack is compared against.
//! * [`sim_loop`]: the loop everything uses: the same episode on the real stack, with the
//!   `firmware-core` executor, CAN frames, the motor nodes and the plant in one process.
//! * [`policy_server`]: the simulated base policy behind openpi's websocket protocol
//!   (the `hil-policy-server` binary), for the openpi client.
//! * [`realtime`]: the real-time mode: the controller (`hil-controller`) and the host
//!   (`hil-host`) as processes over TCP, the motor nodes (`hil-motors`) over SocketCAN.
//!
//! Everything runs in simulated time and is bit-for-bit reproducible from its seed.

pub mod base_policy;
pub mod body;
pub mod bus;
pub mod clock;
pub mod contextual;
mod controller_side;
pub mod environment;
pub mod episode;
pub mod geometry;
pub mod lateness;
pub mod layout;
pub mod metrics;
pub mod motors;
pub mod operator;
pub mod oracle;
pub mod policy_server;
pub mod realtime;
pub mod reference_loop;
pub mod rng;
pub mod sim_loop;
mod stage;
pub mod tasks;
pub mod trajectory;

pub use firmware_core;
pub use host_core;
pub use protocol;
