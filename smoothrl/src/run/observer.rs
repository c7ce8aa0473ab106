//! What a run reports while it goes: a progress bar, log lines, a test's counter.

use super::EvalPoint;
use host_learner::learner::Counters;
use host_learner::learner::diagnostics::CriticDiagnostics;
use std::time::Duration;

/// How a training episode went, as a progress display tells it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TrainingEpisode {
    /// The task succeeded.
    pub success: bool,
    /// The operator took over at least one chunk.
    pub intervened: bool,
}

/// What a run reports while it goes (a progress bar, log lines, a test's counter).
pub trait Observer {
    /// The run starts at `done` of `total` episodes.
    fn start(&mut self, _done: u32, _total: u32) {}
    /// Episode `index` (1-based) is in the replay; how it went (`None`: it was already
    /// there, a resumed run catching up), the trainer's counters.
    fn episode(&mut self, _index: u32, _how: Option<TrainingEpisode>, _counters: Counters) {}
    /// With `after` episodes appended, the rollout has been waiting `waited` for the
    /// trainer (its initial fit, the updates it owes, an evaluation's catch-up); called
    /// every [`super::RunOptions::wait_tick`] while it waits, with the trainer's counters
    /// as last shared.
    fn waiting(&mut self, _after: u32, _waited: Duration, _counters: Counters) {}
    /// An evaluation is running (`done` of `total` episodes).
    fn evaluating(&mut self, _episodes: u32, _done: usize, _total: usize) {}
    /// An evaluation point finished.
    fn evaluated(&mut self, _point: &EvalPoint) {}
    /// The critic's diagnostics at the evaluation point after `episodes` are in.
    fn diagnosed(&mut self, _episodes: u32, _critic: &CriticDiagnostics) {}
}

/// An observer that reports nothing.
#[derive(Debug, Default)]
pub struct Quiet;
impl Observer for Quiet {}
