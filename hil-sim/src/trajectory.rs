//! Keyframed motion: the building block of every task's plan.
//!
//! Demonstrated motions are smooth point-to-point moves, so a plan is a list of keyframes
//! joined by minimum-jerk segments (zero velocity and acceleration at each key). The toss
//! swing, which must not stop, has its own profile in `tasks::toss`.

use nalgebra::SVector;

/// Minimum-jerk blend `10s³ − 15s⁴ + 6s⁵` of `s` clamped to `[0, 1]`.
pub fn min_jerk(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * (10.0 + s * (-15.0 + 6.0 * s))
}

/// A `D`-dim path through keyframes `(frame, value)`, constant before the first key and
/// after the last. Values are vectors (a position is a [`crate::geometry::Vec3`]); an
/// array of `D` numbers converts into one.
#[derive(Debug, Clone, PartialEq)]
pub struct Path<const D: usize> {
    keys: Vec<(f64, SVector<f64, D>)>,
}

impl<const D: usize> Path<D> {
    /// A path that starts at `value`, held from frame 0.
    pub fn start(value: impl Into<SVector<f64, D>>) -> Self {
        Self {
            keys: vec![(0.0, value.into())],
        }
    }

    /// Holds the last value until `frame`.
    pub fn hold_until(mut self, frame: f64) -> Self {
        let last = self.last();
        self.keys.push((frame, last));
        self
    }

    /// Moves from the last value (at the last key's frame) to `value`, arriving at `frame`.
    pub fn move_to(mut self, frame: f64, value: impl Into<SVector<f64, D>>) -> Self {
        self.keys.push((frame, value.into()));
        self
    }

    /// The last keyed value.
    pub fn last(&self) -> SVector<f64, D> {
        self.keys.last().map_or_else(SVector::zeros, |k| k.1)
    }

    /// The frame of the last key.
    pub fn end_frame(&self) -> f64 {
        self.keys.last().map_or(0.0, |k| k.0)
    }

    /// The value at (possibly fractional) `frame`.
    pub fn at(&self, frame: f64) -> SVector<f64, D> {
        let Some(first) = self.keys.first() else {
            return SVector::zeros();
        };
        if frame <= first.0 {
            return first.1;
        }
        for w in self.keys.windows(2) {
            let (f0, v0) = w[0];
            let (f1, v1) = w[1];
            if frame <= f1 {
                let s = if f1 > f0 {
                    min_jerk((frame - f0) / (f1 - f0))
                } else {
                    1.0
                };
                return v0 + (v1 - v0) * s;
            }
        }
        self.last()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn min_jerk_path_hits_its_keys() {
        let p = Path::start([0.0])
            .hold_until(6.0)
            .move_to(16.0, [1.0])
            .move_to(20.0, [0.5]);
        assert_eq!(p.at(0.0)[0], 0.0);
        assert_eq!(p.at(6.0)[0], 0.0);
        assert!((p.at(11.0)[0] - 0.5).abs() < 1e-12);
        assert_eq!(p.at(16.0)[0], 1.0);
        assert_eq!(p.at(100.0)[0], 0.5);
    }
}
