//! `export::lerobot`: a replay store built from scripted episodes is exported, and every
//! file is read back with the parquet crate and compared with the replay's transitions;
//! then with python's pyarrow and pandas (`cargo xtask setup` installs them into
//! `.deps/python`), as LeRobot reads a dataset.

#![allow(clippy::unwrap_used)]

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int64Type};
use arrow_array::{Array, RecordBatch};
use arrow_schema::DataType;
use host_core::scripted::ScriptedEnvironment;
use host_core::{Environment, NoOperator};
use host_learner::learner::transition::transitions_from_log;
use host_learner::learner::{EpisodeMeta, LearnerError, ReplayStore, Shapes, Transition};
use host_learner::net_actor::NetActor;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use protocol::messages::Outcome;
use smoothrl::export::lerobot::{self, ExportError, ExportOptions, ExportSummary};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::Command;

const N: usize = protocol::s1::REGION_FRAMES;
const D: usize = protocol::s1::ACTION_DIMS;
const S: usize = protocol::s1::STATE_DIMS;

fn shapes() -> Shapes {
    Shapes::s1(ScriptedEnvironment::default().token_dims())
}

/// A run folder whose replay holds `episodes` scripted episodes: outcomes alternate
/// (success first), episode 1 has an intervened chunk (decision 2) and episode 2 an
/// excluded transition (decision 3). Returns the stored transitions of each episode.
fn build_run(run: &Path, episodes: u32) -> Vec<(Outcome, Vec<Transition>)> {
    build_run_edited(run, episodes, |_, _| {})
}

/// [`build_run`], each episode's transitions passed through `edit` (its index, them)
/// before they are stored.
fn build_run_edited(
    run: &Path,
    episodes: u32,
    edit: impl Fn(u32, &mut Vec<Transition>),
) -> Vec<(Outcome, Vec<Transition>)> {
    std::fs::create_dir_all(run).unwrap();
    let mut store = ReplayStore::open(&run.join("replay.sqlite"), &shapes()).unwrap();
    let mut env = ScriptedEnvironment::default();
    let mut out = Vec::new();
    for e in 0..episodes {
        let info = env.training_episode(5, e + 1);
        let log = env
            .run_episode(&info, &mut NetActor::new(None, None), &mut NoOperator)
            .unwrap();
        let (mut transitions, _) = transitions_from_log(&log, &shapes(), 0.99).unwrap();
        assert!(
            transitions.len() >= 3,
            "a scripted episode has several windows"
        );
        if e == 1 {
            transitions[2].intervened = true;
        }
        if e == 2 {
            transitions[3].excluded = true;
        }
        edit(e, &mut transitions);
        let outcome = if e % 2 == 0 {
            Outcome::Success
        } else {
            Outcome::Failure
        };
        let id = store
            .begin_episode(&EpisodeMeta {
                task: "toss".to_owned(),
                configuration: info.configuration,
                seed: info.seed,
            })
            .unwrap();
        store
            .finish_episode(id, outcome, u32::from(e == 1), &transitions)
            .unwrap();
        out.push((outcome, transitions));
    }
    out
}

fn read_parquet(path: &Path) -> (Vec<RecordBatch>, Vec<(String, Option<String>)>) {
    let builder = ParquetRecordBatchReaderBuilder::try_new(File::open(path).unwrap()).unwrap();
    let kv = builder
        .metadata()
        .file_metadata()
        .key_value_metadata()
        .map(|kv| {
            kv.iter()
                .map(|k| (k.key.clone(), k.value.clone()))
                .collect()
        })
        .unwrap_or_default();
    let batches = builder
        .with_batch_size(1 << 20)
        .build()
        .unwrap()
        .collect::<Result<Vec<_>, _>>()
        .unwrap();
    (batches, kv)
}

/// One table as one batch (every file read here is small).
fn table(path: &Path) -> RecordBatch {
    let (batches, _) = read_parquet(path);
    assert_eq!(batches.len(), 1, "{}", path.display());
    batches.into_iter().next().unwrap()
}

fn floats(batch: &RecordBatch, name: &str) -> Vec<f32> {
    batch
        .column_by_name(name)
        .unwrap()
        .as_primitive::<Float32Type>()
        .values()
        .to_vec()
}

fn ints(batch: &RecordBatch, name: &str) -> Vec<i64> {
    batch
        .column_by_name(name)
        .unwrap()
        .as_primitive::<Int64Type>()
        .values()
        .to_vec()
}

fn bools(batch: &RecordBatch, name: &str) -> Vec<bool> {
    let a = batch.column_by_name(name).unwrap().as_boolean();
    (0..a.len()).map(|i| a.value(i)).collect()
}

/// The rows of a `fixed_size_list<float32>` column, flattened, after checking its width.
fn vectors(batch: &RecordBatch, name: &str, width: i32) -> Vec<f32> {
    let column = batch.column_by_name(name).unwrap();
    match column.data_type() {
        DataType::FixedSizeList(item, w) => {
            assert_eq!(
                (*w, item.data_type()),
                (width, &DataType::Float32),
                "{name}"
            );
        }
        other => panic!("{name} is {other}, not fixed_size_list<float32>"),
    }
    let list = column.as_fixed_size_list();
    list.values()
        .as_primitive::<Float32Type>()
        .values()
        .to_vec()
}

fn export(run: &Path, out: &Path) -> Result<ExportSummary, ExportError> {
    let mut calls = 0u64;
    let summary = lerobot::export(run, out, &ExportOptions::default(), &mut |p| {
        calls += 1;
        assert_eq!(p.done, calls);
    });
    if let Ok(s) = &summary {
        assert_eq!(
            calls,
            s.episodes + s.left_out.len() as u64,
            "progress per episode"
        );
    }
    summary
}

#[test]
fn an_export_holds_every_issued_action_of_the_replay() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let stored = build_run(&run, 4);
    let out = dir.path().join("dataset");
    let summary = export(&run, &out).unwrap();
    assert_eq!(summary.episodes, 4);
    assert!(summary.left_out.is_empty(), "{:?}", summary.left_out);
    assert_eq!(summary.tasks, ["toss"]);
    assert_eq!(summary.out, out);
    let text = summary.to_string();
    assert!(text.contains("exported 4 episodes"), "{text}");

    // The data file: its types, then every row against the replay.
    let data = table(&out.join("data/chunk-000/file-000.parquet"));
    for (name, dtype) in [
        ("timestamp", DataType::Float32),
        ("frame_index", DataType::Int64),
        ("episode_index", DataType::Int64),
        ("index", DataType::Int64),
        ("task_index", DataType::Int64),
        ("state_age", DataType::Int64),
        ("next.reward", DataType::Float32),
        ("next.done", DataType::Boolean),
        ("intervention", DataType::Boolean),
        ("excluded", DataType::Boolean),
    ] {
        let field = data.schema().field_with_name(name).unwrap().clone();
        assert_eq!(field.data_type(), &dtype, "{name}");
    }
    let actions = vectors(&data, "action", D as i32);
    let states = vectors(&data, "observation.state", S as i32);
    let episode_index = ints(&data, "episode_index");
    let frame_index = ints(&data, "frame_index");
    let index = ints(&data, "index");
    let state_age = ints(&data, "state_age");
    let done = bools(&data, "next.done");
    let reward = floats(&data, "next.reward");
    let intervention = bools(&data, "intervention");
    let excluded = bools(&data, "excluded");
    let timestamp = floats(&data, "timestamp");
    assert!(ints(&data, "task_index").iter().all(|&t| t == 0));
    let rows = data.num_rows();
    assert_eq!(
        index,
        (0..rows as i64).collect::<Vec<_>>(),
        "contiguous index"
    );

    let mut row = 0usize;
    let mut bounds = Vec::new();
    for (e, (outcome, transitions)) in stored.iter().enumerate() {
        // Decisions 0..=K cover frames [0, (K + 2)·n).
        let len = (transitions.len() + 1) * N;
        bounds.push((row as i64, (row + len) as i64));
        for f in 0..len {
            let r = row + f;
            assert_eq!(episode_index[r], e as i64);
            assert_eq!(frame_index[r], f as i64);
            assert!((timestamp[r] - f as f32 / 30.0).abs() < 1e-6);
            let expected: &[f32] = if f < N {
                &transitions[0].committed[f * D..(f + 1) * D]
            } else {
                let k = f / N - 1;
                let o = f - (k + 1) * N;
                &transitions[k].executed[o * D..(o + 1) * D]
            };
            assert_eq!(
                &actions[r * D..(r + 1) * D],
                expected,
                "episode {e} frame {f}"
            );
            // The state: decision ⌊f/n⌋'s where that decision was stored.
            let k = f / N;
            if k < transitions.len() {
                assert_eq!(state_age[r], (f % N) as i64);
                assert_eq!(&states[r * S..(r + 1) * S], &transitions[k].state[..]);
            } else {
                assert!(state_age[r] >= (f % N) as i64);
            }
            let last = f == len - 1;
            assert_eq!(done[r], last, "episode {e} frame {f}");
            let want = if last && *outcome == Outcome::Success {
                1.0
            } else {
                0.0
            };
            assert_eq!(reward[r], want, "episode {e} frame {f}");
            let chunk_intervened = f >= N && transitions[f / N - 1].intervened;
            assert_eq!(intervention[r], chunk_intervened);
            assert_eq!(intervention[r], e == 1 && (3 * N..4 * N).contains(&f));
            assert_eq!(excluded[r], e == 2 && (3 * N..5 * N).contains(&f));
        }
        row += len;
    }
    assert_eq!(row, rows);

    // The episodes table.
    let episodes = table(&out.join("meta/episodes/chunk-000/file-000.parquet"));
    assert_eq!(episodes.num_rows(), 4);
    assert_eq!(ints(&episodes, "episode_index"), [0, 1, 2, 3]);
    let from = ints(&episodes, "dataset_from_index");
    let to = ints(&episodes, "dataset_to_index");
    assert_eq!(
        from.iter()
            .zip(&to)
            .map(|(a, b)| (*a, *b))
            .collect::<Vec<_>>(),
        bounds
    );
    let lengths = ints(&episodes, "length");
    assert!(lengths.iter().zip(&bounds).all(|(l, (a, b))| *l == b - a));
    assert!(ints(&episodes, "data/chunk_index").iter().all(|&i| i == 0));
    assert!(ints(&episodes, "data/file_index").iter().all(|&i| i == 0));
    let tasks = episodes.column_by_name("tasks").unwrap().as_list::<i32>();
    for i in 0..4 {
        let t = tasks.value(i);
        let t = t.as_string::<i32>();
        assert_eq!((t.len(), t.value(0)), (1, "toss"));
    }
    // Per-episode statistics: the action's max of episode 0 over its rows.
    let max = episodes
        .column_by_name("stats/action/max")
        .unwrap()
        .as_list::<i32>()
        .value(0);
    let max = max.as_primitive::<Float64Type>().values().to_vec();
    assert_eq!(max.len(), D);
    let (a, b) = bounds[0];
    for (dim, m) in max.iter().enumerate() {
        let want = (a..b)
            .map(|r| actions[r as usize * D + dim])
            .fold(f32::NEG_INFINITY, f32::max);
        assert_eq!(*m, f64::from(want));
    }
    let count = episodes
        .column_by_name("stats/action/count")
        .unwrap()
        .as_list::<i32>()
        .value(1);
    assert_eq!(
        count.as_primitive::<Int64Type>().values().to_vec(),
        [bounds[1].1 - bounds[1].0]
    );

    // The tasks table: the task string, its index, and pandas' index metadata.
    let (batches, kv) = read_parquet(&out.join("meta/tasks.parquet"));
    let tasks = batches[0].clone();
    assert_eq!(ints(&tasks, "task_index"), [0]);
    assert_eq!(
        tasks
            .column_by_name("task")
            .unwrap()
            .as_string::<i32>()
            .value(0),
        "toss"
    );
    let pandas = kv
        .iter()
        .find(|(k, _)| k == "pandas")
        .and_then(|(_, v)| v.clone())
        .expect("pandas metadata");
    let pandas: serde_json::Value = serde_json::from_str(&pandas).unwrap();
    assert_eq!(pandas["index_columns"], serde_json::json!(["task"]));

    // info.json and stats.json.
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("meta/info.json")).unwrap())
            .unwrap();
    assert_eq!(info["codebase_version"], "v3.0");
    assert_eq!(info["fps"], 30);
    assert_eq!(info["total_episodes"], 4);
    assert_eq!(info["total_frames"], rows as u64);
    assert_eq!(info["total_tasks"], 1);
    assert_eq!(info["splits"]["train"], "0:4");
    assert!(info["video_path"].is_null());
    assert_eq!(
        info["data_path"],
        "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    );
    assert_eq!(info["features"]["action"]["shape"], serde_json::json!([D]));
    assert_eq!(info["features"]["action"]["dtype"], "float32");
    assert_eq!(
        info["features"]["action"]["names"]
            .as_array()
            .unwrap()
            .len(),
        D
    );
    assert_eq!(info["features"]["next.done"]["dtype"], "bool");
    assert_eq!(info["features"]["index"]["dtype"], "int64");
    for name in data.schema().fields().iter().map(|f| f.name().clone()) {
        assert!(info["features"].get(&name).is_some(), "{name} in info.json");
    }
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("meta/stats.json")).unwrap())
            .unwrap();
    assert_eq!(stats["action"]["count"], serde_json::json!([rows]));
    let mean0 = actions
        .iter()
        .step_by(D)
        .map(|&x| f64::from(x))
        .sum::<f64>()
        / rows as f64;
    assert!((stats["action"]["mean"][0].as_f64().unwrap() - mean0).abs() < 1e-6);
    assert_eq!(
        stats["index"]["max"],
        serde_json::json!([rows as f64 - 1.0])
    );
    assert_eq!(
        stats["next.done"]["mean"][0].as_f64().unwrap(),
        4.0 / rows as f64
    );
    // Nothing is left beside the dataset.
    let siblings: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
    assert_eq!(siblings.len(), 2, "run and dataset only");
}

#[test]
fn bad_inputs_and_an_occupied_out_are_typed_errors() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let err = export(&dir.path().join("nowhere"), &out).unwrap_err();
    assert!(matches!(err, ExportError::NoRunFolder(_)), "{err}");
    let empty_run = dir.path().join("empty-run");
    std::fs::create_dir(&empty_run).unwrap();
    let err = export(&empty_run, &out).unwrap_err();
    assert!(matches!(err, ExportError::NoReplay(_)), "{err}");
    assert!(err.to_string().contains("replay.sqlite"), "{err}");

    let run = dir.path().join("run");
    build_run(&run, 1);
    // An --out holding a file is refused and left as it was.
    let occupied = dir.path().join("occupied");
    std::fs::create_dir(&occupied).unwrap();
    std::fs::write(occupied.join("keep.txt"), "mine").unwrap();
    let err = export(&run, &occupied).unwrap_err();
    assert!(matches!(err, ExportError::OutNotEmpty(_)), "{err}");
    assert_eq!(std::fs::read_dir(&occupied).unwrap().count(), 1);
    assert_eq!(
        std::fs::read_to_string(occupied.join("keep.txt")).unwrap(),
        "mine"
    );
    let file = dir.path().join("a-file");
    std::fs::write(&file, "x").unwrap();
    let err = export(&run, &file).unwrap_err();
    assert!(matches!(err, ExportError::OutNotAFolder(_)), "{err}");
    // An empty folder is fine.
    let empty_out = dir.path().join("empty-out");
    std::fs::create_dir(&empty_out).unwrap();
    export(&run, &empty_out).unwrap();
    assert!(empty_out.join("meta/info.json").is_file());
    // A second export into it is refused.
    let err = export(&run, &empty_out).unwrap_err();
    assert!(matches!(err, ExportError::OutNotEmpty(_)), "{err}");

    // A damaged replay: pages scribbled over.
    let damaged = dir.path().join("damaged");
    build_run(&damaged, 30);
    let db = damaged.join("replay.sqlite");
    let mut bytes = std::fs::read(&db).unwrap();
    assert!(bytes.len() > 8 * 4096, "{} bytes", bytes.len());
    for b in &mut bytes[3 * 4096..5 * 4096] {
        *b = 0xA5;
    }
    std::fs::write(&db, &bytes).unwrap();
    let err = export(&damaged, &dir.path().join("from-damaged")).unwrap_err();
    assert!(
        matches!(err, ExportError::Replay(LearnerError::ReplayDamaged { .. })),
        "{err}"
    );
    assert!(!dir.path().join("from-damaged").exists());
    assert_eq!(
        std::fs::read(&db).unwrap(),
        bytes,
        "the replay is only read"
    );
    // Not a database at all.
    let junk = dir.path().join("junk");
    std::fs::create_dir(&junk).unwrap();
    std::fs::write(junk.join("replay.sqlite"), vec![7u8; 3 * 4096]).unwrap();
    let err = export(&junk, &dir.path().join("from-junk")).unwrap_err();
    assert!(
        matches!(err, ExportError::Replay(LearnerError::ReplayDamaged { .. })),
        "{err}"
    );
}

#[test]
fn an_episode_with_a_gap_is_left_out_and_named() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    // Decision 2 of the second episode has no transition (stored so: a row deleted
    // behind the store's back would fail its episode's checksum instead).
    let stored = build_run_edited(&run, 3, |e, transitions| {
        if e == 1 {
            let removed = transitions.remove(2);
            assert_eq!(removed.seq, 2);
        }
    });
    let out = dir.path().join("dataset");
    let summary = export(&run, &out).unwrap();
    assert_eq!(summary.episodes, 2);
    assert_eq!(summary.left_out.len(), 1);
    assert_eq!(summary.left_out[0].replay_episode, 2);
    assert!(
        summary.left_out[0].reason.contains("gap"),
        "{}",
        summary.left_out[0].reason
    );
    assert!(summary.to_string().contains("left out replay episode 2"));
    let frames: usize = [&stored[0].1, &stored[2].1]
        .iter()
        .map(|t| (t.len() + 1) * N)
        .sum();
    assert_eq!(summary.frames, frames as u64);
    let data = table(&out.join("data/chunk-000/file-000.parquet"));
    assert_eq!(data.num_rows(), frames);
    // The third replay episode is dataset episode 1, its actions its own.
    let actions = vectors(&data, "action", D as i32);
    let first = (stored[0].1.len() + 1) * N;
    assert_eq!(ints(&data, "episode_index")[first], 1);
    assert_eq!(
        &actions[(first + N) * D..(first + N + 1) * D],
        &stored[2].1[0].executed[..D]
    );
}

#[test]
fn a_replay_with_no_episode_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    build_run(&run, 0);
    let err = export(&run, &dir.path().join("out")).unwrap_err();
    assert!(matches!(err, ExportError::NothingToExport { .. }), "{err}");
    assert!(!dir.path().join("out").exists());
}

/// `python3` with `.deps/python` (pyarrow, pandas; or `PYARROW_PYTHONPATH`) on its path,
/// or `None` after saying plainly that the test is skipped. Under `CI=true` a missing
/// pyarrow fails the test instead.
fn pyarrow_python() -> Option<Command> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let path: PathBuf = std::env::var_os("PYARROW_PYTHONPATH")
        .map(PathBuf::from)
        .unwrap_or_else(|| root.join(".deps/python"));
    let probe = Command::new("python3")
        .env("PYTHONPATH", &path)
        .args(["-c", "import pyarrow.parquet"])
        .output();
    let why = match probe {
        Ok(o) if o.status.success() => {
            let mut c = Command::new("python3");
            c.env("PYTHONPATH", &path);
            return Some(c);
        }
        Ok(o) => String::from_utf8_lossy(&o.stderr).trim().to_owned(),
        Err(e) => format!("python3: {e}"),
    };
    let text = format!(
        "pyarrow is not importable from {} ({why}); run `cargo xtask setup`, which installs \
         it there, or set PYARROW_PYTHONPATH",
        path.display()
    );
    if std::env::var("CI").as_deref() == Ok("true") {
        panic!("{text}");
    }
    eprintln!("\n*** SKIPPED: the pyarrow read-back of the LeRobot export: {text}\n");
    None
}

/// What pyarrow and pandas read back from the export (LeRobot reads the task table with
/// `pandas.read_parquet`, the data files with pyarrow).
const READ_BACK: &str = r#"
import json, sys
import pyarrow as pa, pyarrow.parquet as pq
root = sys.argv[1]
out = {}
data = pq.read_schema(root + "/data/chunk-000/file-000.parquet")
out["data"] = {f.name: str(f.type) for f in data}
table = pq.read_table(root + "/data/chunk-000/file-000.parquet")
out["rows"] = table.num_rows
out["first_action"] = table.column("action")[0].as_py()
tasks = pq.read_schema(root + "/meta/tasks.parquet")
out["tasks_pandas_index"] = tasks.pandas_metadata["index_columns"]
episodes = pq.read_table(root + "/meta/episodes/chunk-000/file-000.parquet")
out["episodes"] = {c: episodes.column(c).to_pylist() for c in
    ["episode_index", "tasks", "dataset_from_index", "dataset_to_index"]}
try:
    import pandas as pd
except ImportError as e:
    out["pandas"] = "not importable: %s" % e
else:
    frame = pd.read_parquet(root + "/meta/tasks.parquet")
    out["pandas"] = {"index": [str(i) for i in frame.index], "task_index":
        [int(i) for i in frame["task_index"]], "first": str(frame.iloc[0].name)}
print(json.dumps(out))
"#;

#[test]
fn pyarrow_and_pandas_read_the_export_as_lerobot_does() {
    let Some(mut python) = pyarrow_python() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let stored = build_run(&run, 2);
    let out = dir.path().join("dataset");
    export(&run, &out).unwrap();
    let o = python
        .args(["-c", READ_BACK])
        .arg(&out)
        .output()
        .expect("python3");
    assert!(
        o.status.success(),
        "read-back failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let got: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let data = &got["data"];
    let list31 = "fixed_size_list<item: float>[31]";
    let list64 = "fixed_size_list<item: float>[64]";
    assert_eq!(data["action"], list31, "{data}");
    assert_eq!(data["observation.state"], list64, "{data}");
    assert_eq!(data["timestamp"], "float");
    for name in [
        "frame_index",
        "episode_index",
        "index",
        "task_index",
        "state_age",
    ] {
        assert_eq!(data[name], "int64", "{name}: {data}");
    }
    assert_eq!(data["next.reward"], "float");
    assert_eq!(data["next.done"], "bool");
    assert_eq!(data["intervention"], "bool");
    let first: Vec<f32> = serde_json::from_value(got["first_action"].clone()).unwrap();
    assert_eq!(first, stored[0].1[0].committed[..D]);
    let rows: usize = stored.iter().map(|(_, t)| (t.len() + 1) * N).sum();
    assert_eq!(got["rows"], rows);
    assert_eq!(got["tasks_pandas_index"], serde_json::json!(["task"]));
    let episodes = &got["episodes"];
    assert_eq!(episodes["episode_index"], serde_json::json!([0, 1]));
    assert_eq!(episodes["tasks"], serde_json::json!([["toss"], ["toss"]]));
    let split = (stored[0].1.len() + 1) * N;
    assert_eq!(
        episodes["dataset_from_index"],
        serde_json::json!([0, split])
    );
    assert_eq!(
        episodes["dataset_to_index"],
        serde_json::json!([split, rows])
    );
    match &got["pandas"] {
        serde_json::Value::String(why) => {
            if std::env::var("CI").as_deref() == Ok("true") {
                panic!("pandas {why}");
            }
            eprintln!("\n*** SKIPPED: the pandas read of meta/tasks.parquet: pandas {why}\n");
        }
        pandas => {
            assert_eq!(pandas["index"], serde_json::json!(["toss"]), "{pandas}");
            assert_eq!(pandas["first"], "toss", "the task string, not 0: {pandas}");
            assert_eq!(pandas["task_index"], serde_json::json!([0]));
        }
    }
}
