//! How simulated actuators respond, and the node bank's timing.

use crate::bus::Micros;
use core::fmt;
use protocol::can::CanMode;
use protocol::s1::{ACTION_DIMS, HEAD_PAN, LEFT_GRIPPER, TORSO};

/// Response of one channel (joint or gripper) to its setpoint.
///
/// Each servo tick the position moves a first-order step towards the target,
/// `Δx = (target − x)·(1 − e^(−2π·bandwidth·dt))`, at most `max_velocity·dt`, and stays
/// within `limits`. Infinite bandwidth and velocity make the channel ideal: measured equals
/// setpoint at the tick the setpoint arrives.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChannelDynamics {
    /// -3 dB bandwidth of the position loop in Hz (`> 0`; infinite: no lag).
    pub bandwidth_hz: f64,
    /// Largest speed in units per second (`> 0`; infinite: none).
    pub max_velocity: f64,
    /// Position limits `(min, max)`; a target outside is clamped and reported as
    /// `AT_LIMIT`.
    pub limits: (f64, f64),
}

impl ChannelDynamics {
    /// Measured = setpoint, no limits.
    pub const IDEAL: Self = Self {
        bandwidth_hz: f64::INFINITY,
        max_velocity: f64::INFINITY,
        limits: (f64::NEG_INFINITY, f64::INFINITY),
    };

    /// A first-order lag of `bandwidth_hz` with a velocity limit, within `limits`.
    pub const fn first_order(bandwidth_hz: f64, max_velocity: f64, limits: (f64, f64)) -> Self {
        Self {
            bandwidth_hz,
            max_velocity,
            limits,
        }
    }

    /// Time constant of the lag in seconds (`1 / (2π·bandwidth)`).
    pub fn time_constant_s(&self) -> f64 {
        1.0 / (core::f64::consts::TAU * self.bandwidth_hz)
    }

    fn is_valid(&self) -> bool {
        let (lo, hi) = self.limits;
        !self.bandwidth_hz.is_nan()
            && self.bandwidth_hz > 0.0
            && !self.max_velocity.is_nan()
            && self.max_velocity > 0.0
            && !lo.is_nan()
            && !hi.is_nan()
            && lo <= hi
    }
}

/// Configuration of a bank of simulated motor nodes.
#[derive(Debug, Clone, PartialEq)]
pub struct MotorConfig {
    /// Classic CAN or CAN FD for the feedback frames (setpoints of either kind are
    /// accepted).
    pub mode: CanMode,
    /// Servo ticks per second: setpoints are applied and feedback is sent at this rate.
    pub servo_rate_hz: u32,
    /// A node that had setpoints and then gets none for longer than this raises
    /// `SETPOINT_LOST` and holds where it is until setpoints return.
    pub setpoint_timeout: Micros,
    /// One entry per action dimension.
    pub channels: Vec<ChannelDynamics>,
    /// Position of every dimension at power-up.
    pub initial: Vec<f64>,
    /// Standard deviation of the Gaussian noise added to measured positions (0: none).
    pub noise_std: f64,
    /// Seed of the measurement noise.
    pub seed: u64,
}

/// Servo rate of the S1 motor nodes.
pub const S1_SERVO_RATE_HZ: u32 = 600;

/// S1 servo ticks per control frame: the servo executor's ratio that drives the nodes at
/// their own rate (20).
pub const S1_SERVO_RATIO: u16 = (S1_SERVO_RATE_HZ / protocol::s1::FRAME_RATE_HZ) as u16;

/// One channel per S1 action dim, in layout order: `arm` for both arms' dims, `torso` for
/// the torso's, `gripper` for both grippers, `head` for pan and tilt.
pub fn s1_channels(
    arm: ChannelDynamics,
    torso: ChannelDynamics,
    gripper: ChannelDynamics,
    head: ChannelDynamics,
) -> Vec<ChannelDynamics> {
    (0..ACTION_DIMS)
        .map(|dim| match dim {
            d if d < TORSO => arm,
            d if d < LEFT_GRIPPER => torso,
            d if d < HEAD_PAN => gripper,
            _ => head,
        })
        .collect()
}

/// Default setpoint timeout: three 30 Hz control frames.
pub const DEFAULT_SETPOINT_TIMEOUT: Micros = 100_000;

impl MotorConfig {
    /// Ideal S1 nodes (measured = setpoint) at 600 Hz: for tests of everything but the
    /// actuators.
    pub fn ideal(mode: CanMode) -> Self {
        Self {
            mode,
            servo_rate_hz: S1_SERVO_RATE_HZ,
            setpoint_timeout: DEFAULT_SETPOINT_TIMEOUT,
            channels: vec![ChannelDynamics::IDEAL; ACTION_DIMS],
            initial: vec![0.0; ACTION_DIMS],
            noise_std: 0.0,
            seed: 0,
        }
    }

    /// Plausible S1 actuators at 600 Hz: arms 8 Hz / 3 rad/s, torso 4 Hz / 1.5 rad/s,
    /// grippers 10 Hz / 4 openings per second, head 6 Hz / 3 rad/s, within the joints'
    /// ranges; no noise.
    pub fn s1(mode: CanMode) -> Self {
        let arm = ChannelDynamics::first_order(8.0, 3.0, (-3.0, 3.0));
        let torso = ChannelDynamics::first_order(4.0, 1.5, (-2.5, 2.5));
        let gripper = ChannelDynamics::first_order(10.0, 4.0, (0.0, 1.0));
        let head = ChannelDynamics::first_order(6.0, 3.0, (-1.5, 1.5));
        Self {
            channels: s1_channels(arm, torso, gripper, head),
            ..Self::ideal(mode)
        }
    }

    /// This configuration at another servo rate.
    pub fn with_servo_rate(mut self, hz: u32) -> Self {
        self.servo_rate_hz = hz;
        self
    }

    /// This configuration with measurement noise `std` from `seed`.
    pub fn with_noise(mut self, std: f64, seed: u64) -> Self {
        self.noise_std = std;
        self.seed = seed;
        self
    }

    /// Start of servo tick `tick` (integer arithmetic: no drift).
    pub fn tick_time(&self, tick: u64) -> Micros {
        let rate = u64::from(self.servo_rate_hz.max(1));
        let t = u128::from(tick) * 1_000_000 / u128::from(rate);
        Micros::try_from(t).unwrap_or(Micros::MAX)
    }

    /// Checks the configuration against `dims` action dimensions.
    pub fn validate(&self, dims: usize) -> Result<(), MotorConfigError> {
        if self.servo_rate_hz == 0 {
            return Err(MotorConfigError::ServoRate);
        }
        if self.channels.len() != dims || self.initial.len() != dims {
            return Err(MotorConfigError::Dims {
                expected: dims,
                channels: self.channels.len(),
                initial: self.initial.len(),
            });
        }
        if let Some(i) = self.channels.iter().position(|c| !c.is_valid()) {
            return Err(MotorConfigError::Channel(i));
        }
        if let Some(i) = self.initial.iter().position(|x| !x.is_finite()) {
            return Err(MotorConfigError::Initial(i));
        }
        if !(self.noise_std.is_finite() && self.noise_std >= 0.0) {
            return Err(MotorConfigError::Noise);
        }
        Ok(())
    }
}

/// Why a [`MotorConfig`] is unusable.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MotorConfigError {
    /// A servo rate of zero.
    ServoRate,
    /// Channel or initial-position tables of the wrong length.
    Dims {
        /// Action dimensions of the layout.
        expected: usize,
        /// Entries in `channels`.
        channels: usize,
        /// Entries in `initial`.
        initial: usize,
    },
    /// A channel with a non-positive or NaN bandwidth or velocity, or crossed limits.
    Channel(usize),
    /// A non-finite initial position.
    Initial(usize),
    /// A negative or non-finite noise level.
    Noise,
}

impl fmt::Display for MotorConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::ServoRate => f.write_str("servo rate must be positive"),
            Self::Dims {
                expected,
                channels,
                initial,
            } => write!(
                f,
                "{channels} channel dynamics and {initial} initial positions for {expected} dimensions"
            ),
            Self::Channel(i) => write!(
                f,
                "channel {i}: bandwidth and velocity must be > 0, limits ordered"
            ),
            Self::Initial(i) => write!(f, "initial position {i} is not finite"),
            Self::Noise => f.write_str("noise must be finite and >= 0"),
        }
    }
}

impl std::error::Error for MotorConfigError {}
