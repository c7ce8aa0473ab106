//! Any bytes as a message payload, framed with a correct CRC: postcard decoding is reached
//! on every input (the stream target rarely gets a CRC right). Checks that the streaming and
//! one-shot decoders agree, that an accepted payload re-encodes to a canonical payload that
//! is never longer (and is the input itself when as long), and that the canonical form is a
//! fixed point.
#![no_main]

use libfuzzer_sys::fuzz_target;
use protocol::framing::{
    self, FrameDecoder, FrameError, S1_CONTROLLER_FRAME_MAX, S1_HOST_FRAME_MAX,
};
use protocol::{S1ControllerMessage, S1HostMessage};
use serde::Serialize;
use serde::de::DeserializeOwned;

fuzz_target!(|payload: &[u8]| {
    let mut body = payload.to_vec();
    body.extend_from_slice(&framing::crc32(payload).to_le_bytes());
    let mut frame = vec![0u8; body.len() + body.len() / 254 + 2];
    let n = cobs::encode(&body, &mut frame);
    frame.truncate(n);
    frame.push(framing::DELIMITER);

    check::<S1HostMessage, S1_HOST_FRAME_MAX>(&frame, payload);
    check::<S1ControllerMessage, S1_CONTROLLER_FRAME_MAX>(&frame, payload);
});

fn check<T: Serialize + DeserializeOwned, const MAX: usize>(frame: &[u8], payload: &[u8]) {
    let one_shot = framing::decode_frame::<T>(&mut frame.to_vec()).map(|m| canonical::<T>(&m));
    let mut decoder = FrameDecoder::<MAX>::new();
    let (streamed, rest) = decoder.feed::<T>(frame);
    assert!(rest.is_empty());
    let streamed = streamed.expect("a delimited frame completes");
    if frame.len() > MAX {
        assert_eq!(streamed.err(), Some(FrameError::Overflow));
    } else {
        assert_eq!(streamed.map(|m| canonical::<T>(&m)), one_shot);
    }
    match one_shot {
        Ok(again) => {
            assert!(again.len() <= payload.len(), "re-encoding grew the payload");
            if again.len() == payload.len() {
                assert_eq!(again, payload, "same length, other bytes");
            }
            // The canonical payload decodes to a message that encodes to it again.
            let msg: T = postcard::from_bytes(&again).expect("canonical payload decodes");
            assert_eq!(canonical::<T>(&msg), again);
        }
        // CRC and COBS are right by construction: only the message can be wrong.
        Err(FrameError::Postcard(_) | FrameError::TrailingBytes) => {}
        Err(other) => panic!("framing refused a valid frame: {other:?}"),
    }
}

/// The payload `msg` encodes to, through the framing's own encoder and decoder.
fn canonical<T: Serialize>(msg: &T) -> Vec<u8> {
    let mut out = vec![0u8; framing::max_frame_len(S1_HOST_FRAME_MAX)];
    let n = framing::encode(msg, &mut out).expect("a decoded message re-encodes");
    let mut decoder = FrameDecoder::<{ framing::max_frame_len(S1_HOST_FRAME_MAX) }>::new();
    let (payload, rest) = decoder.feed_raw(&out[..n]);
    assert!(rest.is_empty());
    payload
        .expect("one frame")
        .expect("own frame decodes")
        .to_vec()
}
