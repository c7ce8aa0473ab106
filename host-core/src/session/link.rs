//! One end of the controller–host TCP link: `protocol` framing over a non-blocking stream.
//!
//! Both sides use it. Sending encodes one message as one frame (`COBS(postcard ++ crc32) ++
//! 00`); receiving feeds whatever bytes the socket has to a [`FrameDecoder`]. A damaged frame
//! (bad COBS, bad CRC, undecodable message, overlong) is counted in
//! [`LinkCounters::bad_frames`] and skipped: the decoder resynchronises at the next `00`, so
//! the frame after it is decoded as usual (`protocol/WIRE.md` §2).
//!
//! Once the handshake has proven the key ([`Link::authenticate`]), every frame sent carries
//! a counter and a MAC, and every frame received must too: one whose tag does not verify
//! (forged, altered, sent without the key) or whose counter is not above the last accepted
//! one (replayed, reordered) is counted in [`LinkCounters::auth_rejected`] and dropped
//! before it is decoded, so nothing of it is ever delivered.

use core::fmt;
use protocol::framing::{FrameError, decode_message, encode_sealed};
use protocol::{AuthError, FrameDecoder, SessionKeys, encode};
use serde::Serialize;
use serde::de::DeserializeOwned;
use std::io::{ErrorKind, Read, Write};
use std::marker::PhantomData;
use std::net::TcpStream;
use std::time::{Duration, Instant};

/// What a link saw and did.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct LinkCounters {
    /// Messages decoded.
    pub messages_in: u64,
    /// Messages sent.
    pub messages_out: u64,
    /// Bytes read from the stream.
    pub bytes_in: u64,
    /// Frames that failed to decode and were skipped.
    pub bad_frames: u64,
    /// Lone delimiters (a sender's flush; harmless, not counted as bad).
    pub empty_frames: u64,
    /// The last decoding error, for diagnostics.
    pub last_error: Option<FrameError>,
    /// Frames refused by the authentication (bad tag, replayed or reordered counter),
    /// dropped unread.
    pub auth_rejected: u64,
    /// The last authentication refusal.
    pub last_auth_error: Option<AuthError>,
}

impl LinkCounters {
    /// Adds `other`'s counts to these (the last errors become `other`'s, where it has one).
    pub fn add(&mut self, other: &LinkCounters) {
        self.messages_in = self.messages_in.saturating_add(other.messages_in);
        self.messages_out = self.messages_out.saturating_add(other.messages_out);
        self.bytes_in = self.bytes_in.saturating_add(other.bytes_in);
        self.bad_frames = self.bad_frames.saturating_add(other.bad_frames);
        self.empty_frames = self.empty_frames.saturating_add(other.empty_frames);
        self.auth_rejected = self.auth_rejected.saturating_add(other.auth_rejected);
        if other.last_error.is_some() {
            self.last_error.clone_from(&other.last_error);
        }
        if other.last_auth_error.is_some() {
            self.last_auth_error = other.last_auth_error;
        }
    }
}

/// Frames of one link that may fail authentication (bad tag, replayed or reordered
/// counter) before the link is dropped with [`LinkError::Forged`]. A genuine peer on TCP
/// never produces one; the bound leaves room for a few stray frames (a peer restarting
/// mid-frame) while a forger gets at most this many tries per connection.
pub const MAX_AUTH_FAILURES: u64 = 8;

/// Why the link stopped working.
#[derive(Debug)]
pub enum LinkError {
    /// The peer closed the connection.
    Closed,
    /// [`MAX_AUTH_FAILURES`] frames failed authentication: the link was shut down, and
    /// nothing it received after the last genuine frame was delivered.
    Forged {
        /// Frames refused by the authentication on this link.
        rejected: u64,
    },
    /// A socket error.
    Io(std::io::Error),
    /// A message could not be encoded (a bug: every message fits the buffer).
    Encode(FrameError),
}

impl fmt::Display for LinkError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Closed => f.write_str("the peer closed the connection"),
            Self::Forged { rejected } => write!(
                f,
                "dropped the link after {rejected} frames failed authentication (forged, \
                 altered or replayed)"
            ),
            Self::Io(e) => write!(f, "link socket error: {e}"),
            Self::Encode(e) => write!(f, "encoding a message: {e}"),
        }
    }
}

impl std::error::Error for LinkError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Self::Io(e) => Some(e),
            Self::Encode(e) => Some(e),
            Self::Closed | Self::Forged { .. } => None,
        }
    }
}

impl From<std::io::Error> for LinkError {
    fn from(e: std::io::Error) -> Self {
        Self::Io(e)
    }
}

/// How long a blocked write may wait for the peer to drain its receive buffer.
const WRITE_PATIENCE: Duration = Duration::from_secs(2);

/// A framed, non-blocking TCP link receiving `In` messages in frames of at most `MAX` bytes.
#[derive(Debug)]
pub struct Link<In, const MAX: usize> {
    stream: TcpStream,
    decoder: Box<FrameDecoder<MAX>>,
    pending: Vec<u8>,
    pos: usize,
    out: Vec<u8>,
    counters: LinkCounters,
    closed: bool,
    /// Set once [`MAX_AUTH_FAILURES`] frames failed authentication.
    forged: bool,
    keys: Option<Box<SessionKeys>>,
    _in: PhantomData<fn() -> In>,
}

impl<In: DeserializeOwned, const MAX: usize> Link<In, MAX> {
    /// Wraps a connected stream (made non-blocking, Nagle off: every message is urgent).
    pub fn new(stream: TcpStream) -> std::io::Result<Self> {
        stream.set_nodelay(true)?;
        stream.set_nonblocking(true)?;
        Ok(Self {
            stream,
            decoder: Box::new(FrameDecoder::new()),
            pending: Vec::with_capacity(16 * 1024),
            pos: 0,
            // Both directions' largest frames fit.
            out: vec![
                0;
                protocol::framing::S1_HOST_FRAME_MAX
                    .max(protocol::framing::S1_CONTROLLER_FRAME_MAX)
            ],
            counters: LinkCounters::default(),
            closed: false,
            forged: false,
            keys: None,
            _in: PhantomData,
        })
    }

    /// From now on every frame sent is sealed with `keys`, and every frame received must
    /// open with them (the handshake's last step on both sides).
    pub fn authenticate(&mut self, keys: SessionKeys) {
        self.keys = Some(Box::new(keys));
    }

    /// Whether [`Self::authenticate`] was called.
    pub fn is_authenticated(&self) -> bool {
        self.keys.is_some()
    }

    /// Sends one message as one frame (sealed once authenticated).
    pub fn send<T: Serialize>(&mut self, msg: &T) -> Result<(), LinkError> {
        self.check_forged()?;
        let len = match self.keys.as_mut() {
            Some(keys) => encode_sealed(msg, &mut keys.sealer, &mut self.out),
            None => encode(msg, &mut self.out),
        }
        .map_err(LinkError::Encode)?;
        let frame = self
            .out
            .get(..len)
            .ok_or(LinkError::Encode(FrameError::BufferTooSmall))?;
        write_all(&mut self.stream, frame)?;
        self.counters.messages_out += 1;
        Ok(())
    }

    /// Sends raw bytes (tests: garbage on the stream).
    pub fn send_raw(&mut self, bytes: &[u8]) -> Result<(), LinkError> {
        write_all(&mut self.stream, bytes)
    }

    /// The next message the stream has now, if any; never blocks.
    pub fn try_recv(&mut self) -> Result<Option<In>, LinkError> {
        loop {
            self.check_forged()?;
            if let Some(msg) = self.decode_pending() {
                return Ok(Some(msg));
            }
            self.check_forged()?;
            if self.closed {
                return Err(LinkError::Closed);
            }
            if !self.fill()? {
                return Ok(None);
            }
        }
    }

    /// The next message within `timeout`, if one comes.
    pub fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<In>, LinkError> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(msg) = self.try_recv()? {
                return Ok(Some(msg));
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Ok(None);
            }
            // Polling keeps one code path for both sides; 200 µs is far below a frame.
            std::thread::sleep(left.min(Duration::from_micros(200)));
        }
    }

    /// Counters so far.
    pub fn counters(&self) -> &LinkCounters {
        &self.counters
    }

    /// Whether the peer closed the connection.
    pub fn is_closed(&self) -> bool {
        self.closed
    }

    /// Whether the link was dropped after [`MAX_AUTH_FAILURES`] failed authentications.
    pub fn is_forged(&self) -> bool {
        self.forged
    }

    /// [`LinkError::Forged`] once the link has given up on its peer.
    fn check_forged(&self) -> Result<(), LinkError> {
        if self.forged {
            Err(LinkError::Forged {
                rejected: self.counters.auth_rejected,
            })
        } else {
            Ok(())
        }
    }

    /// The stream.
    pub fn stream(&self) -> &TcpStream {
        &self.stream
    }

    /// Reads what the socket has; `false` when nothing was there.
    fn fill(&mut self) -> Result<bool, LinkError> {
        let mut buf = [0u8; 8192];
        match self.stream.read(&mut buf) {
            Ok(0) => {
                self.closed = true;
                Ok(true)
            }
            Ok(n) => {
                if self.pos >= self.pending.len() {
                    self.pending.clear();
                    self.pos = 0;
                }
                self.pending
                    .extend_from_slice(buf.get(..n).unwrap_or_default());
                self.counters.bytes_in += n as u64;
                Ok(true)
            }
            Err(e) if e.kind() == ErrorKind::WouldBlock => Ok(false),
            Err(e) if e.kind() == ErrorKind::Interrupted => Ok(true),
            Err(e) if e.kind() == ErrorKind::ConnectionReset => {
                self.closed = true;
                Ok(true)
            }
            Err(e) => Err(e.into()),
        }
    }

    fn decode_pending(&mut self) -> Option<In> {
        while self.pos < self.pending.len() {
            let input = self.pending.get(self.pos..).unwrap_or_default();
            let (outcome, rest) = self.decoder.feed_raw(input);
            self.pos += input.len() - rest.len();
            let outcome = outcome.map(|body| match self.keys.as_mut() {
                Some(keys) => keys
                    .opener
                    .open(body?)
                    .map_err(FrameError::Auth)
                    .and_then(decode_message::<In>),
                None => decode_message::<In>(body?),
            });
            match outcome {
                None => {}
                Some(Ok(msg)) => {
                    self.counters.messages_in += 1;
                    return Some(msg);
                }
                Some(Err(FrameError::Empty)) => self.counters.empty_frames += 1,
                Some(Err(FrameError::Auth(e))) => {
                    self.counters.auth_rejected = self.counters.auth_rejected.saturating_add(1);
                    self.counters.last_auth_error = Some(e);
                    if self.counters.auth_rejected >= MAX_AUTH_FAILURES {
                        // Nothing more from this peer is read or delivered.
                        self.forged = true;
                        self.pending.clear();
                        self.pos = 0;
                        let _ = self.stream.shutdown(std::net::Shutdown::Both);
                        return None;
                    }
                }
                Some(Err(e)) => {
                    self.counters.bad_frames += 1;
                    self.counters.last_error = Some(e);
                }
            }
        }
        None
    }
}

fn write_all(stream: &mut TcpStream, mut bytes: &[u8]) -> Result<(), LinkError> {
    let deadline = Instant::now() + WRITE_PATIENCE;
    while !bytes.is_empty() {
        match stream.write(bytes) {
            Ok(0) => return Err(LinkError::Closed),
            Ok(n) => bytes = bytes.get(n..).unwrap_or_default(),
            Err(e) if e.kind() == ErrorKind::WouldBlock => {
                if Instant::now() > deadline {
                    return Err(LinkError::Io(e));
                }
                std::thread::sleep(Duration::from_micros(200));
            }
            Err(e) if e.kind() == ErrorKind::Interrupted => {}
            Err(e)
                if matches!(
                    e.kind(),
                    ErrorKind::BrokenPipe
                        | ErrorKind::ConnectionReset
                        | ErrorKind::ConnectionAborted
                ) =>
            {
                return Err(LinkError::Closed);
            }
            Err(e) => return Err(LinkError::Io(e)),
        }
    }
    Ok(())
}
