//! `smoothrl serve`: the host side of the simulator's real-time mode with the learner's
//! actor in the loop.
//!
//! A separate controller process (`hil-controller`: the firmware-core executor at the
//! frame or servo rate, CAN to the motor nodes) connects over TCP and runs episodes in
//! real time; this side answers its chunk requests with the base policy's chunks plus the
//! trained actor's bounded residual ([`ServedActor`]), steps the task's plant with what the
//! controller reports as issued, and decides each episode's outcome. Without a checkpoint
//! it serves the base policy alone, which is the zero-episode point of an evaluation.
//!
//! With [`LearnOptions`] it is also the learner for that controller, as on a robot: each
//! episode's transitions are built from the controller's execution reports (what it
//! issued, at the timing it issued it) and the decisions the actor saw, appended to a
//! durable replay store, and followed by `G` critic iterations (actor every `D`-th) before
//! the next episode starts with the new weights; the first `seed_episodes` run the base
//! policy alone. The learner file is rewritten atomically after every episode.

use crate::episode::{PolicyNet, episode_transitions, sim_shapes};
use crate::learner::{Decision, EpisodeMeta, Learner, LearnerConfig, LearnerError, ReplayStore};
use crate::train::{RunError, load_learner, policy_of};
use hil_sim::base_policy::LatencyModel;
use hil_sim::layout::BUDGET;
use hil_sim::protocol::LoopConfig;
use hil_sim::realtime::host::{self, BasePolicySource, HostConfig, HostError, HostReport};
use hil_sim::reference_loop::DecisionContext;
use hil_sim::residual::{Residual, ResidualChunk};
use hil_sim::tasks::{TaskConfig, TaskKind};
use protocol::Intervention;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

/// The actor as the real-time host's residual (none: a zero residual, the base policy's
/// own chunks). It owns its network, so it can move to the thread that serves the
/// controller; when learning, it logs every decision it sees for the transitions.
#[derive(Debug)]
pub struct ServedActor {
    net: Option<PolicyNet>,
    log: Option<DecisionLog>,
}

/// The decisions an episode's actor saw (request with the scene merged in, token,
/// reference), in order.
pub type DecisionLog = Arc<Mutex<Vec<Decision>>>;

impl ServedActor {
    /// The actor of `net` (`None`: the base policy alone).
    pub fn new(net: Option<PolicyNet>) -> Self {
        Self { net, log: None }
    }

    /// Also logs every decision; returns the shared log.
    pub fn logging(&mut self) -> DecisionLog {
        Arc::clone(self.log.get_or_insert_with(Arc::default))
    }
}

impl Residual for ServedActor {
    fn residual(&mut self, ctx: &DecisionContext<'_>) -> ResidualChunk {
        let reference = &ctx.reference.frames[..2 * BUDGET];
        if let Some(log) = &self.log {
            log.lock()
                .unwrap_or_else(PoisonError::into_inner)
                .push(Decision::from_request(
                    ctx.request,
                    &ctx.token.0,
                    reference,
                    Intervention::None,
                ));
        }
        match &self.net {
            Some(net) => net
                .residual(&ctx.token.0, &ctx.request.state.0, reference)
                .clamped(),
            None => ResidualChunk::ZERO,
        }
    }
}

/// Learning from the real-time episodes.
#[derive(Debug, Clone, PartialEq)]
pub struct LearnOptions {
    /// Run folder: `replay.sqlite` and `learner.pt` (it must not hold a run yet).
    pub out: PathBuf,
    /// Hyper-parameters of a new learner (a `--checkpoint` brings its own).
    pub config: LearnerConfig,
}

/// What `smoothrl serve` runs.
#[derive(Debug, Clone, PartialEq)]
pub struct ServeOptions {
    /// Address to listen on (port 0: any free port; the chosen one is printed).
    pub listen: String,
    /// The task.
    pub task: TaskKind,
    /// One configuration of the task's evaluation set (`None`: all of them in turn).
    pub configuration: Option<usize>,
    /// Episodes to run.
    pub episodes: u32,
    /// Base seed of the episodes.
    pub seed: u64,
    /// End each episode after this many frames at most.
    pub max_frames: Option<u32>,
    /// Move the robot to each task's start pose before its episode.
    pub reset: bool,
    /// How long to wait for the controller.
    pub accept_timeout: Duration,
    /// A checkpoint folder or learner file whose actor is served (`None`: base policy).
    pub checkpoint: Option<PathBuf>,
    /// The simulated base policy's inference times (S1: 2 % of them overrun the budget).
    pub latency: LatencyModel,
    /// Learn from the episodes (`None`: serve the actor as it is).
    pub learn: Option<LearnOptions>,
}

/// Why serving failed.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// The configuration index is not in the task's evaluation set.
    #[error("--configuration {index}: {task} has configurations 0..{size}")]
    NoSuchConfiguration {
        /// Task name.
        task: &'static str,
        /// The index asked for.
        index: usize,
        /// The evaluation set's size.
        size: usize,
    },
    /// The checkpoint could not be loaded.
    #[error(transparent)]
    Checkpoint(#[from] RunError),
    /// The real-time session failed.
    #[error("real-time session: {0}")]
    Host(#[from] HostError),
    /// The learner or its replay store failed.
    #[error(transparent)]
    Learner(#[from] LearnerError),
}

/// The learner side of a served run.
struct Learning {
    learner: Learner,
    replay: ReplayStore,
    reader: ReplayStore,
    out: PathBuf,
    episodes: u32,
}

impl Learning {
    fn open(options: &LearnOptions, learner: Learner) -> Result<Self, ServeError> {
        let out = &options.out;
        let replay_file = out.join("replay.sqlite");
        if replay_file.exists() {
            return Err(RunError::RunExists { path: out.clone() }.into());
        }
        std::fs::create_dir_all(out).map_err(|source| RunError::OutDir {
            path: out.clone(),
            source,
        })?;
        let shapes = learner.shapes().clone();
        Ok(Self {
            replay: ReplayStore::open(&replay_file, &shapes)?,
            reader: ReplayStore::open_reader(&replay_file, &shapes)?,
            learner,
            out: out.clone(),
            episodes: 0,
        })
    }

    /// The actor for the next episode: none while the replay is being seeded.
    fn actor(&self) -> Result<Option<PolicyNet>, ServeError> {
        if self.episodes < self.learner.config().seed_episodes {
            return Ok(None);
        }
        Ok(Some(policy_of(&self.learner)?))
    }

    /// Stores a finished episode, runs its updates (Algorithm 1, process 2) and rewrites
    /// the learner file.
    fn append(
        &mut self,
        task: TaskConfig,
        seed: u64,
        decisions: Vec<Decision>,
        summary: &host::EpisodeSummary,
    ) -> Result<(), ServeError> {
        let config = self.learner.config().clone();
        let (transitions, interventions) = episode_transitions(
            decisions,
            &summary.reports,
            summary.frames,
            summary.outcome,
            self.learner.shapes(),
            config.gamma,
        )?;
        let id = self.replay.begin_episode(&EpisodeMeta {
            task: task.kind.name().to_owned(),
            configuration: task.index as u32,
            seed,
        })?;
        self.replay
            .finish_episode(id, summary.outcome, interventions, &transitions)?;
        self.episodes += 1;
        self.reader.refresh()?;
        if self.episodes >= config.seed_episodes && self.reader.trainable_len() > 0 {
            let device = self.learner.device();
            let reader = &self.reader;
            self.learner
                .train_on_episode(|rng, count| reader.sample_batch(rng, count, device))?;
        }
        self.learner.save_checkpoint(&self.out.join("learner.pt"))?;
        Ok(())
    }
}

/// What a served run does with its episodes.
enum Mode {
    /// Learns from each; a new actor every episode.
    Learn(Box<Learning>),
    /// Serves the same source (base policy, fixed actor or none) to every episode.
    Serve(Box<BasePolicySource>),
}

/// Loads the actor (if any), listens, serves one controller for `options.episodes`
/// episodes (learning from them with [`ServeOptions::learn`]) and returns what the host
/// saw. `shutdown` stops it between episodes.
pub fn serve(options: &ServeOptions, shutdown: &AtomicBool) -> Result<HostReport, ServeError> {
    let kind = options.task;
    let tasks = TaskConfig::selection(kind, options.configuration).map_err(|size| {
        ServeError::NoSuchConfiguration {
            task: kind.name(),
            index: options.configuration.unwrap_or_default(),
            size,
        }
    })?;
    let loaded = match &options.checkpoint {
        Some(path) => Some(load_learner(path, tch::Device::Cpu)?.0),
        None => None,
    };
    let source = |actor: ServedActor| {
        BasePolicySource::new()
            .with_latency(options.latency)
            .with_residual(Box::new(actor))
    };
    let mut mode = match &options.learn {
        Some(learn) => {
            let learner = match loaded {
                Some(learner) => learner,
                None => Learner::new(
                    LearnerConfig {
                        seed: options.seed,
                        ..learn.config.clone()
                    },
                    sim_shapes(),
                    tch::Device::Cpu,
                )?,
            };
            Mode::Learn(Box::new(Learning::open(learn, learner)?))
        }
        // Without learning, one source (and one copy of the actor) serves every episode.
        None => Mode::Serve(Box::new(source(ServedActor::new(
            loaded.as_ref().map(policy_of).transpose()?,
        )))),
    };
    let config = HostConfig {
        listen: options.listen.clone(),
        loop_config: LoopConfig::S1,
        tasks,
        episodes: options.episodes,
        seed: options.seed,
        max_frames: options.max_frames,
        reset: options.reset,
        accept_timeout: options.accept_timeout,
    };

    let listener = host::listen(&config.listen)?;
    let mut session = host::accept(&listener, &config.loop_config, config.accept_timeout)?;
    let mut episodes = Vec::new();
    for e in 0..config.episodes {
        if shutdown.load(Ordering::Relaxed) {
            break;
        }
        let Some(spec) = config.episode_spec(e) else {
            break;
        };
        let mut line = format!(
            "serve: episode {}/{} ({} #{}): ",
            spec.episode,
            config.episodes,
            kind.name(),
            spec.task.index,
        );
        let summary = match &mut mode {
            Mode::Learn(l) => {
                let mut actor = ServedActor::new(l.actor()?);
                let log = actor.logging();
                let summary = session.run_episode(&spec, &mut source(actor))?;
                let decisions =
                    std::mem::take(&mut *log.lock().unwrap_or_else(PoisonError::into_inner));
                l.append(spec.task, spec.seed, decisions, &summary)?;
                let c = l.learner.counters();
                line.push_str(&format!(
                    "{:?}; replay {} episodes, {} transitions; critic {} actor {}",
                    summary.outcome,
                    l.episodes,
                    l.reader.trainable_len(),
                    c.critic_steps,
                    c.actor_steps
                ));
                summary
            }
            Mode::Serve(source) => {
                let summary = session.run_episode(&spec, source.as_mut())?;
                line.push_str(&format!("{:?}", summary.outcome));
                summary
            }
        };
        println!("{line}");
        episodes.push(summary);
    }
    Ok(HostReport {
        episodes,
        link: session.link_counters().clone(),
    })
}
