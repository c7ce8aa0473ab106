//! The limiter as it was before its closed forms, kept as the reference that the tests and
//! benchmarks compare [`crate::Limiter`] with (feature `reference`; never in a firmware).
//!
//! Same semantics, searched instead of solved: a braking reach bisects over the steps of
//! its profile for each count, and a jerk at the edge of the no-overshoot or the
//! admissible set is found by 24 bisection steps, each evaluating a reach. Its cost
//! therefore grows with the length of the braking profile and with the size of the error
//! against the command; the limiter's does not.

use crate::braking::Axis;
use crate::limiter::{Clamp, Limiter, count_clamp};
use libm::{ceil, floor};
use protocol::{Action, ClampCounts};

/// Bisection steps for the edge of the position constraint: the jerk found is within
/// `2·Q / 2^24` of the exact edge.
pub const BISECTION_STEPS: u32 = 24;

/// A [`Limiter`] stepped by the reference algorithm. Its state is a plain limiter's, so the
/// two can be started from the same state and compared step by step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReferenceLimiter<const D: usize>(pub Limiter<D>);

impl<const D: usize> ReferenceLimiter<D> {
    /// Steps every dimension toward `command` as the reference limiter, like
    /// [`Limiter::step`].
    pub fn step(&mut self, command: &Action<D>, issued: &mut Action<D>, clamps: &mut ClampCounts) {
        let (axes, s) = self.0.parts_mut();
        let dims = axes
            .iter()
            .zip(s.p.iter_mut().zip(s.u.iter_mut().zip(s.w.iter_mut())))
            .zip(s.cmd_p.iter_mut().zip(s.cmd_u.iter_mut()))
            .zip(command.0.iter().zip(issued.0.iter_mut()));
        for (((axis, (p, (u, w))), path), (&cmd, out)) in dims {
            if let Some(kind) = step_axis(axis, (p, u, w), path, f64::from(cmd)) {
                count_clamp(clamps, kind);
            }
            *out = *p as f32;
        }
    }

    /// Whether the state is admissible by the reference's reaches, to a relative `tol`.
    pub fn is_admissible(&self, tol: f64) -> bool {
        self.0.is_admissible_by(tol, highest_reach, lowest_reach)
    }
}

/// Highest position reached from `(p, u, w)` along `L⁺`, by bisection over step counts.
pub fn highest_reach(ax: &Axis, p: f64, u: f64, w: f64) -> f64 {
    if ax.floor_velocity(u, w) >= 0.0 {
        return stop_position(ax, p, u, w);
    }
    let q = ax.q_max;
    if w <= 0.0 {
        if u <= 0.0 {
            return p;
        }
        let x = -w;
        let last = (ceil(x * ax.inv_q()) - 1.0).max(0.0);
        let vel = |l: f64| u - l * x + q * l * (l + 1.0) * 0.5;
        let l = last_index(0.0, last, |l| vel(l) > 0.0);
        return p + l * u - x * l * (l + 1.0) * 0.5 + q * l * (l + 1.0) * (l + 2.0) / 6.0;
    }
    if u + ax.kill_gain(w) <= 0.0 {
        return p;
    }
    let steps = ceil(w * ax.inv_q()).max(1.0);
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
    p.max(stop_position(ax, pos(l), vel(l), w_l.max(0.0)))
}

/// Lowest position reached from `(p, u, w)` along `L⁻`.
pub fn lowest_reach(ax: &Axis, p: f64, u: f64, w: f64) -> f64 {
    -highest_reach(ax, -p, -u, -w)
}

fn stop_position(ax: &Axis, p0: f64, u0: f64, w0: f64) -> f64 {
    let q = ax.q_max;
    let big_w = ax.w_max;
    let ramp = ceil((w0 + big_w) * ax.inv_q()).max(0.0);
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
        ax.floor_velocity(u, w)
    };
    let top_speed = u0 + ax.kill_gain(w0);
    let limit = ramp + ceil(top_speed / big_w) + 2.0;
    let free_steps = last_index(0.0, limit, |i| floor_at(i) >= 0.0);
    let (p, u, _) = state(free_steps);
    let x = ax.gain_inverse(u);
    let s = ax.kill_gain(x);
    let k = floor(x * ax.inv_q());
    p + s + k * s - x * k * (k + 1.0) * 0.5 + q * k * (k + 1.0) * (k + 2.0) / 6.0
}

/// Largest integer `i` in `[lo, hi]` with `pred(i)`, given `pred(lo)` holds and `pred` is
/// true up to some index and false after it. Returns `lo` if nothing above it holds.
fn last_index(lo: f64, hi: f64, pred: impl Fn(f64) -> bool) -> f64 {
    if pred(hi) {
        return hi;
    }
    let (mut good, mut bad) = (lo, hi);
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

#[inline(always)]
fn apply(p: &mut f64, u: &mut f64, w: &mut f64, q: f64) {
    let p1 = *p + *u + *w + q;
    set_position(p, u, w, p1);
}

#[inline(always)]
fn set_position(p: &mut f64, u: &mut f64, w: &mut f64, p1: f64) {
    let u1 = p1 - *p;
    *w = u1 - *u;
    *u = u1;
    *p = p1;
}

/// One step of one dimension toward `target` (the reference's `step_axis`).
fn step_axis(
    ax: &Axis,
    (p, u, w): (&mut f64, &mut f64, &mut f64),
    (cmd_p, cmd_u): (&mut f64, &mut f64),
    target: f64,
) -> Option<Clamp> {
    let q = target - (*p + *u + *w);
    let w1 = *w + q;
    let u1 = *u + w1;
    let path_u = target - *cmd_p;
    let path_w = path_u - *cmd_u;
    *cmd_p = target;
    *cmd_u = path_u;
    if q.abs() <= ax.q_max
        && w1.abs() <= ax.w_max
        && ax.surely_velocity_safe(u1, w1)
        && ax.deep_inside(target)
    {
        set_position(p, u, w, target);
        return None;
    }
    let clamp = step_axis_slow(ax, (p, u, w), target, (path_u, path_w));
    if !target.is_finite() {
        *cmd_p = *p;
        *cmd_u = *u;
    }
    clamp
}

fn step_axis_slow(
    ax: &Axis,
    (p, u, w): (&mut f64, &mut f64, &mut f64),
    target: f64,
    (path_u, path_w): (f64, f64),
) -> Option<Clamp> {
    let (p0, u0, w0) = (*p, *u, *w);
    let safe = ax.brake_step(u0, w0);
    if !target.is_finite() {
        apply(p, u, w, safe);
        return Some(Clamp::Position);
    }
    let base = p0 + u0 + w0;
    let wanted = target - base;
    let mut lo = (-ax.q_max, Clamp::Jerk);
    let mut hi = (ax.q_max, Clamp::Jerk);
    let mut raise = |bound: f64, kind: Clamp| {
        if bound > lo.0 {
            lo = (bound, kind);
        }
    };
    raise(-ax.w_max - w0, Clamp::Acceleration);
    raise(ax.accel_floor(u0) - w0, Clamp::Velocity);
    raise(ax.lo - base, Clamp::Position);
    let mut lower = |bound: f64, kind: Clamp| {
        if bound < hi.0 {
            hi = (bound, kind);
        }
    };
    lower(ax.w_max - w0, Clamp::Acceleration);
    lower(ax.accel_ceiling(u0) - w0, Clamp::Velocity);
    lower(ax.hi - base, Clamp::Position);

    if lo.0.partial_cmp(&hi.0).is_none_or(|o| o.is_gt()) {
        apply(p, u, w, safe);
        return Some(Clamp::Position);
    }
    let error = |x: f64| {
        let w1 = w0 + x;
        let u1 = u0 + w1;
        (x - wanted, u1 - path_u, w1 - path_w)
    };
    let (q, clamp) = if wanted < lo.0 {
        let no_overshoot = |x: f64| {
            let (ep, eu, ew) = error(x);
            lowest_reach(ax, ep, eu, ew) >= 0.0
        };
        (first_true_from(lo.0, hi.0, no_overshoot), Some(lo.1))
    } else if wanted > hi.0 {
        let no_overshoot = |x: f64| {
            let (ep, eu, ew) = error(x);
            highest_reach(ax, ep, eu, ew) <= 0.0
        };
        (first_true_from(hi.0, lo.0, no_overshoot), Some(hi.1))
    } else {
        (wanted, None)
    };
    if can_brake_inside(ax, p0, u0, w0, q) {
        match clamp {
            None => set_position(p, u, w, target),
            Some(_) => apply(p, u, w, q),
        }
        return clamp;
    }
    let (mut good, mut bad) = (safe, q);
    for _ in 0..BISECTION_STEPS {
        let mid = 0.5 * (good + bad);
        if can_brake_inside(ax, p0, u0, w0, mid) {
            good = mid;
        } else {
            bad = mid;
        }
    }
    apply(p, u, w, good);
    Some(Clamp::Position)
}

fn first_true_from(near: f64, far: f64, ok: impl Fn(f64) -> bool) -> f64 {
    if ok(near) {
        return near;
    }
    if !ok(far) {
        return far;
    }
    let (mut bad, mut good) = (near, far);
    for _ in 0..BISECTION_STEPS {
        let mid = 0.5 * (good + bad);
        if ok(mid) {
            good = mid;
        } else {
            bad = mid;
        }
    }
    good
}

fn can_brake_inside(ax: &Axis, p: f64, u: f64, w: f64, q: f64) -> bool {
    let w1 = w + q;
    let u1 = u + w1;
    let p1 = p + u1;
    ax.deep_inside(p1)
        || (highest_reach(ax, p1, u1, w1) <= ax.hi && lowest_reach(ax, p1, u1, w1) >= ax.lo)
}
