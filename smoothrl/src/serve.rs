//! `smoothrl serve`: the real-time host session with the learner's actor in the loop.
//!
//! A controller process (on a robot, or `hil-controller` of the simulator: the
//! firmware-core executor at the frame or servo rate, CAN to the motor nodes) connects over
//! TCP and runs episodes in real time; this side answers its chunk requests through the
//! seam's decision pipeline: the given base policy, the trained actor's bounded residual
//! ([`NetActor`]), and the given operator, who watches what the controller reports as
//! issued and labels each episode's outcome. Without a checkpoint it serves the base
//! policy alone, which is the zero-episode point of an evaluation.
//!
//! With [`LearnOptions`] it is also the learner for that controller, as on a robot: each
//! episode's transitions are built from the controller's execution reports (what it
//! issued, at the timing it issued it) and the decisions the actor saw, appended to a
//! durable replay store, and followed by `G` critic iterations (actor every `D`-th) before
//! the next episode starts with the new weights; the first `seed_episodes` run the base
//! policy alone. The learner file is rewritten atomically after every episode.

use crate::run::{RunError, load_checkpoint};
use host_core::session::{EpisodeSpec, EpisodeSummary, HostError, HostReport, SessionRunner};
use host_core::{BasePolicy, Operator};
use host_learner::learner::transition::transitions_from_log;
use host_learner::learner::{
    Batch, EpisodeMeta, Learner, LearnerError, LearnerRng, ReplayStore, Shapes, ValidConfig,
};
use host_learner::net_actor::{NetActor, PolicyNet};
use protocol::{Key, LoopConfig};
use std::path::PathBuf;
use std::rc::Rc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

/// Learning from the real-time episodes.
#[derive(Debug, Clone, PartialEq)]
pub struct LearnOptions {
    /// Run folder: `replay.sqlite` and `learner.pt` (it must not hold a run yet).
    pub out: PathBuf,
    /// Hyper-parameters of a new learner, its seed included (a `--checkpoint` brings its
    /// own).
    pub config: ValidConfig,
}

/// What `smoothrl serve` runs.
#[derive(Debug, Clone, PartialEq)]
pub struct ServeOptions {
    /// Address to listen on (port 0: any free port; the chosen one is printed).
    pub listen: String,
    /// The loop configuration the controller must run.
    pub loop_config: LoopConfig,
    /// The task's name (it labels the replay).
    pub task: String,
    /// Width of the base policy's RL token.
    pub token_dims: usize,
    /// The episodes, in order.
    pub episodes: Vec<EpisodeSpec>,
    /// How long to wait for the controller (at the start, and after a lost session).
    pub accept_timeout: Duration,
    /// The link key ([`Key::PUBLIC`]: unauthenticated, loopback only).
    pub key: Key,
    /// A checkpoint folder or learner file whose actor is served (`None`: base policy).
    pub checkpoint: Option<PathBuf>,
    /// Learn from the episodes (`None`: serve the actor as it is).
    pub learn: Option<LearnOptions>,
}

/// Why serving failed.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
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
    /// The folder's lock, held while learning into it.
    _lock: crate::run::FolderLock,
}

impl Learning {
    fn open(options: &LearnOptions, learner: Learner) -> Result<Self, ServeError> {
        let out = &options.out;
        let replay_file = out.join("replay.sqlite");
        std::fs::create_dir_all(out).map_err(|source| RunError::OutDir {
            path: out.clone(),
            source,
        })?;
        // One process per folder, checked before the folder's contents are looked at.
        let lock = crate::run::lock_folder(out)?;
        if replay_file.exists() {
            return Err(RunError::RunExists { path: out.clone() }.into());
        }
        let shapes = learner.shapes().clone();
        Ok(Self {
            _lock: lock,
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
        Ok(Some(PolicyNet::of_learner(&self.learner)?))
    }

    /// Stores a finished episode, runs its updates (Algorithm 1, process 2) and rewrites
    /// the learner file.
    fn append(
        &mut self,
        task: &str,
        spec: &EpisodeSpec,
        summary: &EpisodeSummary,
    ) -> Result<(), ServeError> {
        let config = self.learner.config().clone();
        let log = summary.log(spec.info);
        let (transitions, interventions) =
            transitions_from_log(&log, self.learner.shapes(), config.gamma)
                .map_err(LearnerError::from)?;
        let id = self.replay.begin_episode(&EpisodeMeta {
            task: task.to_owned(),
            configuration: spec.info.configuration,
            seed: spec.info.seed,
        })?;
        self.replay
            .finish_episode(id, summary.outcome, interventions, &transitions)?;
        self.episodes += 1;
        self.reader.refresh()?;
        if self.episodes >= config.seed_episodes && self.reader.trainable_len() > 0 {
            let device = self.learner.device();
            let reader = &self.reader;
            let trainable = transitions.iter().filter(|t| !t.excluded).count();
            let (fraction, shapes) = (
                self.learner.config().intervened_fraction,
                self.learner.shapes().clone(),
            );
            let mut sample = |rng: &mut LearnerRng, count| {
                let rows = reader.sample_symmetric(rng, count, id, fraction)?;
                Batch::from_transitions(&shapes, &rows, device)
            };
            // The last seed episode is in: the critics' initial fit first.
            if self.episodes == config.seed_episodes {
                self.learner.prefit_critics(&mut sample)?;
            }
            self.learner.train_on_episode(trainable, &mut sample)?;
        }
        self.learner.save_checkpoint(&self.out.join("learner.pt"))?;
        Ok(())
    }
}

/// Loads the actor (if any), listens, serves one controller for `options.episodes`
/// (learning from them with [`ServeOptions::learn`]) with chunks from `policy` and
/// `operator` watching, and returns what the host saw. `shutdown` stops it between
/// episodes.
pub fn serve(
    options: &ServeOptions,
    policy: &mut dyn BasePolicy,
    operator: &mut dyn Operator,
    shutdown: &AtomicBool,
) -> Result<HostReport, ServeError> {
    let mut loaded = match &options.checkpoint {
        Some(path) => {
            let loaded = load_checkpoint(path, tch::Device::Cpu)?;
            if let Some(task) = loaded.task.filter(|t| *t != options.task) {
                return Err(RunError::Checkpoint {
                    path: path.clone(),
                    reason: format!("a checkpoint of task {task}, not of {}", options.task),
                }
                .into());
            }
            Some(loaded.learner)
        }
        None => None,
    };
    // Without learning, one copy of the actor serves every episode.
    let fixed = match (&options.learn, &loaded) {
        (None, Some(learner)) => Some(Rc::new(PolicyNet::of_learner(learner)?)),
        _ => None,
    };
    let mut learning = match &options.learn {
        Some(learn) => {
            let learner = match loaded.take() {
                Some(learner) => learner,
                None => Learner::new(
                    learn.config.clone(),
                    Shapes::s1(options.token_dims),
                    tch::Device::Cpu,
                )?,
            };
            Some(Learning::open(learn, learner)?)
        }
        None => None,
    };
    // One controller session at a time; a peer that fails the handshake (no key, wrong
    // key) is dropped and nothing it sent reaches the pipeline or the replay; an episode
    // whose link is lost is run again on the next session, and never stored.
    let mut runner = SessionRunner::bind(
        &options.listen,
        options.loop_config,
        options.key.clone(),
        options.accept_timeout,
    )?;
    let total = options.episodes.len();
    let mut episodes = Vec::new();
    for spec in &options.episodes {
        let mut line = format!(
            "serve: episode {}/{total} ({} #{}): ",
            spec.info.episode, options.task, spec.info.configuration,
        );
        let net = match learning.as_ref() {
            Some(l) => l.actor()?.map(Rc::new),
            None => fixed.clone(),
        };
        let mut actor = NetActor::new(net, None);
        // A person at the robot resets the scene first (or stops the session).
        if !operator.ready(&spec.info) {
            break;
        }
        let Some(summary) = runner.run_episode(spec, policy, &mut actor, operator, shutdown)?
        else {
            break;
        };
        match learning.as_mut() {
            Some(l) => {
                l.append(&options.task, spec, &summary)?;
                let c = l.learner.counters();
                line.push_str(&format!(
                    "{:?}; replay {} episodes, {} transitions; critic {} actor {}",
                    summary.outcome,
                    l.episodes,
                    l.reader.trainable_len(),
                    c.critic_steps,
                    c.actor_steps
                ));
            }
            None => line.push_str(&format!("{:?}", summary.outcome)),
        }
        println!("{line}");
        episodes.push(summary);
    }
    Ok(runner.report(episodes))
}
