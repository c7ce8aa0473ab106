//! The episode log: everything an episode produced that the learner may use, in one value.
//!
//! Each decision keeps its request (the state as the actor saw it), the RL token, the
//! reference chunk `ā`, the actor's residual, the chunk that was sent and its intervention
//! flag; the controller's execution reports say what was really issued. Nothing the
//! learner needs travels beside it.

use crate::actor::{ActorError, ResidualChunk};
use core::fmt;
use core::time::Duration;
use protocol::{Intervention, Outcome, S1Chunk, S1ChunkRequest, S1ExecReport};

/// Why an episode is run: it decides who takes part (a simulated operator may sit out the
/// seed episodes; nobody intervenes in an evaluation).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EpisodePhase {
    /// Seeding the replay with the base policy alone.
    Seed,
    /// Online training with the current actor.
    Online,
    /// Evaluation: no operator, no exploration.
    Evaluation,
}

/// How the scene is set up at reset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Reset {
    /// Exactly the configuration's nominal poses (the evaluation set).
    #[default]
    Nominal,
    /// The nominal poses jittered from the episode's seed, as a person resetting the
    /// scene by hand leaves them (training episodes and the held-out evaluation set).
    Varied,
}

/// Which episode to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EpisodeInfo {
    /// Episode number on the link.
    pub episode: u32,
    /// Index of the task configuration (an environment's own numbering).
    pub configuration: u32,
    /// Seed of everything random in the episode.
    pub seed: u64,
    /// Why it runs.
    pub phase: EpisodePhase,
    /// How its scene is set up.
    pub reset: Reset,
}

/// One decision step as the host saw it.
#[derive(Debug, Clone, PartialEq)]
pub struct DecisionEntry {
    /// The request, its state as the actor saw it.
    pub request: S1ChunkRequest,
    /// The RL token (empty: the policy gives none).
    pub token: Vec<f32>,
    /// The base policy's chunk `ā`.
    pub reference: S1Chunk,
    /// The actor's clamped residual (`None`: no actor, or it failed).
    pub residual: Option<ResidualChunk>,
    /// Why the actor gave no residual, if it failed.
    pub actor_error: Option<ActorError>,
    /// The chunk sent to the controller (after actor and operator).
    pub chunk: S1Chunk,
    /// How the execution region was produced.
    pub intervention: Intervention,
    /// Inference latency (`Duration::MAX`: the answer never came).
    pub latency: Duration,
    /// Whether the chunk missed its handover.
    pub late: bool,
}

/// Smoothness of an episode's executed motion: RMS end-effector acceleration and jerk over
/// both arms, and the right end effector's per chunk and at chunk handovers.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ArmSmoothness {
    /// Over both arms and the whole episode, m/s².
    pub rms_acc: f64,
    /// Over both arms and the whole episode, m/s³.
    pub rms_jerk: f64,
    /// The right end effector's RMS acceleration within each chunk window, RMS over the
    /// windows, m/s².
    pub right_chunk_acc: f64,
    /// The same for jerk, m/s³.
    pub right_chunk_jerk: f64,
    /// The right end effector's RMS jerk across chunk handovers (the frames whose third
    /// difference straddles one), m/s³: the chunk-boundary discontinuity.
    pub right_boundary_jerk: f64,
}

/// A whole episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeLog {
    /// Which episode.
    pub info: EpisodeInfo,
    /// How it ended.
    pub outcome: Outcome,
    /// Every decision, in order.
    pub decisions: Vec<DecisionEntry>,
    /// One report per executed window, in order.
    pub reports: Vec<S1ExecReport>,
    /// Action frames issued before the episode ended.
    pub end_frame: u32,
    /// Smoothness of the executed motion, where the environment measures it.
    pub smoothness: Option<ArmSmoothness>,
}

/// Why a log cannot be learned from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LogError {
    /// Decisions out of sequence order.
    DecisionOrder {
        /// Position in the log.
        index: usize,
        /// Its sequence number.
        seq: u32,
    },
    /// The actor failed in a decision.
    Actor {
        /// Its sequence number.
        seq: u32,
        /// Why.
        error: ActorError,
    },
}

impl fmt::Display for LogError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::DecisionOrder { index, seq } => {
                write!(f, "episode log: decision {index} has sequence {seq}")
            }
            Self::Actor { seq, error } => write!(f, "episode log: decision {seq}: {error}"),
        }
    }
}

impl std::error::Error for LogError {}

impl EpisodeLog {
    /// Whether the task succeeded.
    pub fn succeeded(&self) -> bool {
        self.outcome == Outcome::Success
    }

    /// Chunks an operator intervened on.
    pub fn interventions(&self) -> usize {
        self.decisions
            .iter()
            .filter(|d| d.intervention != Intervention::None)
            .count()
    }

    /// Checks that the decisions come in increasing sequence order (a decision whose
    /// inference gave no chunk is missing; its window is the controller's fallback) and
    /// that the actor never failed: a failed actor is an error to report, not a
    /// base-policy episode to learn from.
    pub fn check(&self) -> Result<(), LogError> {
        let mut previous: Option<u32> = None;
        for (index, d) in self.decisions.iter().enumerate() {
            let seq = d.request.seq;
            if previous.is_some_and(|p| seq <= p) {
                return Err(LogError::DecisionOrder { index, seq });
            }
            previous = Some(seq);
            if let Some(error) = &d.actor_error {
                return Err(LogError::Actor {
                    seq,
                    error: error.clone(),
                });
            }
        }
        Ok(())
    }
}
