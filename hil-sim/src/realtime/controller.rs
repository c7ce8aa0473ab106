//! The controller process (`hil-controller`): the `firmware-core` executor in real time,
//! between the host (TCP) and the motor nodes (CAN).
//!
//! [`run`] waits until every motor node has reported its position, builds the controller's
//! side (feedback reader, velocity estimate, executor, CAN output: the same pipeline as the
//! in-process loop's, in `controller_side`) at that measured pose, locks its memory, then
//! connects to the host and handshakes (after the set-up, so the host, which counts a
//! silent controller as lost, is not kept waiting on it), takes its real-time priority and
//! runs a deadline loop, one tick at a time:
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
//! Each tick's lateness (from its deadline to the moment the loop woke for it) goes into a
//! fixed-size histogram ([`crate::lateness`]); its summary (p50, p99, p99.9, max, missed
//! deadlines: ticks that started at or after the next tick's deadline) goes to the host as
//! `Lateness` when an episode stops and at exit, and is printed at exit. With
//! [`ControllerConfig::realtime`] the process locks its memory and asks for `SCHED_FIFO`
//! first ([`super::rt`]); the ready line says what it got.
//!
//! If the host goes away the executor carries on with what it has (its tail, then a safe
//! stop), and the run ends once it holds still; an episode that has no chunk left to run
//! (holding for its first one), or that still runs [`HOST_LOST_FRAMES`] frames after the
//! host went, is ended by the controller itself (braking to a hold). A host link whose frames keep failing
//! authentication is dropped the same way ([`host_core::session::MAX_AUTH_FAILURES`]).
//!
//! **Bus faults.** While an episode runs, the loop watches the bus for what makes the
//! measured state or the motors' setpoints untrustworthy ([`BusFaultCounts`]): frames on
//! the setpoint ids from another sender, the bus off (a bus-off error frame, a refused
//! read or write), or no feedback for [`ControllerConfig::feedback_silence`]. On the first
//! one it ends the episode itself, braking to a hold inside the limits (the executor's end
//! of episode), and tells the host `Fault{BusFault}` and `EpisodeEnd{Aborted}`. The next
//! episode starts as usual once the host asks for it.

use crate::bus::{
    BusConfig, BusEndpoint, BusError, CanBus, FaultPlan, FaultPlanError, FaultStats, FaultyBus,
    InProcessBus, Micros, SocketCanBus,
};
use crate::controller_side::{ControllerSide, FeedbackReader, tick_start};
use crate::lateness::{LatenessHistogram, LatenessLine};
use crate::layout::{ACTION_DIMS, Action, FRAME_RATE_HZ};
use crate::motors::{MotorConfig, MotorError, MotorNodes, S1_SERVO_RATIO};
use crate::sim_loop::s1_limits;
use crate::stage::S1Event;
use core::fmt;
use firmware_core::{Counters, Instant as ExecInstant, Issued, Phase, Source};
use firmware_core::{RejectReason, SetupError};
use host_core::session::key::{KeyError, check_unauthenticated, random_nonce};
use host_core::session::link::{Link, LinkCounters, LinkError};
use protocol::auth::{hello_tag, verify_hello_tag};
use protocol::can::{CanFrame, CanMode};
use protocol::framing::S1_HOST_FRAME_MAX;
use protocol::{
    ControllerMessage, EpisodeEnd, Fault, FaultKind, HandshakeError, Hello, HelloReply,
    HostMessage, Key, Lateness, Limits, LoopConfig, Outcome, PROTOCOL_VERSION, Role,
    S1ControllerMessage, S1HostMessage, SessionKeys, Telemetry, check_reply,
};
use std::net::TcpStream;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

pub use crate::controller_side::FeedbackCounters;

/// The line [`run`] prints on stdout once the handshake is done and the executor runs.
pub const READY_LINE: &str = "hil-controller: ready";

/// A loop this many ticks late skips ahead instead of issuing a burst of stale ticks.
const MAX_TICKS_BEHIND: u64 = 5;

/// The default [`ControllerConfig::feedback_silence`]: 300 feedback periods at 600 Hz,
/// five times the motor nodes' own setpoint timeout. Real feedback never pauses that long;
/// the margin is for machines whose scheduler stalls a process for a long time (an
/// emulated VM on a loaded host has stalled the loop for well over 100 ms).
pub const DEFAULT_FEEDBACK_SILENCE: Duration = Duration::from_millis(500);

/// Frames an episode may go on after the host went before the controller ends it: twice
/// the chunk horizon, longer than any tail lasts.
pub const HOST_LOST_FRAMES: u32 = 2 * protocol::s1::HORIZON as u32;

/// Episodes the controller ended for a bus fault, by cause (the first cause seen in an
/// episode counts).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct BusFaultCounts {
    /// Frames on the setpoint ids from another node.
    pub foreign_setpoints: u64,
    /// The bus was off: a bus-off error frame, or a read or write refused.
    pub bus_off: u64,
    /// No feedback for [`ControllerConfig::feedback_silence`].
    pub feedback_silent: u64,
}

impl BusFaultCounts {
    /// Episodes ended for any bus fault.
    pub fn total(&self) -> u64 {
        self.foreign_setpoints
            .saturating_add(self.bus_off)
            .saturating_add(self.feedback_silent)
    }
}

/// Why the loop ends an episode for the bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum BusFaultCause {
    ForeignSetpoints,
    BusOff,
    FeedbackSilent,
}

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

    /// The CAN mode of the setpoints.
    pub fn can_mode(self) -> CanMode {
        match self {
            Self::Frame(mode) | Self::Servo { mode, .. } => mode,
        }
    }

    /// Servo ticks per frame, `None` for the frame-rate executor.
    fn servo_ratio(self) -> Option<u16> {
        match self {
            Self::Frame(_) => None,
            Self::Servo { ratio, .. } => Some(ratio),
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
    /// The link key ([`Key::PUBLIC`]: unauthenticated, loopback only).
    pub key: Key,
    /// How long to keep trying to connect.
    pub connect_timeout: Duration,
    /// How long to wait for the host's handshake replies (`HelloReply`, then its `Auth`):
    /// long enough for a loaded or emulated machine, as the host's own deadline.
    pub handshake_timeout: Duration,
    /// How long to wait for every node's first feedback.
    pub feedback_timeout: Duration,
    /// Stop after this long; `None`: until shut down or the host leaves.
    pub duration: Option<Duration>,
    /// Frames between two `Telemetry` messages while an episode runs.
    pub telemetry_every: u32,
    /// Lock the process's memory and ask for `SCHED_FIFO` before the loop starts
    /// (`hil-controller` does; tests running the loop in their own process do not).
    pub realtime: bool,
    /// An episode with no feedback frame for this long is ended as a bus fault.
    pub feedback_silence: Duration,
}

impl ControllerConfig {
    /// The S1 controller on `iface` for the host at `host`: servo executor at 600 Hz on
    /// CAN FD, the S1 simulation's limits.
    pub fn s1(host: &str, iface: &str) -> Self {
        Self {
            host: host.to_owned(),
            bus: BusBackend::SocketCan(iface.to_owned()),
            output: OutputStage::Servo {
                ratio: S1_SERVO_RATIO,
                mode: CanMode::Fd,
            },
            loop_config: LoopConfig::S1,
            limits: s1_limits(),
            version: PROTOCOL_VERSION,
            faults: None,
            key: Key::PUBLIC,
            connect_timeout: Duration::from_secs(10),
            handshake_timeout: Duration::from_secs(10),
            feedback_timeout: Duration::from_secs(10),
            duration: None,
            telemetry_every: FRAME_RATE_HZ,
            realtime: false,
            feedback_silence: DEFAULT_FEEDBACK_SILENCE,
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
    /// No random nonce, or no key for a host that is not on loopback.
    Key(KeyError),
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
            Self::Key(e) => write!(f, "{e}"),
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
    /// The host link was dropped because its frames kept failing authentication.
    pub host_forged: bool,
    /// Episodes ended for a bus fault, by cause.
    pub bus_fault_stops: BusFaultCounts,
    /// Episodes the controller ended because the host was gone and nothing was left to
    /// run (holding for a first chunk, or [`HOST_LOST_FRAMES`] after the host went).
    pub host_lost_stops: u64,
    /// Tick lateness against the deadlines over the whole run.
    pub lateness: Lateness,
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
            "  link: {} in, {} out, {} bad frames, {} refused by authentication; CAN: {} \
             setpoint frames out ({} refused), {} feedback frames in ({} lost){}{}",
            self.link.messages_in,
            self.link.messages_out,
            self.link.bad_frames,
            self.link.auth_rejected,
            self.can_frames_sent,
            self.can_send_errors,
            self.feedback.frames,
            self.feedback.lost,
            if self.host_lost { "; host lost" } else { "" },
            if self.host_forged {
                " (dropped: forged frames)"
            } else {
                ""
            }
        )?;
        let b = &self.bus_fault_stops;
        writeln!(
            f,
            "  bus faults: {} episodes stopped ({} foreign setpoints, {} bus off, {} feedback \
             silent); {} foreign setpoint frames, {} bus-off reads seen; {} episodes stopped \
             without a host",
            b.total(),
            b.foreign_setpoints,
            b.bus_off,
            b.feedback_silent,
            self.feedback.foreign_setpoints,
            self.feedback.bus_off,
            self.host_lost_stops
        )?;
        writeln!(f, "  {}", LatenessLine(&self.lateness))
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

/// Connects to the host and handshakes: the link, once the host accepted and proved the
/// key. Without a key ([`Key::PUBLIC`]) only a loopback host is allowed.
fn connect_to_host(config: &ControllerConfig) -> Result<HostLink, ControllerError> {
    check_unauthenticated("controller", &config.host, &config.key).map_err(ControllerError::Key)?;
    let stream = connect(config)?;
    let mut link = HostLink::new(stream).map_err(|e| ControllerError::Link(e.into()))?;
    handshake(config, &mut link)?;
    Ok(link)
}

/// The next host message of the handshake, or why there is none.
fn handshake_message(
    link: &mut HostLink,
    timeout: Duration,
    what: &'static str,
) -> Result<S1HostMessage, ControllerError> {
    match link.recv_timeout(timeout) {
        Ok(Some(msg)) => Ok(msg),
        Ok(None) => Err(ControllerError::NoHandshake(what)),
        Err(LinkError::Closed) => Err(ControllerError::NoHandshake(
            "the host closed the connection during the handshake",
        )),
        Err(e) => Err(ControllerError::Link(e)),
    }
}

/// `Hello` with a fresh nonce; the host's `HelloReply` with its nonce; our `Auth` tag; the
/// host's `Auth` tag, checked: a host without the key is refused
/// ([`HandshakeError::Unauthenticated`]). Then the link is sealed both ways.
fn handshake(config: &ControllerConfig, link: &mut HostLink) -> Result<u16, ControllerError> {
    let deadline = Instant::now() + config.handshake_timeout;
    let left = || deadline.saturating_duration_since(Instant::now());
    let hello = Hello {
        version: config.version,
        config: config.loop_config,
        limits: config.limits,
        nonce: random_nonce().map_err(ControllerError::Key)?,
    };
    let msg: S1ControllerMessage = ControllerMessage::Hello(hello);
    link.send(&msg).map_err(ControllerError::Link)?;
    let (version, host_nonce) = match handshake_message(link, left(), "no HelloReply in time")? {
        HostMessage::HelloReply(reply) => {
            check_reply(&reply).map_err(ControllerError::Handshake)?
        }
        _ => {
            return Err(ControllerError::NoHandshake(
                "the host sent something before its HelloReply",
            ));
        }
    };
    let tag = hello_tag(&config.key, Role::Controller, &hello, &host_nonce);
    let msg: S1ControllerMessage = ControllerMessage::Auth(tag);
    link.send(&msg).map_err(ControllerError::Link)?;
    match handshake_message(link, left(), "no Auth from the host in time")? {
        HostMessage::Auth(tag)
            if verify_hello_tag(&config.key, Role::Host, &hello, &host_nonce, &tag) => {}
        HostMessage::HelloReply(HelloReply::Rejected(e)) => {
            return Err(ControllerError::Handshake(e));
        }
        _ => {
            return Err(ControllerError::Handshake(HandshakeError::Unauthenticated));
        }
    }
    link.authenticate(SessionKeys::new(
        &config.key,
        Role::Controller,
        &hello.nonce,
        &host_nonce,
    ));
    Ok(version)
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
    let mut can = Can::open(config)?;
    let origin = Instant::now();
    // The executor starts where the robot is.
    let feedback = wait_for_feedback(config, &mut can, origin)?;
    let initial = protocol::Action(*feedback.measured());
    let side = ControllerSide::new(
        feedback,
        config.loop_config,
        &config.limits,
        config.output.can_mode(),
        config.output.servo_ratio(),
    )
    .map_err(ControllerError::Setup)?;
    let memory = config.realtime.then(super::rt::lock_memory);
    // The host after the set-up: once the handshake is done the host counts this side's
    // silence, and the motors' first feedback and the memory lock can take seconds on a
    // loaded machine. Before `SCHED_FIFO`: the handshake's waits need no real-time
    // priority, and at one they would take the CPU from other work on a small machine.
    let link = connect_to_host(config)?;
    let realtime = memory.map(|(memory, memlock_limit)| super::rt::RealtimeSetup {
        fifo: super::rt::fifo(),
        memory,
        memlock_limit,
    });
    print_ready(config, realtime.as_ref());

    let mut lp = DeadlineLoop::new(config, link, can, side, initial, origin);
    while lp.tick(shutdown)? {}
    Ok(lp.finish())
}

/// Waits until every motor node has reported its position (the reader then holds the
/// measured pose), or `config.feedback_timeout` has passed.
fn wait_for_feedback(
    config: &ControllerConfig,
    can: &mut Can,
    origin: Instant,
) -> Result<FeedbackReader, ControllerError> {
    let mut feedback = FeedbackReader::new([0.0; ACTION_DIMS]);
    let wait_until = origin + config.feedback_timeout;
    while !feedback.all_seen() {
        let now = micros_since(origin);
        can.advance(now)?;
        feedback
            .drain(can.link(), now)
            .map_err(ControllerError::Bus)?;
        if Instant::now() > wait_until {
            let missing = feedback.missing().collect();
            return Err(ControllerError::NoFeedback { missing });
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    Ok(feedback)
}

/// Prints [`READY_LINE`], what runs and what the real-time setup got.
fn print_ready(config: &ControllerConfig, realtime: Option<&super::rt::RealtimeSetup>) {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    // A closed stdout must not stop the robot.
    let _ = writeln!(
        out,
        "{READY_LINE} host={} tick_rate_hz={} output={:?} {}",
        config.host,
        config.tick_rate_hz(),
        config.output,
        match realtime {
            Some(rt) => rt.to_string(),
            None => "realtime: not requested".to_owned(),
        }
    );
    let _ = out.flush();
}

/// The deadline loop of [`run`]: the controller's side, its links and the loop's own state.
struct DeadlineLoop<'a> {
    config: &'a ControllerConfig,
    link: HostLink,
    can: Can,
    side: ControllerSide,
    /// The monotonic clock's origin (bus time counts from it).
    origin: Instant,
    /// Bus time of tick 0 (executor time counts from it).
    start: Micros,
    /// Ticks per second.
    rate: u64,
    ticks_per_frame: u64,
    /// The next tick.
    k: u64,
    report: ControllerReport,
    frames_in_episode: u32,
    was_running: bool,
    last_issued: Action,
    /// Frames in a row that issued the same action.
    still_frames: u32,
    events: Vec<S1Event>,
    /// Each tick's lateness against its deadline.
    lateness: LatenessHistogram,
    /// The bus counters at the last tick, for the bus-fault checks.
    watch: BusWatch,
    /// Episode frames issued since the host went.
    frames_without_host: u32,
}

/// What the bus-fault checks compare with: the counters at the previous tick.
struct BusWatch {
    feedback_frames: u64,
    foreign_setpoints: u64,
    bus_off: u64,
    tx_refused: u64,
    /// Bus time of the last tick that read a feedback frame.
    last_feedback_at: Micros,
}

impl<'a> DeadlineLoop<'a> {
    fn new(
        config: &'a ControllerConfig,
        link: HostLink,
        can: Can,
        side: ControllerSide,
        initial: Action,
        origin: Instant,
    ) -> Self {
        Self {
            config,
            link,
            can,
            side,
            origin,
            start: micros_since(origin),
            rate: u64::from(config.tick_rate_hz().max(1)),
            ticks_per_frame: u64::from(config.output.ticks_per_frame()),
            k: 0,
            report: ControllerReport {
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
                host_forged: false,
                bus_fault_stops: BusFaultCounts::default(),
                host_lost_stops: 0,
                lateness: Lateness::default(),
            },
            watch: BusWatch {
                feedback_frames: 0,
                foreign_setpoints: 0,
                bus_off: 0,
                tx_refused: 0,
                last_feedback_at: micros_since(origin),
            },
            frames_without_host: 0,
            frames_in_episode: 0,
            was_running: false,
            last_issued: initial,
            still_frames: 0,
            events: Vec::new(),
            lateness: LatenessHistogram::new(tick_start(
                1,
                u64::from(config.tick_rate_hz().max(1)),
            )),
        }
    }

    /// Executor time of tick `k`, µs from `start`.
    fn deadline_of(&self, k: u64) -> Micros {
        tick_start(k, self.rate)
    }

    /// One tick of the loop; `false` once the run is over.
    fn tick(&mut self, shutdown: &AtomicBool) -> Result<bool, ControllerError> {
        // 1. The deadline of tick k.
        let exec_now = self.wait_for_deadline();
        let now = micros_since(self.origin);
        if shutdown.load(Ordering::Relaxed)
            || self
                .config
                .duration
                .is_some_and(|d| Duration::from_micros(now) >= d)
        {
            return Ok(false);
        }
        // 2. Host messages. Bus frames read this tick arrived before an episode that
        // starts in it, so they are not charged to that episode (`check_bus`).
        let running_before = self.side.frames().phase() == Phase::Running;
        self.read_host();
        // 3. Motor feedback: the measured state.
        self.can.advance(now)?;
        self.side
            .read_feedback(self.can.link(), now)
            .map_err(ControllerError::Bus)?;
        if self.k.is_multiple_of(self.ticks_per_frame) {
            self.side
                .sample_velocity(f32::from(self.config.loop_config.frame_rate_hz));
        }
        let state = self.side.proprio_state();
        // 4. The executor: setpoints to the bus, events to the host.
        let issued = self
            .side
            .tick(self.can.link(), now, exec_now, &state, &mut self.events)
            .issued;
        self.send_events();
        self.check_bus(now, running_before);
        // 5. Telemetry, and the end of a run without a host.
        Ok(self.end_tick(issued))
    }

    /// Sleeps until tick `k`'s deadline and records how late it woke; a loop too far
    /// behind skips ahead instead. The executor time of the tick.
    fn wait_for_deadline(&mut self) -> ExecInstant {
        let deadline = self.start + self.deadline_of(self.k);
        let mut now = micros_since(self.origin);
        if now < deadline {
            std::thread::sleep(Duration::from_micros(deadline - now));
            now = micros_since(self.origin);
        }
        let next = self.start + self.deadline_of(self.k + 1);
        self.lateness
            .record_tick(now.saturating_sub(deadline), now >= next);
        if now > deadline && now - deadline > MAX_TICKS_BEHIND * self.deadline_of(1).max(1) {
            let behind = (now - self.start) * self.rate / 1_000_000;
            self.report.skipped_ticks += behind.saturating_sub(self.k);
            self.lateness.skip(behind.saturating_sub(self.k));
            self.k = behind;
        }
        ExecInstant::from_micros(self.deadline_of(self.k))
    }

    /// Every host message that arrived, until there is none or the host has gone.
    fn read_host(&mut self) {
        if self.report.host_lost {
            return;
        }
        loop {
            match self.link.try_recv() {
                Ok(Some(msg)) => self.on_host_message(msg),
                Ok(None) => break,
                Err(e) => {
                    self.report.host_lost = true;
                    self.report.host_forged = matches!(e, LinkError::Forged { .. });
                    break;
                }
            }
        }
    }

    /// Hands a host message to the executor; keeps the reason of a refusal.
    fn on_host_message(&mut self, msg: S1HostMessage) {
        let frames = self.side.frames_mut();
        let outcome = match msg {
            HostMessage::EpisodeStart(s) => {
                self.frames_in_episode = 0;
                frames.start_episode(&s)
            }
            HostMessage::Chunk(c) => frames.on_chunk(&c),
            HostMessage::EpisodeEnd(e) => frames.end_episode(&e),
            // A second reply or proof is harmless; the handshake is over.
            HostMessage::HelloReply(_) | HostMessage::Auth(_) => Ok(()),
        };
        if let Err(reason) = outcome {
            self.report.refused.push(reason);
        }
    }

    /// Compares the bus counters with the previous tick's; a bus fault during an episode
    /// that was already running when the tick began ends it ([`Self::stop_for_bus`]).
    fn check_bus(&mut self, now: Micros, running_before: bool) {
        let feedback = self.side.feedback_counters();
        let tx_refused = self.side.tx_refused();
        let w = &mut self.watch;
        if feedback.frames != w.feedback_frames {
            w.last_feedback_at = now;
        }
        let cause = if feedback.foreign_setpoints != w.foreign_setpoints {
            Some(BusFaultCause::ForeignSetpoints)
        } else if feedback.bus_off != w.bus_off || tx_refused != w.tx_refused {
            Some(BusFaultCause::BusOff)
        } else if Duration::from_micros(now.saturating_sub(w.last_feedback_at))
            > self.config.feedback_silence
        {
            Some(BusFaultCause::FeedbackSilent)
        } else {
            None
        };
        w.feedback_frames = feedback.frames;
        w.foreign_setpoints = feedback.foreign_setpoints;
        w.bus_off = feedback.bus_off;
        w.tx_refused = tx_refused;
        if let Some(cause) = cause
            && running_before
            && self.side.frames().phase() == Phase::Running
        {
            self.stop_for_bus(cause);
        }
    }

    /// Ends the running episode for a bus fault: the executor brakes to a hold inside the
    /// limits; the host hears `Fault{BusFault}` and `EpisodeEnd{Aborted}`.
    fn stop_for_bus(&mut self, cause: BusFaultCause) {
        let frames = self.side.frames_mut();
        let episode = frames.episode();
        let frame = frames.next_episode_frame();
        let end = EpisodeEnd {
            episode,
            frame,
            outcome: Outcome::Aborted,
        };
        if frames.end_episode(&end).is_err() {
            return;
        }
        let counts = &mut self.report.bus_fault_stops;
        let count = match cause {
            BusFaultCause::ForeignSetpoints => &mut counts.foreign_setpoints,
            BusFaultCause::BusOff => &mut counts.bus_off,
            BusFaultCause::FeedbackSilent => &mut counts.feedback_silent,
        };
        *count = count.saturating_add(1);
        if self.report.host_lost {
            return;
        }
        let fault: S1ControllerMessage = ControllerMessage::Fault(Fault {
            episode,
            frame,
            kind: FaultKind::BusFault,
        });
        let end: S1ControllerMessage = ControllerMessage::EpisodeEnd(end);
        if self.link.send(&fault).is_err() || self.link.send(&end).is_err() {
            self.report.host_lost = true;
        }
    }

    /// Ends the running episode, the host being gone: the executor brakes to a hold.
    fn stop_without_host(&mut self) {
        let frames = self.side.frames_mut();
        let end = EpisodeEnd {
            episode: frames.episode(),
            frame: frames.next_episode_frame(),
            outcome: Outcome::Aborted,
        };
        if frames.end_episode(&end).is_ok() {
            self.report.host_lost_stops = self.report.host_lost_stops.saturating_add(1);
        }
    }

    /// Sends the tick's executor events to the host, while it is there.
    fn send_events(&mut self) {
        if self.report.host_lost {
            return;
        }
        for event in &self.events {
            let msg: S1ControllerMessage = (*event).into();
            if self.link.send(&msg).is_err() {
                self.report.host_lost = true;
                break;
            }
        }
    }

    /// Telemetry on the frames issued, the loop's counters; whether the run goes on (it
    /// ends once the host has gone and the executor holds still).
    fn end_tick(&mut self, issued: Option<Issued<ACTION_DIMS>>) -> bool {
        let running = self.side.frames().phase() == Phase::Running;
        if self.was_running && !running {
            // The episode stopped, on whatever tick (at the servo rate mostly one that
            // issues no frame). Lateness first: the host takes the telemetry as the
            // episode's last word.
            self.send_lateness();
            self.send_telemetry();
        }
        if let Some(issued) = issued {
            self.on_issued(&issued, running);
        }
        self.was_running = running;
        self.report.ticks += 1;
        self.k += 1;
        if micros_since(self.origin) > self.start + self.deadline_of(self.k) {
            self.report.late_ticks += 1;
        }
        !(self.report.host_lost && !running && self.still_frames >= 2)
    }

    /// A frame issued: periodic telemetry while an episode runs, and whether the robot
    /// holds still.
    fn on_issued(&mut self, issued: &Issued<ACTION_DIMS>, running: bool) {
        if running {
            self.frames_in_episode += 1;
            if self.report.host_lost {
                self.frames_without_host = self.frames_without_host.saturating_add(1);
                let holding = self.side.frames().source() == Source::Hold;
                if holding || self.frames_without_host > HOST_LOST_FRAMES {
                    self.stop_without_host();
                }
            }
        }
        let periodic = running
            && self.config.telemetry_every > 0
            && self
                .frames_in_episode
                .is_multiple_of(self.config.telemetry_every);
        if periodic {
            self.send_telemetry();
        }
        self.still_frames = if issued.action == self.last_issued {
            self.still_frames + 1
        } else {
            0
        };
        self.last_issued = issued.action;
    }

    /// Sends the executor's telemetry to the host, while it is there.
    fn send_telemetry(&mut self) {
        if self.report.host_lost {
            return;
        }
        let msg: S1ControllerMessage = ControllerMessage::Telemetry(self.side.frames().telemetry());
        if self.link.send(&msg).is_err() {
            self.report.host_lost = true;
        }
    }

    /// Sends the lateness summary so far to the host, while it is there.
    fn send_lateness(&mut self) {
        if self.report.host_lost {
            return;
        }
        let summary = self.lateness.summary(self.config.tick_rate_hz());
        let msg: S1ControllerMessage = ControllerMessage::Lateness(summary);
        if self.link.send(&msg).is_err() {
            self.report.host_lost = true;
        }
    }

    /// The report of the run; the lateness summary goes to the host a last time.
    fn finish(mut self) -> ControllerReport {
        self.send_lateness();
        let mut report = self.report;
        report.lateness = self.lateness.summary(self.config.tick_rate_hz());
        report.elapsed = self.origin.elapsed();
        report.executor = *self.side.frames().counters();
        report.telemetry = self.side.frames().telemetry();
        report.link = self.link.counters().clone();
        report.feedback = self.side.feedback_counters();
        report.can_send_errors = self.side.tx_refused();
        report.can_frames_sent = self.side.tx_counters().frames - report.can_send_errors;
        report.bus_faults = self.can.faulty.as_ref().map(|f| f.stats());
        report
    }
}
