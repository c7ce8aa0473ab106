//! The TCP stream under the websocket: every read and write bounded by the deadline of the
//! operation in progress, and the websocket frames that pass counted.
//!
//! A socket read timeout bounds one `read` call, not an operation: a server that drips a
//! byte before each timeout expires would hold a reply (or the HTTP upgrade, or the
//! metadata frame) open for ever. Here each `read` and `write` first asks how much of the
//! operation's [`Wait`] is left and sets the socket timeout to that, so the operation as a
//! whole ends by its deadline whatever the server sends; past it, every call fails at once
//! with [`ErrorKind::WouldBlock`], which `tungstenite` treats as "try again later" (a
//! partly read frame stays in its buffer).
//!
//! The bytes read are also followed frame by frame ([`FrameCounter`]): a message split
//! into more than [`MAX_FRAGMENTS`] data frames (openpi's server sends one per message; a
//! hostile one, endless empty continuation frames) fails with [`TooFragmented`] as soon as
//! the frame after the cap begins.

use std::io::{self, ErrorKind, Read, Write};
use std::net::TcpStream;
use std::time::Instant;

/// Most data frames (first frame and continuations) one websocket message may have.
pub const MAX_FRAGMENTS: u32 = 1024;

/// How long the operation in progress may wait on the socket.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wait {
    /// Until this instant; past it nothing more is read or written.
    Until(Instant),
    /// Only what the socket has now (non-blocking).
    Poll,
}

/// The error of a read that found a message of more than [`MAX_FRAGMENTS`] data frames
/// (inside an [`io::Error`] of kind [`ErrorKind::Other`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("a websocket message of more than {MAX_FRAGMENTS} frames")]
pub struct TooFragmented;

/// Whether `e` is the [`TooFragmented`] refusal.
pub fn is_too_fragmented(e: &io::Error) -> bool {
    e.get_ref()
        .is_some_and(|inner| inner.downcast_ref::<TooFragmented>().is_some())
}

/// A [`TcpStream`] whose reads and writes end by the current [`Wait`].
#[derive(Debug)]
pub struct GuardedStream {
    tcp: TcpStream,
    wait: Wait,
    nonblocking: bool,
    /// Looks for the end of the HTTP upgrade response, then follows the frames.
    frames: FrameCounter,
}

impl GuardedStream {
    /// Wraps a connected stream; its first operation waits as `wait` says. The first bytes
    /// read are the server's HTTP upgrade response; frames are counted after it.
    pub fn new(tcp: TcpStream, wait: Wait) -> Self {
        Self {
            tcp,
            wait,
            nonblocking: false,
            frames: FrameCounter::after_http_head(),
        }
    }

    /// From now on, reads and writes wait as `wait` says.
    pub fn set_wait(&mut self, wait: Wait) {
        self.wait = wait;
    }

    /// The wait in force.
    pub fn wait(&self) -> Wait {
        self.wait
    }

    /// The underlying socket.
    pub fn tcp(&self) -> &TcpStream {
        &self.tcp
    }

    /// Readies the socket for one call: non-blocking to poll, or a timeout of what is left
    /// of the deadline (an error of kind `WouldBlock` once nothing is left).
    fn arm(&mut self, write: bool) -> io::Result<()> {
        match self.wait {
            Wait::Poll => {
                if !self.nonblocking {
                    self.tcp.set_nonblocking(true)?;
                    self.nonblocking = true;
                }
            }
            Wait::Until(deadline) => {
                let left = deadline.saturating_duration_since(Instant::now());
                if left.is_zero() {
                    return Err(io::Error::new(
                        ErrorKind::WouldBlock,
                        "the operation's deadline has passed",
                    ));
                }
                if self.nonblocking {
                    self.tcp.set_nonblocking(false)?;
                    self.nonblocking = false;
                }
                if write {
                    self.tcp.set_write_timeout(Some(left))?;
                } else {
                    self.tcp.set_read_timeout(Some(left))?;
                }
            }
        }
        Ok(())
    }
}

impl Read for GuardedStream {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        self.arm(false)?;
        let n = match self.tcp.read(buf) {
            // A timeout is reported as `TimedOut` on some systems; either way, later.
            Err(e) if e.kind() == ErrorKind::TimedOut => {
                return Err(io::Error::new(ErrorKind::WouldBlock, e));
            }
            other => other?,
        };
        if self.frames.feed(buf.get(..n).unwrap_or_default()) {
            return Err(io::Error::other(TooFragmented));
        }
        Ok(n)
    }
}

impl Write for GuardedStream {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.arm(true)?;
        match self.tcp.write(buf) {
            Err(e) if e.kind() == ErrorKind::TimedOut => {
                Err(io::Error::new(ErrorKind::WouldBlock, e))
            }
            other => other,
        }
    }

    fn flush(&mut self) -> io::Result<()> {
        self.tcp.flush()
    }
}

/// Follows a server's byte stream: first the HTTP response head (up to its blank line),
/// then websocket frame headers and payload lengths, counting the data frames of the
/// message in progress.
#[derive(Debug, Clone)]
pub struct FrameCounter {
    state: CounterState,
    /// Data frames of the message in progress (0 between messages).
    fragments: u32,
}

#[derive(Debug, Clone)]
enum CounterState {
    /// In the HTTP head: how many bytes of `\r\n\r\n` were last seen in a row.
    Http(u8),
    /// In a frame header: its bytes so far.
    Header { have: usize, bytes: [u8; 14] },
    /// In a payload: bytes left.
    Payload { left: u64 },
}

impl FrameCounter {
    /// A counter whose stream starts with an HTTP response head.
    pub fn after_http_head() -> Self {
        Self {
            state: CounterState::Http(0),
            fragments: 0,
        }
    }

    /// A counter whose stream starts at a frame boundary.
    pub fn at_frame_boundary() -> Self {
        Self {
            state: CounterState::Header {
                have: 0,
                bytes: [0; 14],
            },
            fragments: 0,
        }
    }

    /// Data frames of the message in progress.
    pub fn fragments(&self) -> u32 {
        self.fragments
    }

    /// Follows `bytes`; `true` once a message has more than [`MAX_FRAGMENTS`] data frames.
    pub fn feed(&mut self, mut bytes: &[u8]) -> bool {
        while let Some((&first, rest)) = bytes.split_first() {
            match &mut self.state {
                CounterState::Http(seen) => {
                    const END: &[u8; 4] = b"\r\n\r\n";
                    *seen = if first == END[usize::from(*seen)] {
                        *seen + 1
                    } else if first == b'\r' {
                        1
                    } else {
                        0
                    };
                    if *seen == 4 {
                        self.state = CounterState::Header {
                            have: 0,
                            bytes: [0; 14],
                        };
                    }
                    bytes = rest;
                }
                CounterState::Header { have, bytes: head } => {
                    if let Some(slot) = head.get_mut(*have) {
                        *slot = first;
                    }
                    *have += 1;
                    bytes = rest;
                    let Some((len, needed)) = header_length(head, *have) else {
                        continue;
                    };
                    if *have < needed {
                        continue;
                    }
                    let opcode = head[0] & 0x0f;
                    let fin = head[0] & 0x80 != 0;
                    if opcode & 0x08 == 0 {
                        // A data frame: continuation (0), text (1), binary (2) or reserved.
                        self.fragments = self.fragments.saturating_add(1);
                        if self.fragments > MAX_FRAGMENTS {
                            return true;
                        }
                        if fin {
                            self.fragments = 0;
                        }
                    }
                    self.state = CounterState::Payload { left: len };
                }
                CounterState::Payload { left } => {
                    let take = usize::try_from(*left)
                        .unwrap_or(usize::MAX)
                        .min(bytes.len());
                    *left -= take as u64;
                    bytes = bytes.get(take..).unwrap_or_default();
                }
            }
            if let CounterState::Payload { left: 0 } = self.state {
                self.state = CounterState::Header {
                    have: 0,
                    bytes: [0; 14],
                };
            }
        }
        false
    }
}

/// The payload length and the header's whole length, once `have` bytes of it show them.
fn header_length(head: &[u8; 14], have: usize) -> Option<(u64, usize)> {
    if have < 2 {
        return None;
    }
    let mask = if head[1] & 0x80 != 0 { 4 } else { 0 };
    let (extended, len) = match head[1] & 0x7f {
        126 => (2, None),
        127 => (8, None),
        n => (0, Some(u64::from(n))),
    };
    let needed = 2 + extended + mask;
    if have < 2 + extended {
        return None;
    }
    let len = len.unwrap_or_else(|| {
        head[2..2 + extended]
            .iter()
            .fold(0u64, |acc, &b| (acc << 8) | u64::from(b))
    });
    Some((len, needed))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn frame(fin: bool, opcode: u8, payload: &[u8]) -> Vec<u8> {
        let mut out = vec![(u8::from(fin) << 7) | opcode];
        match payload.len() {
            n if n < 126 => out.push(n as u8),
            n if n < 65536 => {
                out.push(126);
                out.extend((n as u16).to_be_bytes());
            }
            n => {
                out.push(127);
                out.extend((n as u64).to_be_bytes());
            }
        }
        out.extend_from_slice(payload);
        out
    }

    #[test]
    fn frames_are_followed_through_the_http_head_and_any_split() {
        let mut stream = b"HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\n\r\n".to_vec();
        // Metadata (one frame), a ping, a three-frame message with a 300-byte and a
        // 70000-byte payload, then the start of a fourth message.
        stream.extend(frame(true, 2, &[0x80]));
        stream.extend(frame(true, 9, b"hi"));
        stream.extend(frame(false, 2, &[1; 300]));
        stream.extend(frame(false, 0, &[2; 70_000]));
        stream.extend(frame(true, 0, &[]));
        stream.extend(frame(false, 2, &[3; 5]));
        for chunk in [1, 3, 7, 4096, stream.len()] {
            let mut c = FrameCounter::after_http_head();
            for piece in stream.chunks(chunk) {
                assert!(!c.feed(piece), "chunk {chunk}");
            }
            assert_eq!(c.fragments(), 1, "chunk {chunk}");
        }
    }

    #[test]
    fn endless_empty_continuations_trip_the_cap_on_the_first_frame_past_it() {
        let mut c = FrameCounter::at_frame_boundary();
        assert!(!c.feed(&frame(false, 2, &[])));
        for _ in 1..MAX_FRAGMENTS {
            assert!(!c.feed(&frame(false, 0, &[])));
        }
        assert_eq!(c.fragments(), MAX_FRAGMENTS);
        // Control frames in between are not data frames.
        assert!(!c.feed(&frame(true, 9, &[])));
        assert!(c.feed(&frame(false, 0, &[])));
    }

    #[test]
    fn a_finished_message_resets_the_count() {
        let mut c = FrameCounter::at_frame_boundary();
        for _ in 0..3 {
            for i in 0..MAX_FRAGMENTS {
                let fin = i + 1 == MAX_FRAGMENTS;
                let op = if i == 0 { 2 } else { 0 };
                assert!(!c.feed(&frame(fin, op, &[7; 3])));
            }
        }
        assert_eq!(c.fragments(), 0);
    }
}
