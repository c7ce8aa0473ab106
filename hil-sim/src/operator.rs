//! A simulated human operator who steps in when an episode is about to fail.
//!
//! [`SimOperator`] implements the seam's [`host_core::Operator`]. At the start of each
//! episode it looks at the simulated scene (rebuilt from the episode's configuration and
//! seed, as the loop builds it) and knows the motion that succeeds for it (the task's ideal
//! plan, joined to the committed region like any chunk). At a decision it judges that
//! failure impends when the policy's chunk strays from that motion by more than
//! `threshold × precision` of the task on the trainable position dims of the execution
//! region; it then takes over with probability `rate` and stays on for `engage_chunks`
//! chunks. Its own error depends on the mode (paper §4.3): absolute teleoperation must
//! produce the whole motion, so its timing and position errors are larger and its first
//! chunk jumps from where the robot is; a residual correction keeps the policy's velocity
//! profile and only mis-sizes the delta. Both set the chunk's [`Intervention`] flag.

use crate::base_policy::join_committed;
use crate::layout::{ACTION_DIMS, Action, BUDGET, Effector, TRAINABLE_DIMS};
use crate::rng::{SimRng, Stream};
use crate::tasks::{Plan, Skill, Task, TaskConfig, TaskKind};
use host_core::{DecisionInput, EpisodeInfo, EpisodePhase};
use protocol::{Intervention, S1Chunk};
use serde::{Deserialize, Serialize};

/// Which operator takes part in training episodes (the simulator's configuration, the
/// `[operator]` table of a run's TOML file).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum InterventionChoice {
    /// The paper's pairing: residual corrections on toss, absolute teleoperation on
    /// pen-cap and box-open.
    #[default]
    Auto,
    /// Residual corrections on every task.
    Residual,
    /// Absolute teleoperation on every task.
    Absolute,
    /// No operator.
    None,
}

/// The simulated operator's settings for a training run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OperatorSettings {
    /// Who intervenes.
    pub intervention: InterventionChoice,
    /// Probability of stepping in where failure impends.
    pub intervention_rate: f64,
    /// Deviation from the successful motion, in units of the task's precision, that
    /// counts as impending failure. 0.5 by default: the operator steps in before the
    /// throw is lost, not after.
    pub intervention_threshold: f64,
    /// Whether the operator also watches the base policy's seed episodes (it stabilises
    /// the early replay with successful corrections; the paper's seeds are base-only).
    pub seed_interventions: bool,
}

impl Default for OperatorSettings {
    fn default() -> Self {
        Self {
            intervention: InterventionChoice::Auto,
            intervention_rate: 1.0,
            intervention_threshold: 0.5,
            seed_interventions: true,
        }
    }
}

/// Why operator settings are unusable.
#[derive(Debug, Clone, PartialEq)]
pub struct SettingsError(pub String);

impl core::fmt::Display for SettingsError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "operator settings: {}", self.0)
    }
}

impl std::error::Error for SettingsError {}

impl OperatorSettings {
    /// Checks the ranges once.
    pub fn validate(&self) -> Result<(), SettingsError> {
        if !(0.0..=1.0).contains(&self.intervention_rate) {
            return Err(SettingsError(format!(
                "intervention_rate {} must be in [0, 1]",
                self.intervention_rate
            )));
        }
        if !(self.intervention_threshold.is_finite() && self.intervention_threshold >= 0.0) {
            return Err(SettingsError(format!(
                "intervention_threshold {} must be finite and non-negative",
                self.intervention_threshold
            )));
        }
        Ok(())
    }

    /// The intervention mode these settings give on `task` (`None`: no operator).
    pub fn mode(&self, task: TaskKind) -> Option<InterventionMode> {
        match self.intervention {
            InterventionChoice::Auto => Some(match task {
                TaskKind::Toss => InterventionMode::Residual,
                TaskKind::PenCap | TaskKind::BoxOpen => InterventionMode::Absolute,
            }),
            InterventionChoice::Residual => Some(InterventionMode::Residual),
            InterventionChoice::Absolute => Some(InterventionMode::Absolute),
            InterventionChoice::None => None,
        }
    }

    /// The training operator for `task` (`None`: nobody intervenes).
    pub fn operator(&self, task: TaskKind) -> Option<SimOperator> {
        let mode = self.mode(task)?;
        let config = OperatorConfig {
            threshold: self.intervention_threshold,
            ..OperatorConfig::new(mode).with_rate(self.intervention_rate)
        };
        Some(SimOperator::new(task, config).watching_seed_episodes(self.seed_interventions))
    }
}

/// How the operator intervenes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InterventionMode {
    /// VR teleoperation: the operator's chunk replaces the policy's from frame `n` on.
    Absolute,
    /// Hand controller: the operator's delta is added to the policy's chunk.
    Residual,
}

/// The operator's behaviour.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OperatorConfig {
    /// Mode.
    pub mode: InterventionMode,
    /// Probability of stepping in at a decision where failure impends.
    pub rate: f64,
    /// Deviation, in units of the task's precision, that counts as impending failure.
    pub threshold: f64,
    /// Chunks the operator stays on once engaged.
    pub engage_chunks: u32,
    /// Position error of the operator, in units of the task's precision (standard
    /// deviation of a per-chunk offset).
    pub position_error: f64,
    /// Absolute mode: standard deviation of the operator's speed (time-scale) error.
    pub timing_error: f64,
    /// Residual mode: standard deviation of the operator's gain error on the delta.
    pub gain_error: f64,
}

impl OperatorConfig {
    /// An operator in `mode` who always steps in when failure impends.
    pub fn new(mode: InterventionMode) -> Self {
        match mode {
            InterventionMode::Absolute => Self {
                mode,
                rate: 1.0,
                threshold: 1.0,
                engage_chunks: 4,
                position_error: 1.0,
                timing_error: 0.03,
                gain_error: 0.0,
            },
            InterventionMode::Residual => Self {
                mode,
                rate: 1.0,
                threshold: 1.0,
                engage_chunks: 4,
                position_error: 0.3,
                timing_error: 0.0,
                gain_error: 0.1,
            },
        }
    }

    /// With intervention probability `rate`.
    pub fn with_rate(mut self, rate: f64) -> Self {
        self.rate = rate;
        self
    }
}

/// The simulated operator.
#[derive(Debug, Clone)]
pub struct SimOperator {
    kind: TaskKind,
    config: OperatorConfig,
    watch_seed_episodes: bool,
    rng: SimRng,
    /// This episode's ideal plan, `None` while the operator sits the episode out.
    plan: Option<Plan>,
    engaged_left: u32,
    interventions: u32,
}

impl SimOperator {
    /// An operator on `kind`'s episodes; its randomness comes from each episode's seed.
    pub fn new(kind: TaskKind, config: OperatorConfig) -> Self {
        Self {
            kind,
            config,
            watch_seed_episodes: true,
            rng: SimRng::new(0, Stream::Operator),
            plan: None,
            engaged_left: 0,
            interventions: 0,
        }
    }

    /// Whether it also watches seed episodes (default: yes).
    pub fn watching_seed_episodes(mut self, watch: bool) -> Self {
        self.watch_seed_episodes = watch;
        self
    }

    /// Its configuration.
    pub fn config(&self) -> &OperatorConfig {
        &self.config
    }

    /// Chunks intervened on so far.
    pub fn interventions(&self) -> u32 {
        self.interventions
    }
}

impl host_core::Operator for SimOperator {
    fn begin(&mut self, episode: &EpisodeInfo) {
        self.rng = SimRng::new(episode.seed, Stream::Operator);
        self.engaged_left = 0;
        let watching = match episode.phase {
            EpisodePhase::Seed => self.watch_seed_episodes,
            EpisodePhase::Online => true,
            EpisodePhase::Evaluation => false,
        };
        let config = TaskConfig {
            kind: self.kind,
            index: episode.configuration as usize,
        };
        // The scene the loop builds for this episode: same configuration, same stream.
        self.plan = watching.then(|| {
            let task = Task::new(config, &mut SimRng::new(episode.seed, Stream::Task));
            task.scene().plan(Skill::Ideal)
        });
    }

    /// Looks at the decision and, if it steps in, rewrites `chunk` from frame `n` on and
    /// sets its flag. Returns what it did.
    fn intervene(&mut self, input: &DecisionInput<'_>, chunk: &mut S1Chunk) -> Intervention {
        let Some(plan) = &self.plan else {
            return Intervention::None;
        };
        let expert = join_committed(input.request, plan);
        let precision = self.kind.precision();
        if self.engaged_left == 0 {
            let deviation = (BUDGET..2 * BUDGET)
                .flat_map(|i| position_dims().map(move |d| (i, d)))
                .map(|(i, d)| (chunk.frames[i].0[d] - expert[i].0[d]).abs())
                .fold(0.0f32, f32::max);
            let impending = f64::from(deviation) > self.config.threshold * precision;
            if !(impending && self.rng.chance(self.config.rate)) {
                return Intervention::None;
            }
            self.engaged_left = self.config.engage_chunks.max(1);
        }
        self.engaged_left -= 1;
        self.interventions += 1;
        let sigma = self.config.position_error * precision;
        let mut offset = [0.0f32; ACTION_DIMS];
        for d in position_dims() {
            offset[d] = self.rng.gauss(sigma) as f32;
        }
        let flag = match self.config.mode {
            InterventionMode::Absolute => {
                // The operator's own motion at its own pace, from where its hand is.
                let warp = 1.0 + self.rng.gauss(self.config.timing_error);
                let t0 = f64::from(input.request.frame) + BUDGET as f64;
                for (i, frame) in chunk.frames.iter_mut().enumerate().skip(BUDGET) {
                    let t = t0 + (i - BUDGET) as f64 * warp;
                    let a = interpolate(plan, t);
                    for ((x, a), o) in frame.0.iter_mut().zip(a.0.iter()).zip(offset.iter()) {
                        *x = a + o;
                    }
                }
                Intervention::Absolute
            }
            InterventionMode::Residual => {
                let gain = (1.0 + self.rng.gauss(self.config.gain_error)) as f32;
                let frames = chunk.frames.iter_mut().zip(expert.iter());
                for (i, (frame, target)) in frames.enumerate().skip(BUDGET) {
                    let ramp = ((i + 1 - BUDGET) as f32 / BUDGET as f32).min(1.0);
                    for &d in TRAINABLE_DIMS.iter() {
                        let delta = gain * (target.0[d] - frame.0[d]);
                        frame.0[d] += delta + offset[d] * ramp;
                    }
                }
                Intervention::Residual
            }
        };
        chunk.intervention = flag;
        flag
    }
}

/// The Cartesian position dims of both arms.
fn position_dims() -> impl Iterator<Item = usize> {
    [Effector::Left, Effector::Right]
        .into_iter()
        .flat_map(|e| e.base()..e.base() + 3)
}

/// The plan at fractional frame `t` (linear between frames).
fn interpolate(plan: &Plan, t: f64) -> Action {
    let f0 = t.floor().max(0.0);
    let s = (t - f0) as f32;
    let a = plan.action(f0 as u32);
    let b = plan.action(f0 as u32 + 1);
    let mut out = Action::ZERO;
    for d in 0..ACTION_DIMS {
        out.0[d] = a.0[d] + (b.0[d] - a.0[d]) * s;
    }
    out
}
