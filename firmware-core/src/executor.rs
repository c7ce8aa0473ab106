//! The frame-rate executor: budgeted handover, fallback to the tail, safe stop (`docs/timing.md`).
//!
//! # Schedule
//!
//! Episode frames count from 0 at the first frame after [`Executor::start_episode`].
//! Decision `k` is at frame `t_k = k·n`. At that frame, in this order:
//!
//! 1. `ExecReport{seq k-2}` for the window `[t_{k-1}, t_k)` that just ended (from `k = 2`).
//! 2. Handover of chunk `k-1`, due now: if it is waiting it becomes the current chunk and
//!    its frames `[n, 2n)` are issued over `[t_k, t_k+n)`. If not, it is late: the current
//!    chunk's tail continues (chunk frame `t - first_frame` at episode frame `t`), or the
//!    hold before the first chunk; the window is reported late and fallback.
//! 3. The window `[t_k, t_k+n)` is planned through the limiter, so what it will issue is
//!    known exactly; it is the committed region `ã` of
//! 4. `ChunkRequest{seq k, frame t_k, state, committed}`.
//!
//! An early chunk waits for its handover; one arriving after it is rejected as stale. When
//! the tail runs out, the braking law decelerates to a hold inside every limit, `Fault
//! {TailExhausted}` and `EpisodeEnd{Aborted}` go out at that frame, and the executor holds
//! until the next episode. No request is sent for a window in which the tail runs out
//! (its chunk could never be handed over), and a window cut short (safe stop, episode
//! end or start) is not reported.
//!
//! The hold is the braking law: from rest it holds the position; if an episode starts
//! while moving it first decelerates inside the limits.

use crate::counters::Counters;
use crate::limiter::{KinState, Limiter};
use crate::reject::{RejectReason, SetupError, ShapeField};
use crate::time::{Instant, Ticker};
use protocol::{
    Action, Chunk, ChunkRequest, ClampCounts, ControllerMessage, EpisodeEnd, EpisodeStart,
    ExecReport, Fault, FaultKind, Limits, LoopConfig, Outcome, ReportFlags, S1_ACTION_DIMS,
    S1_BUDGET, S1_HORIZON, S1_STATE_DIMS, State,
};

/// Most events one frame can emit: a report, a request, a fault and an episode end.
pub const EVENT_CAPACITY: usize = 4;

/// Something the controller must send to the host, emitted by a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Event<const D: usize, const S: usize, const N: usize> {
    /// Request the next chunk.
    ChunkRequest(ChunkRequest<D, S, N>),
    /// What a window really issued.
    ExecReport(ExecReport<D, N>),
    /// A fault (tail exhausted).
    Fault(Fault),
    /// The executor ended the episode (safe stop).
    EpisodeEnd(EpisodeEnd),
}

impl<const D: usize, const S: usize, const N: usize> From<Event<D, S, N>>
    for ControllerMessage<D, S, N>
{
    fn from(e: Event<D, S, N>) -> Self {
        match e {
            Event::ChunkRequest(r) => ControllerMessage::ChunkRequest(r),
            Event::ExecReport(r) => ControllerMessage::ExecReport(r),
            Event::Fault(f) => ControllerMessage::Fault(f),
            Event::EpisodeEnd(e) => ControllerMessage::EpisodeEnd(e),
        }
    }
}

/// Whether an episode runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Phase {
    /// No episode: holding (after construction or an episode end).
    Idle,
    /// An episode runs.
    Running,
    /// The episode was aborted by a safe stop: braking to a hold until the next episode.
    Aborted,
}

/// Where the window being issued comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Source {
    /// The hold (braking law) before the first chunk.
    Hold,
    /// A chunk handed over on schedule: its execution region.
    Chunk,
    /// The previous chunk's tail, because the due chunk was late.
    Tail,
}

/// One issued frame.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Issued<const D: usize> {
    /// The action put on the bus (after limits).
    pub action: Action<D>,
    /// Its episode frame, `None` outside an episode.
    pub episode_frame: Option<u32>,
}

/// What a tick produced.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Output<'a, const D: usize, const S: usize, const N: usize> {
    /// The frame issued, `None` when no frame was due.
    pub issued: Option<Issued<D>>,
    /// Events to send, in order.
    pub events: &'a [Event<D, S, N>],
}

/// The window `[t_k, t_k + n)`, planned at its decision frame.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Window<const D: usize, const N: usize> {
    positions: [[f64; D]; N],
    /// Limiter state before the window, to replay it when an episode change cuts it short.
    start: KinState<D>,
    first_frame: u32,
    next: usize,
    len: usize,
    /// Decision whose execution window this is (`None`: the hold before the first chunk).
    seq: Option<u32>,
    source: Source,
    exhausted_at: Option<usize>,
    clamps: ClampCounts,
    flags: ReportFlags,
}

/// The executor. `D` action dims, `S` state dims, `N` the budget `n`, `H` the horizon.
#[derive(Debug, Clone)]
pub struct Executor<
    const D: usize = S1_ACTION_DIMS,
    const S: usize = S1_STATE_DIMS,
    const N: usize = S1_BUDGET,
    const H: usize = S1_HORIZON,
> {
    config: LoopConfig,
    ticker: Ticker,
    limiter: Limiter<D>,
    phase: Phase,
    episode: u32,
    /// Episode frame of the next frame to issue.
    frame: u32,
    current: Option<Chunk<D, H>>,
    pending: Option<Chunk<D, H>>,
    requested: Option<u32>,
    /// Flags gathered for the requested decision before its handover.
    next_flags: ReportFlags,
    window: Window<D, N>,
    issued_f64: [f64; D],
    counters: Counters,
    events: heapless::Vec<Event<D, S, N>, EVENT_CAPACITY>,
}

/// The executor on the S1 platform (31 dims, 64 state dims, `n = 6`, `H = 32`).
pub type S1Executor = Executor<S1_ACTION_DIMS, S1_STATE_DIMS, S1_BUDGET, S1_HORIZON>;

impl<const D: usize, const S: usize, const N: usize, const H: usize> Executor<D, S, N, H> {
    /// Compile-time shape check: the committed and execution regions fit the horizon.
    const SHAPE: () = assert!(D > 0 && N > 0 && H >= 2 * N, "need D > 0, N > 0, H >= 2N");

    /// An executor at rest at `initial`, with no episode. Checks the configuration against
    /// the const sizes, the limits and the initial position, once.
    pub fn new(
        config: LoopConfig,
        limits: &Limits<D>,
        initial: &Action<D>,
    ) -> Result<Self, SetupError> {
        let () = Self::SHAPE;
        config.validate()?;
        let shape = [
            (ShapeField::ActionDims, config.action_dims, D),
            (ShapeField::Budget, config.budget_frames, N),
            (ShapeField::Horizon, config.horizon_frames, H),
        ];
        for (field, value, size) in shape {
            if usize::from(value) != size {
                return Err(SetupError::ShapeMismatch {
                    field,
                    config: value,
                    executor: size,
                });
            }
        }
        let limiter = Limiter::new(limits, f64::from(config.frame_rate_hz), initial)?;
        let start = limiter.snapshot();
        Ok(Self {
            config,
            ticker: Ticker::new(config.frame_rate_hz.into()),
            issued_f64: *limiter.positions(),
            limiter,
            phase: Phase::Idle,
            episode: 0,
            frame: 0,
            current: None,
            pending: None,
            requested: None,
            next_flags: ReportFlags::default(),
            window: Window {
                positions: [[0.0; D]; N],
                start,
                first_frame: 0,
                next: 0,
                len: 0,
                seq: None,
                source: Source::Hold,
                exhausted_at: None,
                clamps: ClampCounts::default(),
                flags: ReportFlags::default(),
            },
            counters: Counters::default(),
            events: heapless::Vec::new(),
        })
    }

    /// Issues the next frame if the frame clock says it is due at `now`. `state` is the
    /// proprioceptive state, sent with a chunk request on decision frames.
    pub fn tick(&mut self, now: Instant, state: &State<S>) -> Output<'_, D, S, N> {
        let due = self.ticker.poll(now);
        self.counters.overruns = self.ticker.overruns();
        match due {
            None => Output {
                issued: None,
                events: &[],
            },
            Some(_) => {
                let issued = self.step_frame(state);
                Output {
                    issued: Some(issued),
                    events: &self.events,
                }
            }
        }
    }

    /// Issues the next frame now, whatever the clock (the servo stage drives frames from
    /// its own clock). Its events are in [`Self::events`] until the next frame.
    pub fn step_frame(&mut self, state: &State<S>) -> Issued<D> {
        self.events.clear();
        self.counters.frames = self.counters.frames.saturating_add(1);
        let running = self.phase == Phase::Running;
        if running && self.frame.is_multiple_of(N as u32) {
            self.decide(state);
        }
        let episode_frame = running.then_some(self.frame);
        let at = self.window.next;
        match self
            .window
            .positions
            .get(at)
            .filter(|_| at < self.window.len)
        {
            Some(p) => {
                self.issued_f64 = *p;
                self.window.next = at + 1;
                if running && self.window.exhausted_at == Some(at) {
                    self.safe_stop();
                }
            }
            None => {
                self.limiter.brake();
                self.issued_f64 = *self.limiter.positions();
            }
        }
        if running {
            self.frame = self.frame.saturating_add(1);
        }
        let mut action = Action([0.0; D]);
        for (a, &p) in action.0.iter_mut().zip(&self.issued_f64) {
            *a = p as f32;
        }
        Issued {
            action,
            episode_frame,
        }
    }

    /// Offers a chunk from the host. An accepted chunk waits for its handover frame; a
    /// rejected one is counted and changes nothing else.
    pub fn on_chunk(&mut self, chunk: &Chunk<D, H>) -> Result<(), RejectReason> {
        match self.check_chunk(chunk) {
            Ok(()) => {
                self.pending = Some(*chunk);
                self.counters.accepted_chunks = self.counters.accepted_chunks.saturating_add(1);
                Ok(())
            }
            Err(reason) => {
                self.counters.reject(&reason, true);
                if self.phase == Phase::Running && chunk.episode == self.episode {
                    if self.window.seq == Some(chunk.seq) {
                        self.window.flags.rejected = true;
                    } else if self.requested == Some(chunk.seq) {
                        self.next_flags.rejected = true;
                    }
                }
                Err(reason)
            }
        }
    }

    /// Starts an episode: episode frame 0 is the next frame, holding until its first chunk.
    pub fn start_episode(&mut self, start: &EpisodeStart) -> Result<(), RejectReason> {
        if self.phase == Phase::Running && start.episode == self.episode {
            let reason = RejectReason::SameEpisode(start.episode);
            self.counters.reject(&reason, false);
            return Err(reason);
        }
        self.cut_window();
        self.episode = start.episode;
        self.frame = 0;
        self.phase = Phase::Running;
        self.current = None;
        self.pending = None;
        self.requested = None;
        self.next_flags = ReportFlags::default();
        Ok(())
    }

    /// Ends the running episode (the host decided its outcome): the executor holds.
    pub fn end_episode(&mut self, end: &EpisodeEnd) -> Result<(), RejectReason> {
        let check = match self.phase {
            Phase::Running if end.episode == self.episode => Ok(()),
            Phase::Running => Err(RejectReason::WrongEpisode {
                expected: self.episode,
                got: end.episode,
            }),
            Phase::Idle | Phase::Aborted => Err(RejectReason::NoEpisode),
        };
        if let Err(reason) = check {
            self.counters.reject(&reason, false);
            return Err(reason);
        }
        self.cut_window();
        self.phase = Phase::Idle;
        self.pending = None;
        Ok(())
    }

    /// Events of the last frame.
    pub fn events(&self) -> &[Event<D, S, N>] {
        &self.events
    }

    /// Whether an episode runs.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// The running (or last) episode.
    pub fn episode(&self) -> u32 {
        self.episode
    }

    /// Episode frame of the next frame to issue.
    pub fn next_episode_frame(&self) -> u32 {
        self.frame
    }

    /// Where the window being issued comes from.
    pub fn source(&self) -> Source {
        self.window.source
    }

    /// The latest requested decision.
    pub fn requested(&self) -> Option<u32> {
        self.requested
    }

    /// The loop configuration.
    pub fn config(&self) -> &LoopConfig {
        &self.config
    }

    /// Counters since construction.
    pub fn counters(&self) -> &Counters {
        &self.counters
    }

    /// The wire summary of the counters.
    pub fn telemetry(&self) -> protocol::Telemetry {
        self.counters.telemetry()
    }

    /// The last issued frame's positions before rounding to `f32`.
    pub fn issued_f64(&self) -> &[f64; D] {
        &self.issued_f64
    }

    /// Adds clamps made downstream (the servo stage) to the window being issued and to the
    /// servo counters, so the window's report shows them.
    pub fn record_servo_clamps(&mut self, clamps: &ClampCounts) {
        self.counters.servo_clamps.add(clamps);
        crate::limiter::add_clamps(&mut self.window.clamps, clamps);
    }

    pub(crate) fn counters_mut(&mut self) -> &mut Counters {
        &mut self.counters
    }

    fn check_chunk(&self, chunk: &Chunk<D, H>) -> Result<(), RejectReason> {
        if self.phase != Phase::Running {
            return Err(RejectReason::NoEpisode);
        }
        if chunk.episode != self.episode {
            return Err(RejectReason::WrongEpisode {
                expected: self.episode,
                got: chunk.episode,
            });
        }
        let seq = chunk.seq;
        match self.requested {
            Some(r) if seq == r => {}
            Some(r) if seq < r => {
                return Err(RejectReason::Stale {
                    requested: r,
                    got: seq,
                });
            }
            requested => {
                return Err(RejectReason::FutureSeq {
                    requested,
                    got: seq,
                });
            }
        }
        if self.pending.is_some() {
            return Err(RejectReason::Duplicate(seq));
        }
        let expected = seq.saturating_mul(N as u32);
        if chunk.first_frame != expected {
            return Err(RejectReason::WrongFirstFrame {
                expected,
                got: chunk.first_frame,
            });
        }
        for (frame, action) in chunk.frames.iter().enumerate() {
            if let Some(dim) = action.0.iter().position(|x| !x.is_finite()) {
                return Err(RejectReason::NonFinite {
                    frame: u16::try_from(frame).unwrap_or(u16::MAX),
                    dim: u16::try_from(dim).unwrap_or(u16::MAX),
                });
            }
        }
        Ok(())
    }

    /// Decision frame `t_k`: report, hand over, plan, request.
    fn decide(&mut self, state: &State<S>) {
        let k = self.frame / (N as u32);
        if let Some(seq) = self.window.seq
            && self.window.len == N
            && self.window.next == N
        {
            let report = ExecReport {
                episode: self.episode,
                seq,
                issued: self.window_actions(),
                clamps: self.window.clamps,
                flags: self.window.flags,
            };
            self.emit(Event::ExecReport(report));
        }

        let (seq, source, flags) = match k.checked_sub(1) {
            None => (None, Source::Hold, ReportFlags::default()),
            Some(due) => {
                let mut flags = self.next_flags;
                match self.pending.take() {
                    // Only the requested decision is ever accepted, so a waiting chunk is
                    // the one due now.
                    Some(chunk) => {
                        self.current = Some(chunk);
                        self.counters.handovers = self.counters.handovers.saturating_add(1);
                        (Some(due), Source::Chunk, flags)
                    }
                    None => {
                        self.counters.late_chunks = self.counters.late_chunks.saturating_add(1);
                        flags.late = true;
                        flags.fallback = true;
                        let source = if self.current.is_some() {
                            Source::Tail
                        } else {
                            Source::Hold
                        };
                        (Some(due), source, flags)
                    }
                }
            }
        };
        self.next_flags = ReportFlags::default();
        self.plan_window(seq, source, flags);
        self.requested = Some(k);
        if self.window.exhausted_at.is_none() {
            let request = ChunkRequest {
                episode: self.episode,
                seq: k,
                frame: self.frame,
                state: *state,
                committed: self.window_actions(),
            };
            self.emit(Event::ChunkRequest(request));
        }
    }

    fn plan_window(&mut self, seq: Option<u32>, source: Source, flags: ReportFlags) {
        self.window.start = self.limiter.snapshot();
        self.window.first_frame = self.frame;
        self.window.next = 0;
        self.window.len = N;
        self.window.seq = seq;
        self.window.source = source;
        self.window.exhausted_at = None;
        self.window.clamps = ClampCounts::default();
        self.window.flags = flags;
        for i in 0..N {
            if !self.advance(i) && source != Source::Hold && self.window.exhausted_at.is_none() {
                self.window.exhausted_at = Some(i);
            }
            if let Some(slot) = self.window.positions.get_mut(i) {
                *slot = *self.limiter.positions();
            }
        }
        self.counters.clamps.add(&self.window.clamps);
    }

    /// Steps the limiter for window frame `i`; `false` when there is no chunk frame for it
    /// (hold, or the tail ran out) and the braking law was applied instead.
    fn advance(&mut self, i: usize) -> bool {
        let frame = u32::try_from(i)
            .ok()
            .and_then(|i| self.window.first_frame.checked_add(i));
        let command = match (self.window.source, &self.current, frame) {
            (Source::Chunk | Source::Tail, Some(chunk), Some(t)) => t
                .checked_sub(chunk.first_frame)
                .and_then(|at| chunk.frames.get(usize::try_from(at).ok()?)),
            _ => None,
        };
        match command {
            Some(command) => {
                let mut issued = Action([0.0; D]);
                self.limiter
                    .step(command, &mut issued, &mut self.window.clamps);
                true
            }
            None => {
                self.limiter.brake();
                false
            }
        }
    }

    /// Cuts the window short at the frames already issued, putting the limiter back where
    /// the last issued frame left it (the plan ran ahead to the window's end).
    fn cut_window(&mut self) {
        if self.window.next < self.window.len {
            let start = self.window.start;
            self.limiter.restore(&start);
            let mut scratch = ClampCounts::default();
            core::mem::swap(&mut scratch, &mut self.window.clamps);
            for i in 0..self.window.next {
                self.advance(i);
            }
            self.window.clamps = scratch;
            self.window.len = self.window.next;
        }
        self.window.seq = None;
    }

    fn safe_stop(&mut self) {
        self.phase = Phase::Aborted;
        self.pending = None;
        self.counters.safe_stops = self.counters.safe_stops.saturating_add(1);
        let (episode, frame) = (self.episode, self.frame);
        self.emit(Event::Fault(Fault {
            episode,
            frame,
            kind: FaultKind::TailExhausted,
        }));
        self.emit(Event::EpisodeEnd(EpisodeEnd {
            episode,
            frame,
            outcome: Outcome::Aborted,
        }));
    }

    fn window_actions(&self) -> [Action<D>; N] {
        let mut out = [Action([0.0; D]); N];
        for (o, p) in out.iter_mut().zip(&self.window.positions) {
            for (x, &y) in o.0.iter_mut().zip(p) {
                *x = y as f32;
            }
        }
        out
    }

    fn emit(&mut self, event: Event<D, S, N>) {
        if self.events.push(event).is_err() {
            self.counters.events_dropped = self.counters.events_dropped.saturating_add(1);
        }
    }
}

#[cfg(feature = "defmt")]
impl<const D: usize, const S: usize, const N: usize, const H: usize> defmt::Format
    for Executor<D, S, N, H>
{
    fn format(&self, f: defmt::Formatter<'_>) {
        defmt::write!(
            f,
            "Executor {{ phase: {}, episode: {}, frame: {}, source: {}, requested: {} }}",
            self.phase,
            self.episode,
            self.frame,
            self.window.source,
            self.requested
        );
    }
}
