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
//!
//! The run's parts, one module each: [`folder`] (the run folder), [`checkpoint`]
//! (checkpoint and resume), `trainer` (process 2 and the link to it), `rollout`
//! (process 1), [`evaluation`], [`report`], [`error`] and [`observer`] (what a user
//! interface is told).

pub mod checkpoint;
pub mod diagnostics;
pub mod error;
pub mod evaluation;
pub mod folder;
pub mod observer;
pub mod report;
mod rollout;
pub(crate) mod trainer;

pub use checkpoint::{LoadedCheckpoint, RunState, load_checkpoint, load_learner, read_run_state};
pub use error::{RunError, RunResult};
pub use evaluation::{EvalPoint, evaluate, evaluate_logged};
pub use folder::{FolderLock, checkpoint_dir, lock_folder, replay_path};
pub use observer::{Observer, Quiet, TrainingEpisode};
pub use report::{TRAINING_BLOCK, report_of};

use crate::report::Report;
use checkpoint::{RUN_STATE_FORMAT, open_learner};
use folder::{open_replay, prepare_out, remove_orphan_temps};
use host_core::{Environment, Operator};
use host_learner::learner::{Counters, LearnerError, ReplayStore, Shapes, ValidConfig};
use host_learner::net_actor::{ActorSnapshot, PolicyNet};
use report::write_report;
use rollout::Rollout;
pub use rollout::{training_actor, training_info};
use std::path::PathBuf;
use std::rc::Rc;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};
use tch::Device;
use tokio::sync::watch;
use trainer::{Trainer, TrainerLink, TrainerProgress};

/// How often a rollout waiting for its trainer says so ([`Observer::waiting`]), by default.
pub const WAIT_TICK: Duration = Duration::from_secs(1);

/// How a rollout says it is waiting: `tick` with the time waited so far, every `every`.
pub(super) struct Waiting<'a> {
    pub(super) every: Duration,
    pub(super) tick: &'a mut dyn FnMut(Duration),
}

/// Awaits `work`, calling `tick` with the time waited so far every `every` until it is
/// done: a log then shows a run that waits minutes for its trainer (the critics' initial
/// fit, many updates per episode) as alive.
async fn while_waiting<T>(
    work: impl Future<Output = T>,
    every: Duration,
    tick: &mut dyn FnMut(Duration),
) -> T {
    let started = Instant::now();
    tokio::pin!(work);
    let mut ticks = tokio::time::interval_at(tokio::time::Instant::now() + every, every);
    loop {
        tokio::select! {
            done = &mut work => return done,
            _ = ticks.tick() => tick(started.elapsed()),
        }
    }
}

/// Everything a training run needs besides its environment and operator.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Cumulative episodes, the seed episodes included.
    pub episodes: u32,
    /// Evaluation points after the base policy's (cumulative episodes, ascending).
    pub eval_at: Vec<u32>,
    /// The method's checked configuration; its `seed` is the run seed (episodes,
    /// evaluation, learner).
    pub config: ValidConfig,
    /// Where the learner trains.
    pub device: Device,
    /// Output folder: `replay.sqlite`, `checkpoint/`, the report.
    pub out: PathBuf,
    /// Continue the run in `out`.
    pub resume: bool,
    /// Run the updates inline after each episode (exactly reproducible).
    pub sync_updates: bool,
    /// How often a rollout that waits for its trainer tells the observer
    /// ([`Observer::waiting`]); [`WAIT_TICK`] for a person.
    pub wait_tick: Duration,
}

impl RunOptions {
    /// The run seed: the configuration's.
    pub fn seed(&self) -> u64 {
        self.config.seed
    }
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

/// Checks the run's own options once (the configuration was checked when it was made).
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
    Ok(())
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
        .enable_time()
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
    // Held to the end of the run, before anything in the folder is touched.
    let _lock = lock_folder(out)?;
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
        seed: options.seed(),
        trained_through: 0,
        learner_file: String::new(),
        learner_sha256: None,
        counters: Counters::default(),
        evaluations: evaluations.clone(),
        sync_updates,
    };

    let mut rollout = Rollout {
        net: Rc::new(PolicyNet::new(&shapes, &config)),
        shapes,
        config,
        task: task.clone(),
        seed: options.seed(),
    };
    if evaluations.is_empty() {
        let point = evaluate(env, options.seed(), 0, None, observer)?;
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
        let info = training_info(env, options.seed(), index, rollout.config.seed_episodes);
        operator.end(&info, record.outcome);
    }
    observer.start(trained_through, options.episodes);
    for index in trained_through + 1..=options.episodes {
        let (id, how) = match stored.get(index as usize - 1) {
            // Already in the replay (a resumed run): the trainer catches up on it.
            Some(&id) => (id, None),
            None => {
                let mut waiting = |waited| observer.waiting(index - 1, waited, progress.counters());
                let waiting = Waiting {
                    every: options.wait_tick,
                    tick: &mut waiting,
                };
                let (id, how) = rollout
                    .episode(index, &mut link, env, operator, &mut replay, waiting)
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
                (id, Some(how))
            }
        };
        link.appended(index, id)?;
        if sync_updates {
            tokio::task::yield_now().await;
        }
        observer.episode(index, how, progress.counters());
        if options.eval_at.contains(&index) && !evaluations.iter().any(|p| p.episodes == index) {
            let mut waiting = |waited| observer.waiting(index, waited, progress.counters());
            let snapshot = while_waiting(link.barrier(), options.wait_tick, &mut waiting).await?;
            rollout.load(&snapshot)?;
            let (mut point, logs) =
                evaluate_logged(env, options.seed(), index, Some(&rollout.net), observer)?;
            observer.evaluated(&point);
            // What the critic knows, measured on this point's evaluation episodes; it is
            // part of the point, so the checkpoint holds it with the rest.
            let critic = link.diagnose(logs).await?;
            observer.diagnosed(index, &critic);
            // Not finite: the learner is diverging (the checkpoint says so itself); JSON
            // cannot hold the values, so the point keeps none.
            point.critic = critic.is_finite().then_some(critic);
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
            let mut waiting =
                |waited| observer.waiting(options.episodes, waited, progress.counters());
            while_waiting(link.barrier(), options.wait_tick, &mut waiting).await?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use host_core::scripted::{PoisoningOperator, ScriptedEnvironment};
    use host_core::{DecisionInput, EpisodeInfo, EpisodePhase, NoOperator};
    use host_learner::learner::{LearnerConfig, UpdateUnit};
    use protocol::{Intervention, S1Chunk};
    use std::path::Path;

    /// Tiny networks, 3 seed episodes, G = 2, D = 2.
    fn tiny(out: &Path, episodes: u32, eval_at: Vec<u32>, sync_updates: bool) -> RunOptions {
        RunOptions {
            episodes,
            eval_at,
            config: tiny_config(LearnerConfig::default()),
            device: Device::Cpu,
            out: out.to_owned(),
            resume: false,
            sync_updates,
            wait_tick: WAIT_TICK,
        }
    }

    /// `config` with tiny networks, 3 seed episodes, G = 2, D = 2 and the run seed 7.
    fn tiny_config(config: LearnerConfig) -> ValidConfig {
        LearnerConfig {
            seed: 7,
            hidden_layers: 1,
            hidden_width: 32,
            critics: 3,
            critic_subset: 2,
            batch_size: 16,
            seed_episodes: 3,
            critic_iterations_per_episode: 2,
            actor_delay: 2,
            ..config
        }
        .validate()
        .expect("a valid configuration")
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
    fn counted_per_transition_the_trainer_runs_g_for_each_appended_transition() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut options = tiny(dir.path(), 5, vec![5], true);
        options.config = tiny_config(LearnerConfig {
            critic_iterations_per: UpdateUnit::Transition,
            ..LearnerConfig::default()
        });
        let summary = run_scripted(&options, &mut NoOperator).expect("run");
        let replay =
            ReplayStore::open_reader(&replay_path(dir.path()), &scripted_shapes()).expect("replay");
        let episodes = replay.episodes().expect("episodes");
        // The trainer starts on the seed_episodes-th (3rd) episode.
        let transitions: u64 = episodes[2..]
            .iter()
            .map(|e| {
                let rows = replay.episode_transitions(e.id).expect("transitions");
                rows.iter().filter(|t| !t.excluded).count() as u64
            })
            .sum();
        assert!(transitions > 3, "{transitions}");
        // G = 2 per transition; the actor every D = 2nd critic iteration.
        assert_eq!(summary.counters.critic_steps, 2 * transitions);
        assert_eq!(summary.counters.actor_steps, transitions);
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
    fn the_initial_fit_runs_once_when_the_seed_episodes_are_in() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut options = tiny(dir.path(), 6, vec![6], true);
        options.config = tiny_config(LearnerConfig {
            critic_prefit_iterations: 9,
            ..LearnerConfig::default()
        });
        let summary = run_scripted(&options, &mut NoOperator).expect("run");
        let regular = counters_after(6, 3, 2, 2);
        assert_eq!(summary.counters.critic_steps, regular.critic_steps + 9);
        assert_eq!(summary.counters.episodes, regular.episodes);
    }

    #[test]
    fn waiting_on_work_ticks_until_it_is_done() {
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_time()
            .build()
            .expect("a runtime");
        let mut waited = Vec::new();
        let slow = async {
            tokio::time::sleep(Duration::from_millis(300)).await;
            7
        };
        let every = Duration::from_millis(20);
        let out = runtime.block_on(while_waiting(slow, every, &mut |w| waited.push(w)));
        assert_eq!(out, 7);
        assert!(waited.len() >= 3, "{waited:?}");
        assert!(waited[0] >= every && waited.windows(2).all(|w| w[0] <= w[1]));
        // Work that is ready at once is never ticked for.
        let mut ticks = 0;
        runtime.block_on(while_waiting(async {}, every, &mut |_| ticks += 1));
        assert_eq!(ticks, 0);
    }

    /// Records when the rollout said it was waiting.
    #[derive(Default)]
    struct Waits(Vec<(u32, Duration)>);

    impl Observer for Waits {
        fn waiting(&mut self, index: u32, waited: Duration, _: Counters) {
            self.0.push((index, waited));
        }
    }

    #[test]
    fn a_rollout_waiting_for_the_initial_fit_says_so_while_it_waits() {
        let dir = tempfile::tempdir().expect("tempdir");
        // A trainer on its own thread, ticking every 5 ms, and an initial fit that takes
        // many ticks even on a fast machine.
        let mut options = tiny(dir.path(), 5, vec![5], false);
        options.wait_tick = Duration::from_millis(5);
        options.config = tiny_config(LearnerConfig {
            critic_prefit_iterations: 400,
            max_trainer_lag: 0,
            ..LearnerConfig::default()
        });
        let mut waits = Waits::default();
        let started = Instant::now();
        train(
            &options,
            &mut ScriptedEnvironment::default(),
            &mut NoOperator,
            &mut waits,
        )
        .expect("run");
        let took = started.elapsed();
        assert!(
            took > 10 * options.wait_tick,
            "the fit took only {took:?}: make it longer"
        );
        // The first online episode (4) waits for the fit after episode 3, and is told
        // about the wait as it goes.
        let after_seeding = waits.0.iter().filter(|(i, _)| *i == 3).count();
        assert!(after_seeding >= 2, "{:?}", waits.0);
        assert!(
            waits
                .0
                .windows(2)
                .all(|w| w[0].0 < w[1].0 || w[0].1 <= w[1].1)
        );
    }

    #[test]
    fn every_trained_evaluation_point_has_the_critics_diagnostics() {
        let dir = tempfile::tempdir().expect("tempdir");
        let options = tiny(dir.path(), 6, vec![5, 6], true);
        let summary = run_scripted(&options, &mut Watcher::default()).expect("run");
        let points: Vec<u32> = summary.report.critic.iter().map(|d| d.episodes).collect();
        assert_eq!(
            points,
            [5, 6],
            "the base policy's point has no trained critic"
        );
        for d in &summary.report.critic {
            assert!(d.critic.calibration.decisions > 0, "{d:?}");
            let a = d.critic.alignment.as_ref().expect("the watcher intervenes");
            assert!(a.chunks > 0 && a.at_base.offset_rms > 0.0, "{a:?}");
            assert!(d.critic.replay_spread.transitions > 0, "{d:?}");
        }
        // The checkpoint keeps them with its points (for a resume), and the report file
        // carries them.
        let state = read_run_state(&checkpoint_dir(dir.path())).expect("run state");
        let kept: Vec<u32> = state
            .evaluations
            .iter()
            .filter(|p| p.critic.is_some())
            .map(|p| p.episodes)
            .collect();
        assert_eq!(kept, [5, 6]);
        let json = std::fs::read_to_string(dir.path().join("report.json")).expect("report");
        assert!(json.contains("\"critic\"") && json.contains("auc_by_phase"));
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
    fn a_learner_whose_weights_diverged_is_refused_and_the_last_good_checkpoint_kept() {
        // Learning rates are capped far below overflow, so a run cannot be made to diverge
        // on purpose: the weights of a finished run's learner are poisoned instead, and
        // the trainer's checkpoint step is asked to save them.
        let dir = tempfile::tempdir().expect("tempdir");
        run_scripted(&tiny(dir.path(), 5, vec![5], true), &mut NoOperator).expect("run");
        let ckpt = checkpoint_dir(dir.path());
        let good = read_run_state(&ckpt).expect("run state");
        let manifest = std::fs::read(ckpt.join("run.json")).expect("run.json");
        let learner = load_checkpoint(&ckpt, Device::Cpu).expect("loads").learner;
        let critic = learner.var_stores()[1].trainable_variables();
        tch::no_grad(|| {
            let _ = critic[0].shallow_clone().fill_(f64::NAN);
        });
        let err = checkpoint::write(&ckpt, &learner, 6, good.clone()).expect_err("refused");
        let text = err.to_string();
        assert!(matches!(err, RunError::Diverged { .. }), "{text}");
        assert!(
            text.contains("non-finite") && text.contains("--resume"),
            "{text}"
        );
        // The manifest and the learner file it names are the good ones, untouched.
        assert_eq!(
            std::fs::read(ckpt.join("run.json")).expect("run.json"),
            manifest
        );
        assert!(!ckpt.join("learner-000006.pt").exists());
        let kept = load_checkpoint(&ckpt, Device::Cpu).expect("the last good checkpoint loads");
        assert_eq!(kept.trained_through, Some(good.trained_through));
    }

    #[test]
    fn a_poisoned_episode_stops_the_run_before_anything_of_it_is_stored() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut operator = PoisoningOperator::new(2);
        let err =
            run_scripted(&tiny(dir.path(), 5, vec![5], true), &mut operator).expect_err("poisoned");
        assert!(
            matches!(err, RunError::PoisonedEpisode { index: 2, .. }),
            "{err}"
        );
        assert!(err.to_string().contains("--resume"), "{err}");
        let check =
            host_learner::learner::check_store(&replay_path(dir.path()), true).expect("check");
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
