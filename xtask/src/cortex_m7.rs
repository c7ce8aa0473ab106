//! The Cortex-M7 firmware (`cortex-m7/`): built for `thumbv7em-none-eabihf`, run on QEMU's
//! `mps2-an500` with `-icount shift=0`, its `m7 key=value` report read back.
//!
//! Two FPU variants: the Cortex-M7's double-precision FPU (FPv5-D16, `-C
//! target-cpu=cortex-m7`, as on an STM32H7) runs the limiter's `f64` in hardware; the
//! target's baseline (single-precision FPU only, as on a Cortex-M4F) emulates it in
//! software. The test suite runs the first; `bench-compare executor` both.

use crate::process::{cargo, say};
use anyhow::{Context, Result, bail};
use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Which FPU the firmware is built for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fpu {
    /// Double precision in hardware (FPv5-D16).
    Double,
    /// Single precision only: `f64` in software.
    Single,
}

impl Fpu {
    /// How the variant is named in reports.
    pub fn label(self) -> &'static str {
        match self {
            Fpu::Double => "Cortex-M7, double-precision FPU (FPv5-D16)",
            Fpu::Single => "single-precision FPU only (f64 in software, as on a Cortex-M4F)",
        }
    }

    fn rustflags(self) -> &'static str {
        match self {
            Fpu::Double => "-C link-arg=-Tlink.x -C target-cpu=cortex-m7",
            Fpu::Single => "-C link-arg=-Tlink.x",
        }
    }

    /// Cargo's feature arguments: the FPv5 instructions only where the FPU has them.
    fn features(self) -> &'static [&'static str] {
        match self {
            Fpu::Double => &[],
            Fpu::Single => &["--no-default-features"],
        }
    }

    fn target_dir(self) -> &'static str {
        match self {
            Fpu::Double => "target/fpv5-d16",
            Fpu::Single => "target/sp-only",
        }
    }
}

/// One kind of call: how many, the most and the mean instructions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CallCount {
    /// Calls of this kind.
    pub calls: u64,
    /// The most instructions one took.
    pub max: f64,
    /// The mean.
    pub mean: f64,
}

/// What the firmware reported.
#[derive(Debug, Clone, PartialEq)]
pub struct Report {
    /// `servo_tick`, `frame_tick`, `decision_tick`, `on_chunk`.
    pub calls: BTreeMap<String, CallCount>,
    /// `flash`, `data`, `bss`, `stack_peak`, `executor`, `host` (bytes).
    pub footprint: BTreeMap<String, u64>,
    /// The adversary's and the executor's counters.
    pub tally: BTreeMap<String, u64>,
    /// Instructions per SysTick count (the resolution of every count).
    pub per_count: f64,
    /// The digest of every servo setpoint issued (`adversary::Tally::setpoints`).
    pub setpoints: u64,
    /// Wall-clock time of the emulation.
    pub elapsed: Duration,
}

/// `key=value` pairs of a line.
fn pairs(line: &str) -> BTreeMap<String, String> {
    line.split_whitespace()
        .filter_map(|word| word.split_once('='))
        .map(|(k, v)| (k.to_owned(), v.to_owned()))
        .collect()
}

fn number(map: &BTreeMap<String, String>, key: &str, line: &str) -> Result<f64> {
    map.get(key)
        .and_then(|v| v.parse::<f64>().ok())
        .with_context(|| format!("no number `{key}` in `{line}`"))
}

/// Reads the firmware's console.
pub fn parse(console: &str, elapsed: Duration) -> Result<Report> {
    let mut report = Report {
        calls: BTreeMap::new(),
        footprint: BTreeMap::new(),
        tally: BTreeMap::new(),
        per_count: 0.0,
        setpoints: 0,
        elapsed,
    };
    let mut digest = false;
    let mut done = false;
    for line in console.lines() {
        let Some(rest) = line.trim().strip_prefix("m7 ") else {
            continue;
        };
        let map = pairs(rest);
        if rest.starts_with("calibration") {
            report.per_count = number(&map, "per_count", line)?;
        } else if rest.starts_with("digest") {
            report.setpoints = map
                .get("setpoints")
                .and_then(|v| v.parse::<u64>().ok())
                .with_context(|| format!("no digest `setpoints` in `{line}`"))?;
            digest = true;
        } else if let Some(name) = map.get("call") {
            report.calls.insert(
                name.clone(),
                CallCount {
                    calls: number(&map, "calls", line)? as u64,
                    max: number(&map, "max", line)?,
                    mean: number(&map, "mean", line)?,
                },
            );
        } else if rest.starts_with("footprint") || rest.starts_with("tally") {
            let into = if rest.starts_with("footprint") {
                &mut report.footprint
            } else {
                &mut report.tally
            };
            for key in map.keys() {
                into.insert(key.clone(), number(&map, key, line)? as u64);
            }
        } else if rest.starts_with("done") {
            if map.get("ok").map(String::as_str) != Some("true") {
                bail!("the firmware's own checks failed: `{line}`");
            }
            done = true;
        } else if rest.starts_with("failed") || rest.starts_with("panicked") {
            bail!("the firmware stopped: `{line}`");
        }
    }
    if !done {
        bail!("the firmware never reported that it was done:\n{console}");
    }
    if !digest {
        bail!("no digest line in the firmware's report");
    }
    if report.per_count.is_nan() || report.per_count <= 0.0 {
        bail!("no calibration line in the firmware's report");
    }
    for name in ["servo_tick", "frame_tick", "decision_tick", "on_chunk"] {
        if report.calls.get(name).is_none_or(|c| c.calls == 0) {
            bail!("the firmware measured no `{name}`");
        }
    }
    Ok(report)
}

/// Builds the firmware for `fpu` running `ticks` servo ticks; the ELF's path.
pub fn build(root: &Path, fpu: Fpu, ticks: u64) -> Result<PathBuf> {
    let dir = root.join("cortex-m7");
    let mut command = cargo();
    // Cargo reads the firmware's .cargo/config.toml (target, linker script) from its
    // folder; RUSTFLAGS picks the FPU.
    command
        .current_dir(&dir)
        .args(["build", "--release", "--target-dir", fpu.target_dir()])
        .args(fpu.features())
        .env("RUSTFLAGS", fpu.rustflags())
        .env("SMOOTHRL_M7_TICKS", ticks.to_string());
    if !crate::process::status(&mut command)? {
        bail!("building the Cortex-M7 firmware ({}) failed", fpu.label());
    }
    Ok(dir
        .join(fpu.target_dir())
        .join(crate::setup::CORTEX_M_TARGET)
        .join("release")
        .join("cortex-m7-firmware"))
}

/// Runs the firmware on `qemu` (an mps2-an500, one instruction a nanosecond), within
/// `deadline`.
pub fn run(qemu: &Path, elf: &Path, deadline: Duration) -> Result<Report> {
    let mut command = Command::new(qemu);
    command
        .args(["-machine", "mps2-an500", "-cpu", "cortex-m7", "-nographic"])
        .args(["-semihosting-config", "enable=on,target=native"])
        .args(["-icount", "shift=0", "-kernel"])
        .arg(elf)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    say(format!("$ {}", crate::process::display(&command)));
    let started = Instant::now();
    let mut child = command.spawn().context("starting qemu-system-arm")?;
    let mut stdout = child.stdout.take().context("qemu's stdout")?;
    let reader = std::thread::spawn(move || {
        let mut text = String::new();
        let _ = stdout.read_to_string(&mut text);
        text
    });
    let status = loop {
        if let Some(status) = child.try_wait()? {
            break status;
        }
        if started.elapsed() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            bail!(
                "the firmware ran past its deadline of {} s on QEMU",
                deadline.as_secs()
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let elapsed = started.elapsed();
    let console = reader.join().unwrap_or_default();
    let mut stderr = String::new();
    if let Some(mut e) = child.stderr.take() {
        let _ = e.read_to_string(&mut stderr);
    }
    print!("{console}");
    if !status.success() {
        bail!("qemu-system-arm exited with {status}\n{stderr}");
    }
    parse(&console, elapsed)
}

/// The digest of the setpoints the adversarial stream's first `ticks` servo ticks issue on
/// this machine (`adversary::Tally::setpoints`): what the firmware must report.
pub fn host_setpoints(ticks: u64) -> Result<u64> {
    use firmware_core::adversary::{self, Adversary, NoMeter};
    let mut servo = adversary::servo_executor()
        .map_err(|e| anyhow::anyhow!("the adversarial executor's setup failed: {e:?}"))?;
    let mut host = Adversary::new(adversary::SEED);
    for _ in 0..ticks {
        host.step(&mut servo, &mut NoMeter);
    }
    Ok(host.tally().setpoints)
}

/// The report as a few lines for a user.
pub fn summary(report: &Report, fpu: Fpu) -> String {
    let mut out = format!(
        "{}: instructions per call (max / mean, resolution {:.0})\n",
        fpu.label(),
        report.per_count
    );
    for (name, c) in &report.calls {
        out.push_str(&format!(
            "  {name:<14} {:>7} calls  max {:>9.0}  mean {:>9.0}\n",
            c.calls, c.max, c.mean
        ));
    }
    let f = |k: &str| report.footprint.get(k).copied().unwrap_or(0);
    out.push_str(&format!(
        "  footprint: flash {} B, RAM {} B (.data {} + .bss {} + stack peak {}); the executor \
         itself {} B, the adversarial host {} B",
        f("flash"),
        f("data") + f("bss") + f("stack_peak"),
        f("data"),
        f("bss"),
        f("stack_peak"),
        f("executor"),
        f("host")
    ));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const CONSOLE: &str = "\
m7 calibration instructions=1000000 counts=25000 per_count=40.000
m7 call=servo_tick calls=100 max=4000 mean=2000
m7 call=frame_tick calls=10 max=5000 mean=3000
m7 call=decision_tick calls=2 max=40000 mean=30000
m7 call=on_chunk calls=3 max=800 mean=600
m7 footprint flash=70000 data=8 bss=12 stack_peak=30000 executor=12000 host=400
m7 tally ticks=120 episodes=1 behaviours_seen=1 mispredicted=0 lost=0
m7 digest setpoints=18446744073709551557
m7 done ok=true
";

    #[test]
    fn the_report_is_read_and_checked() {
        let r = parse(CONSOLE, Duration::ZERO).expect("parses");
        assert_eq!(r.per_count, 40.0);
        assert_eq!(r.calls["decision_tick"].max, 40000.0);
        assert_eq!(r.footprint["stack_peak"], 30000);
        assert_eq!(r.tally["mispredicted"], 0);
        // A digest above 2^53 survives the reading (no f64 on the way).
        assert_eq!(r.setpoints, 18_446_744_073_709_551_557);
        assert!(
            parse(
                &CONSOLE.replace("m7 digest setpoints=", "m7 digest x="),
                Duration::ZERO
            )
            .is_err()
        );
        assert!(parse(&CONSOLE.replace("ok=true", "ok=false"), Duration::ZERO).is_err());
        assert!(parse(&CONSOLE.replace("m7 done ok=true\n", ""), Duration::ZERO).is_err());
        let no_decisions =
            CONSOLE.replace("call=decision_tick calls=2", "call=decision_tick calls=0");
        assert!(parse(&no_decisions, Duration::ZERO).is_err());
    }
}
