//! Something that runs whole episodes for the learner: a simulated robot in process, a
//! real robot behind its controller.

use crate::actor::Actor;
use crate::episode_log::{EpisodeInfo, EpisodeLog};
use crate::operator::Operator;
use core::fmt;

/// Why an episode could not be run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum EnvError {
    /// The episode's configuration is not one of the environment's.
    UnknownConfiguration(u32),
    /// The robot, its controller or the link failed.
    Failed(String),
}

impl fmt::Display for EnvError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::UnknownConfiguration(c) => write!(f, "no task configuration {c}"),
            Self::Failed(why) => write!(f, "episode failed: {why}"),
        }
    }
}

impl std::error::Error for EnvError {}

/// A task on a robot, with its training episodes and its evaluation set.
pub trait Environment {
    /// The task's name (it labels replays, checkpoints and reports).
    fn task(&self) -> &str;

    /// Width of the base policy's RL token (0: it gives none).
    fn token_dims(&self) -> usize;

    /// Training episode `index` (1-based) of a run seeded `run_seed`.
    fn training_episode(&self, run_seed: u64, index: u32) -> EpisodeInfo;

    /// The evaluation set of a run seeded `run_seed`: the same episodes at every point.
    fn evaluation_set(&self, run_seed: u64) -> Vec<EpisodeInfo>;

    /// A second evaluation set of run `run_seed` that is never trained on: the same
    /// configurations with varied resets drawn from seeds no training episode uses (empty:
    /// the environment has none).
    fn held_out_set(&self, _run_seed: u64) -> Vec<EpisodeInfo> {
        Vec::new()
    }

    /// Runs `episode` with `actor` in the loop and `operator` watching.
    fn run_episode(
        &mut self,
        episode: &EpisodeInfo,
        actor: &mut dyn Actor,
        operator: &mut dyn Operator,
    ) -> Result<EpisodeLog, EnvError>;
}
