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
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

/// Every target in `fuzz/Cargo.toml`, in the order they run.
pub const TARGETS: &[&str] = &[
    "stream_decoder",
    "payload_decoder",
    "can_decoder",
    "sealed_frames",
    "handshake",
    "executor",
    "host_drive",
    "episode_transitions",
];

/// Fuzzing time per target inside `cargo xtask test` (longer runs: `cargo xtask fuzz`). With
/// about 5 s of start-up per target the step stays under three minutes on a 2-core machine.
pub const SUITE_SECONDS_PER_TARGET: u64 = 15;

/// An input that runs longer than this is a failure (libFuzzer's `-timeout`): a decoder or
/// state machine that an input can stall is a denial of service.
pub const SLOW_INPUT_SECONDS: u64 = 10;

/// What one target's run did, from libFuzzer's final statistics.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct TargetRun {
    /// Inputs executed.
    pub executions: u64,
    /// Seconds it ran.
    pub seconds: u64,
    /// Coverage features (edges) and their combinations (`cov`, `ft`) at the end.
    pub cov: u64,
    /// libFuzzer's feature count at the end.
    pub features: u64,
}

/// Runs every target for `seconds` each; a crash, a slow input (or a build failure) is an
/// error. Returns each target's figures.
pub fn run_all(root: &Path, seconds: u64) -> Result<Vec<(&'static str, TargetRun)>> {
    let mut runs = Vec::new();
    for target in TARGETS {
        let run = run_target(root, target, seconds)?;
        say(format!(
            "fuzz: {target}: {} executions in {} s ({} per second), cov {}, ft {}",
            run.executions,
            run.seconds,
            run.executions / run.seconds.max(1),
            run.cov,
            run.features
        ));
        runs.push((*target, run));
    }
    Ok(runs)
}

/// The target's two corpus folders: its own (written) and the tracked seeds (read), if any.
fn corpus_folders(root: &Path, target: &str) -> Result<Vec<PathBuf>> {
    let corpus = root.join("fuzz").join("corpus").join(target);
    std::fs::create_dir_all(&corpus).with_context(|| format!("creating {}", corpus.display()))?;
    let mut folders = vec![corpus];
    let seeds = root.join("fuzz").join("seeds").join(target);
    if seeds.is_dir() {
        folders.push(seeds);
    }
    Ok(folders)
}

/// `cargo +nightly fuzz run <target> <corpus> [<seeds>] -- -max_total_time=<seconds> …`,
/// libFuzzer's output kept in `fuzz/logs/<target>.log` (its tail printed on failure).
fn run_target(root: &Path, target: &str, seconds: u64) -> Result<TargetRun> {
    let logs = root.join("fuzz").join("logs");
    std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
    let log_path = logs.join(format!("{target}.log"));
    let log = std::fs::File::create(&log_path)
        .with_context(|| format!("creating {}", log_path.display()))?;
    let mut command = Command::new("rustup");
    command
        .current_dir(root)
        .args(["run", "nightly", "cargo", "fuzz", "run", target])
        .args(corpus_folders(root, target)?)
        .arg("--")
        .arg(format!("-max_total_time={seconds}"))
        .arg(format!("-timeout={SLOW_INPUT_SECONDS}"))
        .arg("-print_final_stats=1")
        .stderr(log);
    let ok = status(&mut command)?;
    let text = std::fs::read_to_string(&log_path)
        .with_context(|| format!("reading {}", log_path.display()))?;
    if !ok {
        let tail: Vec<&str> = text.lines().rev().take(40).collect();
        for line in tail.iter().rev() {
            eprintln!("{line}");
        }
        bail!(
            "fuzz target {target} failed: see fuzz/artifacts/{target} and {}",
            log_path.display()
        );
    }
    parse_final_stats(&text)
        .with_context(|| format!("no final statistics in {}", log_path.display()))
}

/// The executions, time and coverage of a libFuzzer log (`-print_final_stats=1`).
fn parse_final_stats(log: &str) -> Option<TargetRun> {
    let stat = |name: &str| {
        log.lines()
            .rev()
            .find_map(|l| l.strip_prefix(name))
            .and_then(|v| v.trim().parse::<u64>().ok())
    };
    let executions = stat("stat::number_of_executed_units:")?;
    let done = log
        .lines()
        .rev()
        .find(|l| l.split_whitespace().nth(1) == Some("DONE"))?;
    let field = |name: &str| {
        let mut words = done.split_whitespace();
        words.find(|w| *w == name)?;
        words.next()?.parse::<u64>().ok()
    };
    let seconds = log
        .lines()
        .rev()
        .find_map(|l| l.strip_prefix("Done "))
        .and_then(|l| l.split(" runs in ").nth(1))
        .and_then(|l| l.split_whitespace().next())
        .and_then(|v| v.parse::<u64>().ok())?;
    Some(TargetRun {
        executions,
        seconds,
        cov: field("cov:")?,
        features: field("ft:")?,
    })
}

/// Covered and total edges of the code a target is meant to reach, from one pass over its
/// corpus with `-print_coverage=1`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Reach {
    /// postcard's decoder (`postcard::de`).
    pub postcard_decode: (u64, u64),
    /// The wire protocol crate.
    pub protocol: (u64, u64),
    /// The executor (`firmware-core/src/executor.rs`).
    pub executor: (u64, u64),
    /// The host side (`host-core`).
    pub host_core: (u64, u64),
}

/// Runs the built `target` once over its corpus and sums the edges of the functions it
/// prints, by area.
fn reach(root: &Path, target: &str) -> Result<Reach> {
    let binary = fuzz_binary(root, target)?;
    let output = Command::new(&binary)
        .args(["-runs=0", "-print_coverage=1"])
        .args(corpus_folders(root, target)?)
        .output()
        .with_context(|| format!("running {}", binary.display()))?;
    Ok(parse_reach(&String::from_utf8_lossy(&output.stderr)))
}

fn parse_reach(text: &str) -> Reach {
    let mut reach = Reach::default();
    for line in text.lines() {
        let Some(rest) = line
            .strip_prefix("COVERED_FUNC: ")
            .or_else(|| line.strip_prefix("UNCOVERED_FUNC: "))
        else {
            continue;
        };
        // `hits: H edges: A/B <function> <path>:<line>`
        let mut words = rest.split_whitespace();
        let Some(edges) = words.nth(3) else { continue };
        let Some((covered, total)) = edges.split_once('/') else {
            continue;
        };
        let (Ok(covered), Ok(total)) = (covered.parse::<u64>(), total.parse::<u64>()) else {
            continue;
        };
        let location = words.next_back().unwrap_or_default();
        let function: Vec<&str> = words.collect();
        let function = function.join(" ");
        let area = if location.contains("/postcard-") && function.contains("postcard::de") {
            Some(&mut reach.postcard_decode)
        } else if location.contains("/protocol/src/") {
            Some(&mut reach.protocol)
        } else if location.contains("/firmware-core/src/executor.rs") {
            Some(&mut reach.executor)
        } else if location.contains("/host-core/src/") {
            Some(&mut reach.host_core)
        } else {
            None
        };
        if let Some((c, t)) = area {
            *c += covered;
            *t += total;
        }
    }
    reach
}

/// The instrumented binary `cargo fuzz build` made for `target`.
fn fuzz_binary(root: &Path, target: &str) -> Result<PathBuf> {
    let targets = root.join("fuzz").join("target");
    let entries =
        std::fs::read_dir(&targets).with_context(|| format!("reading {}", targets.display()))?;
    entries
        .filter_map(|e| e.ok())
        .map(|e| e.path().join("release").join(target))
        .find(|p| p.is_file())
        .with_context(|| format!("no fuzz binary for {target} under {}", targets.display()))
}

/// `cargo xtask fuzz --hours H`: every target for `H` hours in all, split evenly, then
/// the campaign's table: executions per target and the edges reached in the decoder, the
/// protocol, the executor and the host.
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
    let runs = run_all(root, per_target)?;
    say(format!(
        "fuzz: every target ran without a crash or a slow input ({:.0} s)",
        started.elapsed().as_secs_f64()
    ));
    let edges = |(c, t): (u64, u64)| {
        if t == 0 {
            "-".to_owned()
        } else {
            format!("{c}/{t}")
        }
    };
    println!(
        "| target | executions | per second | crashes | postcard decode | protocol | executor | host-core |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    let mut total = 0u64;
    for (target, run) in &runs {
        let r = reach(root, target)?;
        total = total.saturating_add(run.executions);
        println!(
            "| {target} | {} | {} | 0 | {} | {} | {} | {} |",
            run.executions,
            run.executions / run.seconds.max(1),
            edges(r.postcard_decode),
            edges(r.protocol),
            edges(r.executor),
            edges(r.host_core)
        );
    }
    println!("| all | {total} | | 0 | | | | |");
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
    fn final_statistics_are_read_from_the_log() {
        let log = "#65536\tpulse  cov: 10 ft: 20 corp: 3/4b\n\
                   #107481\tDONE   cov: 766 ft: 3739 corp: 585/56Kb lim: 240 exec/s: 4133 rss: 453Mb\n\
                   Done 107481 runs in 26 second(s)\n\
                   stat::number_of_executed_units: 107481\n\
                   stat::average_exec_per_sec:     4133\n";
        assert_eq!(
            parse_final_stats(log),
            Some(TargetRun {
                executions: 107481,
                seconds: 26,
                cov: 766,
                features: 3739
            })
        );
        assert_eq!(
            parse_final_stats("==1== ERROR: libFuzzer: deadly signal"),
            None
        );
    }

    #[test]
    fn coverage_lines_are_summed_by_area() {
        let text = "COVERED_FUNC: hits: 81 edges: 75/206 <postcard::de::deserializer::Deserializer<F> as serde::de::Deserializer>::deserialize_u32 /root/.cargo/registry/src/x/postcard-1.1.1/src/de/deserializer.rs:200\n\
                    UNCOVERED_FUNC: hits: 0 edges: 0/4 postcard::de::from_bytes /root/.cargo/registry/src/x/postcard-1.1.1/src/de/mod.rs:10\n\
                    COVERED_FUNC: hits: 5 edges: 3/9 protocol::framing::crc32 /work/main/protocol/src/framing.rs:43\n\
                    COVERED_FUNC: hits: 5 edges: 7/8 firmware_core::executor::Executor<2>::tick /work/main/firmware-core/src/executor.rs:300\n\
                    COVERED_FUNC: hits: 1 edges: 2/2 core::ptr::drop_glue::<u8> /rustc/x/library/core/src/ptr/mod.rs:825\n";
        let r = parse_reach(text);
        assert_eq!(r.postcard_decode, (75, 210));
        assert_eq!(r.protocol, (3, 9));
        assert_eq!(r.executor, (7, 8));
        assert_eq!(r.host_core, (0, 0));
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
