//! Smoothness of executed motion: RMS acceleration and jerk per chunk window, and pauses.
//!
//! Derivatives are backward finite differences of the measured end-effector positions at
//! the control rate: `a_t = (p_t − 2p_{t−1} + p_{t−2})·f²`, `j_t = (p_t − 3p_{t−1} +
//! 3p_{t−2} − p_{t−3})·f³`, so a frame's value is attributed to the window containing it and
//! the differences straddle window boundaries (a jolt at a chunk handover shows up).

use crate::geometry::Vec3;
use crate::layout::{Effector, State, state_position};
use core::ops::Range;

/// RMS acceleration and jerk over one window, m/s² and m/s³.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct WindowStats {
    /// RMS of |acceleration|.
    pub rms_accel: f64,
    /// RMS of |jerk|.
    pub rms_jerk: f64,
}

/// One end effector over an episode.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct EffectorSmoothness {
    /// Per chunk window.
    pub windows: Vec<WindowStats>,
    /// Over the whole episode.
    pub episode: WindowStats,
    /// Largest |jerk| of any frame, m/s³.
    pub max_jerk: f64,
    /// The chunk-boundary discontinuity: RMS |jerk| of the frames whose third difference
    /// straddles a handover from one chunk window to the next (the first three frames of
    /// every window but the first), m/s³. Zero with fewer than two windows.
    pub boundary_jerk: f64,
}

impl EffectorSmoothness {
    /// RMS over the chunk windows of each window's RMS acceleration and jerk: the
    /// per-chunk smoothness, every chunk weighing the same.
    pub fn per_chunk(&self) -> WindowStats {
        let n = self.windows.len();
        if n == 0 {
            return WindowStats::default();
        }
        let rms = |f: fn(&WindowStats) -> f64| {
            (self.windows.iter().map(|w| f(w).powi(2)).sum::<f64>() / n as f64).sqrt()
        };
        WindowStats {
            rms_accel: rms(|w| w.rms_accel),
            rms_jerk: rms(|w| w.rms_jerk),
        }
    }

    /// The mean over the chunk windows `windows` (by decision) of each window's RMS
    /// acceleration and jerk: the per-chunk values the paper's smoothness figure shows,
    /// averaged. Zero where no window is in the range.
    pub fn mean_per_chunk(&self, windows: core::ops::RangeFrom<usize>) -> WindowStats {
        let chosen = self.windows.get(windows).unwrap_or(&[]);
        if chosen.is_empty() {
            return WindowStats::default();
        }
        let n = chosen.len() as f64;
        WindowStats {
            rms_accel: chosen.iter().map(|w| w.rms_accel).sum::<f64>() / n,
            rms_jerk: chosen.iter().map(|w| w.rms_jerk).sum::<f64>() / n,
        }
    }
}

/// Smoothness of an episode.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Smoothness {
    /// Left arm, right arm, torso.
    pub effectors: [EffectorSmoothness; 3],
    /// Chunk boundaries at which the robot stood still waiting (synchronous inference,
    /// safe stop).
    pub pauses: u32,
}

/// The squared acceleration at frame `t` (second difference at rate `f`).
fn second(p: &[Vec3], t: usize, f: f64) -> f64 {
    ((p[t] - p[t - 1] * 2.0 + p[t - 2]) * f * f).norm_squared()
}

/// The squared jerk at frame `t` (third difference at rate `f`).
fn third(p: &[Vec3], t: usize, f: f64) -> f64 {
    ((p[t] - p[t - 1] * 3.0 + p[t - 2] * 3.0 - p[t - 3]) * f * f * f).norm_squared()
}

/// RMS acceleration and jerk of `track` (one position per frame) over the frames of
/// `window`; frames without enough history are skipped.
pub fn window_stats(track: &[Vec3], window: Range<usize>, rate_hz: f64) -> WindowStats {
    let (mut sa, mut na, mut sj, mut nj) = (0.0, 0usize, 0.0, 0usize);
    for t in window.start..window.end.min(track.len()) {
        if t >= 2 {
            sa += second(track, t, rate_hz);
            na += 1;
        }
        if t >= 3 {
            sj += third(track, t, rate_hz);
            nj += 1;
        }
    }
    WindowStats {
        rms_accel: if na > 0 { (sa / na as f64).sqrt() } else { 0.0 },
        rms_jerk: if nj > 0 { (sj / nj as f64).sqrt() } else { 0.0 },
    }
}

/// Smoothness of one effector's `track` over `windows`.
pub fn effector_smoothness(
    track: &[Vec3],
    windows: &[Range<usize>],
    rate_hz: f64,
) -> EffectorSmoothness {
    let max_jerk = (3..track.len())
        .map(|t| third(track, t, rate_hz).sqrt())
        .fold(0.0, f64::max);
    let straddling: Vec<f64> = windows
        .iter()
        .skip(1)
        .flat_map(|w| w.start..(w.start + 3).min(w.end))
        .filter(|&t| t >= 3 && t < track.len())
        .map(|t| third(track, t, rate_hz))
        .collect();
    let boundary_jerk = if straddling.is_empty() {
        0.0
    } else {
        (straddling.iter().sum::<f64>() / straddling.len() as f64).sqrt()
    };
    EffectorSmoothness {
        windows: windows
            .iter()
            .map(|w| window_stats(track, w.clone(), rate_hz))
            .collect(),
        episode: window_stats(track, 0..track.len(), rate_hz),
        max_jerk,
        boundary_jerk,
    }
}

/// Smoothness of an episode from its states (index 0: before the first frame, then one per
/// frame), its chunk windows (ranges of state indices) and its pause count.
pub fn smoothness(
    states: &[State],
    windows: &[Range<usize>],
    pauses: u32,
    rate_hz: f64,
) -> Smoothness {
    let effectors = Effector::ALL.map(|e| {
        let track: Vec<Vec3> = states.iter().map(|s| state_position(s, e)).collect();
        effector_smoothness(&track, windows, rate_hz)
    });
    Smoothness { effectors, pauses }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::vec3;

    #[test]
    fn constant_velocity_has_no_acceleration_or_jerk() {
        let track: Vec<Vec3> = (0..60)
            .map(|t| vec3(0.25 * t as f64 / 30.0, 0.1, -0.5 * t as f64 / 30.0))
            .collect();
        let s = effector_smoothness(&track, &[0..30, 30..60], 30.0);
        for w in s.windows.iter().chain([&s.episode]) {
            assert!(w.rms_accel < 1e-9 && w.rms_jerk < 1e-9, "{w:?}");
        }
    }

    #[test]
    fn a_pause_shows_up_in_its_window() {
        // Move at 0.5 m/s, stop dead for 5 frames at frame 30, move on.
        let mut track = Vec::new();
        let mut x = 0.0;
        for t in 0..60 {
            if !(30..35).contains(&t) {
                x += 0.5 / 30.0;
            }
            track.push(vec3(x, 0.0, 0.0));
        }
        let s = effector_smoothness(&track, &[0..24, 24..36, 36..60], 30.0);
        assert!(s.windows[0].rms_accel < 1e-9);
        assert!(s.windows[1].rms_accel > 1.0 && s.windows[1].rms_jerk > 50.0);
        assert!(s.windows[2].rms_accel < 1e-9);
        // A handover where the motion is steady (frame 24: its differences reach back to
        // frame 21, all at constant speed) shows no discontinuity.
        let smooth_handover = effector_smoothness(&track, &[0..24, 24..60], 30.0);
        assert!(smooth_handover.boundary_jerk < 1e-9);
        // A handover at the stop itself is a discontinuity.
        let at_the_stop = effector_smoothness(&track, &[0..30, 30..60], 30.0);
        assert!(at_the_stop.boundary_jerk > 50.0, "{at_the_stop:?}");
        // Per chunk, the one jolted window of three weighs a third.
        let per_chunk = s.per_chunk();
        let want = (s.windows[1].rms_accel.powi(2) / 3.0).sqrt();
        assert!((per_chunk.rms_accel - want).abs() < 1e-9, "{per_chunk:?}");
    }

    #[test]
    fn constant_acceleration_has_that_acceleration_and_no_jerk() {
        let track: Vec<Vec3> = (0..40)
            .map(|t| {
                let s = t as f64 / 30.0;
                vec3(0.5 * 2.0 * s * s, 0.0, 0.0)
            })
            .collect();
        let w = window_stats(&track, 3..40, 30.0);
        assert!(
            (w.rms_accel - 2.0).abs() < 1e-9 && w.rms_jerk < 1e-9,
            "{w:?}"
        );
    }
}
