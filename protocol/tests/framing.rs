//! Framing: round trips, corruption, resynchronisation, truncated and oversized input.

// In a test a failed unwrap is a failed test, with its location.
#![allow(clippy::unwrap_used)]

use proptest::prelude::*;
use protocol::framing::{self, FrameDecoder, FrameError, S1_HOST_FRAME_MAX, max_frame_len};
use protocol::*;

type CMsg = ControllerMessage<2, 3, 2>;
type HMsg = HostMessage<2, 3>;
const MAX: usize = max_frame_len(framing::controller_payload_max(2, 3, 2));

fn frame_of<T: serde::Serialize>(msg: &T) -> Vec<u8> {
    let mut out = vec![0u8; S1_HOST_FRAME_MAX];
    let n = framing::encode(msg, &mut out).expect("fits");
    out.truncate(n);
    out
}

fn episode_end(episode: u32) -> CMsg {
    CMsg::EpisodeEnd(EpisodeEnd {
        episode,
        frame: 1800,
        outcome: Outcome::Success,
    })
}

fn decode_all(decoder: &mut FrameDecoder<MAX>, bytes: &[u8]) -> Vec<Result<CMsg, FrameError>> {
    decoder.decode_iter::<CMsg>(bytes).collect()
}

// Any bit pattern, NaN included: round trips are compared by their bytes.
fn action<const D: usize>() -> impl Strategy<Value = Action<D>> {
    prop::array::uniform::<_, D>(any::<u32>().prop_map(f32::from_bits)).prop_map(Action)
}

fn config() -> impl Strategy<Value = LoopConfig> {
    any::<[u16; 4]>().prop_map(|[a, b, c, d]| LoopConfig {
        action_dims: a,
        frame_rate_hz: b,
        budget_frames: c,
        horizon_frames: d,
    })
}

fn controller_message() -> impl Strategy<Value = CMsg> {
    let hello = (
        any::<u16>(),
        config(),
        [action(), action(), action(), action(), action()],
        any::<[u8; 16]>(),
    )
        .prop_map(|(version, config, [a, b, c, d, e], nonce)| {
            CMsg::Hello(Hello {
                version,
                config,
                limits: Limits {
                    position_min: a,
                    position_max: b,
                    velocity_max: c,
                    acceleration_max: d,
                    jerk_max: e,
                },
                nonce: Nonce(nonce),
            })
        });
    let request = (any::<[u32; 3]>(), action::<3>(), [action(), action()]).prop_map(
        |([episode, seq, frame], state, committed)| {
            CMsg::ChunkRequest(ChunkRequest {
                episode,
                seq,
                frame,
                state: State(state.0),
                committed,
            })
        },
    );
    let report = (
        any::<[u32; 2]>(),
        [action(), action()],
        any::<[u16; 4]>(),
        any::<[bool; 3]>(),
    )
        .prop_map(|([episode, seq], issued, c, f)| {
            CMsg::ExecReport(ExecReport {
                episode,
                seq,
                issued,
                clamps: ClampCounts {
                    position: c[0],
                    velocity: c[1],
                    acceleration: c[2],
                    jerk: c[3],
                },
                flags: ReportFlags {
                    late: f[0],
                    fallback: f[1],
                    rejected: f[2],
                },
            })
        });
    let end = (any::<[u32; 2]>(), 0..3u8).prop_map(|([episode, frame], o)| {
        let outcome = [Outcome::Success, Outcome::Failure, Outcome::Aborted][usize::from(o)];
        CMsg::EpisodeEnd(EpisodeEnd {
            episode,
            frame,
            outcome,
        })
    });
    let telemetry = any::<[u32; 6]>().prop_map(|t| {
        CMsg::Telemetry(Telemetry {
            frames: t[0],
            handovers: t[1],
            late_chunks: t[2],
            rejected_chunks: t[3],
            safe_stops: t[4],
            clamps: t[5],
        })
    });
    let fault = (any::<[u32; 2]>(), 0..3u8).prop_map(|([episode, frame], k)| {
        let kind = [
            FaultKind::TailExhausted,
            FaultKind::BusFault,
            FaultKind::HostLost,
        ][usize::from(k)];
        CMsg::Fault(Fault {
            episode,
            frame,
            kind,
        })
    });
    let auth = any::<[u8; 16]>().prop_map(|t| CMsg::Auth(Tag(t)));
    prop_oneof![hello, request, report, end, telemetry, fault, auth]
}

fn host_message() -> impl Strategy<Value = HMsg> {
    let reply = prop_oneof![
        (any::<u16>(), any::<[u8; 16]>()).prop_map(|(version, nonce)| HelloReply::Accepted {
            version,
            nonce: Nonce(nonce)
        }),
        any::<[u16; 2]>().prop_map(|[host, controller]| HelloReply::Rejected(
            HandshakeError::VersionMismatch { host, controller }
        )),
        config().prop_map(|host| HelloReply::Rejected(HandshakeError::ConfigMismatch { host })),
        Just(HelloReply::Rejected(HandshakeError::InvalidConfig)),
        Just(HelloReply::Rejected(HandshakeError::Unauthenticated)),
        Just(HelloReply::Rejected(HandshakeError::Busy)),
    ]
    .prop_map(HMsg::HelloReply);
    let start = any::<u32>().prop_map(|episode| HMsg::EpisodeStart(EpisodeStart { episode }));
    let chunk = (any::<[u32; 3]>(), [action(), action(), action()], 0..3u8).prop_map(
        |([episode, seq, first_frame], frames, i)| {
            let intervention = [
                Intervention::None,
                Intervention::Absolute,
                Intervention::Residual,
            ][usize::from(i)];
            HMsg::Chunk(Chunk {
                episode,
                seq,
                first_frame,
                frames,
                intervention,
            })
        },
    );
    let auth = any::<[u8; 16]>().prop_map(|t| HMsg::Auth(Tag(t)));
    prop_oneof![reply, start, chunk, auth]
}

/// Whether two messages have the same encoding (so NaN payloads compare equal).
fn same_bytes<T: serde::Serialize>(a: &T, b: &T) -> bool {
    frame_of(a) == frame_of(b)
}

proptest! {
    #[test]
    fn controller_messages_round_trip_through_frames(
        msgs in prop::collection::vec(controller_message(), 1..6),
        split in any::<prop::sample::Index>(),
    ) {
        let mut stream = Vec::new();
        for m in &msgs {
            let f = frame_of(m);
            prop_assert!(f.len() <= MAX);
            prop_assert_eq!(f.iter().filter(|&&b| b == 0).count(), 1);
            stream.extend_from_slice(&f);
        }
        // Split the stream anywhere: the decoder carries a partial frame over.
        let at = split.index(stream.len() + 1);
        let mut decoder = FrameDecoder::<MAX>::new();
        let mut got = decode_all(&mut decoder, &stream[..at]);
        got.extend(decode_all(&mut decoder, &stream[at..]));
        prop_assert_eq!(got.len(), msgs.len());
        for (g, m) in got.iter().zip(&msgs) {
            let g = g.as_ref().expect("decodes");
            prop_assert!(same_bytes(g, m));
        }
        prop_assert_eq!(decoder.pending(), 0);
    }

    #[test]
    fn host_messages_round_trip_one_shot(msg in host_message()) {
        let mut f = frame_of(&msg);
        let back: HMsg = framing::decode_frame(&mut f).expect("decodes");
        prop_assert!(same_bytes(&back, &msg));
    }

    #[test]
    fn any_single_bit_flip_is_caught(msg in controller_message(), bit in any::<prop::sample::Index>()) {
        let mut f = frame_of(&msg);
        let body = f.len() - 1;
        let bit = bit.index(body * 8);
        f[bit / 8] ^= 1 << (bit % 8);
        let mut decoder = FrameDecoder::<MAX>::new();
        let got = decode_all(&mut decoder, &f);
        // A flip that makes a zero splits the frame in two; each piece is an error.
        prop_assert!(!got.is_empty());
        prop_assert!(got.iter().all(Result::is_err), "{:?}", got);
        // The decoder is in sync again: the next frame decodes.
        let next = frame_of(&episode_end(9));
        prop_assert_eq!(decode_all(&mut decoder, &next), vec![Ok(episode_end(9))]);
    }

    #[test]
    fn garbage_never_costs_the_frame_after_the_next_delimiter(
        garbage in prop::collection::vec(any::<u8>(), 0..600),
        msg in controller_message(),
    ) {
        let mut stream = garbage.clone();
        stream.push(0);
        stream.extend_from_slice(&frame_of(&msg));
        let mut decoder = FrameDecoder::<MAX>::new();
        let got = decode_all(&mut decoder, &stream);
        let last = got.last().expect("one outcome at least").as_ref().expect("good frame");
        prop_assert!(same_bytes(last, &msg));
    }

    #[test]
    fn decoder_never_panics_on_noise(noise in prop::collection::vec(any::<u8>(), 0..2000)) {
        let mut decoder = FrameDecoder::<MAX>::new();
        for outcome in decoder.decode_iter::<CMsg>(&noise) {
            let _ = outcome;
        }
        let mut one_shot = noise.clone();
        let _ = framing::decode_frame::<HMsg>(&mut one_shot);
    }
}

#[test]
fn corrupted_crc_is_reported_and_the_next_frame_survives() {
    let payload = [0x03, 0x04, 0x88, 0x0e, 0x00];
    let good = frame_of(&episode_end(4));
    let mut bad = good.clone();
    // Flip the last CRC byte (non-zero, so literal in the COBS data).
    let at = bad.len() - 2;
    bad[at] ^= 0x01;
    let mut stream = bad;
    stream.extend_from_slice(&good);
    let mut decoder = FrameDecoder::<MAX>::new();
    let got = decode_all(&mut decoder, &stream);
    let computed = framing::crc32(&payload);
    assert_eq!(
        got,
        vec![
            Err(FrameError::BadCrc {
                received: computed ^ 0x0100_0000,
                computed
            }),
            Ok(episode_end(4)),
        ]
    );
}

#[test]
fn garbage_then_good_frames() {
    let a = frame_of(&episode_end(1));
    let b = frame_of(&episode_end(2));
    // Line noise with no zero merges with the first frame after it...
    let mut stream = vec![0x13, 0x37, 0xff, 0x42];
    stream.extend_from_slice(&a);
    stream.extend_from_slice(&b);
    let mut decoder = FrameDecoder::<MAX>::new();
    let got = decode_all(&mut decoder, &stream);
    assert_eq!(got.len(), 2);
    assert!(got[0].is_err());
    assert_eq!(got[1], Ok(episode_end(2)));
    // ...unless the sender flushes with a lone delimiter first, which costs nothing but an
    // `Empty` report.
    let mut stream = vec![0x13, 0x37, 0xff, 0x42, 0x00, 0x00];
    stream.extend_from_slice(&a);
    let got = decode_all(&mut decoder, &stream);
    assert_eq!(got.len(), 3);
    assert!(got[0].is_err());
    assert_eq!(got[1], Err(FrameError::Empty));
    assert_eq!(got[2], Ok(episode_end(1)));
}

#[test]
fn byte_by_byte_feeding_gives_the_same_frames() {
    let mut stream = frame_of(&episode_end(1));
    stream.extend_from_slice(&frame_of(&episode_end(2)));
    let mut decoder = FrameDecoder::<MAX>::new();
    let mut got = Vec::new();
    for b in &stream {
        let (outcome, rest) = decoder.feed::<CMsg>(std::slice::from_ref(b));
        assert!(rest.is_empty());
        got.extend(outcome);
    }
    assert_eq!(got, vec![Ok(episode_end(1)), Ok(episode_end(2))]);
}

#[test]
fn truncated_frames() {
    let full = frame_of(&episode_end(3));
    let body = &full[..full.len() - 1];
    for cut in 1..body.len() {
        let mut stream = body[..cut].to_vec();
        stream.push(0);
        stream.extend_from_slice(&full);
        let mut decoder = FrameDecoder::<MAX>::new();
        let got = decode_all(&mut decoder, &stream);
        assert_eq!(got.len(), 2, "cut {cut}");
        assert!(
            matches!(
                got[0],
                Err(FrameError::Cobs | FrameError::Truncated | FrameError::BadCrc { .. })
            ),
            "cut {cut}: {:?}",
            got[0]
        );
        assert_eq!(got[1], Ok(episode_end(3)));
    }
    // Shorter than a CRC after COBS decoding.
    let mut short = [0x03, 0x11, 0x22, 0x00];
    assert_eq!(
        framing::decode_frame::<CMsg>(&mut short),
        Err(FrameError::Truncated)
    );
    // A frame that is not finished stays pending; nothing is reported.
    let mut decoder = FrameDecoder::<MAX>::new();
    assert!(decode_all(&mut decoder, body).is_empty());
    assert_eq!(decoder.pending(), body.len());
    assert_eq!(decode_all(&mut decoder, &[0]), vec![Ok(episode_end(3))]);
}

#[test]
fn a_good_crc_on_a_bad_message_is_a_postcard_error() {
    // Variant 9 does not exist; the CRC is right, so the error is postcard's.
    let payload = [0x09u8];
    let mut raw = payload.to_vec();
    raw.extend_from_slice(&framing::crc32(&payload).to_le_bytes());
    let mut frame = vec![0u8; 16];
    let n = cobs::encode(&raw, &mut frame);
    frame.truncate(n);
    assert!(matches!(
        framing::decode_frame::<CMsg>(&mut frame),
        Err(FrameError::Postcard(_))
    ));
    // Bytes after a complete message.
    let payload = [0x01u8, 0x07, 0x55];
    let mut raw = payload.to_vec();
    raw.extend_from_slice(&framing::crc32(&payload).to_le_bytes());
    let mut frame = vec![0u8; 16];
    let n = cobs::encode(&raw, &mut frame);
    frame.truncate(n);
    assert_eq!(
        framing::decode_frame::<HMsg>(&mut frame),
        Err(FrameError::TrailingBytes)
    );
}

#[test]
fn oversized_frames_overflow_and_the_next_frame_survives() {
    let good = frame_of(&episode_end(5));
    for len in [MAX - 1, MAX, MAX + 1, 3 * MAX] {
        let mut stream = vec![0x55u8; len];
        stream.push(0);
        stream.extend_from_slice(&good);
        let mut decoder = FrameDecoder::<MAX>::new();
        let got = decode_all(&mut decoder, &stream);
        assert_eq!(got.len(), 2, "len {len}");
        if len > MAX - 1 {
            assert_eq!(got[0], Err(FrameError::Overflow), "len {len}");
        } else {
            assert_ne!(got[0], Err(FrameError::Overflow));
        }
        assert_eq!(got[1], Ok(episode_end(5)));
    }
    // Overflow reported as soon as it happens, once, even in pieces.
    let mut decoder = FrameDecoder::<MAX>::new();
    let noise = vec![0x55u8; MAX];
    assert_eq!(
        decode_all(&mut decoder, &noise),
        vec![Err(FrameError::Overflow)]
    );
    assert!(decode_all(&mut decoder, &noise).is_empty());
    let mut rest = vec![0u8];
    rest.extend_from_slice(&good);
    assert_eq!(decode_all(&mut decoder, &rest), vec![Ok(episode_end(5))]);
}

#[test]
fn encode_reports_a_small_buffer() {
    let msg = episode_end(1);
    let need = frame_of(&msg).len();
    for len in 0..need {
        let mut out = vec![0u8; len];
        assert_eq!(
            framing::encode(&msg, &mut out),
            Err(FrameError::BufferTooSmall),
            "len {len}"
        );
    }
    let mut out = vec![0u8; max_frame_len(postcard_len(&msg))];
    assert!(framing::encode(&msg, &mut out).is_ok());
}

fn postcard_len<T: serde::Serialize>(msg: &T) -> usize {
    let mut buf = [0u8; 512];
    postcard::to_slice(msg, &mut buf).expect("fits").len()
}

#[test]
fn s1_chunk_round_trips() {
    let mut frames = [Action::<31>::ZERO; 32];
    for (i, f) in frames.iter_mut().enumerate() {
        for (j, x) in f.0.iter_mut().enumerate() {
            *x = (i * 31 + j) as f32 * 1e-3 - 0.5;
        }
    }
    let msg = S1HostMessage::Chunk(Chunk {
        episode: 3,
        seq: 41,
        first_frame: 246,
        frames,
        intervention: Intervention::None,
    });
    let bytes = frame_of(&msg);
    assert!(bytes.len() <= S1_HOST_FRAME_MAX);
    let mut decoder = FrameDecoder::<S1_HOST_FRAME_MAX>::new();
    let got: Vec<_> = decoder.decode_iter::<S1HostMessage>(&bytes).collect();
    assert_eq!(got, vec![Ok(msg)]);
}
