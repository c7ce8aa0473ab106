//! Frame-rate setpoints to servo-rate targets: a uniform cubic B-spline.
//!
//! The frame setpoints `P_k` are the control points; during frame interval `k` (the `m`
//! servo ticks after `P_k` is issued) the target is the spline segment on
//! `P_{k-3}..P_k` at `s = i/m`. Why this interpolation: its position is a convex
//! combination of setpoints, its velocity of frame velocities, its acceleration of frame
//! accelerations, and its jerk is the frame jerk, and a sampled servo-rate difference of
//! each is again a positive weighted average. So a frame stream inside the limits becomes a
//! servo stream inside the same limits: the servo limiter behind it only acts as a backstop.
//! The price is a group delay of two frames (`P_{k-2}` is reached at the start of interval
//! `k` for a steady motion).

/// The last four frame setpoints, oldest first.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Spline<const D: usize> {
    points: [[f64; D]; 4],
}

impl<const D: usize> Spline<D> {
    /// A spline at rest at `p`.
    pub fn at_rest(p: &[f64; D]) -> Self {
        Self { points: [*p; 4] }
    }

    /// Appends frame setpoint `p`, dropping the oldest.
    pub fn push(&mut self, p: &[f64; D]) {
        self.points.rotate_left(1);
        if let Some(last) = self.points.last_mut() {
            *last = *p;
        }
    }

    /// Basis weights at `s` in `[0, 1)`.
    #[inline]
    pub fn weights(s: f64) -> [f64; 4] {
        let s2 = s * s;
        let s3 = s2 * s;
        let r = 1.0 - s;
        [
            r * r * r / 6.0,
            (3.0 * s3 - 6.0 * s2 + 4.0) / 6.0,
            (-3.0 * s3 + 3.0 * s2 + 3.0 * s + 1.0) / 6.0,
            s3 / 6.0,
        ]
    }

    /// The targets at basis weights `b` into `out`.
    #[inline]
    pub fn eval(&self, b: &[f64; 4], out: &mut [f64; D]) {
        let [p0, p1, p2, p3] = &self.points;
        let [b0, b1, b2, b3] = *b;
        for ((((o, x0), x1), x2), x3) in out.iter_mut().zip(p0).zip(p1).zip(p2).zip(p3) {
            *o = b0 * x0 + b1 * x1 + b2 * x2 + b3 * x3;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_sum_to_one_and_join_continuously() {
        for i in 0..20 {
            let b = Spline::<1>::weights(f64::from(i) / 20.0);
            assert!((b.iter().sum::<f64>() - 1.0).abs() < 1e-15);
            assert!(b.iter().all(|&x| x >= 0.0));
        }
        // End of one segment (s = 1) equals the start of the next after a push.
        let mut s = Spline::at_rest(&[0.0]);
        for p in [1.0, 3.0, 2.0] {
            s.push(&[p]);
        }
        let mut end = [0.0];
        s.eval(&Spline::<1>::weights(1.0), &mut end);
        s.push(&[5.0]);
        let mut start = [0.0];
        s.eval(&Spline::<1>::weights(0.0), &mut start);
        assert!((end[0] - start[0]).abs() < 1e-15);
    }

    #[test]
    fn steady_motion_lags_two_frames() {
        let mut s = Spline::at_rest(&[0.0]);
        for k in 1..=6 {
            s.push(&[f64::from(k)]);
        }
        let mut out = [0.0];
        s.eval(&Spline::<1>::weights(0.0), &mut out);
        assert!((out[0] - 4.0).abs() < 1e-12);
    }
}
