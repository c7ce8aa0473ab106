//! The simulated robot as the learner's [`Environment`]: each episode on the real stack
//! ([`SimLoop`]: executor, CAN frames, motor nodes, plant) in simulated time.
//!
//! Training episodes cycle through the task's configurations (the evaluation set's, as in
//! the paper), each reset with its poses varied around the nominal ones as a person
//! resetting the scene by hand leaves them. The evaluation set is the nominal
//! configurations; the held-out set is the same configurations varied from seeds that no
//! training episode uses. Every seed derives from the run seed with SplitMix64, so a run
//! seed reproduces every episode.

use crate::base_policy::{BasePolicySettings, FaultsError, TOKEN_DIMS, VlaFaults};
use crate::episode::ExecutionMode;
use crate::sim_loop::{CameraPolicy, SimLoop};
use crate::tasks::{TaskConfig, TaskKind, episode_seed};
use host_core::{
    Actor, EnvError, Environment, EpisodeInfo, EpisodeLog, EpisodePhase, Operator, Reset,
};

/// How the simulator runs episodes (the `[simulator]` table of a run's TOML file).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimulatorSettings {
    /// Execution of the seed and online episodes; evaluation is always asynchronous, as
    /// deployed. `"synchronous"` is the `sync` ablation.
    pub training_execution: TrainingExecution,
    /// The simulated base policy's faults per task (`[simulator.base_policy.toss]`, ...):
    /// the calibrated model unless a table says otherwise. They hold for every episode,
    /// evaluation included.
    pub base_policy: BasePolicySettings,
}

/// Execution of training episodes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TrainingExecution {
    /// The robot keeps executing while the next chunk is inferred (as deployed).
    #[default]
    Asynchronous,
    /// The robot pauses at every chunk boundary until the chunk arrives.
    Synchronous,
}

impl SimulatorSettings {
    /// The environment of `kind` these settings describe.
    pub fn environment(&self, kind: TaskKind) -> SimEnvironment {
        let mode = match self.training_execution {
            TrainingExecution::Asynchronous => ExecutionMode::Asynchronous,
            TrainingExecution::Synchronous => ExecutionMode::Synchronous,
        };
        SimEnvironment::new(kind)
            .with_training_mode(mode)
            .with_vla_faults(self.base_policy.faults(kind))
    }

    /// Checks the ranges once (the base policy's fault models).
    pub fn validate(&self) -> Result<(), FaultsError> {
        self.base_policy.validate()
    }

    /// The `[simulator]` table of a run's TOML file `text`, checked (the defaults where it
    /// has none; the file's other tables are its other readers'). What `hil-policy-server`
    /// and `hil-host` read with `--simulator-settings`, so that they serve the same base
    /// policy as the in-process runs of that file.
    pub fn from_run_toml(text: &str) -> Result<Self, String> {
        let mut table: toml::Table = toml::from_str(text).map_err(|e| e.to_string())?;
        let settings: Self = match table.remove("simulator") {
            Some(value) => value.try_into().map_err(|e| format!("[simulator]: {e}"))?,
            None => Self::default(),
        };
        settings.validate().map_err(|e| e.to_string())?;
        Ok(settings)
    }

    /// [`Self::from_run_toml`] of the file at `path`.
    pub fn from_run_file(path: &std::path::Path) -> Result<Self, String> {
        let text = host_core::config_file::read_config(path)
            .map_err(|e| format!("reading {}: {e}", path.display()))?;
        Self::from_run_toml(&text).map_err(|e| format!("{}: {e}", path.display()))
    }
}

/// One task of the simulator, run in process.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimEnvironment {
    kind: TaskKind,
    mode: ExecutionMode,
    training_mode: ExecutionMode,
    faults: VlaFaults,
}

impl SimEnvironment {
    /// `kind`'s episodes in the asynchronous loop, as deployed.
    pub fn new(kind: TaskKind) -> Self {
        Self {
            kind,
            mode: ExecutionMode::Asynchronous,
            training_mode: ExecutionMode::Asynchronous,
            faults: VlaFaults::calibrated(kind),
        }
    }

    /// The simulated base policy with the fault model `faults` (default: the calibrated one).
    pub fn with_vla_faults(mut self, faults: VlaFaults) -> Self {
        self.faults = faults;
        self
    }

    /// The simulated base policy's fault model.
    pub fn vla_faults(&self) -> &VlaFaults {
        &self.faults
    }

    /// The same episodes, training and evaluation, in `mode` (the synchronous baseline).
    pub fn with_mode(mut self, mode: ExecutionMode) -> Self {
        self.mode = mode;
        self.training_mode = mode;
        self
    }

    /// Training episodes (seed and online) in `mode`, evaluation as before: the `sync`
    /// ablation trains with pauses at chunk boundaries and is evaluated as deployed.
    pub fn with_training_mode(mut self, mode: ExecutionMode) -> Self {
        self.training_mode = mode;
        self
    }

    /// The task.
    pub fn kind(&self) -> TaskKind {
        self.kind
    }

    /// Runs `episode` as [`Environment::run_episode`] does, with `policy` as the base
    /// policy instead of the simulated one where given (a policy server's client).
    pub fn run_with_policy(
        &self,
        episode: &EpisodeInfo,
        actor: &mut dyn Actor,
        operator: &mut dyn Operator,
        policy: Option<&mut dyn CameraPolicy>,
    ) -> Result<EpisodeLog, EnvError> {
        let index = episode.configuration as usize;
        if index >= self.kind.eval_size() {
            return Err(EnvError::UnknownConfiguration(episode.configuration));
        }
        let config = TaskConfig::new(self.kind, index).with_reset(episode.reset);
        let mode = match episode.phase {
            EpisodePhase::Evaluation => self.mode,
            EpisodePhase::Seed | EpisodePhase::Online => self.training_mode,
        };
        let mut episode_loop = SimLoop::new(config, episode.seed, mode)
            .with_vla_faults(self.faults)
            .with_phase(episode.phase)
            .with_actor(actor)
            .with_operator(operator);
        if let Some(policy) = policy {
            episode_loop = episode_loop.with_base_policy(policy);
        }
        Ok(episode_loop.run().log(*episode))
    }
}

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The seed the evaluation episodes of run `seed` derive from (the same at every point,
/// so the points differ only by training; unrelated to the training episodes' seeds).
pub fn eval_seed(seed: u64) -> u64 {
    splitmix(seed ^ 0x4556_414C_5345_4544)
}

/// The seed the held-out episodes of run `seed` derive from (unrelated to the training
/// episodes' and the nominal evaluation's).
pub fn held_out_seed(seed: u64) -> u64 {
    splitmix(seed ^ 0x484F_4C44_4F55_5421)
}

/// Training episode `index` (1-based) of run `seed`: its configuration (reset varied) and
/// episode seed.
pub fn training_episode(task: TaskKind, seed: u64, index: u32) -> (TaskConfig, u64) {
    let configs = TaskConfig::eval_set(task);
    let config = configs[(index as usize).saturating_sub(1) % configs.len()];
    (
        config.with_reset(Reset::Varied),
        splitmix(splitmix(seed) ^ u64::from(index)),
    )
}

/// One evaluation episode per configuration of `kind`, seeded from `set_seed`, reset as
/// `reset`.
fn evaluation_episodes(kind: TaskKind, set_seed: u64, reset: Reset) -> Vec<EpisodeInfo> {
    TaskConfig::eval_set(kind)
        .into_iter()
        .map(|config| {
            let seed = episode_seed(set_seed, config);
            EpisodeInfo {
                episode: (seed & 0xFFFF_FFFF) as u32,
                configuration: config.index as u32,
                seed,
                phase: EpisodePhase::Evaluation,
                reset,
            }
        })
        .collect()
}

impl Environment for SimEnvironment {
    fn task(&self) -> &str {
        self.kind.name()
    }

    fn token_dims(&self) -> usize {
        TOKEN_DIMS
    }

    fn training_episode(&self, run_seed: u64, index: u32) -> EpisodeInfo {
        let (config, seed) = training_episode(self.kind, run_seed, index);
        EpisodeInfo {
            episode: (seed & 0xFFFF_FFFF) as u32,
            configuration: config.index as u32,
            seed,
            phase: EpisodePhase::Online,
            reset: config.reset,
        }
    }

    fn evaluation_set(&self, run_seed: u64) -> Vec<EpisodeInfo> {
        evaluation_episodes(self.kind, eval_seed(run_seed), Reset::Nominal)
    }

    fn held_out_set(&self, run_seed: u64) -> Vec<EpisodeInfo> {
        evaluation_episodes(self.kind, held_out_seed(run_seed), Reset::Varied)
    }

    fn run_episode(
        &mut self,
        episode: &EpisodeInfo,
        actor: &mut dyn Actor,
        operator: &mut dyn Operator,
    ) -> Result<EpisodeLog, EnvError> {
        self.run_with_policy(episode, actor, operator, None)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_run_file_sets_the_base_policys_faults_per_task() {
        let text = r#"
            w_smooth = 0.5
            [operator]
            target_success = 0.5
            [simulator]
            training_execution = "synchronous"
            [simulator.base_policy.toss]
            roughness_m = 0.0
            [simulator.base_policy.box-open]
            preset = "tidy"
        "#;
        let settings = SimulatorSettings::from_run_toml(text).unwrap_or_default();
        assert_eq!(settings.training_execution, TrainingExecution::Synchronous);
        let toss = settings.base_policy.faults(TaskKind::Toss);
        assert_eq!(toss.roughness_m, 0.0);
        assert_eq!(toss.seam_m, VlaFaults::calibrated(TaskKind::Toss).seam_m);
        assert_eq!(
            settings.base_policy.faults(TaskKind::BoxOpen),
            VlaFaults::tidy(TaskKind::BoxOpen)
        );
        assert_eq!(
            *settings.environment(TaskKind::Toss).vla_faults(),
            toss,
            "the environment runs the model the file gives"
        );
        // No table: the calibrated models.
        let plain = SimulatorSettings::from_run_toml("w_q = 1.0").unwrap_or_default();
        assert_eq!(plain, SimulatorSettings::default());
        for bad in [
            "[simulator.base_policy.toss]\nroughness = 0.0",
            "[simulator.base_policy.tosss]\nroughness_m = 0.0",
            "[simulator.base_policy.pen-cap]\nseam_m = -1.0",
            "[simulator.base_policy.toss]\nroughness_band_hz = [3.0, 20.0]",
        ] {
            assert!(SimulatorSettings::from_run_toml(bad).is_err(), "{bad}");
        }
    }
}
