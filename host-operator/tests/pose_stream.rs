//! The leader arm's pose stream over a real UDP socket on the loopback: chosen by the
//! mapping file, fed good, malformed, reordered, foreign, forged and unauthenticated
//! datagrams, and followed by the operator's absolute interventions.

mod common;

use common::first_absolute_chunk;
use host_operator::pose_stream::{encode_packet, encode_sealed_packet};
use host_operator::teleop::TeleopSource;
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
        let seen = c.accepted
            + c.not_a_pose
            + c.wrong_size
            + c.not_finite
            + c.out_of_order
            + c.out_of_window
            + c.unauthenticated
            + c.foreign;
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
    let source = UdpPoseSource::start(&config.teleop.udp, None).expect("bind");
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
    let source = UdpPoseSource::start(&config.teleop.udp, None).expect("bind");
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

/// The real leader sends `first..first + n`, 5 ms apart, each value `x`; a forger sends
/// `forged` in the middle. Returns the counters once all have been seen, and the value
/// the source follows at the end.
fn leader_and_forger(
    source: UdpPoseSource,
    config: OperatorConfig,
    real: impl Fn(u32) -> Vec<u8>,
    forged: Vec<u8>,
) -> (PoseCounters, f32) {
    let to = source.local_addr();
    let leader = UdpSocket::bind("127.0.0.1:0").expect("leader socket");
    let forger = UdpSocket::bind("127.0.0.1:0").expect("forger socket");
    for seq in 100..110 {
        leader.send_to(&real(seq), to).expect("send");
        if seq == 104 {
            forger.send_to(&forged, to).expect("send");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let c = wait_for(&source, 11);
    let script = ScriptSource::parse("1 reset key enter\n1 0 key i\n").expect("script");
    let mut op = HumanOperator::with_teleop(config, Box::new(script), Box::new(source));
    let (_, chunk) = first_absolute_chunk(&mut op);
    (c, chunk.frames[REGION_FRAMES + 2].0[0])
}

#[test]
fn a_forged_far_jump_does_not_disturb_the_real_sender() {
    // Without a key (loopback only): the jump is out of the sequence window.
    let config = udp_config(None);
    let source = UdpPoseSource::start(&config.teleop.udp, None).expect("bind");
    let jump = 104u32.wrapping_add((1 << 31) - 1);
    let (c, followed) = leader_and_forger(
        source,
        config,
        |seq| encode_packet(seq, &[0.4, 0.1]),
        encode_packet(jump, &[-3.0, -3.0]),
    );
    assert_eq!(
        (c.accepted, c.out_of_window, c.out_of_order),
        (10, 1, 0),
        "{c:?}"
    );
    assert!((followed - 0.4).abs() < 1e-6, "{followed}");

    // With the key: the forger has none, so its datagram never reaches the window.
    let key = protocol::Key::from_bytes([0x3c; 32]);
    let config = udp_config(None);
    let source = UdpPoseSource::start(&config.teleop.udp, Some(key.clone())).expect("bind");
    let stream = [0xa5; 8];
    let forger_key = protocol::Key::from_bytes([0x3d; 32]);
    let (c, followed) = leader_and_forger(
        source,
        config,
        |seq| encode_sealed_packet(&key, stream, seq, &[0.4, 0.1]),
        encode_sealed_packet(&forger_key, stream, jump, &[-3.0, -3.0]),
    );
    assert_eq!(
        (c.accepted, c.unauthenticated, c.out_of_window),
        (10, 1, 0),
        "{c:?}"
    );
    assert!((followed - 0.4).abs() < 1e-6, "{followed}");
}

#[test]
fn with_a_key_a_datagram_without_the_right_mac_is_dropped_and_counted() {
    let key = protocol::Key::from_bytes([0x71; 32]);
    let config = udp_config(None);
    let source = UdpPoseSource::start(&config.teleop.udp, Some(key.clone())).expect("bind");
    let to = source.local_addr();
    let sender = UdpSocket::bind("127.0.0.1:0").expect("socket");
    let good = encode_sealed_packet(&key, [1; 8], 1, &[0.3, 0.3]);
    let mut altered = good.clone();
    altered[20] ^= 0x01;
    let mut cut = good.clone();
    cut.truncate(good.len() - 1);
    for datagram in [
        encode_packet(1, &[0.3, 0.3]), // no MAC at all (format 1)
        altered,                       // a value changed after sealing
        encode_sealed_packet(
            &protocol::Key::from_bytes([0x72; 32]),
            [1; 8],
            2,
            &[0.3, 0.3],
        ),
        cut, // the tag cut short
        good,
    ] {
        sender.send_to(&datagram, to).expect("send");
    }
    let c = wait_for(&source, 5);
    assert_eq!(
        (c.unauthenticated, c.wrong_size, c.accepted),
        (3, 1, 1),
        "{c:?}"
    );
    let line = TeleopSource::report(&source).expect("report");
    assert!(line.contains("3 unauthenticated"), "{line}");
}

#[test]
fn without_a_key_the_stream_listens_on_loopback_only() {
    let text = "[teleop]\nsource = \"udp\"\n[teleop.udp]\nlisten = \"0.0.0.0:0\"\n";
    let e = OperatorConfig::from_toml_str(text).expect_err("not loopback, no key");
    assert!(e.to_string().contains("loopback only"), "{e}");
    // With a key file it may listen anywhere (the file is read when the source starts).
    let with_key = format!("{text}key = \"link.key\"\n");
    OperatorConfig::from_toml_str(&with_key).expect("a key lets it listen on any address");
    // The source refuses it too, whatever the configuration said.
    let udp = host_operator::UdpPoseConfig {
        listen: "0.0.0.0:0".to_owned(),
        ..Default::default()
    };
    assert!(UdpPoseSource::start(&udp, None).is_err());
    assert!(UdpPoseSource::start(&udp, Some(protocol::Key::from_bytes([1; 32]))).is_ok());
}

#[test]
fn a_key_file_that_is_unsafe_or_missing_fails_before_the_session() {
    let dir = tempfile::tempdir().expect("dir");
    let path = dir.path().join("link.key");
    std::fs::write(&path, "ab".repeat(32)).expect("write");
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o644)).expect("chmod");
    }
    let mut config = udp_config(None);
    config.teleop.udp.key = Some(path.clone());
    let e = match script_operator(config.clone(), "") {
        Err(e) => e.to_string(),
        Ok(_) => panic!("a world-readable key was accepted"),
    };
    assert!(e.contains("mode 644"), "{e}");
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).expect("chmod");
    }
    let op = script_operator(config, "").expect("a private key file");
    assert!(op.teleop_report().is_some());
}
