//! A reference scheduler: the idealised loop of DESIGN §3, in process, without CAN, limits
//! or the real executor. It exists to calibrate and test the simulator until
//! `firmware-core`'s executor is wired in; it is not the executor.
//!
//! **Asynchronous mode** (the deployed schedule). At decision `k` (action frame
//! `t_k = k·n`) it sends `ChunkRequest{seq k, frame t_k, state, committed}` where
//! `committed` are the `n` frames it will issue over `[t_k, t_k + n)` from the chunk in
//! force. It issues them while the policy "infers" (the plant's frames do not depend on
//! the answer, so running them after the call is the same schedule). At `t_k + n` chunk `k`
//! takes over if its latency was within the budget; a late chunk is dropped and the chunk
//! in force keeps going into its tail `[2n, H)`. If the tail runs out the episode is aborted
//! (the real executor decelerates to a safe stop inside its limits; here the robot just
//! holds). After each window an [`S1ExecReport`] records what was issued.
//!
//! **Synchronous mode** (the baseline the paper's async loop replaces). The same requests
//! and the same issued action sequence, but at every chunk boundary the robot stops,
//! holding its last action, for the inference latency (rounded up to whole frames) before
//! it goes on. Nothing is ever late. The only difference from asynchronous mode is the
//! pauses, which is what the comparison is about.
//!
//! Episode length is counted in action frames ([`crate::tasks::TaskKind::episode_frames`]);
//! pause frames come on top. An episode also ends as soon as its task is decided.

use crate::base_policy::{BasePolicy, LatencyModel, RlToken, budget_span};
use crate::clock::{FrameClock, SimDuration};
use crate::layout::{Action, BUDGET, HORIZON, State};
use crate::metrics::{Smoothness, smoothness};
use crate::operator::Operator;
use crate::residual::{Residual, apply_residual};
use crate::rng::{SimRng, Stream, episode_seed};
use crate::tasks::{Plant, Task, TaskConfig, TaskKind, TaskStatus};
use protocol::{
    ClampCounts, ExecReport, Intervention, Outcome, ReportFlags, S1Chunk, S1ChunkRequest,
    S1ExecReport,
};

/// Whether the robot keeps moving while the policy infers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExecutionMode {
    /// The robot executes the committed region while the next chunk is inferred.
    Asynchronous,
    /// The robot stops at every chunk boundary for the inference latency.
    Synchronous,
}

/// Everything a residual actor or an operator may look at when a chunk comes in.
#[derive(Clone, Copy)]
pub struct DecisionContext<'a> {
    /// The request the chunk answers.
    pub request: &'a S1ChunkRequest,
    /// The RL token of the inference.
    pub token: &'a RlToken,
    /// The base policy's chunk `ā`, before any correction.
    pub reference: &'a S1Chunk,
    /// The base policy (an oracle may ask it for its systematic error).
    pub policy: &'a BasePolicy,
    /// The task (an operator sees the true scene).
    pub task: &'a Task,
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
    /// Every chunk received (after residual and operator).
    pub chunks: Vec<S1Chunk>,
    /// Every RL token.
    pub tokens: Vec<RlToken>,
    /// One report per executed window.
    pub reports: Vec<S1ExecReport>,
    /// Smoothness of the executed motion.
    pub smoothness: Smoothness,
}

impl EpisodeRecord {
    /// Whether the task succeeded.
    pub fn succeeded(&self) -> bool {
        self.outcome == Outcome::Success
    }
}

/// The chunk in force: its frames and the action frame of its frame 0.
#[derive(Debug, Clone, Copy)]
struct Source {
    frames: [Action; HORIZON],
    first_frame: u32,
    seq: Option<u32>,
}

/// The in-process loop for one episode.
pub struct ReferenceLoop {
    mode: ExecutionMode,
    episode: u32,
    clock: FrameClock,
    task: Task,
    policy: BasePolicy,
    residual: Option<Box<dyn Residual>>,
    operator: Option<Operator>,
    source: Source,
    k: u32,
    action_frame: u32,
    done: bool,
    aborted: bool,
    pauses: u32,
    windows: Vec<core::ops::Range<usize>>,
    record: EpisodeRecord,
}

impl ReferenceLoop {
    /// An episode of `config`, all randomness from `seed` (the episode number is the
    /// seed's low 32 bits).
    pub fn new(config: TaskConfig, seed: u64, mode: ExecutionMode) -> Self {
        let mut task_rng = SimRng::new(seed, Stream::Task);
        let task = Task::new(config, &mut task_rng);
        let policy = BasePolicy::new(config.kind, seed);
        let hold = task.hold_action();
        let initial_state = task.observe();
        Self {
            mode,
            episode: (seed & 0xFFFF_FFFF) as u32,
            clock: FrameClock::S1,
            policy,
            residual: None,
            operator: None,
            source: Source {
                frames: [hold; HORIZON],
                first_frame: 0,
                seq: None,
            },
            k: 0,
            action_frame: 0,
            done: false,
            aborted: false,
            pauses: 0,
            windows: Vec::new(),
            record: EpisodeRecord {
                config,
                seed,
                outcome: Outcome::Failure,
                status: TaskStatus::Running,
                initial_state,
                frames: Vec::new(),
                decisions: Vec::new(),
                requests: Vec::new(),
                chunks: Vec::new(),
                tokens: Vec::new(),
                reports: Vec::new(),
                smoothness: Smoothness::default(),
            },
            task,
        }
    }

    /// Uses `latency` for the base policy's inference times.
    pub fn with_latency(mut self, latency: LatencyModel) -> Self {
        self.policy = self.policy.with_latency(latency);
        self
    }

    /// Adds a residual actor to every chunk.
    pub fn with_residual(mut self, residual: Box<dyn Residual>) -> Self {
        self.residual = Some(residual);
        self
    }

    /// Adds an operator who may intervene on any chunk.
    pub fn with_operator(mut self, operator: Operator) -> Self {
        self.operator = Some(operator);
        self
    }

    /// Whether the episode is over.
    pub fn is_done(&self) -> bool {
        self.done
    }

    /// The task.
    pub fn task(&self) -> &Task {
        &self.task
    }

    /// The operator, if any.
    pub fn operator(&self) -> Option<&Operator> {
        self.operator.as_ref()
    }

    /// Runs one decision step (request, inference, correction, the `n` committed frames,
    /// handover). Returns `false` once the episode is over.
    pub fn decision_step(&mut self) -> bool {
        if self.done {
            return false;
        }
        let t_k = self.k * BUDGET as u32;
        let offset = (t_k - self.source.first_frame) as usize;
        if offset + BUDGET > HORIZON {
            // The tail ran out: safe stop.
            self.aborted = true;
            self.pauses += 1;
            self.finish_episode();
            return false;
        }
        let mut committed = [Action::ZERO; BUDGET];
        committed.copy_from_slice(&self.source.frames[offset..offset + BUDGET]);
        let request = S1ChunkRequest {
            episode: self.episode,
            seq: self.k,
            frame: t_k,
            state: self.task.observe(),
            committed,
        };
        let inference = self.policy.infer(&request);
        let mut chunk = inference.chunk;
        let ctx = DecisionContext {
            request: &request,
            token: &inference.token,
            reference: &inference.chunk,
            policy: &self.policy,
            task: &self.task,
        };
        if let Some(residual) = self.residual.as_mut() {
            let r = residual.residual(&ctx);
            apply_residual(&mut chunk, &r);
        }
        if let Some(operator) = self.operator.as_mut() {
            operator.intervene(&ctx, &mut chunk);
        }
        let late = self.mode == ExecutionMode::Asynchronous && inference.latency > budget_span();
        let pause_frames = match self.mode {
            ExecutionMode::Asynchronous => 0,
            ExecutionMode::Synchronous => self.clock.frames_ceil(inference.latency),
        };

        let window_start = self.record.frames.len() + 1;
        if pause_frames > 0 {
            self.pauses += 1;
            let hold = self.task.hold_action();
            for _ in 0..pause_frames {
                if self.issue(&hold, true) {
                    break;
                }
            }
        }
        let mut ended = self.task.status().is_terminal();
        for action in committed.iter() {
            if ended {
                break;
            }
            ended = self.issue(action, false);
        }
        self.windows
            .push(window_start..self.record.frames.len() + 1);
        if self.k > 0 {
            // The window just issued was chunk k−1's execution region, or, if that chunk
            // was late, the tail of the chunk still in force.
            let on_time = self.source.seq == Some(self.k - 1);
            self.record.reports.push(ExecReport {
                episode: self.episode,
                seq: self.k - 1,
                issued: committed,
                clamps: ClampCounts::default(),
                flags: ReportFlags {
                    late: !on_time,
                    fallback: !on_time,
                    rejected: false,
                },
            });
        }

        // Handover at t_k + n; a late chunk is dropped as stale.
        if !late {
            self.source = Source {
                frames: chunk.frames,
                first_frame: t_k,
                seq: Some(self.k),
            };
        }
        self.record.decisions.push(DecisionRecord {
            seq: self.k,
            frame: t_k,
            latency: inference.latency,
            late,
            intervention: chunk.intervention,
            pause_frames,
        });
        self.record.requests.push(request);
        self.record.chunks.push(chunk);
        self.record.tokens.push(inference.token);
        self.k += 1;
        if ended || self.action_frame >= self.task.episode_frames() {
            self.finish_episode();
            return false;
        }
        true
    }

    /// Issues one frame; returns whether the episode is decided.
    fn issue(&mut self, action: &Action, paused: bool) -> bool {
        let out = self.task.step(action);
        if !paused {
            self.action_frame += 1;
        }
        self.record.frames.push(FrameRecord {
            wall_frame: out.frame - 1,
            action_frame: self.action_frame,
            issued: *action,
            state: self.task.observe(),
            paused,
        });
        out.status.is_terminal()
    }

    fn finish_episode(&mut self) {
        self.done = true;
        self.record.status = self.task.status();
        self.record.outcome = if self.aborted {
            Outcome::Aborted
        } else {
            self.task.outcome()
        };
        let states: Vec<State> = core::iter::once(self.record.initial_state)
            .chain(self.record.frames.iter().map(|f| f.state))
            .collect();
        self.record.smoothness = smoothness(
            &states,
            &self.windows,
            self.pauses,
            f64::from(self.clock.rate_hz),
        );
    }

    /// Runs the episode to its end.
    pub fn run(mut self) -> EpisodeRecord {
        while self.decision_step() {}
        self.record
    }

    /// Ends the loop where it is and returns the record so far.
    pub fn into_record(mut self) -> EpisodeRecord {
        if !self.done {
            self.finish_episode();
        }
        self.record
    }
}

/// Runs one episode of `config` from `seed` with the base policy alone.
pub fn run_episode(config: TaskConfig, seed: u64, mode: ExecutionMode) -> EpisodeRecord {
    ReferenceLoop::new(config, seed, mode).run()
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

/// Evaluates `kind`'s evaluation set once from `seed`; `build` may add a residual or an
/// operator to each episode's loop.
pub fn evaluate_with(
    kind: TaskKind,
    seed: u64,
    mode: ExecutionMode,
    mut build: impl FnMut(ReferenceLoop) -> ReferenceLoop,
) -> Evaluation {
    Evaluation::over_set(kind, seed, |config, episode_seed| {
        build(ReferenceLoop::new(config, episode_seed, mode))
            .run()
            .outcome
    })
}

/// Evaluates the base policy alone on `kind`'s evaluation set from `seed`.
pub fn evaluate(kind: TaskKind, seed: u64, mode: ExecutionMode) -> Evaluation {
    evaluate_with(kind, seed, mode, |lp| lp)
}
