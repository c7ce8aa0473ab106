//! The learning core: the paper's chunk-level actor–critic under asynchronous execution
//! (§3.3–3.4, Algorithm 1).
//!
//! * [`rule`]: the learning rule in one place, the TD target with the chunk-skip discount
//!   `γ^{2n}`, REDQ's subset minimum and TD3's target smoothing, and Eq. 5 with the
//!   value-gradient truncation: what training runs;
//! * [`config`]: hyper-parameters (TOML), checked once into a [`ValidConfig`], and shapes;
//! * [`ablation`]: the named changes to the method, applied to the keys before they are
//!   checked;
//! * [`nets`]: the residual actor and the batched REDQ critic ensemble;
//! * [`backend`]: how the rule's steps are computed, through autograd or by hand on the
//!   CPU, split over threads, with Adam as one fused pass;
//! * [`update`]: the [`Learner`] and its schedule (`G` critic iterations per episode, actor
//!   and targets every `D`-th);
//! * [`transition`]: transitions from per-decision records and execution reports;
//! * [`batch`]: a batch of transitions as tensors;
//! * [`replay`]: the crash-safe SQLite replay store;
//! * [`checkpoint`]: atomic checkpoints of the whole learning state;
//! * [`rng`] and [`seeds`]: the seeded random streams and the salts that separate them.

pub mod ablation;
pub mod backend;
pub mod batch;
pub mod checkpoint;
pub mod config;
pub mod diagnostics;
pub mod error;
pub mod nets;
pub mod replay;
pub mod rng;
pub mod rule;
pub mod seeds;
#[cfg(test)]
mod test_support;
/// Transitions are built in `host-core`, where the episode log lives (no libtorch).
pub use host_core::transition;
pub mod update;

pub use ablation::{Ablation, TrainingConditions};
pub use batch::Batch;
pub use config::{
    CommittedInput, CriticActions, LearnerConfig, Shapes, SmoothnessOf, UpdateUnit, ValidConfig,
};
pub use error::{LearnerError, Result};
pub use replay::{
    ActorVersion, EpisodeId, EpisodeMeta, EpisodeRecord, Integrity, Origin, ReplayStore,
    StoreCheck, check_store,
};
pub use rng::LearnerRng;
pub use rule::{ActorWeights, Rule};
pub use transition::{Decision, Transition, TransitionBuilder, WindowReport};
pub use update::{ActorStats, Counters, CriticStats, IterationStats, Learner};
