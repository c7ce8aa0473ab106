//! A simulated person who steps in when an episode is about to fail, as a person would.
//!
//! [`SimOperator`] implements the seam's [`host_core::Operator`]. It knows nothing the
//! person at a real robot would not:
//!
//! * **Perception.** At the start of each episode it looks at the scene from where it
//!   stands and misjudges every position by a lateral error that grows with the distance
//!   and a depth error that grows with its square ([`PersonModel`]): millimetres close up,
//!   centimetres for a bin more than a metre and a half away. The motion it has in mind is
//!   the task's ideal plan for the scene *as it perceived it*.
//! * **Judgement.** It watches what the robot is doing: the actions the controller is
//!   executing now (the request's committed region). Where the hand strays from the
//!   motion it has in mind by more than it can see (`visible_deviation`), it takes over
//!   for the rest of the episode.
//! * **Reaction.** Its correction starts a reaction time (at least 200 ms) after the
//!   frame at which it saw the deviation, ramped in over a few frames.
//! * **Execution.** Its own hand errs (paper §4.3): absolute teleoperation must produce
//!   the whole motion, so it adds a timing (speed) error and a per-chunk position error, and
//!   its first chunk jumps from where the robot is; a residual correction keeps the
//!   policy's velocity profile and mis-sizes the delta with a gain error, plus a small
//!   offset.
//! * **Balance.** It only helps while the recent training episodes succeed less often than
//!   a target ratio (the paper's "balanced ratio of successful and failed episodes"), so it
//!   steps in less as the policy improves. It does not watch the seed episodes by default.
//!
//! Both modes set the chunk's [`Intervention`] flag.

use crate::base_policy::join_committed;
use crate::geometry::{Vec3, vec3};
use crate::layout::{ACTION_DIMS, Action, BUDGET, Effector, HORIZON, TRAINABLE_DIMS};
use crate::rng::{SimRng, Stream};
use crate::tasks::{Plan, Skill, Task, TaskConfig, TaskKind};
use host_core::{DecisionInput, EpisodeInfo, EpisodePhase};
use protocol::{Intervention, Outcome, S1Chunk};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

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
    /// The fraction of successful training episodes the operator keeps up: it helps
    /// while the recent episodes succeed less often than this (0.5: a balanced ratio).
    pub target_success: f64,
    /// How many recent training episodes the operator keeps in mind.
    pub window: u32,
    /// Mean reaction time, ms (every draw is at least [`MIN_REACTION_MS`]).
    pub reaction_ms: f64,
    /// Whether the operator also watches the base policy's seed episodes (the paper's
    /// seeds are the base policy alone).
    pub seed_interventions: bool,
}

impl Default for OperatorSettings {
    fn default() -> Self {
        Self {
            intervention: InterventionChoice::Auto,
            target_success: 0.5,
            window: 10,
            reaction_ms: PersonModel::HUMAN.reaction_mean_ms,
            seed_interventions: false,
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

/// The shortest reaction time a person has, ms.
pub const MIN_REACTION_MS: f64 = 200.0;

/// Largest recent-episode window, episodes.
pub const MAX_WINDOW: u32 = 1000;

impl OperatorSettings {
    /// Checks the ranges once.
    pub fn validate(&self) -> Result<(), SettingsError> {
        if !(0.0..=1.0).contains(&self.target_success) {
            return Err(SettingsError(format!(
                "target_success {} must be in [0, 1]",
                self.target_success
            )));
        }
        if !(1..=MAX_WINDOW).contains(&self.window) {
            return Err(SettingsError(format!(
                "window {} must be in 1..={MAX_WINDOW} episodes",
                self.window
            )));
        }
        if !(self.reaction_ms.is_finite() && (MIN_REACTION_MS..=5000.0).contains(&self.reaction_ms))
        {
            return Err(SettingsError(format!(
                "reaction_ms {} must be in [{MIN_REACTION_MS}, 5000] (nobody reacts faster)",
                self.reaction_ms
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
        let mut config = OperatorConfig::new(mode).balanced(self.target_success, self.window);
        config.person.reaction_mean_ms = self.reaction_ms;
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

/// What a person perceives and how fast and how well its hand follows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PersonModel {
    /// Where its eyes are (world, m): beside the robot for a residual hand controller,
    /// the robot's head camera in VR.
    pub eye: Vec3,
    /// Lateral perception error per metre of distance (standard deviation, rad).
    pub lateral_per_m: f64,
    /// Depth perception error per square metre of distance (standard deviation, 1/m).
    pub depth_per_m2: f64,
    /// The smallest deviation of the hand from the intended motion it notices, m.
    pub visible_deviation: f64,
    /// Mean reaction time, ms.
    pub reaction_mean_ms: f64,
    /// Standard deviation of the reaction time, ms.
    pub reaction_sd_ms: f64,
    /// Residual mode: mean gain on the delta it means to apply (people under-correct).
    pub gain_mean: f64,
    /// Residual mode: standard deviation of the gain, per episode.
    pub gain_sd: f64,
    /// Standard deviation of its hand's position offset, per chunk, m.
    pub offset_sd: f64,
    /// Absolute mode: standard deviation of its speed (time-scale) error, per chunk.
    pub timing_sd: f64,
}

impl PersonModel {
    /// A person beside the robot with a hand controller (calibrated on toss's far bins:
    /// about 80 % success with residual corrections).
    pub const HUMAN: Self = Self {
        eye: vec3(-0.40, -0.70, 1.65),
        lateral_per_m: 0.004,
        depth_per_m2: 0.004,
        visible_deviation: 0.008,
        reaction_mean_ms: 300.0,
        reaction_sd_ms: 50.0,
        gain_mean: 0.95,
        gain_sd: 0.05,
        offset_sd: 0.001,
        timing_sd: 0.0,
    };

    /// The same person teleoperating in VR through the robot's head camera (calibrated on
    /// toss's far bins: about 30 % success).
    pub const VR: Self = Self {
        eye: vec3(0.05, 0.0, 1.45),
        offset_sd: 0.006,
        timing_sd: 0.04,
        ..Self::HUMAN
    };

    /// Perceives the world point `p`: a lateral error across the line of sight and a
    /// depth error along it.
    pub fn perceive(&self, p: Vec3, rng: &mut SimRng) -> Vec3 {
        let ray = p - self.eye;
        let d = ray.norm();
        if d < 1e-6 {
            return p;
        }
        let u = ray / d;
        let lateral = self.lateral_per_m * d;
        let depth = self.depth_per_m2 * d * d;
        let mut out = p;
        // Isotropic error, then its component along the ray resized to the depth error.
        let e = vec3(rng.gauss(1.0), rng.gauss(1.0), rng.gauss(1.0));
        let along = e.dot(&u);
        for k in 0..3 {
            let across = e[k] - along * u[k];
            out[k] += lateral * across + depth * along * u[k];
        }
        out
    }

    fn reaction_frames(&self, mean_ms: f64, rng: &mut SimRng) -> u32 {
        let ms = (mean_ms + rng.gauss(self.reaction_sd_ms)).max(MIN_REACTION_MS);
        (ms * f64::from(protocol::s1::FRAME_RATE_HZ) / 1000.0).ceil() as u32
    }
}

/// When the operator helps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Balance {
    /// It helps while the recent episodes' success rate is below this.
    pub target_success: f64,
    /// How many recent episodes count.
    pub window: u32,
}

/// The operator's behaviour.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OperatorConfig {
    /// Mode.
    pub mode: InterventionMode,
    /// The person.
    pub person: PersonModel,
    /// When it helps (`None`: in every episode it watches).
    pub balance: Option<Balance>,
}

impl OperatorConfig {
    /// A person in `mode` who helps in every episode it watches.
    pub fn new(mode: InterventionMode) -> Self {
        let person = match mode {
            InterventionMode::Absolute => PersonModel::VR,
            InterventionMode::Residual => PersonModel::HUMAN,
        };
        Self {
            mode,
            person,
            balance: None,
        }
    }

    /// Helping only while the last `window` episodes succeed less often than
    /// `target_success`.
    pub fn balanced(mut self, target_success: f64, window: u32) -> Self {
        self.balance = Some(Balance {
            target_success,
            window,
        });
        self
    }
}

/// What the operator has in mind for the episode it helps in.
#[derive(Debug, Clone)]
struct Helping {
    /// The ideal plan for the scene as it perceived it.
    plan: Plan,
    /// Its reaction time this episode, frames.
    reaction: u32,
    /// Its gain on a residual delta this episode.
    gain: f32,
    /// Episode frame from which its correction takes effect, once it saw a deviation.
    from_frame: Option<u32>,
}

/// The simulated operator.
#[derive(Debug, Clone)]
pub struct SimOperator {
    kind: TaskKind,
    config: OperatorConfig,
    watch_seed_episodes: bool,
    rng: SimRng,
    helping: Option<Helping>,
    recent: VecDeque<bool>,
    interventions: u32,
    episodes_helped: u32,
}

impl SimOperator {
    /// An operator on `kind`'s episodes; its randomness comes from each episode's seed.
    pub fn new(kind: TaskKind, config: OperatorConfig) -> Self {
        Self {
            kind,
            config,
            watch_seed_episodes: false,
            rng: SimRng::new(0, Stream::Operator),
            helping: None,
            recent: VecDeque::new(),
            interventions: 0,
            episodes_helped: 0,
        }
    }

    /// Whether it also watches seed episodes (default: no).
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

    /// This episode's reaction: the frame at which it saw the hand stray, and the frame
    /// from which its correction acts (`None`: it has seen nothing to correct).
    pub fn reaction(&self) -> Option<(u32, u32)> {
        let h = self.helping.as_ref()?;
        h.from_frame.map(|from| (from - h.reaction, from))
    }

    /// Episodes it set out to help in so far.
    pub fn episodes_helped(&self) -> u32 {
        self.episodes_helped
    }

    /// Whether it helps in the next episode it watches.
    pub fn wants_to_help(&self) -> bool {
        match self.config.balance {
            None => true,
            Some(_) if self.recent.is_empty() => true,
            Some(b) => {
                let successes = self.recent.iter().filter(|s| **s).count();
                (successes as f64) < b.target_success * self.recent.len() as f64
            }
        }
    }
}

impl host_core::Operator for SimOperator {
    fn begin(&mut self, episode: &EpisodeInfo) {
        self.rng = SimRng::new(episode.seed, Stream::Operator);
        let watching = match episode.phase {
            EpisodePhase::Seed => self.watch_seed_episodes,
            EpisodePhase::Online => true,
            EpisodePhase::Evaluation => false,
        };
        self.helping = None;
        if !(watching && self.wants_to_help()) {
            return;
        }
        self.episodes_helped += 1;
        let config =
            TaskConfig::new(self.kind, episode.configuration as usize).with_reset(episode.reset);
        // The scene the loop builds for this episode (same configuration, same stream), as
        // the person sees it.
        let task = Task::new(config, &mut SimRng::new(episode.seed, Stream::Task));
        let person = self.config.person;
        let perceived = task
            .scene()
            .map_points(|p| person.perceive(p, &mut self.rng));
        let reaction = person.reaction_frames(person.reaction_mean_ms, &mut self.rng);
        let gain = (person.gain_mean + self.rng.gauss(person.gain_sd)) as f32;
        self.helping = Some(Helping {
            plan: perceived.plan(Skill::Ideal),
            reaction,
            gain,
            from_frame: None,
        });
    }

    /// Watches what the robot executes and, once it has reacted to a deviation it saw,
    /// rewrites `chunk` from its correction's first frame on and sets its flag.
    fn intervene(&mut self, input: &DecisionInput<'_>, chunk: &mut S1Chunk) -> Intervention {
        let Some(helping) = &mut self.helping else {
            return Intervention::None;
        };
        let t0 = input.request.frame;
        if helping.from_frame.is_none() {
            // A person sees the motion, not its jitter: the hand's path over a few frames.
            let committed = &input.request.committed;
            let intended: Vec<Action> = (0..committed.len())
                .map(|i| helping.plan.action(t0 + i as u32))
                .collect();
            let seen = (0..committed.len()).find(|&i| {
                position_dims().any(|d| {
                    seen_deviation(committed, &intended, i, d).abs()
                        > self.config.person.visible_deviation
                })
            });
            let Some(i) = seen else {
                return Intervention::None;
            };
            helping.from_frame = Some(t0 + i as u32 + helping.reaction);
        }
        let Some(from) = helping.from_frame else {
            return Intervention::None;
        };
        // Chunk frame from which the correction acts; nothing before the execution region.
        let first = (from.saturating_sub(t0) as usize).max(BUDGET);
        if first >= 2 * BUDGET {
            return Intervention::None;
        }
        self.interventions += 1;
        let person = self.config.person;
        let mut offset = [0.0f32; ACTION_DIMS];
        for d in position_dims() {
            offset[d] = self.rng.gauss(person.offset_sd) as f32;
        }
        let ramp = |i: usize| ((i + 1 - first) as f32 / RAMP_FRAMES as f32).min(1.0);
        let flag = match self.config.mode {
            InterventionMode::Absolute => {
                // Its own motion at its own pace, from where its hand is.
                let warp = 1.0 + self.rng.gauss(person.timing_sd);
                let start = f64::from(t0) + first as f64;
                for (i, frame) in chunk.frames.iter_mut().enumerate().skip(first) {
                    let t = start + (i - first) as f64 * warp;
                    let a = interpolate(&helping.plan, t);
                    for ((x, a), o) in frame.0.iter_mut().zip(a.0.iter()).zip(offset.iter()) {
                        *x = a + o;
                    }
                }
                Intervention::Absolute
            }
            InterventionMode::Residual => {
                // The stick follows the deviation of the motion the person sees (the
                // chunk's path over a few frames): its hand cannot cancel the jitter.
                let expert = join_committed(input.request, &helping.plan);
                let gain = helping.gain;
                let seen = chunk.frames;
                for (i, frame) in chunk.frames.iter_mut().enumerate().skip(first) {
                    let w = ramp(i);
                    for &d in TRAINABLE_DIMS.iter() {
                        let deviation = -seen_deviation(&seen, &expert, i, d) as f32;
                        frame.0[d] += w * (gain * deviation + offset[d]);
                    }
                }
                Intervention::Residual
            }
        };
        chunk.intervention = flag;
        flag
    }

    fn end(&mut self, episode: &EpisodeInfo, outcome: Outcome) {
        if episode.phase == EpisodePhase::Evaluation {
            return;
        }
        let window = self.config.balance.map_or(1, |b| b.window.max(1)) as usize;
        self.recent.push_back(outcome == Outcome::Success);
        while self.recent.len() > window {
            self.recent.pop_front();
        }
    }
}

/// Frames over which a residual correction ramps in.
const RAMP_FRAMES: usize = 3;

const _: () = assert!(2 * BUDGET <= HORIZON);

/// Frames on each side over which a person's eye averages the hand's path.
const SEEN_HALF_WIDTH: usize = 2;

/// How far dim `d` of `frames[i]` strays from `intended[i]` as a person sees it: the mean
/// deviation over the frames within [`SEEN_HALF_WIDTH`] of it (167 ms), which a 10-14 Hz
/// jitter averages out of while a stray of the path stays.
fn seen_deviation(frames: &[Action], intended: &[Action], i: usize, d: usize) -> f64 {
    let lo = i.saturating_sub(SEEN_HALF_WIDTH);
    let hi = (i + SEEN_HALF_WIDTH + 1)
        .min(frames.len())
        .min(intended.len());
    (lo..hi)
        .map(|j| f64::from(frames[j].0[d] - intended[j].0[d]))
        .sum::<f64>()
        / (hi - lo).max(1) as f64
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
