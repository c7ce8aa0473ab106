//! `cargo xtask`: SmoothRL's project automation.
//!
//! - `cargo xtask setup`  installs what the build and tests need (idempotent).
//! - `cargo xtask train`  setup if needed, then the main job: a simulated training run.
//! - `cargo xtask test`   setup if needed, then the whole suite, with a summary.
//! - `cargo xtask test --under-load`  the vcan tests only, with two CPU-bound processes
//!   beside them.
//! - `cargo xtask fuzz --hours H`  runs every fuzz target, `H` hours in all.
//! - `cargo xtask vm-test BIN [ARGS...]`  runs one test binary inside the vcan micro-VM.
//! - `cargo xtask bench-compare`  times the learner's steps against the PyTorch reference;
//!   `cargo xtask bench-compare executor` the executor's decision frame against Ruckig.

mod args;
mod bench_compare;
mod bench_executor;
mod cortex_m7;
mod fuzz;
mod process;
mod setup;
mod suite;
mod vm;

use std::path::PathBuf;
use std::process::ExitCode;

const USAGE: &str = "\
usage: cargo xtask <command>

commands:
  setup              install libtorch (and, where the kernel has no vcan, QEMU and a kernel),
                     and for the tests the thumbv7em-none-eabihf target and qemu-system-arm
  train [ARGS...]    setup, then `smoothrl train` (extra ARGS are passed on)
  test               setup, then fmt, clippy, all tests, the no_std proof, the Cortex-M7
                     firmware on QEMU, the vcan tests and a short run of every fuzz target
  test --under-load  setup, then the vcan tests only, with two CPU-bound processes beside
                     them (a loaded machine: every deadline must still hold)
  fuzz --hours H     run every cargo-fuzz target in fuzz/ (nightly), H hours in all split
                     evenly, on fuzz/corpus/<target> and the tracked seeds fuzz/seeds/<target>
  vm-test BIN [ARGS...]
                     run a test binary built on this host inside the vcan micro-VM
  bench-compare [--passes N] [--threads N] [--warmup N] [--iters N]
                     time the learner's critic and actor steps against the PyTorch eager
                     reference (host-learner/bench-ref), with the machine's sgemm floor
  bench-compare executor [--passes N] [--ticks N] [--samples N] [--callgrind-ticks N]
                     the executor's worst decision-frame tick against Ruckig (PyPI ruckig,
                     installed into .deps/python), then its instructions per tick:
                     callgrind here, the Cortex-M7 firmware on QEMU
  help               this text";

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let root = workspace_root();
    let result = match args.first().map(String::as_str) {
        Some("setup") => setup::for_tests(&root).map(|_| ()),
        Some("train") => suite::train(&root, &args[1..]),
        Some("test") => match args.get(1).map(String::as_str) {
            None => suite::test(&root),
            Some("--under-load") if args.len() == 2 => {
                suite::vcan_under_load(&root, suite::LOAD_PROCESSES)
            }
            Some(other) => Err(anyhow::anyhow!(
                "`test` takes no argument or `--under-load`, not `{other}`\n\n{USAGE}"
            )),
        },
        // The CPU-bound process of `test --under-load` (not for people).
        Some(suite::BURN_COMMAND) => suite::burn_cpu(),
        Some("fuzz") => fuzz::command(&root, &args[1..]),
        Some("vm-test") => vm_test(&root, &args[1..]),
        Some("bench-compare") => bench_compare::run(&root, &args[1..]),
        Some("help" | "-h" | "--help") | None => {
            println!("{USAGE}");
            Ok(())
        }
        Some(other) => Err(anyhow::anyhow!("unknown command `{other}`\n\n{USAGE}")),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("xtask: error: {error:#}");
            ExitCode::FAILURE
        }
    }
}

fn vm_test(root: &std::path::Path, args: &[String]) -> anyhow::Result<()> {
    let (binary, rest) = args
        .split_first()
        .ok_or_else(|| anyhow::anyhow!("vm-test needs a test binary\n\n{USAGE}"))?;
    let env = setup::run(root)?;
    let vm = env
        .vm
        .ok_or_else(|| anyhow::anyhow!("this host has vcan: run the binary directly"))?;
    let run = vm::TestRun {
        name: binary.clone(),
        binary: PathBuf::from(binary),
        args: rest.to_vec(),
    };
    let outcome = vm.run(root, &[run])?;
    outcome.ensure_passed()
}

/// The workspace root: the folder above this crate's manifest.
fn workspace_root() -> PathBuf {
    let manifest_dir = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    manifest_dir
        .parent()
        .map(PathBuf::from)
        .unwrap_or(manifest_dir)
}
