//! Helpers shared by the fuzz targets: numbers drawn from the fuzzer's bytes with a bias
//! toward the values that matter (small exact numbers, limits, non-finite ones).

use libfuzzer_sys::arbitrary::{Result, Unstructured};
use serde::Serialize;
use serde::de::DeserializeOwned;

/// Any `f32`: mostly small exact values, sometimes extremes or non-finite, sometimes raw bits.
pub fn any_f32(u: &mut Unstructured<'_>) -> Result<f32> {
    Ok(match u.int_in_range(0u8..=9)? {
        0..=5 => f32::from(u.int_in_range(-400i16..=400)?) * 0.0125,
        6 => *u.choose(&[
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            -0.0,
            f32::MAX,
            f32::MIN,
            f32::MIN_POSITIVE,
            1.0e6,
            -1.0e6,
        ])?,
        _ => f32::from_bits(u.arbitrary()?),
    })
}

/// Any `u16`, usually `near` or close to it.
pub fn near_u16(u: &mut Unstructured<'_>, near: u16) -> Result<u16> {
    Ok(match u.int_in_range(0u8..=7)? {
        0..=4 => near,
        5 => near.wrapping_add(u.int_in_range(0..=2)?).wrapping_sub(1),
        _ => u.arbitrary()?,
    })
}

/// Any `u32`, usually `near` or close to it.
pub fn near_u32(u: &mut Unstructured<'_>, near: u32) -> Result<u32> {
    Ok(match u.int_in_range(0u8..=7)? {
        0..=4 => near,
        5 => near.wrapping_add(u.int_in_range(0..=2)?).wrapping_sub(1),
        _ => u.arbitrary()?,
    })
}

/// Longest frame [`through_wire`] takes: more than any message of the targets needs.
pub const WIRE_MAX: usize = 8192;

/// Encodes `msg` as a frame and decodes it again with a streaming decoder.
pub fn through_wire<T: Serialize + DeserializeOwned>(msg: &T) -> T {
    const MAX: usize = WIRE_MAX;
    let mut out = vec![0u8; MAX];
    let n = protocol::framing::encode(msg, &mut out).expect("a message fits its frame size");
    let mut decoder = protocol::FrameDecoder::<MAX>::new();
    let (decoded, rest) = decoder.feed::<T>(&out[..n]);
    assert!(rest.is_empty(), "one frame, one message");
    decoded
        .expect("a whole frame")
        .expect("an encoded message decodes")
}
