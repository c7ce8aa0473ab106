//! Algorithm 1's process 1, the rollout: each training episode in the environment with
//! the newest published actor (the base policy alone while seeding), its transitions
//! built from the controller's execution reports and appended to the replay whole.

use super::observer::TrainingEpisode;
use super::trainer::TrainerLink;
use super::{RunResult, Waiting, while_waiting};
use host_core::{Environment, EpisodeInfo, EpisodePhase, Operator};
use host_learner::exploration::Exploration;
use host_learner::learner::seeds::EXPLORATION_NOISE;
use host_learner::learner::transition::transitions_from_log;
use host_learner::learner::{
    EpisodeId, EpisodeMeta, LearnerError, LearnerRng, ReplayStore, Shapes, ValidConfig,
};
use host_learner::net_actor::{ActorSnapshot, NetActor, PolicyNet};
use std::rc::Rc;

/// Training episode `index` of run `seed`, phased as seeding or online.
pub fn training_info(
    env: &dyn Environment,
    seed: u64,
    index: u32,
    seed_episodes: u32,
) -> EpisodeInfo {
    let mut info = env.training_episode(seed, index);
    info.phase = if index > seed_episodes {
        EpisodePhase::Online
    } else {
        EpisodePhase::Seed
    };
    info
}

/// The actor of a training episode: the base policy alone while seeding (`net` is then
/// ignored), else `net` with the exploration noise the learner's configuration asks for,
/// drawn from the episode's own seed, so that the episode played again draws it again.
pub fn training_actor(info: &EpisodeInfo, net: &Rc<PolicyNet>, config: &ValidConfig) -> NetActor {
    if info.phase == EpisodePhase::Seed {
        return NetActor::new(None, None);
    }
    let noise_std = (config.exploration_noise * config.correction_bound) as f32;
    let noise = (noise_std > 0.0).then(|| {
        Exploration::new(
            LearnerRng::from_seed(info.seed ^ EXPLORATION_NOISE),
            noise_std,
            config.exploration_correlation_frames as f32,
        )
    });
    NetActor::new(Some(Rc::clone(net)), noise)
}

/// Process 1's own state: its copy of the actor and what it needs to run an episode.
pub(super) struct Rollout {
    pub(super) net: Rc<PolicyNet>,
    pub(super) shapes: Shapes,
    pub(super) config: ValidConfig,
    pub(super) task: String,
    pub(super) seed: u64,
}

impl Rollout {
    /// Runs training episode `index` in `env` (base policy alone while seeding, else the
    /// newest published actor), and appends it to the replay. Returns its row and how it
    /// went.
    pub(super) async fn episode(
        &mut self,
        index: u32,
        link: &mut TrainerLink,
        env: &mut dyn Environment,
        operator: &mut dyn Operator,
        replay: &mut ReplayStore,
        waiting: Waiting<'_>,
    ) -> RunResult<(EpisodeId, TrainingEpisode)> {
        let config = &self.config;
        let online = index > config.seed_episodes;
        let info = training_info(env, self.seed, index, config.seed_episodes);
        if online {
            let owed = index.saturating_sub(1 + config.max_trainer_lag);
            while_waiting(link.wait_consumed(owed), waiting.every, waiting.tick).await?;
            let newest = link.newest();
            if newest.actor_steps != self.net.actor_steps() || index == config.seed_episodes + 1 {
                self.load(&newest)?;
            }
        }
        let mut actor = training_actor(&info, &self.net, &self.config);
        let log = env.run_episode(&info, &mut actor, operator)?;
        drop(actor);
        operator.end(&info, log.outcome);
        let (transitions, interventions) =
            transitions_from_log(&log, &self.shapes, self.config.gamma)
                .map_err(LearnerError::from)?;
        let id = replay.begin_episode(&EpisodeMeta {
            task: self.task.clone(),
            configuration: info.configuration,
            seed: info.seed,
        })?;
        replay.finish_episode(id, log.outcome, interventions, &transitions)?;
        Ok((
            id,
            TrainingEpisode {
                success: log.succeeded(),
                intervened: interventions > 0,
            },
        ))
    }

    /// Loads `snapshot` into the rollout's network (a new one if an episode still holds
    /// the old).
    pub(super) fn load(&mut self, snapshot: &ActorSnapshot) -> RunResult<()> {
        if Rc::get_mut(&mut self.net).is_none() {
            self.net = Rc::new(PolicyNet::new(&self.shapes, &self.config));
        }
        if let Some(n) = Rc::get_mut(&mut self.net) {
            n.load(snapshot)?;
        }
        Ok(())
    }
}
