//! Servo-rate output: frames at `f` Hz interpolated to `m·f` servo ticks, limited at the
//! servo rate and packed into CAN frames.
//!
//! Per servo tick: at a frame boundary (every `m`-th tick) the frame executor issues its
//! next frame, which becomes the newest control point of the [`Spline`]; then the spline is
//! sampled, the servo-rate [`Limiter`] (same `protocol::Limits`, `dt = 1/(m·f)`) makes the
//! setpoint, and [`CanOutput`] packs it.
//!
//! # What `ExecReport` carries in servo mode
//!
//! The frame-rate setpoints, exactly as in frame mode: the stream the servo stage
//! interpolates, aligned frame for frame with the chunk (so the learner sees chunk frame `i`
//! against the action issued for episode frame `t_k + i`), and identical to the committed
//! region sent ahead. The bus stream follows it through the spline, a fixed linear filter
//! (two frames of group delay) that keeps a stream inside the limits inside them. The servo
//! limiter therefore changes nothing but rounding, which its tiny slack absorbs; if it ever
//! clamps, the clamps are added to the report of the window being issued (and counted in
//! `Counters::servo_clamps`), so a report with zero clamps means the bus got exactly the
//! interpolation of what it carries.

use crate::can_out::{CanOutput, DEFAULT_CAN_FRAMES};
use crate::executor::{Event, Executor, Issued};
use crate::interpolate::Spline;
use crate::limiter::Limiter;
use crate::reject::SetupError;
use crate::time::{Instant, Ticker};
use protocol::can::{CanFrame, CanLayout, CanMode};
use protocol::{
    Action, ClampCounts, Limits, LoopConfig, S1_ACTION_DIMS, S1_BUDGET, S1_HORIZON, S1_STATE_DIMS,
    State,
};

/// Relative widening of the servo limiter's velocity, acceleration and jerk limits: above
/// `f64` rounding of the spline's third differences at servo rate, far below any limit.
pub const SERVO_RATE_SLACK: f64 = 1e-6;
/// Widening of the servo limiter's range, relative to `1 + |bound|`.
pub const SERVO_RANGE_SLACK: f64 = 1e-12;

/// What a servo tick produced.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct ServoOutput<'a, const D: usize, const S: usize, const N: usize> {
    /// The servo setpoint put on the bus, `None` when no servo tick was due.
    pub setpoint: Option<&'a Action<D>>,
    /// Its CAN frames, in transmit order (empty when no tick was due).
    pub can_frames: &'a [CanFrame],
    /// The frame issued at this tick, on frame boundaries.
    pub frame: Option<Issued<D>>,
    /// Events to send, in order (only on frame boundaries).
    pub events: &'a [Event<D, S, N>],
}

/// The executor driving a servo-rate, CAN-packed output.
#[derive(Debug, Clone)]
pub struct ServoExecutor<
    const D: usize = S1_ACTION_DIMS,
    const S: usize = S1_STATE_DIMS,
    const N: usize = S1_BUDGET,
    const H: usize = S1_HORIZON,
    const F: usize = DEFAULT_CAN_FRAMES,
> {
    frames: Executor<D, S, N, H>,
    ratio: u32,
    phase: u32,
    spline: Spline<D>,
    limiter: Limiter<D>,
    ticker: Ticker,
    can: CanOutput<D, F>,
    setpoint: Action<D>,
    targets: [f64; D],
}

/// The servo executor on the S1 platform.
pub type S1ServoExecutor =
    ServoExecutor<S1_ACTION_DIMS, S1_STATE_DIMS, S1_BUDGET, S1_HORIZON, DEFAULT_CAN_FRAMES>;

impl<const D: usize, const S: usize, const N: usize, const H: usize, const F: usize>
    ServoExecutor<D, S, N, H, F>
{
    /// A servo executor with `ratio = m` servo ticks per frame, at rest at `initial`.
    pub fn new(
        config: LoopConfig,
        limits: &Limits<D>,
        initial: &Action<D>,
        ratio: u16,
        layout: CanLayout<D>,
        mode: CanMode,
    ) -> Result<Self, SetupError> {
        let frames = Executor::new(config, limits, initial)?;
        if ratio == 0 {
            return Err(SetupError::ServoRatio);
        }
        let servo_hz = u32::from(config.frame_rate_hz) * u32::from(ratio);
        let limiter = Limiter::with_slack(
            limits,
            f64::from(servo_hz),
            initial,
            (SERVO_RATE_SLACK, SERVO_RANGE_SLACK),
        )?;
        Ok(Self {
            spline: Spline::at_rest(frames.issued_f64()),
            targets: *frames.issued_f64(),
            frames,
            ratio: u32::from(ratio),
            phase: 0,
            setpoint: *initial,
            limiter,
            ticker: Ticker::new(servo_hz),
            can: CanOutput::new(layout, mode)?,
        })
    }

    /// Issues the next servo tick if it is due at `now`.
    pub fn tick(&mut self, now: Instant, state: &State<S>) -> ServoOutput<'_, D, S, N> {
        let due = self.ticker.poll(now);
        self.frames.counters_mut().overruns = self.ticker.overruns();
        match due {
            None => ServoOutput {
                setpoint: None,
                can_frames: &[],
                frame: None,
                events: &[],
            },
            Some(_) => {
                let frame = self.step(state);
                ServoOutput {
                    setpoint: Some(&self.setpoint),
                    can_frames: self.can.frames(),
                    events: if frame.is_some() {
                        self.frames.events()
                    } else {
                        &[]
                    },
                    frame,
                }
            }
        }
    }

    /// One servo tick now, whatever the clock; the frame issued if it was a boundary.
    pub fn step(&mut self, state: &State<S>) -> Option<Issued<D>> {
        let frame = if self.phase == 0 {
            let issued = self.frames.step_frame(state);
            self.spline.push(self.frames.issued_f64());
            Some(issued)
        } else {
            None
        };
        let weights = Spline::<D>::weights(f64::from(self.phase) / f64::from(self.ratio));
        self.spline.eval(&weights, &mut self.targets);
        let mut clamps = ClampCounts::default();
        self.limiter.step_f64(&self.targets, &mut clamps);
        if clamps != ClampCounts::default() {
            self.frames.record_servo_clamps(&clamps);
        }
        for (s, &p) in self.setpoint.0.iter_mut().zip(self.limiter.positions()) {
            *s = p as f32;
        }
        let packed = self.can.pack(&self.setpoint.0);
        let counters = self.frames.counters_mut();
        counters.servo_ticks = counters.servo_ticks.saturating_add(1);
        match packed {
            Ok(p) => {
                let saturated = u32::try_from(p.saturated).unwrap_or(u32::MAX);
                counters.can_saturated = counters.can_saturated.saturating_add(saturated);
            }
            Err(_) => counters.can_errors = counters.can_errors.saturating_add(1),
        }
        self.phase = if self.phase + 1 >= self.ratio {
            0
        } else {
            self.phase + 1
        };
        frame
    }

    /// The frame executor (episodes, chunks, counters).
    pub fn frames(&self) -> &Executor<D, S, N, H> {
        &self.frames
    }

    /// The frame executor, to offer chunks and start or end episodes.
    pub fn frames_mut(&mut self) -> &mut Executor<D, S, N, H> {
        &mut self.frames
    }

    /// The servo-rate limiter (its state is the last servo setpoint's).
    pub fn servo_limiter(&self) -> &Limiter<D> {
        &self.limiter
    }

    /// The last servo setpoint.
    pub fn setpoint(&self) -> &Action<D> {
        &self.setpoint
    }

    /// The CAN output.
    pub fn can(&self) -> &CanOutput<D, F> {
        &self.can
    }

    /// Servo ticks per frame.
    pub fn ratio(&self) -> u32 {
        self.ratio
    }
}

#[cfg(feature = "defmt")]
impl<const D: usize, const S: usize, const N: usize, const H: usize, const F: usize> defmt::Format
    for ServoExecutor<D, S, N, H, F>
{
    fn format(&self, f: defmt::Formatter<'_>) {
        defmt::write!(
            f,
            "ServoExecutor {{ ratio: {}, phase: {}, frames: {} }}",
            self.ratio,
            self.phase,
            self.frames
        );
    }
}
