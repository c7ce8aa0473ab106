//! The real-time host session: the controller's TCP link, its handshake, and the drive
//! loop of an episode.
//!
//! ```text
//!  host (this session)                       controller (the robot's real-time process)
//!  base policy, actor, operator  <--TCP-->   executor at the frame or servo rate, CAN
//!                                framing
//! ```
//!
//! * **Link** ([`link`]): TCP with the `protocol` framing. The controller connects and
//!   sends `Hello`; the host answers with `protocol::answer_hello`; anything but `Accepted`
//!   ends the connection with a typed error on both sides. Then the host sends
//!   `EpisodeStart`, `Chunk` and `EpisodeEnd`; the controller sends `ChunkRequest`,
//!   `ExecReport`, `Fault`, `EpisodeEnd` (safe stop) and `Telemetry`.
//! * **Episodes** ([`host`]): each request goes through the one decision pipeline
//!   ([`crate::decide`]); the operator watches what the controller reports as issued and
//!   labels the outcome. Before each episode the host may move the robot to the episode's
//!   start pose with a short reset episode (a minimum-jerk move from the measured pose).

pub mod host;
pub mod link;

pub use host::{
    ControllerLink, EpisodeSpec, EpisodeSummary, HostError, HostReport, HostSession,
    LISTENING_LINE, RESET_FRAMES, accept, issued_frames, listen,
};
pub use link::{Link, LinkCounters, LinkError};

use crate::actor::Actor;
use crate::operator::Operator;
use crate::policy::BasePolicy;
use protocol::LoopConfig;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// Episode numbers from this one up are the host's reset moves, not task episodes.
pub const RESET_EPISODE_BASE: u32 = 0x8000_0000;

/// The minimum-jerk profile `10s³ − 15s⁴ + 6s⁵` on `s ∈ [0, 1]` (clamped).
pub fn min_jerk(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * (10.0 + s * (-15.0 + 6.0 * s))
}

/// What [`serve`] runs.
#[derive(Debug, Clone, PartialEq)]
pub struct ServeConfig {
    /// Address to listen on, e.g. `127.0.0.1:7878` (port 0: any free port).
    pub listen: String,
    /// The loop configuration the controller must run.
    pub loop_config: LoopConfig,
    /// The episodes, in order.
    pub episodes: Vec<EpisodeSpec>,
    /// How long to wait for a controller.
    pub accept_timeout: Duration,
}

/// Listens on `config.listen` (printing [`LISTENING_LINE`] and the address), accepts one
/// controller and runs `config.episodes` through the pipeline with the same actor.
/// `shutdown` stops it between episodes.
pub fn serve(
    config: &ServeConfig,
    policy: &mut dyn BasePolicy,
    actor: &mut dyn Actor,
    operator: &mut dyn Operator,
    shutdown: &AtomicBool,
) -> Result<HostReport, HostError> {
    let listener = listen(&config.listen)?;
    let mut session = accept(&listener, &config.loop_config, config.accept_timeout)?;
    let mut episodes = Vec::new();
    for spec in &config.episodes {
        if shutdown.load(Ordering::Relaxed) {
            break;
        }
        episodes.push(session.run_episode(spec, policy, actor, operator)?);
    }
    Ok(HostReport {
        episodes,
        link: session.link_counters().clone(),
    })
}
