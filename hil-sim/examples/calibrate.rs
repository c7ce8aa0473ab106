//! Prints the base policy's success on each evaluation set over several seeds, in
//! asynchronous and synchronous execution and with the oracle residual, with per-episode
//! diagnostics (landing error, misalignment, blade error), and the simulation throughput.
//!
//! `cargo run -p hil-sim --release --example calibrate [seeds]`

use hil_sim::operator::{InterventionMode, Operator, OperatorConfig};
use hil_sim::reference_loop::{ExecutionMode, ReferenceLoop};
use hil_sim::residual::OracleResidual;
use hil_sim::rng::episode_seed;
use hil_sim::tasks::{Task, TaskConfig, TaskKind};
use std::time::Instant;

fn diagnose(task: &Task) -> String {
    match task {
        Task::Toss(t) => t.landing().map_or("no release".into(), |l| {
            format!("{:+6.1} {:+6.1} cm", l[0] * 100.0, l[1] * 100.0)
        }),
        Task::PenCap(t) => t
            .misalignment()
            .map_or("no crossing".into(), |m| format!("{:5.2} mm", m * 1000.0)),
        Task::BoxOpen(t) => t.insertion_error().map_or("no crossing".into(), |e| {
            format!("{:+5.2} mm / {:4.2}", e * 1000.0, t.clearance() * 1000.0)
        }),
    }
}

fn main() {
    let seeds: u64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(5);
    let verbose = std::env::args().any(|a| a == "-v");
    for kind in TaskKind::ALL {
        for (label, mode, oracle, operator) in [
            ("async", ExecutionMode::Asynchronous, false, None),
            ("sync", ExecutionMode::Synchronous, false, None),
            ("oracle", ExecutionMode::Asynchronous, true, None),
            (
                "op-abs",
                ExecutionMode::Asynchronous,
                false,
                Some(InterventionMode::Absolute),
            ),
            (
                "op-res",
                ExecutionMode::Asynchronous,
                false,
                Some(InterventionMode::Residual),
            ),
        ] {
            let mut per_seed = Vec::new();
            for seed in 0..seeds {
                let mut ok = 0;
                for config in TaskConfig::eval_set(kind) {
                    let mut lp = ReferenceLoop::new(config, episode_seed(seed, config), mode);
                    if oracle {
                        lp = lp.with_residual(Box::new(OracleResidual));
                    }
                    if let Some(m) = operator {
                        let op = Operator::new(OperatorConfig::new(m), episode_seed(seed, config));
                        lp = lp.with_operator(op);
                    }
                    while lp.decision_step() {}
                    let d = diagnose(lp.task());
                    let rec = lp.into_record();
                    if rec.succeeded() {
                        ok += 1;
                    }
                    if verbose && seed == 0 {
                        println!(
                            "  {} {label} #{:2}: {:?} {:?} {d}",
                            kind.name(),
                            config.index,
                            rec.outcome,
                            rec.status
                        );
                    }
                }
                per_seed.push(ok);
            }
            let n = kind.eval_size();
            let mean = per_seed.iter().sum::<usize>() as f64 / (seeds as f64 * n as f64);
            println!(
                "{:9} {:6}: mean {:5.1} % (paper base {:.0} %), per seed {:?} / {n}",
                kind.name(),
                label,
                100.0 * mean,
                100.0 * kind.paper_base_success(),
                per_seed
            );
        }
    }
    let start = Instant::now();
    let mut episodes = 0;
    for seed in 0..20 {
        for config in TaskConfig::eval_set(TaskKind::Toss) {
            ReferenceLoop::new(
                config,
                episode_seed(seed, config),
                ExecutionMode::Asynchronous,
            )
            .run();
            episodes += 1;
        }
    }
    let secs = start.elapsed().as_secs_f64();
    println!(
        "toss throughput: {:.0} episodes/s ({episodes} episodes in {secs:.2} s)",
        episodes as f64 / secs
    );
}
