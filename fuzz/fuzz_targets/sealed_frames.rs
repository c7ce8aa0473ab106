//! Authenticated frames between a sealer and an opener, with the fuzzer as the network: it
//! delivers frames in order, late, twice, with a flipped byte, cut short or made up. The
//! opener accepts a frame exactly when it is untampered and its counter is above the last
//! one accepted, and then the message is the one sealed; nothing else moves its counter;
//! the other direction's opener and another session's refuse everything; the streaming
//! decoder followed by the opener agrees with the one-shot decoder.
#![no_main]

use libfuzzer_sys::arbitrary::{Result, Unstructured};
use libfuzzer_sys::fuzz_target;
use protocol::auth::{AuthError, Opener, Role, Sealer};
use protocol::framing::{self, FrameDecoder, FrameError, S1_CONTROLLER_FRAME_MAX};
use protocol::{
    ClampCounts, ControllerMessage, EpisodeEnd, ExecReport, Fault, FaultKind, Key, Nonce, Outcome,
    ReportFlags, S1ControllerMessage,
};
use smoothrl_fuzz::any_f32;

/// Room for any S1 controller message with its authentication trailer.
const OUT: usize = S1_CONTROLLER_FRAME_MAX;

fuzz_target!(|data: &[u8]| {
    let _ = run(&mut Unstructured::new(data));
});

/// One sealed frame and what it carries.
struct Sealed {
    counter: u64,
    frame: Vec<u8>,
    msg: S1ControllerMessage,
}

fn message(u: &mut Unstructured<'_>) -> Result<S1ControllerMessage> {
    Ok(match u.int_in_range(0u8..=2)? {
        0 => ControllerMessage::EpisodeEnd(EpisodeEnd {
            episode: u.arbitrary()?,
            frame: u.arbitrary()?,
            outcome: *u.choose(&[Outcome::Success, Outcome::Failure, Outcome::Aborted])?,
        }),
        1 => ControllerMessage::Fault(Fault {
            episode: u.arbitrary()?,
            frame: u.arbitrary()?,
            kind: *u.choose(&[
                FaultKind::TailExhausted,
                FaultKind::HostLost,
                FaultKind::BusFault,
            ])?,
        }),
        _ => {
            let mut report = ExecReport {
                episode: u.arbitrary()?,
                seq: u.arbitrary()?,
                issued: [protocol::Action([0.0; 31]); 6],
                clamps: ClampCounts::default(),
                flags: ReportFlags::default(),
            };
            // A few values from the fuzzer; NaN compares unequal, so keep them finite.
            for _ in 0..u.int_in_range(0u8..=4)? {
                let (f, d) = (u.int_in_range(0..=5)?, u.int_in_range(0..=30)?);
                let x = any_f32(u)?;
                report.issued[f].0[d] = if x.is_finite() { x } else { 0.5 };
            }
            ControllerMessage::ExecReport(report)
        }
    })
}

fn seal(sealer: &mut Sealer, msg: S1ControllerMessage) -> Sealed {
    let counter = sealer.sent() + 1;
    let mut out = vec![0u8; OUT];
    let n = framing::encode_sealed(&msg, sealer, &mut out).expect("an S1 message fits");
    out.truncate(n);
    Sealed {
        counter,
        frame: out,
        msg,
    }
}

/// Delivers `s` to `opener`: it opens, with the message sealed, exactly when its counter is
/// above the last one accepted; else it is refused as a replay and the counter stays.
fn deliver(s: &Sealed, opener: &mut Opener) {
    let last = opener.last();
    let mut c = s.frame.clone();
    let got = framing::decode_sealed_frame::<S1ControllerMessage>(&mut c, opener);
    if s.counter > last {
        assert_eq!(got.expect("a fresh frame opens"), s.msg);
        assert_eq!(opener.last(), s.counter);
    } else {
        assert_eq!(
            got,
            Err(FrameError::Auth(AuthError::Replayed {
                counter: s.counter,
                last
            }))
        );
        assert_eq!(opener.last(), last);
    }
}

fn run(u: &mut Unstructured<'_>) -> Result<()> {
    let mut key_bytes: [u8; 32] = u.arbitrary()?;
    key_bytes[0] |= 1; // not the public key
    let key = Key::from_bytes(key_bytes);
    let (controller, host) = (Nonce(u.arbitrary()?), Nonce(u.arbitrary()?));
    let mut sealer = Sealer::new(&key, Role::Controller, &controller, &host);
    let mut opener = Opener::new(&key, Role::Controller, &controller, &host);
    let mut reflected = Opener::new(&key, Role::Host, &controller, &host);
    let mut other_host = host;
    other_host.0[0] ^= 1;
    let mut other_session = Opener::new(&key, Role::Controller, &controller, &other_host);
    let mut sent: Vec<Sealed> = Vec::new();
    let mut stream = FrameDecoder::<OUT>::new();

    while !u.is_empty() {
        let last = opener.last();
        match u.int_in_range(0u8..=5)? {
            // Seal and deliver at once, through both decoders.
            0 | 1 => {
                let s = seal(&mut sealer, message(u)?);
                let mut a = s.frame.clone();
                assert!(
                    framing::decode_sealed_frame::<S1ControllerMessage>(&mut a, &mut reflected)
                        .is_err()
                );
                let mut b = s.frame.clone();
                assert!(
                    framing::decode_sealed_frame::<S1ControllerMessage>(&mut b, &mut other_session)
                        .is_err()
                );
                let mut streamed = opener.clone();
                let (body, rest) = stream.feed_raw(&s.frame);
                assert!(rest.is_empty());
                let body = body.expect("a whole frame").expect("a valid frame");
                let via_stream = streamed
                    .open(body)
                    .map(framing::decode_message::<S1ControllerMessage>);
                deliver(&s, &mut opener);
                if let Ok(via_stream) = via_stream {
                    assert_eq!(via_stream.expect("decodes"), s.msg);
                }
                sent.push(s);
            }
            // Seal and hold back (delivered later, out of order, by the next arm).
            2 => {
                let s = seal(&mut sealer, message(u)?);
                sent.push(s);
            }
            // Deliver an earlier frame again (or for the first time, late).
            3 if !sent.is_empty() => {
                let i = u.choose_index(sent.len())?;
                deliver(&sent[i], &mut opener);
            }
            // A sent frame with one byte changed, or cut short: refused, counter unmoved.
            4 if !sent.is_empty() => {
                let i = u.choose_index(sent.len())?;
                let mut c = sent[i].frame.clone();
                if u.arbitrary()? {
                    let at = u.choose_index(c.len() - 1)?; // not the delimiter
                    let flip: u8 = u.int_in_range(1..=255)?;
                    c[at] ^= flip;
                } else {
                    let keep = u.choose_index(c.len() - 1)?;
                    c.truncate(keep);
                    c.push(framing::DELIMITER);
                }
                assert!(
                    framing::decode_sealed_frame::<S1ControllerMessage>(&mut c, &mut opener)
                        .is_err()
                );
                assert_eq!(opener.last(), last);
            }
            // Bytes made up by the fuzzer, with a correct CRC so the tag check is reached.
            _ => {
                let len = u.int_in_range(0usize..=600)?;
                let body = u.bytes(len.min(u.len()))?;
                let mut payload = body.to_vec();
                payload.extend_from_slice(&framing::crc32(body).to_le_bytes());
                let mut frame = vec![0u8; payload.len() + payload.len() / 254 + 2];
                let n = cobs::encode(&payload, &mut frame);
                frame.truncate(n);
                frame.push(framing::DELIMITER);
                let got =
                    framing::decode_sealed_frame::<S1ControllerMessage>(&mut frame, &mut opener);
                assert!(
                    matches!(got, Err(FrameError::Auth(_) | FrameError::Truncated)),
                    "{got:?}"
                );
                assert_eq!(opener.last(), last);
            }
        }
    }
    Ok(())
}
