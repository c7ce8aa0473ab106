//! Simulated motor nodes on a CAN bus, speaking protocol's CAN layout.
//!
//! A [`MotorNodes`] bank runs one [`MotorNode`] per node group of a [`CanLayout`] (the S1
//! robot's five) behind one bus endpoint. The controller reaches them only through CAN
//! frames: setpoint frames in, feedback frames out. Each servo tick at time `t` the bank
//!
//! 1. decodes every setpoint frame delivered by `t`: one [`SequenceTracker`] per setpoint
//!    id counts lost and repeated frames; a node applies a tick's setpoints when its
//!    `LAST` frame arrives (frames of a tick that come after it are applied on arrival);
//! 2. checks timeouts: a node that had setpoints and then none for longer than
//!    [`MotorConfig::setpoint_timeout`] holds where it is and reports `SETPOINT_LOST`;
//! 3. moves every channel one tick along its [`ChannelDynamics`];
//! 4. sends every node's feedback (measured positions and status, `seq` = tick counter).
//!
//! Time is passed in ([`MotorNodes::advance_to`]); with measurement noise, the noise comes
//! from a ChaCha8 stream of [`MotorConfig::seed`], so runs are reproducible.

mod config;
pub mod process;

pub use config::{
    ChannelDynamics, DEFAULT_SETPOINT_TIMEOUT, MotorConfig, MotorConfigError, S1_SERVO_RATE_HZ,
    S1_SERVO_RATIO, s1_channels,
};

use crate::bus::{BusError, CanBus, Micros};
use core::fmt;
use core::ops::Range;
use protocol::can::{
    CanError, CanFrame, CanLayout, CanMode, NodeStatus, SETPOINT_CLASSIC_BASE, SETPOINT_FD_BASE,
    SeqClass, SequenceTracker, SetpointFrame, classic_frames,
};
use protocol::s1::ACTION_DIMS;
use rand_chacha::ChaCha8Rng;
use rand_core::{RngCore, SeedableRng};

/// What one node saw and did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct NodeCounters {
    /// Setpoint frames accepted (repeats not included).
    pub frames: u64,
    /// Ticks of setpoints applied (on their `LAST` frame).
    pub applied: u64,
    /// Setpoint frames lost, from the sequence gaps.
    pub lost: u64,
    /// Setpoint frames received twice and ignored.
    pub repeated: u64,
    /// Ticks applied without all of their frames (the missing channels held).
    pub incomplete: u64,
    /// Frames of a tick that arrived after its `LAST` frame (applied on arrival).
    pub late: u64,
    /// Times the node went from following to holding for want of setpoints.
    pub timeouts: u64,
    /// Feedback ticks sent with `SETPOINT_LOST` set.
    pub lost_reported: u64,
}

/// What the whole bank saw and did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct BankCounters {
    /// Servo ticks run.
    pub ticks: u64,
    /// Frames read from the bus.
    pub frames_received: u64,
    /// Frames that are not setpoints (other nodes' feedback, other traffic).
    pub other_frames: u64,
    /// Setpoint-range frames that failed to decode (bad length, reserved bits, unknown
    /// node or index): corrupted or foreign.
    pub decode_errors: u64,
    /// Feedback frames sent.
    pub feedback_sent: u64,
    /// Feedback frames the bus refused (bus-off, socket errors).
    pub send_errors: u64,
    /// Feedback channels saturated by the fixed-point range.
    pub saturated: u64,
    /// Servo ticks whose bus read found the bus off (the nodes go on: they hold once
    /// setpoints stop coming, and their feedback sends are refused).
    pub bus_off: u64,
}

/// One simulated node: its channels, their state and its sequence bookkeeping.
#[derive(Debug, Clone)]
pub struct MotorNode {
    node: u8,
    dims: Range<usize>,
    frames_per_tick: usize,
    trackers: Vec<SequenceTracker>,
    /// Seq of the tick being collected, and which of its frames came.
    staging: Option<(u8, u16)>,
    staged: Vec<Option<f64>>,
    /// Seq of the tick applied last.
    applied_seq: Option<u8>,
    target: Vec<f64>,
    position: Vec<f64>,
    at_limit: bool,
    last_setpoint_at: Option<Micros>,
    holding: bool,
    lost_since_feedback: bool,
    counters: NodeCounters,
}

impl MotorNode {
    fn new(node: u8, dims: Range<usize>, mode: CanMode, initial: &[f64]) -> Self {
        let channels = dims.len();
        let frames_per_tick = match mode {
            CanMode::Classic => classic_frames(channels),
            CanMode::Fd => 1,
        };
        Self {
            node,
            dims,
            frames_per_tick,
            // Index is at most 15 (4 bits of the id): one tracker per possible index, so
            // classic and FD setpoints (index 0 of each) share nothing they should not.
            trackers: vec![SequenceTracker::new(); 32],
            staging: None,
            staged: vec![None; channels],
            applied_seq: None,
            target: initial.to_vec(),
            position: initial.to_vec(),
            at_limit: false,
            last_setpoint_at: None,
            holding: false,
            lost_since_feedback: false,
            counters: NodeCounters::default(),
        }
    }

    /// Node id.
    pub fn id(&self) -> u8 {
        self.node
    }

    /// Action dimensions the node drives.
    pub fn dims(&self) -> Range<usize> {
        self.dims.clone()
    }

    /// True positions (before measurement noise).
    pub fn position(&self) -> &[f64] {
        &self.position
    }

    /// Positions the node is moving to.
    pub fn target(&self) -> &[f64] {
        &self.target
    }

    /// Whether the node is holding for want of setpoints.
    pub fn is_holding(&self) -> bool {
        self.holding
    }

    /// Its counters.
    pub fn counters(&self) -> NodeCounters {
        self.counters
    }

    fn on_setpoint(&mut self, now: Micros, sp: &SetpointFrame) {
        let mode_slot = match sp.mode {
            CanMode::Classic => 0,
            CanMode::Fd => 16,
        };
        let slot = mode_slot + usize::from(sp.index);
        let Some(tracker) = self.trackers.get_mut(slot) else {
            return;
        };
        match tracker.observe(sp.seq) {
            SeqClass::Repeated => {
                self.counters.repeated += 1;
                return;
            }
            SeqClass::Gap(n) => {
                self.counters.lost += u64::from(n);
                self.lost_since_feedback = true;
            }
            SeqClass::First | SeqClass::Next => {}
        }
        self.counters.frames += 1;
        self.last_setpoint_at = Some(now);
        if self.holding {
            self.holding = false;
        }
        let first = self.dims.start;
        let values = sp.channels.dims().zip(sp.channels.values());

        if self.applied_seq == Some(sp.seq) && self.staging.is_none_or(|(s, _)| s != sp.seq) {
            // A frame of the tick already applied (it was overtaken by its LAST frame).
            self.counters.late += 1;
            for (dim, &v) in values {
                if let Some(t) = self.target.get_mut(dim - first) {
                    *t = f64::from(v);
                }
            }
            return;
        }
        match self.staging {
            Some((seq, _)) if seq == sp.seq => {}
            previous => {
                if previous.is_some() {
                    // The previous tick never got its LAST frame: never applied.
                    self.counters.incomplete += 1;
                }
                self.staged.iter_mut().for_each(|s| *s = None);
                self.staging = Some((sp.seq, 0));
            }
        }
        for (dim, &v) in values {
            if let Some(s) = self.staged.get_mut(dim - first) {
                *s = Some(f64::from(v));
            }
        }
        if let Some((_, seen)) = self.staging.as_mut() {
            *seen |= 1 << sp.index.min(15);
        }
        if sp.last {
            let seen = self.staging.map_or(0, |(_, s)| s);
            let full = (1u16 << self.frames_per_tick.min(15)) - 1;
            if sp.mode == CanMode::Classic && seen & full != full {
                self.counters.incomplete += 1;
            }
            for (t, s) in self.target.iter_mut().zip(self.staged.iter_mut()) {
                if let Some(v) = s.take() {
                    *t = v;
                }
            }
            self.staging = None;
            self.applied_seq = Some(sp.seq);
            self.counters.applied += 1;
        }
    }

    fn check_timeout(&mut self, now: Micros, timeout: Micros) {
        let Some(last) = self.last_setpoint_at else {
            return;
        };
        if !self.holding && now.saturating_sub(last) > timeout {
            self.holding = true;
            self.counters.timeouts += 1;
            // Hold where the joints are, not where the last setpoint pointed.
            self.target.clone_from(&self.position);
            self.staging = None;
        }
    }

    fn step(&mut self, dynamics: &[ChannelDynamics], dt: f64) {
        self.at_limit = false;
        for ((x, &target), d) in self
            .position
            .iter_mut()
            .zip(&self.target)
            .zip(dynamics.get(self.dims.clone()).unwrap_or(&[]))
        {
            let (lo, hi) = d.limits;
            let goal = target.clamp(lo, hi);
            let alpha = 1.0 - (-core::f64::consts::TAU * d.bandwidth_hz * dt).exp();
            let max_step = d.max_velocity * dt;
            let step = ((goal - *x) * alpha).clamp(-max_step, max_step);
            // Ideal channels land exactly on the goal (no rounding in x + (goal - x)).
            *x = if alpha >= 1.0 && max_step.is_infinite() {
                goal
            } else {
                *x + step
            };
            if goal != target || *x <= lo || *x >= hi {
                self.at_limit = true;
            }
        }
    }

    fn status(&self) -> NodeStatus {
        let mut bits = NodeStatus::ENABLED;
        if self.at_limit {
            bits |= NodeStatus::AT_LIMIT;
        }
        if self.lost_since_feedback || self.holding {
            bits |= NodeStatus::SETPOINT_LOST;
        }
        NodeStatus::from_bits(bits).unwrap_or_default()
    }
}

/// Why the bank could not be built.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MotorError {
    /// The configuration does not fit the layout.
    Config(MotorConfigError),
}

impl fmt::Display for MotorError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Config(e) => write!(f, "motor configuration: {e}"),
        }
    }
}

impl std::error::Error for MotorError {}

impl From<MotorConfigError> for MotorError {
    fn from(e: MotorConfigError) -> Self {
        Self::Config(e)
    }
}

/// The motor nodes of a layout behind one bus endpoint.
pub struct MotorNodes<B, const D: usize> {
    bus: B,
    layout: CanLayout<D>,
    config: MotorConfig,
    nodes: Vec<MotorNode>,
    next_tick: u64,
    rng: ChaCha8Rng,
    counters: BankCounters,
    measured: Vec<f32>,
    outgoing: Vec<CanFrame>,
}

impl<B, const D: usize> fmt::Debug for MotorNodes<B, D> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("MotorNodes")
            .field("config", &self.config)
            .field("next_tick", &self.next_tick)
            .field("counters", &self.counters)
            .field("nodes", &self.nodes)
            .finish_non_exhaustive()
    }
}

impl<B: CanBus> MotorNodes<B, ACTION_DIMS> {
    /// The S1 robot's five nodes on `bus`.
    pub fn s1(bus: B, config: MotorConfig) -> Result<Self, MotorError> {
        Self::new(bus, CanLayout::S1, config)
    }
}

impl<B: CanBus, const D: usize> MotorNodes<B, D> {
    /// One node per group of `layout`, all at their initial positions, first tick at 0.
    pub fn new(bus: B, layout: CanLayout<D>, config: MotorConfig) -> Result<Self, MotorError> {
        config.validate(D)?;
        let mut nodes = Vec::new();
        for group in layout.groups() {
            let dims = layout.node_dims(group.node).ok_or(MotorConfigError::Dims {
                expected: D,
                channels: config.channels.len(),
                initial: config.initial.len(),
            })?;
            let initial = config.initial.get(dims.clone()).unwrap_or(&[]);
            nodes.push(MotorNode::new(group.node, dims, config.mode, initial));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
        rng.set_stream(0x3070_0001);
        Ok(Self {
            bus,
            layout,
            config,
            nodes,
            next_tick: 0,
            rng,
            counters: BankCounters::default(),
            measured: Vec::with_capacity(protocol::can::MAX_NODE_CHANNELS),
            outgoing: Vec::new(),
        })
    }

    /// The nodes, in layout order.
    pub fn nodes(&self) -> &[MotorNode] {
        &self.nodes
    }

    /// The node with id `node`.
    pub fn node(&self, node: u8) -> Option<&MotorNode> {
        self.nodes.iter().find(|n| n.node == node)
    }

    /// True positions of every dimension, in layout order.
    pub fn positions(&self) -> [f64; D] {
        let mut out = [0.0; D];
        for node in &self.nodes {
            for (dim, &x) in node.dims.clone().zip(&node.position) {
                if let Some(o) = out.get_mut(dim) {
                    *o = x;
                }
            }
        }
        out
    }

    /// Bank counters.
    pub fn counters(&self) -> BankCounters {
        self.counters
    }

    /// The configuration.
    pub fn config(&self) -> &MotorConfig {
        &self.config
    }

    /// The bus endpoint.
    pub fn bus(&self) -> &B {
        &self.bus
    }

    /// The bus endpoint, mutably (to inspect a backend's own counters, say).
    pub fn bus_mut(&mut self) -> &mut B {
        &mut self.bus
    }

    /// Time of the next servo tick.
    pub fn next_tick_at(&self) -> Micros {
        self.config.tick_time(self.next_tick)
    }

    /// Runs every servo tick due by `now`; returns how many ran. Only a failing bus
    /// read is an error (a bus-off read is counted in [`BankCounters::bus_off`]); refused
    /// feedback frames are counted.
    pub fn advance_to(&mut self, now: Micros) -> Result<u64, BusError> {
        let mut ran = 0;
        while self.next_tick_at() <= now {
            self.tick()?;
            ran += 1;
        }
        Ok(ran)
    }

    /// Moves the tick counter past `now` without running the ticks in between (a real-time
    /// loop that fell behind); returns how many were skipped.
    pub fn skip_to(&mut self, now: Micros) -> u64 {
        let mut skipped = 0;
        while self.config.tick_time(self.next_tick + 1) <= now {
            self.next_tick += 1;
            skipped += 1;
        }
        skipped
    }

    /// Runs one servo tick at [`Self::next_tick_at`].
    pub fn tick(&mut self) -> Result<(), BusError> {
        let now = self.next_tick_at();
        loop {
            match self.bus.recv(now) {
                Ok(Some(frame)) => self.dispatch(now, &frame),
                Ok(None) => break,
                Err(BusError::BusOff) => {
                    self.counters.bus_off = self.counters.bus_off.saturating_add(1);
                    break;
                }
                Err(e) => return Err(e),
            }
        }
        let dt = 1.0 / f64::from(self.config.servo_rate_hz);
        let timeout = self.config.setpoint_timeout;
        for node in &mut self.nodes {
            node.check_timeout(now, timeout);
            node.step(&self.config.channels, dt);
        }
        // Sequence numbers roll over at 256 by design.
        let seq = (self.next_tick & 0xFF) as u8;
        for at in 0..self.nodes.len() {
            self.send_feedback(at, now, seq);
        }
        self.counters.ticks += 1;
        self.next_tick += 1;
        Ok(())
    }

    fn dispatch(&mut self, now: Micros, frame: &CanFrame) {
        self.counters.frames_received += 1;
        match self.layout.decode_setpoint(frame) {
            Ok(sp) => {
                if let Some(node) = self.nodes.iter_mut().find(|n| n.node == sp.node) {
                    node.on_setpoint(now, &sp);
                }
            }
            Err(CanError::UnknownId(id))
                if id & !0xFF != SETPOINT_CLASSIC_BASE && id & !0xFF != SETPOINT_FD_BASE =>
            {
                self.counters.other_frames += 1;
            }
            Err(_) => self.counters.decode_errors += 1,
        }
    }

    fn send_feedback(&mut self, at: usize, now: Micros, seq: u8) {
        let Some(node) = self.nodes.get_mut(at) else {
            return;
        };
        let status = node.status();
        if status.contains(NodeStatus::SETPOINT_LOST) {
            node.counters.lost_reported += 1;
        }
        node.lost_since_feedback = false;
        self.measured.clear();
        for &x in &node.position {
            let noise = if self.config.noise_std > 0.0 {
                self.config.noise_std * gaussian(&mut self.rng)
            } else {
                0.0
            };
            self.measured.push((x + noise) as f32);
        }
        let mut frames = std::mem::take(&mut self.outgoing);
        frames.clear();
        let packed = self.layout.pack_feedback(
            node.node,
            seq,
            status,
            &self.measured,
            self.config.mode,
            |f| frames.push(f),
        );
        match packed {
            Ok(p) => self.counters.saturated += p.saturated as u64,
            Err(_) => {
                // Positions are finite and sized by construction; nothing to send if not.
                self.counters.send_errors += 1;
                frames.clear();
            }
        }
        for frame in &frames {
            match self.bus.send(now, frame) {
                Ok(()) => self.counters.feedback_sent += 1,
                Err(_) => self.counters.send_errors += 1,
            }
        }
        self.outgoing = frames;
    }
}

/// Standard normal from two uniform draws (Box–Muller).
fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let unit = |r: &mut ChaCha8Rng| (r.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64);
    let u1 = 1.0 - unit(rng);
    let u2 = unit(rng);
    (-2.0 * u1.ln()).sqrt() * (core::f64::consts::TAU * u2).cos()
}
