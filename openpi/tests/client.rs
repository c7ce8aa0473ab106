//! The client against a scripted peer: good replies, every kind of bad reply, deadline
//! misses, lost connections and reconnection. After each failure the next request works.

#![allow(clippy::unwrap_used)]

mod support;

use host_core::{BasePolicy, EpisodeInfo, EpisodePhase, PolicyError};
use openpi::client::zero_request;
use openpi::msgpack::{Dtype, NdArray, pack};
use openpi::rmpv::Value;
use openpi::{ClientConfig, OpenpiError, OpenpiPolicy};
use protocol::s1::{ACTION_DIMS, HORIZON, REGION_FRAMES};
use std::time::Duration;
use support::{Step, reply, reply_bytes, seq_of, start};

fn config(url: &str) -> ClientConfig {
    ClientConfig {
        url: url.to_owned(),
        deadline_ms: 150,
        connect_timeout_ms: 1000,
        reconnect_min_ms: 30,
        reconnect_max_ms: 60,
        ..ClientConfig::default()
    }
}

fn request(seq: u32) -> protocol::S1ChunkRequest {
    let mut r = zero_request();
    r.seq = seq;
    r.frame = seq * REGION_FRAMES as u32;
    for (i, a) in r.committed.iter_mut().enumerate() {
        a.0 = [i as f32 * 0.01; ACTION_DIMS];
    }
    r
}

fn good() -> Vec<u8> {
    reply_bytes(&[HORIZON, ACTION_DIMS], 0.25, 8)
}

/// A peer that answers request `i` with `bad` when `i` is 0, and well otherwise.
fn first_bad(bad: Vec<u8>) -> support::Peer {
    start(
        Value::Map(vec![]),
        Box::new(move |i, _| {
            if i == 0 {
                Step::Binary(bad.clone())
            } else {
                Step::Binary(good())
            }
        }),
    )
}

/// The first request fails as `check` says, the second succeeds on the same connection.
fn bad_then_good(bad: Vec<u8>, check: impl Fn(&OpenpiError) -> bool) -> OpenpiPolicy {
    let peer = first_bad(bad);
    let mut policy = OpenpiPolicy::new(config(&peer.url())).unwrap();
    let e = policy.try_infer(&request(0)).unwrap_err();
    assert!(check(&e), "unexpected error {e:?}");
    assert!(
        policy.try_infer(&request(1)).is_ok(),
        "{:?}",
        policy.last_error()
    );
    assert_eq!(
        policy.counters().connects,
        1,
        "a bad reply keeps the connection"
    );
    policy
}

#[test]
fn a_good_reply_becomes_the_reference_chunk_and_token() {
    let meta = Value::Map(vec![(Value::from("action_horizon"), Value::from(32))]);
    let peer = start(meta.clone(), Box::new(|_, _| Step::Binary(good())));
    let mut policy = OpenpiPolicy::new(config(&peer.url())).unwrap();
    let info = EpisodeInfo {
        episode: 4,
        configuration: 1,
        seed: 99,
        phase: EpisodePhase::Online,
        reset: host_core::Reset::Nominal,
    };
    policy.begin(&info);
    assert_eq!(policy.metadata(), Some(&meta));
    let r = request(3);
    let inference = policy.infer(&r).unwrap();
    let chunk = inference.reference;
    assert_eq!((chunk.seq, chunk.first_frame), (3, 18));
    // The committed region is kept, the rest is the reply.
    assert_eq!(chunk.frames[..REGION_FRAMES], r.committed[..]);
    assert!(
        chunk.frames[REGION_FRAMES..]
            .iter()
            .all(|f| f.0 == [0.25; ACTION_DIMS])
    );
    assert_eq!(inference.token.len(), 8);
    assert!((inference.token[3] - 0.3).abs() < 1e-6);
    assert!(inference.latency > Duration::ZERO && inference.latency < Duration::from_millis(150));
    assert_eq!(policy.server_timing().infer_ms, Some(12.5));
    assert_eq!(policy.token_dims(), Some(8));
    // The request carried the state as float32 [64] and the S1 fields.
    let sent = &peer.requests.lock().unwrap()[0];
    let Value::Map(m) = sent else { panic!() };
    let state = NdArray::from_value(openpi::msgpack::get(m, "observation/state").unwrap())
        .unwrap()
        .unwrap();
    assert_eq!((state.dtype(), state.shape()), (Dtype::F32, &[64usize][..]));
    assert_eq!(seq_of(sent), 3);
    assert_eq!(
        openpi::msgpack::get(m, "s1/seed").and_then(Value::as_u64),
        Some(99)
    );
    let c = policy.counters();
    assert_eq!((c.requests, c.ok, c.connects), (1, 1, 1));
}

#[test]
fn missing_actions_is_its_own_error() {
    let bad = pack(&Value::Map(vec![(Value::from("other"), Value::from(1))]));
    let p = bad_then_good(
        bad,
        |e| matches!(e, OpenpiError::MissingActions { key } if key == "actions"),
    );
    assert_eq!(p.counters().missing_actions, 1);
}

#[test]
fn wrong_dtype_and_non_arrays_are_refused() {
    let ints = NdArray::zeros(Dtype::parse("<i4").unwrap(), vec![HORIZON, ACTION_DIMS]).unwrap();
    let bad = pack(&Value::Map(vec![(Value::from("actions"), ints.to_value())]));
    let p = bad_then_good(
        bad,
        |e| matches!(e, OpenpiError::WrongDtype { dtype, .. } if dtype == "<i4"),
    );
    assert_eq!(p.counters().wrong_dtype, 1);

    let list = Value::Array(vec![Value::F64(0.0); 4]);
    let bad = pack(&Value::Map(vec![(Value::from("actions"), list)]));
    let p = bad_then_good(bad, |e| matches!(e, OpenpiError::NotAnArray { .. }));
    assert_eq!(p.counters().not_arrays, 1);
}

#[test]
fn a_numpy_map_whose_data_disagrees_with_its_shape_is_refused() {
    // Claims [32, 31] float32 but carries 12 bytes.
    let fields = vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(vec![0; 12])),
        (Value::Binary(b"dtype".to_vec()), Value::from("<f4")),
        (
            Value::Binary(b"shape".to_vec()),
            Value::Array(vec![Value::from(32), Value::from(31)]),
        ),
    ];
    let bad = pack(&Value::Map(vec![(
        Value::from("actions"),
        Value::Map(fields),
    )]));
    bad_then_good(bad, |e| {
        matches!(
            e,
            OpenpiError::BadArray {
                error: openpi::WireError::DataLength {
                    want: 3968,
                    got: 12,
                    ..
                },
                ..
            }
        )
    });
}

#[test]
fn wrong_shapes_are_refused() {
    for shape in [[HORIZON, ACTION_DIMS - 1], [HORIZON - 1, ACTION_DIMS]] {
        let p = bad_then_good(
            reply_bytes(&shape, 0.0, 8),
            |e| matches!(e, OpenpiError::WrongShape { key, .. } if key == "actions"),
        );
        assert_eq!(p.counters().wrong_shape, 1);
    }
    let bad = reply_bytes(&[HORIZON * ACTION_DIMS], 0.0, 8);
    bad_then_good(bad, |e| matches!(e, OpenpiError::WrongShape { .. }));
}

#[test]
fn nan_and_infinity_are_refused_in_actions_and_token() {
    for x in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let p = bad_then_good(
            reply_bytes(&[HORIZON, ACTION_DIMS], x, 8),
            |e| matches!(e, OpenpiError::NonFinite { key, .. } if key == "actions"),
        );
        assert_eq!(p.counters().non_finite, 1);
    }
    let mut m = reply(&[HORIZON, ACTION_DIMS], 0.0, 0);
    m.push((
        Value::from("rl_token"),
        NdArray::from_f32(vec![2], &[0.0, f32::NAN])
            .unwrap()
            .to_value(),
    ));
    bad_then_good(
        pack(&Value::Map(m)),
        |e| matches!(e, OpenpiError::NonFinite { key, index: 1 } if key == "rl_token"),
    );
}

#[test]
fn bytes_that_are_not_a_msgpack_map_are_malformed() {
    let p = bad_then_good(vec![0xc1, 0x00], |e| matches!(e, OpenpiError::Malformed(_)));
    assert_eq!(p.counters().malformed, 1);
    bad_then_good(pack(&Value::from(3)), |e| {
        matches!(e, OpenpiError::Malformed(_))
    });
}

#[test]
fn a_reply_without_a_token_gives_an_empty_one_but_the_width_may_not_change() {
    let peer = start(
        Value::Map(vec![]),
        Box::new(|i, _| {
            Step::Binary(reply_bytes(
                &[HORIZON, ACTION_DIMS],
                0.0,
                if i == 0 { 0 } else { 8 },
            ))
        }),
    );
    let mut policy = OpenpiPolicy::new(config(&peer.url())).unwrap();
    assert!(policy.infer(&request(0)).unwrap().token.is_empty());
    assert_eq!(policy.token_dims(), Some(0));
    let e = policy.try_infer(&request(1)).unwrap_err();
    assert!(
        matches!(e, OpenpiError::WrongShape { ref key, .. } if key == "rl_token"),
        "{e:?}"
    );
}

#[test]
fn a_fitted_token_is_padded_with_zeros_or_truncated_to_the_learners_width() {
    // Three servers: none (a stock openpi policy), a narrower and a wider token.
    for sent in [0, 10, 300] {
        let peer = start(
            Value::Map(vec![]),
            Box::new(move |_, _| Step::Binary(reply_bytes(&[HORIZON, ACTION_DIMS], 0.0, sent))),
        );
        let mut policy = OpenpiPolicy::new(config(&peer.url()))
            .unwrap()
            .with_token_width(256);
        for seq in 0..2 {
            let token = policy.infer(&request(seq)).unwrap().token;
            assert_eq!(token.len(), 256, "server sends {sent}");
            // The server's values where it sent them (`reply` sends 0.1 × i), zeros after.
            for (i, &x) in token.iter().enumerate() {
                let want = if i < sent { i as f32 * 0.1 } else { 0.0 };
                assert!((x - want).abs() < 1e-6, "server sends {sent}: [{i}] = {x}");
            }
        }
        // What the server sends is still reported as it is.
        assert_eq!(policy.token_dims(), Some(sent));
    }
}

#[test]
fn a_text_frame_carries_the_traceback_and_the_client_reconnects() {
    let peer = start(
        Value::Map(vec![]),
        Box::new(|i, _| {
            if i == 0 {
                Step::Traceback("Traceback (most recent call last):\nValueError: boom".to_owned())
            } else {
                Step::Binary(good())
            }
        }),
    );
    let mut policy = OpenpiPolicy::new(config(&peer.url())).unwrap();
    let e = policy.try_infer(&request(0)).unwrap_err();
    let OpenpiError::Server { text } = &e else {
        panic!("{e:?}")
    };
    assert!(text.contains("ValueError: boom"));
    assert!(
        matches!(PolicyError::from(e.clone()), PolicyError::Unavailable(t) if t.contains("ValueError: boom"))
    );
    // Straight after, the client is backing off; then it reconnects.
    assert!(matches!(
        policy.try_infer(&request(1)),
        Err(OpenpiError::Backoff { .. })
    ));
    std::thread::sleep(Duration::from_millis(40));
    assert!(
        policy.try_infer(&request(2)).is_ok(),
        "{:?}",
        policy.last_error()
    );
    let c = policy.counters();
    assert_eq!(
        (
            c.server_errors,
            c.connects,
            c.connection_losses,
            c.backoff_refusals
        ),
        (1, 2, 1, 1)
    );
}

#[test]
fn a_closed_socket_is_reported_and_reopened() {
    for step in [0u8, 1] {
        let peer = start(
            Value::Map(vec![]),
            Box::new(move |i, _| match (i, step) {
                (0, 0) => Step::Close(1001),
                (0, _) => Step::Drop,
                _ => Step::Binary(good()),
            }),
        );
        let mut policy = OpenpiPolicy::new(config(&peer.url())).unwrap();
        let e = policy.try_infer(&request(0)).unwrap_err();
        match step {
            0 => assert!(
                matches!(
                    e,
                    OpenpiError::Closed {
                        code: Some(1001),
                        ..
                    }
                ),
                "{e:?}"
            ),
            _ => assert!(
                matches!(e, OpenpiError::Closed { .. } | OpenpiError::Io(_)),
                "{e:?}"
            ),
        }
        std::thread::sleep(Duration::from_millis(40));
        assert!(
            policy.try_infer(&request(1)).is_ok(),
            "{:?}",
            policy.last_error()
        );
        assert_eq!(
            peer.connections.load(std::sync::atomic::Ordering::SeqCst),
            2
        );
    }
}

#[test]
fn a_late_reply_is_reported_late_and_never_used() {
    // Request 0's reply comes after the deadline; request 1's at once. Each reply's
    // actions are its request's seq, so a reply used for the wrong request shows.
    let peer = start(
        Value::Map(vec![]),
        Box::new(|i, r| {
            let b = reply_bytes(&[HORIZON, ACTION_DIMS], seq_of(r) as f32, 8);
            if i == 0 {
                Step::After(Duration::from_millis(250), b)
            } else {
                Step::Binary(b)
            }
        }),
    );
    let mut policy = OpenpiPolicy::new(config(&peer.url())).unwrap();
    let e = policy.infer(&request(0)).unwrap_err();
    assert!(
        matches!(e, PolicyError::Unavailable(ref t) if t.contains("late")),
        "{e:?}"
    );
    assert!(matches!(
        policy.last_error(),
        Some(OpenpiError::Late { deadline_ms: 150 })
    ));
    std::thread::sleep(Duration::from_millis(150));
    let inference = policy.infer(&request(7)).unwrap();
    assert_eq!(inference.reference.frames[HORIZON - 1].0[0], 7.0);
    let c = policy.counters();
    assert_eq!((c.late, c.discarded_late, c.ok), (1, 1, 1));
}

#[test]
fn a_server_that_never_answers_is_dropped_after_a_few_deadlines() {
    let peer = start(Value::Map(vec![]), Box::new(|_, _| Step::Silence));
    let mut policy = OpenpiPolicy::new(config(&peer.url())).unwrap();
    for seq in 0..openpi::client::MAX_STALE {
        let e = policy.try_infer(&request(seq)).unwrap_err();
        assert!(matches!(e, OpenpiError::Late { .. }), "{e:?}");
    }
    let e = policy.try_infer(&request(9)).unwrap_err();
    assert!(matches!(e, OpenpiError::Unresponsive(3)), "{e:?}");
    std::thread::sleep(Duration::from_millis(40));
    // It reconnects (and the new connection is silent too).
    assert!(matches!(
        policy.try_infer(&request(10)),
        Err(OpenpiError::Late { .. })
    ));
    assert_eq!(policy.counters().connects, 2);
}

#[test]
fn a_reply_above_the_size_cap_is_refused() {
    let peer = first_bad(reply_bytes(&[HORIZON * 4, ACTION_DIMS], 0.0, 8));
    let mut c = config(&peer.url());
    c.max_reply_bytes = 8 * 1024;
    let mut policy = OpenpiPolicy::new(c).unwrap();
    let e = policy.try_infer(&request(0)).unwrap_err();
    assert!(matches!(e, OpenpiError::TooLarge { max: 8192 }), "{e:?}");
    assert!(matches!(PolicyError::from(e), PolicyError::BadReply(_)));
    std::thread::sleep(Duration::from_millis(40));
    assert!(
        policy.try_infer(&request(1)).is_ok(),
        "{:?}",
        policy.last_error()
    );
}

#[test]
fn no_server_is_a_connect_error_then_backoff() {
    let free = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("ws://{}", free.local_addr().unwrap());
    drop(free);
    let mut policy = OpenpiPolicy::new(config(&url)).unwrap();
    assert!(matches!(
        policy.try_infer(&request(0)),
        Err(OpenpiError::Connect { .. })
    ));
    assert!(matches!(
        policy.try_infer(&request(1)),
        Err(OpenpiError::Backoff { .. })
    ));
    assert_eq!(policy.counters().connect_failures, 1);
}

#[test]
fn the_configured_map_scale_and_offset_place_a_narrow_reply_on_s1_dims() {
    // A 7-wide reply: column c holds c + 1. S1 dim 0 takes column 6, doubled, plus 0.5;
    // dim 28 takes column 0; every other dim holds the last committed value.
    let peer = start(
        Value::Map(vec![]),
        Box::new(|_, _| {
            let row: Vec<f32> = (0..7).map(|c| c as f32 + 1.0).collect();
            let data: Vec<f32> = (0..40).flat_map(|_| row.clone()).collect();
            let a = NdArray::from_f32(vec![40, 7], &data).unwrap();
            Step::Binary(pack(&Value::Map(vec![(
                Value::from("actions"),
                a.to_value(),
            )])))
        }),
    );
    let mut map = vec![-1i64; ACTION_DIMS];
    map[0] = 6;
    map[28] = 0;
    let mut scale = vec![1.0f32; ACTION_DIMS];
    scale[0] = 2.0;
    let mut offset = vec![0.0f32; ACTION_DIMS];
    offset[0] = 0.5;
    let text = format!(
        "url = \"{}\"\n[reply]\naction_dims = 7\ntoken_key = \"\"\nmap = {map:?}\nscale = {scale:?}\noffset = {offset:?}\n",
        peer.url()
    );
    let mut policy = OpenpiPolicy::new(ClientConfig::from_toml_str(&text).unwrap()).unwrap();
    let r = request(1);
    let inference = policy.infer(&r).unwrap();
    let f = inference.reference.frames[REGION_FRAMES + 2];
    assert_eq!(f.0[0], 2.0 * 7.0 + 0.5);
    assert_eq!(f.0[28], 1.0);
    assert_eq!(f.0[5], r.committed[REGION_FRAMES - 1].0[5]);
    assert!(inference.token.is_empty());
}

#[test]
fn a_submitted_request_is_polled_to_its_reply_or_its_deadline_without_blocking() {
    // Request 0 is answered after 60 ms, request 1 never (within its deadline), request 2
    // at once; each reply's actions are its request's seq.
    let peer = start(
        Value::Map(vec![]),
        Box::new(|i, r| {
            let b = reply_bytes(&[HORIZON, ACTION_DIMS], seq_of(r) as f32, 8);
            match i {
                0 => Step::After(Duration::from_millis(60), b),
                1 => Step::After(Duration::from_millis(400), b),
                _ => Step::Binary(b),
            }
        }),
    );
    let mut policy = OpenpiPolicy::new(config(&peer.url())).unwrap();
    policy.connect().unwrap();
    let poll_until_answer = |policy: &mut OpenpiPolicy| {
        let started = std::time::Instant::now();
        let mut polls = 0u32;
        loop {
            let polled = std::time::Instant::now();
            let answer = policy.try_poll();
            // A poll never waits on the server.
            assert!(polled.elapsed() < Duration::from_millis(20));
            polls += 1;
            if let Some(answer) = answer {
                return (answer, started.elapsed(), polls);
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    };
    policy.try_submit(&request(0)).unwrap();
    assert!(policy.is_pending());
    let (answer, took, polls) = poll_until_answer(&mut policy);
    assert_eq!(answer.unwrap().reference.frames[HORIZON - 1].0[0], 0.0);
    assert!(
        took >= Duration::from_millis(55) && polls > 10,
        "{took:?} {polls}"
    );
    // Past the deadline (150 ms) the poll says late; the reply is discarded when it comes.
    // Timed from before the submit: the deadline runs from inside it.
    let submitted = std::time::Instant::now();
    policy.try_submit(&request(1)).unwrap();
    let (answer, _, _) = poll_until_answer(&mut policy);
    let took = submitted.elapsed();
    assert!(
        matches!(answer, Err(OpenpiError::Late { .. })),
        "{answer:?}"
    );
    assert!(took >= Duration::from_millis(150), "{took:?}");
    assert!(!policy.is_pending());
    std::thread::sleep(Duration::from_millis(350));
    policy.try_submit(&request(2)).unwrap();
    let (answer, _, _) = poll_until_answer(&mut policy);
    assert_eq!(answer.unwrap().reference.frames[HORIZON - 1].0[0], 2.0);
    let c = policy.counters();
    assert_eq!((c.ok, c.late, c.discarded_late), (2, 1, 1), "{c:?}");
}
