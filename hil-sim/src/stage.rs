//! The output stage a controller drives the bus with, shared by the in-process loop
//! ([`crate::sim_loop`]) and the real-time controller ([`crate::realtime`]): the
//! `firmware-core` executor (frame-rate, or servo-rate behind it), one tick of it, and the
//! CAN transmit side that puts each tick's setpoint frames on the bus.

use crate::bus::{CanBus, Micros};
use crate::layout::{ACTION_DIMS, Action, BUDGET, STATE_DIMS, State};
use firmware_core::{Event, Instant, Issued, S1Executor, S1ServoExecutor, SetupError};
use protocol::can::{CanFrame, CanLayout, CanMode};
use protocol::{Limits, LoopConfig};

/// An S1 executor event (request, report, fault, episode end).
pub(crate) type S1Event = Event<ACTION_DIMS, STATE_DIMS, BUDGET>;

/// Frame-rate ticks, or interpolated servo ticks, each packed as CAN setpoint frames.
pub(crate) enum StageExecutor {
    /// One tick of setpoints per frame, packed in `mode`.
    Frame {
        /// The frame-rate executor.
        exec: Box<S1Executor>,
        /// Classic or FD setpoint frames.
        mode: CanMode,
    },
    /// `ratio` servo ticks per frame; the servo executor packs its own frames.
    Servo(Box<S1ServoExecutor>),
}

/// What one tick of a [`StageExecutor`] produced.
#[derive(Debug, Clone, Copy)]
pub(crate) struct StageTick {
    /// The frame-rate frame issued at this tick (every tick of the frame-rate executor
    /// that was due, the frame boundaries of the servo executor).
    pub(crate) issued: Option<Issued<ACTION_DIMS>>,
    /// The setpoint put on the bus at this tick, if a tick was due.
    pub(crate) setpoint: Option<Action>,
}

impl StageExecutor {
    /// The frame-rate executor (`servo: None`) or the servo executor with `ratio` ticks per
    /// frame, starting at rest at `initial`.
    pub(crate) fn new(
        config: LoopConfig,
        limits: &Limits<ACTION_DIMS>,
        initial: &Action,
        mode: CanMode,
        servo_ratio: Option<u16>,
    ) -> Result<Self, SetupError> {
        Ok(match servo_ratio {
            None => Self::Frame {
                exec: Box::new(S1Executor::new(config, limits, initial)?),
                mode,
            },
            Some(ratio) => Self::Servo(Box::new(S1ServoExecutor::new(
                config,
                limits,
                initial,
                ratio,
                CanLayout::S1,
                mode,
            )?)),
        })
    }

    /// The frame-rate executor inside either stage.
    pub(crate) fn frames(&self) -> &S1Executor {
        match self {
            Self::Frame { exec, .. } => exec,
            Self::Servo(s) => s.frames(),
        }
    }

    /// The frame-rate executor inside either stage, mutably.
    pub(crate) fn frames_mut(&mut self) -> &mut S1Executor {
        match self {
            Self::Frame { exec, .. } => exec,
            Self::Servo(s) => s.frames_mut(),
        }
    }

    /// The CAN mode of the stage's setpoint frames.
    pub(crate) fn can_mode(&self) -> CanMode {
        match self {
            Self::Frame { mode, .. } => *mode,
            Self::Servo(s) => s.can().mode(),
        }
    }

    /// One controller tick at executor time `exec_now` with `state`: ticks whichever
    /// executor drives the stage, replaces `events` with the tick's events and, when a tick
    /// was due, sends its setpoint frames through `tx` on `bus` at bus time `now` (the
    /// frame-rate executor's setpoints packed in the stage's mode, the servo executor's own
    /// frames).
    pub(crate) fn tick<B: CanBus + ?Sized>(
        &mut self,
        exec_now: Instant,
        state: &State,
        events: &mut Vec<S1Event>,
        tx: &mut SetpointSender,
        bus: &mut B,
        now: Micros,
    ) -> StageTick {
        events.clear();
        match self {
            Self::Frame { exec, mode } => {
                let out = exec.tick(exec_now, state);
                events.extend_from_slice(out.events);
                if let Some(issued) = out.issued {
                    tx.send_setpoints(bus, now, &issued.action.0, *mode);
                }
                StageTick {
                    issued: out.issued,
                    setpoint: out.issued.map(|i| i.action),
                }
            }
            Self::Servo(exec) => {
                let out = exec.tick(exec_now, state);
                events.extend_from_slice(out.events);
                let setpoint = out.setpoint.copied();
                if setpoint.is_some() {
                    tx.send_tick(bus, now, out.can_frames);
                }
                StageTick {
                    issued: out.frame,
                    setpoint,
                }
            }
        }
    }
}

/// What the controller put on the bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct TxCounters {
    /// Ticks of setpoints sent (hold ticks included).
    pub ticks: u64,
    /// Hold ticks of synchronous mode.
    pub hold_ticks: u64,
    /// Setpoint frames handed to the bus.
    pub frames: u64,
    /// Frames the bus refused (bus-off), and ticks whose setpoints did not pack.
    pub errors: u64,
}

/// The controller's transmit side: one sequence number per tick of setpoint frames, and
/// what went out.
pub(crate) struct SetpointSender {
    layout: CanLayout<ACTION_DIMS>,
    seq: u8,
    counters: TxCounters,
    /// Frames the bus refused (the part of `counters.errors` that was the bus's).
    refused: u64,
    scratch: Vec<CanFrame>,
}

impl SetpointSender {
    /// Nothing sent yet; the first tick has `seq` 0.
    pub(crate) fn new() -> Self {
        Self {
            layout: CanLayout::S1,
            seq: 0,
            counters: TxCounters::default(),
            refused: 0,
            scratch: Vec::new(),
        }
    }

    /// What went out so far.
    pub(crate) fn counters(&self) -> TxCounters {
        self.counters
    }

    /// Frames the bus refused so far.
    pub(crate) fn refused(&self) -> u64 {
        self.refused
    }

    /// Sends one tick of setpoint frames under the sender's own `seq`. It counts every tick
    /// sent, synchronous holds included, so the drives see one unbroken sequence; without
    /// holds it equals the servo executor's own.
    pub(crate) fn send_tick<B: CanBus + ?Sized>(
        &mut self,
        bus: &mut B,
        now: Micros,
        frames: &[CanFrame],
    ) {
        for frame in frames {
            let mut f = *frame;
            f.data[0] = self.seq;
            self.counters.frames += 1;
            if bus.send(now, &f).is_err() {
                self.counters.errors += 1;
                self.refused += 1;
            }
        }
        self.seq = self.seq.wrapping_add(1);
        self.counters.ticks += 1;
    }

    /// Packs `setpoints` with the S1 layout in `mode` and sends them as one tick.
    pub(crate) fn send_setpoints<B: CanBus + ?Sized>(
        &mut self,
        bus: &mut B,
        now: Micros,
        setpoints: &[f32; ACTION_DIMS],
        mode: CanMode,
    ) {
        let mut frames = std::mem::take(&mut self.scratch);
        frames.clear();
        // Setpoints come from the executor (finite by construction) or repeat its last one.
        if self
            .layout
            .pack_setpoints_with(self.seq, setpoints, mode, |f| frames.push(f))
            .is_err()
        {
            self.counters.errors += 1;
        }
        self.send_tick(bus, now, &frames);
        self.scratch = frames;
    }

    /// A hold tick of synchronous mode: `setpoints` again, as a fresh tick.
    pub(crate) fn send_hold<B: CanBus + ?Sized>(
        &mut self,
        bus: &mut B,
        now: Micros,
        setpoints: &[f32; ACTION_DIMS],
        mode: CanMode,
    ) {
        self.counters.hold_ticks += 1;
        self.send_setpoints(bus, now, setpoints, mode);
    }
}
