//! A leader arm (or a tracked hand, or any device that streams target poses) over UDP, as
//! the [`TeleopSource`] of absolute interventions.
//!
//! The device sends one datagram per pose, little-endian. Without a key (format 1):
//!
//! | bytes | field |
//! |---|---|
//! | 0..4 | magic `SRLP` |
//! | 4 | version, 1 |
//! | 5 | `K`, the number of values (as many as the configuration maps) |
//! | 6..10 | sequence number, `u32`, one more per datagram (wrapping) |
//! | 10..10 + 4K | `K` values, `f32` |
//!
//! With the project's key (`[teleop.udp] key`, format 2), authenticated:
//!
//! | bytes | field |
//! |---|---|
//! | 0..4 | magic `SRLP` |
//! | 4 | version, 2 |
//! | 5 | `K` |
//! | 6..10 | sequence number, `u32` |
//! | 10..18 | stream id: 8 random bytes, new each time the sender starts |
//! | 18..18 + 4K | `K` values, `f32` |
//! | then 16 | tag: HMAC-SHA-256(key, `"smoothrl-pose"` ‖ every byte before it), first 16 bytes ([`protocol::auth::pose_tag`]) |
//!
//! Every datagram is untrusted: [`parse_packet`] / [`parse_sealed_packet`] check its
//! length, magic, version, count, tag (in constant time, before anything else is read)
//! and that every value is finite, and a refused datagram is counted by kind and changes
//! nothing. A datagram from another address than the configured sender is dropped and
//! counted too. Without a key the stream only listens on loopback.
//!
//! **Sequence window.** A datagram is accepted while the stream is live (the last accepted
//! one is younger than `timeout_ms`) only if its sequence number is after the last one and
//! at most [`SEQUENCE_WINDOW`] ahead (UDP reorders and drops, but a live sender does not
//! skip thousands), so one forged datagram with a far jump cannot make the real sender's
//! datagrams look old. Once the stream has timed out, a restarted sender is followed from
//! its new sequence. With a key, forgeries never reach the window (their tag fails), a
//! replayed datagram is not after the last, and a stream id is only taken over once the
//! live stream has timed out and never again once it was replaced ([`RETIRED_STREAMS`]).
//!
//! While an absolute intervention runs, each chunk's frames `[n, H)` start at the request's
//! last committed frame (where the robot will be) and move towards the latest pose, each
//! mapped dim at most `max_speed` per second, so a jump in the stream (a dropped run of
//! datagrams, a bad calibration) becomes a bounded ramp rather than a step. A pose older
//! than `timeout_ms` is not followed: the target holds where the robot is, and the chunk is
//! counted as held.
//!
//! [`PoseFollower`] is the logic with time passed in, tested without sockets;
//! [`UdpPoseSource`] runs it on a receiving thread.

use crate::Action;
use crate::config::{PoseMap, UdpPoseConfig};
use crate::teleop::TeleopSource;
use host_core::DecisionInput;
use protocol::Key;
use protocol::auth::{TAG_LEN, Tag, pose_tag, verify_pose_tag};
use protocol::s1::{ACTION_DIMS, FRAME_RATE_HZ, REGION_FRAMES};
use std::collections::VecDeque;
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// The first four bytes of every datagram.
pub const MAGIC: [u8; 4] = *b"SRLP";
/// The format version without a key.
pub const VERSION: u8 = 1;
/// The authenticated format version (with the key).
pub const SEALED_VERSION: u8 = 2;
/// Bytes before the values (format 1).
pub const HEADER_LEN: usize = 10;
/// Bytes of a stream id (format 2).
pub const STREAM_ID_LEN: usize = 8;
/// Bytes before the values (format 2): the header and the stream id.
pub const SEALED_HEADER_LEN: usize = HEADER_LEN + STREAM_ID_LEN;
/// At most one value per S1 action dim.
pub const MAX_VALUES: usize = ACTION_DIMS;
/// The largest datagram of format 1: the header and [`MAX_VALUES`] values.
pub const MAX_PACKET_LEN: usize = HEADER_LEN + 4 * MAX_VALUES;
/// The largest datagram of format 2: header, stream id, values and tag.
pub const MAX_SEALED_PACKET_LEN: usize = SEALED_HEADER_LEN + 4 * MAX_VALUES + TAG_LEN;
/// How far ahead of the last accepted sequence number a datagram of a live stream may be.
pub const SEQUENCE_WINDOW: u32 = 1024;
/// Stream ids remembered after they were replaced: their datagrams are replays.
pub const RETIRED_STREAMS: usize = 64;

/// One accepted datagram.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PosePacket {
    /// The sender's sequence number.
    pub sequence: u32,
    /// The sender's stream id (format 2; `None` for format 1).
    pub stream: Option<[u8; STREAM_ID_LEN]>,
    /// How many of `values` the datagram carried.
    pub count: usize,
    /// The values, `count` of them (the rest zero).
    pub values: [f32; MAX_VALUES],
}

impl PosePacket {
    /// The values the datagram carried.
    pub fn values(&self) -> &[f32] {
        &self.values[..self.count]
    }
}

/// Why a datagram was refused.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum PacketError {
    /// Shorter than the header.
    #[error("{0} bytes, shorter than the {HEADER_LEN}-byte header")]
    Short(usize),
    /// Not this format.
    #[error("magic {0:02x?}, not `SRLP`")]
    Magic([u8; 4]),
    /// A version this side does not know.
    #[error("version {0}; only {VERSION} is known")]
    Version(u8),
    /// Not as many values as the configuration maps.
    #[error("{count} values where the configuration maps {expected}")]
    Count {
        /// Values in the header.
        count: u8,
        /// Values the configuration maps.
        expected: usize,
    },
    /// The datagram's length does not match its count.
    #[error("{len} bytes for {count} values; that needs exactly {needed}")]
    Length {
        /// The datagram's length.
        len: usize,
        /// Values in the header.
        count: u8,
        /// The length they need.
        needed: usize,
    },
    /// A value is NaN or infinite.
    #[error("value {index} is not finite")]
    NotFinite {
        /// Its index in the datagram.
        index: usize,
    },
    /// With a key: not of the authenticated format, or its tag does not verify (forged,
    /// altered, or sent with another key).
    #[error("not authenticated with the pose stream's key")]
    Unauthenticated,
}

/// Checks and decodes one datagram of format 1 that must carry `expected` values.
pub fn parse_packet(bytes: &[u8], expected: usize) -> Result<PosePacket, PacketError> {
    let (sequence, count) = parse_header(bytes, VERSION, expected)?;
    let needed = HEADER_LEN + 4 * usize::from(count);
    if bytes.len() != needed {
        return Err(PacketError::Length {
            len: bytes.len(),
            count,
            needed,
        });
    }
    let values = parse_values(bytes.get(HEADER_LEN..).unwrap_or_default())?;
    Ok(PosePacket {
        sequence,
        stream: None,
        count: usize::from(count),
        values,
    })
}

/// Checks and decodes one datagram of format 2 that must carry `expected` values and the
/// tag of `key`. The tag is checked before any value is read; a datagram of format 1, or
/// one whose tag fails, is [`PacketError::Unauthenticated`].
pub fn parse_sealed_packet(
    bytes: &[u8],
    expected: usize,
    key: &Key,
) -> Result<PosePacket, PacketError> {
    if bytes.get(4) == Some(&VERSION) {
        return Err(PacketError::Unauthenticated);
    }
    let (sequence, count) = parse_header(bytes, SEALED_VERSION, expected)?;
    let body_len = SEALED_HEADER_LEN + 4 * usize::from(count);
    let needed = body_len + TAG_LEN;
    if bytes.len() != needed {
        return Err(PacketError::Length {
            len: bytes.len(),
            count,
            needed,
        });
    }
    let (body, tag) = bytes.split_at(body_len);
    let mut t = [0u8; TAG_LEN];
    t.copy_from_slice(tag);
    if !verify_pose_tag(key, body, &Tag(t)) {
        return Err(PacketError::Unauthenticated);
    }
    let mut stream = [0u8; STREAM_ID_LEN];
    stream.copy_from_slice(body.get(HEADER_LEN..SEALED_HEADER_LEN).unwrap_or(&[0; 8]));
    let values = parse_values(body.get(SEALED_HEADER_LEN..).unwrap_or_default())?;
    Ok(PosePacket {
        sequence,
        stream: Some(stream),
        count: usize::from(count),
        values,
    })
}

/// Magic, `version` and a count of `expected`: the sequence number and the count.
fn parse_header(bytes: &[u8], version: u8, expected: usize) -> Result<(u32, u8), PacketError> {
    let header: &[u8; HEADER_LEN] = bytes
        .get(..HEADER_LEN)
        .and_then(|h| h.try_into().ok())
        .ok_or(PacketError::Short(bytes.len()))?;
    let magic = [header[0], header[1], header[2], header[3]];
    if magic != MAGIC {
        return Err(PacketError::Magic(magic));
    }
    if header[4] != version {
        return Err(PacketError::Version(header[4]));
    }
    let count = header[5];
    if usize::from(count) != expected || expected > MAX_VALUES {
        return Err(PacketError::Count { count, expected });
    }
    Ok((
        u32::from_le_bytes([header[6], header[7], header[8], header[9]]),
        count,
    ))
}

/// The `f32` values of `raw` (a multiple of 4 bytes, at most [`MAX_VALUES`]), all finite.
fn parse_values(raw: &[u8]) -> Result<[f32; MAX_VALUES], PacketError> {
    let mut values = [0.0; MAX_VALUES];
    for (index, (value, raw)) in values.iter_mut().zip(raw.chunks_exact(4)).enumerate() {
        let v = f32::from_le_bytes([raw[0], raw[1], raw[2], raw[3]]);
        if !v.is_finite() {
            return Err(PacketError::NotFinite { index });
        }
        *value = v;
    }
    Ok(values)
}

/// Encodes one datagram (for senders written in Rust, and tests). At most
/// [`MAX_VALUES`] values; more are left out.
pub fn encode_packet(sequence: u32, values: &[f32]) -> Vec<u8> {
    let values = &values[..values.len().min(MAX_VALUES)];
    let mut out = Vec::with_capacity(HEADER_LEN + 4 * values.len());
    out.extend_from_slice(&MAGIC);
    out.push(VERSION);
    out.push(values.len() as u8);
    out.extend_from_slice(&sequence.to_le_bytes());
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// Encodes one authenticated datagram (format 2) of stream `stream` with `key`. At most
/// [`MAX_VALUES`] values; more are left out.
pub fn encode_sealed_packet(
    key: &Key,
    stream: [u8; STREAM_ID_LEN],
    sequence: u32,
    values: &[f32],
) -> Vec<u8> {
    let values = &values[..values.len().min(MAX_VALUES)];
    let mut out = Vec::with_capacity(MAX_SEALED_PACKET_LEN);
    out.extend_from_slice(&MAGIC);
    out.push(SEALED_VERSION);
    out.push(values.len() as u8);
    out.extend_from_slice(&sequence.to_le_bytes());
    out.extend_from_slice(&stream);
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
    let tag = pose_tag(key, &out);
    out.extend_from_slice(&tag.0);
    out
}

/// What the stream did so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PoseCounters {
    /// Datagrams accepted.
    pub accepted: u64,
    /// Refused: shorter than the header, wrong magic or version.
    pub not_a_pose: u64,
    /// Refused: a count or length that does not match the configuration.
    pub wrong_size: u64,
    /// Refused: a NaN or infinite value.
    pub not_finite: u64,
    /// Dropped: not newer than the last accepted (reordered or repeated), or, with a key,
    /// of a stream that was replaced or of another stream while this one is live.
    pub out_of_order: u64,
    /// Dropped: further ahead than [`SEQUENCE_WINDOW`] of a live stream (a forged jump).
    pub out_of_window: u64,
    /// Refused: with a key, not authenticated (no tag, a tag that fails, format 1).
    pub unauthenticated: u64,
    /// Dropped: from another address than the configured sender.
    pub foreign: u64,
    /// Chunks that followed a fresh pose.
    pub followed_chunks: u64,
    /// Chunks held where the robot was, because no fresh pose had come.
    pub held_chunks: u64,
}

/// The stream's logic, with time passed in: which datagrams to accept, and the frames
/// towards the latest pose.
#[derive(Debug, Clone)]
pub struct PoseFollower {
    map: Vec<PoseMap>,
    timeout: Duration,
    /// Largest change per frame of a mapped dim.
    max_step: f32,
    /// With a key, only authenticated datagrams (format 2) are accepted.
    key: Option<Key>,
    latest: Option<(PosePacket, Instant)>,
    /// Stream ids replaced by a newer stream, newest last.
    retired: VecDeque<[u8; STREAM_ID_LEN]>,
    counters: PoseCounters,
}

impl PoseFollower {
    /// A follower for a configuration already validated
    /// ([`crate::OperatorConfig::validate`]), of unauthenticated datagrams (format 1).
    pub fn new(config: &UdpPoseConfig) -> Self {
        Self::with_key(config, None)
    }

    /// As [`Self::new`]; with `Some(key)` only datagrams authenticated with `key` (format 2)
    /// are accepted.
    pub fn with_key(config: &UdpPoseConfig, key: Option<Key>) -> Self {
        Self {
            map: config.mapping(),
            timeout: Duration::from_millis(config.timeout_ms),
            max_step: config.max_speed / FRAME_RATE_HZ as f32,
            key: key.filter(|k| !k.is_public()),
            latest: None,
            retired: VecDeque::new(),
            counters: PoseCounters::default(),
        }
    }

    /// Whether datagrams must be authenticated.
    pub fn is_authenticated(&self) -> bool {
        self.key.is_some()
    }

    /// What the stream did so far.
    pub fn counters(&self) -> PoseCounters {
        self.counters
    }

    /// The values each datagram must carry.
    pub fn expected_values(&self) -> usize {
        self.map.len()
    }

    /// One datagram received at `now`. Accepted when it parses (with a key: and its tag
    /// verifies) and its sequence is in the window after the last accepted one (sequence
    /// numbers compared as wrapping serial numbers); when the last one has timed out (the
    /// sender restarted), any sequence of a stream not replaced before.
    pub fn receive(&mut self, bytes: &[u8], now: Instant) -> Result<(), PacketError> {
        let parsed = match &self.key {
            Some(key) => parse_sealed_packet(bytes, self.map.len(), key),
            None => parse_packet(bytes, self.map.len()),
        };
        let packet = match parsed {
            Ok(p) => p,
            Err(e) => {
                let c = &mut self.counters;
                match e {
                    PacketError::Short(_) | PacketError::Magic(_) | PacketError::Version(_) => {
                        c.not_a_pose += 1
                    }
                    PacketError::Count { .. } | PacketError::Length { .. } => c.wrong_size += 1,
                    PacketError::NotFinite { .. } => c.not_finite += 1,
                    PacketError::Unauthenticated => c.unauthenticated += 1,
                }
                return Err(e);
            }
        };
        if packet.stream.is_some_and(|s| self.retired.contains(&s)) {
            self.counters.out_of_order += 1;
            return Ok(());
        }
        if let Some((last, at)) = &self.latest {
            let live = now.saturating_duration_since(*at) <= self.timeout;
            let ahead = packet.sequence.wrapping_sub(last.sequence);
            let newer = ahead != 0 && ahead < 1 << 31;
            let same_stream = packet.stream == last.stream;
            if live && !same_stream {
                // Another stream while this one is live: not ours to follow yet.
                self.counters.out_of_order += 1;
                return Ok(());
            }
            if same_stream && !newer && (live || packet.stream.is_some()) {
                // Older or repeated; with a key, also after a pause (a replay).
                self.counters.out_of_order += 1;
                return Ok(());
            }
            if live && ahead > SEQUENCE_WINDOW {
                self.counters.out_of_window += 1;
                return Ok(());
            }
            if let (false, Some(old)) = (same_stream, last.stream) {
                if self.retired.len() >= RETIRED_STREAMS {
                    self.retired.pop_front();
                }
                self.retired.push_back(old);
            }
        }
        self.latest = Some((packet, now));
        self.counters.accepted += 1;
        Ok(())
    }

    /// Counts a datagram from an address other than the configured sender.
    pub fn foreign(&mut self) {
        self.counters.foreign += 1;
    }

    /// The latest pose as action targets (dim, value), if one came within the timeout.
    fn fresh_targets(&self, now: Instant) -> Option<Vec<(usize, f32)>> {
        let (packet, at) = self.latest.as_ref()?;
        if now.saturating_duration_since(*at) > self.timeout {
            return None;
        }
        Some(
            self.map
                .iter()
                .zip(packet.values())
                .map(|(m, &v)| (m.dim, v * m.scale + m.offset))
                .collect(),
        )
    }

    /// Writes `frames` (the chunk's `[n, H)`) from `start` (the request's last committed
    /// frame) towards the latest pose at `now`; says whether it followed one (`false`:
    /// no fresh pose, the frames hold `start`).
    pub fn write_frames(&mut self, start: &Action, now: Instant, frames: &mut [Action]) -> bool {
        let targets = self.fresh_targets(now);
        let mut previous = *start;
        for frame in frames.iter_mut() {
            *frame = previous;
            for &(dim, target) in targets.iter().flatten() {
                let x = previous.0[dim];
                frame.0[dim] = x + (target - x).clamp(-self.max_step, self.max_step);
            }
            previous = *frame;
        }
        match targets {
            Some(_) => self.counters.followed_chunks += 1,
            None => self.counters.held_chunks += 1,
        }
        targets.is_some()
    }
}

/// The follower shared by the receiving thread and the session.
type Shared = Arc<Mutex<PoseFollower>>;

fn lock(shared: &Shared) -> std::sync::MutexGuard<'_, PoseFollower> {
    // The follower's state is whole after every call: a panic elsewhere leaves it usable.
    shared.lock().unwrap_or_else(PoisonError::into_inner)
}

/// The leader's stream on a UDP socket, read on a thread of its own.
pub struct UdpPoseSource {
    follower: Shared,
    local: SocketAddr,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl UdpPoseSource {
    /// Binds `config.listen` and starts receiving; with `Some(key)` only datagrams
    /// authenticated with it (format 2) are followed. `config` must be validated. Without
    /// a key only a loopback address is bound (anyone who can reach the port could steer
    /// the robot otherwise).
    pub fn start(config: &UdpPoseConfig, key: Option<Key>) -> std::io::Result<Self> {
        let key = key.filter(|k| !k.is_public());
        let listen: SocketAddr = config
            .listen
            .parse()
            .map_err(|_| std::io::Error::new(std::io::ErrorKind::InvalidInput, "not an IP:port"))?;
        if key.is_none() && !listen.ip().is_loopback() {
            return Err(std::io::Error::new(
                std::io::ErrorKind::PermissionDenied,
                "without a key the pose stream listens on loopback only ([teleop.udp] key)",
            ));
        }
        let socket = UdpSocket::bind(listen)?;
        // The thread looks at the stop flag this often.
        socket.set_read_timeout(Some(Duration::from_millis(50)))?;
        let local = socket.local_addr()?;
        let follower = Arc::new(Mutex::new(PoseFollower::with_key(config, key)));
        let stop = Arc::new(AtomicBool::new(false));
        let sender: Option<std::net::IpAddr> = config.sender;
        let thread = {
            let (follower, stop) = (Arc::clone(&follower), Arc::clone(&stop));
            std::thread::Builder::new()
                .name("leader-pose".to_owned())
                .spawn(move || receive_loop(&socket, sender, &follower, &stop))?
        };
        Ok(Self {
            follower,
            local,
            stop,
            thread: Some(thread),
        })
    }

    /// The address it listens on (the port the system chose for port 0).
    pub fn local_addr(&self) -> SocketAddr {
        self.local
    }

    /// What the stream did so far.
    pub fn counters(&self) -> PoseCounters {
        lock(&self.follower).counters()
    }
}

fn receive_loop(
    socket: &UdpSocket,
    sender: Option<std::net::IpAddr>,
    follower: &Shared,
    stop: &AtomicBool,
) {
    // One byte more than the largest datagram: a longer one arrives truncated to this and
    // is refused for its length rather than cut to fit.
    let mut buffer = [0u8; MAX_SEALED_PACKET_LEN + 1];
    while !stop.load(Ordering::Relaxed) {
        match socket.recv_from(&mut buffer) {
            Ok((len, from)) => {
                let mut f = lock(follower);
                if sender.is_some_and(|s| s != from.ip()) {
                    f.foreign();
                } else {
                    // A refused datagram is counted inside; nothing else to do with it.
                    let _ = f.receive(&buffer[..len], Instant::now());
                }
            }
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock
                        | std::io::ErrorKind::TimedOut
                        | std::io::ErrorKind::Interrupted
                ) => {}
            // ICMP errors and the like on a UDP socket: the next datagram may be fine.
            Err(_) => std::thread::sleep(Duration::from_millis(5)),
        }
    }
}

impl Drop for UdpPoseSource {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

impl TeleopSource for UdpPoseSource {
    fn targets(
        &mut self,
        input: &DecisionInput<'_>,
        _velocity: &[f32; ACTION_DIMS],
        frames: &mut [Action],
    ) {
        let start = input.request.committed[REGION_FRAMES - 1];
        lock(&self.follower).write_frames(&start, Instant::now(), frames);
    }

    fn describe(&self) -> String {
        let auth = if lock(&self.follower).is_authenticated() {
            "authenticated"
        } else {
            "unauthenticated, loopback"
        };
        format!(
            "following the leader's poses from udp {} ({auth})",
            self.local
        )
    }

    fn report(&self) -> Option<String> {
        let c = self.counters();
        Some(format!(
            "leader pose stream: {} datagrams accepted, {} not a pose, {} wrong size, {} not \
             finite, {} out of order, {} out of the sequence window, {} unauthenticated, {} \
             from another sender; {} chunks followed, {} held (no fresh pose)",
            c.accepted,
            c.not_a_pose,
            c.wrong_size,
            c.not_finite,
            c.out_of_order,
            c.out_of_window,
            c.unauthenticated,
            c.foreign,
            c.followed_chunks,
            c.held_chunks
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(dims: &[usize]) -> UdpPoseConfig {
        UdpPoseConfig {
            map: dims
                .iter()
                .map(|&dim| PoseMap {
                    dim,
                    scale: 1.0,
                    offset: 0.0,
                })
                .collect(),
            max_speed: 0.6, // 2 cm per frame at 30 Hz
            ..UdpPoseConfig::default()
        }
    }

    /// The format pinned byte by byte: sequence 258, values 1.0 and -2.5.
    const GOLDEN: [u8; 18] = [
        b'S', b'R', b'L', b'P', 1, 2, 0x02, 0x01, 0, 0, 0x00, 0x00, 0x80, 0x3f, 0x00, 0x00, 0x20,
        0xc0,
    ];

    #[test]
    fn the_golden_datagram_decodes_and_encodes() {
        let p = parse_packet(&GOLDEN, 2).expect("golden");
        assert_eq!((p.sequence, p.values()), (258, &[1.0, -2.5][..]));
        assert_eq!(encode_packet(258, &[1.0, -2.5]), GOLDEN);
    }

    #[test]
    fn every_malformed_datagram_is_a_typed_error() {
        let mut bad_magic = GOLDEN;
        bad_magic[0] = b'X';
        let mut bad_version = GOLDEN;
        bad_version[4] = 2;
        let mut nan = GOLDEN;
        nan[14..18].copy_from_slice(&f32::NAN.to_le_bytes());
        let mut long = GOLDEN.to_vec();
        long.push(0);
        assert_eq!(parse_packet(&GOLDEN[..9], 2), Err(PacketError::Short(9)));
        assert!(matches!(
            parse_packet(&bad_magic, 2),
            Err(PacketError::Magic(_))
        ));
        assert_eq!(parse_packet(&bad_version, 2), Err(PacketError::Version(2)));
        assert!(matches!(
            parse_packet(&GOLDEN, 3),
            Err(PacketError::Count { count: 2, .. })
        ));
        assert!(matches!(
            parse_packet(&GOLDEN[..17], 2),
            Err(PacketError::Length { needed: 18, .. })
        ));
        assert!(matches!(
            parse_packet(&long, 2),
            Err(PacketError::Length { len: 19, .. })
        ));
        assert_eq!(
            parse_packet(&nan, 2),
            Err(PacketError::NotFinite { index: 1 })
        );
    }

    #[test]
    fn no_byte_string_panics_and_only_well_formed_ones_pass() {
        // Every prefix of a valid datagram, and the datagram with each byte flipped.
        let valid = encode_packet(7, &[0.25; 5]);
        for len in 0..=valid.len() {
            let r = parse_packet(&valid[..len], 5);
            assert_eq!(r.is_ok(), len == valid.len(), "prefix {len}");
        }
        for index in 0..valid.len() {
            for bit in 0..8 {
                let mut b = valid.clone();
                b[index] ^= 1 << bit;
                let _ = parse_packet(&b, 5);
            }
        }
    }

    #[test]
    fn frames_ramp_towards_the_pose_at_the_speed_limit_and_hold_without_one() {
        let mut f = PoseFollower::new(&config(&[0, 9]));
        let t0 = Instant::now();
        let start = protocol::Action([0.1; ACTION_DIMS]);
        let mut frames = [protocol::Action([0.0; ACTION_DIMS]); 6];
        // No pose yet: hold.
        assert!(!f.write_frames(&start, t0, &mut frames));
        assert!(frames.iter().all(|a| *a == start));
        // Dim 0 to 0.15 (2.5 steps of 2 cm away), dim 9 to 0.1 (where it is).
        f.receive(&encode_packet(1, &[0.15, 0.1]), t0)
            .expect("pose");
        assert!(f.write_frames(&start, t0, &mut frames));
        let dim0: Vec<f32> = frames.iter().map(|a| a.0[0]).collect();
        for (got, want) in dim0.iter().zip([0.12, 0.14, 0.15, 0.15, 0.15, 0.15]) {
            assert!((got - want).abs() < 1e-6, "{dim0:?}");
        }
        assert!(frames.iter().all(|a| a.0[9] == 0.1 && a.0[1] == 0.1));
        // The pose times out: hold again.
        let late = t0 + Duration::from_millis(101);
        assert!(!f.write_frames(&start, late, &mut frames));
        assert!(frames.iter().all(|a| *a == start));
        let c = f.counters();
        assert_eq!((c.accepted, c.followed_chunks, c.held_chunks), (1, 1, 2));
    }

    #[test]
    fn scale_and_offset_map_values_onto_dims() {
        let mut cfg = config(&[2]);
        cfg.map[0].scale = -2.0;
        cfg.map[0].offset = 0.5;
        cfg.max_speed = 100.0;
        let mut f = PoseFollower::new(&cfg);
        let t0 = Instant::now();
        f.receive(&encode_packet(1, &[0.1]), t0).expect("pose");
        let mut frames = [protocol::Action([0.0; ACTION_DIMS]); 1];
        f.write_frames(&protocol::Action([0.0; ACTION_DIMS]), t0, &mut frames);
        assert!((frames[0].0[2] - 0.3).abs() < 1e-6);
    }

    #[test]
    fn reordered_datagrams_are_dropped_until_the_stream_times_out() {
        let mut f = PoseFollower::new(&config(&[0]));
        let t0 = Instant::now();
        let pose_at = |f: &PoseFollower, now| f.fresh_targets(now).map(|t| t[0].1);
        f.receive(&encode_packet(u32::MAX, &[0.1]), t0)
            .expect("pose");
        // Wraps: 0 comes after u32::MAX.
        f.receive(&encode_packet(0, &[0.2]), t0).expect("pose");
        f.receive(&encode_packet(u32::MAX, &[0.3]), t0)
            .expect("late");
        f.receive(&encode_packet(0, &[0.4]), t0).expect("repeat");
        assert_eq!(pose_at(&f, t0), Some(0.2));
        // A restarted sender (sequence from 1 again) after the timeout is followed.
        let later = t0 + Duration::from_millis(150);
        f.receive(&encode_packet(1, &[0.5]), later)
            .expect("restart");
        assert_eq!(pose_at(&f, later), Some(0.5));
        assert!(f.receive(&[1, 2, 3], later).is_err());
        assert!(f.receive(&encode_packet(2, &[0.5, 0.5]), later).is_err());
        let c = f.counters();
        assert_eq!(
            (c.accepted, c.out_of_order, c.not_a_pose, c.wrong_size),
            (3, 2, 1, 1)
        );
    }

    /// A format-2 datagram pinned byte by byte, its tag computed by Python's `hmac`
    /// (`hmac.new(key, b"smoothrl-pose" + body, hashlib.sha256).digest()[:16]`): key 32 ×
    /// 0x5a, stream id 1..=8, sequence 258, values 1.0 and -2.5.
    const SEALED_GOLDEN: [u8; 42] = [
        0x53, 0x52, 0x4c, 0x50, 0x02, 0x02, 0x02, 0x01, 0x00, 0x00, 0x01, 0x02, 0x03, 0x04, 0x05,
        0x06, 0x07, 0x08, 0x00, 0x00, 0x80, 0x3f, 0x00, 0x00, 0x20, 0xc0, 0x33, 0x61, 0x4a, 0x28,
        0x53, 0xd6, 0xdb, 0xc6, 0x60, 0xbf, 0xf5, 0x06, 0x76, 0x4a, 0xfb, 0xb5,
    ];
    const KEY: Key = Key::from_bytes([0x5a; 32]);
    const STREAM: [u8; STREAM_ID_LEN] = [1, 2, 3, 4, 5, 6, 7, 8];

    #[test]
    fn the_golden_sealed_datagram_decodes_and_encodes() {
        let p = parse_sealed_packet(&SEALED_GOLDEN, 2, &KEY).expect("golden");
        assert_eq!(
            (p.sequence, p.stream, p.values()),
            (258, Some(STREAM), &[1.0, -2.5][..])
        );
        assert_eq!(
            encode_sealed_packet(&KEY, STREAM, 258, &[1.0, -2.5]),
            SEALED_GOLDEN
        );
        // Another key, any changed byte, format 1, a cut tag: all refused.
        assert_eq!(
            parse_sealed_packet(&SEALED_GOLDEN, 2, &Key::from_bytes([0x5b; 32])),
            Err(PacketError::Unauthenticated)
        );
        for i in 0..SEALED_GOLDEN.len() {
            let mut b = SEALED_GOLDEN;
            b[i] ^= 0x01;
            assert!(parse_sealed_packet(&b, 2, &KEY).is_err(), "byte {i}");
        }
        assert_eq!(
            parse_sealed_packet(&GOLDEN, 2, &KEY),
            Err(PacketError::Unauthenticated)
        );
        assert!(matches!(
            parse_sealed_packet(&SEALED_GOLDEN[..41], 2, &KEY),
            Err(PacketError::Length { needed: 42, .. })
        ));
    }

    /// The latest pose's first value.
    fn pose(f: &PoseFollower, now: Instant) -> Option<f32> {
        f.fresh_targets(now).map(|t| t[0].1)
    }

    #[test]
    fn a_forged_far_jump_does_not_disturb_a_live_sender_without_a_key() {
        let mut f = PoseFollower::new(&config(&[0]));
        let t0 = Instant::now();
        let at = |ms| t0 + Duration::from_millis(ms);
        f.receive(&encode_packet(10, &[0.1]), at(0)).expect("pose");
        // The forger jumps 2^31 - 1 ahead: as a serial number it is "newer".
        f.receive(&encode_packet(10 + (1 << 31) - 1, &[0.9]), at(5))
            .expect("a pose");
        assert_eq!(pose(&f, at(5)), Some(0.1));
        // The real sender goes on, unbothered.
        for (i, seq) in (11..20).enumerate() {
            let now = at(10 + 10 * i as u64);
            f.receive(&encode_packet(seq, &[0.2]), now).expect("pose");
            assert_eq!(pose(&f, now), Some(0.2), "seq {seq}");
        }
        let c = f.counters();
        assert_eq!((c.accepted, c.out_of_window, c.out_of_order), (10, 1, 0));
        // A jump inside the window (datagrams lost) is followed.
        f.receive(&encode_packet(19 + SEQUENCE_WINDOW, &[0.3]), at(100))
            .expect("pose");
        assert_eq!(pose(&f, at(100)), Some(0.3));
    }

    #[test]
    fn with_a_key_forgeries_are_unauthenticated_and_replays_out_of_order() {
        let cfg = config(&[0]);
        let mut f = PoseFollower::with_key(&cfg, Some(KEY));
        let t0 = Instant::now();
        let at = |ms| t0 + Duration::from_millis(ms);
        let real = |seq, x| encode_sealed_packet(&KEY, STREAM, seq, &[x]);
        f.receive(&real(10, 0.1), at(0)).expect("pose");
        // Forged: the jump with another key, the unauthenticated format, an altered value.
        let forger = Key::from_bytes([0x11; 32]);
        let jump = encode_sealed_packet(&forger, STREAM, 10 + (1 << 31) - 1, &[0.9]);
        let mut altered = real(11, 0.1);
        altered[SEALED_HEADER_LEN] ^= 0x40;
        for bad in [jump, encode_packet(11, &[0.9]), altered] {
            assert_eq!(f.receive(&bad, at(5)), Err(PacketError::Unauthenticated));
        }
        assert_eq!(pose(&f, at(5)), Some(0.1));
        f.receive(&real(11, 0.2), at(10)).expect("pose");
        assert_eq!(pose(&f, at(10)), Some(0.2));
        // Replayed: now, and after the stream has timed out.
        f.receive(&real(10, 0.1), at(20)).expect("a replay");
        f.receive(&real(11, 0.2), at(500)).expect("a replay");
        // A restarted sender (a new stream id, sequence from 0) after the timeout.
        let restarted = |seq, x| encode_sealed_packet(&KEY, [9; 8], seq, &[x]);
        f.receive(&restarted(0, 0.5), at(600)).expect("pose");
        assert_eq!(pose(&f, at(600)), Some(0.5));
        // The old stream is retired: its datagrams are replays, even after a timeout.
        f.receive(&real(12, 0.7), at(1000)).expect("a replay");
        assert_eq!(pose(&f, at(1000)), None, "timed out, nothing new followed");
        let c = f.counters();
        assert_eq!(
            (c.accepted, c.unauthenticated, c.out_of_order),
            (3, 3, 3),
            "{c:?}"
        );
    }

    #[test]
    fn with_a_key_another_stream_waits_until_the_live_one_times_out() {
        let mut f = PoseFollower::with_key(&config(&[0]), Some(KEY));
        let t0 = Instant::now();
        let at = |ms| t0 + Duration::from_millis(ms);
        f.receive(&encode_sealed_packet(&KEY, STREAM, 5, &[0.1]), at(0))
            .expect("pose");
        f.receive(&encode_sealed_packet(&KEY, [7; 8], 6, &[0.9]), at(50))
            .expect("another stream");
        assert_eq!(pose(&f, at(50)), Some(0.1));
        f.receive(&encode_sealed_packet(&KEY, [7; 8], 7, &[0.9]), at(150))
            .expect("pose");
        assert_eq!(pose(&f, at(150)), Some(0.9));
    }
}
