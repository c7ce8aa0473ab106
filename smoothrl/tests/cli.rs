//! The `smoothrl` binary end to end: a tiny training run's report, clear errors for bad
//! input, and a `kill -9` in the middle of a run followed by `--resume`.

mod common;

use common::{smoothrl, stdout_of_success};
use hil_sim::environment::training_episode;
use hil_sim::tasks::TaskKind;
use host_learner::learner::ReplayStore;
use host_learner::learner::Shapes;
use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

const TINY: &str = "hidden_layers = 1\nhidden_width = 32\ncritics = 3\nbatch_size = 16\n\
                    seed_episodes = 3\ncritic_iterations_per_episode = 2\nactor_delay = 2\n";

fn run(cmd: &mut Command) -> Output {
    cmd.output().expect("the binary runs")
}

fn tiny_config(dir: &Path) -> std::path::PathBuf {
    let path = dir.join("tiny.toml");
    std::fs::write(&path, TINY).expect("config");
    path
}

#[test]
fn train_on_a_tiny_config_writes_the_documented_report() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = tiny_config(dir.path());
    let out = dir.path().join("run");
    let stdout = stdout_of_success(
        smoothrl()
            .args(["train", "--task", "toss", "--seed", "3", "--episodes", "6"])
            .args(["--eval-at", "4,6", "--sync-updates", "--config"])
            .arg(&config)
            .arg("--out")
            .arg(&out),
    );
    assert!(
        stdout.contains("eval base"),
        "a line per evaluation off a terminal: {stdout}"
    );
    // Progress in a log, and what the critic knows at each trained point.
    // The last line counts the recent episodes' successes and interventions (the
    // operator steps in on toss) and the trainer's steps.
    let last = stdout
        .lines()
        .find(|l| l.starts_with("episode 6/6: "))
        .unwrap_or_else(|| panic!("no line for the last episode: {stdout}"));
    assert!(
        last.contains("last 6: success ") && last.contains(", operator in "),
        "{last}"
    );
    assert!(
        last.contains("critic ") && last.contains(" actor "),
        "{last}"
    );
    // Every rate printed carries its interval.
    assert!(stdout.contains("% ["), "{stdout}");
    assert!(
        stdout.contains("critic at 4 episodes: Q on") && stdout.contains("critic at 6 episodes"),
        "{stdout}"
    );
    // `diagnose` measures the run's last checkpoint the same way, and writes nothing of
    // its own, not even SQLite's `-wal`/`-shm` files beside the replay.
    let files = |dir: &std::path::Path| -> Vec<String> {
        let mut names: Vec<String> = std::fs::read_dir(dir)
            .expect("run")
            .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        names
    };
    let before = files(&out);
    let diagnosed = stdout_of_success(smoothrl().arg("diagnose").arg(&out));
    assert!(
        diagnosed.contains("critic at 6 episodes: Q on") && diagnosed.contains("at the base"),
        "{diagnosed}"
    );
    let json = stdout_of_success(smoothrl().arg("diagnose").arg(&out).arg("--json"));
    let parsed: serde_json::Value = serde_json::from_str(&json).expect("json");
    assert_eq!(parsed["episodes"], 6);
    assert_eq!(files(&out), before);
    // `report` prints the table and draws the CSV and the plot again, from a JSON it
    // leaves as it is.
    let json_bytes = std::fs::read(out.join("report.json")).expect("report.json");
    std::fs::remove_file(out.join("learning_curve.png")).expect("remove the plot");
    let table = stdout_of_success(smoothrl().arg("report").arg(&out));
    assert!(table.contains("toss (seed 3)"), "{table}");
    assert!(out.join("learning_curve.png").is_file());
    assert_eq!(
        std::fs::read(out.join("report.json")).expect("report.json"),
        json_bytes
    );
    assert_eq!(files(&out), before);
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("report.json")).expect("report.json"))
            .expect("json");
    assert_eq!(json["task"], "toss");
    assert_eq!(json["seed"], 3);
    let points = json["checkpoints"].as_array().expect("checkpoints");
    let episodes: Vec<u64> = points
        .iter()
        .filter_map(|p| p["episodes"].as_u64())
        .collect();
    assert_eq!(episodes, [0, 4, 6]);
    for p in points {
        assert_eq!(p["trials"], 18);
        // The held-out set: the same 18 configurations, varied resets.
        assert_eq!(p["held_out_trials"], 18);
        let rate = p["success_rate"].as_f64().expect("rate");
        let expected = p["successes"].as_f64().expect("successes") / 18.0;
        assert!((rate - expected).abs() < 1e-9);
        // The toss swing moves the right hand in every chunk and across handovers.
        for key in ["right_chunk_acc", "right_chunk_jerk", "right_boundary_jerk"] {
            let v = p[key].as_f64().unwrap_or(f64::NAN);
            assert!(v.is_finite() && v > 0.0, "{key} = {v}");
        }
    }
    assert!(
        json["smoothness"]["rms_acc"]
            .as_f64()
            .is_some_and(f64::is_finite)
    );
    assert!(
        json["smoothness"]["rms_jerk"]
            .as_f64()
            .is_some_and(f64::is_finite)
    );
    for file in [
        "report.csv",
        "learning_curve.png",
        "replay.sqlite",
        "checkpoint/run.json",
    ] {
        assert!(out.join(file).is_file(), "{file}");
    }

    // The checkpoint evaluates into the same format.
    let eval_out = dir.path().join("eval");
    stdout_of_success(
        smoothrl()
            .args(["eval", "--task", "toss", "--seed", "3", "--checkpoint"])
            .arg(out.join("checkpoint"))
            .arg("--out")
            .arg(&eval_out),
    );
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(eval_out.join("report.json")).expect("report"))
            .expect("json");
    assert_eq!(json["checkpoints"][0]["episodes"], 6);
    assert_eq!(json["checkpoints"][0]["successes"], points[2]["successes"]);

    // A checkpoint folder records its run's task and seed: without them, the same report.
    let recorded_out = dir.path().join("eval-recorded");
    stdout_of_success(
        smoothrl()
            .args(["eval", "--checkpoint"])
            .arg(out.join("checkpoint"))
            .arg("--out")
            .arg(&recorded_out),
    );
    assert_eq!(report_json(&recorded_out), report_json(&eval_out));
    // A bare learner file records neither.
    fails_with(
        smoothrl()
            .args(["eval", "--seed", "3", "--checkpoint"])
            .arg(out.join("checkpoint/learner-000006.pt"))
            .arg("--out")
            .arg(dir.path().join("eval-no-task")),
        "--task is needed",
    );

    // The bare learner file: the same actor, labelled by its counters, not "base".
    let bare_out = dir.path().join("eval-bare");
    let stdout = stdout_of_success(
        smoothrl()
            .args(["eval", "--task", "toss", "--seed", "3", "--checkpoint"])
            .arg(out.join("checkpoint/learner-000006.pt"))
            .arg("--out")
            .arg(&bare_out),
    );
    assert!(!stdout.contains("base"), "{stdout}");
    assert_eq!(report_json(&bare_out)["checkpoints"][0]["episodes"], 6);

    // eval does not write into the training run's folder, nor take another task's actor.
    let report_before = std::fs::read(out.join("report.json")).expect("report");
    fails_with(
        smoothrl()
            .args(["eval", "--task", "toss", "--seed", "3", "--out"])
            .arg(&out),
        "holds a training run",
    );
    assert_eq!(
        std::fs::read(out.join("report.json")).expect("report"),
        report_before
    );
    fails_with(
        smoothrl()
            .args(["eval", "--task", "pen-cap", "--seed", "3", "--checkpoint"])
            .arg(out.join("checkpoint"))
            .arg("--out")
            .arg(dir.path().join("eval-pen")),
        "checkpoint of task toss, not of --task pen-cap",
    );

    // The replay store checks out, with its counts.
    let stdout = stdout_of_success(smoothrl().args(["replay", "check"]).arg(&out));
    assert!(stdout.contains("ok: 6 complete episodes"), "{stdout}");

    // The replay exports as a LeRobot dataset, once: a second export into it is refused.
    let dataset = dir.path().join("dataset");
    let stdout = stdout_of_success(
        smoothrl()
            .args(["export", "--format", "lerobot", "--run"])
            .arg(&out)
            .arg("--out")
            .arg(&dataset),
    );
    assert!(
        stdout.contains("exported 6 episodes") && stdout.contains("(tasks: toss; 0 left out)"),
        "{stdout}"
    );
    let info: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dataset.join("meta/info.json")).expect("info"))
            .expect("json");
    assert_eq!(info["total_episodes"], 6);
    assert_eq!(info["robot_type"], "smoothrl_s1");
    assert!(dataset.join("data/chunk-000/file-000.parquet").is_file());
    fails_with(
        smoothrl()
            .args(["export", "--format", "lerobot", "--run"])
            .arg(&out)
            .arg("--out")
            .arg(&dataset),
        "exists and is not empty",
    );
}

#[test]
fn a_damaged_replay_or_checkpoint_gives_a_short_clear_error() {
    let dir = tempfile::tempdir().expect("tempdir");
    let junk = dir.path().join("replay.sqlite");
    std::fs::write(&junk, vec![0x5Au8; 8192]).expect("write");
    fails_with(
        smoothrl().args(["replay", "check"]).arg(dir.path()),
        "is damaged",
    );
    // A fresh run refuses the folder, a resumed one refuses the damaged store.
    fails_with(
        smoothrl()
            .args([
                "train", "--task", "toss", "--seed", "1", "--resume", "--out",
            ])
            .arg(dir.path()),
        "is damaged",
    );
    let garbage = dir.path().join("garbage.pt");
    std::fs::write(&garbage, b"PK\x03\x04 not a checkpoint").expect("write");
    let output = run(smoothrl()
        .args(["eval", "--task", "toss", "--seed", "1", "--checkpoint"])
        .arg(&garbage)
        .arg("--out")
        .arg(dir.path().join("eval")));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success());
    assert!(stderr.contains("garbage.pt"), "{stderr}");
    assert!(
        !stderr.contains("frame #") && !stderr.contains("Exception raised"),
        "libtorch's backtrace: {stderr}"
    );
    assert_eq!(stderr.trim_end().lines().count(), 1, "{stderr}");
}

#[test]
fn a_changed_value_in_the_replay_is_found_and_resume_appends_nothing() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = tiny_config(dir.path());
    let out = dir.path().join("run");
    stdout_of_success(
        smoothrl()
            .args(["train", "--task", "toss", "--seed", "4", "--episodes", "4"])
            .args(["--eval-at", "4", "--sync-updates", "--config"])
            .arg(&config)
            .arg("--out")
            .arg(&out),
    );
    // One float of one stored state changed, the row otherwise well-formed: SQLite's own
    // checks pass it.
    let db = out.join("replay.sqlite");
    {
        let conn = rusqlite::Connection::open(&db).expect("open");
        let changed = conn
            .execute(
                "UPDATE transitions SET state = CAST(x'0000c07f' || substr(state, 5) AS BLOB) \
                 WHERE id = (SELECT MIN(id) FROM transitions WHERE episode = 2)",
                [],
            )
            .expect("update");
        assert_eq!(changed, 1);
    }
    let before = complete_episodes(&out);
    assert_eq!(before, 4);
    let bytes = std::fs::read(&db).expect("read");
    let check = run(smoothrl().args(["replay", "check"]).arg(&out));
    let stdout = String::from_utf8_lossy(&check.stdout);
    assert!(!check.status.success(), "{stdout}");
    assert!(
        stdout.contains("episode 2: transition seq 0 (row ") && stdout.contains("checksum"),
        "{stdout}"
    );
    fails_with(
        smoothrl()
            .args(["train", "--task", "toss", "--seed", "4", "--episodes", "6"])
            .args(["--eval-at", "6", "--sync-updates", "--resume", "--config"])
            .arg(&config)
            .arg("--out")
            .arg(&out),
        "is damaged: episode 2: transition seq 0",
    );
    assert_eq!(complete_episodes(&out), before, "nothing appended");
    assert_eq!(std::fs::read(&db).expect("read"), bytes, "nothing written");
}

fn fails_with(cmd: &mut Command, needle: &str) {
    let output = run(cmd);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success(), "should fail: {needle}");
    assert!(stderr.contains(needle), "expected `{needle}` in: {stderr}");
}

#[test]
fn bad_input_gives_a_clear_error_and_a_non_zero_exit() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("out");
    let train = |extra: &[&str]| {
        let mut cmd = smoothrl();
        cmd.args(["train", "--seed", "1"]).args(extra);
        cmd
    };
    fails_with(
        train(&["--task", "juggle"]).arg("--out").arg(&out),
        "invalid value 'juggle'",
    );
    fails_with(
        smoothrl()
            .args(["export", "--format", "lerobot", "--run"])
            .arg(dir.path().join("no-run"))
            .arg("--out")
            .arg(&out),
        "does not exist or is not a folder",
    );
    fails_with(
        smoothrl()
            .args(["export", "--format", "csv", "--run"])
            .arg(dir.path())
            .arg("--out")
            .arg(&out),
        "invalid value 'csv'",
    );
    fails_with(
        train(&["--task", "toss", "--episodes", "100", "--eval-at", "150"])
            .arg("--out")
            .arg(&out),
        "--eval-at 150 is beyond --episodes 100",
    );
    fails_with(
        train(&["--task", "toss", "--config", "/nonexistent/learner.toml"])
            .arg("--out")
            .arg(&out),
        "/nonexistent/learner.toml",
    );
    // The OS's cause is printed once.
    let output = run(
        train(&["--task", "toss", "--config", "/nonexistent/learner.toml"])
            .arg("--out")
            .arg(&out),
    );
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(
        stderr.matches("No such file or directory").count(),
        1,
        "{stderr}"
    );
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "batch_size = 0\n").expect("write");
    fails_with(
        train(&["--task", "toss", "--config"])
            .arg(&bad)
            .arg("--out")
            .arg(&out),
        "batch_size",
    );
    let file = dir.path().join("a-file");
    std::fs::write(&file, "").expect("write");
    fails_with(
        train(&["--task", "toss"])
            .arg("--out")
            .arg(file.join("sub")),
        "output folder",
    );
    fails_with(
        train(&["--task", "toss", "--resume"])
            .arg("--out")
            .arg(&out),
        "no checkpoint",
    );
    fails_with(
        train(&["--task", "toss", "--ablation", "no-critic"])
            .arg("--out")
            .arg(&out),
        "invalid value 'no-critic'",
    );
    std::fs::write(&bad, "[simulator]\ntraining_execution = \"sometimes\"\n").expect("write");
    fails_with(
        train(&["--task", "toss", "--config"])
            .arg(&bad)
            .arg("--out")
            .arg(&out),
        "[simulator]",
    );
}

#[test]
fn a_study_runs_every_condition_pools_them_and_picks_up_where_it_was() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = tiny_config(dir.path());
    let out = dir.path().join("study");
    let study = |episodes: &str| {
        let mut cmd = smoothrl();
        cmd.args(["study", "--tasks", "toss", "--seeds", "0..2"])
            .args(["--ablations", "default,no-committed", "--jobs", "2"])
            .args(["--episodes", episodes, "--eval-at", "4", "--config"])
            .arg(&config)
            .arg("--out")
            .arg(&out);
        cmd
    };
    let first = study("4").output().expect("study runs");
    let (stdout, stderr) = (
        String::from_utf8_lossy(&first.stdout),
        String::from_utf8_lossy(&first.stderr),
    );
    assert!(first.status.success(), "{stdout}\n{stderr}");
    assert!(stdout.contains("0 done, 4 to run"), "{stdout}");
    // Not a terminal: a numbered line per finished run in place of the bar.
    for n in 1..=4 {
        assert!(stderr.contains(&format!("[{n}/4] done: toss/")), "{stderr}");
    }
    assert!(stderr.contains("done: toss/no-committed/seed1"), "{stderr}");
    for run in [
        "default/seed0",
        "default/seed1",
        "no-committed/seed0",
        "no-committed/seed1",
    ] {
        let report = report_json(&out.join("toss").join(run));
        assert_eq!(report["checkpoints"][1]["episodes"], 4, "{run}");
    }
    let table = std::fs::read_to_string(out.join("table.md")).expect("table.md");
    assert!(table.contains("| toss | default | 2 | 4 |"), "{table}");
    assert!(
        table.contains("| toss | no-committed | 4 |"),
        "the gap: {table}"
    );
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("study.json")).expect("study.json"))
            .expect("json");
    assert_eq!(summary["conditions"].as_array().map(Vec::len), Some(2));
    assert!(out.join("curves-toss.png").is_file() && out.join("training-toss.png").is_file());

    // Again: nothing to run, the same pooled table.
    let stdout = stdout_of_success(&mut study("4"));
    assert!(stdout.contains("4 done, 0 to run"), "{stdout}");
    assert_eq!(
        std::fs::read_to_string(out.join("table.md")).expect("table.md"),
        table
    );
    // Another plan is not mixed into this folder.
    fails_with(&mut study("5"), "planned with other episodes");
}

fn complete_episodes(out: &Path) -> u64 {
    // Opening creates the file, and a fresh run refuses a folder that holds a replay:
    // look only once the run has made it.
    if !out.join("replay.sqlite").exists() {
        return 0;
    }
    ReplayStore::open_reader(
        &out.join("replay.sqlite"),
        &Shapes::s1(hil_sim::base_policy::TOKEN_DIMS),
    )
    .and_then(|r| r.complete_episodes())
    .unwrap_or(0)
}

#[test]
fn a_kill_9_mid_run_then_resume_completes_and_loses_at_most_the_episode_in_flight() {
    const EPISODES: u32 = 40;
    let dir = tempfile::tempdir().expect("tempdir");
    let config = tiny_config(dir.path());
    let out = dir.path().join("run");
    let args = |cmd: &mut Command| {
        cmd.args(["train", "--task", "toss", "--seed", "5"])
            .args([
                "--episodes",
                &EPISODES.to_string(),
                "--eval-at",
                "40",
                "--config",
            ])
            .arg(&config)
            .arg("--out")
            .arg(&out)
            .stdout(Stdio::null())
            .stderr(Stdio::null());
    };
    let mut first = smoothrl();
    args(&mut first);
    let mut child = first.spawn().expect("spawn");
    let started = Instant::now();
    let mut seen = 0;
    while seen < 5 {
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "no episodes appended"
        );
        assert!(
            child.try_wait().expect("wait").is_none(),
            "finished before the kill"
        );
        std::thread::sleep(Duration::from_millis(10));
        seen = complete_episodes(&out);
    }
    // A second process on the folder while the first runs: refused, naming the holder.
    let mut second = smoothrl();
    args(&mut second);
    let second = second
        .arg("--resume")
        .stderr(Stdio::piped())
        .output()
        .expect("second");
    let stderr = String::from_utf8_lossy(&second.stderr);
    assert_eq!(second.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains(&format!(
            "is in use by another process (pid {})",
            child.id()
        )),
        "{stderr}"
    );
    assert!(
        child.try_wait().expect("wait").is_none(),
        "the first run goes on"
    );
    child.kill().expect("kill -9");
    child.wait().expect("reaped");
    let after_kill = complete_episodes(&out);
    assert!(
        after_kill >= seen,
        "completed episodes lost: {seen} -> {after_kill}"
    );
    assert!(
        after_kill < u64::from(EPISODES),
        "killed too late to test anything"
    );

    let mut resumed = smoothrl();
    args(&mut resumed);
    let status = resumed.arg("--resume").status().expect("resume");
    assert!(status.success());
    let replay = ReplayStore::open_reader(
        &out.join("replay.sqlite"),
        &Shapes::s1(hil_sim::base_policy::TOKEN_DIMS),
    )
    .expect("replay");
    let episodes = replay.episodes().expect("episodes");
    assert_eq!(episodes.len(), EPISODES as usize);
    for (i, e) in episodes.iter().enumerate() {
        let (config, seed) = training_episode(TaskKind::Toss, 5, i as u32 + 1);
        assert_eq!(
            (e.meta.configuration, e.meta.seed),
            (config.index as u32, seed),
            "{i}"
        );
    }
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("report.json")).expect("report"))
            .expect("json");
    let points: Vec<u64> = json["checkpoints"]
        .as_array()
        .expect("checkpoints")
        .iter()
        .filter_map(|p| p["episodes"].as_u64())
        .collect();
    assert_eq!(points, [0, 40]);
}

/// A small deterministic generator for the kill instants (xorshift64*).
struct Instants(u64);

impl Instants {
    fn below(&mut self, limit: Duration) -> Duration {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        let r = self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11;
        limit.mul_f64(r as f64 / (1u64 << 53) as f64)
    }
}

/// The train arguments of the crash test's runs (seed 11, six episodes, evaluations at
/// 3 and 6, inline updates so a resumed run reproduces the uninterrupted one).
fn crash_run(cmd: &mut Command, config: &Path, out: &Path, resume: bool) {
    cmd.args(["train", "--task", "toss", "--seed", "11", "--episodes", "6"])
        .args(["--eval-at", "3,6", "--sync-updates", "--config"])
        .arg(config)
        .arg("--out")
        .arg(out)
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    if resume {
        cmd.arg("--resume");
    }
}

fn report_json(out: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(out.join("report.json")).expect("report.json"))
        .expect("json")
}

/// Kills `smoothrl train` at randomised instants (many in its first two seconds, the rest
/// anywhere in a run), over and over in each of several folders, resuming each time:
/// every folder ends with the uninterrupted run's report, or a refusal that says how to
/// recover (which the test then follows).
#[test]
fn kills_at_random_instants_then_resume_reproduce_the_uninterrupted_report() {
    const FOLDERS: usize = 5;
    const KILLS_PER_FOLDER: usize = 11;
    let dir = tempfile::tempdir().expect("tempdir");
    let config = tiny_config(dir.path());
    let seed = std::env::var("SMOOTHRL_KILL_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| {
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(1, |d| d.as_nanos() as u64)
                | 1
        });
    eprintln!("kill instants from SMOOTHRL_KILL_SEED={seed}");
    let mut instants = Instants(seed);

    let reference = dir.path().join("reference");
    let started = Instant::now();
    let mut cmd = smoothrl();
    crash_run(&mut cmd, &config, &reference, false);
    stdout_of_success(&mut cmd);
    let whole = started.elapsed();
    let expected = report_json(&reference);

    let (mut kills, mut early, mut refusals) = (0, 0, 0);
    for folder in 0..FOLDERS {
        let out = dir.path().join(format!("crash-{folder}"));
        let (mut resume, mut killed) = (false, 0);
        let mut attempts = 0;
        loop {
            attempts += 1;
            assert!(attempts < 200, "folder {folder} never finished");
            let mut cmd = smoothrl();
            crash_run(&mut cmd, &config, &out, resume);
            let mut child = cmd.spawn().expect("spawn");
            let kill_at = (killed < KILLS_PER_FOLDER).then(|| {
                // Every other kill falls in the first two seconds.
                if killed % 2 == 0 {
                    instants.below(Duration::from_secs(2))
                } else {
                    instants.below(whole + Duration::from_millis(500))
                }
            });
            let spawned = Instant::now();
            let status = loop {
                if let Some(status) = child.try_wait().expect("wait") {
                    break Some(status);
                }
                if kill_at.is_some_and(|at| spawned.elapsed() >= at) {
                    child.kill().expect("kill -9");
                    child.wait().expect("reaped");
                    break None;
                }
                std::thread::sleep(Duration::from_millis(5));
            };
            let Some(status) = status else {
                killed += 1;
                kills += 1;
                early += usize::from(spawned.elapsed() < Duration::from_secs(2));
                // Whatever the kill left, resuming is the first thing to try.
                resume = true;
                continue;
            };
            let mut stderr = String::new();
            if let Some(mut pipe) = child.stderr.take() {
                use std::io::Read;
                let _ = pipe.read_to_string(&mut stderr);
            }
            if status.success() {
                if killed >= KILLS_PER_FOLDER {
                    break;
                }
                // Finished before its kill: start over in a new subfolder is not needed;
                // the remaining kills go to the next attempt of a finished run (resume).
                resume = true;
                continue;
            }
            // Refused: the error must say how to recover, and the test does as it says.
            refusals += 1;
            if resume && stderr.contains("run without --resume") {
                resume = false;
            } else if !resume && stderr.contains("pass --resume") {
                resume = true;
            } else {
                panic!("folder {folder}: refused without a way to recover: {stderr}");
            }
        }
        assert_eq!(
            report_json(&out),
            expected,
            "folder {folder} after {killed} kills"
        );
        assert_eq!(complete_episodes(&out), 6, "folder {folder}");
        let leftovers: Vec<String> = std::fs::read_dir(out.join("checkpoint"))
            .expect("checkpoint folder")
            .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
            .filter(|n| n.contains(".tmp-"))
            .collect();
        assert!(leftovers.is_empty(), "folder {folder}: {leftovers:?}");
    }
    eprintln!(
        "{kills} kills ({early} in a process's first two seconds), {refusals} refusals, \
         uninterrupted run {whole:.1?}"
    );
    assert!(kills >= 50, "{kills} kills");
    assert!(early >= 10, "{early} kills in the first two seconds");
}
