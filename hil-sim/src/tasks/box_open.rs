//! Box opening: the left hand holds the box down, the right hand inserts a blade into the
//! seam between the flaps and draws it along the seam to cut the tape.
//!
//! **Configurations** (10): box positions (2 depths × 5 lateral positions), index
//! `lateral · 2 + depth`; each box's seam is 2–3 mm wide.
//!
//! **Motion.** The left hand presses on the left flap; the blade (tip 10 cm below the right
//! effector) is brought 3 cm above the seam, lowered 6 mm into it, drawn 14 cm along it and
//! lifted out. The blade's pose in the hand varies per episode (σ 0.06 mm).
//!
//! **Success.** When the blade tip passes the box top, its centre is within the seam's
//! clearance `(w − 1 mm)/2` (a 1 mm blade in a `w` = 2–3 mm seam: 0.5–1 mm) and the box is
//! held down; otherwise the blade cuts into the cardboard. Once in, the seam guides the
//! blade; the tape is cut if the blade runs at least 12 cm along the seam at 2 mm depth or
//! more before it comes out. Opening the flaps afterwards is not simulated.
//!
//! **Base policy errors** (paper §4.5): a consistent leftward (+y) blade bias of about
//! 0.8 mm, slightly larger for boxes further left.
//!
//! Episode: 180 frames (6 s).

use super::{
    ArmPlan, Failure, HOME, Plant, Reset, Skill, StepOutcome, TABLE_Z, TaskKind, TaskStatus,
    compose_state, gripper_crossing, initial_action, outcome_of, step_body,
};
use crate::body::{Body, BodyParams};
use crate::geometry::{Vec3, vec3};
use crate::layout::{Action, Effector, RIGHT_GRIPPER, State};
use crate::rng::SimRng;
use crate::trajectory::Path;
use protocol::Outcome;

/// Number of configurations.
pub const CONFIGS: usize = 10;
/// Episode length, frames.
pub const EPISODE_FRAMES: u32 = 180;

/// Height of the box top, m.
pub const BOX_TOP: f64 = TABLE_Z + 0.20;
/// Box depths (x of the box top centre), m.
pub const BOX_X: [f64; 2] = [0.48, 0.54];
/// Box lateral positions (y of the seam), m.
pub const BOX_Y: [f64; 5] = [-0.10, -0.07, -0.04, -0.01, 0.02];
/// Seam width per configuration, m.
pub const SEAM_WIDTHS: [f64; CONFIGS] = [
    0.0020, 0.0028, 0.0023, 0.0030, 0.0022, 0.0024, 0.0021, 0.0029, 0.0025, 0.0023,
];
/// Blade width, m.
pub const BLADE_WIDTH: f64 = 0.001;
/// Blade tip relative to the right end effector, m.
pub const BLADE_OFFSET: Vec3 = vec3(0.0, 0.0, -0.10);
/// Half-length of the seam along x, m.
pub const SEAM_HALF_LENGTH: f64 = 0.12;
/// Cut length that severs the tape, m.
pub const CUT_LENGTH: f64 = 0.12;
/// Blade depth that cuts the tape, m.
pub const CUT_DEPTH: f64 = 0.002;
/// How far above the box top the pressing hand may be and still hold it down, m.
pub const PRESS_TOLERANCE: f64 = 0.002;
/// Standard deviation of the blade's in-hand pose across the seam, m.
pub const IN_HAND_SIGMA: f64 = 0.00006;
/// Varied resets: standard deviation of the box's placement on the table (x, y), m.
pub const RESET_BOX_SIGMA: f64 = 0.005;
/// Base policy: leftward blade bias, m.
pub const LEFT_BIAS: f64 = 0.00082;
/// Base policy: extra leftward bias per 6 cm the box is further left, m.
pub const LEFT_BIAS_SLOPE: f64 = 0.00004;

/// What the cameras see.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scene {
    /// Centre of the seam on the box top (world).
    pub seam: Vec3,
    /// Seam width, m.
    pub width: f64,
}

impl Scene {
    /// Configuration `index` (`lateral · 2 + depth`).
    pub fn of(index: usize) -> Self {
        let index = index % CONFIGS;
        Self {
            seam: vec3(BOX_X[index % 2], BOX_Y[index / 2], BOX_TOP),
            width: SEAM_WIDTHS[index],
        }
    }

    pub(crate) fn from_obs(obs: &[f64; 12]) -> Self {
        Self {
            seam: vec3(obs[0], obs[1], obs[2]),
            width: obs[3],
        }
    }

    fn obs(&self, tip: Vec3, left: Vec3) -> [f64; 12] {
        let s = self.seam;
        [
            s[0], s[1], s[2], self.width, tip[0], tip[1], tip[2], left[0], left[1], left[2], 0.0,
            0.0,
        ]
    }

    /// The scene as a person resets it by hand: the box placed around this one's pose
    /// (the seam's height is the box's, unchanged).
    pub fn varied(&self, rng: &mut SimRng) -> Self {
        let mut s = *self;
        for k in 0..2 {
            s.seam[k] += rng.gauss(RESET_BOX_SIGMA);
        }
        s
    }

    pub(crate) fn perceived(&self, rng: &mut SimRng) -> Self {
        let mut s = *self;
        s.seam[0] += rng.gauss(0.001);
        s.seam[1] += rng.gauss(0.00004);
        s
    }

    pub(crate) fn features(&self) -> [f64; super::SCENE_FEATURES] {
        [
            (self.seam[0] - 0.51) / 0.03,
            (self.seam[1] + 0.04) / 0.06,
            (self.width - 0.0025) / 0.0005,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
        ]
    }

    /// Lateral offset of the blade from the seam the motion aims for under `skill`, m.
    pub fn aim_offset(&self, skill: Skill) -> f64 {
        let k = skill.error_scale();
        if k == 0.0 {
            0.0
        } else {
            (k * LEFT_BIAS) + (k * LEFT_BIAS_SLOPE) * (self.seam[1] + 0.04) / 0.06
        }
    }

    /// The motion for this scene under `skill`.
    pub fn plan(&self, skill: Skill) -> ArmPlan {
        let home_l = HOME[Effector::Left as usize];
        let home_r = HOME[Effector::Right as usize];
        let y = self.seam[1] + self.aim_offset(skill);
        let (x, z) = (self.seam[0], self.seam[2]);
        let hand = |tip: Vec3| tip - BLADE_OFFSET - home_r;
        let press = vec3(x, self.seam[1] + 0.10, z) - home_l;
        let right = Path::start([0.0; 3])
            .hold_until(6.0)
            .move_to(50.0, hand(vec3(x - 0.07, y, z + 0.03)))
            .move_to(86.0, hand(vec3(x - 0.07, y, z - 0.006)))
            .hold_until(92.0)
            .move_to(140.0, hand(vec3(x + 0.07, y, z - 0.006)))
            .move_to(160.0, hand(vec3(x + 0.07, y, z + 0.05)));
        let left = Path::start([0.0; 3])
            .hold_until(6.0)
            .move_to(40.0, press + vec3(0.0, 0.0, 0.03))
            .move_to(56.0, press + vec3(0.0, 0.0, -0.003))
            .hold_until(150.0)
            .move_to(170.0, press + vec3(0.0, 0.0, 0.05));
        ArmPlan {
            left,
            right,
            left_grip: Path::start([0.0]),
            right_grip: Path::start([1.0]),
        }
    }
}

/// Where the blade is in its life.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Blade {
    Above,
    Inserted { from_x: f64, to_x: f64 },
    Out,
}

/// The box-open plant.
#[derive(Debug, Clone, PartialEq)]
pub struct BoxOpen {
    index: usize,
    reset: Reset,
    scene: Scene,
    body: Body,
    /// The blade tip's offset from the right hand (world axes).
    blade_in_hand: Vec3,
    blade: Blade,
    tip_z: f64,
    status: TaskStatus,
    frame: u32,
    insertion_error: Option<f64>,
}

impl BoxOpen {
    /// Configuration `index`; `rng` draws the blade's in-hand pose.
    pub fn new(index: usize, reset: Reset, params: BodyParams, rng: &mut SimRng) -> Self {
        let scene = match reset {
            Reset::Nominal => Scene::of(index),
            Reset::Varied => Scene::of(index).varied(rng),
        };
        let initial = initial_action(Vec3::zeros(), Vec3::zeros(), [0.0, 1.0]);
        let body = Body::new(params, HOME, &initial);
        let blade_in_hand = BLADE_OFFSET + vec3(0.0, rng.gauss(IN_HAND_SIGMA), 0.0);
        let tip_z = body.holding(Effector::Right, &blade_in_hand)[2];
        Self {
            index,
            reset,
            scene,
            body,
            blade_in_hand,
            blade: Blade::Above,
            tip_z,
            status: TaskStatus::Running,
            frame: 0,
            insertion_error: None,
        }
    }

    /// Configuration index.
    pub fn index(&self) -> usize {
        self.index
    }

    /// How the scene was reset.
    pub fn reset(&self) -> Reset {
        self.reset
    }

    /// The true scene.
    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    /// Blade centre minus seam centre (+y: left) when the blade passed the box top, m.
    pub fn insertion_error(&self) -> Option<f64> {
        self.insertion_error
    }

    /// The seam's clearance on each side of the blade, m.
    pub fn clearance(&self) -> f64 {
        (self.scene.width - BLADE_WIDTH) / 2.0
    }
}

impl Plant for BoxOpen {
    fn step(&mut self, issued: &Action) -> StepOutcome {
        let mut grip_before = self.body.measured(RIGHT_GRIPPER);
        let scene = self.scene;
        let clearance = self.clearance();
        let blade_in_hand = self.blade_in_hand;
        let blade = &mut self.blade;
        let tip_z = &mut self.tip_z;
        let status = &mut self.status;
        let insertion_error = &mut self.insertion_error;
        step_body(&mut self.body, issued, |body, _| {
            let grip = body.measured(RIGHT_GRIPPER);
            let crossing = gripper_crossing(grip_before, grip);
            grip_before = grip;
            let tip = body.holding(Effector::Right, &blade_in_hand);
            let before = *tip_z;
            *tip_z = tip[2];
            if status.is_terminal() {
                return;
            }
            if crossing == Some(false) {
                *status = TaskStatus::Failed(Failure::Dropped);
                return;
            }
            let left = body.world(Effector::Left);
            let pressed = left[2] <= scene.seam[2] + PRESS_TOLERANCE
                && (left[0] - scene.seam[0]).abs() <= 0.15
                && (left[1] - scene.seam[1]).abs() <= 0.15;
            let top = scene.seam[2];
            match *blade {
                Blade::Above if before > top && tip[2] <= top => {
                    let error = tip[1] - scene.seam[1];
                    *insertion_error = Some(error);
                    if error.abs() > clearance || (tip[0] - scene.seam[0]).abs() > SEAM_HALF_LENGTH
                    {
                        *status = TaskStatus::Failed(Failure::BladeOffSeam);
                    } else if !pressed {
                        *status = TaskStatus::Failed(Failure::BoxSlipped);
                    } else {
                        *blade = Blade::Inserted {
                            from_x: tip[0],
                            to_x: tip[0],
                        };
                    }
                }
                Blade::Inserted { from_x, to_x } => {
                    if tip[2] > top {
                        *blade = Blade::Out;
                        *status = if to_x - from_x >= CUT_LENGTH {
                            TaskStatus::Succeeded
                        } else {
                            TaskStatus::Failed(Failure::CutIncomplete)
                        };
                    } else if !pressed {
                        *status = TaskStatus::Failed(Failure::BoxSlipped);
                    } else if top - tip[2] >= CUT_DEPTH {
                        *blade = Blade::Inserted {
                            from_x,
                            to_x: to_x.max(tip[0]),
                        };
                    }
                }
                _ => {}
            }
        });
        self.frame += 1;
        StepOutcome {
            frame: self.frame,
            status: self.status,
        }
    }

    fn observe(&self) -> State {
        let tip = self.body.holding(Effector::Right, &self.blade_in_hand);
        let flags = [
            matches!(self.blade, Blade::Inserted { .. }),
            matches!(self.blade, Blade::Inserted { from_x, to_x } if to_x - from_x >= CUT_LENGTH),
            matches!(self.blade, Blade::Out),
            false,
            false,
            false,
            false,
            false,
        ];
        compose_state(
            &self.body,
            TaskKind::BoxOpen,
            &self.scene.obs(tip, self.body.world(Effector::Left)),
            &flags,
            self.frame,
            EPISODE_FRAMES,
        )
    }

    fn outcome(&self) -> Outcome {
        outcome_of(self.status)
    }

    fn status(&self) -> TaskStatus {
        self.status
    }

    fn frame(&self) -> u32 {
        self.frame
    }

    fn body(&self) -> &Body {
        &self.body
    }
}
