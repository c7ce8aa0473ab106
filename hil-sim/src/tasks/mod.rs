//! The three tasks (`hil-sim/README.md`): plant, evaluation set, success rule and the motion plans
//! the simulated policy follows.
//!
//! A task is a frame-based plant: [`Plant::step`] issues one action frame (1/30 s, integrated
//! in [`crate::body::SUBSTEPS`] servo sub-steps), [`Plant::observe`] reads the 64-dim state,
//! and [`Plant::outcome`] says at episode end whether it succeeded. Success is decided by the
//! physical tolerances of the paper's tasks (see each module), checked at sub-step rate.
//!
//! A *scene* is what the cameras see of a configuration (object, bin, cap, box poses). A
//! *plan* is the motion a demonstrator would perform for a scene: [`Scene::plan`] with
//! [`Skill::Ideal`] is the motion that succeeds, with [`Skill::Base`] the motion with the
//! base policy's systematic errors. Both are pure functions of the scene, so the correction
//! from one to the other is a function of what the policy perceives, and hence learnable.

pub mod box_open;
pub mod pen_cap;
pub mod toss;

use crate::body::{Body, BodyParams, SUBSTEPS};
use crate::geometry::{Vec3, vec3};
use crate::layout::{
    Action, FLAGS_BASE, HEAD_TILT, LEFT_GRIPPER, OBS_BASE, PROGRESS, RIGHT_GRIPPER, STATE_DIMS,
    State, TASK_ONE_HOT,
};
use crate::rng::SimRng;
use crate::trajectory::Path;
pub use host_core::Reset;
use protocol::Outcome;

/// Home (world, metres) of the left arm, right arm and torso effectors: action offset zero.
/// World frame: x forward, y left, z up from the floor; the table top is at 0.75 m.
pub const HOME: [Vec3; 3] = [
    vec3(0.30, 0.25, 1.00),
    vec3(0.30, -0.25, 1.00),
    vec3(0.0, 0.0, 1.20),
];

/// Height of the table top, m.
pub const TABLE_Z: f64 = 0.75;

/// Head tilt every plan keeps (looking down at the table), rad.
pub const HEAD_TILT_RAD: f64 = 0.35;

/// Gravity, m/s².
pub const GRAVITY: f64 = 9.81;

/// Number of scene features in [`Scene::features`].
pub const SCENE_FEATURES: usize = 8;

/// Which task.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TaskKind {
    /// Dynamic tossing into a bin.
    Toss,
    /// Bimanual pen capping.
    PenCap,
    /// Box opening: blade into the seam, cut the tape.
    BoxOpen,
}

impl TaskKind {
    /// All three.
    pub const ALL: [Self; 3] = [Self::Toss, Self::PenCap, Self::BoxOpen];

    /// Short name (`toss`, `pen-cap`, `box-open`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Toss => "toss",
            Self::PenCap => "pen-cap",
            Self::BoxOpen => "box-open",
        }
    }

    /// Index in [`Self::ALL`] (and in the state's task one-hot).
    pub fn index(self) -> usize {
        match self {
            Self::Toss => 0,
            Self::PenCap => 1,
            Self::BoxOpen => 2,
        }
    }

    /// Size of the evaluation set (one episode per configuration).
    pub fn eval_size(self) -> usize {
        match self {
            Self::Toss => toss::CONFIGS,
            Self::PenCap => pen_cap::CONFIGS,
            Self::BoxOpen => box_open::CONFIGS,
        }
    }

    /// Episode length in action frames (at 30 Hz).
    pub fn episode_frames(self) -> u32 {
        match self {
            Self::Toss => toss::EPISODE_FRAMES,
            Self::PenCap => pen_cap::EPISODE_FRAMES,
            Self::BoxOpen => box_open::EPISODE_FRAMES,
        }
    }

    /// The frozen base policy's success rate in the paper (Table 1).
    pub fn paper_base_success(self) -> f64 {
        match self {
            Self::Toss => 0.39,
            Self::PenCap => 0.08,
            Self::BoxOpen => 0.30,
        }
    }

    /// The chunk windows (by decision) over which the smoothing ceiling is measured: toss
    /// from the window that holds the swing's start (the throw), the others over the whole
    /// episode.
    pub fn smoothness_windows(self) -> core::ops::RangeFrom<usize> {
        match self {
            Self::Toss => toss::SWING_START as usize / crate::layout::BUDGET..,
            Self::PenCap | Self::BoxOpen => 0..,
        }
    }

    /// Tolerance scale of the task, m: deviations of this size matter (operator threshold).
    pub fn precision(self) -> f64 {
        match self {
            Self::Toss => 0.004,
            Self::PenCap => 0.002,
            Self::BoxOpen => 0.0003,
        }
    }
}

/// One configuration of a task's evaluation set, and how its scene is reset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct TaskConfig {
    /// The task.
    pub kind: TaskKind,
    /// Index in the evaluation set, `0..kind.eval_size()`.
    pub index: usize,
    /// Nominal poses, or poses varied around them from the episode's seed.
    pub reset: Reset,
}

impl TaskConfig {
    /// Configuration `index` of `kind` with its nominal poses.
    pub const fn new(kind: TaskKind, index: usize) -> Self {
        Self {
            kind,
            index,
            reset: Reset::Nominal,
        }
    }

    /// The same configuration reset as `reset`.
    pub const fn with_reset(mut self, reset: Reset) -> Self {
        self.reset = reset;
        self
    }

    /// The evaluation set of `kind`, in order.
    pub fn eval_set(kind: TaskKind) -> Vec<Self> {
        (0..kind.eval_size())
            .map(|index| Self::new(kind, index))
            .collect()
    }

    /// Configuration `index` of `kind`'s evaluation set alone, or the whole set for
    /// `None`; `Err` carries the set's size when `index` is not in it.
    pub fn selection(kind: TaskKind, index: Option<usize>) -> Result<Vec<Self>, usize> {
        match index {
            Some(index) if index < kind.eval_size() => Ok(vec![Self::new(kind, index)]),
            Some(_) => Err(kind.eval_size()),
            None => Ok(Self::eval_set(kind)),
        }
    }
}

/// Which motion a plan describes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Skill {
    /// The motion that succeeds for the scene.
    Ideal,
    /// The frozen base policy's motion, with the task's systematic errors.
    Base,
    /// The base policy's motion with its systematic errors scaled by this factor (0: the
    /// ideal motion, 1: [`Skill::Base`]).
    Scaled(f64),
}

impl Skill {
    /// How much of the task's systematic error the motion carries.
    pub fn error_scale(self) -> f64 {
        match self {
            Self::Ideal => 0.0,
            Self::Base => 1.0,
            Self::Scaled(k) => k,
        }
    }
}

/// Why an episode failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Failure {
    /// The gripper closed where the object was not.
    MissedGrasp,
    /// The object was released before it could succeed (dropped, cap let go unseated).
    Dropped,
    /// Toss: the object landed outside the bin opening.
    MissedBin,
    /// Pen-cap: the cap met the pen outside the insertion clearance and deflected.
    CapJammed,
    /// Box: the blade met the cardboard instead of the seam.
    BladeOffSeam,
    /// Box: the box was not held down while cutting.
    BoxSlipped,
    /// Box: the blade left the seam before the tape was cut through.
    CutIncomplete,
    /// The episode ran out of frames before the task was done.
    Timeout,
}

/// Where a task stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TaskStatus {
    /// Not decided yet.
    Running,
    /// The task is done and succeeded.
    Succeeded,
    /// The task can no longer succeed.
    Failed(Failure),
}

impl TaskStatus {
    /// Whether the episode can stop here.
    pub fn is_terminal(self) -> bool {
        !matches!(self, Self::Running)
    }
}

/// What one [`Plant::step`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StepOutcome {
    /// Frames stepped so far in this episode, including this one.
    pub frame: u32,
    /// Task status after the frame.
    pub status: TaskStatus,
}

/// A frame-based simulated robot and scene.
pub trait Plant {
    /// Issues one action frame and integrates the body and the scene over it.
    fn step(&mut self, issued: &Action) -> StepOutcome;
    /// The 64-dim state now (see [`crate::layout`]).
    fn observe(&self) -> State;
    /// How the episode ended; call at episode end (a still running task counts as failed).
    fn outcome(&self) -> Outcome;
    /// The action that holds the current target: the last issued one, or the initial pose.
    fn hold_action(&self) -> Action {
        *self.body().issued()
    }
    /// Task status now.
    fn status(&self) -> TaskStatus;
    /// Frames stepped so far.
    fn frame(&self) -> u32;
    /// The body (for metrics and inspection).
    fn body(&self) -> &Body;
}

/// What the cameras see of a configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Scene {
    /// Toss scene.
    Toss(toss::Scene),
    /// Pen-cap scene.
    PenCap(pen_cap::Scene),
    /// Box-open scene.
    BoxOpen(box_open::Scene),
}

impl Scene {
    /// The nominal scene of an evaluation configuration.
    pub fn of(config: TaskConfig) -> Self {
        match config.kind {
            TaskKind::Toss => Self::Toss(toss::Scene::of(config.index)),
            TaskKind::PenCap => Self::PenCap(pen_cap::Scene::of(config.index)),
            TaskKind::BoxOpen => Self::BoxOpen(box_open::Scene::of(config.index)),
        }
    }

    /// Which task.
    pub fn kind(&self) -> TaskKind {
        match self {
            Self::Toss(_) => TaskKind::Toss,
            Self::PenCap(_) => TaskKind::PenCap,
            Self::BoxOpen(_) => TaskKind::BoxOpen,
        }
    }

    /// Reads the scene back from a state's task observation (what a policy sees).
    pub fn from_state(kind: TaskKind, state: &State) -> Self {
        let mut obs = [0.0; 12];
        for (o, s) in obs.iter_mut().zip(state.0[OBS_BASE..].iter()) {
            *o = f64::from(*s);
        }
        match kind {
            TaskKind::Toss => Self::Toss(toss::Scene::from_obs(&obs)),
            TaskKind::PenCap => Self::PenCap(pen_cap::Scene::from_obs(&obs)),
            TaskKind::BoxOpen => Self::BoxOpen(box_open::Scene::from_obs(&obs)),
        }
    }

    /// The scene as a policy with perception noise sees it (one draw per episode).
    pub fn perceived(&self, rng: &mut SimRng) -> Self {
        match self {
            Self::Toss(s) => Self::Toss(s.perceived(rng)),
            Self::PenCap(s) => Self::PenCap(s.perceived(rng)),
            Self::BoxOpen(s) => Self::BoxOpen(s.perceived(rng)),
        }
    }

    /// The scene with every world position it holds (objects, bins, caps, seams) passed
    /// through `f`: what a person who misjudges positions perceives.
    pub fn map_points(&self, mut f: impl FnMut(Vec3) -> Vec3) -> Self {
        match *self {
            Self::Toss(mut s) => {
                s.object = f(s.object);
                s.bin = f(s.bin);
                Self::Toss(s)
            }
            Self::PenCap(mut s) => {
                s.cap = f(s.cap);
                Self::PenCap(s)
            }
            Self::BoxOpen(mut s) => {
                s.seam = f(s.seam);
                Self::BoxOpen(s)
            }
        }
    }

    /// Normalised features of the scene (order one), for the RL token.
    pub fn features(&self) -> [f64; SCENE_FEATURES] {
        match self {
            Self::Toss(s) => s.features(),
            Self::PenCap(s) => s.features(),
            Self::BoxOpen(s) => s.features(),
        }
    }

    /// The motion for this scene.
    pub fn plan(&self, skill: Skill) -> Plan {
        match self {
            Self::Toss(s) => Plan::Toss(s.plan(skill)),
            Self::PenCap(s) => Plan::Arms(s.plan(skill)),
            Self::BoxOpen(s) => Plan::Arms(s.plan(skill)),
        }
    }
}

/// A motion plan: one action per episode frame.
#[derive(Debug, Clone, PartialEq)]
pub enum Plan {
    /// Keyframed arms (pen-cap, box-open).
    Arms(ArmPlan),
    /// Keyframed arms with a ballistic swing (toss).
    Toss(toss::Plan),
}

impl Plan {
    /// The planned action at episode frame `frame`.
    pub fn action(&self, frame: u32) -> Action {
        match self {
            Self::Arms(p) => p.action(frame),
            Self::Toss(p) => p.action(frame),
        }
    }
}

/// Keyframed motion of both arms and grippers (positions as offsets from home); the torso
/// stays home and the head looks down at the table.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmPlan {
    /// Left end-effector position.
    pub left: Path<3>,
    /// Right end-effector position.
    pub right: Path<3>,
    /// Left gripper.
    pub left_grip: Path<1>,
    /// Right gripper.
    pub right_grip: Path<1>,
}

impl ArmPlan {
    /// The planned action at `frame`.
    pub fn action(&self, frame: u32) -> Action {
        let f = f64::from(frame);
        let mut a = Action::ZERO;
        crate::layout::set_position(&mut a, crate::layout::Effector::Left, self.left.at(f));
        crate::layout::set_position(&mut a, crate::layout::Effector::Right, self.right.at(f));
        a.0[LEFT_GRIPPER] = self.left_grip.at(f)[0] as f32;
        a.0[RIGHT_GRIPPER] = self.right_grip.at(f)[0] as f32;
        a.0[HEAD_TILT] = HEAD_TILT_RAD as f32;
        a
    }
}

/// The initial action of a task: arms at `left` / `right` offsets, grippers as given.
pub fn initial_action(left: Vec3, right: Vec3, grips: [f64; 2]) -> Action {
    let mut a = Action::ZERO;
    crate::layout::set_position(&mut a, crate::layout::Effector::Left, left);
    crate::layout::set_position(&mut a, crate::layout::Effector::Right, right);
    a.0[LEFT_GRIPPER] = grips[0] as f32;
    a.0[RIGHT_GRIPPER] = grips[1] as f32;
    a.0[HEAD_TILT] = HEAD_TILT_RAD as f32;
    a
}

/// Assembles a state from the body, the task's observation and flags.
pub fn compose_state(
    body: &Body,
    kind: TaskKind,
    obs: &[f64; 12],
    flags: &[bool; 8],
    frame: u32,
    episode_frames: u32,
) -> State {
    let mut s = [0.0f32; STATE_DIMS];
    body.write_state(&mut s);
    for (d, o) in obs.iter().enumerate() {
        s[OBS_BASE + d] = *o as f32;
    }
    for (d, f) in flags.iter().enumerate() {
        s[FLAGS_BASE + d] = if *f { 1.0 } else { 0.0 };
    }
    s[TASK_ONE_HOT + kind.index()] = 1.0;
    s[PROGRESS] = frame as f32 / episode_frames.max(1) as f32;
    protocol::State(s)
}

/// Gripper aperture crossing detector: `Some(true)` when it closes through 0.5, `Some(false)`
/// when it opens through 0.5.
pub fn gripper_crossing(before: f64, after: f64) -> Option<bool> {
    if before < 0.5 && after >= 0.5 {
        Some(true)
    } else if before >= 0.5 && after < 0.5 {
        Some(false)
    } else {
        None
    }
}

/// A task instance: one configuration, reset from a seed.
#[derive(Debug, Clone, PartialEq)]
pub enum Task {
    /// Toss.
    Toss(toss::Toss),
    /// Pen-cap.
    PenCap(pen_cap::PenCap),
    /// Box-open.
    BoxOpen(box_open::BoxOpen),
}

impl Task {
    /// Resets configuration `config`; `rng` draws the per-episode physical variation: the
    /// in-hand grasp pose, which is set by hand at reset and not enumerated, and, for a
    /// [`Reset::Varied`] configuration, the scene's poses around the nominal ones (drawn
    /// first, so a nominal reset draws exactly what it always did).
    pub fn new(config: TaskConfig, rng: &mut SimRng) -> Self {
        let params = BodyParams::S1;
        let (index, reset) = (config.index, config.reset);
        match config.kind {
            TaskKind::Toss => Self::Toss(toss::Toss::new(index, reset, params, rng)),
            TaskKind::PenCap => Self::PenCap(pen_cap::PenCap::new(index, reset, params, rng)),
            TaskKind::BoxOpen => Self::BoxOpen(box_open::BoxOpen::new(index, reset, params, rng)),
        }
    }

    /// The configuration.
    pub fn config(&self) -> TaskConfig {
        let (kind, index, reset) = match self {
            Self::Toss(t) => (TaskKind::Toss, t.index(), t.reset()),
            Self::PenCap(t) => (TaskKind::PenCap, t.index(), t.reset()),
            Self::BoxOpen(t) => (TaskKind::BoxOpen, t.index(), t.reset()),
        };
        TaskConfig::new(kind, index).with_reset(reset)
    }

    /// Which task.
    pub fn kind(&self) -> TaskKind {
        self.config().kind
    }

    /// The true scene (what an operator sees).
    pub fn scene(&self) -> Scene {
        match self {
            Self::Toss(t) => Scene::Toss(*t.scene()),
            Self::PenCap(t) => Scene::PenCap(*t.scene()),
            Self::BoxOpen(t) => Scene::BoxOpen(*t.scene()),
        }
    }

    /// Episode length in action frames.
    pub fn episode_frames(&self) -> u32 {
        self.kind().episode_frames()
    }

    fn plant(&self) -> &dyn Plant {
        match self {
            Self::Toss(t) => t,
            Self::PenCap(t) => t,
            Self::BoxOpen(t) => t,
        }
    }
}

impl Plant for Task {
    fn step(&mut self, issued: &Action) -> StepOutcome {
        match self {
            Self::Toss(t) => t.step(issued),
            Self::PenCap(t) => t.step(issued),
            Self::BoxOpen(t) => t.step(issued),
        }
    }
    fn observe(&self) -> State {
        self.plant().observe()
    }
    fn outcome(&self) -> Outcome {
        self.plant().outcome()
    }
    fn hold_action(&self) -> Action {
        self.plant().hold_action()
    }
    fn status(&self) -> TaskStatus {
        self.plant().status()
    }
    fn frame(&self) -> u32 {
        self.plant().frame()
    }
    fn body(&self) -> &Body {
        self.plant().body()
    }
}

/// Maps a status to the protocol's outcome at episode end.
pub fn outcome_of(status: TaskStatus) -> Outcome {
    match status {
        TaskStatus::Succeeded => Outcome::Success,
        TaskStatus::Failed(_) | TaskStatus::Running => Outcome::Failure,
    }
}

/// Steps `body` through one frame, calling `check` after every sub-step.
pub fn step_body(body: &mut Body, issued: &Action, mut check: impl FnMut(&Body, usize)) {
    body.begin_frame(issued);
    for j in 1..=SUBSTEPS {
        body.substep(j);
        check(body, j);
    }
}

/// The episode seed of configuration `config` in an evaluation run seeded `seed`
/// (SplitMix64 of both, so neighbouring seeds and configurations are unrelated).
pub fn episode_seed(seed: u64, config: TaskConfig) -> u64 {
    let mut z = seed
        ^ ((config.kind.index() as u64) << 56)
        ^ (config.index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}
