//! The fault campaign on `vcan0`: `hil-motors` and `hil-controller` as processes, the host
//! in this test (or `hil-host` as a process), and the faults:
//!
//! | test | fault |
//! |---|---|
//! | `bus_faults_*` | in turn: error frames (raw socket); another node sending frames on our setpoint ids (raw socket); bus-off (a bus-off error frame with `cansend`, the interface down for 300 ms with `ip link`); a node babbling as fast as the bus takes (`cangen -g 0`) |
//! | `the_host_killed_*` | `hil-host` killed (SIGKILL) mid-episode |
//! | `the_controller_killed_*` | `hil-controller` killed mid-episode, then started again |
//! | `link_loss_*` | the host↔controller TCP link goes silent (a proxy drops everything) |
//! | `an_authenticated_run_*` | not a fault: the three binaries with `--key` from a key file |
//!
//! Each fault is checked for what the controller and the motors did (a safe stop inside the limits
//! and the fault reported to the host, or no interruption at all), that what reached the
//! episode log is only the controller's own, consistent reports, and measures how long
//! detection and recovery took: it prints one `FAULT <name>: ...` line with the figures
//! (`hil-sim/README.md` has the table of a run in the QEMU micro-VM). The bus faults share
//! one set of processes: a process start costs seconds under emulation.
//!
//! `vcan` is a software loopback: it has no arbitration, no bit timing, no error counters
//! and no bus-off state. A babbler therefore does not starve other senders of the bus, it
//! only loads every receiver; bus-off is approximated by what a SocketCAN driver shows
//! when its controller goes bus-off (a `CAN_ERR_BUSOFF` error frame, then reads and writes
//! refused with `ENETDOWN` until it restarts), here by `cansend` of that error frame and
//! `ip link set vcan0 down` / `up`. The bus-fault test needs root for `ip link` (the VM
//! runs as root).
//!
//! Timing margins are for the micro-VM (software-emulated CPU, no KVM), where a process
//! start takes seconds and the loops stall for tens of milliseconds: faults are injected
//! one and a half seconds into an episode, waits are bounded at 20 to 60 s, and the only
//! timing assertions are upper bounds of several seconds (the figures printed are what the
//! run measured).
//!
//! Ignored in a plain `cargo test` (it needs `vcan0`); `cargo xtask test` runs it with
//! `--ignored`, directly where the host kernel has vcan, else inside the QEMU micro-VM.

// In a test a failed unwrap is a failed test, with its location.
#![allow(clippy::unwrap_used, clippy::expect_used)]

#[path = "support/vcan.rs"]
mod vcan;

use hil_sim::base_policy::LatencyModel;
use hil_sim::bus::SocketCanBus;
use hil_sim::host_core::session::{
    self as host, EpisodeSpec, EpisodeSummary, HostSession, LISTENING_LINE, SessionRunner,
    issued_frames, write_new_key,
};
use hil_sim::host_core::{DecisionInput, EpisodeInfo, Operator, ZeroActor};
use hil_sim::layout::ACTION_DIMS;
use hil_sim::layout::Action;
use hil_sim::protocol::can::{CanLayout, CanMode, NodeStatus, feedback_id};
use hil_sim::protocol::{FaultKind, Intervention, Key, LoopConfig, Outcome, S1Chunk};
use hil_sim::realtime::controller::READY_LINE as CONTROLLER_READY;
use hil_sim::realtime::world::{PlantPolicy, PlantWatcher, SimWorld};
use hil_sim::sim_loop::s1_limits;
use socketcan::{CanAnyFrame, CanErrorFrame, CanFilter, Socket, SocketOptions};
use std::io::{Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, mpsc};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use vcan::*;

/// How far into an episode a fault is injected.
const INJECT_AFTER: Duration = Duration::from_millis(1500);

/// How long the hosts of [`serve_one`] wait on a silent controller.
const HOST_SILENCE: Duration = Duration::from_secs(5);

/// Upper bound on detection (fault to the host knowing) in every test: generous for the VM.
const DETECT_WITHIN: Duration = Duration::from_secs(5);

/// The plant watcher, never deciding (every episode runs to its frame limit, wherever the
/// robot starts), and the time it first saw a confirmed frame of the episode: the moment
/// the host knows an episode really runs.
struct Timed {
    inner: PlantWatcher,
    first_watch: Option<Instant>,
}

impl Timed {
    fn new(inner: PlantWatcher) -> Self {
        Self {
            inner,
            first_watch: None,
        }
    }
}

impl Operator for Timed {
    fn begin(&mut self, episode: &EpisodeInfo) {
        self.first_watch = None;
        self.inner.begin(episode);
    }
    fn intervene(&mut self, input: &DecisionInput<'_>, chunk: &mut S1Chunk) -> Intervention {
        self.inner.intervene(input, chunk)
    }
    fn watch(&mut self, first: u32, issued: &[Action]) -> Option<Outcome> {
        self.first_watch.get_or_insert_with(Instant::now);
        // The plant follows the frames (the base policy reads its scene); its verdict is
        // not wanted: a toss from wherever a fault left the robot fails at once.
        let _ = self.inner.watch(first, issued);
        None
    }
}

/// The simulated base policy answering in 20 to 40 ms, and the watcher of its world. The
/// faults here are not about late inferences: under emulation, with other work on the
/// machine, the 60 to 120 ms of `on_time` plus the link's trips have been seen to run the
/// tail out (a `TailExhausted` safe stop) before any fault was injected.
fn quick() -> (PlantPolicy, PlantWatcher) {
    let world = SimWorld::new(TOSS.kind);
    let policy = PlantPolicy::new(world.clone()).with_latency(LatencyModel {
        mean_ms: 30.0,
        sd_ms: 5.0,
        min_ms: 20.0,
        max_on_time_ms: 40.0,
        overrun_probability: 0.0,
        ..LatencyModel::S1
    });
    (policy, PlantWatcher::new(world))
}

/// Toss #0 episode `episode`, at most `max_frames`, started where the robot is.
fn episode(episode: u32, max_frames: u32) -> EpisodeSpec {
    let mut spec = toss(max_frames);
    spec.info.episode = episode;
    spec.start_pose = None;
    spec
}

/// `hil-motors` with FD feedback at 300 Hz: half the S1 rate, and 5 frames a tick instead
/// of 11 classic ones. Under emulation the full 6600 classic feedback frames a second load
/// the CPU enough to make chunks late before any fault is injected.
fn motors() -> Reaped {
    start_motors_with(true, &["--servo-rate-hz", "300"])
}

/// `hil-controller` on the frame-rate executor with CAN FD setpoints, for the host at
/// `host`, once it is ready (the host must be accepting meanwhile: `ready` is waited for
/// by the caller).
fn spawn_controller(host: &str, extra: &[&str]) -> (Reaped, mpsc::Receiver<String>) {
    let mut command = Command::new(env!("CARGO_BIN_EXE_hil-controller"));
    command
        .args(["--host", host, "--iface", &iface(), "--duration-s", "90"])
        .args(["--output", "frame"])
        .args(extra);
    spawn_lines(command)
}

fn wait_ready(rx: &mpsc::Receiver<String>) {
    let line = rx
        .recv_timeout(Duration::from_secs(40))
        .expect("hil-controller ready");
    assert!(line.starts_with(CONTROLLER_READY), "{line}");
}

/// Waits (bounded) for a child to exit; its status and when.
fn wait_exit(child: &mut Reaped, within: Duration) -> (std::process::ExitStatus, Instant) {
    try_wait_exit(child, within).expect("the process did not exit in time")
}

/// Waits (bounded) for a child to exit; `None` if it did not.
fn try_wait_exit(
    child: &mut Reaped,
    within: Duration,
) -> Option<(std::process::ExitStatus, Instant)> {
    let deadline = Instant::now() + within;
    loop {
        if let Some(s) = child.0.try_wait().unwrap() {
            return Some((s, Instant::now()));
        }
        if Instant::now() >= deadline {
            return None;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// A controller process and the host session in this test.
struct Rig {
    controller: Reaped,
    lines: mpsc::Receiver<String>,
    session: HostSession,
    operator: Timed,
    policy: PlantPolicy,
}

impl Rig {
    fn start() -> Self {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = listener.local_addr().unwrap().to_string();
        let (controller, lines) = spawn_controller(&addr, &[]);
        // The handshake gets 15 s, more than the 10 s a server allows: under emulation, with
        // the motors and a listener busy, the controller's `Auth` has been seen to take long.
        listener.set_nonblocking(true).unwrap();
        let deadline = Instant::now() + Duration::from_secs(40);
        let (stream, peer) = loop {
            match listener.accept() {
                Ok(s) => break s,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    assert!(Instant::now() < deadline, "no controller connected");
                    std::thread::sleep(Duration::from_millis(10));
                }
                Err(e) => panic!("{e}"),
            }
        };
        stream.set_nonblocking(false).unwrap();
        let mut session = host::handshake(
            stream,
            peer,
            &LoopConfig::S1,
            &Key::PUBLIC,
            Duration::from_secs(15),
        )
        .expect("controller handshake");
        wait_ready(&lines);
        session.silence_timeout = Duration::from_secs(15);
        let (mut policy, watcher) = quick();
        let mut operator = Timed::new(watcher);
        // A warm-up episode (see `serve_one`): its outcome does not matter.
        session
            .run_episode(&episode(99, 15), &mut policy, &mut ZeroActor, &mut operator)
            .expect("warm-up episode");
        Self {
            controller,
            lines,
            session,
            operator,
            policy,
        }
    }

    /// Runs `spec`; the summary and when the run started.
    fn run(&mut self, spec: &EpisodeSpec) -> (EpisodeSummary, Instant) {
        let started = Instant::now();
        let s = self
            .session
            .run_episode(spec, &mut self.policy, &mut ZeroActor, &mut self.operator)
            .expect("episode");
        eprintln!(
            "episode {}: {:?} after {} frames, {} reports ({} late, {} fallback), faults {:?}, \
             end {:?}, {:?}",
            s.episode,
            s.outcome,
            s.frames,
            s.reports.len(),
            s.late,
            s.fallback,
            s.faults,
            s.controller_end,
            s.wall
        );
        (s, started)
    }

    /// Leaves; the controller brakes to a hold and exits. Its printed report.
    fn finish(self) -> String {
        let Self {
            mut controller,
            lines,
            session,
            ..
        } = self;
        drop(session);
        let (status, _) = wait_exit(&mut controller, Duration::from_secs(30));
        let report: Vec<String> = lines.iter().collect();
        let report = report.join("\n");
        eprintln!("{report}");
        assert!(status.success(), "hil-controller: {status}");
        report
    }
}

/// What the host must hold whatever the fault: requests and reports in sequence, every
/// committed region equal to the report before it, nothing refused, every issued frame
/// inside the limits.
fn check_log(s: &EpisodeSummary) {
    let seqs: Vec<u32> = s.requests.iter().map(|r| r.seq).collect();
    assert!(
        seqs.iter().enumerate().all(|(i, &q)| q == i as u32),
        "requests in sequence from 0: {seqs:?}"
    );
    let reports: Vec<u32> = s.reports.iter().map(|r| r.seq).collect();
    assert!(
        reports.windows(2).all(|w| w[1] == w[0] + 1),
        "a report every window: {reports:?}"
    );
    assert_eq!(s.committed_mismatches, 0);
    assert_eq!((s.rejected_requests, s.rejected_reports), (0, 0));
    assert_eq!(s.decisions.len(), s.requests.len());
    let log = s.log(EpisodeInfo {
        episode: s.episode,
        configuration: 0,
        seed: 5,
        phase: hil_sim::host_core::EpisodePhase::Online,
        reset: hil_sim::host_core::Reset::Nominal,
    });
    assert_eq!(log.reports.len(), s.reports.len());
    let limits = s1_limits();
    for (frame, a) in issued_frames(s) {
        for (d, &x) in a.iter().enumerate() {
            let (lo, hi) = (limits.position_min.0[d], limits.position_max.0[d]);
            assert!(
                x >= lo - 1e-4 && x <= hi + 1e-4,
                "frame {frame} dim {d} = {x} outside [{lo}, {hi}]"
            );
        }
    }
}

/// The episode ended by the controller for a bus fault, reported to the host.
fn check_bus_fault_stop(s: &EpisodeSummary) {
    assert_eq!(s.outcome, Outcome::Aborted, "{s:?}");
    assert!(
        s.faults.iter().any(|f| f.kind == FaultKind::BusFault),
        "{:?}",
        s.faults
    );
    assert_eq!(s.controller_end.map(|e| e.outcome), Some(Outcome::Aborted));
}

/// Whether the episode ended (a safe stop on late chunks) before the fault at `injected`:
/// under emulation, with other work on the machine, the loop can fall that far behind.
/// Then the attempt cannot test the fault and is made again, at most three times in all.
fn ended_before(s: &EpisodeSummary, started: Instant, injected: Instant, attempt: u32) -> bool {
    let early = started + s.wall < injected && s.safe_stopped();
    if early {
        assert!(
            attempt < 3,
            "the episode ended before the fault in {attempt} attempts"
        );
        eprintln!("attempt {attempt}: the episode ended before the fault; again");
    }
    early
}

/// An episode that ran without an abort.
fn check_clean(s: &EpisodeSummary) {
    assert_ne!(
        s.outcome,
        Outcome::Aborted,
        "{:?} {:?}",
        s.faults,
        s.controller_end
    );
    assert!(s.faults.is_empty(), "{:?}", s.faults);
    assert!(!s.reports.is_empty());
}

fn ms(d: Duration) -> u128 {
    d.as_millis()
}

/// The candump log of the setpoint ids decodes and every value is inside the limits.
fn check_bus_log(candump: Candump) -> usize {
    let log = candump.stop();
    let (decoded, ranges) = decode(&log);
    check_ranges(&decoded, &ranges);
    decoded
        .iter()
        .filter(|f| f.name.starts_with("Setpoint"))
        .count()
}

/// What a listening socket of the test saw on the bus.
#[derive(Debug, Default, Clone)]
struct Seen {
    health: hil_sim::bus::BusHealth,
    /// Frames with id 0 (the babbler's).
    babble: u64,
    /// Feedback frames whose status said SETPOINT_LOST.
    setpoint_lost: u64,
    /// When they came (at most one entry per 20 ms).
    setpoint_lost_at: Vec<Instant>,
    feedback: u64,
}

impl Seen {
    /// The first SETPOINT_LOST feedback at or after `t`.
    fn setpoint_lost_after(&self, t: Instant) -> Option<Instant> {
        self.setpoint_lost_at.iter().copied().find(|&at| at >= t)
    }
}

/// A socket of the test on the bus, read by a thread until stopped; what it saw so far
/// can be read at any time.
struct Observer {
    stop: Arc<AtomicBool>,
    seen: Arc<Mutex<Seen>>,
    thread: JoinHandle<()>,
}

impl Observer {
    fn start() -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let flag = Arc::clone(&stop);
        let seen = Arc::new(Mutex::new(Seen::default()));
        let shared = Arc::clone(&seen);
        let bus = SocketCanBus::open(&iface()).expect("open vcan");
        // The kernel passes only the babbler's id and node 1's FD feedback frame (error
        // frames pass whatever the filters): decoding every feedback frame would load the
        // emulated CPU for nothing.
        bus.socket()
            .set_filters(&[
                CanFilter::new(0, 0x7FF),
                CanFilter::new(feedback_id(1, 0, CanMode::Fd), 0x7FF),
            ])
            .expect("filters");
        let mut bus = bus;
        let thread = std::thread::spawn(move || {
            let layout = CanLayout::S1;
            while !flag.load(Ordering::Relaxed) {
                let got = bus.recv_timeout(Duration::from_millis(20));
                let mut seen = shared.lock().unwrap();
                match got {
                    Ok(Some(frame)) if frame.id == 0 => seen.babble += 1,
                    Ok(Some(frame)) => {
                        if let Ok(fb) = layout.decode_feedback(&frame) {
                            seen.feedback += 1;
                            if fb.status.contains(NodeStatus::SETPOINT_LOST) {
                                seen.setpoint_lost += 1;
                                let now = Instant::now();
                                if seen
                                    .setpoint_lost_at
                                    .last()
                                    .is_none_or(|&t| now - t > Duration::from_millis(20))
                                {
                                    seen.setpoint_lost_at.push(now);
                                }
                            }
                        }
                    }
                    Ok(None) | Err(hil_sim::bus::BusError::BusOff) => {}
                    Err(e) => panic!("observer: {e}"),
                }
                seen.health = bus.health();
            }
        });
        Self { stop, seen, thread }
    }

    /// What it saw so far.
    fn seen(&self) -> Seen {
        self.seen.lock().unwrap().clone()
    }

    fn stop(self) -> Seen {
        self.stop.store(true, Ordering::Relaxed);
        self.thread.join().unwrap();
        self.seen.lock().unwrap().clone()
    }
}

fn run_cmd(program: &str, args: &[&str]) {
    let out = Command::new(program)
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("{program}: {e}"));
    assert!(
        out.status.success(),
        "{program} {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Runs `inject` on a thread once `INJECT_AFTER` has passed; its result on join.
fn after<T: Send + 'static>(inject: impl FnOnce() -> T + Send + 'static) -> JoinHandle<T> {
    std::thread::spawn(move || {
        std::thread::sleep(INJECT_AFTER);
        inject()
    })
}

/// The bus faults one after the other on one set of processes (each process start costs
/// seconds under emulation): error frames, a foreign node on the setpoint ids, bus-off, a
/// babbling node; after each fault that stops an episode, a short episode must run clean.
#[test]
#[ignore = "needs vcan0 and root (`ip link`): run by `cargo xtask test` (QEMU micro-VM where the kernel has no CAN)"]
fn bus_faults_stop_episodes_safely_and_never_reach_the_log() {
    let mut motors = motors();
    let candump = start_fd_setpoint_candump();
    let observer = Observer::start();
    let mut rig = Rig::start();
    error_frames(&mut rig, &observer);
    foreign_setpoints(&mut rig);
    bus_off(&mut rig, &observer);
    babbling_node(&mut rig, &observer);
    let report = rig.finish();
    assert!(
        motors.0.try_wait().unwrap().is_none(),
        "hil-motors survived every fault"
    );
    drop(motors);
    observer.stop();
    assert!(
        report.contains("(1 foreign setpoints, 1 bus off"),
        "one stop for each: {report}"
    );
    let setpoints = check_bus_log(candump);
    println!("FAULT bus log: {setpoints} setpoint frames logged by candump, all in range");
}

/// Error frames of two classes, 20 of them over half a second, from a raw socket:
/// controller problem (RX error warning) and protocol violation. The episode runs on.
fn error_frames(rig: &mut Rig, observer: &Observer) {
    let before = observer.seen().health;
    let injector = after(|| {
        let bus = SocketCanBus::open(&iface()).unwrap();
        let warning = CanErrorFrame::new_error(0x004, &[0, 0x04, 0, 0, 0, 0, 0, 0]).unwrap();
        let protocol = CanErrorFrame::new_error(0x008, &[0, 0x04, 0, 0, 0, 0, 0, 0]).unwrap();
        for _ in 0..10 {
            for e in [warning, protocol] {
                bus.socket().write_frame(&CanAnyFrame::Error(e)).unwrap();
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    });
    let (s, _) = rig.run(&episode(1, 90));
    injector.join().unwrap();
    check_clean(&s);
    check_log(&s);
    let after = observer.seen().health;
    let errors = after.error_frames - before.error_frames;
    assert!(errors >= 20, "{after:?}");
    assert_eq!(after.bus_off_frames, before.bus_off_frames, "{after:?}");
    println!(
        "FAULT error-frames: {errors} error frames on the bus, the episode ran to its end \
         ({:?} at its {}-frame limit); no interruption",
        s.outcome, s.frames
    );
}

/// A foreign node: three ticks of setpoints at the middle of every range on the FD
/// setpoint ids, from its own raw socket. The controller stops the episode; nothing of the
/// foreign frames is in the log; the next episode runs.
fn foreign_setpoints(rig: &mut Rig) {
    let limits = s1_limits();
    let mut foreign = [0f32; ACTION_DIMS];
    for (d, v) in foreign.iter_mut().enumerate() {
        *v = 0.5 * (limits.position_min.0[d] + limits.position_max.0[d]);
    }
    let mut attempt = 0;
    let (s1, started, injected) = loop {
        attempt += 1;
        let injector = after(move || {
            let mut bus = SocketCanBus::open(&iface()).unwrap();
            let at = Instant::now();
            for seq in 0..3u8 {
                CanLayout::S1
                    .pack_setpoints_with(0x80 + seq, &foreign, CanMode::Fd, |f| {
                        hil_sim::bus::CanBus::send(&mut bus, 0, &f).unwrap();
                    })
                    .unwrap();
                std::thread::sleep(Duration::from_millis(2));
            }
            at
        });
        let (s1, started) = rig.run(&episode(2 + 10 * attempt, 300));
        let injected = injector.join().unwrap();
        if !ended_before(&s1, started, injected, attempt) {
            break (s1, started, injected);
        }
    };
    check_bus_fault_stop(&s1);
    check_log(&s1);
    assert!(
        issued_frames(&s1)
            .iter()
            .all(|(_, a)| a.iter().zip(&foreign).any(|(x, y)| (x - y).abs() > 1e-3)),
        "a foreign setpoint in the log"
    );
    let detected = (started + s1.wall).saturating_duration_since(injected);
    assert!(detected < DETECT_WITHIN, "{detected:?}");
    let (s2, _) = rig.run(&episode(3, 30));
    check_clean(&s2);
    check_log(&s2);
    let recovered = rig.operator.first_watch.unwrap() - injected;
    println!(
        "FAULT foreign-setpoints: stopped (BusFault) and known to the host {} ms after the \
         injection; next episode running {} ms after it",
        ms(detected),
        ms(recovered)
    );
}

/// Bus-off as a SocketCAN driver shows it: a `CAN_ERR_BUSOFF` error frame (`cansend`),
/// then the interface down for 300 ms. The controller stops the episode, the motors hold
/// and say so, the next episode runs once the bus is back.
fn bus_off(rig: &mut Rig, observer: &Observer) {
    let down_for = Duration::from_millis(300);
    let before = observer.seen().health;
    let mut attempt = 0;
    let (s1, started, injected, up) = loop {
        attempt += 1;
        let injector = after(move || {
            run_cmd("cansend", &[&iface(), "20000040#0000000000000000"]);
            // The frame is on the bus once `cansend` has exited (its start under emulation
            // takes most of a second, not part of the detection).
            let at = Instant::now();
            run_cmd("ip", &["link", "set", &iface(), "down"]);
            std::thread::sleep(down_for);
            run_cmd("ip", &["link", "set", &iface(), "up"]);
            (at, Instant::now())
        });
        let (s1, started) = rig.run(&episode(4 + 10 * attempt, 300));
        let (injected, up) = injector.join().unwrap();
        if !ended_before(&s1, started, injected, attempt) {
            break (s1, started, injected, up);
        }
    };
    check_bus_fault_stop(&s1);
    check_log(&s1);
    let detected = (started + s1.wall).saturating_duration_since(injected);
    assert!(detected < DETECT_WITHIN, "{detected:?}");
    let (s2, _) = rig.run(&episode(5, 30));
    check_clean(&s2);
    check_log(&s2);
    let recovered = rig
        .operator
        .first_watch
        .unwrap()
        .saturating_duration_since(up);
    let seen = observer.seen();
    assert!(
        seen.health.bus_off_frames > before.bus_off_frames,
        "{seen:?}"
    );
    assert!(seen.health.net_down > before.net_down, "{seen:?}");
    // The motor nodes hold after 100 ms without setpoints; with the interface down their
    // feedback saying so cannot leave, and once it is up the controller's hold setpoints
    // come at once: the hold is not visible on the bus here (the controller-kill test
    // sees it).
    println!(
        "FAULT bus-off: stopped (BusFault) and known to the host {} ms after `cansend` of the \
         bus-off frame had exited; bus down {} ms; next episode running {} ms after the bus \
         came back",
        ms(detected),
        ms(down_for),
        ms(recovered)
    );
}

/// A babbling node: `cangen -g 0` at id 0 (the highest priority) for 3 s during an
/// episode. Either the episode rides it out or it stops and says why; every setpoint stays
/// in the limits; the next episode runs.
fn babbling_node(rig: &mut Rig, observer: &Observer) {
    let babble = Duration::from_secs(3);
    let before = observer.seen().babble;
    let injector = after(move || {
        let mut cangen = Command::new("cangen")
            .args([
                &iface(),
                "-g",
                "0",
                "-I",
                "000",
                "-L",
                "8",
                "-D",
                "i",
                "-p",
                "10",
            ])
            .spawn()
            .expect("cangen");
        let from = Instant::now();
        std::thread::sleep(babble);
        let _ = cangen.kill();
        let _ = cangen.wait();
        (from, Instant::now())
    });
    let (s1, _) = rig.run(&episode(6, 240));
    let (from, until) = injector.join().unwrap();
    check_log(&s1);
    if s1.outcome == Outcome::Aborted {
        assert!(!s1.faults.is_empty(), "aborted without a fault");
    }
    let (s2, _) = rig.run(&episode(7, 30));
    check_clean(&s2);
    check_log(&s2);
    let recovered = (s1.outcome == Outcome::Aborted).then(|| {
        rig.operator
            .first_watch
            .unwrap()
            .saturating_duration_since(until)
    });
    let frames = observer.seen().babble - before;
    let rate = frames as f64 / (until - from).as_secs_f64();
    assert!(frames > 1000, "the babbler barely sent: {frames}");
    println!(
        "FAULT babbling-node: {frames} frames of id 0 in {:.1} s ({rate:.0} frames/s seen by a \
         listener); episode {:?} after {} frames, {} late, {} fallback, faults {:?}; recovery \
         {}",
        (until - from).as_secs_f64(),
        s1.outcome,
        s1.frames,
        s1.late,
        s1.fallback,
        s1.faults.iter().map(|f| f.kind).collect::<Vec<_>>(),
        match recovered {
            Some(d) => format!(
                "next episode running {} ms after the babbler stopped",
                ms(d)
            ),
            None => "none needed".to_owned(),
        }
    );
}

/// The last two complete setpoint ticks on the bus are equal: the robot holds still.
fn check_holds(log: &str) {
    let (decoded, ranges) = decode(log);
    check_ranges(&decoded, &ranges);
    let ticks = setpoint_ticks(&decoded);
    let last: Vec<_> = ticks.values().rev().take(2).collect();
    assert_eq!(last.len(), 2, "setpoint ticks logged");
    assert_eq!(last[0], last[1], "the last setpoints hold still");
}

/// `hil-host` on a free loopback port; the address it prints.
fn start_host(extra: &[&str]) -> (Reaped, mpsc::Receiver<String>, String) {
    let mut command = Command::new(env!("CARGO_BIN_EXE_hil-host"));
    command
        .args(["--listen", "127.0.0.1:0", "--task", "toss", "--config", "0"])
        .args(["--overrun-probability", "0"])
        .args(["--accept-timeout-s", "40"])
        .args(extra);
    let (child, rx) = spawn_lines(command);
    let line = rx
        .recv_timeout(Duration::from_secs(40))
        .expect("hil-host listening");
    let addr = line
        .strip_prefix(LISTENING_LINE)
        .unwrap_or_else(|| panic!("{line}"))
        .trim()
        .to_owned();
    (child, rx, addr)
}

#[test]
#[ignore = "needs vcan0: run by `cargo xtask test` (QEMU micro-VM where the kernel has no CAN)"]
fn the_host_killed_mid_episode_leaves_the_controller_in_a_safe_stop() {
    let motors = motors();
    let candump = start_fd_setpoint_candump();
    let (mut host, _host_lines, addr) =
        start_host(&["--episodes", "1", "--max-frames", "900", "--no-reset"]);
    let (mut controller, lines) = spawn_controller(&addr, &[]);
    wait_ready(&lines);
    std::thread::sleep(INJECT_AFTER);
    host.0.kill().unwrap();
    let killed = Instant::now();
    let _ = host.0.wait();
    let exit = try_wait_exit(&mut controller, Duration::from_secs(30));
    if exit.is_none() {
        let _ = controller.0.kill();
    }
    let report: Vec<String> = lines.iter().collect();
    let report = report.join("\n");
    eprintln!("{report}");
    let (status, exited) = exit.expect("hil-controller did not exit after its host died");
    assert!(status.success(), "hil-controller: {status}");
    assert!(report.contains("host lost"), "{report}");
    // On its tail, a safe stop; holding for a first chunk, the controller's own end; or,
    // where the emulated machine stalled the loop past the feedback silence, a bus-fault
    // stop first. Each brakes to a hold inside the limits.
    let tail = report.contains(" 1 safe stops");
    let held = report.contains("1 episodes stopped without a host");
    let bus = report.contains("bus faults: 1 episodes stopped");
    assert!(tail || held || bus, "{report}");
    let safe = exited - killed;
    assert!(safe < Duration::from_secs(20), "{safe:?}");
    drop(motors);
    let log = candump.stop();
    check_holds(&log);
    println!(
        "FAULT host-killed: controller {}, holding still and exited {} ms after the kill; the \
         host's episode was never logged",
        if tail {
            "ran its tail out, then a safe stop (TailExhausted)"
        } else if held {
            "was holding for a chunk and ended the episode itself"
        } else {
            "had stopped the episode for a bus fault (the VM stalled its feedback)"
        },
        ms(safe)
    );
}

/// A host in a thread of this test: a warm-up episode of 30 frames (under emulation the
/// first second of a fresh controller is the slowest, and a late chunk there can run the
/// tail out before any fault), then `spec` over as many sessions as it takes
/// ([`SessionRunner`]). `started` gets the time `spec` first starts; the thread returns its
/// summary, the peers, and when the operator first saw frames of its last attempt.
fn serve_one(
    addr: SocketAddr,
    spec: EpisodeSpec,
    started: mpsc::Sender<Instant>,
) -> JoinHandle<(EpisodeSummary, host::HostReport, Option<Instant>)> {
    std::thread::spawn(move || {
        let mut runner = SessionRunner::bind(
            &addr.to_string(),
            LoopConfig::S1,
            Key::PUBLIC,
            Duration::from_secs(60),
        )
        .unwrap();
        // Room for the emulated VM (see `Rig::start`); a controller silent for 5 s is lost
        // (less has cut off a restarted controller still starting up under emulation).
        runner.server_mut().handshake_timeout = Duration::from_secs(15);
        runner.server_mut().silence_timeout = HOST_SILENCE;
        let (mut policy, watcher) = quick();
        let mut operator = Timed::new(watcher);
        let stop = AtomicBool::new(false);
        let warm = episode(spec.info.episode.wrapping_add(100), 30);
        let _ = runner
            .run_episode(&warm, &mut policy, &mut ZeroActor, &mut operator, &stop)
            .unwrap();
        let _ = started.send(Instant::now());
        let s = runner
            .run_episode(&spec, &mut policy, &mut ZeroActor, &mut operator, &stop)
            .unwrap()
            .unwrap();
        let report = runner.report(vec![s.clone()]);
        (s, report, operator.first_watch)
    })
}

/// Whether the host of [`serve_one`] is done before the fault was injected: its episode
/// ended on its own, a safe stop on late chunks (under emulation, with other work on the
/// machine, the loop can fall that far behind). Then the attempt cannot test the fault
/// and is made again, at most three times in all.
fn early_end<T>(host: &JoinHandle<T>, attempt: u32) -> bool {
    if !host.is_finished() {
        return false;
    }
    assert!(
        attempt < 3,
        "the episode ended before the fault in {attempt} attempts"
    );
    eprintln!("attempt {attempt}: the episode ended before the fault; again");
    true
}

/// Waits for the fault episode of [`serve_one`] to start, then `INJECT_AFTER`.
fn inject_point(started: &mpsc::Receiver<Instant>) {
    let at = started
        .recv_timeout(Duration::from_secs(60))
        .expect("the fault episode started");
    std::thread::sleep(INJECT_AFTER.saturating_sub(at.elapsed()));
}

fn free_port() -> SocketAddr {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
}

#[test]
#[ignore = "needs vcan0: run by `cargo xtask test` (QEMU micro-VM where the kernel has no CAN)"]
fn the_controller_killed_and_restarted_reruns_the_episode_from_its_start() {
    let motors = motors();
    let candump = start_fd_setpoint_candump();
    let observer = Observer::start();
    let mut attempt = 0;
    let (addr, host, killed) = loop {
        attempt += 1;
        let addr = free_port();
        let (tx, started) = mpsc::channel();
        let host = serve_one(addr, episode(1, 90), tx);
        let (mut first, lines) = spawn_controller(&addr.to_string(), &[]);
        wait_ready(&lines);
        inject_point(&started);
        if early_end(&host, attempt) {
            let _ = wait_exit(&mut first, Duration::from_secs(30));
            continue;
        }
        first.0.kill().unwrap();
        let killed = Instant::now();
        let _ = first.0.wait();
        break (addr, host, killed);
    };
    // A supervisor starts it again at once.
    let (mut second, lines) = spawn_controller(&addr.to_string(), &[]);
    wait_ready(&lines);
    let (s, report, first_watch) = host.join().unwrap();
    check_log(&s);
    assert!(s.reports.len() >= 2, "{s:?}");
    if s.outcome == Outcome::Aborted {
        assert!(!s.faults.is_empty(), "aborted without a fault");
    }
    assert_eq!(
        (report.peers.sessions, report.peers.lost),
        (2, 1),
        "{:?}",
        report.peers
    );
    let recovered = first_watch.unwrap() - killed;
    let (status, _) = wait_exit(&mut second, Duration::from_secs(30));
    assert!(status.success(), "{status}");
    drop(motors);
    let seen = observer.stop();
    assert!(
        seen.setpoint_lost >= 1,
        "the motors held and said so: {seen:?}"
    );
    let held_after = seen
        .setpoint_lost_after(killed)
        .expect("SETPOINT_LOST after the kill")
        .saturating_duration_since(killed);
    let setpoints = check_bus_log(candump);
    println!(
        "FAULT controller-killed: motors held (SETPOINT_LOST {} ms after the kill); the host \
         lost the session and ran the episode again from frame 0 on the restarted controller, \
         running {} ms after the kill ({:?} after {} frames); {setpoints} setpoint frames \
         logged, all in range",
        ms(held_after),
        ms(recovered),
        s.outcome,
        s.frames
    );
}

/// A TCP proxy from a port of its own to `target`, one connection at a time, that drops
/// every byte both ways while `blackhole` is set, and closes the other side when one side
/// closes.
fn proxy(target: SocketAddr, blackhole: Arc<AtomicBool>) -> SocketAddr {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    std::thread::spawn(move || {
        for client in listener.incoming() {
            let Ok(client) = client else { break };
            let Ok(server) = TcpStream::connect(target) else {
                continue;
            };
            let pipes = [
                (client.try_clone().unwrap(), server.try_clone().unwrap()),
                (server, client),
            ];
            for (mut from, mut to) in pipes {
                let blackhole = Arc::clone(&blackhole);
                std::thread::spawn(move || {
                    let mut buf = [0u8; 4096];
                    loop {
                        match from.read(&mut buf) {
                            Ok(0) | Err(_) => break,
                            Ok(n) => {
                                if !blackhole.load(Ordering::Relaxed)
                                    && to.write_all(&buf[..n]).is_err()
                                {
                                    break;
                                }
                            }
                        }
                    }
                    let _ = to.shutdown(Shutdown::Both);
                    let _ = from.shutdown(Shutdown::Both);
                });
            }
        }
    });
    addr
}

#[test]
#[ignore = "needs vcan0: run by `cargo xtask test` (QEMU micro-VM where the kernel has no CAN)"]
fn link_loss_safe_stops_the_controller_and_the_host_reruns_the_episode() {
    let motors = motors();
    let candump = start_fd_setpoint_candump();
    let mut attempt = 0;
    let (host, blackhole, addr, mut first, lines, lost) = loop {
        attempt += 1;
        let host_addr = free_port();
        let (tx, started) = mpsc::channel();
        let host = serve_one(host_addr, episode(1, 90), tx);
        let blackhole = Arc::new(AtomicBool::new(false));
        let addr = proxy(host_addr, Arc::clone(&blackhole)).to_string();
        let (mut first, lines) = spawn_controller(&addr, &[]);
        wait_ready(&lines);
        inject_point(&started);
        if early_end(&host, attempt) {
            let _ = wait_exit(&mut first, Duration::from_secs(30));
            continue;
        }
        blackhole.store(true, Ordering::Relaxed);
        let lost = Instant::now();
        break (host, blackhole, addr, first, lines, lost);
    };
    // The controller runs its tail out and stops safely; once the host gives up on the
    // silent session (`HOST_SILENCE`) and closes it, the controller sees the host gone and
    // exits.
    let (status, exited) = wait_exit(&mut first, Duration::from_secs(40));
    let report: Vec<String> = lines.iter().collect();
    let report = report.join("\n");
    eprintln!("{report}");
    assert!(status.success(), "{status}");
    assert!(report.contains("host lost"), "{report}");
    // On its tail, a safe stop; holding for a first chunk, the controller's own end.
    assert!(
        report.contains(" 1 safe stops") || report.contains("1 episodes stopped without a host"),
        "{report}"
    );
    blackhole.store(false, Ordering::Relaxed);
    // A supervisor starts the controller again.
    let (mut second, lines) = spawn_controller(&addr, &[]);
    wait_ready(&lines);
    let (s, peers, first_watch) = host.join().unwrap();
    check_log(&s);
    if s.outcome == Outcome::Aborted {
        assert!(!s.faults.is_empty(), "aborted without a fault");
    }
    assert_eq!(
        (peers.peers.sessions, peers.peers.lost),
        (2, 1),
        "{:?}",
        peers.peers
    );
    let recovered = first_watch.unwrap() - lost;
    let (status, _) = wait_exit(&mut second, Duration::from_secs(30));
    assert!(status.success(), "{status}");
    drop(motors);
    let setpoints = check_bus_log(candump);
    println!(
        "FAULT link-loss: controller safe-stopped on its tail (TailExhausted) and exited {} \
         ms after the link went silent (the host's 5 s silence timeout closed it); the host \
         ran the episode again from frame 0 on the restarted controller, running {} ms after \
         the loss; {setpoints} setpoint frames logged, all in range",
        ms(exited - lost),
        ms(recovered)
    );
}

#[test]
#[ignore = "needs vcan0: run by `cargo xtask test` (QEMU micro-VM where the kernel has no CAN)"]
fn an_authenticated_run_of_the_three_binaries_with_a_key_file() {
    let dir = std::env::temp_dir().join(format!("vcan_faults_key_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let key = dir.join("link.key");
    let other = dir.join("other.key");
    // What `smoothrl keygen FILE` does.
    write_new_key(&key).unwrap();
    write_new_key(&other).unwrap();
    let key = key.to_str().unwrap().to_owned();
    let motors = motors();
    let (mut host, host_lines, addr) =
        start_host(&["--episodes", "2", "--max-frames", "45", "--key", &key]);
    // A controller with another key is refused and exits with the reason.
    let refused = Command::new(env!("CARGO_BIN_EXE_hil-controller"))
        .args(["--host", &addr, "--iface", &iface(), "--duration-s", "30"])
        .args(["--output", "frame", "--key"])
        .arg(&other)
        .output()
        .unwrap();
    let why = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success());
    assert!(why.contains("Unauthenticated"), "{why}");
    let started = Instant::now();
    let (mut controller, lines) = spawn_controller(&addr, &["--key", &key]);
    wait_ready(&lines);
    let (status, done) = wait_exit(&mut host, Duration::from_secs(60));
    let host_out: Vec<String> = host_lines.iter().collect();
    let host_out = host_out.join("\n");
    eprintln!("{host_out}");
    assert!(status.success(), "hil-host: {status}");
    let (status, _) = wait_exit(&mut controller, Duration::from_secs(30));
    let report: Vec<String> = lines.iter().collect();
    let report = report.join("\n");
    eprintln!("{report}");
    assert!(status.success(), "hil-controller: {status}");
    drop(motors);
    let _ = std::fs::remove_dir_all(&dir);
    assert!(
        host_out.contains("episode 1:") && host_out.contains("episode 2:"),
        "{host_out}"
    );
    assert!(
        host_out.contains("0 refused by authentication"),
        "{host_out}"
    );
    assert!(
        host_out.contains("1 sessions, 0 lost (0 for forged frames), 1 unauthenticated"),
        "{host_out}"
    );
    assert!(report.contains("0 refused by authentication"), "{report}");
    let episode_reports = host_out
        .lines()
        .filter(|l| l.starts_with("episode "))
        .filter_map(|l| l.split("; ").nth(1))
        .filter_map(|r| r.split_whitespace().next())
        .filter_map(|n| n.parse::<u32>().ok())
        .sum::<u32>();
    assert!(episode_reports >= 2, "{host_out}");
    println!(
        "AUTH run: 2 episodes over the authenticated link in {} ms, {episode_reports} reports; \
         a controller with another key refused (Unauthenticated)",
        ms(done - started)
    );
}

#[test]
fn the_episode_specs_and_the_proxy_work_without_vcan() {
    // The proxy forwards, drops while black-holed, and closes when the target closes.
    let target = TcpListener::bind("127.0.0.1:0").unwrap();
    let blackhole = Arc::new(AtomicBool::new(false));
    let addr = proxy(target.local_addr().unwrap(), Arc::clone(&blackhole));
    let mut client = TcpStream::connect(addr).unwrap();
    let (mut server, _) = target.accept().unwrap();
    client.write_all(b"ab").unwrap();
    let mut buf = [0u8; 2];
    server.read_exact(&mut buf).unwrap();
    assert_eq!(&buf, b"ab");
    blackhole.store(true, Ordering::Relaxed);
    client.write_all(b"cd").unwrap();
    server
        .set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    assert!(server.read(&mut buf).is_err(), "dropped while black-holed");
    drop(server);
    client
        .set_read_timeout(Some(Duration::from_secs(5)))
        .unwrap();
    assert_eq!(client.read(&mut buf).unwrap(), 0, "closed with the target");
    let spec = episode(7, 30);
    assert_eq!(
        (spec.info.episode, spec.max_frames, spec.start_pose),
        (7, 30, None)
    );
}
