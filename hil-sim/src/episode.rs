//! What an episode of the simulator produced, and success over an evaluation set.
//!
//! Both loops ([`crate::sim_loop::SimLoop`] on the real stack, [`crate::reference_loop`]
//! idealised) fill the same [`EpisodeRecord`]: the plant's own frames (ground truth, for
//! metrics) beside what the host saw. [`EpisodeRecord::log`] is the learner's view of it,
//! the seam's [`host_core::EpisodeLog`].

use crate::base_policy::RlToken;
use crate::clock::SimDuration;
use crate::layout::{Action, State};
use crate::metrics::Smoothness;
use crate::tasks::{TaskConfig, TaskKind, TaskStatus, episode_seed};
use core::time::Duration;
use host_core::{ActorError, ArmSmoothness, DecisionEntry, EpisodeInfo, EpisodeLog, ResidualChunk};
use protocol::{Intervention, Outcome, S1Chunk, S1ChunkRequest, S1ExecReport};

/// Whether the robot keeps moving while the policy infers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExecutionMode {
    /// The robot executes the committed region while the next chunk is inferred.
    Asynchronous,
    /// The robot stops at every chunk boundary for the inference latency.
    Synchronous,
}

/// One issued frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameRecord {
    /// Frame index since the episode began, pauses included.
    pub wall_frame: u32,
    /// Action frame (the chunk timeline), which pauses do not advance.
    pub action_frame: u32,
    /// What was issued.
    pub issued: Action,
    /// The state after the frame.
    pub state: State,
    /// Whether the robot stood waiting (holding) in this frame.
    pub paused: bool,
}

/// One decision step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DecisionRecord {
    /// Decision `k`.
    pub seq: u32,
    /// Action frame `t_k`.
    pub frame: u32,
    /// Inference latency.
    pub latency: SimDuration,
    /// Whether the chunk missed its handover (asynchronous mode).
    pub late: bool,
    /// How the chunk's execution region was produced.
    pub intervention: Intervention,
    /// Pause frames before the committed region (synchronous mode).
    pub pause_frames: u32,
}

/// Everything an episode produced.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRecord {
    /// The configuration.
    pub config: TaskConfig,
    /// The episode seed.
    pub seed: u64,
    /// How it ended.
    pub outcome: Outcome,
    /// The task's final status.
    pub status: TaskStatus,
    /// The state before the first frame.
    pub initial_state: State,
    /// Every issued frame.
    pub frames: Vec<FrameRecord>,
    /// Every decision.
    pub decisions: Vec<DecisionRecord>,
    /// Every request sent.
    pub requests: Vec<S1ChunkRequest>,
    /// Every chunk sent (after actor and operator).
    pub chunks: Vec<S1Chunk>,
    /// Every reference chunk `ā` (the base policy's, before any correction).
    pub references: Vec<S1Chunk>,
    /// Every actor residual (`None`: no actor, or it failed).
    pub residuals: Vec<Option<ResidualChunk>>,
    /// The actor's failures, by decision.
    pub actor_errors: Vec<(u32, ActorError)>,
    /// Every RL token.
    pub tokens: Vec<RlToken>,
    /// One report per executed window.
    pub reports: Vec<S1ExecReport>,
    /// Smoothness of the executed motion.
    pub smoothness: Smoothness,
}

impl EpisodeRecord {
    /// An empty record of `config` from `seed`, starting in `initial_state`.
    pub fn new(config: TaskConfig, seed: u64, initial_state: State) -> Self {
        Self {
            config,
            seed,
            outcome: Outcome::Failure,
            status: TaskStatus::Running,
            initial_state,
            frames: Vec::new(),
            decisions: Vec::new(),
            requests: Vec::new(),
            chunks: Vec::new(),
            references: Vec::new(),
            residuals: Vec::new(),
            actor_errors: Vec::new(),
            tokens: Vec::new(),
            reports: Vec::new(),
            smoothness: Smoothness::default(),
        }
    }

    /// Whether the task succeeded.
    pub fn succeeded(&self) -> bool {
        self.outcome == Outcome::Success
    }

    /// Records one decision of the pipeline.
    pub fn push_decision(&mut self, entry: DecisionEntry, record: DecisionRecord) {
        if let Some(e) = entry.actor_error {
            self.actor_errors.push((entry.request.seq, e));
        }
        self.decisions.push(record);
        self.requests.push(entry.request);
        self.chunks.push(entry.chunk);
        self.references.push(entry.reference);
        self.residuals.push(entry.residual);
        let mut token = [0.0; crate::base_policy::TOKEN_DIMS];
        for (t, v) in token.iter_mut().zip(&entry.token) {
            *t = *v;
        }
        self.tokens.push(crate::base_policy::RlToken(token));
    }

    /// RMS end-effector acceleration and jerk over both arms, and the right end
    /// effector's per chunk and across chunk handovers.
    pub fn arm_smoothness(&self) -> ArmSmoothness {
        let arms = &self.smoothness.effectors[..2];
        let mean_sq = |f: fn(&crate::metrics::WindowStats) -> f64| {
            (arms.iter().map(|e| f(&e.episode).powi(2)).sum::<f64>() / arms.len() as f64).sqrt()
        };
        let right = &self.smoothness.effectors[crate::layout::Effector::Right as usize];
        let per_chunk = right.per_chunk();
        ArmSmoothness {
            rms_acc: mean_sq(|w| w.rms_accel),
            rms_jerk: mean_sq(|w| w.rms_jerk),
            right_chunk_acc: per_chunk.rms_accel,
            right_chunk_jerk: per_chunk.rms_jerk,
            right_boundary_jerk: right.boundary_jerk,
        }
    }

    /// `effector`'s mean per-chunk RMS acceleration and jerk over the chunk windows
    /// `windows` ([`crate::metrics::EffectorSmoothness::mean_per_chunk`]; the smoothing
    /// ceiling takes [`TaskKind::smoothness_windows`]).
    pub fn chunk_smoothness(
        &self,
        effector: crate::layout::Effector,
        windows: core::ops::RangeFrom<usize>,
    ) -> crate::metrics::WindowStats {
        self.smoothness.effectors[effector as usize].mean_per_chunk(windows)
    }

    /// The learner's log of this episode, run as `info`.
    pub fn log(&self, info: EpisodeInfo) -> EpisodeLog {
        let decisions = (0..self.requests.len())
            .map(|i| DecisionEntry {
                request: self.requests[i],
                token: self.tokens[i].0.to_vec(),
                reference: self.references[i],
                residual: self.residuals[i],
                actor_error: self
                    .actor_errors
                    .iter()
                    .find(|(seq, _)| *seq == self.requests[i].seq)
                    .map(|(_, e)| e.clone()),
                chunk: self.chunks[i],
                intervention: self.decisions[i].intervention,
                latency: Duration::from_micros(self.decisions[i].latency.micros),
                late: self.decisions[i].late,
            })
            .collect();
        EpisodeLog {
            info,
            outcome: self.outcome,
            decisions,
            reports: self.reports.clone(),
            end_frame: self.frames.last().map_or(0, |f| f.action_frame),
            smoothness: Some(self.arm_smoothness()),
        }
    }
}

/// Success over an evaluation set (one episode per configuration).
#[derive(Debug, Clone, PartialEq)]
pub struct Evaluation {
    /// The task.
    pub kind: TaskKind,
    /// The seed the episode seeds were derived from.
    pub seed: u64,
    /// Outcome per configuration, in evaluation-set order.
    pub outcomes: Vec<Outcome>,
}

impl Evaluation {
    /// Successful episodes.
    pub fn successes(&self) -> usize {
        self.outcomes
            .iter()
            .filter(|o| **o == Outcome::Success)
            .count()
    }

    /// Success rate.
    pub fn rate(&self) -> f64 {
        self.successes() as f64 / self.outcomes.len().max(1) as f64
    }

    /// Runs `episode(config, episode seed)` once per configuration of `kind`'s evaluation
    /// set, the episode seeds derived from `seed`; any loop can evaluate through this.
    pub fn over_set(
        kind: TaskKind,
        seed: u64,
        mut episode: impl FnMut(TaskConfig, u64) -> Outcome,
    ) -> Self {
        let outcomes = TaskConfig::eval_set(kind)
            .into_iter()
            .map(|config| episode(config, episode_seed(seed, config)))
            .collect();
        Self {
            kind,
            seed,
            outcomes,
        }
    }
}
