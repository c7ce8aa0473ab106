//! The host's side of the handshake (`protocol/WIRE.md` §3) as a state machine that never
//! blocks, and a bounded set of them in flight at once.
//!
//! Each connection has [`HANDSHAKE_TIMEOUT`] (or the server's setting) for the whole
//! handshake, `Hello` then `Auth`. Handshakes run side by side ([`Handshakes`]), so a
//! connection that sends nothing, or drips its `Hello`, costs the others nothing: the
//! real controller is answered as soon as its own frames arrive. At most
//! [`MAX_HANDSHAKES`] are in flight; a connection beyond that pushes out the oldest one
//! that has not even sent its `Hello` (or, failing that, the oldest), so a flood of idle
//! sockets cannot keep a new controller out either.

use super::host::{ControllerLink, HostError};
use super::key::random_nonce;
use protocol::auth::{hello_tag, verify_hello_tag};
use protocol::s1::ACTION_DIMS;
use protocol::{
    ControllerMessage, HandshakeError, Hello, HelloReply, HostMessage, Key, LoopConfig, Nonce,
    Role, S1HostMessage, SessionKeys, answer_hello,
};
use std::net::{SocketAddr, TcpStream};
use std::time::{Duration, Instant};

/// How long a connected peer has for the whole handshake (`Hello`, then `Auth`) by
/// default. Generous: an honest controller on a loaded machine (an emulated one, say) can
/// take seconds between its frames, and since handshakes run side by side a long deadline
/// costs other peers nothing.
pub const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);

/// Handshakes in flight at once by default.
pub const MAX_HANDSHAKES: usize = 16;

/// Where one handshake stands.
#[derive(Debug, Clone, Copy)]
enum Stage {
    /// Connected; no `Hello` yet.
    AwaitHello,
    /// `Hello` answered with `Accepted` and the host's nonce; the controller's `Auth` is
    /// due.
    AwaitAuth {
        hello: Hello<ACTION_DIMS>,
        nonce: Nonce,
    },
    /// Both proofs exchanged.
    Done {
        hello: Hello<ACTION_DIMS>,
        nonce: Nonce,
    },
}

/// One connection's handshake in progress.
pub struct Handshake {
    link: ControllerLink,
    peer: SocketAddr,
    started: Instant,
    deadline: Instant,
    stage: Stage,
}

/// A handshake that completed: the link, sealed from now on, and the controller's `Hello`.
pub struct Handshaken {
    /// The link, authenticated.
    pub link: ControllerLink,
    /// The controller's `Hello`.
    pub hello: Hello<ACTION_DIMS>,
    /// Its address.
    pub peer: SocketAddr,
}

impl Handshake {
    /// Starts the handshake of a fresh connection, due by `now + timeout`.
    pub fn start(
        stream: TcpStream,
        peer: SocketAddr,
        now: Instant,
        timeout: Duration,
    ) -> Result<Self, HostError> {
        Ok(Self {
            link: ControllerLink::new(stream).map_err(HostError::Io)?,
            peer,
            started: now,
            deadline: now + timeout,
            stage: Stage::AwaitHello,
        })
    }

    /// The peer's address.
    pub fn peer(&self) -> SocketAddr {
        self.peer
    }

    /// Whether the peer has not yet sent its `Hello`.
    fn awaiting_hello(&self) -> bool {
        matches!(self.stage, Stage::AwaitHello)
    }

    /// Reads what the peer has sent and answers it, without blocking: `Ok(false)` while
    /// the handshake goes on, `Ok(true)` once it completed ([`Self::finish`] then), an
    /// error once it failed (a refusal is sent to the peer first) or `now` is past its
    /// deadline.
    pub fn step(
        &mut self,
        config: &LoopConfig,
        key: &Key,
        now: Instant,
    ) -> Result<bool, HostError> {
        loop {
            if let Stage::Done { .. } = self.stage {
                return Ok(true);
            }
            let Some(msg) = self.link.try_recv()? else {
                if now > self.deadline {
                    return Err(HostError::NoHello(match self.stage {
                        Stage::AwaitHello => "no Hello in time",
                        Stage::AwaitAuth { .. } | Stage::Done { .. } => "no Auth in time",
                    }));
                }
                return Ok(false);
            };
            match (self.stage, msg) {
                (Stage::AwaitHello, ControllerMessage::Hello(hello)) => {
                    let nonce = random_nonce()?;
                    let reply = answer_hello(&hello, config, nonce);
                    let msg: S1HostMessage = HostMessage::HelloReply(reply);
                    self.link.send(&msg)?;
                    if let HelloReply::Rejected(e) = reply {
                        return Err(HostError::Handshake(e));
                    }
                    self.stage = Stage::AwaitAuth { hello, nonce };
                }
                (Stage::AwaitHello, _) => {
                    return Err(HostError::NoHello(
                        "the controller's first message is not Hello",
                    ));
                }
                (Stage::AwaitAuth { hello, nonce }, ControllerMessage::Auth(tag)) => {
                    if !verify_hello_tag(key, Role::Controller, &hello, &nonce, &tag) {
                        let refusal: S1HostMessage = HostMessage::HelloReply(HelloReply::Rejected(
                            HandshakeError::Unauthenticated,
                        ));
                        // The peer may be gone already; the refusal is a courtesy.
                        let _ = self.link.send(&refusal);
                        return Err(HostError::Handshake(HandshakeError::Unauthenticated));
                    }
                    let proof: S1HostMessage =
                        HostMessage::Auth(hello_tag(key, Role::Host, &hello, &nonce));
                    self.link.send(&proof)?;
                    self.stage = Stage::Done { hello, nonce };
                }
                (Stage::AwaitAuth { .. } | Stage::Done { .. }, _) => {
                    return Err(HostError::NoHello(
                        "the controller's second message is not Auth",
                    ));
                }
            }
        }
    }

    /// The completed handshake's link, sealed from now on with the session's keys
    /// (`None` if [`Self::step`] has not said it completed).
    pub fn finish(self, key: &Key) -> Option<Handshaken> {
        let Stage::Done { hello, nonce } = self.stage else {
            return None;
        };
        let mut link = self.link;
        link.authenticate(SessionKeys::new(key, Role::Host, &hello.nonce, &nonce));
        Some(Handshaken {
            link,
            hello,
            peer: self.peer,
        })
    }

    /// Turns the peer away with `Rejected(Busy)` if it has not had its `HelloReply` yet
    /// (best effort), and closes the connection.
    fn turn_away(mut self) {
        if self.awaiting_hello() {
            let busy: S1HostMessage =
                HostMessage::HelloReply(HelloReply::Rejected(HandshakeError::Busy));
            let _ = self.link.send(&busy);
        }
    }
}

/// The host's handshake on a fresh connection, all of it within `timeout`: reads `Hello`,
/// answers it for `config` with a fresh nonce, checks the controller's `Auth` tag for
/// `key` and sends its own. A refused handshake (`Unauthenticated` included) is sent to
/// the controller and returned as [`HostError::Handshake`]; nothing the peer sent goes
/// anywhere else. From then on every frame of the link is sealed.
pub fn run(
    stream: TcpStream,
    peer: SocketAddr,
    config: &LoopConfig,
    key: &Key,
    timeout: Duration,
) -> Result<Handshaken, HostError> {
    let mut handshake = Handshake::start(stream, peer, Instant::now(), timeout)?;
    while !handshake.step(config, key, Instant::now())? {
        // As the link's own waits: far below a frame.
        std::thread::sleep(Duration::from_micros(200));
    }
    handshake
        .finish(key)
        .ok_or(HostError::NoHello("the handshake did not complete"))
}

/// What [`Handshakes::step`] found.
#[allow(clippy::large_enum_variant, reason = "one per handshake, moved once")]
pub enum Progress {
    /// A handshake completed.
    Done(Handshaken),
    /// A handshake failed (the peer and why); it is gone from the set.
    Failed(SocketAddr, HostError),
}

/// Handshakes in flight side by side, at most `max` of them.
pub struct Handshakes {
    pending: Vec<Handshake>,
    max: usize,
    /// Handshakes pushed out to make room for a newer connection.
    pub evicted: u64,
}

impl Handshakes {
    /// An empty set of at most `max` (at least 1) handshakes.
    pub fn new(max: usize) -> Self {
        Self {
            pending: Vec::new(),
            max: max.max(1),
            evicted: 0,
        }
    }

    /// Handshakes in flight.
    pub fn len(&self) -> usize {
        self.pending.len()
    }

    /// Whether none is in flight.
    pub fn is_empty(&self) -> bool {
        self.pending.is_empty()
    }

    /// Adds a fresh connection's handshake; at the bound, the oldest one still waiting for
    /// its `Hello` (else the oldest) is closed to make room.
    pub fn push(&mut self, handshake: Handshake) {
        if self.pending.len() >= self.max {
            let oldest = |h: &&Handshake| h.started;
            let victim = self
                .pending
                .iter()
                .filter(|h| h.awaiting_hello())
                .min_by_key(oldest)
                .or_else(|| self.pending.iter().min_by_key(oldest))
                .map(|h| h.started);
            if let Some(at) = victim
                && let Some(i) = self.pending.iter().position(|h| h.started == at)
            {
                self.pending.swap_remove(i);
                self.evicted = self.evicted.saturating_add(1);
            }
        }
        self.pending.push(handshake);
    }

    /// Steps every handshake once; returns the first that completed or failed, if any
    /// (call again for more).
    pub fn step(&mut self, config: &LoopConfig, key: &Key, now: Instant) -> Option<Progress> {
        for i in 0..self.pending.len() {
            let stepped = self.pending.get_mut(i)?.step(config, key, now);
            if let Ok(false) = stepped {
                continue;
            }
            let handshake = self.pending.swap_remove(i);
            let peer = handshake.peer;
            return Some(match stepped {
                Ok(_) => match handshake.finish(key) {
                    Some(done) => Progress::Done(done),
                    None => Progress::Failed(peer, HostError::NoHello("incomplete")),
                },
                Err(e) => Progress::Failed(peer, e),
            });
        }
        None
    }

    /// Turns every handshake in flight away as busy (a session has started); returns how
    /// many.
    pub fn turn_away_all(&mut self) -> u64 {
        let n = self.pending.len() as u64;
        for h in self.pending.drain(..) {
            h.turn_away();
        }
        n
    }
}
