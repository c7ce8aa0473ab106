//! The simulator's loop on the real stack: one episode in simulated time, in one process.
//!
//! Unlike [`crate::reference_loop`], nothing here is idealised. Per control frame:
//!
//! 1. **Host.** Chunks whose answer time (request time + inference latency) has come are
//!    offered to the `firmware-core` executor; it accepts the one it asked for and refuses
//!    anything stale (a chunk past its handover frame) with a typed reason.
//! 2. **Controller.** It reads the motor feedback the bus delivered, builds the state (measured
//!    poses and velocities from the feedback, the scene, progress flags and task id from the
//!    task's cameras), and ticks the executor, which hands over, falls back onto a tail or
//!    safe-stops exactly as on the robot. Its events become the record: each `ChunkRequest` goes
//!    through the seam's decision pipeline ([`host_core::decide`]: the simulated base
//!    policy, then the [`Actor`] and the [`Operator`]), each
//!    `ExecReport` is kept as what was really issued, `Fault` / `EpisodeEnd` abort the episode.
//!    Feedback reader, velocity estimate, measured state, output stage and CAN output are
//!    the real-time controller's own ([`crate::realtime::controller`]), shared code.
//! 3. **Bus.** The issued setpoints are packed with the protocol's CAN layout and sent on an
//!    [`InProcessBus`], optionally through a [`FaultyBus`] on the controller's side.
//! 4. **Motor nodes.** The simulated drives ([`MotorNodes`]) decode the setpoints, move at
//!    their servo rate and answer with feedback frames: the only way the controller learns
//!    where the robot is.
//! 5. **Plant.** The task's plant is stepped with the drives' true positions at the end of
//!    the frame (the world follows the joints, not the commands; the controller only sees
//!    them through quantised, possibly faulty, feedback).
//!
//! **Output stages** ([`OutputStage`]). By default the frame-rate executor drives the bus:
//! each 30 Hz frame is one tick of classic CAN setpoints. [`OutputStage::Servo`] runs the
//! servo executor instead: frames interpolated to `ratio · 30` Hz, limited again and packed
//! as CAN FD. Either way the `ExecReport`s carry the frame-rate setpoints.
//!
//! **Synchronous mode** runs on the same executor by holding its schedule: the executor's
//! clock stops right after the controller tick that sent a request, the controller keeps
//! sending the last setpoint (fresh CAN ticks, so the drives hold instead of timing out) for
//! the inference latency rounded up to whole frames, and the schedule then restarts where
//! it stopped. The chunk arrives during the hold, before its handover in executor time, so
//! nothing is ever late; what the robot loses is the motion during the holds. (In the
//! reference loop the hold comes just before the request's first committed frame, here
//! just after it: the executor issues that frame in the same tick as the request.) The
//! executor's limits hold on its own stream; the stop and restart around a hold are the
//! synchronous baseline's defect and are not smoothed.
//!
//! **Ends.** An episode ends when the task is decided, after the task's episode length in
//! action frames, or when the executor safe-stops (its previous chunk's tail ran out); then
//! the controller goes on issuing the braking frames until the executor holds still (at most
//! [`SETTLE_FRAMES`]) and the outcome is `Aborted`. A host that never answers the first
//! request leaves the executor on its hold, which never runs out: that episode times out
//! without a safe stop.
//!
//! Everything is simulated time and seeded randomness, so a seed reproduces an episode,
//! bus traffic included, bit for bit.

use crate::base_policy::{LatencyModel, SimBasePolicy, VlaFaults, budget_span};
use crate::bus::{
    BusConfig, BusEndpoint, BusError, CanBus, FaultPlan, FaultPlanError, FaultStats, FaultyBus,
    InProcessBus, Micros,
};
use crate::clock::{FrameClock, SimDuration};
use crate::controller_side::{ControllerSide, FeedbackReader, tick_start};
use crate::episode::{DecisionRecord, EpisodeRecord, Evaluation, ExecutionMode, FrameRecord};
use crate::layout::{
    ACTION_DIMS, Action, BUDGET, EFFECTOR_DIMS, Effector, HEAD_PAN, HORIZON, LEFT_GRIPPER,
    POSITION_DIMS, State,
};
use crate::metrics::smoothness;
use crate::motors::{BankCounters, ChannelDynamics, MotorConfig, MotorError, MotorNodes};
use crate::motors::{NodeCounters, S1_SERVO_RATE_HZ, s1_channels};
use crate::rng::{SimRng, Stream};
use crate::stage::S1Event;
use crate::tasks::{Plant, Task, TaskConfig, TaskKind};
use core::fmt;
use firmware_core::{Counters, Event, Instant, Issued, RejectReason, S1Executor, SetupError};
use firmware_core::{Phase, Source};
use host_core::{
    Actor, BasePolicy, EpisodeInfo, EpisodePhase, NoOperator, Operator, ZeroActor, decide,
};
use protocol::can::{CanFrame, CanMode};
use protocol::{
    EpisodeEnd, EpisodeStart, Fault, Limits, LoopConfig, Outcome, S1Chunk, S1ChunkRequest,
    Telemetry,
};
use std::collections::VecDeque;

pub use crate::controller_side::FeedbackCounters;
pub use crate::stage::TxCounters;

/// Most frames the controller keeps issuing after a safe stop for the braking to finish.
pub const SETTLE_FRAMES: u32 = 2 * HORIZON as u32;

/// Bandwidth of every drive's position loop in the S1 simulation, Hz.
///
/// One value for every channel: the drive stage then delays arms, grippers and head alike,
/// which keeps their relative timing (the toss release is the gripper opening at a given
/// point of the arm's swing) as the tasks were calibrated. 12 Hz puts the frame-rate stack's
/// total delay (half a frame of sample-and-hold, a servo tick, the lag) near the reference
/// loop's one frame of interpolation.
pub const S1_DRIVE_BANDWIDTH_HZ: f64 = 12.0;

/// How the controller drives the bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutputStage {
    /// The frame-rate executor: each frame is one tick of setpoints in this CAN mode.
    Frame(CanMode),
    /// The servo executor: `ratio` interpolated servo ticks per frame, packed as CAN FD.
    Servo {
        /// Servo ticks per frame (20: 600 Hz, the S1 drives' rate).
        ratio: u16,
    },
}

impl OutputStage {
    /// Controller ticks per frame.
    pub fn ticks_per_frame(self) -> u32 {
        match self {
            Self::Frame(_) => 1,
            Self::Servo { ratio } => u32::from(ratio.max(1)),
        }
    }

    /// The CAN mode of the setpoints.
    pub fn can_mode(self) -> CanMode {
        match self {
            Self::Frame(mode) => mode,
            Self::Servo { .. } => CanMode::Fd,
        }
    }
}

/// The controller, bus and robot side of a [`SimLoop`].
#[derive(Debug, Clone, PartialEq)]
pub struct StackConfig {
    /// Frame-rate or servo-rate output.
    pub output: OutputStage,
    /// The executor's limits.
    pub limits: Limits<ACTION_DIMS>,
    /// The motor nodes (their initial positions are set from the task at reset).
    pub motors: MotorConfig,
    /// The bus's timing.
    pub bus: BusConfig,
    /// Faults injected between the controller and the bus, if any.
    pub faults: Option<FaultPlan>,
}

impl StackConfig {
    /// The S1 simulation: frame-rate executor on classic CAN, [`s1_limits`],
    /// [`s1_motor_config`], a bus of 50 µs latency, no faults.
    pub fn s1() -> Self {
        Self {
            output: OutputStage::Frame(CanMode::Classic),
            limits: s1_limits(),
            motors: s1_motor_config(CanMode::Classic),
            bus: BusConfig::default(),
            faults: None,
        }
    }

    /// The S1 simulation with the servo executor at `ratio` ticks per frame on CAN FD.
    pub fn s1_servo(ratio: u16) -> Self {
        Self {
            output: OutputStage::Servo { ratio },
            motors: s1_motor_config(CanMode::Fd),
            ..Self::s1()
        }
    }

    /// This configuration with `plan`'s faults on the controller's side of the bus.
    pub fn with_faults(mut self, plan: FaultPlan) -> Self {
        self.faults = Some(plan);
        self
    }
}

impl Default for StackConfig {
    fn default() -> Self {
        Self::s1()
    }
}

/// The S1 simulation's executor limits, per dimension group.
///
/// Loose enough that the base policy's planned motions (and the oracles') pass unclamped,
/// so the limits shape what they exist for (operator jumps, braking, bad chunks, and the
/// policy's jitter, which meets the jerk limit now and then as a real VLA's would), tight
/// enough to be a real robot's: arm and torso positions ±1 m (±0.5 m torso), 3 m/s, 20 m/s²,
/// 600 m/s³ (the toss swing peaks near 1.7 m/s, 9 m/s² and 250 m/s³ on a 30 Hz grid);
/// rotations ±2 in the 6D difference, 3 /s, 20 /s², 600 /s³; grippers 0..1, 30 /s,
/// 1000 /s², 30 000 /s³ (a release opens within two frames); head ±1.5 rad, 3 rad/s,
/// 20 rad/s², 600 rad/s³.
pub fn s1_limits() -> Limits<ACTION_DIMS> {
    let mut lo = [0.0f32; ACTION_DIMS];
    let mut hi = [0.0f32; ACTION_DIMS];
    let mut v = [0.0f32; ACTION_DIMS];
    let mut a = [0.0f32; ACTION_DIMS];
    let mut j = [0.0f32; ACTION_DIMS];
    let mut set = |dims: core::ops::Range<usize>, range: (f32, f32), vel, acc, jerk| {
        for d in dims {
            (lo[d], hi[d], v[d], a[d], j[d]) = (range.0, range.1, vel, acc, jerk);
        }
    };
    for e in Effector::ALL {
        let reach = if e == Effector::Torso { 0.5 } else { 1.0 };
        let (position, block_end) = (e.base() + POSITION_DIMS, e.base() + EFFECTOR_DIMS);
        set(e.base()..position, (-reach, reach), 3.0, 20.0, 600.0);
        set(position..block_end, (-2.0, 2.0), 3.0, 20.0, 600.0);
    }
    set(LEFT_GRIPPER..HEAD_PAN, (0.0, 1.0), 30.0, 1000.0, 30_000.0);
    set(HEAD_PAN..ACTION_DIMS, (-1.5, 1.5), 3.0, 20.0, 600.0);
    Limits {
        position_min: protocol::Action(lo),
        position_max: protocol::Action(hi),
        velocity_max: protocol::Action(v),
        acceleration_max: protocol::Action(a),
        jerk_max: protocol::Action(j),
    }
}

/// The S1 simulation's drives at 600 Hz: every channel a first-order lag of
/// [`S1_DRIVE_BANDWIDTH_HZ`]; speed limits far above the executor's (8 m/s, grippers
/// 40 /s), because with frame-rate setpoints a drive chases a 30 Hz staircase and briefly
/// moves faster than the motion it follows; joint ranges as the S1's; no measurement noise.
pub fn s1_motor_config(mode: CanMode) -> MotorConfig {
    let bw = S1_DRIVE_BANDWIDTH_HZ;
    let arm = ChannelDynamics::first_order(bw, 8.0, (-3.0, 3.0));
    let torso = ChannelDynamics::first_order(bw, 8.0, (-2.5, 2.5));
    // A little beyond 0..1 so an open or closed gripper does not read as "at limit".
    let gripper = ChannelDynamics::first_order(bw, 40.0, (-0.1, 1.1));
    let head = ChannelDynamics::first_order(bw, 8.0, (-1.5, 1.5));
    MotorConfig {
        channels: s1_channels(arm, torso, gripper, head),
        ..MotorConfig::ideal(mode).with_servo_rate(S1_SERVO_RATE_HZ)
    }
}

/// Why a [`SimLoop`]'s stack could not be built.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StackError {
    /// The executor refused its configuration, limits or initial position.
    Executor(SetupError),
    /// The motor nodes refused their configuration.
    Motors(MotorError),
    /// The fault plan is invalid.
    Faults(FaultPlanError),
}

impl fmt::Display for StackError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Executor(e) => write!(f, "executor setup: {e:?}"),
            Self::Motors(e) => write!(f, "{e}"),
            Self::Faults(e) => write!(f, "fault plan: {e}"),
        }
    }
}

impl std::error::Error for StackError {}

/// The stack's side of an episode: counters of every layer and the executor's own events.
#[derive(Debug, Clone, PartialEq)]
pub struct StackStats {
    /// The executor's counters.
    pub executor: Counters,
    /// Their wire summary.
    pub telemetry: Telemetry,
    /// The motor bank's counters.
    pub motors: BankCounters,
    /// Each node's counters, in layout order.
    pub nodes: Vec<NodeCounters>,
    /// What the fault layer injected, when there is one.
    pub bus_faults: Option<FaultStats>,
    /// The feedback as the controller received it.
    pub feedback: FeedbackCounters,
    /// The setpoints as the controller sent them.
    pub tx: TxCounters,
    /// Faults the executor reported.
    pub faults: Vec<Fault>,
    /// The episode end the executor sent (safe stop), if any.
    pub executor_end: Option<EpisodeEnd>,
    /// Chunks the executor refused: decision and reason.
    pub rejected: Vec<(u32, RejectReason)>,
    /// Frames the bus carried, all endpoints.
    pub bus_frames: u64,
}

/// An episode on the real stack: the loop-independent record and the stack's counters.
#[derive(Debug, Clone, PartialEq)]
pub struct SimEpisode {
    /// The same record a [`crate::reference_loop::ReferenceLoop`] produces.
    pub record: EpisodeRecord,
    /// Counters and events of the executor, bus and motor nodes.
    pub stack: StackStats,
}

/// Rewrites an inference's latency: gets the decision and the drawn latency, returns the
/// latency to use, or `None` for an answer that never arrives.
pub type LatencyOverride = Box<dyn FnMut(u32, SimDuration) -> Option<SimDuration>>;

/// The controller's end of the bus, with or without the fault layer.
enum ControllerBus {
    Plain(BusEndpoint),
    Faulty(Box<FaultyBus<BusEndpoint>>),
}

impl CanBus for ControllerBus {
    fn send(&mut self, now: Micros, frame: &CanFrame) -> Result<(), BusError> {
        match self {
            Self::Plain(b) => b.send(now, frame),
            Self::Faulty(b) => b.send(now, frame),
        }
    }

    fn recv(&mut self, now: Micros) -> Result<Option<CanFrame>, BusError> {
        match self {
            Self::Plain(b) => b.recv(now),
            Self::Faulty(b) => b.recv(now),
        }
    }

    fn next_due(&self) -> Option<Micros> {
        match self {
            Self::Plain(b) => b.next_due(),
            Self::Faulty(b) => b.next_due(),
        }
    }
}

/// Everything below the host: the controller's side, bus, fault layer, motor nodes.
struct Stack {
    bus: InProcessBus,
    controller: ControllerSide,
    link: ControllerBus,
    motors: MotorNodes<BusEndpoint, ACTION_DIMS>,
}

impl Stack {
    fn new(config: &StackConfig, initial: &Action) -> Result<Self, StackError> {
        let bus = InProcessBus::new(config.bus);
        let mut motors_config = config.motors.clone();
        motors_config.initial = initial.0.iter().map(|&x| f64::from(x)).collect();
        let motors = MotorNodes::s1(bus.endpoint(), motors_config).map_err(StackError::Motors)?;
        let endpoint = bus.endpoint();
        let link = match &config.faults {
            None => ControllerBus::Plain(endpoint),
            Some(plan) => ControllerBus::Faulty(Box::new(
                FaultyBus::new(endpoint, plan.clone()).map_err(StackError::Faults)?,
            )),
        };
        let servo_ratio = match config.output {
            OutputStage::Frame(_) => None,
            OutputStage::Servo { ratio } => Some(ratio),
        };
        // The drives start where the task does: the controller's first reading.
        let controller = ControllerSide::new(
            FeedbackReader::new(initial.0),
            LoopConfig::S1,
            &config.limits,
            config.output.can_mode(),
            servo_ratio,
        )
        .map_err(StackError::Executor)?;
        Ok(Self {
            bus,
            controller,
            link,
            motors,
        })
    }

    fn drain_feedback(&mut self, now: Micros) {
        // The in-process bus and the fault layer never fail a receive; a bus-off window
        // only loses frames, which the sequence trackers count.
        let _ = self.controller.read_feedback(&mut self.link, now);
    }

    fn stats(&self) -> (BankCounters, Vec<NodeCounters>, Option<FaultStats>) {
        let nodes = self.motors.nodes().iter().map(|n| n.counters()).collect();
        let faults = match &self.link {
            ControllerBus::Plain(_) => None,
            ControllerBus::Faulty(b) => Some(b.stats()),
        };
        (self.motors.counters(), nodes, faults)
    }
}

/// A base policy that can be shown what the simulated cameras see: the task observation
/// (the simulated policy perceives the scene from it; a policy server's client sends it
/// with the request). The actor and the critic never see it.
pub trait CameraPolicy: BasePolicy {
    /// The cameras show `observed` for the next request.
    fn see(&mut self, observed: &State);
}

impl CameraPolicy for SimBasePolicy {
    fn see(&mut self, observed: &State) {
        SimBasePolicy::see(self, observed);
    }
}

/// A borrowed CameraPolicy is one too.
impl<T: CameraPolicy + ?Sized> CameraPolicy for &mut T {
    fn see(&mut self, observed: &State) {
        (**self).see(observed);
    }
}

/// The policy a [`SimLoop`] asks.
// One per loop, never moved in a hot path: the simulated policy stays inline.
#[allow(clippy::large_enum_variant)]
enum LoopPolicy<'a> {
    Sim(SimBasePolicy),
    Other(Box<dyn CameraPolicy + 'a>),
}

impl LoopPolicy<'_> {
    fn camera(&mut self) -> &mut dyn CameraPolicy {
        match self {
            Self::Sim(p) => p,
            Self::Other(p) => &mut **p,
        }
    }
}

/// A chunk on its way from the host.
struct InFlight {
    arrival: Micros,
    chunk: S1Chunk,
}

/// The in-process loop on the real stack for one episode.
///
/// Built like [`crate::reference_loop::ReferenceLoop`] (`new`, `with_latency`,
/// `with_residual`, `with_operator`, `decision_step`, `run`, `into_record`) and producing
/// the same [`EpisodeRecord`], so a learner switches loops by changing one constructor. In
/// the record, `frames[].state` and `initial_state` are the plant's own observation (ground
/// truth, for metrics); the requests carry the controller's state, built from feedback.
/// `frames[].issued` is the executor's frame-rate setpoint of that frame (the last one
/// during a synchronous hold), `reports` are the executor's own `ExecReport`s.
pub struct SimLoop<'a> {
    mode: ExecutionMode,
    info: EpisodeInfo,
    clock: FrameClock,
    task: Task,
    policy: LoopPolicy<'a>,
    actor: Box<dyn Actor + 'a>,
    operator: Box<dyn Operator + 'a>,
    latency_override: Option<LatencyOverride>,
    config: StackConfig,
    stack: Stack,
    started: bool,
    wall_frame: u32,
    exec_ticks: u64,
    in_flight: VecDeque<InFlight>,
    /// Controller ticks left in a synchronous hold.
    hold_ticks: u32,
    /// The last frame-rate action the executor issued.
    last_issued: Action,
    action_frame: u32,
    done: bool,
    aborted: bool,
    settle_left: u32,
    pauses: u32,
    windows: Vec<core::ops::Range<usize>>,
    events: Vec<S1Event>,
    faults: Vec<Fault>,
    executor_end: Option<EpisodeEnd>,
    rejected: Vec<(u32, RejectReason)>,
    record: EpisodeRecord,
}

impl<'a> SimLoop<'a> {
    /// An episode of `config` from `seed` (the episode number is its low 32 bits) on the S1
    /// stack ([`StackConfig::s1`]).
    pub fn new(config: TaskConfig, seed: u64, mode: ExecutionMode) -> Self {
        match Self::with_stack_config(config, seed, mode, StackConfig::s1()) {
            Ok(lp) => lp,
            // The S1 stack's tables are constants checked by this crate's tests.
            Err(e) => unreachable!("the S1 stack configuration is valid: {e}"),
        }
    }

    /// An episode on a stack of your own.
    pub fn with_stack_config(
        config: TaskConfig,
        seed: u64,
        mode: ExecutionMode,
        stack: StackConfig,
    ) -> Result<Self, StackError> {
        let mut task_rng = SimRng::new(seed, Stream::Task);
        let task = Task::new(config, &mut task_rng);
        let policy = LoopPolicy::Sim(SimBasePolicy::new(config.kind, seed));
        let hold = task.hold_action();
        let initial_state = task.observe();
        let built = Stack::new(&stack, &hold)?;
        Ok(Self {
            mode,
            info: EpisodeInfo {
                episode: (seed & 0xFFFF_FFFF) as u32,
                configuration: config.index as u32,
                seed,
                phase: EpisodePhase::Online,
                reset: config.reset,
            },
            clock: FrameClock::S1,
            policy,
            actor: Box::new(ZeroActor),
            operator: Box::new(NoOperator),
            latency_override: None,
            config: stack,
            stack: built,
            started: false,
            wall_frame: 0,
            exec_ticks: 0,
            in_flight: VecDeque::new(),
            hold_ticks: 0,
            last_issued: hold,
            action_frame: 0,
            done: false,
            aborted: false,
            settle_left: SETTLE_FRAMES,
            pauses: 0,
            windows: Vec::new(),
            events: Vec::new(),
            faults: Vec::new(),
            executor_end: None,
            rejected: Vec::new(),
            record: EpisodeRecord::new(config, seed, initial_state),
            task,
        })
    }

    /// Replaces the stack (before the first step): another output stage, limits, drives,
    /// bus timing or a fault plan. Monitor endpoints of the old bus see nothing of the new.
    pub fn with_stack(mut self, stack: StackConfig) -> Result<Self, StackError> {
        self.stack = Stack::new(&stack, &self.task.hold_action())?;
        self.config = stack;
        Ok(self)
    }

    /// The servo executor at `ratio` ticks per frame on CAN FD, the rest unchanged.
    pub fn with_servo(self, ratio: u16) -> Result<Self, StackError> {
        let stack = StackConfig {
            output: OutputStage::Servo { ratio },
            motors: MotorConfig {
                mode: CanMode::Fd,
                ..self.config.motors.clone()
            },
            ..self.config.clone()
        };
        self.with_stack(stack)
    }

    /// Injects `plan`'s faults between the controller and the bus.
    pub fn with_faults(self, plan: FaultPlan) -> Result<Self, StackError> {
        let stack = self.config.clone().with_faults(plan);
        self.with_stack(stack)
    }

    /// Uses `latency` for the simulated base policy's inference times (no effect on a
    /// policy given by [`Self::with_base_policy`]).
    pub fn with_latency(mut self, latency: LatencyModel) -> Self {
        if let LoopPolicy::Sim(p) = &mut self.policy {
            *p = p.clone().with_latency(latency);
        }
        self
    }

    /// Gives the simulated base policy the fault model `faults` (no effect on a policy given
    /// by [`Self::with_base_policy`]).
    pub fn with_vla_faults(mut self, faults: VlaFaults) -> Self {
        if let LoopPolicy::Sim(p) = &mut self.policy {
            *p = p.clone().with_faults(faults);
        }
        self
    }

    /// Asks `policy` instead of the simulated base policy (a policy server's client, say).
    /// It is shown the task observation at every request, as the simulated policy's cameras
    /// are, and begins the episode now. Its reported latency is realised in simulated time;
    /// a request it gives no chunk for gets none (the executor's late-chunk path).
    pub fn with_base_policy(mut self, mut policy: impl CameraPolicy + 'a) -> Self {
        policy.begin(&self.info);
        self.policy = LoopPolicy::Other(Box::new(policy));
        self
    }

    /// Rewrites each inference's latency (forced overruns, a host that stops answering);
    /// the policy still draws its own, so its random streams stay aligned. A decision whose
    /// answer never arrives records a latency of `u64::MAX` µs and counts as late.
    pub fn with_latency_override(
        mut self,
        f: impl FnMut(u32, SimDuration) -> Option<SimDuration> + 'static,
    ) -> Self {
        self.latency_override = Some(Box::new(f));
        self
    }

    /// Runs the episode as `phase` (who takes part depends on it; default: online).
    pub fn with_phase(mut self, phase: EpisodePhase) -> Self {
        self.info.phase = phase;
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

    /// The stack's configuration.
    pub fn stack_config(&self) -> &StackConfig {
        &self.config
    }

    /// The bus: attach an endpoint before the first step to watch every frame.
    pub fn bus(&self) -> &InProcessBus {
        &self.stack.bus
    }

    /// The frame-rate executor (its counters, phase, schedule).
    pub fn executor(&self) -> &S1Executor {
        self.stack.controller.frames()
    }

    /// The motor nodes.
    pub fn motors(&self) -> &MotorNodes<BusEndpoint, ACTION_DIMS> {
        &self.stack.motors
    }

    /// The counters and events of the stack so far.
    pub fn stack_stats(&self) -> StackStats {
        let exec = self.stack.controller.frames();
        let (motors, nodes, bus_faults) = self.stack.stats();
        StackStats {
            executor: *exec.counters(),
            telemetry: exec.telemetry(),
            motors,
            nodes,
            bus_faults,
            feedback: self.stack.controller.feedback_counters(),
            tx: self.stack.controller.tx_counters(),
            faults: self.faults.clone(),
            executor_end: self.executor_end,
            rejected: self.rejected.clone(),
            bus_frames: self.stack.bus.frames_sent(),
        }
    }

    /// Runs one decision step: the frames from one decision frame (its request, the
    /// inference, the window it starts, synchronous holds) up to the next decision frame.
    /// Returns `false` once the episode is over.
    pub fn decision_step(&mut self) -> bool {
        if self.done {
            return false;
        }
        if !self.started {
            self.started = true;
            self.actor.begin(&self.info);
            self.operator.begin(&self.info);
            let start = EpisodeStart {
                episode: self.info.episode,
            };
            // A fresh executor is idle, so it accepts any episode.
            let _ = self.stack.controller.frames_mut().start_episode(&start);
        }
        loop {
            self.wall_frame_step();
            if self.done {
                return false;
            }
            let exec = self.stack.controller.frames();
            let at_decision = exec.phase() == Phase::Running
                && exec.next_episode_frame().is_multiple_of(BUDGET as u32);
            if at_decision && self.hold_ticks == 0 {
                return true;
            }
        }
    }

    /// Runs the episode to its end.
    pub fn run(self) -> EpisodeRecord {
        self.run_full().record
    }

    /// Runs the episode to its end and keeps the stack's counters.
    pub fn run_full(mut self) -> SimEpisode {
        while self.decision_step() {}
        self.into_episode()
    }

    /// Ends the loop where it is and returns the record so far.
    pub fn into_record(self) -> EpisodeRecord {
        self.into_episode().record
    }

    /// Ends the loop where it is and returns the record and the stack's counters.
    pub fn into_episode(mut self) -> SimEpisode {
        if !self.done {
            self.finish_episode();
        }
        let stack = self.stack_stats();
        SimEpisode {
            record: self.record,
            stack,
        }
    }

    /// Start of controller tick `tick` of the wall clock, µs.
    fn tick_time(&self, tick: u64) -> Micros {
        tick_start(tick, self.tick_rate_hz())
    }

    /// Controller ticks per second.
    fn tick_rate_hz(&self) -> u64 {
        u64::from(self.clock.rate_hz) * u64::from(self.ticks_per_frame())
    }

    fn ticks_per_frame(&self) -> u32 {
        self.config.output.ticks_per_frame()
    }

    /// One wall-clock frame: the controller's ticks, the drives in between, the plant.
    fn wall_frame_step(&mut self) {
        let m = u64::from(self.ticks_per_frame());
        let first = u64::from(self.wall_frame) * m;
        let mut issued_frame = false;
        for i in 0..m {
            let now = self.tick_time(first + i);
            if i == 0 {
                self.sample_velocity(now);
            }
            issued_frame |= self.controller_tick(now);
            let next = self.tick_time(first + i + 1);
            // The motor bank's endpoint is in-process: receiving never fails.
            let _ = self.stack.motors.advance_to(next.saturating_sub(1));
        }
        self.wall_frame += 1;
        self.plant_step(!issued_frame);
    }

    /// Velocity of each effector from the feedback over the last frame.
    fn sample_velocity(&mut self, now: Micros) {
        self.stack.drain_feedback(now);
        self.stack
            .controller
            .sample_velocity(self.clock.rate_hz as f32);
    }

    /// The controller's state: poses and velocities from feedback, nothing else. The
    /// scene reaches the host only through the base policy's cameras (and so its token).
    fn controller_state(&self) -> State {
        self.stack.controller.proprio_state()
    }

    /// One controller tick at `now`; returns whether the executor issued a frame.
    fn controller_tick(&mut self, now: Micros) -> bool {
        self.deliver_chunks(now);
        self.stack.drain_feedback(now);
        if self.hold_ticks > 0 {
            self.hold_ticks -= 1;
            self.stack.controller.hold(&mut self.stack.link, now);
            return false;
        }
        let Some(issued) = self.executor_tick(now) else {
            return false;
        };
        self.on_issued(&issued);
        let events = std::mem::take(&mut self.events);
        for event in &events {
            self.on_event(now, event);
        }
        self.events = events;
        true
    }

    /// Offers the executor every chunk that has arrived by `now`; keeps the refusals.
    fn deliver_chunks(&mut self, now: Micros) {
        while let Some(next) = self.in_flight.front() {
            if next.arrival > now {
                break;
            }
            if let Some(InFlight { chunk, .. }) = self.in_flight.pop_front()
                && let Err(reason) = self.stack.controller.frames_mut().on_chunk(&chunk)
            {
                self.rejected.push((chunk.seq, reason));
            }
        }
    }

    /// Ticks the executor on its own clock (which stops during holds) with the
    /// controller's state; its setpoints go on the bus, its events into `self.events`.
    fn executor_tick(&mut self, now: Micros) -> Option<Issued<ACTION_DIMS>> {
        let state = self.controller_state();
        let exec_now = Instant::from_micros(tick_start(self.exec_ticks, self.tick_rate_hz()));
        self.exec_ticks += 1;
        let stack = &mut self.stack;
        stack
            .controller
            .tick(&mut stack.link, now, exec_now, &state, &mut self.events)
            .issued
    }

    /// Books a frame the executor issued: the action frame, and whether the handover due
    /// at it was on time.
    fn on_issued(&mut self, issued: &Issued<ACTION_DIMS>) {
        self.last_issued = issued.action;
        if let Some(f) = issued.episode_frame {
            self.action_frame = f + 1;
            if f >= BUDGET as u32 && f.is_multiple_of(BUDGET as u32) {
                // The handover of chunk f/n - 1 was due at this frame.
                // By seq: a policy that gave no chunk for a request left no decision.
                let due = f / BUDGET as u32 - 1;
                let on_time = self.stack.controller.frames().source() == Source::Chunk;
                if let Some(d) = self.record.decisions.iter_mut().find(|d| d.seq == due) {
                    d.late = !on_time;
                }
            }
        }
    }

    /// One executor event: a request goes to the host, a report into the record, a fault or
    /// a safe stop aborts the episode.
    fn on_event(&mut self, now: Micros, event: &S1Event) {
        match event {
            Event::ChunkRequest(request) => self.on_request(now, request),
            Event::ExecReport(report) => self.record.reports.push(*report),
            Event::Fault(fault) => {
                self.faults.push(*fault);
                self.aborted = true;
            }
            Event::EpisodeEnd(end) => {
                self.executor_end = Some(*end);
                self.aborted = true;
            }
        }
    }

    /// The host's side of a request: inference, residual, operator, the answer's journey.
    fn on_request(&mut self, now: Micros, request: &S1ChunkRequest) {
        // The window this request commits starts with the next state.
        self.windows
            .push(self.record.frames.len() + 1..self.record.frames.len() + 1);
        // The policy's cameras see the scene as it is now.
        let observed = self.task.observe();
        let policy = self.policy.camera();
        policy.see(&observed);
        // The simulated policy always answers; another one may not (no chunk, no decision).
        let Ok(decided) = decide(policy, &mut *self.actor, &mut *self.operator, request) else {
            return;
        };
        let entry = decided.entry;
        let chunk = entry.chunk;
        let drawn =
            SimDuration::from_micros(u64::try_from(entry.latency.as_micros()).unwrap_or(u64::MAX));
        let latency = match self.latency_override.as_mut() {
            Some(f) => f(request.seq, drawn),
            None => Some(drawn),
        };
        let pause_frames = match self.mode {
            ExecutionMode::Asynchronous => 0,
            // A host that never answers is not waited for beyond a horizon.
            ExecutionMode::Synchronous => latency
                .map_or(HORIZON as u32, |l| self.clock.frames_ceil(l))
                .min(HORIZON as u32),
        };
        if pause_frames > 0 {
            self.pauses += 1;
            self.hold_ticks = pause_frames * self.ticks_per_frame();
        }
        if let Some(l) = latency {
            self.in_flight.push_back(InFlight {
                arrival: now.saturating_add(l.micros),
                chunk,
            });
        }
        let late = match (self.mode, latency) {
            (_, None) => true,
            (ExecutionMode::Asynchronous, Some(l)) => l > budget_span(),
            (ExecutionMode::Synchronous, Some(_)) => false,
        };
        let record = DecisionRecord {
            seq: request.seq,
            frame: request.frame,
            latency: latency.unwrap_or(SimDuration::from_micros(u64::MAX)),
            late,
            intervention: chunk.intervention,
            pause_frames,
        };
        self.record.push_decision(entry, record);
    }

    /// Steps the plant through the wall frame just run, with the drives' true positions.
    fn plant_step(&mut self, paused: bool) {
        let positions = self.stack.motors.positions();
        let mut joints = Action::ZERO;
        for (a, p) in joints.0.iter_mut().zip(positions.iter()) {
            *a = *p as f32;
        }
        let out = self.task.step(&joints);
        self.record.frames.push(FrameRecord {
            wall_frame: out.frame - 1,
            action_frame: self.action_frame,
            issued: self.last_issued,
            state: self.task.observe(),
            paused,
        });
        if let Some(w) = self.windows.last_mut() {
            w.end = self.record.frames.len() + 1;
        }
        if self.aborted {
            // Keep issuing the braking frames until the executor holds still.
            let at_rest = self
                .record
                .frames
                .iter()
                .rev()
                .nth(1)
                .is_some_and(|f| f.issued == self.last_issued);
            self.settle_left = self.settle_left.saturating_sub(1);
            if at_rest || self.settle_left == 0 {
                self.finish_episode();
            }
            return;
        }
        if out.status.is_terminal() || self.action_frame >= self.task.episode_frames() {
            self.finish_episode();
        }
    }

    fn finish_episode(&mut self) {
        self.done = true;
        self.record.status = self.task.status();
        self.record.outcome = if self.aborted {
            Outcome::Aborted
        } else {
            self.task.outcome()
        };
        if !self.aborted && self.started {
            let end = EpisodeEnd {
                episode: self.info.episode,
                frame: self.action_frame,
                outcome: self.record.outcome,
            };
            // The host ends the episode it started; the executor then holds.
            let _ = self.stack.controller.frames_mut().end_episode(&end);
        }
        if self.aborted {
            self.pauses += 1;
        }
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
}

/// Runs one episode of `config` from `seed` with the base policy alone on the S1 stack.
pub fn run_episode(config: TaskConfig, seed: u64, mode: ExecutionMode) -> EpisodeRecord {
    SimLoop::new(config, seed, mode).run()
}

/// Evaluates `kind`'s evaluation set once from `seed` on the S1 stack; `build` may add an
/// actor, an operator or another stack to each episode's loop.
pub fn evaluate_with(
    kind: TaskKind,
    seed: u64,
    mode: ExecutionMode,
    mut build: impl for<'a> FnMut(SimLoop<'a>) -> SimLoop<'a>,
) -> Evaluation {
    Evaluation::over_set(kind, seed, |config, episode_seed| {
        build(SimLoop::new(config, episode_seed, mode))
            .run()
            .outcome
    })
}

/// Evaluates the base policy alone on `kind`'s evaluation set from `seed`.
pub fn evaluate(kind: TaskKind, seed: u64, mode: ExecutionMode) -> Evaluation {
    evaluate_with(kind, seed, mode, |lp| lp)
}
