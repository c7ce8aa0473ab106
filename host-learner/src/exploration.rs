//! Exploration noise on the actor's residual in training episodes, one value per episode
//! frame and trainable dim.
//!
//! Independent noise per frame large enough to matter spoils most throws (a 5 mm position
//! step between frames at 30 Hz is 0.15 m/s of velocity noise), and a real arm would not
//! be driven that way. With a time constant `τ > 0` the noise is white noise through two
//! cascaded first-order low-pass filters, scaled to the stated standard deviation: smooth
//! in time (it rolls off as `f⁻⁴` in power above `1/(2πτ)`), and — because it is indexed
//! by the episode frame, not drawn per chunk — the committed frames of the next chunk carry
//! exactly the noise the previous chunk executed, so there is no step at the seam.
//! Evaluation episodes never explore.

use crate::learner::LearnerRng;
use protocol::s1::TRAINABLE;

/// Frames of an episode that get exploration noise; later frames get none. The frame
/// number comes from the controller, so it bounds what one request can make this
/// allocate and compute (a little over 5 MB, 36 minutes at 30 Hz).
pub const MAX_EXPLORED_FRAMES: usize = 1 << 16;

/// Smooth (or, with `τ = 0`, white) exploration noise over an episode's frames.
#[derive(Debug)]
pub struct Exploration {
    rng: LearnerRng,
    std: f32,
    /// `exp(−1/τ)` of each of the two cascaded filters (0: white per frame).
    pole: f32,
    /// The noise of every episode frame generated so far.
    frames: Vec<[f32; TRAINABLE]>,
    filters: [[f32; TRAINABLE]; 2],
}

impl Exploration {
    /// Noise of standard deviation `std` per entry; `correlation_frames` is the filters'
    /// time constant `τ` in frames (0: independent per frame). The filters start in their
    /// stationary state, so the first frame is as spread as the others.
    pub fn new(rng: LearnerRng, std: f32, correlation_frames: f32) -> Self {
        let pole = if correlation_frames > 0.0 {
            (-1.0 / correlation_frames).exp()
        } else {
            0.0
        };
        let mut noise = Self {
            rng,
            std,
            pole,
            frames: Vec::new(),
            filters: [[0.0; TRAINABLE]; 2],
        };
        if pole > 0.0 {
            // Five time constants: the start's weight in the state is below e⁻⁵.
            for _ in 0..(5.0 * correlation_frames).ceil() as usize {
                noise.advance();
            }
        }
        noise
    }

    /// The standard deviation per entry.
    pub fn std(&self) -> f32 {
        self.std
    }

    /// One more frame of unit-variance noise.
    fn advance(&mut self) -> [f32; TRAINABLE] {
        let mut white = [0.0f32; TRAINABLE];
        self.rng.fill_normal(&mut white);
        let a = self.pole;
        if a == 0.0 {
            return white;
        }
        let gain = (1.0 - a * a).sqrt();
        // The cascade's stationary variance is (1 + a²) / (1 − a²) for unit-variance input.
        let unit = ((1.0 - a * a) / (1.0 + a * a)).sqrt();
        let mut out = [0.0f32; TRAINABLE];
        for j in 0..TRAINABLE {
            self.filters[0][j] = a * self.filters[0][j] + gain * white[j];
            self.filters[1][j] = a * self.filters[1][j] + gain * self.filters[0][j];
            out[j] = unit * self.filters[1][j];
        }
        out
    }

    /// The noise of episode frame `frame`, `std` included (the same every time it is asked;
    /// zero from [`MAX_EXPLORED_FRAMES`] on).
    pub fn at(&mut self, frame: usize) -> [f32; TRAINABLE] {
        if frame >= MAX_EXPLORED_FRAMES {
            return [0.0; TRAINABLE];
        }
        while self.frames.len() <= frame {
            let next = self.advance();
            self.frames.push(next);
        }
        self.frames[frame].map(|x| x * self.std)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn series(tau: f32, frames: usize, seed: u64) -> Vec<[f32; TRAINABLE]> {
        let mut e = Exploration::new(LearnerRng::from_seed(seed), 0.5, tau);
        (0..frames).map(|f| e.at(f)).collect()
    }

    /// Sample standard deviation and lag-1 correlation over every dim.
    fn moments(x: &[[f32; TRAINABLE]]) -> (f64, f64) {
        let (mut sq, mut lag, mut n) = (0.0, 0.0, 0.0);
        for w in x.windows(2) {
            for (now, next) in w[0].iter().zip(&w[1]) {
                sq += f64::from(*now).powi(2);
                lag += f64::from(*now) * f64::from(*next);
                n += 1.0;
            }
        }
        ((sq / n).sqrt(), lag / sq)
    }

    #[test]
    fn the_noise_has_its_stated_spread_and_correlation() {
        // Lag-1 correlation of the two-pole cascade: 2a / (1 + a²).
        for tau in [0.0f32, 3.0, 6.0] {
            let x: Vec<_> = (0..8).flat_map(|s| series(tau, 2_000, s)).collect();
            let (std, rho) = moments(&x);
            assert!((std - 0.5).abs() < 0.02, "τ {tau}: std {std}");
            let a = if tau > 0.0 { (-1.0 / tau).exp() } else { 0.0 };
            let want = f64::from(2.0 * a / (1.0 + a * a));
            assert!((rho - want).abs() < 0.03, "τ {tau}: ρ {rho}, want {want}");
        }
    }

    #[test]
    fn a_frame_asked_again_gets_the_same_noise_so_chunks_join_without_a_step() {
        let mut e = Exploration::new(LearnerRng::from_seed(3), 1.0, 6.0);
        // One chunk's frames 12..24, then the next decision's 18..30: the overlap is equal.
        let first: Vec<_> = (12..24).map(|f| e.at(f)).collect();
        let second: Vec<_> = (18..30).map(|f| e.at(f)).collect();
        assert_eq!(first[6..], second[..6]);
        // Smooth: the step between frames is far below the spread.
        let step = first
            .windows(2)
            .flat_map(|w| (0..TRAINABLE).map(move |j| (w[1][j] - w[0][j]).abs()))
            .fold(0.0f32, f32::max);
        assert!(step < 0.8, "largest step between frames {step}");
    }

    #[test]
    fn a_frame_number_past_the_limit_gets_no_noise_and_allocates_nothing() {
        let mut e = Exploration::new(LearnerRng::from_seed(3), 1.0, 6.0);
        assert_eq!(e.at(u32::MAX as usize), [0.0; TRAINABLE]);
        assert!(e.frames.is_empty());
        assert_ne!(e.at(MAX_EXPLORED_FRAMES - 1), [0.0; TRAINABLE]);
        assert_eq!(e.frames.len(), MAX_EXPLORED_FRAMES);
    }
}
