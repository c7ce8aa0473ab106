//! The host's drive loop (`host_core::session::drive_recorded`, the state machine a session
//! runs between socket reads) fed message sequences from a hostile or broken controller:
//! mostly near-valid requests and reports (steps off by one, frames off the grid, NaN,
//! infinities, values beyond the limits, other episodes), and any message the wire decodes
//! from the fuzzer's bytes. Whatever arrives: nothing panics; every accepted request is the
//! next step on the frame grid with a finite, bounded state; accepted reports are of steps
//! already asked for, in increasing order, finite and within the announced limits; every
//! refused message is counted; and the transitions built from the episode's log are finite
//! and sized by the shapes.
#![no_main]

use host_core::scripted::{SCRIPTED_TOKEN_DIMS, ScriptedPolicy};
use host_core::session::{STATE_ABS_MAX, drive_recorded};
use host_core::transition::{Shapes, transitions_from_log};
use host_core::{Action, EpisodeInfo, EpisodePhase, NoOperator, Reset, ZeroActor};
use libfuzzer_sys::arbitrary::{Result, Unstructured};
use libfuzzer_sys::fuzz_target;
use protocol::s1::{ACTION_DIMS, REGION_FRAMES, STATE_DIMS};
use protocol::{
    ChunkRequest, ClampCounts, ControllerMessage, EpisodeEnd, ExecReport, Limits, Outcome,
    ReportFlags, S1ControllerMessage, State,
};
use smoothrl_fuzz::{any_f32, near_u32};

const EPISODE: u32 = 3;
/// Position limits of every dim: ±2.
const POS: f32 = 2.0;

fuzz_target!(|data: &[u8]| {
    let _ = run(&mut Unstructured::new(data));
});

fn limits() -> Limits<ACTION_DIMS> {
    Limits {
        position_min: protocol::Action([-POS; ACTION_DIMS]),
        position_max: protocol::Action([POS; ACTION_DIMS]),
        velocity_max: protocol::Action([1.0; ACTION_DIMS]),
        acceleration_max: protocol::Action([10.0; ACTION_DIMS]),
        jerk_max: protocol::Action([100.0; ACTION_DIMS]),
    }
}

/// Mostly plausible values (inside the limits), sometimes anything.
fn value(u: &mut Unstructured<'_>) -> Result<f32> {
    Ok(if u.ratio(7u8, 8)? {
        f32::from(u.int_in_range(-150i16..=150)?) * 0.01
    } else {
        any_f32(u)?
    })
}

fn actions(u: &mut Unstructured<'_>) -> Result<[Action; REGION_FRAMES]> {
    let mut out = [Action::ZERO; REGION_FRAMES];
    if u.ratio(1u8, 2)? {
        return Ok(out);
    }
    for _ in 0..u.int_in_range(0u8..=6)? {
        let (f, d) = (u.choose_index(REGION_FRAMES)?, u.choose_index(ACTION_DIMS)?);
        out[f].0[d] = value(u)?;
    }
    Ok(out)
}

fn message(u: &mut Unstructured<'_>, next: u32) -> Result<S1ControllerMessage> {
    let episode = if u.ratio(15u8, 16)? {
        EPISODE
    } else {
        u.arbitrary()?
    };
    Ok(match u.int_in_range(0u8..=9)? {
        0..=3 => {
            let seq = near_u32(u, next)?;
            let frame = if u.ratio(7u8, 8)? {
                seq.wrapping_mul(REGION_FRAMES as u32)
            } else {
                u.arbitrary()?
            };
            let mut state = [0.0; STATE_DIMS];
            for _ in 0..u.int_in_range(0u8..=4)? {
                state[u.choose_index(STATE_DIMS)?] = value(u)?;
            }
            ControllerMessage::ChunkRequest(ChunkRequest {
                episode,
                seq,
                frame,
                state: State(state),
                committed: actions(u)?,
            })
        }
        4..=7 => ControllerMessage::ExecReport(ExecReport {
            episode,
            seq: near_u32(u, next.saturating_sub(1))?,
            issued: actions(u)?,
            clamps: ClampCounts::default(),
            flags: ReportFlags {
                late: u.ratio(1u8, 8)?,
                fallback: u.ratio(1u8, 16)?,
                rejected: u.ratio(1u8, 16)?,
            },
        }),
        8 => ControllerMessage::EpisodeEnd(EpisodeEnd {
            episode,
            frame: u.arbitrary()?,
            outcome: Outcome::Aborted,
        }),
        // Whatever the wire decodes from the fuzzer's bytes.
        _ => {
            let len = u.int_in_range(0usize..=64)?;
            let bytes = u.bytes(len.min(u.len()))?;
            match protocol::framing::decode_message::<S1ControllerMessage>(bytes) {
                Ok(msg) => msg,
                Err(_) => return message(u, next),
            }
        }
    })
}

fn run(u: &mut Unstructured<'_>) -> Result<()> {
    let announced = u.arbitrary::<bool>()?.then(limits);
    let max_frames = u.int_in_range(1u32..=400)?;
    let mut messages = Vec::new();
    let mut next = 0u32;
    while !u.is_empty() && messages.len() < 256 {
        let msg = message(u, next)?;
        if let ControllerMessage::ChunkRequest(r) = &msg
            && r.seq == next
        {
            next = next.saturating_add(1);
        }
        messages.push(msg);
    }
    let info = EpisodeInfo {
        episode: EPISODE,
        configuration: u.int_in_range(0..=2)?,
        seed: 1,
        phase: EpisodePhase::Online,
        reset: Reset::Nominal,
    };
    let summary = drive_recorded(
        &info,
        announced,
        max_frames,
        messages.iter().copied(),
        &mut ScriptedPolicy::default(),
        &mut ZeroActor,
        &mut NoOperator,
    );

    // Accepted requests: steps 0, 1, 2, … on the frame grid, finite bounded states.
    for (i, r) in summary.requests.iter().enumerate() {
        assert_eq!(r.episode, EPISODE);
        assert_eq!(r.seq as usize, i);
        assert_eq!(u64::from(r.frame), u64::from(r.seq) * REGION_FRAMES as u64);
        assert!(
            r.state
                .0
                .iter()
                .all(|x| x.is_finite() && x.abs() <= STATE_ABS_MAX)
        );
        assert!(r.committed.iter().all(Action::is_finite));
    }
    // Accepted reports: increasing steps already asked for, finite, within the limits.
    let asked = summary.requests.len() as u32;
    for pair in summary.reports.windows(2) {
        assert!(pair[0].seq < pair[1].seq);
    }
    for rep in &summary.reports {
        assert_eq!(rep.episode, EPISODE);
        assert!(rep.seq < asked);
        assert!(rep.issued.iter().all(Action::is_finite));
        if announced.is_some() {
            let margin = 0.05 * 2.0 * POS + 1.0e-3;
            assert!(
                rep.issued
                    .iter()
                    .flat_map(|a| a.0)
                    .all(|x| x.abs() <= POS + margin)
            );
        }
    }
    // Every message of this episode before the decision was either used or counted.
    let seen_requests = messages
        .iter()
        .filter(|m| matches!(m, ControllerMessage::ChunkRequest(r) if r.episode == EPISODE))
        .count();
    let seen_reports = messages
        .iter()
        .filter(|m| matches!(m, ControllerMessage::ExecReport(r) if r.episode == EPISODE))
        .count();
    let used_requests = summary.requests.len() + summary.rejected_requests as usize;
    let used_reports = summary.reports.len() + summary.rejected_reports as usize;
    assert!(used_requests <= seen_requests && used_reports <= seen_reports);
    if summary.controller_end.is_none() && summary.frames < max_frames {
        // Not decided early: every message was read.
        assert_eq!((used_requests, used_reports), (seen_requests, seen_reports));
    }
    assert!(summary.decisions.len() <= summary.requests.len());
    assert!(summary.frames <= max_frames);

    // The learner's view of the episode.
    let shapes = Shapes::s1(SCRIPTED_TOKEN_DIMS);
    if let Ok((transitions, interventions)) =
        transitions_from_log(&summary.log(info), &shapes, 0.99)
    {
        assert_eq!(interventions, 0);
        for t in &transitions {
            t.check(&shapes)
                .expect("transitions from checked messages are sound");
        }
    }
    Ok(())
}
