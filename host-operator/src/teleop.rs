//! Where an absolute intervention's frames come from: a teleoperation source.
//!
//! An absolute intervention replaces the chunk's frames from the execution region on
//! (`[n, H)`) with the person's. A [`TeleopSource`] writes them. The one here,
//! [`VelocityTarget`], integrates velocity commands (the gamepad's sticks in absolute mode;
//! zero for the keyboard's hold) into an absolute target that starts where the robot is.
//! A leader arm or a tracked hand streams target poses instead:
//! [`crate::pose_stream::UdpPoseSource`]. The mapping file's `[teleop] source` picks one
//! ([`from_config`]).

use crate::Action;
use crate::config::{TeleopConfig, TeleopKind};
use crate::keyboard::DeviceError;
use crate::pose_stream::UdpPoseSource;
use host_core::DecisionInput;
use protocol::s1::{ACTION_DIMS, FRAME_RATE_HZ, REGION_FRAMES};

/// Writes an absolute intervention's frames.
pub trait TeleopSource {
    /// An absolute intervention starts (or goes on) on the chunk for `input`: writes
    /// `frames`, the chunk's frames `[n, H)`, from `velocity` (per action dim, units per
    /// second).
    fn targets(
        &mut self,
        input: &DecisionInput<'_>,
        velocity: &[f32; ACTION_DIMS],
        frames: &mut [Action],
    );

    /// What an absolute intervention does with this source, for the session's lines.
    fn describe(&self) -> String {
        "holding the pose".to_owned()
    }

    /// What the source did in the session, printed at its end (none by default).
    fn report(&self) -> Option<String> {
        None
    }
}

/// The source `config` names, started (a UDP source binds its socket here, so a taken
/// port fails before the session starts).
pub fn from_config(config: &TeleopConfig) -> Result<Box<dyn TeleopSource>, DeviceError> {
    match config.source {
        TeleopKind::Velocity => Ok(Box::new(VelocityTarget)),
        TeleopKind::Udp => {
            let key = match &config.udp.key {
                Some(path) => Some(host_core::session::read_key(path).map_err(|source| {
                    DeviceError::PoseKey {
                        listen: config.udp.listen.clone(),
                        source,
                    }
                })?),
                None => None,
            };
            let source = UdpPoseSource::start(&config.udp, key).map_err(|source| {
                DeviceError::PoseStream {
                    listen: config.udp.listen.clone(),
                    source,
                }
            })?;
            Ok(Box::new(source))
        }
    }
}

/// Velocity commands integrated into an absolute target.
///
/// Each chunk's target starts at the last committed frame of its request (`n - 1`: the pose
/// the executor issues just before the region this chunk decides) and moves by
/// `velocity / frame rate` per frame. The next request's committed frames are this chunk's
/// executed ones, so the target integrates across chunks without drifting from what the
/// robot really issued. Velocity zero holds the robot where it is.
#[derive(Debug, Clone, Copy, Default)]
pub struct VelocityTarget;

impl TeleopSource for VelocityTarget {
    fn targets(
        &mut self,
        input: &DecisionInput<'_>,
        velocity: &[f32; ACTION_DIMS],
        frames: &mut [Action],
    ) {
        let start = input.request.committed[REGION_FRAMES - 1];
        let dt = 1.0 / FRAME_RATE_HZ as f32;
        for (i, frame) in frames.iter_mut().enumerate() {
            let t = (i + 1) as f32 * dt;
            for ((x, s), v) in frame.0.iter_mut().zip(start.0.iter()).zip(velocity) {
                *x = s + v * t;
            }
        }
    }
}
