//! What the vcan tests share: the processes (`hil-motors`, `hil-controller`, `candump`)
//! as children that die with the test, episodes of toss #0 on a host session in the test,
//! and the `candump` log decoded with the shipped DBC and checked against the limits.
//!
//! Each vcan test binary includes this file (`#[path]`); not every binary uses all of it.

#![allow(dead_code)]

use hil_sim::base_policy::LatencyModel;
use hil_sim::host_core::session::{self as host, EpisodeSpec, EpisodeSummary, issued_frames};
use hil_sim::host_core::{EpisodeInfo, EpisodePhase, Reset, ZeroActor};
use hil_sim::layout::ACTION_DIMS;
use hil_sim::motors::process::READY_LINE as MOTORS_READY;
use hil_sim::protocol::{Key, LoopConfig};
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

pub const GROUPS: [(&str, usize); 5] = [
    ("LeftArm", 0),
    ("RightArm", 9),
    ("Torso", 18),
    ("Gripper", 27),
    ("Head", 29),
];

pub fn iface() -> String {
    std::env::var("SMOOTHRL_VCAN").unwrap_or_else(|_| "vcan0".to_owned())
}

pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Kills the child when the test ends, however it ends.
pub struct Reaped(pub Child);

impl Drop for Reaped {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A child whose stdout lines come on a channel (a full pipe never stalls it).
pub fn spawn_lines(mut command: Command) -> (Reaped, mpsc::Receiver<String>) {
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
pub fn start_motors(fd: bool) -> Reaped {
    start_motors_with(fd, &[])
}

/// [`start_motors`] with more arguments for `hil-motors`.
pub fn start_motors_with(fd: bool, extra: &[&str]) -> Reaped {
    let mut command = Command::new(env!("CARGO_BIN_EXE_hil-motors"));
    command.args(["--iface", &iface(), "--duration-s", "120"]);
    command.args(extra);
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
pub struct Candump {
    pub child: Reaped,
    pub lines: Vec<String>,
    pub rx: mpsc::Receiver<String>,
}

pub fn start_candump() -> Candump {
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
pub fn start_setpoint_candump() -> Candump {
    start_candump_filtered("100:700")
}

/// `candump -L` of the FD setpoint ids only (`0x3xx`); see [`start_setpoint_candump`].
pub fn start_fd_setpoint_candump() -> Candump {
    start_candump_filtered("300:700")
}

fn start_candump_filtered(filter: &str) -> Candump {
    let mut command = Command::new("candump");
    command.args(["-L", &format!("{},{filter}", iface())]);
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
    pub fn finish(mut self) -> String {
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
    pub fn stop(self) -> String {
        let _ = Command::new("kill")
            .args(["-INT", &self.child.0.id().to_string()])
            .status();
        self.finish()
    }
}

/// The controller process, connected and handshaken by `host::accept` in this test.
pub fn run_episode(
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

pub const TOSS: TaskConfig = TaskConfig::new(TaskKind::Toss, 0);

/// Episode 1 of toss #0 from seed 5, at most `max_frames` frames, reset to its start pose
/// first.
pub fn toss(max_frames: u32) -> EpisodeSpec {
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
pub fn on_time() -> (PlantPolicy, PlantWatcher) {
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
pub struct Decoded {
    pub name: String,
    pub signals: BTreeMap<String, f64>,
}

/// Each DBC signal's `[min, max]`, by message and signal name.
pub type Ranges = BTreeMap<(String, String), (f64, f64)>;

/// Runs the DBC decoder over `log`; every line must decode.
pub fn decode(log: &str) -> (Vec<Decoded>, Ranges) {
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
pub fn check_ranges(frames: &[Decoded], ranges: &Ranges) {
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
pub fn setpoint_dim(message: &str, signal: &str) -> Option<usize> {
    if !message.starts_with("Setpoint") {
        return None;
    }
    let (group, index) = signal.rsplit_once('_')?;
    let base = GROUPS.iter().find(|(g, _)| *g == group)?.1;
    Some(base + index.parse::<usize>().ok()?)
}

/// Half a fixed-point step of dim `d`, plus float slack.
pub fn quantum(d: usize) -> f64 {
    let scale = if (27..29).contains(&d) {
        2f64.powi(-15)
    } else {
        2f64.powi(-13)
    };
    scale / 2.0 + 1e-6
}

/// The setpoint ticks on the bus, in order: every complete set of one `Seq`, with its
/// `Seq` unwrapped into a running tick number (a tick candump dropped leaves a hole).
pub fn setpoint_ticks(frames: &[Decoded]) -> BTreeMap<u64, [f64; ACTION_DIMS]> {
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

pub fn complete_ticks(frames: &[Decoded]) -> Vec<(u8, [f64; ACTION_DIMS])> {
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

pub fn matches(tick: &[f64; ACTION_DIMS], issued: &[f32; ACTION_DIMS]) -> bool {
    (0..ACTION_DIMS).all(|d| (tick[d] - f64::from(issued[d])).abs() <= quantum(d))
}

/// Every reported issued frame is on the bus: one setpoint tick per frame (frame-rate
/// output), aligned by the ticks' `Seq`; at least 90 % of them logged, every logged one equal.
pub fn check_reports_against_bus(
    summary: &EpisodeSummary,
    ticks: &BTreeMap<u64, [f64; ACTION_DIMS]>,
) {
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
