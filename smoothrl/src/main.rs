//! `smoothrl`: the SmoothRL command-line tool. It parses arguments and calls the library.

use clap::{Parser, Subcommand};
mod cli;

use cli::{EvalArgs, KeygenArgs, ServeArgs, TrainArgs, eval, keygen, serve, train};
use std::process::ExitCode;

/// Online RL fine-tuning of a pretrained robot policy inside its asynchronous loop.
#[derive(Parser)]
#[command(name = "smoothrl", version, about)]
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
    /// Serve the actor (or the base policy) to a real-time controller process over TCP.
    Serve(ServeArgs),
    /// Write a new random link key to FILE (mode 0600; never overwrites).
    Keygen(KeygenArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("smoothrl: error: {error:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Some(Command::Train(args)) => train(&args),
        Some(Command::Eval(args)) => eval(&args),
        Some(Command::Serve(args)) => serve(&args),
        Some(Command::Keygen(args)) => keygen(&args),
        None => {
            println!("smoothrl {}", env!("CARGO_PKG_VERSION"));
            println!("{}", host_learner::libtorch_summary());
            println!("run `smoothrl --help` for the commands");
            Ok(())
        }
    }
}
