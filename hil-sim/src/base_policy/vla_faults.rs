//! The faults of a flow-matching VLA run under real-time chunking, as the simulated base
//! policy adds them to the task's plan (`hil-sim/README.md`, "The simulated base policy").
//!
//! A real pi0.5-like policy samples every chunk afresh from noise and denoises it with the
//! committed prefix as inpainting guidance. What comes out is the demonstrated motion (with
//! the policy's systematic errors, which the task's [`crate::tasks::Skill::Base`] plan
//! carries) plus three faults a chunk of the simulated policy carries too:
//!
//! * **Sampling spread** ([`VlaFaults::spread_m`], [`VlaFaults::spread_drift_m`]): every
//!   call draws a new sample, so two calls on the same observation differ. The difference
//!   is smooth over the chunk, as a denoised sample's is: an offset and a drift that grows
//!   linearly over the chunk, per position dim of every effector, ramped in over the `n`
//!   frames after the committed prefix (the guidance holds the first free frames near the
//!   prefix's continuation). [`VlaFaults::spread_rms_between_calls`] is the RMS by which two
//!   calls differ over the execution region.
//! * **Within-chunk roughness** ([`VlaFaults::roughness_m`],
//!   [`VlaFaults::roughness_band_hz`]): band-limited wobble of the arm positions, two
//!   sinusoids per dim with frequencies drawn in the band and random phases (a few denoising
//!   steps leave such high-frequency residue in the sample). Its RMS per dim is
//!   `roughness_m`.
//! * **Seam mismatch** ([`VlaFaults::seam_m`], [`VlaFaults::seam_decay_frames`]): inpainting
//!   guidance is soft, so the first free frame misses the committed prefix's continuation by
//!   a random amount (standard deviation `seam_m` per arm position dim), and the miss decays
//!   quadratically to nothing over `seam_decay_frames` frames.
//!
//! Roughness and seam mismatch touch the arm positions only: the 20 trainable dims hold
//! them, so a residual within the bound can remove them, and the torso (which no residual
//! reaches) keeps only the spread. Grippers and head are left as planned. The latency and
//! the per-scene systematic error belong to [`super::LatencyModel`] and the task plans.
//!
//! Nothing of this model reaches the learner but the chunk `ā` itself: neither the
//! parameters nor the clean plan are in the request or the token.

use crate::layout::{ACTION_DIMS, Action, BUDGET, Effector, FRAME_RATE_HZ, HORIZON};
use crate::rng::SimRng;
use crate::tasks::TaskKind;
use crate::trajectory::min_jerk;
use serde::{Deserialize, Serialize};

/// Effectors whose positions carry roughness and seam mismatch (the residual's reach).
pub const ROUGH_EFFECTORS: [Effector; 2] = [Effector::Left, Effector::Right];

/// Sinusoids per dim in a chunk's roughness.
pub const ROUGHNESS_COMPONENTS: usize = 2;

/// Largest amplitude any part may be given, m (a fault beyond this is a different robot).
pub const MAX_FAULT_M: f64 = 0.02;

/// The per-chunk faults of the simulated base policy (one task's).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VlaFaults {
    /// Systematic per-scene error: how much of the task's systematic error the plan carries
    /// (1: the errors `hil-sim/src/tasks` states, 0: the ideal motion).
    pub systematic: f64,
    /// Sampling spread: standard deviation of a chunk's offset from the plan once ramped
    /// in, per position dim of every effector, m.
    pub spread_m: f64,
    /// Sampling spread: standard deviation of the offset's linear drift from the first free
    /// frame to the chunk's last, per position dim, m.
    pub spread_drift_m: f64,
    /// Roughness: RMS of the band-limited wobble per arm position dim, m.
    pub roughness_m: f64,
    /// Roughness: the band its frequencies are drawn from, Hz (`[low, high]`).
    pub roughness_band_hz: [f64; 2],
    /// Seam mismatch: standard deviation of the first free frame's miss of the committed
    /// prefix's continuation, per arm position dim, m.
    pub seam_m: f64,
    /// Seam mismatch: frames over which the miss decays to zero (0: no mismatch).
    pub seam_decay_frames: u32,
}

/// Why a fault model is unusable.
#[derive(Debug, Clone, PartialEq)]
pub struct FaultsError(pub String);

impl core::fmt::Display for FaultsError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "base policy faults: {}", self.0)
    }
}

impl std::error::Error for FaultsError {}

/// The spread ramp at chunk frame `i`: zero on the committed prefix, rising over `n` frames.
fn spread_ramp(i: usize) -> f64 {
    if i < BUDGET {
        0.0
    } else {
        min_jerk((i + 1 - BUDGET) as f64 / BUDGET as f64)
    }
}

/// Where chunk frame `i` lies between the first free frame (0) and the chunk's last (1).
fn drift_position(i: usize) -> f64 {
    (i.saturating_sub(BUDGET)) as f64 / (HORIZON - 1 - BUDGET) as f64
}

/// The seam mismatch's weight `j` frames after the committed prefix: 1, decaying to 0.
fn seam_weight(j: usize, decay: u32) -> f64 {
    if j >= decay as usize {
        0.0
    } else {
        let x = 1.0 - j as f64 / f64::from(decay);
        x * x
    }
}

impl VlaFaults {
    /// No sampling faults: every chunk is the plan, with the task's systematic error, joined
    /// to the committed prefix.
    pub const NONE: Self = Self {
        systematic: 1.0,
        spread_m: 0.0,
        spread_drift_m: 0.0,
        roughness_m: 0.0,
        roughness_band_hz: [4.0, 8.0],
        seam_m: 0.0,
        seam_decay_frames: 0,
    };

    /// The simulator's first, tidy policy: the task's systematic error in full, one constant
    /// offset per chunk (toss 0.5 mm, pen-cap 0.2 mm, box-open 0.02 mm), no roughness, no
    /// seam mismatch. Its chunks are the ones the simulator drew before the fault model
    /// existed, bit for bit.
    pub fn tidy(kind: TaskKind) -> Self {
        Self {
            spread_m: match kind {
                TaskKind::Toss => 0.0005,
                TaskKind::PenCap => 0.0002,
                TaskKind::BoxOpen => 0.00002,
            },
            ..Self::NONE
        }
    }

    /// The calibrated model of `kind` (`hil-sim/README.md` has the calibration).
    pub fn calibrated(kind: TaskKind) -> Self {
        match kind {
            TaskKind::Toss => Self {
                systematic: 0.6,
                spread_m: 0.0015,
                spread_drift_m: 0.0015,
                roughness_m: 0.0018,
                roughness_band_hz: [10.0, 14.0],
                seam_m: 0.005,
                seam_decay_frames: 3,
            },
            TaskKind::PenCap => Self {
                systematic: 1.1,
                spread_m: 0.001,
                spread_drift_m: 0.001,
                roughness_m: 0.001,
                roughness_band_hz: [10.0, 14.0],
                seam_m: 0.003,
                seam_decay_frames: 3,
            },
            TaskKind::BoxOpen => Self {
                systematic: 1.0,
                spread_m: 0.0001,
                spread_drift_m: 0.0001,
                roughness_m: 0.00018,
                roughness_band_hz: [10.0, 14.0],
                seam_m: 0.0006,
                seam_decay_frames: 3,
            },
        }
    }

    /// Checks the ranges once: amplitudes finite, non-negative and at most
    /// [`MAX_FAULT_M`]; the band inside `(0, Nyquist)` and ordered; the decay inside the
    /// chunk's free frames.
    pub fn validate(&self) -> Result<(), FaultsError> {
        if !(self.systematic.is_finite() && (0.0..=2.0).contains(&self.systematic)) {
            return Err(FaultsError(format!(
                "systematic {} must be in [0, 2]",
                self.systematic
            )));
        }
        for (name, v) in [
            ("spread_m", self.spread_m),
            ("spread_drift_m", self.spread_drift_m),
            ("roughness_m", self.roughness_m),
            ("seam_m", self.seam_m),
        ] {
            if !(v.is_finite() && (0.0..=MAX_FAULT_M).contains(&v)) {
                return Err(FaultsError(format!(
                    "{name} {v} must be in [0, {MAX_FAULT_M}] m"
                )));
            }
        }
        let [lo, hi] = self.roughness_band_hz;
        let nyquist = f64::from(FRAME_RATE_HZ) / 2.0;
        if !(lo.is_finite() && hi.is_finite() && 0.0 < lo && lo <= hi && hi < nyquist) {
            return Err(FaultsError(format!(
                "roughness_band_hz [{lo}, {hi}] must satisfy 0 < low <= high < {nyquist} Hz"
            )));
        }
        let free = (HORIZON - BUDGET) as u32;
        if self.seam_decay_frames > free {
            return Err(FaultsError(format!(
                "seam_decay_frames {} must be at most {free} (the chunk's free frames)",
                self.seam_decay_frames
            )));
        }
        Ok(())
    }

    /// The RMS by which two calls on the same observation differ over the execution region
    /// `[n, 2n)` through the spread alone, per position dim, m.
    pub fn spread_rms_between_calls(&self) -> f64 {
        let (s0, s1) = (self.spread_m, self.spread_drift_m);
        let mean: f64 = (BUDGET..2 * BUDGET)
            .map(|i| spread_ramp(i).powi(2) * (s0 * s0 + (s1 * drift_position(i)).powi(2)))
            .sum::<f64>()
            / BUDGET as f64;
        (2.0 * mean).sqrt()
    }

    /// The deviation the seam mismatch adds at chunk frame `i` for a miss of `miss`.
    pub fn seam_at(&self, i: usize, miss: f64) -> f64 {
        if i < BUDGET {
            0.0
        } else {
            miss * seam_weight(i - BUDGET, self.seam_decay_frames)
        }
    }

    /// Adds one call's faults to `frames` (a chunk joined to its committed prefix, whose
    /// frames `[0, n)` stay as they are). The spread is drawn from `spread_rng` (the
    /// policy's noise stream, nine offsets first, as the tidy policy drew them), roughness
    /// and seam mismatch from `sampling_rng`; a part of zero size draws nothing beyond the
    /// offsets and changes nothing.
    pub fn apply(
        &self,
        frames: &mut [Action; HORIZON],
        spread_rng: &mut SimRng,
        sampling_rng: &mut SimRng,
    ) {
        let mut offset = [0.0f64; ACTION_DIMS];
        for e in Effector::ALL {
            for k in 0..3 {
                offset[e.base() + k] = spread_rng.gauss(self.spread_m);
            }
        }
        let mut drift = [0.0f64; ACTION_DIMS];
        if self.spread_drift_m > 0.0 {
            for e in Effector::ALL {
                for k in 0..3 {
                    drift[e.base() + k] = spread_rng.gauss(self.spread_drift_m);
                }
            }
        }
        // Per arm position dim: the roughness's sinusoids (amplitude, frequency, phase) and
        // the seam's miss.
        let mut waves = [[(0.0f64, 0.0f64); ROUGHNESS_COMPONENTS]; 6];
        if self.roughness_m > 0.0 {
            let [lo, hi] = self.roughness_band_hz;
            for dim in waves.iter_mut() {
                for wave in dim.iter_mut() {
                    let f = sampling_rng.uniform_in(lo, hi);
                    let phase = sampling_rng.uniform_in(0.0, core::f64::consts::TAU);
                    *wave = (core::f64::consts::TAU * f / f64::from(FRAME_RATE_HZ), phase);
                }
            }
        }
        let mut miss = [0.0f64; 6];
        if self.seam_m > 0.0 && self.seam_decay_frames > 0 {
            for m in miss.iter_mut() {
                *m = sampling_rng.gauss(self.seam_m);
            }
        }
        // Two sinusoids of amplitude a with independent phases have RMS a.
        let amplitude = self.roughness_m * (2.0 / ROUGHNESS_COMPONENTS as f64).sqrt();
        for (i, frame) in frames.iter_mut().enumerate().skip(BUDGET) {
            let ramp = spread_ramp(i);
            // The offset over every dim exactly as the tidy policy added it (zero off the
            // positions), so its chunks come back bit for bit.
            if self.spread_m > 0.0 {
                for (x, o) in frame.0.iter_mut().zip(offset.iter()) {
                    *x += (o * ramp) as f32;
                }
            }
            let u = drift_position(i);
            let j = (i - BUDGET) as f64;
            for e in Effector::ALL {
                let rough = ROUGH_EFFECTORS.iter().position(|r| *r == e);
                for k in 0..3 {
                    let d = e.base() + k;
                    let mut x = drift[d] * u * ramp;
                    if let Some(r) = rough {
                        let slot = 3 * r + k;
                        if self.roughness_m > 0.0 {
                            x += waves[slot]
                                .iter()
                                .map(|(w, phase)| amplitude * (w * j + phase).sin())
                                .sum::<f64>();
                        }
                        x += self.seam_at(i, miss[slot]);
                    }
                    if x != 0.0 {
                        frame.0[d] += x as f32;
                    }
                }
            }
        }
    }
}

/// One task's faults as a run's TOML file gives them (`[simulator.base_policy.<task>]`):
/// the calibrated model, or the one `preset` names, with any key given replacing its value.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FaultOverride {
    /// The model the other keys change (default: the calibrated one).
    pub preset: FaultPreset,
    /// [`VlaFaults::systematic`].
    pub systematic: Option<f64>,
    /// [`VlaFaults::spread_m`].
    pub spread_m: Option<f64>,
    /// [`VlaFaults::spread_drift_m`].
    pub spread_drift_m: Option<f64>,
    /// [`VlaFaults::roughness_m`].
    pub roughness_m: Option<f64>,
    /// [`VlaFaults::roughness_band_hz`].
    pub roughness_band_hz: Option<[f64; 2]>,
    /// [`VlaFaults::seam_m`].
    pub seam_m: Option<f64>,
    /// [`VlaFaults::seam_decay_frames`].
    pub seam_decay_frames: Option<u32>,
}

/// A named fault model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FaultPreset {
    /// [`VlaFaults::calibrated`].
    #[default]
    Calibrated,
    /// [`VlaFaults::tidy`]: the simulator's policy before the fault model.
    Tidy,
    /// [`VlaFaults::NONE`].
    None,
}

impl FaultOverride {
    /// The model for `kind` these settings give.
    pub fn model(&self, kind: TaskKind) -> VlaFaults {
        let base = match self.preset {
            FaultPreset::Calibrated => VlaFaults::calibrated(kind),
            FaultPreset::Tidy => VlaFaults::tidy(kind),
            FaultPreset::None => VlaFaults::NONE,
        };
        VlaFaults {
            systematic: self.systematic.unwrap_or(base.systematic),
            spread_m: self.spread_m.unwrap_or(base.spread_m),
            spread_drift_m: self.spread_drift_m.unwrap_or(base.spread_drift_m),
            roughness_m: self.roughness_m.unwrap_or(base.roughness_m),
            roughness_band_hz: self.roughness_band_hz.unwrap_or(base.roughness_band_hz),
            seam_m: self.seam_m.unwrap_or(base.seam_m),
            seam_decay_frames: self.seam_decay_frames.unwrap_or(base.seam_decay_frames),
        }
    }
}

/// The base policy's faults per task (`[simulator.base_policy]`, one table per task).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BasePolicySettings {
    /// `[simulator.base_policy.toss]`.
    pub toss: FaultOverride,
    /// `[simulator.base_policy.pen-cap]`.
    #[serde(rename = "pen-cap")]
    pub pen_cap: FaultOverride,
    /// `[simulator.base_policy.box-open]`.
    #[serde(rename = "box-open")]
    pub box_open: FaultOverride,
}

impl BasePolicySettings {
    /// The fault model of `kind`.
    pub fn faults(&self, kind: TaskKind) -> VlaFaults {
        match kind {
            TaskKind::Toss => self.toss.model(kind),
            TaskKind::PenCap => self.pen_cap.model(kind),
            TaskKind::BoxOpen => self.box_open.model(kind),
        }
    }

    /// Checks every task's model.
    pub fn validate(&self) -> Result<(), FaultsError> {
        for kind in TaskKind::ALL {
            self.faults(kind)
                .validate()
                .map_err(|e| FaultsError(format!("[{}] {}", kind.name(), e.0)))?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Stream;

    /// One call's deviation from the plan: the faults of `model` applied to a zero chunk.
    fn draw(model: &VlaFaults, spread: &mut SimRng, sampling: &mut SimRng) -> [Action; HORIZON] {
        let mut frames = [Action::ZERO; HORIZON];
        model.apply(&mut frames, spread, sampling);
        frames
    }

    fn rngs(seed: u64) -> (SimRng, SimRng) {
        (
            SimRng::new(seed, Stream::Policy),
            SimRng::new(seed, Stream::Sampling),
        )
    }

    fn position_dims() -> impl Iterator<Item = usize> {
        Effector::ALL
            .into_iter()
            .flat_map(|e| (0..3).map(move |k| e.base() + k))
    }

    fn arm_position_dims() -> impl Iterator<Item = usize> {
        ROUGH_EFFECTORS
            .into_iter()
            .flat_map(|e| (0..3).map(move |k| e.base() + k))
    }

    fn only(f: impl FnOnce(&mut VlaFaults)) -> VlaFaults {
        let mut m = VlaFaults::NONE;
        f(&mut m);
        m
    }

    #[test]
    fn two_calls_differ_by_the_stated_spread_smoothly() {
        let model = only(|m| {
            m.spread_m = 0.002;
            m.spread_drift_m = 0.0015;
        });
        let (mut a, mut b) = rngs(1);
        let (calls, mut sum_sq, mut count) = (3000, 0.0, 0usize);
        let (mut early, mut late, mut cross) = (0.0, 0.0, 0.0);
        for _ in 0..calls {
            let x = draw(&model, &mut a, &mut b);
            let y = draw(&model, &mut a, &mut b);
            for d in position_dims() {
                for i in BUDGET..2 * BUDGET {
                    let diff = f64::from(x[i].0[d] - y[i].0[d]);
                    sum_sq += diff * diff;
                    count += 1;
                }
                // Correlation over the chunk: the last execution frame against the tail's
                // last frame, 20 frames later.
                let (u, v) = (
                    f64::from(x[2 * BUDGET - 1].0[d]),
                    f64::from(x[HORIZON - 1].0[d]),
                );
                early += u * u;
                late += v * v;
                cross += u * v;
            }
            // Nothing else moves: the committed prefix, rotations, grippers, head.
            for (i, frame) in x.iter().enumerate() {
                for (d, v) in frame.0.iter().enumerate() {
                    if i < BUDGET || !position_dims().any(|p| p == d) {
                        assert_eq!(*v, 0.0, "frame {i} dim {d}");
                    }
                }
            }
        }
        let measured = (sum_sq / count as f64).sqrt();
        let stated = model.spread_rms_between_calls();
        // 27 000 squared differences from 3 000 independent pairs (9 dims, correlated over
        // the frames): within 3 % of the stated value.
        assert!(
            (measured / stated - 1.0).abs() < 0.03,
            "measured {measured} vs stated {stated}"
        );
        let correlation = cross / (early * late).sqrt();
        assert!(
            correlation > 0.6,
            "correlation over the chunk {correlation}"
        );
    }

    #[test]
    fn roughness_has_its_amplitude_and_lies_in_its_band() {
        let model = only(|m| {
            m.roughness_m = 0.0015;
            m.roughness_band_hz = [10.0, 14.0];
        });
        let (mut a, mut b) = rngs(2);
        let free = HORIZON - BUDGET;
        // Power spectrum of each dim's free frames (Hann window, zero-padded to 256 points)
        // summed over draws, and the RMS.
        const PAD: usize = 256;
        let mut power = [0.0f64; PAD / 2 + 1];
        let (mut sum_sq, mut count) = (0.0, 0usize);
        for _ in 0..800 {
            let x = draw(&model, &mut a, &mut b);
            for d in arm_position_dims() {
                let series: Vec<f64> = (BUDGET..HORIZON).map(|i| f64::from(x[i].0[d])).collect();
                sum_sq += series.iter().map(|v| v * v).sum::<f64>();
                count += free;
                for (k, p) in power.iter_mut().enumerate() {
                    let w = core::f64::consts::TAU * k as f64 / PAD as f64;
                    let (mut re, mut im) = (0.0, 0.0);
                    for (j, v) in series.iter().enumerate() {
                        let hann = 0.5
                            - 0.5 * (core::f64::consts::TAU * j as f64 / (free - 1) as f64).cos();
                        re += hann * v * (w * j as f64).cos();
                        im -= hann * v * (w * j as f64).sin();
                    }
                    *p += re * re + im * im;
                }
            }
            // The torso and the committed prefix stay as planned.
            for (i, frame) in x.iter().enumerate() {
                for d in 0..ACTION_DIMS {
                    if i < BUDGET || !arm_position_dims().any(|p| p == d) {
                        assert_eq!(frame.0[d], 0.0, "frame {i} dim {d}");
                    }
                }
            }
        }
        let rms = (sum_sq / count as f64).sqrt();
        assert!((rms / model.roughness_m - 1.0).abs() < 0.03, "rms {rms}");
        let hz = |k: usize| k as f64 * f64::from(FRAME_RATE_HZ) / PAD as f64;
        let total: f64 = power.iter().sum();
        // The Hann window of 26 frames spreads a line over about ±2.3 Hz.
        let in_band: f64 = (0..power.len())
            .filter(|&k| (7.7..=15.0).contains(&hz(k)))
            .map(|k| power[k])
            .sum();
        let low: f64 = (0..power.len())
            .filter(|&k| hz(k) < 6.0)
            .map(|k| power[k])
            .sum();
        assert!(in_band / total > 0.97, "in band {}", in_band / total);
        assert!(low / total < 0.01, "below 6 Hz {}", low / total);
        // The peak lies inside the band.
        let peak = (0..power.len())
            .max_by(|&i, &j| power[i].total_cmp(&power[j]))
            .map(hz)
            .unwrap_or_default();
        assert!((10.0..=14.0).contains(&peak), "peak at {peak} Hz");
    }

    #[test]
    fn the_seam_misses_by_the_stated_amount_and_decays() {
        let model = only(|m| {
            m.seam_m = 0.004;
            m.seam_decay_frames = 4;
        });
        let (mut a, mut b) = rngs(3);
        let (mut first, mut second, mut count) = (0.0, 0.0, 0usize);
        for _ in 0..4000 {
            let x = draw(&model, &mut a, &mut b);
            for d in arm_position_dims() {
                let miss = f64::from(x[BUDGET].0[d]);
                first += miss * miss;
                second += f64::from(x[BUDGET + 1].0[d]) * miss;
                count += 1;
                // The decay: (1 - j/4)² of the miss, nothing from frame n + 4 on.
                for j in 0..HORIZON - BUDGET {
                    let want = miss * seam_weight(j, 4);
                    let got = f64::from(x[BUDGET + j].0[d]);
                    assert!((got - want).abs() <= 1e-9, "frame n+{j}: {got} vs {want}");
                }
            }
            for d in [Effector::Torso.base(), Effector::Torso.base() + 2] {
                assert!(x.iter().all(|f| f.0[d] == 0.0));
            }
        }
        let rms = (first / count as f64).sqrt();
        // 24 000 independent draws: the RMS within 2 %.
        assert!((rms / model.seam_m - 1.0).abs() < 0.02, "rms miss {rms}");
        // One frame later, (3/4)² of it.
        assert!((second / first - 0.5625).abs() < 1e-3, "{}", second / first);
    }

    #[test]
    fn without_faults_the_chunk_is_the_plan() {
        let mut frames = [Action::ZERO; HORIZON];
        for (i, f) in frames.iter_mut().enumerate() {
            for (d, x) in f.0.iter_mut().enumerate() {
                *x = 0.01 * i as f32 - 0.003 * d as f32;
            }
        }
        let before = frames;
        let (mut a, mut b) = rngs(4);
        VlaFaults::NONE.apply(&mut frames, &mut a, &mut b);
        let bits = |f: &[Action; HORIZON]| f.map(|a| a.0.map(f32::to_bits));
        assert_eq!(bits(&frames), bits(&before));
    }

    #[test]
    fn bad_models_are_refused() {
        let good = VlaFaults::calibrated(TaskKind::Toss);
        assert!(good.validate().is_ok());
        for bad in [
            VlaFaults {
                spread_m: -0.001,
                ..good
            },
            VlaFaults {
                roughness_m: f64::NAN,
                ..good
            },
            VlaFaults {
                seam_m: 0.5,
                ..good
            },
            VlaFaults {
                roughness_band_hz: [8.0, 4.0],
                ..good
            },
            VlaFaults {
                roughness_band_hz: [10.0, 15.0],
                ..good
            },
            VlaFaults {
                seam_decay_frames: 27,
                ..good
            },
            VlaFaults {
                systematic: -1.0,
                ..good
            },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
        for kind in TaskKind::ALL {
            assert!(VlaFaults::calibrated(kind).validate().is_ok());
            assert!(VlaFaults::tidy(kind).validate().is_ok());
        }
    }

    #[test]
    fn a_table_changes_only_the_keys_it_names() {
        let settings = BasePolicySettings {
            toss: FaultOverride {
                roughness_m: Some(0.0),
                ..FaultOverride::default()
            },
            box_open: FaultOverride {
                preset: FaultPreset::Tidy,
                ..FaultOverride::default()
            },
            ..BasePolicySettings::default()
        };
        let toss = settings.faults(TaskKind::Toss);
        assert_eq!(toss.roughness_m, 0.0);
        assert_eq!(
            VlaFaults {
                roughness_m: 0.0,
                ..VlaFaults::calibrated(TaskKind::Toss)
            },
            toss
        );
        assert_eq!(
            settings.faults(TaskKind::PenCap),
            VlaFaults::calibrated(TaskKind::PenCap)
        );
        assert_eq!(
            settings.faults(TaskKind::BoxOpen),
            VlaFaults::tidy(TaskKind::BoxOpen)
        );
    }
}
