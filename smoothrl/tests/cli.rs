//! The `smoothrl` binary end to end: a tiny training run's report, clear errors for bad
//! input, and a `kill -9` in the middle of a run followed by `--resume`.

use hil_sim::environment::training_episode;
use hil_sim::tasks::TaskKind;
use host_learner::learner::ReplayStore;
use host_learner::learner::Shapes;
use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

const TINY: &str = "hidden_layers = 1\nhidden_width = 32\ncritics = 3\nbatch_size = 16\n\
                    seed_episodes = 3\ncritic_iterations_per_episode = 2\nactor_delay = 2\n";

fn smoothrl() -> Command {
    Command::new(env!("CARGO_BIN_EXE_smoothrl"))
}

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
    let output = run(smoothrl()
        .args(["train", "--task", "toss", "--seed", "3", "--episodes", "6"])
        .args(["--eval-at", "4,6", "--sync-updates", "--config"])
        .arg(&config)
        .arg("--out")
        .arg(&out));
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        output.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
    assert!(
        stdout.contains("eval base"),
        "a line per evaluation off a terminal: {stdout}"
    );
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
        let rate = p["success_rate"].as_f64().expect("rate");
        let expected = p["successes"].as_f64().expect("successes") / 18.0;
        assert!((rate - expected).abs() < 1e-9);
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
    let output = run(smoothrl()
        .args(["eval", "--task", "toss", "--seed", "3", "--checkpoint"])
        .arg(out.join("checkpoint"))
        .arg("--out")
        .arg(&eval_out));
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(eval_out.join("report.json")).expect("report"))
            .expect("json");
    assert_eq!(json["checkpoints"][0]["episodes"], 6);
    assert_eq!(json["checkpoints"][0]["successes"], points[2]["successes"]);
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
