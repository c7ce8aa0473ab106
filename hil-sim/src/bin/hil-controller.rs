//! `hil-controller`: the `firmware-core` executor in real time between a host (TCP) and the
//! motor nodes (SocketCAN). Parses arguments and calls `hil_sim::realtime::controller::run`.

use clap::{Parser, ValueEnum};
use hil_sim::bus::{FaultPlan, FaultRates};
use hil_sim::protocol::can::CanMode;
use hil_sim::realtime::controller::{self, BusBackend, ControllerConfig, OutputStage};
use hil_sim::sim_loop::s1_motor_config;
use std::process::ExitCode;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Output {
    /// One tick of setpoints per 30 Hz frame.
    Frame,
    /// Interpolated setpoints at `--ratio` × 30 Hz.
    Servo,
}

/// The real-time controller of the S1 robot.
#[derive(Parser, Debug)]
#[command(name = "hil-controller", version)]
struct Args {
    /// The host (`hil-host`) to connect to.
    #[arg(long, default_value = "127.0.0.1:7878")]
    host: String,
    /// SocketCAN interface of the motor nodes.
    #[arg(long, default_value = "vcan0")]
    iface: String,
    /// Frame-rate or servo-rate output.
    #[arg(long, value_enum, default_value_t = Output::Servo)]
    output: Output,
    /// Servo ticks per frame (20: 600 Hz).
    #[arg(long, default_value_t = 20)]
    ratio: u16,
    /// Send setpoints as classic CAN frames instead of CAN FD.
    #[arg(long)]
    classic: bool,
    /// Stop after this many seconds (default: when the host leaves).
    #[arg(long)]
    duration_s: Option<f64>,
    /// Fault injection: probability that a setpoint frame is dropped.
    #[arg(long, default_value_t = 0.0)]
    drop_setpoints: f64,
    /// Seed of the fault schedule.
    #[arg(long, default_value_t = 1)]
    fault_seed: u64,
    /// Simulate the motor nodes on an in-process bus instead of `--iface` (no CAN needed).
    #[arg(long)]
    in_process: bool,
    /// Do not lock memory or ask for SCHED_FIFO.
    #[arg(long)]
    no_realtime: bool,
    /// The link key file (`smoothrl keygen FILE`); without it the link is unauthenticated
    /// and only a loopback host may be used.
    #[arg(long)]
    key: Option<std::path::PathBuf>,
}

fn main() -> ExitCode {
    let args = Args::parse();
    let mode = if args.classic {
        CanMode::Classic
    } else {
        CanMode::Fd
    };
    let mut config = ControllerConfig::s1(&args.host, &args.iface);
    config.realtime = !args.no_realtime;
    if args.in_process {
        config.bus = BusBackend::InProcess(s1_motor_config(mode));
    }
    config.key = match hil_sim::host_core::session::key_or_public(args.key.as_deref()) {
        Ok(key) => key,
        Err(e) => {
            eprintln!("hil-controller: --key: {e}");
            return ExitCode::FAILURE;
        }
    };
    config.output = match args.output {
        Output::Frame => OutputStage::Frame(mode),
        Output::Servo => OutputStage::Servo {
            ratio: args.ratio,
            mode,
        },
    };
    config.duration = match args.duration_s.map(Duration::try_from_secs_f64) {
        None => None,
        Some(Ok(d)) => Some(d),
        Some(Err(e)) => {
            eprintln!("hil-controller: --duration-s: {e}");
            return ExitCode::FAILURE;
        }
    };
    if args.drop_setpoints > 0.0 {
        config.faults = Some(FaultPlan::none(args.fault_seed).with_tx(FaultRates {
            drop: args.drop_setpoints,
            ..FaultRates::NONE
        }));
    }
    let shutdown = AtomicBool::new(false);
    match controller::run(&config, &shutdown) {
        Ok(report) => {
            print!("{report}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("hil-controller: {e}");
            ExitCode::FAILURE
        }
    }
}
