//! A fleet: many robot hosts feeding one learner over Zenoh (`smoothrl fleet robot`,
//! `smoothrl fleet learner`; `docs/fleet.md`).
//!
//! * [`wire`]: the messages of both roles, their topics, and their HMAC seal.
//! * [`outbox`]: a host's durable outbox (nothing it finished is lost while its disk
//!   survives).
//! * [`ingest`]: the learner's side of delivery (each episode stored at most once, with
//!   its origin, before it is acknowledged).
//! * [`bus`]: the Zenoh session (TCP, scouting off, loopback only without a key).
//! * [`robot`] and [`learner`]: the two roles.
//!
//! Delivery is at-least-once on the wire (a host sends until acknowledged) and
//! exactly-once in the replay (the learner keeps each host's sequence numbers, in the
//! episode's own transaction).

pub mod bus;
pub mod ingest;
pub mod learner;
pub mod outbox;
pub mod robot;
pub mod wire;
