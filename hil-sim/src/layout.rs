//! The S1 action and state layout the simulator uses.
//!
//! **Action (31 dims, 30 Hz).** Three 9-dim Cartesian delta poses, then grippers and head:
//!
//! | dims | meaning |
//! |---|---|
//! | `0..3` / `9..12` / `18..21` | left arm / right arm / torso end-effector position, metres, as an offset from that effector's home position |
//! | `3..9` / `12..18` / `21..27` | its rotation in the 6D representation (first two columns of the rotation matrix relative to home), minus the identity's columns, so all zeros is "home orientation" |
//! | `27`, `28` | left, right gripper: 0 open, 1 closed |
//! | `29`, `30` | head pan, tilt, radians |
//!
//! Every dimension is a *position* target (the executor limits velocity, acceleration and
//! jerk of these values), and [`protocol::Action::ZERO`] is the home pose with open
//! grippers. The tasks are position tasks: the plant decodes each effector's six rotation
//! numbers into a proper rotation (orthonormalised, `geometry.rs`) and tracks it along the
//! sphere of rotations, and measures back that rotation's six numbers; the base policy
//! commands the identity, and orientations do not enter success (what a hand holds keeps
//! its offset in world axes).
//!
//! **Trainable dims (20).** Left arm 9 + right arm 9 + both grippers ([`TRAINABLE_DIMS`]):
//! the paper's "20 arm-action dimensions"; the torso and head are left to the base policy.
//!
//! **State (64 dims).** Measured, in the action's frame where it has one:
//!
//! | dims | meaning |
//! |---|---|
//! | `0..31` | measured pose of every action dimension (same layout as the action) |
//! | `31..40` | left, right, torso end-effector linear velocity, m/s |
//! | `40..52` | task observation: the scene as the cameras see it (see each task) |
//! | `52..60` | task progress flags (held, released, inserted, ...; see each task) |
//! | `60..63` | task one-hot: toss, pen-cap, box-open |
//! | `63` | episode progress, frame / episode length |

pub use protocol::s1::{
    ACTION_DIMS, BUDGET, EFFECTOR_DIMS, EFFECTORS, FRAME_RATE_HZ, HEAD_PAN, HEAD_TILT, HORIZON,
    LEFT_ARM, LEFT_GRIPPER, POSITION_DIMS, RESIDUAL_BOUND, RIGHT_ARM, RIGHT_GRIPPER, STATE_DIMS,
    TORSO, TRAINABLE, TRAINABLE_DIMS, VELOCITY_BASE, VELOCITY_DIMS,
};

use crate::geometry::{Vec3, vec3};

/// One S1 action frame.
pub type Action = protocol::Action<ACTION_DIMS>;
/// One S1 state.
pub type State = protocol::State<STATE_DIMS>;

/// The three Cartesian end effectors.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Effector {
    /// Left arm.
    Left = 0,
    /// Right arm.
    Right = 1,
    /// Torso.
    Torso = 2,
}

impl Effector {
    /// All three, in layout order.
    pub const ALL: [Self; EFFECTORS] = [Self::Left, Self::Right, Self::Torso];

    /// First action dim of this effector's 9-dim block (its x position).
    pub const fn base(self) -> usize {
        LEFT_ARM + EFFECTOR_DIMS * self as usize
    }

    /// First state dim of this effector's velocity.
    pub const fn velocity_base(self) -> usize {
        VELOCITY_BASE + POSITION_DIMS * self as usize
    }
}

/// First state dim of the task observation (right after the effector velocities).
pub const OBS_BASE: usize = VELOCITY_BASE + VELOCITY_DIMS;
/// Task observation dims.
pub const OBS_DIMS: usize = 12;
/// First state dim of the task progress flags.
pub const FLAGS_BASE: usize = 52;
/// Task progress flag dims.
pub const FLAGS_DIMS: usize = 8;
/// First state dim of the task one-hot.
pub const TASK_ONE_HOT: usize = 60;
/// State dim of episode progress.
pub const PROGRESS: usize = 63;

/// State dims the controller fills in from its own measurements: poses and velocities.
pub const PROPRIO_DIMS: core::ops::Range<usize> = 0..OBS_BASE;

/// The controller's state: measured poses (`0..31`) and effector velocities (`31..40`);
/// everything the controller cannot measure is zero.
pub fn proprio_state(measured: &[f32; ACTION_DIMS], velocity: &[f32; VELOCITY_DIMS]) -> State {
    let mut s = [0.0f32; STATE_DIMS];
    s[..ACTION_DIMS].copy_from_slice(measured);
    for e in Effector::ALL {
        let b = e.velocity_base();
        let v = 3 * e as usize;
        s[b..b + 3].copy_from_slice(&velocity[v..v + 3]);
    }
    protocol::State(s)
}

/// What the robot itself measures of `state`: the poses and velocities (dims
/// `0..OBS_BASE`); the scene, progress flags, task one-hot and episode progress are zero.
pub fn proprio_only(state: &State) -> State {
    let mut s = *state;
    for x in &mut s.0[OBS_BASE..] {
        *x = 0.0;
    }
    s
}

/// The position of `effector` in an action (offset from its home).
pub fn position(action: &Action, effector: Effector) -> Vec3 {
    let b = effector.base();
    vec3(
        f64::from(action.0[b]),
        f64::from(action.0[b + 1]),
        f64::from(action.0[b + 2]),
    )
}

/// Sets the position of `effector` in an action.
pub fn set_position(action: &mut Action, effector: Effector, p: Vec3) {
    let b = effector.base();
    for (k, x) in p.iter().enumerate() {
        action.0[b + k] = *x as f32;
    }
}

/// The position of `effector` in a state (same dims as the action).
pub fn state_position(state: &State, effector: Effector) -> Vec3 {
    let b = effector.base();
    vec3(
        f64::from(state.0[b]),
        f64::from(state.0[b + 1]),
        f64::from(state.0[b + 2]),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trainable_dims_are_the_arms_and_grippers() {
        assert!(TRAINABLE_DIMS.windows(2).all(|w| w[0] < w[1]));
        assert!(TRAINABLE_DIMS.iter().all(|&d| d < 18 || d == 27 || d == 28));
        assert_eq!(FLAGS_BASE + FLAGS_DIMS, TASK_ONE_HOT);
        assert_eq!(OBS_BASE + OBS_DIMS, FLAGS_BASE);
        assert_eq!(OBS_BASE, 40);
        assert_eq!(Effector::Right.base(), RIGHT_ARM);
        assert_eq!(Effector::Torso.base(), TORSO);
        assert_eq!(Effector::Torso.velocity_base() + POSITION_DIMS, OBS_BASE);
    }
}
