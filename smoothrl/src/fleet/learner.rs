//! `smoothrl fleet learner`: one learner for many robot hosts.
//!
//! * **Ingest** (its own thread): every message on the fleet's episode topic goes through
//!   [`Ingest`]: stored once in the replay (with its origin, in one transaction), then
//!   acknowledged to its host, verdict by verdict. Nothing is acknowledged before it is
//!   durable.
//! * **Training** (this thread): Algorithm 1's process 2 as in `train`
//!   (`crate::run::trainer`), on the replay's episodes in the order they were stored. After
//!   each episode's updates it publishes a versioned actor snapshot; at `--eval-at` points
//!   it evaluates the actor on its own simulator, measures the critic and checkpoints.
//!   Every `checkpoint_every` episodes it checkpoints too.
//! * **Restart** (`--resume`, after a crash or `kill -9`): the checkpoint's learner, and
//!   the replay's episodes beyond it trained again first; the generation goes up by one,
//!   so every snapshot after the restart is newer than every one before.

use super::bus;
use super::ingest::{Ingest, IngestError};
use super::wire::{
    self, AckMessage, SnapshotMessage, StatusMessage, Topics, Verdict, config_hash, unix_ns,
};
use crate::report::Report;
use crate::run::checkpoint::{RUN_STATE_FORMAT, RunState, open_learner};
use crate::run::folder::{prepare_out, remove_orphan_temps, stored_covering, write_atomically};
use crate::run::report::write_report;
use crate::run::trainer::{Trainer, TrainerProgress};
use crate::run::{
    EvalPoint, Observer, RunError, RunOptions, RunResult, TrainingEpisode, checkpoint_dir,
    evaluate, evaluate_logged, lock_folder, replay_path,
};
use host_core::Environment;
use host_learner::learner::{ActorVersion, Counters, EpisodeId, ReplayStore, Shapes};
use host_learner::net_actor::{ActorSnapshot, PolicyNet};
use protocol::auth::Key;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;
use std::rc::Rc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::watch;
use zenoh::Wait;

/// What a fleet learner needs besides its evaluation environment.
#[derive(Debug, Clone)]
pub struct LearnerOptions {
    /// The fleet's name (its topics).
    pub fleet: String,
    /// Zenoh endpoints to listen on (`tcp/HOST:PORT`).
    pub listen: Vec<String>,
    /// Zenoh endpoints to connect to.
    pub connect: Vec<String>,
    /// The fleet key ([`Key::PUBLIC`]: loopback only).
    pub key: Key,
    /// The run: `episodes` is how many stored episodes to train on before stopping, the
    /// rest as in `train`.
    pub run: RunOptions,
    /// A checkpoint every this many trained episodes, besides the evaluation points.
    pub checkpoint_every: u32,
    /// How often the learner's status goes out.
    pub status_every: Duration,
    /// The shortest time between two snapshot puts (zero: every new snapshot). A host
    /// that learns from the status of a newer one than it holds asks for it (a query), so
    /// with many hosts a cap trades snapshot latency for bandwidth.
    pub snapshot_every: Duration,
}

/// What the hosts' episodes looked like, per host.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct HostTally {
    /// Episodes stored.
    pub stored: u64,
    /// Deliveries of an episode already stored.
    pub duplicates: u64,
    /// Episodes refused for good.
    pub refused: u64,
}

/// The fleet learner's own figures (`fleet.json` beside the report).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct FleetReport {
    /// The learner's generation in this invocation.
    pub generation: u64,
    /// Per host.
    pub hosts: BTreeMap<String, HostTally>,
    /// Messages whose tag did not match (no key, another key, altered).
    pub unauthenticated: u64,
    /// Authenticated messages that did not decode.
    pub malformed: u64,
    /// Policy lag of the stored episodes, in actor steps: the learner's actor steps when
    /// the episode was stored minus those of the snapshot that ran it (episodes of an
    /// earlier generation, or run before any snapshot, are left out).
    pub lag_actor_steps: LagSummary,
    /// Episodes stored per second once training runs (from the last seed episode's
    /// storing to the last episode's, in this invocation); the seed episodes before, which
    /// the hosts run unpaced, are left out.
    pub ingested_per_s: f64,
    /// Time in updates over wall time, from the first episode trained on to the last (in
    /// this invocation; evaluations left out).
    pub learner_utilisation: f64,
    /// Snapshots published in this invocation.
    pub snapshots: u64,
    /// Bytes of the last snapshot message.
    pub snapshot_bytes: u64,
    /// Mean bytes of an episode message stored in this invocation.
    pub episode_bytes: f64,
}

/// Policy lag over the stored episodes.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LagSummary {
    /// Episodes counted.
    pub episodes: u64,
    /// Mean lag.
    pub mean: f64,
    /// Largest lag.
    pub max: u64,
}

/// What a finished fleet learner returns.
#[derive(Debug, Clone)]
pub struct LearnerSummary {
    /// The run's report (also in the run folder).
    pub report: Report,
    /// The fleet's figures (also `fleet.json`).
    pub fleet: FleetReport,
    /// The trainer's counters at the end.
    pub counters: Counters,
    /// Wall time of this invocation.
    pub wall: Duration,
}

/// The learner's generation file (`<out>/generation`).
fn next_generation(out: &Path) -> RunResult<u64> {
    let file = out.join("generation");
    let last = match std::fs::read_to_string(&file) {
        Ok(text) => text
            .trim()
            .parse::<u64>()
            .map_err(|_| RunError::Checkpoint {
                path: file.clone(),
                reason: format!("{text:?} is not a generation"),
            })?,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => 0,
        Err(source) => return Err(RunError::OutDir { path: file, source }),
    };
    let next = last.checked_add(1).ok_or_else(|| RunError::Checkpoint {
        path: file.clone(),
        reason: "the generation overflows".into(),
    })?;
    write_atomically(&file, next.to_string().as_bytes())?;
    Ok(next)
}

/// What the ingest thread and the training loop share.
#[derive(Debug, Default)]
struct Shared {
    /// Replay episodes trained on.
    trained_through: AtomicU64,
    /// Replay episodes stored.
    stored: AtomicU64,
    /// The learner's actor steps now.
    actor_steps: AtomicU64,
    /// The newest published snapshot's version and sealed message (the queryable's reply).
    latest: Mutex<(ActorVersion, Option<Arc<Vec<u8>>>)>,
    tallies: Mutex<BTreeMap<String, HostTally>>,
    unauthenticated: AtomicU64,
    malformed: AtomicU64,
    episode_bytes: AtomicU64,
    /// When each episode of this invocation was stored.
    stored_at: Mutex<Vec<Instant>>,
    stop: AtomicBool,
}

impl Shared {
    fn latest_version(&self) -> ActorVersion {
        self.latest.lock().map(|l| l.0).unwrap_or_default()
    }
}

/// Runs a fleet learner until it has trained on `options.run.episodes` stored episodes;
/// `env` runs its evaluations.
pub fn run_learner(
    options: &LearnerOptions,
    env: &mut dyn Environment,
    observer: &mut dyn Observer,
) -> RunResult<LearnerSummary> {
    crate::run::validate(&options.run)?;
    let started = Instant::now();
    let run = &options.run;
    let out = &run.out;
    prepare_out(out)?;
    let _lock = lock_folder(out)?;
    let ckpt = checkpoint_dir(out);
    remove_orphan_temps(out);
    remove_orphan_temps(&ckpt);
    let task = env.task().to_owned();
    let shapes = Shapes::s1(env.token_dims());
    let topics = Topics::new(&options.fleet).map_err(RunError::InvalidRun)?;
    let (learner, state) = open_learner(run, &task, &shapes)?;
    // The replay is a fleet store from its first byte.
    let writer = ReplayStore::open_fleet(&replay_path(out), &shapes)?;
    let config = learner.config().clone();
    let trained_from = state.as_ref().map_or(0, |s| s.trained_through);
    let mut evaluations = state
        .as_ref()
        .map_or_else(Vec::new, |s| s.evaluations.clone());
    let generation = next_generation(out)?;
    let hash = config_hash(&config);
    let stored = stored_covering(&writer, trained_from, &ckpt)?;
    let reader = ReplayStore::open_reader(&replay_path(out), &shapes)?;
    let initial = Arc::new(ActorSnapshot::of(
        learner.var_stores()[0],
        learner.counters().actor_steps,
    )?);
    let (publish, _snapshots) = watch::channel(Arc::clone(&initial));
    let (consumed, _consumed) = watch::channel(trained_from);
    let progress = Arc::new(TrainerProgress::default());
    let mut trainer = Trainer {
        consumed,
        seed_episodes: config.seed_episodes,
        learner,
        replay: reader,
        trained_through: trained_from,
        snapshot: initial,
        publish,
        progress: Arc::clone(&progress),
    };
    let run_state = |evaluations: &Vec<EvalPoint>| RunState {
        format: RUN_STATE_FORMAT,
        task: task.clone(),
        seed: run.seed(),
        trained_through: 0,
        learner_file: String::new(),
        learner_sha256: None,
        counters: Counters::default(),
        evaluations: evaluations.clone(),
        sync_updates: false,
    };
    let shared = Arc::new(Shared::default());
    shared
        .trained_through
        .store(u64::from(trained_from), Ordering::Relaxed);
    shared.stored.store(stored.len() as u64, Ordering::Relaxed);
    let session = bus::open(&options.listen, &options.connect, &options.key)
        .map_err(|e| RunError::Trainer(format!("fleet: {e}")))?;
    let zerr = |e: zenoh::Error| RunError::Trainer(format!("fleet: zenoh: {e}"));
    // Received messages wait here for the ingest thread; when it falls behind, a full queue
    // drops them (the hosts send again until acknowledged) instead of growing.
    let (inbox, received) = mpsc::sync_channel::<(String, Vec<u8>)>(256);
    let _episodes = session
        .declare_subscriber(topics.episodes())
        .callback(move |sample| {
            let topic = sample.key_expr().as_str().to_owned();
            let _ = inbox.try_send((topic, sample.payload().to_bytes().into_owned()));
        })
        .wait()
        .map_err(zerr)?;
    let replies = Arc::clone(&shared);
    let _queryable = session
        .declare_queryable(topics.snapshot())
        .callback(move |query| {
            let latest = replies.latest.lock().ok().and_then(|l| l.1.clone());
            if let Some(message) = latest {
                let _ = query
                    .reply(query.key_expr().clone(), message.as_slice())
                    .wait();
            }
        })
        .wait()
        .map_err(zerr)?;

    // Ingest thread.
    let (to_train, stored_rx) = mpsc::channel::<(EpisodeId, Option<TrainingEpisode>)>();
    let ingest = Ingest::new(writer, topics.clone(), options.key.clone(), &task, hash)
        .map_err(|e| RunError::Trainer(format!("fleet: {e}")))?;
    let ingest_thread = {
        let shared = Arc::clone(&shared);
        let session = session.clone();
        let topics = topics.clone();
        let key = options.key.clone();
        let status_every = options.status_every;
        std::thread::Builder::new()
            .name("smoothrl-ingest".into())
            .spawn(move || {
                ingest_loop(
                    ingest,
                    &received,
                    &to_train,
                    &shared,
                    &session,
                    &topics,
                    &key,
                    generation,
                    status_every,
                )
            })
            .map_err(|e| RunError::Trainer(format!("starting the ingest thread: {e}")))?
    };

    // Training: first the replay's episodes beyond the checkpoint, then what comes in.
    let mut fleet = FleetReport {
        generation,
        ..FleetReport::default()
    };
    let mut last_put: Option<Instant> = None;
    let mut publish_snapshot = |trainer: &Trainer, fleet: &mut FleetReport| -> RunResult<()> {
        let version = ActorVersion {
            generation,
            actor_steps: trainer.snapshot.actor_steps,
        };
        let weights = wire::encode(&*trainer.snapshot);
        let message = SnapshotMessage {
            version,
            config: hash,
            sha256: wire::sha256(&weights),
            published_unix_ns: unix_ns(),
            weights,
        };
        let sealed = Arc::new(wire::seal(
            &options.key,
            &topics.snapshot(),
            &wire::encode(&message),
        ));
        fleet.snapshots += 1;
        fleet.snapshot_bytes = sealed.len() as u64;
        if let Ok(mut latest) = shared.latest.lock() {
            *latest = (version, Some(Arc::clone(&sealed)));
        }
        if last_put.is_some_and(|t| t.elapsed() < options.snapshot_every) {
            // The hosts hear of it from the status and ask for it.
            return Ok(());
        }
        last_put = Some(Instant::now());
        session
            .put(topics.snapshot(), sealed.as_slice())
            .wait()
            .map_err(zerr)
    };
    publish_snapshot(&trainer, &mut fleet)?;
    // The base policy's evaluation, with the fleet already up: the hosts' seed episodes
    // are stored meanwhile.
    if evaluations.is_empty() {
        let point = evaluate(env, run.seed(), 0, None, observer)?;
        observer.evaluated(&point);
        evaluations.push(point);
        trainer.checkpoint(&ckpt, run_state(&evaluations))?;
        write_report(run, &task, &evaluations, &trainer.replay)?;
    }
    observer.start(trained_from, run.episodes);
    // Already in the replay (a restarted learner catching up): how they went is not told,
    // as in `train`.
    let mut backlog: std::collections::VecDeque<(EpisodeId, Option<TrainingEpisode>)> = stored
        [trained_from as usize..]
        .iter()
        .map(|&id| (id, None))
        .collect();
    // (first update's start, update time then, last update's end, update time then).
    let mut training: Option<(Instant, u64, Instant, u64)> = None;
    let result = (|| -> RunResult<()> {
        while trainer.trained_through < run.episodes {
            let (id, how) = match backlog.pop_front() {
                Some(next) => next,
                None => match stored_rx.recv_timeout(options.status_every) {
                    Ok(next) => next,
                    Err(mpsc::RecvTimeoutError::Timeout) => continue,
                    Err(mpsc::RecvTimeoutError::Disconnected) => {
                        return Err(RunError::Trainer("the ingest thread stopped".into()));
                    }
                },
            };
            let index = trainer.trained_through + 1;
            let before = trainer.snapshot.actor_steps;
            let (start, busy) = (
                Instant::now(),
                progress.update_nanos.load(Ordering::Relaxed),
            );
            trainer.appended(index, id)?;
            if index >= config.seed_episodes {
                let now = (
                    Instant::now(),
                    progress.update_nanos.load(Ordering::Relaxed),
                );
                let t = training.get_or_insert((start, busy, now.0, now.1));
                (t.2, t.3) = now;
            }
            shared
                .trained_through
                .store(u64::from(index), Ordering::Relaxed);
            shared
                .actor_steps
                .store(trainer.learner.counters().actor_steps, Ordering::Relaxed);
            if trainer.snapshot.actor_steps != before {
                publish_snapshot(&trainer, &mut fleet)?;
            }
            observer.episode(index, how, progress.counters());
            if run.eval_at.contains(&index) && !evaluations.iter().any(|p| p.episodes == index) {
                let mut net = PolicyNet::new(&shapes, &config);
                net.load(&trainer.snapshot)?;
                let (mut point, logs) =
                    evaluate_logged(env, run.seed(), index, Some(&Rc::new(net)), observer)?;
                observer.evaluated(&point);
                let critic = trainer.diagnose(&logs)?;
                observer.diagnosed(index, &critic);
                point.critic = critic.is_finite().then_some(critic);
                evaluations.push(point);
                trainer.checkpoint(&ckpt, run_state(&evaluations))?;
                write_report(run, &task, &evaluations, &trainer.replay)?;
            } else if options.checkpoint_every > 0 && index.is_multiple_of(options.checkpoint_every)
            {
                trainer.checkpoint(&ckpt, run_state(&evaluations))?;
            }
        }
        Ok(())
    })();
    shared.stop.store(true, Ordering::Relaxed);
    drop(_episodes);
    let _ = ingest_thread.join();
    result?;
    if trainer.trained_through == run.episodes {
        trainer.checkpoint(&ckpt, run_state(&evaluations))?;
    }
    let wall = started.elapsed();
    let report = write_report(run, &task, &evaluations, &trainer.replay)?;
    fleet.hosts = shared.tallies.lock().map(|t| t.clone()).unwrap_or_default();
    fleet.unauthenticated = shared.unauthenticated.load(Ordering::Relaxed);
    fleet.malformed = shared.malformed.load(Ordering::Relaxed);
    fleet.lag_actor_steps = lag_of(&trainer.replay)?;
    let stored_now: u64 = fleet.hosts.values().map(|t| t.stored).sum();
    if let Ok(times) = shared.stored_at.lock() {
        // This invocation's seed episodes: those before the replay's seed_episodes-th.
        let seeds = (config.seed_episodes as usize).saturating_sub(stored.len());
        let online = times.get(seeds.saturating_sub(1)..).unwrap_or(&[]);
        if let (Some(first), Some(last)) = (online.first(), online.last()) {
            let secs = last.duration_since(*first).as_secs_f64();
            if secs > 0.0 {
                fleet.ingested_per_s = (online.len() - 1) as f64 / secs;
            }
        }
    }
    if stored_now > 0 {
        fleet.episode_bytes =
            shared.episode_bytes.load(Ordering::Relaxed) as f64 / stored_now as f64;
    }
    if let Some((start, busy_then, end, busy_now)) = training {
        let secs = end.duration_since(start).as_secs_f64();
        if secs > 0.0 {
            fleet.learner_utilisation = busy_now.saturating_sub(busy_then) as f64 * 1e-9 / secs;
        }
    }
    let json = serde_json::to_vec_pretty(&fleet)
        .map_err(|e| RunError::Trainer(format!("fleet.json: {e}")))?;
    write_atomically(&out.join("fleet.json"), &json)?;
    let _ = session.close().wait();
    Ok(LearnerSummary {
        report,
        fleet,
        counters: trainer.learner.counters(),
        wall,
    })
}

/// Policy lag over the replay's episodes of known snapshot versions.
fn lag_of(replay: &ReplayStore) -> RunResult<LagSummary> {
    let mut lags = Vec::new();
    for (_, o) in replay.origins()? {
        if o.snapshot.generation == o.learner.generation && o.snapshot.generation > 0 {
            lags.push(o.learner.actor_steps.saturating_sub(o.snapshot.actor_steps));
        }
    }
    let episodes = lags.len() as u64;
    Ok(LagSummary {
        episodes,
        mean: if episodes > 0 {
            lags.iter().sum::<u64>() as f64 / episodes as f64
        } else {
            0.0
        },
        max: lags.iter().copied().max().unwrap_or(0),
    })
}

/// The ingest thread: every received message through [`Ingest`], each verdict
/// acknowledged to its host, each stored episode handed to training.
#[allow(clippy::too_many_arguments)]
fn ingest_loop(
    mut ingest: Ingest,
    received: &mpsc::Receiver<(String, Vec<u8>)>,
    to_train: &mpsc::Sender<(EpisodeId, Option<TrainingEpisode>)>,
    shared: &Shared,
    session: &zenoh::Session,
    topics: &Topics,
    key: &Key,
    generation: u64,
    status_every: Duration,
) {
    let mut last_status: Option<Instant> = None;
    while !shared.stop.load(Ordering::Relaxed) {
        if last_status.is_none_or(|t| t.elapsed() >= status_every) {
            last_status = Some(Instant::now());
            let status = StatusMessage {
                trained_through: shared.trained_through.load(Ordering::Relaxed),
                stored: ingest.stored(),
                latest: shared.latest_version(),
            };
            let sealed = wire::seal(key, &topics.status(), &wire::encode(&status));
            // Lost, the next one says the same.
            let _ = session.put(topics.status(), sealed).wait();
        }
        let Ok((topic, message)) =
            received.recv_timeout(status_every.min(Duration::from_millis(100)))
        else {
            continue;
        };
        let learner = ActorVersion {
            generation,
            actor_steps: shared.actor_steps.load(Ordering::Relaxed),
        };
        let got = match ingest.receive(&topic, &message, learner) {
            Ok(got) => got,
            Err(IngestError::Wire { host, cause }) => {
                let counter = match cause {
                    wire::WireError::Malformed(_) => &shared.malformed,
                    _ => &shared.unauthenticated,
                };
                if counter.fetch_add(1, Ordering::Relaxed) < 10 {
                    eprintln!("smoothrl fleet learner: dropped a message from {host}: {cause}");
                }
                continue;
            }
            Err(e @ IngestError::Topic(_)) => {
                shared.malformed.fetch_add(1, Ordering::Relaxed);
                eprintln!("smoothrl fleet learner: {e}");
                continue;
            }
            Err(e @ IngestError::Store(_)) => {
                // Not acknowledged: the host sends it again.
                eprintln!("smoothrl fleet learner: {e}");
                continue;
            }
        };
        if let Ok(mut tallies) = shared.tallies.lock() {
            let tally = tallies.entry(got.host.clone()).or_default();
            match &got.verdict {
                Verdict::Stored { .. } => tally.stored += 1,
                Verdict::Duplicate { .. } => tally.duplicates += 1,
                Verdict::Refused { reason } => {
                    tally.refused += 1;
                    eprintln!(
                        "smoothrl fleet learner: refused {}'s episode {}: {reason}",
                        got.host, got.seq
                    );
                }
            }
        }
        shared.stored.store(ingest.stored(), Ordering::Relaxed);
        if let Some(id) = got.stored {
            shared
                .episode_bytes
                .fetch_add(message.len() as u64, Ordering::Relaxed);
            if let Ok(mut times) = shared.stored_at.lock() {
                times.push(Instant::now());
            }
            if to_train.send((id, got.went)).is_err() {
                return;
            }
        }
        let ack = AckMessage {
            host: got.host.clone(),
            verdicts: vec![(got.seq, got.verdict)],
            trained_through: shared.trained_through.load(Ordering::Relaxed),
            stored: ingest.stored(),
            latest: shared.latest_version(),
        };
        let topic = topics.ack(&got.host);
        let sealed = wire::seal(key, &topic, &wire::encode(&ack));
        // Lost, the host sends the episode again and is told again.
        let _ = session.put(topic, sealed).wait();
    }
}
