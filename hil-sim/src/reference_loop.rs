//! A reference scheduler: the idealised loop of the timing model (`docs/timing.md`), in
//! process, without CAN, limits or the real executor. It is the yardstick the real stack
//! ([`crate::sim_loop::SimLoop`]) is compared against, and the fast loop of calibration.
//!
//! **Asynchronous mode** (the deployed schedule). At decision `k` (action frame
//! `t_k = k·n`) it sends `ChunkRequest{seq k, frame t_k, state, committed}` where
//! `committed` are the `n` frames it will issue over `[t_k, t_k + n)` from the chunk in
//! force. It issues them while the policy "infers" (the plant's frames do not depend on
//! the answer, so running them after the call is the same schedule). At `t_k + n` chunk `k`
//! takes over if its latency was within the budget; a late chunk is dropped and the chunk
//! in force keeps going into its tail `[2n, H)`. If the tail runs out the episode is aborted
//! (the real executor decelerates to a safe stop inside its limits; here the robot just
//! holds). After each window an [`protocol::S1ExecReport`] records what was issued.
//!
//! **Synchronous mode** (the baseline the paper's async loop replaces). The same requests
//! and the same issued action sequence, but at every chunk boundary the robot stops,
//! holding its last action, for the inference latency (rounded up to whole frames) before
//! it goes on. Nothing is ever late. The only difference from asynchronous mode is the
//! pauses, which is what the comparison is about.
//!
//! Episode length is counted in action frames ([`crate::tasks::TaskKind::episode_frames`]);
//! pause frames come on top. An episode also ends as soon as its task is decided.

use crate::base_policy::{LatencyModel, SimBasePolicy, VlaFaults, budget_span};
use crate::clock::FrameClock;
use crate::episode::{DecisionRecord, EpisodeRecord, Evaluation, ExecutionMode, FrameRecord};
use crate::layout::{Action, BUDGET, HORIZON, State, proprio_only};
use crate::metrics::smoothness;
use crate::rng::{SimRng, Stream};
use crate::tasks::{Plant, Task, TaskConfig, TaskKind};
use host_core::{Actor, EpisodeInfo, EpisodePhase, NoOperator, Operator, ZeroActor, decide};
use protocol::{ClampCounts, ExecReport, Outcome, ReportFlags, S1ChunkRequest};

/// The chunk in force: its frames and the action frame of its frame 0.
#[derive(Debug, Clone, Copy)]
struct Source {
    frames: [Action; HORIZON],
    first_frame: u32,
    seq: Option<u32>,
}

/// The in-process loop for one episode.
pub struct ReferenceLoop<'a> {
    mode: ExecutionMode,
    info: EpisodeInfo,
    begun: bool,
    clock: FrameClock,
    task: Task,
    policy: SimBasePolicy,
    actor: Box<dyn Actor + 'a>,
    operator: Box<dyn Operator + 'a>,
    source: Source,
    k: u32,
    action_frame: u32,
    done: bool,
    aborted: bool,
    pauses: u32,
    windows: Vec<core::ops::Range<usize>>,
    record: EpisodeRecord,
}

impl<'a> ReferenceLoop<'a> {
    /// An episode of `config`, all randomness from `seed` (the episode number is the
    /// seed's low 32 bits).
    pub fn new(config: TaskConfig, seed: u64, mode: ExecutionMode) -> Self {
        let mut task_rng = SimRng::new(seed, Stream::Task);
        let task = Task::new(config, &mut task_rng);
        let policy = SimBasePolicy::new(config.kind, seed);
        let hold = task.hold_action();
        let initial_state = task.observe();
        Self {
            mode,
            info: EpisodeInfo {
                episode: (seed & 0xFFFF_FFFF) as u32,
                configuration: config.index as u32,
                seed,
                phase: EpisodePhase::Online,
                reset: config.reset,
            },
            begun: false,
            clock: FrameClock::S1,
            policy,
            actor: Box::new(ZeroActor),
            operator: Box::new(NoOperator),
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
            record: EpisodeRecord::new(config, seed, initial_state),
            task,
        }
    }

    /// Runs the episode as `phase` (who takes part depends on it; default: online).
    pub fn with_phase(mut self, phase: EpisodePhase) -> Self {
        self.info.phase = phase;
        self
    }

    /// Uses `latency` for the base policy's inference times.
    pub fn with_latency(mut self, latency: LatencyModel) -> Self {
        self.policy = self.policy.with_latency(latency);
        self
    }

    /// Gives the base policy the fault model `faults`.
    pub fn with_vla_faults(mut self, faults: VlaFaults) -> Self {
        self.policy = self.policy.with_faults(faults);
        self
    }

    /// Puts `actor` in the loop: its residual corrects every chunk.
    pub fn with_actor(mut self, actor: impl Actor + 'a) -> Self {
        self.actor = Box::new(actor);
        self
    }

    /// Adds an operator who may intervene on any chunk.
    pub fn with_operator(mut self, operator: impl Operator + 'a) -> Self {
        self.operator = Box::new(operator);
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
            episode: self.info.episode,
            seq: self.k,
            frame: t_k,
            state: proprio_only(&self.task.observe()),
            committed,
        };
        if !self.begun {
            self.begun = true;
            self.actor.begin(&self.info);
            self.operator.begin(&self.info);
        }
        // The policy's cameras see the scene; the request carries proprioception only.
        self.policy.see(&self.task.observe());
        // The simulated policy always answers.
        let Ok(decided) = decide(
            &mut self.policy,
            &mut *self.actor,
            &mut *self.operator,
            &request,
        ) else {
            self.aborted = true;
            self.finish_episode();
            return false;
        };
        let entry = decided.entry;
        let chunk = entry.chunk;
        let latency = crate::clock::SimDuration::from_micros(
            u64::try_from(entry.latency.as_micros()).unwrap_or(u64::MAX),
        );
        let late = self.mode == ExecutionMode::Asynchronous && latency > budget_span();
        let pause_frames = match self.mode {
            ExecutionMode::Asynchronous => 0,
            ExecutionMode::Synchronous => self.clock.frames_ceil(latency),
        };

        let ended = self.issue_window(&committed, pause_frames);
        // Handover at t_k + n; a late chunk is dropped as stale.
        if !late {
            self.source = Source {
                frames: chunk.frames,
                first_frame: t_k,
                seq: Some(self.k),
            };
        }
        let record = DecisionRecord {
            seq: self.k,
            frame: t_k,
            latency,
            late,
            intervention: chunk.intervention,
            pause_frames,
        };
        self.record.push_decision(entry, record);
        self.k += 1;
        if ended || self.action_frame >= self.task.episode_frames() {
            self.finish_episode();
            return false;
        }
        true
    }

    /// Issues the window that starts at decision `k`: the synchronous pause (holding),
    /// then the committed frames, and reports it as chunk `k − 1`'s execution region (or
    /// the tail of the chunk still in force). Returns whether the episode is decided.
    fn issue_window(&mut self, committed: &[Action; BUDGET], pause_frames: u32) -> bool {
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
                episode: self.info.episode,
                seq: self.k - 1,
                issued: *committed,
                clamps: ClampCounts::default(),
                flags: ReportFlags {
                    late: !on_time,
                    fallback: !on_time,
                    rejected: false,
                },
            });
        }
        ended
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

/// Evaluates `kind`'s evaluation set once from `seed`; `build` may add an actor or an
/// operator to each episode's loop.
pub fn evaluate_with(
    kind: TaskKind,
    seed: u64,
    mode: ExecutionMode,
    mut build: impl for<'a> FnMut(ReferenceLoop<'a>) -> ReferenceLoop<'a>,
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
