//! `smoothrl fleet robot` and `smoothrl fleet learner`: the two roles of a fleet
//! (`crate::fleet`), on the simulator as `train` builds it (its base policy in process or
//! behind an openpi server).

use super::{
    AblationArg, BasePolicyArgs, Progress, RunEnvironment, SimulatedEpisodes, Task, configured_run,
    set_threads, task_name,
};
use crate::fleet::learner::{LearnerOptions, run_learner};
use crate::fleet::robot::{RobotOptions, run_robot};
use crate::run::{self, RunOptions};
use clap::{Args, Subcommand};
use hil_sim::host_core::{NoOperator, Operator};
use host_learner::device::DeviceChoice;
use host_learner::learner::ValidConfig;
use std::path::PathBuf;
use std::time::Duration;

/// `smoothrl fleet`: many robot hosts, one learner, over Zenoh.
#[derive(Debug, Subcommand)]
pub enum FleetCommand {
    /// A robot host: runs episodes with the newest actor snapshot, keeps each in its
    /// outbox until the learner acknowledges it.
    Robot(RobotArgs),
    /// The learner: stores every host's episodes once, trains as `train` does, publishes
    /// versioned actor snapshots.
    Learner(LearnerArgs),
}

/// What both roles share.
#[derive(Debug, Clone, Args)]
pub struct FleetArgs {
    /// The fleet's name (its Zenoh topics `smoothrl/<fleet>/...`).
    #[arg(long, default_value = "smoothrl")]
    pub fleet: String,
    /// The task.
    #[arg(long, value_enum)]
    pub task: Task,
    /// The fleet key (`smoothrl keygen`), the same file on every member. Without one,
    /// every endpoint must be loopback.
    #[arg(long, value_name = "FILE")]
    pub key: Option<PathBuf>,
    /// A run configuration (TOML, as `train --config`); the same on every member.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// An ablation, the same on every member.
    #[arg(long, value_enum, default_value = "default")]
    pub ablation: AblationArg,
    /// Intra-op threads for libtorch.
    #[arg(long, default_value_t = 1)]
    pub threads: i32,
}

/// `smoothrl fleet robot`.
#[derive(Debug, Args)]
pub struct RobotArgs {
    #[command(flatten)]
    /// The fleet, task, key and configuration.
    pub fleet: FleetArgs,
    /// This host's name, unique in the fleet (letters, digits, '-', '_').
    #[arg(long)]
    pub host: String,
    /// The host's seed: its episodes are `train --seed` SEED's training episodes. Give
    /// each host its own.
    #[arg(long)]
    pub seed: u64,
    /// Episodes this host runs in all (a restarted host goes on from its outbox's count).
    #[arg(long, default_value_t = 250)]
    pub episodes: u64,
    /// The learner's endpoint(s).
    #[arg(long, value_delimiter = ',', default_value = "tcp/127.0.0.1:7447")]
    pub connect: Vec<String>,
    /// The host's folder (outbox and host.json) [default: runs/fleet-<host>].
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Milliseconds before an unacknowledged episode is sent again.
    #[arg(long, default_value_t = 1000)]
    pub resend_ms: u64,
    /// The longest the host waits for the learner, in seconds: for its first word at
    /// start, and before an online episode for it to catch up.
    #[arg(long, default_value_t = 60.0)]
    pub max_wait_s: f64,
    /// After the last episode, how long to go on delivering the outbox, in seconds.
    #[arg(long, default_value_t = 300.0)]
    pub drain_s: f64,
    /// The base policy: the simulator's own, or an openpi policy server's.
    #[command(flatten)]
    pub base: BasePolicyArgs,
}

/// `smoothrl fleet learner`.
#[derive(Debug, Args)]
pub struct LearnerArgs {
    #[command(flatten)]
    /// The fleet, task, key and configuration.
    pub fleet: FleetArgs,
    /// The run seed (the learner's networks and batches, its evaluations).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Stop once this many stored episodes are trained on (all hosts together).
    #[arg(long, default_value_t = 250)]
    pub episodes: u32,
    /// Evaluation points (trained episodes).
    #[arg(long, value_delimiter = ',', default_value = "150,200,250")]
    pub eval_at: Vec<u32>,
    /// Endpoint(s) to listen on.
    #[arg(long, value_delimiter = ',', default_value = "tcp/127.0.0.1:7447")]
    pub listen: Vec<String>,
    /// Where the learner trains.
    #[arg(long, default_value_t = DeviceChoice::Cpu)]
    pub device: DeviceChoice,
    /// Continue the learner in --out (after a crash or a stop).
    #[arg(long)]
    pub resume: bool,
    /// A checkpoint every this many trained episodes (besides the evaluation points).
    #[arg(long, default_value_t = 10)]
    pub checkpoint_every: u32,
    /// The shortest time between two snapshot puts, in milliseconds (0: every new one);
    /// hosts told of a newer snapshot than they hold ask for it.
    #[arg(long, default_value_t = 0)]
    pub snapshot_every_ms: u64,
    /// The run folder [default: runs/fleet-<task>-seed<seed>].
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// The configuration and simulated episodes both roles build from `args` and `seed`.
fn configured(args: &FleetArgs, seed: u64) -> anyhow::Result<(ValidConfig, SimulatedEpisodes)> {
    configured_run(args.config.as_deref(), seed, args.ablation)
}

fn key(args: &FleetArgs) -> anyhow::Result<protocol::auth::Key> {
    hil_sim::host_core::session::key_or_public(args.key.as_deref())
        .map_err(|e| anyhow::anyhow!("--key: {e}"))
}

fn seconds(what: &str, s: f64) -> anyhow::Result<Duration> {
    Duration::try_from_secs_f64(s).map_err(|_| anyhow::anyhow!("{what} {s}: not a duration"))
}

/// `smoothrl fleet ...`.
pub fn fleet(command: &FleetCommand) -> anyhow::Result<()> {
    match command {
        FleetCommand::Robot(args) => robot(args),
        FleetCommand::Learner(args) => learner(args),
    }
}

fn robot(args: &RobotArgs) -> anyhow::Result<()> {
    set_threads(args.fleet.threads);
    let (config, episodes) = configured(&args.fleet, args.seed)?;
    let SimulatedEpisodes {
        operator,
        simulator,
    } = episodes;
    let kind = args.fleet.task.kind();
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("runs/fleet-{}", args.host)));
    let options = RobotOptions {
        fleet: args.fleet.fleet.clone(),
        host: args.host.clone(),
        seed: args.seed,
        episodes: args.episodes,
        config,
        out: out.clone(),
        key: key(&args.fleet)?,
        connect: args.connect.clone(),
        listen: Vec::new(),
        resend_every: Duration::from_millis(args.resend_ms.max(1)),
        max_wait: seconds("--max-wait-s", args.max_wait_s)?,
        drain: seconds("--drain-s", args.drain_s)?,
    };
    println!(
        "smoothrl fleet robot {}: task {}, seed {}, {} episodes, learner at {} -> {}",
        args.host,
        task_name(args.fleet.task),
        args.seed,
        args.episodes,
        args.connect.join(","),
        out.display()
    );
    let mut env = RunEnvironment::new(
        simulator.environment(kind),
        args.base.url.as_deref(),
        args.base.policy_config.as_deref(),
    )?;
    let mut sim_operator = operator.operator(kind);
    let operator: &mut dyn Operator = match sim_operator.as_mut() {
        Some(op) => op,
        None => &mut NoOperator,
    };
    let report = run_robot(&options, env.get(), operator);
    env.print_policy_counters();
    let report = report?;
    println!(
        "smoothrl fleet robot {}: ran {} episodes, {} pending, {} refused, {} snapshots applied; \
         {}",
        report.host,
        report.ran,
        report.pending,
        report.refused,
        report.applied.len(),
        out.join("host.json").display()
    );
    if report.pending > 0 {
        anyhow::bail!(
            "{} episodes are not acknowledged yet (kept in {}; run the host again to send them)",
            report.pending,
            out.join("outbox").display()
        );
    }
    Ok(())
}

fn learner(args: &LearnerArgs) -> anyhow::Result<()> {
    set_threads(args.fleet.threads);
    let (config, episodes) = configured(&args.fleet, args.seed)?;
    let kind = args.fleet.task.kind();
    let out = args.out.clone().unwrap_or_else(|| {
        PathBuf::from(format!(
            "runs/fleet-{}-seed{}",
            task_name(args.fleet.task),
            args.seed
        ))
    });
    let mut eval_at = args.eval_at.clone();
    eval_at.sort_unstable();
    eval_at.dedup();
    let options = LearnerOptions {
        fleet: args.fleet.fleet.clone(),
        listen: args.listen.clone(),
        connect: Vec::new(),
        key: key(&args.fleet)?,
        run: RunOptions {
            episodes: args.episodes,
            eval_at,
            config,
            device: args.device.resolve()?,
            out: out.clone(),
            resume: args.resume,
            sync_updates: false,
            wait_tick: run::WAIT_TICK,
        },
        checkpoint_every: args.checkpoint_every,
        status_every: Duration::from_millis(250),
        snapshot_every: Duration::from_millis(args.snapshot_every_ms),
    };
    println!(
        "smoothrl fleet learner: task {}, seed {}, {} episodes, listening on {} -> {}",
        task_name(args.fleet.task),
        args.seed,
        args.episodes,
        args.listen.join(","),
        out.display()
    );
    let mut env = RunEnvironment::new(episodes.simulator.environment(kind), None, None)?;
    let mut progress = Progress::new();
    let summary = run_learner(&options, env.get(), &mut progress);
    progress.done();
    let summary = summary?;
    println!("{}", summary.report.table());
    let f = &summary.fleet;
    println!(
        "{} hosts, {} episodes stored ({} duplicates, {} refused, {} unauthenticated messages); \
         {:.2} episodes/s ingested, learner busy {:.0} % of the time; policy lag {:.1} actor \
         steps on average (max {}); wall time {:.1} s; {}",
        f.hosts.len(),
        f.hosts.values().map(|h| h.stored).sum::<u64>(),
        f.hosts.values().map(|h| h.duplicates).sum::<u64>(),
        f.hosts.values().map(|h| h.refused).sum::<u64>(),
        f.unauthenticated,
        f.ingested_per_s,
        100.0 * f.learner_utilisation,
        f.lag_actor_steps.mean,
        f.lag_actor_steps.max,
        summary.wall.as_secs_f64(),
        out.join("fleet.json").display()
    );
    Ok(())
}
