//! Evaluation points: the environment's evaluation set (and its held-out set) once, with
//! the actor or the base policy alone, no operator and no exploration noise.

use super::{Observer, RunError, RunResult};
use crate::report::ChunkSmoothness;
use host_core::{Environment, EpisodeLog, NoOperator};
use host_learner::learner::LearnerError;
use host_learner::learner::diagnostics::CriticDiagnostics;
use host_learner::net_actor::{NetActor, PolicyNet};
use serde::{Deserialize, Serialize};
use std::rc::Rc;

/// One evaluation point's result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalPoint {
    /// Cumulative training episodes before it (0: the base policy alone).
    pub episodes: u32,
    /// Successful episodes.
    pub successes: u32,
    /// Evaluation episodes.
    pub trials: u32,
    /// RMS end-effector acceleration over the arms, m/s².
    pub rms_acc: f64,
    /// RMS end-effector jerk over the arms, m/s³.
    pub rms_jerk: f64,
    /// Successful episodes of the held-out set.
    #[serde(default)]
    pub held_out_successes: u32,
    /// Episodes of the held-out set (0: the environment has none).
    #[serde(default)]
    pub held_out_trials: u32,
    /// The right end effector per chunk and across handovers.
    #[serde(flatten)]
    pub chunks: ChunkSmoothness,
    /// What the critic knew at this point (`None`: the base policy's point, or a run
    /// folder written before it was measured, or in another layout of the measurements).
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "crate::report::readable_or_none"
    )]
    pub critic: Option<CriticDiagnostics>,
}

/// Runs the environment's evaluation set once with `net` in the loop (`None`: the base
/// policy alone), no exploration noise, no operator.
pub fn evaluate(
    env: &mut dyn Environment,
    seed: u64,
    episodes: u32,
    net: Option<&Rc<PolicyNet>>,
    observer: &mut dyn Observer,
) -> RunResult<EvalPoint> {
    Ok(evaluate_logged(env, seed, episodes, net, observer)?.0)
}

/// [`evaluate`], with the episodes' logs (nominal set first, then the held-out set).
pub fn evaluate_logged(
    env: &mut dyn Environment,
    seed: u64,
    episodes: u32,
    net: Option<&Rc<PolicyNet>>,
    observer: &mut dyn Observer,
) -> RunResult<(EvalPoint, Vec<EpisodeLog>)> {
    let mut logs = Vec::new();
    let set = env.evaluation_set(seed);
    let held_out = env.held_out_set(seed);
    let total = set.len() + held_out.len();
    let mut successes = 0;
    let mut held_out_successes = 0;
    // Sums of squares over the nominal episodes: acceleration, jerk, the right end
    // effector's per-chunk acceleration and jerk and its handover jerk.
    let mut squares = [0.0f64; 5];
    for (i, info) in set.iter().chain(held_out.iter()).enumerate() {
        observer.evaluating(episodes, i, total);
        let mut actor = NetActor::new(net.map(Rc::clone), None);
        let log = env.run_episode(info, &mut actor, &mut NoOperator)?;
        log.check()
            .map_err(|e| RunError::Learner(LearnerError::Record(e.to_string())))?;
        if i < set.len() {
            successes += u32::from(log.succeeded());
            // Smoothness on the nominal set: the same episodes at every point.
            let s = log.smoothness.unwrap_or_default();
            let values = [
                s.rms_acc,
                s.rms_jerk,
                s.right_chunk_acc,
                s.right_chunk_jerk,
                s.right_boundary_jerk,
            ];
            for (sum, v) in squares.iter_mut().zip(values) {
                *sum += v * v;
            }
        } else {
            held_out_successes += u32::from(log.succeeded());
        }
        logs.push(log);
    }
    let n = set.len().max(1) as f64;
    let [acc, jerk, chunk_acc, chunk_jerk, boundary] = squares.map(|sum| (sum / n).sqrt());
    let point = EvalPoint {
        episodes,
        successes,
        trials: set.len() as u32,
        rms_acc: acc,
        rms_jerk: jerk,
        held_out_successes,
        held_out_trials: held_out.len() as u32,
        chunks: ChunkSmoothness {
            right_chunk_acc: chunk_acc,
            right_chunk_jerk: chunk_jerk,
            right_boundary_jerk: boundary,
        },
        critic: None,
    };
    Ok((point, logs))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_point_whose_measurements_do_not_read_still_loads_without_them() {
        let point = EvalPoint {
            episodes: 150,
            successes: 9,
            trials: 18,
            rms_acc: 1.0,
            rms_jerk: 2.0,
            held_out_successes: 8,
            held_out_trials: 18,
            chunks: ChunkSmoothness::default(),
            critic: Some(CriticDiagnostics::default()),
        };
        let mut json = serde_json::to_value(&point).expect("json");
        let back: EvalPoint = serde_json::from_value(json.clone()).expect("read");
        assert_eq!(back, point);
        // Another layout, or a NaN written as null: the point without its measurements.
        json["critic"]["alignment"] = serde_json::json!({"chunks": 3, "cos_mean": null});
        let back: EvalPoint = serde_json::from_value(json).expect("read");
        assert_eq!(back.critic, None);
        assert_eq!(back.successes, 9);
    }
}
