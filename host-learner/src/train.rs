//! A training run: Algorithm 1's two processes, evaluation points, checkpoints and resume.
//!
//! * **Rollout** (process 1) is a task on a single-threaded tokio runtime. Before each
//!   episode it loads the newest actor weights the trainer published, runs the episode in
//!   the [`Environment`] (the simulator, or a robot), turns the controller's execution
//!   reports into transitions and appends the episode to the replay store in one
//!   transaction. The first `seed_episodes` episodes run the base policy alone. The
//!   [`Operator`] watches every training episode (it decides itself whether it takes part
//!   in seed episodes) and never an evaluation.
//! * **Training** (process 2) runs on its own thread with its own read connection to the
//!   store. For each appended episode (from the replay's `seed_episodes`-th on) it runs `G`
//!   critic iterations, the actor step and the soft target update every `D`-th, and
//!   publishes a weight snapshot after each actor step. An online episode starts only once
//!   the trainer owes updates for at most `max_trainer_lag` episodes: the simulator runs
//!   far faster than a robot, and an unthrottled rollout would outrun the updates.
//! * **Evaluation points** (`--eval-at`, plus the base policy at 0): the rollout waits until
//!   the trainer has consumed every appended episode, evaluates the snapshot on the task's
//!   evaluation set without exploration noise, then has the trainer write a checkpoint.
//!
//! **Reproducibility.** Episode seeds and configurations come from the environment
//! ([`Environment::training_episode`]); they and the exploration noise derive from the run
//! seed and the episode's index; the trainer samples each episode's batches from the
//! replay as it stood when that episode was appended ([`ReplayStore::sample_first`]), with
//! its own checkpointed random stream. What thread timing still decides is which snapshot an
//! online episode runs with (the trainer may be up to `max_trainer_lag` episodes behind,
//! and an episode takes the newest snapshot when it starts). With
//! `sync_updates` the updates run inline after each append, so a seed reproduces the run
//! exactly, across a `kill -9` and `--resume` too.
//!
//! **Crash safety.** The replay store loses at most the episode in flight. A checkpoint is
//! `<out>/checkpoint/`: the learner file (atomic) and `run.json` (atomic, written last, it
//! names the learner file). Resume loads both, lets the trainer catch up on episodes the
//! replay holds beyond the checkpoint (evaluating any evaluation point among them), and goes
//! on rolling out from there.

use crate::episode::{ActorSnapshot, NetActor, PolicyNet, transitions_from_log};
use crate::learner::{
    Counters, EpisodeId, EpisodeMeta, Learner, LearnerConfig, LearnerError, LearnerRng,
    ReplayStore, Shapes,
};
use crate::report::{CheckpointResult, ChunkSmoothness, Report, Smoothness, TrainingBlock};
use host_core::{EnvError, Environment, EpisodeInfo, EpisodePhase, NoOperator, Operator};
use protocol::Outcome;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::rc::Rc;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};
use tch::Device;
use tokio::sync::{oneshot, watch};

/// Why a run could not start or finish.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// An evaluation point lies beyond the run's episodes.
    #[error("--eval-at {eval} is beyond --episodes {episodes}")]
    EvalBeyondEpisodes {
        /// The evaluation point.
        eval: u32,
        /// Episodes of the run.
        episodes: u32,
    },
    /// `--episodes` is 0 or the evaluation points are not positive.
    #[error("invalid run: {0}")]
    InvalidRun(String),
    /// The output folder cannot be created or written.
    #[error("output folder {}: {source}", path.display())]
    OutDir {
        /// The folder.
        path: PathBuf,
        /// The operating system's error.
        source: std::io::Error,
    },
    /// `--resume` without a checkpoint (or replay) to resume from.
    #[error(
        "--resume: no checkpoint at {} (nothing to resume); run without --resume to start the run",
        path.display()
    )]
    NoCheckpoint {
        /// Where the checkpoint was looked for.
        path: PathBuf,
    },
    /// A fresh run into a folder that already holds one.
    #[error(
        "{} already holds a run (replay or checkpoint); pass --resume to continue it or choose another --out",
        path.display()
    )]
    RunExists {
        /// The output folder.
        path: PathBuf,
    },
    /// The checkpoint belongs to another run or is inconsistent with the replay.
    #[error("checkpoint {}: {reason}", path.display())]
    Checkpoint {
        /// The checkpoint folder or file.
        path: PathBuf,
        /// What does not fit.
        reason: String,
    },
    /// The learner's weights stopped being finite; the checkpoint written before is kept.
    #[error(
        "the learner diverged ({cause}); nothing was saved over the last good checkpoint in {}: \
         `--resume` continues from it (lower learning rates may be needed)",
        dir.display()
    )]
    Diverged {
        /// The checkpoint folder, still holding the last good checkpoint.
        dir: PathBuf,
        /// Which tensor was not finite.
        cause: Box<LearnerError>,
    },
    /// `--resume` found a checkpoint it cannot use (damaged, checksum mismatch, not
    /// finite).
    #[error(
        "cannot resume from {}: {cause}; restore that folder from a copy, or start a fresh run \
         with another --out",
        path.display()
    )]
    Unresumable {
        /// The checkpoint folder.
        path: PathBuf,
        /// What is wrong with it.
        cause: Box<RunError>,
    },
    /// A training episode produced a non-finite value (the actor's output, or the
    /// environment's); the episode was not stored.
    #[error(
        "episode {index} was refused: {cause}; nothing of it was stored and the last good \
         checkpoint in {} is kept: `--resume` continues from it (if the actor diverged, lower \
         learning rates may be needed)",
        dir.display()
    )]
    PoisonedEpisode {
        /// The episode (1-based).
        index: u32,
        /// The checkpoint folder.
        dir: PathBuf,
        /// The value that was not finite.
        cause: Box<LearnerError>,
    },
    /// A checkpoint to load (`eval`, `serve`) is not there.
    #[error(
        "no checkpoint at {} (expected a checkpoint folder holding run.json, or a learner file)",
        path.display()
    )]
    MissingCheckpoint {
        /// The path given.
        path: PathBuf,
    },
    /// The learner failed (configuration, replay, libtorch, checkpoint file).
    #[error(transparent)]
    Learner(#[from] LearnerError),
    /// The training thread stopped.
    #[error("training process failed: {0}")]
    Trainer(String),
    /// Writing the report failed.
    #[error("writing the report: {0:#}")]
    Report(anyhow::Error),
    /// The environment could not run an episode.
    #[error(transparent)]
    Environment(#[from] EnvError),
}

/// Shorthand for run results.
pub type RunResult<T> = std::result::Result<T, RunError>;

/// Everything a training run needs besides its environment and operator.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// The run seed (episodes, evaluation, learner).
    pub seed: u64,
    /// Cumulative episodes, the seed episodes included.
    pub episodes: u32,
    /// Evaluation points after the base policy's (cumulative episodes, ascending).
    pub eval_at: Vec<u32>,
    /// Hyper-parameters; `seed` is replaced by the run seed.
    pub config: LearnerConfig,
    /// Where the learner trains.
    pub device: Device,
    /// Output folder: `replay.sqlite`, `checkpoint/`, the report.
    pub out: PathBuf,
    /// Continue the run in `out`.
    pub resume: bool,
    /// Run the updates inline after each episode (exactly reproducible).
    pub sync_updates: bool,
}

/// What a run reports while it goes (a progress bar, log lines, a test's counter).
pub trait Observer {
    /// The run starts at `done` of `total` episodes.
    fn start(&mut self, _done: u32, _total: u32) {}
    /// Episode `index` (1-based) is in the replay; `success` of it, the trainer's counters.
    fn episode(&mut self, _index: u32, _success: bool, _counters: Counters) {}
    /// An evaluation is running (`done` of `total` episodes).
    fn evaluating(&mut self, _episodes: u32, _done: usize, _total: usize) {}
    /// An evaluation point finished.
    fn evaluated(&mut self, _point: &EvalPoint) {}
}

/// An observer that reports nothing.
#[derive(Debug, Default)]
pub struct Quiet;
impl Observer for Quiet {}

/// One evaluation point's result.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EvalPoint {
    /// Cumulative training episodes before it (0: the base policy alone).
    pub episodes: u32,
    /// Successful episodes.
    pub successes: u32,
    /// Evaluation episodes.
    pub trials: u32,
    /// RMS end-effector acceleration over the arms, m/s².
    pub rms_acc: f64,
    /// RMS end-effector jerk over the arms, m/s³.
    pub rms_jerk: f64,
    /// Successful episodes of the held-out set.
    #[serde(default)]
    pub held_out_successes: u32,
    /// Episodes of the held-out set (0: the environment has none).
    #[serde(default)]
    pub held_out_trials: u32,
    /// The right end effector per chunk and across handovers.
    #[serde(flatten)]
    pub chunks: ChunkSmoothness,
}

/// What a finished run returns.
#[derive(Debug, Clone)]
pub struct RunSummary {
    /// The report (also written to `out`).
    pub report: Report,
    /// The trainer's counters at the end.
    pub counters: Counters,
    /// Wall time of this invocation.
    pub wall: Duration,
    /// Time the trainer spent in critic and actor steps (batch sampling included) during
    /// this invocation: the run's learner compute, to set against `wall`.
    pub learner_compute: Duration,
}

/// The checkpoint's run state (`checkpoint/run.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunState {
    /// Layout version.
    pub format: u32,
    /// Task name.
    pub task: String,
    /// Run seed.
    pub seed: u64,
    /// Episodes the trainer had consumed (the replay's first ones).
    pub trained_through: u32,
    /// The learner file in the checkpoint folder.
    pub learner_file: String,
    /// SHA-256 of the learner file (lowercase hex), checked when it is loaded. Manifests
    /// written before it was recorded lack it; their learner file is checked for
    /// structure and finiteness only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub learner_sha256: Option<String>,
    /// The trainer's counters (also inside the learner file).
    pub counters: Counters,
    /// Evaluation points done so far.
    pub evaluations: Vec<EvalPoint>,
    /// Whether the run's updates are inline.
    pub sync_updates: bool,
}

const RUN_STATE_FORMAT: u32 = 1;

/// `<out>/checkpoint`.
pub fn checkpoint_dir(out: &Path) -> PathBuf {
    out.join("checkpoint")
}

/// `<out>/replay.sqlite`.
pub fn replay_path(out: &Path) -> PathBuf {
    out.join("replay.sqlite")
}

/// Runs the environment's evaluation set once with `net` in the loop (`None`: the base
/// policy alone), no exploration noise, no operator.
pub fn evaluate(
    env: &mut dyn Environment,
    seed: u64,
    episodes: u32,
    net: Option<&Rc<PolicyNet>>,
    observer: &mut dyn Observer,
) -> RunResult<EvalPoint> {
    let set = env.evaluation_set(seed);
    let held_out = env.held_out_set(seed);
    let total = set.len() + held_out.len();
    let mut successes = 0;
    let mut held_out_successes = 0;
    // Sums of squares over the nominal episodes: acceleration, jerk, the right end
    // effector's per-chunk acceleration and jerk and its handover jerk.
    let mut squares = [0.0f64; 5];
    for (i, info) in set.iter().chain(held_out.iter()).enumerate() {
        observer.evaluating(episodes, i, total);
        let mut actor = NetActor::new(net.map(Rc::clone), None);
        let log = env.run_episode(info, &mut actor, &mut NoOperator)?;
        log.check()
            .map_err(|e| RunError::Learner(LearnerError::Record(e.to_string())))?;
        if i < set.len() {
            successes += u32::from(log.succeeded());
            // Smoothness on the nominal set: the same episodes at every point.
            let s = log.smoothness.unwrap_or_default();
            let values = [
                s.rms_acc,
                s.rms_jerk,
                s.right_chunk_acc,
                s.right_chunk_jerk,
                s.right_boundary_jerk,
            ];
            for (sum, v) in squares.iter_mut().zip(values) {
                *sum += v * v;
            }
        } else {
            held_out_successes += u32::from(log.succeeded());
        }
    }
    let n = set.len().max(1) as f64;
    let [acc, jerk, chunk_acc, chunk_jerk, boundary] = squares.map(|sum| (sum / n).sqrt());
    Ok(EvalPoint {
        episodes,
        successes,
        trials: set.len() as u32,
        rms_acc: acc,
        rms_jerk: jerk,
        held_out_successes,
        held_out_trials: held_out.len() as u32,
        chunks: ChunkSmoothness {
            right_chunk_acc: chunk_acc,
            right_chunk_jerk: chunk_jerk,
            right_boundary_jerk: boundary,
        },
    })
}

/// Training episodes per block of the report's training curve.
pub const TRAINING_BLOCK: usize = 10;

/// The report of `points`, with the training curve of `training` (per training episode:
/// succeeded, operator intervened).
pub fn report_of(task: &str, seed: u64, points: &[EvalPoint], training: &[(bool, bool)]) -> Report {
    let last = points.last();
    Report {
        task: task.to_owned(),
        seed,
        checkpoints: points
            .iter()
            .map(|p| CheckpointResult {
                held_out_successes: p.held_out_successes,
                held_out_trials: p.held_out_trials,
                rms_acc: p.rms_acc,
                rms_jerk: p.rms_jerk,
                chunks: p.chunks,
                ..CheckpointResult::new(p.episodes, p.successes, p.trials)
            })
            .collect(),
        smoothness: Smoothness {
            rms_acc: last.map_or(0.0, |p| p.rms_acc),
            rms_jerk: last.map_or(0.0, |p| p.rms_jerk),
        },
        training: TrainingBlock::blocks(training, TRAINING_BLOCK),
    }
}

/// Process 2: the learner and its view of the replay.
struct Trainer {
    learner: Learner,
    replay: ReplayStore,
    seed_episodes: u32,
    trained_through: u32,
    snapshot: Arc<ActorSnapshot>,
    publish: watch::Sender<Arc<ActorSnapshot>>,
    progress: Arc<TrainerProgress>,
    consumed: watch::Sender<u32>,
}

/// Counters the trainer shares with the rollout for progress display.
#[derive(Debug, Default)]
struct TrainerProgress {
    critic_steps: AtomicU64,
    actor_steps: AtomicU64,
    episodes: AtomicU64,
    /// Nanoseconds spent in updates.
    update_nanos: AtomicU64,
}

impl TrainerProgress {
    fn counters(&self) -> Counters {
        Counters {
            critic_steps: self.critic_steps.load(Ordering::Relaxed),
            actor_steps: self.actor_steps.load(Ordering::Relaxed),
            episodes: self.episodes.load(Ordering::Relaxed),
        }
    }
}

impl Trainer {
    /// Algorithm 1, process 2, for the `index`-th appended episode (row `id`).
    fn appended(&mut self, index: u32, id: EpisodeId) -> RunResult<()> {
        if index != self.trained_through + 1 {
            return Err(RunError::Trainer(format!(
                "episode {index} appended after {}",
                self.trained_through
            )));
        }
        self.replay.refresh()?;
        if index >= self.seed_episodes {
            let limit = self.replay.trainable_len_through(id);
            let device = self.learner.device();
            let (replay, shapes) = (&self.replay, self.learner.shapes().clone());
            let updating = Instant::now();
            let stats = self.learner.train_on_episode(|rng, count| {
                let rows = replay.sample_first(rng, count, limit)?;
                crate::learner::Batch::from_transitions(&shapes, &rows, device)
            })?;
            let nanos = u64::try_from(updating.elapsed().as_nanos()).unwrap_or(u64::MAX);
            self.progress
                .update_nanos
                .fetch_add(nanos, Ordering::Relaxed);
            if stats.iter().any(|s| s.actor.is_some()) {
                self.publish_snapshot()?;
            }
        }
        self.trained_through = index;
        let _ = self.consumed.send(index);
        let c = self.learner.counters();
        self.progress
            .critic_steps
            .store(c.critic_steps, Ordering::Relaxed);
        self.progress
            .actor_steps
            .store(c.actor_steps, Ordering::Relaxed);
        self.progress.episodes.store(c.episodes, Ordering::Relaxed);
        Ok(())
    }

    fn publish_snapshot(&mut self) -> RunResult<()> {
        let steps = self.learner.counters().actor_steps;
        self.snapshot = Arc::new(ActorSnapshot::of(self.learner.var_stores()[0], steps)?);
        // No receiver left only means the rollout is gone; it reports why.
        let _ = self.publish.send(Arc::clone(&self.snapshot));
        Ok(())
    }

    /// Writes the learner file (verified, refused if not finite), then `run.json` naming
    /// it with its SHA-256 (read back and compared), and only then drops older learner
    /// files: a crash or an error at any point leaves the previous checkpoint loadable.
    fn checkpoint(&self, dir: &Path, mut state: RunState) -> RunResult<()> {
        std::fs::create_dir_all(dir).map_err(|source| RunError::OutDir {
            path: dir.to_owned(),
            source,
        })?;
        state.trained_through = self.trained_through;
        state.counters = self.learner.counters();
        state.learner_file = format!("learner-{:06}.pt", self.trained_through);
        let sha = self
            .learner
            .save_checkpoint(&dir.join(&state.learner_file))
            .map_err(|e| match e {
                LearnerError::NonFinite { .. } => RunError::Diverged {
                    dir: dir.to_owned(),
                    cause: Box::new(e),
                },
                e => RunError::Learner(e),
            })?;
        state.learner_sha256 = Some(sha);
        let json = serde_json::to_vec_pretty(&state)
            .map_err(|e| RunError::Trainer(format!("run state: {e}")))?;
        let manifest = dir.join("run.json");
        write_atomically(&manifest, &json)?;
        // Read back: the same bytes, naming the same learner file and checksum.
        let back = read_run_state(dir)?;
        let same_bytes = std::fs::read(&manifest).is_ok_and(|b| b == json);
        if !same_bytes
            || back.learner_file != state.learner_file
            || back.learner_sha256 != state.learner_sha256
        {
            return Err(RunError::Checkpoint {
                path: manifest,
                reason: "reads back other than it was written".into(),
            });
        }
        if let Ok(entries) = std::fs::read_dir(dir) {
            for entry in entries.flatten() {
                let name = entry.file_name().to_string_lossy().into_owned();
                if name.starts_with("learner-") && name != state.learner_file {
                    let _ = std::fs::remove_file(entry.path());
                }
            }
        }
        Ok(())
    }
}

fn write_atomically(path: &Path, bytes: &[u8]) -> RunResult<()> {
    let io = |source| RunError::OutDir {
        path: path.to_owned(),
        source,
    };
    let tmp = path.with_extension(format!("tmp-{}", std::process::id()));
    let mut file = std::fs::File::create(&tmp).map_err(io)?;
    file.write_all(bytes).map_err(io)?;
    file.sync_all().map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)?;
    if let Some(dir) = path.parent()
        && let Ok(d) = std::fs::File::open(dir)
    {
        let _ = d.sync_all();
    }
    Ok(())
}

/// Reads `<dir>/run.json`.
pub fn read_run_state(dir: &Path) -> RunResult<RunState> {
    let path = dir.join("run.json");
    let text = std::fs::read(&path).map_err(|_| RunError::NoCheckpoint {
        path: dir.to_owned(),
    })?;
    let state: RunState = serde_json::from_slice(&text).map_err(|e| RunError::Checkpoint {
        path: path.clone(),
        reason: e.to_string(),
    })?;
    if state.format != RUN_STATE_FORMAT {
        return Err(RunError::Checkpoint {
            path,
            reason: format!(
                "run state format {} is not {RUN_STATE_FORMAT}",
                state.format
            ),
        });
    }
    Ok(state)
}

/// A checkpoint as [`load_checkpoint`] found it.
#[derive(Debug)]
pub struct LoadedCheckpoint {
    /// The learner.
    pub learner: Learner,
    /// Episodes it was trained through (from the manifest; a bare file does not say).
    pub trained_through: Option<u32>,
    /// The run's task (from the manifest; a bare file does not say).
    pub task: Option<String>,
}

/// Loads the learner a checkpoint names: `path` is a checkpoint folder (with `run.json`,
/// whose recorded SHA-256 the learner file must match) or a bare learner file (checked
/// for structure and finiteness).
pub fn load_checkpoint(path: &Path, device: Device) -> RunResult<LoadedCheckpoint> {
    let missing = || RunError::MissingCheckpoint {
        path: path.to_owned(),
    };
    if path.is_dir() {
        let state = read_run_state(path).map_err(|e| match e {
            RunError::NoCheckpoint { .. } => missing(),
            e => e,
        })?;
        let learner = load_named_learner(path, &state, device)?;
        Ok(LoadedCheckpoint {
            learner,
            trained_through: Some(state.trained_through),
            task: Some(state.task),
        })
    } else if path.is_file() {
        Ok(LoadedCheckpoint {
            learner: Learner::load_checkpoint(path, device)?,
            trained_through: None,
            task: None,
        })
    } else {
        Err(missing())
    }
}

/// [`load_checkpoint`]'s learner with the episodes it was trained through (if known).
pub fn load_learner(path: &Path, device: Device) -> RunResult<(Learner, Option<u32>)> {
    let loaded = load_checkpoint(path, device)?;
    Ok((loaded.learner, loaded.trained_through))
}

/// The learner file `state` names in `dir`, checked against its recorded SHA-256.
fn load_named_learner(dir: &Path, state: &RunState, device: Device) -> RunResult<Learner> {
    let name = Path::new(&state.learner_file);
    // The manifest names a file of its own folder, nothing else.
    if name.components().count() != 1 || name.file_name().is_none() {
        return Err(RunError::Checkpoint {
            path: dir.join("run.json"),
            reason: format!("learner file {:?} is not a file name", state.learner_file),
        });
    }
    let learner = Learner::load_checkpoint_verified(
        &dir.join(name),
        device,
        state.learner_sha256.as_deref(),
    )?;
    Ok(learner)
}

/// A rollout-side network holding `learner`'s current actor.
pub fn policy_of(learner: &Learner) -> RunResult<PolicyNet> {
    let mut net = PolicyNet::new(learner.shapes(), learner.config());
    net.load(&ActorSnapshot::of(
        learner.var_stores()[0],
        learner.counters().actor_steps,
    )?)?;
    Ok(net)
}

/// Checks the options once.
pub fn validate(options: &RunOptions) -> RunResult<()> {
    if options.episodes == 0 {
        return Err(RunError::InvalidRun("--episodes must be at least 1".into()));
    }
    for &e in &options.eval_at {
        if e == 0 {
            return Err(RunError::InvalidRun(
                "--eval-at points must be at least 1 (the base policy is always evaluated)".into(),
            ));
        }
        if e > options.episodes {
            return Err(RunError::EvalBeyondEpisodes {
                eval: e,
                episodes: options.episodes,
            });
        }
    }
    options.config.validate()?;
    Ok(())
}

/// How the rollout reaches the trainer: inline, or over channels to its thread.
enum TrainerLink {
    Inline(Box<Trainer>),
    Thread {
        tx: Option<mpsc::Sender<ToTrainer>>,
        handle: Option<std::thread::JoinHandle<RunResult<()>>>,
        snapshots: watch::Receiver<Arc<ActorSnapshot>>,
        consumed: watch::Receiver<u32>,
    },
}

enum ToTrainer {
    Appended(u32, EpisodeId),
    Barrier(oneshot::Sender<Arc<ActorSnapshot>>),
    Checkpoint(PathBuf, Box<RunState>, oneshot::Sender<RunResult<()>>),
}

impl TrainerLink {
    fn spawn(
        mut trainer: Trainer,
        snapshots: watch::Receiver<Arc<ActorSnapshot>>,
        consumed: watch::Receiver<u32>,
    ) -> RunResult<Self> {
        let (tx, rx) = mpsc::channel::<ToTrainer>();
        let handle = std::thread::Builder::new()
            .name("smoothrl-trainer".into())
            .spawn(move || -> RunResult<()> {
                while let Ok(msg) = rx.recv() {
                    match msg {
                        ToTrainer::Appended(index, id) => trainer.appended(index, id)?,
                        ToTrainer::Barrier(reply) => {
                            let _ = reply.send(Arc::clone(&trainer.snapshot));
                        }
                        ToTrainer::Checkpoint(dir, state, reply) => {
                            let _ = reply.send(trainer.checkpoint(&dir, *state));
                        }
                    }
                }
                Ok(())
            });
        let handle = handle.map_err(|e| RunError::Trainer(format!("starting its thread: {e}")))?;
        Ok(Self::Thread {
            tx: Some(tx),
            handle: Some(handle),
            snapshots,
            consumed,
        })
    }

    /// The trainer's error if its thread has stopped.
    fn failure(&mut self) -> RunError {
        if let Self::Thread { tx, handle, .. } = self {
            tx.take();
            if let Some(h) = handle.take() {
                return match h.join() {
                    Ok(Err(e)) => e,
                    Ok(Ok(())) => RunError::Trainer("stopped early".into()),
                    Err(_) => RunError::Trainer("the training thread panicked".into()),
                };
            }
        }
        RunError::Trainer("stopped".into())
    }

    fn send(&mut self, msg: ToTrainer) -> RunResult<()> {
        let sent = match self {
            Self::Thread { tx: Some(tx), .. } => tx.send(msg).is_ok(),
            _ => false,
        };
        if sent { Ok(()) } else { Err(self.failure()) }
    }

    fn appended(&mut self, index: u32, id: EpisodeId) -> RunResult<()> {
        match self {
            Self::Inline(t) => t.appended(index, id),
            Self::Thread { handle, .. } => {
                if handle.as_ref().is_some_and(|h| h.is_finished()) {
                    return Err(self.failure());
                }
                self.send(ToTrainer::Appended(index, id))
            }
        }
    }

    /// The newest published weights, without waiting.
    fn newest(&self) -> Arc<ActorSnapshot> {
        match self {
            Self::Inline(t) => Arc::clone(&t.snapshot),
            Self::Thread { snapshots, .. } => Arc::clone(&snapshots.borrow()),
        }
    }

    /// Waits until the trainer has consumed the first `episodes` appended episodes.
    async fn wait_consumed(&mut self, episodes: u32) -> RunResult<()> {
        let waited = match self {
            Self::Inline(_) => return Ok(()),
            Self::Thread { consumed, .. } => consumed.wait_for(|&c| c >= episodes).await.is_ok(),
        };
        if waited { Ok(()) } else { Err(self.failure()) }
    }

    /// Waits until the trainer has consumed every appended episode; its weights then.
    async fn barrier(&mut self) -> RunResult<Arc<ActorSnapshot>> {
        if let Self::Inline(t) = self {
            return Ok(Arc::clone(&t.snapshot));
        }
        let (reply, answer) = oneshot::channel();
        self.send(ToTrainer::Barrier(reply))?;
        match answer.await {
            Ok(s) => Ok(s),
            Err(_) => Err(self.failure()),
        }
    }

    async fn checkpoint(&mut self, dir: PathBuf, state: RunState) -> RunResult<()> {
        if let Self::Inline(t) = self {
            return t.checkpoint(&dir, state);
        }
        let (reply, answer) = oneshot::channel();
        self.send(ToTrainer::Checkpoint(dir, Box::new(state), reply))?;
        match answer.await {
            Ok(r) => r,
            Err(_) => Err(self.failure()),
        }
    }

    /// Stops the thread and returns its final error, if any.
    fn finish(mut self) -> RunResult<()> {
        if let Self::Thread { tx, handle, .. } = &mut self {
            tx.take();
            if let Some(h) = handle.take() {
                return match h.join() {
                    Ok(r) => r,
                    Err(_) => Err(RunError::Trainer("the training thread panicked".into())),
                };
            }
        }
        Ok(())
    }
}

/// Runs (or resumes) a training run in `env`, `operator` watching the training episodes,
/// and writes its report into `options.out`.
pub fn train(
    options: &RunOptions,
    env: &mut dyn Environment,
    operator: &mut dyn Operator,
    observer: &mut dyn Observer,
) -> RunResult<RunSummary> {
    validate(options)?;
    let runtime = tokio::runtime::Builder::new_current_thread()
        .build()
        .map_err(|e| RunError::Trainer(format!("tokio runtime: {e}")))?;
    runtime.block_on(run(options, env, operator, observer))
}

async fn run(
    options: &RunOptions,
    env: &mut dyn Environment,
    operator: &mut dyn Operator,
    observer: &mut dyn Observer,
) -> RunResult<RunSummary> {
    let task = env.task().to_owned();
    let started = Instant::now();
    let out = &options.out;
    prepare_out(out)?;
    let ckpt = checkpoint_dir(out);
    remove_orphan_temps(out);
    remove_orphan_temps(&ckpt);
    let replay_file = replay_path(out);
    let shapes = Shapes::s1(env.token_dims());
    let (learner, state) = open_learner(options, &task, &shapes)?;
    let config = learner.config().clone();
    let sync_updates = state
        .as_ref()
        .map_or(options.sync_updates, |s| s.sync_updates);
    let trained_through = state.as_ref().map_or(0, |s| s.trained_through);
    let mut evaluations = state
        .as_ref()
        .map_or_else(Vec::new, |s| s.evaluations.clone());

    let (mut replay, stored) = open_replay(&replay_file, &shapes, trained_through, &ckpt)?;
    let reader = ReplayStore::open_reader(&replay_file, &shapes)?;
    let initial = Arc::new(ActorSnapshot::of(
        learner.var_stores()[0],
        learner.counters().actor_steps,
    )?);
    let (publish, snapshots) = watch::channel(Arc::clone(&initial));
    let progress = Arc::new(TrainerProgress::default());
    let (consumed, consumed_rx) = watch::channel(trained_through);
    let trainer = Trainer {
        consumed,
        seed_episodes: config.seed_episodes,
        learner,
        replay: reader,
        trained_through,
        snapshot: initial,
        publish,
        progress: Arc::clone(&progress),
    };
    let mut link = if sync_updates {
        TrainerLink::Inline(Box::new(trainer))
    } else {
        TrainerLink::spawn(trainer, snapshots, consumed_rx)?
    };
    let run_state = |evaluations: &Vec<EvalPoint>| RunState {
        format: RUN_STATE_FORMAT,
        task: task.clone(),
        seed: options.seed,
        trained_through: 0,
        learner_file: String::new(),
        learner_sha256: None,
        counters: Counters::default(),
        evaluations: evaluations.clone(),
        sync_updates,
    };

    let mut rollout = Rollout {
        net: Rc::new(PolicyNet::new(&shapes, &config)),
        noise_std: (config.exploration_noise * config.correction_bound) as f32,
        shapes,
        config,
        task: task.clone(),
        seed: options.seed,
    };
    if evaluations.is_empty() {
        let point = evaluate(env, options.seed, 0, None, observer)?;
        observer.evaluated(&point);
        evaluations.push(point);
        link.checkpoint(ckpt.clone(), run_state(&evaluations))
            .await?;
        write_report(options, &task, &evaluations, &replay)?;
    }

    // The person remembers how the episodes already in the replay went (a resumed run's
    // operator decides as the uninterrupted run's would).
    for (k, record) in replay.episodes()?.iter().enumerate() {
        let index = k as u32 + 1;
        let info = training_info(env, options.seed, index, rollout.config.seed_episodes);
        operator.end(&info, record.outcome);
    }
    observer.start(trained_through, options.episodes);
    for index in trained_through + 1..=options.episodes {
        let (id, success) = match stored.get(index as usize - 1) {
            // Already in the replay (a resumed run): the trainer catches up on it.
            Some(&id) => (id, None),
            None => {
                let (id, success) = rollout
                    .episode(index, &mut link, env, operator, &mut replay)
                    .await
                    .map_err(|e| match e {
                        RunError::Learner(cause @ LearnerError::NonFinite { .. }) => {
                            RunError::PoisonedEpisode {
                                index,
                                dir: ckpt.clone(),
                                cause: Box::new(cause),
                            }
                        }
                        e => e,
                    })?;
                (id, Some(success))
            }
        };
        link.appended(index, id)?;
        if sync_updates {
            tokio::task::yield_now().await;
        }
        observer.episode(index, success.unwrap_or(false), progress.counters());
        if options.eval_at.contains(&index) && !evaluations.iter().any(|p| p.episodes == index) {
            let snapshot = link.barrier().await?;
            rollout.load(&snapshot)?;
            let point = evaluate(env, options.seed, index, Some(&rollout.net), observer)?;
            observer.evaluated(&point);
            evaluations.push(point);
            link.checkpoint(ckpt.clone(), run_state(&evaluations))
                .await?;
            write_report(options, &task, &evaluations, &replay)?;
        }
        tokio::task::yield_now().await;
    }
    let counters = match &link {
        TrainerLink::Inline(t) => t.learner.counters(),
        TrainerLink::Thread { .. } => {
            link.barrier().await?;
            progress.counters()
        }
    };
    link.finish()?;
    let report = write_report(options, &task, &evaluations, &replay)?;
    Ok(RunSummary {
        report,
        counters,
        wall: started.elapsed(),
        learner_compute: Duration::from_nanos(progress.update_nanos.load(Ordering::Relaxed)),
    })
}

/// Creates the run folder and checks, before any work, that it is writable.
fn prepare_out(out: &Path) -> RunResult<()> {
    std::fs::create_dir_all(out).map_err(|source| RunError::OutDir {
        path: out.to_owned(),
        source,
    })?;
    write_atomically(&out.join(".writable"), b"")?;
    let _ = std::fs::remove_file(out.join(".writable"));
    Ok(())
}

/// The learner of a fresh run, or the checkpoint's with its run state on `--resume`.
fn open_learner(
    options: &RunOptions,
    task: &str,
    shapes: &Shapes,
) -> RunResult<(Learner, Option<RunState>)> {
    let ckpt = checkpoint_dir(&options.out);
    let manifest = ckpt.join("run.json").exists();
    let replay = replay_path(&options.out).exists();
    let fresh = || -> RunResult<Learner> {
        let config = LearnerConfig {
            seed: options.seed,
            ..options.config.clone()
        };
        Ok(Learner::new(config, shapes.clone(), options.device)?)
    };
    if options.resume && !manifest {
        if replay {
            // Stopped before its first checkpoint: the learner it started with is the
            // fresh one of this seed and configuration, which catches up on the replay's
            // episodes as the resumed run goes.
            return Ok((fresh()?, None));
        }
        return Err(RunError::NoCheckpoint { path: ckpt });
    }
    if options.resume {
        let state = read_run_state(&ckpt).map_err(|e| unresumable(&ckpt, e))?;
        if state.task != task || state.seed != options.seed {
            return Err(RunError::Checkpoint {
                path: ckpt,
                reason: format!(
                    "it belongs to task {} seed {}, not task {task} seed {}",
                    state.task, state.seed, options.seed
                ),
            });
        }
        let learner =
            load_named_learner(&ckpt, &state, options.device).map_err(|e| unresumable(&ckpt, e))?;
        if learner.counters() != state.counters {
            return Err(RunError::Checkpoint {
                path: ckpt,
                reason: "learner file and run.json disagree".into(),
            });
        }
        Ok((learner, Some(state)))
    } else {
        // A checkpoint folder without a manifest and without a replay is what a crash in
        // the very first write can leave (orphan files only): not a run.
        if replay || manifest {
            return Err(RunError::RunExists {
                path: options.out.clone(),
            });
        }
        Ok((fresh()?, None))
    }
}

/// A checkpoint that cannot be resumed from, with how to recover.
fn unresumable(ckpt: &Path, cause: RunError) -> RunError {
    match cause {
        RunError::NoCheckpoint { .. } => cause,
        cause => RunError::Unresumable {
            path: ckpt.to_owned(),
            cause: Box::new(cause),
        },
    }
}

/// Removes temporary files a killed process left in `dir` (`*.tmp-PID` of a process that
/// is no longer running, `*.partial` of the report), so a resumed run starts clean.
fn remove_orphan_temps(dir: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        let orphan = match name.rsplit_once(".tmp-") {
            Some((_, pid)) if !pid.is_empty() && pid.bytes().all(|b| b.is_ascii_digit()) => {
                pid != std::process::id().to_string() && !Path::new("/proc").join(pid).exists()
            }
            _ => name.ends_with(".partial"),
        };
        if orphan && entry.file_type().is_ok_and(|t| t.is_file()) {
            let _ = std::fs::remove_file(entry.path());
        }
    }
}

/// The replay store and the episodes it already holds, which must cover what the
/// checkpoint was trained through.
fn open_replay(
    file: &Path,
    shapes: &Shapes,
    trained_through: u32,
    ckpt: &Path,
) -> RunResult<(ReplayStore, Vec<EpisodeId>)> {
    let replay = ReplayStore::open(file, shapes)?;
    let stored: Vec<EpisodeId> = replay.episodes()?.into_iter().map(|e| e.id).collect();
    if (stored.len() as u64) < u64::from(trained_through) {
        return Err(RunError::Checkpoint {
            path: ckpt.to_owned(),
            reason: format!(
                "trained through {trained_through} episodes, the replay holds only {}",
                stored.len()
            ),
        });
    }
    Ok((replay, stored))
}

/// Training episode `index` of run `seed`, phased as seeding or online.
fn training_info(env: &dyn Environment, seed: u64, index: u32, seed_episodes: u32) -> EpisodeInfo {
    let mut info = env.training_episode(seed, index);
    info.phase = if index > seed_episodes {
        EpisodePhase::Online
    } else {
        EpisodePhase::Seed
    };
    info
}

/// Process 1's own state: its copy of the actor and what it needs to run an episode.
struct Rollout {
    net: Rc<PolicyNet>,
    shapes: Shapes,
    config: LearnerConfig,
    noise_std: f32,
    task: String,
    seed: u64,
}

impl Rollout {
    /// Runs training episode `index` in `env` (base policy alone while seeding, else the
    /// newest published actor), and appends it to the replay. Returns its row and success.
    async fn episode(
        &mut self,
        index: u32,
        link: &mut TrainerLink,
        env: &mut dyn Environment,
        operator: &mut dyn Operator,
        replay: &mut ReplayStore,
    ) -> RunResult<(EpisodeId, bool)> {
        let config = &self.config;
        let online = index > config.seed_episodes;
        let info = training_info(env, self.seed, index, config.seed_episodes);
        let mut actor = if online {
            link.wait_consumed(index.saturating_sub(1 + config.max_trainer_lag))
                .await?;
            let newest = link.newest();
            if newest.actor_steps != self.net.actor_steps() || index == config.seed_episodes + 1 {
                self.load(&newest)?;
            }
            let noise = (self.noise_std > 0.0).then(|| {
                (
                    LearnerRng::from_seed(info.seed ^ 0xE8B1_0E00),
                    self.noise_std,
                )
            });
            NetActor::new(Some(Rc::clone(&self.net)), noise)
        } else {
            NetActor::new(None, None)
        };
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
        Ok((id, log.succeeded()))
    }

    /// Loads `snapshot` into the rollout's network (a new one if an episode still holds
    /// the old).
    fn load(&mut self, snapshot: &ActorSnapshot) -> RunResult<()> {
        if Rc::get_mut(&mut self.net).is_none() {
            self.net = Rc::new(PolicyNet::new(&self.shapes, &self.config));
        }
        if let Some(n) = Rc::get_mut(&mut self.net) {
            n.load(snapshot)?;
        }
        Ok(())
    }
}

fn write_report(
    options: &RunOptions,
    task: &str,
    points: &[EvalPoint],
    replay: &ReplayStore,
) -> RunResult<Report> {
    let mut points = points.to_vec();
    points.sort_by_key(|p| p.episodes);
    let training: Vec<(bool, bool)> = replay
        .episodes()?
        .iter()
        .map(|e| (e.outcome == Outcome::Success, e.interventions > 0))
        .collect();
    let report = report_of(task, options.seed, &points, &training);
    report.write(&options.out).map_err(RunError::Report)?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use host_core::scripted::ScriptedEnvironment;
    use host_core::{DecisionInput, EpisodeInfo};
    use protocol::{Intervention, S1Chunk};

    /// Tiny networks, 3 seed episodes, G = 2, D = 2.
    fn tiny(out: &Path, episodes: u32, eval_at: Vec<u32>, sync_updates: bool) -> RunOptions {
        RunOptions {
            seed: 7,
            episodes,
            eval_at,
            config: LearnerConfig {
                hidden_layers: 1,
                hidden_width: 32,
                critics: 3,
                critic_subset: 2,
                batch_size: 16,
                seed_episodes: 3,
                critic_iterations_per_episode: 2,
                actor_delay: 2,
                ..LearnerConfig::default()
            },
            device: Device::Cpu,
            out: out.to_owned(),
            resume: false,
            sync_updates,
        }
    }

    fn scripted_shapes() -> Shapes {
        Shapes::s1(ScriptedEnvironment::default().token_dims())
    }

    fn run_scripted(options: &RunOptions, operator: &mut dyn Operator) -> RunResult<RunSummary> {
        train(
            options,
            &mut ScriptedEnvironment::default(),
            operator,
            &mut Quiet,
        )
    }

    fn counters_after(episodes: u64, seed: u64, g: u64, d: u64) -> Counters {
        let trained = episodes + 1 - seed;
        Counters {
            critic_steps: trained * g,
            actor_steps: trained * g / d,
            episodes: trained,
        }
    }

    /// Steps in on the first chunk of every episode it watches; records the phases.
    #[derive(Default)]
    struct Watcher {
        phases: Vec<EpisodePhase>,
        first: bool,
    }

    impl Operator for Watcher {
        fn begin(&mut self, episode: &EpisodeInfo) {
            self.phases.push(episode.phase);
            self.first = true;
        }

        fn intervene(&mut self, _: &DecisionInput<'_>, _: &mut S1Chunk) -> Intervention {
            if std::mem::replace(&mut self.first, false) {
                Intervention::Residual
            } else {
                Intervention::None
            }
        }
    }

    #[test]
    fn both_schedules_run_g_critic_iterations_per_episode_and_the_actor_every_d() {
        for sync in [true, false] {
            let dir = tempfile::tempdir().expect("tempdir");
            let options = tiny(dir.path(), 6, vec![6], sync);
            let summary = run_scripted(&options, &mut NoOperator).expect("run");
            assert_eq!(summary.counters, counters_after(6, 3, 2, 2), "sync {sync}");
            let replay = ReplayStore::open_reader(&replay_path(dir.path()), &scripted_shapes())
                .expect("replay");
            let episodes = replay.episodes().expect("episodes");
            assert_eq!(episodes.len(), 6);
            let env = ScriptedEnvironment::default();
            for (i, e) in episodes.iter().enumerate() {
                let info = env.training_episode(7, i as u32 + 1);
                assert_eq!(
                    (e.meta.configuration, e.meta.seed),
                    (info.configuration, info.seed)
                );
                assert_eq!(e.meta.task, "scripted");
                assert!(e.transitions > 0);
            }
            let points: Vec<u32> = summary
                .report
                .checkpoints
                .iter()
                .map(|c| c.episodes)
                .collect();
            assert_eq!(points, [0, 6]);
            let state = read_run_state(&checkpoint_dir(dir.path())).expect("run state");
            assert_eq!(state.trained_through, 6);
            assert_eq!(state.counters, summary.counters);
        }
    }

    #[test]
    fn the_operator_watches_training_episodes_only_and_its_chunks_are_flagged() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut operator = Watcher::default();
        run_scripted(&tiny(dir.path(), 5, vec![5], true), &mut operator).expect("run");
        // Three seed episodes, two online ones; the evaluations (base and at 5) have none.
        use EpisodePhase::{Online, Seed};
        assert_eq!(operator.phases, [Seed, Seed, Seed, Online, Online]);
        let replay =
            ReplayStore::open_reader(&replay_path(dir.path()), &scripted_shapes()).expect("replay");
        for e in replay.episodes().expect("episodes") {
            assert_eq!(e.interventions, 1);
            let stored = replay.episode_transitions(e.id).expect("transitions");
            let flagged: Vec<u32> = stored
                .iter()
                .filter(|t| t.intervened)
                .map(|t| t.seq)
                .collect();
            assert_eq!(flagged, [0]);
        }
    }

    #[test]
    fn resume_continues_the_counters_and_reproduces_the_uninterrupted_run() {
        let whole = tempfile::tempdir().expect("tempdir");
        let reference =
            run_scripted(&tiny(whole.path(), 7, vec![4, 7], true), &mut NoOperator).expect("run");

        let split = tempfile::tempdir().expect("tempdir");
        let first =
            run_scripted(&tiny(split.path(), 4, vec![4], true), &mut NoOperator).expect("first");
        assert_eq!(first.counters, counters_after(4, 3, 2, 2));
        let mut options = tiny(split.path(), 7, vec![4, 7], true);
        assert!(matches!(
            run_scripted(&options, &mut NoOperator),
            Err(RunError::RunExists { .. })
        ));
        options.resume = true;
        let resumed = run_scripted(&options, &mut NoOperator).expect("resumed");
        assert_eq!(resumed.counters, counters_after(7, 3, 2, 2));
        assert_eq!(resumed.counters, reference.counters);
        assert_eq!(resumed.report, reference.report);
    }

    #[test]
    fn a_run_whose_learner_diverges_stops_and_keeps_the_last_good_checkpoint() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut options = tiny(dir.path(), 8, vec![8], true);
        // Adam steps of 1e30 overflow the weights within a few updates.
        options.config.critic_lr = 1e30;
        options.config.actor_lr = 1e30;
        let err = run_scripted(&options, &mut NoOperator).expect_err("diverges");
        let text = err.to_string();
        // Either the trainer's checkpoint or the rollout's next episode (with the
        // diverged actor) meets the non-finite value first.
        assert!(
            matches!(
                err,
                RunError::Diverged { .. } | RunError::PoisonedEpisode { .. }
            ),
            "{text}"
        );
        assert!(
            text.contains("non-finite") && text.contains("--resume"),
            "{text}"
        );
        eprintln!("{text}");
        // The base point's checkpoint is intact and verified; no NaN reached the replay.
        let ckpt = checkpoint_dir(dir.path());
        let state = read_run_state(&ckpt).expect("run state");
        assert_eq!(state.learner_file, "learner-000000.pt");
        load_checkpoint(&ckpt, Device::Cpu).expect("the last good checkpoint loads");
        let check = crate::learner::check_store(&replay_path(dir.path()), true).expect("check");
        assert!(check.problems.is_empty(), "{:?}", check.problems);
    }

    /// Intervenes on the first chunk of the `at`-th episode it watches with NaN actions.
    struct Poisoner {
        at: usize,
        seen: usize,
        first: bool,
    }

    impl Operator for Poisoner {
        fn begin(&mut self, _: &EpisodeInfo) {
            self.seen += 1;
            self.first = true;
        }

        fn intervene(&mut self, _: &DecisionInput<'_>, chunk: &mut S1Chunk) -> Intervention {
            if self.seen == self.at && std::mem::replace(&mut self.first, false) {
                for frame in chunk.frames.iter_mut() {
                    frame.0[0] = f32::NAN;
                }
                Intervention::Absolute
            } else {
                Intervention::None
            }
        }
    }

    #[test]
    fn a_poisoned_episode_stops_the_run_before_anything_of_it_is_stored() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut operator = Poisoner {
            at: 2,
            seen: 0,
            first: false,
        };
        let err =
            run_scripted(&tiny(dir.path(), 5, vec![5], true), &mut operator).expect_err("poisoned");
        assert!(
            matches!(err, RunError::PoisonedEpisode { index: 2, .. }),
            "{err}"
        );
        assert!(err.to_string().contains("--resume"), "{err}");
        let check = crate::learner::check_store(&replay_path(dir.path()), true).expect("check");
        assert_eq!(check.complete_episodes, 1, "episode 1 only");
        assert!(check.problems.is_empty(), "{:?}", check.problems);
        load_checkpoint(&checkpoint_dir(dir.path()), Device::Cpu).expect("base checkpoint");
    }

    #[test]
    fn resume_refuses_a_corrupt_learner_file_and_leaves_it_alone() {
        let dir = tempfile::tempdir().expect("tempdir");
        run_scripted(&tiny(dir.path(), 4, vec![4], true), &mut NoOperator).expect("first");
        let ckpt = checkpoint_dir(dir.path());
        let state = read_run_state(&ckpt).expect("run state");
        assert!(
            state.learner_sha256.is_some(),
            "the manifest records the checksum"
        );
        let file = ckpt.join(&state.learner_file);
        let mut bytes = std::fs::read(&file).expect("read");
        let middle = bytes.len() / 2;
        bytes[middle] ^= 0x01;
        std::fs::write(&file, &bytes).expect("write");
        let listing = |d: &Path| -> Vec<String> {
            let mut names: Vec<String> = std::fs::read_dir(d)
                .expect("list")
                .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
                .collect();
            names.sort();
            names
        };
        let before = listing(&ckpt);
        let mut options = tiny(dir.path(), 7, vec![4, 7], true);
        options.resume = true;
        let err = run_scripted(&options, &mut NoOperator).expect_err("corrupt");
        assert!(
            matches!(&err, RunError::Unresumable { cause, .. }
                if matches!(**cause, RunError::Learner(LearnerError::Checksum { .. }))),
            "{err}"
        );
        assert!(err.to_string().contains("another --out"), "{err}");
        assert_eq!(listing(&ckpt), before, "nothing written, nothing deleted");
        assert_eq!(std::fs::read(&file).expect("read"), bytes);
    }

    #[test]
    fn a_folder_with_a_replay_but_no_checkpoint_resumes_from_the_replay() {
        let whole = tempfile::tempdir().expect("tempdir");
        let reference =
            run_scripted(&tiny(whole.path(), 7, vec![4, 7], true), &mut NoOperator).expect("run");

        let dir = tempfile::tempdir().expect("tempdir");
        run_scripted(&tiny(dir.path(), 4, vec![4], true), &mut NoOperator).expect("first");
        // What a kill before the first manifest leaves: a replay, no run.json, orphan
        // temporary files of the dead process.
        let ckpt = checkpoint_dir(dir.path());
        std::fs::remove_file(ckpt.join("run.json")).expect("remove run.json");
        let orphans = [
            ckpt.join(".learner-000004.pt.tmp-4000000001"),
            ckpt.join("run.tmp-4000000001"),
            dir.path().join("report.partial"),
        ];
        for o in &orphans {
            std::fs::write(o, b"half").expect("orphan");
        }
        let mut options = tiny(dir.path(), 7, vec![4, 7], true);
        assert!(matches!(
            run_scripted(&options, &mut NoOperator),
            Err(RunError::RunExists { .. })
        ));
        options.resume = true;
        let resumed = run_scripted(&options, &mut NoOperator).expect("resumed");
        assert_eq!(resumed.report, reference.report);
        assert_eq!(resumed.counters, reference.counters);
        for o in &orphans {
            assert!(!o.exists(), "{} removed", o.display());
        }
    }

    #[test]
    fn resume_needs_a_checkpoint_and_eval_points_must_lie_within_the_run() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut options = tiny(dir.path(), 5, vec![5], true);
        options.resume = true;
        assert!(matches!(
            run_scripted(&options, &mut NoOperator),
            Err(RunError::NoCheckpoint { .. })
        ));
        let options = tiny(dir.path(), 5, vec![6], true);
        assert!(matches!(
            run_scripted(&options, &mut NoOperator),
            Err(RunError::EvalBeyondEpisodes {
                eval: 6,
                episodes: 5
            })
        ));
    }
}
