//! The stream decoder never panics, whatever arrives and however it is split; every message
//! it accepts re-encodes and decodes again; and its COBS agrees with the `cobs` crate's.
#![no_main]

use libfuzzer_sys::fuzz_target;
use protocol::framing::{
    self, FrameDecoder, FrameError, S1_CONTROLLER_FRAME_MAX, S1_HOST_FRAME_MAX,
};
use protocol::{S1ControllerMessage, S1HostMessage};
use serde::Serialize;

/// Size of the decoder checked against the `cobs` crate.
const ORACLE_MAX: usize = 8192;

fuzz_target!(|data: &[u8]| {
    // The first byte picks where the stream is split in two reads.
    let Some((&split, stream)) = data.split_first() else {
        return;
    };
    let (a, b) = stream.split_at(usize::from(split) * stream.len() / 256);

    let mut host = FrameDecoder::<S1_HOST_FRAME_MAX>::new();
    let mut controller = FrameDecoder::<S1_CONTROLLER_FRAME_MAX>::new();
    // A small MAX takes the overflow path often.
    let mut small = FrameDecoder::<64>::new();
    for part in [a, b] {
        for msg in host.decode_iter::<S1HostMessage>(part).flatten() {
            reencodes(&msg);
        }
        for msg in controller
            .decode_iter::<S1ControllerMessage>(part)
            .flatten()
        {
            reencodes(&msg);
        }
        for outcome in small.decode_iter::<S1ControllerMessage>(part) {
            let _ = outcome;
        }
    }

    // One shot over the whole input.
    let _ = framing::decode_frame::<S1HostMessage>(&mut stream.to_vec());

    // The first span against the reference COBS decoder (one that fits the decoder: the
    // seed streams make inputs longer than it).
    let body = stream.split(|&b| b == 0).next().unwrap_or_default();
    if !body.is_empty() && body.len() < ORACLE_MAX {
        let mut theirs = body.to_vec();
        let reference = cobs::decode_in_place(&mut theirs).ok();
        let mut frame = body.to_vec();
        frame.push(0);
        let mut decoder = FrameDecoder::<ORACLE_MAX>::new();
        match decoder.feed_raw(&frame).0 {
            Some(Ok(payload)) => {
                let n = reference.expect("the cobs crate accepts what the framing accepts");
                assert_eq!(&theirs[..n - framing::CRC_LEN], payload);
            }
            Some(Err(FrameError::Cobs)) => assert!(reference.is_none()),
            Some(Err(FrameError::Truncated | FrameError::BadCrc { .. })) => {
                assert!(reference.is_some())
            }
            other => panic!("unexpected outcome {other:?}"),
        }
    }
});

fn reencodes<T: Serialize>(msg: &T) {
    let mut out = vec![0u8; S1_HOST_FRAME_MAX];
    let n = framing::encode(msg, &mut out).expect("a decoded message re-encodes");
    let mut decoder = FrameDecoder::<S1_HOST_FRAME_MAX>::new();
    let (again, rest) = decoder.feed_raw(&out[..n]);
    assert!(rest.is_empty());
    assert!(matches!(again, Some(Ok(_))));
}
