//! `cargo xtask bench-compare executor`: the executor's decision-frame tick against Ruckig
//! (PyPI `ruckig`, `firmware-core/benches/ruckig_peer.py`) on the same machine, in one
//! run, then the tick counted in instructions: callgrind on this machine, and the
//! Cortex-M7 firmware on QEMU's `mps2-an500` (both FPU variants) where qemu-system-arm is
//! installed.
//!
//! The timing sides alternate for `--passes` passes, never at once; each side's best pass
//! is compared (for the executor the pass with the lowest worst decision frame, for Ruckig
//! the one with the lowest median). Times are the thread's CPU time (the executor) and
//! Ruckig's own `calculation_duration`, both of which leave out preemption.

use crate::cortex_m7::{self, Fpu};
use crate::process::{cargo, say, status, which};
use anyhow::{Context, Result, bail};
use serde_json::Value;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

/// How the comparison runs.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Options {
    passes: u64,
    ticks: u64,
    samples: u64,
    callgrind_ticks: u64,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            passes: 3,
            ticks: 200_000,
            samples: 5_000,
            callgrind_ticks: 60_000,
        }
    }
}

fn parse_options(args: &[String]) -> Result<Options> {
    let mut o = Options::default();
    crate::args::counts(
        "bench-compare executor",
        args,
        &mut [
            ("--passes", &mut o.passes),
            ("--ticks", &mut o.ticks),
            ("--samples", &mut o.samples),
            ("--callgrind-ticks", &mut o.callgrind_ticks),
        ],
    )?;
    Ok(o)
}

fn captured(command: &mut Command, what: &str) -> Result<String> {
    say(format!("$ {}", crate::process::display(command)));
    let output = command
        .stderr(Stdio::inherit())
        .output()
        .with_context(|| format!("cannot start the {what}"))?;
    if !output.status.success() {
        bail!("the {what} failed ({})", output.status);
    }
    Ok(String::from_utf8_lossy(&output.stdout).into_owned())
}

/// The last stdout line that parses as a JSON object with `"side": side`.
fn report(text: &str, side: &str) -> Result<Value> {
    text.lines()
        .rev()
        .filter_map(|line| serde_json::from_str::<Value>(line.trim()).ok())
        .find(|value| value["side"] == side)
        .with_context(|| format!("no JSON report from the {side} side in its output"))
}

fn field(value: &Value, path: &[&str]) -> Result<f64> {
    let mut v = value;
    for key in path {
        v = &v[*key];
    }
    v.as_f64()
        .with_context(|| format!("no {} in {value}", path.join(".")))
}

/// Percentiles of the callgrind profiles `prefix.1`, `prefix.2`, ...: one call each.
fn dumped_totals(dir: &Path, prefix: &str) -> Result<Vec<u64>> {
    let mut totals = Vec::new();
    for entry in std::fs::read_dir(dir)? {
        let path = entry?.path();
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        if !name.starts_with(prefix) || name == prefix {
            continue;
        }
        let text = std::fs::read_to_string(&path)?;
        if let Some(total) = text
            .lines()
            .find_map(|l| {
                l.strip_prefix("totals:")
                    .or_else(|| l.strip_prefix("summary:"))
            })
            .and_then(|t| t.trim().parse::<u64>().ok())
            .filter(|&t| t > 0)
        {
            totals.push(total);
        }
    }
    totals.sort_unstable();
    Ok(totals)
}

fn summary_of(sorted: &[u64]) -> String {
    match sorted.last() {
        None => "no calls".to_owned(),
        Some(max) => format!(
            "max {max}, p50 {}, mean {:.0} ({} calls)",
            sorted[sorted.len() / 2],
            sorted.iter().sum::<u64>() as f64 / sorted.len() as f64,
            sorted.len()
        ),
    }
}

/// Instructions per decision-frame tick (one profile per call) and the mean of the
/// steady ticks, counted by callgrind.
fn callgrind(root: &Path, ticks: u64) -> Result<(Vec<u64>, f64)> {
    let binary = root.join("target/release/examples/tick_instructions");
    let dir = std::env::temp_dir().join(format!("smoothrl-callgrind-{}", std::process::id()));
    if dir.exists() {
        std::fs::remove_dir_all(&dir)?;
    }
    std::fs::create_dir_all(&dir)?;
    let run = |function: &str, dump: bool, out: &str| -> Result<()> {
        let mut command = Command::new("valgrind");
        command
            .arg("--tool=callgrind")
            .arg("--collect-atstart=no")
            .arg(format!("--toggle-collect=tick_instructions::{function}"))
            .arg(format!("--callgrind-out-file={}", dir.join(out).display()));
        if dump {
            // One profile per call.
            command.arg(format!("--dump-after=tick_instructions::{function}"));
        }
        command
            .arg(&binary)
            .arg(ticks.to_string())
            .stdout(Stdio::null())
            .stderr(Stdio::null());
        if !status(&mut command)? {
            bail!("valgrind --tool=callgrind failed");
        }
        Ok(())
    };
    run("decision_tick", true, "decision")?;
    let decisions = dumped_totals(&dir, "decision")?;
    run("servo_tick", false, "steady")?;
    let text = std::fs::read_to_string(dir.join("steady")).unwrap_or_default();
    let total = text
        .lines()
        .find_map(|l| {
            l.strip_prefix("totals:")
                .or_else(|| l.strip_prefix("summary:"))
        })
        .and_then(|t| t.trim().parse::<f64>().ok())
        .unwrap_or(0.0);
    // Servo ticks that step no frame: all but one in RATIO of them.
    let steady_calls = ticks as f64 * 19.0 / 20.0;
    let _ = std::fs::remove_dir_all(&dir);
    Ok((decisions, total / steady_calls))
}

/// `cargo xtask bench-compare executor [--passes N] [--ticks N] [--samples N]
/// [--callgrind-ticks N]`.
pub fn run(root: &Path, args: &[String]) -> Result<()> {
    let options = parse_options(args)?;
    let python_path = crate::setup::ensure_ruckig(root)?;
    let mut build = cargo();
    build.current_dir(root).args([
        "build",
        "--release",
        "-p",
        "firmware-core",
        "--example",
        "tick_latency",
        "--example",
        "tick_instructions",
    ]);
    if !status(&mut build)? {
        bail!("building the executor's examples failed");
    }

    let mut ours = Vec::new();
    let mut theirs = Vec::new();
    for pass in 1..=options.passes {
        say(format!("pass {pass}/{}", options.passes));
        let mut latency = Command::new(root.join("target/release/examples/tick_latency"));
        latency.args([options.ticks.to_string(), "--json".to_owned()]);
        ours.push(report(
            &captured(&mut latency, "tick_latency run")?,
            "executor",
        )?);
        let mut peer = Command::new("python3");
        peer.current_dir(root)
            .arg("firmware-core/benches/ruckig_peer.py")
            .args(["--samples", &options.samples.to_string()])
            .env("PYTHONPATH", &python_path);
        theirs.push(report(&captured(&mut peer, "Ruckig peer")?, "ruckig")?);
    }
    let worst = |v: &Value| field(v, &["cpu_ns", "decision_tick", "max"]);
    let median = |v: &Value| field(v, &["calculation_us", "p50"]);
    let best_ours = ours
        .iter()
        .min_by(|a, b| {
            worst(a)
                .unwrap_or(f64::MAX)
                .total_cmp(&worst(b).unwrap_or(f64::MAX))
        })
        .context("no executor pass")?;
    let best_theirs = theirs
        .iter()
        .min_by(|a, b| {
            median(a)
                .unwrap_or(f64::MAX)
                .total_cmp(&median(b).unwrap_or(f64::MAX))
        })
        .context("no Ruckig pass")?;

    let callgrind = if which("valgrind").is_some() {
        Some(callgrind(root, options.callgrind_ticks)?)
    } else {
        say("valgrind is not installed: no instruction counts on this machine");
        None
    };
    let qemu = which("qemu-system-arm");
    let mut m7 = Vec::new();
    if let Some(qemu) = &qemu {
        let here = cortex_m7::host_setpoints(36_000)?;
        for fpu in [Fpu::Double, Fpu::Single] {
            let elf = cortex_m7::build(root, fpu, 36_000)?;
            let report = cortex_m7::run(qemu, &elf, Duration::from_secs(1200))?;
            // Counts of a firmware that computes something else would compare nothing.
            if report.setpoints != here {
                bail!(
                    "the Cortex-M7 firmware ({}) issued other setpoints than this machine",
                    fpu.label()
                );
            }
            m7.push((fpu, report));
        }
    } else {
        say(
            "qemu-system-arm is not installed (`cargo xtask setup` installs it): no Cortex-M7 counts",
        );
    }

    println!();
    println!("bench-compare executor: the decision-frame tick against Ruckig, same machine");
    println!("machine: {}", crate::bench_compare::machine());
    for (i, (o, t)) in ours.iter().zip(&theirs).enumerate() {
        println!(
            "pass {}: executor decision frame max {:.1} µs, p50 {:.1} µs (CPU, {} ticks); \
             Ruckig calculate p50 {:.1} µs, p99 {:.1} µs, max {:.1} µs ({} states, {} failed)",
            i + 1,
            worst(o)? / 1e3,
            field(o, &["cpu_ns", "decision_tick", "p50"])? / 1e3,
            options.ticks,
            median(t)?,
            field(t, &["calculation_us", "p99"])?,
            field(t, &["calculation_us", "max"])?,
            options.samples,
            t["failed"].as_u64().unwrap_or(0)
        );
    }
    let ours_worst_us = worst(best_ours)? / 1e3;
    let theirs_p50 = median(best_theirs)?;
    println!(
        "best passes: executor worst decision frame {ours_worst_us:.1} µs, p50 {:.1} µs; \
         Ruckig median {theirs_p50:.1} µs",
        field(best_ours, &["cpu_ns", "decision_tick", "p50"])? / 1e3
    );
    println!(
        "ratio: worst decision frame / Ruckig median = {:.2} (aim <= 0.20); steady servo tick \
         p50 {:.2} µs",
        ours_worst_us / theirs_p50,
        field(best_ours, &["cpu_ns", "tick", "p50"])? / 1e3
    );
    if let Some((decisions, steady_mean)) = &callgrind {
        println!(
            "callgrind (x86-64 instructions, {} ticks): decision frame {}; steady servo tick \
             mean {steady_mean:.0}",
            options.callgrind_ticks,
            summary_of(decisions)
        );
    }
    for (fpu, report) in &m7 {
        println!("{}", cortex_m7::summary(report, *fpu));
        if let Some(d) = report.calls.get("decision_tick") {
            println!(
                "  worst decision frame = {:.0} % of a 1 kHz period at 480 MHz, one instruction a \
                 cycle (aim <= 10 %: 48000 instructions)",
                100.0 * d.max / 480_000.0
            );
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn options_parse_and_reject_what_they_do_not_know() {
        let args = |list: &[&str]| list.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        assert_eq!(parse_options(&[]).expect("defaults"), Options::default());
        let o = parse_options(&args(&["--passes", "2", "--ticks", "1000"])).expect("parse");
        assert_eq!((o.passes, o.ticks), (2, 1000));
        assert!(parse_options(&args(&["--ticks"])).is_err());
        assert!(parse_options(&args(&["--ticks", "0"])).is_err());
        assert!(parse_options(&args(&["--fast", "1"])).is_err());
    }

    #[test]
    fn reports_and_fields_are_found() {
        let text = "noise\n{\"side\": \"ruckig\", \"calculation_us\": {\"p50\": 29.0}}\n";
        let r = report(text, "ruckig").expect("report");
        assert_eq!(field(&r, &["calculation_us", "p50"]).expect("p50"), 29.0);
        assert!(field(&r, &["calculation_us", "p99"]).is_err());
        assert!(report(text, "executor").is_err());
    }

    #[test]
    fn dumps_are_read_one_call_each() {
        let dir = std::env::temp_dir().join(format!("xtask-dumps-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        for (i, total) in [300u64, 100, 200].iter().enumerate() {
            let body = format!("events: Ir\nsummary: {total}\ntotals: {total}\n");
            std::fs::write(dir.join(format!("decision.{}", i + 1)), body).expect("write");
        }
        std::fs::write(dir.join("decision"), "totals: 0\n").expect("write");
        let totals = dumped_totals(&dir, "decision").expect("read");
        assert_eq!(totals, vec![100, 200, 300]);
        std::fs::remove_dir_all(&dir).expect("cleanup");
    }
}
