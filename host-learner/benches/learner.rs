//! One critic step and one actor step at the paper's sizes: z 256, s 64, 20 trainable of
//! 31 action dims, n = 6, N = 10 critics, M = 2, batch 256, 3 × 512 hidden units.
//! CPU by default; `SMOOTHRL_BENCH_DEVICE=cuda` runs it on the first CUDA device.
//!
//! Two modes:
//! * `cargo bench -p host-learner --bench learner`: criterion, as usual;
//! * with `SMOOTHRL_BENCH_JSON=1` (what `cargo xtask bench-compare` sets): a fixed protocol
//!   mirroring `bench-ref/learner_ref.py` — `SMOOTHRL_BENCH_THREADS` intra-op threads
//!   (default 2), `SMOOTHRL_BENCH_WARMUP` untimed steps (default 5) and
//!   `SMOOTHRL_BENCH_ITERS` timed ones (default 20) per step kind, the critics' work split
//!   over `SMOOTHRL_BENCH_CRITIC_THREADS` threads (default: as many as intra-op threads;
//!   `Learner::set_threads`) — printing one JSON
//!   object with the median and minimum milliseconds per step.

use criterion::Criterion;
use host_learner::DeviceChoice;
use host_learner::learner::{Batch, Learner, LearnerConfig, LearnerRng, Shapes};
use std::hint::black_box;
use std::time::Instant;

fn setup() -> (Learner, Batch) {
    let choice = std::env::var("SMOOTHRL_BENCH_DEVICE").unwrap_or_else(|_| "cpu".to_owned());
    let device = match choice.parse::<DeviceChoice>().map(DeviceChoice::resolve) {
        Ok(Ok(device)) => device,
        Ok(Err(e)) => panic!("{e}"),
        Err(e) => panic!("SMOOTHRL_BENCH_DEVICE: {e}"),
    };
    let shapes = Shapes::s1(256);
    let config = match LearnerConfig::default().validate() {
        Ok(config) => config,
        Err(e) => panic!("the default configuration: {e}"),
    };
    let batch_size = config.batch_size;
    let learner = match Learner::new(config, shapes.clone(), device) {
        Ok(learner) => learner,
        Err(e) => panic!("learner at S1 sizes: {e}"),
    };
    let batch = Batch::synthetic(&shapes, batch_size, &mut LearnerRng::from_seed(0), device);
    (learner, batch)
}

fn learner_steps(c: &mut Criterion) {
    let (mut learner, batch) = setup();
    let mut group = c.benchmark_group("learner");
    group.sample_size(10);
    group.bench_function("critic_step", |b| {
        b.iter(|| black_box(learner.critic_step(black_box(&batch))))
    });
    group.bench_function("actor_step", |b| {
        b.iter(|| black_box(learner.actor_step(black_box(&batch))))
    });
    group.finish();
}

fn env_number(name: &str, default: usize) -> usize {
    match std::env::var(name) {
        Ok(text) => text
            .parse()
            .unwrap_or_else(|e| panic!("{name}={text}: {e}")),
        Err(_) => default,
    }
}

/// Median and minimum milliseconds of `iters` timed calls after `warmup` untimed ones.
fn time_step(warmup: usize, iters: usize, mut step: impl FnMut()) -> (f64, f64) {
    for _ in 0..warmup {
        step();
    }
    let mut times: Vec<f64> = (0..iters.max(1))
        .map(|_| {
            let start = Instant::now();
            step();
            start.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    times.sort_by(f64::total_cmp);
    let mid = times.len() / 2;
    let median = if times.len().is_multiple_of(2) {
        (times[mid - 1] + times[mid]) / 2.0
    } else {
        times[mid]
    };
    (median, times[0])
}

fn json_mode() {
    let threads = env_number("SMOOTHRL_BENCH_THREADS", 2);
    let warmup = env_number("SMOOTHRL_BENCH_WARMUP", 5);
    let iters = env_number("SMOOTHRL_BENCH_ITERS", 20);
    tch::set_num_threads(i32::try_from(threads).unwrap_or(i32::MAX));
    let (mut learner, batch) = setup();
    if let Some(split) = std::env::var_os("SMOOTHRL_BENCH_CRITIC_THREADS") {
        let split = split.to_string_lossy();
        learner.set_threads(
            split
                .parse()
                .unwrap_or_else(|e| panic!("SMOOTHRL_BENCH_CRITIC_THREADS={split}: {e}")),
        );
    }
    let critic = time_step(warmup, iters, || {
        black_box(learner.critic_step(black_box(&batch)));
    });
    let actor = time_step(warmup, iters, || {
        black_box(learner.actor_step(black_box(&batch)));
    });
    println!(
        "{{\"side\": \"ours\", \"threads\": {}, \"critic_threads\": {}, \"critic_step\": {{\"median_ms\": {:.3}, \"min_ms\": {:.3}}}, \"actor_step\": {{\"median_ms\": {:.3}, \"min_ms\": {:.3}}}}}",
        tch::get_num_threads(),
        learner.threads(),
        critic.0,
        critic.1,
        actor.0,
        actor.1
    );
}

fn main() {
    if std::env::var_os("SMOOTHRL_BENCH_JSON").is_some() {
        json_mode();
        return;
    }
    let mut criterion = Criterion::default().configure_from_args();
    learner_steps(&mut criterion);
    criterion.final_summary();
}
