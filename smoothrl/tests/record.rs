//! `smoothrl record` end to end. Without the `rerun` feature the command says how to get
//! it. With it (`cargo test -p smoothrl --features rerun --test record`, which `cargo
//! xtask test` runs), a tiny run's episodes are recorded and read back with Rerun's own
//! Python SDK (`rerun-sdk`, which `cargo xtask setup` installs into `.deps/python-rerun`),
//! and every entity is checked for its rows against the recording drawn in process.

mod common;

use common::smoothrl;

#[cfg(not(feature = "rerun"))]
#[test]
fn without_the_rerun_feature_record_says_how_to_build_it() {
    let dir = tempfile::tempdir().expect("tempdir");
    let o = smoothrl()
        .args(["record", "--episodes", "1", "--run"])
        .arg(dir.path())
        .output()
        .expect("the binary runs");
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--features rerun"), "{err}");
    // Nothing was written.
    assert_eq!(std::fs::read_dir(dir.path()).expect("tempdir").count(), 0);
}

#[cfg(feature = "rerun")]
mod with_rerun {
    use super::smoothrl;
    use hil_sim::environment::SimEnvironment;
    use hil_sim::tasks::TaskKind;
    use smoothrl::record::EpisodeRecording;
    use smoothrl::record::play::{EpisodeSet, play};
    use smoothrl::run::{checkpoint_dir, load_checkpoint};
    use std::collections::BTreeMap;
    use std::path::{Path, PathBuf};
    use std::process::Command;

    const TINY: &str = "hidden_layers = 1\nhidden_width = 32\ncritics = 3\nbatch_size = 16\n\
                        seed_episodes = 3\ncritic_iterations_per_episode = 2\nactor_delay = 2\n";

    /// A tiny toss run of 6 episodes (3 seed episodes, the operator stepping in).
    fn tiny_run(dir: &Path) -> PathBuf {
        super::common::train_tiny(dir, TINY, 3, 6)
    }

    /// `python3` that imports `rerun` from `.deps/python-rerun` (or `RERUN_PYTHONPATH`),
    /// or `None` after saying plainly that the test is skipped. Under `CI=true` a missing
    /// `rerun-sdk` fails the test instead.
    fn rerun_python() -> Option<(Command, PathBuf)> {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let path: PathBuf = std::env::var_os("RERUN_PYTHONPATH")
            .map(PathBuf::from)
            .unwrap_or_else(|| root.join(".deps/python-rerun"));
        let probe = Command::new("python3")
            .args(["-c", PRELUDE])
            .arg(&path)
            .output();
        let why = match probe {
            Ok(o) if o.status.success() => return Some((Command::new("python3"), path)),
            Ok(o) => String::from_utf8_lossy(&o.stderr).trim().to_owned(),
            Err(e) => format!("python3: {e}"),
        };
        let text = format!(
            "rerun-sdk is not importable from {} ({why}); run `cargo xtask setup`, which \
             installs it there, or set RERUN_PYTHONPATH",
            path.display()
        );
        if std::env::var("CI").as_deref() == Ok("true") {
            panic!("{text}");
        }
        eprintln!("\n*** SKIPPED: the rerun-sdk read-back of the recordings: {text}\n");
        None
    }

    /// Puts the package folder (argv[1]) on the path as a site folder (its `.pth` files
    /// name where `rerun` itself lies) and imports the reader.
    const PRELUDE: &str = r#"
import site, sys
site.addsitedir(sys.argv[1])
from rerun.experimental import RrdReader
"#;

    /// Rows per entity path (time-indexed and static apart) and each entity's columns,
    /// as Rerun's reader gives them.
    const READ_BACK: &str = r#"
import json
rows, static, columns = {}, {}, {}
for chunk in RrdReader(sys.argv[2]).stream():
    path = chunk.entity_path
    into = static if chunk.is_static else rows
    into[path] = into.get(path, 0) + chunk.num_rows
    columns.setdefault(path, set()).update(f.name for f in chunk.to_record_batch().schema)
print(json.dumps({"rows": rows, "static": static,
                  "columns": {k: sorted(v) for k, v in columns.items()}}))
"#;

    struct ReadBack {
        rows: BTreeMap<String, u64>,
        statics: BTreeMap<String, u64>,
        columns: BTreeMap<String, Vec<String>>,
    }

    fn read_back(python: &mut Command, path: &Path, file: &Path) -> ReadBack {
        let o = python
            .arg("-c")
            .arg(format!("{PRELUDE}{READ_BACK}"))
            .arg(path)
            .arg(file)
            .output()
            .expect("the binary runs");
        assert!(
            o.status.success(),
            "rerun-sdk could not read {}: {}",
            file.display(),
            String::from_utf8_lossy(&o.stderr)
        );
        let v: serde_json::Value =
            serde_json::from_slice(&o.stdout).expect("JSON from the read-back");
        let counts = |key: &str| {
            v[key]
                .as_object()
                .expect("an object")
                .iter()
                .map(|(k, n)| {
                    (
                        k.trim_start_matches('/').to_owned(),
                        n.as_u64().expect("a count"),
                    )
                })
                .collect()
        };
        ReadBack {
            rows: counts("rows"),
            statics: counts("static"),
            columns: v["columns"]
                .as_object()
                .expect("an object")
                .iter()
                .map(|(k, c)| {
                    let names = c.as_array().expect("a list");
                    (
                        k.trim_start_matches('/').to_owned(),
                        names
                            .iter()
                            .map(|n| n.as_str().expect("a name").to_owned())
                            .collect(),
                    )
                })
                .collect(),
        }
    }

    /// The rows each entity must hold for `r`.
    fn expected_rows(r: &EpisodeRecording) -> BTreeMap<String, u64> {
        let frames = r.frames.len() as u64;
        let chunks = r.chunks.len() as u64;
        let mut want = BTreeMap::new();
        for arm in ["right", "left"] {
            want.insert(format!("world/{arm}/issued"), frames);
            want.insert(format!("world/{arm}/measured"), chunks);
            for region in ["committed", "execution", "discarded"] {
                want.insert(format!("world/{arm}/chunk/{region}"), chunks);
            }
            want.insert(format!("action/{arm}/reference"), frames);
            want.insert(format!("action/{arm}/issued"), frames);
        }
        want.insert("operator/intervention".into(), frames);
        want.insert("critic/q".into(), r.values.len() as u64);
        want.insert("critic/q_spread".into(), r.values.len() as u64);
        want.insert("limiter/clamps".into(), r.clamps.len() as u64);
        want.insert("episode/outcome".into(), 1);
        want
    }

    /// The recording of `set` episode `index` of the run at `run`, played in process.
    fn in_process(run: &Path, set: EpisodeSet, index: u32) -> EpisodeRecording {
        let learner = load_checkpoint(&checkpoint_dir(run), tch::Device::Cpu)
            .expect("the run's checkpoint")
            .learner;
        let mut env = SimEnvironment::new(TaskKind::Toss);
        let settings = hil_sim::operator::OperatorSettings::default();
        let mut operator = settings
            .operator(TaskKind::Toss)
            .expect("toss has an operator");
        play(&learner, &mut env, &mut operator, 3, set, index)
            .expect("the episode plays again")
            .recording(String::new())
            .expect("recorded")
    }

    #[test]
    fn record_writes_every_entity_and_rerun_reads_each_with_its_rows() {
        let Some((mut python, path)) = rerun_python() else {
            return;
        };
        let dir = tempfile::tempdir().expect("tempdir");
        let run = tiny_run(dir.path());
        let o = smoothrl()
            .args(["record", "--episodes", "2,5", "--run"])
            .arg(&run)
            .output()
            .expect("the binary runs");
        let stdout = String::from_utf8_lossy(&o.stdout);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        for index in [2, 5] {
            let file = run.join(format!("recordings/training-episode-{index:04}.rrd"));
            assert!(stdout.contains(&file.display().to_string()), "{stdout}");
            let got = read_back(&mut python, &path, &file);
            let want = in_process(&run, EpisodeSet::Training, index);
            for (entity, rows) in expected_rows(&want) {
                assert_eq!(
                    got.rows.get(&entity),
                    Some(&rows),
                    "{entity} in {}",
                    file.display()
                );
            }
            assert!(want.frames.len() > 100 && !want.values.is_empty());
            for arm in ["right", "left"] {
                assert_eq!(got.statics.get(&format!("world/{arm}/path")), Some(&1));
                let issued = &got.columns[&format!("world/{arm}/issued")];
                assert!(
                    issued.iter().any(|c| c.contains("Points3D:positions")),
                    "{issued:?}"
                );
                let region = &got.columns[&format!("world/{arm}/chunk/execution")];
                assert!(
                    region.iter().any(|c| c.contains("LineStrips3D:strips")),
                    "{region:?}"
                );
            }
            let q = &got.columns["critic/q"];
            assert!(q.iter().any(|c| c.contains("Scalars:scalars")), "{q:?}");
            assert!(q.iter().any(|c| c == "frame"), "the frame timeline: {q:?}");
        }
        // The printed summary is the episode's: its length and its intervened chunks,
        // and every frame carries the intervention of the chunk it was executed for.
        let five = in_process(&run, EpisodeSet::Training, 5);
        let intervened = five
            .chunks
            .iter()
            .filter(|c| c.intervention != hil_sim::protocol::Intervention::None)
            .count();
        let line = stdout
            .lines()
            .find(|l| l.contains("training-episode-0005.rrd"))
            .expect("a line for episode 5");
        let summary = format!(
            "{} frames, {} chunks ({intervened} intervened)",
            five.end_frame,
            five.chunks.len()
        );
        assert!(line.contains(&summary), "{line} against {summary}");
        let n = hil_sim::layout::BUDGET as u32;
        for f in &five.frames {
            let chunk = five
                .chunks
                .iter()
                .find(|c| (c.frame + n..c.frame + 2 * n).contains(&f.frame))
                .expect("each issued frame lies in a chunk's execution region");
            assert_eq!(f.intervention, chunk.intervention, "frame {}", f.frame);
        }
    }

    #[test]
    fn an_evaluation_episode_is_recorded_and_a_missing_one_is_refused() {
        let Some((mut python, path)) = rerun_python() else {
            return;
        };
        let dir = tempfile::tempdir().expect("tempdir");
        let run = tiny_run(dir.path());
        let out = dir.path().join("rec");
        let o = smoothrl()
            .args(["record", "--evaluation", "--episodes", "1", "--run"])
            .arg(&run)
            .arg("--out")
            .arg(&out)
            .output()
            .expect("the binary runs");
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let got = read_back(&mut python, &path, &out.join("evaluation-episode-0001.rrd"));
        let want = in_process(&run, EpisodeSet::Evaluation, 1);
        assert!(
            want.frames
                .iter()
                .all(|f| f.intervention == hil_sim::protocol::Intervention::None)
        );
        for (entity, rows) in expected_rows(&want) {
            assert_eq!(got.rows.get(&entity), Some(&rows), "{entity}");
        }
        for (episodes, says) in [("0", "numbered from 1"), ("1,x", "invalid value")] {
            let o = smoothrl()
                .args(["record", "--episodes", episodes, "--run"])
                .arg(&run)
                .output()
                .expect("the binary runs");
            assert!(!o.status.success());
            let err = String::from_utf8_lossy(&o.stderr);
            assert!(err.contains(says), "--episodes {episodes}: {err}");
        }
        // A folder that is not a run: a short error, and nothing written into it.
        let empty = dir.path().join("empty");
        std::fs::create_dir(&empty).expect("a folder");
        let o = smoothrl()
            .args(["record", "--episodes", "1", "--run"])
            .arg(&empty)
            .output()
            .expect("the binary runs");
        assert!(!o.status.success());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains("checkpoint"), "{err}");
        assert_eq!(std::fs::read_dir(&empty).expect("a folder").count(), 0);
        let o = smoothrl()
            .args(["record", "--evaluation", "--episodes", "999", "--run"])
            .arg(&run)
            .output()
            .expect("the binary runs");
        assert!(!o.status.success());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains("not 999"), "{err}");
    }
}
