//! The run's report: its evaluation points and the training curve of its replay, written
//! into the run folder at each evaluation point and at the end ([`crate::report`]).

use super::{EvalPoint, RunError, RunOptions, RunResult};
use crate::report::{CheckpointDiagnostics, CheckpointResult, Report, Smoothness, TrainingBlock};
use host_learner::learner::ReplayStore;
use protocol::Outcome;

/// Training episodes per block of the report's training curve.
pub const TRAINING_BLOCK: usize = 10;

/// The report of `points`, with the training curve of `training` (per training episode:
/// succeeded, operator intervened).
pub fn report_of(task: &str, seed: u64, points: &[EvalPoint], training: &[(bool, bool)]) -> Report {
    let last = points.last();
    Report {
        task: task.to_owned(),
        seed,
        checkpoints: points
            .iter()
            .map(|p| CheckpointResult {
                held_out_successes: p.held_out_successes,
                held_out_trials: p.held_out_trials,
                rms_acc: p.rms_acc,
                rms_jerk: p.rms_jerk,
                chunks: p.chunks,
                ..CheckpointResult::new(p.episodes, p.successes, p.trials)
            })
            .collect(),
        smoothness: Smoothness {
            rms_acc: last.map_or(0.0, |p| p.rms_acc),
            rms_jerk: last.map_or(0.0, |p| p.rms_jerk),
        },
        training: TrainingBlock::blocks(training, TRAINING_BLOCK),
        critic: points
            .iter()
            .filter_map(|p| {
                p.critic.as_ref().map(|critic| CheckpointDiagnostics {
                    episodes: p.episodes,
                    critic: critic.clone(),
                })
            })
            .collect(),
    }
}

/// Writes the run's report of `points` and its replay's training curve into `options.out`.
pub(crate) fn write_report(
    options: &RunOptions,
    task: &str,
    points: &[EvalPoint],
    replay: &ReplayStore,
) -> RunResult<Report> {
    let mut points = points.to_vec();
    points.sort_by_key(|p| p.episodes);
    let training: Vec<(bool, bool)> = replay
        .episodes()?
        .iter()
        .map(|e| (e.outcome == Outcome::Success, e.interventions > 0))
        .collect();
    let report = report_of(task, options.seed(), &points, &training);
    report.write(&options.out).map_err(RunError::Report)?;
    Ok(report)
}
