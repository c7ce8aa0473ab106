//! A scripted robot: a deterministic stand-in for an environment and its base policy, for
//! tests and examples of code written against the seam (a learner, a session).
//!
//! Each episode runs the ideal asynchronous schedule of the timing model: decision `k` at
//! frame `k·n` commits the `n` frames the chunk in force gives, the answer always arrives
//! on time, and the report of window `k − 1` is exactly the request's committed region.
//! The base policy ([`ScriptedPolicy`]) moves the trainable dims towards a per-configuration
//! target with a systematic error; the episode succeeds if the last issued frame is within
//! [`ScriptedEnvironment::TOLERANCE`] of the target on dim 0, so an actor (or an operator)
//! that corrects the error turns failures into successes.

use crate::Action;
use crate::actor::{Actor, DecisionInput};
use crate::decision::decide;
use crate::environment::{EnvError, Environment};
use crate::episode_log::{EpisodeInfo, EpisodeLog, EpisodePhase, Reset};
use crate::operator::Operator;
use crate::policy::{BasePolicy, Inference, PolicyError};
use core::time::Duration;
use protocol::s1::{HORIZON, REGION_FRAMES};
use protocol::{
    Chunk, ClampCounts, ExecReport, Intervention, ReportFlags, S1Chunk, S1ChunkRequest,
};

/// The scripted base policy: a ramp towards the configuration's target, short of it by a
/// fixed systematic error; its RL token encodes the configuration and the phase.
#[derive(Debug, Clone, Default)]
pub struct ScriptedPolicy {
    target: f32,
}

/// Token width of the scripted policy.
pub const SCRIPTED_TOKEN_DIMS: usize = 4;

/// The systematic error of the scripted policy on dim 0.
pub const SCRIPTED_ERROR: f32 = 0.03;

fn target_of(configuration: u32) -> f32 {
    0.1 * (configuration as f32 + 1.0)
}

impl BasePolicy for ScriptedPolicy {
    fn begin(&mut self, episode: &EpisodeInfo) {
        self.target = target_of(episode.configuration);
    }

    fn infer(&mut self, request: &S1ChunkRequest) -> Result<Inference, PolicyError> {
        let aim = self.target - SCRIPTED_ERROR;
        let mut frames = [Action::ZERO; HORIZON];
        let mut last = request.committed[REGION_FRAMES - 1];
        for (i, f) in frames.iter_mut().enumerate() {
            *f = match request.committed.get(i) {
                Some(c) => *c,
                None => {
                    // A first-order approach to the aim on the first dims.
                    for d in 0..3 {
                        last.0[d] += 0.3 * (aim - last.0[d]);
                    }
                    last
                }
            };
        }
        let phase = request.frame as f32 / 100.0;
        Ok(Inference {
            reference: Chunk {
                episode: request.episode,
                seq: request.seq,
                first_frame: request.frame,
                frames,
                intervention: Intervention::None,
            },
            token: vec![self.target, phase, 1.0, -1.0],
            latency: Duration::from_millis(50),
        })
    }
}

/// The scripted environment: three configurations, eight decisions per episode.
#[derive(Debug, Clone, Default)]
pub struct ScriptedEnvironment {
    policy: ScriptedPolicy,
}

/// Salts the run seed for the held-out set's episodes ("HELD"), apart from training's.
const HELD_OUT_SALT: u64 = 0x4845_4C44;
/// Fibonacci hashing's multiplier (2^64 / φ): spreads consecutive run seeds apart.
const SEED_SPREAD: u64 = 0x9E37_79B9_7F4A_7C15;

impl ScriptedEnvironment {
    /// Decisions per episode.
    pub const DECISIONS: u32 = 8;
    /// Configurations.
    pub const CONFIGURATIONS: u32 = 3;
    /// How close dim 0 must end to the target for a success.
    pub const TOLERANCE: f32 = 0.01;

    fn info(seed: u64, index: u32, phase: EpisodePhase) -> EpisodeInfo {
        let mixed = seed
            .wrapping_mul(SEED_SPREAD)
            .wrapping_add(u64::from(index));
        EpisodeInfo {
            episode: index,
            configuration: index % Self::CONFIGURATIONS,
            seed: mixed,
            phase,
            reset: Reset::Nominal,
        }
    }
}

impl Environment for ScriptedEnvironment {
    fn task(&self) -> &str {
        "scripted"
    }

    fn token_dims(&self) -> usize {
        SCRIPTED_TOKEN_DIMS
    }

    fn training_episode(&self, run_seed: u64, index: u32) -> EpisodeInfo {
        Self::info(run_seed, index, EpisodePhase::Online)
    }

    fn held_out_set(&self, run_seed: u64) -> Vec<EpisodeInfo> {
        (0..Self::CONFIGURATIONS)
            .map(|c| EpisodeInfo {
                reset: Reset::Varied,
                ..Self::info(run_seed ^ HELD_OUT_SALT, 2000 + c, EpisodePhase::Evaluation)
            })
            .collect()
    }

    fn evaluation_set(&self, run_seed: u64) -> Vec<EpisodeInfo> {
        (0..Self::CONFIGURATIONS)
            .map(|c| Self::info(!run_seed, 1000 + c, EpisodePhase::Evaluation))
            .map(|mut info| {
                info.configuration = info.configuration.min(Self::CONFIGURATIONS - 1);
                info
            })
            .collect()
    }

    fn run_episode(
        &mut self,
        episode: &EpisodeInfo,
        actor: &mut dyn Actor,
        operator: &mut dyn Operator,
    ) -> Result<EpisodeLog, EnvError> {
        if episode.configuration >= Self::CONFIGURATIONS {
            return Err(EnvError::UnknownConfiguration(episode.configuration));
        }
        self.policy.begin(episode);
        actor.begin(episode);
        operator.begin(episode);
        let n = REGION_FRAMES as u32;
        let mut source = [Action::ZERO; HORIZON];
        let mut source_first = 0u32;
        let mut decisions = Vec::new();
        let mut reports = Vec::new();
        let mut label = None;
        for k in 0..Self::DECISIONS {
            let t_k = k * n;
            let offset = (t_k - source_first) as usize;
            let mut committed = [Action::ZERO; REGION_FRAMES];
            committed.copy_from_slice(&source[offset..offset + REGION_FRAMES]);
            let mut state = protocol::State([0.0; protocol::s1::STATE_DIMS]);
            state.0[..3].copy_from_slice(&committed[0].0[..3]);
            let request = S1ChunkRequest {
                episode: episode.episode,
                seq: k,
                frame: t_k,
                state,
                committed,
            };
            let decided = decide(&mut self.policy, actor, operator, &request)
                .map_err(|e| EnvError::Failed(e.to_string()))?;
            if k > 0 {
                reports.push(ExecReport {
                    episode: episode.episode,
                    seq: k - 1,
                    issued: committed,
                    clamps: ClampCounts::default(),
                    flags: ReportFlags::default(),
                });
                label = label.or_else(|| operator.watch(t_k, &committed));
            }
            source = decided.entry.chunk.frames;
            source_first = t_k;
            decisions.push(decided.entry);
        }
        let last = source[REGION_FRAMES - 1];
        let reached = (last.0[0] - target_of(episode.configuration)).abs() <= Self::TOLERANCE;
        let outcome = label.unwrap_or(if reached {
            protocol::Outcome::Success
        } else {
            protocol::Outcome::Failure
        });
        Ok(EpisodeLog {
            info: *episode,
            outcome,
            decisions,
            reports,
            end_frame: Self::DECISIONS * n,
            smoothness: None,
        })
    }
}

/// An operator that steps in once, with NaN actions: on the first chunk of the `at`-th
/// episode (1-based) it watches. For tests of what a run does with a non-finite value.
#[derive(Debug, Clone)]
pub struct PoisoningOperator {
    at: usize,
    seen: usize,
    first: bool,
}

impl PoisoningOperator {
    /// Poisons the first chunk of the `at`-th episode it watches.
    pub fn new(at: usize) -> Self {
        Self {
            at,
            seen: 0,
            first: false,
        }
    }
}

impl Operator for PoisoningOperator {
    fn begin(&mut self, _: &EpisodeInfo) {
        self.seen += 1;
        self.first = true;
    }

    fn intervene(&mut self, _: &DecisionInput<'_>, chunk: &mut S1Chunk) -> Intervention {
        if self.seen == self.at && core::mem::replace(&mut self.first, false) {
            for frame in chunk.frames.iter_mut() {
                frame.0[0] = f32::NAN;
            }
            Intervention::Absolute
        } else {
            Intervention::None
        }
    }
}
