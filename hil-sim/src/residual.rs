//! Residual actors: bounded corrections added to the base chunk's execution region.
//!
//! DESIGN §4: the actor outputs a residual on `[0, 2n)` of the trainable dims, bounded to
//! ±[`RESIDUAL_BOUND`]; only `[n, 2n)` reaches the robot. The reference loop clamps what a
//! [`Residual`] returns, adds `[n, 2n)` to the chunk, and holds the last frame's residual
//! over the tail `[2n, H)` so that a late successor falls back onto a continuous tail.

use crate::layout::{BUDGET, HORIZON, TRAINABLE, TRAINABLE_DIMS};
use crate::reference_loop::DecisionContext;
use protocol::S1Chunk;

/// Largest |residual| per trainable dim per frame (S1).
pub const RESIDUAL_BOUND: f32 = 0.05;

/// A residual over chunk frames `[0, 2n)`, trainable dims only (order of [`TRAINABLE_DIMS`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ResidualChunk(pub [[f32; TRAINABLE]; 2 * BUDGET]);

impl ResidualChunk {
    /// No correction.
    pub const ZERO: Self = Self([[0.0; TRAINABLE]; 2 * BUDGET]);

    /// Every entry clamped to ±[`RESIDUAL_BOUND`] (NaN becomes zero).
    pub fn clamped(mut self) -> Self {
        for frame in self.0.iter_mut() {
            for x in frame.iter_mut() {
                *x = if x.is_nan() {
                    0.0
                } else {
                    x.clamp(-RESIDUAL_BOUND, RESIDUAL_BOUND)
                };
            }
        }
        self
    }
}

/// Something that proposes a residual for each decision (a trained actor, an oracle).
pub trait Residual {
    /// The residual for the decision in `ctx` (`ctx.reference` is the base chunk `ā`).
    fn residual(&mut self, ctx: &DecisionContext<'_>) -> ResidualChunk;
}

/// Adds the clamped residual to `chunk`'s execution region `[n, 2n)` and its last frame's
/// value to the tail `[2n, H)`.
pub fn apply_residual(chunk: &mut S1Chunk, residual: &ResidualChunk) {
    let r = residual.clamped();
    for i in BUDGET..HORIZON {
        let row = &r.0[i.min(2 * BUDGET - 1)];
        for (j, &d) in TRAINABLE_DIMS.iter().enumerate() {
            chunk.frames[i].0[d] += row[j];
        }
    }
}

/// The residual an ideal learner would find: the base policy's systematic error for this
/// decision ([`crate::base_policy::BasePolicy::oracle_correction`]), within the bound. It
/// shows the correction is reachable by a bounded residual over execution regions.
#[derive(Debug, Clone, Copy, Default)]
pub struct OracleResidual;

impl Residual for OracleResidual {
    fn residual(&mut self, ctx: &DecisionContext<'_>) -> ResidualChunk {
        let correction = ctx.policy.oracle_correction(ctx.request);
        let mut out = ResidualChunk::ZERO;
        for (i, row) in out.0.iter_mut().enumerate() {
            for (j, &d) in TRAINABLE_DIMS.iter().enumerate() {
                row[j] = correction[i].0[d];
            }
        }
        out.clamped()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::{Action, Chunk, Intervention};

    #[test]
    fn residual_is_clamped_and_only_touches_trainable_dims_after_n() {
        let mut chunk = Chunk {
            episode: 0,
            seq: 0,
            first_frame: 0,
            frames: [Action::ZERO; HORIZON],
            intervention: Intervention::None,
        };
        let mut r = ResidualChunk([[1.0; TRAINABLE]; 2 * BUDGET]);
        r.0[0][0] = f32::NAN;
        apply_residual(&mut chunk, &r);
        for (i, f) in chunk.frames.iter().enumerate() {
            for d in 0..31 {
                let expected = if i >= BUDGET && TRAINABLE_DIMS.contains(&d) {
                    RESIDUAL_BOUND
                } else {
                    0.0
                };
                assert_eq!(f.0[d], expected, "frame {i} dim {d}");
            }
        }
    }
}
