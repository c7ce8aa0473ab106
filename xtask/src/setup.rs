//! `cargo xtask setup`: everything the build and tests need, installed idempotently.
//!
//! The Debian packages among them (QEMU, busybox-static, can-utils, pkg-config and
//! libudev-dev, qemu-system-arm) are installed in one step, after setup has listed what is
//! missing, why, and what apt would install or upgrade for it, and the user has agreed
//! (`--yes`, or an answer on the terminal): [`crate::system_packages`]. The rest goes under
//! `.deps/` or the user's Rust toolchain.
//!
//! 1. libtorch for `tch` 0.27: the PyTorch 2.15.0 wheel from PyPI, into `.deps/pytorch`
//!    (ignored by git; `.cargo/config.toml` points `LIBTORCH` at it).
//! 2. vcan for the hardware-in-the-loop tests: the host's own where the kernel can create
//!    one, else QEMU, a static busybox and a Debian 6.1 kernel for the micro-VM.
//! 3. `can-utils` (`candump`) for the vcan tests' bus logs.
//! 4. python `cantools` in `.deps/python`: the vcan tests decode `candump` logs with the
//!    shipped DBC.
//! 5. python `pyarrow` and `pandas` in `.deps/python` too: the LeRobot export's test reads
//!    the exported parquet files with them, as LeRobot does.
//! 6. python `openpi-client` and `openpi-server` (with numpy, msgpack, websockets) in
//!    `.deps/python-openpi`: the `openpi` crate's golden and interoperability tests run
//!    openpi's own msgpack-numpy and the packaged policy server. A folder of their own, so
//!    their dependencies never replace the versions `cantools` was installed with.
//! 7. `pkg-config` and `libudev-dev` (Linux): the gamepad of `host-operator` (gilrs, in
//!    the default build) links libudev and finds it with pkg-config at build time.
//!
//! For `cargo xtask train` only step 1 runs ([`for_training`]): training needs libtorch
//! and nothing else, and `train` builds `smoothrl` without the gamepad, so it needs no
//! system package either.
//!
//! For the test suite only ([`for_tests`], not for training):
//!
//! 8. the `thumbv7em-none-eabihf` Rust target (`rustup target add`) and Debian's
//!    `qemu-system-arm` (QEMU's ARM system emulator: the `mps2-an500` Cortex-M7 board
//!    model and its few shared libraries): the Cortex-M7 firmware (`cortex-m7/`) is built
//!    for that target and run on that model. Neither is an error when it cannot be had:
//!    the step says it skipped, and why.
//!
//! 9. python `rerun-sdk` in `.deps/python-rerun`, where the Rust toolchain is new enough
//!    for the `rerun` crate (1.95): the recordings' test (`smoothrl record`, built with the
//!    `rerun` feature) reads the files back with Rerun's own reader.
//!
//! For `cargo xtask bench-compare executor` only ([`ensure_ruckig`]):
//!
//! 10. python `ruckig` in `.deps/python`: the jerk-limited trajectory generator the
//!     executor's decision frame is compared with.

use crate::process::{cargo, checked, quiet_stdout, say, status, which};
use crate::system_packages::{self, Consent, Need};
use crate::vm::MicroVm;
use anyhow::{Context, Result, bail};
use std::fs;
use std::path::{Path, PathBuf};
use std::process::Command;

/// The PyTorch release `tch` 0.27 is built against (its build script checks it).
pub const TORCH_VERSION: &str = "2.15.0";

/// Interface the hardware-in-the-loop tests use, on the host or in the VM.
pub const VCAN: &str = "vcan0";

/// What setup found or installed.
pub struct Environment {
    /// The micro-VM to run vcan tests in; `None` when the host has `vcan0` itself.
    pub vm: Option<MicroVm>,
    /// `cargo fuzz` on a nightly toolchain, or why it cannot run here.
    pub fuzzer: Result<(), String>,
    /// QEMU's ARM system emulator, with the Cortex-M target installed, or why not.
    pub cortex_m: Result<PathBuf, String>,
    /// A Rust new enough for the `rerun` crate and Python's `rerun-sdk` to read its
    /// recordings back, or why not.
    pub rerun: Result<(), String>,
}

/// The Rust target of the Cortex-M7 firmware (Cortex-M4F/M7, hard-float ABI).
pub const CORTEX_M_TARGET: &str = "thumbv7em-none-eabihf";

/// [`run`], then what only the test suite needs: the Cortex-M target and QEMU for ARM.
pub fn for_tests(root: &Path, consent: Consent) -> Result<Environment> {
    let qemu_arm = which("qemu-system-arm").is_none().then(|| Need {
        package: "qemu-system-arm".to_owned(),
        why: "runs the Cortex-M7 firmware on QEMU's mps2-an500 board model",
    });
    let mut env = run_with(root, consent, qemu_arm.into_iter().collect())?;
    env.rerun = ensure_rerun(root)?;
    if let Err(reason) = &env.rerun {
        say(format!("rerun: {reason}"));
    }
    env.cortex_m = ensure_cortex_m();
    match &env.cortex_m {
        Ok(qemu) => say(format!(
            "cortex-m: {CORTEX_M_TARGET} installed, {} found",
            qemu.display()
        )),
        Err(reason) => say(format!("cortex-m: {reason}")),
    }
    Ok(env)
}

/// The `thumbv7em-none-eabihf` target (rustup) and `qemu-system-arm` (apt), installed
/// where missing; why not, where they cannot be had.
fn ensure_cortex_m() -> Result<PathBuf, String> {
    let installed = quiet_stdout(Command::new("rustup").args(["target", "list", "--installed"]))
        .unwrap_or_default();
    if !installed.lines().any(|line| line.trim() == CORTEX_M_TARGET) {
        say(format!("cortex-m: rustup target add {CORTEX_M_TARGET}"));
        let added = status(Command::new("rustup").args(["target", "add", CORTEX_M_TARGET]))
            .unwrap_or(false);
        if !added {
            return Err(format!(
                "`rustup target add {CORTEX_M_TARGET}` failed (it needs rustup and the \
                 network)"
            ));
        }
    }
    which("qemu-system-arm").ok_or_else(|| {
        "no qemu-system-arm on PATH (Debian: `apt-get install qemu-system-arm`)".to_owned()
    })
}

/// The PyPI release of Ruckig the executor is compared with, pinned.
pub const RUCKIG_PACKAGE: &str = "ruckig==0.19.4";

/// Python `ruckig` under `.deps/python` (`bench-compare executor` sets `PYTHONPATH` to it),
/// installed with pip when missing. Only the comparison needs it.
pub fn ensure_ruckig(root: &Path) -> Result<PathBuf> {
    let target = root.join(".deps/python");
    let found = fs::read_dir(&target).ok().is_some_and(|entries| {
        entries.filter_map(|e| e.ok()).any(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            name.starts_with("ruckig") && (name.ends_with(".so") || name == "ruckig")
        })
    });
    if found {
        say(format!("ruckig: {} found", target.display()));
        return Ok(target);
    }
    say(format!(
        "ruckig: installing {RUCKIG_PACKAGE} from PyPI into {}",
        target.display()
    ));
    if !pip_install("python3", &target, &[RUCKIG_PACKAGE])? {
        bail!(
            "ruckig: `python3 -m pip install --target {} {RUCKIG_PACKAGE}` failed; the \
             executor's comparison runs it as the peer",
            target.display()
        );
    }
    Ok(target)
}

/// What training needs: libtorch, nothing installed system-wide.
pub fn for_training(root: &Path) -> Result<()> {
    ensure_libtorch(root)?;
    say(
        "setup for training: done (libtorch only; `cargo xtask setup` installs what the \
         test suite needs)",
    );
    Ok(())
}

/// Runs every setup step the vcan tests need and reports what it found.
pub fn run(root: &Path, consent: Consent) -> Result<Environment> {
    run_with(root, consent, Vec::new())
}

/// [`run`], with `extra` system packages installed in the same agreed step.
fn run_with(root: &Path, consent: Consent, extra: Vec<Need>) -> Result<Environment> {
    ensure_libtorch(root)?;
    let host_vcan = host_has_vcan()?;
    let mut needs = missing_system_packages(host_vcan);
    needs.extend(extra);
    system_packages::install(&needs, consent)?;
    ensure_udev()?;
    let vm = if host_vcan {
        say(format!(
            "vcan: {VCAN} is up on this host; vcan tests run here directly"
        ));
        None
    } else {
        say("vcan: this kernel cannot create a vcan interface; vcan tests run in a QEMU micro-VM");
        Some(ensure_vm(root)?)
    };
    // The VM chroots into this host's root, so the host's can-utils serve both cases.
    ensure_can_utils()?;
    ensure_cantools(root)?;
    ensure_pyarrow(root)?;
    ensure_openpi_python(root)?;
    let fuzzer = ensure_fuzzer()?;
    say("setup: done");
    Ok(Environment {
        vm,
        fuzzer,
        cortex_m: Err("set up for the test suite only (`cargo xtask setup` or `test`)".into()),
        rerun: Err("set up for the test suite only (`cargo xtask setup` or `test`)".into()),
    })
}

/// The Debian packages the suite needs that this machine lacks, each with its reason.
fn missing_system_packages(host_vcan: bool) -> Vec<Need> {
    let mut needs = Vec::new();
    if cfg!(target_os = "linux") && !has_udev() {
        if which("pkg-config").is_none() {
            needs.push(Need {
                package: "pkg-config".to_owned(),
                why: "finds libudev when the gamepad support (gilrs) is built",
            });
        }
        needs.push(Need {
            package: system_packages::libudev_dev(),
            why: "the gamepad support of host-operator links libudev",
        });
    }
    if !host_vcan {
        if which("qemu-system-x86_64").is_none() {
            needs.push(Need {
                package: "qemu-system-x86".to_owned(),
                why: "the micro-VM the vcan tests run in (this kernel has no CAN)",
            });
        }
        if !is_static_busybox(Path::new("/bin/busybox")) {
            needs.push(Need {
                package: "busybox-static".to_owned(),
                why: "the micro-VM's init and shell",
            });
        }
    }
    if which("candump").is_none() {
        needs.push(Need {
            package: "can-utils".to_owned(),
            why: "candump records the bus in the vcan tests",
        });
    }
    needs
}

/// Whether `pkg-config` finds libudev.
fn has_udev() -> bool {
    which("pkg-config").is_some()
        && Command::new("pkg-config")
            .args(["--exists", "libudev"])
            .status()
            .is_ok_and(|s| s.success())
}

/// Debian's `can-utils` (`candump`): the vcan tests record the bus with it and decode the
/// log with the shipped DBC.
fn ensure_can_utils() -> Result<()> {
    let candump = which("candump")
        .context("no candump on PATH: the vcan tests need can-utils (Debian: can-utils)")?;
    say(format!("can-utils: {} found", candump.display()));
    Ok(())
}

/// libudev's development files and `pkg-config`, installed with apt where missing: the
/// gamepad support of `host-operator` (gilrs) links libudev on Linux.
fn ensure_udev() -> Result<()> {
    if !cfg!(target_os = "linux") {
        return Ok(());
    }
    if !has_udev() {
        bail!(
            "`pkg-config --exists libudev` fails: the gamepad support of host-operator \
             (gilrs) needs pkg-config and libudev-dev; or build without it: \
             `--no-default-features` on smoothrl and host-operator"
        );
    }
    say("libudev: found (pkg-config)");
    Ok(())
}

/// `PYTHON -m pip install --target TARGET PACKAGES…`, quietly; whether it succeeded.
fn pip_install(python: &str, target: &Path, packages: &[&str]) -> Result<bool> {
    status(
        Command::new(python)
            .args([
                "-m",
                "pip",
                "install",
                "--no-input",
                "--disable-pip-version-check",
            ])
            .args(["--no-warn-script-location", "--quiet", "--target"])
            .arg(target)
            .args(packages),
    )
}

/// Python `cantools` under `.deps/python` (the vcan tests set `PYTHONPATH` to it), installed
/// with pip when missing.
fn ensure_cantools(root: &Path) -> Result<()> {
    let target = root.join(".deps/python");
    if target.join("cantools").is_dir() {
        say(format!("cantools: {} found", target.display()));
        return Ok(());
    }
    say(format!(
        "cantools: installing from PyPI into {}",
        target.display()
    ));
    let ok = pip_install("python3", &target, &["cantools"])?;
    if !ok {
        bail!(
            "cantools: `python3 -m pip install --target {} cantools` failed; the vcan tests \
             decode candump logs with it",
            target.display()
        );
    }
    Ok(())
}

/// The PyPI packages that read the LeRobot export back, pinned: LeRobot reads its
/// datasets' parquet files with pyarrow and its task table with pandas.
pub const PYARROW_PACKAGES: [&str; 2] = ["pyarrow==26.0.1", "pandas==3.1.2"];

/// Python `pyarrow` and `pandas` under `.deps/python` (smoothrl's export test sets
/// `PYTHONPATH` to it), installed with pip when missing.
fn ensure_pyarrow(root: &Path) -> Result<()> {
    let target = root.join(".deps/python");
    if target.join("pyarrow").is_dir() && target.join("pandas").is_dir() {
        say(format!("pyarrow, pandas: {} found", target.display()));
        return Ok(());
    }
    say(format!(
        "pyarrow, pandas: installing from PyPI into {}",
        target.display()
    ));
    let ok = pip_install("python3", &target, &PYARROW_PACKAGES)?;
    if !ok {
        bail!(
            "pyarrow: `python3 -m pip install --target {} {}` failed; the LeRobot export's              test reads the exported files with them",
            target.display(),
            PYARROW_PACKAGES.join(" ")
        );
    }
    Ok(())
}

/// The PyPI package that reads `smoothrl record`'s files back, pinned to the version of
/// the `rerun` crate that writes them.
pub const RERUN_PACKAGE: &str = "rerun-sdk==0.36.3";

/// The oldest Rust the `rerun` crate builds with.
const RERUN_RUST: (u32, u32) = (1, 95);

/// What the recordings' test needs (test suite only): a Rust of at least [`RERUN_RUST`]
/// (else why not, and the step is skipped), and Python's `rerun-sdk` under
/// `.deps/python-rerun`, a folder of its own (it brings its own numpy and pyarrow),
/// installed with pip when missing.
fn ensure_rerun(root: &Path) -> Result<Result<(), String>> {
    let rustc = std::env::var("RUSTC").unwrap_or_else(|_| "rustc".to_owned());
    let version = quiet_stdout(Command::new(&rustc).arg("--version")).unwrap_or_default();
    let release = version.split_whitespace().nth(1).and_then(|v| {
        let mut parts = v.split('.').map(str::parse::<u32>);
        Some((parts.next()?.ok()?, parts.next()?.ok()?))
    });
    match release {
        Some(r) if r >= RERUN_RUST => {}
        _ => {
            return Ok(Err(format!(
                "the `rerun` crate needs Rust {}.{} or newer; `{rustc} --version` says {:?}",
                RERUN_RUST.0,
                RERUN_RUST.1,
                version.trim()
            )));
        }
    }
    let target = root.join(".deps/python-rerun");
    if target.join("rerun_sdk").is_dir() {
        say(format!("rerun-sdk: {} found", target.display()));
        return Ok(Ok(()));
    }
    say(format!(
        "rerun-sdk: installing {RERUN_PACKAGE} from PyPI into {}",
        target.display()
    ));
    if !pip_install("python3", &target, &[RERUN_PACKAGE])? {
        bail!(
            "rerun-sdk: `python3 -m pip install --target {} {RERUN_PACKAGE}` failed; the \
             recordings' test reads them back with it",
            target.display()
        );
    }
    Ok(Ok(()))
}

/// The PyPI packages of openpi's client and server, pinned: the `openpi` crate's tests
/// check its wire format against them.
pub const OPENPI_PACKAGES: [&str; 2] = ["openpi-client==0.1.2", "openpi-server==0.1.0"];

/// Python `openpi_client` and `openpi_server` under `.deps/python-openpi` (the `openpi`
/// crate's tests set `PYTHONPATH` to it), installed with pip when missing.
fn ensure_openpi_python(root: &Path) -> Result<()> {
    let target = root.join(".deps/python-openpi");
    if target.join("openpi_client").is_dir() && target.join("openpi_server").is_dir() {
        say(format!(
            "openpi-client, openpi-server: {} found",
            target.display()
        ));
        return Ok(());
    }
    say(format!(
        "openpi-client, openpi-server: installing from PyPI into {}",
        target.display()
    ));
    let ok = pip_install("python3", &target, &OPENPI_PACKAGES)?;
    if !ok {
        bail!(
            "openpi: `python3 -m pip install --target {} {}` failed; the openpi crate's \
             golden and interoperability tests need them",
            target.display(),
            OPENPI_PACKAGES.join(" ")
        );
    }
    Ok(())
}

/// The nightly toolchain the image ships, and `cargo-fuzz` on it (installed from
/// the Rust package registry when missing). No nightly is not an error: the fuzz step says it skipped.
pub(crate) fn ensure_fuzzer() -> Result<Result<(), String>> {
    let nightly =
        quiet_stdout(Command::new("rustup").args(["run", "nightly", "rustc", "--version"]));
    let Some(nightly) = nightly else {
        let reason = "no nightly toolchain (`rustup run nightly rustc` fails): cargo fuzz needs \
                      one; install it with `rustup toolchain install nightly`"
            .to_owned();
        say(format!("fuzz: {reason}"));
        return Ok(Err(reason));
    };
    if quiet_stdout(Command::new("rustup").args(["run", "nightly", "cargo", "fuzz", "--version"]))
        .is_some()
    {
        say(format!("fuzz: cargo-fuzz found ({})", nightly.trim()));
        return Ok(Ok(()));
    }
    say("fuzz: installing cargo-fuzz from the Rust package registry (a minute or two)");
    let mut install = cargo();
    install.args(["install", "cargo-fuzz", "--locked"]);
    if !status(&mut install)? {
        bail!("`cargo install cargo-fuzz --locked` failed (it needs the Rust package registry)");
    }
    Ok(Ok(()))
}

fn default_pytorch_dir(root: &Path) -> PathBuf {
    root.join(".deps").join("pytorch")
}

/// The libtorch folder: `LIBTORCH` as cargo sets it from `.cargo/config.toml` (or as the
/// user overrides it), installed there from PyPI when it is the project's own folder.
fn ensure_libtorch(root: &Path) -> Result<PathBuf> {
    let target = default_pytorch_dir(root);
    let default_libtorch = target.join("torch");
    let libtorch = std::env::var_os("LIBTORCH")
        .map(PathBuf::from)
        .unwrap_or_else(|| default_libtorch.clone());

    if let Some(found) = installed_torch_version(&libtorch) {
        if found.starts_with(TORCH_VERSION) {
            say(format!(
                "libtorch: {found} found at {} (reused)",
                libtorch.display()
            ));
            return Ok(libtorch);
        }
        if libtorch != default_libtorch {
            bail!(
                "LIBTORCH={} holds PyTorch {found}, but tch 0.27 needs {TORCH_VERSION}; \
                 unset LIBTORCH to let setup install it into {}",
                libtorch.display(),
                target.display()
            );
        }
        say(format!(
            "libtorch: {found} at {} is not {TORCH_VERSION}; reinstalling",
            libtorch.display()
        ));
    } else if libtorch != default_libtorch {
        bail!(
            "LIBTORCH={} has no libtorch (no lib/libtorch_cpu.so and torch/version.py); \
             unset LIBTORCH to let setup install it into {}",
            libtorch.display(),
            target.display()
        );
    }

    install_torch_wheel(&target)?;
    match installed_torch_version(&default_libtorch) {
        Some(found) if found.starts_with(TORCH_VERSION) => {
            say(format!(
                "libtorch: {found} installed at {}",
                default_libtorch.display()
            ));
            Ok(default_libtorch)
        }
        other => bail!(
            "pip finished, but {} holds {:?} instead of PyTorch {TORCH_VERSION}",
            default_libtorch.display(),
            other
        ),
    }
}

/// The PyTorch version in a `torch` folder, when it also carries libtorch's library.
fn installed_torch_version(libtorch: &Path) -> Option<String> {
    if !libtorch.join("lib").join("libtorch_cpu.so").is_file() {
        return None;
    }
    let text = fs::read_to_string(libtorch.join("version.py")).ok()?;
    text.lines()
        .find_map(|line| line.strip_prefix("__version__ = "))
        .map(|v| v.trim().trim_matches(['\'', '"']).to_owned())
}

/// `pip install --target` into a scratch folder, then a rename: an interrupted install
/// never looks like a good one.
fn install_torch_wheel(target: &Path) -> Result<()> {
    let python = ["python3", "python"]
        .into_iter()
        .find(|py| quiet_stdout(Command::new(py).args(["-m", "pip", "--version"])).is_some())
        .with_context(|| {
            format!(
                "libtorch: neither `python3 -m pip` nor `python -m pip` works. Install pip \
                 (Debian: `apt-get install python3-pip`), or install PyTorch {TORCH_VERSION} \
                 by hand and set LIBTORCH to its `torch` folder"
            )
        })?;
    let scratch = target.with_extension("partial");
    if scratch.exists() {
        fs::remove_dir_all(&scratch)
            .with_context(|| format!("removing stale {}", scratch.display()))?;
    }
    fs::create_dir_all(&scratch).with_context(|| format!("creating {}", scratch.display()))?;
    say(format!(
        "libtorch: installing torch=={TORCH_VERSION} from PyPI into {} \
         (about 5 GB with its CUDA runtime wheels; a minute or two)",
        target.display()
    ));
    let ok = pip_install(python, &scratch, &[&format!("torch=={TORCH_VERSION}")])?;
    if !ok {
        bail!(
            "libtorch: pip could not install torch=={TORCH_VERSION}. It needs PyPI \
             (network) and about 6 GB of disk; or install it by hand and set LIBTORCH"
        );
    }
    if target.exists() {
        fs::remove_dir_all(target).with_context(|| format!("removing {}", target.display()))?;
    }
    fs::rename(&scratch, target)
        .with_context(|| format!("moving {} to {}", scratch.display(), target.display()))?;
    Ok(())
}

/// Whether `vcan0` exists on this host or can be made here (root, kernel with vcan).
fn host_has_vcan() -> Result<bool> {
    if Path::new("/sys/class/net").join(VCAN).exists() {
        return Ok(true);
    }
    let Some(ip) = which("ip") else {
        say("vcan: no `ip` command (Debian: iproute2), so no host vcan");
        return Ok(false);
    };
    if let Some(modprobe) = which("modprobe") {
        let _ = quiet_stdout(Command::new(modprobe).arg("vcan"));
    }
    let created =
        quiet_stdout(Command::new(&ip).args(["link", "add", "dev", VCAN, "type", "vcan"]));
    if created.is_none() {
        return Ok(false);
    }
    // CAN FD needs the 72-byte MTU.
    checked(Command::new(&ip).args(["link", "set", VCAN, "mtu", "72"]))?;
    checked(Command::new(&ip).args(["link", "set", "up", VCAN]))?;
    Ok(true)
}

/// QEMU, a static busybox and an unpacked Debian 6.1 kernel with its CAN modules.
fn ensure_vm(root: &Path) -> Result<MicroVm> {
    let mut apt = Apt::default();
    let qemu = which("qemu-system-x86_64")
        .context("no qemu-system-x86_64 for the vcan micro-VM (Debian: qemu-system-x86)")?;
    say(format!("vm: {} found", qemu.display()));
    let busybox = PathBuf::from("/bin/busybox");
    if !is_static_busybox(&busybox) {
        bail!(
            "{} is not a static busybox, which the vcan micro-VM needs (Debian: \
             busybox-static)",
            busybox.display()
        );
    }
    say(format!("vm: static {} found", busybox.display()));

    let vm_dir = root.join(".deps").join("vm");
    let kernel_root = vm_dir.join("kernel");
    let package_file = vm_dir.join("kernel-package.txt");
    let kernel = match fs::read_to_string(&package_file) {
        Ok(package) if kernel_root.is_dir() => {
            say(format!(
                "vm: kernel {} found in {}",
                package.trim(),
                kernel_root.display()
            ));
            KernelImage::find(&kernel_root)?
        }
        _ => {
            let package = apt.newest_kernel_package()?;
            fetch_kernel(&mut apt, &package, &vm_dir, &kernel_root)?;
            fs::write(&package_file, format!("{package}\n"))?;
            say(format!(
                "vm: kernel {package} unpacked into {}",
                kernel_root.display()
            ));
            KernelImage::find(&kernel_root)?
        }
    };
    Ok(MicroVm {
        qemu,
        busybox,
        vmlinuz: kernel.vmlinuz,
        modules_dir: kernel.modules_dir,
        work_dir: vm_dir,
    })
}

fn is_static_busybox(path: &Path) -> bool {
    // A static ELF has no program interpreter: no "ld-linux" string in its header area.
    match fs::read(path) {
        Ok(bytes) if bytes.starts_with(b"\x7fELF") => {
            let head = &bytes[..bytes.len().min(4096)];
            !head.windows(b"ld-linux".len()).any(|w| w == b"ld-linux")
        }
        _ => false,
    }
}

fn fetch_kernel(apt: &mut Apt, package: &str, vm_dir: &Path, kernel_root: &Path) -> Result<()> {
    let download_dir = vm_dir.join("download");
    if download_dir.exists() {
        fs::remove_dir_all(&download_dir)?;
    }
    fs::create_dir_all(&download_dir)?;
    apt.update_once()?;
    say(format!("vm: downloading {package} (about 70 MB)"));
    checked(
        Command::new("apt-get")
            .arg("download")
            .arg(package)
            .current_dir(&download_dir),
    )
    .with_context(|| format!("apt-get download {package}"))?;
    let deb = fs::read_dir(&download_dir)?
        .filter_map(|entry| entry.ok().map(|e| e.path()))
        .find(|path| path.extension().is_some_and(|ext| ext == "deb"))
        .with_context(|| {
            format!(
                "apt-get download left no .deb in {}",
                download_dir.display()
            )
        })?;
    if kernel_root.exists() {
        fs::remove_dir_all(kernel_root)?;
    }
    checked(Command::new("dpkg").arg("-x").arg(&deb).arg(kernel_root))?;
    fs::remove_dir_all(&download_dir)?;
    Ok(())
}

/// The kernel and module tree inside an unpacked `linux-image-*` package.
struct KernelImage {
    vmlinuz: PathBuf,
    modules_dir: PathBuf,
}

impl KernelImage {
    fn find(kernel_root: &Path) -> Result<Self> {
        let boot = kernel_root.join("boot");
        let vmlinuz = fs::read_dir(&boot)
            .with_context(|| format!("reading {}", boot.display()))?
            .filter_map(|entry| entry.ok().map(|e| e.path()))
            .find(|path| {
                path.file_name()
                    .is_some_and(|name| name.to_string_lossy().starts_with("vmlinuz-"))
            })
            .with_context(|| format!("no vmlinuz-* in {}", boot.display()))?;
        let release = vmlinuz
            .file_name()
            .map(|name| {
                name.to_string_lossy()
                    .trim_start_matches("vmlinuz-")
                    .to_owned()
            })
            .unwrap_or_default();
        let modules_dir = kernel_root.join("lib").join("modules").join(&release);
        if !modules_dir.is_dir() {
            bail!(
                "kernel package has no modules folder {}",
                modules_dir.display()
            );
        }
        Ok(Self {
            vmlinuz,
            modules_dir,
        })
    }
}

/// Debian's package tools, with `apt-get update` run at most once per setup.
#[derive(Default)]
struct Apt {
    updated: bool,
}

impl Apt {
    fn ensure_available(&self) -> Result<()> {
        if which("apt-get").is_none() || which("dpkg").is_none() {
            bail!(
                "setup needs Debian's apt-get and dpkg to fetch the vcan micro-VM's \
                 linux-image-6.1 kernel; or run the vcan tests on a kernel with CAN \
                 (`ip link add dev vcan0 type vcan`)"
            );
        }
        Ok(())
    }

    fn update_once(&mut self) -> Result<()> {
        self.ensure_available()?;
        if !self.updated {
            say("apt: refreshing package lists");
            checked(Command::new("apt-get").args(["update", "-q"]))
                .context("apt-get update (needs root and Debian's package mirrors)")?;
            self.updated = true;
        }
        Ok(())
    }

    /// The newest `linux-image-6.1.0-N-amd64-unsigned` the package lists know.
    fn newest_kernel_package(&mut self) -> Result<String> {
        self.update_once()?;
        let listing = quiet_stdout(Command::new("apt-cache").args([
            "search",
            "--names-only",
            r"^linux-image-6\.1\.0-[0-9]+-amd64-unsigned$",
        ]))
        .unwrap_or_default();
        newest_kernel_in(&listing).with_context(|| {
            "apt-cache knows no linux-image-6.1.0-*-amd64-unsigned package: is a Debian \
             bookworm mirror in /etc/apt/sources.list?"
        })
    }
}

/// Picks the highest ABI number from `apt-cache search` output.
fn newest_kernel_in(listing: &str) -> Option<String> {
    listing
        .lines()
        .filter_map(|line| line.split_whitespace().next())
        .filter_map(|name| {
            let abi = name
                .strip_prefix("linux-image-6.1.0-")?
                .strip_suffix("-amd64-unsigned")?;
            Some((abi.parse::<u32>().ok()?, name.to_owned()))
        })
        .max_by_key(|(abi, _)| *abi)
        .map(|(_, name)| name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn newest_kernel_picks_the_highest_abi_not_the_last_line() {
        let listing = "\
linux-image-6.1.0-9-amd64-unsigned - Linux 6.1 for 64-bit PCs
linux-image-6.1.0-58-amd64-unsigned - Linux 6.1 for 64-bit PCs
linux-image-6.1.0-58-rt-amd64-unsigned - Linux 6.1 for 64-bit PCs, PREEMPT_RT
linux-image-6.1.0-47-amd64-unsigned - Linux 6.1 for 64-bit PCs";
        assert_eq!(
            newest_kernel_in(listing).as_deref(),
            Some("linux-image-6.1.0-58-amd64-unsigned")
        );
        assert_eq!(newest_kernel_in(""), None);
    }

    #[test]
    fn torch_version_is_read_only_where_the_library_is() {
        let dir = std::env::temp_dir().join(format!("xtask-torch-{}", std::process::id()));
        fs::create_dir_all(dir.join("lib")).expect("temp dir");
        fs::write(dir.join("version.py"), "__version__ = '2.15.0+cu132'\n").expect("write");
        assert_eq!(
            installed_torch_version(&dir),
            None,
            "no libtorch_cpu.so yet"
        );
        fs::write(dir.join("lib").join("libtorch_cpu.so"), b"").expect("write");
        assert_eq!(
            installed_torch_version(&dir).as_deref(),
            Some("2.15.0+cu132")
        );
        fs::remove_dir_all(&dir).expect("cleanup");
    }
}
