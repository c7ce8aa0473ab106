//! The learner's seeded random stream: subset draws, target noise and batch indices.
//!
//! One ChaCha8 stream, whose position is part of a checkpoint, so a resumed run draws
//! exactly what an uninterrupted one would have. libtorch's global generator is used only
//! for weight initialisation.

use rand::{Rng, RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// A seeded, checkpointable random stream.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LearnerRng(ChaCha8Rng);

/// The position of a [`LearnerRng`], as stored in a checkpoint.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RngState {
    /// The 32-byte ChaCha key, hex encoded.
    pub seed: String,
    /// ChaCha stream id.
    pub stream: u64,
    /// Word position in the stream (a u128, written in decimal: JSON numbers lose it).
    pub word_pos: String,
}

impl LearnerRng {
    /// A stream determined by `seed`.
    pub fn from_seed(seed: u64) -> Self {
        Self(ChaCha8Rng::seed_from_u64(seed))
    }

    /// Where the stream is now.
    pub fn state(&self) -> RngState {
        RngState {
            seed: self
                .0
                .get_seed()
                .iter()
                .map(|b| format!("{b:02x}"))
                .collect(),
            stream: self.0.get_stream(),
            word_pos: self.0.get_word_pos().to_string(),
        }
    }

    /// The stream at a stored position, or `None` if the state is malformed.
    pub fn from_state(state: &RngState) -> Option<Self> {
        let text = state.seed.as_bytes();
        if text.len() != 64 {
            return None;
        }
        let mut seed = [0u8; 32];
        for (byte, pair) in seed.iter_mut().zip(text.chunks_exact(2)) {
            let pair = std::str::from_utf8(pair).ok()?;
            *byte = u8::from_str_radix(pair, 16).ok()?;
        }
        let mut rng = ChaCha8Rng::from_seed(seed);
        rng.set_stream(state.stream);
        rng.set_word_pos(state.word_pos.parse().ok()?);
        Some(Self(rng))
    }

    /// A uniform index in `0..len` (`len > 0`).
    pub fn index(&mut self, len: usize) -> usize {
        self.0.gen_range(0..len)
    }

    /// `m` distinct indices out of `0..n`, ascending (REDQ's subset `M`).
    pub fn subset(&mut self, n: usize, m: usize) -> Vec<usize> {
        let mut picked = rand::seq::index::sample(&mut self.0, n, m.min(n)).into_vec();
        picked.sort_unstable();
        picked
    }

    /// Fills `out` with standard normal samples (Box–Muller, two per pair of uniforms).
    pub fn fill_normal(&mut self, out: &mut [f32]) {
        for pair in out.chunks_mut(2) {
            // 1 - u keeps the logarithm's argument in (0, 1].
            let u1 = 1.0 - self.0.r#gen::<f64>();
            let u2 = self.0.r#gen::<f64>();
            let radius = (-2.0 * u1.ln()).sqrt();
            let angle = std::f64::consts::TAU * u2;
            pair[0] = (radius * angle.cos()) as f32;
            if let Some(second) = pair.get_mut(1) {
                *second = (radius * angle.sin()) as f32;
            }
        }
    }

    /// A raw 64-bit draw.
    pub fn next_u64(&mut self) -> u64 {
        self.0.next_u64()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn state_round_trips_mid_stream() {
        let mut a = LearnerRng::from_seed(3);
        for _ in 0..17 {
            a.next_u64();
        }
        let mut b = LearnerRng::from_state(&a.state()).expect("valid state");
        assert_eq!(a.next_u64(), b.next_u64());
        assert_eq!(a.subset(10, 2), b.subset(10, 2));
    }

    #[test]
    fn subsets_are_distinct_in_range_and_vary() {
        let mut rng = LearnerRng::from_seed(1);
        let mut seen = std::collections::BTreeSet::new();
        for _ in 0..200 {
            let s = rng.subset(10, 2);
            assert_eq!(s.len(), 2);
            assert!(s[0] < s[1] && s[1] < 10, "{s:?}");
            seen.insert(s);
        }
        assert!(seen.len() > 20, "only {} distinct subsets", seen.len());
    }

    #[test]
    fn normals_have_unit_variance() {
        let mut rng = LearnerRng::from_seed(5);
        let mut x = vec![0f32; 20_001];
        rng.fill_normal(&mut x);
        let mean = x.iter().map(|&v| f64::from(v)).sum::<f64>() / x.len() as f64;
        let var = x
            .iter()
            .map(|&v| (f64::from(v) - mean).powi(2))
            .sum::<f64>()
            / x.len() as f64;
        assert!(
            mean.abs() < 0.03 && (var - 1.0).abs() < 0.05,
            "{mean} {var}"
        );
    }

    #[test]
    fn malformed_state_is_refused() {
        let mut state = LearnerRng::from_seed(0).state();
        state.seed.truncate(10);
        assert!(LearnerRng::from_state(&state).is_none());
    }
}
