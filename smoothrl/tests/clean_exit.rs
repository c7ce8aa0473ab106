//! Every known error path of a run ends the process with exit 1 and the error's text,
//! never a signal: the trainer's thread is stopped and joined before the error leaves the
//! run, so libtorch's global destructors never run beside it.
//!
//! Each path runs 20 times, each time in a child process (this test binary again) that
//! ends with `std::process::exit` as the `smoothrl` binary's `main` ends on an error; the
//! child first checks that no trainer thread is left (exit 3 if one is). The paths:
//!
//! - the robot fails a training episode while the trainer is busy with updates;
//! - the robot fails an evaluation episode;
//! - an episode carries a non-finite action (refused before it is stored);
//! - the checkpoint folder cannot be written (an error on the trainer's thread);
//! - `--resume` from a damaged learner file;
//! - another process holds the run folder;
//! - a fresh run into a folder that holds one.
//!
//! A learner that diverges is refused at its checkpoint step as an unwritable checkpoint is
//! (the same trainer-thread path); learning rates are capped below any rate that diverges
//! on purpose, so that path's own test poisons the weights (`run::tests`).

use host_core::scripted::{PoisoningOperator, ScriptedEnvironment};
use host_core::{
    Actor, EnvError, Environment, EpisodeInfo, EpisodeLog, EpisodePhase, NoOperator, Operator,
};
use host_learner::learner::LearnerConfig;
use smoothrl::run::{Quiet, RunOptions, checkpoint_dir, lock_folder, read_run_state, train};
use std::path::{Path, PathBuf};
use std::process::Command;
use tch::Device;

const CHILD_ENV: &str = "SMOOTHRL_CLEAN_EXIT_CHILD";
const FAILURE: &str = "the robot stopped on purpose";
const ATTEMPTS: usize = 20;

/// A known error path of `train`, and a fragment of the error it must end with.
#[derive(Debug, Clone, Copy, PartialEq)]
enum ErrorPath {
    TrainingEpisode,
    EvaluationEpisode,
    PoisonedEpisode,
    CheckpointUnwritable,
    DamagedLearnerFile,
    FolderInUse,
    RunExists,
}

impl ErrorPath {
    const ALL: [Self; 7] = [
        Self::TrainingEpisode,
        Self::EvaluationEpisode,
        Self::PoisonedEpisode,
        Self::CheckpointUnwritable,
        Self::DamagedLearnerFile,
        Self::FolderInUse,
        Self::RunExists,
    ];

    fn name(self) -> String {
        format!("{self:?}")
    }

    fn parse(name: &str) -> Self {
        Self::ALL
            .into_iter()
            .find(|p| p.name() == name)
            .expect("a known error path")
    }

    /// What the error's text must contain.
    fn expected_text(self) -> &'static str {
        match self {
            Self::TrainingEpisode | Self::EvaluationEpisode => FAILURE,
            Self::PoisonedEpisode => "was refused",
            Self::CheckpointUnwritable => "output folder",
            Self::DamagedLearnerFile => "cannot resume",
            Self::FolderInUse => "in use by another process",
            Self::RunExists => "already holds a run",
        }
    }
}

/// The scripted robot; it fails its `fail_training`-th training episode or its first
/// evaluation episode after `fail_evaluation_after` training episodes, and before its
/// `break_checkpoint_at`-th training episode it puts a file where the checkpoint folder is.
struct FaultyRobot {
    inner: ScriptedEnvironment,
    out: PathBuf,
    fail_training: Option<u32>,
    fail_evaluation_after: Option<u32>,
    break_checkpoint_at: Option<u32>,
    training: u32,
}

impl FaultyRobot {
    fn new(out: &Path) -> Self {
        Self {
            inner: ScriptedEnvironment::default(),
            out: out.to_owned(),
            fail_training: None,
            fail_evaluation_after: None,
            break_checkpoint_at: None,
            training: 0,
        }
    }
}

impl Environment for FaultyRobot {
    fn task(&self) -> &str {
        self.inner.task()
    }
    fn token_dims(&self) -> usize {
        self.inner.token_dims()
    }
    fn training_episode(&self, run_seed: u64, index: u32) -> EpisodeInfo {
        self.inner.training_episode(run_seed, index)
    }
    fn evaluation_set(&self, run_seed: u64) -> Vec<EpisodeInfo> {
        self.inner.evaluation_set(run_seed)
    }
    fn run_episode(
        &mut self,
        episode: &EpisodeInfo,
        actor: &mut dyn Actor,
        operator: &mut dyn Operator,
    ) -> Result<EpisodeLog, EnvError> {
        if episode.phase == EpisodePhase::Evaluation {
            if self
                .fail_evaluation_after
                .is_some_and(|n| self.training >= n)
            {
                return Err(EnvError::Failed(FAILURE.to_owned()));
            }
        } else {
            self.training += 1;
            if self.fail_training == Some(self.training) {
                return Err(EnvError::Failed(FAILURE.to_owned()));
            }
            if self.break_checkpoint_at == Some(self.training) {
                let ckpt = checkpoint_dir(&self.out);
                // Absent until the first checkpoint; either way a file takes its place.
                let _ = std::fs::remove_dir_all(&ckpt);
                std::fs::write(&ckpt, b"not a folder").expect("a file in its place");
            }
        }
        self.inner.run_episode(episode, actor, operator)
    }
}

/// A run of `episodes`. A `busy` trainer has long updates to do (many critic iterations
/// per episode, on its own thread): the rollout runs at most one episode ahead of it, so an
/// error on the 4th training episode meets the trainer in the middle of episode 3's
/// updates. Otherwise the updates are short, for the paths where the trainer's work does
/// not matter.
fn options(out: &Path, episodes: u32, eval_at: Vec<u32>, busy: bool) -> RunOptions {
    let config = LearnerConfig {
        seed: 3,
        hidden_layers: 1,
        hidden_width: if busy { 64 } else { 16 },
        critics: 3,
        critic_subset: 2,
        batch_size: if busy { 64 } else { 8 },
        seed_episodes: 2,
        critic_iterations_per_episode: if busy { 60 } else { 2 },
        actor_delay: 2,
        ..LearnerConfig::default()
    }
    .validate()
    .expect("config");
    RunOptions {
        episodes,
        eval_at,
        config,
        device: Device::Cpu,
        out: out.into(),
        resume: false,
        sync_updates: false,
        wait_tick: smoothrl::run::WAIT_TICK,
    }
}

/// A finished short run in `out`.
fn finished_run(out: &Path) {
    let mut robot = FaultyRobot::new(out);
    train(
        &options(out, 3, vec![3], false),
        &mut robot,
        &mut NoOperator,
        &mut Quiet,
    )
    .expect("the first run");
}

/// The child: the error path `path` in `out`, then exit 1 with the error, as `main` does.
fn child(path: ErrorPath, out: &Path) -> ! {
    let mut robot = FaultyRobot::new(out);
    let mut operator: Box<dyn Operator> = Box::new(NoOperator);
    let busy = matches!(
        path,
        ErrorPath::TrainingEpisode | ErrorPath::PoisonedEpisode
    );
    let mut run = options(out, 8, vec![8], busy);
    let mut _holder = None;
    match path {
        ErrorPath::TrainingEpisode => robot.fail_training = Some(4),
        ErrorPath::EvaluationEpisode => {
            run.eval_at = vec![4, 8];
            robot.fail_evaluation_after = Some(4);
        }
        ErrorPath::PoisonedEpisode => {
            // Evaluations run without the operator: its 4th episode is the 4th training one.
            operator = Box::new(PoisoningOperator::new(4))
        }
        ErrorPath::CheckpointUnwritable => {
            run.eval_at = vec![4, 8];
            robot.break_checkpoint_at = Some(3);
        }
        ErrorPath::DamagedLearnerFile => {
            finished_run(out);
            let ckpt = checkpoint_dir(out);
            let state = read_run_state(&ckpt).expect("run state");
            let file = ckpt.join(&state.learner_file);
            let mut bytes = std::fs::read(&file).expect("learner file");
            let middle = bytes.len() / 2;
            bytes[middle] ^= 0x40;
            std::fs::write(&file, bytes).expect("damage it");
            run.resume = true;
        }
        ErrorPath::FolderInUse => {
            std::fs::create_dir_all(out).expect("run folder");
            _holder = Some(lock_folder(out).expect("the holder's lock"));
        }
        ErrorPath::RunExists => finished_run(out),
    }
    match train(&run, &mut robot, operator.as_mut(), &mut Quiet) {
        Ok(_) => {
            println!("the run finished");
            std::process::exit(0)
        }
        Err(e) => {
            // The run has returned: none of its threads may be left in libtorch.
            if let Some(thread) = live_thread("smoothrl-trainer") {
                eprintln!("thread {thread} still runs after the run returned: {e}");
                std::process::exit(3)
            }
            eprintln!("smoothrl: error: {e}");
            std::process::exit(1)
        }
    }
}

/// The name of a thread of this process whose name starts as `name` does (Linux keeps 15
/// bytes of it), if one is alive.
fn live_thread(name: &str) -> Option<String> {
    let prefix = &name[..name.len().min(15)];
    std::fs::read_dir("/proc/self/task")
        .ok()?
        .flatten()
        .filter_map(|t| std::fs::read_to_string(t.path().join("comm")).ok())
        .map(|comm| comm.trim().to_owned())
        .find(|comm| comm.starts_with(prefix))
}

/// Runs `path` in [`ATTEMPTS`] child processes (this test, `test_name`, again) and checks
/// each one's exit code and error text.
fn exits_1_every_time(test_name: &str, path: ErrorPath) {
    if let Ok(spec) = std::env::var(CHILD_ENV) {
        let (name, out) = spec.split_once(':').expect("path:out");
        child(ErrorPath::parse(name), Path::new(out));
    }
    let dir = tempfile::tempdir().expect("tempdir");
    for attempt in 0..ATTEMPTS {
        let out = dir.path().join(format!("run-{attempt}"));
        let output = Command::new(std::env::current_exe().expect("test binary"))
            .args(["--exact", test_name, "--nocapture"])
            .env(CHILD_ENV, format!("{}:{}", path.name(), out.display()))
            .output()
            .expect("child runs");
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert_eq!(
            output.status.code(),
            Some(1),
            "{path:?}, attempt {attempt}: {:?} (a signal has no code)\n{stderr}",
            output.status
        );
        assert!(
            stderr.contains(path.expected_text()),
            "{path:?}, attempt {attempt}: {stderr}"
        );
    }
}

#[test]
fn a_failed_training_episode_while_the_trainer_is_busy_exits_1_every_time() {
    exits_1_every_time(
        "a_failed_training_episode_while_the_trainer_is_busy_exits_1_every_time",
        ErrorPath::TrainingEpisode,
    );
}

#[test]
fn a_failed_evaluation_episode_exits_1_every_time() {
    exits_1_every_time(
        "a_failed_evaluation_episode_exits_1_every_time",
        ErrorPath::EvaluationEpisode,
    );
}

#[test]
fn a_poisoned_episode_exits_1_every_time() {
    exits_1_every_time(
        "a_poisoned_episode_exits_1_every_time",
        ErrorPath::PoisonedEpisode,
    );
}

#[test]
fn an_unwritable_checkpoint_exits_1_every_time() {
    exits_1_every_time(
        "an_unwritable_checkpoint_exits_1_every_time",
        ErrorPath::CheckpointUnwritable,
    );
}

#[test]
fn resuming_from_a_damaged_learner_file_exits_1_every_time() {
    exits_1_every_time(
        "resuming_from_a_damaged_learner_file_exits_1_every_time",
        ErrorPath::DamagedLearnerFile,
    );
}

#[test]
fn a_folder_in_use_exits_1_every_time() {
    exits_1_every_time("a_folder_in_use_exits_1_every_time", ErrorPath::FolderInUse);
}

#[test]
fn a_fresh_run_into_a_used_folder_exits_1_every_time() {
    exits_1_every_time(
        "a_fresh_run_into_a_used_folder_exits_1_every_time",
        ErrorPath::RunExists,
    );
}
