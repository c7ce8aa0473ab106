//! The residual an ideal learner would find, as an [`Actor`]: the base policy's systematic
//! error for each decision, within the bound. It shows that the correction is reachable by
//! a bounded residual over execution regions.

use crate::base_policy::SimBasePolicy;
use crate::layout::TRAINABLE_DIMS;
use crate::rng::{SimRng, Stream};
use crate::tasks::{Plant, Task, TaskConfig, TaskKind};
use host_core::{Actor, ActorError, DecisionInput, EpisodeInfo, ResidualChunk};

/// The oracle: it runs its own copy of the episode's simulated base policy (same seed,
/// same requests, so the same perceived scene) and returns `ideal − base` on the trainable
/// dims.
#[derive(Debug, Clone)]
pub struct OracleActor {
    kind: TaskKind,
    policy: Option<SimBasePolicy>,
}

impl OracleActor {
    /// The oracle for `kind`'s episodes.
    pub fn new(kind: TaskKind) -> Self {
        Self { kind, policy: None }
    }
}

impl Actor for OracleActor {
    fn begin(&mut self, episode: &EpisodeInfo) {
        // The oracle is privileged: it sees the episode's scene as the loop builds it.
        let config =
            TaskConfig::new(self.kind, episode.configuration as usize).with_reset(episode.reset);
        let task = Task::new(config, &mut SimRng::new(episode.seed, Stream::Task));
        let mut policy = SimBasePolicy::new(self.kind, episode.seed);
        policy.see(&task.observe());
        self.policy = Some(policy);
    }

    fn residual(&mut self, input: &DecisionInput<'_>) -> Result<ResidualChunk, ActorError> {
        let policy = self
            .policy
            .as_mut()
            .ok_or_else(|| ActorError("the oracle was not told the episode".to_owned()))?;
        // Keeps the copy's perception and noise streams in step with the loop's policy.
        let _ = policy.infer(input.request);
        let correction = policy.oracle_correction(input.request);
        let mut out = ResidualChunk::ZERO;
        for (i, row) in out.0.iter_mut().enumerate() {
            for (j, &d) in TRAINABLE_DIMS.iter().enumerate() {
                row[j] = correction[i].0[d];
            }
        }
        Ok(out.clamped())
    }
}
