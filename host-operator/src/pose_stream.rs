//! A leader arm (or a tracked hand, or any device that streams target poses) over UDP, as
//! the [`TeleopSource`] of absolute interventions.
//!
//! The device sends one datagram per pose, little-endian:
//!
//! | bytes | field |
//! |---|---|
//! | 0..4 | magic `SRLP` |
//! | 4 | version, 1 |
//! | 5 | `K`, the number of values (as many as the configuration maps) |
//! | 6..10 | sequence number, `u32`, one more per datagram (wrapping) |
//! | 10..10 + 4K | `K` values, `f32` |
//!
//! Every datagram is untrusted: [`parse_packet`] checks its length, magic, version, count
//! and that every value is finite, and a refused datagram is counted by kind and changes
//! nothing. A datagram from another address than the configured sender, or older than the
//! last accepted one (UDP reorders), is dropped and counted too.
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
use protocol::s1::{ACTION_DIMS, FRAME_RATE_HZ, REGION_FRAMES};
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// The first four bytes of every datagram.
pub const MAGIC: [u8; 4] = *b"SRLP";
/// The one format version.
pub const VERSION: u8 = 1;
/// Bytes before the values.
pub const HEADER_LEN: usize = 10;
/// At most one value per S1 action dim.
pub const MAX_VALUES: usize = ACTION_DIMS;
/// The largest datagram: the header and [`MAX_VALUES`] values.
pub const MAX_PACKET_LEN: usize = HEADER_LEN + 4 * MAX_VALUES;

/// One accepted datagram.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PosePacket {
    /// The sender's sequence number.
    pub sequence: u32,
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
}

/// Checks and decodes one datagram that must carry `expected` values.
pub fn parse_packet(bytes: &[u8], expected: usize) -> Result<PosePacket, PacketError> {
    let header: &[u8; HEADER_LEN] = bytes
        .get(..HEADER_LEN)
        .and_then(|h| h.try_into().ok())
        .ok_or(PacketError::Short(bytes.len()))?;
    let magic = [header[0], header[1], header[2], header[3]];
    if magic != MAGIC {
        return Err(PacketError::Magic(magic));
    }
    if header[4] != VERSION {
        return Err(PacketError::Version(header[4]));
    }
    let count = header[5];
    if usize::from(count) != expected || expected > MAX_VALUES {
        return Err(PacketError::Count { count, expected });
    }
    let needed = HEADER_LEN + 4 * usize::from(count);
    if bytes.len() != needed {
        return Err(PacketError::Length {
            len: bytes.len(),
            count,
            needed,
        });
    }
    let sequence = u32::from_le_bytes([header[6], header[7], header[8], header[9]]);
    let mut values = [0.0; MAX_VALUES];
    for (index, (value, raw)) in values
        .iter_mut()
        .zip(bytes[HEADER_LEN..].chunks_exact(4))
        .enumerate()
    {
        let v = f32::from_le_bytes([raw[0], raw[1], raw[2], raw[3]]);
        if !v.is_finite() {
            return Err(PacketError::NotFinite { index });
        }
        *value = v;
    }
    Ok(PosePacket {
        sequence,
        count: usize::from(count),
        values,
    })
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
    /// Dropped: not newer than the last accepted (reordered or repeated).
    pub out_of_order: u64,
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
    latest: Option<(PosePacket, Instant)>,
    counters: PoseCounters,
}

impl PoseFollower {
    /// A follower for a configuration already validated
    /// ([`crate::OperatorConfig::validate`]).
    pub fn new(config: &UdpPoseConfig) -> Self {
        Self {
            map: config.mapping(),
            timeout: Duration::from_millis(config.timeout_ms),
            max_step: config.max_speed / FRAME_RATE_HZ as f32,
            latest: None,
            counters: PoseCounters::default(),
        }
    }

    /// What the stream did so far.
    pub fn counters(&self) -> PoseCounters {
        self.counters
    }

    /// The values each datagram must carry.
    pub fn expected_values(&self) -> usize {
        self.map.len()
    }

    /// One datagram received at `now`. Accepted when it parses and is newer than the last
    /// accepted one (sequence numbers compared as wrapping serial numbers), or when the
    /// last one has timed out (the sender restarted).
    pub fn receive(&mut self, bytes: &[u8], now: Instant) -> Result<(), PacketError> {
        let packet = match parse_packet(bytes, self.map.len()) {
            Ok(p) => p,
            Err(e) => {
                match e {
                    PacketError::Short(_) | PacketError::Magic(_) | PacketError::Version(_) => {
                        self.counters.not_a_pose += 1
                    }
                    PacketError::Count { .. } | PacketError::Length { .. } => {
                        self.counters.wrong_size += 1
                    }
                    PacketError::NotFinite { .. } => self.counters.not_finite += 1,
                }
                return Err(e);
            }
        };
        if let Some((last, at)) = &self.latest {
            let newer = (packet.sequence.wrapping_sub(last.sequence) as i32) > 0;
            let timed_out = now.saturating_duration_since(*at) > self.timeout;
            if !newer && !timed_out {
                self.counters.out_of_order += 1;
                return Ok(());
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
    /// Binds `config.listen` and starts receiving. `config` must be validated.
    pub fn start(config: &UdpPoseConfig) -> std::io::Result<Self> {
        let socket = UdpSocket::bind(&config.listen)?;
        // The thread looks at the stop flag this often.
        socket.set_read_timeout(Some(Duration::from_millis(50)))?;
        let local = socket.local_addr()?;
        let follower = Arc::new(Mutex::new(PoseFollower::new(config)));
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
    let mut buffer = [0u8; MAX_PACKET_LEN + 1];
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
        format!("following the leader's poses from udp {}", self.local)
    }

    fn report(&self) -> Option<String> {
        let c = self.counters();
        Some(format!(
            "leader pose stream: {} datagrams accepted, {} not a pose, {} wrong size, {} not \
             finite, {} out of order, {} from another sender; {} chunks followed, {} held \
             (no fresh pose)",
            c.accepted,
            c.not_a_pose,
            c.wrong_size,
            c.not_finite,
            c.out_of_order,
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
}
