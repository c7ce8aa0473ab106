//! Behaviour of the simulation core through the reference loop: calibration of the base
//! policy, the cost of pausing, reproducibility, the oracle residual, interventions, late
//! chunks and smoothness.

use hil_sim::base_policy::{LatencyModel, VlaFaults};
use hil_sim::episode::{EpisodeRecord, ExecutionMode, FrameRecord};
use hil_sim::layout::RESIDUAL_BOUND;
use hil_sim::layout::{BUDGET, Effector, HORIZON, TRAINABLE_DIMS};
use hil_sim::operator::{InterventionMode, OperatorConfig, SimOperator};
use hil_sim::oracle::OracleActor;
use hil_sim::reference_loop::{ReferenceLoop, evaluate, evaluate_with, run_episode};
use hil_sim::tasks::{TaskConfig, TaskKind, episode_seed};
use protocol::{Intervention, Outcome};

const SEEDS: u64 = 5;

fn mean_rate(kind: TaskKind, mode: ExecutionMode, seeds: u64) -> (f64, Vec<usize>) {
    let per_seed: Vec<usize> = (0..seeds)
        .map(|s| evaluate(kind, s, mode).successes())
        .collect();
    let total: usize = per_seed.iter().sum();
    (
        total as f64 / (seeds as usize * kind.eval_size()) as f64,
        per_seed,
    )
}

#[test]
fn base_policy_success_is_near_the_paper_on_every_task() {
    for kind in TaskKind::ALL {
        let (rate, per_seed) = mean_rate(kind, ExecutionMode::Asynchronous, SEEDS);
        let paper = kind.paper_base_success();
        assert!(
            (rate - paper).abs() <= 0.10,
            "{}: {:.1} % vs paper {:.0} % (per seed {per_seed:?})",
            kind.name(),
            100.0 * rate,
            100.0 * paper
        );
    }
}

#[test]
fn asynchronous_toss_beats_synchronous_toss() {
    let (async_rate, _) = mean_rate(TaskKind::Toss, ExecutionMode::Asynchronous, 3);
    let (sync_rate, _) = mean_rate(TaskKind::Toss, ExecutionMode::Synchronous, 3);
    assert!(
        async_rate >= sync_rate + 0.25,
        "async {async_rate:.2} vs sync {sync_rate:.2}"
    );
}

#[test]
fn an_oracle_residual_within_the_bound_fixes_toss() {
    let seeds = 3;
    let total: usize = (0..seeds)
        .map(|s| {
            evaluate_with(TaskKind::Toss, s, ExecutionMode::Asynchronous, |lp| {
                lp.with_actor(OracleActor::new(TaskKind::Toss))
            })
            .successes()
        })
        .sum();
    let rate = total as f64 / (seeds as usize * TaskKind::Toss.eval_size()) as f64;
    assert!(rate >= 0.90, "oracle toss success {rate:.2}");
}

#[test]
fn the_oracle_correction_fits_the_residual_bound() {
    // The bound is not what makes the oracle work: the correction it clips is already
    // inside it, on every trainable dim of every execution region.
    for kind in TaskKind::ALL {
        for config in TaskConfig::eval_set(kind) {
            let seed = episode_seed(0, config);
            let mut lp = ReferenceLoop::new(config, seed, ExecutionMode::Asynchronous)
                .with_actor(OracleActor::new(kind));
            while lp.decision_step() {}
            let mut policy = hil_sim::base_policy::SimBasePolicy::new(kind, seed);
            // The requests carry proprioception only: the policy's cameras see the scene.
            policy.see(&record_scene(config, seed));
            let record = lp.into_record();
            for request in &record.requests {
                let c = policy.oracle_correction(request);
                for frame in &c[BUDGET..2 * BUDGET] {
                    for &d in TRAINABLE_DIMS.iter() {
                        assert!(
                            frame.0[d].abs() <= RESIDUAL_BOUND,
                            "{} #{}: {}",
                            kind.name(),
                            config.index,
                            frame.0[d]
                        );
                    }
                }
            }
        }
    }
}

fn assert_same(a: &EpisodeRecord, b: &EpisodeRecord) {
    assert_eq!(a.frames.len(), b.frames.len());
    for (x, y) in a.frames.iter().zip(b.frames.iter()) {
        // Bit for bit, not approximately.
        let bits = |f: &FrameRecord| {
            (
                f.issued.0.map(f32::to_bits),
                f.state.0.map(f32::to_bits),
                f.paused,
            )
        };
        assert_eq!(bits(x), bits(y));
    }
    assert_eq!(a, b);
}

#[test]
fn a_seed_reproduces_an_episode_bit_for_bit() {
    for mode in [ExecutionMode::Asynchronous, ExecutionMode::Synchronous] {
        for kind in TaskKind::ALL {
            let config = TaskConfig::new(kind, 1);
            let a = run_episode(config, 42, mode);
            let b = run_episode(config, 42, mode);
            assert_same(&a, &b);
            let c = run_episode(config, 43, mode);
            assert_ne!(a.frames, c.frames, "another seed, another episode");
        }
    }
    let with_operator = |seed| {
        let config = TaskConfig::new(TaskKind::Toss, 4);
        let op = SimOperator::new(config.kind, OperatorConfig::new(InterventionMode::Residual));
        ReferenceLoop::new(config, seed, ExecutionMode::Asynchronous)
            .with_operator(op)
            .run()
    };
    assert_same(&with_operator(9), &with_operator(9));
}

#[test]
fn chunks_continue_the_committed_region_smoothly() {
    let config = TaskConfig::new(TaskKind::Toss, 7);
    let record = run_episode(config, 5, ExecutionMode::Asynchronous);
    for (request, chunk) in record.requests.iter().zip(record.chunks.iter()) {
        assert_eq!(chunk.first_frame, request.frame);
        assert_eq!(chunk.seq, request.seq);
        assert_eq!(&chunk.frames[..BUDGET], &request.committed[..]);
        // No step at the join: at most one frame's worth of toss-speed motion (2.4 m/s).
        for d in 0..31 {
            let step = (chunk.frames[BUDGET].0[d] - chunk.frames[BUDGET - 1].0[d]).abs();
            assert!(step < 0.09, "seq {} dim {d}: {step}", chunk.seq);
        }
    }
    for w in record.requests.windows(2) {
        assert_eq!(w[1].frame, w[0].frame + BUDGET as u32);
    }
    // Tokens: 256 finite values that depend on what is seen.
    let other = run_episode(
        TaskConfig { index: 8, ..config },
        5,
        ExecutionMode::Asynchronous,
    );
    assert!(record.tokens[3].0.iter().all(|x| x.is_finite()));
    assert_ne!(record.tokens[3], other.tokens[3]);
}

#[test]
fn operator_interventions_set_flags_and_change_the_issued_actions() {
    // Toss configuration 5 fails with the base policy alone (far right bin, object 0).
    let config = TaskConfig::new(TaskKind::Toss, 5);
    let seed = 11;
    let base = run_episode(config, seed, ExecutionMode::Asynchronous);
    assert_eq!(base.outcome, Outcome::Failure);
    assert!(
        base.chunks
            .iter()
            .all(|c| c.intervention == Intervention::None)
    );
    for (mode, flag) in [
        (InterventionMode::Absolute, Intervention::Absolute),
        (InterventionMode::Residual, Intervention::Residual),
    ] {
        let mut op = SimOperator::new(config.kind, OperatorConfig::new(mode));
        let mut lp =
            ReferenceLoop::new(config, seed, ExecutionMode::Asynchronous).with_operator(&mut op);
        while lp.decision_step() {}
        let record = lp.into_record();
        let count = op.interventions();
        let flagged: Vec<u32> = record
            .chunks
            .iter()
            .filter(|c| c.intervention == flag)
            .map(|c| c.seq)
            .collect();
        assert!(!flagged.is_empty(), "{mode:?}: no intervention");
        assert_eq!(flagged.len() as u32, count);
        assert!(
            record
                .chunks
                .iter()
                .all(|c| { c.intervention == flag || c.intervention == Intervention::None })
        );
        for d in &record.decisions {
            assert_eq!(d.intervention, record.chunks[d.seq as usize].intervention);
        }
        // The window after an intervened chunk's handover is what the operator issued.
        let k = flagged[0] as usize;
        let report = record.reports.iter().find(|r| r.seq as usize == k);
        if let Some(report) = report {
            assert_eq!(
                &report.issued[..],
                &record.chunks[k].frames[BUDGET..2 * BUDGET]
            );
        }
        let differs = base
            .frames
            .iter()
            .zip(record.frames.iter())
            .any(|(a, b)| a.issued != b.issued);
        assert!(differs, "{mode:?}: the issued actions did not change");
    }
    // An operator who never steps in changes nothing (its randomness is its own stream).
    let mut never = OperatorConfig::new(InterventionMode::Residual);
    never.person.visible_deviation = f64::INFINITY;
    let idle = SimOperator::new(config.kind, never);
    let same = ReferenceLoop::new(config, seed, ExecutionMode::Asynchronous)
        .with_operator(idle)
        .run();
    assert_eq!(same, base);
}

#[test]
fn a_late_chunk_falls_back_to_the_tail_and_an_exhausted_tail_aborts() {
    // Every inference overruns: the hold before the first chunk runs out after H frames.
    let config = TaskConfig::new(TaskKind::BoxOpen, 0);
    let record = ReferenceLoop::new(config, 3, ExecutionMode::Asynchronous)
        .with_latency(LatencyModel::ALWAYS_LATE)
        .run();
    assert_eq!(record.outcome, Outcome::Aborted);
    assert!(record.decisions.iter().all(|d| d.late));
    assert!(
        record
            .reports
            .iter()
            .all(|r| r.flags.late && r.flags.fallback)
    );
    assert_eq!(record.frames.len(), HORIZON / BUDGET * BUDGET);
    assert_eq!(record.smoothness.pauses, 1);

    // With S1 latency, overruns are rare; when one happens the next window comes from the
    // previous chunk's tail and is reported as a fallback.
    let mut found = false;
    'search: for seed in 0..60 {
        let config = TaskConfig::new(TaskKind::Toss, (seed % 18) as usize);
        let record = run_episode(config, seed, ExecutionMode::Asynchronous);
        for d in record.decisions.iter().skip(1) {
            let k = d.seq as usize;
            if d.late && k + 1 < record.requests.len() && !record.decisions[k - 1].late {
                assert_eq!(
                    &record.requests[k + 1].committed[..],
                    &record.chunks[k - 1].frames[2 * BUDGET..3 * BUDGET]
                );
                let report = record.reports.iter().find(|r| r.seq as usize == k);
                assert!(report.is_some_and(|r| r.flags.fallback));
                found = true;
                break 'search;
            }
        }
    }
    assert!(found, "no overrun in 60 episodes");
}

#[test]
fn synchronous_execution_pauses_at_every_boundary_and_jerks() {
    // Without the policy's sampling faults, so that the jerk is the pauses' alone.
    let config = TaskConfig::new(TaskKind::Toss, 7);
    let run = |mode| {
        ReferenceLoop::new(config, 2, mode)
            .with_vla_faults(VlaFaults::NONE)
            .run()
    };
    let a = run(ExecutionMode::Asynchronous);
    let s = run(ExecutionMode::Synchronous);
    assert_eq!(a.smoothness.pauses, 0);
    assert_eq!(s.smoothness.pauses as usize, s.decisions.len());
    assert!(s.frames.iter().any(|f| f.paused));
    let right = Effector::Right as usize;
    let (ja, js) = (
        a.smoothness.effectors[right].episode.rms_jerk,
        s.smoothness.effectors[right].episode.rms_jerk,
    );
    assert!(js > 2.0 * ja, "sync jerk {js} vs async {ja}");
    assert_eq!(
        a.smoothness.effectors[right].windows.len(),
        a.decisions.len()
    );
}

/// The task's observation at the start of episode `seed` of `config` (what a camera sees).
fn record_scene(config: TaskConfig, seed: u64) -> hil_sim::layout::State {
    use hil_sim::rng::{SimRng, Stream};
    use hil_sim::tasks::{Plant, Task};
    Task::new(config, &mut SimRng::new(seed, Stream::Task)).observe()
}
