//! The controller's side of a loop, shared by the in-process loop ([`crate::sim_loop`]) and
//! the real-time controller ([`crate::realtime::controller`]): what it reads from the motor
//! feedback, what it measures from it, and the output stage it drives the bus with.
//!
//! Per controller tick both loops run the same pipeline on a [`ControllerSide`]:
//!
//! 1. [`ControllerSide::read_feedback`]: every feedback frame the bus delivered, decoded
//!    and sequence-checked by the [`FeedbackReader`], updates the measured pose;
//! 2. at each frame start, [`ControllerSide::sample_velocity`]: the end-effector velocities
//!    from the measured pose's difference over the last frame ([`VelocityEstimate`]);
//! 3. [`ControllerSide::proprio_state`]: the state the controller measures (pose and
//!    velocities, [`crate::layout::proprio_state`]);
//! 4. [`ControllerSide::tick`]: the frame-rate or servo executor ticks with that state and
//!    its setpoint frames go on the bus ([`StageExecutor::tick`]).
//!
//! What differs between the loops stays theirs: the clocks, where chunks come from, what
//! the state is merged with, what happens to the events.

use crate::bus::{BusError, CanBus, Micros};
use crate::layout::{ACTION_DIMS, Action, Effector, POSITION_DIMS, State, VELOCITY_DIMS};
use crate::stage::{S1Event, SetpointSender, StageExecutor, StageTick, TxCounters};
use firmware_core::{Instant, S1Executor, SetupError};
use protocol::can::{
    CanFrame, CanLayout, CanMode, NodeStatus, SETPOINT_CLASSIC_BASE, SETPOINT_FD_BASE, SeqClass,
    SequenceTracker,
};
use protocol::{Limits, LoopConfig};
use std::collections::BTreeMap;

/// What the controller saw of the motor feedback.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FeedbackCounters {
    /// Feedback frames decoded.
    pub frames: u64,
    /// Frames that did not decode as feedback (corrupted, or other traffic).
    pub decode_errors: u64,
    /// Feedback frames lost, from the sequence gaps.
    pub lost: u64,
    /// Feedback frames received twice.
    pub repeated: u64,
    /// Frames whose status said a setpoint was lost or the node holds.
    pub setpoint_lost: u64,
    /// Frames on the setpoint ids (`0x1xx`, `0x3xx`). The controller is their only sender
    /// and never receives its own frames, so each one is another node sending setpoints:
    /// a foreign or misconfigured node the motors may follow.
    pub foreign_setpoints: u64,
    /// Reads that found the bus off ([`BusError::BusOff`]).
    pub bus_off: u64,
}

/// The latest measured pose of every dimension, from feedback frames.
pub(crate) struct FeedbackReader {
    layout: CanLayout<ACTION_DIMS>,
    measured: [f32; ACTION_DIMS],
    seen: [bool; ACTION_DIMS],
    trackers: BTreeMap<u32, SequenceTracker>,
    counters: FeedbackCounters,
}

impl FeedbackReader {
    /// A reader that assumes `initial` until feedback says otherwise; no dim seen yet.
    pub(crate) fn new(initial: [f32; ACTION_DIMS]) -> Self {
        Self {
            layout: CanLayout::S1,
            measured: initial,
            seen: [false; ACTION_DIMS],
            trackers: BTreeMap::new(),
            counters: FeedbackCounters::default(),
        }
    }

    /// The latest measured pose.
    pub(crate) fn measured(&self) -> &[f32; ACTION_DIMS] {
        &self.measured
    }

    /// The dims no feedback frame has reported yet, ascending.
    pub(crate) fn missing(&self) -> impl Iterator<Item = usize> + '_ {
        (0..ACTION_DIMS).filter(|&d| !self.seen[d])
    }

    /// Whether every dim has been reported.
    pub(crate) fn all_seen(&self) -> bool {
        self.seen.iter().all(|&s| s)
    }

    /// What the reader saw so far.
    pub(crate) fn counters(&self) -> FeedbackCounters {
        self.counters
    }

    /// Reads every frame `bus` delivers by `now`. A bus-off window only loses frames (the
    /// sequence trackers count them) and ends the read without an error; any other bus
    /// error ends it with that error.
    pub(crate) fn drain<B: CanBus + ?Sized>(
        &mut self,
        bus: &mut B,
        now: Micros,
    ) -> Result<(), BusError> {
        loop {
            match bus.recv(now) {
                Ok(Some(frame)) => self.on_frame(&frame),
                Ok(None) => return Ok(()),
                Err(BusError::BusOff) => {
                    self.counters.bus_off = self.counters.bus_off.saturating_add(1);
                    return Ok(());
                }
                Err(e) => return Err(e),
            }
        }
    }

    fn on_frame(&mut self, frame: &CanFrame) {
        let base = frame.id & !0xFF;
        if base == SETPOINT_CLASSIC_BASE || base == SETPOINT_FD_BASE {
            self.counters.foreign_setpoints = self.counters.foreign_setpoints.saturating_add(1);
            return;
        }
        let Ok(fb) = self.layout.decode_feedback(frame) else {
            self.counters.decode_errors += 1;
            return;
        };
        match self.trackers.entry(frame.id).or_default().observe(fb.seq) {
            SeqClass::Repeated => {
                self.counters.repeated += 1;
                return;
            }
            SeqClass::Gap(n) => self.counters.lost += u64::from(n),
            SeqClass::First | SeqClass::Next => {}
        }
        self.counters.frames += 1;
        if fb.status.contains(NodeStatus::SETPOINT_LOST) {
            self.counters.setpoint_lost += 1;
        }
        fb.channels.copy_into(&mut self.measured);
        for d in fb.channels.dims() {
            if let Some(s) = self.seen.get_mut(d) {
                *s = true;
            }
        }
    }
}

/// The end-effector velocities, from the measured pose's difference over a frame.
pub(crate) struct VelocityEstimate {
    /// The measured pose at the previous sample.
    prev: [f32; ACTION_DIMS],
    velocity: [f32; VELOCITY_DIMS],
}

impl VelocityEstimate {
    /// At rest at `measured`.
    pub(crate) fn new(measured: &[f32; ACTION_DIMS]) -> Self {
        Self {
            prev: *measured,
            velocity: [0.0; VELOCITY_DIMS],
        }
    }

    /// The velocities of the last sample, effector by effector (x, y, z each).
    pub(crate) fn velocity(&self) -> &[f32; VELOCITY_DIMS] {
        &self.velocity
    }

    /// Samples at a frame start: each effector's position change since the last sample,
    /// times the frame rate.
    pub(crate) fn sample(&mut self, measured: &[f32; ACTION_DIMS], frame_rate_hz: f32) {
        for (e, chunk) in Effector::ALL
            .iter()
            .zip(self.velocity.chunks_exact_mut(POSITION_DIMS))
        {
            for (k, v) in chunk.iter_mut().enumerate() {
                let d = e.base() + k;
                *v = (measured[d] - self.prev[d]) * frame_rate_hz;
            }
        }
        self.prev = *measured;
    }
}

/// The controller's pipeline: feedback in, measured state, output stage, setpoints out.
pub(crate) struct ControllerSide {
    stage: StageExecutor,
    tx: SetpointSender,
    feedback: FeedbackReader,
    velocity: VelocityEstimate,
    /// The last setpoint put on the bus (what a synchronous hold repeats).
    last_setpoint: Action,
}

impl ControllerSide {
    /// The output stage (see [`StageExecutor::new`]) built at rest at the pose `feedback`
    /// measured, which also starts the velocity estimate at rest.
    pub(crate) fn new(
        feedback: FeedbackReader,
        config: LoopConfig,
        limits: &Limits<ACTION_DIMS>,
        mode: CanMode,
        servo_ratio: Option<u16>,
    ) -> Result<Self, SetupError> {
        let initial = protocol::Action(*feedback.measured());
        let stage = StageExecutor::new(config, limits, &initial, mode, servo_ratio)?;
        Ok(Self {
            stage,
            tx: SetpointSender::new(),
            velocity: VelocityEstimate::new(feedback.measured()),
            feedback,
            last_setpoint: initial,
        })
    }

    /// The frame-rate executor (counters, phase, schedule; the servo executor's inside).
    pub(crate) fn frames(&self) -> &S1Executor {
        self.stage.frames()
    }

    /// The frame-rate executor, to offer chunks and start or end episodes.
    pub(crate) fn frames_mut(&mut self) -> &mut S1Executor {
        self.stage.frames_mut()
    }

    /// What the controller saw of the feedback.
    pub(crate) fn feedback_counters(&self) -> FeedbackCounters {
        self.feedback.counters()
    }

    /// What the controller put on the bus.
    pub(crate) fn tx_counters(&self) -> TxCounters {
        self.tx.counters()
    }

    /// Setpoint frames the bus refused.
    pub(crate) fn tx_refused(&self) -> u64 {
        self.tx.refused()
    }

    /// Reads the feedback `bus` delivered by `now` (see [`FeedbackReader::drain`]).
    pub(crate) fn read_feedback<B: CanBus + ?Sized>(
        &mut self,
        bus: &mut B,
        now: Micros,
    ) -> Result<(), BusError> {
        self.feedback.drain(bus, now)
    }

    /// Samples the velocity estimate from the measured pose (at each frame start).
    pub(crate) fn sample_velocity(&mut self, frame_rate_hz: f32) {
        self.velocity
            .sample(self.feedback.measured(), frame_rate_hz);
    }

    /// What the controller measures: pose and velocities; every other dim zero.
    pub(crate) fn proprio_state(&self) -> State {
        crate::layout::proprio_state(self.feedback.measured(), self.velocity.velocity())
    }

    /// One tick of the output stage with `state` (see [`StageExecutor::tick`]).
    pub(crate) fn tick<B: CanBus + ?Sized>(
        &mut self,
        bus: &mut B,
        now: Micros,
        exec_now: Instant,
        state: &State,
        events: &mut Vec<S1Event>,
    ) -> StageTick {
        let out = self
            .stage
            .tick(exec_now, state, events, &mut self.tx, bus, now);
        if let Some(setpoint) = out.setpoint {
            self.last_setpoint = setpoint;
        }
        out
    }

    /// A hold tick of synchronous mode: the last setpoint again, as a fresh tick, so the
    /// drives hold instead of timing out.
    pub(crate) fn hold<B: CanBus + ?Sized>(&mut self, bus: &mut B, now: Micros) {
        let hold = self.last_setpoint.0;
        self.tx.send_hold(bus, now, &hold, self.stage.can_mode());
    }
}

/// Start of tick `tick` of a clock at `rate_hz` ticks per second, µs from its origin
/// (computed from the tick number, so rounding never drifts).
pub(crate) fn tick_start(tick: u64, rate_hz: u64) -> Micros {
    let t = u128::from(tick) * 1_000_000 / u128::from(rate_hz.max(1));
    Micros::try_from(t).unwrap_or(Micros::MAX)
}
