//! The host's seam: what the learner needs from a robot, a base policy and a person, and
//! the one decision pipeline and real-time session built on it.
//!
//! Nothing here knows libtorch or the simulator. The learner (`host-learner`) is written
//! against these traits; the simulator (`hil-sim`) implements them for a simulated robot,
//! and a real deployment implements them for a policy server, a gamepad and a robot's
//! controller.
//!
//! * [`policy`]: [`BasePolicy`], one inference of the frozen base policy for a request:
//!   the reference chunk `ā`, the RL token `z` (possibly empty) and its latency.
//! * [`actor`]: [`Actor`], from a [`DecisionInput`] to a bounded [`ResidualChunk`] over the
//!   execution region, and how a residual is applied.
//! * [`operator`]: [`Operator`], a person who may intervene (absolute or residual) and
//!   labels the episode's outcome.
//! * [`decision`]: the one decision pipeline (policy, actor, operator) every loop runs.
//! * [`episode_log`]: the episode log, every decision with its reference chunk, the actor's
//!   output and the intervention flag, and the controller's execution reports.
//! * [`environment`]: [`Environment`], something that runs whole episodes (a simulated
//!   robot in process, a real-time robot behind a controller) and has an evaluation set.
//! * [`transition`]: the learner's transitions `τ_t`, built from an episode's decisions and
//!   the controller's execution reports (what was really issued), and the [`Shapes`] they
//!   are sized by.
//! * [`session`]: the real-time host session: the TCP link, the handshake and the drive
//!   loop of an episode, generic over the base policy, the actor and the operator.
//!
//! * [`scripted`]: a deterministic stand-in robot and base policy, for tests of code
//!   written against the seam.
//!
//! The S1 reference platform's facts come from [`protocol::s1`].

pub mod actor;
pub mod config_file;
pub mod decision;
pub mod environment;
pub mod episode_log;
pub mod operator;
pub mod policy;
pub mod scripted;
pub mod session;
pub mod transition;

pub use actor::{Actor, ActorError, DecisionInput, ResidualChunk, ZeroActor};
pub use decision::{Decided, decide, decide_with};
pub use environment::{EnvError, Environment};
pub use episode_log::{
    ArmSmoothness, DecisionEntry, EpisodeInfo, EpisodeLog, EpisodePhase, LogError, Reset,
};
pub use operator::{NoOperator, Operator};
pub use policy::{BasePolicy, Inference, PolicyError, Submitted};
pub use protocol;
pub use transition::{Shapes, Transition, TransitionError};

/// One S1 frame's action.
pub type Action = protocol::Action<{ protocol::s1::ACTION_DIMS }>;
/// One S1 state.
pub type State = protocol::State<{ protocol::s1::STATE_DIMS }>;
