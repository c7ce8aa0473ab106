//! The cargo-fuzz targets in `fuzz/`: the bounded run inside `cargo xtask test`, and
//! `cargo xtask fuzz --hours H` for long runs.
//!
//! Each target runs on two corpus folders: `fuzz/corpus/<target>` (git-ignored; libFuzzer
//! adds what it finds there) and, where there is one, the tracked seeds
//! `fuzz/seeds/<target>` (valid frames of every message kind, generated and checked by
//! `protocol/tests/fuzz_corpus.rs`), which libFuzzer only reads.

use crate::process::{say, status};
use crate::setup;
use anyhow::{Context, Result, bail};
use std::path::Path;
use std::process::Command;
use std::time::Instant;

/// Every target in `fuzz/Cargo.toml`, in the order they run.
pub const TARGETS: &[&str] = &[
    "stream_decoder",
    "payload_decoder",
    "can_decoder",
    "handshake",
    "executor",
];

/// Fuzzing time per target inside `cargo xtask test` (longer runs: `cargo xtask fuzz`). With
/// about 5 s of start-up per target the step stays under two minutes on a 2-core machine.
pub const SUITE_SECONDS_PER_TARGET: u64 = 18;

/// Runs every target for `seconds` each; a crash (or a build failure) is an error.
pub fn run_all(root: &Path, seconds: u64) -> Result<()> {
    for target in TARGETS {
        run_target(root, target, seconds)?;
    }
    Ok(())
}

/// `cargo +nightly fuzz run <target> <corpus> [<seeds>] -- -max_total_time=<seconds>`.
fn run_target(root: &Path, target: &str, seconds: u64) -> Result<()> {
    let corpus = root.join("fuzz").join("corpus").join(target);
    std::fs::create_dir_all(&corpus).with_context(|| format!("creating {}", corpus.display()))?;
    let mut command = Command::new("rustup");
    command
        .current_dir(root)
        .args(["run", "nightly", "cargo", "fuzz", "run", target])
        .arg(&corpus);
    let seeds = root.join("fuzz").join("seeds").join(target);
    if seeds.is_dir() {
        command.arg(&seeds);
    }
    command.arg("--").arg(format!("-max_total_time={seconds}"));
    if !status(&mut command)? {
        bail!("fuzz target {target} failed: see fuzz/artifacts/{target}");
    }
    Ok(())
}

/// `cargo xtask fuzz --hours H`: every target for `H` hours in all, split evenly.
pub fn command(root: &Path, args: &[String]) -> Result<()> {
    let hours = parse_hours(args)?;
    if let Err(reason) = setup::ensure_fuzzer()? {
        bail!("{reason}");
    }
    let per_target = seconds_per_target(hours, TARGETS.len());
    say(format!(
        "fuzz: {} targets, {per_target} s each ({hours} h in all)",
        TARGETS.len()
    ));
    let started = Instant::now();
    run_all(root, per_target)?;
    say(format!(
        "fuzz: every target ran without a crash ({:.0} s)",
        started.elapsed().as_secs_f64()
    ));
    Ok(())
}

fn parse_hours(args: &[String]) -> Result<f64> {
    let mut hours = None;
    let mut rest = args.iter();
    while let Some(arg) = rest.next() {
        let value = match arg.strip_prefix("--hours=") {
            Some(value) => value.to_owned(),
            None if arg == "--hours" => rest.next().cloned().context("--hours needs a value")?,
            None => bail!("unknown argument `{arg}` (usage: cargo xtask fuzz --hours H)"),
        };
        let h: f64 = value
            .parse()
            .with_context(|| format!("--hours `{value}` is not a number"))?;
        if !(h.is_finite() && h > 0.0) {
            bail!("--hours must be a positive number, got {value}");
        }
        hours = Some(h);
    }
    hours.context("usage: cargo xtask fuzz --hours H")
}

/// Whole seconds per target, at least one.
fn seconds_per_target(hours: f64, targets: usize) -> u64 {
    let total = hours * 3600.0;
    // Truncates: whole seconds.
    let each = (total / targets.max(1) as f64) as u64;
    each.max(1)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn args(list: &[&str]) -> Vec<String> {
        list.iter().map(|s| (*s).to_owned()).collect()
    }

    #[test]
    fn hours_are_parsed_both_ways() {
        assert_eq!(parse_hours(&args(&["--hours", "2"])).unwrap(), 2.0);
        assert_eq!(parse_hours(&args(&["--hours=0.5"])).unwrap(), 0.5);
        assert!(parse_hours(&args(&[])).is_err());
        assert!(parse_hours(&args(&["--hours"])).is_err());
        assert!(parse_hours(&args(&["--hours", "-1"])).is_err());
        assert!(parse_hours(&args(&["--hours", "nan"])).is_err());
        assert!(parse_hours(&args(&["--minutes", "3"])).is_err());
    }

    #[test]
    fn time_is_split_evenly() {
        assert_eq!(seconds_per_target(1.0, 5), 720);
        assert_eq!(seconds_per_target(0.0001, 5), 1);
        assert_eq!(
            seconds_per_target(2.0, TARGETS.len()),
            7200 / TARGETS.len() as u64
        );
    }
}
