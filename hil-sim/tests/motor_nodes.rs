//! The simulated motor nodes, driven the way the controller drives them: only through CAN
//! frames on an in-process bus (optionally through the fault layer), in simulated time.

use hil_sim::bus::{
    BusConfig, BusEndpoint, BusError, CanBus, Direction, FaultKind, FaultPlan, FaultRates,
    FaultWindow, FaultyBus, InProcessBus, Micros,
};
use hil_sim::motors::{ChannelDynamics, MotorConfig, MotorNodes};
use hil_sim::protocol::can::{
    CanFrame, CanLayout, CanMode, FeedbackFrame, NodeStatus, S1_CLASSIC_FRAMES, S1_FD_FRAMES,
    feedback_id,
};

const D: usize = 31;

/// The controller's side: packs setpoints, decodes feedback; nothing else reaches the nodes.
struct Controller<B> {
    bus: B,
    layout: CanLayout<D>,
    mode: CanMode,
    seq: u8,
    send_errors: u64,
    /// Every feedback frame received, with its arrival time.
    feedback: Vec<(Micros, FeedbackFrame)>,
    raw: Vec<CanFrame>,
}

impl<B: CanBus> Controller<B> {
    fn new(bus: B, mode: CanMode) -> Self {
        Self {
            bus,
            layout: CanLayout::S1,
            mode,
            seq: 0,
            send_errors: 0,
            feedback: Vec::new(),
            raw: Vec::new(),
        }
    }

    fn send(&mut self, now: Micros, setpoints: &[f32; D]) {
        let mut frames = Vec::new();
        self.layout
            .pack_setpoints_with(self.seq, setpoints, self.mode, |f| frames.push(f))
            .expect("finite setpoints");
        for f in &frames {
            match self.bus.send(now, f) {
                Ok(()) => {}
                Err(BusError::BusOff) => self.send_errors += 1,
                Err(e) => panic!("send: {e}"),
            }
        }
        self.seq = self.seq.wrapping_add(1);
    }

    fn drain(&mut self, now: Micros) {
        while let Some(frame) = self.bus.recv(now).expect("recv") {
            let fb = self
                .layout
                .decode_feedback(&frame)
                .unwrap_or_else(|e| panic!("feedback {frame:?} does not decode: {e}"));
            self.raw.push(frame);
            self.feedback.push((now, fb));
        }
    }

    /// The latest measured value of `dim`, from the feedback.
    fn measured(&self, dim: usize) -> Option<f32> {
        self.feedback.iter().rev().find_map(|(_, fb)| {
            fb.channels
                .dims()
                .position(|d| d == dim)
                .map(|i| fb.channels.values()[i])
        })
    }

    fn last_status(&self, node: u8) -> Option<NodeStatus> {
        self.feedback
            .iter()
            .rev()
            .find(|(_, fb)| fb.node == node)
            .map(|(_, fb)| fb.status)
    }
}

/// Controller period: 500 Hz, not a divisor of the nodes' 600 Hz, as on a real bus.
const CONTROL_PERIOD: Micros = 2_000;
const STEP: Micros = 50;

struct Rig<B> {
    controller: Controller<B>,
    nodes: MotorNodes<BusEndpoint, D>,
    now: Micros,
}

fn rig(mode: CanMode, config: MotorConfig) -> Rig<BusEndpoint> {
    let bus = InProcessBus::new(BusConfig::default());
    let controller = Controller::new(bus.endpoint(), mode);
    let nodes = MotorNodes::s1(bus.endpoint(), config).expect("valid config");
    Rig {
        controller,
        nodes,
        now: 0,
    }
}

fn faulty_rig(mode: CanMode, config: MotorConfig, plan: FaultPlan) -> Rig<FaultyBus<BusEndpoint>> {
    let bus = InProcessBus::new(BusConfig::default());
    let controller = Controller::new(
        FaultyBus::new(bus.endpoint(), plan).expect("valid plan"),
        mode,
    );
    let nodes = MotorNodes::s1(bus.endpoint(), config).expect("valid config");
    Rig {
        controller,
        nodes,
        now: 0,
    }
}

impl<B: CanBus> Rig<B> {
    /// Runs `micros` of simulated time; `setpoint(t)` is sent every control period
    /// (`None`: the controller sends nothing).
    fn run(&mut self, micros: Micros, mut setpoint: impl FnMut(Micros) -> Option<[f32; D]>) {
        let end = self.now + micros;
        while self.now < end {
            if self.now.is_multiple_of(CONTROL_PERIOD)
                && let Some(sp) = setpoint(self.now)
            {
                self.controller.send(self.now, &sp);
            }
            self.nodes.advance_to(self.now).expect("nodes");
            self.controller.drain(self.now);
            self.now += STEP;
        }
    }
}

fn pattern(k: usize) -> [f32; D] {
    let mut sp = [0.0; D];
    for (i, v) in sp.iter_mut().enumerate() {
        *v = match i {
            27 | 28 => 0.1 * ((i + k) % 9) as f32,
            _ => 0.3 * (((i * 7 + k) % 11) as f32 - 5.0) / 5.0,
        };
    }
    sp
}

#[test]
fn ideal_nodes_report_exactly_the_setpoints_in_both_modes() {
    for mode in [CanMode::Classic, CanMode::Fd] {
        let mut rig = rig(mode, MotorConfig::ideal(mode));
        let target = pattern(3);
        rig.run(20_000, |_| Some(target));
        for (dim, &want) in target.iter().enumerate() {
            let got = rig
                .controller
                .measured(dim)
                .expect("feedback for every dim");
            // Same fixed-point scale both ways: the raw values round-trip exactly.
            let scale = CanLayout::S1.scales()[dim];
            assert_eq!(scale.to_raw(got), scale.to_raw(want), "{mode:?} dim {dim}");
        }
        for node in 1..=5 {
            assert_eq!(
                rig.controller.last_status(node).map(|s| s.bits()),
                Some(NodeStatus::ENABLED),
                "{mode:?} node {node}"
            );
        }
    }
}

#[test]
fn feedback_frames_decode_with_one_sequence_number_per_tick() {
    for (mode, per_tick) in [
        (CanMode::Classic, S1_CLASSIC_FRAMES),
        (CanMode::Fd, S1_FD_FRAMES),
    ] {
        let mut rig = rig(mode, MotorConfig::s1(mode));
        rig.run(100_000, |_| Some([0.0; D]));
        let ticks = rig.nodes.counters().ticks as usize;
        assert_eq!(ticks, 60, "600 Hz over [0, 100 ms)");
        // The last tick's feedback is still in flight (50 µs of bus latency).
        let frames = &rig.controller.raw;
        assert!(frames.len() >= (ticks - 1) * per_tick);
        let layout = CanLayout::S1;
        for group in layout.groups() {
            let fd_or_index0 = feedback_id(group.node, 0, mode);
            let seqs: Vec<u8> = frames
                .iter()
                .filter(|f| f.id == fd_or_index0)
                .map(|f| f.data[0])
                .collect();
            assert!(seqs.len() >= ticks - 1);
            assert!(
                seqs.windows(2).all(|w| w[1] == w[0].wrapping_add(1)),
                "{mode:?} node {} seqs {seqs:?}",
                group.node
            );
        }
        for f in frames {
            let fb = layout.decode_feedback(f).expect("decodes");
            assert_eq!(fb.mode, mode);
        }
    }
}

fn one_channel_config(dynamics: ChannelDynamics) -> MotorConfig {
    let mut config = MotorConfig::ideal(CanMode::Fd);
    config.channels[0] = dynamics;
    config
}

/// Time at which the feedback of dim 0 first reaches `level`.
fn crossing<B>(rig: &Rig<B>, level: f32) -> Option<Micros> {
    rig.controller
        .feedback
        .iter()
        .find_map(|(t, fb)| (fb.node == 1 && fb.channels.values()[0] >= level).then_some(*t))
}

#[test]
fn a_first_order_channel_follows_a_step_with_its_time_constant() {
    let bandwidth = 5.0;
    let dynamics = ChannelDynamics::first_order(bandwidth, f64::INFINITY, (-3.0, 3.0));
    let tau_us = (dynamics.time_constant_s() * 1e6) as Micros; // 31.8 ms
    let mut rig = rig(CanMode::Fd, one_channel_config(dynamics));
    let step = 0.2f32;
    rig.run(300_000, |_| {
        let mut sp = [0.0; D];
        sp[0] = step;
        Some(sp)
    });
    // The setpoint reaches the node at its first tick after 50 µs of bus latency (1.67 ms),
    // then the lag runs; feedback is sampled at 600 Hz.
    let t63 = crossing(&rig, step * 0.632).expect("reaches 63 %");
    let expected = 1_667 + tau_us;
    assert!(
        t63.abs_diff(expected) <= 2 * 1_667,
        "63 % after {t63} µs, expected about {expected}"
    );
    let t95 = crossing(&rig, step * 0.95).expect("reaches 95 %");
    assert!(
        t95.abs_diff(1_667 + 3 * tau_us) <= 2 * 1_667,
        "95 % after {t95} µs"
    );
    // An ideal neighbour on the same node follows at once.
    assert_eq!(rig.controller.measured(1), Some(0.0));
    let settled = rig.controller.measured(0).expect("dim 0");
    assert!((settled - step).abs() < 1e-3, "settled at {settled}");
}

#[test]
fn a_large_step_is_slew_limited_by_the_velocity_limit() {
    let dynamics = ChannelDynamics::first_order(8.0, 2.0, (-3.0, 3.0));
    let mut rig = rig(CanMode::Fd, one_channel_config(dynamics));
    rig.run(400_000, |_| {
        let mut sp = [0.0; D];
        sp[0] = 1.0;
        Some(sp)
    });
    // 2 rad/s: 0.5 after about 250 ms (plus the first tick), not the 10 ms a pure 8 Hz
    // lag would take.
    let t50 = crossing(&rig, 0.5).expect("reaches 0.5");
    assert!(t50.abs_diff(251_667) <= 2 * 1_667, "0.5 after {t50} µs");
    // Slewing at 2 rad/s: 0.2 to 0.6 takes 200 ms.
    let t20 = crossing(&rig, 0.2).expect("reaches 0.2");
    let t60 = crossing(&rig, 0.6).expect("reaches 0.6");
    assert!((t60 - t20).abs_diff(200_000) <= 2 * 1_667, "{t20} -> {t60}");
}

#[test]
fn a_setpoint_beyond_the_limits_is_clamped_and_reported() {
    let mut rig = rig(CanMode::Classic, MotorConfig::s1(CanMode::Classic));
    rig.run(1_000_000, |_| {
        let mut sp = [0.0; D];
        sp[27] = 1.4; // gripper: limits 0..1
        Some(sp)
    });
    let got = rig.controller.measured(27).expect("gripper feedback");
    assert!((got - 1.0).abs() < 1e-3, "clamped at {got}");
    let status = rig.controller.last_status(4).expect("node 4");
    assert!(status.contains(NodeStatus::AT_LIMIT));
    assert!(
        !rig.controller
            .last_status(1)
            .expect("node 1")
            .contains(NodeStatus::AT_LIMIT)
    );
}

#[test]
fn lost_and_repeated_setpoint_frames_are_counted_and_reported() {
    for mode in [CanMode::Classic, CanMode::Fd] {
        let plan = FaultPlan::none(21)
            .with_tx(FaultRates {
                drop: 0.03,
                duplicate: 0.03,
                ..FaultRates::NONE
            })
            // Keep the last frames clean: a loss shows only when the next frame comes.
            .with_window(FaultWindow {
                from: 180_000,
                until: 200_000,
                kind: FaultKind::Delay(0),
                direction: Some(Direction::Tx),
            });
        let mut rig = faulty_rig(mode, MotorConfig::ideal(mode), plan);
        let mut k = 0;
        rig.run(200_000, |_| {
            k += 1;
            Some(pattern(k))
        });
        let stats = rig.controller.bus.stats();
        assert!(stats.tx.dropped > 0 && stats.tx.duplicated > 0, "{stats:?}");
        let lost: u64 = rig.nodes.nodes().iter().map(|n| n.counters().lost).sum();
        let repeated: u64 = rig
            .nodes
            .nodes()
            .iter()
            .map(|n| n.counters().repeated)
            .sum();
        assert_eq!(lost, stats.tx.dropped, "{mode:?}");
        assert_eq!(repeated, stats.tx.duplicated, "{mode:?}");
        let reported = rig
            .controller
            .feedback
            .iter()
            .filter(|(_, fb)| fb.status.contains(NodeStatus::SETPOINT_LOST))
            .count();
        assert!(reported > 0, "SETPOINT_LOST appears in the feedback");
        // Duplicates are not applied twice and losses do not stop the nodes: the last
        // setpoint is followed.
        let last = pattern(k);
        for (dim, &want) in last.iter().enumerate() {
            let got = rig.controller.measured(dim).expect("feedback");
            assert!(
                (got - want).abs() < 1e-3,
                "{mode:?} dim {dim}: {got} vs {want}"
            );
        }
    }
}

#[test]
fn missing_setpoints_make_the_nodes_hold_and_raise_setpoint_lost() {
    let mode = CanMode::Fd;
    let mut config = MotorConfig::s1(mode);
    config.setpoint_timeout = 20_000;
    let mut rig = rig(mode, config);
    let mut moving = [0.0; D];
    moving[0] = 1.0;
    // Before any setpoint the nodes hold quietly.
    rig.run(50_000, |_| None);
    assert!(
        !rig.controller
            .last_status(1)
            .expect("feedback")
            .contains(NodeStatus::SETPOINT_LOST)
    );
    rig.run(100_000, |_| Some(moving));
    let before = rig.controller.measured(0).expect("dim 0");
    assert!(before > 0.1 && before < 0.9, "still moving: {before}");
    // The controller goes quiet mid-move.
    rig.run(100_000, |_| None);
    let node = rig.nodes.node(1).expect("node 1");
    assert!(node.is_holding());
    assert_eq!(node.counters().timeouts, 1);
    let held = rig.controller.measured(0).expect("dim 0");
    assert!(held < 0.9, "stopped short of the old setpoint: {held}");
    rig.run(50_000, |_| None);
    assert_eq!(rig.controller.measured(0), Some(held), "holds still");
    assert!(
        rig.controller
            .last_status(1)
            .expect("feedback")
            .contains(NodeStatus::SETPOINT_LOST)
    );
    // Setpoints return: the bit clears and the node follows again.
    rig.run(400_000, |_| Some(moving));
    assert!(!rig.nodes.node(1).expect("node 1").is_holding());
    assert!(
        !rig.controller
            .last_status(1)
            .expect("feedback")
            .contains(NodeStatus::SETPOINT_LOST)
    );
    let after = rig.controller.measured(0).expect("dim 0");
    assert!((after - 1.0).abs() < 1e-3, "reached the setpoint: {after}");
}

#[test]
fn a_bus_off_window_starves_the_nodes_and_they_recover_after_it() {
    let mode = CanMode::Classic;
    let plan = FaultPlan::none(0).with_window(FaultWindow::bus_off(100_000, 300_000));
    let mut rig = faulty_rig(mode, MotorConfig::ideal(mode), plan);
    rig.run(500_000, |t| {
        let mut sp = [0.0; D];
        sp[0] = if t < 200_000 { 0.1 } else { 0.2 };
        Some(sp)
    });
    let stats = rig.controller.bus.stats();
    // 100 control periods of 11 frames were refused while bus-off.
    assert_eq!(stats.tx.bus_off_lost, 100 * 11);
    assert_eq!(rig.controller.send_errors, 100 * 11);
    assert!(stats.rx.bus_off_lost > 0, "feedback lost too");
    let no_feedback = rig
        .controller
        .feedback
        .iter()
        .all(|(t, _)| !(100_000..300_000).contains(t));
    assert!(no_feedback);
    let node = rig.nodes.node(1).expect("node 1");
    assert_eq!(
        node.counters().timeouts,
        1,
        "the nodes timed out during the window"
    );
    // Every id saw one gap of 100 ticks, 255 and under, so it is counted exactly.
    assert_eq!(node.counters().lost, 3 * 100);
    let scale = CanLayout::S1.scales()[0];
    let sent = scale.to_raw(0.2).map(|(raw, _)| scale.to_physical(raw));
    assert_eq!(rig.controller.measured(0), sent, "follows after recovery");
}

#[test]
fn noisy_nodes_are_reproducible_from_the_seed() {
    let run = |seed| {
        let mode = CanMode::Fd;
        let mut rig = rig(mode, MotorConfig::s1(mode).with_noise(1e-3, seed));
        rig.run(50_000, |_| Some(pattern(1)));
        rig.controller.raw
    };
    let a = run(5);
    assert_eq!(a, run(5));
    assert_ne!(a, run(6));
}

#[test]
fn corrupted_setpoints_are_rejected_or_seen_as_sequence_faults() {
    let mode = CanMode::Classic;
    let plan = FaultPlan::none(13).with_tx(FaultRates {
        corrupt: 0.2,
        ..FaultRates::NONE
    });
    let mut rig = faulty_rig(mode, MotorConfig::ideal(mode), plan);
    rig.run(200_000, |_| Some([0.0; D]));
    let corrupted = rig.controller.bus.stats().tx.corrupted;
    let bank = rig.nodes.counters();
    assert!(corrupted > 100);
    // A flipped flag bit is a reserved-bit error; a flipped seq bit a sequence fault (a
    // gap, then a gap of 254 back: a wrong seq cannot be told from 254 lost frames); a
    // flipped channel bit a wrong setpoint. Some of the first two show up.
    assert!(bank.decode_errors > 0);
    let seq_faults: u64 = rig
        .nodes
        .nodes()
        .iter()
        .map(|n| n.counters().lost + n.counters().repeated)
        .sum();
    assert!(seq_faults > 0);
}
