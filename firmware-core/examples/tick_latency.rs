//! Tick latency of the S1 servo executor (600 Hz servo ticks, a 30 Hz frame every 20th,
//! CAN FD packing) under adversarial chunk streams: prints the maximum and the 99.9th
//! percentile of the wall time of a tick, over all ticks, over the ticks that step a frame
//! and over the decision frames (which plan a whole window through the limiter), and of
//! `on_chunk`.
//!
//! ```sh
//! cargo run --release -p firmware-core --example tick_latency            # 10^6 ticks
//! cargo run --release -p firmware-core --example tick_latency -- 200000  # fewer
//! ```
//!
//! Episodes cycle through these host behaviours, each for `EPISODE_DECISIONS` decisions:
//!
//! - `limits`: every frame at a position bound, the bound changing every window;
//! - `extremes`: `f32::MAX`, just above the range, just below it, frame after frame: the
//!   limiter's costliest stream (see `benches/executor.rs`);
//! - `mixed`: every frame and dimension drawn from the extremes, the bounds and the range;
//! - `late`: a third of the chunks come one frame after their handover (stale: the window
//!   falls back to the tail), a sixth never come;
//! - `rejected`: chunks with NaN or an infinity somewhere, the wrong first frame, a future
//!   or stale sequence number, the wrong episode, or sent twice, between good ones;
//! - `tail`: the host stops answering: tail fallback, tail exhausted, safe stop; the next
//!   episode (recovery) starts a second later.
//!
//! All but `tail` end with the host's `EpisodeEnd`. The chunks of `late`, `rejected` and
//! `tail` have the `mixed` content.
//!
//! Each time is taken twice: wall-clock, and (on Unix) the thread's CPU time, which leaves
//! out the time the thread was preempted: on a loaded machine the wall-clock maximum is the
//! scheduler's, the CPU-time one the executor's. The timing is printed, not checked; the
//! run checks that every behaviour really happened (late chunks, every kind of reject, safe
//! stops, clamps).
#![allow(missing_docs, clippy::unwrap_used, clippy::indexing_slicing)]

use firmware_core::{Event, Instant, S1ServoExecutor};
use protocol::can::{CanLayout, CanMode};
use protocol::{
    Action, Chunk, EpisodeEnd, EpisodeStart, Intervention, Limits, LoopConfig, Outcome, S1_BUDGET,
    S1_HORIZON, State,
};
use std::collections::VecDeque;
use std::time::Instant as Wall;

const SERVO_HZ: u64 = 600;
const RATIO: u16 = 20;
const DEFAULT_TICKS: u64 = 1_000_000;
/// Decisions per episode (8 s at n = 6, 30 Hz).
const EPISODE_DECISIONS: u32 = 40;
/// Servo ticks of idle between an aborted episode and the next (one second).
const RECOVERY_TICKS: u64 = SERVO_HZ;
const N: u32 = S1_BUDGET as u32;

fn limits() -> Limits<31> {
    Limits {
        position_min: Action([-3.5; 31]),
        position_max: Action([3.5; 31]),
        velocity_max: Action([1.0; 31]),
        acceleration_max: Action([4.0; 31]),
        jerk_max: Action([40.0; 31]),
    }
}

/// splitmix64: a fixed seed, so every run sends the same streams.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn below(&mut self, n: u64) -> u64 {
        self.next() % n
    }

    /// Uniform in `[lo, hi)`.
    fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
        let unit = (self.next() >> 40) as f32 / (1u64 << 24) as f32;
        lo + (hi - lo) * unit
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Behaviour {
    Limits,
    Extremes,
    Mixed,
    Late,
    Rejected,
    Tail,
}

const BEHAVIOURS: [Behaviour; 6] = [
    Behaviour::Limits,
    Behaviour::Extremes,
    Behaviour::Mixed,
    Behaviour::Late,
    Behaviour::Rejected,
    Behaviour::Tail,
];

/// Frames of chunk `seq` (first frame `seq·n`) for `behaviour`.
fn frames(behaviour: Behaviour, seq: u32, rng: &mut Rng) -> [Action<31>; S1_HORIZON] {
    let l = limits();
    let (lo, hi) = (l.position_min.0[0], l.position_max.0[0]);
    let mut frames = [Action([0.0; 31]); S1_HORIZON];
    for (i, f) in (0u32..).zip(frames.iter_mut()) {
        let t = seq * N + i;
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

/// CPU time of this thread, nanoseconds.
#[cfg(unix)]
fn thread_cpu_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec for the call to fill in.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return 0;
    }
    let secs = u64::try_from(ts.tv_sec).unwrap_or(0);
    let nanos = u64::try_from(ts.tv_nsec).unwrap_or(0);
    secs.saturating_mul(1_000_000_000).saturating_add(nanos)
}

/// Without a thread CPU clock: no CPU-time column.
#[cfg(not(unix))]
fn thread_cpu_ns() -> u64 {
    0
}

/// Wall and CPU times of one kind of call, nanoseconds.
#[derive(Default)]
struct Times {
    wall: Vec<u32>,
    cpu: Vec<u32>,
}

impl Times {
    fn push(&mut self, (wall, cpu): (u32, u32)) {
        self.wall.push(wall);
        self.cpu.push(cpu);
    }

    fn print(&mut self, name: &str) {
        summary(&format!("{name} (wall)"), &mut self.wall);
        if cfg!(unix) {
            summary(&format!("{name} (CPU)"), &mut self.cpu);
        }
    }
}

/// Times `f`: wall-clock and thread CPU nanoseconds.
fn timed<T>(f: impl FnOnce() -> T) -> (T, (u32, u32)) {
    let cpu = thread_cpu_ns();
    let wall = Wall::now();
    let out = f();
    let wall = u32::try_from(wall.elapsed().as_nanos()).unwrap_or(u32::MAX);
    let cpu = u32::try_from(thread_cpu_ns().saturating_sub(cpu)).unwrap_or(u32::MAX);
    (out, (wall, cpu))
}

/// Summary of a sample of times in nanoseconds.
fn summary(name: &str, times: &mut [u32]) {
    if times.is_empty() {
        println!("{name:<29} no samples");
        return;
    }
    times.sort_unstable();
    let n = times.len();
    // The smallest time that at least 99.9 % of the sample does not exceed.
    let p999 = times[(n * 999).div_ceil(1000).saturating_sub(1)];
    let p50 = times[n / 2];
    let mean = times.iter().map(|&t| u64::from(t)).sum::<u64>() / n as u64;
    let us = |ns: u32| f64::from(ns) / 1000.0;
    println!(
        "{name:<29} {n:>8} samples  max {:>9.1} µs  p99.9 {:>8.1} µs  p50 {:>7.2} µs  mean {:>7.2} µs",
        us(times[n - 1]),
        us(p999),
        us(p50),
        mean as f64 / 1000.0
    );
}

fn main() {
    let ticks: u64 = match std::env::args().nth(1) {
        Some(arg) => arg.parse().expect("the tick count is a positive integer"),
        None => DEFAULT_TICKS,
    };
    let mut servo = S1ServoExecutor::new(
        LoopConfig::S1,
        &limits(),
        &Action([0.0; 31]),
        RATIO,
        CanLayout::S1,
        CanMode::Fd,
    )
    .unwrap();
    let state = State([0.0; 64]);
    let mut rng = Rng(0x5EED_0F7A_11ED);

    let mut all = Times::default();
    let mut frame_ticks = Times::default();
    let mut decision_ticks = Times::default();
    let mut chunk_calls = Times::default();
    let mut seen = [0u32; BEHAVIOURS.len()];

    // Host state: the episode, its behaviour, and chunks on their way (tick due, chunk).
    let mut episode = 0u32;
    let mut behaviour_at = 0usize;
    let mut in_flight: VecDeque<(u64, Chunk<31, S1_HORIZON>)> = VecDeque::new();
    let mut start_at = Some(0u64);
    let mut episodes = 0u32;

    for tick in 0..ticks {
        // Host side first: start an episode, deliver chunks that are due.
        if start_at.is_some_and(|at| tick >= at) {
            start_at = None;
            episode += 1;
            episodes += 1;
            behaviour_at = (behaviour_at + 1) % BEHAVIOURS.len();
            seen[behaviour_at] += 1;
            in_flight.clear();
            servo
                .frames_mut()
                .start_episode(&EpisodeStart { episode })
                .unwrap();
        }
        while in_flight.front().is_some_and(|(at, _)| *at <= tick) {
            let (_, chunk) = in_flight.pop_front().unwrap();
            let (outcome, took) = timed(|| servo.frames_mut().on_chunk(&chunk).is_ok());
            chunk_calls.push(took);
            std::hint::black_box(outcome);
        }

        let now = Instant::from_micros(tick * 1_000_000 / SERVO_HZ);
        let (out, took) = timed(|| servo.tick(now, &state));
        all.push(took);
        std::hint::black_box(out.can_frames.first());
        let Some(issued) = out.frame else { continue };
        frame_ticks.push(took);
        if issued.episode_frame.is_some_and(|f| f.is_multiple_of(N)) {
            decision_ticks.push(took);
        }
        let behaviour = BEHAVIOURS[behaviour_at];
        let mut request = None;
        let mut aborted = false;
        for e in out.events {
            match e {
                Event::ChunkRequest(r) => request = Some((r.seq, r.frame)),
                Event::EpisodeEnd(_) => aborted = true,
                _ => {}
            }
        }
        if aborted {
            start_at = Some(tick + RECOVERY_TICKS);
            continue;
        }
        let Some((seq, frame)) = request else {
            continue;
        };
        if seq >= EPISODE_DECISIONS && behaviour != Behaviour::Tail {
            servo
                .frames_mut()
                .end_episode(&EpisodeEnd {
                    episode,
                    frame,
                    outcome: Outcome::Success,
                })
                .unwrap();
            start_at = Some(tick + 1);
            continue;
        }
        let chunk = Chunk {
            episode,
            seq,
            first_frame: frame,
            frames: frames(behaviour, seq, &mut rng),
            intervention: Intervention::None,
        };
        // Servo ticks to the handover of this chunk: n frames of `RATIO` ticks.
        let handover = tick + u64::from(N) * u64::from(RATIO);
        match behaviour {
            Behaviour::Late => match rng.below(6) {
                0 | 1 => in_flight.push_back((handover + u64::from(RATIO), chunk)),
                2 => {}
                _ => in_flight.push_back((tick + 1, chunk)),
            },
            Behaviour::Rejected => {
                let mut bad = chunk;
                match rng.below(8) {
                    0 => bad.frames[rng.below(32) as usize].0[rng.below(31) as usize] = f32::NAN,
                    1 => {
                        bad.frames[rng.below(32) as usize].0[rng.below(31) as usize] =
                            f32::NEG_INFINITY
                    }
                    2 => bad.first_frame += 1,
                    3 => bad.seq += 1,
                    4 => bad.seq = seq.saturating_sub(1 + rng.below(3) as u32),
                    5 => bad.episode = episode + 1,
                    // A duplicate: the good chunk twice.
                    6 => in_flight.push_back((tick + 1, chunk)),
                    _ => {}
                }
                in_flight.push_back((tick + 1, bad));
                if bad != chunk {
                    in_flight.push_back((tick + 2, chunk));
                }
            }
            Behaviour::Tail => {
                // Answers the first decisions, then stops: the tail runs out.
                if seq < 4 {
                    in_flight.push_back((tick + 1, chunk));
                }
            }
            _ => in_flight.push_back((tick + 1, chunk)),
        }
    }

    let c = *servo.frames().counters();
    println!(
        "{ticks} servo ticks ({} frames, {episodes} episodes) of the S1 servo executor, \
         31 dims, CAN FD",
        c.frames
    );
    all.print("tick");
    frame_ticks.print("tick, frame step");
    decision_ticks.print("tick, decision frame");
    chunk_calls.print("on_chunk");
    println!(
        "handovers {}, late {}, rejected {} (non-finite {}, stale {}, future {}, duplicate {}, \
         wrong first frame {}, wrong episode {}), safe stops {}, frame clamps {}, servo clamps \
         {}, CAN channels saturated {}, overruns {}",
        c.handovers,
        c.late_chunks,
        c.rejected_chunks,
        c.rejects.non_finite,
        c.rejects.stale,
        c.rejects.future_seq,
        c.rejects.duplicate,
        c.rejects.wrong_first_frame,
        c.rejects.wrong_episode,
        c.safe_stops,
        c.clamps.total(),
        c.servo_clamps.total(),
        c.can_saturated,
        c.overruns
    );
    // The behaviours all happened (with the default tick count each runs many times).
    if ticks >= DEFAULT_TICKS / 10 {
        assert!(seen.iter().all(|&n| n > 0), "behaviours seen: {seen:?}");
        let r = c.rejects;
        for (what, n) in [
            ("late chunks", c.late_chunks),
            ("safe stops", c.safe_stops),
            ("non-finite rejects", r.non_finite),
            ("stale rejects", r.stale),
            ("future rejects", r.future_seq),
            ("duplicate rejects", r.duplicate),
            ("first-frame rejects", r.wrong_first_frame),
            ("episode rejects", r.wrong_episode),
            ("clamps", c.clamps.total()),
        ] {
            assert!(n > 0, "no {what}");
        }
        assert_eq!(c.can_errors, 0);
        assert_eq!(c.events_dropped, 0);
    }
}
