//! The smoothness limiter next to the bus: position range, |velocity|, |acceleration| and
//! |jerk| per dimension, provably kept for any command sequence.
//!
//! # Semantics
//!
//! Discrete time with step `dt = 1 / rate`. For issued positions `x_t` the limiter keeps
//! `v_t = (x_t - x_{t-1}) / dt`, `a_t = (v_t - v_{t-1}) / dt`, `j_t = (a_t - a_{t-1}) / dt`
//! within `protocol::Limits` and `x_t` within `[position_min, position_max]`; before the
//! first step the dimension is at rest at its initial position (`v = a = 0`).
//!
//! Each step issues a feasible position, where feasible means: the next state obeys every
//! limit *and* is admissible (see [`crate::braking`]): from it a jerk-limited braking
//! profile stops inside the position range without breaking the velocity or acceleration
//! limit. The next position is affine in the jerk chosen, so positions are chosen as jerks:
//! the jerk, acceleration and velocity constraints form an interval solved in closed form;
//! the position constraint (the braking reach) is monotone in the jerk.
//!
//! - A command that is already feasible is issued bitwise unchanged and counts no clamp.
//! - Otherwise the jerk is taken at the interval's end nearest the command, except that it
//!   backs off (bisection) as far as needed not to overshoot the command path: the error
//!   against the command (which is assumed to keep its current velocity and acceleration)
//!   must be able to brake to zero without crossing it. The plain closest position would
//!   ring around a moving command for ever after a transient; this converges onto it.
//! - If that jerk leaves the admissible set, the admissible jerk nearest it is found by
//!   bisection toward the braking step, which is always admissible (a position clamp).
//!
//! The trajectory is computed in `f64`, so the limits hold on it to `f64` rounding; each
//! issued `f32` is the nearest rounding of its `f64` position (half an `f32` ulp).
//!
//! A non-finite command (the executor never passes one: chunks are checked on arrival) is
//! replaced by the braking step and counted as a position clamp.

use crate::braking::Axis;
use protocol::{Action, ClampCounts, Limits};

/// Bisection steps for the edge of the position constraint: the jerk found is within
/// `2·Q / 2^24` of the exact edge, far below any actuator's resolution.
const BISECTION_STEPS: u32 = 24;

/// Which limit changed a command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Clamp {
    /// The position range, directly or through the braking reach.
    Position,
    /// The velocity limit (including room to kill the acceleration).
    Velocity,
    /// The acceleration limit.
    Acceleration,
    /// The jerk limit.
    Jerk,
}

/// Adds one clamp of `kind` to `counts`, saturating.
pub fn count_clamp(counts: &mut ClampCounts, kind: Clamp) {
    let slot = match kind {
        Clamp::Position => &mut counts.position,
        Clamp::Velocity => &mut counts.velocity,
        Clamp::Acceleration => &mut counts.acceleration,
        Clamp::Jerk => &mut counts.jerk,
    };
    *slot = slot.saturating_add(1);
}

/// Adds `more` to `counts`, saturating.
pub fn add_clamps(counts: &mut ClampCounts, more: &ClampCounts) {
    counts.position = counts.position.saturating_add(more.position);
    counts.velocity = counts.velocity.saturating_add(more.velocity);
    counts.acceleration = counts.acceleration.saturating_add(more.acceleration);
    counts.jerk = counts.jerk.saturating_add(more.jerk);
}

/// Why a set of limits (or an initial position) cannot be enforced.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum LimitsError {
    /// A limit of this dimension is NaN or infinite.
    NonFinite(usize),
    /// `position_min > position_max` in this dimension.
    EmptyRange(usize),
    /// A velocity, acceleration or jerk limit of this dimension is not positive.
    NotPositive(usize),
    /// The rate is not a finite positive number.
    Rate,
    /// The initial position of this dimension is not finite or outside its range.
    InitialPosition(usize),
}

/// Kinematic state of one dimension in physical units.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Kinematics {
    /// Position.
    pub position: f64,
    /// Velocity, units per second.
    pub velocity: f64,
    /// Acceleration, units per second².
    pub acceleration: f64,
}

/// The per-dimension state `(p, u, w)` in per-step units; copied to replay a window.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct KinState<const D: usize> {
    p: [f64; D],
    u: [f64; D],
    w: [f64; D],
    /// The last command and its per-step velocity: the path being tracked.
    cmd_p: [f64; D],
    cmd_u: [f64; D],
}

/// The limiter of `D` dimensions at one rate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limiter<const D: usize> {
    axes: [Axis; D],
    state: KinState<D>,
    dt: f64,
}

impl<const D: usize> Limiter<D> {
    /// A limiter at `rate_hz` steps per second, at rest at `initial`. Checks every limit
    /// once; nothing after this can fail.
    pub fn new(limits: &Limits<D>, rate_hz: f64, initial: &Action<D>) -> Result<Self, LimitsError> {
        Self::with_slack(limits, rate_hz, initial, (0.0, 0.0))
    }

    /// As [`Self::new`] with the rate limits widened by the relative `rate_slack` and the
    /// range by `range_slack·(1 + |bound|)` (the servo stage uses tiny ones, so that the
    /// rounding of an exactly feasible interpolation is not a clamp).
    pub(crate) fn with_slack(
        limits: &Limits<D>,
        rate_hz: f64,
        initial: &Action<D>,
        (rate_slack, range_slack): (f64, f64),
    ) -> Result<Self, LimitsError> {
        if !(rate_hz.is_finite() && rate_hz > 0.0) {
            return Err(LimitsError::Rate);
        }
        let dt = 1.0 / rate_hz;
        let mut axes = [Axis::new(0.0, 0.0, 1.0, 1.0, 1.0, dt); D];
        let mut p = [0.0; D];
        let fields = limits
            .position_min
            .0
            .iter()
            .zip(&limits.position_max.0)
            .zip(&limits.velocity_max.0)
            .zip(&limits.acceleration_max.0)
            .zip(&limits.jerk_max.0)
            .zip(&initial.0);
        for (dim, ((((((&lo, &hi), &v), &a), &j), &x0), (axis, p0))) in
            fields.zip(axes.iter_mut().zip(p.iter_mut())).enumerate()
        {
            let all = [lo, hi, v, a, j];
            if !all.iter().all(|x| x.is_finite()) {
                return Err(LimitsError::NonFinite(dim));
            }
            if lo > hi {
                return Err(LimitsError::EmptyRange(dim));
            }
            if !(v > 0.0 && a > 0.0 && j > 0.0) {
                return Err(LimitsError::NotPositive(dim));
            }
            if !(x0.is_finite() && x0 >= lo && x0 <= hi) {
                return Err(LimitsError::InitialPosition(dim));
            }
            let widen = 1.0 + rate_slack;
            let (lo, hi) = (f64::from(lo), f64::from(hi));
            let span = range_slack * (1.0 + lo.abs().max(hi.abs()));
            *axis = Axis::new(
                lo - span,
                hi + span,
                f64::from(v) * widen,
                f64::from(a) * widen,
                f64::from(j) * widen,
                dt,
            );
            *p0 = f64::from(x0);
        }
        Ok(Self {
            axes,
            state: KinState {
                p,
                u: [0.0; D],
                w: [0.0; D],
                cmd_p: p,
                cmd_u: [0.0; D],
            },
            dt,
        })
    }

    /// The step in seconds.
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// Steps every dimension toward `command`, writes the issued positions to `issued` and
    /// counts the clamps into `clamps`.
    #[inline]
    pub fn step(&mut self, command: &Action<D>, issued: &mut Action<D>, clamps: &mut ClampCounts) {
        let s = &mut self.state;
        let dims = self
            .axes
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

    /// Steps every dimension toward `f64` targets (the servo stage's interpolation).
    #[inline]
    pub fn step_f64(&mut self, targets: &[f64; D], clamps: &mut ClampCounts) {
        let s = &mut self.state;
        let dims = self
            .axes
            .iter()
            .zip(s.p.iter_mut().zip(s.u.iter_mut().zip(s.w.iter_mut())))
            .zip(s.cmd_p.iter_mut().zip(s.cmd_u.iter_mut()))
            .zip(targets);
        for (((axis, (p, (u, w))), path), &target) in dims {
            if let Some(kind) = step_axis(axis, (p, u, w), path, target) {
                count_clamp(clamps, kind);
            }
        }
    }

    /// One step of the braking law on every dimension: decelerates inside the limits and
    /// comes to rest (then holds). Counts no clamp: it is no one's command.
    pub fn brake(&mut self) {
        let s = &mut self.state;
        let dims = self
            .axes
            .iter()
            .zip(s.p.iter_mut().zip(s.u.iter_mut().zip(s.w.iter_mut())))
            .zip(s.cmd_p.iter_mut().zip(s.cmd_u.iter_mut()));
        for ((axis, (p, (u, w))), (cmd_p, cmd_u)) in dims {
            apply(p, u, w, axis.brake_step(*u, *w));
            // The path to track next starts from where the brake left the dimension.
            *cmd_p = *p;
            *cmd_u = *u;
        }
    }

    /// The positions of the last step (`f64`, before rounding to the issued `f32`).
    pub fn positions(&self) -> &[f64; D] {
        &self.state.p
    }

    /// The last issued positions, rounded to `f32`.
    pub fn issued(&self) -> Action<D> {
        let mut out = Action([0.0; D]);
        for (o, &p) in out.0.iter_mut().zip(&self.state.p) {
            *o = p as f32;
        }
        out
    }

    /// Kinematic state of dimension `dim` in physical units, `None` past `D`.
    pub fn kinematics(&self, dim: usize) -> Option<Kinematics> {
        let p = *self.state.p.get(dim)?;
        let u = *self.state.u.get(dim)?;
        let w = *self.state.w.get(dim)?;
        Some(Kinematics {
            position: p,
            velocity: u / self.dt,
            acceleration: w / (self.dt * self.dt),
        })
    }

    /// Whether every dimension is at rest.
    pub fn at_rest(&self) -> bool {
        self.state.u.iter().chain(&self.state.w).all(|&x| x == 0.0)
    }

    /// Whether the current state is admissible (inside every limit and able to brake
    /// inside the range), to a relative tolerance `tol` for rounding.
    pub fn is_admissible(&self, tol: f64) -> bool {
        let s = &self.state;
        self.axes
            .iter()
            .zip(s.p.iter().zip(s.u.iter().zip(&s.w)))
            .all(|(ax, (&p, (&u, &w)))| {
                let span = tol * (1.0 + ax.hi.abs().max(ax.lo.abs()));
                w.abs() <= ax.w_max * (1.0 + tol)
                    && u + ax.kill_gain(w.max(0.0)) <= ax.u_max * (1.0 + tol)
                    && u - ax.kill_gain((-w).max(0.0)) >= -ax.u_max * (1.0 + tol)
                    && ax.highest_reach(p, u, w) <= ax.hi + span
                    && ax.lowest_reach(p, u, w) >= ax.lo - span
            })
    }

    pub(crate) fn snapshot(&self) -> KinState<D> {
        self.state
    }

    pub(crate) fn restore(&mut self, state: &KinState<D>) {
        self.state = *state;
    }
}

#[inline(always)]
fn apply(p: &mut f64, u: &mut f64, w: &mut f64, q: f64) {
    let p1 = *p + *u + *w + q;
    set_position(p, u, w, p1);
}

/// Moves to `p1`, redefining `u` and `w` as the differences of the positions.
#[inline(always)]
fn set_position(p: &mut f64, u: &mut f64, w: &mut f64, p1: f64) {
    let u1 = p1 - *p;
    *w = u1 - *u;
    *u = u1;
    *p = p1;
}

/// One step of one dimension toward `target`; the clamp that changed it, if any.
/// `path` is the last command and its per-step velocity, updated here.
#[inline(always)]
fn step_axis(
    ax: &Axis,
    (p, u, w): (&mut f64, &mut f64, &mut f64),
    (cmd_p, cmd_u): (&mut f64, &mut f64),
    target: f64,
) -> Option<Clamp> {
    let q = target - (*p + *u + *w);
    let w1 = *w + q;
    let u1 = *u + w1;
    // The command's own velocity and acceleration at this step.
    let path_u = target - *cmd_p;
    let path_w = path_u - *cmd_u;
    *cmd_p = target;
    *cmd_u = path_u;
    // Fast path: every limit holds with room to brake anywhere in the range.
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

#[inline(never)]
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

    // The interval of jerks meeting the jerk, acceleration, velocity and range limits,
    // with the limit that sets each end.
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
        // Empty only through rounding at the edge of the admissible set: brake.
        apply(p, u, w, safe);
        return Some(Clamp::Position);
    }
    // Relative to the command: where the dimension ends up after jerk `x`, as an error
    // state against the command path (assumed to go on with its current acceleration).
    let error = |x: f64| {
        let w1 = w0 + x;
        let u1 = u0 + w1;
        (x - wanted, u1 - path_u, w1 - path_w)
    };
    let (q, clamp) = if wanted < lo.0 {
        // Above the command and held back: the jerk nearest it that will not overshoot
        // below it (the closest one would ring around a moving command).
        let no_overshoot = |x: f64| {
            let (ep, eu, ew) = error(x);
            ax.lowest_reach(ep, eu, ew) >= 0.0
        };
        (first_true_from(lo.0, hi.0, no_overshoot), Some(lo.1))
    } else if wanted > hi.0 {
        let no_overshoot = |x: f64| {
            let (ep, eu, ew) = error(x);
            ax.highest_reach(ep, eu, ew) <= 0.0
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
    // Bisect toward the braking step for the admissible jerk closest to the command.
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

/// The point nearest `near` on the segment to `far` where `ok` holds, for `ok` false near
/// `near` and true from some point on (`far` itself when `ok` holds nowhere).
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

/// Whether jerk `q` from `(p, u, w)` leads to a state whose braking laws stay in range.
/// The state reached must already meet the velocity and acceleration constraints.
fn can_brake_inside(ax: &Axis, p: f64, u: f64, w: f64, q: f64) -> bool {
    let w1 = w + q;
    let u1 = u + w1;
    let p1 = p + u1;
    ax.deep_inside(p1)
        || (ax.highest_reach(p1, u1, w1) <= ax.hi && ax.lowest_reach(p1, u1, w1) >= ax.lo)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits<const D: usize>(range: f32, v: f32, a: f32, j: f32) -> Limits<D> {
        Limits {
            position_min: Action([-range; D]),
            position_max: Action([range; D]),
            velocity_max: Action([v; D]),
            acceleration_max: Action([a; D]),
            jerk_max: Action([j; D]),
        }
    }

    fn run(l: &mut Limiter<1>, cmds: impl IntoIterator<Item = f32>) -> (ClampCounts, f32) {
        let mut clamps = ClampCounts::default();
        let mut out = Action([0.0]);
        for c in cmds {
            l.step(&Action([c]), &mut out, &mut clamps);
            assert!(
                l.is_admissible(1e-9),
                "left the admissible set at {:?}",
                l.kinematics(0)
            );
        }
        (clamps, out.0[0])
    }

    #[test]
    fn rejects_bad_limits() {
        let mut lim = limits::<2>(1.0, 1.0, 1.0, 1.0);
        let zero = Action([0.0; 2]);
        assert!(Limiter::new(&lim, 30.0, &zero).is_ok());
        assert_eq!(Limiter::new(&lim, 0.0, &zero), Err(LimitsError::Rate));
        assert_eq!(
            Limiter::new(&lim, 30.0, &Action([0.0, 2.0])),
            Err(LimitsError::InitialPosition(1))
        );
        lim.jerk_max.0[1] = 0.0;
        assert_eq!(
            Limiter::new(&lim, 30.0, &zero),
            Err(LimitsError::NotPositive(1))
        );
        lim.jerk_max.0[1] = f32::NAN;
        assert_eq!(
            Limiter::new(&lim, 30.0, &zero),
            Err(LimitsError::NonFinite(1))
        );
        lim.jerk_max.0[1] = 1.0;
        lim.position_min.0[0] = 2.0;
        assert_eq!(
            Limiter::new(&lim, 30.0, &zero),
            Err(LimitsError::EmptyRange(0))
        );
    }

    #[test]
    fn step_command_is_jerk_limited() {
        let mut l = Limiter::new(&limits::<1>(10.0, 1.0, 2.0, 10.0), 30.0, &Action([0.0])).unwrap();
        let (clamps, _) = run(&mut l, [1.0]);
        assert_eq!(clamps.jerk, 1);
        let k = l.kinematics(0).unwrap();
        // One step of full jerk from rest: a = J dt, v = J dt², p = J dt³.
        let dt = 1.0 / 30.0;
        assert!((k.acceleration - 10.0 * dt).abs() < 1e-12);
        assert!((k.position - 10.0 * dt * dt * dt).abs() < 1e-12);
    }

    #[test]
    fn full_speed_at_a_bound_stops_inside() {
        // Command far beyond the bound: the limiter must brake early enough.
        let mut l = Limiter::new(&limits::<1>(0.5, 1.0, 2.0, 10.0), 30.0, &Action([-0.5])).unwrap();
        let (clamps, last) = run(&mut l, core::iter::repeat_n(100.0, 300));
        assert!(clamps.position > 0);
        assert!(last <= 0.5);
        let k = l.kinematics(0).unwrap();
        assert!(k.velocity.abs() < 1e-9 && k.position <= 0.5 + 1e-12);
        // It gets close to the bound, not stuck far from it.
        assert!(k.position > 0.49, "stopped at {}", k.position);
    }

    #[test]
    fn reversal_at_full_speed_respects_every_limit() {
        let mut l = Limiter::new(&limits::<1>(1.0, 1.0, 2.0, 10.0), 30.0, &Action([0.0])).unwrap();
        let cmds = (0..400).map(|i| if (i / 40) % 2 == 0 { 1.0e3 } else { -1.0e3 });
        let (clamps, _) = run(&mut l, cmds);
        assert!(clamps.velocity + clamps.acceleration + clamps.jerk + clamps.position > 0);
    }

    #[test]
    fn tiny_range_is_held() {
        // The range is far shorter than any braking distance at full speed.
        let mut l = Limiter::new(&limits::<1>(1e-3, 1.0, 2.0, 10.0), 30.0, &Action([0.0])).unwrap();
        run(&mut l, (0..200).map(|i| if i % 7 < 3 { 5.0 } else { -5.0 }));
    }

    #[test]
    fn feasible_command_is_bitwise_unchanged() {
        let mut l =
            Limiter::new(&limits::<1>(10.0, 1.0, 2.0, 10.0), 30.0, &Action([0.25])).unwrap();
        let mut clamps = ClampCounts::default();
        let mut out = Action([0.0]);
        for i in 0..90 {
            let t = f64::from(i) / 30.0;
            // Starts at rest: the first step only jumps the acceleration by 0.05 units/s².
            let cmd = (0.25 + 0.05 * (1.0 - libm::cos(t))) as f32;
            l.step(&Action([cmd]), &mut out, &mut clamps);
            assert_eq!(out.0[0].to_bits(), cmd.to_bits());
        }
        assert_eq!(clamps, ClampCounts::default());
    }

    #[test]
    fn converges_onto_a_moving_command_after_a_transient() {
        let mut l = Limiter::new(&limits::<1>(3.5, 1.0, 4.0, 40.0), 30.0, &Action([0.0])).unwrap();
        // The command starts 0.1 away and moving: catch up, then track it exactly.
        let cmd =
            |i: u32| (0.1 + 0.1 * libm::sin(core::f64::consts::PI * f64::from(i) / 30.0)) as f32;
        let (_, _) = run(&mut l, (0..60).map(cmd));
        let mut clamps = ClampCounts::default();
        let mut out = Action([0.0]);
        for i in 60..180 {
            l.step(&Action([cmd(i)]), &mut out, &mut clamps);
            assert_eq!(out.0[0], cmd(i), "frame {i}");
        }
        assert_eq!(clamps, ClampCounts::default());
    }

    #[test]
    fn non_finite_command_brakes() {
        let mut l = Limiter::new(&limits::<1>(1.0, 1.0, 2.0, 10.0), 30.0, &Action([0.0])).unwrap();
        let (clamps, out) = run(&mut l, [f32::NAN, f32::INFINITY]);
        assert_eq!(clamps.position, 2);
        assert_eq!(out, 0.0);
    }

    #[test]
    fn brake_comes_to_rest() {
        let mut l = Limiter::new(&limits::<1>(10.0, 1.0, 2.0, 10.0), 30.0, &Action([0.0])).unwrap();
        run(&mut l, core::iter::repeat_n(10.0, 40));
        assert!(!l.at_rest());
        for _ in 0..200 {
            l.brake();
            assert!(l.is_admissible(1e-9));
        }
        let k = l.kinematics(0).unwrap();
        assert!(k.velocity.abs() < 1e-12 && k.acceleration.abs() < 1e-9);
    }
}
