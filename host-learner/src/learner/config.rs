//! Hyper-parameters of the learning rule (loadable from TOML) and the tensor shapes it
//! runs on.
//!
//! A [`LearnerConfig`] is the keys as written: parsed from TOML, changed by an ablation
//! ([`super::ablation`]), given the run's seed. [`LearnerConfig::validate`] then checks
//! every value, once, into a [`ValidConfig`], which cannot be changed: the learner, the
//! rule and the runs hold only that.
//!
//! Defaults are the paper's values where §4.3 gives them (`G`, `D`, batch, 3 × 512,
//! correction bound 0.05, 50 seed episodes) and standard TD3 / REDQ practice where it
//! says only "standard off-policy actor-critic practice"; each such choice is noted on
//! its field.

use super::error::{LearnerError, Result};
pub use host_core::transition::{MAX_SHAPE_DIM, Shapes};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The trainable action dimensions on S1 ([`protocol::s1::TRAINABLE_DIMS`]): both arms
/// and both grippers. Torso and head keep the base policy's actions.
pub const S1_TRAINABLE_DIMS: [usize; protocol::s1::TRAINABLE] = protocol::s1::TRAINABLE_DIMS;

/// Largest intervention margin `κ`: the return lost per bound of distance from the
/// operator's frames. Returns lie in `[0, 1]`, so beyond 10 a margin row says nothing more.
pub const MAX_INTERVENTION_MARGIN: f64 = 10.0;

/// Most critic iterations of the initial fit (hours of updates on a CPU).
pub const MAX_PREFIT_ITERATIONS: u32 = 1_000_000;

/// Hyper-parameters of the actor–critic update (paper §3.3–3.4, §4.3, Algorithm 1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerConfig {
    /// `G`: critic iterations per appended episode, or per appended transition with
    /// `critic_iterations_per = "transition"` (paper: 5).
    pub critic_iterations_per_episode: u32,
    /// What `G` counts: `"episode"` (`G` iterations per appended episode, this learner's
    /// default) or `"transition"` (`G` per appended transition, as Algorithm 1 counts its
    /// `τ` and REDQ its update-to-data ratio: about 18 times the updates on toss).
    pub critic_iterations_per: UpdateUnit,
    /// `D`: the actor step and the soft target update run every `D`-th critic iteration
    /// (paper: 5).
    pub actor_delay: u32,
    /// Transitions per batch (paper: 256).
    pub batch_size: usize,
    /// Hidden layers of the actor and of each critic (paper: 3).
    pub hidden_layers: usize,
    /// Units per hidden layer (paper: 512).
    pub hidden_width: usize,
    /// Largest |residual| the actor may add to the reference action (paper: 0.05).
    pub correction_bound: f64,
    /// `N`: critics in the REDQ ensemble (REDQ's default: 10).
    pub critics: usize,
    /// `M`: size of the random subset the target minimum is taken over (REDQ: 2).
    pub critic_subset: usize,
    /// Discount per control frame; a backup over the `2n`-frame span discounts by
    /// `gamma^(2n)` (0.886 at S1's `n = 6`). 0.99 gives an effective horizon of about
    /// 100 frames (3.3 s at 30 Hz), enough to carry a sparse end-of-episode reward back
    /// over the final approach of each task.
    pub gamma: f64,
    /// Soft target update rate `tau` (TD3: 0.005).
    pub tau: f64,
    /// Adam step size of the actor (TD3: 3e-4).
    pub actor_lr: f64,
    /// Adam step size of the critics (TD3: 3e-4).
    pub critic_lr: f64,
    /// Standard deviation of the TD3 target-smoothing noise, as a fraction of
    /// `correction_bound` (TD3's 0.2 of the action range, here of the residual range).
    pub target_noise: f64,
    /// Clip of the target-smoothing noise, as a fraction of `correction_bound` (TD3: 0.5).
    pub target_noise_clip: f64,
    /// Weight of the behaviour-cloning anchor `‖a − a_target‖²` (Eq. 5; the paper gives no
    /// value). 10: the operator's corrections on the toss swing are about 0.016 on a few
    /// dims, so at weight 1 the anchor's pull toward them is small next to the value
    /// gradient of a critic still learning, and toss stays at the base policy's rate
    /// through 150 episodes; at 10 the actor takes the corrections up.
    pub w_bc: f64,
    /// Weight of the value term `−Q` (1 in the paper; 0 is the `bc-only` ablation: the
    /// actor learns from the BC anchor and the smoothness penalty alone).
    pub w_q: f64,
    /// The BC anchor as a per-frame mean squared error over the execution and committed
    /// frames and the trainable dims (the paper's "MSE"), rather than their sum: it
    /// divides the term by `2n × trainable dims` (240 on S1), so a `w_bc` of order one
    /// lets the value term lead.
    pub bc_per_frame: bool,
    /// Scale the value term by `1 / mean |Q|` of the batch (detached), as TD3+BC does, so
    /// `w_q` weighs it against BC whatever the return's scale.
    pub q_normalised: bool,
    /// `β` of the guarded value term: the actor maximises the ensemble's lower bound
    /// `mean_i Q_i − β · std_i Q_i` on each sample, so it cannot climb where the critics
    /// disagree (where the actor would run into one critic's error). 0, the default, is
    /// the paper's ensemble mean.
    pub value_lower_bound: f64,
    /// What the critics see of the committed frames `[0, n)` (the `no-committed` and
    /// `no-truncation` ablations change it).
    pub committed_input: CommittedInput,
    /// How the critics take action frames: as they are, or as offsets from the base
    /// policy's reference in units of `correction_bound`.
    pub critic_actions: CriticActions,
    /// Overall weight of the smoothness penalty (Eq. 5).
    pub w_smooth: f64,
    /// What the smoothness penalty is taken over: the executed actions (the paper's
    /// term) or the actor's residual on them.
    pub smoothness_of: SmoothnessOf,
    /// Relative weights `w_k` of `‖Δ^k a‖²` for k = 1 (velocity), 2 (acceleration),
    /// 3 (jerk). Velocity is weighted lowest because the literal `‖Δ¹a‖²` also penalises
    /// the base policy's own motion, not only a jump at the chunk boundary.
    pub w_k: [f64; 3],
    /// Fraction of every batch drawn from the intervened transitions, the rest from the
    /// whole replay (symmetric sampling, as RLPD and HIL-SERL mix demonstrations and
    /// online data at 0.5). 0, the default, samples the replay uniformly, as the paper
    /// does. The operator's chunks are the replay's largest action contrast and a few
    /// per cent of it; this is how much of each critic and actor step sees them.
    pub intervened_fraction: f64,
    /// `κ` of the intervention margin (`rule::margin_targets`): at each intervened chunk
    /// of a batch, the actor's own execution frames are valued at the operator's TD
    /// target less `κ` times their RMS distance from the operator's frames in units of
    /// `correction_bound`, beside the regular rows. 0, the default, adds no row, as the
    /// paper. At most [`MAX_INTERVENTION_MARGIN`].
    pub intervention_margin: f64,
    /// The critics' initial fit: critic iterations (each a critic step and the soft
    /// target update) run once on the seed episodes, before the first regular update
    /// and the actor's first step. The paper's seed episodes "provide the critic with an
    /// initial fit"; with `G` per episode that is 5 steps. 0, the default, runs none.
    pub critic_prefit_iterations: u32,
    /// Base-policy-only episodes that seed the replay before any update (paper: 50).
    pub seed_episodes: u32,
    /// Standard deviation of the Gaussian exploration noise added to the actor's residual
    /// in training episodes, as a fraction of `correction_bound`. 0: as in the paper, the
    /// operator's interventions are the exploration. Independent noise per frame is jitter
    /// on position targets (0.1 of the bound is 5 mm a frame, 0.15 m/s at 30 Hz), which by
    /// itself spoils most toss releases. Evaluation episodes never explore.
    pub exploration_noise: f64,
    /// Time constant, in frames, of the exploration noise (`crate::exploration`): 0 draws
    /// it independently per frame; above 0 it is smooth in time and continuous across the
    /// chunks' seams. Longer than an episode (or above 1000 frames) is refused.
    pub exploration_correlation_frames: f64,
    /// How many appended episodes the trainer may still owe updates for when the rollout
    /// starts an online episode. On a robot an episode takes longer than its `G`
    /// updates, so the trainer keeps up by itself; the simulator runs far faster than real
    /// time and, unthrottled, would roll out most online episodes with the initial actor.
    /// 1: the trainer trains on episode `e − 1` while episode `e` runs.
    pub max_trainer_lag: u32,
    /// Seed of network initialisation, target noise, subset draws and batch sampling.
    pub seed: u64,
}

/// What the critics take for the committed frames `[0, n)` of a chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum CommittedInput {
    /// The method (`"recorded"`): `Q(z, s, ã[0,n), a[n,2n))` with `ã` the frames the robot
    /// really issued (the replay's, and the next decision's for the target), and the
    /// actor's value gradient truncated to its `a[n,2n)`.
    #[default]
    #[serde(rename = "recorded", alias = "replay")]
    Recorded,
    /// The `no-committed` ablation (`"none"`): `Q(z, s, a[n,2n))`, no committed frames at
    /// all.
    #[serde(rename = "none")]
    Omitted,
    /// The `no-truncation` ablation (`"actor-untruncated"`): in the actor step and the TD
    /// target the critics get the (target) actor's own `a[0,n)` in place of `ã`, and the
    /// value gradient flows through the actor's whole `[0, 2n)` output. The critics still
    /// learn on the replay's `ã`, what was really committed.
    #[serde(rename = "actor-untruncated", alias = "actor")]
    ActorUntruncated,
}

/// How the critics take the action frames of their input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum CriticActions {
    /// The frames as issued (positions, next to a token of unit-scale features: a
    /// correction within the bound moves them by at most 0.05).
    #[default]
    Absolute,
    /// `(a − ā) / correction_bound`: each frame's offset from the base policy's reference
    /// for that frame (the decision's `ā[0,2n)`; for the TD target the next decision's),
    /// so an actor's correction spans `[−1, 1]` at the critics' input. The reference
    /// itself is not an input: the token and the state carry what the base policy saw.
    Offset,
}

/// What the smoothness penalty differentiates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum SmoothnessOf {
    /// The executed sequence `sg[ã[0,n)] ++ a[n,2n)`, as Eq. 5 writes it: the base
    /// policy's own motion is penalised too.
    #[default]
    Action,
    /// What the actor adds to it: `sg[ã[0,n) − ā[0,n)] ++ (a − ā)[n,2n)`. The base
    /// policy's motion costs nothing; a wobble the actor adds, and a step at the seam
    /// against the base policy's continuation, do.
    Residual,
}

impl LearnerConfig {
    /// The critics' input width for `shapes`: `Z + S + 2n·A`, or `Z + S + n·A` without
    /// the committed frames.
    pub fn critic_input(&self, shapes: &Shapes) -> usize {
        match self.committed_input {
            CommittedInput::Omitted => {
                shapes.critic_input() - shapes.region_frames * shapes.trainable()
            }
            CommittedInput::Recorded | CommittedInput::ActorUntruncated => shapes.critic_input(),
        }
    }
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self {
            critic_iterations_per_episode: 5,
            critic_iterations_per: UpdateUnit::Episode,
            actor_delay: 5,
            batch_size: 256,
            hidden_layers: 3,
            hidden_width: 512,
            correction_bound: 0.05,
            critics: 10,
            critic_subset: 2,
            gamma: 0.99,
            tau: 0.005,
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            target_noise: 0.2,
            target_noise_clip: 0.5,
            w_bc: 10.0,
            w_q: 1.0,
            bc_per_frame: false,
            q_normalised: false,
            value_lower_bound: 0.0,
            committed_input: CommittedInput::Recorded,
            critic_actions: CriticActions::Absolute,
            w_smooth: 1.0,
            smoothness_of: SmoothnessOf::Action,
            w_k: [0.1, 1.0, 1.0],
            intervened_fraction: 0.0,
            intervention_margin: 0.0,
            critic_prefit_iterations: 0,
            seed_episodes: 50,
            exploration_noise: 0.0,
            exploration_correlation_frames: 0.0,
            max_trainer_lag: 1,
            seed: 0,
        }
    }
}

impl LearnerConfig {
    /// Parses TOML text; keys left out keep their defaults, unknown keys are an error.
    /// The values are checked by [`LearnerConfig::validate`].
    pub fn from_toml_str(text: &str) -> Result<Self> {
        Self::parse(text, PathBuf::from("<string>"))
    }

    /// Reads and parses a TOML file (checked by [`LearnerConfig::validate`]).
    pub fn load(path: &Path) -> Result<Self> {
        let text =
            host_core::config_file::read_config(path).map_err(|source| LearnerError::Io {
                path: path.to_owned(),
                source,
            })?;
        Self::parse(&text, path.to_owned())
    }

    fn parse(text: &str, path: PathBuf) -> Result<Self> {
        toml::from_str(text).map_err(|source| LearnerError::Toml { path, source })
    }

    /// The standard deviation of the target noise in action units.
    pub fn target_noise_std(&self) -> f64 {
        self.target_noise * self.correction_bound
    }

    /// The clip of the target noise in action units.
    pub fn target_noise_limit(&self) -> f64 {
        self.target_noise_clip * self.correction_bound
    }

    /// Checks every value, once: the checked configuration the learner is built from.
    /// Apply ablations and the run's seed before, since a [`ValidConfig`] cannot change.
    pub fn validate(self) -> Result<ValidConfig> {
        positive_int(
            "critic_iterations_per_episode",
            self.critic_iterations_per_episode,
        )?;
        positive_int("actor_delay", self.actor_delay)?;
        positive_int("batch_size", self.batch_size)?;
        positive_int("hidden_layers", self.hidden_layers)?;
        positive_int("hidden_width", self.hidden_width)?;
        positive_int("critics", self.critics)?;
        at_most(
            "critic_iterations_per_episode",
            self.critic_iterations_per_episode,
            MAX_CRITIC_ITERATIONS,
        )?;
        at_most("batch_size", self.batch_size, MAX_BATCH_SIZE)?;
        at_most("hidden_layers", self.hidden_layers, MAX_HIDDEN_LAYERS)?;
        at_most("hidden_width", self.hidden_width, MAX_HIDDEN_WIDTH)?;
        at_most("critics", self.critics, MAX_CRITICS)?;
        if self.critic_subset == 0 || self.critic_subset > self.critics {
            return Err(invalid(
                "critic_subset",
                format!(
                    "{} must be between 1 and critics = {}",
                    self.critic_subset, self.critics
                ),
            ));
        }
        positive_real("correction_bound", self.correction_bound)?;
        at_most_real(
            "correction_bound",
            self.correction_bound,
            MAX_CORRECTION_BOUND,
        )?;
        if !(self.gamma > 0.0 && self.gamma <= 1.0) {
            return Err(invalid(
                "gamma",
                format!("{} must be in (0, 1]", self.gamma),
            ));
        }
        if !(self.tau > 0.0 && self.tau <= 1.0) {
            return Err(invalid("tau", format!("{} must be in (0, 1]", self.tau)));
        }
        positive_real("actor_lr", self.actor_lr)?;
        positive_real("critic_lr", self.critic_lr)?;
        at_most_real("actor_lr", self.actor_lr, MAX_LEARNING_RATE)?;
        at_most_real("critic_lr", self.critic_lr, MAX_LEARNING_RATE)?;
        non_negative("target_noise", self.target_noise)?;
        non_negative("target_noise_clip", self.target_noise_clip)?;
        at_most_real("target_noise", self.target_noise, MAX_NOISE_FRACTION)?;
        at_most_real(
            "target_noise_clip",
            self.target_noise_clip,
            MAX_NOISE_FRACTION,
        )?;
        non_negative("w_bc", self.w_bc)?;
        non_negative("w_q", self.w_q)?;
        non_negative("w_smooth", self.w_smooth)?;
        at_most_real("w_bc", self.w_bc, MAX_LOSS_WEIGHT)?;
        at_most_real("w_q", self.w_q, MAX_LOSS_WEIGHT)?;
        at_most_real("w_smooth", self.w_smooth, MAX_LOSS_WEIGHT)?;
        non_negative("value_lower_bound", self.value_lower_bound)?;
        at_most_real(
            "value_lower_bound",
            self.value_lower_bound,
            MAX_LOWER_BOUND_WIDTH,
        )?;
        non_negative("exploration_noise", self.exploration_noise)?;
        at_most_real(
            "exploration_noise",
            self.exploration_noise,
            MAX_NOISE_FRACTION,
        )?;
        non_negative(
            "exploration_correlation_frames",
            self.exploration_correlation_frames,
        )?;
        if self.exploration_correlation_frames > 1000.0 {
            return Err(invalid(
                "exploration_correlation_frames",
                format!(
                    "{} frames is longer than any episode (at most 1000)",
                    self.exploration_correlation_frames
                ),
            ));
        }
        for w in self.w_k {
            non_negative("w_k", w)?;
            at_most_real("w_k", w, MAX_LOSS_WEIGHT)?;
        }
        if self.critic_prefit_iterations > MAX_PREFIT_ITERATIONS {
            return Err(invalid(
                "critic_prefit_iterations",
                format!(
                    "{} is more than {MAX_PREFIT_ITERATIONS}",
                    self.critic_prefit_iterations
                ),
            ));
        }
        non_negative("intervened_fraction", self.intervened_fraction)?;
        at_most_real("intervened_fraction", self.intervened_fraction, 1.0)?;
        non_negative("intervention_margin", self.intervention_margin)?;
        at_most_real(
            "intervention_margin",
            self.intervention_margin,
            MAX_INTERVENTION_MARGIN,
        )?;
        Ok(ValidConfig(self))
    }
}

/// A [`LearnerConfig`] that [`LearnerConfig::validate`] accepted: the only way to make
/// one. It reads as the configuration it holds and cannot be changed; to try other values,
/// take a copy ([`ValidConfig::to_config`]) and validate that.
#[derive(Debug, Clone, PartialEq)]
pub struct ValidConfig(LearnerConfig);

impl ValidConfig {
    /// A copy of the keys, to change and validate again.
    pub fn to_config(&self) -> LearnerConfig {
        self.0.clone()
    }
}

impl std::ops::Deref for ValidConfig {
    type Target = LearnerConfig;

    fn deref(&self) -> &LearnerConfig {
        &self.0
    }
}

/// Ceiling of `correction_bound`, in action units (radians or metres): a residual of 10
/// exceeds any joint's range (±π) and any reach; beyond it the residual's products in f32
/// grow toward overflow.
pub const MAX_CORRECTION_BOUND: f64 = 10.0;
/// Ceiling of the noise scales (`target_noise`, `target_noise_clip`, `exploration_noise`),
/// as fractions of `correction_bound`: ten times the bound is already noise the residual's
/// clip throws away.
pub const MAX_NOISE_FRACTION: f64 = 10.0;
/// Ceiling of `actor_lr` and `critic_lr`. An Adam step moves each weight by about the
/// rate, so a rate of 1 already moves every weight by its own typical size at each step;
/// useful rates are 1e-5 to 1e-2.
pub const MAX_LEARNING_RATE: f64 = 1.0;
/// Ceiling of `value_lower_bound`, in ensemble standard deviations: ten already ranks
/// actions by the critics' disagreement alone.
pub const MAX_LOWER_BOUND_WIDTH: f64 = 10.0;
/// Ceiling of the loss weights (`w_bc`, `w_q`, `w_smooth`, each `w_k`): far above any
/// useful value, low enough that a weighted term stays finite in f32.
pub const MAX_LOSS_WEIGHT: f64 = 1e6;

/// Memory the learner may plan to hold: its parameters in every copy it keeps and one
/// update's activations ([`LearnerConfig::memory_bytes`]). Configurations beyond it are
/// refused before anything is allocated.
pub const MEMORY_BUDGET_BYTES: u64 = 8 << 30;
/// Copies of each actor parameter the learner side holds: online weights, gradient,
/// target, Adam's two moments and its scratch, the published snapshot and the rollout's
/// network.
pub const ACTOR_COPIES: u64 = 8;
/// Copies of each critic parameter: online weights, gradient (through autograd every
/// critic's is held until the step's updates; by hand on the CPU one per thread, so this
/// is an upper bound there), target, Adam's two moments and its scratch.
pub const CRITIC_COPIES: u64 = 6;
/// Activation values kept per hidden unit, batch row and critic in one update (forward
/// output, LayerNorm statistics and output, their gradients, the target pass).
pub const ACTIVATION_COPIES: u64 = 8;
/// Ceiling of `critics` (REDQ ensembles are tens of members).
pub const MAX_CRITICS: usize = 1024;
/// Ceiling of `hidden_layers`.
pub const MAX_HIDDEN_LAYERS: usize = 64;
/// Ceiling of `hidden_width`.
pub const MAX_HIDDEN_WIDTH: usize = 1 << 16;
/// Ceiling of `batch_size`.
pub const MAX_BATCH_SIZE: usize = 1 << 20;
/// Ceiling of `critic_iterations_per_episode`.
pub const MAX_CRITIC_ITERATIONS: u32 = 1 << 20;

/// What the update-to-data ratio `G` counts ([`LearnerConfig::critic_iterations_per`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum UpdateUnit {
    /// `G` critic iterations for each appended episode.
    #[default]
    Episode,
    /// `G` critic iterations for each trainable transition the episode appended.
    Transition,
}

impl LearnerConfig {
    /// Bytes the learner plans to hold for `shapes`: parameters × 4 bytes × the copies
    /// kept ([`ACTOR_COPIES`], [`CRITIC_COPIES`]) plus one update's hidden activations,
    /// computed with checked arithmetic. An error names the setting that overflows or
    /// exceeds [`MEMORY_BUDGET_BYTES`].
    pub fn memory_bytes(&self, shapes: &Shapes) -> Result<u64> {
        let over = || {
            invalid(
                "hidden_width",
                format!(
                    "critics = {}, hidden_layers = {}, hidden_width = {}, batch_size = {} need \
                     more than the learner's memory budget of {} GiB",
                    self.critics,
                    self.hidden_layers,
                    self.hidden_width,
                    self.batch_size,
                    MEMORY_BUDGET_BYTES >> 30
                ),
            )
        };
        let n = |v: usize| u64::try_from(v).map_err(|_| over());
        let (layers, width) = (n(self.hidden_layers)?, n(self.hidden_width)?);
        // in·w + w (+ LayerNorm 2w), (layers − 1) × (w·w + 3w), w·out + out.
        let mlp = |input: u64, output: u64| -> Option<u64> {
            let first = input
                .checked_mul(width)?
                .checked_add(width.checked_mul(3)?)?;
            let hidden = width
                .checked_mul(width)?
                .checked_add(width.checked_mul(3)?)?;
            let rest = hidden.checked_mul(layers.checked_sub(1)?)?;
            let last = width.checked_mul(output)?.checked_add(output)?;
            first.checked_add(rest)?.checked_add(last)
        };
        let actor = mlp(n(shapes.actor_input())?, n(shapes.actor_output())?).ok_or_else(over)?;
        let critic = mlp(n(self.critic_input(shapes))?, 1)
            .and_then(|c| c.checked_mul(n(self.critics).ok()?))
            .ok_or_else(over)?;
        let activations = n(self.batch_size)?
            .checked_mul(n(self.critics)?)
            .and_then(|v| v.checked_mul(layers))
            .and_then(|v| v.checked_mul(width))
            .and_then(|v| v.checked_mul(ACTIVATION_COPIES));
        let values = actor
            .checked_mul(ACTOR_COPIES)
            .zip(critic.checked_mul(CRITIC_COPIES))
            .and_then(|(a, c)| a.checked_add(c))
            .zip(activations)
            .and_then(|(p, a)| p.checked_add(a));
        let bytes = values.and_then(|v| v.checked_mul(4)).ok_or_else(over)?;
        if bytes > MEMORY_BUDGET_BYTES {
            return Err(over());
        }
        Ok(bytes)
    }
}

fn at_most<T: PartialOrd + std::fmt::Display>(field: &'static str, value: T, max: T) -> Result<()> {
    if value > max {
        return Err(invalid(
            field,
            format!("{value} is above the ceiling {max}"),
        ));
    }
    Ok(())
}

fn invalid(field: &'static str, reason: String) -> LearnerError {
    LearnerError::InvalidConfig { field, reason }
}

fn positive_int<T: TryInto<u64> + Copy>(field: &'static str, value: T) -> Result<()> {
    if value.try_into().unwrap_or(u64::MAX) == 0 {
        return Err(invalid(field, "must be at least 1".to_owned()));
    }
    Ok(())
}

fn positive_real(field: &'static str, value: f64) -> Result<()> {
    if !(value.is_finite() && value > 0.0) {
        return Err(invalid(
            field,
            format!("{value} must be a finite number > 0"),
        ));
    }
    Ok(())
}

fn at_most_real(field: &'static str, value: f64, max: f64) -> Result<()> {
    if value > max {
        return Err(invalid(
            field,
            format!("{value} is above the ceiling {max}"),
        ));
    }
    Ok(())
}

fn non_negative(field: &'static str, value: f64) -> Result<()> {
    if !(value.is_finite() && value >= 0.0) {
        return Err(invalid(
            field,
            format!("{value} must be a finite number >= 0"),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// TOML text parsed, then validated.
    fn checked(text: &str) -> Result<ValidConfig> {
        LearnerConfig::from_toml_str(text).and_then(LearnerConfig::validate)
    }

    #[test]
    fn defaults_are_the_papers_values() {
        let c = LearnerConfig::default();
        assert_eq!(c.critic_iterations_per_episode, 5);
        assert_eq!(c.actor_delay, 5);
        assert_eq!(c.batch_size, 256);
        assert_eq!((c.hidden_layers, c.hidden_width), (3, 512));
        assert_eq!(c.correction_bound, 0.05);
        assert_eq!((c.critics, c.critic_subset), (10, 2));
        assert_eq!(c.seed_episodes, 50);
        assert!((c.target_noise_std() - 0.01).abs() < 1e-12);
        assert!((c.target_noise_limit() - 0.025).abs() < 1e-12);
        c.clone().validate().expect("defaults are valid");
        let s = Shapes::s1(256);
        s.validate().expect("S1 shapes are valid");
        assert_eq!(s.trainable(), 20);
        assert_eq!(s.actor_input(), 256 + 64 + 12 * 20);
    }

    #[test]
    fn toml_overrides_some_keys_and_keeps_the_rest() {
        let c = LearnerConfig::from_toml_str("critics = 4\ngamma = 0.98\nw_k = [1.0, 2.0, 3.0]\n")
            .expect("valid TOML");
        assert_eq!(c.critics, 4);
        assert_eq!(c.gamma, 0.98);
        assert_eq!(c.w_k, [1.0, 2.0, 3.0]);
        assert_eq!(c.batch_size, 256);
    }

    #[test]
    fn sizes_above_their_ceilings_or_the_memory_budget_are_typed_errors() {
        for (text, field) in [
            ("critics = 100000", "critics"),
            ("hidden_layers = 100000000", "hidden_layers"),
            ("hidden_width = 4611686018427387904", "hidden_width"),
            ("batch_size = 4611686018427387904", "batch_size"),
        ] {
            let err = checked(text).expect_err(text);
            assert!(
                matches!(err, LearnerError::InvalidConfig { field: f, .. } if f == field),
                "{text}: {err}"
            );
        }
        let shapes = Shapes::s1(256);
        let defaults = LearnerConfig::default()
            .memory_bytes(&shapes)
            .expect("the defaults fit");
        assert!(defaults < MEMORY_BUDGET_BYTES / 8, "{defaults}");
        // Each size under its own ceiling, together far over the budget.
        let big = LearnerConfig {
            critics: MAX_CRITICS,
            hidden_layers: MAX_HIDDEN_LAYERS,
            hidden_width: MAX_HIDDEN_WIDTH,
            ..LearnerConfig::default()
        };
        big.clone()
            .validate()
            .expect("each size is within its ceiling");
        let err = big.memory_bytes(&shapes).expect_err("over the budget");
        assert!(err.to_string().contains("memory budget"), "{err}");
        let huge_shapes = Shapes {
            z_dim: usize::MAX,
            ..Shapes::s1(256)
        };
        assert!(huge_shapes.validate().is_err());
    }

    #[test]
    fn unknown_keys_are_an_error() {
        let err = LearnerConfig::from_toml_str("critcs = 4\n").expect_err("typo must fail");
        let text = err.to_string();
        assert!(text.contains("critcs"), "{text}");
    }

    #[test]
    fn bad_values_name_the_field() {
        let err = checked("critic_subset = 11\n").expect_err("M > N");
        assert!(
            err.to_string().contains("critic_subset") && err.to_string().contains("10"),
            "{err}"
        );
        for text in [
            "gamma = 1.5",
            "tau = 0.0",
            "actor_lr = -1.0",
            // Upper limits: an f32 overflow in the trainer, or no physical sense.
            "correction_bound = 1e39",
            "correction_bound = 11.0",
            "exploration_noise = 1e39",
            "target_noise = 20.0",
            "target_noise_clip = 1e30",
            "actor_lr = 1e39",
            "actor_lr = 1.5",
            "critic_lr = 1e300",
            "w_bc = 1e7",
            "w_smooth = 1e300",
            "value_lower_bound = -1.0",
            "value_lower_bound = 11.0",
            "intervention_margin = -0.5",
            "intervention_margin = 10.5",
            "w_bc = nan",
            "batch_size = 0",
        ] {
            let err = checked(text).expect_err(text);
            let field = text.split(' ').next().unwrap_or_default();
            assert!(err.to_string().contains(field), "{text}: {err}");
        }
    }

    #[test]
    fn config_file_round_trips() {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("learner.toml");
        let c = LearnerConfig {
            seed: 42,
            w_bc: 3.0,
            ..LearnerConfig::default()
        };
        std::fs::write(&path, toml::to_string(&c).expect("serialise")).expect("write");
        assert_eq!(LearnerConfig::load(&path).expect("load"), c);
        let missing = LearnerConfig::load(&dir.path().join("nope.toml")).expect_err("missing");
        assert!(missing.to_string().contains("nope.toml"), "{missing}");
    }

    #[test]
    fn trainable_dims_must_fit_the_action() {
        let mut s = Shapes::s1(8);
        s.trainable_dims = vec![3, 2];
        assert!(s.validate().is_err());
        s.trainable_dims = vec![30, 31];
        assert!(s.validate().is_err());
    }
}
