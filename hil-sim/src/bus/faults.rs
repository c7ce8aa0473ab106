//! A fault-injecting layer between an endpoint's owner (the controller) and the bus.
//!
//! [`FaultyBus`] wraps any [`CanBus`] and treats both directions: frames its owner sends
//! ([`Direction::Tx`]) and frames it receives ([`Direction::Rx`]). Each frame either passes
//! or gets one fault, chosen by a [`FaultPlan`]: an explicit [`FaultWindow`] covering the
//! frame's time wins, else the per-direction [`FaultRates`] decide. A bus-off window stops
//! every frame both ways. Every decision comes from a ChaCha8 stream seeded by the plan,
//! one stream per direction and a fixed number of draws per frame, so a frame's fate
//! depends only on the seed, its direction and its place in that direction's stream.
//!
//! `vcan` has no error counters or bus-off (it is a software loopback), so this layer is
//! how bus faults are tested.

use super::{BusError, CanBus, Micros};
use core::fmt;
use protocol::can::CanFrame;
use rand_chacha::ChaCha8Rng;
use rand_core::{RngCore, SeedableRng};
use std::collections::VecDeque;

/// Which way a frame travels through the layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Direction {
    /// From the owner onto the bus (controller -> nodes).
    Tx,
    /// From the bus to the owner (nodes -> controller).
    Rx,
}

impl Direction {
    const fn index(self) -> usize {
        match self {
            Self::Tx => 0,
            Self::Rx => 1,
        }
    }
}

/// A fault given to one frame (or, for [`FaultKind::BusOff`], to a time window).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FaultKind {
    /// The frame is lost.
    Drop,
    /// The frame is held this long; later frames of its direction queue behind it (CAN
    /// keeps the order of a sender's frames, so a late frame makes the next ones late).
    Delay(Micros),
    /// The frame is delivered twice, back to back.
    Duplicate,
    /// The frame is held until the next frame of its direction has passed, then follows
    /// it; if none comes within [`FaultPlan::reorder_timeout`], it goes alone.
    Reorder,
    /// One data bit of the frame is flipped (a corruption the CRC missed, or a faulty
    /// node); the bit is drawn uniformly from the frame's data.
    Corrupt,
    /// No frame passes either way (windows only; ignores the window's direction).
    BusOff,
}

/// Per-frame probabilities of each fault in one direction; at most one fault per frame,
/// so the rates must add up to at most 1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FaultRates {
    /// Probability that a frame is dropped.
    pub drop: f64,
    /// Probability that a frame is delayed by a duration drawn from [`Self::delay_range`].
    pub delay: f64,
    /// Shortest and longest random delay, inclusive.
    pub delay_range: (Micros, Micros),
    /// Probability that a frame is duplicated.
    pub duplicate: f64,
    /// Probability that a frame swaps places with the next one.
    pub reorder: f64,
    /// Probability that a frame has one bit flipped.
    pub corrupt: f64,
}

impl FaultRates {
    /// No faults.
    pub const NONE: Self = Self {
        drop: 0.0,
        delay: 0.0,
        delay_range: (0, 0),
        duplicate: 0.0,
        reorder: 0.0,
        corrupt: 0.0,
    };

    fn total(&self) -> f64 {
        self.drop + self.delay + self.duplicate + self.reorder + self.corrupt
    }

    fn probabilities(&self) -> [f64; 5] {
        [
            self.drop,
            self.delay,
            self.duplicate,
            self.reorder,
            self.corrupt,
        ]
    }
}

impl Default for FaultRates {
    fn default() -> Self {
        Self::NONE
    }
}

/// A fault applied to every frame of a time window `[from, until)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FaultWindow {
    /// Start (inclusive).
    pub from: Micros,
    /// End (exclusive).
    pub until: Micros,
    /// The fault.
    pub kind: FaultKind,
    /// The direction it applies to; `None` for both.
    pub direction: Option<Direction>,
}

impl FaultWindow {
    /// A bus-off period: no frame passes in `[from, until)`.
    pub const fn bus_off(from: Micros, until: Micros) -> Self {
        Self {
            from,
            until,
            kind: FaultKind::BusOff,
            direction: None,
        }
    }

    fn covers(&self, t: Micros, direction: Direction) -> bool {
        (self.from..self.until).contains(&t) && self.direction.is_none_or(|d| d == direction)
    }
}

/// What the layer does: a seed, rates per direction and explicit windows.
#[derive(Debug, Clone, PartialEq)]
pub struct FaultPlan {
    /// Seed of the fault streams.
    pub seed: u64,
    /// Rates for frames the owner sends.
    pub tx: FaultRates,
    /// Rates for frames the owner receives.
    pub rx: FaultRates,
    /// Explicit windows; where several cover a frame, the first listed wins (bus-off
    /// always wins).
    pub windows: Vec<FaultWindow>,
    /// Longest time a [`FaultKind::Reorder`] frame waits for a frame to overtake it.
    pub reorder_timeout: Micros,
}

impl FaultPlan {
    /// A plan that injects nothing.
    pub fn none(seed: u64) -> Self {
        Self {
            seed,
            tx: FaultRates::NONE,
            rx: FaultRates::NONE,
            windows: Vec::new(),
            reorder_timeout: 10_000,
        }
    }

    /// This plan with `rates` for the frames the owner sends.
    pub fn with_tx(mut self, rates: FaultRates) -> Self {
        self.tx = rates;
        self
    }

    /// This plan with `rates` for the frames the owner receives.
    pub fn with_rx(mut self, rates: FaultRates) -> Self {
        self.rx = rates;
        self
    }

    /// This plan with one more window.
    pub fn with_window(mut self, window: FaultWindow) -> Self {
        self.windows.push(window);
        self
    }

    /// Checks rates (each in `[0, 1]`, sum at most 1), delay ranges and windows.
    pub fn validate(&self) -> Result<(), FaultPlanError> {
        for (direction, rates) in [(Direction::Tx, &self.tx), (Direction::Rx, &self.rx)] {
            let each_ok = rates
                .probabilities()
                .iter()
                .all(|p| p.is_finite() && (0.0..=1.0).contains(p));
            if !each_ok || rates.total() > 1.0 + 1e-12 {
                return Err(FaultPlanError::Rates(direction));
            }
            if rates.delay_range.0 > rates.delay_range.1 {
                return Err(FaultPlanError::DelayRange(direction));
            }
        }
        if let Some(i) = self.windows.iter().position(|w| w.from >= w.until) {
            return Err(FaultPlanError::Window(i));
        }
        Ok(())
    }
}

/// Why a [`FaultPlan`] is unusable.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FaultPlanError {
    /// A rate outside `[0, 1]`, or rates adding up to more than 1.
    Rates(Direction),
    /// A delay range whose shortest delay is longer than its longest.
    DelayRange(Direction),
    /// A window that ends before it starts (its index).
    Window(usize),
}

impl fmt::Display for FaultPlanError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Rates(d) => write!(f, "{d:?} fault rates must be in [0, 1] and sum to <= 1"),
            Self::DelayRange(d) => write!(f, "{d:?} delay range is empty"),
            Self::Window(i) => write!(f, "fault window {i} ends before it starts"),
        }
    }
}

impl std::error::Error for FaultPlanError {}

/// What the layer did in one direction.
///
/// `delivered = offered - dropped - bus_off_lost + duplicated - held`, where `held` are the
/// frames still waiting in the layer ([`FaultyBus::held`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FaultCounters {
    /// Frames that entered the layer.
    pub offered: u64,
    /// Frames that left it (a duplicate counts twice).
    pub delivered: u64,
    /// Frames dropped.
    pub dropped: u64,
    /// Frames delayed.
    pub delayed: u64,
    /// Frames duplicated.
    pub duplicated: u64,
    /// Frames held back to be overtaken.
    pub reordered: u64,
    /// Frames with a flipped bit.
    pub corrupted: u64,
    /// Frames lost to a bus-off window (sent, arriving or due to leave during it).
    pub bus_off_lost: u64,
}

/// Counters of both directions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FaultStats {
    /// Frames the owner sent.
    pub tx: FaultCounters,
    /// Frames the owner received.
    pub rx: FaultCounters,
}

/// Whether `t` lies in one of the bus-off `windows`.
fn in_bus_off(windows: &[FaultWindow], t: Micros) -> bool {
    windows
        .iter()
        .any(|w| w.kind == FaultKind::BusOff && (w.from..w.until).contains(&t))
}

/// The draws one frame consumes, always all of them, so the streams stay aligned.
struct Draw {
    pick: f64,
    delay: u64,
    bit: u64,
}

struct Lane {
    rng: ChaCha8Rng,
    /// (release time, frame), release times non-decreasing.
    out: VecDeque<(Micros, CanFrame)>,
    last_release: Micros,
    /// A frame waiting to be overtaken, and when it gives up waiting.
    reorder: Option<(Micros, CanFrame)>,
    counters: FaultCounters,
}

impl Lane {
    fn new(seed: u64, direction: Direction) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        // Streams of their own, apart from the simulator's other consumers.
        rng.set_stream(0xFA_0000 + direction.index() as u64);
        Self {
            rng,
            out: VecDeque::new(),
            last_release: 0,
            reorder: None,
            counters: FaultCounters::default(),
        }
    }

    fn draw(&mut self) -> Draw {
        Draw {
            pick: (self.rng.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64),
            delay: self.rng.next_u64(),
            bit: self.rng.next_u64(),
        }
    }

    fn enqueue(&mut self, release: Micros, frame: CanFrame) {
        let release = release.max(self.last_release);
        self.last_release = release;
        self.out.push_back((release, frame));
        if let Some((_, held)) = self.reorder.take() {
            self.out.push_back((release, held));
        }
    }

    /// Moves a reorder frame that waited long enough into the output queue.
    fn expire_reorder(&mut self, now: Micros) {
        if let Some((deadline, frame)) = self.reorder
            && deadline <= now
        {
            self.reorder = None;
            let release = deadline.max(self.last_release);
            self.last_release = release;
            self.out.push_back((release, frame));
        }
    }

    fn held(&self) -> usize {
        self.out.len() + usize::from(self.reorder.is_some())
    }
}

/// A [`CanBus`] that injects the faults of a [`FaultPlan`] into the bus it wraps.
pub struct FaultyBus<B> {
    inner: B,
    plan: FaultPlan,
    lanes: [Lane; 2],
}

impl<B: fmt::Debug> fmt::Debug for FaultyBus<B> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("FaultyBus")
            .field("inner", &self.inner)
            .field("plan", &self.plan)
            .field("stats", &self.stats())
            .finish()
    }
}

impl<B> FaultyBus<B> {
    /// Wraps `inner`; the plan is checked first.
    pub fn new(inner: B, plan: FaultPlan) -> Result<Self, FaultPlanError> {
        plan.validate()?;
        let lanes = [
            Lane::new(plan.seed, Direction::Tx),
            Lane::new(plan.seed, Direction::Rx),
        ];
        Ok(Self { inner, plan, lanes })
    }

    /// What was injected so far.
    pub fn stats(&self) -> FaultStats {
        FaultStats {
            tx: self.lanes[Direction::Tx.index()].counters,
            rx: self.lanes[Direction::Rx.index()].counters,
        }
    }

    /// Frames of `direction` waiting in the layer (delayed, or held to be reordered).
    pub fn held(&self, direction: Direction) -> usize {
        self.lanes[direction.index()].held()
    }

    /// The plan.
    pub fn plan(&self) -> &FaultPlan {
        &self.plan
    }

    /// The wrapped bus.
    pub fn inner(&self) -> &B {
        &self.inner
    }

    /// The wrapped bus, mutably.
    pub fn inner_mut(&mut self) -> &mut B {
        &mut self.inner
    }

    /// Unwraps the layer; frames still held are lost.
    pub fn into_inner(self) -> B {
        self.inner
    }

    /// Whether `t` lies in a bus-off window.
    pub fn is_bus_off(&self, t: Micros) -> bool {
        in_bus_off(&self.plan.windows, t)
    }
}

impl<B: CanBus> FaultyBus<B> {
    /// Sends the held frames of the owner that are due by `now`. [`CanBus::send`] and
    /// [`CanBus::recv`] do this too; call it where the owner does neither for a while.
    pub fn poll(&mut self, now: Micros) -> Result<(), BusError> {
        let windows = &self.plan.windows;
        let lane = &mut self.lanes[Direction::Tx.index()];
        lane.expire_reorder(now);
        while let Some(&(release, frame)) = lane.out.front() {
            if release > now {
                break;
            }
            lane.out.pop_front();
            if in_bus_off(windows, release) {
                lane.counters.bus_off_lost += 1;
                continue;
            }
            lane.counters.delivered += 1;
            self.inner.send(release, &frame)?;
        }
        Ok(())
    }

    /// The fault for a frame of `direction` at `t`, if any (bus-off aside).
    fn choose(&self, direction: Direction, t: Micros, draw: &Draw) -> Option<FaultKind> {
        if let Some(w) = self
            .plan
            .windows
            .iter()
            .find(|w| w.kind != FaultKind::BusOff && w.covers(t, direction))
        {
            return Some(w.kind);
        }
        let rates = match direction {
            Direction::Tx => &self.plan.tx,
            Direction::Rx => &self.plan.rx,
        };
        let (lo, hi) = rates.delay_range;
        let kinds = [
            FaultKind::Drop,
            FaultKind::Delay(
                lo + (hi - lo)
                    .checked_add(1)
                    .map_or(draw.delay, |span| draw.delay % span),
            ),
            FaultKind::Duplicate,
            FaultKind::Reorder,
            FaultKind::Corrupt,
        ];
        let mut edge = 0.0;
        for (p, kind) in rates.probabilities().into_iter().zip(kinds) {
            edge += p;
            if draw.pick < edge {
                return Some(kind);
            }
        }
        None
    }

    /// Runs one frame through `direction`'s lane at time `t`. `Err(BusOff)` if it was lost
    /// to a bus-off window.
    fn inject(
        &mut self,
        direction: Direction,
        t: Micros,
        mut frame: CanFrame,
    ) -> Result<(), BusError> {
        let d = direction.index();
        let draw = self.lanes[d].draw();
        let bus_off = self.is_bus_off(t);
        let fault = self.choose(direction, t, &draw);
        let timeout = self.plan.reorder_timeout;
        let lane = &mut self.lanes[d];
        lane.counters.offered += 1;
        lane.expire_reorder(t);
        if bus_off {
            lane.counters.bus_off_lost += 1;
            return Err(BusError::BusOff);
        }
        match fault {
            None | Some(FaultKind::BusOff) => lane.enqueue(t, frame),
            Some(FaultKind::Drop) => lane.counters.dropped += 1,
            Some(FaultKind::Delay(by)) => {
                lane.counters.delayed += 1;
                lane.enqueue(t.saturating_add(by), frame);
            }
            Some(FaultKind::Duplicate) => {
                lane.counters.duplicated += 1;
                lane.enqueue(t, frame);
                lane.enqueue(t, frame);
            }
            Some(FaultKind::Reorder) => {
                if lane.reorder.is_some() {
                    // One frame waits at a time: this one overtakes the waiting one.
                    lane.enqueue(t, frame);
                } else {
                    lane.counters.reordered += 1;
                    lane.reorder = Some((t.saturating_add(timeout), frame));
                }
            }
            Some(FaultKind::Corrupt) => {
                let bits = u64::from(frame.len) * 8;
                if bits > 0 {
                    let bit = draw.bit % bits;
                    // bit / 8 < len <= 64.
                    if let Some(byte) = frame.data.get_mut((bit / 8) as usize) {
                        *byte ^= 1 << (bit % 8);
                    }
                    lane.counters.corrupted += 1;
                }
                lane.enqueue(t, frame);
            }
        }
        Ok(())
    }
}

impl<B: CanBus> CanBus for FaultyBus<B> {
    /// Runs the frame through the send lane; `Err(BusOff)` in a bus-off window (the frame
    /// is lost, as a CAN controller that is bus-off cannot transmit).
    fn send(&mut self, now: Micros, frame: &CanFrame) -> Result<(), BusError> {
        self.poll(now)?;
        self.inject(Direction::Tx, now, *frame)?;
        self.poll(now)
    }

    fn recv(&mut self, now: Micros) -> Result<Option<CanFrame>, BusError> {
        self.poll(now)?;
        // Take each arriving frame at its own arrival time where the backend knows it
        // (simulated buses), so windows and delays are exact whatever the polling rate.
        loop {
            let at = self.inner.next_due().filter(|&t| t <= now).unwrap_or(now);
            let Some(frame) = self.inner.recv(at)? else {
                break;
            };
            match self.inject(Direction::Rx, at, frame) {
                Ok(()) | Err(BusError::BusOff) => {}
                Err(e) => return Err(e),
            }
        }
        let windows = &self.plan.windows;
        let lane = &mut self.lanes[Direction::Rx.index()];
        lane.expire_reorder(now);
        while let Some(&(release, frame)) = lane.out.front() {
            if release > now {
                break;
            }
            lane.out.pop_front();
            if in_bus_off(windows, release) {
                lane.counters.bus_off_lost += 1;
                continue;
            }
            lane.counters.delivered += 1;
            return Ok(Some(frame));
        }
        Ok(None)
    }

    fn next_due(&self) -> Option<Micros> {
        let lane_due = |lane: &Lane| {
            let out = lane.out.front().map(|&(t, _)| t);
            let reorder = lane.reorder.map(|(t, _)| t);
            match (out, reorder) {
                (Some(a), Some(b)) => Some(a.min(b)),
                (a, b) => a.or(b),
            }
        };
        [
            self.inner.next_due(),
            lane_due(&self.lanes[0]),
            lane_due(&self.lanes[1]),
        ]
        .into_iter()
        .flatten()
        .min()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bus::{BusConfig, BusEndpoint, InProcessBus};

    /// Frame `i` of a test stream: its number in the first four data bytes.
    fn numbered(i: u32) -> CanFrame {
        let mut f = CanFrame::zeroed(0x110 + (i % 3), 8);
        f.data[..4].copy_from_slice(&i.to_le_bytes());
        f
    }

    fn number(f: &CanFrame) -> u32 {
        u32::from_le_bytes([f.data[0], f.data[1], f.data[2], f.data[3]])
    }

    const STEP: Micros = 100;

    /// Sends `n` numbered frames through `plan` (one every 100 µs) and returns what the far
    /// side received (with arrival times) and the layer's counters; `rx` selects the
    /// direction under test.
    fn run(plan: FaultPlan, n: u32, rx: bool) -> (Vec<(Micros, CanFrame)>, FaultStats, bool) {
        let bus = InProcessBus::new(BusConfig {
            latency: 0,
            frame_time: 0,
            rx_capacity: 1 << 20,
        });
        let mut faulty = FaultyBus::new(bus.endpoint(), plan).expect("valid plan");
        let mut plain: BusEndpoint = bus.endpoint();
        let mut got = Vec::new();
        let mut bus_off_errors = false;
        let end = Micros::from(n) * STEP + 50_000;
        let mut t = 0;
        while t <= end {
            let i = u32::try_from(t / STEP).expect("small");
            if t % STEP == 0 && i < n {
                let frame = numbered(i);
                if rx {
                    plain.send(t, &frame).expect("plain send");
                } else {
                    match faulty.send(t, &frame) {
                        Ok(()) => {}
                        Err(BusError::BusOff) => bus_off_errors = true,
                        Err(e) => panic!("send: {e}"),
                    }
                }
            }
            if rx {
                while let Some(f) = faulty.recv(t).expect("recv") {
                    got.push((t, f));
                }
            } else {
                faulty.poll(t).expect("poll");
                while let Some(f) = plain.recv(t).expect("recv") {
                    got.push((t, f));
                }
            }
            t += 10;
        }
        (got, faulty.stats(), bus_off_errors)
    }

    fn numbers(got: &[(Micros, CanFrame)]) -> Vec<u32> {
        got.iter().map(|(_, f)| number(f)).collect()
    }

    fn rates() -> FaultRates {
        FaultRates::NONE
    }

    #[test]
    fn no_faults_passes_everything_in_order() {
        for rx in [false, true] {
            let (got, stats, _) = run(FaultPlan::none(1), 500, rx);
            assert_eq!(numbers(&got), (0..500).collect::<Vec<_>>());
            let c = if rx { stats.rx } else { stats.tx };
            assert_eq!((c.offered, c.delivered), (500, 500));
            assert_eq!(
                c,
                FaultCounters {
                    offered: 500,
                    delivered: 500,
                    ..Default::default()
                }
            );
        }
    }

    #[test]
    fn drops_match_the_rate_and_the_counter_and_repeat_with_the_seed() {
        let plan = |seed| {
            FaultPlan::none(seed).with_tx(FaultRates {
                drop: 0.2,
                ..rates()
            })
        };
        let (got, stats, _) = run(plan(7), 10_000, false);
        let c = stats.tx;
        assert_eq!(got.len() as u64, 10_000 - c.dropped);
        assert_eq!(c.delivered, got.len() as u64);
        assert!((1_800..2_200).contains(&c.dropped), "dropped {}", c.dropped);
        let seen = numbers(&got);
        assert!(seen.windows(2).all(|w| w[0] < w[1]), "order kept");

        let (again, stats_again, _) = run(plan(7), 10_000, false);
        assert_eq!(again, got, "same seed, same frames at the same times");
        assert_eq!(stats_again, stats);
        let (other, _, _) = run(plan(8), 10_000, false);
        assert_ne!(numbers(&other), seen, "another seed drops other frames");
    }

    #[test]
    fn duplicates_arrive_back_to_back() {
        let plan = FaultPlan::none(3).with_rx(FaultRates {
            duplicate: 0.1,
            ..rates()
        });
        let (got, stats, _) = run(plan, 2_000, true);
        let seen = numbers(&got);
        let pairs = seen.windows(2).filter(|w| w[0] == w[1]).count() as u64;
        assert!(stats.rx.duplicated > 100);
        assert_eq!(pairs, stats.rx.duplicated);
        assert_eq!(seen.len() as u64, 2_000 + stats.rx.duplicated);
        let mut unique = seen.clone();
        unique.dedup();
        assert_eq!(unique, (0..2_000).collect::<Vec<_>>());
    }

    #[test]
    fn delays_hold_frames_and_keep_order() {
        let plan = FaultPlan::none(4).with_tx(FaultRates {
            delay: 0.05,
            delay_range: (300, 900),
            ..rates()
        });
        let (got, stats, _) = run(plan, 2_000, false);
        assert_eq!(numbers(&got), (0..2_000).collect::<Vec<_>>(), "order kept");
        let late = got
            .iter()
            .filter(|(t, f)| *t > Micros::from(number(f)) * STEP)
            .count() as u64;
        assert!(stats.tx.delayed > 50);
        // Each delayed frame is late, and may make the frames behind it late too.
        assert!(
            late >= stats.tx.delayed,
            "late {late}, delayed {}",
            stats.tx.delayed
        );
        let worst = got
            .iter()
            .map(|(t, f)| t - Micros::from(number(f)) * STEP)
            .max()
            .expect("frames");
        assert!((300..=900).contains(&worst), "worst lateness {worst}");
    }

    #[test]
    fn a_delay_window_delays_exactly_its_frames() {
        let plan = FaultPlan::none(5).with_window(FaultWindow {
            from: 10_000,
            until: 20_000,
            kind: FaultKind::Delay(2_000),
            direction: Some(Direction::Rx),
        });
        let (got, stats, _) = run(plan, 400, true);
        assert_eq!(stats.rx.delayed, 100, "frames 100..200 fall in the window");
        for (t, f) in &got {
            let sent = Micros::from(number(f)) * STEP;
            let expected = if sent < 10_000 {
                sent
            } else if sent < 20_000 {
                sent + 2_000
            } else {
                // Frames right after the window queue behind the last delayed one.
                sent.max(19_900 + 2_000)
            };
            assert_eq!(*t, expected, "frame {}", number(f));
        }
        let (tx_got, tx_stats, _) = {
            let plan = FaultPlan::none(5).with_window(FaultWindow {
                from: 10_000,
                until: 20_000,
                kind: FaultKind::Delay(2_000),
                direction: Some(Direction::Rx),
            });
            run(plan, 400, false)
        };
        assert_eq!(tx_stats.tx.delayed, 0, "an Rx window leaves Tx alone");
        assert_eq!(tx_got.len(), 400);
    }

    #[test]
    fn reordered_frames_swap_with_the_next_one() {
        let plan = FaultPlan::none(6).with_tx(FaultRates {
            reorder: 0.05,
            ..rates()
        });
        let (got, stats, _) = run(plan, 4_000, false);
        let seen = numbers(&got);
        let swaps = seen.windows(2).filter(|w| w[0] > w[1]).count() as u64;
        assert!(stats.tx.reordered > 100);
        assert_eq!(swaps, stats.tx.reordered);
        let mut sorted = seen.clone();
        sorted.sort_unstable();
        assert_eq!(sorted, (0..4_000).collect::<Vec<_>>(), "nothing lost");
    }

    #[test]
    fn a_reordered_frame_with_nothing_behind_it_goes_after_the_timeout() {
        let plan = FaultPlan::none(0).with_window(FaultWindow {
            from: 0,
            until: 1,
            kind: FaultKind::Reorder,
            direction: None,
        });
        let (got, stats, _) = run(plan, 1, false);
        assert_eq!(stats.tx.reordered, 1);
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].0, 10_000, "released at the reorder timeout");
    }

    #[test]
    fn corrupted_frames_differ_in_exactly_one_bit() {
        let plan = FaultPlan::none(9).with_rx(FaultRates {
            corrupt: 0.1,
            ..rates()
        });
        let (got, stats, _) = run(plan, 2_000, true);
        assert_eq!(got.len(), 2_000);
        let mut flipped = 0;
        for (k, (_, f)) in got.iter().enumerate() {
            let original = numbered(u32::try_from(k).expect("small"));
            let bits: u32 = original
                .data
                .iter()
                .zip(&f.data)
                .map(|(a, b)| (a ^ b).count_ones())
                .sum();
            assert!(bits <= 1);
            flipped += u64::from(bits);
            assert_eq!(f.id, original.id);
        }
        assert!(stats.rx.corrupted > 100);
        assert_eq!(flipped, stats.rx.corrupted);
    }

    #[test]
    fn bus_off_stops_both_directions_for_its_window() {
        for rx in [false, true] {
            let plan = FaultPlan::none(2).with_window(FaultWindow::bus_off(5_000, 15_000));
            let (got, stats, errors) = run(plan, 300, rx);
            let seen = numbers(&got);
            let expected: Vec<u32> = (0..300).filter(|i| !(50..150).contains(i)).collect();
            assert_eq!(seen, expected);
            let c = if rx { stats.rx } else { stats.tx };
            assert_eq!(c.bus_off_lost, 100);
            assert_eq!(c.delivered, 200);
            assert_eq!(errors, !rx, "sending while bus-off is an error");
            assert!(got.iter().all(|(t, _)| !(5_000..15_000).contains(t)));
        }
    }

    #[test]
    fn delayed_frames_due_inside_a_bus_off_window_are_lost() {
        let plan = FaultPlan::none(2)
            .with_window(FaultWindow {
                from: 0,
                until: 1_000,
                kind: FaultKind::Delay(5_000),
                direction: None,
            })
            .with_window(FaultWindow::bus_off(4_000, 8_000));
        let (got, stats, _) = run(plan, 100, false);
        // Frames 0..10 were delayed into the bus-off window, 10..40 queued behind them, and
        // 40..80 were sent inside it.
        assert_eq!(stats.tx.delayed, 10);
        assert_eq!(stats.tx.bus_off_lost, 10 + 30 + 40);
        assert_eq!(numbers(&got), (80..100).collect::<Vec<_>>());
    }

    #[test]
    fn mixed_rates_add_up() {
        let r = FaultRates {
            drop: 0.05,
            delay: 0.05,
            delay_range: (0, 500),
            duplicate: 0.05,
            reorder: 0.05,
            corrupt: 0.05,
        };
        let (got, stats, _) = run(FaultPlan::none(11).with_tx(r).with_rx(r), 5_000, false);
        let c = stats.tx;
        assert_eq!(c.offered, 5_000);
        assert_eq!(c.delivered, c.offered - c.dropped + c.duplicated);
        assert_eq!(got.len() as u64, c.delivered);
        for n in [c.dropped, c.delayed, c.duplicated, c.reordered, c.corrupted] {
            assert!((180..330).contains(&n), "{c:?}");
        }
    }

    #[test]
    fn bad_plans_are_refused() {
        let too_much = FaultPlan::none(0).with_rx(FaultRates {
            drop: 0.6,
            corrupt: 0.6,
            ..rates()
        });
        assert_eq!(
            too_much.validate(),
            Err(FaultPlanError::Rates(Direction::Rx))
        );
        let negative = FaultPlan::none(0).with_tx(FaultRates {
            drop: -0.1,
            ..rates()
        });
        assert_eq!(
            negative.validate(),
            Err(FaultPlanError::Rates(Direction::Tx))
        );
        let range = FaultPlan::none(0).with_tx(FaultRates {
            delay: 0.1,
            delay_range: (10, 5),
            ..rates()
        });
        assert_eq!(
            range.validate(),
            Err(FaultPlanError::DelayRange(Direction::Tx))
        );
        let window = FaultPlan::none(0).with_window(FaultWindow::bus_off(10, 10));
        assert_eq!(window.validate(), Err(FaultPlanError::Window(0)));
        let bus = InProcessBus::default();
        assert!(FaultyBus::new(bus.endpoint(), window).is_err());
    }
}
