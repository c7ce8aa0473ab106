//! `cargo xtask test` (the whole suite, with a summary) and `cargo xtask train`.

use crate::process::{cargo, quiet_stdout, say, status, streamed};
use crate::setup::{self, Environment};
use crate::system_packages::Consent;
use crate::vm::TestRun;
use anyhow::{Context, Result, bail};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

/// Test targets that need a vcan interface, as (package, target). Their vcan tests are
/// `#[ignore]`d in a plain `cargo test`; here they run with `--ignored`.
const VCAN_TEST_TARGETS: &[(&str, &str)] = &[
    ("tests", "vcan"),
    ("tests", "vcan_motors"),
    // In hil-sim itself: only a package's own tests see `CARGO_BIN_EXE_hil-motors`.
    ("hil-sim", "vcan_motors_process"),
    // Controller and motor nodes as processes; needs `CARGO_BIN_EXE_hil-controller` too.
    ("hil-sim", "vcan_hil"),
    // The fault campaign and the authenticated run of the three binaries.
    ("hil-sim", "vcan_faults"),
];

/// `cargo xtask train`: what training needs ([`setup::for_training`]: libtorch), then
/// `smoothrl train --task toss --seed 0` (arguments after `train` replace those defaults
/// or add to them). Release mode: the simulator and the sample decoding run about an order
/// of magnitude slower in a debug build. Built without the gamepad (`serve --operator
/// gamepad`), which training does not use and whose build needs libudev.
pub fn train(root: &Path, extra: &[String]) -> Result<()> {
    setup::for_training(root)?;
    let mut command = cargo();
    command.current_dir(root).args([
        "run",
        "--release",
        "--package",
        "smoothrl",
        "--no-default-features",
        "--bin",
        "smoothrl",
        "--",
        "train",
    ]);
    let value_of = |flag: &str| -> Option<String> {
        let prefix = format!("{flag}=");
        extra.iter().enumerate().find_map(|(i, arg)| {
            if arg == flag {
                Some(extra.get(i + 1).cloned().unwrap_or_default())
            } else {
                arg.strip_prefix(&prefix).map(str::to_owned)
            }
        })
    };
    let task = value_of("--task").unwrap_or_else(|| {
        command.args(["--task", "toss"]);
        "toss".to_owned()
    });
    let seed = value_of("--seed").unwrap_or_else(|| {
        command.args(["--seed", "0"]);
        "0".to_owned()
    });
    // `smoothrl train` refuses a folder that holds a run (it would mix two runs' data), so
    // a repeated `cargo xtask train` gets the next free folder instead of an error.
    if value_of("--out").is_none() && !extra.iter().any(|a| a == "--resume") {
        let base = format!("runs/{task}-seed{seed}");
        let out = std::iter::once(base.clone())
            .chain((2..).map(|n| format!("{base}-{n}")))
            .find(|dir| !root.join(dir).exists())
            .unwrap_or(base);
        command.args(["--out", &out]);
    }
    command.args(extra);
    if !status(&mut command)? {
        bail!("the training run failed");
    }
    Ok(())
}

/// Disk a run of the suite from a clean clone fills (`target/`, `.deps/`, the fuzz
/// builds): about 15 GiB, measured; a margin on top.
const SUITE_DISK_BYTES: u64 = 20 << 30;

/// Says so before anything is built when the disk under `root` has less free space than a
/// run from a clean clone fills: short of it, builds fail midway with "No space left on
/// device" in a step's log. A warning, not an error: a warm `target/` needs far less.
fn warn_if_short_of_disk(root: &Path) {
    let free = quiet_stdout(Command::new("df").args(["--output=avail", "-B1"]).arg(root)).and_then(
        |out| {
            out.lines()
                .nth(1)
                .and_then(|l| l.trim().parse::<u64>().ok())
        },
    );
    if let Some(free) = free.filter(|&f| f < SUITE_DISK_BYTES) {
        say(format!(
            "warning: {:.1} GiB free under {}; a run from a clean clone fills about 15 GiB \
             (target/, .deps/, the fuzz builds), and a build that runs out fails midway",
            free as f64 / f64::from(1u32 << 30),
            root.display()
        ));
    }
}

/// The learner's test that holds its CUDA steps to its CPU steps (`#[ignore]`d: it needs
/// a GPU).
const CUDA_TEST: &str =
    "learner::update::tests::the_cuda_steps_equal_the_cpu_steps_where_a_gpu_is_present";

/// The first NVIDIA device node, if this machine has one: where the CUDA test can run.
fn cuda_device() -> Option<String> {
    let node = Path::new("/dev/nvidia0");
    node.exists().then(|| node.display().to_string())
}

/// `cargo xtask test`: every check, run to the end, then a summary; an error if any failed.
pub fn test(root: &Path, consent: Consent) -> Result<()> {
    let started = Instant::now();
    warn_if_short_of_disk(root);
    let env = setup::for_tests(root, consent)?;
    let mut suite = Suite::default();

    suite.run("cargo fmt --check", || {
        plain(
            cargo()
                .current_dir(root)
                .args(["fmt", "--all", "--", "--check"]),
        )?;
        // The no_std proof and the Cortex-M7 firmware are workspaces of their own.
        for manifest in ["nostd-proof/Cargo.toml", "cortex-m7/Cargo.toml"] {
            plain(cargo().current_dir(root).args([
                "fmt",
                "--manifest-path",
                manifest,
                "--",
                "--check",
            ]))?;
        }
        Ok(Counts::default())
    });
    suite.run("cargo clippy -D warnings (and with defmt)", || {
        plain(cargo().current_dir(root).args([
            "clippy",
            "--workspace",
            "--all-targets",
            "--",
            "-D",
            "warnings",
        ]))?;
        // The embedded crates' `defmt` logging compiles too (checked, not linked: a
        // microcontroller build brings the global logger).
        plain(cargo().current_dir(root).args([
            "clippy",
            "--package",
            "firmware-core",
            "--package",
            "protocol",
            "--features",
            "firmware-core/defmt,protocol/defmt",
            "--",
            "-D",
            "warnings",
        ]))
    });
    suite.run("unit, integration and doc tests", || {
        counted(cargo().current_dir(root).args(["test", "--workspace"]))
    });
    match &env.rerun {
        Ok(()) => suite.run(
            "Rerun recordings (smoothrl --features rerun), read back with rerun-sdk",
            || {
                plain(cargo().current_dir(root).args([
                    "clippy",
                    "--package",
                    "smoothrl",
                    "--features",
                    "rerun",
                    "--all-targets",
                    "--",
                    "-D",
                    "warnings",
                ]))?;
                counted(cargo().current_dir(root).args([
                    "test",
                    "--package",
                    "smoothrl",
                    "--features",
                    "rerun",
                    "--test",
                    "record",
                ]))
            },
        ),
        Err(reason) => suite.skip("Rerun recordings", reason),
    }
    match cuda_device() {
        Some(device) => suite.run(
            format!("the learner's CUDA steps against its CPU steps ({device})"),
            || {
                let mut counts = counted(cargo().current_dir(root).args([
                    "test",
                    "--package",
                    "host-learner",
                    "--lib",
                    "--",
                    "--ignored",
                    CUDA_TEST,
                ]))?;
                counts.ran_ignored = counts.passed + counts.failed;
                Ok(counts)
            },
        ),
        None => suite.skip(
            "the learner's CUDA steps against its CPU steps",
            "no CUDA device here: no /dev/nvidia0",
        ),
    }
    suite.run(
        "no_std proof (firmware-core + protocol, no std/alloc)",
        || plain(&mut nostd_proof(root, false)),
    );
    suite.run("no_std proof rejects a std leak (canary)", || {
        nostd_canary(root)
    });
    match &env.cortex_m {
        Ok(qemu) => suite.run(
            "Cortex-M7 firmware: the adversarial ticks on QEMU mps2-an500 (-icount)",
            || cortex_m7(root, qemu),
        ),
        Err(reason) => suite.skip("Cortex-M7 firmware on QEMU", reason),
    }
    suite.run(vcan_step_name(&env), || vcan_tests(root, &env));
    match &env.fuzzer {
        Ok(()) => suite.run(
            format!(
                "fuzz: {} targets, {} s each",
                crate::fuzz::TARGETS.len(),
                crate::fuzz::SUITE_SECONDS_PER_TARGET
            ),
            || {
                crate::fuzz::run_all(root, crate::fuzz::SUITE_SECONDS_PER_TARGET).map(|_| ())?;
                Ok(Counts::default())
            },
        ),
        Err(reason) => suite.skip("fuzz", reason),
    }

    suite.report(started.elapsed())
}

/// CPU-bound processes beside the vcan tests in `cargo xtask test --under-load`.
pub const LOAD_PROCESSES: usize = 2;

/// The hidden command a CPU-bound process runs.
pub const BURN_COMMAND: &str = "__burn-cpu";

/// `cargo xtask test --under-load`: setup, then the vcan tests with `processes` CPU-bound
/// processes running beside them, as on a machine that trains while it tests. Every
/// deadline of the link (handshake, silence, the controller's own) must hold there too.
pub fn vcan_under_load(root: &Path, processes: usize, consent: Consent) -> Result<()> {
    let started = Instant::now();
    let env = setup::run(root, consent)?;
    let mut suite = Suite::default();
    // Built before the load starts: the load is for the tests, not the compiler.
    let name = format!(
        "{} beside {processes} CPU-bound processes",
        vcan_step_name(&env)
    );
    suite.run(name, || {
        let runs = vcan_runs(root)?;
        let load = CpuLoad::start(processes)?;
        say(format!(
            "load: {processes} CPU-bound processes (pids {:?})",
            load.pids()
        ));
        let result = run_vcan(root, &env, &runs);
        drop(load);
        result
    });
    suite.report(started.elapsed())
}

/// CPU-bound child processes, ended when dropped.
struct CpuLoad {
    children: Vec<std::process::Child>,
}

impl CpuLoad {
    fn start(processes: usize) -> Result<Self> {
        let exe = std::env::current_exe().context("the xtask's own path")?;
        let mut children = Vec::new();
        for _ in 0..processes {
            children.push(
                Command::new(&exe)
                    .arg(BURN_COMMAND)
                    .stdin(std::process::Stdio::null())
                    .spawn()
                    .context("starting a CPU-bound process")?,
            );
        }
        Ok(Self { children })
    }

    fn pids(&self) -> Vec<u32> {
        self.children.iter().map(std::process::Child::id).collect()
    }
}

impl Drop for CpuLoad {
    fn drop(&mut self) {
        for child in &mut self.children {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// Spins one core until killed, or until the process that started it is gone.
pub fn burn_cpu() -> Result<()> {
    let parent = std::os::unix::process::parent_id();
    let mut x = 0x9e37_79b9_7f4a_7c15u64;
    loop {
        let until = Instant::now() + Duration::from_millis(100);
        while Instant::now() < until {
            for _ in 0..10_000 {
                x = std::hint::black_box(x.rotate_left(5) ^ x.wrapping_mul(0x2545_f491_4f6c_dd1d));
            }
        }
        if std::os::unix::process::parent_id() != parent {
            return Ok(());
        }
    }
}

/// Outcome of one step: passed or not, and the test counts it saw.
#[derive(Default, Clone, Copy)]
struct Counts {
    passed: u64,
    failed: u64,
    ignored: u64,
    /// Tests ignored in the plain run that this step ran (the vcan tests).
    ran_ignored: u64,
}

impl Counts {
    fn add(&mut self, other: Counts) {
        self.passed += other.passed;
        self.failed += other.failed;
        self.ignored += other.ignored;
        self.ran_ignored += other.ran_ignored;
    }

    /// Sums libtest's `test result: ok. 3 passed; 0 failed; 1 ignored; ...` lines.
    fn from_libtest(lines: &[String]) -> Self {
        let mut counts = Self::default();
        for line in lines {
            let Some(rest) = line.trim().strip_prefix("test result: ") else {
                continue;
            };
            for part in rest.split(['.', ';']) {
                let mut words = part.split_whitespace();
                if let (Some(number), Some(kind)) = (words.next(), words.next())
                    && let Ok(n) = number.parse::<u64>()
                {
                    match kind {
                        "passed" => counts.passed += n,
                        "failed" => counts.failed += n,
                        "ignored" => counts.ignored += n,
                        _ => {}
                    }
                }
            }
        }
        counts
    }
}

type StepResult = Result<Counts>;

/// How a step ended.
enum Verdict {
    Passed(Counts),
    Failed(String),
    /// Could not run here; the reason is printed in the summary.
    Skipped(String),
}

#[derive(Default)]
struct Suite {
    steps: Vec<(String, Verdict, Duration)>,
}

impl Suite {
    fn run(&mut self, name: impl Into<String>, step: impl FnOnce() -> StepResult) {
        let name = name.into();
        say(format!("── {name}"));
        let started = Instant::now();
        let verdict = match step() {
            Ok(counts) => Verdict::Passed(counts),
            Err(error) => {
                let error = format!("{error:#}");
                say(format!("FAILED: {name}: {error}"));
                Verdict::Failed(error)
            }
        };
        self.steps.push((name, verdict, started.elapsed()));
    }

    fn skip(&mut self, name: &str, reason: &str) {
        say(format!("── {name}: SKIPPED: {reason}"));
        self.steps.push((
            name.to_owned(),
            Verdict::Skipped(reason.to_owned()),
            Duration::ZERO,
        ));
    }

    fn report(self, elapsed: Duration) -> Result<()> {
        println!();
        println!("xtask test summary");
        let mut total = Counts::default();
        let (mut passed_steps, mut failed_steps, mut skipped_steps) = (0, 0, 0);
        for (name, verdict, took) in &self.steps {
            let (label, detail) = match verdict {
                Verdict::Passed(counts) => {
                    total.add(*counts);
                    passed_steps += 1;
                    ("ok", String::new())
                }
                Verdict::Failed(error) => {
                    failed_steps += 1;
                    let first_line = error.lines().next().unwrap_or_default();
                    ("FAILED", format!(" ({first_line})"))
                }
                Verdict::Skipped(reason) => {
                    skipped_steps += 1;
                    ("SKIPPED", format!(" ({reason})"))
                }
            };
            println!("  {label:<7} {:>7.1} s  {name}{detail}", took.as_secs_f64());
        }
        println!(
            "  steps: {passed_steps} passed, {failed_steps} failed, {skipped_steps} skipped in {:.0} s",
            elapsed.as_secs_f64()
        );
        // Every libtest line seen, vcan tests in the VM included; "skipped" are the
        // ignored tests that no step ran.
        println!(
            "tests: {} passed, {} failed, {} skipped",
            total.passed,
            total.failed,
            total.ignored.saturating_sub(total.ran_ignored)
        );
        if failed_steps > 0 {
            bail!("{failed_steps} step(s) failed");
        }
        Ok(())
    }
}

fn plain(command: &mut Command) -> StepResult {
    if status(command)? {
        Ok(Counts::default())
    } else {
        bail!("exited non-zero")
    }
}

fn counted(command: &mut Command) -> StepResult {
    let (ok, lines) = streamed(command)?;
    let counts = Counts::from_libtest(&lines);
    if !ok || counts.failed > 0 {
        bail!("{} test(s) failed (or the build failed)", counts.failed);
    }
    if counts.passed == 0 {
        bail!("no test ran");
    }
    Ok(counts)
}

fn nostd_proof(root: &Path, canary: bool) -> Command {
    let mut command = cargo();
    command.current_dir(root).args([
        "build",
        "--release",
        "--manifest-path",
        "nostd-proof/Cargo.toml",
        "--target-dir",
    ]);
    if canary {
        // Own target folder: a different RUSTFLAGS would otherwise rebuild everything.
        command
            .arg(root.join("target").join("nostd-canary"))
            .env("RUSTFLAGS", "--cfg smoothrl_nostd_canary");
    } else {
        command.arg(root.join("target").join("nostd-proof"));
    }
    command
}

/// With `--cfg smoothrl_nostd_canary`, firmware-core links `std`: the proof must fail, and
/// fail for that reason. Shows the proof can fail at all.
fn nostd_canary(root: &Path) -> StepResult {
    let mut command = nostd_proof(root, true);
    say(format!(
        "$ RUSTFLAGS='--cfg smoothrl_nostd_canary' {}",
        crate::process::display(&command)
    ));
    let output = command.output().context("running the canary build")?;
    let stderr = String::from_utf8_lossy(&output.stderr);
    if output.status.success() {
        bail!("the no_std proof built although firmware-core linked std: it proves nothing");
    }
    if !stderr.contains("duplicate lang item") {
        bail!("the canary build failed for another reason than the std leak:\n{stderr}");
    }
    say("canary: the proof failed as it must (duplicate `panic_impl`: std was linked)");
    Ok(Counts::default())
}

/// Servo ticks of the Cortex-M7 run in the suite: every host behaviour once.
const CORTEX_M7_TICKS: u64 = 36_000;

/// Clippy on the firmware, then the firmware on QEMU: it must finish, pass its own checks
/// (every kind of call measured, nothing mispredicted or lost), see every behaviour and
/// issue the same setpoints, bitwise, as the same stream on this machine. Its instruction
/// counts are printed, not checked (they are a benchmark's).
fn cortex_m7(root: &Path, qemu: &Path) -> StepResult {
    let dir = root.join("cortex-m7");
    plain(
        cargo()
            .current_dir(&dir)
            .args(["clippy", "--release", "--target-dir", "target/fpv5-d16"])
            .args(["--", "-D", "warnings"])
            .env("RUSTFLAGS", "-C link-arg=-Tlink.x -C target-cpu=cortex-m7"),
    )?;
    let fpu = crate::cortex_m7::Fpu::Double;
    let elf = crate::cortex_m7::build(root, fpu, CORTEX_M7_TICKS)?;
    let report = crate::cortex_m7::run(qemu, &elf, Duration::from_secs(600))?;
    let seen = report.tally.get("behaviours_seen").copied().unwrap_or(0);
    if seen < 6 {
        bail!("the Cortex-M7 run saw {seen} of the 6 host behaviours");
    }
    if report.tally.get("clamps").copied().unwrap_or(0) == 0 {
        bail!("the Cortex-M7 run clamped nothing: the stream was not hostile");
    }
    // The same stream here: the firmware (its FPU instructions for floor, ceil and square
    // root included) must have issued every setpoint bitwise as this machine does.
    let here = crate::cortex_m7::host_setpoints(CORTEX_M7_TICKS)?;
    if report.setpoints != here {
        bail!(
            "the Cortex-M7 run issued other setpoints than this machine (digest {:#018x}, \
             here {here:#018x})",
            report.setpoints
        );
    }
    say(format!(
        "cortex-m7: its {CORTEX_M7_TICKS} servo setpoints are bitwise this machine's (digest \
         {here:#018x})"
    ));
    say(crate::cortex_m7::summary(&report, fpu));
    say(format!(
        "cortex-m7: {} ticks emulated in {:.1} s",
        CORTEX_M7_TICKS,
        report.elapsed.as_secs_f64()
    ));
    Ok(Counts::default())
}

fn vcan_step_name(env: &Environment) -> String {
    match env.vm {
        Some(_) => "vcan tests (QEMU micro-VM)".into(),
        None => "vcan tests (host vcan0)".into(),
    }
}

/// Builds the vcan test binaries and runs their ignored (vcan) tests on the host's vcan0
/// or inside the micro-VM.
fn vcan_tests(root: &Path, env: &Environment) -> StepResult {
    let runs = vcan_runs(root)?;
    run_vcan(root, env, &runs)
}

/// Builds the vcan test binaries; how to run each one's vcan tests.
fn vcan_runs(root: &Path) -> Result<Vec<TestRun>> {
    let mut binaries = Vec::new();
    let mut packages: Vec<&str> = VCAN_TEST_TARGETS.iter().map(|(p, _)| *p).collect();
    packages.dedup();
    for package in packages {
        let targets: Vec<&str> = VCAN_TEST_TARGETS
            .iter()
            .filter(|(p, _)| *p == package)
            .map(|(_, t)| *t)
            .collect();
        binaries.extend(build_test_binaries(root, package, &targets)?);
    }
    let runs = binaries
        .into_iter()
        .map(|(name, binary)| TestRun {
            name,
            binary,
            args: vec![
                "--ignored".into(),
                "--test-threads=1".into(),
                "--color=never".into(),
            ],
        })
        .collect();
    Ok(runs)
}

/// Runs the vcan tests of `runs` on the host's vcan0 or inside the micro-VM.
fn run_vcan(root: &Path, env: &Environment, runs: &[TestRun]) -> StepResult {
    let mut counts = Counts::default();
    match &env.vm {
        None => {
            for run in runs {
                counts.add(counted(
                    Command::new(&run.binary).args(&run.args).current_dir(root),
                )?);
            }
        }
        Some(vm) => {
            let outcome = vm.run(root, runs)?;
            outcome.ensure_passed()?;
            counts = Counts::from_libtest(&outcome.console);
            if counts.passed == 0 {
                bail!("the micro-VM ran no vcan test");
            }
            say(format!(
                "vm: {} vcan test(s) passed in {:.1} s",
                counts.passed,
                outcome.elapsed.as_secs_f64()
            ));
        }
    }
    // Run with `--ignored`: every test counted here was ignored in the plain run.
    counts.ran_ignored = counts.passed + counts.failed;
    Ok(counts)
}

/// `cargo test --no-run` for the named test targets; returns (target, executable).
fn build_test_binaries(
    root: &Path,
    package: &str,
    targets: &[&str],
) -> Result<Vec<(String, PathBuf)>> {
    let mut command = cargo();
    command.current_dir(root).args([
        "test",
        "--package",
        package,
        "--no-run",
        "--message-format=json-render-diagnostics",
    ]);
    for target in targets {
        command.args(["--test", target]);
    }
    let (ok, lines) = streamed_json(&mut command)?;
    if !ok {
        bail!("building the vcan test binaries failed");
    }
    let mut found = Vec::new();
    for line in lines {
        let Ok(message) = serde_json::from_str::<serde_json::Value>(&line) else {
            continue;
        };
        if message["reason"] != "compiler-artifact" {
            continue;
        }
        let name = message["target"]["name"].as_str().unwrap_or_default();
        if let (true, Some(executable)) = (targets.contains(&name), message["executable"].as_str())
        {
            found.push((name.to_owned(), PathBuf::from(executable)));
        }
    }
    if found.len() != targets.len() {
        bail!(
            "expected {} vcan test binaries, cargo built {}",
            targets.len(),
            found.len()
        );
    }
    Ok(found)
}

/// Like `streamed`, but cargo's JSON lines are kept, not echoed.
fn streamed_json(command: &mut Command) -> Result<(bool, Vec<String>)> {
    say(format!("$ {}", crate::process::display(command)));
    let output = command
        .stderr(std::process::Stdio::inherit())
        .output()
        .context("running cargo")?;
    let text = String::from_utf8_lossy(&output.stdout);
    Ok((
        output.status.success(),
        text.lines().map(str::to_owned).collect(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn libtest_counts_are_summed_over_binaries() {
        let lines: Vec<String> = [
            "running 3 tests",
            "test result: ok. 3 passed; 0 failed; 1 ignored; 0 measured; 0 filtered out; finished in 0.01s",
            "test result: FAILED. 1 passed; 2 failed; 0 ignored; 0 measured; 0 filtered out",
            "unrelated: 9 passed",
        ]
        .map(String::from)
        .to_vec();
        let counts = Counts::from_libtest(&lines);
        assert_eq!((counts.passed, counts.failed, counts.ignored), (4, 2, 1));
    }
}
