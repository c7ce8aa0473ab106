//! An adversarial host for measuring the executor (feature `adversary`; not for a
//! firmware's real work): it drives the S1 servo executor (600 Hz servo ticks, a 30 Hz
//! frame every 20th, CAN FD) through episodes of hostile host behaviour, one servo tick
//! per [`Adversary::step`]. `no_std` and allocation-free, so that the same stream runs on
//! a workstation (`examples/tick_latency.rs`, `examples/tick_instructions.rs`) and on a
//! microcontroller (`firmware/cortex-m7`).
//!
//! Episodes cycle through these behaviours, each for [`EPISODE_DECISIONS`] decisions:
//!
//! - `Limits`: every frame at a position bound, the bound changing every window;
//! - `Extremes`: `f32::MAX`, just above the range, just below it, frame after frame;
//! - `Mixed`: every frame and dimension drawn from the extremes, the bounds and the range;
//! - `Late`: a third of the chunks come one frame after their handover (stale: the window
//!   falls back to the tail), a sixth never come;
//! - `Rejected`: chunks with NaN or an infinity somewhere, the wrong first frame, a future
//!   or stale sequence number, the wrong episode, or sent twice, between good ones;
//! - `Tail`: the host stops answering: tail fallback, tail exhausted, safe stop; the next
//!   episode (recovery) starts a second later.
//!
//! All but `Tail` end with the host's `EpisodeEnd`. The chunks of `Late`, `Rejected` and
//! `Tail` have the `Mixed` content. Every call of the executor goes through a [`Meter`],
//! told beforehand what kind of call it is, so that a meter can time it, count its
//! instructions or route it through a function of its own.

use crate::{Event, Instant, S1ServoExecutor, SetupError};
use protocol::can::{CanLayout, CanMode};
use protocol::{
    Action, Chunk, EpisodeEnd, EpisodeStart, Intervention, Limits, LoopConfig, Outcome, S1_BUDGET,
    S1_HORIZON, State,
};

/// Servo ticks per second.
pub const SERVO_HZ: u64 = 600;
/// Servo ticks per frame.
pub const RATIO: u16 = 20;
/// Decisions per episode (8 s at n = 6, 30 Hz).
pub const EPISODE_DECISIONS: u32 = 40;
/// Servo ticks of idle between an aborted episode and the next (one second).
pub const RECOVERY_TICKS: u64 = SERVO_HZ;
const N: u32 = S1_BUDGET as u32;

/// The limits of every dimension: range ±3.5, 1 unit/s, 4 units/s², 40 units/s³.
pub fn limits() -> Limits<31> {
    Limits {
        position_min: Action([-3.5; 31]),
        position_max: Action([3.5; 31]),
        velocity_max: Action([1.0; 31]),
        acceleration_max: Action([4.0; 31]),
        jerk_max: Action([40.0; 31]),
    }
}

/// The servo executor the adversary drives: S1 loop, [`limits`], at rest at zero.
pub fn servo_executor() -> Result<S1ServoExecutor, SetupError> {
    S1ServoExecutor::new(
        LoopConfig::S1,
        &limits(),
        &Action([0.0; 31]),
        RATIO,
        CanLayout::S1,
        CanMode::Fd,
    )
}

/// splitmix64: a fixed seed gives the same streams everywhere.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rng(pub u64);

impl Rng {
    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform below `n` (`n > 0`).
    pub fn below(&mut self, n: u64) -> u64 {
        self.next_u64() % n.max(1)
    }

    /// Uniform in `[lo, hi)`.
    pub fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
        let unit = (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
        lo + (hi - lo) * unit
    }
}

/// A host behaviour, one per episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Behaviour {
    /// Every frame at a position bound, the bound changing every window.
    Limits,
    /// `f32::MAX`, just above the range, just below it, frame after frame.
    Extremes,
    /// Every value drawn from the extremes, the bounds and the range.
    Mixed,
    /// Chunks late (stale) or missing.
    Late,
    /// Rejected chunks between good ones.
    Rejected,
    /// The host stops answering: the tail runs out.
    Tail,
}

/// The behaviours in the order the episodes cycle through them.
pub const BEHAVIOURS: [Behaviour; 6] = [
    Behaviour::Limits,
    Behaviour::Extremes,
    Behaviour::Mixed,
    Behaviour::Late,
    Behaviour::Rejected,
    Behaviour::Tail,
];

/// Frames of chunk `seq` (first frame `seq·n`) for `behaviour`.
pub fn frames(behaviour: Behaviour, seq: u32, rng: &mut Rng) -> [Action<31>; S1_HORIZON] {
    let l = limits();
    let (lo, hi) = (l.position_min.0[0], l.position_max.0[0]);
    let mut frames = [Action([0.0; 31]); S1_HORIZON];
    for (i, f) in (0u32..).zip(frames.iter_mut()) {
        let t = seq.saturating_mul(N).saturating_add(i);
        for x in f.0.iter_mut() {
            *x = match behaviour {
                Behaviour::Limits => {
                    if (t / N).is_multiple_of(2) {
                        hi
                    } else {
                        lo
                    }
                }
                Behaviour::Extremes => match t % 3 {
                    0 => f32::MAX,
                    1 => hi + 0.1,
                    _ => lo - 0.1,
                },
                _ => match rng.below(8) {
                    0 => f32::MAX,
                    1 => -f32::MAX,
                    2 => hi + 0.1,
                    3 => lo - 0.1,
                    4 => hi,
                    5 => lo,
                    _ => rng.uniform(lo, hi),
                },
            };
        }
    }
    frames
}

/// What kind of executor call a [`Meter`] is asked to measure.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Call {
    /// A servo tick that issues no frame.
    ServoTick,
    /// A servo tick that steps a frame (not a decision frame).
    FrameTick,
    /// A servo tick on a decision frame, which plans a whole window through the limiter.
    DecisionTick,
    /// `on_chunk`.
    OnChunk,
}

/// Measures the executor's calls.
pub trait Meter {
    /// Runs `f`, the call of kind `call`, measuring it.
    fn measure<T>(&mut self, call: Call, f: impl FnOnce() -> T) -> T;
}

/// A meter that measures nothing.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoMeter;

impl Meter for NoMeter {
    fn measure<T>(&mut self, _call: Call, f: impl FnOnce() -> T) -> T {
        f()
    }
}

/// How a chunk on its way was damaged.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Damage {
    None,
    Value {
        frame: usize,
        dim: usize,
        value: f32,
    },
    FirstFrame,
    FutureSeq,
    StaleSeq(u32),
    Episode,
}

/// A chunk on its way: when it arrives, and how to build it (its frames come from its own
/// seed, so a copy and its damaged twin agree).
#[derive(Debug, Clone, Copy, PartialEq)]
struct InFlight {
    due: u64,
    episode: u32,
    seq: u32,
    first_frame: u32,
    behaviour: Behaviour,
    seed: u64,
    damage: Damage,
}

impl InFlight {
    fn chunk(&self) -> Chunk<31, S1_HORIZON> {
        let mut chunk = Chunk {
            episode: self.episode,
            seq: self.seq,
            first_frame: self.first_frame,
            frames: frames(self.behaviour, self.seq, &mut Rng(self.seed)),
            intervention: Intervention::None,
        };
        match self.damage {
            Damage::None => {}
            Damage::Value { frame, dim, value } => {
                if let Some(x) = chunk.frames.get_mut(frame).and_then(|f| f.0.get_mut(dim)) {
                    *x = value;
                }
            }
            Damage::FirstFrame => chunk.first_frame = chunk.first_frame.wrapping_add(1),
            Damage::FutureSeq => chunk.seq = chunk.seq.wrapping_add(1),
            Damage::StaleSeq(back) => chunk.seq = chunk.seq.saturating_sub(back),
            Damage::Episode => chunk.episode = chunk.episode.wrapping_add(1),
        }
        chunk
    }
}

/// Chunks on their way at once, at most: a request's good copy, a damaged one and a
/// duplicate, for two requests.
const IN_FLIGHT: usize = 8;

/// What the adversary did so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Tally {
    /// Servo ticks run.
    pub ticks: u64,
    /// Episodes started.
    pub episodes: u32,
    /// Episodes of each behaviour, in the order of [`BEHAVIOURS`].
    pub seen: [u32; 6],
    /// Ticks whose kind ([`Call`]) was told the meter wrongly (must stay zero).
    pub mispredicted: u32,
    /// Chunks that found no room on their way (must stay zero).
    pub lost: u32,
    /// A digest of the bits of every servo setpoint issued, in order (FNV-1a's fold,
    /// from zero): two runs with the same digest issued, with near certainty, the same
    /// setpoints bitwise.
    pub setpoints: u64,
}

/// The seed of the adversarial stream that the examples, benchmarks and the Cortex-M7
/// firmware run.
pub const SEED: u64 = 0x5EED_0F7A_11ED;

/// Folds the bits of `setpoint` into the FNV-1a digest `digest`.
fn fold_setpoint(digest: u64, setpoint: &Action<31>) -> u64 {
    setpoint
        .0
        .iter()
        .flat_map(|x| x.to_bits().to_le_bytes())
        .fold(digest, |h, byte| {
            (h ^ u64::from(byte)).wrapping_mul(0x0000_0100_0000_01B3)
        })
}

/// The adversarial host.
#[derive(Debug, Clone)]
pub struct Adversary {
    rng: Rng,
    episode: u32,
    behaviour_at: usize,
    start_at: Option<u64>,
    in_flight: heapless::Deque<InFlight, IN_FLIGHT>,
    state: State<64>,
    tally: Tally,
}

impl Adversary {
    /// A host with the given seed, to drive a fresh [`servo_executor`] from its first tick.
    pub fn new(seed: u64) -> Self {
        Self {
            rng: Rng(seed),
            episode: 0,
            behaviour_at: 0,
            start_at: Some(0),
            in_flight: heapless::Deque::new(),
            state: State([0.0; 64]),
            tally: Tally::default(),
        }
    }

    /// What the adversary did so far.
    pub fn tally(&self) -> &Tally {
        &self.tally
    }

    /// One servo tick: the host's side first (episode start, chunks that are due), then
    /// the tick, then the host's answer to what the tick sent.
    pub fn step<M: Meter>(&mut self, servo: &mut S1ServoExecutor, meter: &mut M) {
        let tick = self.tally.ticks;
        self.tally.ticks = tick.saturating_add(1);
        if self.start_at.is_some_and(|at| tick >= at) {
            self.start_at = None;
            self.episode = self.episode.wrapping_add(1);
            self.tally.episodes = self.tally.episodes.saturating_add(1);
            self.behaviour_at = (self.behaviour_at + 1) % BEHAVIOURS.len();
            if let Some(n) = self.tally.seen.get_mut(self.behaviour_at) {
                *n = n.saturating_add(1);
            }
            self.in_flight.clear();
            let episode = self.episode;
            // Refused only while this episode runs, which it does not.
            let _ = servo.frames_mut().start_episode(&EpisodeStart { episode });
        }
        while self.in_flight.front().is_some_and(|c| c.due <= tick) {
            if let Some(c) = self.in_flight.pop_front() {
                let chunk = c.chunk();
                let accepted = meter.measure(Call::OnChunk, || servo.frames_mut().on_chunk(&chunk));
                core::hint::black_box(accepted.is_ok());
            }
        }

        let frames = servo.frames();
        let boundary = tick.is_multiple_of(u64::from(RATIO));
        let decision = boundary
            && frames.phase() == crate::Phase::Running
            && frames.next_episode_frame().is_multiple_of(N);
        let call = match (boundary, decision) {
            (true, true) => Call::DecisionTick,
            (true, false) => Call::FrameTick,
            _ => Call::ServoTick,
        };
        let now = Instant::from_micros(tick.saturating_mul(1_000_000) / SERVO_HZ);
        let state = self.state;
        let out = meter.measure(call, || servo.tick(now, &state));
        core::hint::black_box(out.can_frames.first());
        if let Some(setpoint) = out.setpoint {
            self.tally.setpoints = fold_setpoint(self.tally.setpoints, setpoint);
        }
        let issued = out.frame;
        let was_decision =
            issued.is_some_and(|f| f.episode_frame.is_some_and(|t| t.is_multiple_of(N)));
        let mut request = None;
        let mut aborted = false;
        for e in out.events {
            match e {
                Event::ChunkRequest(r) => request = Some((r.seq, r.frame)),
                Event::EpisodeEnd(_) => aborted = true,
                _ => {}
            }
        }
        if (issued.is_some(), was_decision) != (boundary, decision) {
            self.tally.mispredicted = self.tally.mispredicted.saturating_add(1);
        }
        if aborted {
            self.start_at = Some(tick.saturating_add(RECOVERY_TICKS));
            return;
        }
        let Some((seq, frame)) = request else {
            return;
        };
        let behaviour = BEHAVIOURS
            .get(self.behaviour_at)
            .copied()
            .unwrap_or(Behaviour::Mixed);
        if seq >= EPISODE_DECISIONS && behaviour != Behaviour::Tail {
            let end = EpisodeEnd {
                episode: self.episode,
                frame,
                outcome: Outcome::Success,
            };
            let _ = servo.frames_mut().end_episode(&end);
            self.start_at = Some(tick.saturating_add(1));
            return;
        }
        self.answer(tick, seq, frame, behaviour);
    }

    /// Sends the chunk for request `seq` (or not), as `behaviour` does.
    fn answer(&mut self, tick: u64, seq: u32, frame: u32, behaviour: Behaviour) {
        let good = InFlight {
            due: tick.saturating_add(1),
            episode: self.episode,
            seq,
            first_frame: frame,
            behaviour,
            seed: self.rng.next_u64(),
            damage: Damage::None,
        };
        // Servo ticks to the handover of this chunk: n frames of `RATIO` ticks.
        let handover = tick.saturating_add(u64::from(N) * u64::from(RATIO));
        match behaviour {
            Behaviour::Late => match self.rng.below(6) {
                0 | 1 => self.send(InFlight {
                    due: handover.saturating_add(u64::from(RATIO)),
                    ..good
                }),
                2 => {}
                _ => self.send(good),
            },
            Behaviour::Rejected => {
                let (frame, dim) = (self.rng.below(32) as usize, self.rng.below(31) as usize);
                let damage = match self.rng.below(8) {
                    0 => Damage::Value {
                        frame,
                        dim,
                        value: f32::NAN,
                    },
                    1 => Damage::Value {
                        frame,
                        dim,
                        value: f32::NEG_INFINITY,
                    },
                    2 => Damage::FirstFrame,
                    3 => Damage::FutureSeq,
                    4 => Damage::StaleSeq(1 + self.rng.below(3) as u32),
                    5 => Damage::Episode,
                    6 => {
                        // A duplicate: the good chunk twice.
                        self.send(good);
                        Damage::None
                    }
                    _ => Damage::None,
                };
                self.send(InFlight { damage, ..good });
                if damage != Damage::None {
                    self.send(InFlight {
                        due: tick.saturating_add(2),
                        ..good
                    });
                }
            }
            // Answers the first decisions, then stops: the tail runs out.
            Behaviour::Tail => {
                if seq < 4 {
                    self.send(good);
                }
            }
            _ => self.send(good),
        }
    }

    fn send(&mut self, chunk: InFlight) {
        if self.in_flight.push_back(chunk).is_err() {
            self.tally.lost = self.tally.lost.saturating_add(1);
        }
    }
}
