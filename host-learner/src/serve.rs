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
use crate::learner::{
    Batch, Decision, EpisodeMeta, Learner, LearnerConfig, LearnerError, ReplayStore,
};
use crate::train::{RunError, load_learner, policy_of};
use hil_sim::base_policy::LatencyModel;
use hil_sim::layout::BUDGET;
use hil_sim::protocol::LoopConfig;
use hil_sim::realtime::host::{self, BasePolicySource, EpisodeSpec, HostError, HostReport};
use hil_sim::reference_loop::DecisionContext;
use hil_sim::residual::{Residual, ResidualChunk};
use hil_sim::rng::episode_seed;
use hil_sim::tasks::{TaskConfig, TaskKind};
use protocol::Intervention;
use std::io::Write;
use std::net::TcpListener;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

/// The actor as the real-time host's residual (none: a zero residual, the base policy's
/// own chunks). It owns its network, so it can move to the thread that serves the
/// controller, and logs every decision it sees for the transitions.
#[derive(Debug)]
pub struct ServedActor {
    net: Option<PolicyNet>,
    log: Arc<Mutex<Vec<Decision>>>,
}

impl ServedActor {
    /// The actor of `net` (`None`: the base policy alone).
    pub fn new(net: Option<PolicyNet>) -> Self {
        Self {
            net,
            log: Arc::default(),
        }
    }

    /// The shared log of decisions (request with the scene merged in, token, reference).
    pub fn log(&self) -> Arc<Mutex<Vec<Decision>>> {
        Arc::clone(&self.log)
    }
}

impl Residual for ServedActor {
    fn residual(&mut self, ctx: &DecisionContext<'_>) -> ResidualChunk {
        let reference = &ctx.reference.frames[..2 * BUDGET];
        self.log
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .push(Decision::from_request(
                ctx.request,
                &ctx.token.0,
                reference,
                Intervention::None,
            ));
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
            for _ in 0..config.critic_iterations_per_episode {
                let rows = self
                    .reader
                    .sample(self.learner.rng_mut(), config.batch_size)?;
                let batch = Batch::from_transitions(self.learner.shapes(), &rows, device)?;
                self.learner.iterate(&batch);
            }
            self.learner.counters.episodes += 1;
        }
        self.learner.save_checkpoint(&self.out.join("learner.pt"))?;
        Ok(())
    }
}

/// Loads the actor (if any), listens, serves one controller for `options.episodes`
/// episodes (learning from them with [`ServeOptions::learn`]) and returns what the host
/// saw. `shutdown` stops it between episodes.
pub fn serve(options: &ServeOptions, shutdown: &AtomicBool) -> Result<HostReport, ServeError> {
    let kind = options.task;
    let tasks = match options.configuration {
        Some(index) if index < kind.eval_size() => vec![TaskConfig { kind, index }],
        Some(index) => {
            return Err(ServeError::NoSuchConfiguration {
                task: kind.name(),
                index,
                size: kind.eval_size(),
            });
        }
        None => TaskConfig::eval_set(kind),
    };
    let loaded = match &options.checkpoint {
        Some(path) => Some(load_learner(path, tch::Device::Cpu)?.0),
        None => None,
    };
    let (mut learning, fixed) = match &options.learn {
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
            (Some(Learning::open(learn, learner)?), None)
        }
        None => (None, loaded),
    };

    let listener = TcpListener::bind(&options.listen).map_err(HostError::Io)?;
    let addr = listener.local_addr().map_err(HostError::Io)?;
    {
        let mut out = std::io::stdout().lock();
        let _ = writeln!(out, "{} {addr}", host::LISTENING_LINE);
        let _ = out.flush();
    }
    let mut session = host::accept(&listener, &LoopConfig::S1, options.accept_timeout)?;
    let mut episodes = Vec::new();
    for e in 0..options.episodes {
        if shutdown.load(Ordering::Relaxed) {
            break;
        }
        let task = tasks[e as usize % tasks.len()];
        let spec = EpisodeSpec {
            episode: e + 1,
            task,
            seed: episode_seed(options.seed.wrapping_add(u64::from(e)), task),
            max_frames: options.max_frames,
            reset: options.reset,
        };
        let net = match (&learning, &fixed) {
            (Some(l), _) => l.actor()?,
            (None, Some(learner)) => Some(policy_of(learner)?),
            (None, None) => None,
        };
        let actor = ServedActor::new(net);
        let log = actor.log();
        let mut source = BasePolicySource::new()
            .with_latency(options.latency)
            .with_residual(Box::new(actor));
        let summary = session.run_episode(&spec, &mut source)?;
        drop(source);
        let mut line = format!(
            "serve: episode {}/{} ({} #{}): {:?}",
            e + 1,
            options.episodes,
            kind.name(),
            task.index,
            summary.outcome
        );
        if let Some(l) = learning.as_mut() {
            let decisions =
                std::mem::take(&mut *log.lock().unwrap_or_else(PoisonError::into_inner));
            l.append(task, spec.seed, decisions, &summary)?;
            let c = l.learner.counters();
            line.push_str(&format!(
                "; replay {} episodes, {} transitions; critic {} actor {}",
                l.episodes,
                l.reader.trainable_len(),
                c.critic_steps,
                c.actor_steps
            ));
        }
        println!("{line}");
        episodes.push(summary);
    }
    Ok(HostReport {
        episodes,
        link: session.link_counters().clone(),
    })
}
