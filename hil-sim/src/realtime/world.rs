//! The simulated world behind a real-time host session: the task's plant, seen by the
//! simulated base policy's cameras and by the simulated person who labels each episode.
//!
//! The plant runs host-side and trails the robot: [`PlantWatcher`] steps it with every
//! frame the controller confirms issued and says when the task is decided.
//! [`PlantPolicy`] is the simulated base policy whose cameras see the plant's scene; the
//! request the actor sees keeps the controller's proprioception only. Both hold the same
//! [`SimWorld`].

use crate::base_policy::{LatencyModel, SimBasePolicy, VlaFaults};
use crate::layout::Action;
use crate::rng::{SimRng, Stream};
use crate::tasks::{Plant, Task, TaskConfig, TaskKind, episode_seed};
use core::time::Duration;
use host_core::session::EpisodeSpec;
use host_core::{
    BasePolicy, DecisionInput, EpisodeInfo, EpisodePhase, Inference, Operator, PolicyError,
};
use protocol::{Intervention, Outcome, S1Chunk, S1ChunkRequest};
use std::cell::RefCell;
use std::rc::Rc;

/// The task plant of the episode in progress, shared by the policy and the watcher.
#[derive(Debug, Clone)]
pub struct SimWorld {
    kind: TaskKind,
    inner: Rc<RefCell<Option<(u32, Task)>>>,
}

impl SimWorld {
    /// A world for `kind`'s episodes.
    pub fn new(kind: TaskKind) -> Self {
        Self {
            kind,
            inner: Rc::default(),
        }
    }

    /// Builds the plant of `episode` (once per episode, whoever asks first).
    fn begin(&self, episode: &EpisodeInfo) {
        let mut inner = self.inner.borrow_mut();
        if inner.as_ref().is_some_and(|(e, _)| *e == episode.episode) {
            return;
        }
        let config =
            TaskConfig::new(self.kind, episode.configuration as usize).with_reset(episode.reset);
        let task = Task::new(config, &mut SimRng::new(episode.seed, Stream::Task));
        *inner = Some((episode.episode, task));
    }

    fn with<R>(&self, f: impl FnOnce(&mut Task) -> R) -> Option<R> {
        self.inner.borrow_mut().as_mut().map(|(_, t)| f(t))
    }
}

/// The simulated base policy behind a host that runs the cameras: it sees the plant's
/// scene, and the drawn latency becomes a real wait.
pub struct PlantPolicy {
    world: SimWorld,
    latency: LatencyModel,
    faults: VlaFaults,
    policy: SimBasePolicy,
    delay: Option<DelayOverride>,
}

/// Rewrites an answer's delay: gets the decision and the drawn latency, returns the delay
/// to use, or `None` for an answer that never comes.
pub type DelayOverride = Box<dyn FnMut(u32, Duration) -> Option<Duration> + Send>;

impl PlantPolicy {
    /// The policy of `world`'s task with the S1 latency model and the task's calibrated
    /// faults.
    pub fn new(world: SimWorld) -> Self {
        let policy = SimBasePolicy::new(world.kind, 0);
        Self {
            faults: *policy.faults(),
            world,
            latency: LatencyModel::S1,
            policy,
            delay: None,
        }
    }

    /// Uses `latency` for the inference times.
    pub fn with_latency(mut self, latency: LatencyModel) -> Self {
        self.latency = latency;
        self.policy = self.policy.with_latency(latency);
        self
    }

    /// Uses `faults` for the chunks' faults.
    pub fn with_faults(mut self, faults: VlaFaults) -> Self {
        self.faults = faults;
        self.policy = self.policy.with_faults(faults);
        self
    }

    /// Rewrites every answer's delay (forced overruns, a host that stops answering).
    pub fn with_delay(
        mut self,
        f: impl FnMut(u32, Duration) -> Option<Duration> + Send + 'static,
    ) -> Self {
        self.delay = Some(Box::new(f));
        self
    }
}

impl BasePolicy for PlantPolicy {
    fn begin(&mut self, episode: &EpisodeInfo) {
        self.world.begin(episode);
        self.policy = SimBasePolicy::new(self.world.kind, episode.seed)
            .with_latency(self.latency)
            .with_faults(self.faults);
    }

    fn infer(&mut self, request: &S1ChunkRequest) -> Result<Inference, PolicyError> {
        // The host's cameras see the plant's scene; the request keeps the controller's
        // proprioception only.
        if let Some(observed) = self.world.with(|t| t.observe()) {
            self.policy.see(&observed);
        }
        let mut inference = BasePolicy::infer(&mut self.policy, request)?;
        if let Some(f) = self.delay.as_mut() {
            inference.latency = f(request.seq, inference.latency)
                .ok_or_else(|| PolicyError::Unavailable("the answer is withheld".to_owned()))?;
        }
        Ok(inference)
    }
}

/// The simulated person at the robot during real-time episodes: watches the plant,
/// stepped with the issued frames, and labels the outcome when the task is decided. It
/// does not intervene.
#[derive(Debug, Clone)]
pub struct PlantWatcher {
    world: SimWorld,
}

impl PlantWatcher {
    /// The watcher of `world`.
    pub fn new(world: SimWorld) -> Self {
        Self { world }
    }
}

impl Operator for PlantWatcher {
    fn begin(&mut self, episode: &EpisodeInfo) {
        self.world.begin(episode);
    }

    fn intervene(&mut self, _input: &DecisionInput<'_>, _chunk: &mut S1Chunk) -> Intervention {
        Intervention::None
    }

    fn watch(&mut self, _first: u32, issued: &[Action]) -> Option<Outcome> {
        self.world.with(|task| {
            for frame in issued {
                if task.step(frame).status.is_terminal() {
                    return Some(task.outcome());
                }
            }
            None
        })?
    }
}

/// The episodes of a real-time run: `configurations` in turn, episode `e` (0-based)
/// numbered `e + 1` with seed `episode_seed(seed + e, configuration)`, at most
/// `max_frames` frames each (the task's episode length at most), reset to the task's start
/// pose first if `reset`.
pub fn episode_specs(
    configurations: &[TaskConfig],
    episodes: u32,
    seed: u64,
    max_frames: Option<u32>,
    reset: bool,
) -> Vec<EpisodeSpec> {
    (0..episodes)
        .filter_map(|e| {
            let config = *configurations.get(e as usize % configurations.len().max(1))?;
            let seed = episode_seed(seed.wrapping_add(u64::from(e)), config);
            let task = Task::new(config, &mut SimRng::new(seed, Stream::Task));
            let length = task.episode_frames();
            Some(EpisodeSpec {
                info: EpisodeInfo {
                    episode: e + 1,
                    configuration: config.index as u32,
                    seed,
                    phase: EpisodePhase::Online,
                    reset: config.reset,
                },
                max_frames: max_frames.map_or(length, |m| m.min(length)),
                start_pose: reset.then(|| task.hold_action()),
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layout::proprio_only;

    /// The real-time host's policy answers the first request of an episode with the chunk
    /// the in-process policy of the same model gives.
    #[test]
    fn the_real_time_policy_is_the_in_process_model() {
        let kind = TaskKind::PenCap;
        let spec = &episode_specs(&[TaskConfig::new(kind, 4)], 1, 3, None, false)[0];
        let task = Task::new(
            TaskConfig::new(kind, 4),
            &mut SimRng::new(spec.info.seed, Stream::Task),
        );
        let request = S1ChunkRequest {
            episode: spec.info.episode,
            seq: 0,
            frame: 0,
            state: proprio_only(&task.observe()),
            committed: [task.hold_action(); crate::layout::BUDGET],
        };
        let mut chunks = Vec::new();
        for faults in [VlaFaults::calibrated(kind), VlaFaults::tidy(kind)] {
            let mut policy = PlantPolicy::new(SimWorld::new(kind)).with_faults(faults);
            policy.begin(&spec.info);
            let served = policy.infer(&request).map(|i| i.reference.frames);
            let mut local = SimBasePolicy::new(kind, spec.info.seed).with_faults(faults);
            local.see(&task.observe());
            assert_eq!(served, Ok(local.infer(&request).chunk.frames));
            chunks.push(served);
        }
        assert_ne!(chunks[0], chunks[1]);
    }
}
