//! A run's replay store as a LeRobotDataset v3.0 folder: one row per control frame, no
//! videos.
//!
//! # What the replay holds, and what a row is made of
//!
//! The replay stores one transition per decision `k` (one chunk request, frame `t_k = k·n`,
//! `n` the latency budget): the proprioceptive state measured at `t_k`, the actions the
//! controller issued over `[t_k, t_k+n)` (`committed`: its execution report of decision
//! `k−1`, or for `k = 0` the hold it planned through its limiter and announced) and over
//! `[t_k+n, t_k+2n)` (`executed`: its report of decision `k`), whether chunk `k` was
//! intervened, whether the learner excluded the transition, and, unless the transition is
//! terminal, the state measured at `t_{k+2}`. A stored episode's transitions are decisions
//! `0..=K`, every one of them with its window complete; the frames of the episode after
//! `(K+2)·n` (a window cut by the episode's end) were never stored.
//!
//! The export writes one row per frame `f` in `[0, (K+2)·n)`, the frames whose issued action
//! the replay knows:
//!
//! * `action`: the issued action of frame `f`: transition 0's `committed` for `f < n`, else
//!   the `executed` window of decision `k = ⌊f/n⌋ − 1`, offset `f − (k+1)·n`;
//! * `observation.state`: the replay has **no per-frame state**. A row carries the latest
//!   state measured at or before `f` (at a decision frame, or a non-terminal transition's
//!   next state), and `state_age` says how many frames before `f` it was measured (0 at a
//!   decision frame, up to `2n − 1`); no state is invented or interpolated;
//! * `intervention`: frame `f ≥ n` lies in the execution window of an intervened chunk;
//! * `excluded`: frame `f` lies in the `2n`-frame span of a transition the learner excluded
//!   (an off-schedule handover: a late, fallback or rejected chunk);
//! * `next.reward`: the sparse success label (1 for a success, else 0) on the episode's last
//!   exported row, 0 elsewhere; `next.done`: true on that row only.
//!
//! An episode the export cannot represent exactly is left out whole, and the summary says
//! which and why: one with no transition, one whose decisions have a gap (a decision with no
//! transition: the frames after it have no known action), and one whose rows disagree (a
//! transition off the `k·n` grid, two transitions reporting one window differently). The
//! frame rate is the loop's ([`protocol::s1::FRAME_RATE_HZ`], 30 Hz) unless the options say
//! otherwise.
//!
//! # The folder
//!
//! `meta/info.json` (codebase version `v3.0`, features with dtype, shape, names and a
//! description, totals, `splits`, `data_path`, `video_path: null`), `meta/stats.json` (min,
//! max, mean, std and count per feature), `meta/tasks.parquet` (the task string as the
//! pandas index, and `task_index`), `meta/episodes/chunk-000/file-000.parquet` (one row per
//! episode: tasks, length, data file, `dataset_from_index`/`dataset_to_index` and the
//! episode's `stats/<feature>/<stat>` columns) and `data/chunk-000/file-000.parquet`
//! (vectors as `fixed_size_list<float32>`, `timestamp` `float32`, the indices `int64`).
//! The parquet files are written uncompressed. The folder is written next to `out` under a
//! temporary name and renamed to `out` when complete, so a failed export leaves no partial
//! dataset behind; an existing, non-empty `out` is refused, never overwritten.

use arrow_array::builder::{ListBuilder, StringBuilder};
use arrow_array::{
    Array, ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Int64Array, RecordBatch,
    StringArray,
};
use arrow_schema::{ArrowError, DataType, Field, Schema, SchemaRef};
use host_learner::learner::transition::terminal_reward;
use host_learner::learner::{EpisodeRecord, LearnerError, ReplayStore, Shapes, Transition};
use parquet::arrow::ArrowWriter;
use parquet::errors::ParquetError;
use parquet::file::metadata::KeyValue;
use serde_json::{Value, json};
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The LeRobotDataset format version written.
pub const CODEBASE_VERSION: &str = "v3.0";
/// `data_path` of `meta/info.json`.
pub const DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
/// The data file this export writes (chunk 0, file 0).
pub const DATA_FILE: &str = "data/chunk-000/file-000.parquet";
/// The episodes table this export writes.
pub const EPISODES_FILE: &str = "meta/episodes/chunk-000/file-000.parquet";
/// The tasks table.
pub const TASKS_FILE: &str = "meta/tasks.parquet";
/// The dataset description.
pub const INFO_FILE: &str = "meta/info.json";
/// The per-feature statistics.
pub const STATS_FILE: &str = "meta/stats.json";
/// `chunks_size` of `meta/info.json`: LeRobot's default number of files per chunk folder.
pub const CHUNKS_SIZE: u64 = 1000;
/// `data_files_size_in_mb`: LeRobot's default size limit of one data file.
pub const DATA_FILES_SIZE_IN_MB: u64 = 100;
/// `video_files_size_in_mb`: LeRobot's default (this export writes no videos).
pub const VIDEO_FILES_SIZE_IN_MB: u64 = 200;
/// `robot_type` of `meta/info.json` unless the options name another.
pub const ROBOT_TYPE: &str = "smoothrl_s1";
/// Episodes per record batch of the data file.
const EPISODES_PER_BATCH: usize = 64;

/// Why an export failed.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// The run folder does not exist or is not a folder.
    #[error("run folder {} does not exist or is not a folder", .0.display())]
    NoRunFolder(PathBuf),
    /// The run folder has no replay store.
    #[error("{}: no replay store (a run folder holds replay.sqlite)", .0.display())]
    NoReplay(PathBuf),
    /// The replay store could not be read: damaged (its integrity check failed), not a
    /// replay store, or a row that does not fit its layout.
    #[error(transparent)]
    Replay(#[from] LearnerError),
    /// The output folder exists and holds files: the export never writes over them.
    #[error(
        "--out {} exists and is not empty; the export never writes over files: choose a new or empty folder",
        .0.display()
    )]
    OutNotEmpty(PathBuf),
    /// The output path exists and is not a folder.
    #[error("--out {} exists and is not a folder", .0.display())]
    OutNotAFolder(PathBuf),
    /// The replay holds no episode that can be exported.
    #[error("{}: no episode to export ({left_out} left out)", path.display())]
    NothingToExport {
        /// The replay store.
        path: PathBuf,
        /// Episodes left out (see the summary's reasons).
        left_out: usize,
    },
    /// A file or folder could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The operating system's error.
        source: std::io::Error,
    },
    /// A parquet file could not be written.
    #[error("writing {}: {source}", path.display())]
    Parquet {
        /// The file.
        path: PathBuf,
        /// The parquet writer's error.
        source: ParquetError,
    },
    /// An Arrow array or record batch could not be built.
    #[error("building a record batch: {0}")]
    Arrow(#[from] ArrowError),
    /// An export option is out of range.
    #[error("invalid export option: {0}")]
    InvalidOption(String),
    /// A count or index does not fit the dataset's integer types.
    #[error("too large to export: {0}")]
    TooLarge(String),
}

/// Shorthand for results of an export.
pub type Result<T, E = ExportError> = std::result::Result<T, E>;

/// Settings of an export.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ExportOptions {
    /// `fps` of the dataset: the control loop's frame rate.
    pub fps: u32,
    /// `robot_type` of the dataset.
    pub robot_type: String,
}

impl Default for ExportOptions {
    fn default() -> Self {
        Self {
            fps: protocol::s1::FRAME_RATE_HZ,
            robot_type: ROBOT_TYPE.to_owned(),
        }
    }
}

/// How far an export has come (reported after each episode).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Progress {
    /// Replay episodes looked at so far.
    pub done: u64,
    /// Completed episodes in the replay.
    pub total: u64,
    /// Rows written so far.
    pub frames: u64,
}

/// A replay episode the export left out, and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LeftOut {
    /// The episode's row id in the replay store.
    pub replay_episode: i64,
    /// Why its frames cannot be exported exactly.
    pub reason: String,
}

/// What an export wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportSummary {
    /// The dataset folder.
    pub out: PathBuf,
    /// Episodes written.
    pub episodes: u64,
    /// Rows (frames) written.
    pub frames: u64,
    /// The tasks, in `task_index` order.
    pub tasks: Vec<String>,
    /// Replay episodes left out.
    pub left_out: Vec<LeftOut>,
}

impl std::fmt::Display for ExportSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        for l in &self.left_out {
            writeln!(
                f,
                "left out replay episode {}: {}",
                l.replay_episode, l.reason
            )?;
        }
        write!(
            f,
            "exported {} episodes, {} frames (tasks: {}; {} left out) to {}",
            self.episodes,
            self.frames,
            self.tasks.join(", "),
            self.left_out.len(),
            self.out.display()
        )
    }
}

/// One exported episode's rows, before the dataset's indices are attached.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRows {
    /// Rows (frames `0..len`).
    pub len: usize,
    /// `len × state_dim`: the latest measured state of each frame.
    pub state: Vec<f32>,
    /// Frames since that state was measured.
    pub state_age: Vec<i64>,
    /// `len × action_dim`: the issued actions.
    pub action: Vec<f32>,
    /// Frame in the execution window of an intervened chunk.
    pub intervention: Vec<bool>,
    /// Frame in the span of a transition the learner excluded.
    pub excluded: Vec<bool>,
    /// Sparse terminal reward on the last row.
    pub reward: Vec<f32>,
    /// True on the last row only.
    pub done: Vec<bool>,
}

/// The rows of one replay episode from its transitions (in decision order), or why the
/// episode cannot be exported exactly. `terminal` is the reward of its last row.
pub fn episode_rows(
    transitions: &[Transition],
    shapes: &Shapes,
    terminal: f32,
) -> Result<EpisodeRows, String> {
    let n = shapes.region_frames;
    let d = shapes.action_dim;
    let s = shapes.state_dim;
    let Some(last) = transitions.len().checked_sub(1) else {
        return Err("no transition stored (no decision window completed)".to_owned());
    };
    for (k, t) in transitions.iter().enumerate() {
        if usize::try_from(t.seq).ok() != Some(k) {
            return Err(format!(
                "decision {k} has no transition (the next one stored is decision {}): the \
                 frames after the gap have no known action",
                t.seq
            ));
        }
        let want = k
            .checked_mul(n)
            .ok_or_else(|| format!("frame of decision {k} overflows"))?;
        if usize::try_from(t.frame).ok() != Some(want) {
            return Err(format!(
                "transition {k} is at frame {}, not at k·n = {want}",
                t.frame
            ));
        }
        if t.state.len() != s || t.committed.len() != n * d || t.executed.len() != n * d {
            return Err(format!("transition {k} does not fit the store's layout"));
        }
    }
    for k in 0..last {
        if transitions[k + 1].committed != transitions[k].executed {
            return Err(format!(
                "transitions {k} and {} report window {k} differently",
                k + 1
            ));
        }
    }
    let len = last
        .checked_add(2)
        .and_then(|blocks| blocks.checked_mul(n))
        .ok_or_else(|| "episode length overflows".to_owned())?;
    // Every measured state the replay holds: at each decision frame, and from each
    // non-terminal transition's next state, at t_k + 2n.
    let mut measured: BTreeMap<usize, &[f32]> = transitions
        .iter()
        .enumerate()
        .map(|(k, t)| (k * n, t.state.as_slice()))
        .collect();
    for (k, t) in transitions.iter().enumerate() {
        if t.done {
            continue;
        }
        if t.next_state.len() != s {
            return Err(format!("transition {k} does not fit the store's layout"));
        }
        let at = (k + 2) * n;
        match measured.get(&at) {
            Some(known) if *known != t.next_state.as_slice() => {
                return Err(format!(
                    "transition {k}'s next state differs from the state of decision {}",
                    k + 2
                ));
            }
            Some(_) => {}
            None => {
                measured.insert(at, t.next_state.as_slice());
            }
        }
    }
    let mut rows = EpisodeRows {
        len,
        state: Vec::with_capacity(len * s),
        state_age: Vec::with_capacity(len),
        action: Vec::with_capacity(len * d),
        intervention: Vec::with_capacity(len),
        excluded: Vec::with_capacity(len),
        reward: vec![0.0; len],
        done: vec![false; len],
    };
    for f in 0..len {
        let (window, offset, intervened) = if f < n {
            (&transitions[0].committed, f, false)
        } else {
            let k = f / n - 1;
            let t = &transitions[k];
            (&t.executed, f - (k + 1) * n, t.intervened)
        };
        rows.action
            .extend_from_slice(&window[offset * d..(offset + 1) * d]);
        rows.intervention.push(intervened);
        // Transitions j with j·n ≤ f < j·n + 2n.
        let block = f / n;
        let excluded = [block.checked_sub(1), Some(block)]
            .into_iter()
            .flatten()
            .filter_map(|j| transitions.get(j))
            .any(|t| t.excluded);
        rows.excluded.push(excluded);
        // Frame 0 is always measured (decision 0), so a latest state always exists.
        let (at, state) = measured
            .range(..=f)
            .next_back()
            .ok_or_else(|| format!("no state measured by frame {f}"))?;
        rows.state.extend_from_slice(state);
        rows.state_age
            .push(i64::try_from(f - at).map_err(|_| "state age overflows".to_owned())?);
    }
    rows.reward[len - 1] = terminal;
    rows.done[len - 1] = true;
    Ok(rows)
}

/// What a column holds: how `meta/info.json` describes it and how the data file stores it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    /// `fixed_size_list<float32>` of the given width.
    FloatVector(usize),
    /// `float32`.
    Float,
    /// `int64`.
    Int,
    /// `bool`.
    Bool,
}

impl Kind {
    fn dtype(self) -> &'static str {
        match self {
            Self::FloatVector(_) | Self::Float => "float32",
            Self::Int => "int64",
            Self::Bool => "bool",
        }
    }

    fn width(self) -> usize {
        match self {
            Self::FloatVector(w) => w,
            _ => 1,
        }
    }

    fn arrow(self) -> DataType {
        match self {
            // Widths are at most the store's validated shape limit; one that did not fit
            // would fail the batch's type check, never panic.
            Self::FloatVector(w) => {
                DataType::FixedSizeList(item_field(), i32::try_from(w).unwrap_or(i32::MAX))
            }
            Self::Float => DataType::Float32,
            Self::Int => DataType::Int64,
            Self::Bool => DataType::Boolean,
        }
    }
}

/// The element field of a `fixed_size_list<float32>` (named `item`, as pyarrow names it).
fn item_field() -> Arc<Field> {
    Arc::new(Field::new("item", DataType::Float32, true))
}

/// One column of the data file.
#[derive(Debug, Clone)]
struct Feature {
    key: &'static str,
    kind: Kind,
    names: Option<Vec<String>>,
    description: String,
}

/// The data file's columns, in order.
fn features(shapes: &Shapes) -> Vec<Feature> {
    let n = shapes.region_frames;
    let scalar = |key, kind, description: String| Feature {
        key,
        kind,
        names: None,
        description,
    };
    vec![
        Feature {
            key: "observation.state",
            kind: Kind::FloatVector(shapes.state_dim),
            names: Some(state_names(shapes)),
            description: format!(
                "The latest proprioceptive state measured at or before this frame. The replay \
                 holds the state only where it was measured for a chunk request (at decision \
                 frames, every {n} frames), not per frame: the frames after a decision repeat \
                 its state, and state_age says how many frames old it is. Nothing is \
                 interpolated."
            ),
        },
        Feature {
            key: "action",
            kind: Kind::FloatVector(shapes.action_dim),
            names: Some(action_names(shapes.action_dim)),
            description: "The action the controller issued at this frame, from its execution \
                          reports (frames before the first chunk: the hold it planned and \
                          announced)."
                .to_owned(),
        },
        scalar(
            "state_age",
            Kind::Int,
            "Frames between the measurement of observation.state and this frame (0 at a \
             decision frame)."
                .to_owned(),
        ),
        scalar(
            "intervention",
            Kind::Bool,
            "The frame lies in the execution window of a chunk the operator intervened on."
                .to_owned(),
        ),
        scalar(
            "excluded",
            Kind::Bool,
            format!(
                "The frame lies in the {}-frame span of a transition the learner left out of \
                 training (an off-schedule handover: late, fallback or rejected chunk).",
                2 * n
            ),
        ),
        scalar(
            "next.reward",
            Kind::Float,
            "Sparse terminal reward: the success label (1 success, 0 failure or abort) on the \
             episode's last exported frame, 0 elsewhere."
                .to_owned(),
        ),
        scalar(
            "next.done",
            Kind::Bool,
            "True on the episode's last exported frame.".to_owned(),
        ),
        scalar(
            "timestamp",
            Kind::Float,
            "frame_index / fps, seconds.".to_owned(),
        ),
        scalar(
            "frame_index",
            Kind::Int,
            "The control frame within the episode (episode frame 0 is the first after its \
             start)."
                .to_owned(),
        ),
        scalar(
            "episode_index",
            Kind::Int,
            "The episode within this dataset.".to_owned(),
        ),
        scalar(
            "index",
            Kind::Int,
            "The row within this dataset.".to_owned(),
        ),
        scalar(
            "task_index",
            Kind::Int,
            "The row of meta/tasks.parquet.".to_owned(),
        ),
    ]
}

/// S1's action dim names (`protocol::s1`), or `action_<i>` for another layout.
fn action_names(dims: usize) -> Vec<String> {
    use protocol::s1;
    if dims != s1::ACTION_DIMS {
        return (0..dims).map(|i| format!("action_{i}")).collect();
    }
    let mut names = Vec::with_capacity(dims);
    for effector in ["left_arm", "right_arm", "torso"] {
        for axis in ["x", "y", "z"] {
            names.push(format!("{effector}_{axis}"));
        }
        for r in 0..6 {
            names.push(format!("{effector}_rot6d_{r}"));
        }
    }
    names.extend(["left_gripper", "right_gripper", "head_pan", "head_tilt"].map(str::to_owned));
    names
}

/// S1's state dim names (the measured pose of every action dim, then the effector
/// velocities, then the rest by index), or `state_<i>` for another layout.
fn state_names(shapes: &Shapes) -> Vec<String> {
    use protocol::s1;
    let s = shapes.state_dim;
    if shapes.action_dim != s1::ACTION_DIMS || s != s1::STATE_DIMS {
        return (0..s).map(|i| format!("state_{i}")).collect();
    }
    let mut names: Vec<String> = action_names(s1::ACTION_DIMS)
        .into_iter()
        .map(|a| format!("measured_{a}"))
        .collect();
    for effector in ["left_arm", "right_arm", "torso"] {
        for axis in ["x", "y", "z"] {
            names.push(format!("{effector}_velocity_{axis}"));
        }
    }
    names.extend((names.len()..s).map(|i| format!("state_{i}")));
    names
}

/// Count, mean, sum of squared deviations, min and max per dim (merged with Chan's
/// update: exact for the whole dataset whatever the episode sizes).
#[derive(Debug, Clone, PartialEq)]
struct Moments {
    count: u64,
    mean: Vec<f64>,
    m2: Vec<f64>,
    min: Vec<f64>,
    max: Vec<f64>,
}

impl Moments {
    fn empty(width: usize) -> Self {
        Self {
            count: 0,
            mean: vec![0.0; width],
            m2: vec![0.0; width],
            min: vec![f64::INFINITY; width],
            max: vec![f64::NEG_INFINITY; width],
        }
    }

    /// Of `values`, rows of `width` (two passes).
    fn of(values: &[f64], width: usize) -> Self {
        let mut m = Self::empty(width);
        let rows = values.len() / width.max(1);
        if rows == 0 {
            return m;
        }
        m.count = rows as u64;
        for row in values.chunks_exact(width) {
            for (i, &v) in row.iter().enumerate() {
                m.mean[i] += v;
                m.min[i] = m.min[i].min(v);
                m.max[i] = m.max[i].max(v);
            }
        }
        for mean in &mut m.mean {
            *mean /= rows as f64;
        }
        for row in values.chunks_exact(width) {
            for (i, &v) in row.iter().enumerate() {
                m.m2[i] += (v - m.mean[i]).powi(2);
            }
        }
        m
    }

    fn merge(&mut self, other: &Self) {
        if other.count == 0 {
            return;
        }
        if self.count == 0 {
            *self = other.clone();
            return;
        }
        let (a, b) = (self.count as f64, other.count as f64);
        let total = a + b;
        for i in 0..self.mean.len() {
            let delta = other.mean[i] - self.mean[i];
            self.mean[i] += delta * b / total;
            self.m2[i] += other.m2[i] + delta * delta * a * b / total;
            self.min[i] = self.min[i].min(other.min[i]);
            self.max[i] = self.max[i].max(other.max[i]);
        }
        self.count += other.count;
    }

    /// Population standard deviation per dim (as numpy's `std`).
    fn std(&self) -> Vec<f64> {
        self.m2
            .iter()
            .map(|m2| (m2 / self.count.max(1) as f64).max(0.0).sqrt())
            .collect()
    }

    fn to_json(&self) -> Value {
        json!({
            "min": self.min,
            "max": self.max,
            "mean": self.mean,
            "std": self.std(),
            "count": [self.count],
        })
    }
}

/// The columns of the rows of several episodes, ready for a record batch.
#[derive(Debug, Default)]
struct Columns {
    state: Vec<f32>,
    action: Vec<f32>,
    state_age: Vec<i64>,
    intervention: Vec<bool>,
    excluded: Vec<bool>,
    reward: Vec<f32>,
    done: Vec<bool>,
    timestamp: Vec<f32>,
    frame_index: Vec<i64>,
    episode_index: Vec<i64>,
    index: Vec<i64>,
    task_index: Vec<i64>,
}

impl Columns {
    fn is_empty(&self) -> bool {
        self.index.is_empty()
    }

    /// Appends `rows` of dataset episode `episode` (its first row is dataset row `first`).
    fn push(&mut self, rows: &EpisodeRows, episode: i64, task: i64, first: i64, fps: u32) {
        self.state.extend_from_slice(&rows.state);
        self.action.extend_from_slice(&rows.action);
        self.state_age.extend_from_slice(&rows.state_age);
        self.intervention.extend_from_slice(&rows.intervention);
        self.excluded.extend_from_slice(&rows.excluded);
        self.reward.extend_from_slice(&rows.reward);
        self.done.extend_from_slice(&rows.done);
        for (f, index) in (0..rows.len as i64).zip(first..) {
            self.timestamp.push((f as f64 / f64::from(fps)) as f32);
            self.frame_index.push(f);
            self.episode_index.push(episode);
            self.index.push(index);
            self.task_index.push(task);
        }
    }

    /// Each feature's values as `f64` rows, in [`features`]' order (for the statistics).
    fn as_f64(&self) -> Vec<Vec<f64>> {
        let floats = |v: &[f32]| v.iter().map(|&x| f64::from(x)).collect::<Vec<_>>();
        let ints = |v: &[i64]| v.iter().map(|&x| x as f64).collect::<Vec<_>>();
        let bools = |v: &[bool]| {
            v.iter()
                .map(|&x| f64::from(u8::from(x)))
                .collect::<Vec<_>>()
        };
        vec![
            floats(&self.state),
            floats(&self.action),
            ints(&self.state_age),
            bools(&self.intervention),
            bools(&self.excluded),
            floats(&self.reward),
            bools(&self.done),
            floats(&self.timestamp),
            ints(&self.frame_index),
            ints(&self.episode_index),
            ints(&self.index),
            ints(&self.task_index),
        ]
    }

    fn batch(&self, schema: &SchemaRef, shapes: &Shapes) -> Result<RecordBatch> {
        let vector = |values: &[f32], width: usize| -> Result<ArrayRef> {
            let size = i32::try_from(width).map_err(|_| too_large("vector width"))?;
            Ok(Arc::new(FixedSizeListArray::try_new(
                item_field(),
                size,
                Arc::new(Float32Array::from(values.to_vec())),
                None,
            )?))
        };
        let columns: Vec<ArrayRef> = vec![
            vector(&self.state, shapes.state_dim)?,
            vector(&self.action, shapes.action_dim)?,
            Arc::new(Int64Array::from(self.state_age.clone())),
            Arc::new(BooleanArray::from(self.intervention.clone())),
            Arc::new(BooleanArray::from(self.excluded.clone())),
            Arc::new(Float32Array::from(self.reward.clone())),
            Arc::new(BooleanArray::from(self.done.clone())),
            Arc::new(Float32Array::from(self.timestamp.clone())),
            Arc::new(Int64Array::from(self.frame_index.clone())),
            Arc::new(Int64Array::from(self.episode_index.clone())),
            Arc::new(Int64Array::from(self.index.clone())),
            Arc::new(Int64Array::from(self.task_index.clone())),
        ];
        Ok(RecordBatch::try_new(schema.clone(), columns)?)
    }
}

/// One row of the episodes table.
#[derive(Debug)]
struct EpisodeEntry {
    task: String,
    length: i64,
    from: i64,
    stats: Vec<Moments>,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ExportError + '_ {
    move |source| ExportError::Io {
        path: path.to_owned(),
        source,
    }
}

fn too_large(what: &str) -> ExportError {
    ExportError::TooLarge(what.to_owned())
}

/// Checks that `out` is new or an empty folder.
fn check_out(out: &Path) -> Result<()> {
    match std::fs::metadata(out) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(io(out)(e)),
        Ok(m) if !m.is_dir() => Err(ExportError::OutNotAFolder(out.to_owned())),
        Ok(_) => {
            let mut entries = std::fs::read_dir(out).map_err(io(out))?;
            if entries.next().is_some() {
                Err(ExportError::OutNotEmpty(out.to_owned()))
            } else {
                Ok(())
            }
        }
    }
}

/// Exports the replay store of the run folder `run` into a new LeRobotDataset v3.0 folder
/// `out` (see the module's documentation), calling `progress` after each replay episode.
pub fn export(
    run: &Path,
    out: &Path,
    options: &ExportOptions,
    progress: &mut dyn FnMut(&Progress),
) -> Result<ExportSummary> {
    if !run.is_dir() {
        return Err(ExportError::NoRunFolder(run.to_owned()));
    }
    let replay = crate::run::replay_path(run);
    if !replay.is_file() {
        return Err(ExportError::NoReplay(replay));
    }
    check_out(out)?;
    if options.fps == 0 {
        return Err(ExportError::InvalidOption(
            "fps must be at least 1".to_owned(),
        ));
    }
    let store = ReplayStore::open_read_only(&replay)?;
    let records = store.episodes()?;
    // Written beside `out` under a temporary name, renamed into place when complete.
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "lerobot".to_owned());
    let parent = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_owned(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&parent).map_err(io(&parent))?;
    let staging = parent.join(format!(".{name}.partial-{}", std::process::id()));
    if staging.exists() {
        std::fs::remove_dir_all(&staging).map_err(io(&staging))?;
    }
    let written = write_dataset(&store, &records, &staging, options, progress);
    let summary = match written {
        Ok(summary) => summary,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&staging);
            return Err(e);
        }
    };
    // `out` was checked to be missing or empty; rename replaces an empty folder.
    if let Err(e) = check_out(out).and_then(|()| std::fs::rename(&staging, out).map_err(io(out))) {
        let _ = std::fs::remove_dir_all(&staging);
        return Err(e);
    }
    Ok(ExportSummary {
        out: out.to_owned(),
        ..summary
    })
}

fn write_dataset(
    store: &ReplayStore,
    records: &[EpisodeRecord],
    dir: &Path,
    options: &ExportOptions,
    progress: &mut dyn FnMut(&Progress),
) -> Result<ExportSummary> {
    let shapes = store.shapes().clone();
    let features = features(&shapes);
    for sub in ["data/chunk-000", "meta/episodes/chunk-000"] {
        let path = dir.join(sub);
        std::fs::create_dir_all(&path).map_err(io(&path))?;
    }
    let data_path = dir.join(DATA_FILE);
    let schema: SchemaRef = Arc::new(Schema::new(
        features
            .iter()
            .map(|f| Field::new(f.key, f.kind.arrow(), true))
            .collect::<Vec<_>>(),
    ));
    let parquet_error = |path: &Path| {
        let path = path.to_owned();
        move |source| ExportError::Parquet { path, source }
    };
    let file = File::create(&data_path).map_err(io(&data_path))?;
    let mut writer =
        ArrowWriter::try_new(file, schema.clone(), None).map_err(parquet_error(&data_path))?;

    let mut tasks: Vec<String> = Vec::new();
    let mut episodes: Vec<EpisodeEntry> = Vec::new();
    let mut left_out = Vec::new();
    let mut totals: Vec<Moments> = features
        .iter()
        .map(|f| Moments::empty(f.kind.width()))
        .collect();
    let mut pending = Columns::default();
    let mut pending_episodes = 0usize;
    let mut frames: i64 = 0;
    let total = records.len() as u64;
    for (done, record) in records.iter().enumerate() {
        let transitions = store.episode_transitions(record.id)?;
        let terminal = terminal_reward(record.outcome) as f32;
        match episode_rows(&transitions, &shapes, terminal) {
            Err(reason) => left_out.push(LeftOut {
                replay_episode: record.id.0,
                reason,
            }),
            Ok(rows) => {
                let task = match tasks.iter().position(|t| *t == record.meta.task) {
                    Some(i) => i,
                    None => {
                        tasks.push(record.meta.task.clone());
                        tasks.len() - 1
                    }
                };
                let episode = i64::try_from(episodes.len()).map_err(|_| too_large("episodes"))?;
                let task = i64::try_from(task).map_err(|_| too_large("tasks"))?;
                let length = i64::try_from(rows.len).map_err(|_| too_large("episode length"))?;
                let mut one = Columns::default();
                one.push(&rows, episode, task, frames, options.fps);
                let stats: Vec<Moments> = one
                    .as_f64()
                    .iter()
                    .zip(&features)
                    .map(|(values, f)| Moments::of(values, f.kind.width()))
                    .collect();
                for (t, s) in totals.iter_mut().zip(&stats) {
                    t.merge(s);
                }
                pending.push(&rows, episode, task, frames, options.fps);
                pending_episodes += 1;
                episodes.push(EpisodeEntry {
                    task: record.meta.task.clone(),
                    length,
                    from: frames,
                    stats,
                });
                frames = frames
                    .checked_add(length)
                    .ok_or_else(|| too_large("frames"))?;
                if pending_episodes >= EPISODES_PER_BATCH {
                    let batch = pending.batch(&schema, &shapes)?;
                    writer.write(&batch).map_err(parquet_error(&data_path))?;
                    pending = Columns::default();
                    pending_episodes = 0;
                }
            }
        }
        progress(&Progress {
            done: done as u64 + 1,
            total,
            frames: frames as u64,
        });
    }
    if episodes.is_empty() {
        return Err(ExportError::NothingToExport {
            path: store.path().to_owned(),
            left_out: left_out.len(),
        });
    }
    if !pending.is_empty() {
        let batch = pending.batch(&schema, &shapes)?;
        writer.write(&batch).map_err(parquet_error(&data_path))?;
    }
    writer.close().map_err(parquet_error(&data_path))?;

    write_episodes(&dir.join(EPISODES_FILE), &episodes, &features)?;
    write_tasks(&dir.join(TASKS_FILE), &tasks)?;
    let stats: serde_json::Map<String, Value> = features
        .iter()
        .zip(&totals)
        .map(|(f, m)| (f.key.to_owned(), m.to_json()))
        .collect();
    write_json(&dir.join(STATS_FILE), &Value::Object(stats))?;
    let info = info_json(&features, options, episodes.len(), frames, tasks.len());
    write_json(&dir.join(INFO_FILE), &info)?;
    Ok(ExportSummary {
        out: dir.to_owned(),
        episodes: episodes.len() as u64,
        frames: frames as u64,
        tasks,
        left_out,
    })
}

fn info_json(
    features: &[Feature],
    options: &ExportOptions,
    episodes: usize,
    frames: i64,
    tasks: usize,
) -> Value {
    let features: serde_json::Map<String, Value> = features
        .iter()
        .map(|f| {
            (
                f.key.to_owned(),
                json!({
                    "dtype": f.kind.dtype(),
                    "shape": [f.kind.width()],
                    "names": f.names,
                    "description": f.description,
                }),
            )
        })
        .collect();
    json!({
        "codebase_version": CODEBASE_VERSION,
        "robot_type": options.robot_type,
        "total_episodes": episodes,
        "total_frames": frames,
        "total_tasks": tasks,
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILES_SIZE_IN_MB,
        "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB,
        "fps": options.fps,
        "splits": { "train": format!("0:{episodes}") },
        "data_path": DATA_PATH,
        "video_path": Value::Null,
        "features": features,
    })
}

fn write_json(path: &Path, value: &Value) -> Result<()> {
    let mut text = serde_json::to_string_pretty(value).map_err(|e| ExportError::Io {
        path: path.to_owned(),
        source: std::io::Error::other(e),
    })?;
    text.push('\n');
    std::fs::write(path, text).map_err(io(path))
}

/// Writes one record batch as a parquet file, with extra key-value metadata.
fn write_parquet(path: &Path, batch: &RecordBatch, metadata: Vec<KeyValue>) -> Result<()> {
    let parquet_error = |source| ExportError::Parquet {
        path: path.to_owned(),
        source,
    };
    let file = File::create(path).map_err(io(path))?;
    let mut writer = ArrowWriter::try_new(file, batch.schema(), None).map_err(parquet_error)?;
    writer.write(batch).map_err(parquet_error)?;
    for kv in metadata {
        writer.append_key_value_metadata(kv);
    }
    writer.close().map_err(parquet_error)?;
    Ok(())
}

fn list_f64(rows: impl Iterator<Item = Vec<f64>>) -> ArrayRef {
    let mut b = ListBuilder::new(arrow_array::builder::Float64Builder::new());
    for row in rows {
        b.values().append_slice(&row);
        b.append(true);
    }
    Arc::new(b.finish())
}

fn list_i64(rows: impl Iterator<Item = Vec<i64>>) -> ArrayRef {
    let mut b = ListBuilder::new(arrow_array::builder::Int64Builder::new());
    for row in rows {
        b.values().append_slice(&row);
        b.append(true);
    }
    Arc::new(b.finish())
}

/// `meta/episodes/chunk-000/file-000.parquet`.
fn write_episodes(path: &Path, episodes: &[EpisodeEntry], features: &[Feature]) -> Result<()> {
    let mut fields = Vec::new();
    let mut columns: Vec<ArrayRef> = Vec::new();
    let mut push = |name: String, array: ArrayRef| {
        fields.push(Field::new(name, array.data_type().clone(), true));
        columns.push(array);
    };
    let int = |values: Vec<i64>| -> ArrayRef { Arc::new(Int64Array::from(values)) };
    let count = episodes.len();
    push("episode_index".to_owned(), int((0..count as i64).collect()));
    let mut tasks = ListBuilder::new(StringBuilder::new());
    for e in episodes {
        tasks.values().append_value(&e.task);
        tasks.append(true);
    }
    push("tasks".to_owned(), Arc::new(tasks.finish()));
    push(
        "length".to_owned(),
        int(episodes.iter().map(|e| e.length).collect()),
    );
    push("data/chunk_index".to_owned(), int(vec![0; count]));
    push("data/file_index".to_owned(), int(vec![0; count]));
    push(
        "dataset_from_index".to_owned(),
        int(episodes.iter().map(|e| e.from).collect()),
    );
    push(
        "dataset_to_index".to_owned(),
        int(episodes.iter().map(|e| e.from + e.length).collect()),
    );
    push("meta/episodes/chunk_index".to_owned(), int(vec![0; count]));
    push("meta/episodes/file_index".to_owned(), int(vec![0; count]));
    for (i, f) in features.iter().enumerate() {
        let stats = || episodes.iter().map(move |e| &e.stats[i]);
        let key = f.key;
        push(
            format!("stats/{key}/min"),
            list_f64(stats().map(|m| m.min.clone())),
        );
        push(
            format!("stats/{key}/max"),
            list_f64(stats().map(|m| m.max.clone())),
        );
        push(
            format!("stats/{key}/mean"),
            list_f64(stats().map(|m| m.mean.clone())),
        );
        push(
            format!("stats/{key}/std"),
            list_f64(stats().map(Moments::std)),
        );
        push(
            format!("stats/{key}/count"),
            list_i64(stats().map(|m| vec![m.count as i64])),
        );
    }
    let batch = RecordBatch::try_new(Arc::new(Schema::new(fields)), columns)?;
    write_parquet(path, &batch, Vec::new())
}

/// `meta/tasks.parquet`: the task string as the pandas index (named `task`), and
/// `task_index`, as pandas' `DataFrame.to_parquet` writes a frame indexed by task.
fn write_tasks(path: &Path, tasks: &[String]) -> Result<()> {
    let pandas = json!({
        "index_columns": ["task"],
        "column_indexes": [{
            "name": null,
            "field_name": null,
            "pandas_type": "unicode",
            "numpy_type": "object",
            "metadata": {"encoding": "UTF-8"},
        }],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": null,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": null,
            },
        ],
        "creator": {"library": "smoothrl", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.3",
    })
    .to_string();
    let schema = Schema::new_with_metadata(
        vec![
            Field::new("task_index", DataType::Int64, true),
            Field::new("task", DataType::Utf8, true),
        ],
        HashMap::from([("pandas".to_owned(), pandas.clone())]),
    );
    let batch = RecordBatch::try_new(
        Arc::new(schema),
        vec![
            Arc::new(Int64Array::from(
                (0..tasks.len() as i64).collect::<Vec<_>>(),
            )),
            Arc::new(StringArray::from(tasks.to_vec())),
        ],
    )?;
    write_parquet(
        path,
        &batch,
        vec![KeyValue::new("pandas".to_owned(), pandas)],
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// n = 2, 3 action dims, 2 state dims; transition k's values encode k.
    fn shapes() -> Shapes {
        Shapes {
            z_dim: 1,
            state_dim: 2,
            action_dim: 3,
            region_frames: 2,
            trainable_dims: vec![0],
        }
    }

    /// The action issued at frame `f`: every dim encodes the frame.
    fn issued(f: usize) -> Vec<f32> {
        (0..3).map(|i| f as f32 + i as f32 * 0.1).collect()
    }

    fn window(first: usize) -> Vec<f32> {
        (first..first + 2).flat_map(issued).collect()
    }

    fn state(k: usize) -> Vec<f32> {
        vec![k as f32 * 10.0, -(k as f32)]
    }

    /// An episode of `count` transitions, the last two terminal.
    fn episode(count: usize) -> Vec<Transition> {
        (0..count)
            .map(|k| {
                let done = k + 2 >= count;
                Transition {
                    seq: k as u32,
                    frame: (k * 2) as u32,
                    state: state(k),
                    z: vec![0.0],
                    committed: window(k * 2),
                    executed: window(k * 2 + 2),
                    target: vec![0.0; 12],
                    reference: vec![0.0; 12],
                    reward: 0.0,
                    next_state: if done { vec![0.0; 2] } else { state(k + 2) },
                    next_z: vec![0.0],
                    next_reference: vec![0.0; 12],
                    next_committed: vec![0.0; 6],
                    done,
                    intervened: k == 1,
                    excluded: k == 3,
                }
            })
            .collect()
    }

    #[test]
    fn rows_cover_every_frame_with_a_known_action() {
        let ts = episode(5);
        let rows = episode_rows(&ts, &shapes(), 1.0).expect("rows");
        // Decisions 0..=4: frames [0, (4 + 2)·2).
        assert_eq!(rows.len, 12);
        for f in 0..12 {
            assert_eq!(rows.action[f * 3..f * 3 + 3], issued(f)[..], "frame {f}");
        }
        // States: decisions at 0, 2, 4, 6, 8; transition 2's next state at 8 (= decision
        // 4's), the terminal ones give none: frames 10, 11 keep decision 4's state.
        let ages: Vec<i64> = rows.state_age.clone();
        assert_eq!(ages, [0, 1, 0, 1, 0, 1, 0, 1, 0, 1, 2, 3]);
        assert_eq!(rows.state[10 * 2..11 * 2], state(4)[..]);
        assert_eq!(rows.state[3 * 2..4 * 2], state(1)[..]);
        // Chunk 1 executes over [4, 6).
        let intervened: Vec<usize> = (0..12).filter(|&f| rows.intervention[f]).collect();
        assert_eq!(intervened, [4, 5]);
        // Transition 3 spans [6, 10).
        let excluded: Vec<usize> = (0..12).filter(|&f| rows.excluded[f]).collect();
        assert_eq!(excluded, [6, 7, 8, 9]);
        assert_eq!(rows.done.iter().filter(|&&d| d).count(), 1);
        assert!(rows.done[11]);
        assert_eq!(rows.reward[11], 1.0);
        assert_eq!(rows.reward.iter().sum::<f32>(), 1.0);
    }

    #[test]
    fn next_states_fill_in_where_no_decision_was_stored() {
        // Only 3 transitions: decision 3's state is known from transition 1's next state...
        let mut ts = episode(3);
        ts[0].done = false;
        ts[0].next_state = state(2);
        ts[1].done = false;
        ts[1].next_state = state(3);
        let rows = episode_rows(&ts, &shapes(), 0.0).expect("rows");
        assert_eq!(rows.len, 8);
        // ...measured at frame 6.
        assert_eq!(rows.state_age[6..], [0, 1]);
        assert_eq!(rows.state[6 * 2..7 * 2], state(3)[..]);
        assert_eq!(rows.reward.iter().sum::<f32>(), 0.0);
    }

    #[test]
    fn episodes_that_cannot_be_exported_exactly_say_why() {
        let why = |ts: &[Transition]| {
            episode_rows(ts, &shapes(), 1.0).expect_err("the episode is refused")
        };
        assert!(why(&[]).contains("no transition"));
        let mut gap = episode(5);
        gap.remove(2);
        assert!(why(&gap).contains("gap"));
        let mut off_grid = episode(5);
        off_grid[1].frame = 3;
        assert!(why(&off_grid).contains("k·n"));
        let mut disagree = episode(5);
        disagree[2].committed[0] += 1.0;
        assert!(why(&disagree).contains("differently"));
        let mut next = episode(5);
        next[0].next_state[0] += 1.0;
        assert!(why(&next).contains("next state"));
        let mut short = episode(5);
        short[4].executed.pop();
        assert!(why(&short).contains("layout"));
    }

    #[test]
    fn merged_moments_equal_those_of_all_rows() {
        let a: Vec<f64> = vec![1.0, 10.0, 2.0, 20.0, 4.0, 40.0];
        let b: Vec<f64> = vec![-3.0, 5.0];
        let mut merged = Moments::of(&a, 2);
        merged.merge(&Moments::of(&b, 2));
        let all: Vec<f64> = a.iter().chain(&b).copied().collect();
        let direct = Moments::of(&all, 2);
        assert_eq!(merged.count, 4);
        for i in 0..2 {
            assert!((merged.mean[i] - direct.mean[i]).abs() < 1e-12);
            assert!((merged.std()[i] - direct.std()[i]).abs() < 1e-12);
            assert_eq!(merged.min[i], direct.min[i]);
            assert_eq!(merged.max[i], direct.max[i]);
        }
        // numpy: np.std([1, 2, 4, -3]) = 2.5495...
        assert!((direct.std()[0] - 2.549_509_756_796_392).abs() < 1e-12);
    }

    #[test]
    fn s1_names_cover_every_dim() {
        let s1 = Shapes::s1(4);
        let actions = action_names(s1.action_dim);
        assert_eq!(actions.len(), 31);
        assert_eq!(actions[9], "right_arm_x");
        assert_eq!(actions[protocol::s1::HEAD_TILT], "head_tilt");
        let states = state_names(&s1);
        assert_eq!(states.len(), 64);
        assert_eq!(states[protocol::s1::VELOCITY_BASE], "left_arm_velocity_x");
        assert_eq!(states[63], "state_63");
    }
}
