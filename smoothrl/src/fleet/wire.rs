//! The fleet's messages: one table for both roles, postcard bodies, each sealed with an
//! HMAC-SHA-256 tag over its topic and body (`protocol::auth::fleet_tag`).
//!
//! | topic | from → to | body |
//! |---|---|---|
//! | `smoothrl/<fleet>/episode/<host>` | host → learner | [`EpisodeMessage`] |
//! | `smoothrl/<fleet>/ack/<host>` | learner → host | [`AckMessage`] |
//! | `smoothrl/<fleet>/snapshot` | learner → hosts (put, and a query's reply) | [`SnapshotMessage`] |
//! | `smoothrl/<fleet>/status` | learner → hosts | [`StatusMessage`] |
//!
//! A message is `body ‖ tag`. [`open`] checks the length bound first, then the tag, and
//! only then decodes: nothing from a peer without the key is ever parsed.

use host_learner::learner::{ActorVersion, Transition};
use protocol::auth::{Key, TAG_LEN, Tag, fleet_tag, verify_fleet_tag};
use protocol::messages::Outcome;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// The largest message either role accepts (an episode of the longest task is well under
/// 1 MiB; a snapshot of the default actor about 4 MiB).
pub const MAX_MESSAGE: usize = 64 << 20;
/// The longest fleet or host name.
pub const MAX_NAME: usize = 64;
/// The most transitions one episode message may carry.
pub const MAX_TRANSITIONS: usize = 100_000;

/// Why a message was refused.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum WireError {
    /// Longer than [`MAX_MESSAGE`].
    #[error("a message of {0} bytes (the limit is {MAX_MESSAGE})")]
    TooLong(usize),
    /// Shorter than a tag.
    #[error("a message of {0} bytes, shorter than its tag")]
    Truncated(usize),
    /// The tag does not match: another key, or an altered message.
    #[error("the message's tag does not match (another key, or altered on the way)")]
    Unauthenticated,
    /// Authenticated, but not a valid body.
    #[error("an authenticated message that does not decode: {0}")]
    Malformed(String),
}

/// A fleet or host name: 1 to [`MAX_NAME`] ASCII letters, digits, `-` or `_` (it is part
/// of a key expression and a file name).
pub fn check_name(what: &str, name: &str) -> Result<(), String> {
    if name.is_empty() || name.len() > MAX_NAME {
        return Err(format!(
            "{what} {name:?} must have 1 to {MAX_NAME} characters"
        ));
    }
    if !name
        .bytes()
        .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_')
    {
        return Err(format!(
            "{what} {name:?} may hold only ASCII letters, digits, '-' and '_'"
        ));
    }
    Ok(())
}

/// The topics of fleet `fleet`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Topics {
    fleet: String,
}

impl Topics {
    /// The topics of a fleet whose name [`check_name`] accepted.
    pub fn new(fleet: &str) -> Result<Self, String> {
        check_name("fleet", fleet)?;
        Ok(Self {
            fleet: fleet.to_owned(),
        })
    }

    /// Where `host` publishes its episodes.
    pub fn episode(&self, host: &str) -> String {
        format!("smoothrl/{}/episode/{host}", self.fleet)
    }

    /// Every host's episodes (the learner subscribes to it).
    pub fn episodes(&self) -> String {
        format!("smoothrl/{}/episode/*", self.fleet)
    }

    /// The host an episode topic names, if it is one of this fleet's.
    pub fn host_of<'a>(&self, topic: &'a str) -> Option<&'a str> {
        let prefix = format!("smoothrl/{}/episode/", self.fleet);
        topic
            .strip_prefix(prefix.as_str())
            .filter(|h| check_name("host", h).is_ok())
    }

    /// Where the learner acknowledges `host`'s episodes.
    pub fn ack(&self, host: &str) -> String {
        format!("smoothrl/{}/ack/{host}", self.fleet)
    }

    /// The actor snapshots.
    pub fn snapshot(&self) -> String {
        format!("smoothrl/{}/snapshot", self.fleet)
    }

    /// The learner's status.
    pub fn status(&self) -> String {
        format!("smoothrl/{}/status", self.fleet)
    }
}

/// `body ‖ tag` under `key` for `topic`.
pub fn seal(key: &Key, topic: &str, body: &[u8]) -> Vec<u8> {
    let tag = fleet_tag(key, topic.as_bytes(), body);
    let mut out = Vec::with_capacity(body.len() + TAG_LEN);
    out.extend_from_slice(body);
    out.extend_from_slice(&tag.0);
    out
}

/// The body of `message` if its tag is `key`'s for `topic`.
pub fn open<'a>(key: &Key, topic: &str, message: &'a [u8]) -> Result<&'a [u8], WireError> {
    if message.len() > MAX_MESSAGE {
        return Err(WireError::TooLong(message.len()));
    }
    let Some(split) = message.len().checked_sub(TAG_LEN) else {
        return Err(WireError::Truncated(message.len()));
    };
    let (body, tag) = message.split_at(split);
    let mut t = Tag::default();
    t.0.copy_from_slice(tag);
    if verify_fleet_tag(key, topic.as_bytes(), body, &t) {
        Ok(body)
    } else {
        Err(WireError::Unauthenticated)
    }
}

/// `value` as a postcard body.
pub fn encode<T: Serialize>(value: &T) -> Vec<u8> {
    // Serialising plain data into a growing vector cannot fail.
    postcard::to_allocvec(value).unwrap_or_default()
}

/// A postcard body as `T`; trailing bytes are refused.
pub fn decode<T: DeserializeOwned>(body: &[u8]) -> Result<T, WireError> {
    let (value, rest) =
        postcard::take_from_bytes::<T>(body).map_err(|e| WireError::Malformed(e.to_string()))?;
    if rest.is_empty() {
        Ok(value)
    } else {
        Err(WireError::Malformed(format!(
            "{} bytes after the body",
            rest.len()
        )))
    }
}

/// Lowercase hex of `bytes`.
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// SHA-256 of `bytes`.
pub fn sha256(bytes: &[u8]) -> [u8; 32] {
    Sha256::digest(bytes).into()
}

/// SHA-256 of the learner configuration's keys, the run seed left out (each host has its
/// own): a host and the learner must run the same method to share snapshots and episodes.
pub fn config_hash(config: &host_learner::learner::ValidConfig) -> [u8; 32] {
    let mut keys = config.to_config();
    keys.seed = 0;
    sha256(&serde_json::to_vec(&keys).unwrap_or_default())
}

/// One finished episode, as a host sends it (and keeps it in its outbox). Its content
/// hash is the SHA-256 of this body.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMessage {
    /// The host that ran it.
    pub host: String,
    /// The host's sequence number (from 1, one per finished episode).
    pub seq: u64,
    /// The actor snapshot it ran with.
    pub snapshot: ActorVersion,
    /// [`config_hash`] of the host's configuration.
    pub config: [u8; 32],
    /// Task name.
    pub task: String,
    /// Index of its initial-state configuration.
    pub configuration: u32,
    /// Its seed.
    pub seed: u64,
    /// How it ended.
    pub outcome: Outcome,
    /// Chunks intervened on.
    pub interventions: u32,
    /// Its transitions.
    pub transitions: Vec<Transition>,
}

/// What the learner made of one episode.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub enum Verdict {
    /// Stored durably now, as replay episode `index` (1-based, in ingest order).
    Stored {
        /// Its index in the learner's replay.
        index: u64,
    },
    /// Stored already, with the same content, as episode `index`.
    Duplicate {
        /// Its index in the learner's replay.
        index: u64,
    },
    /// Refused for good (another task or configuration, a bad transition, a different
    /// episode under an id already stored): the host sets it aside.
    Refused {
        /// Why.
        reason: String,
    },
}

/// The learner's acknowledgement of some of a host's episodes.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct AckMessage {
    /// The host acknowledged.
    pub host: String,
    /// Sequence numbers and what became of them.
    pub verdicts: Vec<(u64, Verdict)>,
    /// Replay episodes the learner has trained on so far.
    pub trained_through: u64,
    /// Episodes the learner's replay holds (all hosts'): seeding ends at the
    /// configuration's `seed_episodes`.
    pub stored: u64,
    /// The newest snapshot the learner has published.
    pub latest: ActorVersion,
}

/// The learner's periodic status: what it has trained, what it last published.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct StatusMessage {
    /// Replay episodes the learner has trained on so far.
    pub trained_through: u64,
    /// Episodes the learner's replay holds (all hosts').
    pub stored: u64,
    /// The newest snapshot the learner has published.
    pub latest: ActorVersion,
}

/// A versioned actor snapshot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SnapshotMessage {
    /// Its version.
    pub version: ActorVersion,
    /// [`config_hash`] of the learner's configuration.
    pub config: [u8; 32],
    /// SHA-256 of `weights`.
    pub sha256: [u8; 32],
    /// When the learner published it (Unix nanoseconds, the learner's clock): hosts on the
    /// same machine measure the snapshot latency from it.
    pub published_unix_ns: u64,
    /// The weights: a postcard [`host_learner::net_actor::ActorSnapshot`].
    pub weights: Vec<u8>,
}

/// Nanoseconds since the Unix epoch now.
pub fn unix_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sealed_message_opens_only_with_its_key_and_topic() {
        let key = Key::from_bytes([3; 32]);
        let topics = Topics::new("lab").expect("name");
        let topic = topics.ack("arm-1");
        let body = encode(&StatusMessage {
            trained_through: 7,
            stored: 9,
            latest: ActorVersion::default(),
        });
        let sealed = seal(&key, &topic, &body);
        assert_eq!(open(&key, &topic, &sealed), Ok(&body[..]));
        assert_eq!(
            open(&Key::from_bytes([4; 32]), &topic, &sealed),
            Err(WireError::Unauthenticated)
        );
        assert_eq!(
            open(&key, &topics.ack("arm-2"), &sealed),
            Err(WireError::Unauthenticated)
        );
        let mut altered = sealed.clone();
        altered[0] ^= 1;
        assert_eq!(
            open(&key, &topic, &altered),
            Err(WireError::Unauthenticated)
        );
        assert_eq!(
            open(&key, &topic, &sealed[..5]),
            Err(WireError::Truncated(5))
        );
        let status: StatusMessage = decode(&body).expect("decodes");
        assert_eq!(status.trained_through, 7);
        let mut longer = body.clone();
        longer.push(0);
        assert!(matches!(
            decode::<StatusMessage>(&longer),
            Err(WireError::Malformed(_))
        ));
    }

    #[test]
    fn names_are_checked_and_topics_name_their_host() {
        assert!(check_name("host", "arm_2-b").is_ok());
        for bad in ["", "a/b", "a*", "ä", &"x".repeat(65)] {
            assert!(check_name("host", bad).is_err(), "{bad:?}");
        }
        let t = Topics::new("lab").expect("name");
        assert_eq!(t.host_of(&t.episode("arm-1")), Some("arm-1"));
        assert_eq!(t.host_of("smoothrl/lab/episode/a/b"), None);
        assert_eq!(t.host_of("smoothrl/other/episode/a"), None);
    }
}
