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
//!   ends the connection with a typed error on both sides. Both then prove the pre-shared
//!   key ([`key`]; `Auth` messages binding both nonces), and every later frame carries a
//!   MAC and a counter (`protocol/WIRE.md` §3, §5); a peer whose frames fail it
//!   [`MAX_AUTH_FAILURES`] times is disconnected ([`LinkError::Forged`]). [`Server`]
//!   listens on after a bad or lost peer and refuses a second controller as `Busy`. Then the host sends
//!   `EpisodeStart`, `Chunk` and `EpisodeEnd`; the controller sends `ChunkRequest`,
//!   `ExecReport`, `Fault`, `EpisodeEnd` (safe stop) and `Telemetry`.
//! * **Episodes** ([`host`]): each request goes through the one decision pipeline
//!   ([`crate::decide`]); the operator watches what the controller reports as issued and
//!   labels the outcome. Before each episode the host may move the robot to the episode's
//!   start pose with a short reset episode (a minimum-jerk move from the measured pose).

pub mod handshake;
pub mod host;
pub mod key;
pub mod link;

pub use handshake::{HANDSHAKE_TIMEOUT, MAX_HANDSHAKES};
pub use host::{
    ControllerLink, EpisodeSpec, EpisodeSummary, HostError, HostReport, HostSession,
    LISTENING_LINE, PeerCounters, PeerValueError, RESET_FRAMES, STATE_ABS_MAX, Server, accept,
    drive_recorded, handshake, issued_frames, listen,
};
pub use key::{
    KeyError, check_unauthenticated, key_or_public, random_nonce, read_key, write_new_key,
};
pub use link::{Link, LinkCounters, LinkError, MAX_AUTH_FAILURES};

use crate::actor::Actor;
use crate::operator::Operator;
use crate::policy::BasePolicy;
use protocol::{Key, LoopConfig};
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
    /// How long to wait for a controller (at the start, and after a lost session).
    pub accept_timeout: Duration,
    /// The link key ([`Key::PUBLIC`]: unauthenticated, loopback only).
    pub key: Key,
    /// Each connection's whole handshake must end by this ([`HANDSHAKE_TIMEOUT`] is the
    /// usual value); handshakes run side by side, so a long one delays no one.
    pub handshake_timeout: Duration,
}

/// Episodes on one controller session at a time ([`Server`]): a peer whose handshake
/// fails is dropped and the server listens on; an episode whose link is lost or silent is
/// run again on the next session.
pub struct SessionRunner {
    server: Server,
    session: Option<HostSession>,
    link: LinkCounters,
    accept_timeout: Duration,
}

impl SessionRunner {
    /// Listens on `listen` (printing [`LISTENING_LINE`] and the address).
    pub fn bind(
        listen: &str,
        loop_config: LoopConfig,
        key: Key,
        accept_timeout: Duration,
    ) -> Result<Self, HostError> {
        Ok(Self {
            server: Server::bind(listen, loop_config, key)?,
            session: None,
            link: LinkCounters::default(),
            accept_timeout,
        })
    }

    /// The server (its handshake and silence timeouts apply to the sessions accepted from
    /// now on).
    pub fn server_mut(&mut self) -> &mut Server {
        &mut self.server
    }

    /// Runs `spec` until a session completes it (`None`: `shutdown` was set before an
    /// attempt).
    pub fn run_episode(
        &mut self,
        spec: &EpisodeSpec,
        policy: &mut dyn BasePolicy,
        actor: &mut dyn Actor,
        operator: &mut dyn Operator,
        shutdown: &AtomicBool,
    ) -> Result<Option<EpisodeSummary>, HostError> {
        loop {
            if shutdown.load(Ordering::Relaxed) {
                return Ok(None);
            }
            let current = match self.session.as_mut() {
                Some(s) => s,
                None => self
                    .session
                    .insert(self.server.next_session(self.accept_timeout)?),
            };
            match current.run_episode(spec, policy, actor, operator) {
                Ok(summary) => return Ok(Some(summary)),
                Err(e) if e.is_peer_fault() => {
                    let link = current.link_counters();
                    eprintln!(
                        "host: the lost session's link: {} messages in ({} bytes), {} out, \
                         {} bad frames, {} refused by authentication",
                        link.messages_in,
                        link.bytes_in,
                        link.messages_out,
                        link.bad_frames,
                        link.auth_rejected
                    );
                    self.link.add(link);
                    self.session = None;
                    self.server.session_lost(&e);
                }
                Err(e) => return Err(e),
            }
        }
    }

    /// What the run did: `episodes`, the links' and the peers' counters.
    pub fn report(mut self, episodes: Vec<EpisodeSummary>) -> HostReport {
        if let Some(s) = self.session.take() {
            self.link.add(s.link_counters());
        }
        HostReport {
            episodes,
            link: self.link,
            peers: self.server.peers(),
        }
    }
}

/// Listens on `config.listen` (printing [`LISTENING_LINE`] and the address) and runs
/// `config.episodes` through the pipeline with the same actor, on one controller session
/// at a time ([`SessionRunner`]). `shutdown` stops it between episodes.
pub fn serve(
    config: &ServeConfig,
    policy: &mut dyn BasePolicy,
    actor: &mut dyn Actor,
    operator: &mut dyn Operator,
    shutdown: &AtomicBool,
) -> Result<HostReport, HostError> {
    let mut runner = SessionRunner::bind(
        &config.listen,
        config.loop_config,
        config.key.clone(),
        config.accept_timeout,
    )?;
    runner.server_mut().handshake_timeout = config.handshake_timeout;
    let mut episodes = Vec::new();
    for spec in &config.episodes {
        match runner.run_episode(spec, policy, actor, operator, shutdown)? {
            Some(summary) => episodes.push(summary),
            None => break,
        }
    }
    Ok(runner.report(episodes))
}
