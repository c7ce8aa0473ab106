//! The real-time host/controller session over loopback TCP, with the motor nodes on the
//! in-process bus (no vcan needed): handshake refusals, bad frames on the stream, and a
//! whole short episode in real time.

// In a test a failed unwrap is a failed test, with its location.
#![allow(clippy::unwrap_used)]

use hil_sim::base_policy::LatencyModel;
use hil_sim::host_core::session::link::Link;
use hil_sim::host_core::session::{self as host, EpisodeSpec, EpisodeSummary, HostError};
use hil_sim::host_core::{EpisodeInfo, EpisodePhase, Reset, ZeroActor};
use hil_sim::layout::BUDGET;
use hil_sim::protocol::can::CanMode;
use hil_sim::protocol::framing::S1_HOST_FRAME_MAX;
use hil_sim::protocol::{
    ControllerMessage, HandshakeError, Hello, HelloReply, HostMessage, Key, LoopConfig, Nonce,
    Outcome, PROTOCOL_VERSION, Role, S1ControllerMessage, S1HostMessage, SessionKeys, Telemetry,
};
use hil_sim::realtime::controller::{
    self, BusBackend, ControllerConfig, ControllerError, ControllerReport, OutputStage,
};
use hil_sim::realtime::world::{PlantPolicy, PlantWatcher, SimWorld};
use hil_sim::rng::{SimRng, Stream};
use hil_sim::sim_loop::{s1_limits, s1_motor_config};
use hil_sim::tasks::{Plant, Task, TaskConfig, TaskKind};
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::AtomicBool;
use std::thread::JoinHandle;
use std::time::Duration;

fn listener() -> TcpListener {
    TcpListener::bind("127.0.0.1:0").unwrap()
}

fn controller_config(listener: &TcpListener, output: OutputStage) -> ControllerConfig {
    let mode = match output {
        OutputStage::Frame(m) | OutputStage::Servo { mode: m, .. } => m,
    };
    ControllerConfig {
        bus: BusBackend::InProcess(s1_motor_config(mode)),
        output,
        ..ControllerConfig::s1(&listener.local_addr().unwrap().to_string(), "unused")
    }
}

fn spawn_controller(
    config: ControllerConfig,
) -> JoinHandle<Result<ControllerReport, ControllerError>> {
    std::thread::spawn(move || controller::run(&config, &AtomicBool::new(false)))
}

#[test]
fn a_different_loop_is_refused_on_both_sides() {
    let l = listener();
    let c = spawn_controller(controller_config(&l, OutputStage::Frame(CanMode::Classic)));
    let host_config = LoopConfig {
        frame_rate_hz: 50,
        ..LoopConfig::S1
    };
    let err = host::accept(&l, &host_config, &Key::PUBLIC, Duration::from_secs(10))
        .err()
        .unwrap();
    let expected = HandshakeError::ConfigMismatch { host: host_config };
    assert!(
        matches!(err, HostError::Handshake(e) if e == expected),
        "{err}"
    );
    let err = c.join().unwrap().unwrap_err();
    assert!(
        matches!(err, ControllerError::Handshake(e) if e == expected),
        "{err}"
    );
    assert!(err.to_string().contains("ConfigMismatch"), "{err}");
}

#[test]
fn another_version_is_refused_on_both_sides() {
    let l = listener();
    let mut config = controller_config(&l, OutputStage::Frame(CanMode::Classic));
    config.version = PROTOCOL_VERSION + 1;
    let c = spawn_controller(config);
    let err = host::accept(&l, &LoopConfig::S1, &Key::PUBLIC, Duration::from_secs(10))
        .err()
        .unwrap();
    let expected = HandshakeError::VersionMismatch {
        host: PROTOCOL_VERSION,
        controller: PROTOCOL_VERSION + 1,
    };
    assert!(
        matches!(err, HostError::Handshake(e) if e == expected),
        "{err}"
    );
    let err = c.join().unwrap().unwrap_err();
    assert!(
        matches!(err, ControllerError::Handshake(e) if e == expected),
        "{err}"
    );
}

/// A hand-made controller end: garbage between two good frames costs only the garbage.
#[test]
fn bad_frames_from_the_controller_are_counted_and_skipped() {
    let l = listener();
    let addr = l.local_addr().unwrap();
    let fake = std::thread::spawn(move || {
        let mut link: Link<S1HostMessage, S1_HOST_FRAME_MAX> =
            Link::new(TcpStream::connect(addr).unwrap()).unwrap();
        let hello: S1ControllerMessage = ControllerMessage::Hello(Hello {
            version: PROTOCOL_VERSION,
            config: LoopConfig::S1,
            limits: s1_limits(),
            nonce: Nonce([5; 16]),
        });
        link.send(&hello).unwrap();
        let reply = link.recv_timeout(Duration::from_secs(10)).unwrap();
        let Some(HostMessage::HelloReply(HelloReply::Accepted { nonce, .. })) = reply else {
            panic!("{reply:?}");
        };
        let ControllerMessage::Hello(hello) = hello else {
            unreachable!()
        };
        let tag =
            hil_sim::protocol::auth::hello_tag(&Key::PUBLIC, Role::Controller, &hello, &nonce);
        let auth: S1ControllerMessage = ControllerMessage::Auth(tag);
        link.send(&auth).unwrap();
        let proof = link.recv_timeout(Duration::from_secs(10)).unwrap();
        assert!(matches!(proof, Some(HostMessage::Auth(_))), "{proof:?}");
        link.authenticate(SessionKeys::new(
            &Key::PUBLIC,
            Role::Controller,
            &hello.nonce,
            &nonce,
        ));
        // Line noise ending in a delimiter, then a frame with a flipped byte.
        link.send_raw(&[0x13, 0x37, 0xff, 0x00]).unwrap();
        let mut frame = [0u8; 64];
        let t: S1ControllerMessage = ControllerMessage::Telemetry(Telemetry {
            frames: 7,
            ..Telemetry::default()
        });
        let len = hil_sim::protocol::encode(&t, &mut frame).unwrap();
        let mut bad = frame;
        bad[2] ^= 0x40;
        link.send_raw(&bad[..len]).unwrap();
        link.send(&t).unwrap();
        std::thread::sleep(Duration::from_millis(200));
    });
    let mut session =
        host::accept(&l, &LoopConfig::S1, &Key::PUBLIC, Duration::from_secs(10)).unwrap();
    let msg = session
        .link()
        .recv_timeout(Duration::from_secs(10))
        .unwrap();
    assert!(
        matches!(msg, Some(ControllerMessage::Telemetry(t)) if t.frames == 7),
        "{msg:?}"
    );
    assert_eq!(session.link_counters().bad_frames, 2);
    fake.join().unwrap();
}

fn short_episode(output: OutputStage, garbage: bool) {
    let l = listener();
    let config = controller_config(&l, output);
    let tick_rate_hz = config.tick_rate_hz();
    let c = spawn_controller(config);
    let mut session =
        host::accept(&l, &LoopConfig::S1, &Key::PUBLIC, Duration::from_secs(10)).unwrap();
    if garbage {
        // Noise on the host's side of the stream, before the episode's messages.
        session.link().send_raw(&[0x05, 0xaa, 0xbb, 0x00]).unwrap();
        session.link().send_raw(&[0x02, 0x00]).unwrap();
    }
    let config = TaskConfig::new(TaskKind::Toss, 0);
    let world = SimWorld::new(config.kind);
    let mut policy = PlantPolicy::new(world.clone()).with_latency(LatencyModel {
        overrun_probability: 0.0,
        ..LatencyModel::S1
    });
    let mut watcher = PlantWatcher::new(world);
    // Episode 1 of toss #0 from seed 11, at most 48 frames, reset to its start pose first.
    let task = Task::new(config, &mut SimRng::new(11, Stream::Task));
    let spec = EpisodeSpec {
        info: EpisodeInfo {
            episode: 1,
            configuration: config.index as u32,
            seed: 11,
            phase: EpisodePhase::Online,
            reset: Reset::Nominal,
        },
        max_frames: 48.min(task.episode_frames()),
        start_pose: Some(task.hold_action()),
    };
    let s = session
        .run_episode(&spec, &mut policy, &mut ZeroActor, &mut watcher)
        .unwrap();
    drop(session);
    let report = c.join().unwrap().unwrap();
    eprintln!("{report}");
    assert_ne!(s.outcome, Outcome::Aborted, "{s:?}");
    assert!(s.reset_frames >= 30, "{}", s.reset_frames);
    assert!(s.frames >= 48, "{}", s.frames);
    // A report for every window since the first handover, in order, none late.
    let seqs: Vec<u32> = s.reports.iter().map(|r| r.seq).collect();
    assert!(seqs.len() >= 48 / BUDGET - 2, "{seqs:?}");
    assert!(seqs.windows(2).all(|w| w[1] == w[0] + 1), "{seqs:?}");
    assert_eq!(s.late, 0);
    assert_eq!(s.committed_mismatches, 0);
    assert_eq!(s.report_gaps, 0);
    // The telemetry sent when the episode stopped (at the servo rate too), not only a
    // periodic one: it counts every frame of the reset and the episode.
    let t = s.telemetry.unwrap();
    assert!(t.frames >= s.frames + s.reset_frames, "{t:?} {s:?}");
    check_lateness(&s, &report, tick_rate_hz, output.ticks_per_frame());
    assert!(report.host_lost);
    assert_eq!(report.feedback.lost, 0);
    if garbage {
        assert_eq!(report.link.bad_frames, 2, "{:?}", report.link);
    } else {
        assert_eq!(report.link.bad_frames, 0);
    }
}

/// The loop's lateness summary reached the host at the episode's end, with a tick count
/// that covers the episode's frames, and the controller's final one counts every tick.
fn check_lateness(s: &EpisodeSummary, report: &ControllerReport, rate: u32, per_frame: u32) {
    let l = s.lateness.expect("the host got no lateness summary");
    assert_eq!(l.tick_rate_hz, rate, "{l:?}");
    let covered = u64::from(l.ticks) + u64::from(l.skipped);
    assert!(
        covered >= u64::from(s.frames) * u64::from(per_frame),
        "{l:?} {s:?}"
    );
    assert!(
        l.p50_us <= l.p99_us && l.p99_us <= l.p999_us && l.p999_us <= l.max_us,
        "{l:?}"
    );
    assert!(l.missed <= l.ticks, "{l:?}");
    let end = report.lateness;
    assert_eq!(end.tick_rate_hz, rate);
    assert!(end.ticks >= l.ticks, "{end:?} {l:?}");
    // Every tick run, and at most the one the loop woke for and then stopped.
    let ran = u32::try_from(report.ticks).unwrap();
    assert!(
        end.ticks == ran || end.ticks == ran + 1,
        "{end:?} {report:?}"
    );
    assert_eq!(u64::from(end.skipped), report.skipped_ticks);
    assert!(report.to_string().contains("tick lateness at"), "{report}");
}

#[test]
fn a_short_episode_runs_in_real_time_at_the_frame_rate() {
    short_episode(OutputStage::Frame(CanMode::Classic), true);
}

#[test]
fn a_short_episode_runs_in_real_time_at_the_servo_rate() {
    short_episode(
        OutputStage::Servo {
            ratio: 20,
            mode: CanMode::Fd,
        },
        false,
    );
}

/// A bus-off window at the controller's CAN interface (the fault layer between it and the
/// in-process bus) during an episode: the controller ends the episode itself, braking to
/// a hold, and tells the host `Fault{BusFault}` and `EpisodeEnd{Aborted}`; the next
/// episode, once the bus is back, runs as usual.
#[test]
fn a_bus_off_window_ends_the_episode_with_a_bus_fault_and_the_next_one_runs() {
    use hil_sim::bus::{FaultPlan, FaultWindow};
    use hil_sim::protocol::FaultKind;
    let l = listener();
    let mut config = controller_config(&l, OutputStage::Frame(CanMode::Classic));
    // Bus time counts from the controller's start; the handshake and the first feedback
    // take well under a second here, the episode starts right after.
    config.faults =
        Some(FaultPlan::none(3).with_window(FaultWindow::bus_off(1_500_000, 1_800_000)));
    let c = spawn_controller(config);
    let mut session =
        host::accept(&l, &LoopConfig::S1, &Key::PUBLIC, Duration::from_secs(10)).unwrap();
    let world = SimWorld::new(TaskKind::Toss);
    let mut policy = PlantPolicy::new(world.clone()).with_latency(LatencyModel {
        overrun_probability: 0.0,
        ..LatencyModel::S1
    });
    let mut operator = hil_sim::host_core::NoOperator;
    let spec = |episode: u32, max_frames: u32| EpisodeSpec {
        info: EpisodeInfo {
            episode,
            configuration: 0,
            seed: 11,
            phase: EpisodePhase::Online,
            reset: Reset::Nominal,
        },
        max_frames,
        start_pose: None,
    };
    let s = session
        .run_episode(&spec(1, 300), &mut policy, &mut ZeroActor, &mut operator)
        .unwrap();
    assert_eq!(s.outcome, Outcome::Aborted, "{s:?}");
    assert!(
        s.faults.iter().any(|f| f.kind == FaultKind::BusFault),
        "{:?}",
        s.faults
    );
    assert_eq!(s.controller_end.map(|e| e.outcome), Some(Outcome::Aborted));
    assert!(!s.safe_stopped(), "not a tail safe stop: {:?}", s.faults);
    assert!(s.frames < 300, "{}", s.frames);
    // The window ends 300 ms after it began: wait that out before the next episode.
    std::thread::sleep(Duration::from_millis(400));
    let next = session
        .run_episode(&spec(2, 20), &mut policy, &mut ZeroActor, &mut operator)
        .unwrap();
    drop(session);
    let report = c.join().unwrap().unwrap();
    eprintln!("{report}");
    assert_ne!(next.outcome, Outcome::Aborted, "{next:?}");
    assert!(next.faults.is_empty(), "{:?}", next.faults);
    assert_eq!(report.bus_fault_stops.bus_off, 1, "{report}");
    assert_eq!(report.bus_fault_stops.total(), 1, "{report}");
    assert!(report.can_send_errors > 0, "{report}");
}
