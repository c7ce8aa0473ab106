//! The residual actor as the host sees it: a decision in, a bounded correction out.
//!
//! The actor reads `z`, `s` and the base chunk `ā[0,2n)` and returns a residual on
//! `[0, 2n)` of the trainable dims, bounded to ±[`RESIDUAL_BOUND`]. Only `[n, 2n)` reaches
//! the robot: `[0, n)` was committed by the previous chunk. The tail `[2n, H)` carries the
//! last frame's residual, so a late successor falls back onto a continuous tail.

use crate::episode_log::EpisodeInfo;
use core::fmt;
use protocol::s1::{HORIZON, REGION_FRAMES, RESIDUAL_BOUND, TRAINABLE, TRAINABLE_DIMS};
use protocol::{S1Chunk, S1ChunkRequest};

/// Everything an actor (or an operator) may look at when a chunk comes in.
#[derive(Debug, Clone, Copy)]
pub struct DecisionInput<'a> {
    /// The request the chunk answers, its state as the host sees it.
    pub request: &'a S1ChunkRequest,
    /// The RL token of the inference (empty: the policy gives none).
    pub token: &'a [f32],
    /// The base policy's chunk `ā`, before any correction.
    pub reference: &'a S1Chunk,
}

/// A residual over chunk frames `[0, 2n)`, trainable dims only (order of
/// [`TRAINABLE_DIMS`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ResidualChunk(pub [[f32; TRAINABLE]; 2 * REGION_FRAMES]);

impl ResidualChunk {
    /// No correction.
    pub const ZERO: Self = Self([[0.0; TRAINABLE]; 2 * REGION_FRAMES]);

    /// Every entry clamped to ±[`RESIDUAL_BOUND`] (NaN becomes zero).
    pub fn clamped(mut self) -> Self {
        for x in self.0.iter_mut().flatten() {
            *x = if x.is_nan() {
                0.0
            } else {
                x.clamp(-RESIDUAL_BOUND, RESIDUAL_BOUND)
            };
        }
        self
    }

    /// Adds the clamped residual to `chunk`'s execution region `[n, 2n)` and its last
    /// frame's value to the tail `[2n, H)`.
    pub fn apply_to(&self, chunk: &mut S1Chunk) {
        let r = self.clamped();
        for i in REGION_FRAMES..HORIZON {
            let row = &r.0[i.min(2 * REGION_FRAMES - 1)];
            for (j, &d) in TRAINABLE_DIMS.iter().enumerate() {
                chunk.frames[i].0[d] += row[j];
            }
        }
    }
}

/// Why an actor gave no residual. The decision then goes out uncorrected (the robot
/// stays on the base policy) and the error is in the episode log.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ActorError(pub String);

impl fmt::Display for ActorError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "actor: {}", self.0)
    }
}

impl std::error::Error for ActorError {}

/// Something that proposes a residual for each decision (a trained actor, an oracle).
pub trait Actor {
    /// A new episode starts.
    fn begin(&mut self, _episode: &EpisodeInfo) {}

    /// The residual for `input` (`input.reference` is the base chunk `ā`); the pipeline
    /// clamps it to the bound.
    fn residual(&mut self, input: &DecisionInput<'_>) -> Result<ResidualChunk, ActorError>;
}

/// The actor of a base-policy-only episode: no correction.
#[derive(Debug, Clone, Copy, Default)]
pub struct ZeroActor;

impl Actor for ZeroActor {
    fn residual(&mut self, _input: &DecisionInput<'_>) -> Result<ResidualChunk, ActorError> {
        Ok(ResidualChunk::ZERO)
    }
}

/// A borrowed Actor is one too (a loop can hold the caller's for an episode).
impl<T: Actor + ?Sized> Actor for &mut T {
    fn begin(&mut self, episode: &EpisodeInfo) {
        (**self).begin(episode)
    }
    fn residual(&mut self, input: &DecisionInput<'_>) -> Result<ResidualChunk, ActorError> {
        (**self).residual(input)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::{Action, Chunk, Intervention};

    #[test]
    fn a_residual_is_clamped_and_only_touches_trainable_dims_from_n_on() {
        let mut chunk = Chunk {
            episode: 0,
            seq: 0,
            first_frame: 0,
            frames: [Action::ZERO; HORIZON],
            intervention: Intervention::None,
        };
        let mut r = ResidualChunk([[1.0; TRAINABLE]; 2 * REGION_FRAMES]);
        r.0[0][0] = f32::NAN;
        r.apply_to(&mut chunk);
        for (i, f) in chunk.frames.iter().enumerate() {
            for d in 0..protocol::s1::ACTION_DIMS {
                let expected = if i >= REGION_FRAMES && TRAINABLE_DIMS.contains(&d) {
                    RESIDUAL_BOUND
                } else {
                    0.0
                };
                assert_eq!(f.0[d], expected, "frame {i} dim {d}");
            }
        }
    }
}
