//! Deterministic randomness: every draw of a simulated episode comes from here.
//!
//! ChaCha8 ([`rand_chacha`]) is seeded from a `u64` and split into independent *streams*, one
//! per consumer (task reset, policy noise, latency, operator, ...). Separate streams keep a
//! consumer's draws unchanged when another consumer draws more or less: switching the
//! operator on does not shift the base policy's noise. Floats are built from raw `u64`s
//! here rather than through a distribution crate, so the values depend only on ChaCha8.

use rand_chacha::ChaCha8Rng;
use rand_core::{RngCore, SeedableRng};

/// Which consumer a generator belongs to (its ChaCha stream number).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stream {
    /// Scene reset: in-hand pose variation and other per-episode physical randomness.
    Task = 1,
    /// The base policy's perception and action noise.
    Policy = 2,
    /// The base policy's inference latency.
    Latency = 3,
    /// The simulated operator.
    Operator = 4,
    /// The RL token's noise.
    Token = 5,
    /// Anything a caller derives on its own (benchmarks, tests).
    User = 6,
    /// The base policy's per-call sampling faults beyond the spread: roughness and seam
    /// mismatch (`base_policy::vla_faults`).
    Sampling = 7,
    /// A task's own draw of its outcome (the contextual task's chance of success).
    Outcome = 8,
}

/// A seeded generator for one [`Stream`].
#[derive(Debug, Clone)]
pub struct SimRng {
    inner: ChaCha8Rng,
}

impl SimRng {
    /// The generator of `stream` for episode seed `seed`.
    pub fn new(seed: u64, stream: Stream) -> Self {
        let mut inner = ChaCha8Rng::seed_from_u64(seed);
        inner.set_stream(stream as u64);
        Self { inner }
    }

    /// A generator from a fixed seed, for values that belong to the simulator itself rather
    /// than to an episode (the base policy's token projection, say).
    pub fn fixed(tag: u64) -> Self {
        Self::new(tag ^ 0x5EED_5EED_5EED_5EED, Stream::User)
    }

    /// The next raw 64 bits.
    pub fn next_u64(&mut self) -> u64 {
        self.inner.next_u64()
    }

    /// Uniform in `[0, 1)` with 53 random bits.
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in `[lo, hi)`.
    pub fn uniform_in(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// `true` with probability `p`.
    pub fn chance(&mut self, p: f64) -> bool {
        self.uniform() < p
    }

    /// Standard normal (Box–Muller; one fresh pair per call, so no hidden cached state).
    pub fn normal(&mut self) -> f64 {
        // 1 - u lies in (0, 1], so the logarithm is finite.
        let u1 = 1.0 - self.uniform();
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (core::f64::consts::TAU * u2).cos()
    }

    /// Normal with standard deviation `sigma` around zero.
    pub fn gauss(&mut self, sigma: f64) -> f64 {
        sigma * self.normal()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_stream_same_values() {
        let mut a = SimRng::new(7, Stream::Policy);
        let mut b = SimRng::new(7, Stream::Policy);
        for _ in 0..100 {
            assert_eq!(a.next_u64(), b.next_u64());
        }
    }

    #[test]
    fn streams_are_independent() {
        let mut a = SimRng::new(7, Stream::Policy);
        let mut b = SimRng::new(7, Stream::Latency);
        assert_ne!(a.next_u64(), b.next_u64());
    }

    #[test]
    fn uniform_and_normal_are_sane() {
        let mut r = SimRng::new(1, Stream::User);
        let n = 20_000;
        let (mut sum, mut sq) = (0.0, 0.0);
        for _ in 0..n {
            let u = r.uniform();
            assert!((0.0..1.0).contains(&u));
            let x = r.normal();
            sum += x;
            sq += x * x;
        }
        let mean = sum / n as f64;
        let var = sq / n as f64 - mean * mean;
        assert!(mean.abs() < 0.03, "mean {mean}");
        assert!((var - 1.0).abs() < 0.05, "var {var}");
    }
}
