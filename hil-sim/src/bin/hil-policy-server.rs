//! `hil-policy-server`: the simulated base policy of a task behind openpi's websocket
//! policy protocol (as `openpi`'s `WebsocketPolicyServer` serves a real one), each
//! inference's drawn latency realised as a real wait and the RL token in the reply
//! (`rl_token`). One simulated policy per connection. What a request carries:
//! `hil_sim::policy_server`.

use clap::Parser;
use hil_sim::base_policy::{LatencyModel, TOKEN_DIMS, VlaFaults};
use hil_sim::environment::SimulatorSettings;
use hil_sim::policy_server::ServedSimPolicy;
use hil_sim::tasks::TaskKind;
use openpi::rmpv::Value;
use std::net::TcpListener;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

/// Serve the simulated base policy over openpi's websocket protocol.
#[derive(Parser, Debug)]
#[command(name = "hil-policy-server", version)]
struct Args {
    /// Task: toss, pen-cap or box-open.
    #[arg(long, default_value = "toss")]
    task: String,
    /// Address to listen on.
    #[arg(long, default_value = "127.0.0.1:8000")]
    listen: String,
    /// Probability that an inference overruns the budget (S1: 0.02).
    #[arg(long)]
    overrun_probability: Option<f64>,
    /// Reply at once instead of after the drawn latency.
    #[arg(long)]
    no_wait: bool,
    /// A run's TOML file whose `[simulator.base_policy.<task>]` table sets the policy's
    /// faults (default: the task's calibrated ones), as for the in-process runs of it.
    #[arg(long, value_name = "FILE")]
    simulator_settings: Option<std::path::PathBuf>,
}

fn main() -> ExitCode {
    let args = Args::parse();
    let Some(kind) = TaskKind::ALL.into_iter().find(|k| k.name() == args.task) else {
        eprintln!(
            "hil-policy-server: unknown task {:?} (toss, pen-cap, box-open)",
            args.task
        );
        return ExitCode::FAILURE;
    };
    let mut latency = LatencyModel::S1;
    if let Some(p) = args.overrun_probability {
        if !(0.0..=1.0).contains(&p) {
            eprintln!("hil-policy-server: --overrun-probability {p}: must be in [0, 1]");
            return ExitCode::FAILURE;
        }
        latency.overrun_probability = p;
    }
    let faults = match &args.simulator_settings {
        Some(path) => match SimulatorSettings::from_run_file(path) {
            Ok(settings) => settings.base_policy.faults(kind),
            Err(e) => {
                eprintln!("hil-policy-server: --simulator-settings {e}");
                return ExitCode::FAILURE;
            }
        },
        None => VlaFaults::calibrated(kind),
    };
    let listener = match TcpListener::bind(&args.listen) {
        Ok(l) => l,
        Err(e) => {
            eprintln!("hil-policy-server: cannot listen on {}: {e}", args.listen);
            return ExitCode::FAILURE;
        }
    };
    let addr = listener
        .local_addr()
        .map_or_else(|_| args.listen.clone(), |a| a.to_string());
    let metadata = Value::Map(vec![
        (
            Value::from("policy"),
            Value::from("hil-sim simulated base policy"),
        ),
        (Value::from("task"), Value::from(kind.name())),
        (
            Value::from("action_horizon"),
            Value::from(protocol_horizon()),
        ),
        (Value::from("rl_token_dims"), Value::from(TOKEN_DIMS as u64)),
    ]);
    println!(
        "hil-policy-server: task {}, listening on ws://{addr} ({})",
        kind.name(),
        if args.no_wait {
            "replies at once"
        } else {
            "replies after the drawn latency"
        }
    );
    let wait = !args.no_wait;
    openpi::server::serve(
        listener,
        metadata,
        move || ServedSimPolicy::new(kind, latency, wait).with_faults(faults),
        Arc::new(AtomicBool::new(false)),
    );
    ExitCode::SUCCESS
}

fn protocol_horizon() -> u64 {
    hil_sim::protocol::s1::HORIZON as u64
}
