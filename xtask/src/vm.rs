//! The vcan micro-VM: test binaries built on this host, run on a kernel that has CAN.
//!
//! QEMU (software emulation) boots Debian's kernel with an initramfs holding only a static
//! busybox and the virtio, 9p and CAN modules. Its `/init` mounts this host's root
//! read-only over 9p, `chroot`s into it (a tmpfs on `/run` is the only writable place;
//! `/tmp` is left alone, since the repository itself may live there), brings up `vcan0` (CAN FD MTU) and runs a guest
//! script that runs each test binary between console markers. The host reads the serial
//! console, echoes it, and takes each binary's exit status from its marker.

use crate::process::{display, say};
use anyhow::{Context, Result, bail};
use std::collections::BTreeMap;
use std::fs;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// Modules the guest needs: virtio PCI and 9p for the host's root, raw CAN and vcan.
/// Their dependencies are read from each module's `depends=` and loaded first.
const MODULES: [&str; 5] = ["virtio_pci", "9pnet_virtio", "9p", "can-raw", "vcan"];

/// Prefix of every line the guest writes for the host to parse.
const MARKER: &str = "SMOOTHRL-VM:";

/// How long a whole VM run may take under software emulation before it is an error. On a
/// loaded 2-core machine the fault campaign (`hil-sim/tests/vcan_faults.rs`) took about 6
/// minutes in the VM and `vcan_hil` about 3.
const VM_TIMEOUT: Duration = Duration::from_secs(1500);

/// A QEMU micro-VM able to run this host's test binaries against a real `vcan0`.
pub struct MicroVm {
    /// `qemu-system-x86_64`.
    pub qemu: PathBuf,
    /// A statically linked busybox, the initramfs's only program.
    pub busybox: PathBuf,
    /// The Debian kernel image.
    pub vmlinuz: PathBuf,
    /// `lib/modules/<release>` of that kernel.
    pub modules_dir: PathBuf,
    /// Where the initramfs and guest script are written.
    pub work_dir: PathBuf,
}

/// One test binary to run inside the VM.
pub struct TestRun {
    /// Name shown in the summary.
    pub name: String,
    /// Absolute path of the binary on this host (the guest sees the same path).
    pub binary: PathBuf,
    /// Its arguments.
    pub args: Vec<String>,
}

/// What came back from the VM.
pub struct VmOutcome {
    /// The guest reached its test runner with `vcan0` up.
    pub ready: bool,
    /// Per test binary: its name and exit status (`None`: it never finished).
    pub results: Vec<(String, Option<i32>)>,
    /// Every console line, markers included.
    pub console: Vec<String>,
    /// Wall time of the VM.
    pub elapsed: Duration,
}

impl VmOutcome {
    /// An error unless the VM booted and every binary exited 0.
    pub fn ensure_passed(&self) -> Result<()> {
        if !self.ready {
            let tail: Vec<&str> = self
                .console
                .iter()
                .rev()
                .take(20)
                .rev()
                .map(String::as_str)
                .collect();
            bail!(
                "the micro-VM did not boot to its test runner (no `{MARKER} READY`); last \
                 console lines:\n{}",
                tail.join("\n")
            );
        }
        let failed: Vec<String> = self
            .results
            .iter()
            .filter(|(_, rc)| *rc != Some(0))
            .map(|(name, rc)| match rc {
                Some(code) => format!("{name} (exit {code})"),
                None => format!("{name} (did not finish)"),
            })
            .collect();
        if failed.is_empty() {
            Ok(())
        } else {
            bail!("in the micro-VM: {}", failed.join(", "))
        }
    }
}

impl MicroVm {
    /// Boots the VM, runs `runs` in order with `root` as working folder, powers off.
    pub fn run(&self, root: &Path, runs: &[TestRun]) -> Result<VmOutcome> {
        // One folder per run, so two runs at once (two clones sharing `.deps`) never mix
        // their guest scripts; removed when the run ends.
        let run_dir = self.work_dir.join(format!("run-{}", std::process::id()));
        fs::create_dir_all(&run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
        let _cleanup = RemoveOnDrop(run_dir.clone());
        let guest_script = run_dir.join("guest.sh");
        fs::write(&guest_script, guest_script_text(root, runs))?;
        let initramfs = self.build_initramfs(&run_dir, &guest_script)?;

        let mut command = Command::new(&self.qemu);
        command
            .args(["-accel", "tcg", "-m", "2048", "-smp", "2"])
            .args(["-nographic", "-no-reboot", "-nic", "none"])
            .arg("-kernel")
            .arg(&self.vmlinuz)
            .arg("-initrd")
            .arg(&initramfs)
            .args(["-append", "console=ttyS0 panic=-1 quiet loglevel=3"])
            .args([
                "-fsdev",
                "local,id=hostroot,path=/,security_model=none,readonly=on,multidevs=remap",
            ])
            .args(["-device", "virtio-9p-pci,fsdev=hostroot,mount_tag=hostroot"])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit());
        say(format!("vm: booting ({} test binaries)", runs.len()));
        say(format!("$ {}", display(&command)));

        let started = Instant::now();
        let mut child = command
            .spawn()
            .with_context(|| format!("cannot start {}", self.qemu.display()))?;
        let stdout = child.stdout.take().context("QEMU has no stdout")?;
        let (sender, receiver) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                if sender.send(line).is_err() {
                    break;
                }
            }
        });

        let mut outcome = VmOutcome {
            ready: false,
            results: runs.iter().map(|run| (run.name.clone(), None)).collect(),
            console: Vec::new(),
            elapsed: Duration::ZERO,
        };
        let deadline = started + VM_TIMEOUT;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match receiver.recv_timeout(left) {
                Ok(line) => {
                    let line = line.trim_end_matches('\r').to_owned();
                    println!("[vm] {line}");
                    record_marker(&line, &mut outcome);
                    outcome.console.push(line);
                }
                Err(mpsc::RecvTimeoutError::Disconnected) => break,
                Err(mpsc::RecvTimeoutError::Timeout) => {
                    let _ = child.kill();
                    let _ = child.wait();
                    bail!(
                        "the micro-VM ran past {} s and was stopped",
                        VM_TIMEOUT.as_secs()
                    );
                }
            }
        }
        let status = child.wait().context("waiting for QEMU")?;
        outcome.elapsed = started.elapsed();
        say(format!(
            "vm: powered off after {:.1} s ({status})",
            outcome.elapsed.as_secs_f64()
        ));
        Ok(outcome)
    }

    /// Writes an uncompressed `newc` initramfs: busybox, the modules, `/init`.
    fn build_initramfs(&self, run_dir: &Path, guest_script: &Path) -> Result<PathBuf> {
        let staging = run_dir.join("initramfs");
        if staging.exists() {
            fs::remove_dir_all(&staging)?;
        }
        for dir in ["bin", "dev", "proc", "sys", "host", "modules"] {
            fs::create_dir_all(staging.join(dir))?;
        }
        fs::copy(&self.busybox, staging.join("bin").join("busybox"))
            .with_context(|| format!("copying {}", self.busybox.display()))?;

        let index = ModuleIndex::scan(&self.modules_dir)?;
        let mut loaded = Vec::new();
        for (position, path) in index.load_order(&MODULES)?.into_iter().enumerate() {
            let file_name = path
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            let staged = format!("{position:02}-{file_name}");
            fs::copy(&path, staging.join("modules").join(&staged))?;
            loaded.push(staged);
        }

        let init = staging.join("init");
        fs::write(&init, init_script_text(&loaded, guest_script))?;
        set_executable(&init)?;
        set_executable(&staging.join("bin").join("busybox"))?;

        let archive = run_dir.join("initramfs.cpio");
        let list = relative_paths(&staging)?;
        let mut cpio = Command::new(&self.busybox)
            .args(["cpio", "-o", "-H", "newc"])
            .current_dir(&staging)
            .stdin(Stdio::piped())
            .stdout(fs::File::create(&archive)?)
            .stderr(Stdio::null())
            .spawn()
            .context("starting busybox cpio")?;
        cpio.stdin
            .take()
            .context("cpio stdin")?
            .write_all(list.join("\n").as_bytes())?;
        if !cpio.wait()?.success() {
            bail!("busybox cpio could not pack {}", staging.display());
        }
        Ok(archive)
    }
}

/// Removes a folder when dropped (best effort: a leftover folder is harmless).
struct RemoveOnDrop(PathBuf);

impl Drop for RemoveOnDrop {
    fn drop(&mut self) {
        let _ = fs::remove_dir_all(&self.0);
    }
}

/// Reads one console line's marker into the outcome.
fn record_marker(line: &str, outcome: &mut VmOutcome) {
    let Some(rest) = line.split_once(MARKER).map(|(_, rest)| rest.trim()) else {
        return;
    };
    if rest == "READY" {
        outcome.ready = true;
    } else if let Some(end) = rest.strip_prefix("END ") {
        // `END <index> rc=<code>`
        let mut parts = end.split_whitespace();
        let index = parts.next().and_then(|i| i.parse::<usize>().ok());
        let code = parts
            .next()
            .and_then(|rc| rc.strip_prefix("rc="))
            .and_then(|rc| rc.parse::<i32>().ok());
        if let (Some(index), Some(code)) = (index, code)
            && let Some(slot) = outcome.results.get_mut(index)
        {
            slot.1 = Some(code);
        }
    }
}

/// `/init` of the initramfs (busybox sh, before the host root is mounted).
fn init_script_text(modules: &[String], guest_script: &Path) -> String {
    let mut text = String::from(
        "#!/bin/busybox sh\n\
         B=/bin/busybox\n\
         $B mount -t proc proc /proc\n\
         $B mount -t sysfs sys /sys\n\
         $B mount -t devtmpfs dev /dev\n",
    );
    for module in modules {
        text.push_str(&format!(
            "$B insmod /modules/{module} || echo '{MARKER} insmod {module} failed'\n"
        ));
    }
    text.push_str(&format!(
        "$B mount -t 9p -o trans=virtio,version=9p2000.L,msize=262144,ro hostroot /host \
           || {{ echo '{MARKER} cannot mount the host root'; $B poweroff -f; }}\n\
         $B mount -t proc proc /host/proc\n\
         $B mount -t sysfs sys /host/sys\n\
         $B mount -t devtmpfs dev /host/dev\n\
         $B mount -t tmpfs run /host/run\n\
         $B chroot /host /bin/sh {}\n\
         echo \"{MARKER} GUEST-EXIT rc=$?\"\n\
         $B poweroff -f\n",
        shell_quote(&guest_script.to_string_lossy())
    ));
    text
}

/// The script run inside the chroot: loopback (the HIL tests' controller talks TCP on
/// 127.0.0.1) and vcan0 up, then each binary between markers.
fn guest_script_text(root: &Path, runs: &[TestRun]) -> String {
    let mut text = format!(
        "export PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin\n\
         export TMPDIR=/run/smoothrl-tmp HOME=/run/smoothrl-tmp\n\
         mkdir -p \"$TMPDIR\"\n\
         ip link set up lo || {{ echo '{MARKER} lo setup failed'; exit 1; }}\n\
         ip link add dev vcan0 type vcan && ip link set vcan0 mtu 72 && ip link set up vcan0 \
           || {{ echo '{MARKER} vcan0 setup failed'; exit 1; }}\n\
         echo '{MARKER} READY'\n\
         cd {} || exit 1\n",
        shell_quote(&root.to_string_lossy())
    );
    for (index, run) in runs.iter().enumerate() {
        let mut line = shell_quote(&run.binary.to_string_lossy());
        for arg in &run.args {
            line.push(' ');
            line.push_str(&shell_quote(arg));
        }
        text.push_str(&format!(
            "echo '{MARKER} BEGIN {index}'\n{line} 2>&1\necho \"{MARKER} END {index} rc=$?\"\n"
        ));
    }
    text
}

fn shell_quote(text: &str) -> String {
    format!("'{}'", text.replace('\'', r"'\''"))
}

fn set_executable(path: &Path) -> Result<()> {
    use std::os::unix::fs::PermissionsExt;
    fs::set_permissions(path, fs::Permissions::from_mode(0o755))
        .with_context(|| format!("chmod {}", path.display()))
}

/// The kernel's loadable modules by name, with what each depends on. Debian's package
/// ships no `modules.dep` (depmod makes it at install), so dependencies come from each
/// module's own `.modinfo` `depends=` entry.
struct ModuleIndex {
    /// Normalised module name (`-` as `_`) to its `.ko` file.
    files: BTreeMap<String, PathBuf>,
    /// Lines of `modules.builtin`: modules compiled into the kernel.
    builtin: String,
}

impl ModuleIndex {
    fn scan(modules_dir: &Path) -> Result<Self> {
        let mut files = BTreeMap::new();
        collect_modules(&modules_dir.join("kernel"), &mut files)?;
        let builtin = fs::read_to_string(modules_dir.join("modules.builtin")).unwrap_or_default();
        Ok(Self { files, builtin })
    }

    /// The `.ko` files to load for `wanted`, every dependency before its users.
    fn load_order(&self, wanted: &[&str]) -> Result<Vec<PathBuf>> {
        let mut order = Vec::new();
        let mut seen = Vec::new();
        for name in wanted {
            self.visit(&normalise(name), &mut seen, &mut order)?;
        }
        Ok(order)
    }

    fn visit(&self, name: &str, seen: &mut Vec<String>, order: &mut Vec<PathBuf>) -> Result<()> {
        if seen.iter().any(|s| s == name) {
            return Ok(());
        }
        seen.push(name.to_owned());
        let Some(path) = self.files.get(name) else {
            let is_builtin = self
                .builtin
                .lines()
                .filter_map(|line| line.rsplit('/').next())
                .any(|file| normalise(file.trim_end_matches(".ko")) == name);
            if is_builtin {
                return Ok(());
            }
            bail!("kernel module {name} is neither a loadable module nor built in");
        };
        let bytes = fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        for dependency in module_depends(&bytes) {
            self.visit(&normalise(&dependency), seen, order)?;
        }
        order.push(path.clone());
        Ok(())
    }
}

fn normalise(name: &str) -> String {
    name.replace('-', "_")
}

fn collect_modules(dir: &Path, files: &mut BTreeMap<String, PathBuf>) -> Result<()> {
    for entry in fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let path = entry?.path();
        if path.is_dir() {
            collect_modules(&path, files)?;
        } else if let Some(stem) = path
            .file_name()
            .and_then(|n| n.to_str())
            .and_then(|n| n.strip_suffix(".ko"))
        {
            files.insert(normalise(stem), path.clone());
        }
    }
    Ok(())
}

/// The names in a module's NUL-terminated `depends=a,b` modinfo string.
fn module_depends(ko: &[u8]) -> Vec<String> {
    ko.split(|&b| b == 0)
        .find_map(|field| field.strip_prefix(b"depends="))
        .map(|list| {
            String::from_utf8_lossy(list)
                .split(',')
                .filter(|name| !name.is_empty())
                .map(str::to_owned)
                .collect()
        })
        .unwrap_or_default()
}

/// Every entry under `dir`, relative to it, parents first (as cpio wants).
fn relative_paths(dir: &Path) -> Result<Vec<String>> {
    fn walk(base: &Path, dir: &Path, out: &mut Vec<String>) -> Result<()> {
        let mut entries: Vec<PathBuf> = fs::read_dir(dir)?
            .map(|entry| entry.map(|e| e.path()))
            .collect::<Result<_, _>>()?;
        entries.sort();
        for path in entries {
            let relative = path.strip_prefix(base).unwrap_or(&path);
            out.push(relative.to_string_lossy().into_owned());
            if path.is_dir() {
                walk(base, &path, out)?;
            }
        }
        Ok(())
    }
    let mut out = Vec::new();
    walk(dir, dir, &mut out)?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn outcome(runs: usize) -> VmOutcome {
        VmOutcome {
            ready: false,
            results: (0..runs).map(|i| (format!("t{i}"), None)).collect(),
            console: Vec::new(),
            elapsed: Duration::ZERO,
        }
    }

    #[test]
    fn markers_set_ready_and_exit_codes() {
        let mut out = outcome(2);
        for line in [
            "[    1.0] random kernel line",
            "SMOOTHRL-VM: READY",
            "SMOOTHRL-VM: BEGIN 0",
            "SMOOTHRL-VM: END 0 rc=0",
            "SMOOTHRL-VM: END 1 rc=101",
        ] {
            record_marker(line, &mut out);
        }
        assert!(out.ready);
        assert_eq!(out.results[0].1, Some(0));
        assert_eq!(out.results[1].1, Some(101));
        assert!(
            out.ensure_passed().is_err(),
            "a failing binary fails the run"
        );
    }

    #[test]
    fn a_vm_that_never_booted_is_an_error_not_a_skip() {
        let out = outcome(1);
        let error = out.ensure_passed().expect_err("must fail");
        assert!(error.to_string().contains("did not boot"));
    }

    #[test]
    fn a_binary_that_never_finished_fails() {
        let mut out = outcome(1);
        record_marker("SMOOTHRL-VM: READY", &mut out);
        let error = out.ensure_passed().expect_err("must fail");
        assert!(error.to_string().contains("did not finish"));
    }

    #[test]
    fn module_depends_reads_the_modinfo_string() {
        let ko = b"\x7fELF...\0license=GPL\0depends=virtio_ring,can-dev\0vermagic=6.1\0";
        assert_eq!(module_depends(ko), ["virtio_ring", "can-dev"]);
        assert!(module_depends(b"\0depends=\0").is_empty());
    }

    #[test]
    fn guest_script_quotes_paths_and_marks_each_binary() {
        let runs = [TestRun {
            name: "vcan".into(),
            binary: PathBuf::from("/work/it's/vcan-123"),
            args: vec!["--ignored".into()],
        }];
        let script = guest_script_text(Path::new("/work/main"), &runs);
        assert!(script.contains(r"'/work/it'\''s/vcan-123' '--ignored' 2>&1"));
        assert!(script.contains("echo 'SMOOTHRL-VM: BEGIN 0'"));
        assert!(script.contains("SMOOTHRL-VM: END 0 rc=$?"));
        assert!(script.contains("ip link set vcan0 mtu 72"));
    }
}
