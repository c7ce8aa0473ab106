//! Prints the base policy's success on each evaluation set over several seeds, in
//! asynchronous and synchronous execution and with the oracle residual or an operator, for
//! both loops: the idealised reference loop and the loop on the real stack (executor, CAN,
//! motor nodes), with per-episode diagnostics (landing error, misalignment, blade error)
//! and the simulation throughput of each.
//!
//! `cargo run -p hil-sim --release --example calibrate [seeds] [-v] [--servo]`
//! (`--servo`: the real stack with the servo-rate executor on CAN FD).

use hil_sim::episode::{EpisodeRecord, ExecutionMode};
use hil_sim::host_core::{Actor, Operator};
use hil_sim::operator::{InterventionMode, OperatorConfig, SimOperator};
use hil_sim::oracle::OracleActor;
use hil_sim::reference_loop::ReferenceLoop;
use hil_sim::sim_loop::{SimLoop, StackConfig};
use hil_sim::tasks::{Task, TaskConfig, TaskKind, episode_seed};
use std::time::Instant;

/// What the calibration needs of a loop; both loops have these methods under these names.
trait Episode: Sized {
    fn make(config: TaskConfig, seed: u64, mode: ExecutionMode, servo: bool) -> Self;
    fn actor(self, actor: impl Actor + 'static) -> Self;
    fn operator(self, op: impl Operator + 'static) -> Self;
    fn step(&mut self) -> bool;
    fn task(&self) -> &Task;
    fn finish(self) -> EpisodeRecord;
}

impl Episode for ReferenceLoop<'static> {
    fn make(config: TaskConfig, seed: u64, mode: ExecutionMode, _servo: bool) -> Self {
        ReferenceLoop::new(config, seed, mode)
    }
    fn actor(self, actor: impl Actor + 'static) -> Self {
        self.with_actor(actor)
    }
    fn operator(self, op: impl Operator + 'static) -> Self {
        self.with_operator(op)
    }
    fn step(&mut self) -> bool {
        self.decision_step()
    }
    fn task(&self) -> &Task {
        ReferenceLoop::task(self)
    }
    fn finish(self) -> EpisodeRecord {
        self.into_record()
    }
}

impl Episode for SimLoop<'static> {
    fn make(config: TaskConfig, seed: u64, mode: ExecutionMode, servo: bool) -> Self {
        let stack = if servo {
            StackConfig::s1_servo(20)
        } else {
            StackConfig::s1()
        };
        match SimLoop::with_stack_config(config, seed, mode, stack) {
            Ok(lp) => lp,
            Err(e) => panic!("S1 stack: {e}"),
        }
    }
    fn actor(self, actor: impl Actor + 'static) -> Self {
        self.with_actor(actor)
    }
    fn operator(self, op: impl Operator + 'static) -> Self {
        self.with_operator(op)
    }
    fn step(&mut self) -> bool {
        self.decision_step()
    }
    fn task(&self) -> &Task {
        SimLoop::task(self)
    }
    fn finish(self) -> EpisodeRecord {
        self.into_record()
    }
}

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

const RUNS: [(&str, ExecutionMode, bool, Option<InterventionMode>); 5] = [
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
];

fn calibrate<L: Episode>(name: &str, seeds: u64, verbose: bool, servo: bool) {
    println!("== {name}");
    for kind in TaskKind::ALL {
        for (label, mode, oracle, operator) in RUNS {
            let mut per_seed = Vec::new();
            for seed in 0..seeds {
                let mut ok = 0;
                for config in TaskConfig::eval_set(kind) {
                    let episode = episode_seed(seed, config);
                    let mut lp = L::make(config, episode, mode, servo);
                    if oracle {
                        lp = lp.actor(OracleActor::new(kind));
                    }
                    if let Some(m) = operator {
                        lp = lp.operator(SimOperator::new(kind, OperatorConfig::new(m)));
                    }
                    while lp.step() {}
                    let d = diagnose(lp.task());
                    let rec = lp.finish();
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
}

fn throughput<L: Episode>(name: &str, servo: bool) {
    let start = Instant::now();
    let mut episodes = 0;
    for seed in 0..10 {
        for config in TaskConfig::eval_set(TaskKind::Toss) {
            let mut lp = L::make(
                config,
                episode_seed(seed, config),
                ExecutionMode::Asynchronous,
                servo,
            );
            while lp.step() {}
            episodes += 1;
        }
    }
    let secs = start.elapsed().as_secs_f64();
    println!(
        "{name} toss throughput: {:.0} episodes/s ({episodes} episodes in {secs:.2} s)",
        episodes as f64 / secs
    );
}

fn main() {
    let seeds: u64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(5);
    let verbose = std::env::args().any(|a| a == "-v");
    let servo = std::env::args().any(|a| a == "--servo");
    let stack = if servo {
        "real stack, servo executor on CAN FD"
    } else {
        "real stack, frame executor on classic CAN"
    };
    calibrate::<ReferenceLoop>("reference loop (idealised)", seeds, verbose, false);
    calibrate::<SimLoop>(stack, seeds, verbose, servo);
    throughput::<ReferenceLoop>("reference loop", false);
    throughput::<SimLoop>("real stack", false);
    throughput::<SimLoop>("real stack (servo, 600 Hz)", true);
}
