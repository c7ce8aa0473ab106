//! The host's side of a real-time episode: accept a controller, check its handshake, run
//! episodes through the decision pipeline.
//!
//! Per episode ([`HostSession::run_episode`]):
//!
//! 1. **Reset** (optional): a short episode of its own (number [`RESET_EPISODE_BASE`] `+ e`)
//!    whose chunks are a minimum-jerk move from the measured pose to the episode's start
//!    pose, ended by the host once the reported issued pose is there.
//! 2. `EpisodeStart`; then each `ChunkRequest` goes through [`decide`] (base policy, actor,
//!    operator); the chunk is sent once the inference latency has passed in real time (the
//!    loop keeps reading meanwhile), or never, if the base policy gave none.
//! 3. The operator watches every issued frame as it is confirmed (the first request's
//!    committed hold window, then each `ExecReport`); when it labels the outcome, or the
//!    episode's frame limit is reached, the host sends `EpisodeEnd`. A safe stop ends the
//!    episode from the controller's side (`Fault{TailExhausted}`, `EpisodeEnd{Aborted}`).
//!
//! What the host saw becomes an [`EpisodeSummary`], and its [`EpisodeSummary::log`] is the
//! learner's [`EpisodeLog`].

use super::handshake::{
    self, HANDSHAKE_TIMEOUT, Handshake, Handshaken, Handshakes, MAX_HANDSHAKES, Progress,
};
use super::key::{KeyError, check_unauthenticated};
use super::link::{Link, LinkCounters, LinkError};
use super::{RESET_EPISODE_BASE, min_jerk};
use crate::Action;
use crate::actor::Actor;
use crate::decision::decide_with;
use crate::episode_log::{DecisionEntry, EpisodeInfo, EpisodeLog};
use crate::operator::Operator;
use crate::policy::{BasePolicy, Inference, PolicyError, Submitted};
use core::fmt;
use protocol::framing::S1_CONTROLLER_FRAME_MAX;
use protocol::s1::{ACTION_DIMS, HORIZON, REGION_FRAMES};
use protocol::{
    Chunk, ControllerMessage, EpisodeEnd, EpisodeStart, Fault, FaultKind, HandshakeError, Hello,
    HelloReply, HostMessage, Intervention, Key, Lateness, Limits, LoopConfig, Outcome, S1Chunk,
    S1ChunkRequest, S1ControllerMessage, S1ExecReport, S1HostMessage, Telemetry,
};
use std::collections::VecDeque;
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// The line [`listen`] prints on stdout once it listens (followed by the address).
pub const LISTENING_LINE: &str = "hil-host: listening on";

/// Frames of the reset move (one second at 30 Hz).
pub const RESET_FRAMES: u32 = 30;

/// The controller's messages, as the host receives them.
pub type ControllerLink = Link<S1ControllerMessage, S1_CONTROLLER_FRAME_MAX>;

/// Why the host stopped with an error.
#[derive(Debug)]
pub enum HostError {
    /// Binding or accepting failed.
    Io(std::io::Error),
    /// No controller connected in time.
    AcceptTimeout,
    /// The controller's `Hello` was refused (the refusal was sent to it).
    Handshake(HandshakeError),
    /// The controller sent something other than `Hello` first, or nothing in time.
    NoHello(&'static str),
    /// The link failed.
    Link(LinkError),
    /// The controller went quiet for longer than the silence timeout.
    Silent(Duration),
    /// The key, or the loopback rule of a link without one.
    Key(KeyError),
}

impl HostError {
    /// Whether this error is the peer's doing (a failed handshake, a lost or silent link):
    /// a server drops that connection and listens on.
    pub fn is_peer_fault(&self) -> bool {
        matches!(
            self,
            Self::Handshake(_) | Self::NoHello(_) | Self::Link(_) | Self::Silent(_)
        )
    }
}

impl From<KeyError> for HostError {
    fn from(e: KeyError) -> Self {
        Self::Key(e)
    }
}

impl fmt::Display for HostError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Io(e) => write!(f, "host socket: {e}"),
            Self::AcceptTimeout => f.write_str("no controller connected in time"),
            Self::Handshake(e) => write!(f, "refused the controller's handshake: {e:?}"),
            Self::NoHello(what) => write!(f, "handshake: {what}"),
            Self::Link(e) => write!(f, "{e}"),
            Self::Silent(d) => write!(f, "the controller sent nothing for {d:?}"),
            Self::Key(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for HostError {}

impl From<LinkError> for HostError {
    fn from(e: LinkError) -> Self {
        Self::Link(e)
    }
}

/// One episode to run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeSpec {
    /// Which episode (its number must lie below [`RESET_EPISODE_BASE`]).
    pub info: EpisodeInfo,
    /// End the episode after this many frames at most.
    pub max_frames: u32,
    /// Move the robot to this pose first (`None`: start where it is).
    pub start_pose: Option<Action>,
}

/// What one episode did, as the host saw it.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeSummary {
    /// Episode number.
    pub episode: u32,
    /// How it ended.
    pub outcome: Outcome,
    /// Plant frames stepped (issued frames confirmed).
    pub frames: u32,
    /// Every request, in order, as the controller sent it.
    pub requests: Vec<S1ChunkRequest>,
    /// Every decision the pipeline made, in order.
    pub decisions: Vec<DecisionEntry>,
    /// Every report, in order.
    pub reports: Vec<S1ExecReport>,
    /// Chunks sent: decision and the delay it was sent after.
    pub sent: Vec<(u32, Duration)>,
    /// Chunks the source never answered.
    pub withheld: u32,
    /// Faults the controller reported.
    pub faults: Vec<Fault>,
    /// The controller's own `EpisodeEnd` (safe stop), if it sent one.
    pub controller_end: Option<EpisodeEnd>,
    /// The last telemetry received.
    pub telemetry: Option<Telemetry>,
    /// The controller loop's tick lateness, the last summary received (sent when the
    /// episode stops: counted since the controller started).
    pub lateness: Option<Lateness>,
    /// Reports flagged late / fallback / rejected.
    pub late: u32,
    /// Reports issued from the previous chunk's tail.
    pub fallback: u32,
    /// Reports whose chunk was rejected.
    pub rejected: u32,
    /// Requests whose committed region differs from the previous report's issued window
    /// (they must agree: both are what the executor issues over that window).
    pub committed_mismatches: u32,
    /// Windows missing between two reports.
    pub report_gaps: u32,
    /// Requests refused at the boundary ([`PeerValueError`]): never passed to the pipeline
    /// or logged.
    pub rejected_requests: u32,
    /// Reports refused at the boundary: never watched or logged.
    pub rejected_reports: u32,
    /// The last refusal of a request or report.
    pub last_rejection: Option<PeerValueError>,
    /// Frames of the reset move before the episode (0: none).
    pub reset_frames: u32,
    /// Wall time of the episode (reset not included).
    pub wall: Duration,
}

impl EpisodeSummary {
    /// The learner's log of the episode `info` (its decisions, the controller's reports);
    /// a decision is late if its window was reported late or as a fallback.
    pub fn log(&self, info: EpisodeInfo) -> EpisodeLog {
        let mut decisions = self.decisions.clone();
        for d in &mut decisions {
            d.late = self
                .reports
                .iter()
                .any(|r| r.seq == d.request.seq && (r.flags.late || r.flags.fallback));
        }
        EpisodeLog {
            info,
            outcome: self.outcome,
            decisions,
            reports: self.reports.clone(),
            end_frame: self.frames,
            smoothness: None,
        }
    }

    /// Whether the controller safe-stopped.
    pub fn safe_stopped(&self) -> bool {
        self.faults
            .iter()
            .any(|f| f.kind == FaultKind::TailExhausted)
    }
}

/// A connected, handshaken controller.
pub struct HostSession {
    link: ControllerLink,
    hello: Hello<ACTION_DIMS>,
    peer: Option<SocketAddr>,
    /// How long the controller may stay silent during an episode.
    pub silence_timeout: Duration,
}

/// Waits up to `timeout` for a controller on `listener` and runs the handshake with it
/// ([`handshake()`], within [`HANDSHAKE_TIMEOUT`]). One connection only: a server that must
/// outlive idle or hostile peers is a [`Server`].
pub fn accept(
    listener: &TcpListener,
    config: &LoopConfig,
    key: &Key,
    timeout: Duration,
) -> Result<HostSession, HostError> {
    let (stream, peer) = accept_stream(listener, Instant::now() + timeout)?;
    handshake(stream, peer, config, key, HANDSHAKE_TIMEOUT)
}

fn accept_stream(
    listener: &TcpListener,
    deadline: Instant,
) -> Result<(TcpStream, SocketAddr), HostError> {
    listener.set_nonblocking(true).map_err(HostError::Io)?;
    loop {
        match listener.accept() {
            Ok(s) => return Ok(s),
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                if Instant::now() > deadline {
                    return Err(HostError::AcceptTimeout);
                }
                std::thread::sleep(Duration::from_millis(5));
            }
            Err(e) => return Err(HostError::Io(e)),
        }
    }
}

/// The host's handshake on a fresh connection, all of it within `timeout`: reads `Hello`,
/// answers it for `config` with a fresh nonce, checks the controller's `Auth` tag for
/// `key` and sends its own. A refused handshake (`Unauthenticated` included) is sent to
/// the controller and returned as [`HostError::Handshake`]; nothing the peer sent goes
/// anywhere else. From then on every frame of the link is sealed.
pub fn handshake(
    stream: TcpStream,
    peer: SocketAddr,
    config: &LoopConfig,
    key: &Key,
    timeout: Duration,
) -> Result<HostSession, HostError> {
    handshake::run(stream, peer, config, key, timeout).map(HostSession::from)
}

impl From<Handshaken> for HostSession {
    fn from(done: Handshaken) -> Self {
        Self {
            link: done.link,
            hello: done.hello,
            peer: Some(done.peer),
            silence_timeout: Duration::from_secs(5),
        }
    }
}

/// What a [`Server`] did with the peers that connected.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct PeerCounters {
    /// Sessions that completed the handshake.
    pub sessions: u64,
    /// Connections whose handshake failed (version, configuration, no `Hello` or `Auth`
    /// in time, a broken link).
    pub refused: u64,
    /// Connections refused because their `Auth` tag did not verify (no key, wrong key).
    pub unauthenticated: u64,
    /// Connections answered `Rejected(Busy)` while a session ran.
    pub busy: u64,
    /// Sessions that ended with a lost or silent link.
    pub lost: u64,
    /// Sessions dropped because the peer kept sending frames that failed authentication
    /// ([`super::link::MAX_AUTH_FAILURES`]; counted in `lost` too).
    pub forged: u64,
    /// Handshakes closed to make room for a newer connection, with
    /// [`Server::max_handshakes`] in flight ([`super::handshake::Handshakes`]).
    pub evicted: u64,
}

/// Answers every connection with `Rejected(Busy)` and closes it, while a session runs.
struct BusyRefuser {
    stop: Arc<AtomicBool>,
    thread: JoinHandle<()>,
}

/// At most this many busy refusals per second; connections beyond wait in the backlog
/// or are dropped by the kernel.
const BUSY_REFUSALS_PER_S: u32 = 50;

impl BusyRefuser {
    fn start(listener: &TcpListener, count: Arc<AtomicU64>) -> std::io::Result<Self> {
        let listener = listener.try_clone()?;
        listener.set_nonblocking(true)?;
        let stop = Arc::new(AtomicBool::new(false));
        let flag = Arc::clone(&stop);
        let mut frame =
            vec![0u8; protocol::framing::max_frame_len(protocol::framing::HELLO_REPLY_MAX + 1)];
        let busy: S1HostMessage =
            HostMessage::HelloReply(HelloReply::Rejected(HandshakeError::Busy));
        let len = protocol::encode(&busy, &mut frame).unwrap_or(0);
        frame.truncate(len);
        let thread = std::thread::spawn(move || {
            let pause = Duration::from_secs(1) / BUSY_REFUSALS_PER_S;
            while !flag.load(Ordering::Relaxed) {
                match listener.accept() {
                    Ok((stream, _)) => {
                        refuse(stream, &frame);
                        count.fetch_add(1, Ordering::Relaxed);
                        std::thread::sleep(pause);
                    }
                    Err(_) => std::thread::sleep(Duration::from_millis(5)),
                }
            }
        });
        Ok(Self { stop, thread })
    }

    fn stop(self) {
        self.stop.store(true, Ordering::Relaxed);
        let _ = self.thread.join();
    }
}

/// Sends the refusal (without waiting on a peer that does not read) and closes.
fn refuse(stream: TcpStream, frame: &[u8]) {
    use std::io::Write;
    let mut stream = stream;
    let _ = stream.set_nonblocking(false);
    let _ = stream.set_write_timeout(Some(Duration::from_millis(100)));
    let _ = stream.write_all(frame);
    let _ = stream.flush();
    let _ = stream.shutdown(std::net::Shutdown::Write);
    // Lets the reply leave before the socket closes (a close with unread input would
    // reset the connection); bounded.
    let _ = stream.set_read_timeout(Some(Duration::from_millis(50)));
    let mut sink = [0u8; 512];
    let _ = std::io::Read::read(&mut stream, &mut sink);
}

/// A host that outlives bad peers: it listens on, one controller session at a time.
/// Waiting for a controller, it runs the handshakes of every connection side by side (up
/// to [`Self::max_handshakes`], each within [`Self::handshake_timeout`]), so idle or slow
/// sockets cannot delay a real controller; the first to complete gets the session, and
/// the others still in flight are answered `Rejected(Busy)`. A connection whose handshake
/// fails (wrong or no key included) is counted and dropped; while a session runs, further
/// connections get `Rejected(Busy)`; a session whose link is lost or silent ends and the
/// next controller is awaited.
pub struct Server {
    listener: TcpListener,
    loop_config: LoopConfig,
    key: Key,
    /// Deadline of each connection's whole handshake ([`HANDSHAKE_TIMEOUT`] by default).
    pub handshake_timeout: Duration,
    /// Handshakes in flight at once ([`MAX_HANDSHAKES`] by default).
    pub max_handshakes: usize,
    /// Silence timeout of each session ([`HostSession::silence_timeout`]).
    pub silence_timeout: Duration,
    peers: PeerCounters,
    busy: Arc<AtomicU64>,
    refuser: Option<BusyRefuser>,
}

impl Server {
    /// Listens on `addr` ([`listen`]) for controllers of `loop_config` holding `key`.
    /// With [`Key::PUBLIC`] (no key file) only a loopback address is allowed, and the
    /// server says on stderr that the link is unauthenticated.
    pub fn bind(addr: &str, loop_config: LoopConfig, key: Key) -> Result<Self, HostError> {
        let listener = listen_with(addr, Some(&key))?;
        Ok(Self {
            listener,
            loop_config,
            key,
            handshake_timeout: HANDSHAKE_TIMEOUT,
            max_handshakes: MAX_HANDSHAKES,
            silence_timeout: Duration::from_secs(5),
            peers: PeerCounters::default(),
            busy: Arc::new(AtomicU64::new(0)),
            refuser: None,
        })
    }

    /// The bound address.
    pub fn local_addr(&self) -> Result<SocketAddr, HostError> {
        self.listener.local_addr().map_err(HostError::Io)
    }

    /// The next controller that completes the handshake within `timeout` (failed
    /// handshakes are counted and the wait goes on). Ends the busy refusals of the
    /// previous session, and starts those of the new one.
    pub fn next_session(&mut self, timeout: Duration) -> Result<HostSession, HostError> {
        self.stop_refusing();
        let deadline = Instant::now() + timeout;
        self.listener.set_nonblocking(true).map_err(HostError::Io)?;
        let mut handshakes = Handshakes::new(self.max_handshakes);
        let result = loop {
            // The connections waiting, up to a set's worth per round, so that a flood of
            // them cannot keep the handshakes from stepping. An accept that fails (out of
            // file descriptors under a flood, a connection reset before it was taken) is
            // tried again next round; the accept timeout bounds the wait.
            for _ in 0..self.max_handshakes.max(1) {
                let Ok((stream, peer)) = self.listener.accept() else {
                    break;
                };
                match Handshake::start(stream, peer, Instant::now(), self.handshake_timeout) {
                    Ok(h) => handshakes.push(h),
                    Err(e) => eprintln!("host: refused {peer}: {e}"),
                }
            }
            let now = Instant::now();
            match handshakes.step(&self.loop_config, &self.key, now) {
                Some(Progress::Done(done)) => break Ok(HostSession::from(done)),
                Some(Progress::Failed(peer, e)) => match e {
                    HostError::Handshake(HandshakeError::Unauthenticated) => {
                        self.peers.unauthenticated += 1;
                        eprintln!("host: refused {peer}: it does not hold the link key");
                    }
                    e if e.is_peer_fault() => {
                        self.peers.refused += 1;
                        eprintln!("host: refused {peer}: {e}");
                    }
                    e => break Err(e),
                },
                None if now > deadline => break Err(HostError::AcceptTimeout),
                // Far below a frame while peers are in flight; idle, a relaxed poll.
                None if handshakes.is_empty() => std::thread::sleep(Duration::from_millis(2)),
                None => std::thread::sleep(Duration::from_micros(200)),
            }
        };
        self.peers.evicted += handshakes.evicted;
        // The others in flight would be refused as busy a moment later; they are now.
        self.busy
            .fetch_add(handshakes.turn_away_all(), Ordering::Relaxed);
        let mut session = result?;
        session.silence_timeout = self.silence_timeout;
        self.peers.sessions += 1;
        self.refuser = Some(
            BusyRefuser::start(&self.listener, Arc::clone(&self.busy)).map_err(HostError::Io)?,
        );
        Ok(session)
    }

    /// The current session ended with a lost or silent link: counts it and stops the busy
    /// refusals, so the next controller can connect.
    pub fn session_lost(&mut self, error: &HostError) {
        self.peers.lost += 1;
        if matches!(error, HostError::Link(LinkError::Forged { .. })) {
            self.peers.forged += 1;
        }
        eprintln!("host: session lost: {error}; listening on");
        self.stop_refusing();
    }

    /// What happened to the peers so far.
    pub fn peers(&self) -> PeerCounters {
        PeerCounters {
            busy: self.busy.load(Ordering::Relaxed),
            ..self.peers.clone()
        }
    }

    fn stop_refusing(&mut self) {
        if let Some(r) = self.refuser.take() {
            r.stop();
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        self.stop_refusing();
    }
}

/// What drives one episode's chunks and decides its end.
trait Driver {
    /// Takes `request` (received at `at`) to answer; its answer comes from [`Self::poll`].
    fn ask(&mut self, request: &S1ChunkRequest, at: Instant);
    /// The next answer that is ready, if any.
    fn poll(&mut self) -> Option<Answer>;
    /// Whether a request is still being answered (the loop then looks for its answer
    /// often).
    fn busy(&self) -> bool;
    /// The episode is decided: requests still out are given up.
    fn abandon(&mut self);
    /// The decisions made so far (empty for a reset move).
    fn take_decisions(&mut self) -> Vec<DecisionEntry>;
    /// Issued frames `[first, first + frames.len())`, confirmed; `Some` ends the episode.
    fn on_frames(&mut self, first: u32, frames: &[Action]) -> Option<Outcome>;
    /// Called once per report (the reset checks where the robot got to).
    fn frames_stepped(&self) -> u32;
}

/// A driver's answer to one request.
#[allow(
    clippy::large_enum_variant,
    reason = "one per request, moved once into the send queue"
)]
enum Answer {
    /// Send `chunk` at `at` (its request's arrival plus the inference latency, `delay`).
    Chunk {
        chunk: S1Chunk,
        at: Instant,
        delay: Duration,
    },
    /// No chunk for that request (the controller goes on with what it has).
    Withheld,
}

/// How often the loop looks for the answer of a request that is out.
const POLL_WHILE_OUT: Duration = Duration::from_millis(1);

/// A task episode: every request through the decision pipeline, the operator watching.
/// The base policy's inference is submitted and polled, so the link is served while a
/// request is out; requests that come meanwhile wait their turn.
struct TaskDriver<'a> {
    policy: &'a mut dyn BasePolicy,
    actor: &'a mut dyn Actor,
    operator: &'a mut dyn Operator,
    decisions: Vec<DecisionEntry>,
    limit: u32,
    stepped: u32,
    /// Requests not answered yet, oldest first, with their arrival; the first one is
    /// with the policy while `out`.
    waiting: VecDeque<(S1ChunkRequest, Instant)>,
    out: bool,
    ready: VecDeque<Answer>,
}

impl<'a> TaskDriver<'a> {
    fn new(
        policy: &'a mut dyn BasePolicy,
        actor: &'a mut dyn Actor,
        operator: &'a mut dyn Operator,
        limit: u32,
    ) -> Self {
        Self {
            policy,
            actor,
            operator,
            decisions: Vec::new(),
            limit,
            stepped: 0,
            waiting: VecDeque::new(),
            out: false,
            ready: VecDeque::new(),
        }
    }

    /// Collects the answer of the request that is out, and submits the next one.
    fn progress(&mut self) {
        loop {
            if self.out {
                let Some(result) = self.policy.poll() else {
                    return;
                };
                self.out = false;
                if let Some((request, at)) = self.waiting.pop_front() {
                    self.finish(result, &request, at);
                }
            }
            let Some(&(request, at)) = self.waiting.front() else {
                return;
            };
            match self.policy.submit(&request) {
                Submitted::Done(result) => {
                    self.waiting.pop_front();
                    self.finish(result, &request, at);
                }
                Submitted::Pending => self.out = true,
            }
        }
    }

    /// The rest of the pipeline (actor, operator) on the policy's answer.
    fn finish(
        &mut self,
        inference: Result<Inference, PolicyError>,
        request: &S1ChunkRequest,
        at: Instant,
    ) {
        match decide_with(inference, self.actor, self.operator, request) {
            Ok(decided) => {
                let entry = decided.entry;
                // The latency counts from the request: a policy server's client has
                // already spent it when it answers.
                self.ready.push_back(Answer::Chunk {
                    chunk: entry.chunk,
                    at: at + entry.latency,
                    delay: entry.latency,
                });
                self.decisions.push(entry);
            }
            Err(_) => self.ready.push_back(Answer::Withheld),
        }
    }
}

impl Driver for TaskDriver<'_> {
    fn ask(&mut self, request: &S1ChunkRequest, at: Instant) {
        self.waiting.push_back((*request, at));
        self.progress();
    }

    fn poll(&mut self) -> Option<Answer> {
        self.progress();
        self.ready.pop_front()
    }

    fn busy(&self) -> bool {
        self.out || !self.waiting.is_empty()
    }

    fn abandon(&mut self) {
        if self.out {
            self.policy.abandon();
            self.out = false;
        }
        self.waiting.clear();
    }

    fn take_decisions(&mut self) -> Vec<DecisionEntry> {
        std::mem::take(&mut self.decisions)
    }

    fn on_frames(&mut self, first: u32, frames: &[Action]) -> Option<Outcome> {
        // Frame by frame, so the episode ends on the frame that decides it.
        for (i, frame) in frames.iter().enumerate() {
            self.stepped += 1;
            let at = first.saturating_add(i as u32);
            if let Some(verdict) = self.operator.watch(at, core::slice::from_ref(frame)) {
                return Some(verdict);
            }
            // The frame limit ends an undecided episode as a failure.
            if self.stepped >= self.limit {
                return Some(Outcome::Failure);
            }
        }
        None
    }

    fn frames_stepped(&self) -> u32 {
        self.stepped
    }
}

struct ResetDriver {
    episode: u32,
    target: Action,
    start: Option<Action>,
    stepped: u32,
    ready: Option<Answer>,
}

impl ResetDriver {
    fn plan(&self, frame: u32) -> Action {
        let start = self.start.unwrap_or(self.target);
        let s = min_jerk(f64::from(frame) / f64::from(RESET_FRAMES));
        let mut a = Action::ZERO;
        for ((x, &p), &q) in a.0.iter_mut().zip(&start.0).zip(&self.target.0) {
            *x = (f64::from(p) + (f64::from(q) - f64::from(p)) * s) as f32;
        }
        a
    }
}

impl Driver for ResetDriver {
    fn take_decisions(&mut self) -> Vec<DecisionEntry> {
        Vec::new()
    }

    fn ask(&mut self, request: &S1ChunkRequest, at: Instant) {
        if self.start.is_none() {
            self.start = Some(request.committed[0]);
        }
        let mut frames = [Action::ZERO; HORIZON];
        for (i, f) in frames.iter_mut().enumerate() {
            *f = match request.committed.get(i) {
                Some(c) => *c,
                None => self.plan(request.frame.saturating_add(i as u32)),
            };
        }
        let chunk = Chunk {
            episode: self.episode,
            seq: request.seq,
            first_frame: request.frame,
            frames,
            intervention: Intervention::None,
        };
        // Answered at once: the move is planned, not inferred.
        self.ready = Some(Answer::Chunk {
            chunk,
            at,
            delay: Duration::ZERO,
        });
    }

    fn poll(&mut self) -> Option<Answer> {
        self.ready.take()
    }

    fn busy(&self) -> bool {
        false
    }

    fn abandon(&mut self) {}

    fn on_frames(&mut self, _first: u32, frames: &[Action]) -> Option<Outcome> {
        self.stepped += frames.len() as u32;
        let last = frames.last()?;
        let there = last
            .0
            .iter()
            .zip(&self.target.0)
            .all(|(a, b)| (a - b).abs() <= 1e-4);
        if (there && self.stepped >= RESET_FRAMES) || self.stepped >= 4 * RESET_FRAMES {
            Some(if there {
                Outcome::Success
            } else {
                Outcome::Failure
            })
        } else {
            None
        }
    }

    fn frames_stepped(&self) -> u32 {
        self.stepped
    }
}

impl HostSession {
    /// The controller's `Hello`.
    pub fn hello(&self) -> &Hello<ACTION_DIMS> {
        &self.hello
    }

    /// The controller's address.
    pub fn peer(&self) -> Option<SocketAddr> {
        self.peer
    }

    /// The link (its counters; raw bytes in tests).
    pub fn link(&mut self) -> &mut ControllerLink {
        &mut self.link
    }

    /// The link's counters.
    pub fn link_counters(&self) -> &LinkCounters {
        self.link.counters()
    }

    /// Runs one episode of `spec`: chunks from `policy` corrected by `actor`, `operator`
    /// watching.
    pub fn run_episode(
        &mut self,
        spec: &EpisodeSpec,
        policy: &mut dyn BasePolicy,
        actor: &mut dyn Actor,
        operator: &mut dyn Operator,
    ) -> Result<EpisodeSummary, HostError> {
        let episode = spec.info.episode;
        let reset_frames = match spec.start_pose {
            Some(target) => {
                let mut reset = ResetDriver {
                    episode: RESET_EPISODE_BASE.wrapping_add(episode),
                    target,
                    start: None,
                    stepped: 0,
                    ready: None,
                };
                self.drive(reset.episode, &mut reset)?.frames
            }
            None => 0,
        };
        policy.begin(&spec.info);
        actor.begin(&spec.info);
        operator.begin(&spec.info);
        let mut driver = TaskDriver::new(policy, actor, operator, spec.max_frames);
        let mut summary = self.drive(episode, &mut driver)?;
        summary.reset_frames = reset_frames;
        Ok(summary)
    }

    fn drive(
        &mut self,
        episode: u32,
        driver: &mut dyn Driver,
    ) -> Result<EpisodeSummary, HostError> {
        let started = Instant::now();
        let start: S1HostMessage = HostMessage::EpisodeStart(EpisodeStart { episode });
        self.link.send(&start)?;
        let mut drive = EpisodeDrive::new(episode);
        drive.limits = Some(self.hello.limits);
        let mut last_heard = Instant::now();
        while drive.decided.is_none() {
            drive.collect(driver);
            let mut wait = drive.send_due(&mut self.link, Instant::now())?;
            if driver.busy() {
                // A request is out: its answer is looked for between short reads, and
                // the controller's messages (its faults, its safe stop) are read and
                // handled meanwhile.
                wait = wait.min(POLL_WHILE_OUT);
            }
            let Some(msg) = self.link.recv_timeout(wait)? else {
                if last_heard.elapsed() > self.silence_timeout {
                    return Err(HostError::Silent(last_heard.elapsed()));
                }
                continue;
            };
            last_heard = Instant::now();
            drive.on_message(msg, driver);
        }
        // Decided with a request out (a safe stop, a label): its answer is not waited for.
        driver.abandon();
        let mut s = drive.finish(driver);
        if s.controller_end.is_none() {
            let end: S1HostMessage = HostMessage::EpisodeEnd(EpisodeEnd {
                episode,
                frame: s.frames,
                outcome: s.outcome,
            });
            self.link.send(&end)?;
        }
        s.wall = started.elapsed();
        self.take_last_words(&mut s)?;
        Ok(s)
    }

    /// The controller sends telemetry when its episode stops; takes it (and any last
    /// fault or end) before the next episode starts.
    fn take_last_words(&mut self, s: &mut EpisodeSummary) -> Result<(), HostError> {
        let until = Instant::now() + Duration::from_millis(300);
        while let Some(left) = until.checked_duration_since(Instant::now()) {
            match self.link.recv_timeout(left)? {
                Some(ControllerMessage::Telemetry(t)) => {
                    s.telemetry = Some(t);
                    break;
                }
                Some(ControllerMessage::Lateness(l)) => s.lateness = Some(l),
                Some(ControllerMessage::Fault(f)) if f.episode == s.episode => s.faults.push(f),
                Some(ControllerMessage::EpisodeEnd(e)) if e.episode == s.episode => {
                    s.controller_end = Some(e);
                }
                Some(_) => {}
                None => break,
            }
        }
        Ok(())
    }
}

/// The drive loop of one episode fed recorded controller messages instead of a link, as
/// [`HostSession::run_episode`] runs it between its socket reads (without the reset move):
/// every message is checked as it would be from a peer, every accepted request goes through
/// the decision pipeline of `policy`, `actor` and `operator`, and the messages after the
/// episode is decided are not read. Chunks are answered but sent nowhere. For replaying a
/// session's messages in tests and for the fuzzer.
pub fn drive_recorded(
    info: &EpisodeInfo,
    limits: Option<Limits<ACTION_DIMS>>,
    max_frames: u32,
    messages: impl IntoIterator<Item = S1ControllerMessage>,
    policy: &mut dyn BasePolicy,
    actor: &mut dyn Actor,
    operator: &mut dyn Operator,
) -> EpisodeSummary {
    policy.begin(info);
    actor.begin(info);
    operator.begin(info);
    let mut driver = TaskDriver::new(policy, actor, operator, max_frames);
    let mut drive = EpisodeDrive::new(info.episode);
    drive.limits = limits;
    for msg in messages {
        if drive.decided.is_some() {
            break;
        }
        drive.on_message(msg, &mut driver);
        // Each request is answered before the next message, as a policy that infers in
        // the call answers it (one that submits answers by its deadline).
        drive.collect(&mut driver);
        while driver.busy() {
            std::thread::sleep(POLL_WHILE_OUT);
            drive.collect(&mut driver);
        }
    }
    drive.finish(&mut driver)
}

/// One episode in progress on the host: chunks waiting for their send time, the frames
/// confirmed so far, what the controller said.
struct EpisodeDrive {
    summary: EpisodeSummary,
    /// Chunks waiting for their delay: (send at, chunk, delay), sorted by send time.
    queue: Vec<(Instant, S1Chunk, Duration)>,
    /// The first request's committed region: the hold window `[0, n)`.
    hold: Option<[Action; REGION_FRAMES]>,
    /// The first episode frame not yet confirmed issued.
    next_frame: u32,
    decided: Option<Outcome>,
    /// The limits the controller announced (actions beyond them are refused).
    limits: Option<Limits<ACTION_DIMS>>,
    /// The decision step the next request must have.
    next_request: u32,
    /// The step of the last report accepted.
    last_report: Option<u32>,
}

/// Largest |state value| accepted from a controller.
pub const STATE_ABS_MAX: f32 = 1.0e6;

/// Why a controller's request or report was refused before anything used it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PeerValueError {
    /// A NaN or an infinity in its state or actions.
    NonFinite,
    /// A state value beyond [`STATE_ABS_MAX`], or an action beyond the announced position
    /// limits (with a margin of 5 % of the range).
    OutOfRange,
    /// A request whose step is not the next one, or a report whose step is not above the
    /// last.
    Sequence {
        /// The step expected (for a report: the lowest accepted).
        expected: u32,
        /// The step received.
        got: u32,
    },
    /// A request whose frame is not its step times the budget.
    Frame {
        /// The frame expected.
        expected: u32,
        /// The frame received.
        got: u32,
    },
}

impl fmt::Display for PeerValueError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NonFinite => f.write_str("non-finite value"),
            Self::OutOfRange => f.write_str("value out of range"),
            Self::Sequence { expected, got } => write!(f, "step {got}, expected {expected}"),
            Self::Frame { expected, got } => write!(f, "frame {got}, expected {expected}"),
        }
    }
}

fn actions_ok(
    actions: &[Action],
    limits: Option<&Limits<ACTION_DIMS>>,
) -> Result<(), PeerValueError> {
    if !actions.iter().all(Action::is_finite) {
        return Err(PeerValueError::NonFinite);
    }
    let Some(l) = limits else { return Ok(()) };
    for a in actions {
        for ((x, lo), hi) in a.0.iter().zip(&l.position_min.0).zip(&l.position_max.0) {
            let margin = 0.05 * (hi - lo) + 1.0e-3;
            if *x < lo - margin || *x > hi + margin {
                return Err(PeerValueError::OutOfRange);
            }
        }
    }
    Ok(())
}

impl EpisodeDrive {
    fn new(episode: u32) -> Self {
        Self {
            summary: EpisodeSummary {
                episode,
                outcome: Outcome::Failure,
                frames: 0,
                requests: Vec::new(),
                decisions: Vec::new(),
                reports: Vec::new(),
                sent: Vec::new(),
                withheld: 0,
                faults: Vec::new(),
                controller_end: None,
                telemetry: None,
                lateness: None,
                late: 0,
                fallback: 0,
                rejected: 0,
                committed_mismatches: 0,
                report_gaps: 0,
                reset_frames: 0,
                rejected_requests: 0,
                rejected_reports: 0,
                last_rejection: None,
                wall: Duration::ZERO,
            },
            limits: None,
            next_request: 0,
            last_report: None,
            queue: Vec::new(),
            hold: None,
            next_frame: 0,
            decided: None,
        }
    }

    /// The episode's summary once it is decided (undecided: a failure).
    fn finish(self, driver: &mut dyn Driver) -> EpisodeSummary {
        let mut s = self.summary;
        s.outcome = self.decided.unwrap_or(Outcome::Failure);
        s.frames = driver.frames_stepped();
        s.decisions = driver.take_decisions();
        s
    }

    /// Sends every chunk whose time has come; returns how long to wait for the next
    /// message (until the next chunk is due, at most 20 ms).
    fn send_due(&mut self, link: &mut ControllerLink, now: Instant) -> Result<Duration, HostError> {
        self.queue.sort_by_key(|(at, _, _)| *at);
        while self.queue.first().is_some_and(|(at, _, _)| *at <= now) {
            let (_, chunk, delay) = self.queue.remove(0);
            let msg: S1HostMessage = HostMessage::Chunk(chunk);
            link.send(&msg)?;
            self.summary.sent.push((chunk.seq, delay));
        }
        Ok(self
            .queue
            .first()
            .map_or(Duration::from_millis(20), |(at, _, _)| {
                at.saturating_duration_since(now)
            })
            .min(Duration::from_millis(20)))
    }

    /// Whether `r` is the next request, with sane values.
    fn check_request(&self, r: &S1ChunkRequest) -> Result<(), PeerValueError> {
        if r.seq != self.next_request {
            return Err(PeerValueError::Sequence {
                expected: self.next_request,
                got: r.seq,
            });
        }
        let frame = r.seq.checked_mul(REGION_FRAMES as u32);
        if frame != Some(r.frame) {
            return Err(PeerValueError::Frame {
                expected: frame.unwrap_or(u32::MAX),
                got: r.frame,
            });
        }
        if !r.state.0.iter().all(|x| x.is_finite()) {
            return Err(PeerValueError::NonFinite);
        }
        if r.state.0.iter().any(|x| x.abs() > STATE_ABS_MAX) {
            return Err(PeerValueError::OutOfRange);
        }
        actions_ok(&r.committed, self.limits.as_ref())
    }

    /// Whether `rep` comes after the last report, with sane values.
    fn check_report(&self, rep: &S1ExecReport) -> Result<(), PeerValueError> {
        if let Some(last) = self.last_report
            && rep.seq <= last
        {
            return Err(PeerValueError::Sequence {
                expected: last.saturating_add(1),
                got: rep.seq,
            });
        }
        // A report is about a window the controller asked a chunk for.
        if rep.seq >= self.next_request {
            return Err(PeerValueError::Sequence {
                expected: self.next_request.saturating_sub(1),
                got: rep.seq,
            });
        }
        actions_ok(&rep.issued, self.limits.as_ref())
    }

    fn on_message(&mut self, msg: S1ControllerMessage, driver: &mut dyn Driver) {
        let episode = self.summary.episode;
        match msg {
            ControllerMessage::ChunkRequest(r) if r.episode == episode => {
                match self.check_request(&r) {
                    Ok(()) => {
                        self.next_request = self.next_request.saturating_add(1);
                        self.on_request(r, driver);
                    }
                    Err(e) => {
                        self.summary.rejected_requests =
                            self.summary.rejected_requests.saturating_add(1);
                        self.summary.last_rejection = Some(e);
                    }
                }
            }
            ControllerMessage::ExecReport(rep) if rep.episode == episode => {
                match self.check_report(&rep) {
                    Ok(()) => {
                        self.last_report = Some(rep.seq);
                        self.on_report(rep, driver);
                    }
                    Err(e) => {
                        self.summary.rejected_reports =
                            self.summary.rejected_reports.saturating_add(1);
                        self.summary.last_rejection = Some(e);
                    }
                }
            }
            ControllerMessage::Fault(f) if f.episode == episode => self.summary.faults.push(f),
            ControllerMessage::EpisodeEnd(e) if e.episode == episode => {
                self.summary.controller_end = Some(e);
                self.decided = Some(Outcome::Aborted);
            }
            ControllerMessage::Telemetry(t) => self.summary.telemetry = Some(t),
            ControllerMessage::Lateness(l) => self.summary.lateness = Some(l),
            // Other episodes' messages (a previous episode's last words), a second Hello.
            _ => {}
        }
    }

    fn on_request(&mut self, r: S1ChunkRequest, driver: &mut dyn Driver) {
        let s = &mut self.summary;
        if r.seq == 0 {
            self.hold = Some(r.committed);
        } else if r.seq == 1
            && self.next_frame == 0
            && let Some(h) = self.hold
        {
            // The hold window [0, n) was issued: it is the plant's first window.
            self.decided = driver.on_frames(0, &h);
            self.next_frame = REGION_FRAMES as u32;
        }
        if let Some(prev) = s.reports.last()
            && prev.seq.checked_add(1) == Some(r.seq)
            && prev.issued != r.committed
        {
            s.committed_mismatches = s.committed_mismatches.saturating_add(1);
        }
        s.requests.push(r);
        driver.ask(&r, Instant::now());
    }

    /// Queues the chunks the driver has answered, counting the requests it gave none.
    fn collect(&mut self, driver: &mut dyn Driver) {
        while let Some(answer) = driver.poll() {
            match answer {
                Answer::Chunk { chunk, at, delay } => self.queue.push((at, chunk, delay)),
                Answer::Withheld => {
                    self.summary.withheld = self.summary.withheld.saturating_add(1);
                }
            }
        }
    }

    fn on_report(&mut self, rep: S1ExecReport, driver: &mut dyn Driver) {
        let n = REGION_FRAMES as u32;
        let s = &mut self.summary;
        s.late = s.late.saturating_add(u32::from(rep.flags.late));
        s.fallback = s.fallback.saturating_add(u32::from(rep.flags.fallback));
        s.rejected = s.rejected.saturating_add(u32::from(rep.flags.rejected));
        // A window beyond the frame counter's range cannot be one of ours.
        let first = rep.seq.checked_add(1).and_then(|k| k.checked_mul(n));
        if let (None, Some(first)) = (self.decided, first) {
            if first > self.next_frame {
                s.report_gaps = s.report_gaps.saturating_add((first - self.next_frame) / n);
            }
            if first >= self.next_frame {
                self.decided = driver.on_frames(first, &rep.issued);
                self.next_frame = first.saturating_add(n);
            }
        }
        s.reports.push(rep);
    }
}
/// What a series of episodes on one session did.
#[derive(Debug, Clone, PartialEq)]
pub struct HostReport {
    /// Every episode, in order.
    pub episodes: Vec<EpisodeSummary>,
    /// The link's counters, summed over every session.
    pub link: LinkCounters,
    /// What the server did with the peers that connected.
    pub peers: PeerCounters,
}

impl HostReport {
    /// Episodes that succeeded.
    pub fn successes(&self) -> usize {
        self.episodes
            .iter()
            .filter(|e| e.outcome == Outcome::Success)
            .count()
    }
}

impl fmt::Display for HostReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for e in &self.episodes {
            writeln!(
                f,
                "episode {}: {:?} after {} frames; {} reports, {} late, {} fallback, \
                 {} rejected{}",
                e.episode,
                e.outcome,
                e.frames,
                e.reports.len(),
                e.late,
                e.fallback,
                e.rejected,
                if e.safe_stopped() { ", safe stop" } else { "" }
            )?;
        }
        let sum = |g: fn(&EpisodeSummary) -> u32| -> u32 { self.episodes.iter().map(g).sum() };
        writeln!(
            f,
            "host: {}/{} succeeded; late {}, fallback {}, safe stops {}; link: {} bad frames, \
             {} refused by authentication; peers: {} sessions, {} lost ({} for forged frames), \
             {} unauthenticated, {} refused, {} busy, {} handshakes pushed out",
            self.successes(),
            self.episodes.len(),
            sum(|e| e.late),
            sum(|e| e.fallback),
            sum(|e| u32::from(e.safe_stopped())),
            self.link.bad_frames,
            self.link.auth_rejected,
            self.peers.sessions,
            self.peers.lost,
            self.peers.forged,
            self.peers.unauthenticated,
            self.peers.refused,
            self.peers.busy,
            self.peers.evicted,
        )
    }
}

/// Binds `addr` and prints [`LISTENING_LINE`] and the bound address on stdout (port 0
/// picks a free one), so a caller that starts the host can find it.
pub fn listen(addr: &str) -> Result<TcpListener, HostError> {
    listen_with(addr, None)
}

/// As [`listen`]; with `Some(key)` and the key [`Key::PUBLIC`], the bound address must be
/// loopback ([`check_unauthenticated`]), else nothing is printed and the socket is closed.
fn listen_with(addr: &str, key: Option<&Key>) -> Result<TcpListener, HostError> {
    let listener = TcpListener::bind(addr).map_err(HostError::Io)?;
    let bound = listener.local_addr().map_err(HostError::Io)?;
    if let Some(key) = key {
        check_unauthenticated("host", &bound.to_string(), key)?;
    }
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{LISTENING_LINE} {bound}");
    let _ = out.flush();
    Ok(listener)
}

/// The frame-by-frame issued actions of `summary`'s reports, keyed by episode frame.
pub fn issued_frames(summary: &EpisodeSummary) -> Vec<(u32, [f32; ACTION_DIMS])> {
    let n = REGION_FRAMES as u32;
    summary
        .reports
        .iter()
        .flat_map(|r| {
            r.issued.iter().enumerate().map(move |(i, a)| {
                let first = r.seq.saturating_add(1).saturating_mul(n);
                (first.saturating_add(i as u32), a.0)
            })
        })
        .collect()
}
