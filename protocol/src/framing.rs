//! Framing for byte streams (TCP, serial): `COBS(postcard(msg) ++ crc32_le) ++ 0x00`.
//!
//! - The payload is the postcard encoding of one message ([`crate::messages`]).
//! - A CRC-32 (CRC-32/ISO-HDLC, the zlib / Ethernet CRC) over the payload follows it,
//!   little-endian (postcard's own CRC flavor uses the same order).
//! - The whole is COBS-encoded, so `0x00` never occurs inside a frame, and one `0x00`
//!   ends it. A receiver that starts mid-stream, or sees garbage, resynchronises at the
//!   next `0x00`: only the damaged span is lost, never the frame after it.
//!
//! Choice of COBS implementation. The `cobs` crate (the reference Rust COBS, maintained
//! with postcard) is the oracle: unit tests, property tests and the fuzz target check this
//! module's encoder and decoder against it byte for byte. The framing itself does not call
//! it, for two reasons. Its encoder needs disjoint input and output buffers, that is a
//! second frame-sized buffer on the controller's stack; here postcard writes the payload to
//! the back of the caller's buffer and COBS moves it forward in place. Its decoder moves one
//! byte per step (about 1.7 µs on an S1 chunk, a third of the 5 µs budget for encode plus
//! decode); here each block is one `copy_within`. postcard's `CobsAccumulator` does not fit
//! either: it deserializes straight out of the COBS data, leaving no place for the CRC
//! check, and a too-long frame is not a typed error.

use core::fmt;

use crc::{CRC_32_ISO_HDLC, Crc, Table};
use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::auth::{AUTH_OVERHEAD, AuthError, NONCE_LEN, Opener, Sealer, TAG_LEN};
use crate::messages::{S1_ACTION_DIMS, S1_BUDGET, S1_HORIZON, S1_STATE_DIMS};

/// Bytes of the CRC-32 that follows the payload.
pub const CRC_LEN: usize = 4;

/// The byte that ends every frame (and never occurs inside one).
pub const DELIMITER: u8 = 0x00;

/// CRC-32/ISO-HDLC, slice-by-16. Sixteen lookup tables (16 KiB of read-only data) make it
/// 9 to 10 times faster than one table on S1 payloads of 0.75 to 4 KB (`benches/crc.rs`,
/// both measured in one run on a 2-core x86-64 host); the controller has the flash to
/// spare. No CRC instruction helps on x86: SSE4.2's computes CRC-32C, another polynomial.
static CRC32: Crc<u32, Table<16>> = Crc::<u32, Table<16>>::new(&CRC_32_ISO_HDLC);

/// CRC-32 of `bytes` as used by the framing (exposed so tests and tools agree on it).
pub fn crc32(bytes: &[u8]) -> u32 {
    CRC32.checksum(bytes)
}

/// Longest frame (delimiter included) that a payload of at most `max_payload` bytes needs.
///
/// COBS adds at most one byte per 254 plus one; the delimiter adds one more. On top of that
/// [`encode`] needs `n / 254 + 1` bytes of room to encode in place, so a buffer of this size
/// always suffices. Also the right `MAX` for a [`FrameDecoder`] of those messages.
pub const fn max_frame_len(max_payload: usize) -> usize {
    let n = max_payload.saturating_add(CRC_LEN);
    n.saturating_add((n / 254).saturating_mul(2))
        .saturating_add(3)
}

// Postcard sizes: a varint u16 takes at most 3 bytes, a varint u32 5, an f32 always 4, a
// bool 1, an enum discriminant 1 (fewer than 128 variants). Arrays carry no length prefix.
const U16: usize = 3;
const U32: usize = 5;
const F32: usize = 4;
const LOOP_CONFIG: usize = 4 * U16;

const fn max(a: usize, b: usize) -> usize {
    if a > b { a } else { b }
}

/// Largest postcard encoding of a [`crate::HelloReply`].
pub const HELLO_REPLY_MAX: usize = 1 + max(U16 + NONCE_LEN, 1 + max(2 * U16, LOOP_CONFIG));

/// Largest postcard encoding of a [`crate::ControllerMessage<D, S, N>`].
pub const fn controller_payload_max(d: usize, s: usize, n: usize) -> usize {
    let hello = U16 + LOOP_CONFIG + 5 * d * F32 + NONCE_LEN;
    let request = 3 * U32 + s * F32 + n * d * F32;
    let report = 2 * U32 + n * d * F32 + 4 * U16 + 3;
    let episode_end = 2 * U32 + 1;
    let telemetry = 6 * U32;
    let fault = 2 * U32 + 1;
    1 + max(
        max(max(hello, TAG_LEN), request),
        max(max(report, episode_end), max(telemetry, fault)),
    )
}

/// Largest postcard encoding of a [`crate::HostMessage<D, H>`].
pub const fn host_payload_max(d: usize, h: usize) -> usize {
    let episode_start = U32;
    let chunk = 3 * U32 + h * d * F32 + 1;
    let episode_end = 2 * U32 + 1;
    1 + max(
        max(max(HELLO_REPLY_MAX, TAG_LEN), episode_start),
        max(chunk, episode_end),
    )
}

/// Longest (authenticated) frame of an [`crate::S1ControllerMessage`]: size of the host's
/// decoder and of the controller's encode buffer.
pub const S1_CONTROLLER_FRAME_MAX: usize =
    max_frame_len(controller_payload_max(S1_ACTION_DIMS, S1_STATE_DIMS, S1_BUDGET) + AUTH_OVERHEAD);

/// Longest (authenticated) frame of an [`crate::S1HostMessage`] (a full chunk): size of the
/// controller's decoder and of the host's encode buffer.
pub const S1_HOST_FRAME_MAX: usize =
    max_frame_len(host_payload_max(S1_ACTION_DIMS, S1_HORIZON) + AUTH_OVERHEAD);

/// Why a frame could not be encoded or decoded.
#[derive(Debug, Clone, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum FrameError {
    /// Encoding: the output buffer cannot hold the frame (see [`max_frame_len`]).
    BufferTooSmall,
    /// Decoding: more bytes than the decoder's `MAX` arrived before a delimiter; the rest of
    /// that span is dropped up to the next delimiter.
    Overflow,
    /// Decoding: a delimiter with nothing before it. Harmless: a sender may send a lone
    /// `0x00` to flush a receiver's partial frame.
    Empty,
    /// Decoding: the bytes are not valid COBS.
    Cobs,
    /// Decoding: the frame is shorter than its CRC.
    Truncated,
    /// Decoding: the CRC does not match the payload.
    BadCrc {
        /// CRC carried by the frame.
        received: u32,
        /// CRC computed over the received payload.
        computed: u32,
    },
    /// postcard could not encode or decode the message.
    Postcard(postcard::Error),
    /// Decoding: the message ended before the payload did.
    TrailingBytes,
    /// An authenticated frame's counter or tag was refused (or, encoding, the counter ran
    /// out).
    Auth(AuthError),
}

impl fmt::Display for FrameError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::BufferTooSmall => f.write_str("output buffer too small for the frame"),
            Self::Overflow => f.write_str("frame longer than the decoder's maximum"),
            Self::Empty => f.write_str("empty frame"),
            Self::Cobs => f.write_str("invalid COBS encoding"),
            Self::Truncated => f.write_str("frame shorter than its CRC"),
            Self::BadCrc { received, computed } => {
                write!(
                    f,
                    "bad CRC: frame has {received:#010x}, payload gives {computed:#010x}"
                )
            }
            Self::Postcard(e) => write!(f, "postcard: {e}"),
            Self::TrailingBytes => f.write_str("bytes left after the message"),
            Self::Auth(e) => write!(f, "authentication: {e}"),
        }
    }
}

impl core::error::Error for FrameError {}

/// Encodes `msg` as one frame (delimiter included) at the start of `out`; returns its length.
///
/// Allocation-free and in place: `out` needs [`max_frame_len`] of the payload, not twice it.
pub fn encode<T: Serialize + ?Sized>(msg: &T, out: &mut [u8]) -> Result<usize, FrameError> {
    encode_with(msg, out, None)
}

/// As [`encode`], for the frames after the handshake: the payload is followed by the
/// sealer's counter and tag, `COBS(payload ‖ counter ‖ tag ‖ crc32) ‖ 00` (`WIRE.md` §2).
/// Needs [`crate::auth::AUTH_OVERHEAD`] more bytes than [`encode`].
pub fn encode_sealed<T: Serialize + ?Sized>(
    msg: &T,
    sealer: &mut Sealer,
    out: &mut [u8],
) -> Result<usize, FrameError> {
    encode_with(msg, out, Some(sealer))
}

fn encode_with<T: Serialize + ?Sized>(
    msg: &T,
    out: &mut [u8],
    sealer: Option<&mut Sealer>,
) -> Result<usize, FrameError> {
    let trailer = if sealer.is_some() { AUTH_OVERHEAD } else { 0 };
    let len = out.len();
    // Room that lets COBS move the payload forward without overtaking unread bytes.
    let start = 1 + len / 254;
    // The payload and its CRC end before the delimiter's slot.
    let end = len
        .checked_sub(1 + CRC_LEN + trailer)
        .filter(|&end| end >= start)
        .ok_or(FrameError::BufferTooSmall)?;
    let region = out.get_mut(start..end).ok_or(FrameError::BufferTooSmall)?;
    let payload_len = postcard::to_slice(msg, region)
        .map_err(|e| match e {
            postcard::Error::SerializeBufferFull => FrameError::BufferTooSmall,
            other => FrameError::Postcard(other),
        })?
        .len();
    let mut payload_end = start + payload_len;
    if let Some(sealer) = sealer {
        let seal = sealer
            .seal(
                out.get(start..payload_end)
                    .ok_or(FrameError::BufferTooSmall)?,
            )
            .map_err(FrameError::Auth)?;
        out.get_mut(payload_end..payload_end + AUTH_OVERHEAD)
            .ok_or(FrameError::BufferTooSmall)?
            .copy_from_slice(&seal);
        payload_end += AUTH_OVERHEAD;
    }
    let payload_len = payload_end - start;
    let crc = crc32(
        out.get(start..payload_end)
            .ok_or(FrameError::BufferTooSmall)?,
    );
    out.get_mut(payload_end..payload_end + CRC_LEN)
        .ok_or(FrameError::BufferTooSmall)?
        .copy_from_slice(&crc.to_le_bytes());
    let encoded = cobs_encode_in_place(out, start, payload_len + CRC_LEN)
        .ok_or(FrameError::BufferTooSmall)?;
    *out.get_mut(encoded).ok_or(FrameError::BufferTooSmall)? = DELIMITER;
    Ok(encoded + 1)
}

/// Position of the first zero byte, eight bytes at a time (the classic "has a zero byte"
/// bit trick): the decoder scans every byte it receives for the delimiter.
fn find_zero(bytes: &[u8]) -> Option<usize> {
    const LOW: u64 = 0x0101_0101_0101_0101;
    const HIGH: u64 = 0x8080_8080_8080_8080;
    let mut words = bytes.chunks_exact(8);
    let mut at = 0;
    for word in &mut words {
        let mut w = [0u8; 8];
        w.copy_from_slice(word);
        let v = u64::from_le_bytes(w);
        if v.wrapping_sub(LOW) & !v & HIGH != 0 {
            return word.iter().position(|&b| b == 0).map(|p| at + p);
        }
        at += 8;
    }
    words
        .remainder()
        .iter()
        .position(|&b| b == 0)
        .map(|p| at + p)
}

/// COBS-decodes `buf` (no zero byte in it) in place; returns the decoded length.
///
/// Same result as `cobs::decode_in_place` for every valid input; a block that runs past
/// the end is an error.
fn cobs_decode_in_place(buf: &mut [u8]) -> Result<usize, FrameError> {
    let len = buf.len();
    let mut read = 0;
    let mut write = 0;
    while read < len {
        let code = usize::from(*buf.get(read).ok_or(FrameError::Cobs)?);
        if code == 0 {
            return Err(FrameError::Cobs);
        }
        let block_end = read + code;
        if block_end > len {
            return Err(FrameError::Cobs);
        }
        // write <= read always: each block shrinks by its code byte.
        buf.copy_within(read + 1..block_end, write);
        write += code - 1;
        read = block_end;
        if code != 0xFF && read < len {
            *buf.get_mut(write).ok_or(FrameError::Cobs)? = 0;
            write += 1;
        }
    }
    Ok(write)
}

/// COBS-encodes `buf[start..start + len]` to `buf[0..]`; returns the encoded length.
///
/// Same output as `cobs::encode` (no trailing empty block after a final 254-byte run).
/// Needs `start >= 1 + len / 254`: the write position then never passes the read position,
/// as each 254-byte run without a zero adds one code byte and each zero is replaced by one.
fn cobs_encode_in_place(buf: &mut [u8], start: usize, len: usize) -> Option<usize> {
    let end = start.checked_add(len)?;
    if start < 1 + len / 254 || end > buf.len() {
        return None;
    }
    let mut read = start;
    let mut code_at = 0;
    loop {
        let window_end = end.min(read + 254);
        let window = buf.get(read..window_end)?;
        let zero = find_zero(window);
        let run = zero.unwrap_or(window.len());
        // Checked by the precondition; kept so a broken invariant is an error, not a panic.
        if code_at + 1 + run > read + run {
            return None;
        }
        buf.copy_within(read..read + run, code_at + 1);
        // run <= 254, so the code fits a byte.
        *buf.get_mut(code_at)? = u8::try_from(run + 1).ok()?;
        code_at += run + 1;
        match zero {
            Some(_) => {
                read += run + 1;
                if read == end {
                    // The data ended with a zero: one last, empty block.
                    *buf.get_mut(code_at)? = 1;
                    return Some(code_at + 1);
                }
            }
            None => {
                read = window_end;
                if read == end {
                    return Some(code_at);
                }
            }
        }
    }
}

/// Decodes one complete frame: its bytes, optionally followed by the one delimiter.
///
/// Decodes in place (the buffer is overwritten). Checks COBS, CRC, the message and that
/// nothing follows it.
pub fn decode_frame<T: DeserializeOwned>(frame: &mut [u8]) -> Result<T, FrameError> {
    decode_message(decode_payload(frame)?)
}

/// As [`decode_frame`], for an authenticated frame: also checks its tag and counter with
/// `opener` (which only advances on a frame whose tag verifies).
pub fn decode_sealed_frame<T: DeserializeOwned>(
    frame: &mut [u8],
    opener: &mut Opener,
) -> Result<T, FrameError> {
    let body = decode_payload(frame)?;
    decode_message(opener.open(body).map_err(FrameError::Auth)?)
}

/// The one message that fills `payload` exactly.
pub fn decode_message<T: DeserializeOwned>(payload: &[u8]) -> Result<T, FrameError> {
    let (msg, rest) = postcard::take_from_bytes(payload).map_err(FrameError::Postcard)?;
    if rest.is_empty() {
        Ok(msg)
    } else {
        Err(FrameError::TrailingBytes)
    }
}

/// COBS-decodes `frame` in place and checks its CRC; returns the payload.
fn decode_payload(frame: &mut [u8]) -> Result<&[u8], FrameError> {
    let body_len = match frame.last() {
        None => return Err(FrameError::Empty),
        Some(&DELIMITER) => frame.len() - 1,
        Some(_) => frame.len(),
    };
    let frame = frame.get_mut(..body_len).ok_or(FrameError::Empty)?;
    if frame.is_empty() {
        return Err(FrameError::Empty);
    }
    if find_zero(frame).is_some() {
        return Err(FrameError::Cobs);
    }
    let decoded_len = cobs_decode_in_place(frame)?;
    let decoded = frame.get(..decoded_len).ok_or(FrameError::Cobs)?;
    let payload_len = decoded_len
        .checked_sub(CRC_LEN)
        .ok_or(FrameError::Truncated)?;
    let (payload, crc_bytes) = decoded.split_at(payload_len);
    let mut received = [0u8; CRC_LEN];
    received.copy_from_slice(crc_bytes);
    let received = u32::from_le_bytes(received);
    let computed = crc32(payload);
    if received == computed {
        Ok(payload)
    } else {
        Err(FrameError::BadCrc { received, computed })
    }
}

/// Streaming frame decoder: push bytes as they arrive, take frames out one by one.
///
/// `MAX` is the longest frame accepted, delimiter included ([`max_frame_len`],
/// [`S1_HOST_FRAME_MAX`], [`S1_CONTROLLER_FRAME_MAX`]). No allocation: one `MAX`-byte buffer.
/// Every error is for one span between delimiters; the decoder is ready for the next frame
/// right after it, so a damaged or overlong frame never costs the one that follows.
#[derive(Debug, Clone)]
pub struct FrameDecoder<const MAX: usize> {
    buf: [u8; MAX],
    len: usize,
    /// An overflow was reported; drop bytes up to the next delimiter.
    discarding: bool,
}

impl<const MAX: usize> Default for FrameDecoder<MAX> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const MAX: usize> FrameDecoder<MAX> {
    /// An empty decoder.
    pub const fn new() -> Self {
        Self {
            buf: [0; MAX],
            len: 0,
            discarding: false,
        }
    }

    /// Drops any partial frame (after a reconnect, say).
    pub fn reset(&mut self) {
        self.len = 0;
        self.discarding = false;
    }

    /// Bytes of the partial frame buffered so far.
    pub fn pending(&self) -> usize {
        self.len
    }

    /// Consumes `input` up to the end of the first frame (or error) it completes.
    ///
    /// Returns that outcome, with the CRC-checked payload borrowed from the decoder, and the
    /// unconsumed rest of `input`; `None` once all of `input` is consumed (a partial frame is
    /// kept for the next call).
    pub fn feed_raw<'d, 'i>(
        &'d mut self,
        mut input: &'i [u8],
    ) -> (Option<Result<&'d [u8], FrameError>>, &'i [u8]) {
        while !input.is_empty() {
            let (span, delimited, rest) = match find_zero(input) {
                Some(at) => {
                    let (span, rest) = input.split_at(at);
                    (span, true, rest.get(1..).unwrap_or_default())
                }
                None => (input, false, &input[input.len()..]),
            };
            input = rest;
            if self.discarding {
                if delimited {
                    self.discarding = false;
                }
                continue;
            }
            // One byte of MAX is the delimiter's.
            let room = MAX.saturating_sub(1).saturating_sub(self.len);
            if span.len() > room {
                self.len = 0;
                // Once the span has ended, the next byte already starts a new frame.
                self.discarding = !delimited;
                return (Some(Err(FrameError::Overflow)), input);
            }
            let end = self.len + span.len();
            match self.buf.get_mut(self.len..end) {
                Some(dst) => dst.copy_from_slice(span),
                None => {
                    self.len = 0;
                    self.discarding = !delimited;
                    return (Some(Err(FrameError::Overflow)), input);
                }
            }
            self.len = end;
            if delimited {
                self.len = 0;
                let outcome = match self.buf.get_mut(..end) {
                    Some(frame) => decode_payload(frame),
                    None => Err(FrameError::Overflow),
                };
                return (Some(outcome), input);
            }
        }
        (None, input)
    }

    /// As [`Self::feed_raw`], deserializing the frame's message.
    pub fn feed<'i, T: DeserializeOwned>(
        &mut self,
        input: &'i [u8],
    ) -> (Option<Result<T, FrameError>>, &'i [u8]) {
        let (outcome, rest) = self.feed_raw(input);
        let outcome = outcome.map(|payload| {
            let payload = payload?;
            let (msg, trailing) =
                postcard::take_from_bytes(payload).map_err(FrameError::Postcard)?;
            if trailing.is_empty() {
                Ok(msg)
            } else {
                Err(FrameError::TrailingBytes)
            }
        });
        (outcome, rest)
    }

    /// Every frame (or error) that `input` completes, in order; a trailing partial frame
    /// stays in the decoder.
    pub fn decode_iter<'d, 'i, T: DeserializeOwned>(
        &'d mut self,
        input: &'i [u8],
    ) -> Frames<'d, 'i, MAX, T> {
        Frames {
            decoder: self,
            input,
            _msg: core::marker::PhantomData,
        }
    }
}

/// Iterator of [`FrameDecoder::decode_iter`].
#[derive(Debug)]
pub struct Frames<'d, 'i, const MAX: usize, T> {
    decoder: &'d mut FrameDecoder<MAX>,
    input: &'i [u8],
    _msg: core::marker::PhantomData<fn() -> T>,
}

impl<const MAX: usize, T: DeserializeOwned> Iterator for Frames<'_, '_, MAX, T> {
    type Item = Result<T, FrameError>;

    fn next(&mut self) -> Option<Self::Item> {
        let (outcome, rest) = self.decoder.feed(self.input);
        self.input = rest;
        outcome
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn in_place_cobs_matches_the_cobs_crate_at_block_edges() {
        for len in [0usize, 1, 253, 254, 255, 508, 509, 600] {
            for zero_at in [None, Some(0), Some(len / 2), len.checked_sub(1)] {
                let mut data = [0x5Au8; 600];
                let data = &mut data[..len];
                if let Some(at) = zero_at.filter(|&at| at < len) {
                    data[at] = 0;
                }
                let mut expected = [0u8; 700];
                let n = cobs::encode(data, &mut expected);
                let start = 1 + len / 254;
                let mut buf = [0u8; 700];
                buf[start..start + len].copy_from_slice(data);
                let got = cobs_encode_in_place(&mut buf, start, len);
                assert_eq!(got, Some(n), "len {len} zero {zero_at:?}");
                assert_eq!(&buf[..n], &expected[..n], "len {len} zero {zero_at:?}");
            }
        }
    }

    #[test]
    fn in_place_decode_matches_the_cobs_crate() {
        let mut data = [0x5Au8; 600];
        for (i, b) in data.iter_mut().enumerate() {
            if i % 97 == 3 || i % 255 == 0 {
                *b = 0;
            }
        }
        for len in [0usize, 1, 2, 253, 254, 255, 508, 509, 600] {
            let mut encoded = [0u8; 700];
            let n = cobs::encode(&data[..len], &mut encoded);
            let mut ours = encoded;
            let got = cobs_decode_in_place(&mut ours[..n]);
            let mut theirs = encoded;
            let want = cobs::decode_in_place(&mut theirs[..n]).map_err(|_| FrameError::Cobs);
            assert_eq!(got, want, "len {len}");
            assert_eq!(got, Ok(len));
            assert_eq!(&ours[..len], &data[..len]);
        }
        assert_eq!(
            cobs_decode_in_place(&mut [0x03, 0x11]),
            Err(FrameError::Cobs)
        );
        assert_eq!(
            cobs_decode_in_place(&mut [0x02, 0x11, 0x05]),
            Err(FrameError::Cobs)
        );
    }

    #[test]
    fn find_zero_finds_the_first() {
        let mut bytes = [7u8; 40];
        assert_eq!(find_zero(&bytes), None);
        for at in [0, 5, 7, 8, 15, 33, 39] {
            bytes = [7u8; 40];
            bytes[at] = 0;
            bytes[39] = 0;
            assert_eq!(find_zero(&bytes), Some(at));
            assert_eq!(find_zero(&bytes[..at]), None);
        }
    }

    #[test]
    fn in_place_cobs_refuses_too_little_room() {
        let mut buf = [1u8; 600];
        assert_eq!(cobs_encode_in_place(&mut buf, 2, 508), None);
        assert_eq!(cobs_encode_in_place(&mut buf, 3, 598), None);
    }

    #[test]
    fn crc_is_iso_hdlc() {
        // The CRC catalogue's check value for "123456789".
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
    }
}
