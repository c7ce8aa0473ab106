//! The controller process (`hil-controller`): the `firmware-core` executor in real time,
//! between the host (TCP) and the motor nodes (CAN).
//!
//! [`run`] connects to the host, handshakes, waits until every motor node has reported its
//! position, builds the executor at that measured pose, then runs a deadline loop:
//!
//! 1. sleep until tick `k`'s deadline on the monotonic clock (`k / rate` after the start,
//!    computed from `k`, so rounding never drifts); a loop more than a few ticks late
//!    skips ahead and counts the skipped ticks instead of bursting;
//! 2. read every host message that arrived (chunks, episode start and end);
//! 3. read every feedback frame the bus delivered: the measured pose;
//! 4. tick the executor with the deadline as `now`; put its setpoints on the bus and send
//!    its events to the host;
//! 5. send `Telemetry` once a second of frames and when an episode ends.
//!
//! If the host goes away the executor carries on with what it has (its tail, then a safe
//! stop), and the run ends once it holds still.

use super::proprio_state;
use crate::bus::{
    BusConfig, BusEndpoint, BusError, CanBus, FaultPlan, FaultPlanError, FaultStats, FaultyBus,
    InProcessBus, Micros, SocketCanBus,
};
use crate::layout::{ACTION_DIMS, Effector, FRAME_RATE_HZ};
use crate::motors::{MotorConfig, MotorError, MotorNodes};
use crate::sim_loop::s1_limits;
use crate::stage::StageExecutor;
use core::fmt;
use firmware_core::{Counters, Event, Instant as ExecInstant, Phase};
use firmware_core::{RejectReason, SetupError};
use host_core::session::link::{Link, LinkCounters, LinkError};
use protocol::can::{CanFrame, CanLayout, CanMode, SequenceTracker};
use protocol::framing::S1_HOST_FRAME_MAX;
use protocol::{
    Action, ControllerMessage, HandshakeError, Hello, HostMessage, Limits, LoopConfig,
    PROTOCOL_VERSION, S1ControllerMessage, S1HostMessage, Telemetry, check_reply,
};
use std::collections::BTreeMap;
use std::net::TcpStream;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// The line [`run`] prints on stdout once the handshake is done and the executor runs.
pub const READY_LINE: &str = "hil-controller: ready";

/// A loop this many ticks late skips ahead instead of issuing a burst of stale ticks.
const MAX_TICKS_BEHIND: u64 = 5;

/// How the controller drives the bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutputStage {
    /// The frame-rate executor: one tick of setpoints per 30 Hz frame.
    Frame(CanMode),
    /// The servo executor: `ratio` interpolated ticks per frame (20: 600 Hz).
    Servo {
        /// Servo ticks per frame.
        ratio: u16,
        /// Classic or FD setpoint frames.
        mode: CanMode,
    },
}

impl OutputStage {
    /// Controller ticks per frame.
    pub fn ticks_per_frame(self) -> u32 {
        match self {
            Self::Frame(_) => 1,
            Self::Servo { ratio, .. } => u32::from(ratio.max(1)),
        }
    }
}

/// Where the motor nodes are.
#[derive(Debug, Clone, PartialEq)]
pub enum BusBackend {
    /// A SocketCAN interface (`vcan0`, or a real adapter); the nodes are another process.
    SocketCan(String),
    /// Simulated nodes on an in-process bus, advanced by the controller's own loop in real
    /// time (tests and machines without CAN).
    InProcess(MotorConfig),
}

/// What [`run`] runs.
#[derive(Debug, Clone, PartialEq)]
pub struct ControllerConfig {
    /// The host's address, `host:port`.
    pub host: String,
    /// The motor nodes' bus.
    pub bus: BusBackend,
    /// Frame-rate or servo-rate output.
    pub output: OutputStage,
    /// The loop timing (must be the S1 shape: the executor's sizes are S1's).
    pub loop_config: LoopConfig,
    /// The limits the executor enforces (sent in `Hello`).
    pub limits: Limits<ACTION_DIMS>,
    /// The protocol version announced in `Hello` (tests of a mismatch change it).
    pub version: u16,
    /// Faults injected between the controller and the bus.
    pub faults: Option<FaultPlan>,
    /// How long to keep trying to connect.
    pub connect_timeout: Duration,
    /// How long to wait for the handshake reply.
    pub handshake_timeout: Duration,
    /// How long to wait for every node's first feedback.
    pub feedback_timeout: Duration,
    /// Stop after this long; `None`: until shut down or the host leaves.
    pub duration: Option<Duration>,
    /// Frames between two `Telemetry` messages while an episode runs.
    pub telemetry_every: u32,
}

impl ControllerConfig {
    /// The S1 controller on `iface` for the host at `host`: servo executor at 600 Hz on
    /// CAN FD, the S1 simulation's limits.
    pub fn s1(host: &str, iface: &str) -> Self {
        Self {
            host: host.to_owned(),
            bus: BusBackend::SocketCan(iface.to_owned()),
            output: OutputStage::Servo {
                ratio: 20,
                mode: CanMode::Fd,
            },
            loop_config: LoopConfig::S1,
            limits: s1_limits(),
            version: PROTOCOL_VERSION,
            faults: None,
            connect_timeout: Duration::from_secs(10),
            handshake_timeout: Duration::from_secs(5),
            feedback_timeout: Duration::from_secs(10),
            duration: None,
            telemetry_every: FRAME_RATE_HZ,
        }
    }

    /// The tick rate of the loop, Hz.
    pub fn tick_rate_hz(&self) -> u32 {
        u32::from(self.loop_config.frame_rate_hz) * self.output.ticks_per_frame()
    }
}

/// Why the controller stopped with an error.
#[derive(Debug)]
pub enum ControllerError {
    /// No host accepted the connection in time.
    Connect {
        /// The address tried.
        host: String,
        /// The last error.
        source: std::io::Error,
    },
    /// The host refused the handshake (or answered another version).
    Handshake(HandshakeError),
    /// The host sent something other than `HelloReply` first, or nothing in time.
    NoHandshake(&'static str),
    /// The link failed during the handshake.
    Link(LinkError),
    /// The CAN interface could not be opened.
    Open {
        /// Interface name.
        iface: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// Not every motor node reported its position in time.
    NoFeedback {
        /// Dims with no feedback.
        missing: Vec<usize>,
    },
    /// The executor refused its configuration or the measured start pose.
    Setup(SetupError),
    /// The simulated motor nodes refused their configuration.
    Motors(MotorError),
    /// The fault plan is invalid.
    Faults(FaultPlanError),
    /// The bus failed.
    Bus(BusError),
}

impl fmt::Display for ControllerError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Connect { host, source } => write!(f, "cannot connect to host {host}: {source}"),
            Self::Handshake(e) => write!(f, "the host refused the handshake: {e:?}"),
            Self::NoHandshake(what) => write!(f, "handshake: {what}"),
            Self::Link(e) => write!(f, "{e}"),
            Self::Open { iface, source } => write!(
                f,
                "cannot open CAN interface {iface}: {source} (does it exist and is it up? \
                 `ip link add dev vcan0 type vcan && ip link set vcan0 mtu 72 up`)"
            ),
            Self::NoFeedback { missing } => write!(
                f,
                "no feedback from the motor nodes for dims {missing:?} (is hil-motors running \
                 on the same interface?)"
            ),
            Self::Setup(e) => write!(f, "executor setup: {e:?}"),
            Self::Motors(e) => write!(f, "{e}"),
            Self::Faults(e) => write!(f, "fault plan: {e}"),
            Self::Bus(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for ControllerError {}

/// What the controller saw of the motor feedback.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FeedbackCounters {
    /// Feedback frames decoded.
    pub frames: u64,
    /// Frames that did not decode as feedback (corrupted, or other traffic).
    pub other: u64,
    /// Feedback frames lost, from the sequence gaps.
    pub lost: u64,
    /// Feedback frames received twice.
    pub repeated: u64,
}

/// What a finished run did.
#[derive(Debug, Clone, PartialEq)]
pub struct ControllerReport {
    /// Wall time of the loop.
    pub elapsed: Duration,
    /// Loop ticks run.
    pub ticks: u64,
    /// Ticks skipped because the loop fell behind.
    pub skipped_ticks: u64,
    /// Ticks whose work ended after the next deadline.
    pub late_ticks: u64,
    /// The executor's counters.
    pub executor: Counters,
    /// Their wire summary.
    pub telemetry: Telemetry,
    /// The host link.
    pub link: LinkCounters,
    /// Host messages the executor refused, by reason.
    pub refused: Vec<RejectReason>,
    /// Motor feedback.
    pub feedback: FeedbackCounters,
    /// Setpoint frames sent.
    pub can_frames_sent: u64,
    /// Setpoint frames the bus refused.
    pub can_send_errors: u64,
    /// What the fault layer injected, when there is one.
    pub bus_faults: Option<FaultStats>,
    /// The host went away before the run ended.
    pub host_lost: bool,
}

impl fmt::Display for ControllerReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let t = &self.telemetry;
        writeln!(
            f,
            "hil-controller: {:.1} s, {} ticks ({} skipped, {} late), {} frames, {} handovers, \
             {} late chunks, {} rejected, {} safe stops, {} clamps",
            self.elapsed.as_secs_f64(),
            self.ticks,
            self.skipped_ticks,
            self.late_ticks,
            t.frames,
            t.handovers,
            t.late_chunks,
            t.rejected_chunks,
            t.safe_stops,
            t.clamps
        )?;
        writeln!(
            f,
            "  link: {} in, {} out, {} bad frames; CAN: {} setpoint frames out ({} refused), \
             {} feedback frames in ({} lost){}",
            self.link.messages_in,
            self.link.messages_out,
            self.link.bad_frames,
            self.can_frames_sent,
            self.can_send_errors,
            self.feedback.frames,
            self.feedback.lost,
            if self.host_lost { "; host lost" } else { "" }
        )
    }
}

/// The controller's end of the bus, and the simulated nodes when they are in-process.
struct Can {
    bus: Box<dyn CanBus>,
    faulty: Option<Box<FaultyBus<Box<dyn CanBus>>>>,
    sim_motors: Option<MotorNodes<BusEndpoint, ACTION_DIMS>>,
    // Keeps the in-process medium alive.
    _medium: Option<InProcessBus>,
}

impl Can {
    fn open(config: &ControllerConfig) -> Result<Self, ControllerError> {
        let (bus, sim_motors, medium): (Box<dyn CanBus>, _, _) = match &config.bus {
            BusBackend::SocketCan(iface) => {
                let bus = SocketCanBus::open(iface).map_err(|source| ControllerError::Open {
                    iface: iface.clone(),
                    source,
                })?;
                (Box::new(bus), None, None)
            }
            BusBackend::InProcess(motors) => {
                let medium = InProcessBus::new(BusConfig::default());
                let nodes = MotorNodes::s1(medium.endpoint(), motors.clone())
                    .map_err(ControllerError::Motors)?;
                (Box::new(medium.endpoint()), Some(nodes), Some(medium))
            }
        };
        let (bus, faulty): (Box<dyn CanBus>, _) = match &config.faults {
            None => (bus, None),
            Some(plan) => {
                let f = FaultyBus::new(bus, plan.clone()).map_err(ControllerError::Faults)?;
                (Box::new(NullBus), Some(Box::new(f)))
            }
        };
        Ok(Self {
            bus,
            faulty,
            sim_motors,
            _medium: medium,
        })
    }

    fn link(&mut self) -> &mut dyn CanBus {
        match &mut self.faulty {
            Some(f) => f.as_mut(),
            None => self.bus.as_mut(),
        }
    }

    fn advance(&mut self, now: Micros) -> Result<(), ControllerError> {
        if let Some(nodes) = &mut self.sim_motors {
            nodes.advance_to(now).map_err(ControllerError::Bus)?;
        }
        if let Some(f) = &mut self.faulty {
            f.poll(now).map_err(ControllerError::Bus)?;
        }
        Ok(())
    }
}

/// Stands in for the plain bus while a fault layer owns it.
struct NullBus;

impl CanBus for NullBus {
    fn send(&mut self, _: Micros, _: &CanFrame) -> Result<(), BusError> {
        Ok(())
    }
    fn recv(&mut self, _: Micros) -> Result<Option<CanFrame>, BusError> {
        Ok(None)
    }
}

/// The latest measured pose of every dimension, from feedback frames.
struct Feedback {
    layout: CanLayout<ACTION_DIMS>,
    measured: [f32; ACTION_DIMS],
    seen: [bool; ACTION_DIMS],
    trackers: BTreeMap<u32, SequenceTracker>,
    counters: FeedbackCounters,
}

impl Feedback {
    fn new() -> Self {
        Self {
            layout: CanLayout::S1,
            measured: [0.0; ACTION_DIMS],
            seen: [false; ACTION_DIMS],
            trackers: BTreeMap::new(),
            counters: FeedbackCounters::default(),
        }
    }

    fn drain(&mut self, bus: &mut dyn CanBus, now: Micros) -> Result<(), ControllerError> {
        loop {
            match bus.recv(now) {
                Ok(Some(frame)) => self.on_frame(&frame),
                Ok(None) => return Ok(()),
                // A bus-off window loses frames; the sequence trackers count them.
                Err(BusError::BusOff) => return Ok(()),
                Err(e) => return Err(ControllerError::Bus(e)),
            }
        }
    }

    fn on_frame(&mut self, frame: &CanFrame) {
        let Ok(fb) = self.layout.decode_feedback(frame) else {
            self.counters.other += 1;
            return;
        };
        match self.trackers.entry(frame.id).or_default().observe(fb.seq) {
            protocol::can::SeqClass::Repeated => {
                self.counters.repeated += 1;
                return;
            }
            protocol::can::SeqClass::Gap(n) => self.counters.lost += u64::from(n),
            protocol::can::SeqClass::First | protocol::can::SeqClass::Next => {}
        }
        self.counters.frames += 1;
        fb.channels.copy_into(&mut self.measured);
        for d in fb.channels.dims() {
            if let Some(s) = self.seen.get_mut(d) {
                *s = true;
            }
        }
    }
}

fn connect(config: &ControllerConfig) -> Result<TcpStream, ControllerError> {
    let deadline = Instant::now() + config.connect_timeout;
    loop {
        match TcpStream::connect(&config.host) {
            Ok(s) => return Ok(s),
            Err(source) if Instant::now() >= deadline => {
                return Err(ControllerError::Connect {
                    host: config.host.clone(),
                    source,
                });
            }
            // The host may still be starting.
            Err(_) => std::thread::sleep(Duration::from_millis(50)),
        }
    }
}

type HostLink = Link<S1HostMessage, S1_HOST_FRAME_MAX>;

fn handshake(config: &ControllerConfig, link: &mut HostLink) -> Result<u16, ControllerError> {
    let hello: S1ControllerMessage = ControllerMessage::Hello(Hello {
        version: config.version,
        config: config.loop_config,
        limits: config.limits,
    });
    link.send(&hello).map_err(ControllerError::Link)?;
    match link.recv_timeout(config.handshake_timeout) {
        Ok(Some(HostMessage::HelloReply(reply))) => {
            check_reply(&reply).map_err(ControllerError::Handshake)
        }
        Ok(Some(_)) => Err(ControllerError::NoHandshake(
            "the host sent something before its HelloReply",
        )),
        Ok(None) => Err(ControllerError::NoHandshake("no HelloReply in time")),
        Err(LinkError::Closed) => Err(ControllerError::NoHandshake(
            "the host closed the connection without a HelloReply",
        )),
        Err(e) => Err(ControllerError::Link(e)),
    }
}

/// Microseconds from `origin` to now.
fn micros_since(origin: Instant) -> Micros {
    Micros::try_from(origin.elapsed().as_micros()).unwrap_or(Micros::MAX)
}

/// Runs the controller until `shutdown` is set, `config.duration` has passed, or the host
/// has gone and the executor holds still. Prints [`READY_LINE`] once it runs.
pub fn run(
    config: &ControllerConfig,
    shutdown: &AtomicBool,
) -> Result<ControllerReport, ControllerError> {
    let stream = connect(config)?;
    let mut link = HostLink::new(stream).map_err(|e| ControllerError::Link(e.into()))?;
    handshake(config, &mut link)?;

    let mut can = Can::open(config)?;
    let origin = Instant::now();
    let mut feedback = Feedback::new();
    // The executor starts where the robot is: wait for every node's position.
    let wait_until = origin + config.feedback_timeout;
    while !feedback.seen.iter().all(|&s| s) {
        let now = micros_since(origin);
        can.advance(now)?;
        feedback.drain(can.link(), now)?;
        if Instant::now() > wait_until {
            let missing = (0..ACTION_DIMS).filter(|&d| !feedback.seen[d]).collect();
            return Err(ControllerError::NoFeedback { missing });
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let initial = Action(feedback.measured);
    let (mode, servo_ratio) = match config.output {
        OutputStage::Frame(mode) => (mode, None),
        OutputStage::Servo { ratio, mode } => (mode, Some(ratio)),
    };
    let mut exec = StageExecutor::new(
        config.loop_config,
        &config.limits,
        &initial,
        mode,
        servo_ratio,
    )
    .map_err(ControllerError::Setup)?;
    {
        use std::io::Write;
        let mut out = std::io::stdout().lock();
        // A closed stdout must not stop the robot.
        let _ = writeln!(
            out,
            "{READY_LINE} host={} tick_rate_hz={} output={:?}",
            config.host,
            config.tick_rate_hz(),
            config.output
        );
        let _ = out.flush();
    }

    let rate = u64::from(config.tick_rate_hz().max(1));
    let ticks_per_frame = u64::from(config.output.ticks_per_frame());
    let deadline_of = |k: u64| -> Micros {
        Micros::try_from(u128::from(k) * 1_000_000 / u128::from(rate)).unwrap_or(Micros::MAX)
    };
    let layout = CanLayout::<ACTION_DIMS>::S1;
    let start = micros_since(origin);
    let mut k: u64 = 0;
    let mut report = ControllerReport {
        elapsed: Duration::ZERO,
        ticks: 0,
        skipped_ticks: 0,
        late_ticks: 0,
        executor: Counters::default(),
        telemetry: Telemetry::default(),
        link: LinkCounters::default(),
        refused: Vec::new(),
        feedback: FeedbackCounters::default(),
        can_frames_sent: 0,
        can_send_errors: 0,
        bus_faults: None,
        host_lost: false,
    };
    let mut prev_measured = feedback.measured;
    let mut velocity = [0.0f32; 9];
    let mut tx_seq: u8 = 0;
    let mut frames_in_episode: u32 = 0;
    let mut was_running = false;
    let mut last_issued = initial;
    let mut still_frames = 0u32;
    let mut pending_events: Vec<Event<ACTION_DIMS, 64, 6>> = Vec::new();
    let mut frames_buf: Vec<CanFrame> = Vec::new();

    loop {
        // 1. The deadline of tick k (executor time counts from `start`).
        let deadline = start + deadline_of(k);
        let now = micros_since(origin);
        if now < deadline {
            std::thread::sleep(Duration::from_micros(deadline - now));
        } else if now - deadline > MAX_TICKS_BEHIND * deadline_of(1).max(1) {
            let behind = (now - start) * rate / 1_000_000;
            report.skipped_ticks += behind.saturating_sub(k);
            k = behind;
        }
        let exec_now = ExecInstant::from_micros(deadline_of(k));
        let now = micros_since(origin);
        if shutdown.load(Ordering::Relaxed)
            || config
                .duration
                .is_some_and(|d| Duration::from_micros(now) >= d)
        {
            break;
        }

        // 2. Host messages.
        if !report.host_lost {
            loop {
                match link.try_recv() {
                    Ok(Some(msg)) => {
                        let frames = exec.frames_mut();
                        let outcome = match msg {
                            HostMessage::EpisodeStart(s) => {
                                frames_in_episode = 0;
                                frames.start_episode(&s)
                            }
                            HostMessage::Chunk(c) => frames.on_chunk(&c),
                            HostMessage::EpisodeEnd(e) => frames.end_episode(&e),
                            // A second reply is harmless; the handshake is over.
                            HostMessage::HelloReply(_) => Ok(()),
                        };
                        if let Err(reason) = outcome {
                            report.refused.push(reason);
                        }
                    }
                    Ok(None) => break,
                    Err(_) => {
                        report.host_lost = true;
                        break;
                    }
                }
            }
        }

        // 3. Motor feedback.
        can.advance(now)?;
        feedback.drain(can.link(), now)?;
        let frame_boundary = k.is_multiple_of(ticks_per_frame);
        if frame_boundary {
            let fps = f32::from(config.loop_config.frame_rate_hz);
            for (e, chunk) in Effector::ALL.iter().zip(velocity.chunks_exact_mut(3)) {
                for (i, v) in chunk.iter_mut().enumerate() {
                    let d = e.base() + i;
                    *v = (feedback.measured[d] - prev_measured[d]) * fps;
                }
            }
            prev_measured = feedback.measured;
        }
        let state = proprio_state(&feedback.measured, &velocity);

        // 4. The executor.
        pending_events.clear();
        frames_buf.clear();
        let issued = match &mut exec {
            StageExecutor::Frame { exec, mode } => {
                let out = exec.tick(exec_now, &state);
                pending_events.extend_from_slice(out.events);
                if let Some(issued) = out.issued {
                    // Executor output is finite by construction.
                    let _ = layout.pack_setpoints_with(tx_seq, &issued.action.0, *mode, |f| {
                        frames_buf.push(f)
                    });
                    tx_seq = tx_seq.wrapping_add(1);
                }
                out.issued
            }
            StageExecutor::Servo(exec) => {
                let out = exec.tick(exec_now, &state);
                pending_events.extend_from_slice(out.events);
                frames_buf.extend_from_slice(out.can_frames);
                out.frame
            }
        };
        for f in &frames_buf {
            match can.link().send(now, f) {
                Ok(()) => report.can_frames_sent += 1,
                Err(_) => report.can_send_errors += 1,
            }
        }
        if !report.host_lost {
            for event in &pending_events {
                let msg: S1ControllerMessage = (*event).into();
                if link.send(&msg).is_err() {
                    report.host_lost = true;
                    break;
                }
            }
        }

        // 5. Telemetry, and the end of a run without a host.
        let running = exec.frames().phase() == Phase::Running;
        if let Some(issued) = issued {
            if running {
                frames_in_episode += 1;
            }
            let periodic = running
                && config.telemetry_every > 0
                && frames_in_episode.is_multiple_of(config.telemetry_every);
            if (periodic || (was_running && !running)) && !report.host_lost {
                let msg: S1ControllerMessage =
                    ControllerMessage::Telemetry(exec.frames().telemetry());
                if link.send(&msg).is_err() {
                    report.host_lost = true;
                }
            }
            still_frames = if issued.action == last_issued {
                still_frames + 1
            } else {
                0
            };
            last_issued = issued.action;
        }
        was_running = running;
        report.ticks += 1;
        k += 1;
        if micros_since(origin) > start + deadline_of(k) {
            report.late_ticks += 1;
        }
        if report.host_lost && !running && still_frames >= 2 {
            break;
        }
    }

    report.elapsed = origin.elapsed();
    report.executor = *exec.frames().counters();
    report.telemetry = exec.frames().telemetry();
    report.link = link.counters().clone();
    report.feedback = feedback.counters;
    report.bus_faults = can.faulty.as_ref().map(|f| f.stats());
    Ok(report)
}
