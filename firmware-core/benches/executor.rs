//! Per-tick cost of the executor on the S1 platform (31 dims).
//!
//! `executor/tick`: one frame at 30 Hz with the limiter on, chunks arriving on time.
//! `executor/servo_tick`: one servo tick at 600 Hz: B-spline interpolation, servo-rate
//! limiter and CAN FD packing (a frame step every 20th tick).
//!
//! `executor/tick_clamping` and `executor/servo_tick_clamping`: the same ticks with every
//! dimension of every frame clamped. A command the limiter can issue as it is takes the
//! fast path (a few comparisons); any other takes the slow path, whose cost is in its
//! braking reaches. The chunk stream here repeats `f32::MAX`, `position_max + 0.1`,
//! `position_min - 0.1` frame after frame: found as the costliest periodic stream for the
//! bisecting limiter this crate had before (`src/reference.rs`), whose reaches bisected
//! over as many steps as the error against the command needed to brake; it is still the
//! adversarial host's costliest (`src/adversary.rs`, the `Extremes` episodes hold the
//! worst decision frames of `examples/tick_instructions.rs`). It keeps every dimension at or
//! near the velocity limit, with acceleration, jerk and position clamps in between. Before
//! timing, the benchmark checks from the `ExecReport`s that each window clamped all 31
//! dimensions on all 6 frames (a step counts at most one clamp per dimension), that
//! velocity, acceleration, jerk and position clamps all occur, and that every dimension
//! moves alike; for the servo stage also that every dimension's setpoints reach the
//! velocity limit. After timing it checks that every window of the timed run was clamped
//! throughout.
//!
//! `executor/decision_frame_clamping`: only the decision frames of that stream (each plans
//! a window of 6 frames through the limiter), timed one by one. Its peer, Ruckig computing
//! a whole trajectory for the same machine, runs in `cargo xtask bench-compare executor`,
//! which times both in one run.
#![allow(missing_docs, clippy::unwrap_used)]

use criterion::{Criterion, criterion_group, criterion_main};
use firmware_core::{Event, Instant, S1Executor, S1ServoExecutor};
use protocol::can::{CanLayout, CanMode};
use protocol::{
    Action, Chunk, EpisodeStart, ExecReport, Intervention, Limits, LoopConfig, S1_BUDGET, State,
};
use std::hint::black_box;

const PERIOD: usize = 10;
const DIMS: u32 = 31;
/// Clamps in a window clamped on every dimension of every frame.
const FULL_WINDOW: u32 = DIMS * S1_BUDGET as u32;

fn limits() -> Limits<31> {
    Limits {
        position_min: Action([-3.5; 31]),
        position_max: Action([3.5; 31]),
        velocity_max: Action([1.0; 31]),
        acceleration_max: Action([4.0; 31]),
        jerk_max: Action([40.0; 31]),
    }
}

/// Chunks of a motion periodic over `PERIOD` decisions, inside the limits.
fn templates() -> Vec<Chunk<31, 32>> {
    (0..PERIOD)
        .map(|k| {
            let mut frames = [Action([0.0; 31]); 32];
            for (i, f) in frames.iter_mut().enumerate() {
                let t = (k * 6 + i) as f64 / 30.0;
                for (d, x) in f.0.iter_mut().enumerate() {
                    let phase = d as f64 * 0.2;
                    *x = (0.1 * (1.0 - (std::f64::consts::PI * t + phase).cos())) as f32;
                }
            }
            Chunk {
                episode: 1,
                seq: 0,
                first_frame: 0,
                frames,
                intervention: Intervention::None,
            }
        })
        .collect()
}

fn offer(templates: &[Chunk<31, 32>], seq: u32, frame: u32) -> Chunk<31, 32> {
    let mut c = templates[seq as usize % PERIOD];
    c.seq = seq;
    c.first_frame = frame;
    c
}

/// The costliest command of episode frame `frame` (see the module comment), every dim alike.
fn extreme(frame: u32) -> f32 {
    let l = limits();
    match frame % 3 {
        0 => f32::MAX,
        1 => l.position_max.0[0] + 0.1,
        _ => l.position_min.0[0] - 0.1,
    }
}

/// The chunk of decision `seq`, first frame `frame`, of the costliest stream: consecutive
/// chunks agree, so the limiter sees the stream whatever the handover.
fn extreme_chunk(seq: u32, frame: u32) -> Chunk<31, 32> {
    let mut frames = [Action([0.0; 31]); 32];
    for (i, f) in (0u32..).zip(frames.iter_mut()) {
        *f = Action([extreme(frame + i); 31]);
    }
    Chunk {
        episode: 1,
        seq,
        first_frame: frame,
        frames,
        intervention: Intervention::None,
    }
}

fn chunk_request<const S: usize, const N: usize>(events: &[Event<31, S, N>]) -> Option<(u32, u32)> {
    events.iter().find_map(|e| match e {
        Event::ChunkRequest(r) => Some((r.seq, r.frame)),
        _ => None,
    })
}

/// What the check before timing saw.
#[derive(Default)]
struct Seen {
    reports: u32,
    kinds: [u32; 4],
}

impl Seen {
    /// Checks one window's report: every dim of every frame clamped, every dim alike.
    fn report(&mut self, r: &ExecReport<31, 6>) {
        let c = r.clamps;
        let total = u32::from(c.position + c.velocity + c.acceleration + c.jerk);
        assert_eq!(
            total, FULL_WINDOW,
            "window {} not clamped throughout",
            r.seq
        );
        assert!(!r.flags.late && !r.flags.rejected, "window {}", r.seq);
        for a in &r.issued {
            assert!(a.0.iter().all(|&x| x == a.0[0]), "dims differ: {a:?}");
        }
        for (k, n) in self
            .kinds
            .iter_mut()
            .zip([c.velocity, c.acceleration, c.jerk, c.position])
        {
            *k += u32::from(n);
        }
        self.reports += 1;
    }

    fn check(&self, what: &str) {
        assert!(self.reports >= 50, "{what}: {} reports", self.reports);
        let [v, a, j, p] = self.kinds;
        assert!(
            v > 0 && a > 0 && j > 0 && p > 0,
            "{what}: clamps v{v} a{a} j{j} p{p}"
        );
        eprintln!(
            "{what}: {} windows clamped on all dims and frames; velocity {v}, acceleration \
             {a}, jerk {j}, position {p} clamps",
            self.reports
        );
    }
}

fn bench(c: &mut Criterion) {
    let templates = templates();
    let state = State([0.0; 64]);

    let mut exec = S1Executor::new(LoopConfig::S1, &limits(), &Action([0.0; 31])).unwrap();
    exec.start_episode(&EpisodeStart { episode: 1 }).unwrap();
    let mut frame = 0u64;
    c.bench_function("executor/tick", |b| {
        b.iter(|| {
            let now = Instant::from_micros(frame * 1_000_000 / 30);
            frame += 1;
            let out = exec.tick(black_box(now), &state);
            let request = chunk_request(out.events);
            black_box(out.issued);
            if let Some((seq, at)) = request {
                exec.on_chunk(&offer(&templates, seq, at)).unwrap();
            }
        })
    });
    let counters = exec.counters();
    assert_eq!(counters.late_chunks, 0);
    eprintln!(
        "executor/tick: {} frames, {} clamps (start-up only)",
        counters.frames,
        counters.clamps.total()
    );

    let mut exec = S1Executor::new(LoopConfig::S1, &limits(), &Action([0.0; 31])).unwrap();
    exec.start_episode(&EpisodeStart { episode: 1 }).unwrap();
    let mut seen = Seen::default();
    for _ in 0..600 {
        exec.step_frame(&state);
        for e in exec.events() {
            if let Event::ExecReport(r) = e {
                seen.report(r);
            }
        }
        if let Some((seq, at)) = chunk_request(exec.events()) {
            exec.on_chunk(&extreme_chunk(seq, at)).unwrap();
        }
    }
    seen.check("executor/tick_clamping check");
    let mut frame = 0u64;
    c.bench_function("executor/tick_clamping", |b| {
        b.iter(|| {
            let now = Instant::from_micros(frame * 1_000_000 / 30);
            frame += 1;
            let out = exec.tick(black_box(now), &state);
            let request = chunk_request(out.events);
            black_box(out.issued);
            if let Some((seq, at)) = request {
                exec.on_chunk(&extreme_chunk(seq, at)).unwrap();
            }
        })
    });
    let counters = exec.counters();
    assert_eq!(counters.late_chunks, 0);
    assert_eq!(counters.rejected_chunks, 0);
    assert_eq!(
        counters.clamps.total(),
        counters.handovers * FULL_WINDOW,
        "a window of the timed run was not clamped throughout"
    );
    eprintln!(
        "executor/tick_clamping: {} frames, {} windows, {} clamps",
        counters.frames,
        counters.handovers,
        counters.clamps.total()
    );

    // Decision frames only (the clock goes on from the last benchmark's): the frames
    // between them run too, but only the decision frames' times are summed.
    c.bench_function("executor/decision_frame_clamping", |b| {
        b.iter_custom(|iters| {
            let mut timed = std::time::Duration::ZERO;
            let mut done = 0;
            while done < iters {
                let now = Instant::from_micros(frame * 1_000_000 / 30);
                frame += 1;
                let started = std::time::Instant::now();
                let out = exec.tick(black_box(now), &state);
                let took = started.elapsed();
                let decision = out.issued.and_then(|i| i.episode_frame);
                if decision.is_some_and(|f| f.is_multiple_of(S1_BUDGET as u32)) {
                    timed += took;
                    done += 1;
                }
                let request = chunk_request(out.events);
                black_box(out.issued);
                if let Some((seq, at)) = request {
                    exec.on_chunk(&extreme_chunk(seq, at)).unwrap();
                }
            }
            timed
        })
    });
    let counters = exec.counters();
    assert_eq!(counters.late_chunks, 0);
    assert_eq!(
        counters.clamps.total(),
        counters.handovers * FULL_WINDOW,
        "a window of the timed decision frames was not clamped throughout"
    );

    let servo_executor = || {
        S1ServoExecutor::new(
            LoopConfig::S1,
            &limits(),
            &Action([0.0; 31]),
            20,
            CanLayout::S1,
            CanMode::Fd,
        )
        .unwrap()
    };
    let mut servo = servo_executor();
    servo
        .frames_mut()
        .start_episode(&EpisodeStart { episode: 1 })
        .unwrap();
    let mut tick = 0u64;
    c.bench_function("executor/servo_tick", |b| {
        b.iter(|| {
            let now = Instant::from_micros(tick * 1_000_000 / 600);
            tick += 1;
            let out = servo.tick(black_box(now), &state);
            let request = chunk_request(out.events);
            black_box(out.can_frames.first());
            if let Some((seq, at)) = request {
                servo
                    .frames_mut()
                    .on_chunk(&offer(&templates, seq, at))
                    .unwrap();
            }
        })
    });
    let counters = servo.frames().counters();
    assert_eq!(counters.can_errors, 0);
    eprintln!(
        "executor/servo_tick: {} servo ticks, {} servo clamps, {} frame clamps",
        counters.servo_ticks,
        counters.servo_clamps.total(),
        counters.clamps.total()
    );

    let mut servo = servo_executor();
    servo
        .frames_mut()
        .start_episode(&EpisodeStart { episode: 1 })
        .unwrap();
    let mut seen = Seen::default();
    // The servo stage at the velocity limit: the largest |v| of each dim's setpoints.
    let mut top_speed = [0.0f64; 31];
    for _ in 0..600 * 20 {
        let frame = servo.step(&state);
        for (d, v) in top_speed.iter_mut().enumerate() {
            let k = servo.servo_limiter().kinematics(d).unwrap();
            *v = v.max(k.velocity.abs());
        }
        if frame.is_none() {
            continue;
        }
        for e in servo.frames().events() {
            if let Event::ExecReport(r) = e {
                seen.report(r);
            }
        }
        if let Some((seq, at)) = chunk_request(servo.frames().events()) {
            servo
                .frames_mut()
                .on_chunk(&extreme_chunk(seq, at))
                .unwrap();
        }
    }
    seen.check("executor/servo_tick_clamping check");
    let v_max = f64::from(limits().velocity_max.0[0]);
    for (d, v) in top_speed.iter().enumerate() {
        assert!(*v >= 0.99 * v_max, "servo dim {d} only reached {v}");
    }
    let mut tick = 0u64;
    c.bench_function("executor/servo_tick_clamping", |b| {
        b.iter(|| {
            let now = Instant::from_micros(tick * 1_000_000 / 600);
            tick += 1;
            let out = servo.tick(black_box(now), &state);
            let request = chunk_request(out.events);
            black_box(out.can_frames.first());
            if let Some((seq, at)) = request {
                servo
                    .frames_mut()
                    .on_chunk(&extreme_chunk(seq, at))
                    .unwrap();
            }
        })
    });
    let counters = servo.frames().counters();
    assert_eq!(counters.can_errors, 0);
    assert_eq!(counters.late_chunks, 0);
    assert_eq!(
        counters.clamps.total(),
        counters.handovers * FULL_WINDOW,
        "a window of the timed run was not clamped throughout"
    );
    eprintln!(
        "executor/servo_tick_clamping: {} servo ticks, {} windows, {} frame clamps, {} servo \
         clamps, {} saturated CAN channels",
        counters.servo_ticks,
        counters.handovers,
        counters.clamps.total(),
        counters.servo_clamps.total(),
        counters.can_saturated
    );
}

criterion_group!(benches, bench);
criterion_main!(benches);
