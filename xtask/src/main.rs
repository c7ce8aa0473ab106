//! `cargo xtask`: SmoothRL's project automation.
//!
//! - `cargo xtask setup`  installs what the build and tests need (idempotent); it lists
//!   the Debian packages it lacks and asks first, `--yes` agrees ahead.
//! - `cargo xtask train`  libtorch if needed, then the main job: a simulated training run.
//! - `cargo xtask test`   setup if needed (`--yes` as for setup), then the whole suite.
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
mod system_packages;
mod vm;

use std::path::PathBuf;
use std::process::ExitCode;
use system_packages::Consent;

const USAGE: &str = "\
usage: cargo xtask <command>

commands:
  setup [--yes]      install what the test suite needs: libtorch and python packages under
                     .deps/, the thumbv7em-none-eabihf target, and the Debian packages it
                     lacks (QEMU, can-utils, libudev-dev...), which it lists and asks for
                     first; --yes agrees ahead (CI)
  train [ARGS...]    install libtorch only, then `smoothrl train` (extra ARGS are passed on)
  test [--yes]       setup, then fmt, clippy, all tests, the no_std proof, the Cortex-M7
                     firmware on QEMU, the vcan tests and a short run of every fuzz target
  test --under-load [--yes]
                     setup, then the vcan tests only, with two CPU-bound processes beside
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
    let raw: Vec<String> = std::env::args().skip(1).collect();
    let root = workspace_root();
    // `train`'s arguments are smoothrl's; it installs nothing system-wide.
    let (consent, args) = if raw.first().map(String::as_str) == Some("train") {
        (Consent::Ask, raw)
    } else {
        Consent::take_from(&raw)
    };
    let result = match args.first().map(String::as_str) {
        Some("setup") if args.len() == 1 => setup::for_tests(&root, consent).map(|_| ()),
        Some("setup") => Err(anyhow::anyhow!(
            "`setup` takes no argument but `--yes`, not `{}`\n\n{USAGE}",
            args[1..].join(" ")
        )),
        Some("train") => suite::train(&root, &args[1..]),
        Some("test") => match args.get(1).map(String::as_str) {
            None => suite::test(&root, consent),
            Some("--under-load") if args.len() == 2 => {
                suite::vcan_under_load(&root, suite::LOAD_PROCESSES, consent)
            }
            Some(other) => Err(anyhow::anyhow!(
                "`test` takes no argument or `--under-load`, not `{other}`\n\n{USAGE}"
            )),
        },
        // The CPU-bound process of `test --under-load` (not for people).
        Some(suite::BURN_COMMAND) => suite::burn_cpu(),
        Some("fuzz") => fuzz::command(&root, &args[1..]),
        Some("vm-test") => vm_test(&root, &args[1..], consent),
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

fn vm_test(root: &std::path::Path, args: &[String], consent: Consent) -> anyhow::Result<()> {
    let (binary, rest) = args
        .split_first()
        .ok_or_else(|| anyhow::anyhow!("vm-test needs a test binary\n\n{USAGE}"))?;
    let env = setup::run(root, consent)?;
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
