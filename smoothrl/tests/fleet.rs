//! `smoothrl fleet` end to end on loopback: a learner and robot hosts as processes, and the
//! faults a fleet meets (a `kill -9` of the learner or of a host, a partition, duplicated
//! and reordered deliveries, a host with the wrong key). After each, the learner's replay
//! holds exactly the episodes the hosts finished (their outbox ledgers): the same ids and
//! the same content hashes, each once. Every wait has a deadline.

mod common;

use common::smoothrl;
use hil_sim::environment::SimEnvironment;
use hil_sim::host_core::{Environment, NoOperator};
use hil_sim::tasks::TaskKind;
use host_learner::learner::transition::transitions_from_log;
use host_learner::learner::{ActorVersion, ReplayStore, Shapes};
use host_learner::net_actor::NetActor;
use smoothrl::fleet::wire::{self, AckMessage, EpisodeMessage, Topics, Verdict};
use std::collections::BTreeSet;
use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, mpsc};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// Tiny networks, 3 seed episodes, two critic iterations per episode: training is quick
/// and the faults are what the tests look at.
const TINY: &str = "hidden_layers = 1\nhidden_width = 32\ncritics = 3\nbatch_size = 16\n\
                    seed_episodes = 3\ncritic_iterations_per_episode = 2\nactor_delay = 2\n";

/// No test waits longer than this for anything.
const DEADLINE: Duration = Duration::from_secs(300);

/// A port free on loopback now.
fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

fn endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

/// A member process, killed if the test ends first.
struct Member {
    child: Child,
    log: PathBuf,
}

impl Member {
    fn spawn(mut command: Command, log: PathBuf) -> Self {
        let file = std::fs::File::create(&log).expect("log");
        let child = command
            .stdout(Stdio::from(file.try_clone().expect("log")))
            .stderr(Stdio::from(file))
            .spawn()
            .expect("spawns");
        Self { child, log }
    }

    fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// Waits for the exit (within [`DEADLINE`]); whether it succeeded.
    fn wait(&mut self) -> bool {
        let start = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait().expect("wait") {
                return status.success();
            }
            assert!(start.elapsed() < DEADLINE, "still running: {}", self.log());
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    fn kill_9(&mut self) {
        // `Child::kill` is SIGKILL on Unix.
        self.child.kill().expect("kill -9");
        let _ = self.child.wait();
    }
}

impl Drop for Member {
    fn drop(&mut self) {
        if matches!(self.child.try_wait(), Ok(None)) {
            self.kill_9();
        }
    }
}

fn tiny(dir: &Path) -> PathBuf {
    let path = dir.join("tiny.toml");
    std::fs::write(&path, TINY).expect("config");
    path
}

fn keygen(path: &Path) {
    let out = smoothrl().arg("keygen").arg(path).output().expect("keygen");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn learner(dir: &Path, port: u16, episodes: u32, key: Option<&Path>, resume: bool) -> Member {
    learner_with(dir, port, episodes, key, resume, &[])
}

fn learner_with(
    dir: &Path,
    port: u16,
    episodes: u32,
    key: Option<&Path>,
    resume: bool,
    extra: &[&str],
) -> Member {
    let mut cmd = smoothrl();
    let n = episodes.to_string();
    cmd.args([
        "fleet",
        "learner",
        "--task",
        "toss",
        "--seed",
        "0",
        "--episodes",
        &n,
    ])
    .args([
        "--eval-at",
        &n,
        "--checkpoint-every",
        "2",
        "--listen",
        &endpoint(port),
    ])
    .arg("--config")
    .arg(tiny(dir))
    .arg("--out")
    .arg(dir.join("learner"));
    if let Some(key) = key {
        cmd.arg("--key").arg(key);
    }
    if resume {
        cmd.arg("--resume");
    }
    cmd.args(extra);
    let log = dir.join(if resume {
        "learner-2.log"
    } else {
        "learner.log"
    });
    Member::spawn(cmd, log)
}

fn robot(
    dir: &Path,
    host: &str,
    seed: u64,
    port: u16,
    episodes: u64,
    key: Option<&Path>,
) -> Member {
    let mut cmd = smoothrl();
    cmd.args(["fleet", "robot", "--task", "toss", "--host", host])
        .args([
            "--seed",
            &seed.to_string(),
            "--episodes",
            &episodes.to_string(),
        ])
        .args(["--connect", &endpoint(port), "--resend-ms", "300"])
        .args(["--max-wait-s", "2", "--drain-s", "60", "--config"])
        .arg(tiny(dir))
        .arg("--out")
        .arg(dir.join(host));
    if let Some(key) = key {
        cmd.arg("--key").arg(key);
    }
    let n = std::fs::read_dir(dir).map_or(0, |d| d.count());
    Member::spawn(cmd, dir.join(format!("{host}-{n}.log")))
}

/// What a host finished: its outbox ledger, `(host, seq, content hash)`.
fn finished(dir: &Path, host: &str) -> BTreeSet<(String, u64, String)> {
    let text = std::fs::read_to_string(dir.join(host).join("outbox/ledger")).unwrap_or_default();
    text.lines()
        .filter_map(|l| l.split_once(' '))
        .map(|(seq, hash)| (host.to_owned(), seq.parse().expect("seq"), hash.to_owned()))
        .collect()
}

/// What the learner stored: `(host, seq, content hash)` of every replay episode, and
/// how many there are.
fn stored(dir: &Path) -> (BTreeSet<(String, u64, String)>, usize) {
    let replay = ReplayStore::open_read_only(&dir.join("learner/replay.sqlite")).expect("replay");
    let origins = replay.origins().expect("origins");
    let episodes = replay.episodes().expect("episodes").len();
    assert_eq!(origins.len(), episodes, "every episode has its origin");
    let set = origins
        .iter()
        .map(|(_, o)| {
            (
                o.host.clone(),
                o.seq,
                smoothrl::fleet::wire::hex(&o.content),
            )
        })
        .collect();
    (set, episodes)
}

fn fleet_json(dir: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join("learner/fleet.json")).expect("fleet.json");
    serde_json::from_str(&text).expect("json")
}

fn trained_through(dir: &Path) -> u64 {
    std::fs::read_to_string(dir.join("learner/checkpoint/run.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|v| v["trained_through"].as_u64())
        .unwrap_or(0)
}

fn wait_until(what: &str, mut done: impl FnMut() -> bool) {
    let start = Instant::now();
    while !done() {
        assert!(start.elapsed() < DEADLINE, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Exactly the episodes the hosts finished, each once, with their content hashes.
fn assert_exactly_once(dir: &Path, hosts: &[&str]) {
    let want: BTreeSet<_> = hosts.iter().flat_map(|h| finished(dir, h)).collect();
    let (got, count) = stored(dir);
    assert_eq!(count, want.len(), "no episode twice");
    assert_eq!(got, want, "the same ids and content hashes");
}

#[test]
fn a_learner_killed_mid_run_resumes_and_nothing_is_lost_or_trained_twice() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = dir.path();
    let port = free_port();
    let mut first = learner(d, port, 12, None, false);
    let mut host = robot(d, "arm-a", 1, port, 12, None);
    wait_until("a checkpoint past the seed episodes", || {
        trained_through(d) >= 4
    });
    first.kill_9();
    let at_kill = trained_through(d);
    // The host goes on into its outbox while the learner is down.
    let ledger_at_kill = finished(d, "arm-a").len();
    std::thread::sleep(Duration::from_secs(3));
    let mut second = learner(d, port, 12, None, true);
    assert!(second.wait(), "{}", second.log());
    assert!(host.wait(), "{}", host.log());
    assert!(
        finished(d, "arm-a").len() > ledger_at_kill,
        "the host ran on"
    );
    assert_exactly_once(d, &["arm-a"]);
    assert_eq!(finished(d, "arm-a").len(), 12);
    // Training went on from the checkpoint, in a new generation, to the end.
    assert!((4..12).contains(&at_kill), "{at_kill}");
    assert_eq!(trained_through(d), 12);
    assert_eq!(fleet_json(d)["generation"], 2);
}

#[test]
fn a_host_killed_mid_run_restarts_from_its_outbox() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = dir.path();
    let port = free_port();
    // Snapshots are put once an hour at most: after the first, the host gets every newer
    // one by asking for it when the learner's status tells it of one.
    let mut learner = learner_with(
        d,
        port,
        10,
        None,
        false,
        &["--snapshot-every-ms", "3600000"],
    );
    let mut host = robot(d, "arm-b", 2, port, 10, None);
    wait_until("online episodes", || finished(d, "arm-b").len() >= 5);
    host.kill_9();
    let mut again = robot(d, "arm-b", 2, port, 10, None);
    assert!(again.wait(), "{}", again.log());
    assert!(learner.wait(), "{}", learner.log());
    assert_exactly_once(d, &["arm-b"]);
    assert_eq!(finished(d, "arm-b").len(), 10);
    let host: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(d.join("arm-b/host.json")).expect("host.json"),
    )
    .expect("json");
    let applied: Vec<u64> = host["applied"]
        .as_array()
        .expect("applied")
        .iter()
        .filter_map(|a| a["version"]["actor_steps"].as_u64())
        .collect();
    assert!(applied.len() >= 2, "{host}");
    assert!(
        applied.windows(2).all(|w| w[0] < w[1]),
        "only newer ones: {applied:?}"
    );
    // Every online episode records the snapshot that ran it, and the report its lag.
    let replay = ReplayStore::open_read_only(&d.join("learner/replay.sqlite")).expect("replay");
    let run_by_snapshot = replay
        .origins()
        .expect("origins")
        .iter()
        .filter(|(_, o)| o.snapshot.generation == 1)
        .count();
    assert!(run_by_snapshot >= 5, "{run_by_snapshot}");
    assert!(fleet_json(d)["lag_actor_steps"]["episodes"].as_u64() >= Some(5));
    assert_eq!(
        fleet_json(d)["snapshots"].as_u64().map(|n| n > 2),
        Some(true)
    );
}

/// A TCP relay the test can cut: while partitioned, every connection through it is
/// closed and new ones are refused.
struct Relay {
    port: u16,
    cut: Arc<AtomicBool>,
    open: Arc<Mutex<Vec<TcpStream>>>,
}

impl Relay {
    fn start(to: u16) -> Self {
        let listener = TcpListener::bind("127.0.0.1:0").expect("bind");
        let port = listener.local_addr().expect("addr").port();
        let cut = Arc::new(AtomicBool::new(false));
        let open: Arc<Mutex<Vec<TcpStream>>> = Arc::default();
        let (c, o) = (Arc::clone(&cut), Arc::clone(&open));
        std::thread::spawn(move || {
            for inbound in listener.incoming() {
                let Ok(inbound) = inbound else { continue };
                if c.load(Ordering::SeqCst) {
                    drop(inbound);
                    continue;
                }
                let Ok(outbound) = TcpStream::connect(("127.0.0.1", to)) else {
                    continue;
                };
                for s in [&inbound, &outbound] {
                    if let (Ok(s), Ok(mut open)) = (s.try_clone(), o.lock()) {
                        open.push(s);
                    }
                }
                for (mut from, mut into) in [
                    (inbound.try_clone(), outbound.try_clone()),
                    (outbound.try_clone(), inbound.try_clone()),
                ]
                .into_iter()
                .filter_map(|(a, b)| Some((a.ok()?, b.ok()?)))
                {
                    std::thread::spawn(move || {
                        let mut buf = [0u8; 65536];
                        while let Ok(n) = from.read(&mut buf) {
                            if n == 0 || into.write_all(&buf[..n]).is_err() {
                                break;
                            }
                        }
                        let _ = into.shutdown(std::net::Shutdown::Both);
                    });
                }
            }
        });
        Self { port, cut, open }
    }

    fn partition(&self, on: bool) {
        self.cut.store(on, Ordering::SeqCst);
        if on && let Ok(mut open) = self.open.lock() {
            for s in open.drain(..) {
                let _ = s.shutdown(std::net::Shutdown::Both);
            }
        }
    }
}

#[test]
fn a_partitioned_host_delivers_everything_once_the_partition_heals() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = dir.path();
    let port = free_port();
    let relay = Relay::start(port);
    let mut learner = learner(d, port, 14, None, false);
    let mut host = robot(d, "arm-c", 3, relay.port, 14, None);
    wait_until("episodes stored", || trained_through(d) >= 4);
    // Cut for 6 s: the host runs on (its pacing gives up after 2 s) into its outbox.
    relay.partition(true);
    let before = finished(d, "arm-c").len();
    let cut_at = Instant::now();
    let mut pending_max = 0;
    while cut_at.elapsed() < Duration::from_secs(6) {
        let pending = std::fs::read_dir(d.join("arm-c/outbox"))
            .map(|r| {
                r.filter(|e| {
                    e.as_ref()
                        .is_ok_and(|e| e.file_name().to_string_lossy().ends_with(".episode"))
                })
                .count()
            })
            .unwrap_or(0);
        pending_max = pending_max.max(pending);
        std::thread::sleep(Duration::from_millis(100));
    }
    let during = finished(d, "arm-c").len() - before;
    relay.partition(false);
    assert!(host.wait(), "{}", host.log());
    assert!(learner.wait(), "{}", learner.log());
    assert!(
        during >= 1,
        "episodes finished during the partition: {during}"
    );
    assert!(pending_max >= 1, "they waited in the outbox");
    assert_exactly_once(d, &["arm-c"]);
    assert_eq!(finished(d, "arm-c").len(), 14);
}

#[test]
fn a_host_with_the_wrong_key_stores_nothing_and_applies_no_snapshot() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = dir.path();
    let (good, bad) = (d.join("fleet.key"), d.join("other.key"));
    keygen(&good);
    keygen(&bad);
    let port = free_port();
    let mut learner = learner(d, port, 8, Some(&good), false);
    let mut member = robot(d, "arm-d", 4, port, 8, Some(&good));
    let mut intruder = {
        let mut cmd = smoothrl();
        cmd.args([
            "fleet", "robot", "--task", "toss", "--host", "arm-x", "--seed", "5",
        ])
        .args([
            "--episodes",
            "6",
            "--connect",
            &endpoint(port),
            "--resend-ms",
            "300",
        ])
        .args(["--max-wait-s", "1", "--drain-s", "30", "--config"])
        .arg(tiny(d))
        .arg("--out")
        .arg(d.join("arm-x"))
        .arg("--key")
        .arg(&bad);
        Member::spawn(cmd, d.join("arm-x.log"))
    };
    assert!(member.wait(), "{}", member.log());
    assert!(learner.wait(), "{}", learner.log());
    assert!(
        !intruder.wait(),
        "the intruder's episodes stay unacknowledged"
    );
    assert!(
        intruder.log().contains("not acknowledged"),
        "{}",
        intruder.log()
    );
    assert_exactly_once(d, &["arm-d"]);
    let fleet = fleet_json(d);
    assert!(fleet["hosts"].get("arm-x").is_none(), "{fleet}");
    // Its session is refused before any message (the key's session password); the tag on
    // every message is the second layer (`fleet::ingest`'s tests).
    assert_eq!(fleet["unauthenticated"], 0, "{fleet}");
    let host: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(d.join("arm-x/host.json")).expect("host.json"),
    )
    .expect("json");
    assert_eq!(host["applied"].as_array().map(Vec::len), Some(0), "{host}");
    assert_eq!(host["pending"], 6);
    assert_eq!(host["rejected_messages"], 0, "nothing reached it: {host}");
    // And without any key, an endpoint beyond loopback is refused outright.
    let out = smoothrl()
        .args([
            "fleet",
            "learner",
            "--task",
            "toss",
            "--listen",
            "tcp/0.0.0.0:7",
        ])
        .arg("--out")
        .arg(d.join("open"))
        .output()
        .expect("runs");
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("not loopback"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Three episodes of the simulated toss task, as a host would send them.
fn episodes(config: &host_learner::learner::ValidConfig) -> Vec<EpisodeMessage> {
    let mut env = SimEnvironment::new(TaskKind::Toss);
    let shapes = Shapes::s1(env.token_dims());
    (1..=3)
        .map(|seq| {
            let info = env.training_episode(9, seq as u32);
            let log = env
                .run_episode(&info, &mut NetActor::new(None, None), &mut NoOperator)
                .expect("episode");
            let (transitions, interventions) =
                transitions_from_log(&log, &shapes, config.gamma).expect("transitions");
            EpisodeMessage {
                host: "replayer".into(),
                seq,
                snapshot: ActorVersion::default(),
                config: wire::config_hash(config),
                task: "toss".into(),
                configuration: info.configuration,
                seed: info.seed,
                outcome: log.outcome,
                interventions,
                transitions,
            }
        })
        .collect()
}

#[test]
fn duplicated_and_reordered_deliveries_over_the_network_are_stored_once() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = dir.path();
    let port = free_port();
    let mut learner = learner(d, port, 3, None, false);
    let mut config = smoothrl::cli::load_run_config(&tiny(d))
        .expect("config")
        .learner;
    config.seed = 9;
    let config = config.validate().expect("valid");
    let messages = episodes(&config);
    let session = smoothrl::fleet::bus::open(&[], &[endpoint(port)], &protocol::auth::Key::PUBLIC)
        .expect("session");
    let topics = Topics::new("smoothrl").expect("fleet");
    let (tx, acks) = mpsc::channel::<AckMessage>();
    let ack_topic = topics.ack("replayer");
    let _subscriber = session
        .declare_subscriber(ack_topic.clone())
        .callback(move |sample| {
            let bytes = sample.payload().to_bytes();
            let key = protocol::auth::Key::PUBLIC;
            if let Ok(ack) = wire::open(&key, &ack_topic, &bytes).and_then(wire::decode) {
                let _ = tx.send(ack);
            }
        })
        .wait()
        .expect("subscriber");
    // Out of order (2, 1, 3) with repeats of 2 and 1, each sent until its verdict comes.
    let mut verdicts = Vec::new();
    for seq in [2u64, 1, 2, 1, 3] {
        let m = &messages[seq as usize - 1];
        let topic = topics.episode("replayer");
        let sealed = wire::seal(&protocol::auth::Key::PUBLIC, &topic, &wire::encode(m));
        let start = Instant::now();
        let verdict = loop {
            session
                .put(topic.clone(), sealed.clone())
                .wait()
                .expect("put");
            if let Ok(ack) = acks.recv_timeout(Duration::from_millis(500))
                && let Some((s, v)) = ack.verdicts.into_iter().next()
                && s == seq
            {
                break v;
            }
            assert!(start.elapsed() < DEADLINE, "no verdict: {}", learner.log());
        };
        verdicts.push(verdict);
    }
    // A first verdict may have been a re-send's: a stored episode comes back as a
    // duplicate of itself. What counts: the replay indices, and nothing stored twice.
    let index = |v: &Verdict| match v {
        Verdict::Stored { index } | Verdict::Duplicate { index } => *index,
        Verdict::Refused { reason } => panic!("refused: {reason}"),
    };
    assert_eq!(
        verdicts.iter().map(index).collect::<Vec<_>>(),
        [1, 2, 1, 2, 3]
    );
    assert!(matches!(verdicts[2], Verdict::Duplicate { .. }));
    assert!(matches!(verdicts[3], Verdict::Duplicate { .. }));
    assert!(learner.wait(), "{}", learner.log());
    let (got, count) = stored(d);
    assert_eq!(count, 3);
    let want: BTreeSet<_> = messages
        .iter()
        .map(|m| {
            let hash = wire::sha256(&wire::encode(m));
            (
                "replayer".to_owned(),
                m.seq,
                smoothrl::fleet::wire::hex(&hash),
            )
        })
        .collect();
    assert_eq!(got, want);
    let order: Vec<u64> = ReplayStore::open_read_only(&d.join("learner/replay.sqlite"))
        .expect("replay")
        .origins()
        .expect("origins")
        .iter()
        .map(|(_, o)| o.seq)
        .collect();
    assert_eq!(order, [2, 1, 3], "stored in the order they first arrived");
    let _ = session.close().wait();
}
