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
//!
//! Damage: SQLite's integrity check finds damaged pages and b-trees; the checksums
//! (`replay/digest.rs`: a SHA-256 per transition row over all its values, one per episode
//! over its row and its rows' digests in order, the schema's in `meta`) find a changed
//! value in a well-formed row. The writer runs both when it opens the store (`PRAGMA
//! integrity_check`; [`ReplayStore::open_with`] with [`Integrity::Quick`] runs the cheaper
//! `quick_check`), before it discards or writes anything: a store that fails is
//! [`LearnerError::ReplayDamaged`] (pages) or [`LearnerError::ReplayContent`] (a value,
//! naming the episode) and is never appended to. [`check_store`] reports what is wrong
//! with a store (or its counts) without changing it.
//!
//! A store written before the checksums (no `format` in `meta`) is refused by the writer
//! ([`LearnerError::ReplayUnverifiable`]) and reported by [`check_store`] as unprovable;
//! [`ReplayStore::open_read_only`] (the exports) still reads it.

mod digest;

pub use digest::{Mismatch, Place};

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
    complete      INTEGER NOT NULL DEFAULT 0,
    digest        BLOB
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
    next_committed BLOB    NOT NULL,
    digest         BLOB    NOT NULL
);
CREATE INDEX IF NOT EXISTS transitions_by_episode ON transitions(episode);
";

/// A fleet learner's store also records where each episode came from: the robot host and
/// its sequence number (unique together: an episode is ingested at most once), the
/// SHA-256 of the episode as the host sent it, and the actor snapshot that ran it. Written
/// in the episode's own transaction, so a stored episode always has its origin. Created
/// with the store (its schema digest covers it); a plain store is never given it later.
const ORIGINS_SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS origins (
    episode             INTEGER PRIMARY KEY REFERENCES episodes(id),
    host                TEXT    NOT NULL,
    seq                 INTEGER NOT NULL,
    content             BLOB    NOT NULL,
    snapshot_generation INTEGER NOT NULL,
    snapshot_steps      INTEGER NOT NULL,
    learner_generation  INTEGER NOT NULL,
    learner_steps       INTEGER NOT NULL,
    UNIQUE (host, seq)
);
";

/// A version of the actor: the learner's generation (one per start of a fleet learner)
/// and its actor steps in it. Ordered generation first, so that a restarted learner's
/// snapshots are newer than any before its restart.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default, Serialize, Deserialize,
)]
pub struct ActorVersion {
    /// Starts of the learner so far (0: the untrained initial actor, before any learner).
    pub generation: u64,
    /// Actor steps the weights have seen.
    pub actor_steps: u64,
}

/// Where a fleet learner's episode came from ([`ReplayStore::finish_episode_from`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Origin {
    /// The robot host's id.
    pub host: String,
    /// The host's sequence number of the episode (from 1).
    pub seq: u64,
    /// SHA-256 of the episode as the host sent it.
    pub content: [u8; 32],
    /// The actor snapshot the host ran it with.
    pub snapshot: ActorVersion,
    /// The learner's actor when it stored the episode: the episode's policy lag is the
    /// difference in actor steps.
    pub learner: ActorVersion,
}

const SELECT_TRANSITION_WITH_ID: &str = "SELECT id, seq, frame, reward, done, intervened, \
     excluded, state, z, committed, executed, target, reference, next_state, next_z, \
     next_reference, next_committed FROM transitions";

const SELECT_TRANSITION: &str = "SELECT seq, frame, reward, done, intervened, excluded, state, z, \
     committed, executed, target, reference, next_state, next_z, next_reference, next_committed \
     FROM transitions";

/// The sizes a store was created for; reopening with others is an error.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
struct StoredLayout {
    z_dim: usize,
    state_dim: usize,
    action_dim: usize,
    /// `n` ([`Shapes::region_frames`]), stored under its earlier name.
    #[serde(rename = "budget")]
    region_frames: usize,
}

impl StoredLayout {
    fn of(shapes: &Shapes) -> Self {
        Self {
            z_dim: shapes.z_dim,
            state_dim: shapes.state_dim,
            action_dim: shapes.action_dim,
            region_frames: shapes.region_frames,
        }
    }

    /// The stored sizes as [`Shapes`]. The store does not record which action dims are
    /// trainable: these shapes list every dim (only the sizes matter to reading rows).
    fn shapes(&self) -> Shapes {
        Shapes {
            z_dim: self.z_dim,
            state_dim: self.state_dim,
            action_dim: self.action_dim,
            region_frames: self.region_frames,
            trainable_dims: (0..self.action_dim).collect(),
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

/// How thoroughly [`ReplayStore::open_with`] checks the database before using it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Integrity {
    /// `PRAGMA quick_check`: every page and b-tree, not index contents (linear in size).
    #[default]
    Quick,
    /// `PRAGMA integrity_check`: also that every index matches its table (slower).
    Full,
}

impl Integrity {
    fn pragma(self) -> &'static str {
        match self {
            Self::Quick => "PRAGMA quick_check(20)",
            Self::Full => "PRAGMA integrity_check(20)",
        }
    }
}

/// What [`check_store`] found in a replay store.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct StoreCheck {
    /// Completed episodes.
    pub complete_episodes: u64,
    /// Episodes in flight when a writer stopped (discarded by the next writer).
    pub incomplete_episodes: u64,
    /// Transitions of completed episodes.
    pub transitions: u64,
    /// Of those, trainable ones (not excluded).
    pub trainable: u64,
    /// What is wrong (empty: nothing).
    pub problems: Vec<String>,
}

/// Whether an SQLite error means the file is damaged or not a database.
fn is_damage(e: &rusqlite::Error) -> bool {
    matches!(
        e.sqlite_error_code(),
        Some(rusqlite::ErrorCode::DatabaseCorrupt | rusqlite::ErrorCode::NotADatabase)
    )
}

/// `e` as [`LearnerError::ReplayDamaged`] where SQLite says the file is damaged.
fn damage(path: &Path, e: LearnerError) -> LearnerError {
    match e {
        LearnerError::Sqlite(e) if is_damage(&e) => LearnerError::ReplayDamaged {
            path: path.to_owned(),
            report: e.to_string(),
        },
        e => e,
    }
}

/// Runs `integrity` on `conn`: `Ok(())` when SQLite answers `ok`, else the damage.
fn integrity(conn: &Connection, path: &Path, integrity: Integrity) -> Result<()> {
    let damaged = |report: String| LearnerError::ReplayDamaged {
        path: path.to_owned(),
        report,
    };
    let lines = (|| -> rusqlite::Result<Vec<String>> {
        let mut stmt = conn.prepare(integrity.pragma())?;
        let rows = stmt.query_map([], |r| r.get::<_, String>(0))?;
        rows.collect()
    })();
    match lines {
        Ok(lines) if lines.len() == 1 && lines[0] == "ok" => Ok(()),
        Ok(lines) => Err(damaged(lines.join("; "))),
        Err(e) if is_damage(&e) => Err(damaged(e.to_string())),
        Err(e) => Err(e.into()),
    }
}

/// Whether the store carries checksums (format 2, its schema as recorded): `Ok(false)`
/// for a store written before them, an error for an unknown format or a schema that is
/// not the recorded one.
fn stored_format(conn: &Connection, path: &Path) -> Result<bool> {
    let meta = |key: &str| -> rusqlite::Result<Option<String>> {
        conn.query_row("SELECT value FROM meta WHERE key = ?1", [key], |r| r.get(0))
            .optional()
    };
    match meta("format")?.as_deref() {
        None => return Ok(false),
        Some(digest::FORMAT) => {}
        Some(other) => {
            return Err(LearnerError::Replay(format!(
                "{}: store format {other:?}, this build reads {:?}",
                path.display(),
                digest::FORMAT
            )));
        }
    }
    if meta("schema")? != Some(digest::schema_digest(conn)?) {
        return Err(LearnerError::ReplayContent {
            path: path.to_owned(),
            place: Place::Store,
            report: "its schema does not match the recorded checksum".to_owned(),
        });
    }
    Ok(true)
}

/// Every checksum of the store at `path` (format 2) recomputed ([`digest::verify`]): the
/// first mismatch as [`LearnerError::ReplayContent`].
fn verify_contents(conn: &Connection, path: &Path) -> Result<()> {
    match digest::verify(conn, 1)?.into_iter().next() {
        None => Ok(()),
        Some(m) => Err(LearnerError::ReplayContent {
            path: path.to_owned(),
            place: m.place,
            report: m.what,
        }),
    }
}

/// Opens `path` read-only, leaving its folder as it was: a read-only SQLite connection to a
/// WAL store creates `-wal` and `-shm` files it cannot remove when it closes. Where no
/// `-wal` file is there, no writer is connected and none left committed pages behind, so
/// the main file holds every committed episode: SQLite is told the file is immutable and
/// makes no side files. Where one is, the writer's files are read through as they are. (A
/// writer that starts during the read appends to a `-wal` of its own; the main file only
/// changes at a checkpoint, after about a thousand pages.)
fn open_leaving_no_side_files(path: &Path) -> rusqlite::Result<Connection> {
    use rusqlite::OpenFlags;
    let mut wal = path.as_os_str().to_owned();
    wal.push("-wal");
    if Path::new(&wal).exists() {
        return Connection::open_with_flags(path, OpenFlags::SQLITE_OPEN_READ_ONLY);
    }
    Connection::open_with_flags(
        format!("file:{}?immutable=1", uri_path(path)),
        OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_URI,
    )
}

/// `path` for a `file:` URI: every byte but unreserved ones and `/` percent-encoded, so
/// that `?`, `#`, `%` and non-UTF-8 names reach SQLite as the file's name.
fn uri_path(path: &Path) -> String {
    use std::fmt::Write as _;
    use std::os::unix::ffi::OsStrExt as _;
    let absolute = std::path::absolute(path).unwrap_or_else(|_| path.to_owned());
    let mut uri = String::new();
    for &byte in absolute.as_os_str().as_bytes() {
        if byte.is_ascii_alphanumeric() || b"/-._~".contains(&byte) {
            uri.push(char::from(byte));
        } else {
            let _ = write!(uri, "%{byte:02X}");
        }
    }
    uri
}

/// Checks the replay store at `path` without changing it: SQLite's integrity check
/// (`full`: `integrity_check`, else `quick_check`), the stored layout, each completed
/// episode's transition count, and every transition's sizes and finiteness. A damaged
/// database is [`LearnerError::ReplayDamaged`]; problems with the rows are listed in the
/// result.
pub fn check_store(path: &Path, full: bool) -> Result<StoreCheck> {
    if !path.is_file() {
        return Err(LearnerError::Replay(format!(
            "{}: no replay store there",
            path.display()
        )));
    }
    let conn = open_leaving_no_side_files(path)?;
    conn.busy_timeout(Duration::from_secs(10))?;
    let level = if full {
        Integrity::Full
    } else {
        Integrity::Quick
    };
    integrity(&conn, path, level)?;
    let damaged = |e: rusqlite::Error| {
        if is_damage(&e) {
            LearnerError::ReplayDamaged {
                path: path.to_owned(),
                report: e.to_string(),
            }
        } else {
            e.into()
        }
    };
    let mut out = StoreCheck::default();
    let layout: Option<String> = conn
        .query_row("SELECT value FROM meta WHERE key = 'layout'", [], |r| {
            r.get(0)
        })
        .optional()
        .map_err(damaged)?;
    let Some(layout) = layout else {
        out.problems.push("no stored layout".to_owned());
        return Ok(out);
    };
    let layout: StoredLayout = match serde_json::from_str(&layout) {
        Ok(l) => l,
        Err(e) => {
            out.problems.push(format!("stored layout: {e}"));
            return Ok(out);
        }
    };
    // Only the sizes matter to a transition's check.
    let shapes = layout.shapes();
    if let Err(e) = shapes.validate() {
        out.problems.push(format!("stored layout: {e}"));
        return Ok(out);
    }
    match stored_format(&conn, path) {
        Ok(true) => {
            for m in digest::verify(&conn, 20).map_err(damaged)? {
                out.problems.push(format!("{}: {}", m.place, m.what));
            }
        }
        Ok(false) => out.problems.push(
            "written without checksums (an earlier format): its contents cannot be proven"
                .to_owned(),
        ),
        Err(LearnerError::Sqlite(e)) => return Err(damaged(e)),
        Err(e) => out.problems.push(e.to_string()),
    }
    let count = |sql: &str| -> Result<u64> {
        let n: i64 = conn.query_row(sql, [], |r| r.get(0)).map_err(damaged)?;
        Ok(u64::try_from(n).unwrap_or(0))
    };
    out.complete_episodes = count("SELECT COUNT(*) FROM episodes WHERE complete = 1")?;
    out.incomplete_episodes = count("SELECT COUNT(*) FROM episodes WHERE complete = 0")?;
    let mut stmt = conn
        .prepare(
            "SELECT e.id, e.transitions, COUNT(t.id) FROM episodes e LEFT JOIN transitions t \
             ON t.episode = e.id WHERE e.complete = 1 GROUP BY e.id ORDER BY e.id",
        )
        .map_err(damaged)?;
    let rows = stmt
        .query_map([], |r| {
            Ok((
                r.get::<_, i64>(0)?,
                r.get::<_, i64>(1)?,
                r.get::<_, i64>(2)?,
            ))
        })
        .map_err(damaged)?;
    for row in rows {
        let (id, recorded, stored) = row.map_err(damaged)?;
        if recorded != stored {
            out.problems.push(format!(
                "episode {id} records {recorded} transitions, {stored} are stored"
            ));
        }
    }
    let mut stmt = conn
        .prepare(&format!(
            "{SELECT_TRANSITION_WITH_ID} WHERE episode IN (SELECT id FROM episodes WHERE complete = 1) ORDER BY id"
        ))
        .map_err(damaged)?;
    let mut rows = stmt.query([]).map_err(damaged)?;
    while let Some(r) = rows.next().map_err(damaged)? {
        let id: i64 = r.get(0).map_err(damaged)?;
        out.transitions += 1;
        match read_row_at(r, 1) {
            Ok(t) => {
                if let Err(e) = t.check(&shapes) {
                    out.problems.push(format!("transition row {id}: {e}"));
                } else if !t.excluded {
                    out.trainable += 1;
                }
            }
            Err(e) => out.problems.push(format!("transition row {id}: {e}")),
        }
        if out.problems.len() >= 20 {
            out.problems.push("(stopped after 20 problems)".to_owned());
            break;
        }
    }
    Ok(out)
}

/// An episode's row id.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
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
    /// The intervened among `eligible`, with their episodes, in the same order: what
    /// [`ReplayStore::sample_symmetric`] draws its intervened share from.
    eligible_intervened: Vec<i64>,
    /// The episode of each entry of `eligible_intervened`.
    eligible_intervened_episode: Vec<i64>,
    /// Highest transition id already scanned.
    scanned: i64,
}

impl ReplayStore {
    /// Opens (or creates) the store as its one writer: incomplete episodes left by a crash
    /// are discarded. An existing store is first checked with `PRAGMA integrity_check` and
    /// its checksums, before anything is discarded or written.
    pub fn open(path: &Path, shapes: &Shapes) -> Result<Self> {
        Self::open_with(path, shapes, Integrity::Full)
    }

    /// [`ReplayStore::open`] with the given integrity check: a store that fails it is
    /// [`LearnerError::ReplayDamaged`] and nothing is written to it.
    pub fn open_with(path: &Path, shapes: &Shapes, check: Integrity) -> Result<Self> {
        Self::open_writer(path, shapes, check, false)
    }

    /// [`ReplayStore::open`] for a fleet learner: the store records each episode's
    /// [`Origin`]. A new store is created with its origins table; an existing store
    /// without one (a `train` run's) is refused, untouched.
    pub fn open_fleet(path: &Path, shapes: &Shapes) -> Result<Self> {
        Self::open_writer(path, shapes, Integrity::Full, true)
    }

    fn open_writer(path: &Path, shapes: &Shapes, check: Integrity, fleet: bool) -> Result<Self> {
        shapes.validate()?;
        let mut store =
            Self::connect_checked(path, shapes, Some(check), fleet).map_err(|e| damage(path, e))?;
        verify_contents(&store.conn, path).map_err(|e| damage(path, e))?;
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
    /// The reader runs no integrity check of its own (the writer, which opens first in a
    /// run, does); damage it meets is still an error.
    pub fn open_reader(path: &Path, shapes: &Shapes) -> Result<Self> {
        let mut store = Self::connect(path, shapes, None)?;
        store.refresh()?;
        Ok(store)
    }

    /// Opens an existing store read-only, with the sizes it was created for, after SQLite's
    /// `quick_check`: for tools that read a finished run (the exports). Nothing is created,
    /// discarded or written, and only completed episodes are listed. A missing file is
    /// [`LearnerError::Replay`], a damaged one [`LearnerError::ReplayDamaged`]. The shapes
    /// ([`ReplayStore::shapes`]) list every action dim as trainable: the store does not
    /// record which ones the learner trained.
    pub fn open_read_only(path: &Path) -> Result<Self> {
        if !path.is_file() {
            return Err(LearnerError::Replay(format!(
                "{}: no replay store there",
                path.display()
            )));
        }
        Self::read_only_checked(path).map_err(|e| match e {
            LearnerError::Sqlite(e) if is_damage(&e) => LearnerError::ReplayDamaged {
                path: path.to_owned(),
                report: e.to_string(),
            },
            e => e,
        })
    }

    fn read_only_checked(path: &Path) -> Result<Self> {
        let conn = open_leaving_no_side_files(path)?;
        conn.busy_timeout(Duration::from_secs(10))?;
        integrity(&conn, path, Integrity::Quick)?;
        let stored: Option<String> = conn
            .query_row("SELECT value FROM meta WHERE key = 'layout'", [], |r| {
                r.get(0)
            })
            .optional()?;
        let Some(stored) = stored else {
            return Err(LearnerError::Replay(format!(
                "{}: no stored layout",
                path.display()
            )));
        };
        let layout: StoredLayout = serde_json::from_str(&stored)
            .map_err(|e| LearnerError::Replay(format!("{}: stored layout: {e}", path.display())))?;
        let shapes = layout.shapes();
        shapes.validate()?;
        // A store written before checksums is still read (its rows' sizes and finiteness
        // are checked as they are read); one with checksums is proven first.
        if stored_format(&conn, path)? {
            verify_contents(&conn, path)?;
        }
        let mut store = Self {
            conn,
            path: path.to_owned(),
            shapes,
            eligible: Vec::new(),
            eligible_episode: Vec::new(),
            eligible_intervened: Vec::new(),
            eligible_intervened_episode: Vec::new(),
            scanned: 0,
        };
        store.refresh()?;
        Ok(store)
    }

    fn connect(path: &Path, shapes: &Shapes, check: Option<Integrity>) -> Result<Self> {
        shapes.validate()?;
        Self::connect_checked(path, shapes, check, false).map_err(|e| damage(path, e))
    }

    fn connect_checked(
        path: &Path,
        shapes: &Shapes,
        check: Option<Integrity>,
        fleet: bool,
    ) -> Result<Self> {
        let existed = path.is_file();
        let conn = Connection::open(path)?;
        conn.busy_timeout(Duration::from_secs(10))?;
        if let Some(check) = check.filter(|_| existed) {
            integrity(&conn, path, check)?;
        }
        let has_layout = existed && has_table(&conn, "meta")? && {
            let layout: Option<String> = conn
                .query_row("SELECT value FROM meta WHERE key = 'layout'", [], |r| {
                    r.get(0)
                })
                .optional()?;
            layout.is_some()
        };
        if fleet && has_layout && !has_table(&conn, "origins")? {
            return Err(LearnerError::Replay(format!(
                "{} is not a fleet learner's replay (it records no episode origins); \
                 give the fleet learner a folder of its own",
                path.display()
            )));
        }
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
        if fleet && !has_layout {
            conn.execute_batch(ORIGINS_SCHEMA)?;
        }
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
                // A new store: its layout, its format and its schema's digest.
                let schema = digest::schema_digest(&conn)?;
                conn.execute(
                    "INSERT OR IGNORE INTO meta (key, value) VALUES ('layout', ?1), \
                     ('format', ?2), ('schema', ?3)",
                    params![text, digest::FORMAT, schema],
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
                if !stored_format(&conn, path)? {
                    return Err(LearnerError::ReplayUnverifiable {
                        path: path.to_owned(),
                    });
                }
            }
        }
        Ok(Self {
            conn,
            path: path.to_owned(),
            shapes: shapes.clone(),
            eligible: Vec::new(),
            eligible_episode: Vec::new(),
            eligible_intervened: Vec::new(),
            eligible_intervened_episode: Vec::new(),
            scanned: 0,
        })
    }

    /// The database file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The sizes of the store's rows (see [`ReplayStore::open_read_only`] for what a
    /// read-only store's shapes say about trainable dims).
    pub fn shapes(&self) -> &Shapes {
        &self.shapes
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
        self.finish_episode_observed(id, outcome, interventions, transitions, None, &mut |_| {})
    }

    /// [`ReplayStore::finish_episode`] for a fleet learner's store
    /// ([`ReplayStore::open_fleet`]): the episode's [`Origin`] is written in the same
    /// transaction. An origin already stored (the same host and sequence number) is
    /// [`LearnerError::Replay`] and nothing of the episode is kept.
    pub fn finish_episode_from(
        &mut self,
        id: EpisodeId,
        outcome: Outcome,
        interventions: u32,
        transitions: &[Transition],
        origin: &Origin,
    ) -> Result<()> {
        self.finish_episode_observed(
            id,
            outcome,
            interventions,
            transitions,
            Some(origin),
            &mut |_| {},
        )
    }

    /// The episode stored for `host`'s sequence number `seq`, with the content hash it was
    /// stored under (a fleet learner's store; `None` in any other).
    pub fn origin_of(&self, host: &str, seq: u64) -> Result<Option<(EpisodeId, [u8; 32])>> {
        if !has_table(&self.conn, "origins")? {
            return Ok(None);
        }
        let row: Option<(i64, Vec<u8>)> = self
            .conn
            .query_row(
                "SELECT o.episode, o.content FROM origins o JOIN episodes e ON e.id = o.episode \
                 WHERE o.host = ?1 AND o.seq = ?2 AND e.complete = 1",
                params![host, seq_value(seq)?],
                |r| Ok((r.get(0)?, r.get(1)?)),
            )
            .optional()?;
        row.map(|(id, content)| Ok((EpisodeId(id), hash_of(&content)?)))
            .transpose()
    }

    /// Every completed episode's origin, in the order they were stored (empty for a store
    /// that records none).
    pub fn origins(&self) -> Result<Vec<(EpisodeId, Origin)>> {
        if !has_table(&self.conn, "origins")? {
            return Ok(Vec::new());
        }
        let mut stmt = self.conn.prepare_cached(
            "SELECT o.episode, o.host, o.seq, o.content, o.snapshot_generation, \
             o.snapshot_steps, o.learner_generation, o.learner_steps \
             FROM origins o JOIN episodes e ON e.id = o.episode WHERE e.complete = 1 \
             ORDER BY o.episode",
        )?;
        let rows = stmt.query_map([], |r| {
            Ok((
                r.get::<_, i64>(0)?,
                r.get::<_, String>(1)?,
                r.get::<_, i64>(2)?,
                r.get::<_, Vec<u8>>(3)?,
                [
                    r.get::<_, i64>(4)?,
                    r.get::<_, i64>(5)?,
                    r.get::<_, i64>(6)?,
                    r.get::<_, i64>(7)?,
                ],
            ))
        })?;
        let mut out = Vec::new();
        for row in rows {
            let (id, host, seq, content, v) = row?;
            let unsigned = |x: i64| {
                u64::try_from(x)
                    .map_err(|_| LearnerError::Replay(format!("episode {id}'s origin holds {x}")))
            };
            out.push((
                EpisodeId(id),
                Origin {
                    host,
                    seq: unsigned(seq)?,
                    content: hash_of(&content)?,
                    snapshot: ActorVersion {
                        generation: unsigned(v[0])?,
                        actor_steps: unsigned(v[1])?,
                    },
                    learner: ActorVersion {
                        generation: unsigned(v[2])?,
                        actor_steps: unsigned(v[3])?,
                    },
                },
            ));
        }
        Ok(out)
    }

    /// [`ReplayStore::finish_episode`], calling `after_row` after each row is written
    /// (inside the transaction; the crash test stops the process there).
    pub(crate) fn finish_episode_observed(
        &mut self,
        id: EpisodeId,
        outcome: Outcome,
        interventions: u32,
        transitions: &[Transition],
        origin: Option<&Origin>,
        after_row: &mut dyn FnMut(usize),
    ) -> Result<()> {
        // The whole episode is checked before anything of it is written: one bad
        // transition (a wrong length, a NaN) refuses the episode as a whole; its row stays
        // incomplete (never sampled, discarded by the next `open`).
        for t in transitions {
            t.check(&self.shapes)?;
        }
        let tx = self.conn.transaction()?;
        let mut rows = Vec::with_capacity(transitions.len());
        {
            let mut insert = tx.prepare_cached(
                "INSERT INTO transitions (episode, seq, frame, reward, done, intervened, \
                 excluded, state, z, committed, executed, target, reference, next_state, \
                 next_z, next_reference, next_committed, digest) \
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14, ?15, ?16, ?17, ?18)",
            )?;
            for (i, t) in transitions.iter().enumerate() {
                let blobs = [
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
                ];
                let values = digest::RowValues {
                    episode: id.0,
                    seq: i64::from(t.seq),
                    frame: i64::from(t.frame),
                    reward: f64::from(t.reward),
                    done: i64::from(t.done),
                    intervened: i64::from(t.intervened),
                    excluded: i64::from(t.excluded),
                    blobs: blobs.each_ref().map(Vec::as_slice),
                };
                let row = digest::row_digest(&values);
                insert.execute(params![
                    id.0,
                    t.seq,
                    t.frame,
                    values.reward,
                    t.done,
                    t.intervened,
                    t.excluded,
                    blobs[0],
                    blobs[1],
                    blobs[2],
                    blobs[3],
                    blobs[4],
                    blobs[5],
                    blobs[6],
                    blobs[7],
                    blobs[8],
                    blobs[9],
                    &row[..],
                ])?;
                rows.push((t.seq, i, row));
                after_row(i);
            }
        }
        let stored: Option<(String, i64, i64)> = tx
            .query_row(
                "SELECT task, configuration, seed FROM episodes WHERE id = ?1 AND complete = 0",
                [id.0],
                |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)),
            )
            .optional()?;
        let Some((task, configuration, seed)) = stored else {
            // Dropping `tx` rolls the inserts back.
            return Err(LearnerError::Replay(format!(
                "episode {} is not an episode in flight",
                id.0
            )));
        };
        // The episode's digest chains its rows by (seq, row id), as `digest::verify` reads
        // them back; row ids ascend in insertion order.
        rows.sort_by_key(|&(seq, i, _)| (seq, i));
        let episode = digest::episode_digest(
            &digest::EpisodeValues {
                id: id.0,
                task: &task,
                configuration,
                seed,
                interventions: i64::from(interventions),
                outcome: outcome_name(outcome),
                transitions: transitions.len() as i64,
            },
            rows.iter().map(|(_, _, d)| &d[..]),
        );
        let updated = tx.execute(
            "UPDATE episodes SET complete = 1, outcome = ?1, interventions = ?2, transitions = ?3, \
             digest = ?4 WHERE id = ?5 AND complete = 0",
            params![
                outcome_name(outcome),
                interventions,
                transitions.len() as i64,
                &episode[..],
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
        if let Some(o) = origin {
            let inserted = tx.execute(
                "INSERT OR IGNORE INTO origins (episode, host, seq, content, snapshot_generation, \
                 snapshot_steps, learner_generation, learner_steps) \
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)",
                params![
                    id.0,
                    o.host,
                    seq_value(o.seq)?,
                    &o.content[..],
                    seq_value(o.snapshot.generation)?,
                    seq_value(o.snapshot.actor_steps)?,
                    seq_value(o.learner.generation)?,
                    seq_value(o.learner.actor_steps)?,
                ],
            )?;
            if inserted != 1 {
                // Dropping `tx` rolls the episode back: it is stored once already.
                return Err(LearnerError::Replay(format!(
                    "host {}'s episode {} is stored already",
                    o.host, o.seq
                )));
            }
        }
        tx.commit()?;
        self.refresh()?;
        Ok(())
    }

    /// Picks up transitions of episodes completed since the last look (by any process).
    pub fn refresh(&mut self) -> Result<()> {
        let mut stmt = self.conn.prepare_cached(
            "SELECT t.id, t.excluded, t.episode, t.intervened FROM transitions t JOIN \
             episodes e ON t.episode = e.id WHERE e.complete = 1 AND t.id > ?1 ORDER BY t.id",
        )?;
        let rows = stmt.query_map([self.scanned], |r| {
            Ok((
                r.get::<_, i64>(0)?,
                r.get::<_, bool>(1)?,
                r.get::<_, i64>(2)?,
                r.get::<_, bool>(3)?,
            ))
        })?;
        for row in rows {
            let (id, excluded, episode, intervened) = row?;
            self.scanned = self.scanned.max(id);
            if !excluded {
                self.eligible.push(id);
                self.eligible_episode.push(episode);
                if intervened {
                    self.eligible_intervened.push(id);
                    self.eligible_intervened_episode.push(episode);
                }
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

    /// Trainable transitions of `episode` alone (as far as this connection has
    /// [`ReplayStore::refresh`]ed), from the index in memory: no row is read.
    pub fn trainable_len_of(&self, episode: EpisodeId) -> usize {
        self.trainable_len_through(episode)
            - self.eligible_episode.partition_point(|&e| e < episode.0)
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
        let mut out = Vec::with_capacity(count);
        self.read_drawn(&self.eligible[..limit], count, rng, &mut out)?;
        Ok(out)
    }

    /// Appends `count` rows drawn uniformly with replacement from `ids` to `out`, each
    /// checked against the shapes: one draw, then one read, per row.
    fn read_drawn(
        &self,
        ids: &[i64],
        count: usize,
        rng: &mut LearnerRng,
        out: &mut Vec<Transition>,
    ) -> Result<()> {
        let mut stmt = self
            .conn
            .prepare_cached(&format!("{SELECT_TRANSITION} WHERE id = ?1"))?;
        for _ in 0..count {
            let id = ids[rng.index(ids.len())];
            let t = stmt.query_row([id], read_row)?;
            t.check(&self.shapes)?;
            out.push(t);
        }
        Ok(())
    }

    /// Symmetric sampling (RLPD, HIL-SERL): of `count` transitions of the complete
    /// episodes up to and including `through`, `round(intervened_fraction × count)` are
    /// drawn uniformly from the intervened ones and the rest uniformly from all of them,
    /// so the operator's corrections, the replay's only large action contrast, are not
    /// drowned by the base policy's chunks. With no intervened transition yet, all are
    /// drawn uniformly. `intervened_fraction` is in `[0, 1]`.
    pub fn sample_symmetric(
        &self,
        rng: &mut LearnerRng,
        count: usize,
        through: EpisodeId,
        intervened_fraction: f64,
    ) -> Result<Vec<Transition>> {
        let limit = self.trainable_len_through(through);
        let intervened_limit = self
            .eligible_intervened_episode
            .partition_point(|&e| e <= through.0);
        let from_intervened = if intervened_limit == 0 {
            0
        } else {
            ((intervened_fraction.clamp(0.0, 1.0) * count as f64).round() as usize).min(count)
        };
        let mut out = self.sample_first(rng, count - from_intervened, limit)?;
        self.read_drawn(
            &self.eligible_intervened[..intervened_limit],
            from_intervened,
            rng,
            &mut out,
        )?;
        Ok(out)
    }

    /// Intervened trainable transitions (as far as this connection has
    /// [`ReplayStore::refresh`]ed).
    pub fn intervened_len(&self) -> usize {
        self.eligible_intervened.len()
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
    read_row_at(r, 0)
}

/// A transition from the row's columns `at..at + 16` (in [`SELECT_TRANSITION`]'s order).
fn read_row_at(r: &rusqlite::Row<'_>, at: usize) -> rusqlite::Result<Transition> {
    Ok(Transition {
        seq: r.get(at)?,
        frame: r.get(at + 1)?,
        reward: r.get::<_, f64>(at + 2)? as f32,
        done: r.get(at + 3)?,
        intervened: r.get(at + 4)?,
        excluded: r.get(at + 5)?,
        state: floats(r, at + 6)?,
        z: floats(r, at + 7)?,
        committed: floats(r, at + 8)?,
        executed: floats(r, at + 9)?,
        target: floats(r, at + 10)?,
        reference: floats(r, at + 11)?,
        next_state: floats(r, at + 12)?,
        next_z: floats(r, at + 13)?,
        next_reference: floats(r, at + 14)?,
        next_committed: floats(r, at + 15)?,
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

/// Whether the store has table `name`.
fn has_table(conn: &Connection, name: &str) -> Result<bool> {
    let found: Option<i64> = conn
        .query_row(
            "SELECT 1 FROM sqlite_schema WHERE type = 'table' AND name = ?1",
            [name],
            |r| r.get(0),
        )
        .optional()?;
    Ok(found.is_some())
}

/// A sequence number or counter as SQLite's signed integer (beyond `i64::MAX` is refused).
fn seq_value(x: u64) -> Result<i64> {
    i64::try_from(x).map_err(|_| LearnerError::Replay(format!("{x} does not fit the store")))
}

/// A stored SHA-256.
fn hash_of(bytes: &[u8]) -> Result<[u8; 32]> {
    bytes
        .try_into()
        .map_err(|_| LearnerError::Replay(format!("a stored hash of {} bytes", bytes.len())))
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
        let n = s.region_frames;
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
        let mut rows: Vec<Transition> =
            (0..4).map(|k| transition(e, k, e == 1 && k == 2)).collect();
        // A negative zero, which SQLite reads back as 0.0 (the checksum must agree).
        rows[0].reward = -0.0;
        rows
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

    fn origin(host: &str, seq: u64) -> Origin {
        Origin {
            host: host.to_owned(),
            seq,
            content: [seq as u8; 32],
            snapshot: ActorVersion {
                generation: 1,
                actor_steps: seq,
            },
            learner: ActorVersion {
                generation: 2,
                actor_steps: 3 * seq,
            },
        }
    }

    #[test]
    fn a_fleet_store_keeps_each_origin_once_with_its_episode() {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("replay.sqlite");
        let shapes = tiny_shapes();
        {
            let mut store = ReplayStore::open_fleet(&path, &shapes).expect("create");
            for (e, (host, seq)) in [("a", 2), ("b", 1), ("a", 1)].into_iter().enumerate() {
                let id = store.begin_episode(&meta(e as u32 + 1)).expect("begin");
                store
                    .finish_episode_from(id, Outcome::Failure, 0, &episode(2), &origin(host, seq))
                    .expect("finish");
            }
            // The same host and sequence again: refused, and nothing of it stays.
            let id = store.begin_episode(&meta(9)).expect("begin");
            let err = store
                .finish_episode_from(id, Outcome::Success, 0, &episode(2), &origin("b", 1))
                .expect_err("a duplicate");
            assert!(err.to_string().contains("stored already"), "{err}");
        }
        // Reopened (checksums and schema verified), the three are there, in order.
        let store = ReplayStore::open_fleet(&path, &shapes).expect("reopen");
        assert_eq!(store.complete_episodes().expect("count"), 3);
        let origins = store.origins().expect("origins");
        let keys: Vec<(&str, u64)> = origins
            .iter()
            .map(|(_, o)| (o.host.as_str(), o.seq))
            .collect();
        assert_eq!(keys, [("a", 2), ("b", 1), ("a", 1)]);
        assert_eq!(origins[2].1, origin("a", 1));
        let (id, content) = store.origin_of("b", 1).expect("query").expect("stored");
        assert_eq!((id, content), (origins[1].0, [1; 32]));
        assert_eq!(store.origin_of("b", 2).expect("query"), None);
        assert!(check_store(&path, true).expect("check").problems.is_empty());
    }

    #[test]
    fn a_plain_store_is_not_taken_for_a_fleet_store() {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("replay.sqlite");
        let shapes = tiny_shapes();
        {
            let mut store = ReplayStore::open(&path, &shapes).expect("create");
            write_episode(&mut store, 1);
            assert!(store.origins().expect("none").is_empty());
        }
        let before = std::fs::read(&path).expect("read");
        let err = ReplayStore::open_fleet(&path, &shapes).expect_err("a train run's store");
        assert!(
            err.to_string().contains("not a fleet learner's replay"),
            "{err}"
        );
        assert_eq!(
            std::fs::read(&path).expect("read"),
            before,
            "left untouched"
        );
        // And the plain store still opens as it was.
        ReplayStore::open(&path, &shapes).expect("reopens");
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
    fn symmetric_sampling_draws_its_share_from_intervened_transitions_through_an_episode() {
        let dir = tempfile::tempdir().expect("temp dir");
        let shapes = tiny_shapes();
        let mut store = ReplayStore::open(&dir.path().join("r.sqlite"), &shapes).expect("open");
        // Episodes 0 and 1: 7 trainable transitions, seq 1 of each intervened.
        write_episode(&mut store, 0);
        write_episode(&mut store, 1);
        let first = EpisodeId(1);
        assert_eq!(store.intervened_len(), 2);
        let rows = store
            .sample_symmetric(&mut LearnerRng::from_seed(5), 400, first, 0.5)
            .expect("sample");
        assert_eq!(rows.len(), 400);
        // Through the first episode only: nothing of the second is drawn.
        assert!(
            rows.iter().all(|t| t.state[0] < 1000.0),
            "a later episode was drawn"
        );
        // Half from the intervened one, plus its uniform share (1 in 4) of the other half.
        let intervened = rows.iter().filter(|t| t.intervened).count();
        assert!(
            (200 + 25..=200 + 80).contains(&intervened),
            "{intervened} of 400 intervened"
        );
        // Uniformly, 1 in 4 (episode 0's seq 1 of its 4).
        let uniform = store
            .sample_symmetric(&mut LearnerRng::from_seed(5), 400, first, 0.0)
            .expect("sample");
        let uniform_intervened = uniform.iter().filter(|t| t.intervened).count();
        assert!(
            (60..=140).contains(&uniform_intervened),
            "{uniform_intervened} of 400"
        );
        // At 0 it is the plain prefix sampler, draw for draw.
        let limit = store.trainable_len_through(first);
        assert_eq!(
            uniform,
            store
                .sample_first(&mut LearnerRng::from_seed(5), 400, limit)
                .expect("sample")
        );
        // All of it from the intervened ones, through both episodes.
        let all = store
            .sample_symmetric(&mut LearnerRng::from_seed(6), 50, EpisodeId(2), 1.0)
            .expect("sample");
        assert!(all.iter().all(|t| t.intervened && t.seq == 1));
        assert!(
            all.iter().any(|t| t.state[0] >= 1000.0),
            "episode 1 drawn too"
        );
    }

    #[test]
    fn symmetric_sampling_without_an_intervened_transition_is_uniform() {
        let dir = tempfile::tempdir().expect("temp dir");
        let shapes = tiny_shapes();
        let mut store = ReplayStore::open(&dir.path().join("r.sqlite"), &shapes).expect("open");
        let id = store.begin_episode(&meta(0)).expect("begin");
        let mut rows = episode(0);
        for t in &mut rows {
            t.intervened = false;
        }
        store
            .finish_episode(id, Outcome::Success, 0, &rows)
            .expect("finish");
        let drawn = store
            .sample_symmetric(&mut LearnerRng::from_seed(1), 40, id, 0.5)
            .expect("sample");
        assert_eq!(drawn.len(), 40);
        assert_eq!(store.intervened_len(), 0);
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
    fn an_episode_with_a_non_finite_value_is_refused_whole() {
        let dir = tempfile::tempdir().expect("temp dir");
        let shapes = tiny_shapes();
        let mut store = ReplayStore::open(&dir.path().join("r.sqlite"), &shapes).expect("open");
        let poisons: [fn(&mut Transition); 5] = [
            |t| t.state[1] = f32::NAN,
            |t| t.z[0] = f32::INFINITY,
            |t| t.executed[2] = f32::NEG_INFINITY,
            |t| t.target[0] = f32::NAN,
            |t| t.reward = f32::NAN,
        ];
        for poison in poisons {
            let id = store.begin_episode(&meta(0)).expect("begin");
            let mut bad = episode(0);
            // The last transition is poisoned: the three clean ones before it are not
            // stored either.
            poison(&mut bad[3]);
            let err = store
                .finish_episode(id, Outcome::Success, 0, &bad)
                .expect_err("poisoned episode");
            assert!(matches!(err, LearnerError::NonFinite { .. }), "{err}");
        }
        let rows: i64 = store
            .conn
            .query_row("SELECT COUNT(*) FROM transitions", [], |r| r.get(0))
            .expect("count");
        assert_eq!(rows, 0, "nothing of a poisoned episode is stored");
        assert_eq!(store.complete_episodes().expect("count"), 0);
        assert_eq!(store.trainable_len(), 0);
    }

    #[test]
    fn a_damaged_store_is_refused_and_never_appended_to() {
        let dir = tempfile::tempdir().expect("temp dir");
        let shapes = tiny_shapes();
        let path = closed_store(&dir.path().join("r.sqlite"), 40);
        let healthy = check_store(&path, true).expect("check");
        assert_eq!(
            (
                healthy.complete_episodes,
                healthy.transitions,
                healthy.trainable
            ),
            (40, 160, 159)
        );
        assert!(healthy.problems.is_empty(), "{:?}", healthy.problems);
        // Closing checkpointed the WAL into the file: scribble over pages in its middle.
        let mut bytes = std::fs::read(&path).expect("read");
        assert!(bytes.len() > 8 * 4096, "{} bytes", bytes.len());
        for b in &mut bytes[3 * 4096..5 * 4096] {
            *b = 0xA5;
        }
        std::fs::write(&path, &bytes).expect("write");
        for full in [false, true] {
            let level = if full {
                Integrity::Full
            } else {
                Integrity::Quick
            };
            let err = ReplayStore::open_with(&path, &shapes, level).expect_err("damaged");
            assert!(matches!(err, LearnerError::ReplayDamaged { .. }), "{err}");
            let err = check_store(&path, full).expect_err("damaged");
            assert!(matches!(err, LearnerError::ReplayDamaged { .. }), "{err}");
        }
        assert_eq!(
            std::fs::read(&path).expect("read"),
            bytes,
            "nothing written"
        );
        // Not a database at all.
        let junk = dir.path().join("junk.sqlite");
        std::fs::write(&junk, vec![7u8; 3 * 4096]).expect("write");
        let err = ReplayStore::open(&junk, &shapes).expect_err("junk");
        assert!(matches!(err, LearnerError::ReplayDamaged { .. }), "{err}");
    }

    /// A store at `path` with `episodes` complete episodes, closed (its WAL checkpointed
    /// into the file).
    fn closed_store(path: &Path, episodes: u32) -> PathBuf {
        let mut store = ReplayStore::open(path, &tiny_shapes()).expect("open");
        for e in 0..episodes {
            write_episode(&mut store, e);
        }
        path.to_owned()
    }

    /// Every table's rows as SQLite returns them (the schema included), in rowid order:
    /// what a flip must leave alone when no check sees it. `sqlite_sequence` (the next
    /// AUTOINCREMENT id) holds no stored value and is left out.
    fn dump(path: &Path) -> rusqlite::Result<Vec<String>> {
        let conn = Connection::open_with_flags(path, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY)?;
        let mut out = Vec::new();
        for table in ["sqlite_schema", "meta", "episodes", "transitions"] {
            let mut stmt = conn.prepare(&format!("SELECT * FROM {table} ORDER BY rowid"))?;
            let columns = stmt.column_count();
            let mut rows = stmt.query([])?;
            while let Some(r) = rows.next()? {
                let values: Vec<rusqlite::types::Value> = (0..columns)
                    .map(|i| r.get(i))
                    .collect::<rusqlite::Result<_>>()?;
                out.push(format!("{table}: {values:?}"));
            }
        }
        Ok(out)
    }

    /// Runs `f` on the store's connection behind its back (what a bit flip or another
    /// program could do to a value in a well-formed row).
    fn tamper(path: &Path, sql: &str) {
        let conn = Connection::open(path).expect("open");
        assert!(conn.execute(sql, []).expect("tamper") >= 1, "{sql}");
    }

    #[test]
    fn a_changed_value_is_found_by_its_checksum_and_the_store_is_not_appended_to() {
        let dir = tempfile::tempdir().expect("temp dir");
        let shapes = tiny_shapes();
        let cases = [
            // One float of one blob, the same length.
            (
                "UPDATE transitions SET state = CAST(x'0000803f' || substr(state, 5) AS BLOB) \
                 WHERE episode = 3 AND seq = 2",
                "does not match its checksum",
            ),
            (
                "UPDATE transitions SET reward = 7.0 WHERE episode = 3 AND seq = 0",
                "seq 0",
            ),
            (
                "UPDATE transitions SET excluded = 1 WHERE episode = 3 AND seq = 1",
                "seq 1",
            ),
            (
                "UPDATE episodes SET outcome = 'failure' WHERE id = 3",
                "its row",
            ),
            ("UPDATE episodes SET seed = 5 WHERE id = 3", "its row"),
            (
                "DELETE FROM transitions WHERE episode = 3 AND seq = 3",
                "3 stored",
            ),
            // Completion cleared: the writer would otherwise discard it as in flight.
            (
                "UPDATE episodes SET complete = 0 WHERE id = 3",
                "marked in flight",
            ),
            (
                "UPDATE transitions SET episode = 3 WHERE episode = 4 AND seq = 0",
                "seq 0",
            ),
        ];
        for (i, (sql, why)) in cases.into_iter().enumerate() {
            let path = closed_store(&dir.path().join(format!("r{i}.sqlite")), 5);
            assert!(check_store(&path, true).expect("check").problems.is_empty());
            tamper(&path, sql);
            let check = check_store(&path, false).expect("check");
            assert!(
                check
                    .problems
                    .iter()
                    .any(|p| p.starts_with("episode 3: ") && p.contains(why)),
                "{sql}: {:?}",
                check.problems
            );
            let before = dump(&path).expect("dump");
            let err = ReplayStore::open(&path, &shapes).expect_err(sql);
            assert!(
                matches!(
                    err,
                    LearnerError::ReplayContent {
                        place: Place::Episode(3),
                        ..
                    }
                ),
                "{sql}: {err}"
            );
            assert!(err.to_string().contains("episode 3"), "{err}");
            assert_eq!(dump(&path).expect("dump"), before, "{sql}: nothing written");
            // The exports refuse it too.
            assert!(ReplayStore::open_read_only(&path).is_err(), "{sql}");
        }
    }

    #[test]
    fn a_random_flip_campaign_is_detected_or_changes_no_stored_value() {
        use rand::{Rng, SeedableRng};
        let dir = tempfile::tempdir().expect("temp dir");
        let shapes = tiny_shapes();
        let path = closed_store(&dir.path().join("r.sqlite"), 40);
        let original = std::fs::read(&path).expect("read");
        let contents = dump(&path).expect("dump");
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(26);
        let (mut detected, mut unused) = (0, 0);
        for trial in 0..300 {
            let mut bytes = original.clone();
            let len = rng.gen_range(1..=16usize);
            let at = rng.gen_range(0..bytes.len() - len);
            for b in &mut bytes[at..at + len] {
                *b ^= rng.gen_range(1..=255u8);
            }
            let file = dir.path().join(format!("flip-{trial}.sqlite"));
            std::fs::write(&file, &bytes).expect("write");
            let found = match check_store(&file, true) {
                Err(_) => true,
                Ok(check) => !check.problems.is_empty(),
            };
            if found {
                detected += 1;
                // The writer refuses it before it writes anything.
                assert!(
                    ReplayStore::open(&file, &shapes).is_err(),
                    "flip of {len} bytes at {at}: found by the check, opened by the writer"
                );
                assert_eq!(
                    std::fs::read(&file).expect("read"),
                    bytes,
                    "flip at {at}: nothing written"
                );
            } else {
                // Unused space (free bytes in a page, header fields such as the change
                // counter): every stored value reads back as it was written.
                assert_eq!(
                    dump(&file).ok().as_ref(),
                    Some(&contents),
                    "flip of {len} bytes at {at} changed the store unseen"
                );
                unused += 1;
            }
            for suffix in ["", "-wal", "-shm"] {
                let _ = std::fs::remove_file(format!("{}{suffix}", file.display()));
            }
        }
        eprintln!(
            "{} bytes: {detected} flips detected, {unused} in unused space",
            original.len()
        );
        assert_eq!(detected + unused, 300);
        assert!(detected > 100, "{detected} of 300 detected");
    }

    #[test]
    fn a_store_without_checksums_is_read_but_not_appended_to() {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("r.sqlite");
        let shapes = tiny_shapes();
        {
            let mut store = ReplayStore::open(&path, &shapes).expect("open");
            write_episode(&mut store, 0);
        }
        // What an earlier version wrote: no digest columns, no format or schema in `meta`.
        {
            let conn = Connection::open(&path).expect("open");
            conn.execute_batch(
                "ALTER TABLE transitions DROP COLUMN digest; \
                 ALTER TABLE episodes DROP COLUMN digest; \
                 DELETE FROM meta WHERE key IN ('format', 'schema');",
            )
            .expect("old format");
        }
        let err = ReplayStore::open(&path, &shapes).expect_err("old");
        assert!(
            matches!(err, LearnerError::ReplayUnverifiable { .. }),
            "{err}"
        );
        let check = check_store(&path, true).expect("check");
        assert_eq!(check.complete_episodes, 1);
        assert!(
            check
                .problems
                .iter()
                .any(|p| p.contains("without checksums")),
            "{:?}",
            check.problems
        );
        let store = ReplayStore::open_read_only(&path).expect("read-only");
        let episodes = store.episodes().expect("episodes");
        assert_eq!(
            store.episode_transitions(episodes[0].id).expect("rows"),
            episode(0)
        );
    }

    #[test]
    fn reads_of_a_closed_store_leave_its_folder_as_they_found_it() {
        let dir = tempfile::tempdir().expect("temp dir");
        // A name a URI would misread, unless escaped.
        let path = dir.path().join("run ?#%1.sqlite");
        {
            let mut store = ReplayStore::open(&path, &tiny_shapes()).expect("open");
            write_episode(&mut store, 0);
        }
        let listing = || {
            let mut names: Vec<_> = std::fs::read_dir(dir.path())
                .expect("list")
                .map(|e| e.expect("entry").file_name())
                .collect();
            names.sort();
            names
        };
        let before = listing();
        assert_eq!(before.len(), 1, "{before:?}");
        let bytes = std::fs::read(&path).expect("read");
        assert_eq!(
            check_store(&path, true).expect("check").complete_episodes,
            1
        );
        let store = ReplayStore::open_read_only(&path).expect("read-only");
        assert_eq!(store.episodes().expect("episodes").len(), 1);
        drop(store);
        assert_eq!(listing(), before);
        assert_eq!(std::fs::read(&path).expect("read"), bytes);
        // Beside a live writer the reads go through its `-wal`: they see its episodes.
        let mut writer = ReplayStore::open(&path, &tiny_shapes()).expect("writer");
        write_episode(&mut writer, 1);
        assert_eq!(
            check_store(&path, true).expect("check").complete_episodes,
            2
        );
    }

    #[test]
    fn an_episodes_trainable_count_is_its_rows_not_excluded() {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = closed_store(&dir.path().join("r.sqlite"), 3);
        let store = ReplayStore::open_reader(&path, &tiny_shapes()).expect("reader");
        let episodes = store.episodes().expect("episodes");
        let counts: Vec<usize> = episodes
            .iter()
            .map(|e| store.trainable_len_of(e.id))
            .collect();
        let read: Vec<usize> = episodes
            .iter()
            .map(|e| {
                let rows = store.episode_transitions(e.id).expect("rows");
                rows.iter().filter(|t| !t.excluded).count()
            })
            .collect();
        assert_eq!(counts, read);
        assert_eq!(counts.iter().sum::<usize>(), store.trainable_len());
        assert!(counts.contains(&3) && counts.contains(&4), "{counts:?}");
    }

    #[test]
    fn a_store_check_lists_bad_rows() {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("r.sqlite");
        let shapes = tiny_shapes();
        {
            let mut store = ReplayStore::open(&path, &shapes).expect("open");
            write_episode(&mut store, 0);
            write_episode(&mut store, 1);
            // A NaN written behind the store's back, and a short blob.
            store
                .conn
                .execute(
                    "UPDATE transitions SET reward = ?1 WHERE seq = 1 AND episode = 1",
                    [f64::NAN],
                )
                .ok();
            store
                .conn
                .execute("UPDATE transitions SET z = x'00000000' WHERE seq = 2", [])
                .expect("update");
        }
        let check = check_store(&path, false).expect("check");
        assert_eq!(check.complete_episodes, 2);
        assert!(
            check.problems.iter().any(|p| p.contains("transition z")),
            "{:?}",
            check.problems
        );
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
    fn a_read_only_store_reads_with_its_stored_sizes_and_changes_nothing() {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("r.sqlite");
        let missing = ReplayStore::open_read_only(&path).expect_err("no store");
        assert!(matches!(missing, LearnerError::Replay(_)), "{missing}");
        assert!(!path.exists(), "a read-only open creates nothing");
        {
            let mut store = ReplayStore::open(&path, &tiny_shapes()).expect("open");
            write_episode(&mut store, 0);
            write_episode(&mut store, 1);
        }
        let bytes = std::fs::read(&path).expect("read");
        let mut store = ReplayStore::open_read_only(&path).expect("read-only");
        let shapes = store.shapes();
        let want = tiny_shapes();
        assert_eq!(
            (
                shapes.z_dim,
                shapes.state_dim,
                shapes.action_dim,
                shapes.region_frames
            ),
            (
                want.z_dim,
                want.state_dim,
                want.action_dim,
                want.region_frames
            )
        );
        let episodes = store.episodes().expect("episodes");
        assert_eq!(episodes.len(), 2);
        assert_eq!(
            store.episode_transitions(episodes[1].id).expect("rows"),
            episode(1)
        );
        assert!(store.begin_episode(&meta(2)).is_err(), "read-only");
        drop(store);
        assert_eq!(std::fs::read(&path).expect("read"), bytes, "unchanged");
    }

    #[test]
    fn a_store_for_other_shapes_is_refused() {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("r.sqlite");
        ReplayStore::open(&path, &tiny_shapes()).expect("create");
        let other = Shapes {
            region_frames: 3,
            ..tiny_shapes()
        };
        let err = ReplayStore::open(&path, &other).expect_err("other region length");
        assert!(err.to_string().contains("region_frames"), "{err}");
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
            .finish_episode_observed(id, Outcome::Success, 0, &rows, None, &mut |i| {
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
