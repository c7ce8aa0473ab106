//! The simulated motor nodes on a real SocketCAN interface (`vcan0`), in this process:
//! a controller socket sends setpoint frames and reads the nodes' feedback, classic and FD.
//!
//! Ignored in a plain `cargo test` (they need `vcan0`); `cargo xtask test` runs them with
//! `--ignored --test-threads=1` (they share the bus), directly where the host kernel has
//! vcan, else inside the QEMU micro-VM.

use hil_sim::bus::{CanBus, SocketCanBus};
use hil_sim::motors::process::{self, ProcessConfig};
use hil_sim::motors::{MotorConfig, MotorNodes};
use hil_sim::protocol::can::{CanLayout, CanMode, NodeStatus, feedback_id};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

const D: usize = 31;

fn open() -> SocketCanBus {
    let iface = tests::vcan_interface();
    SocketCanBus::open(&iface).unwrap_or_else(|e| panic!("cannot open {iface}: {e}"))
}

fn micros_since(start: Instant) -> u64 {
    u64::try_from(start.elapsed().as_micros()).unwrap_or(u64::MAX)
}

/// Latest measured value per dimension, and status per node, from the feedback so far.
#[derive(Default)]
struct Seen {
    measured: [Option<f32>; D],
    status: [Option<NodeStatus>; 16],
    frames: usize,
}

impl Seen {
    fn drain(&mut self, bus: &mut SocketCanBus, now: u64) {
        let layout = CanLayout::S1;
        while let Some(frame) = bus.recv(now).expect("recv") {
            // The controller's own setpoints never come back (no `recv_own_msgs`); frames
            // of other senders are not this test's business.
            let Ok(fb) = layout.decode_feedback(&frame) else {
                continue;
            };
            self.frames += 1;
            fb.channels
                .dims()
                .zip(fb.channels.values())
                .for_each(|(d, &v)| {
                    self.measured[d] = Some(v);
                });
            self.status[usize::from(fb.node)] = Some(fb.status);
        }
    }
}

fn quantised(dim: usize, value: f32) -> f32 {
    let scale = CanLayout::S1.scales()[dim];
    scale
        .to_raw(value)
        .map(|(raw, _)| scale.to_physical(raw))
        .expect("finite")
}

fn target() -> [f32; D] {
    let mut sp = [0.0; D];
    for (i, v) in sp.iter_mut().enumerate() {
        *v = if i == 27 || i == 28 {
            0.75
        } else {
            0.05 * (i as f32 - 15.0) / 3.0
        };
    }
    sp
}

/// Drives `nodes` (on their own socket) from `controller` for `duration` in real time,
/// sending `setpoints` at 500 Hz; returns what came back.
fn drive(
    controller: &mut SocketCanBus,
    nodes: &mut MotorNodes<SocketCanBus, D>,
    mode: CanMode,
    setpoints: [f32; D],
    duration: Duration,
) -> Seen {
    let layout = CanLayout::S1;
    let start = Instant::now();
    let mut seen = Seen::default();
    let mut seq = 0u8;
    let mut next_send = 0;
    while start.elapsed() < duration {
        let now = micros_since(start);
        if now >= next_send {
            let mut frames = Vec::new();
            layout
                .pack_setpoints_with(seq, &setpoints, mode, |f| frames.push(f))
                .expect("pack");
            for f in &frames {
                controller.send(now, f).expect("send setpoint");
            }
            seq = seq.wrapping_add(1);
            next_send += 2_000;
        }
        nodes.advance_to(now).expect("nodes");
        seen.drain(controller, now);
        std::thread::sleep(Duration::from_micros(200));
    }
    seen
}

#[test]
#[ignore = "needs vcan0: run by `cargo xtask test` (QEMU micro-VM where the kernel has no CAN)"]
fn ideal_nodes_on_vcan_report_the_setpoints_classic_and_fd() {
    for mode in [CanMode::Classic, CanMode::Fd] {
        let mut controller = open();
        let mut nodes = MotorNodes::s1(open(), MotorConfig::ideal(mode)).expect("config");
        let sp = target();
        let seen = drive(
            &mut controller,
            &mut nodes,
            mode,
            sp,
            Duration::from_millis(500),
        );
        assert!(seen.frames > 0, "{mode:?}: no feedback on vcan0");
        for (dim, &want) in sp.iter().enumerate() {
            assert_eq!(
                seen.measured[dim],
                Some(quantised(dim, want)),
                "{mode:?} dim {dim}"
            );
        }
        for node in 1..=5 {
            assert_eq!(
                seen.status[node].map(|s| s.bits()),
                Some(NodeStatus::ENABLED)
            );
        }
        let per_node: u64 = nodes.nodes().iter().map(|n| n.counters().applied).sum();
        assert!(per_node > 0);
        assert_eq!(nodes.counters().decode_errors, 0);
    }
}

#[test]
#[ignore = "needs vcan0: run by `cargo xtask test` (QEMU micro-VM where the kernel has no CAN)"]
fn lagging_nodes_on_vcan_converge_to_a_step() {
    let mode = CanMode::Fd;
    let mut controller = open();
    let mut nodes = MotorNodes::s1(open(), MotorConfig::s1(mode)).expect("config");
    let sp = target();
    // 15 ms are at most 9 servo ticks: the arm (8 Hz, 3 rad/s) is still on its way to
    // -0.25, however slowly this machine runs.
    let early = drive(
        &mut controller,
        &mut nodes,
        mode,
        sp,
        Duration::from_millis(15),
    );
    if let Some(x) = early.measured[0] {
        assert!((-0.2..=0.0).contains(&x), "dim 0 after 15 ms: {x}");
    }
    let late = drive(
        &mut controller,
        &mut nodes,
        mode,
        sp,
        Duration::from_millis(1500),
    );
    for (dim, &want) in sp.iter().enumerate() {
        let got = late.measured[dim].expect("feedback");
        assert!((got - want).abs() < 2e-3, "dim {dim}: {got} vs {want}");
    }
}

#[test]
#[ignore = "needs vcan0: run by `cargo xtask test` (QEMU micro-VM where the kernel has no CAN)"]
fn the_real_time_run_loop_serves_a_controller_and_stops_on_shutdown() {
    let mode = CanMode::Classic;
    let mut controller = open();
    let shutdown = AtomicBool::new(false);
    let config = ProcessConfig {
        iface: tests::vcan_interface(),
        motors: MotorConfig::ideal(mode),
        duration: Some(Duration::from_secs(30)),
    };
    let layout = CanLayout::S1;
    let sp = target();
    let report = std::thread::scope(|scope| {
        let runner = scope.spawn(|| process::run(&config, &shutdown));
        let start = Instant::now();
        let mut seen = Seen::default();
        let mut seq = 0u8;
        let mut done = false;
        while start.elapsed() < Duration::from_secs(10) && !done {
            let now = micros_since(start);
            layout
                .pack_setpoints_with(seq, &sp, mode, |f| {
                    controller.send(now, &f).expect("send");
                })
                .expect("pack");
            seq = seq.wrapping_add(1);
            std::thread::sleep(Duration::from_millis(2));
            seen.drain(&mut controller, now);
            done = (0..D).all(|d| seen.measured[d] == Some(quantised(d, sp[d])));
        }
        shutdown.store(true, Ordering::Relaxed);
        let report = runner.join().expect("runner").expect("run");
        assert!(done, "feedback never matched the setpoints");
        report
    });
    assert!(
        report.elapsed < Duration::from_secs(30),
        "shutdown stopped it"
    );
    assert!(report.bank.ticks > 0 && report.bank.feedback_sent > 0);
    let applied: u64 = report.nodes.iter().map(|(_, c)| c.applied).sum();
    assert!(applied > 0, "{report}");
    // Feedback ids: classic, node 1 index 0 first.
    assert_eq!(feedback_id(1, 0, mode), 0x210);
}
