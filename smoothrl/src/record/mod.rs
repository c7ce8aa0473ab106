//! Episode recordings for the Rerun viewer (`smoothrl record`).
//!
//! A recording is one episode played again from a run's checkpoint, in the simulator, with
//! everything one wants to see of the asynchronous, chunked loop on one frame timeline:
//!
//! | entity | what | rows |
//! |---|---|---|
//! | `world/{right,left}/issued` | the end effector's commanded position (world frame, after the executor's limiter) | one per reported frame |
//! | `world/{right,left}/path` | the whole commanded path, as one line (static) | one |
//! | `world/{right,left}/measured` | the measured position the policy saw at each decision | one per decision |
//! | `world/{right,left}/chunk/committed` | chunk `k`'s frames `[0, n)`: already issued when it was asked for | one per decision |
//! | `world/{right,left}/chunk/execution` | its frames `[n, 2n)`: the ones it is executed for | one per decision |
//! | `world/{right,left}/chunk/discarded` | its frames `[2n, H)`: replaced by the next chunk | one per decision |
//! | `action/{right,left}/reference` | the base policy's reference `ā` for the frame (x, y, z, gripper) | one per reported frame |
//! | `action/{right,left}/issued` | what was issued (x, y, z, gripper) | one per reported frame |
//! | `operator/intervention` | 0: none, 1: a residual correction, 2: the operator's own chunk | one per reported frame |
//! | `critic/q`, `critic/q_spread` | the critics' ensemble mean `Q` of the executed chunk, and its spread | one per decision with a transition |
//! | `limiter/clamps` | clamps per window: position, velocity, acceleration, jerk | one per execution window |
//! | `episode/outcome` | how the episode ended | one |
//!
//! The reported frames are those the controller's execution reports cover: every execution
//! window from the first chunk's on, except a window the episode's end cut short. Chunk
//! regions are logged at the decision's frame `t_k`, as 3D lines, so that scrubbing
//! the timeline shows the current chunk's three regions beside the path the hand took.
//!
//! [`EpisodeRecording`] is what is drawn, built from the episode's log as plain data, so
//! that it is checked without the viewer's crate. The writer of `.rrd` files (`rrd`) sits
//! behind the cargo feature `rerun`, whose build is heavy; without it `smoothrl record`
//! says how to build it.

pub mod play;
#[cfg(feature = "rerun")]
pub mod rrd;

use hil_sim::geometry::Vec3;
use hil_sim::host_core::EpisodeLog;
use hil_sim::layout::{
    Action, BUDGET, Effector, LEFT_GRIPPER, RIGHT_GRIPPER, position, state_position,
};
use hil_sim::protocol::{ClampCounts, Intervention, Outcome};

/// A point in the world frame, metres.
pub type Point = [f32; 3];

/// The two arms a recording draws, in the order of every `[_; 2]` here.
pub const ARMS: [Arm; 2] = [Arm::Right, Arm::Left];

/// The simulator's world positions of the two arms' action offset zero, in [`ARMS`]'s
/// order.
pub fn simulator_homes() -> [Vec3; 2] {
    ARMS.map(|arm| hil_sim::tasks::HOME[arm.effector() as usize])
}

/// One of the two arms.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Arm {
    /// The right arm (it throws in the toss task).
    Right,
    /// The left arm.
    Left,
}

impl Arm {
    /// Its name in entity paths.
    pub fn name(self) -> &'static str {
        match self {
            Self::Right => "right",
            Self::Left => "left",
        }
    }

    fn effector(self) -> Effector {
        match self {
            Self::Right => Effector::Right,
            Self::Left => Effector::Left,
        }
    }

    fn gripper(self) -> usize {
        match self {
            Self::Right => RIGHT_GRIPPER,
            Self::Left => LEFT_GRIPPER,
        }
    }
}

/// One issued frame: what the executor commanded, and the base policy's reference for it.
#[derive(Debug, Clone, PartialEq)]
pub struct IssuedFrame {
    /// Episode frame.
    pub frame: u32,
    /// Commanded end-effector positions (world), per arm.
    pub issued: [Point; 2],
    /// Commanded gripper (0 open, 1 closed), per arm.
    pub issued_gripper: [f32; 2],
    /// The reference chunk's positions (world) for this frame, per arm.
    pub reference: [Point; 2],
    /// The reference's gripper, per arm.
    pub reference_gripper: [f32; 2],
    /// How the chunk executed at this frame was produced.
    pub intervention: Intervention,
}

/// One chunk's three regions, in world positions per arm.
#[derive(Debug, Clone, PartialEq)]
pub struct ChunkRegions {
    /// Decision step `k`.
    pub seq: u32,
    /// Its frame `t_k` (chunk frame 0).
    pub frame: u32,
    /// Frames `[0, n)`, per arm.
    pub committed: [Vec<Point>; 2],
    /// Frames `[n, 2n)`, per arm.
    pub execution: [Vec<Point>; 2],
    /// Frames `[2n, H)`, per arm.
    pub discarded: [Vec<Point>; 2],
    /// The measured positions the policy saw at `t_k`, per arm.
    pub measured: [Point; 2],
    /// How its execution region was produced.
    pub intervention: Intervention,
}

/// The critics' value of one executed chunk.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChunkValue {
    /// Decision step `k`.
    pub seq: u32,
    /// Its frame `t_k`.
    pub frame: u32,
    /// Ensemble mean of `Q`.
    pub q: f64,
    /// Ensemble standard deviation of `Q`.
    pub spread: f64,
}

/// The executor's clamps over one execution window.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WindowClamps {
    /// The window's first frame, `t_k + n`.
    pub frame: u32,
    /// How often each limit changed what was commanded.
    pub clamps: ClampCounts,
}

/// Everything a recording of one episode draws.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRecording {
    /// What the episode is, for the viewer's title ("toss, seed 0, training episode 42").
    pub title: String,
    /// How it ended.
    pub outcome: Outcome,
    /// The frame it ended at (the first frame not issued).
    pub end_frame: u32,
    /// Issued frames, in order.
    pub frames: Vec<IssuedFrame>,
    /// Every decision's chunk, in order.
    pub chunks: Vec<ChunkRegions>,
    /// The critics' value of each executed chunk, in order.
    pub values: Vec<ChunkValue>,
    /// The limiter's clamps per execution window, in order.
    pub clamps: Vec<WindowClamps>,
}

/// Why a log cannot be recorded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RecordError {
    /// An execution report names a decision the log does not hold.
    #[error("episode log: execution report {seq} has no decision")]
    ReportWithoutDecision {
        /// The report's decision step.
        seq: u32,
    },
    /// Writing the file failed.
    #[error("writing {path}: {why}")]
    Write {
        /// The file.
        path: String,
        /// Why.
        why: String,
    },
}

impl EpisodeRecording {
    /// The recording of `log`, its action offsets placed at `homes` (the world position of
    /// offset zero, per arm), with the critics' `values` of its transitions.
    pub fn from_log(
        title: String,
        log: &EpisodeLog,
        homes: [Vec3; 2],
        values: Vec<ChunkValue>,
    ) -> Result<Self, RecordError> {
        let n = BUDGET;
        let point = |p: Vec3| -> Point { [p[0] as f32, p[1] as f32, p[2] as f32] };
        let world = |action: &Action, arm: usize| {
            point(homes[arm] + position(action, ARMS[arm].effector()))
        };
        let per_arm = |action: &Action| [world(action, 0), world(action, 1)];
        let grippers = |action: &Action| ARMS.map(|arm| action.0[arm.gripper()]);
        let mut chunks = Vec::with_capacity(log.decisions.len());
        for d in &log.decisions {
            let frames = &d.chunk.frames;
            let region = |range: core::ops::Range<usize>| {
                [0, 1].map(|arm| {
                    frames[range.clone()]
                        .iter()
                        .map(|a| world(a, arm))
                        .collect()
                })
            };
            let measured = [0, 1].map(|arm| {
                point(homes[arm] + state_position(&d.request.state, ARMS[arm].effector()))
            });
            chunks.push(ChunkRegions {
                seq: d.request.seq,
                frame: d.chunk.first_frame,
                committed: region(0..n),
                execution: region(n..2 * n),
                discarded: region(2 * n..frames.len()),
                measured,
                intervention: d.intervention,
            });
        }
        let mut frames = Vec::new();
        let mut clamps = Vec::with_capacity(log.reports.len());
        for report in &log.reports {
            let decision = log
                .decisions
                .iter()
                .find(|d| d.request.seq == report.seq)
                .ok_or(RecordError::ReportWithoutDecision { seq: report.seq })?;
            let start = decision.chunk.first_frame.saturating_add(n as u32);
            clamps.push(WindowClamps {
                frame: start,
                clamps: report.clamps,
            });
            for (i, issued) in report.issued.iter().enumerate() {
                let frame = start.saturating_add(i as u32);
                if frame >= log.end_frame {
                    break;
                }
                let reference = &decision.reference.frames[n + i];
                frames.push(IssuedFrame {
                    frame,
                    issued: per_arm(issued),
                    issued_gripper: grippers(issued),
                    reference: per_arm(reference),
                    reference_gripper: grippers(reference),
                    intervention: decision.intervention,
                });
            }
        }
        Ok(Self {
            title,
            outcome: log.outcome,
            end_frame: log.end_frame,
            frames,
            chunks,
            values,
            clamps,
        })
    }
}

/// The number an intervention is plotted as: 0 none, 1 residual, 2 absolute.
pub fn intervention_level(intervention: Intervention) -> f64 {
    match intervention {
        Intervention::None => 0.0,
        Intervention::Residual => 1.0,
        Intervention::Absolute => 2.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hil_sim::environment::SimEnvironment;
    use hil_sim::host_core::{Environment, NoOperator};
    use hil_sim::layout::HORIZON;
    use hil_sim::tasks::TaskKind;
    use host_learner::net_actor::NetActor;

    /// A toss evaluation episode of the base policy alone.
    fn toss_log() -> EpisodeLog {
        let mut env = SimEnvironment::new(TaskKind::Toss);
        let info = env.evaluation_set(0)[0];
        env.run_episode(&info, &mut NetActor::new(None, None), &mut NoOperator)
            .expect("the simulator runs the episode")
    }

    fn world(home: Vec3, action: &hil_sim::layout::Action, effector: Effector) -> Point {
        let p = home + position(action, effector);
        [p[0] as f32, p[1] as f32, p[2] as f32]
    }

    #[test]
    fn every_issued_frame_is_drawn_once_from_its_report_beside_its_reference() {
        let log = toss_log();
        let homes = simulator_homes();
        let r = EpisodeRecording::from_log("t".into(), &log, homes, Vec::new()).expect("recorded");
        assert!(!r.frames.is_empty());
        assert!(r.frames.windows(2).all(|w| w[0].frame + 1 == w[1].frame));
        // From the first execution window on, up to the last reported one (a window the
        // episode's end cut short is not reported).
        let n = BUDGET as u32;
        assert_eq!(r.frames[0].frame, log.decisions[0].chunk.first_frame + n);
        let last = r.frames.last().expect("frames").frame;
        assert!(
            last < log.end_frame && last + 2 * n > log.end_frame,
            "{last}"
        );
        // Each report's frames, at the window after its decision's committed region.
        for report in &log.reports {
            let d = log
                .decisions
                .iter()
                .find(|d| d.request.seq == report.seq)
                .expect("each report has its decision");
            for (i, issued) in report.issued.iter().enumerate() {
                let frame = d.chunk.first_frame + n + i as u32;
                let Some(f) = r.frames.iter().find(|f| f.frame == frame) else {
                    assert!(frame >= log.end_frame, "frame {frame} missing");
                    continue;
                };
                assert_eq!(f.issued[0], world(homes[0], issued, Effector::Right));
                assert_eq!(f.issued[1], world(homes[1], issued, Effector::Left));
                assert_eq!(f.issued_gripper[0], issued.0[RIGHT_GRIPPER]);
                let reference = &d.reference.frames[BUDGET + i];
                assert_eq!(f.reference[0], world(homes[0], reference, Effector::Right));
                assert_eq!(f.reference_gripper[1], reference.0[LEFT_GRIPPER]);
                assert_eq!(f.intervention, d.intervention);
            }
        }
        assert_eq!(r.clamps.len(), log.reports.len());
        assert_eq!(r.outcome, log.outcome);
    }

    #[test]
    fn each_chunk_has_its_three_regions_and_the_state_the_policy_saw() {
        let log = toss_log();
        let homes = simulator_homes();
        let r = EpisodeRecording::from_log("t".into(), &log, homes, Vec::new()).expect("recorded");
        assert_eq!(r.chunks.len(), log.decisions.len());
        for (c, d) in r.chunks.iter().zip(&log.decisions) {
            assert_eq!((c.seq, c.frame), (d.request.seq, d.chunk.first_frame));
            for arm in 0..2 {
                assert_eq!(c.committed[arm].len(), BUDGET);
                assert_eq!(c.execution[arm].len(), BUDGET);
                assert_eq!(c.discarded[arm].len(), HORIZON - 2 * BUDGET);
            }
            let e = Effector::Right;
            assert_eq!(
                c.execution[0][0],
                world(homes[0], &d.chunk.frames[BUDGET], e)
            );
            assert_eq!(
                c.discarded[0][0],
                world(homes[0], &d.chunk.frames[2 * BUDGET], e)
            );
            let b = e.base();
            assert_eq!(
                c.measured[0][0],
                (homes[0][0] + f64::from(d.request.state.0[b])) as f32
            );
        }
        // The arms are apart in the world: the homes are placed.
        assert!((r.frames[0].issued[0][1] - r.frames[0].issued[1][1]).abs() > 0.3);
    }

    #[test]
    fn a_report_without_its_decision_is_a_typed_error() {
        let mut log = toss_log();
        log.reports[0].seq = u32::MAX;
        let err = EpisodeRecording::from_log("t".into(), &log, simulator_homes(), Vec::new())
            .expect_err("a report without its decision is refused");
        assert_eq!(err, RecordError::ReportWithoutDecision { seq: u32::MAX });
    }
}
