//! A one-decision contextual task: the smallest problem on which value-gradient RL must
//! work, with a known answer.
//!
//! Each episode draws a context `c ∈ [−1, 1]` (what the base policy "perceives"), which
//! reaches the learner only through the RL token. The base policy holds still: its chunk is
//! zero on every dim. One decision is made at frame 0; its execution region `[n, 2n)` is
//! issued, then the episode ends. It succeeds, with a sparse reward at its last frame,
//! with probability `exp(−e²/2w²)`, where `e` is the mean issued value of trainable dim 0
//! over the execution region minus the best correction `a*(c) = 0.6·b·c` (`b` the ±0.05
//! correction bound) and `w = 0.25·b`. The base policy (`e = −a*`) succeeds about half the
//! time; the correction `a*(c)` always does. Nothing but the reward says where `a*` is: a
//! learner finds it only by exploring and reading its critic's action gradient.
//!
//! It is the first rung of the learner's ladder of checks (`smoothrl/tests/ladder.rs`):
//! a learner that cannot find `a*` here will not find a correction on a robot.

use crate::rng::{SimRng, Stream};
use host_core::{
    Action, Actor, BasePolicy, EnvError, Environment, EpisodeInfo, EpisodeLog, EpisodePhase,
    Inference, Operator, PolicyError, Reset, decide,
};
use protocol::s1::{HORIZON, REGION_FRAMES, STATE_DIMS};
use protocol::{
    Chunk, ClampCounts, ExecReport, Intervention, Outcome, ReportFlags, S1ChunkRequest,
};

/// The correction bound the task is built around (the learner's default).
pub const BOUND: f32 = 0.05;
/// The best correction per unit of context, as a fraction of the bound.
pub const OPTIMUM_GAIN: f32 = 0.6;
/// Width of the success probability's bell, as a fraction of the bound.
pub const WIDTH: f32 = 0.25;
/// Width of the RL token.
pub const TOKEN_DIMS: usize = 8;
/// Contexts of the evaluation set.
pub const EVALUATION_CONTEXTS: [f32; 8] = [-0.9, -0.7, -0.5, -0.3, 0.3, 0.5, 0.7, 0.9];

/// The best correction of trainable dim 0 for context `c`.
pub fn optimum(c: f32) -> f32 {
    OPTIMUM_GAIN * BOUND * c
}

/// The probability of success when dim 0's execution region averages `issued`.
pub fn success_probability(c: f32, issued: f32) -> f64 {
    let e = f64::from(issued - optimum(c));
    let w = f64::from(WIDTH * BOUND);
    (-(e * e) / (2.0 * w * w)).exp()
}

/// The base policy's mean chance of success over the evaluation contexts.
pub fn mean_base_success() -> f64 {
    let n = EVALUATION_CONTEXTS.len() as f64;
    EVALUATION_CONTEXTS
        .iter()
        .map(|&c| success_probability(c, 0.0))
        .sum::<f64>()
        / n
}

/// The token of context `c`: a few smooth features of it.
pub fn token(c: f32) -> Vec<f32> {
    vec![
        c,
        c * c,
        (core::f32::consts::PI * c).sin(),
        (core::f32::consts::PI * c).cos(),
        1.0,
        -1.0,
        0.5 * c,
        -0.5 * c,
    ]
}

/// The context of an episode: from its seed, or fixed for the evaluation set.
fn context(info: &EpisodeInfo) -> f32 {
    match info.phase {
        EpisodePhase::Evaluation => {
            EVALUATION_CONTEXTS[info.configuration as usize % EVALUATION_CONTEXTS.len()]
        }
        _ => {
            let mut rng = SimRng::new(info.seed, Stream::Task);
            rng.uniform_in(-1.0, 1.0) as f32
        }
    }
}

/// The base policy of the task: a zero chunk and the context's token.
#[derive(Debug, Clone, Default)]
struct HoldPolicy {
    context: f32,
}

impl BasePolicy for HoldPolicy {
    fn begin(&mut self, episode: &EpisodeInfo) {
        self.context = context(episode);
    }

    fn infer(&mut self, request: &S1ChunkRequest) -> Result<Inference, PolicyError> {
        Ok(Inference {
            reference: Chunk {
                episode: request.episode,
                seq: request.seq,
                first_frame: request.frame,
                frames: [Action::ZERO; HORIZON],
                intervention: Intervention::None,
            },
            token: token(self.context),
            latency: core::time::Duration::from_millis(100),
        })
    }
}

/// The task as an [`Environment`].
#[derive(Debug, Clone, Default)]
pub struct ContextualEnvironment {
    policy: HoldPolicy,
}

impl ContextualEnvironment {
    /// The task.
    pub fn new() -> Self {
        Self::default()
    }

    fn info(seed: u64, index: u32, phase: EpisodePhase, configuration: u32) -> EpisodeInfo {
        EpisodeInfo {
            episode: index,
            configuration,
            seed: seed
                .wrapping_mul(0x9E37_79B9_7F4A_7C15)
                .wrapping_add(u64::from(index)),
            phase,
            reset: Reset::Nominal,
        }
    }
}

impl Environment for ContextualEnvironment {
    fn task(&self) -> &str {
        "contextual"
    }

    fn token_dims(&self) -> usize {
        TOKEN_DIMS
    }

    fn training_episode(&self, run_seed: u64, index: u32) -> EpisodeInfo {
        Self::info(run_seed, index, EpisodePhase::Online, 0)
    }

    fn evaluation_set(&self, run_seed: u64) -> Vec<EpisodeInfo> {
        (0..EVALUATION_CONTEXTS.len() as u32)
            .map(|c| Self::info(!run_seed, 1_000 + c, EpisodePhase::Evaluation, c))
            .collect()
    }

    fn run_episode(
        &mut self,
        episode: &EpisodeInfo,
        actor: &mut dyn Actor,
        operator: &mut dyn Operator,
    ) -> Result<EpisodeLog, EnvError> {
        self.policy.begin(episode);
        actor.begin(episode);
        operator.begin(episode);
        let request = S1ChunkRequest {
            episode: episode.episode,
            seq: 0,
            frame: 0,
            state: protocol::State([0.0; STATE_DIMS]),
            committed: [Action::ZERO; REGION_FRAMES],
        };
        let decided = decide(&mut self.policy, actor, operator, &request)
            .map_err(|e| EnvError::Failed(e.to_string()))?;
        let mut issued = [Action::ZERO; REGION_FRAMES];
        issued.copy_from_slice(&decided.entry.chunk.frames[REGION_FRAMES..2 * REGION_FRAMES]);
        let mean = issued.iter().map(|a| a.0[0]).sum::<f32>() / REGION_FRAMES as f32;
        let p = success_probability(self.policy.context, mean);
        let mut draw = SimRng::new(episode.seed, Stream::Outcome);
        let outcome = if draw.chance(p) {
            Outcome::Success
        } else {
            Outcome::Failure
        };
        Ok(EpisodeLog {
            info: *episode,
            outcome,
            decisions: vec![decided.entry],
            reports: vec![ExecReport {
                episode: episode.episode,
                seq: 0,
                issued,
                clamps: ClampCounts::default(),
                flags: ReportFlags::default(),
            }],
            end_frame: 2 * REGION_FRAMES as u32,
            smoothness: None,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use host_core::{NoOperator, ZeroActor};

    #[test]
    fn the_base_policy_succeeds_about_half_the_time_and_the_optimum_always_helps() {
        let mut env = ContextualEnvironment::new();
        let episodes = 2000;
        let successes = (1..=episodes)
            .filter(|&i| {
                let info = env.training_episode(3, i);
                env.run_episode(&info, &mut ZeroActor, &mut NoOperator)
                    .expect("episode")
                    .succeeded()
            })
            .count();
        let rate = successes as f64 / f64::from(episodes);
        // E[exp(−(0.6c)²/(2·0.25²))] over c ~ U(−1, 1) ≈ 0.51.
        assert!((0.47..0.56).contains(&rate), "base rate {rate}");
        for c in EVALUATION_CONTEXTS {
            assert!(success_probability(c, optimum(c)) == 1.0);
            assert!(success_probability(c, 0.0) < 0.9);
        }
    }
}
