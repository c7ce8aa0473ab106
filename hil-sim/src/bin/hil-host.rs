//! `hil-host`: serves the simulated base policy to one `hil-controller` for N episodes of a
//! task and prints the success rate and the late / fallback / safe-stop counts. Parses
//! arguments and calls `host_core::session::serve` with the simulated world.

use clap::Parser;
use hil_sim::base_policy::{LatencyModel, VlaFaults};
use hil_sim::environment::SimulatorSettings;
use hil_sim::host_core::ZeroActor;
use hil_sim::host_core::session::{self, ServeConfig};
use hil_sim::realtime::world::{PlantPolicy, PlantWatcher, SimWorld, episode_specs};
use hil_sim::tasks::{TaskConfig, TaskKind};
use std::process::ExitCode;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

/// The host side of the real-time link: base policy and task plant.
#[derive(Parser, Debug)]
#[command(name = "hil-host", version)]
struct Args {
    /// Address to listen on.
    #[arg(long, default_value = "127.0.0.1:7878")]
    listen: String,
    /// Task: toss, pen-cap or box-open.
    #[arg(long, default_value = "toss")]
    task: String,
    /// Configuration of the evaluation set (default: all of them in turn).
    #[arg(long)]
    config: Option<usize>,
    /// Number of episodes.
    #[arg(long, default_value_t = 1)]
    episodes: u32,
    /// Base seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// End each episode after this many frames at most.
    #[arg(long)]
    max_frames: Option<u32>,
    /// Probability that an inference overruns the budget (S1: 0.02).
    #[arg(long)]
    overrun_probability: Option<f64>,
    /// Skip the move to each task's start pose.
    #[arg(long)]
    no_reset: bool,
    /// Seconds to wait for the controller (at the start, and after a lost session).
    #[arg(long, default_value_t = 60.0)]
    accept_timeout_s: f64,
    /// Seconds each connection has for its whole handshake (handshakes run side by side:
    /// a long deadline delays no other peer).
    #[arg(long, default_value_t = session::HANDSHAKE_TIMEOUT.as_secs_f64())]
    handshake_timeout_s: f64,
    /// The link key file (`smoothrl keygen FILE`); without it the link is unauthenticated
    /// and only a loopback address may be used.
    #[arg(long)]
    key: Option<std::path::PathBuf>,
    /// A run's TOML file whose `[simulator.base_policy.<task>]` table sets the base
    /// policy's faults (default: the task's calibrated ones).
    #[arg(long, value_name = "FILE")]
    simulator_settings: Option<std::path::PathBuf>,
}

fn main() -> ExitCode {
    let args = Args::parse();
    let Some(kind) = TaskKind::ALL.into_iter().find(|k| k.name() == args.task) else {
        eprintln!(
            "hil-host: unknown task {:?} (toss, pen-cap, box-open)",
            args.task
        );
        return ExitCode::FAILURE;
    };
    let tasks = match TaskConfig::selection(kind, args.config) {
        Ok(tasks) => tasks,
        Err(size) => {
            eprintln!(
                "hil-host: --config {}: {} has configurations 0..{size}",
                args.config.unwrap_or_default(),
                kind.name()
            );
            return ExitCode::FAILURE;
        }
    };
    let key = match session::key_or_public(args.key.as_deref()) {
        Ok(key) => key,
        Err(e) => {
            eprintln!("hil-host: --key: {e}");
            return ExitCode::FAILURE;
        }
    };
    let mut latency = LatencyModel::S1;
    if let Some(p) = args.overrun_probability {
        latency.overrun_probability = p;
    }
    let faults = match &args.simulator_settings {
        Some(path) => match SimulatorSettings::from_run_file(path) {
            Ok(settings) => settings.base_policy.faults(kind),
            Err(e) => {
                eprintln!("hil-host: --simulator-settings {e}");
                return ExitCode::FAILURE;
            }
        },
        None => VlaFaults::calibrated(kind),
    };
    let config = ServeConfig {
        listen: args.listen,
        loop_config: hil_sim::protocol::s1::LOOP,
        episodes: episode_specs(
            &tasks,
            args.episodes,
            args.seed,
            args.max_frames,
            !args.no_reset,
        ),
        accept_timeout: Duration::from_secs_f64(args.accept_timeout_s.max(0.0)),
        key,
        handshake_timeout: Duration::from_secs_f64(args.handshake_timeout_s.clamp(0.001, 3600.0)),
    };
    let world = SimWorld::new(kind);
    let mut policy = PlantPolicy::new(world.clone())
        .with_latency(latency)
        .with_faults(faults);
    let mut watcher = PlantWatcher::new(world);
    let shutdown = AtomicBool::new(false);
    let served = session::serve(
        &config,
        &mut policy,
        &mut ZeroActor,
        &mut watcher,
        &shutdown,
    );
    match served {
        Ok(report) => {
            print!("{report}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("hil-host: {e}");
            ExitCode::FAILURE
        }
    }
}
