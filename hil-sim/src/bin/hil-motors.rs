//! `hil-motors`: the S1 robot's five simulated motor nodes on a SocketCAN interface, in
//! real time, for a controller in another process to drive.
//!
//! Stops after `--duration-s`, or when killed (SIGINT / SIGTERM end it as usual: the nodes
//! hold no state worth saving).

use clap::Parser;
use hil_sim::motors::MotorConfig;
use hil_sim::motors::process::{self, ProcessConfig};
use hil_sim::protocol::can::CanMode;
use std::process::ExitCode;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

/// Simulated S1 motor nodes on SocketCAN.
#[derive(Parser, Debug)]
#[command(name = "hil-motors", version)]
struct Args {
    /// SocketCAN interface.
    #[arg(long, default_value = "vcan0")]
    iface: String,
    /// Send feedback as CAN FD frames (one per node) instead of classic frames.
    #[arg(long)]
    fd: bool,
    /// Servo ticks per second (setpoints applied, feedback sent).
    #[arg(long, default_value_t = hil_sim::motors::S1_SERVO_RATE_HZ)]
    servo_rate_hz: u32,
    /// Stop after this many seconds (default: run until killed).
    #[arg(long)]
    duration_s: Option<f64>,
    /// Ideal actuators: measured = setpoint.
    #[arg(long)]
    ideal: bool,
    /// Setpoint timeout in milliseconds before a node holds and reports SETPOINT_LOST.
    #[arg(long, default_value_t = 100)]
    setpoint_timeout_ms: u64,
}

fn main() -> ExitCode {
    let args = Args::parse();
    let mode = if args.fd {
        CanMode::Fd
    } else {
        CanMode::Classic
    };
    let base = if args.ideal {
        MotorConfig::ideal(mode)
    } else {
        MotorConfig::s1(mode)
    };
    let duration = match args.duration_s.map(Duration::try_from_secs_f64) {
        None => None,
        Some(Ok(d)) => Some(d),
        Some(Err(e)) => {
            eprintln!("hil-motors: --duration-s: {e}");
            return ExitCode::FAILURE;
        }
    };
    let config = ProcessConfig {
        iface: args.iface,
        motors: MotorConfig {
            setpoint_timeout: args.setpoint_timeout_ms.saturating_mul(1000),
            ..base.with_servo_rate(args.servo_rate_hz)
        },
        duration,
    };
    let shutdown = AtomicBool::new(false);
    match process::run(&config, &shutdown) {
        Ok(report) => {
            print!("{report}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("hil-motors: {e}");
            ExitCode::FAILURE
        }
    }
}
