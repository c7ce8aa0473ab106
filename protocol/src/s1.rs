//! The S1 reference platform in one place: every S1 fact the other crates build on.
//!
//! S1 is the bimanual robot of the method paper: a 31-dim action at 30 Hz (left arm,
//! right arm and torso as 9-dim Cartesian targets, two grippers, head pan and tilt), a
//! 64-dim state, a latency budget of `n = 6` frames (200 ms) and a base chunk horizon
//! `H = 32`. The residual actor may change the arms and the grippers only. The CAN layout
//! of the same robot is [`crate::can::CanLayout::S1`].

use crate::config::LoopConfig;

/// Action dimensions per frame.
pub const ACTION_DIMS: usize = 31;
/// State dimensions sent with each chunk request.
pub const STATE_DIMS: usize = 64;
/// Latency budget `n` in frames: a chunk is requested `n` frames before its handover.
pub const BUDGET: usize = 6;
/// Frames of each region of a chunk's objective, `n`: the committed region `[0, n)` and
/// the execution region `[n, 2n)`; decision `k` is at frame `k·n`. Under the timing model
/// it equals the latency budget [`BUDGET`]; this name is for lengths and offsets of the
/// regions, that one for deadlines.
pub const REGION_FRAMES: usize = BUDGET;
/// Base chunk horizon `H` in frames.
pub const HORIZON: usize = 32;
/// Control frame rate in Hz.
pub const FRAME_RATE_HZ: u32 = 30;

/// First action dim of the left arm (9 dims).
pub const LEFT_ARM: usize = 0;
/// First action dim of the right arm (9 dims).
pub const RIGHT_ARM: usize = 9;
/// First action dim of the torso (9 dims).
pub const TORSO: usize = 18;
/// Left gripper action dim.
pub const LEFT_GRIPPER: usize = 27;
/// Right gripper action dim.
pub const RIGHT_GRIPPER: usize = 28;
/// Head pan action dim.
pub const HEAD_PAN: usize = 29;
/// Head tilt action dim.
pub const HEAD_TILT: usize = 30;

/// Cartesian end effectors: left arm, right arm and torso, in that order from [`LEFT_ARM`].
pub const EFFECTORS: usize = 3;
/// Action dims of one end effector's block: its position, then its rotation (6D).
pub const EFFECTOR_DIMS: usize = 9;
/// Dims of one end effector's position, and of its linear velocity: x, y, z.
pub const POSITION_DIMS: usize = 3;
/// First state dim of the end-effector velocities, right after the measured pose of every
/// action dim (`0..ACTION_DIMS`).
pub const VELOCITY_BASE: usize = ACTION_DIMS;
/// State dims of the end-effector velocities: [`POSITION_DIMS`] per effector, in effector
/// order (`VELOCITY_BASE..VELOCITY_BASE + VELOCITY_DIMS`), m/s.
pub const VELOCITY_DIMS: usize = EFFECTORS * POSITION_DIMS;

/// Number of trainable action dims.
pub const TRAINABLE: usize = 20;

/// The action dims a residual actor may change, ascending: both arms and both grippers.
/// Torso and head keep the base policy's actions.
pub const TRAINABLE_DIMS: [usize; TRAINABLE] = [
    0,
    1,
    2,
    3,
    4,
    5,
    6,
    7,
    8, // left arm
    9,
    10,
    11,
    12,
    13,
    14,
    15,
    16,
    17, // right arm
    LEFT_GRIPPER,
    RIGHT_GRIPPER,
];

/// Largest |residual| the actor may add per trainable dim and frame.
pub const RESIDUAL_BOUND: f32 = 0.05;

/// The loop configuration both sides agree on at connect time.
pub const LOOP: LoopConfig = LoopConfig {
    action_dims: ACTION_DIMS as u16,
    frame_rate_hz: FRAME_RATE_HZ as u16,
    budget_frames: BUDGET as u16,
    horizon_frames: HORIZON as u16,
};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trainable_dims_are_the_arms_and_grippers_in_order() {
        assert!(TRAINABLE_DIMS.windows(2).all(|w| w[0] < w[1]));
        assert!(TRAINABLE_DIMS.iter().all(|&d| d < ACTION_DIMS));
        assert!(TRAINABLE_DIMS[..18].iter().all(|&d| d < TORSO));
        assert_eq!(LOOP.validate(), Ok(()));
    }

    #[test]
    fn effector_blocks_tile_the_action_up_to_the_grippers() {
        assert_eq!(RIGHT_ARM, LEFT_ARM + EFFECTOR_DIMS);
        assert_eq!(TORSO, RIGHT_ARM + EFFECTOR_DIMS);
        assert_eq!(LEFT_GRIPPER, LEFT_ARM + EFFECTORS * EFFECTOR_DIMS);
        const { assert!(POSITION_DIMS <= EFFECTOR_DIMS) };
        const { assert!(VELOCITY_BASE + VELOCITY_DIMS <= STATE_DIMS) };
    }
}
