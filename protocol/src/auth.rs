//! Authentication of the link: a pre-shared key, a challenge–response in the handshake and a
//! MAC with a strictly increasing counter on every frame after it (`WIRE.md` §3, §5).
//!
//! HMAC-SHA-256 (RustCrypto's `hmac` and `sha2`, no_std, no alloc), tags truncated to
//! [`TAG_LEN`] bytes. Everything here works on fixed-size buffers; nothing allocates.
//!
//! Without a key file both sides use [`Key::PUBLIC`] (all zero): the wire is the same, but
//! anyone can compute the tags, so such a link is only for loopback (the host and controller
//! binaries refuse anything else).

use core::fmt;

use hmac::{Hmac, KeyInit, Mac};
use serde::{Deserialize, Serialize};
use sha2::Sha256;

use crate::messages::{Hello, Limits};

type HmacSha256 = Hmac<Sha256>;

/// Bytes of a pre-shared key.
pub const KEY_LEN: usize = 32;
/// Bytes of a handshake nonce.
pub const NONCE_LEN: usize = 16;
/// Bytes of a (truncated) HMAC-SHA-256 tag.
pub const TAG_LEN: usize = 16;
/// Bytes of a frame counter (`u64`, little-endian).
pub const COUNTER_LEN: usize = 8;
/// What an authenticated frame carries after its payload: counter, then tag.
pub const AUTH_OVERHEAD: usize = COUNTER_LEN + TAG_LEN;

/// Domain separation of the handshake tags.
const HELLO_LABEL: &[u8] = b"smoothrl-hello";
/// Domain separation of the frame tags.
const FRAME_LABEL: &[u8] = b"smoothrl-frame";
/// Domain separation of the leader's pose datagrams (`host-operator`'s pose stream).
const POSE_LABEL: &[u8] = b"smoothrl-pose";
/// Domain separation of a fleet's messages (`smoothrl fleet`).
const FLEET_LABEL: &[u8] = b"smoothrl-fleet";

/// The pre-shared key. Its `Debug` does not show it.
#[derive(Clone, PartialEq, Eq)]
pub struct Key([u8; KEY_LEN]);

impl Key {
    /// The all-zero key of an unauthenticated (loopback only) link.
    pub const PUBLIC: Self = Self([0; KEY_LEN]);

    /// A key from its bytes.
    pub const fn from_bytes(bytes: [u8; KEY_LEN]) -> Self {
        Self(bytes)
    }

    /// Whether this is [`Key::PUBLIC`]: the link is then not authenticated.
    pub fn is_public(&self) -> bool {
        self.0 == [0; KEY_LEN]
    }

    fn mac(&self) -> HmacSha256 {
        // HMAC takes keys of any length; 32 bytes never fails.
        match HmacSha256::new_from_slice(&self.0) {
            Ok(m) => m,
            Err(_) => unreachable_mac(),
        }
    }
}

#[cold]
fn unreachable_mac() -> HmacSha256 {
    // Not reachable: `new_from_slice` accepts every key length for HMAC.
    HmacSha256::new(&Default::default())
}

impl fmt::Debug for Key {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(if self.is_public() {
            "Key(public)"
        } else {
            "Key(..)"
        })
    }
}

/// A handshake nonce: fresh random bytes from each side, per connection.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Nonce(pub [u8; NONCE_LEN]);

/// A truncated HMAC-SHA-256 tag.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Tag(pub [u8; TAG_LEN]);

/// Which side computed a tag (each side's tags differ, so one cannot be reflected).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Role {
    /// The controller (robot side).
    Controller = 1,
    /// The host (learner side).
    Host = 2,
}

fn truncate(mac: HmacSha256) -> Tag {
    let full = mac.finalize().into_bytes();
    let mut tag = [0u8; TAG_LEN];
    for (t, b) in tag.iter_mut().zip(full.iter()) {
        *t = *b;
    }
    Tag(tag)
}

fn feed_limits<const D: usize>(mac: &mut HmacSha256, limits: &Limits<D>) {
    for action in [
        &limits.position_min,
        &limits.position_max,
        &limits.velocity_max,
        &limits.acceleration_max,
        &limits.jerk_max,
    ] {
        for x in &action.0 {
            mac.update(&x.to_le_bytes());
        }
    }
}

/// `HMAC(key, "smoothrl-hello" ‖ role ‖ nonce_c ‖ nonce_h ‖ version ‖ config ‖ limits)`:
/// the handshake proof of `role`, binding both nonces and everything the `Hello` announced.
pub fn hello_tag<const D: usize>(key: &Key, role: Role, hello: &Hello<D>, host: &Nonce) -> Tag {
    let mut mac = key.mac();
    mac.update(HELLO_LABEL);
    mac.update(&[role as u8]);
    mac.update(&hello.nonce.0);
    mac.update(&host.0);
    mac.update(&hello.version.to_le_bytes());
    let c = &hello.config;
    for v in [
        c.action_dims,
        c.frame_rate_hz,
        c.budget_frames,
        c.horizon_frames,
    ] {
        mac.update(&v.to_le_bytes());
    }
    feed_limits(&mut mac, &hello.limits);
    truncate(mac)
}

/// Whether `tag` is `role`'s [`hello_tag`] (compared in constant time).
pub fn verify_hello_tag<const D: usize>(
    key: &Key,
    role: Role,
    hello: &Hello<D>,
    host: &Nonce,
    tag: &Tag,
) -> bool {
    let want = hello_tag(key, role, hello, host);
    constant_time_eq(&want.0, &tag.0)
}

fn constant_time_eq(a: &[u8; TAG_LEN], b: &[u8; TAG_LEN]) -> bool {
    let diff = a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y));
    core::hint::black_box(diff) == 0
}

/// `HMAC(key, "smoothrl-pose" ‖ datagram)`, truncated: the tag a leader arm's pose
/// datagram carries after its bytes (`host-operator`'s pose stream, format version 2).
pub fn pose_tag(key: &Key, datagram: &[u8]) -> Tag {
    let mut mac = key.mac();
    mac.update(POSE_LABEL);
    mac.update(datagram);
    truncate(mac)
}

/// Whether `tag` is [`pose_tag`] of `datagram` (compared in constant time).
pub fn verify_pose_tag(key: &Key, datagram: &[u8], tag: &Tag) -> bool {
    constant_time_eq(&pose_tag(key, datagram).0, &tag.0)
}

/// `HMAC(key, "smoothrl-fleet" ‖ len(topic) ‖ topic ‖ body)`, truncated: the tag every
/// message of a fleet (`smoothrl fleet`) carries after its body. The topic (the message's
/// key expression) is bound in, so a message cannot be replayed under another one.
pub fn fleet_tag(key: &Key, topic: &[u8], body: &[u8]) -> Tag {
    let mut mac = key.mac();
    mac.update(FLEET_LABEL);
    mac.update(&(topic.len() as u64).to_le_bytes());
    mac.update(topic);
    mac.update(body);
    truncate(mac)
}

/// Whether `tag` is [`fleet_tag`] of `topic` and `body` (compared in constant time).
pub fn verify_fleet_tag(key: &Key, topic: &[u8], body: &[u8], tag: &Tag) -> bool {
    constant_time_eq(&fleet_tag(key, topic, body).0, &tag.0)
}

/// Why an authenticated frame was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum AuthError {
    /// Shorter than counter and tag.
    Truncated,
    /// The tag does not match (forged, altered, or another key or session).
    BadTag,
    /// The counter is not above the last accepted one: a replayed or reordered frame.
    Replayed {
        /// The frame's counter.
        counter: u64,
        /// The last counter accepted.
        last: u64,
    },
    /// The sender's counter would wrap: the session must end.
    CounterExhausted,
}

impl fmt::Display for AuthError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Truncated => f.write_str("authenticated frame shorter than counter and tag"),
            Self::BadTag => f.write_str("frame tag does not verify (forged or altered)"),
            Self::Replayed { counter, last } => write!(
                f,
                "frame counter {counter} is not above the last accepted {last} (replay)"
            ),
            Self::CounterExhausted => f.write_str("frame counter exhausted"),
        }
    }
}

impl core::error::Error for AuthError {}

/// The keyed MAC state of one direction of one session.
#[derive(Clone)]
struct DirectionMac(HmacSha256);

impl DirectionMac {
    fn new(key: &Key, sender: Role, controller: &Nonce, host: &Nonce) -> Self {
        let mut mac = key.mac();
        mac.update(FRAME_LABEL);
        mac.update(&[sender as u8]);
        mac.update(&controller.0);
        mac.update(&host.0);
        Self(mac)
    }

    fn tag(&self, counter: u64, payload: &[u8]) -> Tag {
        let mut mac = self.0.clone();
        mac.update(&counter.to_le_bytes());
        mac.update(payload);
        truncate(mac)
    }
}

/// The sending half: counts frames and tags them.
#[derive(Clone)]
pub struct Sealer {
    mac: DirectionMac,
    next: u64,
}

impl fmt::Debug for Sealer {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Sealer").field("next", &self.next).finish()
    }
}

impl Sealer {
    /// The sealer of `sender`'s frames in the session of these nonces.
    pub fn new(key: &Key, sender: Role, controller: &Nonce, host: &Nonce) -> Self {
        Self {
            mac: DirectionMac::new(key, sender, controller, host),
            next: 1,
        }
    }

    /// Counter and tag of the next frame, `payload` being its message bytes.
    pub fn seal(&mut self, payload: &[u8]) -> Result<[u8; AUTH_OVERHEAD], AuthError> {
        let counter = self.next;
        self.next = counter.checked_add(1).ok_or(AuthError::CounterExhausted)?;
        let tag = self.mac.tag(counter, payload);
        let mut out = [0u8; AUTH_OVERHEAD];
        let (c, t) = out.split_at_mut(COUNTER_LEN);
        c.copy_from_slice(&counter.to_le_bytes());
        t.copy_from_slice(&tag.0);
        Ok(out)
    }

    /// Frames sealed so far.
    pub fn sent(&self) -> u64 {
        self.next.saturating_sub(1)
    }
}

/// The receiving half: checks each frame's tag and that its counter increases.
#[derive(Clone)]
pub struct Opener {
    mac: DirectionMac,
    last: u64,
}

impl fmt::Debug for Opener {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Opener").field("last", &self.last).finish()
    }
}

impl Opener {
    /// The opener of `sender`'s frames in the session of these nonces.
    pub fn new(key: &Key, sender: Role, controller: &Nonce, host: &Nonce) -> Self {
        Self {
            mac: DirectionMac::new(key, sender, controller, host),
            last: 0,
        }
    }

    /// Checks an authenticated body (`payload ‖ counter ‖ tag`, the CRC already removed);
    /// returns the payload. The counter is only advanced by a frame whose tag verifies.
    pub fn open<'a>(&mut self, body: &'a [u8]) -> Result<&'a [u8], AuthError> {
        let payload_len = body
            .len()
            .checked_sub(AUTH_OVERHEAD)
            .ok_or(AuthError::Truncated)?;
        let (payload, trailer) = body.split_at(payload_len);
        let (counter, tag) = trailer.split_at(COUNTER_LEN);
        let mut c = [0u8; COUNTER_LEN];
        c.copy_from_slice(counter);
        let counter = u64::from_le_bytes(c);
        let mut t = [0u8; TAG_LEN];
        t.copy_from_slice(tag);
        if !constant_time_eq(&self.mac.tag(counter, payload).0, &t) {
            return Err(AuthError::BadTag);
        }
        if counter <= self.last {
            return Err(AuthError::Replayed {
                counter,
                last: self.last,
            });
        }
        self.last = counter;
        Ok(payload)
    }

    /// The last counter accepted (0: none yet).
    pub fn last(&self) -> u64 {
        self.last
    }
}

/// Both halves of one side of an authenticated session.
#[derive(Debug, Clone)]
pub struct SessionKeys {
    /// Tags this side's frames.
    pub sealer: Sealer,
    /// Checks the peer's frames.
    pub opener: Opener,
}

impl SessionKeys {
    /// `me`'s halves for the session of these nonces.
    pub fn new(key: &Key, me: Role, controller: &Nonce, host: &Nonce) -> Self {
        let peer = match me {
            Role::Controller => Role::Host,
            Role::Host => Role::Controller,
        };
        Self {
            sealer: Sealer::new(key, me, controller, host),
            opener: Opener::new(key, peer, controller, host),
        }
    }
}

#[cfg(test)]
mod tests {
    // In a test a failed unwrap is a failed test, with its location.
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn nonces() -> (Nonce, Nonce) {
        (Nonce([1; NONCE_LEN]), Nonce([2; NONCE_LEN]))
    }

    #[test]
    fn hmac_sha256_matches_rfc4231_case_2() {
        let mut mac = HmacSha256::new_from_slice(b"Jefe").unwrap();
        mac.update(b"what do ya want for nothing?");
        let full = mac.finalize().into_bytes();
        assert_eq!(full[..8], [0x5b, 0xdc, 0xc1, 0x46, 0xbf, 0x60, 0x75, 0x4e]);
    }

    #[test]
    fn frames_open_once_in_order_and_only_with_the_key() {
        let key = Key::from_bytes([7; KEY_LEN]);
        let (c, h) = nonces();
        let mut ctrl = SessionKeys::new(&key, Role::Controller, &c, &h);
        let mut host = SessionKeys::new(&key, Role::Host, &c, &h);
        let mut body = [0u8; 3 + AUTH_OVERHEAD];
        body[..3].copy_from_slice(b"abc");
        body[3..].copy_from_slice(&ctrl.sealer.seal(b"abc").unwrap());
        assert_eq!(host.opener.open(&body), Ok(&b"abc"[..]));
        // Replay.
        assert_eq!(
            host.opener.open(&body),
            Err(AuthError::Replayed {
                counter: 1,
                last: 1
            })
        );
        // Altered payload.
        let mut altered = body;
        altered[0] ^= 1;
        assert_eq!(host.opener.open(&altered), Err(AuthError::BadTag));
        // Reflected: the host's own direction does not open as the controller's.
        let mut reflected = body;
        reflected[3..].copy_from_slice(&host.sealer.seal(b"abc").unwrap());
        assert_eq!(host.opener.open(&reflected), Err(AuthError::BadTag));
        // Another key.
        let mut other = SessionKeys::new(&Key::PUBLIC, Role::Controller, &c, &h);
        let mut forged = body;
        forged[3..].copy_from_slice(&other.sealer.seal(b"abc").unwrap());
        forged[3..3 + COUNTER_LEN].copy_from_slice(&5u64.to_le_bytes());
        assert_eq!(host.opener.open(&forged), Err(AuthError::BadTag));
        assert_eq!(host.opener.open(&body[..5]), Err(AuthError::Truncated));
        // Reordered: frame 3 before frame 2.
        let two = ctrl.sealer.seal(b"x").unwrap();
        let three = ctrl.sealer.seal(b"x").unwrap();
        let frame = |t: [u8; AUTH_OVERHEAD]| {
            let mut f = [0u8; 1 + AUTH_OVERHEAD];
            f[0] = b'x';
            f[1..].copy_from_slice(&t);
            f
        };
        assert!(host.opener.open(&frame(three)).is_ok());
        assert_eq!(
            host.opener.open(&frame(two)),
            Err(AuthError::Replayed {
                counter: 2,
                last: 3
            })
        );
    }

    #[test]
    fn pose_tags_bind_key_bytes_and_their_domain() {
        let key = Key::from_bytes([7; KEY_LEN]);
        let tag = pose_tag(&key, b"SRLP");
        assert!(verify_pose_tag(&key, b"SRLP", &tag));
        assert!(!verify_pose_tag(&key, b"SRLQ", &tag));
        assert!(!verify_pose_tag(&Key::PUBLIC, b"SRLP", &tag));
        // Not a frame's or a handshake's tag over the same bytes.
        let mut mac = key.mac();
        mac.update(FRAME_LABEL);
        mac.update(b"SRLP");
        assert_ne!(truncate(mac), tag);
    }

    #[test]
    fn fleet_tags_bind_key_topic_body_and_their_domain() {
        let key = Key::from_bytes([7; KEY_LEN]);
        let tag = fleet_tag(&key, b"smoothrl/f/ack/a", b"body");
        assert!(verify_fleet_tag(&key, b"smoothrl/f/ack/a", b"body", &tag));
        assert!(!verify_fleet_tag(&key, b"smoothrl/f/ack/b", b"body", &tag));
        assert!(!verify_fleet_tag(&key, b"smoothrl/f/ack/a", b"bodY", &tag));
        assert!(!verify_fleet_tag(
            &Key::PUBLIC,
            b"smoothrl/f/ack/a",
            b"body",
            &tag
        ));
        // The topic's length is bound: moving a byte between topic and body changes it.
        assert!(!verify_fleet_tag(&key, b"smoothrl/f/ack/ab", b"ody", &tag));
        assert_ne!(pose_tag(&key, b"body"), tag);
    }

    #[test]
    fn key_debug_hides_the_key() {
        extern crate std;
        let shown = std::format!("{:?}", Key::from_bytes([0xAB; KEY_LEN]));
        assert!(!shown.contains("171") && !shown.contains("ab"), "{shown}");
    }
}
