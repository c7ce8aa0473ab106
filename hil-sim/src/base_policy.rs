//! The simulated frozen base policy: chunks, inference latency and the RL token.
//!
//! It stands in for a fine-tuned flow-matching VLA (pi0.5-like) run under a
//! real-time-chunking scheduler:
//!
//! * **Perception.** At the first request of an episode it reads the scene from the state's
//!   task observation and perturbs it once with its perception noise (fixed for the
//!   episode, as a camera's calibration error would be).
//! * **Plan.** It follows the task's [`Skill::Base`] plan for that scene, which carries the
//!   paper's systematic errors. Chunk frame `i` is episode frame `t_k + i`; frames `[0, n)`
//!   are the committed actions verbatim, and from frame `n` on the chunk joins the plan from
//!   the last committed action with an offset that decays over `n` frames
//!   ([`join_committed`]: what real-time chunking's inpainting aims at).
//! * **Faults** ([`VlaFaults`], [`vla_faults`]). Every call samples a new chunk: a smooth
//!   sampling spread, band-limited roughness and a soft seam mismatch after the committed
//!   prefix, per task, configured in the simulator's settings.
//! * **Latency.** Drawn per inference from [`LatencyModel`]; a small fraction overruns the
//!   `n`-frame budget.
//! * **RL token.** A fixed random projection (256 × 24, squashed by `tanh`) of what the
//!   policy perceives: the task, its perceived scene, the phase of the episode and the
//!   measured arm positions, plus a little noise. The systematic errors are smooth
//!   functions of the perceived scene and the phase, so a residual actor reading the token
//!   can learn the correction ([`SimBasePolicy::oracle_correction`] is that correction, and it
//!   fits in the ±0.05 bound). The token says nothing of the faults: the actor sees them only
//!   in the chunk `ā`.

pub mod vla_faults;

pub use vla_faults::{BasePolicySettings, FaultOverride, FaultPreset, FaultsError, VlaFaults};

use crate::clock::{FrameClock, SimDuration};
use crate::layout::{
    ACTION_DIMS, Action, BUDGET, Effector, HORIZON, LEFT_GRIPPER, RIGHT_GRIPPER, State,
};
use crate::rng::{SimRng, Stream};
use crate::tasks::{Plan, SCENE_FEATURES, Scene, Skill, TaskKind};
use protocol::{Chunk, Intervention, S1Chunk, S1ChunkRequest};

/// Size of the RL token.
pub const TOKEN_DIMS: usize = 256;
/// Inputs of the token projection.
pub const TOKEN_FEATURES: usize = 3 + SCENE_FEATURES + 5 + 6 + 2;
/// Seed of the token projection: part of the simulated policy's "weights", not an episode.
const PROJECTION_SEED: u64 = 0x70_6930_2e35; // "pi0.5"

/// The RL token `z`: a fixed-size embedding of what the policy perceives.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RlToken(pub [f32; TOKEN_DIMS]);

/// Inference latency distribution.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LatencyModel {
    /// Mean of an on-time inference, ms.
    pub mean_ms: f64,
    /// Standard deviation of an on-time inference, ms.
    pub sd_ms: f64,
    /// Shortest inference, ms.
    pub min_ms: f64,
    /// Longest on-time inference, ms (just inside the budget).
    pub max_on_time_ms: f64,
    /// Probability that an inference overruns the budget.
    pub overrun_probability: f64,
    /// Longest overrun, ms (overruns are uniform between the budget and this).
    pub overrun_max_ms: f64,
}

impl LatencyModel {
    /// S1: about 150 ms against a 200 ms budget, 2 % overruns of up to 320 ms.
    pub const S1: Self = Self {
        mean_ms: 150.0,
        sd_ms: 20.0,
        min_ms: 90.0,
        max_on_time_ms: 199.0,
        overrun_probability: 0.02,
        overrun_max_ms: 320.0,
    };

    /// A model whose every inference overruns (fallback and safe-stop tests).
    pub const ALWAYS_LATE: Self = Self {
        overrun_probability: 1.0,
        ..Self::S1
    };

    /// Draws one latency.
    pub fn sample(&self, rng: &mut SimRng) -> SimDuration {
        let budget_ms = self.max_on_time_ms + 1.0;
        let ms = if rng.chance(self.overrun_probability) {
            rng.uniform_in(budget_ms + 1.0, self.overrun_max_ms.max(budget_ms + 1.0))
        } else {
            (self.mean_ms + rng.gauss(self.sd_ms)).clamp(self.min_ms, self.max_on_time_ms)
        };
        SimDuration::from_micros((ms * 1000.0).round() as u64)
    }
}

/// What one inference returns.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Inference {
    /// The chunk (reference `ā` for a residual actor).
    pub chunk: S1Chunk,
    /// How long the inference took.
    pub latency: SimDuration,
    /// The RL token.
    pub token: RlToken,
}

#[derive(Debug, Clone, PartialEq)]
struct EpisodeView {
    episode: u32,
    perceived: Scene,
    base: Plan,
    ideal: Plan,
}

/// The simulated frozen base policy for one task.
#[derive(Debug, Clone)]
pub struct SimBasePolicy {
    kind: TaskKind,
    latency: LatencyModel,
    faults: VlaFaults,
    noise: SimRng,
    sampling: SimRng,
    latency_rng: SimRng,
    token_rng: SimRng,
    projection: &'static Projection,
    view: Option<EpisodeView>,
    /// What the policy's cameras show: the task's observation of the scene, given by the
    /// loop ([`SimBasePolicy::see`]). The controller's request carries proprioception only.
    camera: Option<State>,
}

/// The token projection: fixed weights and offsets, the same for every policy instance.
#[derive(Debug)]
struct Projection {
    weights: Vec<f32>,
    offsets: [f32; TOKEN_DIMS],
}

/// Built once per process: the weights are constants of the simulated policy.
fn projection() -> &'static Projection {
    static PROJECTION: std::sync::OnceLock<Projection> = std::sync::OnceLock::new();
    PROJECTION.get_or_init(|| {
        let mut rng = SimRng::fixed(PROJECTION_SEED);
        let scale = 1.5 / (TOKEN_FEATURES as f64).sqrt();
        let weights = (0..TOKEN_DIMS * TOKEN_FEATURES)
            .map(|_| rng.gauss(scale) as f32)
            .collect();
        let mut offsets = [0.0f32; TOKEN_DIMS];
        for o in offsets.iter_mut() {
            *o = rng.gauss(0.3) as f32;
        }
        Projection { weights, offsets }
    })
}

impl SimBasePolicy {
    /// The policy for `kind` with its calibrated faults ([`VlaFaults::calibrated`]), its
    /// noise and latency drawn from episode seed `seed`.
    pub fn new(kind: TaskKind, seed: u64) -> Self {
        Self {
            kind,
            latency: LatencyModel::S1,
            faults: VlaFaults::calibrated(kind),
            noise: SimRng::new(seed, Stream::Policy),
            sampling: SimRng::new(seed, Stream::Sampling),
            latency_rng: SimRng::new(seed, Stream::Latency),
            token_rng: SimRng::new(seed, Stream::Token),
            projection: projection(),
            view: None,
            camera: None,
        }
    }

    /// Replaces the latency model.
    pub fn with_latency(mut self, latency: LatencyModel) -> Self {
        self.latency = latency;
        self
    }

    /// Replaces the fault model.
    pub fn with_faults(mut self, faults: VlaFaults) -> Self {
        self.faults = faults;
        self
    }

    /// The task.
    pub fn kind(&self) -> TaskKind {
        self.kind
    }

    /// The fault model.
    pub fn faults(&self) -> &VlaFaults {
        &self.faults
    }

    /// The latency model.
    pub fn latency_model(&self) -> &LatencyModel {
        &self.latency
    }

    /// Shows the policy's cameras `observed`: the scene part (dims 40..64) of the task's
    /// observation. The policy perceives the scene from it, with its perception noise, at
    /// an episode's first request; nothing of it reaches the request the actor sees.
    pub fn see(&mut self, observed: &State) {
        self.camera = Some(*observed);
    }

    /// What the cameras show, or the request's state where no camera was given (a caller
    /// that builds full states itself).
    fn scene_source<'s>(&'s self, request: &'s S1ChunkRequest) -> &'s State {
        self.camera.as_ref().unwrap_or(&request.state)
    }

    /// Perceives the scene once per episode (at its first request).
    fn view(&mut self, request: &S1ChunkRequest) -> &EpisodeView {
        if self
            .view
            .as_ref()
            .is_some_and(|v| v.episode != request.episode)
        {
            self.view = None;
        }
        let (kind, noise) = (self.kind, &mut self.noise);
        let systematic = Skill::Scaled(self.faults.systematic);
        let source = self.camera.as_ref().unwrap_or(&request.state);
        self.view.get_or_insert_with(|| {
            let perceived = Scene::from_state(kind, source).perceived(noise);
            EpisodeView {
                episode: request.episode,
                base: perceived.plan(systematic),
                ideal: perceived.plan(Skill::Ideal),
                perceived,
            }
        })
    }

    /// Answers a chunk request: chunk, latency, token.
    pub fn infer(&mut self, request: &S1ChunkRequest) -> Inference {
        let (mut frames, perceived) = {
            let view = self.view(request);
            (join_committed(request, &view.base), view.perceived)
        };
        self.faults
            .apply(&mut frames, &mut self.noise, &mut self.sampling);
        let latency = self.latency.sample(&mut self.latency_rng);
        let token = self.token(request, &perceived);
        Inference {
            chunk: Chunk {
                episode: request.episode,
                seq: request.seq,
                first_frame: request.frame,
                frames,
                intervention: Intervention::None,
            },
            latency,
            token,
        }
    }

    /// The chunk the policy would give without its faults (its mean output).
    pub fn mean_chunk(&mut self, request: &S1ChunkRequest) -> [Action; HORIZON] {
        let view = self.view(request);
        join_committed(request, &view.base)
    }

    /// The ideal motion for the scene as this policy perceives it, joined to `request`'s
    /// committed region: what a chunk would be without systematic error and faults. It
    /// perceives the scene as [`Self::infer`] does and draws nothing else.
    pub fn ideal_chunk(&mut self, request: &S1ChunkRequest) -> [Action; HORIZON] {
        let view = self.view(request);
        join_committed(request, &view.ideal)
    }

    /// The correction that turns this policy's (noise-free) chunk for `request` into the
    /// ideal motion for the same perceived scene: `ideal − base`, per frame. It removes the
    /// systematic error and nothing else (perception and chunk noise stay).
    pub fn oracle_correction(&self, request: &S1ChunkRequest) -> [Action; HORIZON] {
        let (b, i) = match &self.view {
            Some(v) if v.episode == request.episode => (
                join_committed(request, &v.base),
                join_committed(request, &v.ideal),
            ),
            _ => {
                let scene = Scene::from_state(self.kind, self.scene_source(request));
                (
                    join_committed(request, &scene.plan(Skill::Scaled(self.faults.systematic))),
                    join_committed(request, &scene.plan(Skill::Ideal)),
                )
            }
        };
        let mut out = [Action::ZERO; HORIZON];
        for f in 0..HORIZON {
            for d in 0..ACTION_DIMS {
                out[f].0[d] = i[f].0[d] - b[f].0[d];
            }
        }
        out
    }

    fn token(&mut self, request: &S1ChunkRequest, scene: &Scene) -> RlToken {
        let mut f = [0.0f64; TOKEN_FEATURES];
        let s = &request.state.0;
        // The task one-hot: the policy knows which task it was prompted with.
        f[self.kind.index()] = 1.0;
        f[3..3 + SCENE_FEATURES].copy_from_slice(&scene.features());
        let phase = f64::from(request.frame) / f64::from(self.kind.episode_frames());
        let tau = core::f64::consts::TAU;
        let b = 3 + SCENE_FEATURES;
        f[b] = 2.0 * phase - 1.0;
        f[b + 1] = (tau * phase).sin();
        f[b + 2] = (tau * phase).cos();
        f[b + 3] = (2.0 * tau * phase).sin();
        f[b + 4] = (2.0 * tau * phase).cos();
        for k in 0..3 {
            f[b + 5 + k] = f64::from(s[Effector::Left.base() + k]) / 0.2;
            f[b + 8 + k] = f64::from(s[Effector::Right.base() + k]) / 0.2;
        }
        f[b + 11] = f64::from(s[LEFT_GRIPPER]);
        f[b + 12] = f64::from(s[RIGHT_GRIPPER]);
        let mut z = [0.0f32; TOKEN_DIMS];
        for (j, out) in z.iter_mut().enumerate() {
            let row = &self.projection.weights[j * TOKEN_FEATURES..(j + 1) * TOKEN_FEATURES];
            let mut acc = f64::from(self.projection.offsets[j]);
            for (w, x) in row.iter().zip(f.iter()) {
                acc += f64::from(*w) * x;
            }
            *out = (acc.tanh() + self.token_rng.gauss(0.01)) as f32;
        }
        RlToken(z)
    }
}

/// A chunk that continues `request`'s committed region into `plan`: frames `[0, n)` are the
/// committed actions; from frame `n` on, the plan plus the committed region's last offset
/// from it, decaying to zero over `n` frames (continuous position, small velocity change).
pub fn join_committed(request: &S1ChunkRequest, plan: &Plan) -> [Action; HORIZON] {
    let mut frames = [Action::ZERO; HORIZON];
    frames[..BUDGET].copy_from_slice(&request.committed);
    let t0 = request.frame;
    let last = plan.action(t0 + BUDGET as u32 - 1);
    let mut offset = [0.0f32; ACTION_DIMS];
    for (d, o) in offset.iter_mut().enumerate() {
        *o = request.committed[BUDGET - 1].0[d] - last.0[d];
    }
    for (i, frame) in frames.iter_mut().enumerate().skip(BUDGET) {
        let j = (i + 1 - BUDGET) as f32 / BUDGET as f32;
        let w = if j < 1.0 { (1.0 - j) * (1.0 - j) } else { 0.0 };
        let p = plan.action(t0 + i as u32);
        for ((x, p), o) in frame.0.iter_mut().zip(p.0.iter()).zip(offset.iter()) {
            *x = p + o * w;
        }
    }
    frames
}

/// The budget as a span at the S1 rate: an inference longer than this is late.
pub fn budget_span() -> SimDuration {
    FrameClock::S1.span(BUDGET as u32)
}

/// The simulated policy on the seam: its inference, the latency drawn in simulated time and
/// the 256-dim RL token. The host's sensors add nothing in process: the in-process
/// controller's state already carries what the cameras see.
impl host_core::BasePolicy for SimBasePolicy {
    fn begin(&mut self, episode: &host_core::EpisodeInfo) {
        let (latency, faults) = (self.latency, self.faults);
        *self = SimBasePolicy::new(self.kind, episode.seed)
            .with_latency(latency)
            .with_faults(faults);
    }

    fn infer(
        &mut self,
        request: &S1ChunkRequest,
    ) -> Result<host_core::Inference, host_core::PolicyError> {
        let inference = SimBasePolicy::infer(self, request);
        Ok(host_core::Inference {
            reference: inference.chunk,
            token: inference.token.0.to_vec(),
            latency: core::time::Duration::from_micros(inference.latency.micros),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn latency_overruns_are_rare_and_bounded() {
        let mut rng = SimRng::new(3, Stream::Latency);
        let model = LatencyModel::S1;
        let n = 10_000;
        let late = (0..n)
            .map(|_| model.sample(&mut rng))
            .filter(|d| *d > budget_span())
            .count();
        let rate = late as f64 / n as f64;
        assert!((0.01..=0.03).contains(&rate), "overrun rate {rate}");
    }
}
