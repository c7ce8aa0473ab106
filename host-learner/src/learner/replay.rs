//! The durable replay store: SQLite (WAL), one row per episode and one per transition,
//! tensors as little-endian `f32` blobs.
//!
//! Crash safety: [`ReplayStore::begin_episode`] writes the episode row with `complete = 0`;
//! [`ReplayStore::finish_episode`] writes all of the episode's transitions and sets
//! `complete = 1` in one transaction. A `kill -9` at any moment therefore loses at most the
//! episode in flight, and [`ReplayStore::open`] deletes such leftovers and resumes.
//!
//! One writer (the rollout process) opens with [`ReplayStore::open`]; other processes (the
//! trainer) use [`ReplayStore::open_reader`], which never discards the writer's episode in
//! flight, and pick up newly completed episodes with [`ReplayStore::refresh`].

use super::batch::Batch;
use super::config::Shapes;
use super::error::{LearnerError, Result};
use super::rng::LearnerRng;
use super::transition::Transition;
use protocol::messages::Outcome;
use rusqlite::{Connection, OptionalExtension, params};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Duration;
use tch::Device;

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS meta (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS episodes (
    id            INTEGER PRIMARY KEY AUTOINCREMENT,
    task          TEXT    NOT NULL,
    configuration INTEGER NOT NULL,
    seed          INTEGER NOT NULL,
    interventions INTEGER NOT NULL DEFAULT 0,
    outcome       TEXT,
    transitions   INTEGER NOT NULL DEFAULT 0,
    complete      INTEGER NOT NULL DEFAULT 0
);
CREATE TABLE IF NOT EXISTS transitions (
    id             INTEGER PRIMARY KEY AUTOINCREMENT,
    episode        INTEGER NOT NULL REFERENCES episodes(id),
    seq            INTEGER NOT NULL,
    frame          INTEGER NOT NULL,
    reward         REAL    NOT NULL,
    done           INTEGER NOT NULL,
    intervened     INTEGER NOT NULL,
    excluded       INTEGER NOT NULL,
    state          BLOB    NOT NULL,
    z              BLOB    NOT NULL,
    committed      BLOB    NOT NULL,
    executed       BLOB    NOT NULL,
    target         BLOB    NOT NULL,
    reference      BLOB    NOT NULL,
    next_state     BLOB    NOT NULL,
    next_z         BLOB    NOT NULL,
    next_reference BLOB    NOT NULL,
    next_committed BLOB    NOT NULL
);
CREATE INDEX IF NOT EXISTS transitions_by_episode ON transitions(episode);
";

const SELECT_TRANSITION: &str = "SELECT seq, frame, reward, done, intervened, excluded, state, z, \
     committed, executed, target, reference, next_state, next_z, next_reference, next_committed \
     FROM transitions";

/// The sizes a store was created for; reopening with others is an error.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
struct StoredLayout {
    z_dim: usize,
    state_dim: usize,
    action_dim: usize,
    budget: usize,
}

impl StoredLayout {
    fn of(shapes: &Shapes) -> Self {
        Self {
            z_dim: shapes.z_dim,
            state_dim: shapes.state_dim,
            action_dim: shapes.action_dim,
            budget: shapes.budget,
        }
    }
}

/// Who ran an episode and on what.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EpisodeMeta {
    /// Task name.
    pub task: String,
    /// Index of the initial-state configuration.
    pub configuration: u32,
    /// Seed of the episode.
    pub seed: u64,
}

/// A completed episode as stored.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EpisodeRecord {
    /// Row id.
    pub id: EpisodeId,
    /// Task, configuration and seed.
    pub meta: EpisodeMeta,
    /// Chunks intervened on.
    pub interventions: u32,
    /// How it ended.
    pub outcome: Outcome,
    /// Transitions stored for it.
    pub transitions: u64,
}

/// An episode's row id.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub struct EpisodeId(pub i64);

/// The replay store.
#[derive(Debug)]
pub struct ReplayStore {
    conn: Connection,
    path: PathBuf,
    shapes: Shapes,
    /// Row ids of trainable transitions (complete episodes, not excluded), ascending.
    eligible: Vec<i64>,
    /// The episode of each entry of `eligible` (non-decreasing: the one writer inserts an
    /// episode's transitions together, so the transitions of episodes up to any id form a
    /// prefix of `eligible`).
    eligible_episode: Vec<i64>,
    /// Highest transition id already scanned.
    scanned: i64,
}

impl ReplayStore {
    /// Opens (or creates) the store as its one writer: incomplete episodes left by a crash
    /// are discarded.
    pub fn open(path: &Path, shapes: &Shapes) -> Result<Self> {
        let mut store = Self::connect(path, shapes)?;
        let tx = store.conn.transaction()?;
        tx.execute(
            "DELETE FROM transitions WHERE episode IN (SELECT id FROM episodes WHERE complete = 0)",
            [],
        )?;
        tx.execute("DELETE FROM episodes WHERE complete = 0", [])?;
        tx.commit()?;
        store.refresh()?;
        Ok(store)
    }

    /// Opens an existing or new store to read and sample, leaving episodes in flight alone.
    pub fn open_reader(path: &Path, shapes: &Shapes) -> Result<Self> {
        let mut store = Self::connect(path, shapes)?;
        store.refresh()?;
        Ok(store)
    }

    fn connect(path: &Path, shapes: &Shapes) -> Result<Self> {
        shapes.validate()?;
        let conn = Connection::open(path)?;
        conn.busy_timeout(Duration::from_secs(10))?;
        let mode: String = conn.query_row("PRAGMA journal_mode = WAL", [], |r| r.get(0))?;
        if !mode.eq_ignore_ascii_case("wal") {
            return Err(LearnerError::Replay(format!(
                "{}: journal mode is {mode}, WAL is required",
                path.display()
            )));
        }
        // FULL: a finished episode survives power loss too, at one fsync per episode.
        conn.pragma_update(None, "synchronous", "FULL")?;
        conn.pragma_update(None, "foreign_keys", "ON")?;
        conn.execute_batch(SCHEMA)?;
        let layout = StoredLayout::of(shapes);
        let text = serde_json::to_string(&layout)
            .map_err(|e| LearnerError::Replay(format!("layout: {e}")))?;
        let stored: Option<String> = conn
            .query_row("SELECT value FROM meta WHERE key = 'layout'", [], |r| {
                r.get(0)
            })
            .optional()?;
        match stored {
            None => {
                conn.execute(
                    "INSERT OR IGNORE INTO meta (key, value) VALUES ('layout', ?1)",
                    [&text],
                )?;
            }
            Some(stored) => {
                let stored: StoredLayout = serde_json::from_str(&stored)
                    .map_err(|e| LearnerError::Replay(format!("stored layout: {e}")))?;
                if stored != layout {
                    return Err(LearnerError::Replay(format!(
                        "{} holds {stored:?}, this learner needs {layout:?}",
                        path.display()
                    )));
                }
            }
        }
        Ok(Self {
            conn,
            path: path.to_owned(),
            shapes: shapes.clone(),
            eligible: Vec::new(),
            eligible_episode: Vec::new(),
            scanned: 0,
        })
    }

    /// The database file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Starts an episode: its row exists from now on, marked incomplete.
    pub fn begin_episode(&mut self, meta: &EpisodeMeta) -> Result<EpisodeId> {
        self.conn.execute(
            "INSERT INTO episodes (task, configuration, seed) VALUES (?1, ?2, ?3)",
            params![meta.task, meta.configuration, meta.seed as i64],
        )?;
        Ok(EpisodeId(self.conn.last_insert_rowid()))
    }

    /// Stores the episode's transitions and marks it complete, in one transaction.
    pub fn finish_episode(
        &mut self,
        id: EpisodeId,
        outcome: Outcome,
        interventions: u32,
        transitions: &[Transition],
    ) -> Result<()> {
        self.finish_episode_observed(id, outcome, interventions, transitions, &mut |_| {})
    }

    /// [`ReplayStore::finish_episode`], calling `after_row` after each row is written
    /// (inside the transaction; the crash test stops the process there).
    pub(crate) fn finish_episode_observed(
        &mut self,
        id: EpisodeId,
        outcome: Outcome,
        interventions: u32,
        transitions: &[Transition],
        after_row: &mut dyn FnMut(usize),
    ) -> Result<()> {
        for t in transitions {
            t.check(&self.shapes)?;
        }
        let tx = self.conn.transaction()?;
        {
            let mut insert = tx.prepare_cached(
                "INSERT INTO transitions (episode, seq, frame, reward, done, intervened, \
                 excluded, state, z, committed, executed, target, reference, next_state, \
                 next_z, next_reference, next_committed) \
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14, ?15, ?16, ?17)",
            )?;
            for (i, t) in transitions.iter().enumerate() {
                insert.execute(params![
                    id.0,
                    t.seq,
                    t.frame,
                    f64::from(t.reward),
                    t.done,
                    t.intervened,
                    t.excluded,
                    blob(&t.state),
                    blob(&t.z),
                    blob(&t.committed),
                    blob(&t.executed),
                    blob(&t.target),
                    blob(&t.reference),
                    blob(&t.next_state),
                    blob(&t.next_z),
                    blob(&t.next_reference),
                    blob(&t.next_committed),
                ])?;
                after_row(i);
            }
        }
        let updated = tx.execute(
            "UPDATE episodes SET complete = 1, outcome = ?1, interventions = ?2, transitions = ?3 \
             WHERE id = ?4 AND complete = 0",
            params![
                outcome_name(outcome),
                interventions,
                transitions.len() as i64,
                id.0
            ],
        )?;
        if updated != 1 {
            // Dropping `tx` rolls the inserts back.
            return Err(LearnerError::Replay(format!(
                "episode {} is not an episode in flight",
                id.0
            )));
        }
        tx.commit()?;
        self.refresh()?;
        Ok(())
    }

    /// Picks up transitions of episodes completed since the last look (by any process).
    pub fn refresh(&mut self) -> Result<()> {
        let mut stmt = self.conn.prepare_cached(
            "SELECT t.id, t.excluded, t.episode FROM transitions t JOIN episodes e \
             ON t.episode = e.id WHERE e.complete = 1 AND t.id > ?1 ORDER BY t.id",
        )?;
        let rows = stmt.query_map([self.scanned], |r| {
            Ok((
                r.get::<_, i64>(0)?,
                r.get::<_, bool>(1)?,
                r.get::<_, i64>(2)?,
            ))
        })?;
        for row in rows {
            let (id, excluded, episode) = row?;
            self.scanned = self.scanned.max(id);
            if !excluded {
                self.eligible.push(id);
                self.eligible_episode.push(episode);
            }
        }
        Ok(())
    }

    /// Trainable transitions (complete episodes, not excluded).
    pub fn trainable_len(&self) -> usize {
        self.eligible.len()
    }

    /// Completed episodes in the store.
    pub fn complete_episodes(&self) -> Result<u64> {
        let count: i64 = self.conn.query_row(
            "SELECT COUNT(*) FROM episodes WHERE complete = 1",
            [],
            |r| r.get(0),
        )?;
        Ok(count as u64)
    }

    /// Every completed episode, oldest first.
    pub fn episodes(&self) -> Result<Vec<EpisodeRecord>> {
        let mut stmt = self.conn.prepare_cached(
            "SELECT id, task, configuration, seed, interventions, outcome, transitions \
             FROM episodes WHERE complete = 1 ORDER BY id",
        )?;
        let rows = stmt.query_map([], |r| {
            Ok((
                r.get::<_, i64>(0)?,
                r.get::<_, String>(1)?,
                r.get::<_, u32>(2)?,
                r.get::<_, i64>(3)?,
                r.get::<_, u32>(4)?,
                r.get::<_, Option<String>>(5)?,
                r.get::<_, i64>(6)?,
            ))
        })?;
        let mut out = Vec::new();
        for row in rows {
            let (id, task, configuration, seed, interventions, outcome, transitions) = row?;
            let outcome = outcome.as_deref().and_then(parse_outcome).ok_or_else(|| {
                LearnerError::Replay(format!("episode {id} has outcome {outcome:?}"))
            })?;
            out.push(EpisodeRecord {
                id: EpisodeId(id),
                meta: EpisodeMeta {
                    task,
                    configuration,
                    // Stored as the same 64 bits in SQLite's signed integer.
                    seed: seed as u64,
                },
                interventions,
                outcome,
                transitions: transitions as u64,
            });
        }
        Ok(out)
    }

    /// The transitions of one episode, in decision order (excluded ones included).
    pub fn episode_transitions(&self, id: EpisodeId) -> Result<Vec<Transition>> {
        let mut stmt = self.conn.prepare_cached(&format!(
            "{SELECT_TRANSITION} WHERE episode = ?1 ORDER BY seq"
        ))?;
        let rows = stmt.query_map([id.0], read_row)?;
        let mut out = Vec::new();
        for row in rows {
            let t = row?;
            t.check(&self.shapes)?;
            out.push(t);
        }
        Ok(out)
    }

    /// Trainable transitions of the complete episodes up to and including `episode` (as
    /// far as this connection has [`ReplayStore::refresh`]ed).
    pub fn trainable_len_through(&self, episode: EpisodeId) -> usize {
        self.eligible_episode.partition_point(|&e| e <= episode.0)
    }

    /// `count` trainable transitions drawn uniformly with replacement.
    pub fn sample(&self, rng: &mut LearnerRng, count: usize) -> Result<Vec<Transition>> {
        self.sample_first(rng, count, self.eligible.len())
    }

    /// `count` transitions drawn uniformly with replacement from the first `limit`
    /// trainable ones (see [`ReplayStore::trainable_len_through`]): a trainer that lags
    /// behind the writer samples exactly what the replay held when its episode was
    /// appended, whatever has been appended since.
    pub fn sample_first(
        &self,
        rng: &mut LearnerRng,
        count: usize,
        limit: usize,
    ) -> Result<Vec<Transition>> {
        let limit = limit.min(self.eligible.len());
        if limit == 0 {
            return Err(LearnerError::Replay(
                "no trainable transitions to sample".to_owned(),
            ));
        }
        let mut stmt = self
            .conn
            .prepare_cached(&format!("{SELECT_TRANSITION} WHERE id = ?1"))?;
        let mut out = Vec::with_capacity(count);
        for _ in 0..count {
            let id = self.eligible[rng.index(limit)];
            let t = stmt.query_row([id], read_row)?;
            t.check(&self.shapes)?;
            out.push(t);
        }
        Ok(out)
    }

    /// [`ReplayStore::sample`] stacked into a [`Batch`] on `device`.
    pub fn sample_batch(
        &self,
        rng: &mut LearnerRng,
        count: usize,
        device: Device,
    ) -> Result<Batch> {
        let rows = self.sample(rng, count)?;
        Batch::from_transitions(&self.shapes, &rows, device)
    }
}

fn read_row(r: &rusqlite::Row<'_>) -> rusqlite::Result<Transition> {
    Ok(Transition {
        seq: r.get(0)?,
        frame: r.get(1)?,
        reward: r.get::<_, f64>(2)? as f32,
        done: r.get(3)?,
        intervened: r.get(4)?,
        excluded: r.get(5)?,
        state: floats(r, 6)?,
        z: floats(r, 7)?,
        committed: floats(r, 8)?,
        executed: floats(r, 9)?,
        target: floats(r, 10)?,
        reference: floats(r, 11)?,
        next_state: floats(r, 12)?,
        next_z: floats(r, 13)?,
        next_reference: floats(r, 14)?,
        next_committed: floats(r, 15)?,
    })
}

fn blob(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// A blob back into floats; a length that is not a multiple of 4 is an error (a short
/// read shows up as a shape error in [`Transition::check`]).
fn floats(r: &rusqlite::Row<'_>, column: usize) -> rusqlite::Result<Vec<f32>> {
    let bytes = r.get_ref(column)?.as_blob()?;
    if bytes.len() % 4 != 0 {
        return Err(rusqlite::Error::FromSqlConversionFailure(
            column,
            rusqlite::types::Type::Blob,
            format!("blob of {} bytes is not a whole number of f32", bytes.len()).into(),
        ));
    }
    Ok(bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect())
}

fn outcome_name(outcome: Outcome) -> &'static str {
    match outcome {
        Outcome::Success => "success",
        Outcome::Failure => "failure",
        Outcome::Aborted => "aborted",
    }
}

fn parse_outcome(name: &str) -> Option<Outcome> {
    match name {
        "success" => Some(Outcome::Success),
        "failure" => Some(Outcome::Failure),
        "aborted" => Some(Outcome::Aborted),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learner::test_support::tiny_shapes;
    use std::io::{BufRead, BufReader};
    use std::process::{Command, Stdio};

    const CRASH_CHILD_ENV: &str = "SMOOTHRL_REPLAY_CRASH_CHILD";

    /// A transition whose every value encodes (episode, seq).
    fn transition(episode: u32, seq: u32, excluded: bool) -> Transition {
        let s = tiny_shapes();
        let v = |offset: f32, len: usize| -> Vec<f32> {
            (0..len)
                .map(|i| episode as f32 * 1000.0 + seq as f32 + offset + i as f32 * 0.001)
                .collect()
        };
        let d = s.action_dim;
        let n = s.budget;
        Transition {
            seq,
            frame: seq * n as u32,
            state: v(0.1, s.state_dim),
            z: v(0.2, s.z_dim),
            committed: v(0.3, n * d),
            executed: v(0.4, n * d),
            target: v(0.5, 2 * n * d),
            reference: v(0.6, 2 * n * d),
            reward: seq as f32 * 0.5,
            next_state: v(0.7, s.state_dim),
            next_z: v(0.8, s.z_dim),
            next_reference: v(0.9, 2 * n * d),
            next_committed: v(0.95, n * d),
            done: seq == 3,
            intervened: seq == 1,
            excluded,
        }
    }

    fn episode(e: u32) -> Vec<Transition> {
        (0..4).map(|k| transition(e, k, e == 1 && k == 2)).collect()
    }

    fn meta(e: u32) -> EpisodeMeta {
        EpisodeMeta {
            task: "toss".to_owned(),
            configuration: e,
            seed: u64::MAX - u64::from(e),
        }
    }

    fn write_episode(store: &mut ReplayStore, e: u32) {
        let id = store.begin_episode(&meta(e)).expect("begin");
        store
            .finish_episode(id, Outcome::Success, e, &episode(e))
            .expect("finish");
    }

    #[test]
    fn episodes_and_transitions_round_trip() {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("replay.sqlite");
        let shapes = tiny_shapes();
        {
            let mut store = ReplayStore::open(&path, &shapes).expect("open");
            write_episode(&mut store, 0);
            write_episode(&mut store, 1);
            assert_eq!(store.trainable_len(), 7, "one of episode 1 is excluded");
        }
        let store = ReplayStore::open(&path, &shapes).expect("reopen");
        let episodes = store.episodes().expect("episodes");
        assert_eq!(episodes.len(), 2);
        assert_eq!(episodes[1].meta, meta(1), "u64 seeds survive SQLite's i64");
        assert_eq!((episodes[1].interventions, episodes[1].transitions), (1, 4));
        assert_eq!(episodes[0].outcome, Outcome::Success);
        let stored = store
            .episode_transitions(episodes[1].id)
            .expect("transitions");
        assert_eq!(stored, episode(1), "every value bit-exact");
        assert_eq!(store.trainable_len(), 7);
    }

    #[test]
    fn sampling_is_seeded_uniform_and_skips_excluded_transitions() {
        let dir = tempfile::tempdir().expect("temp dir");
        let shapes = tiny_shapes();
        let mut store = ReplayStore::open(&dir.path().join("r.sqlite"), &shapes).expect("open");
        assert!(
            store.sample(&mut LearnerRng::from_seed(0), 4).is_err(),
            "empty store"
        );
        write_episode(&mut store, 0);
        write_episode(&mut store, 1);
        let draw = |seed| {
            store
                .sample(&mut LearnerRng::from_seed(seed), 400)
                .expect("sample")
        };
        let rows = draw(3);
        assert_eq!(rows, draw(3), "same seed, same batch");
        assert!(rows.iter().all(|t| !t.excluded));
        let mut counts = std::collections::BTreeMap::new();
        for t in &rows {
            *counts
                .entry((t.state[0] / 1000.0) as u32 * 10 + t.seq)
                .or_insert(0) += 1;
        }
        assert_eq!(
            counts.len(),
            7,
            "every trainable transition is drawn: {counts:?}"
        );
        assert!(
            counts.values().all(|&c| c > 25),
            "roughly uniform: {counts:?}"
        );
        let batch = store
            .sample_batch(&mut LearnerRng::from_seed(1), 5, Device::Cpu)
            .expect("batch");
        assert_eq!(batch.committed.size(), [5, 2, 2]);
        assert_eq!(batch.next_reference.size(), [5, 4, 2]);
        assert_eq!(batch.reward.size(), [5, 1]);
    }

    #[test]
    fn an_episode_never_finished_is_discarded_on_open() {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("r.sqlite");
        let shapes = tiny_shapes();
        {
            let mut store = ReplayStore::open(&path, &shapes).expect("open");
            write_episode(&mut store, 0);
            let _in_flight = store.begin_episode(&meta(1)).expect("begin");
            // A reader opening meanwhile leaves the episode in flight alone.
            let reader = ReplayStore::open_reader(&path, &shapes).expect("reader");
            assert_eq!(reader.complete_episodes().expect("count"), 1);
            let left: i64 = store
                .conn
                .query_row("SELECT COUNT(*) FROM episodes", [], |r| r.get(0))
                .expect("count");
            assert_eq!(left, 2);
            // The connection goes away without finishing the episode.
        }
        let mut store = ReplayStore::open(&path, &shapes).expect("reopen");
        let all: i64 = store
            .conn
            .query_row("SELECT COUNT(*) FROM episodes", [], |r| r.get(0))
            .expect("count");
        assert_eq!(all, 1, "the incomplete episode row is gone");
        assert_eq!(store.trainable_len(), 4);
        // The store resumes: new episodes go on after the old ones.
        write_episode(&mut store, 2);
        let ids: Vec<_> = store
            .episodes()
            .expect("episodes")
            .iter()
            .map(|e| e.meta.configuration)
            .collect();
        assert_eq!(ids, [0, 2]);
    }

    #[test]
    fn a_failed_finish_rolls_the_whole_episode_back() {
        let dir = tempfile::tempdir().expect("temp dir");
        let shapes = tiny_shapes();
        let mut store = ReplayStore::open(&dir.path().join("r.sqlite"), &shapes).expect("open");
        let id = store.begin_episode(&meta(0)).expect("begin");
        let mut bad = episode(0);
        bad[3].z.push(1.0);
        assert!(store.finish_episode(id, Outcome::Failure, 0, &bad).is_err());
        assert!(
            store
                .finish_episode(EpisodeId(id.0 + 7), Outcome::Failure, 0, &episode(0))
                .is_err(),
            "unknown episode"
        );
        let rows: i64 = store
            .conn
            .query_row("SELECT COUNT(*) FROM transitions", [], |r| r.get(0))
            .expect("count");
        assert_eq!(rows, 0);
        store
            .finish_episode(id, Outcome::Failure, 0, &episode(0))
            .expect("then it succeeds");
        assert!(
            store
                .finish_episode(id, Outcome::Failure, 0, &episode(0))
                .is_err(),
            "finished twice"
        );
        assert_eq!(store.trainable_len(), 4);
    }

    #[test]
    fn a_reader_picks_up_episodes_another_connection_completed() {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("r.sqlite");
        let shapes = tiny_shapes();
        let mut writer = ReplayStore::open(&path, &shapes).expect("writer");
        let mut reader = ReplayStore::open_reader(&path, &shapes).expect("reader");
        write_episode(&mut writer, 0);
        assert_eq!(reader.trainable_len(), 0);
        reader.refresh().expect("refresh");
        assert_eq!(reader.trainable_len(), 4);
    }

    #[test]
    fn a_store_for_other_shapes_is_refused() {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("r.sqlite");
        ReplayStore::open(&path, &tiny_shapes()).expect("create");
        let other = Shapes {
            budget: 3,
            ..tiny_shapes()
        };
        let err = ReplayStore::open(&path, &other).expect_err("other budget");
        assert!(err.to_string().contains("budget"), "{err}");
    }

    /// Child half of the SIGKILL test: does nothing unless the parent set the variable.
    #[test]
    fn crash_child_writer() {
        let Ok(path) = std::env::var(CRASH_CHILD_ENV) else {
            return;
        };
        let mut store = ReplayStore::open(Path::new(&path), &tiny_shapes()).expect("open");
        write_episode(&mut store, 0);
        write_episode(&mut store, 1);
        let id = store.begin_episode(&meta(2)).expect("begin");
        let rows = episode(2);
        store
            .finish_episode_observed(id, Outcome::Success, 0, &rows, &mut |i| {
                if i == 1 {
                    // Half the episode is written inside the open transaction: tell the
                    // parent, then wait for the kill.
                    println!("MID-EPISODE-WRITE");
                    use std::io::Write;
                    let _ = std::io::stdout().flush();
                    std::thread::sleep(Duration::from_secs(60));
                }
            })
            .expect("never reached");
    }

    #[test]
    fn sigkill_mid_write_loses_only_the_episode_in_flight() {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("r.sqlite");
        let exe = std::env::current_exe().expect("test binary");
        let mut child = Command::new(exe)
            .args([
                "learner::replay::tests::crash_child_writer",
                "--exact",
                "--nocapture",
                "--test-threads=1",
            ])
            .env(CRASH_CHILD_ENV, &path)
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect("spawn child");
        let stdout = child.stdout.take().expect("child stdout");
        let mut reached = false;
        for line in BufReader::new(stdout).lines() {
            if line.expect("line").contains("MID-EPISODE-WRITE") {
                reached = true;
                break;
            }
        }
        assert!(reached, "the child never reached the middle of the write");
        child.kill().expect("SIGKILL");
        let status = child.wait().expect("wait");
        assert!(!status.success(), "the child was killed, not finished");

        let store = ReplayStore::open(&path, &tiny_shapes()).expect("reopen after the crash");
        let episodes = store.episodes().expect("episodes");
        assert_eq!(
            episodes
                .iter()
                .map(|e| e.meta.configuration)
                .collect::<Vec<_>>(),
            [0, 1]
        );
        let rows: i64 = store
            .conn
            .query_row("SELECT COUNT(*) FROM transitions", [], |r| r.get(0))
            .expect("count");
        assert_eq!(rows, 8, "no row of the killed episode survives");
        let incomplete: i64 = store
            .conn
            .query_row(
                "SELECT COUNT(*) FROM episodes WHERE complete = 0",
                [],
                |r| r.get(0),
            )
            .expect("count");
        assert_eq!(incomplete, 0);
        assert_eq!(
            store.episode_transitions(episodes[1].id).expect("rows"),
            episode(1)
        );
    }
}
