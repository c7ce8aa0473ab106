//! Cost of one decision step of the in-process reference loop on `toss`: one base-policy
//! inference (chunk, latency, RL token), the committed region's six frames of plant
//! integration, the handover and the bookkeeping. When an episode ends the next iteration
//! starts a fresh one (about one reset per 21 decisions, included in the time).

use criterion::{Criterion, criterion_group, criterion_main};
use hil_sim::reference_loop::{ExecutionMode, ReferenceLoop};
use hil_sim::tasks::{TaskConfig, TaskKind};
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    let mut group = c.benchmark_group("sim");
    let mut seed = 0u64;
    let config = |seed: u64| TaskConfig {
        kind: TaskKind::Toss,
        index: (seed % 18) as usize,
    };
    let mut lp = ReferenceLoop::new(config(seed), seed, ExecutionMode::Asynchronous);
    group.bench_function("decision", |b| {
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
