//! Tick latency of the S1 servo executor (600 Hz servo ticks, a 30 Hz frame every 20th,
//! CAN FD packing) under the adversarial host of `firmware_core::adversary`: prints the
//! maximum, the 99.9th percentile, the median and the mean time of a tick, over all ticks,
//! over the ticks that step a frame and over the decision frames (which plan a whole
//! window through the limiter), and of `on_chunk`.
//!
//! ```sh
//! cargo run --release -p firmware-core --example tick_latency            # 10^6 ticks
//! cargo run --release -p firmware-core --example tick_latency -- 200000  # fewer
//! cargo run --release -p firmware-core --example tick_latency -- 200000 --json
//! ```
//!
//! Each time is taken twice: wall-clock, and (on Unix) the thread's CPU time, which leaves
//! out the time the thread was preempted: on a loaded machine the wall-clock maximum is the
//! scheduler's, the CPU-time one the executor's. The timing is printed, not checked: it is
//! the machine's; `cargo xtask bench-compare executor` sets it next to Ruckig's, measured
//! in the same run. The run checks that every behaviour really happened (late chunks, every
//! kind of reject, safe stops, clamps). With `--json` the last line is the summary as a
//! JSON object (CPU times in nanoseconds), for `bench-compare`.
#![allow(missing_docs, clippy::unwrap_used, clippy::indexing_slicing)]

use firmware_core::adversary::{self, Adversary, Call, Meter};
use std::time::Instant as Wall;

const DEFAULT_TICKS: u64 = 1_000_000;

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

/// Times every call, sorted by kind.
#[derive(Default)]
struct Timer {
    all: Times,
    frame_ticks: Times,
    decision_ticks: Times,
    chunk_calls: Times,
}

impl Meter for Timer {
    fn measure<T>(&mut self, call: Call, f: impl FnOnce() -> T) -> T {
        let cpu = thread_cpu_ns();
        let wall = Wall::now();
        let out = f();
        let wall = u32::try_from(wall.elapsed().as_nanos()).unwrap_or(u32::MAX);
        let cpu = u32::try_from(thread_cpu_ns().saturating_sub(cpu)).unwrap_or(u32::MAX);
        let took = (wall, cpu);
        match call {
            Call::OnChunk => self.chunk_calls.push(took),
            Call::ServoTick => self.all.push(took),
            Call::FrameTick => {
                self.all.push(took);
                self.frame_ticks.push(took);
            }
            Call::DecisionTick => {
                self.all.push(took);
                self.frame_ticks.push(took);
                self.decision_ticks.push(took);
            }
        }
        out
    }
}

/// The smallest time that at least 99.9 % of a sorted sample does not exceed.
fn p999(sorted: &[u32]) -> u32 {
    sorted[(sorted.len() * 999).div_ceil(1000).saturating_sub(1)]
}

/// Summary of a sample of times in nanoseconds.
fn summary(name: &str, times: &mut [u32]) {
    if times.is_empty() {
        println!("{name:<29} no samples");
        return;
    }
    times.sort_unstable();
    let n = times.len();
    let mean = times.iter().map(|&t| u64::from(t)).sum::<u64>() / n as u64;
    let us = |ns: u32| f64::from(ns) / 1000.0;
    println!(
        "{name:<29} {n:>8} samples  max {:>9.1} µs  p99.9 {:>8.1} µs  p50 {:>7.2} µs  mean {:>7.2} µs",
        us(times[n - 1]),
        us(p999(times)),
        us(times[n / 2]),
        mean as f64 / 1000.0
    );
}

/// `{"max": .., "p999": .., "p50": ..}` of a sorted sample, nanoseconds.
fn json_of(sorted: &[u32]) -> String {
    match sorted.last() {
        None => "null".to_owned(),
        Some(max) => format!(
            "{{\"max\": {max}, \"p999\": {}, \"p50\": {}, \"samples\": {}}}",
            p999(sorted),
            sorted[sorted.len() / 2],
            sorted.len()
        ),
    }
}

fn main() {
    let mut args = std::env::args().skip(1);
    let mut ticks = DEFAULT_TICKS;
    let mut json = false;
    for arg in args.by_ref() {
        match arg.as_str() {
            "--json" => json = true,
            n => ticks = n.parse().expect("the tick count is a positive integer"),
        }
    }
    let mut servo = adversary::servo_executor().unwrap();
    let mut host = Adversary::new(adversary::SEED);
    let mut timer = Timer::default();
    for _ in 0..ticks {
        host.step(&mut servo, &mut timer);
    }

    let c = *servo.frames().counters();
    let tally = *host.tally();
    println!(
        "{ticks} servo ticks ({} frames, {} episodes) of the S1 servo executor, 31 dims, CAN FD",
        c.frames, tally.episodes
    );
    timer.all.print("tick");
    timer.frame_ticks.print("tick, frame step");
    timer.decision_ticks.print("tick, decision frame");
    timer.chunk_calls.print("on_chunk");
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
    assert_eq!(
        tally.mispredicted, 0,
        "a tick's kind was told the meter wrongly"
    );
    assert_eq!(tally.lost, 0, "a chunk found no room on its way");
    // The behaviours all happened (with the default tick count each runs many times).
    if ticks >= DEFAULT_TICKS / 10 {
        assert!(
            tally.seen.iter().all(|&n| n > 0),
            "behaviours seen: {:?}",
            tally.seen
        );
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
    if json {
        println!(
            "{{\"side\": \"executor\", \"ticks\": {ticks}, \"cpu_ns\": {{\"tick\": {}, \
             \"frame_tick\": {}, \"decision_tick\": {}}}}}",
            json_of(&timer.all.cpu),
            json_of(&timer.frame_ticks.cpu),
            json_of(&timer.decision_ticks.cpu)
        );
    }
}
