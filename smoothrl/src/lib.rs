//! The `smoothrl` tool's library: everything around the learning core (`host-learner`)
//! that turns it into runs a person starts, reads and shares.
//!
//! * [`run`]: a training run, Algorithm 1's two processes on any `host_core::Environment`,
//!   with its folder, checkpoints and resume, evaluation points and report;
//! * [`report`]: a run's report (JSON, CSV, the learning-curve plot);
//! * [`study`]: many runs pooled, with intervals, tables and plots;
//! * [`export`]: a run's replay as a dataset (LeRobotDataset v3.0);
//! * [`record`]: episodes played again from a checkpoint, as recordings for the Rerun
//!   viewer;
//! * [`ladder`]: the checks a learner must pass, from a one-decision task up;
//! * [`serve`]: the real-time host session with the actor in the loop, learning or not;
//! * [`cli`]: the subcommands, which choose the environment (the simulator's tasks, or a
//!   robot behind an openpi policy server) and call the above. The binary only parses
//!   its arguments and calls them.

pub mod cli;
pub mod export;
pub mod fleet;
pub mod ladder;
pub mod record;
pub mod report;
pub mod run;
pub mod serve;
pub mod study;
