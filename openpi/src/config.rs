//! What the client sends and how it reads the reply (TOML; every key has an S1 default).
//!
//! ```toml
//! url = "ws://127.0.0.1:8000"
//! deadline_ms = 200            # the latency budget: S1's 6 frames at 30 Hz
//! connect_timeout_ms = 2000
//! max_reply_bytes = 1048576    # a reply frame above this is refused
//! reconnect_min_ms = 100       # backoff after a lost connection, doubling up to max
//! reconnect_max_ms = 2000
//!
//! [request]
//! state_key = "observation/state"
//! state_dims = []              # state dims sent, in order; empty: all 64
//! prompt_key = "prompt"
//! prompt = "toss the ball into the bin"   # left out: no prompt is sent
//! s1_fields = true             # also send s1/episode, s1/seq, s1/frame, s1/seed, s1/committed
//! [[request.images]]           # zero-filled unless the caller supplies the frame
//! key = "observation/image"
//! shape = [224, 224, 3]        # uint8
//!
//! [reply]
//! actions_key = "actions"
//! token_key = "rl_token"       # an empty string: the server sends no token
//! action_dims = 31             # D of the reply's [H, D] actions
//! min_frames = 32              # fewer rows is a wrong shape; rows past 32 are dropped
//! map = []                     # per S1 dim, the reply column; -1 holds the committed value; empty: identity
//! scale = []                   # per S1 dim (empty: 1)
//! offset = []                  # per S1 dim (empty: 0)
//! ```
//!
//! An S1 action is `scale[d] * reply[map[d]] + offset[d]`.

use protocol::s1::{ACTION_DIMS, BUDGET, FRAME_RATE_HZ, HORIZON, STATE_DIMS};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// The default largest reply frame: 1 MiB, some 250 times an S1 chunk with its token.
pub const DEFAULT_MAX_REPLY_BYTES: usize = 1 << 20;

/// Longest `deadline_ms` accepted: a minute (S1's budget is 200 ms).
pub const MAX_DEADLINE_MS: u64 = 60_000;
/// Longest `connect_timeout_ms` and `reconnect_max_ms` accepted: ten minutes.
pub const MAX_TIMEOUT_MS: u64 = 600_000;
/// Largest `max_reply_bytes` accepted: 256 MiB.
pub const MAX_MAX_REPLY_BYTES: usize = 256 << 20;
/// Largest magnitude limit accepted for actions and tokens: its square is still far from
/// overflowing `f32`.
pub const MAX_MAGNITUDE_LIMIT: f32 = 1.0e6;

/// The client's configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ClientConfig {
    /// The server, `ws://HOST:PORT[/PATH]` (no TLS).
    pub url: String,
    /// Time from sending a request to its reply after which the reply is late and not used.
    pub deadline_ms: u64,
    /// Time to connect, upgrade and read the server's metadata.
    pub connect_timeout_ms: u64,
    /// Largest reply frame read; a larger one closes the connection as a bad reply.
    pub max_reply_bytes: usize,
    /// First wait before reconnecting after a lost connection.
    pub reconnect_min_ms: u64,
    /// Longest wait between reconnection attempts.
    pub reconnect_max_ms: u64,
    /// The request's keys and how the state fills them.
    pub request: RequestConfig,
    /// How the reply maps onto S1's action dims and token.
    pub reply: ReplyConfig,
}

/// An image the request carries: a `uint8` array of `shape`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageKey {
    /// The request key (e.g. `observation/image`).
    pub key: String,
    /// Its shape (e.g. `[224, 224, 3]`).
    pub shape: Vec<usize>,
}

/// The request's keys.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RequestConfig {
    /// Key of the state array (`float32 [len]`).
    pub state_key: String,
    /// The S1 state dims that fill it, in order; empty: all of them.
    pub state_dims: Vec<usize>,
    /// Key of the prompt.
    pub prompt_key: String,
    /// The prompt, if one is sent.
    pub prompt: Option<String>,
    /// Images, zero-filled where the caller supplies none.
    pub images: Vec<ImageKey>,
    /// Also send the S1 request's identity and committed actions (`s1/episode`, `s1/seq`,
    /// `s1/frame`, `s1/seed`: ints; `s1/committed`: `float32 [n, 31]`), for a server that
    /// joins its chunk onto the committed region.
    pub s1_fields: bool,
}

/// How the reply is read.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReplyConfig {
    /// Key of the actions array `[H, D]`.
    pub actions_key: String,
    /// Key of the RL token (a float array); empty: the server sends none.
    pub token_key: String,
    /// D, the reply's action width.
    pub action_dims: usize,
    /// Fewest rows accepted; rows `[min_frames, 32)` missing are held at the last row.
    pub min_frames: usize,
    /// Per S1 action dim, the reply column it takes, or -1 to hold the committed value.
    pub map: Vec<i64>,
    /// Per S1 action dim, a scale (empty: 1).
    pub scale: Vec<f32>,
    /// Per S1 action dim, an offset (empty: 0).
    pub offset: Vec<f32>,
    /// Frames `[0, n)` of the chunk are the request's committed actions (the executor
    /// runs those anyway), as real-time chunking's inpainting would make them.
    pub keep_committed: bool,
    /// Largest |S1 action value| accepted (after scale and offset); a larger one refuses
    /// the reply ([`crate::OpenpiError::OutOfRange`]).
    pub max_abs_action: f32,
    /// Largest |RL token value| accepted.
    pub max_abs_token: f32,
}

impl Default for ClientConfig {
    fn default() -> Self {
        Self {
            url: "ws://127.0.0.1:8000".to_owned(),
            deadline_ms: (BUDGET as u64 * 1000) / u64::from(FRAME_RATE_HZ),
            connect_timeout_ms: 2000,
            max_reply_bytes: DEFAULT_MAX_REPLY_BYTES,
            reconnect_min_ms: 100,
            reconnect_max_ms: 2000,
            request: RequestConfig::default(),
            reply: ReplyConfig::default(),
        }
    }
}

impl Default for RequestConfig {
    fn default() -> Self {
        Self {
            state_key: "observation/state".to_owned(),
            state_dims: Vec::new(),
            prompt_key: "prompt".to_owned(),
            prompt: None,
            images: Vec::new(),
            s1_fields: true,
        }
    }
}

impl Default for ReplyConfig {
    fn default() -> Self {
        Self {
            actions_key: "actions".to_owned(),
            token_key: "rl_token".to_owned(),
            action_dims: ACTION_DIMS,
            min_frames: HORIZON,
            map: Vec::new(),
            scale: Vec::new(),
            offset: Vec::new(),
            keep_committed: true,
            max_abs_action: 1.0e3,
            max_abs_token: 1.0e4,
        }
    }
}

/// A configuration that cannot work.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum ConfigError {
    /// The TOML does not parse or has unknown keys.
    #[error("client configuration: {0}")]
    Toml(String),
    /// A value is out of range.
    #[error("client configuration: {0}")]
    Invalid(String),
}

impl ClientConfig {
    /// Parses TOML (keys left out keep their defaults) and validates it.
    pub fn from_toml_str(text: &str) -> Result<Self, ConfigError> {
        let config: Self = toml::from_str(text).map_err(|e| ConfigError::Toml(e.to_string()))?;
        config.validate()?;
        Ok(config)
    }

    /// Checks every value.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |m: String| Err(ConfigError::Invalid(m));
        if !self.url.starts_with("ws://") {
            return bad(format!("url {:?}: only ws:// is spoken", self.url));
        }
        if !(1..=MAX_DEADLINE_MS).contains(&self.deadline_ms) {
            return bad(format!("deadline_ms must be in 1..={MAX_DEADLINE_MS}"));
        }
        for (name, ms) in [
            ("connect_timeout_ms", self.connect_timeout_ms),
            ("reconnect_min_ms", self.reconnect_min_ms.max(1)),
            ("reconnect_max_ms", self.reconnect_max_ms.max(1)),
        ] {
            if !(1..=MAX_TIMEOUT_MS).contains(&ms) {
                return bad(format!("{name} must be in 1..={MAX_TIMEOUT_MS}"));
            }
        }
        if !(1024..=MAX_MAX_REPLY_BYTES).contains(&self.max_reply_bytes) {
            return bad(format!(
                "max_reply_bytes {} must be in 1024..={MAX_MAX_REPLY_BYTES}",
                self.max_reply_bytes
            ));
        }
        if self.reconnect_min_ms > self.reconnect_max_ms {
            return bad("reconnect_min_ms exceeds reconnect_max_ms".to_owned());
        }
        if let Some(d) = self.request.state_dims.iter().find(|&&d| d >= STATE_DIMS) {
            return bad(format!("request.state_dims: {d} is not an S1 state dim"));
        }
        for image in &self.request.images {
            let bytes = image
                .shape
                .iter()
                .try_fold(1usize, |acc, &n| acc.checked_mul(n));
            if image.shape.is_empty() || bytes.is_none_or(|b| b > 64 << 20) {
                return bad(format!(
                    "request.images {}: shape {:?}",
                    image.key, image.shape
                ));
            }
        }
        let r = &self.reply;
        if r.action_dims == 0 {
            return bad("reply.action_dims must be positive".to_owned());
        }
        if r.min_frames == 0 || r.min_frames > HORIZON {
            return bad(format!("reply.min_frames must be in 1..={HORIZON}"));
        }
        for (name, len) in [
            ("map", r.map.len()),
            ("scale", r.scale.len()),
            ("offset", r.offset.len()),
        ] {
            if len != 0 && len != ACTION_DIMS {
                return bad(format!(
                    "reply.{name} has {len} entries; it needs {ACTION_DIMS} (or none)"
                ));
            }
        }
        if r.map.is_empty() && r.action_dims < ACTION_DIMS {
            return bad(format!(
                "reply.action_dims {} < {ACTION_DIMS} needs a reply.map",
                r.action_dims
            ));
        }
        if let Some(m) = r
            .map
            .iter()
            .find(|&&m| m < -1 || usize::try_from(m).is_ok_and(|m| m >= r.action_dims))
        {
            return bad(format!("reply.map entry {m} is not a reply column or -1"));
        }
        if r.scale.iter().chain(&r.offset).any(|x| !x.is_finite()) {
            return bad("reply.scale and reply.offset must be finite".to_owned());
        }
        for (name, limit) in [
            ("max_abs_action", r.max_abs_action),
            ("max_abs_token", r.max_abs_token),
        ] {
            if !(limit > 0.0 && limit <= MAX_MAGNITUDE_LIMIT) {
                return bad(format!(
                    "reply.{name} {limit} must be in (0, {MAX_MAGNITUDE_LIMIT:e}]"
                ));
            }
        }
        Ok(())
    }

    /// The reply column of S1 dim `d`, `None` for a held dim.
    pub fn column(&self, d: usize) -> Option<usize> {
        match self.reply.map.get(d) {
            Some(&m) => usize::try_from(m).ok(),
            None => Some(d),
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn the_default_is_s1_and_valid() {
        let c = ClientConfig::default();
        assert_eq!(c.validate(), Ok(()));
        assert_eq!(c.deadline_ms, 200);
        assert_eq!(ClientConfig::from_toml_str(""), Ok(c));
    }

    #[test]
    fn toml_sets_keys_and_bad_values_are_refused() {
        let c = ClientConfig::from_toml_str(
            "deadline_ms = 150\n[request]\nprompt = \"toss\"\nstate_dims = [0, 1]\n\
             [[request.images]]\nkey = \"observation/image\"\nshape = [8, 8, 3]\n\
             [reply]\ntoken_key = \"\"\n",
        )
        .unwrap();
        assert_eq!(c.deadline_ms, 150);
        assert_eq!(c.request.prompt.as_deref(), Some("toss"));
        assert_eq!(c.request.images[0].shape, vec![8, 8, 3]);
        assert!(c.reply.token_key.is_empty());
        for bad in [
            "urll = \"x\"",
            "url = \"wss://x\"",
            "deadline_ms = 0",
            "[request]\nstate_dims = [64]",
            "[reply]\nmap = [0]",
            "[reply]\naction_dims = 7",
            "[reply]\nmin_frames = 33",
            "max_reply_bytes = 10",
            "deadline_ms = 18446744073709551615",
            "connect_timeout_ms = 600001",
            "[reply]\nmax_abs_action = 1e39",
            "[reply]\nmax_abs_token = 0.0",
            "[reply]\nmax_abs_token = nan",
        ] {
            assert!(ClientConfig::from_toml_str(bad).is_err(), "{bad}");
        }
        let mut map = vec![-1i64; ACTION_DIMS];
        map[0] = 6;
        let text = format!("[reply]\naction_dims = 7\nmap = {map:?}");
        let c = ClientConfig::from_toml_str(&text).unwrap();
        assert_eq!((c.column(0), c.column(1)), (Some(6), None));
        map[0] = 7;
        let text = format!("[reply]\naction_dims = 7\nmap = {map:?}");
        assert!(ClientConfig::from_toml_str(&text).is_err());
    }
}
