//! Braking math of one dimension, in per-step units.
//!
//! With step `dt`, a dimension's state is its position `p`, its per-step velocity
//! `u = v·dt` (the last position change) and its per-step acceleration `w = a·dt²` (the last
//! change of `u`). One step applies a per-step jerk `q = j·dt³`:
//! `w' = w + q`, `u' = u + w'`, `p' = p + u'`. So `v`, `a` and `j` are the first, second and
//! third backward differences of the issued positions divided by `dt`, `dt²` and `dt³`. The
//! limits become `|q| <= Q = J·dt³`, `|w| <= W = A·dt²`, `|u| <= U = V·dt`.
//!
//! # The invariant
//!
//! Greedy clamping is not safe: near a bound, a state can satisfy every limit and still be
//! unable to stop in time. The limiter therefore only enters states from which the two
//! braking laws below keep every limit:
//!
//! - *kill*: drive `w` to zero at full jerk (the last step partial). Killing `w > 0` adds
//!   [`kill_gain`]`(w)` to `u`, killing `w < 0` removes `kill_gain(-w)`. A state is
//!   *velocity-safe* when `u + kill_gain(w⁺) <= U` and `u - kill_gain(w⁻) >= -U`: killing the
//!   acceleration never overshoots the velocity limit.
//! - *brake up* (`L⁺`): the most negative jerk that keeps `|w| <= W` and does not make the
//!   velocity left after a kill, `F = u - kill_gain(w⁻)`, negative (or more negative, when
//!   it already is). It decelerates as hard as allowed without reversing and comes to rest.
//!   `brake down` (`L⁻`) is its mirror.
//!
//! Admissible: `|w| <= W`, velocity-safe, the highest position along `L⁺`
//! ([`highest_reach`]) `<= p_max` and the lowest along `L⁻` ([`lowest_reach`]) `>= p_min`.
//! Both laws are feedback laws, so the trajectory from the next state under a law is the
//! rest of the trajectory from this one: their reaches never grow along them. From an
//! admissible state moving up (`u > 0`, or `u = 0` and `w >= 0`) the `L⁺` step keeps
//! `F >= 0`, so `L⁻` from the next state only kills and never moves down: the next state
//! is admissible on both sides; moving down is the mirror. Hence the [`brake_step`] always
//! exists, and every admissible state has `p_min <= p <= p_max`: the invariant holds for
//! any sequence of commands.

use libm::{ceil, floor, sqrt};

/// Per-step limits of one dimension, derived once from the physical limits and `dt`.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Axis {
    /// Lowest position.
    pub lo: f64,
    /// Highest position.
    pub hi: f64,
    /// `U = V·dt`.
    pub u_max: f64,
    /// `W = A·dt²`.
    pub w_max: f64,
    /// `Q = J·dt³`.
    pub q_max: f64,
    inv_q: f64,
    half_inv_q: f64,
    /// Upper bound of the distance either braking law travels from any velocity-safe state;
    /// positions this far inside the range need no exact reach computation.
    reach: f64,
}

impl Axis {
    /// Per-step limits for step `dt` seconds; the caller has checked every limit is finite
    /// and positive and `lo <= hi`.
    pub fn new(lo: f64, hi: f64, v: f64, a: f64, j: f64, dt: f64) -> Self {
        let u_max = v * dt;
        let w_max = a * dt * dt;
        let q_max = j * dt * dt * dt;
        // Steps with positive velocity along a braking law: ramp w from +W to -W, hold -W
        // until the kill can land, the landing step, the kill; plus slack for partial steps.
        let steps = ceil(2.0 * w_max / q_max) + ceil(u_max / w_max) + ceil(w_max / q_max) + 6.0;
        Self {
            lo,
            hi,
            u_max,
            w_max,
            q_max,
            inv_q: 1.0 / q_max,
            half_inv_q: 0.5 / q_max,
            reach: u_max * steps * (1.0 + 1e-9),
        }
    }

    /// Whether `p` is far enough inside the range that no braking law can leave it.
    #[inline(always)]
    pub fn deep_inside(&self, p: f64) -> bool {
        p >= self.lo + self.reach && p <= self.hi - self.reach
    }

    /// Cheap sufficient test of velocity safety: `kill_gain(x) <= x²/(2Q)`.
    #[inline(always)]
    pub fn surely_velocity_safe(&self, u: f64, w: f64) -> bool {
        u.abs() + w * w * self.half_inv_q <= self.u_max
    }

    /// Velocity gained (or lost) while killing an acceleration of magnitude `x` at full
    /// jerk: `k·x - Q·k(k+1)/2`, `k = floor(x/Q)`. Continuous in `x`, so a `k` off by one
    /// through rounding changes nothing.
    #[inline]
    pub fn kill_gain(&self, x: f64) -> f64 {
        if x <= 0.0 {
            return 0.0;
        }
        let k = floor(x * self.inv_q);
        (k * x - self.q_max * k * (k + 1.0) * 0.5).max(0.0)
    }

    /// Inverse of `x + kill_gain(x)` for `y >= 0` (zero for `y <= 0`). Piecewise linear and
    /// continuous, so the closed form is exact up to rounding.
    pub fn gain_inverse(&self, y: f64) -> f64 {
        if y <= 0.0 {
            return 0.0;
        }
        let k = floor((sqrt(1.0 + 8.0 * y * self.inv_q) - 1.0) * 0.5).max(0.0);
        (y + self.q_max * k * (k + 1.0) * 0.5) / (k + 1.0)
    }

    /// Largest next acceleration `w'` keeping the state velocity-safe above: the largest
    /// with `u + w' + kill_gain(w'⁺) <= U`.
    pub fn accel_ceiling(&self, u: f64) -> f64 {
        let room = self.u_max - u;
        if room <= 0.0 {
            room
        } else {
            self.gain_inverse(room)
        }
    }

    /// Smallest next acceleration keeping the state velocity-safe below.
    pub fn accel_floor(&self, u: f64) -> f64 {
        -self.accel_ceiling(-u)
    }

    /// `F = u - kill_gain(w⁻)`: the velocity left once a deceleration is killed.
    #[inline]
    fn floor_velocity(&self, u: f64, w: f64) -> f64 {
        if w < 0.0 { u - self.kill_gain(-w) } else { u }
    }

    /// The jerk of the `L⁺` law (brake an upward motion without reversing it).
    pub fn brake_up_step(&self, u: f64, w: f64) -> f64 {
        let f = self.floor_velocity(u, w);
        if f >= 0.0 {
            let free = (-self.q_max).max(-self.w_max - w);
            let w1 = w + free;
            if self.floor_velocity(u + w1, w1) >= 0.0 {
                free
            } else {
                // Land exactly: the deceleration whose kill ends at zero velocity.
                (-self.gain_inverse(u) - w).clamp(free, self.q_max)
            }
        } else if w > 0.0 {
            -self.q_max.min(w)
        } else {
            self.q_max.min(-w)
        }
    }

    /// The braking law's jerk: `L⁺` when moving up, `L⁻` when moving down. From an
    /// admissible state it leads to an admissible state and, repeated, to rest.
    pub fn brake_step(&self, u: f64, w: f64) -> f64 {
        if u > 0.0 || (u == 0.0 && w >= 0.0) {
            self.brake_up_step(u, w)
        } else {
            -self.brake_up_step(-u, -w)
        }
    }

    /// Highest position reached from `(p, u, w)` along `L⁺`.
    pub fn highest_reach(&self, p: f64, u: f64, w: f64) -> f64 {
        if self.floor_velocity(u, w) >= 0.0 {
            return self.stop_position(p, u, w);
        }
        let q = self.q_max;
        if w <= 0.0 {
            // Velocity only falls: the top is where it is last positive.
            if u <= 0.0 {
                return p;
            }
            let x = -w;
            // The closed form holds before the last, partial kill step, which adds nothing.
            let last = (ceil(x * self.inv_q) - 1.0).max(0.0);
            let vel = |l: f64| u - l * x + q * l * (l + 1.0) * 0.5;
            let l = last_index(0.0, last, |l| vel(l) > 0.0);
            return p + l * u - x * l * (l + 1.0) * 0.5 + q * l * (l + 1.0) * (l + 2.0) / 6.0;
        }
        // w > 0 and u < 0: the velocity rises; if it turns upward, L⁺ brakes from there.
        if u + self.kill_gain(w) <= 0.0 {
            return p;
        }
        let steps = ceil(w * self.inv_q).max(1.0);
        let vel = |l: f64| {
            let l = l.min(steps - 1.0);
            u + l * w - q * l * (l + 1.0) * 0.5
        };
        let pos = |l: f64| {
            let m = l.min(steps - 1.0);
            let pm = p + m * u + w * m * (m + 1.0) * 0.5 - q * m * (m + 1.0) * (m + 2.0) / 6.0;
            if l > m { pm + vel(m) } else { pm }
        };
        let first_up = last_index(0.0, steps, |l| vel(l) < 0.0) + 1.0;
        let l = first_up.min(steps);
        let w_l = if l >= steps { 0.0 } else { w - l * q };
        p.max(self.stop_position(pos(l), vel(l), w_l.max(0.0)))
    }

    /// Lowest position reached from `(p, u, w)` along `L⁻`.
    pub fn lowest_reach(&self, p: f64, u: f64, w: f64) -> f64 {
        -self.highest_reach(-p, -u, -w)
    }

    /// Rest position of `L⁺` from a state with `F >= 0` (so `u >= 0`): ramp the
    /// deceleration to `-W`, hold it, and land with the kill once `F` would turn negative.
    fn stop_position(&self, p0: f64, u0: f64, w0: f64) -> f64 {
        let q = self.q_max;
        let big_w = self.w_max;
        // Steps until the free ramp reaches -W (the last one partial).
        let ramp = ceil((w0 + big_w) * self.inv_q).max(0.0);
        let on_ramp = |i: f64| {
            (
                p0 + i * u0 + w0 * i * (i + 1.0) * 0.5 - q * i * (i + 1.0) * (i + 2.0) / 6.0,
                u0 + i * w0 - q * i * (i + 1.0) * 0.5,
                w0 - i * q,
            )
        };
        let base = (ramp - 1.0).max(0.0);
        let (pb, ub, _) = on_ramp(base);
        let state = |i: f64| {
            if i < ramp {
                on_ramp(i)
            } else {
                let s = i - base;
                (
                    pb + s * ub - big_w * s * (s + 1.0) * 0.5,
                    ub - s * big_w,
                    -big_w,
                )
            }
        };
        let floor_at = |i: f64| {
            let (_, u, w) = state(i);
            self.floor_velocity(u, w)
        };
        let top_speed = u0 + self.kill_gain(w0);
        let limit = ramp + ceil(top_speed / big_w) + 2.0;
        let free_steps = last_index(0.0, limit, |i| floor_at(i) >= 0.0);
        let (p, u, _) = state(free_steps);
        // The landing step: deceleration x whose kill ends exactly at rest.
        let x = self.gain_inverse(u);
        let s = self.kill_gain(x);
        let k = floor(x * self.inv_q);
        p + s + k * s - x * k * (k + 1.0) * 0.5 + q * k * (k + 1.0) * (k + 2.0) / 6.0
    }
}

/// Largest integer `i` in `[lo, hi]` with `pred(i)`, given `pred(lo)` holds and `pred` is
/// true up to some index and false after it. Returns `lo` if nothing above it holds.
fn last_index(lo: f64, hi: f64, pred: impl Fn(f64) -> bool) -> f64 {
    if pred(hi) {
        return hi;
    }
    let (mut good, mut bad) = (lo, hi);
    // Bounded: indices are below 2^53, so 64 halvings always meet.
    for _ in 0..64 {
        if bad - good <= 1.0 {
            break;
        }
        let mid = floor((good + bad) * 0.5);
        if pred(mid) {
            good = mid;
        } else {
            bad = mid;
        }
    }
    good
}

#[cfg(test)]
mod tests {
    use super::*;

    fn axis() -> Axis {
        Axis::new(-1.0, 1.0, 1.0, 4.0, 40.0, 1.0 / 30.0)
    }

    /// Steps a law by simulation, returning the extreme positions and the final state.
    fn simulate(ax: &Axis, mut p: f64, mut u: f64, mut w: f64, up: bool) -> (f64, f64, f64, f64) {
        let (mut top, mut bottom) = (p, p);
        for _ in 0..100_000 {
            let q = if up {
                ax.brake_up_step(u, w)
            } else {
                -ax.brake_up_step(-u, -w)
            };
            assert!(q.abs() <= ax.q_max * (1.0 + 1e-12), "jerk {q}");
            w += q;
            u += w;
            p += u;
            assert!(w.abs() <= ax.w_max * (1.0 + 1e-12), "accel {w}");
            top = top.max(p);
            bottom = bottom.min(p);
            if u.abs() < 1e-15 && w.abs() < 1e-15 {
                break;
            }
        }
        (top, bottom, u, w)
    }

    #[test]
    fn kill_gain_matches_simulation() {
        let ax = axis();
        for i in 0..200 {
            let x = ax.w_max * f64::from(i) / 200.0;
            let (mut u, mut w) = (0.0, x);
            while w > 0.0 {
                w -= ax.q_max.min(w);
                u += w;
            }
            assert!((u - ax.kill_gain(x)).abs() < 1e-15, "x {x}");
            let y = x + ax.kill_gain(x);
            assert!((ax.gain_inverse(y) - x).abs() < 1e-12, "x {x}");
        }
    }

    #[test]
    fn reach_matches_simulated_braking() {
        let ax = axis();
        let n = 24;
        for iu in -n..=n {
            for iw in -n..=n {
                let u = ax.u_max * f64::from(iu) / f64::from(n);
                let w = ax.w_max * f64::from(iw) / f64::from(n);
                if !(u + ax.kill_gain(w.max(0.0)) <= ax.u_max
                    && u - ax.kill_gain((-w).max(0.0)) >= -ax.u_max)
                {
                    continue;
                }
                let (top, _, _, _) = simulate(&ax, 0.0, u, w, true);
                let reach = ax.highest_reach(0.0, u, w);
                assert!((top - reach).abs() < 1e-12, "u {u} w {w}: {top} vs {reach}");
                assert!(reach <= ax.reach, "reach bound");
                let (_, bottom, _, _) = simulate(&ax, 0.0, u, w, false);
                assert!((bottom - ax.lowest_reach(0.0, u, w)).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn brake_up_ends_at_rest_without_reversing() {
        let ax = axis();
        let (top, bottom, u, w) = simulate(&ax, 0.0, ax.u_max, 0.0, true);
        assert!(bottom >= 0.0 && top > 0.0);
        assert!(u.abs() < 1e-15 && w.abs() < 1e-15);
    }
}
