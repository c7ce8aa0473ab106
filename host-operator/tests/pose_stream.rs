//! The leader arm's pose stream over a real UDP socket on the loopback: chosen by the
//! mapping file, fed good, malformed, reordered and foreign datagrams, and followed by the
//! operator's absolute interventions.

mod common;

use common::first_absolute_chunk;
use host_operator::pose_stream::encode_packet;
use host_operator::{
    HumanOperator, OperatorConfig, OperatorError, PoseCounters, ScriptSource, TeleopKind,
    UdpPoseSource, script_operator,
};
use protocol::s1::{ACTION_DIMS, REGION_FRAMES};
use std::net::UdpSocket;
use std::time::{Duration, Instant};

/// A mapping with the UDP source on a free loopback port: dims 0 and 9, fast enough to
/// reach any pose in one frame, a timeout generous for a loaded machine.
fn udp_config(sender: Option<&str>) -> OperatorConfig {
    let text = format!(
        "[teleop]\nsource = \"udp\"\n[teleop.udp]\nlisten = \"127.0.0.1:0\"\n\
         timeout_ms = 5000\nmax_speed = 10.0\nmap = [{{ dim = 0 }}, {{ dim = 9 }}]\n{}",
        sender.map_or(String::new(), |s| format!("sender = \"{s}\"\n"))
    );
    OperatorConfig::from_toml_str(&text).expect("valid mapping")
}

/// Waits until the source has seen `datagrams` datagrams, or fails after 10 s.
fn wait_for(source: &UdpPoseSource, datagrams: u64) -> PoseCounters {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let c = source.counters();
        let seen =
            c.accepted + c.not_a_pose + c.wrong_size + c.not_finite + c.out_of_order + c.foreign;
        if seen >= datagrams {
            return c;
        }
        assert!(
            Instant::now() < deadline,
            "only {seen} datagrams seen: {c:?}"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn the_operator_follows_the_leader_and_bad_datagrams_change_nothing() {
    let config = udp_config(None);
    let source = UdpPoseSource::start(&config.teleop.udp).expect("bind");
    let to = source.local_addr();
    let leader = UdpSocket::bind("127.0.0.1:0").expect("leader socket");
    let mut too_long = encode_packet(6, &[0.5, 0.5]);
    too_long.resize(400, 0);
    let mut nan = encode_packet(9, &[0.0, 0.0]);
    nan[10..14].copy_from_slice(&f32::INFINITY.to_le_bytes());
    for datagram in [
        b"hello".to_vec(),               // not a pose
        encode_packet(3, &[0.1]),        // one value where two are mapped
        nan,                             // not finite
        encode_packet(5, &[0.3, -0.2]),  // the pose
        encode_packet(4, &[-1.0, -1.0]), // reordered: older than 5
        too_long,                        // a good header, then longer than any datagram
    ] {
        leader.send_to(&datagram, to).expect("send");
    }
    let c = wait_for(&source, 6);
    assert_eq!(
        (
            c.accepted,
            c.not_a_pose,
            c.wrong_size,
            c.not_finite,
            c.out_of_order
        ),
        (1, 1, 2, 1, 1),
        "{c:?}"
    );

    let script = ScriptSource::parse("1 reset key enter\n1 0 key i\n").expect("script");
    let mut op = HumanOperator::with_teleop(config, Box::new(script), Box::new(source));
    let (start, chunk) = first_absolute_chunk(&mut op);
    for frame in &chunk.frames[REGION_FRAMES..] {
        for d in 0..ACTION_DIMS {
            let want = match d {
                0 => 0.3,
                9 => -0.2,
                _ => start.0[d],
            };
            assert!((frame.0[d] - want).abs() < 1e-6, "dim {d}: {}", frame.0[d]);
        }
    }
    let report = op.teleop_report().expect("the stream keeps count");
    assert!(
        report.contains("1 datagrams accepted") && report.contains("1 chunks followed"),
        "{report}"
    );
}

#[test]
fn datagrams_from_another_sender_are_dropped() {
    let config = udp_config(Some("127.0.0.2"));
    let source = UdpPoseSource::start(&config.teleop.udp).expect("bind");
    let stranger = UdpSocket::bind("127.0.0.1:0").expect("socket");
    stranger
        .send_to(&encode_packet(1, &[0.3, 0.3]), source.local_addr())
        .expect("send");
    let c = wait_for(&source, 1);
    assert_eq!((c.foreign, c.accepted), (1, 0), "{c:?}");
}

#[test]
fn the_mapping_file_picks_the_source() {
    // Velocity by default: no pose stream, nothing to report.
    let op = script_operator(OperatorConfig::default(), "").expect("velocity");
    assert!(op.teleop_report().is_none());
    let config = udp_config(None);
    assert_eq!(config.teleop.source, TeleopKind::Udp);
    let op = script_operator(config, "").expect("udp");
    assert!(op.teleop_report().is_some());
}

#[test]
fn a_port_in_use_is_a_clear_error_before_the_session() {
    let taken = UdpSocket::bind("127.0.0.1:0").expect("socket");
    let mut config = udp_config(None);
    config.teleop.udp.listen = taken.local_addr().expect("addr").to_string();
    let e = match script_operator(config, "") {
        Err(e @ OperatorError::Device(_)) => e,
        other => panic!("expected a device error, got {:?}", other.map(|_| ())),
    };
    assert!(
        e.to_string()
            .contains("leader pose stream on udp 127.0.0.1:"),
        "{e}"
    );
}
