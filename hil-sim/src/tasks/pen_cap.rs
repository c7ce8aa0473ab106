//! Pen capping: the left hand holds a pen, the right hand picks up the cap from the table and
//! pushes it onto the pen.
//!
//! **Configurations** (12): 4 initial hand states × 3 cap positions, index `hand · 3 + cap`.
//! The hand state sets where both arms start and, through it, where the pen is brought to
//! meet the cap. The pen's pose in the left hand varies per episode (σ 0.8 mm, set by hand at
//! reset and not enumerated, as in the paper).
//!
//! **Motion.** The right hand grasps the standing cap from above: the fingers close along x
//! and centre the cap in x; an error along y (the finger pads' length, ±12 mm) or z stays in
//! the hand. It carries the cap's mouth 3 cm above the pen tip, lowers it 4.5 cm, releases.
//!
//! **Success.** When the cap's mouth passes the pen tip, the bimanual relative pose (mouth
//! to tip, across the pen's axis) is within the 5 mm insertion clearance (beyond it the cap
//! deflects and jams: no amount of pushing recovers); the cap is pushed at least 12 mm on
//! and then released.
//!
//! **Base policy errors** (paper §4.5, "similar motion trajectories across different cap
//! positions"): it adapts only 30 % of the way to the cap's position when grasping (the rest
//! stays as an in-hand offset) and to the pen tip's meeting point when aligning. The
//! calibrated base policy carries 1.1 times this error (`VlaFaults::systematic`: it adapts
//! 23 % of the way).
//!
//! Episode: 150 frames (5 s).

use super::{
    ArmPlan, Failure, HOME, Plant, Reset, Skill, StepOutcome, TABLE_Z, TaskKind, TaskStatus,
    compose_state, gripper_crossing, initial_action, outcome_of, step_body,
};
use crate::body::{Body, BodyParams};
use crate::geometry::{Vec3, vec3};
use crate::layout::{Action, Effector, LEFT_GRIPPER, RIGHT_GRIPPER, State};
use crate::rng::SimRng;
use crate::trajectory::Path;
use protocol::Outcome;

/// Number of configurations.
pub const CONFIGS: usize = 12;
/// Episode length, frames.
pub const EPISODE_FRAMES: u32 = 150;

/// Pen tip relative to the left end effector (pen held upright), m.
pub const PEN_OFFSET: Vec3 = vec3(0.0, 0.0, 0.07);
/// Cap mouth relative to the point the fingers hold (cap centre), m.
pub const MOUTH_OFFSET: Vec3 = vec3(0.0, 0.0, -0.025);
/// Where the pen tip meets the cap for the mean hand state (world), m.
pub const MEET: Vec3 = vec3(0.45, 0.02, 1.00);
/// Fraction of the initial left-hand offset by which the meeting point moves.
pub const MEET_GAIN: f64 = 0.1;
/// Mean cap position (centre of the standing cap, world), m.
pub const CAP_MEAN: Vec3 = vec3(0.48, -0.12, TABLE_Z + 0.025);
/// Cap positions relative to [`CAP_MEAN`], m.
pub const CAP_OFFSETS: [Vec3; 3] = [
    vec3(-0.015, -0.012, 0.0),
    vec3(0.0, 0.0, 0.0),
    vec3(0.015, 0.012, 0.0),
];
/// Initial left-hand offsets from home per hand state, m.
pub const LEFT_STARTS: [Vec3; 4] = [
    vec3(-0.0286, -0.0214, 0.03),
    vec3(0.100, -0.0071, -0.02),
    vec3(-0.0929, 0.0357, 0.01),
    vec3(0.0786, 0.0643, -0.03),
];
/// Initial right-hand offsets from home per hand state, m.
pub const RIGHT_STARTS: [Vec3; 4] = [
    vec3(0.0, 0.0, 0.0),
    vec3(0.05, -0.03, 0.02),
    vec3(-0.04, 0.02, -0.03),
    vec3(0.03, 0.05, 0.04),
];
/// Insertion clearance across the pen axis, m.
pub const CLEARANCE: f64 = 0.005;
/// Push-on depth at which the cap is seated, m.
pub const SEAT_DEPTH: f64 = 0.012;
/// Half-width the closing fingers centre the cap over (x), m.
pub const CENTRING_RANGE: f64 = 0.015;
/// Half-length of the finger pads (y), m.
pub const PAD_HALF_LENGTH: f64 = 0.012;
/// Standard deviation of the pen's in-hand pose across the axis, m.
pub const IN_HAND_SIGMA: f64 = 0.0008;
/// Varied resets: standard deviation of the cap's placement on the table (x, y), m.
pub const RESET_CAP_SIGMA: f64 = 0.003;
/// Varied resets: standard deviation of each hand's start offset from its state's, m.
pub const RESET_HAND_SIGMA: f64 = 0.01;
/// Base policy: fraction of the cap's and the meeting point's variation it adapts to.
pub const ADAPTATION: f64 = 0.3;

/// What the cameras see.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scene {
    /// Cap centre on the table (world).
    pub cap: Vec3,
    /// Initial left-hand offset from home (the hand state as seen).
    pub left_start: Vec3,
    /// Initial right-hand offset from home.
    pub right_start: Vec3,
}

impl Scene {
    /// Configuration `index` (`hand · 3 + cap`).
    pub fn of(index: usize) -> Self {
        let hand = (index / 3) % 4;
        Self {
            cap: CAP_MEAN + CAP_OFFSETS[index % 3],
            left_start: LEFT_STARTS[hand],
            right_start: RIGHT_STARTS[hand],
        }
    }

    pub(crate) fn from_obs(obs: &[f64; 12]) -> Self {
        Self {
            cap: vec3(obs[0], obs[1], obs[2]),
            left_start: vec3(obs[3], obs[4], obs[5]),
            right_start: vec3(obs[6], obs[7], obs[8]),
        }
    }

    fn obs(&self, tip: Vec3) -> [f64; 12] {
        let (c, l, r) = (self.cap, self.left_start, self.right_start);
        [
            c[0], c[1], c[2], l[0], l[1], l[2], r[0], r[1], r[2], tip[0], tip[1], tip[2],
        ]
    }

    /// The scene as a person resets it by hand: cap and both hand starts jittered
    /// around this one's (the cap stays on the table).
    pub fn varied(&self, rng: &mut SimRng) -> Self {
        let mut s = *self;
        for k in 0..2 {
            s.cap[k] += rng.gauss(RESET_CAP_SIGMA);
        }
        for k in 0..3 {
            s.left_start[k] += rng.gauss(RESET_HAND_SIGMA);
            s.right_start[k] += rng.gauss(RESET_HAND_SIGMA);
        }
        s
    }

    pub(crate) fn perceived(&self, rng: &mut SimRng) -> Self {
        let mut s = *self;
        for k in 0..2 {
            s.cap[k] += rng.gauss(0.0004);
            s.left_start[k] += rng.gauss(0.002);
        }
        s
    }

    pub(crate) fn features(&self) -> [f64; super::SCENE_FEATURES] {
        [
            (self.cap[0] - CAP_MEAN[0]) / 0.015,
            (self.cap[1] - CAP_MEAN[1]) / 0.012,
            self.left_start[0] / 0.1,
            self.left_start[1] / 0.1,
            self.left_start[2] / 0.03,
            self.right_start[0] / 0.05,
            self.right_start[1] / 0.05,
            self.right_start[2] / 0.04,
        ]
    }

    /// Where the pen tip meets the cap (world), without the in-hand variation.
    pub fn meeting_point(&self) -> Vec3 {
        MEET + self.left_start * MEET_GAIN
    }

    /// The motion for this scene under `skill`.
    pub fn plan(&self, skill: Skill) -> ArmPlan {
        let home_l = HOME[Effector::Left as usize];
        let home_r = HOME[Effector::Right as usize];
        let meet = self.meeting_point();
        // The part of the variation it does not adapt to, scaled (k = 1: ADAPTATION).
        let k = skill.error_scale();
        let gain = if k == 0.0 {
            1.0
        } else {
            ADAPTATION + (1.0 - k) * (1.0 - ADAPTATION)
        };
        // Where the hand goes for the cap, and where it believes the pen tip will be.
        let grasp = CAP_MEAN + (self.cap - CAP_MEAN) * gain;
        let tip = MEET + (meet - MEET) * gain;
        let hand_for_mouth = |mouth: Vec3| mouth - MOUTH_OFFSET - home_r;
        let g = grasp - home_r;
        let pre = hand_for_mouth(tip + vec3(0.0, 0.0, 0.03));
        let inserted = hand_for_mouth(tip + vec3(0.0, 0.0, -0.015));
        let right = Path::start(self.right_start)
            .hold_until(6.0)
            .move_to(34.0, g + vec3(0.0, 0.0, 0.06))
            .move_to(46.0, g)
            .hold_until(52.0)
            .move_to(86.0, pre)
            .hold_until(92.0)
            .move_to(122.0, inserted)
            .hold_until(130.0)
            .move_to(146.0, inserted + vec3(0.0, 0.0, 0.06));
        let left = Path::start(self.left_start)
            .hold_until(6.0)
            .move_to(60.0, meet - PEN_OFFSET - home_l);
        ArmPlan {
            left,
            right,
            left_grip: Path::start([1.0]),
            right_grip: Path::start([0.0])
                .hold_until(46.0)
                .move_to(50.0, [1.0])
                .hold_until(124.0)
                .move_to(128.0, [0.0]),
        }
    }
}

/// Where the cap is in its life.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Cap {
    OnTable,
    /// Held at `offset` (its centre) from the right hand (world axes).
    Held {
        offset: Vec3,
    },
    Engaged {
        offset: Vec3,
        seated: bool,
    },
    Released,
}

/// The pen-cap plant.
#[derive(Debug, Clone, PartialEq)]
pub struct PenCap {
    index: usize,
    reset: Reset,
    scene: Scene,
    body: Body,
    /// The pen tip's offset from the left hand (world axes).
    pen_in_hand: Vec3,
    cap: Cap,
    status: TaskStatus,
    frame: u32,
    misalignment: Option<f64>,
    /// Mouth height above the tip at the last sub-step, for the crossing test.
    mouth_z: Option<f64>,
}

impl PenCap {
    /// Configuration `index`; `rng` draws the pen's in-hand pose.
    pub fn new(index: usize, reset: Reset, params: BodyParams, rng: &mut SimRng) -> Self {
        let scene = match reset {
            Reset::Nominal => Scene::of(index),
            Reset::Varied => Scene::of(index).varied(rng),
        };
        let initial = initial_action(scene.left_start, scene.right_start, [1.0, 0.0]);
        let pen_in_hand =
            PEN_OFFSET + vec3(rng.gauss(IN_HAND_SIGMA), rng.gauss(IN_HAND_SIGMA), 0.0);
        Self {
            index,
            reset,
            scene,
            body: Body::new(params, HOME, &initial),
            pen_in_hand,
            cap: Cap::OnTable,
            status: TaskStatus::Running,
            frame: 0,
            misalignment: None,
            mouth_z: None,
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

    /// Misalignment across the pen axis when the cap's mouth passed the pen tip, m.
    pub fn misalignment(&self) -> Option<f64> {
        self.misalignment
    }

    fn tip(body: &Body, pen_in_hand: Vec3) -> Vec3 {
        body.holding(Effector::Left, &pen_in_hand)
    }

    /// The held cap's mouth (world).
    fn mouth(body: &Body, offset: &Vec3) -> Vec3 {
        body.holding(Effector::Right, offset) + MOUTH_OFFSET
    }
}

impl Plant for PenCap {
    fn step(&mut self, issued: &Action) -> StepOutcome {
        let mut right_before = self.body.measured(RIGHT_GRIPPER);
        let mut left_before = self.body.measured(LEFT_GRIPPER);
        let scene = self.scene;
        let pen_in_hand = self.pen_in_hand;
        let cap = &mut self.cap;
        let status = &mut self.status;
        let misalignment = &mut self.misalignment;
        let mouth_z_before = &mut self.mouth_z;
        step_body(&mut self.body, issued, |body, _| {
            let right = body.measured(RIGHT_GRIPPER);
            let left = body.measured(LEFT_GRIPPER);
            let right_crossing = gripper_crossing(right_before, right);
            let left_crossing = gripper_crossing(left_before, left);
            right_before = right;
            left_before = left;
            if status.is_terminal() {
                return;
            }
            if left_crossing == Some(false) {
                *status = TaskStatus::Failed(Failure::Dropped);
                return;
            }
            let hand = body.world(Effector::Right);
            let tip = Self::tip(body, pen_in_hand);
            match (*cap, right_crossing) {
                (Cap::OnTable, Some(true)) => {
                    let d = scene.cap - hand;
                    if d[0].abs() <= CENTRING_RANGE
                        && d[1].abs() <= PAD_HALF_LENGTH
                        && d[2].abs() <= CENTRING_RANGE
                    {
                        *cap = Cap::Held {
                            offset: vec3(0.0, d[1], d[2]),
                        };
                    } else {
                        *status = TaskStatus::Failed(Failure::MissedGrasp);
                    }
                }
                (Cap::Held { .. }, Some(false)) => {
                    *cap = Cap::Released;
                    *status = TaskStatus::Failed(Failure::Dropped);
                }
                (Cap::Engaged { seated, .. }, Some(false)) => {
                    *cap = Cap::Released;
                    *status = if seated {
                        TaskStatus::Succeeded
                    } else {
                        TaskStatus::Failed(Failure::Dropped)
                    };
                }
                (Cap::Held { offset }, None) => {
                    let r = Self::mouth(body, &offset) - tip;
                    if let Some(before) = *mouth_z_before
                        && before > 0.0
                        && r[2] <= 0.0
                    {
                        let lateral = r[0].hypot(r[1]);
                        *misalignment = Some(lateral);
                        if lateral <= CLEARANCE {
                            *cap = Cap::Engaged {
                                offset,
                                seated: false,
                            };
                        } else {
                            *status = TaskStatus::Failed(Failure::CapJammed);
                        }
                    }
                    *mouth_z_before = Some(r[2]);
                }
                (Cap::Engaged { offset, seated }, None) => {
                    let r = Self::mouth(body, &offset) - tip;
                    if !seated && -r[2] >= SEAT_DEPTH {
                        *cap = Cap::Engaged {
                            offset,
                            seated: true,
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
        let flags = [
            matches!(self.cap, Cap::Held { .. } | Cap::Engaged { .. }),
            matches!(self.cap, Cap::Engaged { .. }),
            matches!(self.cap, Cap::Engaged { seated: true, .. }),
            matches!(self.cap, Cap::Released),
            self.status == TaskStatus::Failed(Failure::CapJammed),
            false,
            false,
            false,
        ];
        compose_state(
            &self.body,
            TaskKind::PenCap,
            &self.scene.obs(Self::tip(&self.body, self.pen_in_hand)),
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
