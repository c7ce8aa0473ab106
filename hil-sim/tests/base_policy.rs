//! The simulated base policy's calibration on the loop training uses (the real stack): its
//! success against the paper's, the stochastic success per configuration, the correction
//! and smoothing ceilings, and the tidy model's chunks from before the fault model.
//! `examples/calibrate.rs` prints the same figures over more seeds (`hil-sim/README.md`).

use hil_sim::base_policy::VlaFaults;
use hil_sim::episode::{EpisodeRecord, ExecutionMode};
use hil_sim::oracle::{OracleActor, SmoothingOracle};
use hil_sim::reference_loop::ReferenceLoop;
use hil_sim::sim_loop::SimLoop;
use hil_sim::tasks::{TaskConfig, TaskKind, episode_seed};

/// Runs the evaluation set of `kind` from evaluation seeds `seeds` on the real stack, each
/// episode built by `build`.
fn episodes(
    kind: TaskKind,
    seeds: core::ops::Range<u64>,
    mut build: impl FnMut(SimLoop<'static>) -> SimLoop<'static>,
) -> Vec<EpisodeRecord> {
    let mut out = Vec::new();
    for seed in seeds {
        for config in TaskConfig::eval_set(kind) {
            let lp = SimLoop::new(
                config,
                episode_seed(seed, config),
                ExecutionMode::Asynchronous,
            );
            out.push(build(lp).run());
        }
    }
    out
}

fn rate(records: &[EpisodeRecord]) -> f64 {
    records.iter().filter(|r| r.succeeded()).count() as f64 / records.len().max(1) as f64
}

#[test]
fn the_base_policy_succeeds_as_often_as_the_papers_but_not_every_time() {
    let seeds = 8;
    for kind in TaskKind::ALL {
        let records = episodes(kind, 0..seeds, |lp| lp);
        let base = rate(&records);
        let paper = kind.paper_base_success();
        assert!(
            (base - paper).abs() <= 0.05,
            "{}: {:.1} % against the paper's {:.0} %",
            kind.name(),
            100.0 * base,
            100.0 * paper
        );
        // Over the repeats some configurations succeed sometimes and fail sometimes, as a
        // real VLA's do (a tidy policy succeeds or fails a configuration every time).
        let n = kind.eval_size();
        let mixed = (0..n)
            .filter(|&c| {
                let ok = records
                    .iter()
                    .skip(c)
                    .step_by(n)
                    .filter(|r| r.succeeded())
                    .count();
                ok > 0 && ok < seeds as usize
            })
            .count();
        assert!(mixed >= 2, "{}: {mixed} configurations vary", kind.name());
    }
}

#[test]
fn the_correction_oracle_reaches_ninety_percent_on_every_task() {
    for kind in TaskKind::ALL {
        let ceiling = rate(&episodes(kind, 0..3, |lp| {
            lp.with_actor(OracleActor::new(kind))
        }));
        assert!(
            ceiling >= 0.90,
            "{}: correction oracle {:.1} %",
            kind.name(),
            100.0 * ceiling
        );
    }
}

/// The mean over episodes of the right end effector's mean per-chunk RMS acceleration and
/// jerk over the task's smoothness windows (toss: the throw).
fn per_chunk(records: &[EpisodeRecord], kind: TaskKind) -> (f64, f64) {
    let (mut acc, mut jerk, mut n) = (0.0, 0.0, 0.0);
    for r in records {
        let w = r.chunk_smoothness(hil_sim::layout::Effector::Right, kind.smoothness_windows());
        acc += w.rms_accel;
        jerk += w.rms_jerk;
        n += 1.0;
    }
    (acc / n, jerk / n)
}

#[test]
fn the_smoothing_oracle_halves_acceleration_and_jerk_without_costing_success() {
    for kind in TaskKind::ALL {
        let base = episodes(kind, 0..3, |lp| lp);
        let smooth = episodes(kind, 0..3, |lp| lp.with_actor(SmoothingOracle::default()));
        let (base_acc, base_jerk) = per_chunk(&base, kind);
        let (acc, jerk) = per_chunk(&smooth, kind);
        assert!(
            acc <= 0.5 * base_acc && jerk <= 0.5 * base_jerk,
            "{}: acceleration {acc:.2} of {base_acc:.2}, jerk {jerk:.1} of {base_jerk:.1}",
            kind.name()
        );
        // The same episodes (the same draws of the policy), smoothed: no fewer successes.
        let (b, s) = (rate(&base), rate(&smooth));
        assert!(s >= b, "{}: smoothed {s:.3} against {b:.3}", kind.name());
    }
}

/// FNV-1a over the bits of the first 12 reference chunks of an episode.
fn chunk_hash(record: &EpisodeRecord) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for chunk in record.references.iter().take(12) {
        for frame in &chunk.frames {
            for x in frame.0 {
                for b in x.to_bits().to_le_bytes() {
                    h ^= u64::from(b);
                    h = h.wrapping_mul(0x0000_0100_0000_01b3);
                }
            }
        }
    }
    h
}

#[test]
fn the_tidy_model_draws_the_chunks_of_the_policy_before_the_fault_model() {
    // Recorded with the simulator as it was before the fault model (one smooth offset per
    // chunk, the task's systematic errors): configuration 1, seed 42, reference loop.
    let golden = [
        (TaskKind::Toss, 0xca25_d493_a1fd_999d_u64),
        (TaskKind::PenCap, 0x2ea6_5afc_0c17_8a9a),
        (TaskKind::BoxOpen, 0xafd3_e10d_16f2_00af),
    ];
    for (kind, want) in golden {
        let record = ReferenceLoop::new(TaskConfig::new(kind, 1), 42, ExecutionMode::Asynchronous)
            .with_vla_faults(VlaFaults::tidy(kind))
            .run();
        assert_eq!(chunk_hash(&record), want, "{}", kind.name());
        // The calibrated model draws other chunks from the same seed.
        let calibrated =
            ReferenceLoop::new(TaskConfig::new(kind, 1), 42, ExecutionMode::Asynchronous).run();
        assert_ne!(chunk_hash(&calibrated), want, "{}", kind.name());
    }
}

#[test]
fn the_faults_reach_the_learner_only_through_the_chunk() {
    // The same episode without faults and with them: at the first decision the robot has
    // not moved yet, so the request and the token are the same; only `ā` differs, in the
    // free frames.
    for kind in TaskKind::ALL {
        let config = TaskConfig::new(kind, 2);
        let run = |faults| {
            SimLoop::new(config, 9, ExecutionMode::Asynchronous)
                .with_vla_faults(faults)
                .run()
        };
        let (plain, faulty) = (run(VlaFaults::NONE), run(VlaFaults::calibrated(kind)));
        assert_eq!(plain.requests[0], faulty.requests[0], "{}", kind.name());
        assert_eq!(plain.tokens[0], faulty.tokens[0], "{}", kind.name());
        let (a, b) = (&plain.references[0].frames, &faulty.references[0].frames);
        assert_eq!(a[..hil_sim::layout::BUDGET], b[..hil_sim::layout::BUDGET]);
        assert_ne!(a[hil_sim::layout::BUDGET..], b[hil_sim::layout::BUDGET..]);
    }
}
