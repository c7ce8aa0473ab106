//! One critic step and one actor step at the paper's sizes: z 256, s 64, 20 trainable of
//! 31 action dims, n = 6, N = 10 critics, M = 2, batch 256, 3 × 512 hidden units.
//! CPU by default; `SMOOTHRL_BENCH_DEVICE=cuda` runs it on the first CUDA device.

use criterion::{Criterion, criterion_group, criterion_main};
use host_learner::DeviceChoice;
use host_learner::learner::{Batch, Learner, LearnerConfig, LearnerRng, Shapes};
use std::hint::black_box;

fn learner_steps(c: &mut Criterion) {
    let choice = std::env::var("SMOOTHRL_BENCH_DEVICE").unwrap_or_else(|_| "cpu".to_owned());
    let device = match choice.parse::<DeviceChoice>().map(DeviceChoice::resolve) {
        Ok(Ok(device)) => device,
        Ok(Err(e)) => panic!("{e}"),
        Err(e) => panic!("SMOOTHRL_BENCH_DEVICE: {e}"),
    };
    let shapes = Shapes::s1(256);
    let config = LearnerConfig::default();
    let batch_size = config.batch_size;
    let mut learner = match Learner::new(config, shapes.clone(), device) {
        Ok(learner) => learner,
        Err(e) => panic!("learner at S1 sizes: {e}"),
    };
    let batch = Batch::synthetic(&shapes, batch_size, &mut LearnerRng::from_seed(0), device);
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

criterion_group!(benches, learner_steps);
criterion_main!(benches);
