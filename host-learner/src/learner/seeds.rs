//! The salts that split one run seed into the learner's independent random streams. Each
//! is XORed into the seed it salts, so one stream changes when its own salt or that seed
//! does, and no other.

/// The learner's own stream: target noise, REDQ subsets and batch sampling (checkpointed).
pub const LEARNER_STREAM: u64 = 0x5EED_0F5A_1007;
/// The actor's initial weights.
pub const ACTOR_INIT: u64 = 0xAC70_0000_0000_0001;
/// The critics' initial weights.
pub const CRITIC_INIT: u64 = 0xC417_0000_0000_0002;
/// A training episode's exploration noise, salting that episode's own seed.
pub const EXPLORATION_NOISE: u64 = 0xE8B1_0E00;
