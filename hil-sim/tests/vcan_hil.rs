//! Hardware-in-the-loop on `vcan0`: the motor nodes (`hil-motors`) and the controller
//! (`hil-controller`) as separate processes, the host side in this test on a loopback TCP
//! port, real CAN frames in between, recorded by `candump -L` and decoded with the shipped
//! DBC by python `cantools` (installed by `cargo xtask setup` into `.deps/python`).
//!
//! Ignored in a plain `cargo test` (it needs `vcan0`); `cargo xtask test` runs it with
//! `--ignored`, directly where the host kernel has vcan, else inside the QEMU micro-VM.
//! Episodes are a few seconds so the target stays well under two minutes there.

// In a test a failed unwrap is a failed test, with its location.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use hil_sim::base_policy::LatencyModel;
use hil_sim::host_core::session::{self as host, EpisodeSpec, EpisodeSummary, issued_frames};
use hil_sim::host_core::{EpisodeInfo, EpisodePhase, Reset, ZeroActor};
use hil_sim::layout::{ACTION_DIMS, BUDGET};
use hil_sim::motors::process::READY_LINE as MOTORS_READY;
use hil_sim::protocol::{FaultKind, Key, LoopConfig, Outcome};
use hil_sim::realtime::controller::READY_LINE as CONTROLLER_READY;
use hil_sim::realtime::world::{PlantPolicy, PlantWatcher, SimWorld};
use hil_sim::rng::{SimRng, Stream};
use hil_sim::sim_loop::s1_limits;
use hil_sim::tasks::{Plant, Task, TaskConfig, TaskKind};
use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

const GROUPS: [(&str, usize); 5] = [
    ("LeftArm", 0),
    ("RightArm", 9),
    ("Torso", 18),
    ("Gripper", 27),
    ("Head", 29),
];

fn iface() -> String {
    std::env::var("SMOOTHRL_VCAN").unwrap_or_else(|_| "vcan0".to_owned())
}

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Kills the child when the test ends, however it ends.
struct Reaped(Child);

impl Drop for Reaped {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A child whose stdout lines come on a channel (a full pipe never stalls it).
fn spawn_lines(mut command: Command) -> (Reaped, mpsc::Receiver<String>) {
    let mut child = command
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap_or_else(|e| panic!("start {command:?}: {e}"));
    let out = child.stdout.take().unwrap();
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(out).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    (Reaped(child), rx)
}

/// `hil-motors` with the S1 actuator dynamics, once it listens.
fn start_motors(fd: bool) -> Reaped {
    let mut command = Command::new(env!("CARGO_BIN_EXE_hil-motors"));
    command.args(["--iface", &iface(), "--duration-s", "60"]);
    if fd {
        command.arg("--fd");
    }
    let (child, rx) = spawn_lines(command);
    // Generous: under software emulation a process start takes a while.
    let line = rx
        .recv_timeout(Duration::from_secs(30))
        .expect("hil-motors ready");
    assert!(line.starts_with(MOTORS_READY), "{line}");
    child
}

/// `candump -L` (exits after 1.5 s of silence), once it has logged its first frame.
struct Candump {
    child: Reaped,
    lines: Vec<String>,
    rx: mpsc::Receiver<String>,
}

fn start_candump() -> Candump {
    let mut command = Command::new("candump");
    command.args(["-L", "-T", "1500", &iface()]);
    let (child, rx) = spawn_lines(command);
    let first = rx
        .recv_timeout(Duration::from_secs(30))
        .expect("candump logged nothing within 30 s");
    Candump {
        child,
        lines: vec![first],
        rx,
    }
}

/// `candump -L` of the classic setpoint ids only (`0x1xx`): under emulation a full log of
/// the 600 Hz feedback makes candump drop frames. Stopped with SIGINT by [`Candump::stop`].
fn start_setpoint_candump() -> Candump {
    let mut command = Command::new("candump");
    command.args(["-L", &format!("{},100:700", iface())]);
    let (child, rx) = spawn_lines(command);
    // No traffic passes the filter before the controller runs: give candump time to bind.
    std::thread::sleep(Duration::from_secs(2));
    Candump {
        child,
        lines: Vec::new(),
        rx,
    }
}

impl Candump {
    /// Waits for candump to exit on the silence after the motors stop; the whole log.
    fn finish(mut self) -> String {
        let deadline = Instant::now() + Duration::from_secs(20);
        while self.child.0.try_wait().unwrap().is_none() && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = self.child.0.kill();
        let _ = self.child.0.wait();
        self.lines.extend(self.rx.iter());
        self.lines.iter().map(|l| format!("{l}\n")).collect()
    }

    /// SIGINT (candump flushes and exits, as on Ctrl-C); the whole log.
    fn stop(self) -> String {
        let _ = Command::new("kill")
            .args(["-INT", &self.child.0.id().to_string()])
            .status();
        self.finish()
    }
}

/// The controller process, connected and handshaken by `host::accept` in this test.
fn run_episode(
    controller_args: &[&str],
    source: &mut PlantPolicy,
    watcher: &mut PlantWatcher,
    spec: &EpisodeSpec,
) -> EpisodeSummary {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap().to_string();
    let mut command = Command::new(env!("CARGO_BIN_EXE_hil-controller"));
    command
        .args(["--host", &addr, "--iface", &iface(), "--duration-s", "60"])
        .args(controller_args);
    let (mut controller, rx) = spawn_lines(command);
    let mut session = host::accept(
        &listener,
        &LoopConfig::S1,
        &Key::PUBLIC,
        Duration::from_secs(30),
    )
    .expect("controller handshake");
    let line = rx.recv_timeout(Duration::from_secs(30)).expect("ready");
    assert!(line.starts_with(CONTROLLER_READY), "{line}");
    session.silence_timeout = Duration::from_secs(15);
    let summary = session
        .run_episode(spec, source, &mut ZeroActor, watcher)
        .expect("episode");
    drop(session);
    // Without its host the controller brakes to a hold and exits.
    let deadline = Instant::now() + Duration::from_secs(20);
    let status = loop {
        if let Some(s) = controller.0.try_wait().unwrap() {
            break s;
        }
        assert!(Instant::now() < deadline, "hil-controller did not exit");
        std::thread::sleep(Duration::from_millis(50));
    };
    let report: Vec<String> = rx.iter().collect();
    eprintln!("{}", report.join("\n"));
    assert!(status.success(), "hil-controller: {status}");
    summary
}

const TOSS: TaskConfig = TaskConfig::new(TaskKind::Toss, 0);

/// Episode 1 of toss #0 from seed 5, at most `max_frames` frames, reset to its start pose
/// first.
fn toss(max_frames: u32) -> EpisodeSpec {
    let seed = 5;
    let task = Task::new(TOSS, &mut SimRng::new(seed, Stream::Task));
    EpisodeSpec {
        info: EpisodeInfo {
            episode: 1,
            configuration: TOSS.index as u32,
            seed,
            phase: EpisodePhase::Online,
            reset: Reset::Nominal,
        },
        max_frames: max_frames.min(task.episode_frames()),
        start_pose: Some(task.hold_action()),
    }
}

/// The simulated base policy and the watching operator of one world of [`TOSS`].
fn on_time() -> (PlantPolicy, PlantWatcher) {
    let world = SimWorld::new(TOSS.kind);
    // Inferences well inside the 200 ms budget: the micro-VM emulates its CPU, and the
    // request's and the chunk's trips over the authenticated link take tens of
    // milliseconds there, which S1's latencies of up to 199 ms leave no room for.
    let policy = PlantPolicy::new(world.clone()).with_latency(LatencyModel {
        mean_ms: 90.0,
        sd_ms: 10.0,
        min_ms: 60.0,
        max_on_time_ms: 120.0,
        overrun_probability: 0.0,
        ..LatencyModel::S1
    });
    (policy, PlantWatcher::new(world))
}

/// One frame of the log, as cantools decoded it.
struct Decoded {
    name: String,
    signals: BTreeMap<String, f64>,
}

/// Each DBC signal's `[min, max]`, by message and signal name.
type Ranges = BTreeMap<(String, String), (f64, f64)>;

/// Runs the DBC decoder over `log`; every line must decode.
fn decode(log: &str) -> (Vec<Decoded>, Ranges) {
    let path = std::env::temp_dir().join(format!("vcan_hil_{}.log", std::process::id()));
    std::fs::write(&path, log).unwrap();
    let root = repo_root();
    let deps = root.join(".deps/python");
    let out = Command::new("python3")
        .arg(root.join("hil-sim/tests/support/decode_candump.py"))
        .arg(root.join("protocol/smoothrl_s1.dbc"))
        .arg(&path)
        .env("PYTHONPATH", &deps)
        .env("PYTHONDONTWRITEBYTECODE", "1")
        .output()
        .expect("python3 (cargo xtask setup installs cantools into .deps/python)");
    let _ = std::fs::remove_file(&path);
    assert!(
        out.status.success(),
        "decoder failed (is cantools in {}?): {}",
        deps.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    let mut ranges = BTreeMap::new();
    let mut frames = Vec::new();
    let mut errors = Vec::new();
    for line in text.lines() {
        let mut it = line.split_whitespace();
        match it.next() {
            Some("SIG") => {
                let m = it.next().unwrap().to_owned();
                let s = it.next().unwrap().to_owned();
                let lo: f64 = it.next().unwrap().parse().unwrap();
                let hi: f64 = it.next().unwrap().parse().unwrap();
                ranges.insert((m, s), (lo, hi));
            }
            Some("OK") => {
                let _id = it.next();
                let name = it.next().unwrap().to_owned();
                let signals = it
                    .map(|kv| {
                        let (k, v) = kv.split_once('=').unwrap();
                        (k.to_owned(), v.parse().unwrap())
                    })
                    .collect();
                frames.push(Decoded { name, signals });
            }
            _ => errors.push(line.to_owned()),
        }
    }
    assert!(
        errors.is_empty(),
        "frames the DBC does not decode: {errors:?}"
    );
    assert!(!frames.is_empty(), "candump logged nothing");
    (frames, ranges)
}

/// Every decoded value inside its DBC range; setpoints inside the executor's limits.
fn check_ranges(frames: &[Decoded], ranges: &Ranges) {
    let limits = s1_limits();
    for f in frames {
        for (sig, &v) in &f.signals {
            let (lo, hi) = ranges[&(f.name.clone(), sig.clone())];
            assert!(
                (lo..=hi).contains(&v),
                "{} {sig} = {v} outside [{lo}, {hi}]",
                f.name
            );
            if let Some(d) = setpoint_dim(&f.name, sig) {
                let (lo, hi) = (limits.position_min.0[d], limits.position_max.0[d]);
                let q = quantum(d);
                assert!(
                    v >= f64::from(lo) - q && v <= f64::from(hi) + q,
                    "{} {sig} = {v} outside the limits [{lo}, {hi}]",
                    f.name
                );
            }
        }
    }
}

/// The action dim of a setpoint signal (`LeftArm_3` of a `Setpoint…` message: dim 3).
fn setpoint_dim(message: &str, signal: &str) -> Option<usize> {
    if !message.starts_with("Setpoint") {
        return None;
    }
    let (group, index) = signal.rsplit_once('_')?;
    let base = GROUPS.iter().find(|(g, _)| *g == group)?.1;
    Some(base + index.parse::<usize>().ok()?)
}

/// Half a fixed-point step of dim `d`, plus float slack.
fn quantum(d: usize) -> f64 {
    let scale = if (27..29).contains(&d) {
        2f64.powi(-15)
    } else {
        2f64.powi(-13)
    };
    scale / 2.0 + 1e-6
}

/// The setpoint ticks on the bus, in order: every complete set of one `Seq`, with its
/// `Seq` unwrapped into a running tick number (a tick candump dropped leaves a hole).
fn setpoint_ticks(frames: &[Decoded]) -> BTreeMap<u64, [f64; ACTION_DIMS]> {
    let mut out = BTreeMap::new();
    let mut last: Option<(u8, u64)> = None;
    for (seq, tick) in complete_ticks(frames) {
        let n = match last {
            None => u64::from(seq),
            Some((prev, n)) => n + u64::from(seq.wrapping_sub(prev)),
        };
        last = Some((seq, n));
        out.insert(n, tick);
    }
    out
}

fn complete_ticks(frames: &[Decoded]) -> Vec<(u8, [f64; ACTION_DIMS])> {
    let mut ticks = Vec::new();
    let mut current_seq = 0u8;
    let mut current: Option<(f64, [Option<f64>; ACTION_DIMS])> = None;
    for f in frames.iter().filter(|f| f.name.starts_with("Setpoint")) {
        let seq = f.signals["Seq"];
        if current.as_ref().is_some_and(|(s, _)| *s != seq)
            && let Some((_, tick)) = current.take()
            && tick.iter().all(Option::is_some)
        {
            ticks.push((current_seq, tick.map(Option::unwrap)));
        }
        current_seq = seq as u8;
        let (_, tick) = current.get_or_insert((seq, [None; ACTION_DIMS]));
        for (sig, &v) in &f.signals {
            if let Some(d) = setpoint_dim(&f.name, sig) {
                tick[d] = Some(v);
            }
        }
    }
    if let Some((_, tick)) = current
        && tick.iter().all(Option::is_some)
    {
        ticks.push((current_seq, tick.map(Option::unwrap)));
    }
    ticks
}

fn matches(tick: &[f64; ACTION_DIMS], issued: &[f32; ACTION_DIMS]) -> bool {
    (0..ACTION_DIMS).all(|d| (tick[d] - f64::from(issued[d])).abs() <= quantum(d))
}

/// Every reported issued frame is on the bus: one setpoint tick per frame (frame-rate
/// output), aligned by the ticks' `Seq`; at least 90 % of them logged, every logged one equal.
fn check_reports_against_bus(summary: &EpisodeSummary, ticks: &BTreeMap<u64, [f64; ACTION_DIMS]>) {
    let issued = issued_frames(summary);
    assert!(!issued.is_empty());
    let (&first, _) = ticks.first_key_value().expect("setpoint ticks logged");
    let (&last, _) = ticks.last_key_value().unwrap();
    let f0 = u64::from(issued[0].0);
    let found = |offset: u64| -> Option<usize> {
        let mut seen = 0;
        for (f, a) in &issued {
            if let Some(t) = ticks.get(&(offset + u64::from(*f) - f0)) {
                if !matches(t, a) {
                    return None;
                }
                seen += 1;
            }
        }
        Some(seen)
    };
    let best = (first..=last)
        .filter_map(|o| found(o).map(|seen| (seen, o)))
        .max();
    let Some((seen, offset)) = best else {
        panic!(
            "the reported frames are not the setpoints on the bus ({} ticks)",
            ticks.len()
        );
    };
    eprintln!(
        "{seen} of {} reported frames found on the bus (from tick {offset}), all equal",
        issued.len()
    );
    assert!(
        seen * 10 >= issued.len() * 9,
        "only {seen} of {} logged",
        issued.len()
    );
}

/// (a) + (b): a whole episode at the servo rate over CAN FD; the bus log decodes with the
/// DBC and stays within every range.
#[test]
#[ignore = "needs vcan0: run by `cargo xtask test` (QEMU micro-VM where the kernel has no CAN)"]
fn a_whole_episode_over_vcan_with_separate_processes() {
    let motors = start_motors(true);
    let candump = start_candump();
    let frames = 48;
    let (mut policy, mut watcher) = on_time();
    let s = run_episode(
        &["--output", "servo", "--ratio", "20"],
        &mut policy,
        &mut watcher,
        &toss(frames),
    );
    drop(motors);
    let log = candump.finish();
    eprintln!(
        "episode: {:?} after {} frames, {} reports ({} late), reset {} frames, {:?}",
        s.outcome,
        s.frames,
        s.reports.len(),
        s.late,
        s.reset_frames,
        s.wall
    );
    assert_ne!(s.outcome, Outcome::Aborted, "{:?}", s.faults);
    assert!(s.frames >= frames);
    let seqs: Vec<u32> = s.reports.iter().map(|r| r.seq).collect();
    assert!(seqs.len() >= frames as usize / BUDGET - 2, "{seqs:?}");
    assert!(
        seqs.windows(2).all(|w| w[1] == w[0] + 1),
        "a report every window: {seqs:?}"
    );
    assert_eq!(s.committed_mismatches, 0);
    let (decoded, ranges) = decode(&log);
    check_ranges(&decoded, &ranges);
    let setpoints = decoded
        .iter()
        .filter(|f| f.name.starts_with("Setpoint"))
        .count();
    let feedback = decoded
        .iter()
        .filter(|f| f.name.starts_with("Feedback"))
        .count();
    eprintln!(
        "candump: {} frames decoded ({setpoints} setpoint, {feedback} feedback)",
        decoded.len()
    );
    assert!(setpoints > 0 && feedback > 0);
    assert!(
        decoded.iter().all(|f| f.name.ends_with("_FD")),
        "FD frames only"
    );
}

/// (c) + (b): chunks from decision 3 on never come: the executor falls back onto the tail
/// (late, fallback), then safe-stops (`Fault{TailExhausted}`, `EpisodeEnd{Aborted}`), and
/// every report's issued frames are exactly the setpoints the bus carried.
#[test]
#[ignore = "needs vcan0: run by `cargo xtask test` (QEMU micro-VM where the kernel has no CAN)"]
fn late_chunks_fall_back_then_safe_stop_and_reports_match_the_bus() {
    let motors = start_motors(false);
    let candump = start_setpoint_candump();
    let (policy, mut watcher) = on_time();
    let mut policy = policy.with_delay(|seq, latency| (seq < 3).then_some(latency));
    let s = run_episode(
        &["--output", "frame", "--classic"],
        &mut policy,
        &mut watcher,
        &toss(120),
    );
    let log = candump.stop();
    drop(motors);
    eprintln!(
        "episode: {:?}, {} reports, late {}, fallback {}, faults {:?}, end {:?}",
        s.outcome,
        s.reports.len(),
        s.late,
        s.fallback,
        s.faults,
        s.controller_end
    );
    assert_eq!(s.outcome, Outcome::Aborted);
    assert!(
        s.late >= 1 && s.fallback >= 1,
        "late {} fallback {}",
        s.late,
        s.fallback
    );
    assert!(
        s.faults.iter().any(|f| f.kind == FaultKind::TailExhausted),
        "{:?}",
        s.faults
    );
    assert_eq!(s.controller_end.map(|e| e.outcome), Some(Outcome::Aborted));
    let (decoded, ranges) = decode(&log);
    check_ranges(&decoded, &ranges);
    check_reports_against_bus(&s, &setpoint_ticks(&decoded));
}

/// The controller process measures each tick's lateness at 600 Hz and the host's episode
/// summary holds it: the rate, a tick count that covers the episode's frames, ordered
/// quantiles.
#[test]
#[ignore = "needs vcan0: run by `cargo xtask test` (QEMU micro-VM where the kernel has no CAN)"]
fn the_loop_lateness_histogram_reaches_the_host() {
    let motors = start_motors(true);
    let frames = 48;
    let (mut policy, mut watcher) = on_time();
    let s = run_episode(
        &["--output", "servo", "--ratio", "20"],
        &mut policy,
        &mut watcher,
        &toss(frames),
    );
    drop(motors);
    let l = s
        .lateness
        .expect("no lateness summary in the episode summary");
    eprintln!("lateness: {l:?}");
    assert_eq!(l.tick_rate_hz, 600, "{l:?}");
    let covered = u64::from(l.ticks) + u64::from(l.skipped);
    assert!(
        covered >= u64::from(s.frames) * 20,
        "{l:?}, {} frames",
        s.frames
    );
    // Not more ticks than the controller could have run since it started (60 s at most).
    assert!(l.ticks <= 600 * 60, "{l:?}");
    assert!(
        l.p50_us <= l.p99_us && l.p99_us <= l.p999_us && l.p999_us <= l.max_us,
        "{l:?}"
    );
    assert!(l.missed <= l.ticks, "{l:?}");
}
