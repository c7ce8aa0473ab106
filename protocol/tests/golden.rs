//! Golden byte vectors: the exact postcard encoding of every message type and of whole frames.
//!
//! Small const-generic sizes keep the vectors readable; the encoding of the S1 sizes differs
//! only in array lengths (arrays carry no length prefix). Reading guide: u16/u32 are LEB128
//! varints (300 = `ac 02`, 1800 = `88 0e`), f32 are 4 bytes little-endian (1.0 = `00 00 80
//! 3f`), enum variants are a varint index, bools one byte, arrays their elements back to back.

// In a test a failed unwrap is a failed test, with its location.
#![allow(clippy::unwrap_used)]

use protocol::framing::{self, FrameDecoder};
use protocol::*;
use serde::Serialize;
use serde::de::DeserializeOwned;

type CMsg = ControllerMessage<2, 3, 2>;
type HMsg = HostMessage<2, 3>;

/// Encodes `value`, compares it with `expected`, and decodes it back to itself.
fn check<T>(value: &T, expected: &[u8])
where
    T: Serialize + DeserializeOwned + PartialEq + core::fmt::Debug,
{
    let mut buf = [0u8; 256];
    let bytes = postcard::to_slice(value, &mut buf).expect("fits");
    assert_eq!(bytes, expected, "encoding of {value:?}");
    let back: T = postcard::from_bytes(expected).expect("decodes");
    assert_eq!(&back, value);
}

const S1_CONFIG: [u8; 4] = [0x1f, 0x1e, 0x06, 0x20];

fn config2() -> LoopConfig {
    LoopConfig {
        action_dims: 2,
        ..LoopConfig::S1
    }
}

/// The controller's and host's nonces of the vectors.
const NONCE_C: Nonce = Nonce([
    0xa0, 0xa1, 0xa2, 0xa3, 0xa4, 0xa5, 0xa6, 0xa7, 0xa8, 0xa9, 0xaa, 0xab, 0xac, 0xad, 0xae, 0xaf,
]);
const NONCE_H: Nonce = Nonce([
    0xb0, 0xb1, 0xb2, 0xb3, 0xb4, 0xb5, 0xb6, 0xb7, 0xb8, 0xb9, 0xba, 0xbb, 0xbc, 0xbd, 0xbe, 0xbf,
]);

fn hello() -> Hello<2> {
    Hello {
        version: 2,
        config: config2(),
        limits: Limits {
            position_min: Action([-1.0, -2.0]),
            position_max: Action([1.0, 2.0]),
            velocity_max: Action([0.5, 0.5]),
            acceleration_max: Action([1.5, 1.5]),
            jerk_max: Action([0.25, 0.25]),
        },
        nonce: NONCE_C,
    }
}

#[rustfmt::skip]
const HELLO: [u8; 61] = [
    0x02,                         // version 2
    0x02, 0x1e, 0x06, 0x20,       // config: 2 dims, 30 Hz, n = 6, H = 32
    0x00, 0x00, 0x80, 0xbf,  0x00, 0x00, 0x00, 0xc0, // position_min -1.0, -2.0
    0x00, 0x00, 0x80, 0x3f,  0x00, 0x00, 0x00, 0x40, // position_max  1.0,  2.0
    0x00, 0x00, 0x00, 0x3f,  0x00, 0x00, 0x00, 0x3f, // velocity_max  0.5,  0.5
    0x00, 0x00, 0xc0, 0x3f,  0x00, 0x00, 0xc0, 0x3f, // acceleration  1.5,  1.5
    0x00, 0x00, 0x80, 0x3e,  0x00, 0x00, 0x80, 0x3e, // jerk_max      0.25, 0.25
    0xa0, 0xa1, 0xa2, 0xa3, 0xa4, 0xa5, 0xa6, 0xa7,  // nonce: 16 bytes, no length prefix
    0xa8, 0xa9, 0xaa, 0xab, 0xac, 0xad, 0xae, 0xaf,
];

fn request() -> ChunkRequest<2, 3, 2> {
    ChunkRequest {
        episode: 7,
        seq: 300,
        frame: 1800,
        state: State([1.0, -2.0, 0.5]),
        committed: [Action([0.25, 1.5]), Action([0.0, -0.0])],
    }
}

#[rustfmt::skip]
const REQUEST: [u8; 33] = [
    0x07,                         // episode 7
    0xac, 0x02,                   // seq 300
    0x88, 0x0e,                   // frame 1800
    0x00, 0x00, 0x80, 0x3f,  0x00, 0x00, 0x00, 0xc0,  0x00, 0x00, 0x00, 0x3f, // state
    0x00, 0x00, 0x80, 0x3e,  0x00, 0x00, 0xc0, 0x3f, // committed[0] 0.25, 1.5
    0x00, 0x00, 0x00, 0x00,  0x00, 0x00, 0x00, 0x80, // committed[1] 0.0, -0.0
];

fn chunk() -> Chunk<2, 3> {
    Chunk {
        episode: 7,
        seq: 128,
        first_frame: 0,
        frames: [Action([1.0, 0.5]), Action([0.25, -2.0]), Action([0.0, 1.5])],
        intervention: Intervention::Residual,
    }
}

#[rustfmt::skip]
const CHUNK: [u8; 29] = [
    0x07,                         // episode 7
    0x80, 0x01,                   // seq 128: the first two-byte varint
    0x00,                         // first_frame 0
    0x00, 0x00, 0x80, 0x3f,  0x00, 0x00, 0x00, 0x3f, // frame 0
    0x00, 0x00, 0x80, 0x3e,  0x00, 0x00, 0x00, 0xc0, // frame 1
    0x00, 0x00, 0x00, 0x00,  0x00, 0x00, 0xc0, 0x3f, // frame 2
    0x02,                         // Intervention::Residual
];

fn report() -> ExecReport<2, 2> {
    ExecReport {
        episode: 7,
        seq: 300,
        issued: [Action([1.0, 0.5]), Action([-2.0, 0.25])],
        clamps: ClampCounts {
            position: 1,
            velocity: 2,
            acceleration: 128,
            jerk: 0,
        },
        flags: ReportFlags {
            late: true,
            fallback: false,
            rejected: true,
        },
    }
}

#[rustfmt::skip]
const REPORT: [u8; 27] = [
    0x07, 0xac, 0x02,             // episode 7, seq 300
    0x00, 0x00, 0x80, 0x3f,  0x00, 0x00, 0x00, 0x3f, // issued[0]
    0x00, 0x00, 0x00, 0xc0,  0x00, 0x00, 0x80, 0x3e, // issued[1]
    0x01, 0x02, 0x80, 0x01, 0x00, // clamps 1, 2, 128, 0
    0x01, 0x00, 0x01,             // late, !fallback, rejected
];

const EPISODE_END: EpisodeEnd = EpisodeEnd {
    episode: 7,
    frame: 1800,
    outcome: Outcome::Aborted,
};
const EPISODE_END_BYTES: [u8; 4] = [0x07, 0x88, 0x0e, 0x02];

const TELEMETRY: Telemetry = Telemetry {
    frames: 1000,
    handovers: 166,
    late_chunks: 1,
    rejected_chunks: 0,
    safe_stops: 0,
    clamps: 127,
};
const TELEMETRY_BYTES: [u8; 8] = [0xe8, 0x07, 0xa6, 0x01, 0x01, 0x00, 0x00, 0x7f];

const FAULT: Fault = Fault {
    episode: 7,
    frame: 1800,
    kind: FaultKind::HostLost,
};
const FAULT_BYTES: [u8; 4] = [0x07, 0x88, 0x0e, 0x02];

fn prefixed(tag: u8, body: &[u8]) -> Vec<u8> {
    let mut v = vec![tag];
    v.extend_from_slice(body);
    v
}

#[test]
fn loop_config() {
    check(&LoopConfig::S1, &S1_CONFIG);
}

#[test]
fn hello_bytes() {
    check(&hello(), &HELLO);
}

#[test]
fn hello_reply_bytes() {
    check(
        &HelloReply::Accepted {
            version: 2,
            nonce: NONCE_H,
        },
        &prefixed(0, &prefixed(2, &NONCE_H.0)),
    );
    check(
        &HelloReply::Rejected(HandshakeError::VersionMismatch {
            host: 1,
            controller: 300,
        }),
        &[0x01, 0x00, 0x01, 0xac, 0x02],
    );
    check(
        &HelloReply::Rejected(HandshakeError::ConfigMismatch {
            host: LoopConfig::S1,
        }),
        &[0x01, 0x01, 0x1f, 0x1e, 0x06, 0x20],
    );
    check(
        &HelloReply::Rejected(HandshakeError::InvalidConfig),
        &[0x01, 0x02],
    );
    check(
        &HelloReply::Rejected(HandshakeError::Unauthenticated),
        &[0x01, 0x03],
    );
    check(&HelloReply::Rejected(HandshakeError::Busy), &[0x01, 0x04]);
}

#[test]
fn chunk_request_bytes() {
    check(&request(), &REQUEST);
}

#[test]
fn chunk_bytes() {
    check(&chunk(), &CHUNK);
    for (i, intervention) in [
        Intervention::None,
        Intervention::Absolute,
        Intervention::Residual,
    ]
    .into_iter()
    .enumerate()
    {
        check(&intervention, &[i as u8]);
    }
}

#[test]
fn exec_report_bytes() {
    check(&report(), &REPORT);
}

#[test]
fn episode_bytes() {
    check(
        &EpisodeStart { episode: u32::MAX },
        &[0xff, 0xff, 0xff, 0xff, 0x0f],
    );
    check(&EPISODE_END, &EPISODE_END_BYTES);
    check(&Outcome::Success, &[0x00]);
    check(&Outcome::Failure, &[0x01]);
}

#[test]
fn telemetry_and_fault_bytes() {
    check(&TELEMETRY, &TELEMETRY_BYTES);
    check(&FAULT, &FAULT_BYTES);
    check(&FaultKind::TailExhausted, &[0x00]);
    check(&FaultKind::BusFault, &[0x01]);
}

#[test]
fn controller_message_bytes() {
    check(&CMsg::Hello(hello()), &prefixed(0, &HELLO));
    check(&CMsg::ChunkRequest(request()), &prefixed(1, &REQUEST));
    check(&CMsg::ExecReport(report()), &prefixed(2, &REPORT));
    check(
        &CMsg::EpisodeEnd(EPISODE_END),
        &prefixed(3, &EPISODE_END_BYTES),
    );
    check(&CMsg::Telemetry(TELEMETRY), &prefixed(4, &TELEMETRY_BYTES));
    check(&CMsg::Fault(FAULT), &prefixed(5, &FAULT_BYTES));
    check(&CMsg::Auth(Tag([0x5a; 16])), &prefixed(6, &[0x5a; 16]));
}

#[test]
fn host_message_bytes() {
    check(
        &HMsg::HelloReply(HelloReply::Accepted {
            version: 2,
            nonce: NONCE_H,
        }),
        &prefixed(0, &prefixed(0, &prefixed(2, &NONCE_H.0))),
    );
    check(&HMsg::Auth(Tag([0x5a; 16])), &prefixed(4, &[0x5a; 16]));
    check(
        &HMsg::EpisodeStart(EpisodeStart { episode: 7 }),
        &[0x01, 0x07],
    );
    check(&HMsg::Chunk(chunk()), &prefixed(2, &CHUNK));
    check(
        &HMsg::EpisodeEnd(EPISODE_END),
        &prefixed(3, &EPISODE_END_BYTES),
    );
}

/// Whole frames: payload, CRC-32 little-endian, COBS, delimiter. The CRCs were computed
/// independently (Python's `zlib.crc32`).
#[test]
fn framed_bytes() {
    fn frame<T: Serialize>(msg: &T, expected: &[u8]) {
        let mut out = [0u8; 64];
        let n = framing::encode(msg, &mut out).expect("fits");
        assert_eq!(&out[..n], expected);
    }
    // payload 01 07, CRC c6a6b61d: no zero anywhere, one COBS block of 6 bytes.
    let start = HMsg::EpisodeStart(EpisodeStart { episode: 7 });
    frame(&start, &[0x07, 0x01, 0x07, 0x1d, 0xb6, 0xa6, 0xc6, 0x00]);
    // payload 00 00 02 b0..bf, CRC 6ac3297d: two leading zeros become two one-byte blocks.
    let accepted = HMsg::HelloReply(HelloReply::Accepted {
        version: 2,
        nonce: NONCE_H,
    });
    #[rustfmt::skip]
    frame(
        &accepted,
        &[
            0x01, 0x01, 0x16, 0x02,
            0xb0, 0xb1, 0xb2, 0xb3, 0xb4, 0xb5, 0xb6, 0xb7,
            0xb8, 0xb9, 0xba, 0xbb, 0xbc, 0xbd, 0xbe, 0xbf,
            0x7d, 0x29, 0xc3, 0x6a, 0x00,
        ],
    );
    // payload 03 04 02 00, CRC 06cebaac.
    let end = CMsg::EpisodeEnd(EpisodeEnd {
        episode: 4,
        frame: 2,
        outcome: Outcome::Success,
    });
    let bytes = [0x04, 0x03, 0x04, 0x02, 0x05, 0xac, 0xba, 0xce, 0x06, 0x00];
    frame(&end, &bytes);

    let mut decoder = FrameDecoder::<64>::new();
    let mut stream = Vec::new();
    stream.extend_from_slice(&bytes);
    let got: Vec<_> = decoder.decode_iter::<CMsg>(&stream).collect();
    assert_eq!(got, vec![Ok(end)]);
}

/// The sizes the frame buffers are built from are the true worst cases.
#[test]
fn payload_maxima_are_tight() {
    use protocol::framing::{HELLO_REPLY_MAX, controller_payload_max, host_payload_max};
    let mut buf = vec![0u8; 8192];
    let big = ChunkRequest::<2, 3, 2> {
        episode: u32::MAX,
        seq: u32::MAX,
        frame: u32::MAX,
        ..request()
    };
    let n = postcard::to_slice(&CMsg::ChunkRequest(big), &mut buf)
        .unwrap()
        .len();
    assert_eq!(n, 1 + 3 * 5 + 4 * (3 + 2 * 2));
    // With two dims the largest controller message is a Hello.
    let max_config = LoopConfig {
        action_dims: u16::MAX,
        frame_rate_hz: u16::MAX,
        budget_frames: u16::MAX,
        horizon_frames: u16::MAX,
    };
    let big = Hello {
        version: u16::MAX,
        config: max_config,
        ..hello()
    };
    let n = postcard::to_slice(&CMsg::Hello(big), &mut buf)
        .unwrap()
        .len();
    assert_eq!(n, controller_payload_max(2, 3, 2));
    let big = Chunk::<31, 32> {
        episode: u32::MAX,
        seq: u32::MAX,
        first_frame: u32::MAX,
        frames: [Action([1.0; 31]); 32],
        intervention: Intervention::Absolute,
    };
    let n = postcard::to_slice(&S1HostMessage::Chunk(big), &mut buf)
        .unwrap()
        .len();
    assert_eq!(n, host_payload_max(31, 32));
    let reply = HelloReply::Rejected(HandshakeError::ConfigMismatch { host: max_config });
    let n = postcard::to_slice(&reply, &mut buf).unwrap().len();
    assert!(n <= HELLO_REPLY_MAX);
    let reply = HelloReply::Accepted {
        version: u16::MAX,
        nonce: NONCE_H,
    };
    let n = postcard::to_slice(&reply, &mut buf).unwrap().len();
    assert_eq!(n, HELLO_REPLY_MAX);
    let mut out = vec![0u8; framing::S1_HOST_FRAME_MAX];
    let key = Key::from_bytes(KEY);
    let mut sealer = SessionKeys::new(&key, Role::Host, &NONCE_C, &NONCE_H).sealer;
    assert!(framing::encode_sealed(&S1HostMessage::Chunk(big), &mut sealer, &mut out).is_ok());
}

const KEY: [u8; 32] = [0x42; 32];

/// The handshake tags of `hello()` and `NONCE_H` under `KEY`, computed independently
/// (Python's `hmac` and `hashlib`: HMAC-SHA-256 over `"smoothrl-hello" ‖ role ‖ nonce_c ‖
/// nonce_h ‖ version u16 le ‖ config 4 × u16 le ‖ limits 10 × f32 le`, first 16 bytes).
#[test]
fn hello_tags() {
    use protocol::auth::{hello_tag, verify_hello_tag};
    let key = Key::from_bytes(KEY);
    let controller = hello_tag(&key, Role::Controller, &hello(), &NONCE_H);
    assert_eq!(
        controller.0,
        [
            0x64, 0xaf, 0x84, 0x5d, 0x2b, 0x72, 0x18, 0xb3, 0x57, 0xa2, 0x02, 0x13, 0xe9, 0x5a,
            0x88, 0x54
        ]
    );
    let host = hello_tag(&key, Role::Host, &hello(), &NONCE_H);
    assert_eq!(
        host.0,
        [
            0xf5, 0x68, 0x3e, 0xd6, 0xfa, 0x16, 0x72, 0x66, 0xf2, 0x84, 0x8e, 0x20, 0xc5, 0x38,
            0x73, 0xc3
        ]
    );
    assert!(verify_hello_tag(
        &key,
        Role::Controller,
        &hello(),
        &NONCE_H,
        &controller
    ));
    assert!(!verify_hello_tag(
        &key,
        Role::Host,
        &hello(),
        &NONCE_H,
        &controller
    ));
    assert!(!verify_hello_tag(
        &Key::PUBLIC,
        Role::Controller,
        &hello(),
        &NONCE_H,
        &controller
    ));
    let mut other = hello();
    other.limits.jerk_max.0[1] = 0.5;
    assert!(!verify_hello_tag(
        &key,
        Role::Controller,
        &other,
        &NONCE_H,
        &controller
    ));
}

/// The host's first authenticated frame, `EpisodeStart { episode: 7 }`: payload `01 07`,
/// counter 1 (`u64` le), tag = HMAC-SHA-256(key, `"smoothrl-frame" ‖ 02 ‖ nonce_c ‖ nonce_h
/// ‖ counter ‖ payload`) truncated to 16 bytes, CRC-32 over all of it (`c3 6e c4 d3`), COBS,
/// delimiter. Computed independently (Python). Replaying it, or flipping a bit, is refused.
#[test]
fn sealed_frame_bytes() {
    let key = Key::from_bytes(KEY);
    let mut host = SessionKeys::new(&key, Role::Host, &NONCE_C, &NONCE_H);
    let mut controller = SessionKeys::new(&key, Role::Controller, &NONCE_C, &NONCE_H);
    let start = HMsg::EpisodeStart(EpisodeStart { episode: 7 });
    let mut out = [0u8; 64];
    let n = framing::encode_sealed(&start, &mut host.sealer, &mut out).unwrap();
    #[rustfmt::skip]
    let expected = [
        0x04, 0x01, 0x07, 0x01, 0x01, 0x01, 0x01, 0x01, 0x01, 0x01, // payload, counter 1
        0x15, 0x3d, 0x80, 0x04, 0x97, 0x67, 0x74, 0x5d, 0x63, 0xf6, 0x30, 0x80, 0xa5, 0xd5,
        0xc3, 0xd2, 0x3c, // tag
        0xc3, 0x6e, 0xc4, 0xd3, 0x00, // CRC, delimiter
    ];
    assert_eq!(&out[..n], &expected);
    let mut frame = expected;
    let got: HMsg = framing::decode_sealed_frame(&mut frame, &mut controller.opener).unwrap();
    assert_eq!(got, start);
    let mut frame = expected;
    assert_eq!(
        framing::decode_sealed_frame::<HMsg>(&mut frame, &mut controller.opener),
        Err(framing::FrameError::Auth(AuthError::Replayed {
            counter: 1,
            last: 1
        }))
    );
    // A plain frame of the same message is refused after the handshake.
    let mut plain = [0u8; 64];
    let n = framing::encode(&start, &mut plain).unwrap();
    assert_eq!(
        framing::decode_sealed_frame::<HMsg>(&mut plain[..n], &mut controller.opener),
        Err(framing::FrameError::Auth(AuthError::Truncated))
    );
}
