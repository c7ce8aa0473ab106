//! Two residuals as [`Actor`]s that bound what a learner can reach within ±0.05:
//!
//! * [`OracleActor`], the **correction oracle** (privileged): it knows the scene as the
//!   base policy perceives it and turns every chunk into the ideal motion for it, joined to
//!   the committed frames. It removes the systematic error and the chunk's sampling faults;
//!   perception noise, latency and the robot's limits stay. Its success is the ceiling of
//!   correction.
//! * [`SmoothingOracle`], the **smoothing oracle** (not privileged): it sees what a real
//!   actor sees, the reference chunk `ā` over `[0, 2n)` and nothing of the scene, and fits
//!   the execution region with a jerk-penalised least-squares smoother that starts from the
//!   committed frames. It removes roughness and seam mismatch and keeps the slow part of the
//!   chunk, systematic error and spread included. Its smoothness is a ceiling of smoothing
//!   that a residual actor can reach from its own inputs.

use crate::base_policy::SimBasePolicy;
use crate::layout::{BUDGET, Effector, TRAINABLE_DIMS};
use crate::rng::{SimRng, Stream};
use crate::tasks::{Plant, Task, TaskConfig, TaskKind};
use host_core::{Actor, ActorError, DecisionInput, EpisodeInfo, ResidualChunk};
use nalgebra::{SMatrix, SVector};

/// The correction oracle: it runs its own copy of the episode's simulated base policy
/// (same seed, so the same perceived scene) and returns the ideal chunk minus the
/// reference `ā` on the trainable dims, clamped to the bound.
#[derive(Debug, Clone)]
pub struct OracleActor {
    kind: TaskKind,
    policy: Option<SimBasePolicy>,
}

impl OracleActor {
    /// The oracle for `kind`'s episodes.
    pub fn new(kind: TaskKind) -> Self {
        Self { kind, policy: None }
    }
}

impl Actor for OracleActor {
    fn begin(&mut self, episode: &EpisodeInfo) {
        // The oracle is privileged: it sees the episode's scene as the loop builds it.
        let config =
            TaskConfig::new(self.kind, episode.configuration as usize).with_reset(episode.reset);
        let task = Task::new(config, &mut SimRng::new(episode.seed, Stream::Task));
        let mut policy = SimBasePolicy::new(self.kind, episode.seed);
        policy.see(&task.observe());
        self.policy = Some(policy);
    }

    fn residual(&mut self, input: &DecisionInput<'_>) -> Result<ResidualChunk, ActorError> {
        let policy = self
            .policy
            .as_mut()
            .ok_or_else(|| ActorError("the oracle was not told the episode".to_owned()))?;
        // The copy perceives the scene from the same draws as the loop's policy.
        let ideal = policy.ideal_chunk(input.request);
        let mut out = ResidualChunk::ZERO;
        for (i, row) in out.0.iter_mut().enumerate() {
            for (j, &d) in TRAINABLE_DIMS.iter().enumerate() {
                row[j] = ideal[i].0[d] - input.reference.frames[i].0[d];
            }
        }
        Ok(out.clamped())
    }
}

/// Jerk weight of the [`SmoothingOracle`]'s fit: the squared third difference (per frame,
/// m) against the squared deviation from `ā`. At 3 a constant acceleration passes
/// untouched, slow motion nearly so, and a 12 Hz wobble keeps under 5 % of its power.
pub const SMOOTHING_JERK_WEIGHT: f64 = 3.0;

/// Where the arms' position dims sit in [`TRAINABLE_DIMS`] order.
fn arm_position_slots() -> [usize; 6] {
    let mut slots = [0usize; 6];
    for (s, (e, k)) in slots.iter_mut().zip(
        [Effector::Left, Effector::Right]
            .iter()
            .flat_map(|e| (0..3).map(move |k| (*e, k))),
    ) {
        let d = e.base() + k;
        *s = TRAINABLE_DIMS.iter().position(|&t| t == d).unwrap_or(0);
    }
    slots
}

/// The smoothing oracle: per arm position dim, the execution region `e` that minimises
/// `‖e − ā[n, 2n)‖² + λ·‖Δ³(ā[0, n) ++ e)‖²`, the third differences running across the
/// seam from the committed frames `ā[0, n)` (which the robot issues whatever the residual
/// says). That is the actor loss's BC term and its jerk term over the executed sequence,
/// so the learning rule can reach it; it is linear, `e = G·ā[n, 2n) + K·ā[0, n)`, with
/// `G` and `K` computed once.
#[derive(Debug, Clone)]
pub struct SmoothingOracle {
    gain: SMatrix<f64, BUDGET, BUDGET>,
    coupling: SMatrix<f64, BUDGET, BUDGET>,
    slots: [usize; 6],
}

impl Default for SmoothingOracle {
    fn default() -> Self {
        Self::new(SMOOTHING_JERK_WEIGHT)
    }
}

impl SmoothingOracle {
    /// The smoother with jerk weight `lambda` (≥ 0; 0 returns `ā` unchanged).
    pub fn new(lambda: f64) -> Self {
        let lambda = if lambda.is_finite() {
            lambda.max(0.0)
        } else {
            0.0
        };
        // Rows: Δ³x_t for t in [n, 2n) over x = [committed (n) | execution (n)].
        let mut dc = SMatrix::<f64, BUDGET, BUDGET>::zeros();
        let mut de = SMatrix::<f64, BUDGET, BUDGET>::zeros();
        for r in 0..BUDGET {
            let t = BUDGET + r;
            for (lag, c) in [(0usize, 1.0), (1, -3.0), (2, 3.0), (3, -1.0)] {
                let col = t - lag;
                if col >= BUDGET {
                    de[(r, col - BUDGET)] += c;
                } else {
                    dc[(r, col)] += c;
                }
            }
        }
        let normal = SMatrix::<f64, BUDGET, BUDGET>::identity() + de.transpose() * de * lambda;
        // I + λ·DᵀD is symmetric positive definite, so it always inverts.
        let gain = normal
            .try_inverse()
            .unwrap_or_else(SMatrix::<f64, BUDGET, BUDGET>::identity);
        let coupling = -(gain * de.transpose() * dc) * lambda;
        Self {
            gain,
            coupling,
            slots: arm_position_slots(),
        }
    }

    /// The smoothed execution region of one dim: `committed` are `ā[0, n)`, `free` `ā[n, 2n)`.
    pub fn smooth(&self, committed: &[f64; BUDGET], free: &[f64; BUDGET]) -> [f64; BUDGET] {
        let e = self.gain * SVector::from(*free) + self.coupling * SVector::from(*committed);
        e.into()
    }
}

impl Actor for SmoothingOracle {
    fn residual(&mut self, input: &DecisionInput<'_>) -> Result<ResidualChunk, ActorError> {
        let frames = &input.reference.frames;
        let mut out = ResidualChunk::ZERO;
        for (e, k) in [Effector::Left, Effector::Right]
            .iter()
            .flat_map(|e| (0..3).map(move |k| (*e, k)))
        {
            let d = e.base() + k;
            let slot = self.slots[3 * (e as usize) + k];
            let committed: [f64; BUDGET] = core::array::from_fn(|i| f64::from(frames[i].0[d]));
            let free: [f64; BUDGET] = core::array::from_fn(|i| f64::from(frames[BUDGET + i].0[d]));
            let smoothed = self.smooth(&committed, &free);
            for (i, s) in smoothed.iter().enumerate() {
                out.0[BUDGET + i][slot] = (s - free[i]) as f32;
            }
        }
        Ok(out.clamped())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_smoother_keeps_a_quadratic_and_removes_a_wobble() {
        let oracle = SmoothingOracle::new(SMOOTHING_JERK_WEIGHT);
        // Constant acceleration has no third difference: it passes untouched.
        let x = |t: usize| 0.01 + 0.002 * t as f64 + 0.0007 * (t * t) as f64;
        let committed = core::array::from_fn(&x);
        let free = core::array::from_fn(|i| x(BUDGET + i));
        let e = oracle.smooth(&committed, &free);
        for (a, b) in e.iter().zip(free.iter()) {
            assert!((a - b).abs() < 1e-12, "{a} vs {b}");
        }
        // A 12 Hz wobble on top of it is mostly gone.
        let wobble =
            |t: usize| 0.002 * (core::f64::consts::TAU * 12.0 * t as f64 / 30.0 + 0.4).sin();
        let rough: [f64; BUDGET] = core::array::from_fn(|i| x(BUDGET + i) + wobble(BUDGET + i));
        let e = oracle.smooth(&committed, &rough);
        let before = (0..BUDGET).map(|i| wobble(BUDGET + i).powi(2)).sum::<f64>();
        let after = (0..BUDGET).map(|i| (e[i] - free[i]).powi(2)).sum::<f64>();
        assert!(after < 0.05 * before, "left {after} of {before}");
        // Weight zero: the chunk unchanged.
        let plain = SmoothingOracle::new(0.0).smooth(&committed, &rough);
        assert_eq!(plain, rough);
    }
}
