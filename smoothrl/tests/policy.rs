//! `smoothrl policy probe` and `smoothrl train --base-policy` against the simulated base
//! policy served over openpi's protocol (`hil-policy-server`'s policy, on a thread here).

mod common;
use common::{policy_server, smoothrl, stdout_of_success, stock_openpi_server};

const TINY: &str = "hidden_layers = 1\nhidden_width = 32\ncritics = 3\nbatch_size = 16\n\
                    seed_episodes = 3\ncritic_iterations_per_episode = 2\nactor_delay = 2\n";

#[test]
fn probe_prints_one_json_line_and_a_server_error_exits_non_zero() {
    let server = policy_server(true);
    let out = smoothrl()
        .args(["policy", "probe", "--url", &server.url, "--requests", "3"])
        .output()
        .expect("runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(stdout.lines().count(), 1, "{stdout}");
    assert!(
        stdout.starts_with("{\"metadata\": {\"task\":\"toss\"}, \"action_shape\": [32,31]"),
        "{stdout}"
    );
    let line: serde_json::Value = serde_json::from_str(&stdout).expect("JSON");
    assert_eq!(line["rl_token_dims"], 256);
    // The drawn latency is a real wait: S1's 90-199 ms on time, some overruns.
    let p50 = line["latency_ms"]["p50"].as_f64().expect("p50");
    assert!((80.0..400.0).contains(&p50), "{p50}");

    // A request without what the simulated policy needs: the server's text, exit 1.
    let dir = tempfile::tempdir().expect("tempdir");
    let request = dir.path().join("request.json");
    std::fs::write(&request, r#"{"prompt": "toss"}"#).expect("write");
    let out = smoothrl()
        .args(["policy", "probe", "--url", &server.url, "--request"])
        .arg(&request)
        .output()
        .expect("runs");
    assert!(!out.status.success());
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("request has no `observation/state`"),
        "{stdout}"
    );
    assert!(String::from_utf8_lossy(&out.stderr).contains("failed (its text above)"));
}

/// A tiny `train` of toss against the policy server at `url`: `episodes`, evaluated at the
/// last, in `dir/run`; the run folder and the binary's output.
fn train_through(
    url: &str,
    dir: &std::path::Path,
    seed: u32,
    episodes: u32,
) -> (std::path::PathBuf, String) {
    let config = dir.join("tiny.toml");
    std::fs::write(&config, TINY).expect("config");
    let out_dir = dir.join("run");
    let episodes = episodes.to_string();
    let stdout = stdout_of_success(
        smoothrl()
            .args(["train", "--task", "toss", "--seed", &seed.to_string()])
            .args(["--episodes", &episodes, "--eval-at", &episodes])
            .args(["--sync-updates", "--base-policy", url, "--config"])
            .arg(&config)
            .arg("--out")
            .arg(&out_dir),
    );
    (out_dir, stdout)
}

#[test]
fn train_and_eval_run_through_the_policy_server() {
    let server = policy_server(false);
    let dir = tempfile::tempdir().expect("tempdir");
    let (out_dir, stdout) = train_through(&server.url, dir.path(), 1, 4);
    assert!(stdout.contains("base policy: openpi server"), "{stdout}");
    assert!(stdout.contains("an RL token of 256 dims"), "{stdout}");
    assert!(
        stdout.contains(", 0 late, 0 server errors, 0 unusable replies"),
        "{stdout}"
    );
    assert!(out_dir.join("report.json").is_file());

    // The trained actor evaluated through the same server.
    let eval_dir = dir.path().join("eval");
    let stdout = stdout_of_success(
        smoothrl()
            .args(["eval", "--task", "toss", "--seed", "1"])
            .args(["--base-policy", &server.url, "--checkpoint"])
            .arg(out_dir.join("checkpoint"))
            .arg("--out")
            .arg(&eval_dir),
    );
    assert!(stdout.contains("base policy: openpi server"), "{stdout}");
    let counters = stdout
        .lines()
        .find(|l| l.starts_with("base policy server: "))
        .unwrap_or_else(|| panic!("no server counters in {stdout}"));
    assert!(
        !counters.starts_with("base policy server: 0 requests"),
        "{counters}"
    );
    assert!(counters.contains(", 0 late, 0 server errors"), "{counters}");
    assert!(eval_dir.join("report.json").is_file());
}

/// A stock openpi policy (openpi's own `WebsocketPolicyServer`, replies with `actions`
/// alone) and one with a 10-dim token: `train` runs past its seed episodes into trained
/// updates and `eval` runs the trained actor, with the token the start-up line promises.
#[test]
fn train_and_eval_run_against_a_stock_openpi_server_without_a_token_or_with_a_narrow_one() {
    for (token_dims, line) in [
        (
            0,
            "no RL token (`rl_token`): token dims 0, the actor and critic get zeros",
        ),
        (
            10,
            "an RL token of 10 dims (the learner's 256: these, then zeros)",
        ),
    ] {
        let Some(server) = stock_openpi_server(token_dims) else {
            return;
        };
        let dir = tempfile::tempdir().expect("tempdir");
        let (out_dir, stdout) = train_through(&server.url, dir.path(), 2, 5);
        assert!(stdout.contains(line), "{stdout}");
        assert!(stdout.contains("0 unusable replies"), "{stdout}");
        let report: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(out_dir.join("report.json")).expect("report"),
        )
        .expect("JSON");
        // Past the seed episodes (3): the learner trained, and the actor was evaluated at 5.
        let points = report["checkpoints"].as_array().expect("checkpoints");
        assert_eq!(points.last().expect("a point")["episodes"], 5, "{report}");
        let trained = &report["critic"][0];
        assert_eq!(trained["episodes"], 5, "{report}");
        assert!(trained["actor_terms"]["bc"].as_f64().is_some(), "{report}");
        let stdout = stdout_of_success(
            smoothrl()
                .args(["eval", "--task", "toss", "--seed", "2"])
                .args(["--base-policy", &server.url, "--checkpoint"])
                .arg(out_dir.join("checkpoint"))
                .arg("--out")
                .arg(dir.path().join("eval")),
        );
        assert!(stdout.contains(line), "{stdout}");
        assert!(dir.path().join("eval/report.json").is_file());
    }
}
