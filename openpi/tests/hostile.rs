//! The client and the probe against hostile servers of this test's own, over real sockets
//! on 127.0.0.1: a server that drips its reply a byte at a time, one that sends endless
//! empty continuation frames (slowly, and as a flood), a TCP connect that hangs, a slow
//! HTTP upgrade, a slow metadata frame, a server that answers twice per request, and
//! replies the client must refuse (which the probe must refuse too). Each deadline is checked to within 20 % of
//! its configured value, counted from the call.

#![allow(clippy::unwrap_used)]

mod support;

use host_core::session::{self as host, EpisodeSpec, Link};
use host_core::{EpisodeInfo, EpisodePhase, NoOperator, Reset, ZeroActor};
use openpi::client::zero_request;
use openpi::msgpack::{Dtype, NdArray, pack};
use openpi::probe::probe;
use openpi::rmpv::Value;
use openpi::{ClientConfig, OpenStage, OpenpiError, OpenpiPolicy};
use protocol::auth::hello_tag;
use protocol::framing::S1_HOST_FRAME_MAX;
use protocol::s1::{ACTION_DIMS, BUDGET, HORIZON, STATE_DIMS};
use protocol::{
    Action, ChunkRequest, ControllerMessage, EpisodeEnd, Fault, FaultKind, Hello, HelloReply,
    HostMessage, Key, Limits, LoopConfig, Nonce, Outcome, PROTOCOL_VERSION, Role,
    S1ControllerMessage, S1HostMessage, SessionKeys, State,
};
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::time::{Duration, Instant};
use support::{Step, reply_bytes, seq_of, start};
use tungstenite::Message;

/// The deadline every test sets (the reply deadline, the connect timeout or the probe's
/// timeout): long enough that a loaded machine's scheduling is well inside 20 % of it.
const DEADLINE: Duration = Duration::from_millis(1000);

fn config(url: &str) -> ClientConfig {
    ClientConfig {
        url: url.to_owned(),
        deadline_ms: DEADLINE.as_millis() as u64,
        connect_timeout_ms: DEADLINE.as_millis() as u64,
        reconnect_min_ms: 10,
        reconnect_max_ms: 20,
        ..ClientConfig::default()
    }
}

/// Asserts that `elapsed` is within 20 % of [`DEADLINE`] and says by how much.
fn assert_on_deadline(what: &str, elapsed: Duration) {
    let ratio = elapsed.as_secs_f64() / DEADLINE.as_secs_f64();
    eprintln!("{what}: ended after {elapsed:?}, {ratio:.3} of the {DEADLINE:?} deadline");
    assert!(
        (0.8..=1.2).contains(&ratio),
        "{what}: ended after {elapsed:?}, not within 20 % of {DEADLINE:?}"
    );
}

/// One websocket frame as a server sends it (unmasked).
fn frame(fin: bool, opcode: u8, payload: &[u8]) -> Vec<u8> {
    let mut out = vec![(u8::from(fin) << 7) | opcode];
    match payload.len() {
        n if n < 126 => out.push(n as u8),
        n if n < 65536 => {
            out.push(126);
            out.extend((n as u16).to_be_bytes());
        }
        n => {
            out.push(127);
            out.extend((n as u64).to_be_bytes());
        }
    }
    out.extend_from_slice(payload);
    out
}

/// Writes `bytes` one at a time, `every` apart, until done or the peer is gone.
fn drip(stream: &mut TcpStream, bytes: &[u8], every: Duration) {
    for b in bytes {
        if stream.write_all(&[*b]).is_err() {
            return;
        }
        std::thread::sleep(every);
    }
}

/// What a hostile server does on each connection, given the raw stream.
type Behaviour = fn(TcpStream);

/// A server on a free port running `behaviour` on each connection, on a thread each.
fn hostile(behaviour: Behaviour) -> String {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("ws://{}", listener.local_addr().unwrap());
    std::thread::spawn(move || {
        for stream in listener.incoming().flatten() {
            std::thread::spawn(move || behaviour(stream));
        }
    });
    url
}

/// The upgrade and `{}` as metadata, as openpi's server does them; the raw stream after.
fn upgrade(stream: TcpStream) -> Option<tungstenite::WebSocket<TcpStream>> {
    let mut ws = tungstenite::accept(stream).ok()?;
    ws.send(Message::Binary(pack(&Value::Map(vec![])).into()))
        .ok()?;
    Some(ws)
}

/// Reads one request (a binary message) off `ws`.
fn read_request(ws: &mut tungstenite::WebSocket<TcpStream>) -> Option<()> {
    loop {
        match ws.read().ok()? {
            Message::Binary(_) => return Some(()),
            Message::Close(_) => return None,
            _ => {}
        }
    }
}

fn good_reply() -> Vec<u8> {
    reply_bytes(&[HORIZON, ACTION_DIMS], 0.25, 8)
}

/// Upgrades, then drips each reply a byte every 20 ms (a reply of several kB takes
/// minutes).
fn dripping_reply(stream: TcpStream) {
    let Some(mut ws) = upgrade(stream) else {
        return;
    };
    while read_request(&mut ws).is_some() {
        let bytes = frame(true, 2, &good_reply());
        drip(ws.get_mut(), &bytes, Duration::from_millis(20));
    }
}

#[test]
fn a_dripping_reply_is_late_at_the_deadline() {
    let url = hostile(dripping_reply);
    let mut policy = OpenpiPolicy::new(config(&url)).unwrap();
    policy.connect().unwrap();
    let started = Instant::now();
    let e = policy.try_infer(&zero_request()).unwrap_err();
    assert_on_deadline("dripping reply", started.elapsed());
    assert!(
        matches!(e, OpenpiError::Late { deadline_ms: 1000 }),
        "{e:?}"
    );
    assert_eq!(policy.counters().late, 1);
}

#[test]
fn the_probe_gives_up_a_dripping_reply_at_its_timeout() {
    let url = hostile(dripping_reply);
    let started = Instant::now();
    let e = probe(&config(&url), 3, None, DEADLINE).unwrap_err();
    // The connection opened at once; the reply's timeout ended the probe.
    assert_on_deadline("probe, dripping reply", started.elapsed());
    assert!(
        matches!(e, OpenpiError::Late { deadline_ms: 1000 }),
        "{e:?}"
    );
}

/// Upgrades, then answers the first request with the first frame of a message and empty
/// continuation frames, one every 25 ms, never the last.
fn slow_continuations(stream: TcpStream) {
    let Some(mut ws) = upgrade(stream) else {
        return;
    };
    if read_request(&mut ws).is_none() {
        return;
    }
    let raw = ws.get_mut();
    if raw.write_all(&frame(false, 2, &[0x80])).is_err() {
        return;
    }
    loop {
        std::thread::sleep(Duration::from_millis(25));
        if raw.write_all(&frame(false, 0, &[])).is_err() {
            return;
        }
    }
}

/// As [`slow_continuations`], as fast as the socket takes them.
fn continuation_flood(stream: TcpStream) {
    let Some(mut ws) = upgrade(stream) else {
        return;
    };
    if read_request(&mut ws).is_none() {
        return;
    }
    let raw = ws.get_mut();
    let mut burst = frame(false, 2, &[0x80]);
    while raw.write_all(&burst).is_ok() {
        burst = frame(false, 0, &[]).repeat(256);
    }
}

#[test]
fn endless_empty_continuation_frames_end_at_the_deadline_or_the_fragment_cap() {
    // Slowly: some 40 frames, under the cap; the deadline ends the reply.
    let url = hostile(slow_continuations);
    let mut policy = OpenpiPolicy::new(config(&url)).unwrap();
    policy.connect().unwrap();
    let started = Instant::now();
    let e = policy.try_infer(&zero_request()).unwrap_err();
    assert_on_deadline("slow empty continuation frames", started.elapsed());
    assert!(matches!(e, OpenpiError::Late { .. }), "{e:?}");

    // A flood: the cap on fragments ends it long before the deadline.
    let url = hostile(continuation_flood);
    let mut policy = OpenpiPolicy::new(config(&url)).unwrap();
    policy.connect().unwrap();
    let started = Instant::now();
    let e = policy.try_infer(&zero_request()).unwrap_err();
    let elapsed = started.elapsed();
    assert!(
        matches!(
            e,
            OpenpiError::TooFragmented {
                max: openpi::stream::MAX_FRAGMENTS
            }
        ),
        "{e:?}"
    );
    assert!(elapsed < DEADLINE / 2, "{elapsed:?}");
    assert!(matches!(
        host_core::PolicyError::from(e),
        host_core::PolicyError::BadReply(_)
    ));
    assert_eq!(policy.counters().connection_losses, 1);
}

#[test]
fn a_tcp_connect_that_hangs_ends_at_the_connect_timeout() {
    // A listener that never accepts: once its queue is full, the kernel drops further
    // connection attempts, which then hang.
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    let mut queued = Vec::new();
    while let Ok(s) = TcpStream::connect_timeout(&addr, Duration::from_millis(200)) {
        queued.push(s);
        assert!(queued.len() < 70_000, "the listen queue never filled");
    }
    let mut policy = OpenpiPolicy::new(config(&format!("ws://{addr}"))).unwrap();
    let started = Instant::now();
    let e = policy.connect().unwrap_err();
    assert_on_deadline("TCP connect into a full listen queue", started.elapsed());
    assert!(
        matches!(
            e,
            OpenpiError::OpenTimeout {
                stage: OpenStage::Tcp,
                ..
            }
        ),
        "{e:?}"
    );
    drop(queued);
}

/// Reads the HTTP upgrade request, then drips the response a byte every 50 ms.
fn slow_upgrade(mut stream: TcpStream) {
    let mut head = Vec::new();
    let mut byte = [0u8; 1];
    while !head.ends_with(b"\r\n\r\n") {
        if stream.read_exact(&mut byte).is_err() {
            return;
        }
        head.push(byte[0]);
    }
    let text = String::from_utf8_lossy(&head).into_owned();
    let key = text
        .lines()
        .find_map(|l| l.strip_prefix("Sec-WebSocket-Key: "))
        .unwrap_or_default()
        .trim()
        .to_owned();
    let accept = tungstenite::handshake::derive_accept_key(key.as_bytes());
    let response = format!(
        "HTTP/1.1 101 Switching Protocols\r\nConnection: Upgrade\r\nUpgrade: websocket\r\n\
         Sec-WebSocket-Accept: {accept}\r\n\r\n"
    );
    drip(&mut stream, response.as_bytes(), Duration::from_millis(50));
}

#[test]
fn a_slow_http_upgrade_ends_at_the_connect_timeout() {
    let url = hostile(slow_upgrade);
    let mut policy = OpenpiPolicy::new(config(&url)).unwrap();
    let started = Instant::now();
    let e = policy.connect().unwrap_err();
    assert_on_deadline("slow HTTP upgrade", started.elapsed());
    assert!(
        matches!(
            e,
            OpenpiError::OpenTimeout {
                stage: OpenStage::Upgrade,
                timeout_ms: 1000
            }
        ),
        "{e:?}"
    );
    assert_eq!(policy.counters().connect_failures, 1);
    // The probe opens the same way.
    let started = Instant::now();
    let e = probe(&config(&url), 1, None, DEADLINE).unwrap_err();
    assert_on_deadline("probe, slow HTTP upgrade", started.elapsed());
    assert!(matches!(e, OpenpiError::OpenTimeout { .. }), "{e:?}");
}

/// Upgrades, then drips the metadata frame a byte every 50 ms.
fn slow_metadata(stream: TcpStream) {
    let Ok(mut ws) = tungstenite::accept(stream) else {
        return;
    };
    let metadata = pack(&Value::Map(vec![(
        Value::from("name"),
        Value::from("x".repeat(64)),
    )]));
    drip(
        ws.get_mut(),
        &frame(true, 2, &metadata),
        Duration::from_millis(50),
    );
}

#[test]
fn a_slow_metadata_frame_ends_at_the_connect_timeout() {
    let url = hostile(slow_metadata);
    let mut policy = OpenpiPolicy::new(config(&url)).unwrap();
    let started = Instant::now();
    let e = policy.connect().unwrap_err();
    assert_on_deadline("slow metadata frame", started.elapsed());
    assert!(
        matches!(
            e,
            OpenpiError::OpenTimeout {
                stage: OpenStage::Metadata,
                ..
            }
        ),
        "{e:?}"
    );
    // A request's reconnection gets at most what is left of its deadline.
    std::thread::sleep(Duration::from_millis(30));
    let started = Instant::now();
    let e = policy.try_infer(&zero_request()).unwrap_err();
    assert_on_deadline(
        "request reconnecting to a slow metadata frame",
        started.elapsed(),
    );
    assert!(matches!(e, OpenpiError::OpenTimeout { .. }), "{e:?}");
}

/// Each reply's actions hold its request's seq, and the server answers every request
/// twice; with `echo`, each reply also carries its request's `s1/seq` (as this crate's
/// server sends it).
fn twice(echo: bool) -> support::Peer {
    start(
        Value::Map(vec![]),
        Box::new(move |_, r| {
            let seq = seq_of(r);
            let mut fields = support::reply(&[HORIZON, ACTION_DIMS], seq as f32, 8);
            if echo {
                fields.push((Value::from("s1/seq"), Value::from(seq)));
            }
            Step::Twice(pack(&Value::Map(fields)))
        }),
    )
}

fn request(seq: u32) -> protocol::S1ChunkRequest {
    let mut r = zero_request();
    r.seq = seq;
    r.frame = seq * BUDGET as u32;
    r
}

/// Requests 0..12, 30 ms apart (a session's requests come the budget apart); the chunks
/// used, as (request, the seq the reply was made for).
fn run_against(peer: &support::Peer) -> (Vec<(u32, f32)>, openpi::Counters) {
    let mut policy = OpenpiPolicy::new(config(&peer.url())).unwrap();
    let mut used = Vec::new();
    for seq in 0..12 {
        match policy.try_infer(&request(seq)) {
            Ok(inference) => used.push((seq, inference.reference.frames[HORIZON - 1].0[0])),
            Err(e) => assert!(
                matches!(e, OpenpiError::OutOfStep | OpenpiError::Backoff { .. }),
                "{e:?}"
            ),
        }
        std::thread::sleep(Duration::from_millis(30));
    }
    (used, policy.counters())
}

#[test]
fn a_server_answering_twice_is_out_of_step_and_no_stale_chunk_is_used() {
    // Replies that echo their request: every extra one is refused, wherever it lands.
    let (used, c) = run_against(&twice(true));
    assert!(!used.is_empty());
    for (seq, made_for) in &used {
        assert_eq!(*made_for, *seq as f32, "request {seq} used another's reply");
    }
    assert!(c.out_of_step >= 3, "{c:?}");
    assert_eq!(c.out_of_step, c.connection_losses, "{c:?}");

    // Without the echo (openpi's stock server), replies are matched by order: an extra
    // reply that is there before the next request is sent is refused; one that comes
    // after it cannot be told from that request's reply. The shift never goes on
    // silently: within a few requests a reply is one too many, and the connection is
    // dropped.
    let (used, c) = run_against(&twice(false));
    let stale = used.iter().filter(|(seq, v)| *v != *seq as f32).count();
    eprintln!("without the echo: {c:?}, {stale} stale chunks used");
    assert!(c.out_of_step >= 3, "{c:?}");
    assert_eq!(c.out_of_step, c.connection_losses, "{c:?}");

    // The probe refuses both.
    for echo in [true, false] {
        let e = probe(&config(&twice(echo).url()), 3, None, DEADLINE).unwrap_err();
        assert!(matches!(e, OpenpiError::OutOfStep), "echo {echo}: {e:?}");
    }
}

/// A peer whose every reply is `bytes`.
fn always(bytes: Vec<u8>) -> support::Peer {
    start(
        Value::Map(vec![]),
        Box::new(move |_, _| Step::Binary(bytes.clone())),
    )
}

fn actions_reply(actions: NdArray) -> Vec<u8> {
    pack(&Value::Map(vec![(
        Value::from("actions"),
        actions.to_value(),
    )]))
}

#[test]
fn the_probe_refuses_what_the_client_refuses() {
    let f32s = |shape: Vec<usize>, x: f32| {
        let n = shape.iter().product();
        NdArray::from_f32(shape, &vec![x; n]).unwrap()
    };
    let mut token_3e38 = support::reply(&[HORIZON, ACTION_DIMS], 0.0, 0);
    token_3e38.push((
        Value::from("rl_token"),
        NdArray::from_f32(vec![4], &[0.0, 3.0e38, 0.0, 0.0])
            .unwrap()
            .to_value(),
    ));
    type Case = (&'static str, Vec<u8>, fn(&OpenpiError) -> bool);
    let cases: Vec<Case> = vec![
        (
            "NaN actions",
            actions_reply(f32s(vec![HORIZON, ACTION_DIMS], f32::NAN)),
            |e| matches!(e, OpenpiError::NonFinite { .. }),
        ),
        (
            "+inf actions",
            actions_reply(f32s(vec![HORIZON, ACTION_DIMS], f32::INFINITY)),
            |e| matches!(e, OpenpiError::NonFinite { .. }),
        ),
        (
            "-inf actions",
            actions_reply(f32s(vec![HORIZON, ACTION_DIMS], f32::NEG_INFINITY)),
            |e| matches!(e, OpenpiError::NonFinite { .. }),
        ),
        (
            "shape [10, 7]",
            actions_reply(f32s(vec![10, 7], 0.0)),
            |e| matches!(e, OpenpiError::WrongShape { .. }),
        ),
        (
            "shape [32, 31, 2]",
            actions_reply(f32s(vec![HORIZON, ACTION_DIMS, 2], 0.0)),
            |e| matches!(e, OpenpiError::WrongShape { .. }),
        ),
        (
            "shape [0, 31]",
            actions_reply(f32s(vec![0, ACTION_DIMS], 0.0)),
            |e| matches!(e, OpenpiError::WrongShape { .. }),
        ),
        (
            "int32 actions",
            actions_reply(
                NdArray::zeros(Dtype::parse("<i4").unwrap(), vec![HORIZON, ACTION_DIMS]).unwrap(),
            ),
            |e| matches!(e, OpenpiError::WrongDtype { .. }),
        ),
        (
            "actions of 3e38",
            actions_reply(f32s(vec![HORIZON, ACTION_DIMS], 3.0e38)),
            |e| matches!(e, OpenpiError::OutOfRange { limit, .. } if *limit == 1.0e3),
        ),
        (
            "a token value of 3e38",
            pack(&Value::Map(token_3e38)),
            |e| matches!(e, OpenpiError::OutOfRange { index: 1, key, .. } if key == "rl_token"),
        ),
    ];
    for (what, bytes, refused) in cases {
        // The client refuses it...
        let peer = always(bytes.clone());
        let mut policy = OpenpiPolicy::new(config(&peer.url())).unwrap();
        let e = policy.try_infer(&zero_request()).unwrap_err();
        assert!(refused(&e), "client, {what}: {e:?}");
        // ...and so does the probe, with the same error.
        let peer = always(bytes);
        let p = probe(&config(&peer.url()), 2, None, DEADLINE).unwrap_err();
        assert_eq!(p, e, "probe, {what}");
    }
    // A good server passes.
    let peer = always(good_reply());
    let report = probe(&config(&peer.url()), 2, None, DEADLINE).unwrap();
    assert_eq!(
        (report.action_shape, report.rl_token_dims),
        (vec![HORIZON, ACTION_DIMS], 8)
    );
}

#[test]
fn the_probe_refuses_a_token_whose_width_changes() {
    let peer = start(
        Value::Map(vec![]),
        Box::new(|i, _| Step::Binary(reply_bytes(&[HORIZON, ACTION_DIMS], 0.0, 8 + i))),
    );
    let e = probe(&config(&peer.url()), 2, None, DEADLINE).unwrap_err();
    assert!(
        matches!(e, OpenpiError::WrongShape { ref key, .. } if key == "rl_token"),
        "{e:?}"
    );
}

fn limits() -> Limits<ACTION_DIMS> {
    Limits {
        position_min: Action([-10.0; ACTION_DIMS]),
        position_max: Action([10.0; ACTION_DIMS]),
        velocity_max: Action([10.0; ACTION_DIMS]),
        acceleration_max: Action([1000.0; ACTION_DIMS]),
        jerk_max: Action([100_000.0; ACTION_DIMS]),
    }
}

/// A controller's side of the link, handshaken with the public key.
fn controller(addr: SocketAddr) -> (Link<S1HostMessage, S1_HOST_FRAME_MAX>, SessionKeys) {
    let mut link = Link::new(TcpStream::connect(addr).unwrap()).unwrap();
    let hello = Hello {
        version: PROTOCOL_VERSION,
        config: LoopConfig::S1,
        limits: limits(),
        nonce: Nonce([7; 16]),
    };
    let msg: S1ControllerMessage = ControllerMessage::Hello(hello);
    link.send(&msg).unwrap();
    let nonce = match link.recv_timeout(Duration::from_secs(10)).unwrap() {
        Some(HostMessage::HelloReply(HelloReply::Accepted { nonce, .. })) => nonce,
        other => panic!("{other:?}"),
    };
    let tag = hello_tag(&Key::PUBLIC, Role::Controller, &hello, &nonce);
    let auth: S1ControllerMessage = ControllerMessage::Auth(tag);
    link.send(&auth).unwrap();
    assert!(matches!(
        link.recv_timeout(Duration::from_secs(10)).unwrap(),
        Some(HostMessage::Auth(_))
    ));
    let keys = SessionKeys::new(&Key::PUBLIC, Role::Controller, &hello.nonce, &nonce);
    link.authenticate(keys.clone());
    (link, keys)
}

#[test]
fn the_host_answers_the_controllers_safe_stop_while_a_dripping_reply_is_out() {
    let url = hostile(dripping_reply);
    let mut cfg = config(&url);
    // A long deadline, so the episode can only end early if the host reads its link
    // while the request is out.
    cfg.deadline_ms = 5000;
    let mut policy = OpenpiPolicy::new(cfg).unwrap();
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    let robot = std::thread::spawn(move || {
        let (mut link, _) = controller(addr);
        loop {
            match link.recv_timeout(Duration::from_secs(10)).unwrap() {
                Some(HostMessage::EpisodeStart(_)) => break,
                Some(_) => {}
                None => panic!("no EpisodeStart"),
            }
        }
        let request: S1ControllerMessage = ControllerMessage::ChunkRequest(ChunkRequest {
            episode: 1,
            seq: 0,
            frame: 0,
            state: State([0.0; STATE_DIMS]),
            committed: [Action::ZERO; BUDGET],
        });
        link.send(&request).unwrap();
        let asked = Instant::now();
        // No chunk comes: the tail of the hold runs out, a safe stop.
        std::thread::sleep(Duration::from_millis(200));
        let frame = 2 * BUDGET as u32;
        let fault: S1ControllerMessage = ControllerMessage::Fault(Fault {
            episode: 1,
            frame,
            kind: FaultKind::TailExhausted,
        });
        link.send(&fault).unwrap();
        let end: S1ControllerMessage = ControllerMessage::EpisodeEnd(EpisodeEnd {
            episode: 1,
            frame,
            outcome: Outcome::Aborted,
        });
        link.send(&end).unwrap();
        // Whatever the host sends next comes after it has handled the safe stop; no chunk.
        let mut chunks = 0;
        while let Some(msg) = link.recv_timeout(Duration::from_millis(500)).unwrap() {
            chunks += u32::from(matches!(msg, HostMessage::Chunk(_)));
        }
        (asked, chunks)
    });
    let mut session = host::accept(
        &listener,
        &LoopConfig::S1,
        &Key::PUBLIC,
        Duration::from_secs(10),
    )
    .unwrap();
    let spec = EpisodeSpec {
        info: EpisodeInfo {
            episode: 1,
            configuration: 0,
            seed: 1,
            phase: EpisodePhase::Online,
            reset: Reset::Nominal,
        },
        max_frames: 300,
        start_pose: None,
    };
    let summary = session
        .run_episode(&spec, &mut policy, &mut ZeroActor, &mut NoOperator)
        .unwrap();
    let ended = Instant::now();
    let (asked, chunks) = robot.join().unwrap();
    let took = ended.duration_since(asked);
    assert!(
        took < Duration::from_millis(2500),
        "the host ended the episode {took:?} after the request (the reply was due in 5 s)"
    );
    assert_eq!(summary.outcome, Outcome::Aborted);
    assert!(summary.safe_stopped());
    assert_eq!(chunks, 0);
    assert!(summary.decisions.is_empty());
    // The request was given up as late; its reply, if it ever comes, is discarded.
    assert_eq!(policy.counters().late, 1);
}
