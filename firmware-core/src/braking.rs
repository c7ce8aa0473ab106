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

//! # Closed forms
//!
//! Each braking law is a run of full-jerk steps, held accelerations and one landing step,
//! so its reach is a sum of arithmetic series: closed in form once the step counts are
//! known. Each count is the last index at which a quadratic (or linear) expression in the
//! index keeps its sign; it is computed from the root of that expression, then checked
//! against the exact step-by-step predicate and corrected by one step either way
//! ([`settle`]), which absorbs the rounding of the root. No loop depends on the state: a
//! reach costs the same few dozen operations from any state.
//!
//! With its counts fixed, a reach is *affine* in the state, and the state after a jerk `x`
//! is `(p + u + w + x, u + w + x, w + x)`: along the jerks of one step, a reach is
//! piecewise affine in `x`, with a kink wherever a count changes. [`Sloped`] carries that
//! slope through the same code, so that the limiter can solve for the jerk at which a reach
//! meets a bound by Newton steps, which land exactly once they are on the right piece.

use crate::fmath::{ceil, floor, sqrt_estimate};
use core::ops::{Add, Div, Mul, Neg, Sub};

/// A quantity affine in the jerk being chosen, with counts held fixed: `f64` for the value
/// alone, [`Sloped`] for the value and its derivative.
pub(crate) trait Affine:
    Copy
    + Add<Output = Self>
    + Sub<Output = Self>
    + Neg<Output = Self>
    + Mul<f64, Output = Self>
    + Div<f64, Output = Self>
{
    /// The value.
    fn value(self) -> f64;
    /// A constant (slope zero).
    fn constant(x: f64) -> Self;
    /// A quantity moving one for one with the jerk.
    fn along(x: f64) -> Self;
}

impl Affine for f64 {
    #[inline(always)]
    fn value(self) -> f64 {
        self
    }
    #[inline(always)]
    fn constant(x: f64) -> Self {
        x
    }
    #[inline(always)]
    fn along(x: f64) -> Self {
        x
    }
}

/// A value with its derivative with respect to the jerk of the step (forward mode).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Sloped {
    /// The value.
    pub value: f64,
    /// Its derivative with respect to the jerk.
    pub slope: f64,
}

impl Add for Sloped {
    type Output = Self;
    #[inline(always)]
    fn add(self, o: Self) -> Self {
        Self {
            value: self.value + o.value,
            slope: self.slope + o.slope,
        }
    }
}

impl Sub for Sloped {
    type Output = Self;
    #[inline(always)]
    fn sub(self, o: Self) -> Self {
        Self {
            value: self.value - o.value,
            slope: self.slope - o.slope,
        }
    }
}

impl Neg for Sloped {
    type Output = Self;
    #[inline(always)]
    fn neg(self) -> Self {
        Self {
            value: -self.value,
            slope: -self.slope,
        }
    }
}

impl Mul<f64> for Sloped {
    type Output = Self;
    #[inline(always)]
    fn mul(self, k: f64) -> Self {
        Self {
            value: self.value * k,
            slope: self.slope * k,
        }
    }
}

impl Div<f64> for Sloped {
    type Output = Self;
    #[inline(always)]
    fn div(self, k: f64) -> Self {
        Self {
            value: self.value / k,
            slope: self.slope / k,
        }
    }
}

impl Affine for Sloped {
    #[inline(always)]
    fn value(self) -> f64 {
        self.value
    }
    #[inline(always)]
    fn constant(x: f64) -> Self {
        Self {
            value: x,
            slope: 0.0,
        }
    }
    #[inline(always)]
    fn along(x: f64) -> Self {
        Self {
            value: x,
            slope: 1.0,
        }
    }
}

/// Whichever of `a`, `b` has the larger value (`a` on a tie).
#[inline(always)]
fn larger<T: Affine>(a: T, b: T) -> T {
    if b.value() > a.value() { b } else { a }
}

/// `n(n+1)/2`.
#[inline(always)]
fn tri(n: f64) -> f64 {
    n * (n + 1.0) * 0.5
}

/// `n(n+1)(n+2)/6`.
#[inline(always)]
fn tet(n: f64) -> f64 {
    n * (n + 1.0) * (n + 2.0) * (1.0 / 6.0)
}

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
    inv_w: f64,
    /// `kill_gain(W)`.
    kill_w: f64,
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
        let mut axis = Self {
            lo,
            hi,
            u_max,
            w_max,
            q_max,
            inv_q: 1.0 / q_max,
            half_inv_q: 0.5 / q_max,
            inv_w: 1.0 / w_max,
            kill_w: 0.0,
            reach: u_max * steps * (1.0 + 1e-9),
        };
        axis.kill_w = axis.kill_gain(w_max);
        axis
    }

    /// `1/Q`.
    #[cfg(any(test, feature = "reference"))]
    pub(crate) fn inv_q(&self) -> f64 {
        self.inv_q
    }

    /// `1/2Q`.
    #[inline(always)]
    pub(crate) fn half_inv_q(&self) -> f64 {
        self.half_inv_q
    }

    /// The bound on the distance a braking law travels (see [`Self::deep_inside`]).
    pub(crate) fn reach(&self) -> f64 {
        self.reach
    }

    /// Whether `p` is far enough inside the range that no braking law can leave it.
    #[inline(always)]
    pub fn deep_inside(&self, p: f64) -> bool {
        self.deep_below_top(p) && self.deep_above_bottom(p)
    }

    /// Whether no braking law from `p` can pass the top of the range.
    #[inline(always)]
    pub fn deep_below_top(&self, p: f64) -> bool {
        p <= self.hi - self.reach
    }

    /// Whether no braking law from `p` can pass the bottom of the range.
    #[inline(always)]
    pub fn deep_above_bottom(&self, p: f64) -> bool {
        p >= self.lo + self.reach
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
        self.kill_gain_of(x)
    }

    #[inline(always)]
    fn kill_gain_of<T: Affine>(&self, x: T) -> T {
        let xv = x.value();
        if xv <= 0.0 {
            return T::constant(0.0);
        }
        let k = floor(xv * self.inv_q);
        let gain = x * k - T::constant(self.q_max * k * (k + 1.0) * 0.5);
        if gain.value() < 0.0 {
            T::constant(0.0)
        } else {
            gain
        }
    }

    /// Inverse of `x + kill_gain(x)` for `y >= 0` (zero for `y <= 0`). Piecewise linear and
    /// continuous, so the closed form is exact up to rounding.
    pub fn gain_inverse(&self, y: f64) -> f64 {
        self.gain_inverse_of(y)
    }

    #[inline(always)]
    fn gain_inverse_of<T: Affine>(&self, y: T) -> T {
        let yv = y.value();
        if yv <= 0.0 {
            return T::constant(0.0);
        }
        // Piece k holds y in [Q·tri(k), Q·tri(k+1)); the root gives k up to rounding, and
        // since the function is concave, a piece's line extended past it lies above it:
        // the check makes sure the piece really holds y.
        let t = yv * self.inv_q;
        let mut k = floor((sqrt_estimate(1.0 + 8.0 * yv * self.inv_q) - 1.0) * 0.5).max(0.0);
        if k > 0.0 && tri(k) > t {
            k -= 1.0;
        } else if tri(k + 1.0) <= t {
            k += 1.0;
        }
        (y + T::constant(self.q_max * k * (k + 1.0) * 0.5)) / (k + 1.0)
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
    pub(crate) fn floor_velocity(&self, u: f64, w: f64) -> f64 {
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
        self.reach_up(p, u, w)
    }

    /// Lowest position reached from `(p, u, w)` along `L⁻`.
    pub fn lowest_reach(&self, p: f64, u: f64, w: f64) -> f64 {
        -self.reach_up(-p, -u, -w)
    }

    /// [`Self::highest_reach`] for a value or a value with its slope.
    pub(crate) fn reach_up<T: Affine>(&self, p: T, u: T, w: T) -> T {
        let (uv, wv) = (u.value(), w.value());
        if uv < 0.0 && wv <= 0.0 {
            // Moving down and not turning: the top is where it is (the case below, early).
            return p;
        }
        if self.floor_velocity(uv, wv) >= 0.0 {
            return self.stop_position(p, u, w);
        }
        let q = self.q_max;
        if wv <= 0.0 {
            // Velocity only falls: the top is where it is last positive.
            if uv <= 0.0 {
                return p;
            }
            let x = -w;
            let xv = -wv;
            // The closed form holds before the last, partial kill step, which adds nothing.
            let last = (ceil(xv * self.inv_q) - 1.0).max(0.0);
            // vel(l) = Q/2·l² - (x - Q/2)·l + u falls over [0, last]; it is positive
            // before its smaller root 2u / (b + √(b² - 2Qu)), b = x - Q/2.
            let vel = |l: f64| uv - l * xv + q * tri(l);
            let b = xv - 0.5 * q;
            let disc = b * b - 2.0 * q * uv;
            let guess = if disc < 0.0 {
                last
            } else {
                ceil(2.0 * uv / (b + sqrt_estimate(disc))) - 1.0
            };
            let l = settle(guess, last, |l| vel(l) > 0.0);
            return p + u * l - x * tri(l) + T::constant(q * tet(l));
        }
        // w > 0 and u < 0: the velocity rises; if it turns upward, L⁺ brakes from there.
        if uv + self.kill_gain(wv) <= 0.0 {
            return p;
        }
        let steps = ceil(wv * self.inv_q).max(1.0);
        let vel = |l: f64| {
            let l = l.min(steps - 1.0);
            uv + l * wv - q * tri(l)
        };
        // vel(l) = u + (w - Q/2)·l - Q/2·l² rises from u < 0; it is negative before its
        // smaller root -2u / (b + √(b² + 2Qu)), b = w - Q/2 (> 0 here: w >= Q).
        let b = wv - 0.5 * q;
        let disc = b * b + 2.0 * q * uv;
        let guess = if disc < 0.0 {
            steps
        } else {
            ceil(-2.0 * uv / (b + sqrt_estimate(disc))) - 1.0
        };
        let l = (settle(guess, steps, |l| vel(l) < 0.0) + 1.0).min(steps);
        let m = l.min(steps - 1.0);
        let pm = p + u * m + w * tri(m) - T::constant(q * tet(m));
        let um = u + w * m - T::constant(q * tri(m));
        let pl = if l > m { pm + um } else { pm };
        let wl = if l >= steps {
            T::constant(0.0)
        } else {
            w - T::constant(l * q)
        };
        let wl = if wl.value() < 0.0 {
            T::constant(0.0)
        } else {
            wl
        };
        larger(p, self.stop_position(pl, um, wl))
    }

    /// Rest position of `L⁺` from a state with `F >= 0` (so `u >= 0`): ramp the
    /// deceleration to `-W`, hold it, and land with the kill once `F` would turn negative.
    fn stop_position<T: Affine>(&self, p0: T, u0: T, w0: T) -> T {
        let q = self.q_max;
        let big_w = self.w_max;
        let (uv, wv) = (u0.value(), w0.value());
        // Steps until the free ramp reaches -W (the last one partial).
        let ramp = ceil((wv + big_w) * self.inv_q).max(0.0);
        let base = (ramp - 1.0).max(0.0);
        let ub = uv + base * wv - q * tri(base);
        // On the ramp, F = u_i >= 0 while w_i >= 0; after that, with c = ceil(w/Q), killing
        // w_i takes k = i - c full steps, so F is A + 2w·i - Q·i², A = u - c·w + Q·c(c-1)/2:
        // falling, >= 0 up to its larger root. On the hold, F = u_b - s·W - kill_gain(W)
        // after s = i - base steps.
        let c = ceil(wv * self.inv_q);
        let a = uv - c * wv + q * c * (c - 1.0) * 0.5;
        let floor_at = |i: f64| {
            if i >= ramp {
                ub - (i - base) * big_w - self.kill_w
            } else if i < c {
                uv + i * wv - q * tri(i)
            } else {
                a + (2.0 * wv - q * i) * i
            }
        };
        let top_speed = uv + self.kill_gain(wv);
        let limit = ramp + ceil(top_speed * self.inv_w) + 2.0;
        let disc = wv * wv + q * a;
        let on_ramp = if disc >= 0.0 {
            floor((wv + sqrt_estimate(disc)) * self.inv_q).max(c - 1.0)
        } else {
            c - 1.0
        };
        let guess = if ramp >= 1.0 && on_ramp < ramp - 1.0 {
            on_ramp
        } else {
            (base + floor((ub - self.kill_w) * self.inv_w)).max(ramp - 1.0)
        };
        let free = settle(guess, limit, |i| floor_at(i) >= 0.0);
        // The state after the free steps, with the slopes of p0, u0, w0.
        let (p, u) = if free < ramp {
            (
                p0 + u0 * free + w0 * tri(free) - T::constant(q * tet(free)),
                u0 + w0 * free - T::constant(q * tri(free)),
            )
        } else {
            let pb = p0 + u0 * base + w0 * tri(base) - T::constant(q * tet(base));
            let ub = u0 + w0 * base - T::constant(q * tri(base));
            let s = free - base;
            (
                pb + ub * s - T::constant(big_w * tri(s)),
                ub - T::constant(s * big_w),
            )
        };
        // The landing step: deceleration x whose kill ends exactly at rest.
        let x = self.gain_inverse_of(u);
        let xv = x.value();
        let k = floor(xv * self.inv_q);
        // kill_gain(x), its count k shared with the kill's positions.
        let s = if xv <= 0.0 {
            T::constant(0.0)
        } else {
            let gain = x * k - T::constant(q * k * (k + 1.0) * 0.5);
            if gain.value() < 0.0 {
                T::constant(0.0)
            } else {
                gain
            }
        };
        p + s + s * k - x * tri(k) + T::constant(q * tet(k))
    }
}

/// The largest integer `i` in `[0, hi]` with `pred(i)`, for `pred(0)` true and `pred` true
/// up to some index and false after it, from `guess`, a closed form within one of it up
/// to rounding: one check, and one correcting step either way.
#[inline(always)]
fn settle(guess: f64, hi: f64, pred: impl Fn(f64) -> bool) -> f64 {
    let mut i = if guess >= 0.0 { guess.min(hi) } else { 0.0 };
    if i > 0.0 && !pred(i) {
        i -= 1.0;
    } else if i < hi && pred(i + 1.0) {
        i += 1.0;
    }
    i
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
