//! The host's drive loop fed recorded controller messages: a clean episode gives its
//! decisions and transitions, and the same episode with poisoned and out-of-order messages
//! mixed in gives exactly the same ones, every bad message refused and counted.

use host_core::scripted::ScriptedPolicy;
use host_core::session::{PeerValueError, drive_recorded};
use host_core::transition::{Shapes, transitions_from_log};
use host_core::{Action, EpisodeInfo, EpisodePhase, NoOperator, Reset, ZeroActor};
use protocol::s1::{REGION_FRAMES, STATE_DIMS};
use protocol::{
    ChunkRequest, ClampCounts, ControllerMessage, ExecReport, ReportFlags, S1ControllerMessage,
    State,
};

const EPISODE: u32 = 7;
const DECISIONS: u32 = 10;

fn info() -> EpisodeInfo {
    EpisodeInfo {
        episode: EPISODE,
        configuration: 1,
        seed: 3,
        phase: EpisodePhase::Online,
        reset: Reset::Nominal,
    }
}

fn issued(seq: u32) -> [Action; REGION_FRAMES] {
    let mut frames = [Action::ZERO; REGION_FRAMES];
    for (i, f) in frames.iter_mut().enumerate() {
        f.0[0] = 0.01 * (seq as f32 * REGION_FRAMES as f32 + i as f32);
    }
    frames
}

fn request(seq: u32) -> S1ControllerMessage {
    let mut state = [0.0; STATE_DIMS];
    state[0] = seq as f32;
    ControllerMessage::ChunkRequest(ChunkRequest {
        episode: EPISODE,
        seq,
        frame: seq * REGION_FRAMES as u32,
        state: State(state),
        // Window k−1, as the controller issued it.
        committed: if seq == 0 {
            [Action::ZERO; REGION_FRAMES]
        } else {
            issued(seq - 1)
        },
    })
}

fn report(seq: u32) -> S1ControllerMessage {
    ControllerMessage::ExecReport(ExecReport {
        episode: EPISODE,
        seq,
        issued: issued(seq),
        clamps: ClampCounts::default(),
        flags: ReportFlags::default(),
    })
}

/// Requests 0..DECISIONS, the report of window k−1 right after request k, as a controller
/// sends them.
fn clean() -> Vec<S1ControllerMessage> {
    let mut out = vec![request(0)];
    for k in 1..DECISIONS {
        out.push(request(k));
        out.push(report(k - 1));
    }
    out
}

fn run(messages: Vec<S1ControllerMessage>) -> host_core::session::EpisodeSummary {
    drive_recorded(
        &info(),
        None,
        // Undecided until the last report: the frame limit ends it.
        DECISIONS * REGION_FRAMES as u32,
        messages,
        &mut ScriptedPolicy::default(),
        &mut ZeroActor,
        &mut NoOperator,
    )
}

#[test]
fn a_recorded_episode_gives_its_decisions_and_transitions() {
    let summary = run(clean());
    assert_eq!(summary.requests.len(), DECISIONS as usize);
    assert_eq!(summary.decisions.len(), DECISIONS as usize);
    assert_eq!(summary.reports.len(), DECISIONS as usize - 1);
    assert_eq!(
        (summary.rejected_requests, summary.rejected_reports),
        (0, 0)
    );
    let shapes = Shapes::s1(host_core::scripted::SCRIPTED_TOKEN_DIMS);
    let (transitions, _) =
        transitions_from_log(&summary.log(info()), &shapes, 0.99).expect("transitions");
    assert!(!transitions.is_empty());
    // What the controller reported it issued is what the transitions hold.
    let t1 = transitions
        .iter()
        .find(|t| t.seq == 1)
        .expect("transition 1");
    let window0: Vec<f32> = issued(0).iter().flat_map(|a| a.0).collect();
    assert_eq!(t1.committed, window0);
    assert!(window0.iter().any(|x| *x != 0.0));
}

#[test]
fn poisoned_and_out_of_order_messages_are_refused_and_cost_nothing() {
    let good = run(clean());
    let mut mixed = Vec::new();
    for (i, msg) in clean().into_iter().enumerate() {
        mixed.push(msg);
        if i == 3 {
            // A request with a NaN state, one that skips ahead, one off the frame grid.
            // Request 3 is the next one.
            let ControllerMessage::ChunkRequest(mut nan) = request(3) else {
                unreachable!()
            };
            nan.state.0[5] = f32::NAN;
            mixed.push(ControllerMessage::ChunkRequest(nan));
            mixed.push(request(9));
            let ControllerMessage::ChunkRequest(mut off) = request(3) else {
                unreachable!()
            };
            off.frame += 1;
            mixed.push(ControllerMessage::ChunkRequest(off));
            // A report of a window not asked for yet, one repeated, one with an infinity.
            mixed.push(report(8));
            mixed.push(report(0));
            let ControllerMessage::ExecReport(mut inf) = report(1) else {
                unreachable!()
            };
            inf.issued[2].0[3] = f32::INFINITY;
            mixed.push(ControllerMessage::ExecReport(inf));
            // Another episode's request is not this episode's.
            let ControllerMessage::ChunkRequest(mut other) = request(2) else {
                unreachable!()
            };
            other.episode = EPISODE + 1;
            mixed.push(ControllerMessage::ChunkRequest(other));
        }
    }
    let summary = run(mixed);
    assert_eq!(summary.rejected_requests, 3);
    assert_eq!(summary.rejected_reports, 3);
    assert_eq!(summary.last_rejection, Some(PeerValueError::NonFinite));
    assert_eq!(summary.requests, good.requests);
    assert_eq!(summary.reports, good.reports);
    let shapes = Shapes::s1(host_core::scripted::SCRIPTED_TOKEN_DIMS);
    let ours = transitions_from_log(&summary.log(info()), &shapes, 0.99).expect("transitions");
    let theirs = transitions_from_log(&good.log(info()), &shapes, 0.99).expect("transitions");
    assert_eq!(ours, theirs);
}
