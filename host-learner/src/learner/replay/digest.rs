//! The replay's checksums, so that a store proves its contents and not only its pages.
//!
//! SQLite's integrity check finds damaged pages and b-trees, not a changed value inside a
//! well-formed row: a flipped byte in a blob reads back as another float. So every
//! transition row carries the SHA-256 of every value it stores (its episode, seq, frame,
//! reward, flags and the ten blobs, each with its length), and every completed episode the
//! SHA-256 of its own row (task, configuration, seed, interventions, outcome, transition
//! count) and of its transitions' digests in order, which a lost or added row breaks. The
//! store's `meta` table records the format (`2`) and the SHA-256 of its schema.
//!
//! [`verify`] recomputes all of it from what is stored, reading raw column values (no
//! conversion that could hide a change) and never through an index.

use rusqlite::Connection;
use rusqlite::types::ValueRef;
use sha2::{Digest, Sha256};

/// The store format that carries checksums (`meta.format`). A store without the key was
/// written before them.
pub(super) const FORMAT: &str = "2";

/// The transition columns a row's digest covers, in order, then the digest.
const ROW_COLUMNS: &str = "id, episode, seq, frame, reward, done, intervened, excluded, state, z, \
     committed, executed, target, reference, next_state, next_z, next_reference, \
     next_committed, digest";

/// One row's values as they go into its digest.
pub(super) struct RowValues<'a> {
    pub episode: i64,
    pub seq: i64,
    pub frame: i64,
    pub reward: f64,
    pub done: i64,
    pub intervened: i64,
    pub excluded: i64,
    /// The ten blobs in column order (`state` … `next_committed`).
    pub blobs: [&'a [u8]; 10],
}

/// The digest of one transition row.
pub(super) fn row_digest(v: &RowValues<'_>) -> [u8; 32] {
    let mut h = Sha256::new();
    h.update(b"smoothrl replay transition 2\0");
    for x in [v.episode, v.seq, v.frame] {
        h.update(x.to_le_bytes());
    }
    // SQLite keeps -0.0 in a REAL column as 0.0: the digest takes the value it reads back.
    let reward = if v.reward == 0.0 { 0.0f64 } else { v.reward };
    h.update(reward.to_bits().to_le_bytes());
    for x in [v.done, v.intervened, v.excluded] {
        h.update(x.to_le_bytes());
    }
    for b in v.blobs {
        h.update((b.len() as u64).to_le_bytes());
        h.update(b);
    }
    h.finalize().into()
}

/// An episode row's values as they go into its digest.
pub(super) struct EpisodeValues<'a> {
    pub id: i64,
    pub task: &'a str,
    pub configuration: i64,
    pub seed: i64,
    pub interventions: i64,
    pub outcome: &'a str,
    pub transitions: i64,
}

/// The digest of a completed episode: its row and its transitions' digests in order.
pub(super) fn episode_digest<'d>(
    e: &EpisodeValues<'_>,
    rows: impl IntoIterator<Item = &'d [u8]>,
) -> [u8; 32] {
    let mut h = Sha256::new();
    h.update(b"smoothrl replay episode 2\0");
    h.update(e.id.to_le_bytes());
    h.update((e.task.len() as u64).to_le_bytes());
    h.update(e.task.as_bytes());
    for x in [e.configuration, e.seed, e.interventions] {
        h.update(x.to_le_bytes());
    }
    h.update((e.outcome.len() as u64).to_le_bytes());
    h.update(e.outcome.as_bytes());
    h.update(e.transitions.to_le_bytes());
    for d in rows {
        h.update((d.len() as u64).to_le_bytes());
        h.update(d);
    }
    h.finalize().into()
}

/// The SHA-256 (hex) of the store's schema as SQLite keeps it (`sqlite_schema`).
pub(super) fn schema_digest(conn: &Connection) -> rusqlite::Result<String> {
    let mut stmt = conn.prepare(
        "SELECT type, name, tbl_name, COALESCE(sql, '') FROM sqlite_schema ORDER BY type, name",
    )?;
    let mut rows = stmt.query([])?;
    let mut h = Sha256::new();
    while let Some(r) = rows.next()? {
        for i in 0..4 {
            let text: String = r.get(i)?;
            h.update((text.len() as u64).to_le_bytes());
            h.update(text.as_bytes());
        }
    }
    Ok(hex(&h.finalize()))
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Where a problem is: an episode when the row names one, else a transition row.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Place {
    /// The episode's row id.
    Episode(i64),
    /// A transition row whose episode could not be read.
    Row(i64),
    /// The store as a whole (its format, schema or layout).
    Store,
}

impl std::fmt::Display for Place {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Episode(e) => write!(f, "episode {e}"),
            Self::Row(r) => write!(f, "transition row {r}"),
            Self::Store => write!(f, "the store"),
        }
    }
}

/// A value that is not what its checksum says, with where it is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Mismatch {
    /// Where.
    pub place: Place,
    /// What is wrong.
    pub what: String,
}

fn int(r: &rusqlite::Row<'_>, i: usize) -> Result<i64, String> {
    match r.get_ref(i) {
        Ok(ValueRef::Integer(x)) => Ok(x),
        Ok(v) => Err(format!(
            "column {i} holds {:?}, not an integer",
            v.data_type()
        )),
        Err(e) => Err(e.to_string()),
    }
}

fn real(r: &rusqlite::Row<'_>, i: usize) -> Result<f64, String> {
    match r.get_ref(i) {
        Ok(ValueRef::Real(x)) => Ok(x),
        // SQLite keeps a REAL with an integral value as an integer on disk.
        Ok(ValueRef::Integer(x)) => Ok(x as f64),
        Ok(v) => Err(format!(
            "column {i} holds {:?}, not a number",
            v.data_type()
        )),
        Err(e) => Err(e.to_string()),
    }
}

fn blob<'r>(r: &'r rusqlite::Row<'_>, i: usize) -> Result<&'r [u8], String> {
    match r.get_ref(i) {
        Ok(ValueRef::Blob(b)) => Ok(b),
        Ok(v) => Err(format!("column {i} holds {:?}, not a blob", v.data_type())),
        Err(e) => Err(e.to_string()),
    }
}

fn text<'r>(r: &'r rusqlite::Row<'_>, i: usize) -> Result<&'r str, String> {
    match r.get_ref(i) {
        Ok(ValueRef::Text(t)) => std::str::from_utf8(t).map_err(|e| e.to_string()),
        Ok(v) => Err(format!("column {i} holds {:?}, not text", v.data_type())),
        Err(e) => Err(e.to_string()),
    }
}

/// One transition row read for checking: its episode and stored digest, and whether the
/// digest matches its values.
struct CheckedRow {
    episode: i64,
    seq: i64,
    id: i64,
    digest: Vec<u8>,
    matches: bool,
}

fn check_row(r: &rusqlite::Row<'_>) -> Result<CheckedRow, (Option<i64>, String)> {
    let id = int(r, 0).map_err(|e| (None, e))?;
    let episode = int(r, 1).map_err(|e| (None, format!("row {id}: {e}")))?;
    let at = |e: String| (Some(episode), format!("transition row {id}: {e}"));
    let mut blobs: [&[u8]; 10] = [&[]; 10];
    for (k, b) in blobs.iter_mut().enumerate() {
        *b = blob(r, 8 + k).map_err(at)?;
    }
    let values = RowValues {
        episode,
        seq: int(r, 2).map_err(at)?,
        frame: int(r, 3).map_err(at)?,
        reward: real(r, 4).map_err(at)?,
        done: int(r, 5).map_err(at)?,
        intervened: int(r, 6).map_err(at)?,
        excluded: int(r, 7).map_err(at)?,
        blobs,
    };
    let digest = blob(r, 18).map_err(at)?.to_vec();
    Ok(CheckedRow {
        episode,
        seq: values.seq,
        id,
        matches: digest[..] == row_digest(&values)[..],
        digest,
    })
}

/// Recomputes every checksum of a format-2 store from what is stored: each transition
/// row's, each completed episode's (its row and its rows' digests in order), and that an
/// episode in flight has neither a digest nor transitions. Returns what does not match,
/// up to `limit` of them (an `Err` is SQLite's own failure to read).
pub(super) fn verify(conn: &Connection, limit: usize) -> rusqlite::Result<Vec<Mismatch>> {
    let mut out = Vec::new();
    let push = |out: &mut Vec<Mismatch>, place, what: String| {
        if out.len() < limit {
            out.push(Mismatch { place, what });
        }
    };
    // The rows by (episode, seq, id), sorted here rather than read through the index.
    let mut rows: Vec<CheckedRow> = Vec::new();
    {
        let mut stmt = conn.prepare(&format!(
            "SELECT {ROW_COLUMNS} FROM transitions NOT INDEXED ORDER BY rowid"
        ))?;
        let mut q = stmt.query([])?;
        while let Some(r) = q.next()? {
            match check_row(r) {
                Ok(row) => {
                    if !row.matches {
                        push(
                            &mut out,
                            Place::Episode(row.episode),
                            format!(
                                "transition seq {} (row {}) does not match its checksum",
                                row.seq, row.id
                            ),
                        );
                    }
                    rows.push(row);
                }
                Err((Some(e), why)) => push(&mut out, Place::Episode(e), why),
                Err((None, why)) => push(&mut out, Place::Store, why),
            }
        }
    }
    rows.sort_by_key(|r| (r.episode, r.seq, r.id));
    let mut stmt = conn.prepare(
        "SELECT id, task, configuration, seed, interventions, COALESCE(outcome, ''), \
         transitions, complete, digest FROM episodes NOT INDEXED ORDER BY rowid",
    )?;
    let mut q = stmt.query([])?;
    let mut known = std::collections::BTreeSet::new();
    while let Some(r) = q.next()? {
        let id = match int(r, 0) {
            Ok(id) => id,
            Err(e) => {
                push(&mut out, Place::Store, format!("an episode row: {e}"));
                continue;
            }
        };
        known.insert(id);
        let start = rows.partition_point(|t| t.episode < id);
        let end = rows.partition_point(|t| t.episode <= id);
        let mine = &rows[start..end];
        let problem = (|| -> Result<Option<String>, String> {
            let complete = int(r, 7)?;
            let digest = match r.get_ref(8) {
                Ok(ValueRef::Null) => None,
                Ok(ValueRef::Blob(b)) => Some(b),
                Ok(v) => return Err(format!("digest holds {:?}", v.data_type())),
                Err(e) => return Err(e.to_string()),
            };
            match (complete, digest) {
                (0, None) if mine.is_empty() => Ok(None),
                (0, None) => Ok(Some(format!(
                    "in flight, yet {} transitions are stored for it",
                    mine.len()
                ))),
                (0, Some(_)) => Ok(Some(
                    "marked in flight, yet it has a completed episode's checksum".to_owned(),
                )),
                (1, None) => Ok(Some("marked complete without a checksum".to_owned())),
                (1, Some(stored)) => {
                    let values = EpisodeValues {
                        id,
                        task: text(r, 1)?,
                        configuration: int(r, 2)?,
                        seed: int(r, 3)?,
                        interventions: int(r, 4)?,
                        outcome: text(r, 5)?,
                        transitions: int(r, 6)?,
                    };
                    let want = episode_digest(&values, mine.iter().map(|t| &t.digest[..]));
                    Ok((stored != want.as_slice()).then(|| {
                        format!(
                            "its row or its {} stored transitions do not match its checksum",
                            mine.len()
                        )
                    }))
                }
                (c, _) => Ok(Some(format!("completion flag {c}"))),
            }
        })();
        match problem {
            Ok(None) => {}
            Ok(Some(why)) | Err(why) => push(&mut out, Place::Episode(id), why),
        }
    }
    let mut orphans = std::collections::BTreeSet::new();
    for t in rows.iter().filter(|t| !known.contains(&t.episode)) {
        orphans.insert(t.episode);
    }
    for e in orphans {
        push(
            &mut out,
            Place::Episode(e),
            "transitions are stored for an episode that has no row".to_owned(),
        );
    }
    Ok(out)
}
