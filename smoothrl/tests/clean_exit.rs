//! An error in the middle of a run, while the trainer's thread is busy with an update,
//! ends the process with exit 1 and the error's text, never a signal: the trainer's thread
//! is stopped and joined before the error leaves the run, so libtorch's global
//! destructors never run beside it. Each run is a child process (this test binary again),
//! ended by `std::process::exit` as the `smoothrl` binary's `main` ends on an error; the
//! child first checks that no trainer thread is left (exit 3 if one is).

use host_core::scripted::ScriptedEnvironment;
use host_core::{
    Actor, EnvError, Environment, EpisodeInfo, EpisodeLog, EpisodePhase, NoOperator, Operator,
};
use host_learner::learner::LearnerConfig;
use smoothrl::run::{Quiet, RunOptions, train};
use std::process::Command;
use tch::Device;

const CHILD_ENV: &str = "SMOOTHRL_CLEAN_EXIT_CHILD";
const FAILURE: &str = "the robot stopped on purpose";

/// The scripted robot, whose `fail_at`-th training episode fails.
struct FailingRobot {
    inner: ScriptedEnvironment,
    fail_at: u32,
    training: u32,
}

impl Environment for FailingRobot {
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
        if episode.phase != EpisodePhase::Evaluation {
            self.training += 1;
            if self.training == self.fail_at {
                return Err(EnvError::Failed(FAILURE.to_owned()));
            }
        }
        self.inner.run_episode(episode, actor, operator)
    }
}

/// The child: a run whose trainer has long updates to do (many critic iterations per
/// episode, on its own thread) when the robot fails; exit 1 with the error, as `main` does.
fn child(out: &str) -> ! {
    let config = LearnerConfig {
        seed: 3,
        hidden_layers: 1,
        hidden_width: 64,
        critics: 3,
        critic_subset: 2,
        batch_size: 64,
        seed_episodes: 2,
        // The rollout runs at most one episode ahead of the trainer: when the 4th training
        // episode fails, the trainer is in the middle of episode 3's updates.
        critic_iterations_per_episode: 60,
        actor_delay: 2,
        ..LearnerConfig::default()
    }
    .validate()
    .expect("config");
    let options = RunOptions {
        episodes: 8,
        eval_at: vec![8],
        config,
        device: Device::Cpu,
        out: out.into(),
        resume: false,
        sync_updates: false,
    };
    let mut robot = FailingRobot {
        inner: ScriptedEnvironment::default(),
        fail_at: 4,
        training: 0,
    };
    match train(&options, &mut robot, &mut NoOperator, &mut Quiet) {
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

#[test]
fn an_error_while_the_trainer_is_busy_exits_1_every_time() {
    if let Ok(out) = std::env::var(CHILD_ENV) {
        child(&out);
    }
    let dir = tempfile::tempdir().expect("tempdir");
    for attempt in 0..20 {
        let out = dir.path().join(format!("run-{attempt}"));
        let output = Command::new(std::env::current_exe().expect("test binary"))
            .args([
                "--exact",
                "an_error_while_the_trainer_is_busy_exits_1_every_time",
                "--nocapture",
            ])
            .env(CHILD_ENV, &out)
            .output()
            .expect("child runs");
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert_eq!(
            output.status.code(),
            Some(1),
            "attempt {attempt}: {:?} (a signal has no code)\n{stderr}",
            output.status
        );
        assert!(stderr.contains(FAILURE), "attempt {attempt}: {stderr}");
    }
}
