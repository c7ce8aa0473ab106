//! The learning core: the paper's chunk-level actor–critic under asynchronous execution
//! (§3.3–3.4, Algorithm 1).
//!
//! * [`config`]: hyper-parameters (TOML) and shapes;
//! * [`nets`]: the residual actor and the batched REDQ critic ensemble;
//! * [`losses`]: the TD target and Eq. 5 with value-gradient truncation;
//! * `by_hand`: one member's forward and backward written out over CPU memory (the
//!   learner's passes on the CPU);
//! * `parallel`: the critics' per-member work split over CPU threads;
//! * `simd`: loops compiled for AVX-512 or AVX2 where the CPU has them;
//! * [`update`]: the [`Learner`] and its schedule (`G` critic iterations per episode, actor
//!   and targets every `D`-th);
//! * [`transition`]: transitions from per-decision records and execution reports;
//! * [`replay`]: the crash-safe SQLite replay store;
//! * [`checkpoint`]: atomic checkpoints of the whole learning state.

pub mod batch;
mod by_hand;
pub mod checkpoint;
pub mod config;
pub mod error;
pub mod losses;
pub mod nets;
pub mod optim;
mod parallel;
pub mod replay;
pub mod rng;
mod simd;
#[cfg(test)]
mod test_support;
/// Transitions are built in `host-core`, where the episode log lives (no libtorch).
pub use host_core::transition;
pub mod update;

pub use batch::Batch;
pub use config::{CommittedInput, CriticActions, LearnerConfig, Shapes};
pub use error::{LearnerError, Result};
pub use replay::{
    EpisodeId, EpisodeMeta, EpisodeRecord, Integrity, ReplayStore, StoreCheck, check_store,
};
pub use rng::LearnerRng;
pub use transition::{Decision, Transition, TransitionBuilder, WindowReport};
pub use update::{ActorStats, Counters, CriticStats, IterationStats, Learner};
