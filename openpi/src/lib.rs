//! openpi's websocket policy protocol, both sides.
//!
//! An openpi policy server (`openpi`'s `WebsocketPolicyServer`, default port 8000) speaks
//! websocket without compression: it first sends its metadata as one binary msgpack frame,
//! then answers each binary msgpack request (an observation map) with one binary msgpack
//! reply: `actions` (`[H, D]`), and timing (`server_timing`: `infer_ms`, `prev_total_ms`;
//! some policies add `policy_timing`). numpy values travel as maps with binary keys
//! ([`msgpack`]). On an error in the policy the server sends the traceback as a text
//! frame and closes with code 1011. `GET /healthz` answers 200.
//!
//! * [`OpenpiPolicy`]: the client, a [`host_core::BasePolicy`]. What it sends and how the
//!   reply maps onto S1's 31 action dims and the RL token is a [`ClientConfig`] (TOML).
//! * [`server`]: the serving side, for a policy written in Rust (the simulated base
//!   policy's `hil-policy-server`).
//! * [`probe`]: connect, send a few requests, summarise the answers.
//!
//! Everything read from a socket is untrusted: every operation has a deadline as a whole
//! ([`stream`]), reply frames are capped ([`ClientConfig::max_reply_bytes`]) and so is
//! their number of websocket fragments, numpy sizes are checked with checked arithmetic,
//! values are finite and within configured magnitudes, replies are matched to requests,
//! and every unusable reply is a typed [`OpenpiError`] and a counter, never a panic. The
//! probe checks replies with the client's own code ([`client::check_reply`]).

pub mod client;
pub mod config;
pub mod connection;
pub mod error;
pub mod msgpack;
pub mod probe;
pub mod server;
pub mod stream;

pub use client::{Counters, OpenpiPolicy, ServerTiming};
pub use config::{ClientConfig, ConfigError};
pub use error::{OpenStage, OpenpiError};
pub use msgpack::{Dtype, NdArray, NpScalar, WireError};
pub use rmpv;
