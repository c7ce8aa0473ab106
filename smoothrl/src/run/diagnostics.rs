//! What the critic knows at each evaluation point ([`host_learner::learner::diagnostics`]),
//! measured on the checkpoint just written:
//!
//! * the evaluation episodes of that point (nominal and held-out sets, the actor without
//!   exploration or operator, never in the replay) are the held-out decisions `Q` is
//!   calibrated against their Monte-Carlo returns on;
//! * the replay's most recent [`RECENT_EPISODES`] episodes give the intervened chunks the
//!   action ranking is measured on, and the sample the actor loss's terms, the residual's
//!   use of the bound and the replay's action spread are measured on.
//!
//! Everything here is deterministic (no random draws), so `--sync-updates` runs stay
//! reproducible with it on.

use super::RunResult;
use host_core::EpisodeLog;
use host_learner::learner::diagnostics::{
    self, CriticDiagnostics, HeldOutDecision, IntervenedChunk, mc_returns,
};
use host_learner::learner::transition::transitions_from_log;
use host_learner::learner::{Learner, LearnerError, ReplayStore, Transition};
use protocol::Outcome;

/// Replay episodes (the most recent) the intervened chunks and the sample come from.
pub const RECENT_EPISODES: usize = 100;

/// Transitions (the most recent) the actor loss's terms and the residual's use are
/// measured on: one forward and backward pass of that many rows.
pub const SAMPLE_TRANSITIONS: usize = 512;

/// The held-out decisions of `logs` (evaluation episodes): each transition with its
/// Monte-Carlo return and its episode's outcome.
pub fn held_out_decisions(
    learner: &Learner,
    logs: &[EpisodeLog],
) -> RunResult<Vec<HeldOutDecision>> {
    let gamma = learner.config().gamma;
    let span_discount = learner.span_discount();
    let mut decisions = Vec::new();
    for log in logs {
        let (transitions, _) =
            transitions_from_log(log, learner.shapes(), gamma).map_err(LearnerError::from)?;
        let returns = mc_returns(&transitions, span_discount);
        for (transition, g) in transitions.into_iter().zip(returns) {
            if let Some(mc_return) = g {
                decisions.push(HeldOutDecision {
                    transition,
                    mc_return,
                    success: log.succeeded(),
                    episode_frames: log.end_frame,
                });
            }
        }
    }
    Ok(decisions)
}

/// The intervened chunks of the replay's most recent `recent` episodes, and those
/// episodes' transitions (excluded ones left out), oldest first.
pub fn recent_replay(
    replay: &ReplayStore,
    recent: usize,
) -> RunResult<(Vec<IntervenedChunk>, Vec<Transition>)> {
    let episodes = replay.episodes()?;
    let first = episodes.len().saturating_sub(recent);
    let mut intervened = Vec::new();
    let mut sample = Vec::new();
    for record in &episodes[first..] {
        let success = record.outcome == Outcome::Success;
        for t in replay.episode_transitions(record.id)? {
            if t.excluded {
                continue;
            }
            if t.intervened {
                intervened.push(IntervenedChunk {
                    transition: t.clone(),
                    success,
                });
            }
            sample.push(t);
        }
    }
    Ok((intervened, sample))
}

/// Measures `learner` on the evaluation episodes `logs` and the replay's recent episodes.
pub fn diagnose(
    learner: &Learner,
    logs: &[EpisodeLog],
    replay: &ReplayStore,
) -> RunResult<CriticDiagnostics> {
    let held_out = held_out_decisions(learner, logs)?;
    let (intervened, sample) = recent_replay(replay, RECENT_EPISODES)?;
    let newest = &sample[sample.len().saturating_sub(SAMPLE_TRANSITIONS)..];
    Ok(diagnostics::diagnose(
        learner,
        &held_out,
        &intervened,
        newest,
        &sample,
    )?)
}
