//! Per-tick cost of the executor on the S1 platform (31 dims).
//!
//! `executor/tick`: one frame at 30 Hz with the limiter on, chunks arriving on time.
//! `executor/servo_tick`: one servo tick at 600 Hz: B-spline interpolation, servo-rate
//! limiter and CAN FD packing (a frame step every 20th tick).
#![allow(missing_docs, clippy::unwrap_used)]

use criterion::{Criterion, criterion_group, criterion_main};
use firmware_core::{Event, Instant, S1Executor, S1ServoExecutor};
use protocol::can::{CanLayout, CanMode};
use protocol::{Action, Chunk, EpisodeStart, Intervention, Limits, LoopConfig, State};
use std::hint::black_box;

const PERIOD: usize = 10;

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
            let request = out.events.iter().find_map(|e| match e {
                Event::ChunkRequest(r) => Some((r.seq, r.frame)),
                _ => None,
            });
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

    let mut servo = S1ServoExecutor::new(
        LoopConfig::S1,
        &limits(),
        &Action([0.0; 31]),
        20,
        CanLayout::S1,
        CanMode::Fd,
    )
    .unwrap();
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
            let request = out.events.iter().find_map(|e| match e {
                Event::ChunkRequest(r) => Some((r.seq, r.frame)),
                _ => None,
            });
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
}

criterion_group!(benches, bench);
criterion_main!(benches);
