//! Dynamic tossing: grasp an object from the table and toss it into a bin.
//!
//! **Configurations** (18): 3 object positions × 6 bins (near / mid / far at 0.50 / 0.75 /
//! 1.00 m from the release point, 20° to the left or right), index `object · 6 + bin`.
//!
//! **Motion.** The right arm approaches, grasps (gripper closed within 2.5 cm of the object
//! centre), winds up, then swings along a straight line at 40° elevation: a raised-cosine
//! acceleration over 15 frames (0.5 s), a 5-frame cruise during which the gripper opens, a
//! follow-through. The object leaves at the sub-step at which the gripper aperture crosses
//! one half, from the hand's position then and with the hand's mean velocity over the
//! fingers' opening (from the moment they begin to part, about 50 ms): a loosening grip
//! carries the object with the hand's motion over that time, not with one instant's
//! vibration. Its flight is ballistic.
//!
//! **Success.** The object's centre crosses the bin's opening plane (0.30 m) inside the
//! opening shrunk by half the object's half-extent on each side: the 12 cm × 7 cm opening
//! (long side along the throw) and the 7 cm × 6 cm object give ±4.25 cm along the throw and
//! ±2.0 cm across it. An object overhanging the rim by more than that deflects off it.
//!
//! **Why it is hard.** The swing needs about 1.2–2.2 m/s at release, built up over three
//! chunk windows under a 14 m/s² acceleration limit, and a 1 % error in release speed moves
//! the landing point by 1–2 cm. A pause at a chunk boundary brings the arm to rest; the
//! remaining swing cannot rebuild the speed before the release.
//!
//! **Base policy errors** (paper §4.5): release speed regresses toward the mid distance's
//! (overshoots near bins, undershoots far ones) and runs 1 % short overall; the bearing
//! drifts outward (left/right deviations on opposite sides) and with the object's position.
//! The constants below are the errors at full size; the calibrated base policy carries
//! 0.6 of them (`VlaFaults::systematic`), its sampling faults making up the rest of its
//! failures.
//!
//! Episode: 126 frames (4.2 s); the object leaves at frame 97 and lands by frame 116.

use super::{
    ArmPlan, Failure, GRAVITY, HOME, Plant, Reset, Skill, StepOutcome, TABLE_Z, TaskKind,
    TaskStatus, compose_state, gripper_crossing, initial_action, outcome_of, step_body,
};
use crate::body::{Body, BodyParams, gripper_open_delay};
use crate::geometry::{Vec3, vec3};
use crate::layout::{Action, Effector, RIGHT_GRIPPER, State};
use crate::rng::SimRng;
use crate::trajectory::Path;
use protocol::Outcome;

/// Number of configurations.
pub const CONFIGS: usize = 18;
/// Episode length, frames.
pub const EPISODE_FRAMES: u32 = 126;

/// Object centres on the table (world, m).
pub const OBJECTS: [Vec3; 3] = [
    vec3(0.46, -0.30, TABLE_Z + 0.035),
    vec3(0.52, -0.22, TABLE_Z + 0.035),
    vec3(0.44, -0.14, TABLE_Z + 0.035),
];
/// Where the ideal swing releases the object (world, m).
pub const RELEASE_POINT: Vec3 = vec3(0.42, -0.20, 1.25);
/// Elevation of the release velocity, rad (40°).
pub const RELEASE_ELEVATION: f64 = 40.0 * core::f64::consts::PI / 180.0;
/// Horizontal distances of the bins from the release point, m.
pub const BIN_DISTANCES: [f64; 3] = [0.50, 0.75, 1.00];
/// Bearing of the left bins from the release point (right bins: minus this), rad (20°).
pub const BIN_BEARING: f64 = 20.0 * core::f64::consts::PI / 180.0;
/// Height of the bin opening, m.
pub const BIN_HEIGHT: f64 = 0.30;
/// Bin opening: along the throw, across it, m.
pub const BIN_OPENING: [f64; 2] = [0.12, 0.07];
/// Object footprint: along the throw, across it, m.
pub const OBJECT_SIZE: [f64; 2] = [0.07, 0.06];
/// Gripper aperture (1 closed) below which the fingers have begun to part: from then on the
/// object takes the hand's mean velocity.
pub const PARTING_APERTURE: f64 = 0.99;
/// Largest gripper-to-object distance at which a grasp holds, m.
pub const GRASP_TOLERANCE: f64 = 0.025;

/// First frame of the swing.
pub const SWING_START: u32 = 80;
/// Acceleration frames of the swing.
pub const ACCEL_FRAMES: u32 = 15;
/// Cruise frames (constant speed) of the swing.
pub const CRUISE_FRAMES: u32 = 5;
/// Follow-through (deceleration) frames.
pub const DECEL_FRAMES: u32 = 15;
/// Last frame at which the gripper is commanded fully closed before the release ramp.
pub const RELEASE_COMMAND: u32 = 96;
/// Frames of the gripper's opening ramp.
pub const RELEASE_RAMP: u32 = 2;

/// Varied resets: standard deviation of the object's placement on the table (x, y), m.
pub const RESET_OBJECT_SIGMA: f64 = 0.01;
/// Varied resets: standard deviation of the bin's placement on the floor (x, y), m.
pub const RESET_BIN_SIGMA: f64 = 0.02;
/// Varied resets: standard deviation of the right hand's start offset from home, m.
pub const RESET_HAND_SIGMA: f64 = 0.01;

/// Base policy: fraction by which the release speed regresses toward the mid bin's.
pub const SPEED_REGRESSION: f64 = 0.14;
/// Base policy: relative release-speed error common to every bin (it throws short).
pub const SPEED_BIAS: f64 = -0.01;
/// Base policy: outward bearing drift at the ±20° bins, rad.
pub const SIDE_DRIFT: f64 = 1.2 * core::f64::consts::PI / 180.0;
/// Base policy: bearing drift per object step (8 cm to the left), rad.
pub const OBJECT_DRIFT: f64 = 2.2 * core::f64::consts::PI / 180.0;

/// Capture half-extents: along the throw, across it (opening minus half the object's
/// half-extent), m.
pub fn capture_half_extent() -> [f64; 2] {
    [
        BIN_OPENING[0] / 2.0 - OBJECT_SIZE[0] / 4.0,
        BIN_OPENING[1] / 2.0 - OBJECT_SIZE[1] / 4.0,
    ]
}

/// What the cameras see: where the object and the bin are, and where the hand starts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scene {
    /// Object centre (world).
    pub object: Vec3,
    /// Bin opening centre (world).
    pub bin: Vec3,
    /// The right hand's start, as an offset from home (zero in every nominal scene).
    pub hand_start: Vec3,
}

impl Scene {
    /// Configuration `index` (`object · 6 + bin`; bins near, mid, far left, then right).
    pub fn of(index: usize) -> Self {
        let object = OBJECTS[(index / 6) % 3];
        let bin = index % 6;
        let distance = BIN_DISTANCES[bin % 3];
        let bearing = if bin < 3 { BIN_BEARING } else { -BIN_BEARING };
        Self {
            object,
            bin: vec3(
                RELEASE_POINT[0] + distance * bearing.cos(),
                RELEASE_POINT[1] + distance * bearing.sin(),
                BIN_HEIGHT,
            ),
            hand_start: Vec3::zeros(),
        }
    }

    /// The scene as a person resets it by hand: object, bin and hand start jittered around
    /// this one's (heights stay: the object rests on the table, the bin on the floor).
    pub fn varied(&self, rng: &mut SimRng) -> Self {
        let mut s = *self;
        for k in 0..2 {
            s.object[k] += rng.gauss(RESET_OBJECT_SIGMA);
            s.bin[k] += rng.gauss(RESET_BIN_SIGMA);
        }
        for h in s.hand_start.iter_mut() {
            *h += rng.gauss(RESET_HAND_SIGMA);
        }
        s
    }

    pub(crate) fn from_obs(obs: &[f64; 12]) -> Self {
        Self {
            object: vec3(obs[0], obs[1], obs[2]),
            bin: vec3(obs[3], obs[4], obs[5]),
            hand_start: vec3(obs[9], obs[10], obs[11]),
        }
    }

    fn obs(&self, object_now: Vec3) -> [f64; 12] {
        let o = self.object;
        let b = self.bin;
        let n = object_now;
        let h = self.hand_start;
        [
            o[0], o[1], o[2], b[0], b[1], b[2], n[0], n[1], n[2], h[0], h[1], h[2],
        ]
    }

    pub(crate) fn perceived(&self, rng: &mut SimRng) -> Self {
        let mut s = *self;
        for k in 0..2 {
            s.object[k] += rng.gauss(0.002);
            s.bin[k] += rng.gauss(0.004);
        }
        s
    }

    /// Horizontal distance from the release point to the bin.
    pub fn distance(&self) -> f64 {
        (self.bin[0] - RELEASE_POINT[0]).hypot(self.bin[1] - RELEASE_POINT[1])
    }

    /// Bearing of the bin from the release point, rad (positive: left).
    pub fn bearing(&self) -> f64 {
        (self.bin[1] - RELEASE_POINT[1]).atan2(self.bin[0] - RELEASE_POINT[0])
    }

    pub(crate) fn features(&self) -> [f64; super::SCENE_FEATURES] {
        [
            (self.object[0] - 0.47) / 0.04,
            (self.object[1] + 0.22) / 0.08,
            (self.distance() - 0.75) / 0.25,
            self.bearing() / BIN_BEARING,
            (self.bin[0] - 1.1) / 0.3,
            (self.bin[1] + 0.2) / 0.3,
            0.0,
            0.0,
        ]
    }

    /// Release speed and bearing the motion uses under `skill`.
    pub fn release(&self, skill: Skill) -> (f64, f64) {
        let speed = release_speed(self.distance());
        let bearing = self.bearing();
        let k = skill.error_scale();
        if k == 0.0 {
            return (speed, bearing);
        }
        // Each error's size times k, so that k = 1 computes exactly what the errors are.
        let mid = release_speed(BIN_DISTANCES[1]);
        let speed = speed + (k * SPEED_REGRESSION) * (mid - speed) + (k * SPEED_BIAS) * speed;
        let object_step = (self.object[1] - OBJECTS[1][1]) / 0.08;
        let bearing = bearing
            + (k * SIDE_DRIFT) * (bearing / BIN_BEARING).clamp(-1.0, 1.0)
            + (k * OBJECT_DRIFT) * object_step;
        (speed, bearing)
    }

    /// The motion for this scene under `skill`.
    pub fn plan(&self, skill: Skill) -> Plan {
        let params = BodyParams::S1;
        let home = HOME[Effector::Right as usize];
        let (speed, bearing) = self.release(skill);
        let dir = vec3(
            RELEASE_ELEVATION.cos() * bearing.cos(),
            RELEASE_ELEVATION.cos() * bearing.sin(),
            RELEASE_ELEVATION.sin(),
        );
        let grip = Path::start([0.0])
            .hold_until(42.0)
            .move_to(46.0, [1.0])
            .hold_until(f64::from(RELEASE_COMMAND))
            .move_to(f64::from(RELEASE_COMMAND + RELEASE_RAMP), [0.0]);
        // When the object leaves: the command starts dropping after RELEASE_COMMAND, and a
        // target of plan frame f is reached at the end of frame f, i.e. at time (f + 1)/30.
        let targets: Vec<f64> = (0..12)
            .map(|k| grip.at(f64::from(RELEASE_COMMAND + k))[0])
            .collect();
        let delay = gripper_open_delay(&params, &targets);
        let release_frame = f64::from(RELEASE_COMMAND) + delay * params.rate_hz;
        let profile = SwingProfile {
            speed,
            accel: f64::from(ACCEL_FRAMES) / params.rate_hz,
            cruise: f64::from(CRUISE_FRAMES) / params.rate_hz,
            decel: f64::from(DECEL_FRAMES) / params.rate_hz,
        };
        let s_release = profile.distance((release_frame - f64::from(SWING_START)) / params.rate_hz);
        let start = RELEASE_POINT - dir * s_release - home;
        let grasp = self.object - home;
        let right = Path::start(self.hand_start)
            .hold_until(6.0)
            .move_to(30.0, grasp + vec3(0.0, 0.0, 0.10))
            .move_to(42.0, grasp)
            .hold_until(48.0)
            .move_to(f64::from(SWING_START), start);
        Plan {
            arms: ArmPlan {
                left: Path::start([0.0; 3]),
                right,
                left_grip: Path::start([0.0]),
                right_grip: grip,
            },
            swing_start: start,
            dir,
            profile,
        }
    }
}

/// Release speed that lands the object in a bin at horizontal distance `distance` from the
/// release point, released at [`RELEASE_ELEVATION`] from [`RELEASE_POINT`].
pub fn release_speed(distance: f64) -> f64 {
    let (s, c) = RELEASE_ELEVATION.sin_cos();
    let drop = RELEASE_POINT[2] - BIN_HEIGHT;
    (GRAVITY * distance * distance / (2.0 * c * c * (drop + distance * s / c))).sqrt()
}

/// Speed profile of the swing: raised-cosine acceleration to `speed`, cruise, raised-cosine
/// deceleration to rest. Continuous acceleration, so the executor's jerk limit is not hit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SwingProfile {
    /// Cruise (release) speed, m/s.
    pub speed: f64,
    /// Acceleration time, s.
    pub accel: f64,
    /// Cruise time, s.
    pub cruise: f64,
    /// Deceleration time, s.
    pub decel: f64,
}

impl SwingProfile {
    /// Distance travelled `t` seconds after the swing starts.
    pub fn distance(&self, t: f64) -> f64 {
        use core::f64::consts::TAU;
        let v = self.speed;
        let (ta, tc, td) = (self.accel, self.cruise, self.decel);
        if t <= 0.0 {
            0.0
        } else if t <= ta {
            v * (t * t / (2.0 * ta) + ta * ((TAU * t / ta).cos() - 1.0) / (TAU * TAU))
        } else if t <= ta + tc {
            v * (ta / 2.0 + (t - ta))
        } else {
            let tau = (t - ta - tc).min(td);
            v * (ta / 2.0
                + tc
                + tau
                + (-tau * tau / (2.0 * td))
                + td * (1.0 - (TAU * tau / td).cos()) / (TAU * TAU))
        }
    }
}

/// The toss motion: keyframed approach and grasp, then the swing.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    arms: ArmPlan,
    swing_start: Vec3,
    dir: Vec3,
    profile: SwingProfile,
}

impl Plan {
    /// The planned action at `frame`.
    pub fn action(&self, frame: u32) -> Action {
        let mut a = self.arms.action(frame);
        if frame > SWING_START {
            let t = f64::from(frame - SWING_START) / 30.0;
            let p = self.swing_start + self.dir * self.profile.distance(t);
            crate::layout::set_position(&mut a, Effector::Right, p);
        }
        a
    }

    /// The planned release speed, m/s.
    pub fn release_speed(&self) -> f64 {
        self.profile.speed
    }
}

/// Where the object is in its life.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Object {
    OnTable,
    /// Held at `offset` from the hand (world axes).
    Held {
        offset: Vec3,
    },
    Flying {
        landing_frame: u32,
        in_bin: bool,
    },
    Gone,
}

/// Where a thrown object crosses the bin plane, relative to the bin (along, across the
/// throw), or `None` if it never reaches that height.
pub fn landing_error(scene: &Scene, p: Vec3, v: Vec3) -> Option<([f64; 2], f64)> {
    let dz = p[2] - BIN_HEIGHT;
    let disc = v[2] * v[2] + 2.0 * GRAVITY * dz;
    if disc < 0.0 {
        return None;
    }
    let t = (v[2] + disc.sqrt()) / GRAVITY;
    if t <= 0.0 {
        return None;
    }
    let x = p[0] + v[0] * t - scene.bin[0];
    let y = p[1] + v[1] * t - scene.bin[1];
    let (s, c) = scene.bearing().sin_cos();
    Some(([x * c + y * s, -x * s + y * c], t))
}

/// The toss plant.
#[derive(Debug, Clone, PartialEq)]
pub struct Toss {
    index: usize,
    reset: Reset,
    scene: Scene,
    body: Body,
    object: Object,
    status: TaskStatus,
    frame: u32,
    landing: Option<[f64; 2]>,
    release: Option<(Vec3, Vec3)>,
    /// The hand's velocity summed over the sub-steps since the fingers began to part, and
    /// their count.
    parting: (Vec3, u32),
}

impl Toss {
    /// Configuration `index` at rest, reset as `reset` (`rng` draws a varied scene).
    pub fn new(index: usize, reset: Reset, params: BodyParams, rng: &mut SimRng) -> Self {
        let scene = match reset {
            Reset::Nominal => Scene::of(index),
            Reset::Varied => Scene::of(index).varied(rng),
        };
        let initial = initial_action(Vec3::zeros(), scene.hand_start, [0.0, 0.0]);
        Self {
            index,
            reset,
            scene,
            body: Body::new(params, HOME, &initial),
            object: Object::OnTable,
            status: TaskStatus::Running,
            frame: 0,
            landing: None,
            release: None,
            parting: (Vec3::zeros(), 0),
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

    /// Where the object crossed the bin plane relative to the bin centre (along, across the
    /// throw), once released.
    pub fn landing(&self) -> Option<[f64; 2]> {
        self.landing
    }

    /// Position and velocity of the object when it left the hand (world).
    pub fn release_state(&self) -> Option<(Vec3, Vec3)> {
        self.release
    }

    fn object_now(&self) -> Vec3 {
        match self.object {
            Object::Held { offset } => self.body.holding(Effector::Right, &offset),
            _ => self.scene.object,
        }
    }
}

impl Plant for Toss {
    fn step(&mut self, issued: &Action) -> StepOutcome {
        let mut grip_before = self.body.measured(RIGHT_GRIPPER);
        let frame = self.frame;
        let scene = self.scene;
        let object = &mut self.object;
        let status = &mut self.status;
        let landing = &mut self.landing;
        let release = &mut self.release;
        let parting = &mut self.parting;
        step_body(&mut self.body, issued, |body, j| {
            let grip = body.measured(RIGHT_GRIPPER);
            let crossing = gripper_crossing(grip_before, grip);
            grip_before = grip;
            if status.is_terminal() {
                return;
            }
            let hand = body.world(Effector::Right);
            if grip >= PARTING_APERTURE {
                *parting = (Vec3::zeros(), 0);
            } else if matches!(*object, Object::Held { .. }) {
                parting.0 += body.velocity(Effector::Right);
                parting.1 += 1;
            }
            match (*object, crossing) {
                (Object::OnTable, Some(true)) => {
                    let offset = scene.object - hand;
                    if offset.norm() <= GRASP_TOLERANCE {
                        *object = Object::Held { offset };
                    } else {
                        *status = TaskStatus::Failed(Failure::MissedGrasp);
                    }
                }
                (Object::Held { offset }, Some(false)) => {
                    let p = body.holding(Effector::Right, &offset);
                    let v = if parting.1 > 0 {
                        parting.0 / f64::from(parting.1)
                    } else {
                        body.velocity(Effector::Right)
                    };
                    *release = Some((p, v));
                    match landing_error(&scene, p, v) {
                        Some((err, t)) => {
                            let half = capture_half_extent();
                            let in_bin = err[0].abs() <= half[0] && err[1].abs() <= half[1];
                            *landing = Some(err);
                            // Sub-step j of frame `frame` ends at (frame + j/4)/30 s.
                            let now = f64::from(frame) + j as f64 / 4.0;
                            let landing_frame = (now + t * 30.0).ceil() as u32;
                            *object = Object::Flying {
                                landing_frame,
                                in_bin,
                            };
                        }
                        None => {
                            *object = Object::Gone;
                            *status = TaskStatus::Failed(Failure::Dropped);
                        }
                    }
                }
                _ => {}
            }
        });
        self.frame += 1;
        if let Object::Flying {
            landing_frame,
            in_bin,
        } = self.object
            && self.frame >= landing_frame
            && !self.status.is_terminal()
        {
            self.status = if in_bin {
                TaskStatus::Succeeded
            } else {
                TaskStatus::Failed(Failure::MissedBin)
            };
            self.object = Object::Gone;
        }
        StepOutcome {
            frame: self.frame,
            status: self.status,
        }
    }

    fn observe(&self) -> State {
        let flags = [
            matches!(self.object, Object::Held { .. }),
            matches!(self.object, Object::Flying { .. } | Object::Gone),
            self.status == TaskStatus::Succeeded,
            false,
            false,
            false,
            false,
            false,
        ];
        compose_state(
            &self.body,
            TaskKind::Toss,
            &self.scene.obs(self.object_now()),
            &flags,
            self.frame,
            EPISODE_FRAMES,
        )
    }

    fn outcome(&self) -> Outcome {
        match (self.status, self.object) {
            (TaskStatus::Running, Object::Flying { in_bin: true, .. }) => Outcome::Success,
            (status, _) => outcome_of(status),
        }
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
