//! Cost of one decision step on `toss`.
//!
//! * `sim/decision`: the loop on the real stack ([`SimLoop`]): one base-policy inference
//!   (chunk, latency, RL token), six frames of the `firmware-core` executor, CAN packing,
//!   the in-process bus, 120 ticks of the five simulated motor nodes with their feedback
//!   frames, feedback decoding and the plant's integration.
//! * `sim/decision_servo`: the same with the servo executor at 600 Hz on CAN FD.
//! * `sim/decision_reference`: the idealised reference loop (inference, six frames of plant
//!   integration, the handover and the bookkeeping), for comparison.
//!
//! When an episode ends the next iteration starts a fresh one (about one reset per 20
//! decisions, included in the time).

use criterion::{Criterion, criterion_group, criterion_main};
use hil_sim::episode::ExecutionMode;
use hil_sim::reference_loop::ReferenceLoop;
use hil_sim::sim_loop::{SimLoop, StackConfig};
use hil_sim::tasks::{TaskConfig, TaskKind};
use std::hint::black_box;

fn config(seed: u64) -> TaskConfig {
    TaskConfig::new(TaskKind::Toss, (seed % 18) as usize)
}

fn sim_loop(seed: u64, stack: &StackConfig) -> SimLoop<'static> {
    match SimLoop::with_stack_config(
        config(seed),
        seed,
        ExecutionMode::Asynchronous,
        stack.clone(),
    ) {
        Ok(lp) => lp,
        Err(e) => panic!("S1 stack: {e}"),
    }
}

fn bench(c: &mut Criterion) {
    let mut group = c.benchmark_group("sim");
    for (id, stack) in [
        ("decision", StackConfig::s1()),
        ("decision_servo", StackConfig::s1_servo(20)),
    ] {
        let mut seed = 0u64;
        let mut lp = sim_loop(seed, &stack);
        group.bench_function(id, |b| {
            b.iter(|| {
                if !black_box(lp.decision_step()) {
                    seed += 1;
                    lp = sim_loop(seed, &stack);
                }
            })
        });
    }
    let mut seed = 0u64;
    let mut lp = ReferenceLoop::new(config(seed), seed, ExecutionMode::Asynchronous);
    group.bench_function("decision_reference", |b| {
        b.iter(|| {
            if !black_box(lp.decision_step()) {
                seed += 1;
                lp = ReferenceLoop::new(config(seed), seed, ExecutionMode::Asynchronous);
            }
        })
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
