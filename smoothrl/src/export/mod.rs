//! Exports of a run's replay store into formats other tools read.
//!
//! * [`lerobot`]: a LeRobotDataset v3.0 folder (parquet, no videos), one row per control
//!   frame (`smoothrl export --format lerobot`).

pub mod lerobot;
