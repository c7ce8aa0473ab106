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
//!   backs off as far as needed not to overshoot the command path: the error against the
//!   command (which is assumed to keep its current velocity and acceleration) must be able
//!   to brake to zero without crossing it. The plain closest position would ring around a
//!   moving command for ever after a transient; this converges onto it.
//! - If that jerk leaves the admissible set, the admissible jerk nearest it, toward the
//!   braking step (always admissible: a position clamp), is taken.
//!
//! # Cost
//!
//! Both edges (no overshoot, admissible) are where a braking reach, piecewise affine in the
//! jerk, meets a bound. They are solved by at most [`EDGE_STEPS`] Newton steps on the
//! reach and its slope (see [`crate::braking`]), each landing on the edge once it is on the
//! edge's affine piece, with a bisection in place of any step that would leave the
//! bracket; every jerk issued is on the safe side of its edge (seen there by a reach, or
//! short of a braking law's jerk, below), so an edge not met within the steps costs
//! closeness, never a limit. A reach is a closed form of a few dozen operations. So a step
//! costs at most a fixed number of operations, whatever its input: the worst case is a
//! property of this code. The previous algorithm, kept in `crate::reference` (feature
//! `reference`) for the tests, bisected both.
//!
//! Most reaches are not needed. A side of the range is checked only where the step ends
//! near it and its jerk is beyond that side's braking law (`L⁺` for the top): any jerk
//! short of the law's keeps that side, since the reach is monotone in the jerk and the
//! law's own step keeps the reach where it is. For the same reason the margin a state was
//! entered with (kept per dimension, for as long as the state is bitwise that one) is the
//! admissibility margin at the law's end of the search, so a search starts with no reach
//! there. The velocity limit's edges (a square root each) are computed only where a cheap
//! sufficient test of velocity safety fails at the interval's end.
//!
//! The trajectory is computed in `f64`, so the limits hold on it to `f64` rounding; each
//! issued `f32` is the nearest rounding of its `f64` position (half an `f32` ulp). `f32`
//! would not do: at 600 Hz a full jerk step moves a position by `J·dt³`, below an `f32` ulp
//! of a position of a few units.
//!
//! A non-finite command (the executor never passes one: chunks are checked on arrival) is
//! replaced by the braking step and counted as a position clamp.

use crate::braking::{Affine, Axis, Sloped};
use protocol::{Action, ClampCounts, Limits};

/// Margin evaluations of the search for a jerk at an edge, after the two at the ends of
/// its interval. On the streams of the tests and benchmarks, Newton needs two at most.
pub const EDGE_STEPS: u32 = 8;

/// How far inside an edge, relative to the size of the positions involved, a Newton step
/// aims (`2^-40`): far above the rounding of a reach, far below any actuator's resolution.
/// A search stops at a margin between it and twice it.
pub const EDGE_AIM: f64 = 1.0 / (1u64 << 40) as f64;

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
    pub(crate) p: [f64; D],
    pub(crate) u: [f64; D],
    pub(crate) w: [f64; D],
    /// The last command and its per-step velocity: the path being tracked.
    pub(crate) cmd_p: [f64; D],
    pub(crate) cmd_u: [f64; D],
}

/// The limiter of `D` dimensions at one rate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limiter<const D: usize> {
    axes: [Axis; D],
    state: KinState<D>,
    /// Per dimension, the range margins last computed for its state (see [`EdgeMemo`]).
    memos: [EdgeMemo; D],
    dt: f64,
}

/// The margins `reach - top` and `bottom - reach` of one dimension's state, as computed by
/// the step that entered it (`+∞` where that step did not compute one), and the state they
/// belong to: a memo is used only while the state is still, bitwise, that one. Along a
/// braking law a reach stays where it is, so the margin of the state after the law's
/// step is the memo's: the admissibility search needs no reach at that end.
#[derive(Debug, Clone, Copy, PartialEq)]
struct EdgeMemo {
    at: (f64, f64, f64),
    top: f64,
    bottom: f64,
}

impl EdgeMemo {
    const UNKNOWN: f64 = f64::INFINITY;

    /// The memo's margins if it belongs to `state`.
    #[inline(always)]
    fn margins(&self, state: (f64, f64, f64)) -> (f64, f64) {
        if self.at == state {
            (self.top, self.bottom)
        } else {
            (Self::UNKNOWN, Self::UNKNOWN)
        }
    }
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
        let mut memos = [EdgeMemo {
            at: (0.0, 0.0, 0.0),
            top: EdgeMemo::UNKNOWN,
            bottom: EdgeMemo::UNKNOWN,
        }; D];
        let fields = limits
            .position_min
            .0
            .iter()
            .zip(&limits.position_max.0)
            .zip(&limits.velocity_max.0)
            .zip(&limits.acceleration_max.0)
            .zip(&limits.jerk_max.0)
            .zip(&initial.0);
        for (dim, ((((((&lo, &hi), &v), &a), &j), &x0), (axis, (p0, memo)))) in fields
            .zip(axes.iter_mut().zip(p.iter_mut().zip(memos.iter_mut())))
            .enumerate()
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
            memo.at = (*p0, 0.0, 0.0);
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
            memos,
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
            .zip(&mut self.memos)
            .zip(s.p.iter_mut().zip(s.u.iter_mut().zip(s.w.iter_mut())))
            .zip(s.cmd_p.iter_mut().zip(s.cmd_u.iter_mut()))
            .zip(command.0.iter().zip(issued.0.iter_mut()));
        for ((((axis, memo), (p, (u, w))), path), (&cmd, out)) in dims {
            if let Some(kind) = step_axis((axis, memo), (p, u, w), path, f64::from(cmd)) {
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
            .zip(&mut self.memos)
            .zip(s.p.iter_mut().zip(s.u.iter_mut().zip(s.w.iter_mut())))
            .zip(s.cmd_p.iter_mut().zip(s.cmd_u.iter_mut()))
            .zip(targets);
        for ((((axis, memo), (p, (u, w))), path), &target) in dims {
            if let Some(kind) = step_axis((axis, memo), (p, u, w), path, target) {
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
        self.is_admissible_by(tol, Axis::highest_reach, Axis::lowest_reach)
    }

    /// [`Self::is_admissible`] with the given reach functions.
    pub(crate) fn is_admissible_by(
        &self,
        tol: f64,
        highest_reach: impl Fn(&Axis, f64, f64, f64) -> f64,
        lowest_reach: impl Fn(&Axis, f64, f64, f64) -> f64,
    ) -> bool {
        let s = &self.state;
        self.axes
            .iter()
            .zip(s.p.iter().zip(s.u.iter().zip(&s.w)))
            .all(|(ax, (&p, (&u, &w)))| {
                let span = tol * (1.0 + ax.hi.abs().max(ax.lo.abs()));
                w.abs() <= ax.w_max * (1.0 + tol)
                    && u + ax.kill_gain(w.max(0.0)) <= ax.u_max * (1.0 + tol)
                    && u - ax.kill_gain((-w).max(0.0)) >= -ax.u_max * (1.0 + tol)
                    && highest_reach(ax, p, u, w) <= ax.hi + span
                    && lowest_reach(ax, p, u, w) >= ax.lo - span
            })
    }

    /// The axes and the state, for the reference limiter.
    #[cfg(any(test, feature = "reference"))]
    pub(crate) fn parts_mut(&mut self) -> (&[Axis; D], &mut KinState<D>) {
        (&self.axes, &mut self.state)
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
    (ax, memo): (&Axis, &mut EdgeMemo),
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
    let clamp = step_axis_slow((ax, memo), (p, u, w), target, (path_u, path_w));
    if !target.is_finite() {
        *cmd_p = *p;
        *cmd_u = *u;
    }
    clamp
}

#[inline(never)]
fn step_axis_slow(
    (ax, memo): (&Axis, &mut EdgeMemo),
    (p, u, w): (&mut f64, &mut f64, &mut f64),
    target: f64,
    (path_u, path_w): (f64, f64),
) -> Option<Clamp> {
    let (p0, u0, w0) = (*p, *u, *w);
    if !target.is_finite() {
        apply(p, u, w, ax.brake_step(u0, w0));
        return Some(Clamp::Position);
    }
    let base = p0 + u0 + w0;
    let wanted = target - base;
    let Some((lo, hi)) = jerk_interval(ax, u0, w0, base) else {
        // Empty only through rounding at the edge of the admissible set: brake.
        apply(p, u, w, ax.brake_step(u0, w0));
        return Some(Clamp::Position);
    };
    let path = Path {
        u0,
        w0,
        wanted,
        path_u,
        path_w,
    };
    let path_scale = base.abs() + target.abs() + path_u.abs() + path_w.abs() + ax.reach();
    let (q, clamp) = if wanted < lo.0 {
        // Above the command and held back: the jerk nearest it that will not overshoot
        // below it (the closest one would ring around a moving command).
        let q = edge(
            (lo.0, hi.0),
            |x| path.overshoot_sign(ax, x, true),
            |x| path.overshoot::<Sloped>(ax, x, true),
            path_scale,
            ax.q_max,
        );
        (q, Some(lo.1))
    } else if wanted > hi.0 {
        let q = edge(
            (hi.0, lo.0),
            |x| path.overshoot_sign(ax, x, false),
            |x| path.overshoot::<Sloped>(ax, x, false),
            path_scale,
            ax.q_max,
        );
        (q, Some(hi.1))
    } else {
        (wanted, None)
    };
    let from = (p0, u0, w0);
    // Each side's own braking law from here: every jerk below `L⁺`'s keeps the top of the
    // range (and every jerk above `L⁻`'s the bottom) without a reach, since the reaches
    // are monotone in the jerk and do not grow along their own law. Neither law is needed
    // where the step ends too deep inside for any reach to leave the range on that side.
    let p1 = base + q;
    let up = if ax.deep_below_top(p1) {
        f64::INFINITY
    } else {
        ax.brake_up_step(u0, w0)
    };
    let down = if ax.deep_above_bottom(p1) {
        f64::NEG_INFINITY
    } else {
        -ax.brake_up_step(-u0, -w0)
    };
    let above = if q <= up {
        f64::NEG_INFINITY
    } else {
        outside::<f64>(ax, from, q, true)
    };
    let below = if q >= down {
        f64::NEG_INFINITY
    } else {
        outside::<f64>(ax, from, q, false)
    };
    if above <= 0.0 && below <= 0.0 {
        match clamp {
            None => set_position(p, u, w, target),
            Some(_) => apply(p, u, w, q),
        }
        *memo = EdgeMemo {
            at: (*p, *u, *w),
            top: if above == f64::NEG_INFINITY {
                EdgeMemo::UNKNOWN
            } else {
                above
            },
            bottom: if below == f64::NEG_INFINITY {
                EdgeMemo::UNKNOWN
            } else {
                below
            },
        };
        return clamp;
    }
    // The admissible jerk nearest `q` toward the braking step, which is always admissible.
    // Only the side that `q` passes matters: moving toward the braking step brings that
    // side in and, the reaches being monotone in the jerk, keeps the other side inside as
    // it is at the braking step. That side's own law is inside on it too, so the search
    // starts from whichever of the two is nearer `q`: on a state already braking at the
    // edge (the usual case near a bound) that point is the edge itself. There the margin
    // is the one this state was entered with (the law keeps its reach), so where the memo
    // has it no reach is needed at that end; elsewhere one reach gives it with its slope.
    let top = above > below;
    let side = |x: f64| outside::<Sloped>(ax, from, x, top);
    let range_scale = ax.lo.abs() + ax.hi.abs() + ax.reach();
    // The braking step is the law of the way the motion goes, computed above where the
    // step ends near that law's side.
    let moving_up = u0 > 0.0 || (u0 == 0.0 && w0 >= 0.0);
    let safe = match (moving_up, up < f64::INFINITY, down > f64::NEG_INFINITY) {
        (true, true, _) => up,
        (false, _, true) => down,
        _ => ax.brake_step(u0, w0),
    };
    let (good, own) = if top {
        (safe.max(up), up >= safe)
    } else {
        (safe.min(down), down <= safe)
    };
    let (memo_top, memo_bottom) = memo.margins(from);
    let known = if top { memo_top } else { memo_bottom };
    let at_q = Sloped {
        value: above.max(below),
        slope: f64::NAN,
    };
    let (x, margin) = if own && known < EdgeMemo::UNKNOWN {
        let at_good = Sloped {
            value: known.min(0.0),
            slope: f64::NAN,
        };
        newton_edge(
            (q, at_q),
            (good, at_good),
            None,
            side,
            range_scale,
            ax.q_max,
        )
    } else {
        let mut at_good = side(good);
        at_good.value = at_good.value.min(0.0);
        newton_edge(
            (q, at_q),
            (good, at_good),
            Some((good, at_good)),
            side,
            range_scale,
            ax.q_max,
        )
    };
    apply(p, u, w, x);
    *memo = EdgeMemo {
        at: (*p, *u, *w),
        top: if top { margin } else { EdgeMemo::UNKNOWN },
        bottom: if top { EdgeMemo::UNKNOWN } else { margin },
    };
    Some(Clamp::Position)
}

/// The interval of jerks meeting the jerk, acceleration, velocity and range limits, with
/// the limit that sets each end; `None` where it is empty (only through rounding at the
/// edge of the admissible set). The velocity limits (a square root each) are computed only
/// where they might bind: the state after the candidate end is velocity-safe when
/// `u1 ± kill_gain(w1^∓) <= U` and `kill_gain(y) <= y²/2Q`, with a relative margin far
/// above rounding so that a skipped limit is one that could not have set the end.
#[inline(always)]
fn jerk_interval(ax: &Axis, u0: f64, w0: f64, base: f64) -> Option<((f64, Clamp), (f64, Clamp))> {
    let room = ax.u_max * (1.0 - 1e-9);
    let mut lo = (-ax.q_max, Clamp::Jerk);
    if -ax.w_max - w0 > lo.0 {
        lo = (-ax.w_max - w0, Clamp::Acceleration);
    }
    let range_lo = ax.lo - base;
    let w1 = w0 + lo.0.max(range_lo);
    let down = (-w1).max(0.0);
    // Computed also where the test is NaN (never, on a finite state).
    let surely_safe = (u0 + w1 - down * down * ax.half_inv_q()).partial_cmp(&-room);
    if surely_safe.is_none_or(|o| o.is_lt()) {
        let bound = ax.accel_floor(u0) - w0;
        if bound > lo.0 {
            lo = (bound, Clamp::Velocity);
        }
    }
    if range_lo > lo.0 {
        lo = (range_lo, Clamp::Position);
    }
    let mut hi = (ax.q_max, Clamp::Jerk);
    if ax.w_max - w0 < hi.0 {
        hi = (ax.w_max - w0, Clamp::Acceleration);
    }
    let range_hi = ax.hi - base;
    let w1 = w0 + hi.0.min(range_hi);
    let up = w1.max(0.0);
    let surely_safe = (u0 + w1 + up * up * ax.half_inv_q()).partial_cmp(&room);
    if surely_safe.is_none_or(|o| o.is_gt()) {
        let bound = ax.accel_ceiling(u0) - w0;
        if bound < hi.0 {
            hi = (bound, Clamp::Velocity);
        }
    }
    if range_hi < hi.0 {
        hi = (range_hi, Clamp::Position);
    }
    if lo.0.partial_cmp(&hi.0).is_none_or(|o| o.is_gt()) {
        None
    } else {
        Some((lo, hi))
    }
}

/// The command path a slow step tracks, from the state `(u0, w0)` before the step.
struct Path {
    u0: f64,
    w0: f64,
    /// The jerk that would issue the command.
    wanted: f64,
    /// The command's own per-step velocity and acceleration.
    path_u: f64,
    path_w: f64,
}

impl Path {
    /// How far the error against the command path after jerk `x` (the path assumed to go on
    /// with its current acceleration) overshoots zero while braking: above it, or below it
    /// when `below` (`<= 0`: it does not).
    #[inline(always)]
    fn overshoot<T: Affine>(&self, ax: &Axis, x: f64, below: bool) -> T {
        let w1 = self.w0 + x;
        let u1 = self.u0 + w1;
        let (ep, eu, ew) = (
            T::along(x - self.wanted),
            T::along(u1 - self.path_u),
            T::along(w1 - self.path_w),
        );
        if below {
            ax.reach_up(-ep, -eu, -ew)
        } else {
            ax.reach_up(ep, eu, ew)
        }
    }

    /// [`Self::overshoot`] where only its sign is needed: positive without a reach where
    /// the braking law's first step alone (a jerk of at least `-Q`) already passes zero, as
    /// after a command that jumped far (the path then runs off with the jump's speed).
    #[inline(always)]
    fn overshoot_sign(&self, ax: &Axis, x: f64, below: bool) -> f64 {
        let w1 = self.w0 + x;
        let u1 = self.u0 + w1;
        let (ep, eu, ew) = (x - self.wanted, u1 - self.path_u, w1 - self.path_w);
        let (ep, eu, ew) = if below { (-ep, -eu, -ew) } else { (ep, eu, ew) };
        let first = ep + eu + ew - ax.q_max;
        if first > 0.0 {
            first
        } else {
            ax.reach_up(ep, eu, ew)
        }
    }
}

/// How far the braking law from the state after jerk `x` passes the top of the range
/// (`top`) or its bottom (`<= 0`: it stays inside); minus infinity where that side is
/// beyond any braking law's reach.
#[inline(always)]
fn outside<T: Affine>(ax: &Axis, (p0, u0, w0): (f64, f64, f64), x: f64, top: bool) -> T {
    let w1 = w0 + x;
    let u1 = u0 + w1;
    let p1 = p0 + u1;
    let (ps, us, ws) = (T::along(p1), T::along(u1), T::along(w1));
    if top && !ax.deep_below_top(p1) {
        ax.reach_up(ps, us, ws) - T::constant(ax.hi)
    } else if !top && !ax.deep_above_bottom(p1) {
        ax.reach_up(-ps, -us, -ws) + T::constant(ax.lo)
    } else {
        T::constant(f64::NEG_INFINITY)
    }
}

/// The jerk nearest `near` on the segment to `far` at which the margin is `<= 0`, for a
/// margin monotone along the segment: `near` if it holds there, `far` if it holds nowhere.
/// `value` is the margin, `sloped` the margin with its slope (needed only by a search);
/// `scale` the size of the positions it is computed from.
#[inline(always)]
fn edge(
    (near, far): (f64, f64),
    value: impl Fn(f64) -> f64,
    sloped: impl Fn(f64) -> Sloped,
    scale: f64,
    q_max: f64,
) -> f64 {
    if value(near) <= 0.0 {
        return near;
    }
    if value(far) > 0.0 {
        return far;
    }
    newton_edge(
        (near, sloped(near)),
        (far, sloped(far)),
        None,
        sloped,
        scale,
        q_max,
    )
    .0
}

/// From `bad` (margin > 0) toward `good` (margin <= 0), with their slopes where known (NaN
/// where not): up to [`EDGE_STEPS`] evaluations aiming at a margin of `-EDGE_AIM·scale`.
/// Each is a Newton step from the last point evaluated (`start` before the first; exact
/// once that point is on the edge's affine piece);
/// where it would leave the bracket, the root of the two end lines ([`two_line_root`]);
/// and a bisection after two steps that did not halve the smaller margin of the bracket's
/// ends (a jump in the margin, which no line crosses). Returns the point nearest the edge
/// at which the margin was seen `<= 0` (`good` if none was), so every jerk it gives is on
/// the safe side of its edge, with its margin.
#[inline(always)]
fn newton_edge(
    (mut bad, mut at_bad): (f64, Sloped),
    (mut good, mut at_good): (f64, Sloped),
    start: Option<(f64, Sloped)>,
    margin: impl Fn(f64) -> Sloped,
    scale: f64,
    q_max: f64,
) -> (f64, f64) {
    let aim = EDGE_AIM * scale;
    // Converged in the jerk: far below the resolution of any actuator.
    let close = EDGE_AIM * q_max;
    let mut last = start;
    // The smaller margin of the bracket's ends before the last two steps: two steps that
    // do not halve it (a jump in the margin, which no model crosses) are followed by a
    // bisection.
    let mut gaps = [f64::INFINITY; 2];
    for _ in 0..EDGE_STEPS {
        let width = (good - bad).abs();
        if at_good.value >= -2.0 * aim || width <= close {
            return (good, at_good.value);
        }
        let inside = |y: f64| (y - bad) * (good - y) > 0.0;
        let gap = at_bad.value.min(-at_good.value);
        let next = if gap > 0.5 * gaps[0] {
            0.5 * (bad + good)
        } else {
            let newton = last
                .map(|(x, at)| x - (at.value + aim) / at.slope)
                .filter(|&y| inside(y));
            match newton {
                Some(y) => y,
                None => bad + two_line_root(at_bad, at_good, good - bad, -aim) * (good - bad),
            }
        };
        gaps = [gaps[1], gap];
        let at = margin(next);
        if at.value <= 0.0 {
            (good, at_good) = (next, at);
        } else {
            (bad, at_bad) = (next, at);
        }
        last = Some((next, at));
    }
    (good, at_good.value)
}

/// Where in `(0, 1)` along a bracket of length `span` the margin takes the value `level`,
/// from the values and slopes at its ends `a` (at 0) and `b` (at 1). A margin of two
/// affine pieces is the larger of the two end lines where it is convex (its slope rises),
/// the smaller where it is concave, so its root is the last or the first of the two lines'
/// roots: exact on two pieces, a point on the near side of the edge on more. Where that is
/// outside the bracket, the secant's point; the middle where that is too.
#[inline(always)]
fn two_line_root(a: Sloped, b: Sloped, span: f64, level: f64) -> f64 {
    let (fa, fb) = (a.value - level, b.value - level);
    let (da, db) = (a.slope * span, b.slope * span);
    let ta = -fa / da;
    let tb = 1.0 - fb / db;
    let t = if da <= db { ta.max(tb) } else { ta.min(tb) };
    if t > 1.0 / 64.0 && t < 63.0 / 64.0 {
        return t;
    }
    let t = fa / (fa - fb);
    if t > 0.0 && t < 1.0 { t } else { 0.5 }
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
