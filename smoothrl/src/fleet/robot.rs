//! `smoothrl fleet robot`: one robot host of a fleet.
//!
//! It runs the asynchronous loop against its environment (a simulator or a robot) as
//! `train`'s rollout does, with the newest verified actor snapshot it holds, and keeps
//! every finished episode in its durable [`Outbox`] until the learner acknowledges it:
//!
//! 1. **Before each episode** it takes in what arrived (acknowledgements, the learner's
//!    status, snapshots), applies a staged snapshot if it is newer than the one it runs
//!    (between episodes, so never inside a chunk), and, once online, waits (at most
//!    `max_wait`) until the learner has trained on its episode `seq − 1 − max_trainer_lag`,
//!    as `train` paces its rollout. A robot does not stop for the network: past
//!    `max_wait` it runs on what it has.
//! 2. **The episode** runs: the base policy alone while seeding or while it holds no
//!    snapshot of the learner's, else the snapshot's actor with the exploration noise of
//!    the configuration. Episode `seq` is `train`'s training episode `seq` of the host's
//!    seed: a fleet of one host runs `train`'s episodes.
//! 3. **After it** the episode (with the snapshot version that ran it) goes into the
//!    outbox, then onto the network. Every episode not acknowledged within `resend_every`
//!    is sent again, across learner restarts and partitions.
//!
//! A snapshot is applied only if its tag is the fleet key's, its configuration hash is the
//! host's, its SHA-256 matches its weights and its version is newer; the network checks
//! every variable ([`PolicyNet::load`]).

use super::bus;
use super::outbox::{Outbox, OutboxError};
use super::wire::{
    self, AckMessage, EpisodeMessage, SnapshotMessage, StatusMessage, Topics, Verdict, config_hash,
    unix_ns,
};
use crate::run::{training_actor, training_info};
use host_core::{Environment, EpisodePhase, Operator};
use host_learner::learner::transition::transitions_from_log;
use host_learner::learner::{ActorVersion, LearnerError, Shapes, ValidConfig};
use host_learner::net_actor::{ActorSnapshot, PolicyNet};
use protocol::auth::Key;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::rc::Rc;
use std::sync::mpsc;
use std::time::{Duration, Instant};
use zenoh::Wait;

/// A robot host's failure.
#[derive(Debug, thiserror::Error)]
pub enum RobotError {
    /// The options.
    #[error("{0}")]
    Invalid(String),
    /// The outbox.
    #[error(transparent)]
    Outbox(#[from] OutboxError),
    /// The network.
    #[error(transparent)]
    Bus(#[from] bus::BusError),
    /// Zenoh, after the session opened.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// The episode or its transitions.
    #[error(transparent)]
    Episode(#[from] host_core::EnvError),
    /// The learner side (transitions, the network).
    #[error(transparent)]
    Learner(#[from] LearnerError),
    /// Writing the host's summary.
    #[error("{path}: {source}")]
    Summary {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
}

/// What a robot host needs besides its environment and operator.
#[derive(Debug, Clone)]
pub struct RobotOptions {
    /// The fleet's name.
    pub fleet: String,
    /// This host's name (unique in the fleet).
    pub host: String,
    /// The host's seed: its episodes are `train`'s training episodes of this seed.
    pub seed: u64,
    /// Episodes this host runs in all (across restarts), then it delivers what is left
    /// and stops.
    pub episodes: u64,
    /// The method's configuration (the learner's, apart from the seed).
    pub config: ValidConfig,
    /// The host's folder: `outbox/` and `host.json`.
    pub out: PathBuf,
    /// The fleet key.
    pub key: Key,
    /// Endpoints to connect to (the learner's).
    pub connect: Vec<String>,
    /// Endpoints to listen on (none: the host only connects).
    pub listen: Vec<String>,
    /// An unacknowledged episode is sent again after this long.
    pub resend_every: Duration,
    /// The longest an online episode waits for the learner to catch up.
    pub max_wait: Duration,
    /// After the last episode, how long the host goes on delivering its outbox.
    pub drain: Duration,
}

/// One applied snapshot.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Applied {
    /// Its version.
    pub version: ActorVersion,
    /// From the learner's publishing to the host's applying it (the same clock only on one
    /// machine), in milliseconds.
    pub latency_ms: f64,
    /// The host's episode it was applied before.
    pub before_episode: u64,
}

/// A robot host's own figures (`host.json`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct HostReport {
    /// The host.
    pub host: String,
    /// Episodes run in this invocation.
    pub ran: u64,
    /// The next sequence number.
    pub next_seq: u64,
    /// Episodes still waiting for an acknowledgement.
    pub pending: u64,
    /// Episodes the learner refused (in `outbox/refused/`).
    pub refused: u64,
    /// Messages sent (first sends and resends).
    pub sent: u64,
    /// Messages refused on arrival (tag, hash, configuration, a version not newer).
    pub rejected_messages: u64,
    /// Snapshots applied.
    pub applied: Vec<Applied>,
    /// Time spent waiting for the learner before online episodes, in seconds.
    pub waited_s: f64,
    /// Wall time of this invocation, in seconds.
    pub wall_s: f64,
}

/// What arrives at a host.
enum Inbound {
    Ack(Vec<u8>),
    Status(Vec<u8>),
    Snapshot(Vec<u8>),
}

/// A verified snapshot not yet applied.
struct Staged {
    version: ActorVersion,
    snapshot: ActorSnapshot,
    published_unix_ns: u64,
}

/// Why a host does not stage a snapshot it received (under the fleet key).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SnapshotRefusal {
    /// Not newer than the one the host runs or has staged.
    #[error("it is not newer than the host's")]
    NotNewer,
    /// Another learner configuration.
    #[error("the learner's configuration differs from this host's")]
    Config,
    /// The weights do not match their SHA-256.
    #[error("its SHA-256 does not match its weights")]
    Checksum,
    /// The weights do not decode.
    #[error("its weights do not decode")]
    Weights,
}

/// The weights of snapshot `s` if it is newer than `newest`, of configuration hash
/// `config`, and its weights match their SHA-256 and decode. (`PolicyNet::load` then
/// checks every variable.)
pub fn check_snapshot(
    s: &SnapshotMessage,
    newest: ActorVersion,
    config: &[u8; 32],
) -> Result<ActorSnapshot, SnapshotRefusal> {
    if s.version <= newest {
        return Err(SnapshotRefusal::NotNewer);
    }
    if &s.config != config {
        return Err(SnapshotRefusal::Config);
    }
    if wire::sha256(&s.weights) != s.sha256 {
        return Err(SnapshotRefusal::Checksum);
    }
    wire::decode::<ActorSnapshot>(&s.weights).map_err(|_| SnapshotRefusal::Weights)
}

/// The host's state between episodes.
struct Host<'a> {
    options: &'a RobotOptions,
    topics: Topics,
    session: zenoh::Session,
    inbound: mpsc::Receiver<Inbound>,
    outbox: Outbox,
    config_hash: [u8; 32],
    shapes: Shapes,
    net: Rc<PolicyNet>,
    running: ActorVersion,
    staged: Option<Staged>,
    /// The learner's replay index of each acknowledged episode of this host.
    index_of: HashMap<u64, u64>,
    trained_through: u64,
    /// Episodes the learner's replay holds, as last heard.
    fleet_stored: u64,
    /// Whether an authenticated word of the learner's has arrived.
    heard: bool,
    latest: ActorVersion,
    last_sent: HashMap<u64, Instant>,
    last_query: Option<Instant>,
    report: HostReport,
}

/// Runs a robot host until it has run `options.episodes` episodes and delivered them
/// (or `drain` has passed).
pub fn run_robot(
    options: &RobotOptions,
    env: &mut dyn Environment,
    operator: &mut dyn Operator,
) -> Result<HostReport, RobotError> {
    let started = Instant::now();
    let topics = Topics::new(&options.fleet).map_err(RobotError::Invalid)?;
    wire::check_name("host", &options.host).map_err(RobotError::Invalid)?;
    if options.connect.is_empty() && options.listen.is_empty() {
        return Err(RobotError::Invalid(
            "give the learner's endpoint (--connect tcp/HOST:PORT)".into(),
        ));
    }
    let outbox = Outbox::open(&options.out.join("outbox"))?;
    let session = bus::open(&options.listen, &options.connect, &options.key)?;
    let (tx, inbound) = mpsc::sync_channel::<Inbound>(64);
    let z = |e: zenoh::Error| RobotError::Zenoh(e.to_string());
    let subscribe = |topic: String, wrap: fn(Vec<u8>) -> Inbound| {
        let tx = tx.clone();
        session
            .declare_subscriber(topic)
            .callback(move |sample| {
                let _ = tx.try_send(wrap(sample.payload().to_bytes().into_owned()));
            })
            .wait()
    };
    let _acks = subscribe(topics.ack(&options.host), Inbound::Ack).map_err(z)?;
    let _status = subscribe(topics.status(), Inbound::Status).map_err(z)?;
    let _snapshots = subscribe(topics.snapshot(), Inbound::Snapshot).map_err(z)?;
    let shapes = Shapes::s1(env.token_dims());
    let mut host = Host {
        options,
        topics,
        session: session.clone(),
        inbound,
        config_hash: config_hash(&options.config),
        net: Rc::new(PolicyNet::new(&shapes, &options.config)),
        shapes,
        running: ActorVersion::default(),
        staged: None,
        index_of: HashMap::new(),
        trained_through: 0,
        fleet_stored: 0,
        heard: false,
        latest: ActorVersion::default(),
        last_sent: HashMap::new(),
        last_query: None,
        report: HostReport {
            host: options.host.clone(),
            ..HostReport::default()
        },
        outbox,
    };
    host.query_snapshot(&tx);
    host.resend_due(true)?;
    // Hear from the learner first (at most `max_wait`): how many episodes the fleet has
    // stored decides whether this host still seeds.
    let start = Instant::now();
    while !host.heard && start.elapsed() < options.max_wait {
        host.pump(&tx)?;
        std::thread::sleep(Duration::from_millis(10));
    }
    host.report.waited_s += start.elapsed().as_secs_f64();
    let task = env.task().to_owned();
    while host.outbox.next_seq() <= options.episodes {
        let seq = host.outbox.next_seq();
        host.pump(&tx)?;
        host.pace(seq, &tx)?;
        host.apply_staged(seq)?;
        host.episode(seq, &task, env, operator)?;
        host.resend_due(false)?;
    }
    let draining = Instant::now();
    while !host.outbox.is_empty()? && draining.elapsed() < options.drain {
        host.pump(&tx)?;
        host.resend_due(false)?;
        std::thread::sleep(Duration::from_millis(20));
    }
    host.report.next_seq = host.outbox.next_seq();
    host.report.pending = host.outbox.len()? as u64;
    host.report.wall_s = started.elapsed().as_secs_f64();
    write_report(&options.out, &host.report)?;
    let report = host.report.clone();
    drop(host);
    let _ = session.close().wait();
    Ok(report)
}

fn report_path(out: &Path) -> PathBuf {
    out.join("host.json")
}

fn write_report(out: &Path, report: &HostReport) -> Result<(), RobotError> {
    let path = report_path(out);
    let json = serde_json::to_vec_pretty(report).unwrap_or_default();
    std::fs::write(&path, json).map_err(|source| RobotError::Summary { path, source })
}

impl Host<'_> {
    /// Takes in everything that has arrived.
    fn pump(&mut self, tx: &mpsc::SyncSender<Inbound>) -> Result<(), RobotError> {
        while let Ok(message) = self.inbound.try_recv() {
            match message {
                Inbound::Ack(m) => self.ack(&m)?,
                Inbound::Status(m) => self.status(&m),
                Inbound::Snapshot(m) => self.snapshot(&m),
            }
        }
        // The learner has something newer than anything seen: a snapshot put was missed
        // (a partition, a restart), so ask for it, at most once a second.
        let behind = self.latest > self.staged.as_ref().map_or(self.running, |s| s.version);
        if behind
            && self
                .last_query
                .is_none_or(|t| t.elapsed() >= Duration::from_secs(1))
        {
            self.query_snapshot(tx);
        }
        Ok(())
    }

    fn ack(&mut self, message: &[u8]) -> Result<(), RobotError> {
        let topic = self.topics.ack(&self.options.host);
        let Some(ack) = self.opened::<AckMessage>(&topic, message) else {
            return Ok(());
        };
        if ack.host != self.options.host {
            self.report.rejected_messages += 1;
            return Ok(());
        }
        for (seq, verdict) in ack.verdicts {
            match verdict {
                Verdict::Stored { index } | Verdict::Duplicate { index } => {
                    self.outbox.acknowledged(seq)?;
                    self.index_of.insert(seq, index);
                    self.fleet_stored = self.fleet_stored.max(index);
                }
                Verdict::Refused { reason } => {
                    eprintln!(
                        "smoothrl fleet robot {}: the learner refused episode {seq}: {reason} \
                         (kept in outbox/refused/)",
                        self.options.host
                    );
                    self.outbox.refuse(seq)?;
                    self.report.refused += 1;
                }
            }
            self.last_sent.remove(&seq);
        }
        self.learner_at(ack.trained_through, ack.stored, ack.latest);
        Ok(())
    }

    fn status(&mut self, message: &[u8]) {
        if let Some(s) = self.opened::<StatusMessage>(&self.topics.status(), message) {
            self.learner_at(s.trained_through, s.stored, s.latest);
        }
    }

    fn learner_at(&mut self, trained_through: u64, stored: u64, latest: ActorVersion) {
        self.heard = true;
        self.fleet_stored = self.fleet_stored.max(stored);
        // A restarted learner may report fewer trained episodes for a while (it trains
        // again what its checkpoint did not hold): the newest generation's word counts.
        if latest.generation > self.latest.generation {
            self.trained_through = trained_through;
        } else {
            self.trained_through = self.trained_through.max(trained_through);
        }
        self.latest = self.latest.max(latest);
    }

    fn snapshot(&mut self, message: &[u8]) {
        let Some(s) = self.opened::<SnapshotMessage>(&self.topics.snapshot(), message) else {
            return;
        };
        let newest = self.staged.as_ref().map_or(self.running, |st| st.version);
        let snapshot = match check_snapshot(&s, newest, &self.config_hash) {
            Ok(snapshot) => snapshot,
            // The same snapshot again (a put and a query's reply), or an old one.
            Err(SnapshotRefusal::NotNewer) => return,
            Err(why) => {
                self.report.rejected_messages += 1;
                eprintln!("smoothrl fleet robot: a snapshot refused: {why}");
                return;
            }
        };
        self.latest = self.latest.max(s.version);
        self.staged = Some(Staged {
            version: s.version,
            snapshot,
            published_unix_ns: s.published_unix_ns,
        });
    }

    /// The decoded body of a message under the fleet key, or `None` (counted).
    fn opened<T: serde::de::DeserializeOwned>(&mut self, topic: &str, message: &[u8]) -> Option<T> {
        match wire::open(&self.options.key, topic, message).and_then(wire::decode::<T>) {
            Ok(v) => Some(v),
            Err(e) => {
                if self.report.rejected_messages < 10 {
                    eprintln!(
                        "smoothrl fleet robot {}: dropped a message: {e}",
                        self.options.host
                    );
                }
                self.report.rejected_messages += 1;
                None
            }
        }
    }

    fn query_snapshot(&mut self, tx: &mpsc::SyncSender<Inbound>) {
        self.last_query = Some(Instant::now());
        let tx = tx.clone();
        // The reply arrives like a put; the query itself does not wait.
        let _ = self
            .session
            .get(self.topics.snapshot())
            .timeout(Duration::from_secs(2))
            .callback(move |reply| {
                if let Ok(sample) = reply.result() {
                    let _ =
                        tx.try_send(Inbound::Snapshot(sample.payload().to_bytes().into_owned()));
                }
            })
            .wait();
    }

    /// Waits (at most `max_wait`) until the learner has trained on this host's episode
    /// `seq − 1 − max_trainer_lag`, if that one is online.
    fn pace(&mut self, seq: u64, tx: &mpsc::SyncSender<Inbound>) -> Result<(), RobotError> {
        let config = &self.options.config;
        if self.seed_phase(seq) {
            return Ok(());
        }
        let Some(owed) = seq.checked_sub(1 + u64::from(config.max_trainer_lag)) else {
            return Ok(());
        };
        if owed == 0 {
            return Ok(());
        }
        let start = Instant::now();
        loop {
            self.pump(tx)?;
            let trained = self
                .index_of
                .get(&owed)
                .is_some_and(|&i| i <= self.trained_through);
            if trained || start.elapsed() >= self.options.max_wait {
                break;
            }
            self.resend_due(false)?;
            std::thread::sleep(Duration::from_millis(5));
        }
        self.report.waited_s += start.elapsed().as_secs_f64();
        Ok(())
    }

    /// Whether episode `seq` is a seed episode (the base policy alone): while the host
    /// holds no snapshot of the learner's, and while seeding lasts, which is up to the
    /// host's own `seed_episodes`-th episode (as in `train`: a fleet of one seeds as a run
    /// does) unless the learner's replay already holds `seed_episodes` from all hosts.
    fn seeding(&self, seq: u64) -> bool {
        self.running == ActorVersion::default() || self.seed_phase(seq)
    }

    /// Whether seeding lasts at episode `seq` ([`Host::seeding`]); past it the host is
    /// paced by the learner, with or without a snapshot.
    fn seed_phase(&self, seq: u64) -> bool {
        let seeds = u64::from(self.options.config.seed_episodes);
        seq <= seeds && self.fleet_stored < seeds
    }

    fn apply_staged(&mut self, seq: u64) -> Result<(), RobotError> {
        let Some(staged) = self.staged.take() else {
            return Ok(());
        };
        if Rc::get_mut(&mut self.net).is_none() {
            self.net = Rc::new(PolicyNet::new(&self.shapes, &self.options.config));
        }
        if let Some(net) = Rc::get_mut(&mut self.net)
            && let Err(e) = net.load(&staged.snapshot)
        {
            eprintln!(
                "smoothrl fleet robot: snapshot {:?} refused: {e}",
                staged.version
            );
            self.report.rejected_messages += 1;
            return Ok(());
        }
        self.running = staged.version;
        let latency = unix_ns().saturating_sub(staged.published_unix_ns);
        self.report.applied.push(Applied {
            version: staged.version,
            latency_ms: latency as f64 * 1e-6,
            before_episode: seq,
        });
        Ok(())
    }

    fn episode(
        &mut self,
        seq: u64,
        task: &str,
        env: &mut dyn Environment,
        operator: &mut dyn Operator,
    ) -> Result<(), RobotError> {
        let config = &self.options.config;
        let index = u32::try_from(seq)
            .map_err(|_| RobotError::Invalid(format!("episode {seq} is past u32")))?;
        let mut info = training_info(env, self.options.seed, index, config.seed_episodes);
        info.phase = if self.seeding(seq) {
            EpisodePhase::Seed
        } else {
            EpisodePhase::Online
        };
        let mut actor = training_actor(&info, &self.net, config);
        let log = env.run_episode(&info, &mut actor, operator)?;
        drop(actor);
        operator.end(&info, log.outcome);
        let (transitions, interventions) =
            transitions_from_log(&log, &self.shapes, config.gamma).map_err(LearnerError::from)?;
        let episode = EpisodeMessage {
            host: self.options.host.clone(),
            seq,
            snapshot: if info.phase == EpisodePhase::Seed {
                ActorVersion::default()
            } else {
                self.running
            },
            config: self.config_hash,
            task: task.to_owned(),
            configuration: info.configuration,
            seed: info.seed,
            outcome: log.outcome,
            interventions,
            transitions,
        };
        let body = self.outbox.push(&episode)?;
        self.report.ran += 1;
        self.send(seq, &body);
        Ok(())
    }

    fn send(&mut self, seq: u64, body: &[u8]) {
        let topic = self.topics.episode(&self.options.host);
        let sealed = wire::seal(&self.options.key, &topic, body);
        // A failed put is a lost message: the resend covers it.
        let _ = self.session.put(topic, sealed).wait();
        self.last_sent.insert(seq, Instant::now());
        self.report.sent += 1;
    }

    /// Sends again every pending episode not acknowledged within `resend_every` (`all`:
    /// every pending one, as after a restart).
    fn resend_due(&mut self, all: bool) -> Result<(), RobotError> {
        let every = self.options.resend_every;
        let due = |t: Option<&Instant>| all || t.is_none_or(|t| t.elapsed() >= every);
        if !all && !self.last_sent.values().any(|t| t.elapsed() >= every) {
            return Ok(());
        }
        let (pending, damaged) = self.outbox.pending()?;
        for e in damaged {
            eprintln!(
                "smoothrl fleet robot {}: {e} (moved to outbox/refused/)",
                self.options.host
            );
        }
        for (seq, body) in pending {
            if due(self.last_sent.get(&seq)) {
                self.send(seq, &body);
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, nn};

    fn message(version: ActorVersion, config: [u8; 32]) -> (SnapshotMessage, ActorSnapshot) {
        let vs = nn::VarStore::new(Device::Cpu);
        let _ = vs.root().ones("w", &[3]);
        let snapshot = ActorSnapshot::of(&vs, version.actor_steps).expect("snapshot");
        let weights = wire::encode(&snapshot);
        let message = SnapshotMessage {
            version,
            config,
            sha256: wire::sha256(&weights),
            published_unix_ns: 0,
            weights,
        };
        (message, snapshot)
    }

    #[test]
    fn a_host_stages_only_a_newer_snapshot_of_its_configuration_with_matching_weights() {
        let v = |generation, actor_steps| ActorVersion {
            generation,
            actor_steps,
        };
        let ours = [7; 32];
        let (good, weights) = message(v(2, 5), ours);
        assert_eq!(check_snapshot(&good, v(2, 4), &ours), Ok(weights));
        // A restarted learner's (a later generation) is newer even with fewer steps.
        let (restarted, _) = message(v(3, 1), ours);
        assert!(check_snapshot(&restarted, v(2, 9), &ours).is_ok());
        for newest in [v(2, 5), v(2, 6), v(3, 0)] {
            assert_eq!(
                check_snapshot(&good, newest, &ours),
                Err(SnapshotRefusal::NotNewer)
            );
        }
        assert_eq!(
            check_snapshot(&good, v(2, 4), &[8; 32]),
            Err(SnapshotRefusal::Config)
        );
        let mut altered = good.clone();
        altered.weights[0] ^= 1;
        assert_eq!(
            check_snapshot(&altered, v(2, 4), &ours),
            Err(SnapshotRefusal::Checksum)
        );
        let mut garbage = good.clone();
        garbage.weights = vec![0xff; 4];
        garbage.sha256 = wire::sha256(&garbage.weights);
        assert_eq!(
            check_snapshot(&garbage, v(2, 4), &ours),
            Err(SnapshotRefusal::Weights)
        );
    }
}
