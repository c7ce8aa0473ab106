//! Algorithm 1's process 2, the trainer, and the link the rollout reaches it through:
//! inline after each append (`--sync-updates`: exactly reproducible), or on a thread of
//! its own with channels for the appended episodes, the published weights and barriers.

use super::checkpoint::{self, RunState};
use super::{RunError, RunResult};
use host_core::EpisodeLog;
use host_learner::learner::diagnostics::CriticDiagnostics;
use host_learner::learner::{
    Batch, Counters, EpisodeId, Learner, LearnerError, LearnerRng, ReplayStore,
};
use host_learner::net_actor::ActorSnapshot;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc;
use std::time::Instant;
use tokio::sync::{oneshot, watch};

/// Process 2: the learner and its view of the replay.
pub(crate) struct Trainer {
    pub(crate) learner: Learner,
    pub(crate) replay: ReplayStore,
    pub(crate) seed_episodes: u32,
    pub(crate) trained_through: u32,
    pub(crate) snapshot: Arc<ActorSnapshot>,
    pub(crate) publish: watch::Sender<Arc<ActorSnapshot>>,
    pub(crate) progress: Arc<TrainerProgress>,
    pub(crate) consumed: watch::Sender<u32>,
}

/// Counters the trainer shares with the rollout for progress display.
#[derive(Debug, Default)]
pub(crate) struct TrainerProgress {
    pub(crate) critic_steps: AtomicU64,
    pub(crate) actor_steps: AtomicU64,
    pub(crate) episodes: AtomicU64,
    /// Nanoseconds spent in updates.
    pub(crate) update_nanos: AtomicU64,
    /// Set when the run ends without [`TrainerLink::finish`] (an error): the trainer stops
    /// at its next batch instead of finishing the episode's updates.
    pub(crate) stop: AtomicBool,
}

impl TrainerProgress {
    /// The trainer's counters as last shared.
    pub(crate) fn counters(&self) -> Counters {
        Counters {
            critic_steps: self.critic_steps.load(Ordering::Relaxed),
            actor_steps: self.actor_steps.load(Ordering::Relaxed),
            episodes: self.episodes.load(Ordering::Relaxed),
        }
    }
}

impl Trainer {
    /// Algorithm 1, process 2, for the `index`-th appended episode (row `id`).
    pub(crate) fn appended(&mut self, index: u32, id: EpisodeId) -> RunResult<()> {
        if index != self.trained_through + 1 {
            return Err(RunError::Trainer(format!(
                "episode {index} appended after {}",
                self.trained_through
            )));
        }
        self.replay.refresh()?;
        if index >= self.seed_episodes {
            let fraction = self.learner.config().intervened_fraction;
            let device = self.learner.device();
            let (replay, shapes) = (&self.replay, self.learner.shapes().clone());
            let transitions = self.replay.trainable_len_of(id);
            let progress = &self.progress;
            let updating = Instant::now();
            let mut sample = |rng: &mut LearnerRng, count| {
                if progress.stop.load(Ordering::Relaxed) {
                    return Err(LearnerError::Replay("the run is stopping".to_owned()));
                }
                let rows = replay.sample_symmetric(rng, count, id, fraction)?;
                Batch::from_transitions(&shapes, &rows, device)
            };
            // The last seed episode is in: the critics' initial fit first.
            if index == self.seed_episodes {
                self.learner.prefit_critics(&mut sample)?;
            }
            let stats = self.learner.train_on_episode(transitions, &mut sample)?;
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

    /// Writes a checkpoint of the learner as trained so far ([`checkpoint::write`]).
    pub(crate) fn checkpoint(&self, dir: &Path, state: RunState) -> RunResult<()> {
        checkpoint::write(dir, &self.learner, self.trained_through, state)
    }

    /// What the critic knows now, on the evaluation episodes `logs` and the replay as
    /// trained so far ([`super::diagnostics`]).
    pub(crate) fn diagnose(&self, logs: &[EpisodeLog]) -> RunResult<CriticDiagnostics> {
        super::diagnostics::diagnose(&self.learner, logs, &self.replay)
    }
}

/// How the rollout reaches the trainer: inline, or over channels to its thread.
pub(crate) enum TrainerLink {
    Inline(Box<Trainer>),
    Thread {
        tx: Option<mpsc::Sender<ToTrainer>>,
        handle: Option<std::thread::JoinHandle<RunResult<()>>>,
        snapshots: watch::Receiver<Arc<ActorSnapshot>>,
        consumed: watch::Receiver<u32>,
        progress: Arc<TrainerProgress>,
    },
}

/// A link dropped without [`TrainerLink::finish`] (the run is ending on an error) stops
/// the trainer at its next batch and joins its thread: no libtorch work may outlive the
/// run, since a process that exits while a thread is still in libtorch can crash in
/// libtorch's global destructors (a signal instead of the error and exit 1).
impl Drop for TrainerLink {
    fn drop(&mut self) {
        if let Self::Thread {
            tx,
            handle,
            progress,
            ..
        } = self
        {
            progress.stop.store(true, Ordering::Relaxed);
            tx.take();
            if let Some(h) = handle.take() {
                let _ = h.join();
            }
        }
    }
}

/// What the rollout asks of the trainer's thread.
pub(crate) enum ToTrainer {
    Appended(u32, EpisodeId),
    Barrier(oneshot::Sender<Arc<ActorSnapshot>>),
    Checkpoint(PathBuf, Box<RunState>, oneshot::Sender<RunResult<()>>),
    Diagnose(
        Vec<EpisodeLog>,
        oneshot::Sender<RunResult<CriticDiagnostics>>,
    ),
}

impl TrainerLink {
    pub(crate) fn spawn(
        mut trainer: Trainer,
        snapshots: watch::Receiver<Arc<ActorSnapshot>>,
        consumed: watch::Receiver<u32>,
    ) -> RunResult<Self> {
        let (tx, rx) = mpsc::channel::<ToTrainer>();
        let progress = Arc::clone(&trainer.progress);
        let handle = std::thread::Builder::new()
            .name("smoothrl-trainer".into())
            .spawn(move || -> RunResult<()> {
                while let Ok(msg) = rx.recv() {
                    if trainer.progress.stop.load(Ordering::Relaxed) {
                        break;
                    }
                    match msg {
                        ToTrainer::Appended(index, id) => trainer.appended(index, id)?,
                        ToTrainer::Barrier(reply) => {
                            let _ = reply.send(Arc::clone(&trainer.snapshot));
                        }
                        ToTrainer::Checkpoint(dir, state, reply) => {
                            let _ = reply.send(trainer.checkpoint(&dir, *state));
                        }
                        ToTrainer::Diagnose(logs, reply) => {
                            let _ = reply.send(trainer.diagnose(&logs));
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
            progress,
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

    pub(crate) fn appended(&mut self, index: u32, id: EpisodeId) -> RunResult<()> {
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
    pub(crate) fn newest(&self) -> Arc<ActorSnapshot> {
        match self {
            Self::Inline(t) => Arc::clone(&t.snapshot),
            Self::Thread { snapshots, .. } => Arc::clone(&snapshots.borrow()),
        }
    }

    /// Waits until the trainer has consumed the first `episodes` appended episodes.
    pub(crate) async fn wait_consumed(&mut self, episodes: u32) -> RunResult<()> {
        let waited = match self {
            Self::Inline(_) => return Ok(()),
            Self::Thread { consumed, .. } => consumed.wait_for(|&c| c >= episodes).await.is_ok(),
        };
        if waited { Ok(()) } else { Err(self.failure()) }
    }

    /// Waits until the trainer has consumed every appended episode; its weights then.
    pub(crate) async fn barrier(&mut self) -> RunResult<Arc<ActorSnapshot>> {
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

    pub(crate) async fn checkpoint(&mut self, dir: PathBuf, state: RunState) -> RunResult<()> {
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

    /// The critic's diagnostics on the evaluation episodes `logs` (after a barrier: the
    /// trainer has consumed every appended episode).
    pub(crate) async fn diagnose(&mut self, logs: Vec<EpisodeLog>) -> RunResult<CriticDiagnostics> {
        if let Self::Inline(t) = self {
            return t.diagnose(&logs);
        }
        let (reply, answer) = oneshot::channel();
        self.send(ToTrainer::Diagnose(logs, reply))?;
        match answer.await {
            Ok(r) => r,
            Err(_) => Err(self.failure()),
        }
    }

    /// Stops the thread and returns its final error, if any.
    pub(crate) fn finish(mut self) -> RunResult<()> {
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
