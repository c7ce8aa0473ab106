//! The host's link against hostile peers, over real sockets on 127.0.0.1: a peer without
//! the key, a replayed, forged or unsealed frame, a silent or garbage-sending peer, a
//! second controller while one is served, and a session that drops mid-episode. Every
//! wait is bounded (a few seconds at most).

// In a test a failed unwrap is a failed test, with its location.
#![allow(clippy::unwrap_used)]

use host_core::scripted::ScriptedPolicy;
use host_core::session::{
    self, EpisodeSpec, HostError, Link, LinkError, MAX_AUTH_FAILURES, PeerCounters, ServeConfig,
    Server,
};
use host_core::{
    BasePolicy, EpisodeInfo, EpisodePhase, Inference, NoOperator, PolicyError, Reset, Submitted,
    ZeroActor,
};
use protocol::auth::hello_tag;
use protocol::framing::{S1_HOST_FRAME_MAX, encode_sealed};
use protocol::s1::{ACTION_DIMS, REGION_FRAMES, STATE_DIMS};
use protocol::{
    Action, AuthError, ChunkRequest, ControllerMessage, EpisodeEnd, HandshakeError, Hello,
    HelloReply, HostMessage, Key, Limits, LoopConfig, Nonce, Outcome, PROTOCOL_VERSION, Role,
    S1ChunkRequest, S1ControllerMessage, S1HostMessage, SessionKeys, State, encode,
};
use std::net::{SocketAddr, TcpStream};
use std::sync::atomic::AtomicBool;
use std::time::Duration;

const WAIT: Duration = Duration::from_secs(5);

type HostLink = Link<S1HostMessage, S1_HOST_FRAME_MAX>;

/// A base policy that counts what reaches it.
#[derive(Default)]
struct Counting {
    inner: ScriptedPolicy,
    seen: Vec<u32>,
}

impl BasePolicy for Counting {
    fn infer(&mut self, request: &S1ChunkRequest) -> Result<Inference, PolicyError> {
        self.seen.push(request.seq);
        self.inner.infer(request)
    }
}

fn limits() -> Limits<ACTION_DIMS> {
    let all = |x: f32| Action([x; ACTION_DIMS]);
    Limits {
        position_min: all(-3.0),
        position_max: all(3.0),
        velocity_max: all(10.0),
        acceleration_max: all(100.0),
        jerk_max: all(1000.0),
    }
}

fn spec(episode: u32) -> EpisodeSpec {
    EpisodeSpec {
        info: EpisodeInfo {
            episode,
            configuration: 0,
            seed: 1,
            phase: EpisodePhase::Online,
            reset: Reset::Nominal,
        },
        max_frames: 300,
        start_pose: None,
    }
}

fn request(episode: u32, seq: u32) -> S1ControllerMessage {
    ControllerMessage::ChunkRequest(ChunkRequest {
        episode,
        seq,
        frame: seq * REGION_FRAMES as u32,
        state: State([0.0; STATE_DIMS]),
        committed: [Action::ZERO; REGION_FRAMES],
    })
}

/// A hand-made controller: its own copy of the session keys seals frames to raw bytes, so
/// the test can replay and forge them.
struct Fake {
    link: HostLink,
    keys: Option<SessionKeys>,
}

impl Fake {
    /// Connects and runs the controller's handshake with `key`; the host's verdict.
    fn connect(addr: SocketAddr, key: &Key) -> (Self, Result<(), HandshakeError>) {
        let mut link = HostLink::new(TcpStream::connect(addr).unwrap()).unwrap();
        let hello = Hello {
            version: PROTOCOL_VERSION,
            config: LoopConfig::S1,
            limits: limits(),
            nonce: Nonce([0x11; 16]),
        };
        let msg: S1ControllerMessage = ControllerMessage::Hello(hello);
        link.send(&msg).unwrap();
        let reply = link.recv_timeout(WAIT).unwrap();
        let nonce = match reply {
            Some(HostMessage::HelloReply(HelloReply::Accepted { nonce, .. })) => nonce,
            Some(HostMessage::HelloReply(HelloReply::Rejected(e))) => {
                return (Self { link, keys: None }, Err(e));
            }
            other => panic!("{other:?}"),
        };
        let auth: S1ControllerMessage =
            ControllerMessage::Auth(hello_tag(key, Role::Controller, &hello, &nonce));
        link.send(&auth).unwrap();
        let verdict = match link.recv_timeout(WAIT).unwrap() {
            Some(HostMessage::Auth(_)) => Ok(()),
            Some(HostMessage::HelloReply(HelloReply::Rejected(e))) => Err(e),
            other => panic!("{other:?}"),
        };
        let keys = SessionKeys::new(key, Role::Controller, &hello.nonce, &nonce);
        // The link opens the host's frames; this copy seals ours.
        link.authenticate(keys.clone());
        (
            Self {
                link,
                keys: Some(keys),
            },
            verdict,
        )
    }

    /// `msg` sealed with the session keys, as raw bytes.
    fn sealed(&mut self, msg: &S1ControllerMessage) -> Vec<u8> {
        let mut out = vec![0u8; 8192];
        let n = encode_sealed(msg, &mut self.keys.as_mut().unwrap().sealer, &mut out).unwrap();
        out.truncate(n);
        out
    }

    fn send_raw(&mut self, bytes: &[u8]) {
        // The host may have closed the connection already: that is the point.
        let _ = self.link.send_raw(bytes);
    }

    /// Connects with `key` once the host is free (a host that has not yet seen the last
    /// session go refuses the next one as busy); the handshake must succeed.
    fn connect_when_free(addr: SocketAddr, key: &Key) -> Self {
        for _ in 0..100 {
            match Self::connect(addr, key) {
                (fake, Ok(())) => return fake,
                (_, Err(HandshakeError::Busy)) => std::thread::sleep(Duration::from_millis(20)),
                (_, Err(e)) => panic!("{e:?}"),
            }
        }
        panic!("the host stayed busy");
    }

    /// Ends `episode` at `frame` from the controller's side (sealed).
    fn abort(&mut self, episode: u32, frame: u32) {
        let end = self.sealed(&ControllerMessage::EpisodeEnd(EpisodeEnd {
            episode,
            frame,
            outcome: Outcome::Aborted,
        }));
        self.send_raw(&end);
    }

    /// Waits for the host's next message of `kind`.
    fn expect(&mut self, what: fn(&S1HostMessage) -> bool) -> S1HostMessage {
        loop {
            match self.link.recv_timeout(WAIT).unwrap() {
                Some(m) if what(&m) => return m,
                Some(_) => {}
                None => panic!("nothing from the host in time"),
            }
        }
    }
}

#[test]
fn a_peer_without_the_key_and_replayed_or_forged_frames_never_reach_the_pipeline() {
    let key = Key::from_bytes([0x5c; 32]);
    let mut server = Server::bind("127.0.0.1:0", LoopConfig::S1, key.clone()).unwrap();
    server.handshake_timeout = Duration::from_secs(2);
    let addr = server.local_addr().unwrap();
    let host = std::thread::spawn(move || {
        let mut session = server.next_session(WAIT).unwrap();
        let mut policy = Counting::default();
        let summary = session
            .run_episode(&spec(3), &mut policy, &mut ZeroActor, &mut NoOperator)
            .unwrap();
        (
            summary,
            policy.seen,
            session.link_counters().clone(),
            server.peers(),
        )
    });

    // No key (the public one), then a wrong key: both refused at the handshake; what they
    // send after it goes nowhere.
    for wrong in [Key::PUBLIC, Key::from_bytes([0x5d; 32])] {
        let (mut intruder, verdict) = Fake::connect(addr, &wrong);
        assert_eq!(verdict, Err(HandshakeError::Unauthenticated));
        let forged = intruder.sealed(&request(3, 0));
        intruder.send_raw(&forged);
        let mut plain = vec![0u8; 8192];
        let n = encode(&request(3, 0), &mut plain).unwrap();
        intruder.send_raw(&plain[..n]);
    }

    // The controller with the key.
    let (mut good, verdict) = Fake::connect(addr, &key);
    assert_eq!(verdict, Ok(()));
    good.expect(|m| matches!(m, HostMessage::EpisodeStart(s) if s.episode == 3));
    let first = good.sealed(&request(3, 0));
    good.send_raw(&first);
    good.expect(|m| matches!(m, HostMessage::Chunk(c) if c.seq == 0));
    // Replayed: the same bytes again.
    good.send_raw(&first);
    // Forged: a well-formed frame with a higher counter, tagged with another key.
    let mut forger = SessionKeys::new(
        &Key::PUBLIC,
        Role::Controller,
        &Nonce([0x11; 16]),
        &Nonce([0; 16]),
    );
    let mut forged = vec![0u8; 8192];
    let n = encode_sealed(&request(3, 1), &mut forger.sealer, &mut forged).unwrap();
    good.send_raw(&forged[..n]);
    // Altered: a genuine sealed frame with one payload byte changed (CRC recomputed, so
    // only the MAC can catch it).
    let genuine = good.sealed(&request(3, 1));
    let mut body = genuine.clone();
    let len = body.len() - 1;
    let decoded = cobs::decode_in_place(&mut body[..len]).unwrap();
    let mut payload = body[..decoded - 4].to_vec();
    payload[2] ^= 0x01;
    let crc = protocol::framing::crc32(&payload);
    payload.extend_from_slice(&crc.to_le_bytes());
    let mut altered = vec![0u8; payload.len() + payload.len() / 254 + 2];
    let m = cobs::encode(&payload, &mut altered);
    altered.truncate(m);
    altered.push(0);
    good.send_raw(&altered);
    // Unsealed: a plain frame after the handshake.
    let mut plain = vec![0u8; 8192];
    let n = encode(&request(3, 1), &mut plain).unwrap();
    good.send_raw(&plain[..n]);
    // The controller ends the episode (sealed, counter after the altered frame's).
    good.abort(3, REGION_FRAMES as u32);

    let (summary, seen, link, peers) = host.join().unwrap();
    assert_eq!(
        seen,
        vec![0],
        "only the genuine request reached the base policy"
    );
    assert_eq!(summary.requests.len(), 1);
    assert_eq!(summary.decisions.len(), 1);
    assert_eq!(summary.outcome, Outcome::Aborted);
    assert_eq!(link.auth_rejected, 4, "replayed, forged, altered, unsealed");
    assert!(matches!(link.last_auth_error, Some(AuthError::BadTag)));
    assert_eq!(
        peers,
        PeerCounters {
            sessions: 1,
            unauthenticated: 2,
            ..PeerCounters::default()
        }
    );
}

#[test]
fn a_replay_is_a_typed_error_with_the_counters() {
    let key = Key::from_bytes([0x33; 32]);
    let mut server = Server::bind("127.0.0.1:0", LoopConfig::S1, key.clone()).unwrap();
    let addr = server.local_addr().unwrap();
    let host = std::thread::spawn(move || {
        let mut session = server.next_session(WAIT).unwrap();
        let first = session.link().recv_timeout(WAIT).unwrap();
        let second = session
            .link()
            .recv_timeout(Duration::from_millis(300))
            .unwrap();
        (first, second, session.link_counters().clone())
    });
    let (mut good, verdict) = Fake::connect(addr, &key);
    assert_eq!(verdict, Ok(()));
    let frame = good.sealed(&request(1, 0));
    good.send_raw(&frame);
    good.send_raw(&frame);
    let (first, second, link) = host.join().unwrap();
    assert_eq!(first, Some(request(1, 0)));
    assert_eq!(second, None);
    assert_eq!(link.auth_rejected, 1);
    assert_eq!(
        link.last_auth_error,
        Some(AuthError::Replayed {
            counter: 1,
            last: 1
        })
    );
}

/// A free port on loopback (bound and released; `serve` binds it again at once).
fn free_port() -> SocketAddr {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
}

fn connect_retrying(addr: SocketAddr) -> TcpStream {
    for _ in 0..200 {
        if let Ok(s) = TcpStream::connect(addr) {
            return s;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    panic!("no server at {addr}");
}

#[test]
fn the_server_outlives_silent_garbage_busy_and_lost_peers() {
    let addr = free_port();
    let config = ServeConfig {
        listen: addr.to_string(),
        loop_config: LoopConfig::S1,
        episodes: vec![spec(1)],
        accept_timeout: WAIT,
        key: Key::PUBLIC,
        handshake_timeout: session::HANDSHAKE_TIMEOUT,
    };
    let host = std::thread::spawn(move || {
        let mut policy = Counting::default();
        let report = session::serve(
            &config,
            &mut policy,
            &mut ZeroActor,
            &mut NoOperator,
            &AtomicBool::new(false),
        )
        .unwrap();
        (report, policy.seen)
    });
    // Silent: connects and sends nothing. Its handshake runs beside the others, so it
    // delays nobody; when the session starts it is turned away as busy.
    let silent = connect_retrying(addr);
    // Garbage instead of a Hello.
    {
        let mut garbage = HostLink::new(connect_retrying(addr)).unwrap();
        garbage
            .send_raw(&[0x05, 0x01, 0x02, 0x03, 0x04, 0x00])
            .unwrap();
        let mut plain = vec![0u8; 8192];
        let n = encode(&request(1, 0), &mut plain).unwrap();
        garbage.send_raw(&plain[..n]).unwrap();
    }
    // A controller that starts the episode and then drops the connection.
    let (mut lost, verdict) = Fake::connect(addr, &Key::PUBLIC);
    assert_eq!(verdict, Ok(()));
    lost.expect(|m| matches!(m, HostMessage::EpisodeStart(_)));
    // A second controller meanwhile: refused as busy, with a reply, not a reset.
    let (_, busy) = Fake::connect(addr, &Key::PUBLIC);
    assert_eq!(busy, Err(HandshakeError::Busy));
    let frame = lost.sealed(&request(1, 0));
    lost.send_raw(&frame);
    lost.expect(|m| matches!(m, HostMessage::Chunk(_)));
    drop(lost);
    // The next controller gets the episode again, from its start (until the host has seen
    // the connection go, it may still be refused as busy).
    let mut next = Fake::connect_when_free(addr, &Key::PUBLIC);
    next.expect(|m| matches!(m, HostMessage::EpisodeStart(s) if s.episode == 1));
    let frame = next.sealed(&request(1, 0));
    next.send_raw(&frame);
    next.abort(1, 0);
    let (report, seen) = host.join().unwrap();
    // The silent peer got the busy refusal when the first session started.
    let mut reply = HostLink::new(silent).unwrap();
    assert!(matches!(
        reply.recv_timeout(WAIT).unwrap(),
        Some(HostMessage::HelloReply(HelloReply::Rejected(
            HandshakeError::Busy
        )))
    ));
    assert_eq!(report.episodes.len(), 1);
    assert_eq!(report.episodes[0].requests.len(), 1);
    assert_eq!(seen, vec![0, 0], "once per session");
    // The silent peer and the second controller at least.
    assert!(report.peers.busy >= 2, "{:?}", report.peers);
    assert_eq!(
        report.peers,
        PeerCounters {
            sessions: 2,
            refused: 1,
            unauthenticated: 0,
            busy: report.peers.busy,
            lost: 1,
            forged: 0,
            evicted: 0,
        }
    );
}

#[test]
fn bad_values_and_out_of_sequence_steps_are_refused_at_the_boundary() {
    use host_core::session::PeerValueError;
    use protocol::{ClampCounts, ExecReport, ReportFlags};
    let key = Key::from_bytes([0x21; 32]);
    let mut server = Server::bind("127.0.0.1:0", LoopConfig::S1, key.clone()).unwrap();
    let addr = server.local_addr().unwrap();
    let host = std::thread::spawn(move || {
        let mut session = server.next_session(WAIT).unwrap();
        let mut policy = Counting::default();
        let summary = session
            .run_episode(&spec(2), &mut policy, &mut ZeroActor, &mut NoOperator)
            .unwrap();
        (summary, policy.seen)
    });
    let (mut good, verdict) = Fake::connect(addr, &key);
    assert_eq!(verdict, Ok(()));
    good.expect(|m| matches!(m, HostMessage::EpisodeStart(_)));
    let with = |f: fn(&mut S1ChunkRequest)| {
        let ControllerMessage::ChunkRequest(mut r) = request(2, 0) else {
            unreachable!()
        };
        f(&mut r);
        ControllerMessage::ChunkRequest(r)
    };
    let report = |seq: u32, x: f32| {
        ControllerMessage::ExecReport(ExecReport {
            episode: 2,
            seq,
            issued: [Action([x; ACTION_DIMS]); REGION_FRAMES],
            clamps: ClampCounts::default(),
            flags: ReportFlags::default(),
        })
    };
    let bad: [S1ControllerMessage; 6] = [
        with(|r| r.state.0[4] = f32::NAN),
        with(|r| r.state.0[0] = f32::INFINITY),
        with(|r| r.committed[1].0[3] = 1.0e9),
        with(|r| r.seq = 5),
        with(|r| r.frame = 7),
        // A report before its request.
        report(0, 0.0),
    ];
    for msg in &bad {
        let frame = good.sealed(msg);
        good.send_raw(&frame);
    }
    for msg in [
        request(2, 0),
        request(2, 0),
        report(0, f32::NAN),
        request(2, 1),
        report(0, 0.5),
        report(0, 0.5),
        ControllerMessage::EpisodeEnd(EpisodeEnd {
            episode: 2,
            frame: 2 * REGION_FRAMES as u32,
            outcome: Outcome::Aborted,
        }),
    ] {
        let frame = good.sealed(&msg);
        good.send_raw(&frame);
    }
    let (summary, seen) = host.join().unwrap();
    assert_eq!(
        seen,
        vec![0, 1],
        "only the two good requests reached the base policy"
    );
    assert_eq!(summary.requests.len(), 2);
    assert_eq!(summary.decisions.len(), 2);
    assert_eq!(summary.rejected_requests, 6);
    assert_eq!(summary.reports.len(), 1);
    assert_eq!(summary.reports[0].issued[0].0[0], 0.5);
    assert_eq!(summary.rejected_reports, 3);
    assert_eq!(
        summary.last_rejection,
        Some(PeerValueError::Sequence {
            expected: 1,
            got: 0
        })
    );
}

/// A frame sealed with keys the host never agreed to (a forger's), as raw bytes.
fn forged(msg: &S1ControllerMessage) -> Vec<u8> {
    let mut forger = SessionKeys::new(
        &Key::from_bytes([0x77; 32]),
        Role::Controller,
        &Nonce([0x11; 16]),
        &Nonce([0; 16]),
    );
    let mut out = vec![0u8; 8192];
    let n = encode_sealed(msg, &mut forger.sealer, &mut out).unwrap();
    out.truncate(n);
    out
}

#[test]
fn a_peer_that_keeps_forging_is_disconnected_after_the_bound_and_the_next_one_is_served() {
    let key = Key::from_bytes([0x42; 32]);
    let addr = free_port();
    let config = ServeConfig {
        listen: addr.to_string(),
        loop_config: LoopConfig::S1,
        episodes: vec![spec(4)],
        accept_timeout: WAIT,
        key: key.clone(),
        handshake_timeout: session::HANDSHAKE_TIMEOUT,
    };
    let host = std::thread::spawn(move || {
        let mut policy = Counting::default();
        let report = session::serve(
            &config,
            &mut policy,
            &mut ZeroActor,
            &mut NoOperator,
            &AtomicBool::new(false),
        )
        .unwrap();
        (report, policy.seen)
    });
    // A session with the key, then a stream of forged frames on it: one below the bound
    // keeps the session, the one that reaches it ends the session.
    drop(connect_retrying(addr));
    let mut forger = Fake::connect_when_free(addr, &key);
    forger.expect(|m| matches!(m, HostMessage::EpisodeStart(s) if s.episode == 4));
    let genuine = forger.sealed(&request(4, 0));
    forger.send_raw(&genuine);
    forger.expect(|m| matches!(m, HostMessage::Chunk(c) if c.seq == 0));
    for _ in 0..MAX_AUTH_FAILURES {
        forger.send_raw(&forged(&request(4, 1)));
    }
    // Sent after the bound: a genuine frame is not read any more.
    let late = forger.sealed(&request(4, 1));
    forger.send_raw(&late);
    // The host shuts the connection: the fake sees it closed within the wait.
    let deadline = std::time::Instant::now() + WAIT;
    loop {
        match forger.link.recv_timeout(Duration::from_millis(50)) {
            Err(LinkError::Closed) => break,
            Err(e) => panic!("{e}"),
            Ok(_) => assert!(
                std::time::Instant::now() < deadline,
                "the host kept the forging peer"
            ),
        }
    }
    // The next controller gets the episode from its start and ends it.
    let mut next = Fake::connect_when_free(addr, &key);
    next.expect(|m| matches!(m, HostMessage::EpisodeStart(s) if s.episode == 4));
    let frame = next.sealed(&request(4, 0));
    next.send_raw(&frame);
    next.abort(4, 0);
    let (report, seen) = host.join().unwrap();
    assert_eq!(
        seen,
        vec![0, 0],
        "the forged frames and the late one went nowhere"
    );
    assert_eq!(report.episodes.len(), 1);
    assert_eq!(report.episodes[0].requests.len(), 1);
    assert_eq!(report.peers.forged, 1, "{:?}", report.peers);
    assert_eq!(report.peers.lost, 1, "{:?}", report.peers);
    assert_eq!(report.peers.sessions, 2, "{:?}", report.peers);
    assert_eq!(
        report.link.auth_rejected, MAX_AUTH_FAILURES,
        "counting stops at the bound"
    );
}

#[test]
fn forged_frames_below_the_bound_keep_the_session_and_the_bound_is_a_typed_error() {
    let key = Key::from_bytes([0x43; 32]);
    let mut server = Server::bind("127.0.0.1:0", LoopConfig::S1, key.clone()).unwrap();
    let addr = server.local_addr().unwrap();
    let host = std::thread::spawn(move || {
        let mut session = server.next_session(WAIT).unwrap();
        let mut got = Vec::new();
        let error = loop {
            match session.link().recv_timeout(WAIT) {
                Ok(Some(m)) => got.push(m),
                Ok(None) => panic!("nothing in time"),
                Err(e) => break e,
            }
        };
        let counters = session.link_counters().clone();
        // Every later call says the same; sending fails too.
        let again = session.link().try_recv();
        let send = session.link().send(&S1HostMessage::EpisodeEnd(EpisodeEnd {
            episode: 1,
            frame: 0,
            outcome: Outcome::Aborted,
        }));
        let err = HostError::Link(error);
        assert!(err.is_peer_fault());
        (got, err, counters, again, send)
    });
    let (mut good, verdict) = Fake::connect(addr, &key);
    assert_eq!(verdict, Ok(()));
    // Forged frames interleaved with genuine ones: the genuine ones are delivered until
    // the total reaches the bound.
    for i in 0..MAX_AUTH_FAILURES - 1 {
        good.send_raw(&forged(&request(1, 0)));
        let frame = good.sealed(&request(1, i as u32));
        good.send_raw(&frame);
    }
    good.send_raw(&forged(&request(1, 0)));
    let frame = good.sealed(&request(1, 99));
    good.send_raw(&frame);
    let (got, err, counters, again, send) = host.join().unwrap();
    assert_eq!(got.len() as u64, MAX_AUTH_FAILURES - 1, "{got:?}");
    assert!(!got.contains(&request(1, 99)));
    assert!(
        matches!(err, HostError::Link(LinkError::Forged { rejected }) if rejected == MAX_AUTH_FAILURES),
        "{err:?}"
    );
    assert_eq!(counters.auth_rejected, MAX_AUTH_FAILURES);
    assert!(matches!(again, Err(LinkError::Forged { .. })), "{again:?}");
    assert!(matches!(send, Err(LinkError::Forged { .. })), "{send:?}");
}

#[test]
fn fifty_idle_sockets_do_not_delay_the_controllers_handshake() {
    const IDLE: usize = 50;
    let key = Key::from_bytes([0x42; 32]);
    let mut server = Server::bind("127.0.0.1:0", LoopConfig::S1, key.clone()).unwrap();
    let deadline = Duration::from_secs(4);
    server.handshake_timeout = deadline;
    let max = server.max_handshakes;
    let addr = server.local_addr().unwrap();
    let host = std::thread::spawn(move || {
        // The baseline: a controller alone.
        let first = server.next_session(WAIT).unwrap();
        drop(first);
        // Then one behind the idle sockets.
        let second = server.next_session(Duration::from_secs(30)).unwrap();
        drop(second);
        server.peers()
    });
    let started = std::time::Instant::now();
    let (_, alone) = Fake::connect(addr, &key);
    let baseline = started.elapsed();
    assert_eq!(alone, Ok(()));
    // The host drops the first session at once and waits for the next controller.
    std::thread::sleep(Duration::from_millis(50));
    // Fifty sockets that never send a byte, and a few that drip half a Hello, one byte
    // every 100 ms.
    let idle: Vec<TcpStream> = (0..IDLE).map(|_| connect_retrying(addr)).collect();
    let drip = std::thread::spawn(move || {
        let mut drippers: Vec<TcpStream> = (0..5).map(|_| connect_retrying(addr)).collect();
        for _ in 0..20 {
            for d in &mut drippers {
                let _ = std::io::Write::write_all(d, &[0x42]);
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        drippers
    });
    std::thread::sleep(Duration::from_millis(100));
    let started = std::time::Instant::now();
    let mut verdict = Fake::connect(addr, &key).1;
    // The first session may not be gone yet on a slow machine.
    while verdict == Err(HandshakeError::Busy) {
        std::thread::sleep(Duration::from_millis(20));
        verdict = Fake::connect(addr, &key).1;
    }
    let behind_idle = started.elapsed();
    assert_eq!(verdict, Ok(()));
    eprintln!(
        "handshake alone {baseline:?}, behind {IDLE} idle and 5 dripping sockets {behind_idle:?}"
    );
    // One after another, the idle sockets would have cost a handshake deadline each.
    assert!(
        behind_idle < deadline / 2,
        "the controller's handshake took {behind_idle:?} behind idle sockets (alone: \
         {baseline:?})"
    );
    let peers = host.join().unwrap();
    drop(idle);
    drop(drip.join().unwrap());
    assert_eq!(peers.sessions, 2, "{peers:?}");
    // At most `max` in flight: the rest were pushed out for newer connections, and those
    // in flight when the session started were turned away as busy.
    assert!(
        peers.evicted >= (IDLE + 1 - max) as u64,
        "{peers:?} with at most {max} in flight"
    );
    assert!(peers.busy >= 1, "{peers:?}");
}

/// A policy server's client in miniature: each request is out for `delay` before its
/// answer comes, through `submit` and `poll` (as `openpi::OpenpiPolicy` does it).
struct Slow {
    delay: Duration,
    out: Option<(S1ChunkRequest, std::time::Instant)>,
    inner: ScriptedPolicy,
    submitted: Vec<u32>,
    abandoned: u32,
}

impl BasePolicy for Slow {
    fn infer(&mut self, request: &S1ChunkRequest) -> Result<Inference, PolicyError> {
        std::thread::sleep(self.delay);
        self.inner.infer(request)
    }
    fn submit(&mut self, request: &S1ChunkRequest) -> Submitted {
        self.submitted.push(request.seq);
        self.out = Some((*request, std::time::Instant::now()));
        Submitted::Pending
    }
    fn poll(&mut self) -> Option<Result<Inference, PolicyError>> {
        let (request, at) = self.out?;
        if at.elapsed() < self.delay {
            return None;
        }
        self.out = None;
        Some(self.inner.infer(&request))
    }
    fn abandon(&mut self) {
        self.out = None;
        self.abandoned += 1;
    }
}

#[test]
fn the_controllers_fault_and_safe_stop_are_handled_while_a_request_is_out() {
    let key = Key::from_bytes([0x37; 32]);
    let mut server = Server::bind("127.0.0.1:0", LoopConfig::S1, key.clone()).unwrap();
    let addr = server.local_addr().unwrap();
    let out_for = Duration::from_secs(5);
    let host = std::thread::spawn(move || {
        let mut session = server.next_session(WAIT).unwrap();
        let mut policy = Slow {
            delay: out_for,
            out: None,
            inner: ScriptedPolicy::default(),
            submitted: Vec::new(),
            abandoned: 0,
        };
        let summary = session
            .run_episode(&spec(4), &mut policy, &mut ZeroActor, &mut NoOperator)
            .unwrap();
        (summary, policy.submitted, policy.abandoned)
    });
    let (mut controller, verdict) = Fake::connect(addr, &key);
    assert_eq!(verdict, Ok(()));
    controller.expect(|m| matches!(m, HostMessage::EpisodeStart(s) if s.episode == 4));
    let asked = std::time::Instant::now();
    let first = controller.sealed(&request(4, 0));
    controller.send_raw(&first);
    // The chunk does not come; the controller runs its tail, then safe-stops.
    std::thread::sleep(Duration::from_millis(100));
    let second = controller.sealed(&request(4, 1));
    controller.send_raw(&second);
    let fault = controller.sealed(&ControllerMessage::Fault(protocol::Fault {
        episode: 4,
        frame: 2 * REGION_FRAMES as u32,
        kind: protocol::FaultKind::TailExhausted,
    }));
    controller.send_raw(&fault);
    controller.abort(4, 2 * REGION_FRAMES as u32);
    let (summary, submitted, abandoned) = host.join().unwrap();
    let took = asked.elapsed();
    // Ended by the controller's safe stop, not by the policy's answer.
    assert!(
        took < out_for / 2,
        "the episode ended {took:?} after the request; the policy was out for {out_for:?}"
    );
    assert_eq!(summary.outcome, Outcome::Aborted);
    assert!(summary.safe_stopped(), "{:?}", summary.faults);
    assert!(summary.controller_end.is_some());
    assert_eq!(summary.requests.len(), 2, "both requests were read");
    // The second request waited its turn behind the first, which was given up.
    assert_eq!(submitted, vec![0]);
    assert_eq!(abandoned, 1);
    assert!(summary.decisions.is_empty() && summary.sent.is_empty());
}
