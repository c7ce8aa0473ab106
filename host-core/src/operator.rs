//! The person at the robot: interventions and the episode's outcome label.
//!
//! An operator watches each chunk after the actor's correction and may take over its
//! execution region: absolutely (a teleoperated chunk replaces the actor's from frame `n`
//! on) or as a residual (a delta added to it). Either way the chunk's [`Intervention`] flag
//! is set, and the learner records what was issued. The operator also says how an episode
//! went, from the frames the controller confirms issued.

use crate::Action;
use crate::actor::DecisionInput;
use crate::episode_log::EpisodeInfo;
use protocol::{Intervention, Outcome, S1Chunk};

/// A person who may intervene and who labels the outcome.
pub trait Operator {
    /// Before `next` starts, in a session with a person at the robot: waits until the scene
    /// is reset for it. `false`: stop the session instead (the person quit, or no more
    /// input can come). Simulated operators are always ready.
    fn ready(&mut self, _next: &EpisodeInfo) -> bool {
        true
    }

    /// A new episode starts.
    fn begin(&mut self, _episode: &EpisodeInfo) {}

    /// Looks at the decision and, to step in, rewrites `chunk` from frame `n` on and sets
    /// its flag. Returns what it did.
    fn intervene(&mut self, input: &DecisionInput<'_>, chunk: &mut S1Chunk) -> Intervention;

    /// Episode frames `[first, first + issued.len())` were issued. Returns the outcome
    /// once the episode is decided (`None`: it goes on).
    fn watch(&mut self, _first: u32, _issued: &[Action]) -> Option<Outcome> {
        None
    }

    /// `episode` ended with `outcome` (a person keeps track of how the recent episodes
    /// went; a training loop calls this after every training episode).
    fn end(&mut self, _episode: &EpisodeInfo, _outcome: Outcome) {}
}

/// Nobody at the robot: never intervenes, never decides (the episode runs to its length).
#[derive(Debug, Clone, Copy, Default)]
pub struct NoOperator;

impl Operator for NoOperator {
    fn intervene(&mut self, _input: &DecisionInput<'_>, _chunk: &mut S1Chunk) -> Intervention {
        Intervention::None
    }
}

/// A borrowed Operator is one too (a loop can hold the caller's for an episode).
impl<T: Operator + ?Sized> Operator for &mut T {
    fn ready(&mut self, next: &EpisodeInfo) -> bool {
        (**self).ready(next)
    }
    fn begin(&mut self, episode: &EpisodeInfo) {
        (**self).begin(episode)
    }
    fn intervene(&mut self, input: &DecisionInput<'_>, chunk: &mut S1Chunk) -> Intervention {
        (**self).intervene(input, chunk)
    }
    fn watch(&mut self, first: u32, issued: &[Action]) -> Option<Outcome> {
        (**self).watch(first, issued)
    }
    fn end(&mut self, episode: &EpisodeInfo, outcome: Outcome) {
        (**self).end(episode, outcome)
    }
}
