//! `cargo xtask bench-compare`: the learner's critic and actor steps (the `learner`
//! bench in its JSON mode) against the PyTorch eager reference
//! `host-learner/bench-ref/learner_ref.py`, in one run, on the same thread count.
//!
//! The two sides run one after the other, never at once, alternating for `--passes`
//! passes; each side's best pass (lowest median) is compared. The reference also measures
//! the machine's sgemm rate and counts each step's matmul FLOPs, which give a floor time
//! (FLOPs / sgemm rate): each side is reported as a fraction of it (floor / measured).

use crate::process::{cargo, say};
use anyhow::{Context, Result, bail};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

const STEPS: [&str; 2] = ["critic_step", "actor_step"];

/// How the comparison runs.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Options {
    passes: u64,
    threads: u64,
    warmup: u64,
    iters: u64,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            passes: 3,
            threads: 2,
            warmup: 5,
            iters: 20,
        }
    }
}

fn parse_options(args: &[String]) -> Result<Options> {
    let mut o = Options::default();
    crate::args::counts(
        "bench-compare",
        args,
        &mut [
            ("--passes", &mut o.passes),
            ("--threads", &mut o.threads),
            ("--warmup", &mut o.warmup),
            ("--iters", &mut o.iters),
        ],
    )?;
    Ok(o)
}

/// One side's timings of one pass: median and minimum milliseconds per step kind.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Timing {
    median_ms: f64,
    min_ms: f64,
}

fn timing(report: &Value, step: &str) -> Result<Timing> {
    let field = |name: &str| {
        report[step][name]
            .as_f64()
            .with_context(|| format!("report has no {step}.{name}: {report}"))
    };
    Ok(Timing {
        median_ms: field("median_ms")?,
        min_ms: field("min_ms")?,
    })
}

/// The last stdout line of `lines` that parses as a JSON object with `"side": side`.
fn find_report(lines: &str, side: &str) -> Result<Value> {
    lines
        .lines()
        .rev()
        .filter_map(|line| serde_json::from_str::<Value>(line.trim()).ok())
        .find(|value| value["side"] == side)
        .with_context(|| format!("no JSON report from the {side} side in its output"))
}

fn run_captured(command: &mut Command, what: &str) -> Result<String> {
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

/// The folder holding the `torch` Python package: the parent of `LIBTORCH` (cargo sets it
/// from `.cargo/config.toml`), else `.deps/pytorch`.
fn torch_python_path(root: &Path) -> PathBuf {
    std::env::var_os("LIBTORCH")
        .map(PathBuf::from)
        .and_then(|libtorch| libtorch.parent().map(Path::to_path_buf))
        .unwrap_or_else(|| root.join(".deps/pytorch"))
}

fn ours(root: &Path, options: Options) -> Result<Value> {
    let mut command = cargo();
    command
        .current_dir(root)
        .args([
            "bench",
            "--quiet",
            "-p",
            "host-learner",
            "--bench",
            "learner",
        ])
        .env("SMOOTHRL_BENCH_JSON", "1")
        .env("SMOOTHRL_BENCH_DEVICE", "cpu")
        .env("SMOOTHRL_BENCH_THREADS", options.threads.to_string())
        .env("SMOOTHRL_BENCH_WARMUP", options.warmup.to_string())
        .env("SMOOTHRL_BENCH_ITERS", options.iters.to_string());
    find_report(&run_captured(&mut command, "learner bench")?, "ours")
}

fn reference(root: &Path, options: Options) -> Result<Value> {
    let python_path = torch_python_path(root);
    if !python_path.join("torch").is_dir() {
        bail!(
            "no PyTorch under {} (run `cargo xtask setup`)",
            python_path.display()
        );
    }
    let mut command = Command::new("python3");
    command
        .current_dir(root)
        .arg("-W")
        .arg("ignore")
        .arg("host-learner/bench-ref/learner_ref.py")
        .args(["--threads", &options.threads.to_string()])
        .args(["--warmup", &options.warmup.to_string()])
        .args(["--iters", &options.iters.to_string()])
        .env("PYTHONPATH", &python_path);
    find_report(
        &run_captured(&mut command, "PyTorch reference")?,
        "reference",
    )
}

/// The CPU model and the number of logical CPUs.
pub(crate) fn machine() -> String {
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = cpuinfo
        .lines()
        .find_map(|line| line.strip_prefix("model name"))
        .and_then(|rest| rest.split_once(':'))
        .map(|(_, name)| name.trim().to_owned())
        .unwrap_or_else(|| "unknown CPU".to_owned());
    let cores = std::thread::available_parallelism().map_or(0, usize::from);
    format!("{model}, {cores} logical CPUs")
}

fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .map(|text| {
            text.split_whitespace()
                .take(3)
                .collect::<Vec<_>>()
                .join(" ")
        })
        .unwrap_or_else(|| "unknown".to_owned())
}

/// The pass with the lowest median of `step`.
fn best(passes: &[Value], step: &str) -> Result<Timing> {
    let mut timings = passes
        .iter()
        .map(|pass| timing(pass, step))
        .collect::<Result<Vec<_>>>()?;
    timings.sort_by(|a, b| a.median_ms.total_cmp(&b.median_ms));
    timings
        .first()
        .copied()
        .with_context(|| format!("no timings of {step}"))
}

/// One row of the summary: the step, its FLOPs and floor, both sides and their ratios.
fn summary_row(step: &str, flops: f64, sgemm_gflops: f64, ours: Timing, theirs: Timing) -> String {
    let floor_ms = flops / (sgemm_gflops * 1e9) * 1e3;
    format!(
        "{step:<12} {:>7.2} GFLOP {floor_ms:>8.1} ms {:>10.1} ms {:>10.1} ms {:>8.2}x {:>9.0} % {:>9.0} %",
        flops / 1e9,
        ours.median_ms,
        theirs.median_ms,
        theirs.median_ms / ours.median_ms,
        100.0 * floor_ms / ours.median_ms,
        100.0 * floor_ms / theirs.median_ms,
    )
}

/// `cargo xtask bench-compare [--passes N] [--threads N] [--warmup N] [--iters N]`, or
/// `cargo xtask bench-compare executor ...` (see `bench_executor`).
pub fn run(root: &Path, args: &[String]) -> Result<()> {
    if args.first().map(String::as_str) == Some("executor") {
        return crate::bench_executor::run(root, &args[1..]);
    }
    let options = parse_options(args)?;
    let load_before = load_average();
    let mut ours_passes = Vec::new();
    let mut reference_passes = Vec::new();
    for pass in 1..=options.passes {
        say(format!("pass {pass}/{}", options.passes));
        ours_passes.push(ours(root, options)?);
        reference_passes.push(reference(root, options)?);
    }
    let load_after = load_average();

    let first = &reference_passes[0];
    let sgemm = reference_passes
        .iter()
        .filter_map(|pass| pass["sgemm_gflops"].as_f64())
        .fold(f64::NAN, f64::max);
    if !sgemm.is_finite() || sgemm <= 0.0 {
        bail!("the reference reported no sgemm rate: {first}");
    }
    println!();
    println!(
        "bench-compare: learner steps, ours (tch/libtorch) against the PyTorch eager reference"
    );
    println!("machine: {}", machine());
    println!(
        "threads: {} each side; {} pass(es) of {} warm-up + {} timed steps per side, \
         alternating; best pass per side",
        options.threads, options.passes, options.warmup, options.iters
    );
    println!(
        "load average (1, 5, 15 min): {load_before} before, {load_after} after \
         (anything above 0 is other work sharing the cores)"
    );
    println!(
        "reference: PyTorch {}; sgemm rate: {sgemm:.1} GFLOP/s (2048² float32 matmul, best of \
         20, best pass)",
        first["torch"].as_str().unwrap_or("?")
    );
    println!();
    for (index, (o, r)) in ours_passes.iter().zip(&reference_passes).enumerate() {
        let mut line = format!("pass {}:", index + 1);
        for step in STEPS {
            let (o, r) = (timing(o, step)?, timing(r, step)?);
            line.push_str(&format!(
                "  {step} ours {:.1} ms (min {:.1}), reference {:.1} ms (min {:.1});",
                o.median_ms, o.min_ms, r.median_ms, r.min_ms
            ));
        }
        println!("{}", line.trim_end_matches(';'));
    }
    println!();
    println!(
        "{:<12} {:>13} {:>11} {:>13} {:>13} {:>9} {:>11} {:>11}",
        "step", "matmul FLOPs", "floor", "ours", "reference", "ref/ours", "ours/floor", "ref/floor"
    );
    for step in STEPS {
        let flops = first["flops"][step]
            .as_f64()
            .with_context(|| format!("the reference reported no FLOPs for {step}"))?;
        println!(
            "{}",
            summary_row(
                step,
                flops,
                sgemm,
                best(&ours_passes, step)?,
                best(&reference_passes, step)?
            )
        );
    }
    println!();
    println!(
        "times are medians per step; ref/ours > 1 means ours is faster; floor = matmul FLOPs / \
         sgemm rate, and a/floor = floor / a's time"
    );
    let per_thread = reference_passes
        .iter()
        .filter_map(|pass| pass["layer_gflops_per_thread"].as_f64())
        .fold(f64::NAN, f64::max);
    if per_thread.is_finite() && per_thread > 0.0 {
        println!();
        println!(
            "products alone: {per_thread:.1} GFLOP/s per thread at the steps' 256 × 512 × 512 \
             layer products, {} threads at once (best pass); no fp32 step made of them is faster \
             than its FLOPs at that rate:",
            options.threads
        );
        for step in STEPS {
            let flops = first["flops"][step].as_f64().unwrap_or(f64::NAN);
            let reference = best(&reference_passes, step)?;
            println!(
                "{}",
                product_bound_row(step, flops, per_thread, options.threads, reference)
            );
        }
    }
    Ok(())
}

/// The time of `step`'s products alone, at `per_thread` GFLOP/s on each of `threads`
/// threads, and the most `reference / ours` could then be.
fn product_bound_row(
    step: &str,
    flops: f64,
    per_thread: f64,
    threads: u64,
    reference: Timing,
) -> String {
    let products_ms = flops / (per_thread * 1e9 * threads as f64) * 1e3;
    format!(
        "{step:<12} products {products_ms:>6.1} ms: ref/ours at most {:.2}x",
        reference.median_ms / products_ms
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn options_parse_and_reject_what_they_do_not_know() {
        let args = |list: &[&str]| list.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        assert_eq!(parse_options(&[]).expect("defaults"), Options::default());
        let parsed = parse_options(&args(&["--passes", "3", "--iters", "7"])).expect("parse");
        assert_eq!((parsed.passes, parsed.iters, parsed.threads), (3, 7, 2));
        assert_eq!(Options::default().passes, 3);
        assert!(parse_options(&args(&["--passes"])).is_err());
        assert!(parse_options(&args(&["--passes", "0"])).is_err());
        assert!(parse_options(&args(&["--fast"])).is_err());
    }

    #[test]
    fn the_report_line_is_found_among_other_output() {
        let text = "warming up\n{\"side\": \"ours\", \"critic_step\": {\"median_ms\": 2.5, \
                    \"min_ms\": 2.0}}\ndone\n";
        let report = find_report(text, "ours").expect("report");
        let t = timing(&report, "critic_step").expect("timing");
        assert_eq!((t.median_ms, t.min_ms), (2.5, 2.0));
        assert!(find_report(text, "reference").is_err());
        assert!(timing(&report, "actor_step").is_err());
    }

    #[test]
    fn ratios_and_floor_fractions() {
        // 10 GFLOP at 100 GFLOP/s: a 100 ms floor.
        let row = summary_row(
            "critic_step",
            10e9,
            100.0,
            Timing {
                median_ms: 200.0,
                min_ms: 190.0,
            },
            Timing {
                median_ms: 400.0,
                min_ms: 390.0,
            },
        );
        assert!(row.contains("100.0 ms"), "{row}");
        assert!(row.contains("2.00x"), "{row}");
        assert!(row.contains("50 %") && row.contains("25 %"), "{row}");
        // 10 GFLOP on 2 threads of 50 GFLOP/s: 100 ms of products, against 150 ms.
        let bound = product_bound_row(
            "critic_step",
            10e9,
            50.0,
            2,
            Timing {
                median_ms: 150.0,
                min_ms: 140.0,
            },
        );
        assert!(
            bound.contains("100.0 ms") && bound.contains("1.50x"),
            "{bound}"
        );
    }
}
