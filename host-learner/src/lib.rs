//! The SmoothRL learning core: the residual actor and the REDQ critic ensemble, the
//! learning rule (Eq. 4–5, Algorithm 1) and its update, the replay store and checkpoints,
//! written against the host seam (`host-core`), never against a particular robot or
//! simulator.
//!
//! * [`learner`]: the rule ([`learner::rule`]), its configuration and ablations, the
//!   networks, the update with its backends, replay and checkpoints;
//! * [`net_actor`]: the trained actor in an episode, as the seam's `Actor`, and
//!   [`exploration`], the noise it adds in training episodes;
//! * [`device`]: choosing the libtorch device.
//!
//! Runs, reports, studies, dataset export and serving are the `smoothrl` crate's library,
//! built on this one.

pub mod device;
pub mod exploration;
pub mod learner;
pub mod net_actor;

pub use device::{DeviceChoice, libtorch_summary};
