//! Playing a run's episodes again from its checkpoint, for a recording.
//!
//! A training episode is played as the run played it: the same scene (its configuration
//! and seed), the base policy alone if it was a seed episode, else the checkpoint's actor
//! with the exploration noise drawn from the episode's own seed, and the operator
//! watching. It is not the replay's episode of that index: that one was played by the actor
//! of its time, and the simulated operator here starts fresh, without the run's history of
//! recent episodes that balances how often it steps in. An evaluation episode is played as
//! the evaluation plays it: the checkpoint's actor, no noise, nobody intervening.

use super::{ChunkValue, EpisodeRecording, simulator_homes};
use crate::run::{RunError, RunResult, training_actor, training_info};
use hil_sim::host_core::{Environment, EpisodeInfo, EpisodeLog, NoOperator, Operator};
use host_learner::learner::diagnostics::ensemble_q;
use host_learner::learner::transition::transitions_from_log;
use host_learner::learner::{Learner, LearnerError};
use host_learner::net_actor::{NetActor, PolicyNet};
use std::rc::Rc;

/// Which of a run's episodes a number names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EpisodeSet {
    /// Training episode `i` (1-based, the seed episodes included).
    Training,
    /// Episode `i` (1-based) of the run's evaluation set.
    Evaluation,
}

impl EpisodeSet {
    /// Its name in titles and file names.
    pub fn name(self) -> &'static str {
        match self {
            Self::Training => "training",
            Self::Evaluation => "evaluation",
        }
    }
}

/// An episode played again, with the critics' value of each of its chunks.
#[derive(Debug, Clone)]
pub struct PlayedEpisode {
    /// Which episode it is.
    pub info: EpisodeInfo,
    /// Its log.
    pub log: EpisodeLog,
    /// The checkpoint's critics' value of each executed chunk.
    pub values: Vec<ChunkValue>,
}

impl PlayedEpisode {
    /// The recording of it, titled `title`.
    pub fn recording(&self, title: String) -> Result<EpisodeRecording, super::RecordError> {
        EpisodeRecording::from_log(title, &self.log, simulator_homes(), self.values.clone())
    }
}

/// Plays episode `index` of `set` of run `seed` in `env` with `learner`'s actor, and
/// values its chunks with `learner`'s critics. `operator` watches training episodes only.
pub fn play(
    learner: &Learner,
    env: &mut dyn Environment,
    operator: &mut dyn Operator,
    seed: u64,
    set: EpisodeSet,
    index: u32,
) -> RunResult<PlayedEpisode> {
    let config = learner.config();
    let net = Rc::new(PolicyNet::of_learner(learner)?);
    let (info, log) = match set {
        EpisodeSet::Training => {
            if index == 0 {
                return Err(RunError::InvalidRun(
                    "training episodes are numbered from 1".into(),
                ));
            }
            let info = training_info(env, seed, index, config.seed_episodes);
            let mut actor = training_actor(&info, &net, config);
            let log = env.run_episode(&info, &mut actor, operator)?;
            operator.end(&info, log.outcome);
            (info, log)
        }
        EpisodeSet::Evaluation => {
            let episodes = env.evaluation_set(seed);
            let info = index
                .checked_sub(1)
                .and_then(|i| episodes.get(i as usize))
                .copied()
                .ok_or_else(|| {
                    RunError::InvalidRun(format!(
                        "the evaluation set has episodes 1 to {}, not {index}",
                        episodes.len()
                    ))
                })?;
            let mut actor = NetActor::new(Some(Rc::clone(&net)), None);
            (info, env.run_episode(&info, &mut actor, &mut NoOperator)?)
        }
    };
    let (transitions, _) =
        transitions_from_log(&log, learner.shapes(), config.gamma).map_err(LearnerError::from)?;
    let values = ensemble_q(learner, &transitions)?
        .into_iter()
        .zip(&transitions)
        .map(|((q, spread), t)| ChunkValue {
            seq: t.seq,
            frame: t.frame,
            q,
            spread,
        })
        .collect();
    Ok(PlayedEpisode { info, log, values })
}
