//! The firmware-core executor in the output stage a controller drives the bus with, shared
//! by the in-process loop ([`crate::sim_loop`]) and the real-time controller
//! ([`crate::realtime`]).

use crate::layout::Action;
use firmware_core::{S1Executor, S1ServoExecutor, SetupError};
use protocol::can::{CanLayout, CanMode};
use protocol::{Limits, LoopConfig, S1_ACTION_DIMS};

/// Frame-rate ticks, or interpolated servo ticks, each packed as CAN setpoint frames.
pub(crate) enum StageExecutor {
    /// One tick of setpoints per frame, packed in `mode`.
    Frame {
        /// The frame-rate executor.
        exec: Box<S1Executor>,
        /// Classic or FD setpoint frames.
        mode: CanMode,
    },
    /// `ratio` servo ticks per frame; the servo executor packs its own frames.
    Servo(Box<S1ServoExecutor>),
}

impl StageExecutor {
    /// The frame-rate executor (`servo: None`) or the servo executor with `ratio` ticks per
    /// frame, starting at rest at `initial`.
    pub(crate) fn new(
        config: LoopConfig,
        limits: &Limits<S1_ACTION_DIMS>,
        initial: &Action,
        mode: CanMode,
        servo_ratio: Option<u16>,
    ) -> Result<Self, SetupError> {
        Ok(match servo_ratio {
            None => Self::Frame {
                exec: Box::new(S1Executor::new(config, limits, initial)?),
                mode,
            },
            Some(ratio) => Self::Servo(Box::new(S1ServoExecutor::new(
                config,
                limits,
                initial,
                ratio,
                CanLayout::S1,
                mode,
            )?)),
        })
    }

    /// The frame-rate executor inside either stage.
    pub(crate) fn frames(&self) -> &S1Executor {
        match self {
            Self::Frame { exec, .. } => exec,
            Self::Servo(s) => s.frames(),
        }
    }

    /// The frame-rate executor inside either stage, mutably.
    pub(crate) fn frames_mut(&mut self) -> &mut S1Executor {
        match self {
            Self::Frame { exec, .. } => exec,
            Self::Servo(s) => s.frames_mut(),
        }
    }
}
