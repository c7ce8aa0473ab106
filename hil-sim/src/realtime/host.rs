//! The host's side of the real-time link (`hil-host`): accept a controller, check its
//! handshake, run episodes.
//!
//! Per episode ([`HostSession::run_episode`]):
//!
//! 1. **Reset** (optional): a short episode of its own (number [`RESET_EPISODE_BASE`] `+ e`)
//!    whose chunks are a minimum-jerk move from the measured pose to the task's start pose,
//!    ended by the host once the reported issued pose is there.
//! 2. `EpisodeStart`; then each `ChunkRequest` gets the scene merged into its state from the
//!    plant ([`super::merge_scene`]) and goes to the [`ChunkSource`]; its answer is sent after
//!    the source's latency has passed in real time (the loop keeps reading meanwhile), or
//!    never, if the source says so.
//! 3. The plant is stepped with every issued frame as it is confirmed (the first request's
//!    committed hold window, then each `ExecReport`); when the task is decided or its
//!    episode length (or [`EpisodeSpec::max_frames`]) is reached, the host sends
//!    `EpisodeEnd` with the plant's outcome. A safe stop ends the episode from the
//!    controller's side (`Fault{TailExhausted}`, `EpisodeEnd{Aborted}`).

use super::link::{Link, LinkCounters, LinkError};
use super::{RESET_EPISODE_BASE, merge_scene};
use crate::base_policy::{BasePolicy, LatencyModel};
use crate::layout::{ACTION_DIMS, Action, BUDGET, HORIZON};
use crate::reference_loop::DecisionContext;
use crate::residual::{Residual, apply_residual};
use crate::rng::{SimRng, Stream, episode_seed};
use crate::tasks::{Plant, Task, TaskConfig};
use crate::trajectory::min_jerk;
use core::fmt;
use protocol::framing::S1_CONTROLLER_FRAME_MAX;
use protocol::{
    Chunk, ControllerMessage, EpisodeEnd, EpisodeStart, Fault, FaultKind, HandshakeError, Hello,
    HelloReply, HostMessage, Intervention, LoopConfig, Outcome, S1Chunk, S1ChunkRequest,
    S1ControllerMessage, S1ExecReport, S1HostMessage, Telemetry, answer_hello,
};
use std::net::{SocketAddr, TcpListener};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// The line [`serve`] prints on stdout once it listens (followed by the address).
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
        }
    }
}

impl std::error::Error for HostError {}

impl From<LinkError> for HostError {
    fn from(e: LinkError) -> Self {
        Self::Link(e)
    }
}

/// A source's answer to one request.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Answer {
    /// The chunk.
    pub chunk: S1Chunk,
    /// How long after the request it is sent; `None`: never (a host that stops answering).
    pub delay: Option<Duration>,
}

/// Where chunks come from: the simulated base policy, or a learner's actor.
pub trait ChunkSource {
    /// A task episode starts (its plant is `task`, its seed `seed`).
    fn begin(&mut self, task: &Task, seed: u64);
    /// The answer to `request` (its state already has the scene merged in).
    fn answer(&mut self, request: &S1ChunkRequest, task: &Task) -> Answer;
}

/// Rewrites a chunk's delay: gets the decision and the drawn latency, returns the delay to
/// use, or `None` for an answer that never comes.
pub type DelayOverride = Box<dyn FnMut(u32, Duration) -> Option<Duration> + Send>;

/// The simulated frozen base policy as a chunk source, with its latency realised in real
/// time, and an optional [`Residual`] (a learner's actor) added to every chunk.
pub struct BasePolicySource {
    latency: LatencyModel,
    policy: Option<BasePolicy>,
    residual: Option<Box<dyn Residual + Send>>,
    delay: Option<DelayOverride>,
}

impl Default for BasePolicySource {
    fn default() -> Self {
        Self::new()
    }
}

impl BasePolicySource {
    /// The base policy with the S1 latency model.
    pub fn new() -> Self {
        Self {
            latency: LatencyModel::S1,
            policy: None,
            residual: None,
            delay: None,
        }
    }

    /// Uses `latency` for the inference times.
    pub fn with_latency(mut self, latency: LatencyModel) -> Self {
        self.latency = latency;
        self
    }

    /// Adds `residual` to every chunk's execution region (and tail).
    pub fn with_residual(mut self, residual: Box<dyn Residual + Send>) -> Self {
        self.residual = Some(residual);
        self
    }

    /// Rewrites every chunk's delay (forced overruns, a host that stops answering).
    pub fn with_delay(
        mut self,
        f: impl FnMut(u32, Duration) -> Option<Duration> + Send + 'static,
    ) -> Self {
        self.delay = Some(Box::new(f));
        self
    }
}

impl ChunkSource for BasePolicySource {
    fn begin(&mut self, task: &Task, seed: u64) {
        self.policy = Some(BasePolicy::new(task.kind(), seed).with_latency(self.latency));
    }

    fn answer(&mut self, request: &S1ChunkRequest, task: &Task) -> Answer {
        let policy = self
            .policy
            .get_or_insert_with(|| BasePolicy::new(task.kind(), 0).with_latency(self.latency));
        let inference = policy.infer(request);
        let mut chunk = inference.chunk;
        if let Some(residual) = self.residual.as_mut() {
            let ctx = DecisionContext {
                request,
                token: &inference.token,
                reference: &inference.chunk,
                policy,
                task,
            };
            let r = residual.residual(&ctx);
            apply_residual(&mut chunk, &r);
        }
        let latency = Duration::from_micros(inference.latency.micros);
        let delay = match self.delay.as_mut() {
            Some(f) => f(request.seq, latency),
            None => Some(latency),
        };
        Answer { chunk, delay }
    }
}

/// One episode to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EpisodeSpec {
    /// Episode number (below [`RESET_EPISODE_BASE`]).
    pub episode: u32,
    /// Task configuration.
    pub task: TaskConfig,
    /// Seed of the task's reset and of the source's policy.
    pub seed: u64,
    /// End the episode after this many frames at most (short test episodes).
    pub max_frames: Option<u32>,
    /// Move the robot to the task's start pose first.
    pub reset: bool,
}

/// What one episode did, as the host saw it.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeSummary {
    /// Episode number.
    pub episode: u32,
    /// Task configuration.
    pub task: TaskConfig,
    /// How it ended.
    pub outcome: Outcome,
    /// Plant frames stepped (issued frames confirmed).
    pub frames: u32,
    /// Every request, in order.
    pub requests: Vec<S1ChunkRequest>,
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
    /// Frames of the reset move before the episode (0: none).
    pub reset_frames: u32,
    /// Wall time of the episode (reset not included).
    pub wall: Duration,
}

impl EpisodeSummary {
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

/// Waits up to `timeout` for a controller on `listener`, reads its `Hello` and answers it
/// for `config`. A refused handshake is sent to the controller and returned as
/// [`HostError::Handshake`].
pub fn accept(
    listener: &TcpListener,
    config: &LoopConfig,
    timeout: Duration,
) -> Result<HostSession, HostError> {
    listener.set_nonblocking(true).map_err(HostError::Io)?;
    let deadline = Instant::now() + timeout;
    let (stream, peer) = loop {
        match listener.accept() {
            Ok(s) => break s,
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                if Instant::now() > deadline {
                    return Err(HostError::AcceptTimeout);
                }
                std::thread::sleep(Duration::from_millis(5));
            }
            Err(e) => return Err(HostError::Io(e)),
        }
    };
    let mut link = ControllerLink::new(stream).map_err(HostError::Io)?;
    let hello = match link.recv_timeout(timeout)? {
        Some(ControllerMessage::Hello(h)) => h,
        Some(_) => {
            return Err(HostError::NoHello(
                "the controller's first message is not Hello",
            ));
        }
        None => return Err(HostError::NoHello("no Hello in time")),
    };
    let reply = answer_hello(&hello, config);
    let msg: S1HostMessage = HostMessage::HelloReply(reply);
    link.send(&msg)?;
    match reply {
        HelloReply::Accepted { .. } => Ok(HostSession {
            link,
            hello,
            peer: Some(peer),
            silence_timeout: Duration::from_secs(5),
        }),
        HelloReply::Rejected(e) => Err(HostError::Handshake(e)),
    }
}

/// What drives one episode's chunks and decides its end.
trait Driver {
    fn answer(&mut self, request: &S1ChunkRequest) -> Answer;
    /// Issued frames `[first, first + frames.len())`, confirmed; `Some` ends the episode.
    fn on_frames(&mut self, first: u32, frames: &[Action]) -> Option<Outcome>;
    /// Called once per report (the reset checks where the robot got to).
    fn frames_stepped(&self) -> u32;
}

struct TaskDriver<'a> {
    task: Task,
    source: &'a mut dyn ChunkSource,
    limit: u32,
    stepped: u32,
}

impl Driver for TaskDriver<'_> {
    fn answer(&mut self, request: &S1ChunkRequest) -> Answer {
        let mut request = *request;
        merge_scene(&mut request.state, &self.task.observe());
        self.source.answer(&request, &self.task)
    }

    fn on_frames(&mut self, _first: u32, frames: &[Action]) -> Option<Outcome> {
        for f in frames {
            let out = self.task.step(f);
            self.stepped += 1;
            if out.status.is_terminal() || self.stepped >= self.limit {
                return Some(self.task.outcome());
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
    fn answer(&mut self, request: &S1ChunkRequest) -> Answer {
        if self.start.is_none() {
            self.start = Some(request.committed[0]);
        }
        let mut frames = [Action::ZERO; HORIZON];
        for (i, f) in frames.iter_mut().enumerate() {
            *f = match request.committed.get(i) {
                Some(c) => *c,
                None => self.plan(request.frame + i as u32),
            };
        }
        Answer {
            chunk: Chunk {
                episode: self.episode,
                seq: request.seq,
                first_frame: request.frame,
                frames,
                intervention: Intervention::None,
            },
            // Answered at once: the move is planned, not inferred.
            delay: Some(Duration::ZERO),
        }
    }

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

    /// Runs one episode of `spec` with chunks from `source`.
    pub fn run_episode(
        &mut self,
        spec: &EpisodeSpec,
        source: &mut dyn ChunkSource,
    ) -> Result<EpisodeSummary, HostError> {
        let mut rng = SimRng::new(spec.seed, Stream::Task);
        let task = Task::new(spec.task, &mut rng);
        let reset_frames = if spec.reset {
            let mut reset = ResetDriver {
                episode: RESET_EPISODE_BASE.wrapping_add(spec.episode),
                target: task.hold_action(),
                start: None,
                stepped: 0,
            };
            self.drive(reset.episode, spec.task, &mut reset)?.frames
        } else {
            0
        };
        source.begin(&task, spec.seed);
        let limit = spec
            .max_frames
            .map_or(task.episode_frames(), |m| m.min(task.episode_frames()));
        let mut driver = TaskDriver {
            task,
            source,
            limit,
            stepped: 0,
        };
        let mut summary = self.drive(spec.episode, spec.task, &mut driver)?;
        summary.reset_frames = reset_frames;
        Ok(summary)
    }

    fn drive(
        &mut self,
        episode: u32,
        task: TaskConfig,
        driver: &mut dyn Driver,
    ) -> Result<EpisodeSummary, HostError> {
        let n = BUDGET as u32;
        let started = Instant::now();
        let start: S1HostMessage = HostMessage::EpisodeStart(EpisodeStart { episode });
        self.link.send(&start)?;
        let mut s = EpisodeSummary {
            episode,
            task,
            outcome: Outcome::Failure,
            frames: 0,
            requests: Vec::new(),
            reports: Vec::new(),
            sent: Vec::new(),
            withheld: 0,
            faults: Vec::new(),
            controller_end: None,
            telemetry: None,
            late: 0,
            fallback: 0,
            rejected: 0,
            committed_mismatches: 0,
            report_gaps: 0,
            reset_frames: 0,
            wall: Duration::ZERO,
        };
        // Chunks waiting for their delay: (send at, chunk, delay).
        let mut queue: Vec<(Instant, S1Chunk, Duration)> = Vec::new();
        let mut hold: Option<[Action; BUDGET]> = None;
        let mut next_frame: u32 = 0;
        let mut last_heard = Instant::now();
        let mut decided: Option<Outcome> = None;
        while decided.is_none() {
            let now = Instant::now();
            queue.sort_by_key(|(at, _, _)| *at);
            while queue.first().is_some_and(|(at, _, _)| *at <= now) {
                let (_, chunk, delay) = queue.remove(0);
                let msg: S1HostMessage = HostMessage::Chunk(chunk);
                self.link.send(&msg)?;
                s.sent.push((chunk.seq, delay));
            }
            let wait = queue
                .first()
                .map_or(Duration::from_millis(20), |(at, _, _)| {
                    at.saturating_duration_since(now)
                })
                .min(Duration::from_millis(20));
            let Some(msg) = self.link.recv_timeout(wait)? else {
                if last_heard.elapsed() > self.silence_timeout {
                    return Err(HostError::Silent(last_heard.elapsed()));
                }
                continue;
            };
            last_heard = Instant::now();
            match msg {
                ControllerMessage::ChunkRequest(r) if r.episode == episode => {
                    if r.seq == 0 {
                        hold = Some(r.committed);
                    } else if r.seq == 1
                        && next_frame == 0
                        && let Some(h) = hold
                    {
                        // The hold window [0, n) was issued: it is the plant's first window.
                        decided = driver.on_frames(0, &h);
                        next_frame = n;
                    }
                    if let Some(prev) = s.reports.last()
                        && prev.seq + 1 == r.seq
                        && prev.issued != r.committed
                    {
                        s.committed_mismatches += 1;
                    }
                    s.requests.push(r);
                    let answer = driver.answer(&r);
                    match answer.delay {
                        Some(d) => queue.push((Instant::now() + d, answer.chunk, d)),
                        None => s.withheld += 1,
                    }
                }
                ControllerMessage::ExecReport(rep) if rep.episode == episode => {
                    s.late += u32::from(rep.flags.late);
                    s.fallback += u32::from(rep.flags.fallback);
                    s.rejected += u32::from(rep.flags.rejected);
                    let first = (rep.seq + 1) * n;
                    if decided.is_none() {
                        if first > next_frame {
                            s.report_gaps += (first - next_frame) / n;
                        }
                        if first >= next_frame {
                            decided = driver.on_frames(first, &rep.issued);
                            next_frame = first + n;
                        }
                    }
                    s.reports.push(rep);
                }
                ControllerMessage::Fault(f) if f.episode == episode => s.faults.push(f),
                ControllerMessage::EpisodeEnd(e) if e.episode == episode => {
                    s.controller_end = Some(e);
                    decided = Some(Outcome::Aborted);
                }
                ControllerMessage::Telemetry(t) => s.telemetry = Some(t),
                // Other episodes' messages (a previous episode's last words), a second Hello.
                _ => {}
            }
        }
        s.outcome = decided.unwrap_or(Outcome::Failure);
        s.frames = driver.frames_stepped();
        if s.controller_end.is_none() {
            let end: S1HostMessage = HostMessage::EpisodeEnd(EpisodeEnd {
                episode,
                frame: s.frames,
                outcome: s.outcome,
            });
            self.link.send(&end)?;
        }
        s.wall = started.elapsed();
        // The controller sends telemetry when its episode stops; take it (and any last
        // report) before the next episode starts.
        let until = Instant::now() + Duration::from_millis(300);
        while let Some(left) = until.checked_duration_since(Instant::now()) {
            match self.link.recv_timeout(left)? {
                Some(ControllerMessage::Telemetry(t)) => {
                    s.telemetry = Some(t);
                    break;
                }
                Some(ControllerMessage::Fault(f)) if f.episode == episode => s.faults.push(f),
                Some(ControllerMessage::EpisodeEnd(e)) if e.episode == episode => {
                    s.controller_end = Some(e);
                }
                Some(_) => {}
                None => break,
            }
        }
        Ok(s)
    }
}

/// What [`serve`] runs.
#[derive(Debug, Clone, PartialEq)]
pub struct HostConfig {
    /// Address to listen on, e.g. `127.0.0.1:7878` (port 0: any free port).
    pub listen: String,
    /// The loop configuration the controller must run.
    pub loop_config: LoopConfig,
    /// The task configurations, run in turn.
    pub tasks: Vec<TaskConfig>,
    /// Number of episodes.
    pub episodes: u32,
    /// Base seed: episode `e` of configuration `c` uses `episode_seed(seed + e, c)`.
    pub seed: u64,
    /// Cap on each episode's frames.
    pub max_frames: Option<u32>,
    /// Move to each task's start pose before its episode.
    pub reset: bool,
    /// How long to wait for a controller.
    pub accept_timeout: Duration,
}

/// What a finished [`serve`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct HostReport {
    /// Every episode, in order.
    pub episodes: Vec<EpisodeSummary>,
    /// The link's counters at the end.
    pub link: LinkCounters,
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
                "episode {} ({} #{}): {:?} after {} frames; {} reports, {} late, {} fallback, \
                 {} rejected{}",
                e.episode,
                e.task.kind.name(),
                e.task.index,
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
            "hil-host: {}/{} succeeded; late {}, fallback {}, safe stops {}; link: {} bad frames",
            self.successes(),
            self.episodes.len(),
            sum(|e| e.late),
            sum(|e| e.fallback),
            sum(|e| u32::from(e.safe_stopped())),
            self.link.bad_frames
        )
    }
}

impl HostConfig {
    /// Episode `e` (0-based) of the run: the configurations in turn, episode number
    /// `e + 1`, seed `episode_seed(seed + e, configuration)`.
    pub fn episode_spec(&self, e: u32) -> Option<EpisodeSpec> {
        let task = *self.tasks.get(e as usize % self.tasks.len().max(1))?;
        Some(EpisodeSpec {
            episode: e + 1,
            task,
            seed: episode_seed(self.seed.wrapping_add(u64::from(e)), task),
            max_frames: self.max_frames,
            reset: self.reset,
        })
    }
}

/// Binds `addr` and prints [`LISTENING_LINE`] and the bound address on stdout (port 0
/// picks a free one), so a caller that starts the host can find it.
pub fn listen(addr: &str) -> Result<TcpListener, HostError> {
    let listener = TcpListener::bind(addr).map_err(HostError::Io)?;
    let bound = listener.local_addr().map_err(HostError::Io)?;
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{LISTENING_LINE} {bound}");
    let _ = out.flush();
    Ok(listener)
}

/// Listens on `config.listen`, accepts one controller and runs `config.episodes` episodes
/// with chunks from `source`. Prints [`LISTENING_LINE`] and the address once it listens.
pub fn serve(
    config: &HostConfig,
    source: &mut dyn ChunkSource,
    shutdown: &AtomicBool,
) -> Result<HostReport, HostError> {
    let listener = listen(&config.listen)?;
    let mut session = accept(&listener, &config.loop_config, config.accept_timeout)?;
    let mut episodes = Vec::new();
    for e in 0..config.episodes {
        if shutdown.load(Ordering::Relaxed) {
            break;
        }
        let Some(spec) = config.episode_spec(e) else {
            break;
        };
        episodes.push(session.run_episode(&spec, source)?);
    }
    Ok(HostReport {
        episodes,
        link: session.link_counters().clone(),
    })
}

/// The frame-by-frame issued actions of `summary`'s reports, keyed by episode frame.
pub fn issued_frames(summary: &EpisodeSummary) -> Vec<(u32, [f32; ACTION_DIMS])> {
    let n = BUDGET as u32;
    summary
        .reports
        .iter()
        .flat_map(|r| {
            r.issued
                .iter()
                .enumerate()
                .map(move |(i, a)| ((r.seq + 1) * n + i as u32, a.0))
        })
        .collect()
}
