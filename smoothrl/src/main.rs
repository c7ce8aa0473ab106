//! `smoothrl`: the SmoothRL command-line tool. It parses arguments and calls the library
//! (`smoothrl::cli`).

use clap::{Parser, Subcommand};
use smoothrl::cli::{
    self, DiagnoseArgs, EvalArgs, ExportArgs, KeygenArgs, PolicyCommand, ReplayCommand, ReportArgs,
    ServeCommand, TrainArgs, diagnose, eval, export, keygen, policy, replay, report, serve, train,
};
use std::process::ExitCode;

/// Online RL fine-tuning of a pretrained robot policy inside its asynchronous loop.
#[derive(Parser)]
#[command(name = "smoothrl", version)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// Train on a simulated task (online RL in the asynchronous loop) and write a report.
    Train(TrainArgs),
    /// Evaluate the base policy, or a checkpoint's actor, on a task's evaluation set.
    Eval(EvalArgs),
    /// What a run's critic knows: calibration, action ranking, the actor loss's terms.
    Diagnose(DiagnoseArgs),
    /// Play chosen episodes of a run again from its checkpoint and write each as a Rerun
    /// recording (`.rrd`): paths, chunk regions, reference and issued actions,
    /// interventions, the critics' Q and the limiter's clamps.
    Record(cli::record::RecordArgs),
    /// Print a finished run's table and draw its CSV and learning curve again.
    Report(ReportArgs),
    /// Serve the actor (or the base policy) to a real-time controller process over TCP:
    /// in the simulated world (`serve sim`) or at a real robot (`serve robot`).
    #[command(subcommand)]
    Serve(ServeCommand),
    /// Inspect a run's replay store.
    #[command(subcommand)]
    Replay(ReplayCommand),
    /// Export a run's replay store as a dataset (LeRobotDataset v3.0).
    Export(ExportArgs),
    /// Write a new random link key to FILE (mode 0600; never overwrites).
    Keygen(KeygenArgs),
    /// Train every (task, seed, condition), resumably, and pool them with intervals.
    Study(cli::study::StudyArgs),
    /// Talk to an openpi policy server.
    #[command(subcommand)]
    Policy(PolicyCommand),
    /// Many robot hosts feeding one learner over Zenoh (`docs/fleet.md`).
    #[command(subcommand)]
    Fleet(cli::fleet::FleetCommand),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("smoothrl: error: {}", error_text(&error));
            ExitCode::FAILURE
        }
    }
}

/// The error and its causes, each once: a cause whose text the message before it already
/// shows (an error type that prints its source itself) is not repeated.
fn error_text(error: &anyhow::Error) -> String {
    let mut text = String::new();
    for cause in error.chain() {
        let part = cause.to_string();
        if part.is_empty() || text.contains(&part) {
            continue;
        }
        if !text.is_empty() {
            text.push_str(": ");
        }
        text.push_str(&part);
    }
    text
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Some(Command::Train(args)) => train(&args),
        Some(Command::Eval(args)) => eval(&args),
        Some(Command::Diagnose(args)) => diagnose(&args),
        Some(Command::Record(args)) => cli::record::record(&args),
        Some(Command::Report(args)) => report(&args),
        Some(Command::Serve(command)) => serve(command),
        Some(Command::Replay(command)) => replay(&command),
        Some(Command::Export(args)) => export(&args),
        Some(Command::Keygen(args)) => keygen(&args),
        Some(Command::Study(args)) => cli::study::study(&args),
        Some(Command::Policy(command)) => policy(&command),
        Some(Command::Fleet(command)) => cli::fleet::fleet(&command),
        None => {
            println!("smoothrl {}", env!("CARGO_PKG_VERSION"));
            println!("{}", host_learner::libtorch_summary());
            println!("run `smoothrl --help` for the commands");
            Ok(())
        }
    }
}
