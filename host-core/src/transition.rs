//! Transitions built from per-decision records, as Algorithm 1 lines 11–18 do, but from
//! what the controller reports it executed rather than from what the host intended.
//!
//! Decision `k` happens at frame `t_k = k·n`. Transition `k` holds
//!
//! * `s_t`, `z_t`, `ā[0,2n)`: from decision `k`;
//! * `ã[0,n)`: the actions issued over `[t_k, t_k+n)`, i.e. the [`WindowReport`] of
//!   decision `k−1` (for `k = 0`, the hold action the request announced);
//! * `a[n,2n)`: the actions issued over `[t_k+n, t_k+2n)`, the report of decision `k`;
//! * `a_target[0,2n)`: `ā[0,n)`, then the issued actions if chunk `k` was intervened,
//!   else `ā[n,2n)`;
//! * `r_t = Σ_{i<2n} γ^i r_{t+i}`, and from decision `k+2` (two decisions later):
//!   `s_{t+2n}`, `z_{t+2n}`, `ā_{t+2n}` and `ã'[0,n)` = the report of decision `k+1`.
//!
//! Release and episode end: transition `k` is released with `done = 0` once the report of
//! decision `k+2` shows that its successor's own window was executed too, so that every
//! state a transition bootstraps from also has a transition of its own. At
//! [`TransitionBuilder::finish`] (episode over after frame `T − 1`, terminal reward at frame
//! `T − 1`), each decision whose own window `[t_k, t_k+2n)` was fully executed but whose
//! successor's was not becomes terminal: `done = 1`, and its reward is the discounted rest of
//! the episode `Σ_{t_k ≤ f < T} γ^{f−t_k} r_f` (between `2n` and `4n − 1` frames, the terminal
//! reward included), with zeroed next-state fields. Normally these are the last two decisions
//! with a complete window, one for each of the two interleaved `2n`-step backup chains.
//! Decisions whose window was cut by the end are dropped.
//!
//! A transition whose window contains an off-schedule handover (the report of `k−1` or of
//! `k` is late, fallback or rejected) is kept but marked `excluded`; training skips it.

use crate::episode_log::EpisodeLog;
use protocol::messages::Outcome;
use protocol::messages::{Action, ChunkRequest, ExecReport, Intervention, ReportFlags};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt;

/// Shorthand for results of building transitions.
pub type Result<T, E = TransitionError> = std::result::Result<T, E>;

/// The sizes the networks and the replay are built for.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Shapes {
    /// Size of the RL token `z`.
    pub z_dim: usize,
    /// Size of the proprioceptive state `s`.
    pub state_dim: usize,
    /// Action dimensions per frame on the wire (S1: 31).
    pub action_dim: usize,
    /// `n`, the length in frames of each region the objective spans: the committed region
    /// `[0, n)` and the execution region `[n, 2n)`. Decision `k` is at frame `k·n`: the
    /// latency budget (`protocol::LoopConfig::budget_frames`) is `n` frames too.
    /// Checkpoints written before it had this name call it `budget`.
    #[serde(alias = "budget")]
    pub region_frames: usize,
    /// The action dimensions the actor corrects and the critics see, ascending.
    pub trainable_dims: Vec<usize>,
}

impl Shapes {
    /// The S1 platform with an RL token of `z_dim` values.
    pub fn s1(z_dim: usize) -> Self {
        Self {
            z_dim,
            state_dim: protocol::s1::STATE_DIMS,
            action_dim: protocol::s1::ACTION_DIMS,
            region_frames: protocol::s1::REGION_FRAMES,
            trainable_dims: protocol::s1::TRAINABLE_DIMS.to_vec(),
        }
    }

    /// Number of trainable action dimensions `A`.
    pub fn trainable(&self) -> usize {
        self.trainable_dims.len()
    }

    /// Frames of the objective span, `2n`.
    pub fn span(&self) -> usize {
        2 * self.region_frames
    }

    /// Actor input width: `[z, s, ā[0,2n)]` on the trainable dims.
    pub fn actor_input(&self) -> usize {
        self.z_dim + self.state_dim + self.span() * self.trainable()
    }

    /// Actor output width: a residual for each trainable dim of each frame of `[0,2n)`.
    pub fn actor_output(&self) -> usize {
        self.span() * self.trainable()
    }

    /// Critic input width: `[z, s, ã[0,n), a[n,2n)]` on the trainable dims.
    pub fn critic_input(&self) -> usize {
        self.z_dim + self.state_dim + self.span() * self.trainable()
    }

    /// Checks the sizes once.
    pub fn validate(&self) -> Result<(), TransitionError> {
        shape_at_most("z_dim", self.z_dim, MAX_SHAPE_DIM)?;
        shape_at_most("state_dim", self.state_dim, MAX_SHAPE_DIM)?;
        shape_at_most("action_dim", self.action_dim, MAX_SHAPE_DIM)?;
        shape_at_most("region_frames", self.region_frames, MAX_SHAPE_DIM)?;
        if self.action_dim == 0 {
            return Err(invalid_shape("action_dim", "must be at least 1".to_owned()));
        }
        if self.region_frames == 0 {
            return Err(invalid_shape(
                "region_frames",
                "must be at least 1".to_owned(),
            ));
        }
        if self.trainable_dims.is_empty() {
            return Err(invalid_shape(
                "trainable_dims",
                "must name at least one dimension".to_owned(),
            ));
        }
        let ascending = self.trainable_dims.windows(2).all(|w| w[0] < w[1]);
        let last = self.trainable_dims.last().copied().unwrap_or(0);
        if !ascending || last >= self.action_dim {
            return Err(invalid_shape(
                "trainable_dims",
                format!(
                    "{:?} must be strictly ascending and below action_dim = {}",
                    self.trainable_dims, self.action_dim
                ),
            ));
        }
        Ok(())
    }
}

/// Ceiling of each of the shapes' sizes (`z_dim`, `state_dim`, `action_dim`, `region_frames`).
pub const MAX_SHAPE_DIM: usize = 1 << 20;

/// Why shapes, a record or a transition were refused.
#[derive(Debug, Clone, PartialEq)]
pub enum TransitionError {
    /// A size of the [`Shapes`] is out of its valid range.
    InvalidShape {
        /// The size's name as written in a configuration or checkpoint.
        field: &'static str,
        /// What is wrong with its value.
        reason: String,
    },
    /// A record's or transition's field does not have the size the shapes imply.
    Shape {
        /// What was being checked.
        what: String,
        /// The size the shapes imply.
        expected: usize,
        /// The size received.
        actual: usize,
    },
    /// A per-decision record arrived out of order, twice, or off the decision grid.
    Record(String),
    /// A value that must be finite is NaN or infinite.
    NonFinite {
        /// Where it was found.
        what: String,
        /// The value (NaN or an infinity).
        value: f32,
    },
}

impl fmt::Display for TransitionError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::InvalidShape { field, reason } => write!(f, "invalid shape `{field}`: {reason}"),
            Self::Shape {
                what,
                expected,
                actual,
            } => write!(
                f,
                "shape mismatch in {what}: expected {expected} values, got {actual}"
            ),
            Self::Record(reason) => write!(f, "transition record: {reason}"),
            Self::NonFinite { what, value } => write!(f, "non-finite value {value} in {what}"),
        }
    }
}

impl std::error::Error for TransitionError {}

fn shape_at_most(field: &'static str, value: usize, max: usize) -> Result<()> {
    if value > max {
        return Err(invalid_shape(
            field,
            format!("{value} is above the ceiling {max}"),
        ));
    }
    Ok(())
}

fn invalid_shape(field: &'static str, reason: String) -> TransitionError {
    TransitionError::InvalidShape { field, reason }
}

/// One transition `τ_t` (full action width; the batch keeps the trainable dims).
///
/// Serialisable for the fleet's episode messages; a decoded one is checked
/// ([`Transition::check`]) before anything uses it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Transition {
    /// Decision step `k`.
    pub seq: u32,
    /// Episode frame `t_k`.
    pub frame: u32,
    /// `s_t`.
    pub state: Vec<f32>,
    /// `z_t`.
    pub z: Vec<f32>,
    /// `ã[0,n)`, executed, `n × action_dim`.
    pub committed: Vec<f32>,
    /// `a[n,2n)`, executed, `n × action_dim`.
    pub executed: Vec<f32>,
    /// `a_target[0,2n)`, `2n × action_dim`.
    pub target: Vec<f32>,
    /// `ā[0,2n)`, `2n × action_dim`.
    pub reference: Vec<f32>,
    /// Discounted reward over the span (over the rest of the episode when `done`).
    pub reward: f32,
    /// `s_{t+2n}` (zeros when `done`).
    pub next_state: Vec<f32>,
    /// `z_{t+2n}` (zeros when `done`).
    pub next_z: Vec<f32>,
    /// `ā_{t+2n}[0,2n)` (zeros when `done`).
    pub next_reference: Vec<f32>,
    /// `ã'[0,n)` (zeros when `done`).
    pub next_committed: Vec<f32>,
    /// The episode ends inside this transition: no bootstrap.
    pub done: bool,
    /// Chunk `k` was intervened (absolute or residual).
    pub intervened: bool,
    /// The window had an off-schedule handover; not trained on.
    pub excluded: bool,
}

impl Transition {
    /// Checks every field's length against `shapes`, then that every value is finite.
    pub fn check(&self, shapes: &Shapes) -> Result<()> {
        let d = shapes.action_dim;
        let n = shapes.region_frames;
        let fields: [(&str, usize, usize); 10] = [
            ("state", self.state.len(), shapes.state_dim),
            ("z", self.z.len(), shapes.z_dim),
            ("committed", self.committed.len(), n * d),
            ("executed", self.executed.len(), n * d),
            ("target", self.target.len(), 2 * n * d),
            ("reference", self.reference.len(), 2 * n * d),
            ("next_state", self.next_state.len(), shapes.state_dim),
            ("next_z", self.next_z.len(), shapes.z_dim),
            ("next_reference", self.next_reference.len(), 2 * n * d),
            ("next_committed", self.next_committed.len(), n * d),
        ];
        for (what, actual, expected) in fields {
            if actual != expected {
                return Err(TransitionError::Shape {
                    what: format!("transition {}", what),
                    expected,
                    actual,
                });
            }
        }
        self.check_finite()
    }

    /// Checks that every value (state, token, actions, references, reward) is finite: a
    /// NaN or infinity that entered the replay would reach every later batch.
    pub fn check_finite(&self) -> Result<()> {
        let fields: [(&'static str, &[f32]); 11] = [
            ("state", &self.state),
            ("z", &self.z),
            ("committed", &self.committed),
            ("executed", &self.executed),
            ("target", &self.target),
            ("reference", &self.reference),
            ("next_state", &self.next_state),
            ("next_z", &self.next_z),
            ("next_reference", &self.next_reference),
            ("next_committed", &self.next_committed),
            ("reward", std::slice::from_ref(&self.reward)),
        ];
        for (field, values) in fields {
            if let Some(index) = values.iter().position(|v| !v.is_finite()) {
                return Err(TransitionError::NonFinite {
                    what: format!("transition {} `{field}`[{index}]", self.seq),
                    value: values[index],
                });
            }
        }
        Ok(())
    }
}

/// What the host knows at decision `k`: the request, the base policy's answer and how the
/// chunk was produced.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    /// Decision step `k`.
    pub seq: u32,
    /// Frame `t_k` of the request (must be `k·n`).
    pub frame: u32,
    /// `s_t`.
    pub state: Vec<f32>,
    /// `z_t` from the base policy.
    pub z: Vec<f32>,
    /// The committed region the request announced, `n × action_dim` (used for `k = 0`).
    pub committed: Vec<f32>,
    /// The base policy's reference `ā[0,2n)`, `2n × action_dim`.
    pub reference: Vec<f32>,
    /// Whether a human intervened on chunk `k`.
    pub intervention: Intervention,
}

impl Decision {
    /// From the controller's request, the RL token, the reference chunk (at least `2n`
    /// frames; the tail beyond `2n` is not part of the objective) and the intervention.
    pub fn from_request<const D: usize, const S: usize, const N: usize>(
        request: &ChunkRequest<D, S, N>,
        z: &[f32],
        reference: &[Action<D>],
        intervention: Intervention,
    ) -> Self {
        Self {
            seq: request.seq,
            frame: request.frame,
            state: request.state.0.to_vec(),
            z: z.to_vec(),
            committed: flatten(&request.committed),
            reference: flatten(&reference[..reference.len().min(2 * N)]),
            intervention,
        }
    }
}

/// What the controller issued over decision `k`'s execution window `[t_k+n, t_k+2n)`.
#[derive(Debug, Clone, PartialEq)]
pub struct WindowReport {
    /// Decision step `k`.
    pub seq: u32,
    /// The issued actions, `n × action_dim`.
    pub issued: Vec<f32>,
    /// Late / fallback / rejected.
    pub flags: ReportFlags,
}

impl WindowReport {
    /// From the controller's [`ExecReport`].
    pub fn from_exec<const D: usize, const N: usize>(report: &ExecReport<D, N>) -> Self {
        Self {
            seq: report.seq,
            issued: flatten(&report.issued),
            flags: report.flags,
        }
    }

    fn off_schedule(&self) -> bool {
        self.flags.late || self.flags.fallback || self.flags.rejected
    }
}

fn flatten<const D: usize>(actions: &[Action<D>]) -> Vec<f32> {
    actions.iter().flat_map(|a| a.0).collect()
}

/// Collects one episode's decisions, reports and rewards and releases its transitions.
#[derive(Debug)]
pub struct TransitionBuilder {
    shapes: Shapes,
    gamma: f64,
    decisions: BTreeMap<u32, Decision>,
    reports: BTreeMap<u32, WindowReport>,
    rewards: BTreeMap<u32, f64>,
    next_release: u32,
    interventions: u32,
}

impl TransitionBuilder {
    /// A builder for one episode; `gamma` is the per-frame discount.
    pub fn new(shapes: Shapes, gamma: f64) -> Result<Self> {
        shapes.validate()?;
        Ok(Self {
            shapes,
            gamma,
            decisions: BTreeMap::new(),
            reports: BTreeMap::new(),
            rewards: BTreeMap::new(),
            next_release: 0,
            interventions: 0,
        })
    }

    /// Chunks intervened on so far.
    pub fn interventions(&self) -> u32 {
        self.interventions
    }

    /// Records decision `k`; returns the transitions this releases (in order of `k`).
    pub fn push_decision(&mut self, decision: Decision) -> Result<Vec<Transition>> {
        let n = self.shapes.region_frames;
        let d = self.shapes.action_dim;
        let expected_frame = u64::from(decision.seq) * n as u64;
        if u64::from(decision.frame) != expected_frame {
            return Err(TransitionError::Record(format!(
                "decision {} at frame {}, expected frame {expected_frame} (k·n)",
                decision.seq, decision.frame
            )));
        }
        check_len(
            "decision state",
            decision.state.len(),
            self.shapes.state_dim,
        )?;
        check_len("decision z", decision.z.len(), self.shapes.z_dim)?;
        check_len("decision committed", decision.committed.len(), n * d)?;
        check_len("decision reference", decision.reference.len(), 2 * n * d)?;
        if decision.seq < self.next_release || self.decisions.contains_key(&decision.seq) {
            return Err(TransitionError::Record(format!(
                "decision {} recorded twice",
                decision.seq
            )));
        }
        if decision.intervention != Intervention::None {
            self.interventions = self.interventions.saturating_add(1);
        }
        self.decisions.insert(decision.seq, decision);
        Ok(self.release())
    }

    /// Records the report of decision `k`'s execution window; returns released transitions.
    pub fn push_report(&mut self, report: WindowReport) -> Result<Vec<Transition>> {
        let d = self.shapes.action_dim;
        check_len(
            "report issued",
            report.issued.len(),
            self.shapes.region_frames * d,
        )?;
        if report.seq.saturating_add(1) < self.next_release
            || self.reports.contains_key(&report.seq)
        {
            return Err(TransitionError::Record(format!(
                "report {} recorded twice",
                report.seq
            )));
        }
        self.reports.insert(report.seq, report);
        Ok(self.release())
    }

    /// Adds a reward earned at `frame` (rewards at one frame add up).
    pub fn push_reward(&mut self, frame: u32, reward: f64) -> Result<()> {
        if !reward.is_finite() {
            return Err(TransitionError::Record(format!(
                "reward {reward} at frame {frame}"
            )));
        }
        if u64::from(frame) < self.closed_frames() {
            return Err(TransitionError::Record(format!(
                "reward at frame {frame} arrived after its transition was released"
            )));
        }
        *self.rewards.entry(frame).or_insert(0.0) += reward;
        Ok(())
    }

    /// Ends the episode after frame `end_frame − 1` with `terminal_reward` at that frame, and
    /// returns the transitions not yet released (terminal ones included).
    pub fn finish(mut self, end_frame: u32, terminal_reward: f64) -> Result<Vec<Transition>> {
        if end_frame == 0 {
            return Ok(Vec::new());
        }
        self.push_reward(end_frame - 1, terminal_reward)?;
        let end = u64::from(end_frame);
        let mut out = Vec::new();
        // The recorded decisions only: their steps may be sparse and far apart.
        let pending: Vec<u32> = self
            .decisions
            .range(self.next_release..)
            .map(|(k, _)| *k)
            .collect();
        for k in pending {
            if !self.own_window_done(k, end) {
                continue;
            }
            let successor_done = k
                .checked_add(2)
                .is_some_and(|next| self.own_window_done(next, end));
            let transition = if successor_done {
                self.build(k, None)
            } else {
                self.build(k, Some(end))
            };
            if let Some(t) = transition {
                out.push(t);
            }
        }
        Ok(out)
    }

    /// Frames before this belong to released transitions.
    fn closed_frames(&self) -> u64 {
        u64::from(self.next_release) * self.shapes.region_frames as u64
            + self.shapes.region_frames as u64
    }

    /// Decision `k`, its committed region and its execution window were all recorded (and,
    /// given an episode end, the window lies before it).
    fn own_window_done(&self, k: u32, end: u64) -> bool {
        let n = self.shapes.region_frames as u64;
        let committed_known = k == 0 || self.reports.contains_key(&(k - 1));
        self.decisions.contains_key(&k)
            && committed_known
            && self.reports.contains_key(&k)
            && (u64::from(k) + 2) * n <= end
    }

    fn release(&mut self) -> Vec<Transition> {
        let mut out = Vec::new();
        loop {
            let k = self.next_release;
            let successor_done = k
                .checked_add(2)
                .is_some_and(|next| self.own_window_done(next, u64::MAX));
            if !(self.own_window_done(k, u64::MAX) && successor_done) {
                break;
            }
            if let Some(t) = self.build(k, None) {
                out.push(t);
            }
            self.next_release += 1;
            self.prune();
        }
        out
    }

    /// Drops what no unreleased transition needs: decisions before `next_release`, reports
    /// before `next_release − 1`, rewards before frame `t_{next_release}`.
    fn prune(&mut self) {
        let k = self.next_release;
        self.decisions = self.decisions.split_off(&k);
        self.reports = self.reports.split_off(&k.saturating_sub(1));
        let first_open = u64::from(k) * self.shapes.region_frames as u64;
        self.rewards = self
            .rewards
            .split_off(&u32::try_from(first_open).unwrap_or(u32::MAX));
    }

    /// Transition `k`; bootstrapping from decision `k+2`, or terminal when `end` is given.
    fn build(&self, k: u32, end: Option<u64>) -> Option<Transition> {
        let n = self.shapes.region_frames;
        let d = self.shapes.action_dim;
        let decision = self.decisions.get(&k)?;
        let own = self.reports.get(&k)?;
        let before = if k == 0 {
            None
        } else {
            Some(self.reports.get(&(k - 1))?)
        };
        let committed = match before {
            Some(report) => report.issued.clone(),
            None => decision.committed.clone(),
        };
        let intervened = decision.intervention != Intervention::None;
        let mut target = decision.reference.clone();
        if intervened {
            target[n * d..].copy_from_slice(&own.issued);
        }
        let excluded = own.off_schedule() || before.is_some_and(WindowReport::off_schedule);
        let start = u64::from(decision.frame);
        let reward_end = end.unwrap_or(start + 2 * n as u64);
        let reward = self.discounted_reward(start, reward_end);
        let (next_state, next_z, next_reference, next_committed, done) = match end {
            None => {
                let next = self.decisions.get(&k.checked_add(2)?)?;
                let next_committed = self.reports.get(&k.checked_add(1)?)?.issued.clone();
                (
                    next.state.clone(),
                    next.z.clone(),
                    next.reference.clone(),
                    next_committed,
                    false,
                )
            }
            Some(_) => (
                vec![0.0; self.shapes.state_dim],
                vec![0.0; self.shapes.z_dim],
                vec![0.0; 2 * n * d],
                vec![0.0; n * d],
                true,
            ),
        };
        Some(Transition {
            seq: k,
            frame: decision.frame,
            state: decision.state.clone(),
            z: decision.z.clone(),
            committed,
            executed: own.issued.clone(),
            target,
            reference: decision.reference.clone(),
            reward: reward as f32,
            next_state,
            next_z,
            next_reference,
            next_committed,
            done,
            intervened,
            excluded,
        })
    }

    /// `Σ_{start ≤ f < end} γ^{f − start} r_f`.
    fn discounted_reward(&self, start: u64, end: u64) -> f64 {
        let lo = u32::try_from(start).unwrap_or(u32::MAX);
        self.rewards
            .range(lo..)
            .take_while(|(f, _)| u64::from(**f) < end)
            .map(|(f, r)| self.gamma.powf((u64::from(*f) - start) as f64) * r)
            .sum()
    }
}

fn check_len(what: &str, actual: usize, expected: usize) -> Result<()> {
    if actual != expected {
        return Err(TransitionError::Shape {
            what: what.to_owned(),
            expected,
            actual,
        });
    }
    Ok(())
}

/// Reward of an episode's last frame: the sparse success label.
pub fn terminal_reward(outcome: Outcome) -> f64 {
    if outcome == Outcome::Success {
        1.0
    } else {
        0.0
    }
}

/// Builds an episode's transitions from its log: each decision's request, token and
/// reference, and the controller's execution reports. Returns them with the number of
/// intervened chunks. A log whose actor failed is refused.
pub fn transitions_from_log(
    log: &EpisodeLog,
    shapes: &Shapes,
    gamma: f64,
) -> Result<(Vec<Transition>, u32)> {
    log.check()
        .map_err(|e| TransitionError::Record(e.to_string()))?;
    let decisions = log
        .decisions
        .iter()
        .map(|d| Decision::from_request(&d.request, &d.token, &d.reference.frames, d.intervention))
        .collect();
    episode_transitions(
        decisions,
        &log.reports,
        log.end_frame,
        log.outcome,
        shapes,
        gamma,
    )
}

/// Builds an episode's transitions from its decisions (in order) and the controller's
/// execution reports (in order), for an episode that ended after frame `end_frame − 1`
/// with `outcome`. Returns them with the number of intervened chunks.
pub fn episode_transitions<const D: usize, const N: usize>(
    decisions: Vec<Decision>,
    reports: &[ExecReport<D, N>],
    end_frame: u32,
    outcome: Outcome,
    shapes: &Shapes,
    gamma: f64,
) -> Result<(Vec<Transition>, u32)> {
    let mut builder = TransitionBuilder::new(shapes.clone(), gamma)?;
    let mut out = Vec::new();
    let mut reports = reports.iter().peekable();
    for decision in decisions {
        let seq = decision.seq;
        out.extend(builder.push_decision(decision)?);
        // Window k−1 is reported right after request k; keep that order.
        while let Some(report) = reports.next_if(|r| r.seq < seq) {
            out.extend(builder.push_report(WindowReport::from_exec(report))?);
        }
    }
    for report in reports {
        out.extend(builder.push_report(WindowReport::from_exec(report))?);
    }
    let interventions = builder.interventions();
    out.extend(builder.finish(end_frame, terminal_reward(outcome))?);
    Ok((out, interventions))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// n = 2, two action dims, one-value state and token.
    fn shapes() -> Shapes {
        Shapes {
            z_dim: 1,
            state_dim: 1,
            action_dim: 2,
            region_frames: 2,
            trainable_dims: vec![0, 1],
        }
    }

    const GAMMA: f64 = 0.9;

    /// Values that say where they came from: decision k's reference frames are 100k + i,
    /// report k's issued frames are 1000k + i, the first request's hold action is −1.
    fn decision(k: u32, intervention: Intervention) -> Decision {
        Decision {
            seq: k,
            frame: 2 * k,
            state: vec![k as f32],
            z: vec![10.0 * k as f32],
            committed: vec![-1.0; 4],
            reference: (0..4)
                .flat_map(|i| [100.0 * k as f32 + i as f32; 2])
                .collect(),
            intervention,
        }
    }

    fn report(k: u32) -> WindowReport {
        WindowReport {
            seq: k,
            issued: (0..2)
                .flat_map(|i| [1000.0 * k as f32 + i as f32; 2])
                .collect(),
            flags: ReportFlags::default(),
        }
    }

    fn issued(k: u32) -> Vec<f32> {
        report(k).issued
    }

    #[test]
    fn a_decision_far_ahead_costs_what_was_recorded_not_the_steps_between() {
        // Decisions 0..4 and one at step 2^31 − 2 (its frame still fits a u32): `finish`
        // looks at the recorded decisions only. It once walked every step in between, two
        // billion of them (the `episode_transitions` fuzz target found it).
        let far = (u32::MAX / 2) - 1;
        let mut b = TransitionBuilder::new(shapes(), GAMMA).expect("builder");
        let mut out = Vec::new();
        for k in 0..4 {
            out.extend(
                b.push_decision(decision(k, Intervention::None))
                    .expect("decision"),
            );
            out.extend(b.push_report(report(k)).expect("report"));
        }
        out.extend(
            b.push_decision(decision(far, Intervention::None))
                .expect("far"),
        );
        out.extend(b.push_report(report(far)).expect("far report"));
        out.extend(b.finish(u32::MAX, 1.0).expect("finish"));
        let seqs: Vec<u32> = out.iter().map(|t| t.seq).collect();
        // 0 and 1 bootstrap from 2 and 3; 2 and 3 end the chain; the far one has no
        // report of its window k−1 and is dropped.
        assert_eq!(seqs, [0, 1, 2, 3]);
        assert!(out[2].done && out[3].done);
    }

    /// The protocol's order: request k at t_k, the report of k−1 after t_k + n.
    fn run(
        builder: &mut TransitionBuilder,
        decisions: u32,
        reports: u32,
        mut on_report: impl FnMut(u32) -> WindowReport,
    ) -> Vec<(u32, u32)> {
        let mut released = Vec::new();
        for k in 0..decisions.max(reports) {
            if k < decisions {
                let out = builder
                    .push_decision(decision(k, Intervention::None))
                    .expect("decision");
                released.extend(out.iter().map(|t| (t.seq, k)));
            }
            if k >= 1 && k - 1 < reports {
                let out = builder.push_report(on_report(k - 1)).expect("report");
                released.extend(out.iter().map(|t| (t.seq, 1000 + k - 1)));
            }
        }
        released
    }

    #[test]
    fn transition_k_is_released_in_order_once_report_k_plus_2_arrives() {
        let mut b = TransitionBuilder::new(shapes(), GAMMA).expect("builder");
        let released = run(&mut b, 8, 7, report);
        // (transition, event): 1000 + j means "on report j".
        assert_eq!(
            released,
            [(0, 1002), (1, 1003), (2, 1004), (3, 1005), (4, 1006)]
        );
    }

    #[test]
    fn fields_come_from_the_right_decisions_and_reports() {
        let mut b = TransitionBuilder::new(shapes(), GAMMA).expect("builder");
        let mut all = Vec::new();
        for k in 0..6 {
            all.extend(b.push_decision(decision(k, Intervention::None)).expect("d"));
            if k >= 1 {
                all.extend(b.push_report(report(k - 1)).expect("r"));
            }
        }
        let t0 = &all[0];
        assert_eq!(t0.committed, vec![-1.0; 4], "k = 0 commits the hold action");
        assert_eq!(t0.executed, issued(0));
        let t2 = &all[2];
        assert_eq!((t2.seq, t2.frame), (2, 4));
        assert_eq!((t2.state.clone(), t2.z.clone()), (vec![2.0], vec![20.0]));
        assert_eq!(
            t2.committed,
            issued(1),
            "ã = what report k−1 says was issued"
        );
        assert_eq!(
            t2.executed,
            issued(2),
            "a[n,2n) = what report k says was issued"
        );
        assert_eq!(t2.reference, decision(2, Intervention::None).reference);
        assert_eq!(t2.target, t2.reference, "plain chunk: a_target = ā");
        assert_eq!(t2.next_state, vec![4.0]);
        assert_eq!(t2.next_z, vec![40.0]);
        assert_eq!(t2.next_reference, decision(4, Intervention::None).reference);
        assert_eq!(
            t2.next_committed,
            issued(3),
            "ã' = what report k+1 says was issued"
        );
        assert!(!t2.done && !t2.excluded && !t2.intervened);
    }

    #[test]
    fn intervened_chunks_target_the_issued_human_actions() {
        let mut b = TransitionBuilder::new(shapes(), GAMMA).expect("builder");
        let mut all = Vec::new();
        for k in 0..7 {
            let mode = match k {
                1 => Intervention::Absolute,
                2 => Intervention::Residual,
                _ => Intervention::None,
            };
            all.extend(b.push_decision(decision(k, mode)).expect("d"));
            if k >= 1 {
                all.extend(b.push_report(report(k - 1)).expect("r"));
            }
        }
        assert_eq!(b.interventions(), 2);
        for t in &all[1..=2] {
            let reference = decision(t.seq, Intervention::None).reference;
            assert!(t.intervened);
            assert_eq!(t.target[..4], reference[..4], "[0,n) always targets ā");
            assert_eq!(
                t.target[4..],
                issued(t.seq)[..],
                "[n,2n) targets the issued chunk"
            );
        }
        assert!(!all[0].intervened && !all[3].intervened);
        assert_eq!(all[3].target, decision(3, Intervention::None).reference);
    }

    #[test]
    fn rewards_are_discounted_over_the_two_n_frames() {
        let mut b = TransitionBuilder::new(shapes(), GAMMA).expect("builder");
        b.push_reward(5, 1.0).expect("reward");
        b.push_reward(5, 0.5).expect("rewards at one frame add up");
        b.push_reward(2, 2.0).expect("reward");
        let mut all = Vec::new();
        for k in 0..7 {
            all.extend(b.push_decision(decision(k, Intervention::None)).expect("d"));
            if k >= 1 {
                all.extend(b.push_report(report(k - 1)).expect("r"));
            }
        }
        let r: Vec<f64> = all.iter().map(|t| f64::from(t.reward)).collect();
        // Spans: k = 0 → frames 0..4, k = 1 → 2..6, k = 2 → 4..8, k = 3 → 6..10.
        let want = [
            2.0 * GAMMA.powi(2),
            2.0 + 1.5 * GAMMA.powi(3),
            1.5 * GAMMA,
            0.0,
        ];
        assert_eq!(r.len(), 4);
        for (got, want) in r.iter().zip(want) {
            assert!((got - want).abs() < 1e-5, "{r:?}");
        }
        assert!(
            b.push_reward(3, 1.0).is_err(),
            "frame 3 belongs to released transitions"
        );
    }

    #[test]
    fn episode_end_makes_the_last_complete_decisions_terminal() {
        // T = 13: frames 0..=12 ran. Decisions 0..=6 were requested; the windows of 0..=4
        // ([t_k, t_k + 4) ⊂ [0, 13)) finished, reports 0..=4 arrived.
        let mut b = TransitionBuilder::new(shapes(), GAMMA).expect("builder");
        let streamed = run(&mut b, 7, 5, report);
        assert_eq!(streamed.iter().map(|s| s.0).collect::<Vec<_>>(), [0, 1, 2]);
        let tail = b.finish(13, 1.0).expect("finish");
        assert_eq!(tail.iter().map(|t| t.seq).collect::<Vec<_>>(), [3, 4]);
        for t in &tail {
            assert!(t.done);
            // Reward 1 at the last frame, 12: γ^(12 − t_k).
            let want = GAMMA.powi(12 - t.frame as i32);
            assert!((f64::from(t.reward) - want).abs() < 1e-6, "{t:?}");
            assert_eq!(t.next_state, vec![0.0]);
            assert_eq!(t.executed, issued(t.seq));
        }
    }

    #[test]
    fn an_episode_ending_on_the_grid_keeps_every_complete_window() {
        // T = 12: windows of decisions 0..=4 ended by frame 12 (decision 4's at frame 12).
        let mut b = TransitionBuilder::new(shapes(), GAMMA).expect("builder");
        let streamed = run(&mut b, 6, 5, report);
        assert_eq!(streamed.len(), 3);
        let tail = b.finish(12, 0.0).expect("finish");
        assert_eq!(
            tail.iter().map(|t| (t.seq, t.done)).collect::<Vec<_>>(),
            [(3, true), (4, true)]
        );
        assert!(tail.iter().all(|t| t.reward == 0.0));
    }

    #[test]
    fn off_schedule_windows_are_excluded() {
        for flag in 0..3 {
            let mut b = TransitionBuilder::new(shapes(), GAMMA).expect("builder");
            let mut transitions = Vec::new();
            for k in 0..9 {
                transitions.extend(b.push_decision(decision(k, Intervention::None)).expect("d"));
                if k >= 1 {
                    let mut r = report(k - 1);
                    if k - 1 == 3 {
                        match flag {
                            0 => r.flags.late = true,
                            1 => r.flags.fallback = true,
                            _ => r.flags.rejected = true,
                        }
                    }
                    transitions.extend(b.push_report(r).expect("r"));
                }
            }
            let excluded: Vec<u32> = transitions
                .iter()
                .filter(|t| t.excluded)
                .map(|t| t.seq)
                .collect();
            // Report 3 covers [t_3 + n, t_3 + 2n): inside the windows of transitions 3 and 4.
            assert_eq!(excluded, [3, 4], "flag {flag}");
            assert_eq!(transitions.len(), 6);
        }
    }

    #[test]
    fn bad_records_are_errors_not_panics() {
        let mut b = TransitionBuilder::new(shapes(), GAMMA).expect("builder");
        let mut off_grid = decision(1, Intervention::None);
        off_grid.frame = 3;
        assert!(b.push_decision(off_grid).is_err());
        b.push_decision(decision(0, Intervention::None))
            .expect("d0");
        assert!(
            b.push_decision(decision(0, Intervention::None)).is_err(),
            "twice"
        );
        let mut short = report(0);
        short.issued.pop();
        assert!(b.push_report(short).is_err());
        assert!(b.push_reward(1, f64::NAN).is_err());
        let mut wrong = decision(1, Intervention::None);
        wrong.reference.push(0.0);
        assert!(b.push_decision(wrong).is_err());
        assert!(b.finish(0, 1.0).expect("empty episode").is_empty());
    }

    #[test]
    fn decisions_and_reports_convert_from_protocol_messages() {
        use protocol::messages::{Action, ClampCounts, ExecReport, State};
        let request = ChunkRequest::<2, 1, 2> {
            episode: 1,
            seq: 0,
            frame: 0,
            state: State([0.5]),
            committed: [Action([1.0, 2.0]), Action([3.0, 4.0])],
        };
        let reference: Vec<Action<2>> = (0..6).map(|i| Action([i as f32, -(i as f32)])).collect();
        let d = Decision::from_request(&request, &[9.0], &reference, Intervention::None);
        assert_eq!(d.committed, vec![1.0, 2.0, 3.0, 4.0]);
        assert_eq!(d.reference.len(), 8, "only [0, 2n) of the H-frame chunk");
        let exec = ExecReport::<2, 2> {
            episode: 1,
            seq: 0,
            issued: [Action([5.0, 6.0]), Action([7.0, 8.0])],
            clamps: ClampCounts::default(),
            flags: ReportFlags::default(),
        };
        assert_eq!(
            WindowReport::from_exec(&exec).issued,
            vec![5.0, 6.0, 7.0, 8.0]
        );
        let mut b = TransitionBuilder::new(shapes(), GAMMA).expect("builder");
        b.push_decision(d).expect("converted decision fits");
    }
}
