//! Whatever bytes a server sends, decoding a reply returns a value or a typed error and
//! never panics: random bytes, and openpi's own reply (the golden vector) with bytes
//! changed, cut or added.

use openpi::ClientConfig;
use openpi::client::{decode_reply, zero_request};
use proptest::prelude::*;

fn golden_reply() -> Vec<u8> {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/reply.msgpack");
    std::fs::read(path).unwrap_or_default()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    #[test]
    fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        let _ = decode_reply(&ClientConfig::default(), &bytes, &zero_request());
    }

    #[test]
    fn a_damaged_reply_never_panics(
        edits in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..8),
        cut in any::<prop::sample::Index>(),
        extra in proptest::collection::vec(any::<u8>(), 0..4),
    ) {
        let mut bytes = golden_reply();
        prop_assert!(!bytes.is_empty());
        for (at, b) in edits {
            let i = at.index(bytes.len());
            bytes[i] = b;
        }
        bytes.truncate(cut.index(bytes.len() + 1));
        bytes.extend(extra);
        let _ = decode_reply(&ClientConfig::default(), &bytes, &zero_request());
    }
}

#[test]
fn the_undamaged_golden_reply_decodes() {
    let (chunk, token, timing) =
        decode_reply(&ClientConfig::default(), &golden_reply(), &zero_request()).expect("decodes");
    assert_eq!(chunk.frames[31].0[30], (31.0 * 31.0 + 30.0) / 16.0);
    assert_eq!(token.len(), 256);
    assert_eq!(timing.infer_ms, Some(11.25));
}
