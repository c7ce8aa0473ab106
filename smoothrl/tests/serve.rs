//! `smoothrl serve` end to end: the binary serves a trained checkpoint's actor to a real-time
//! controller (the firmware-core executor with the motor nodes on the in-process bus, so
//! no vcan is needed) over loopback TCP, and refuses bad input with a clear error.

use hil_sim::host_core::session::key_or_public;
use hil_sim::protocol::{HandshakeError, Key};
use hil_sim::realtime::controller::{self, ControllerConfig, ControllerError};
use host_learner::learner::ReplayStore;
use host_learner::learner::Shapes;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

mod common;
use common::{in_process_controller, smoothrl, start_serve, train_tiny};

const TINY: &str = "hidden_layers = 1\nhidden_width = 32\ncritics = 3\nbatch_size = 16\n\
                    seed_episodes = 2\ncritic_iterations_per_episode = 2\nactor_delay = 1\n";

/// A checkpoint of a tiny run whose actor has taken some steps.
fn tiny_checkpoint(dir: &Path) -> PathBuf {
    train_tiny(dir, TINY, 2, 4).join("checkpoint")
}

/// Runs `smoothrl serve ARGS` against an in-process real-time controller; returns its
/// stdout once it has exited successfully.
fn serve_with_controller(args: &[&str], extra: &[&Path]) -> String {
    serve_with_controllers(args, extra, None, &[])
}

/// As [`serve_with_controller`], the controller holding the key in `key`; before it, one
/// controller per key of `intruders` connects and must be refused.
fn serve_with_controllers(
    args: &[&str],
    extra: &[&Path],
    key: Option<&Path>,
    intruders: &[Key],
) -> String {
    let mut command = smoothrl();
    command
        .args(["serve", "sim"])
        .args(args)
        .args(extra)
        .args(["--listen", "127.0.0.1:0", "--accept-timeout-s", "30"])
        // No simulated overruns: a late chunk here would be the machine's, not the test's.
        .args(["--overrun-probability", "0"]);
    let serving = start_serve(command);
    let config = in_process_controller(&serving.addr, key_or_public(key).expect("key"));
    for wrong in intruders {
        let intruder = ControllerConfig {
            key: wrong.clone(),
            ..config.clone()
        };
        let refused = controller::run(&intruder, &AtomicBool::new(false));
        assert!(
            matches!(
                refused,
                Err(ControllerError::Handshake(HandshakeError::Unauthenticated))
            ),
            "{:?}",
            refused.err()
        );
    }
    let controller = std::thread::spawn(move || controller::run(&config, &AtomicBool::new(false)));
    let text = serving.finish();
    let report = controller
        .join()
        .expect("controller thread")
        .expect("controller ran");
    assert!(
        report.host_lost,
        "the host closed the link after its episodes"
    );
    text
}

/// The number of reports on the summary line (no safe stop) of episode `n`, which must
/// have run `toss #config`.
fn reports_of(text: &str, n: u32, config: usize) -> u32 {
    let started = format!("(toss #{config}): ");
    assert!(
        text.lines()
            .any(|l| l.starts_with(&format!("serve: episode {n}/")) && l.contains(&started)),
        "episode {n} did not run toss #{config}: {text}"
    );
    let prefix = format!("episode {n}: ");
    let line = text
        .lines()
        .find(|l| l.starts_with(&prefix))
        .unwrap_or_else(|| panic!("no line {prefix} in {text}"));
    assert!(!line.contains("safe stop"), "{line}");
    line.split("; ")
        .nth(1)
        .and_then(|s| s.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no report count in {line}"))
}

#[test]
fn serve_runs_a_real_time_episode_with_the_checkpoint_actor() {
    let dir = tempfile::tempdir().expect("tempdir");
    let checkpoint = tiny_checkpoint(dir.path());
    let text = serve_with_controller(
        &[
            "--task",
            "toss",
            "--configuration",
            "4",
            "--max-frames",
            "60",
        ],
        &[Path::new("--checkpoint"), &checkpoint],
    );
    assert!(text.contains("actor of"), "{text}");
    assert!(reports_of(&text, 1, 4) >= 60 / 6 - 3, "{text}");
    assert!(text.contains("/1 succeeded"), "{text}");
}

#[test]
fn serve_learns_from_the_real_time_episodes_into_a_durable_replay() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = dir.path().join("tiny.toml");
    std::fs::write(&config, TINY).expect("config");
    let out = dir.path().join("rt");
    let text = serve_with_controller(
        &["--task", "toss", "--configuration", "2", "--episodes", "3"],
        &[
            Path::new("--max-frames"),
            Path::new("48"),
            Path::new("--learn"),
            Path::new("--config"),
            &config,
            Path::new("--out"),
            &out,
        ],
    );
    // Two seed episodes, then one with the actor; G = 2 critic iterations after each
    // episode from the second on (the replay is seeded by then), the actor every D = 1.
    assert!(text.contains("learning into"), "{text}");
    let last = text
        .lines()
        .find(|l| l.starts_with("serve: episode 3/3"))
        .unwrap_or_else(|| panic!("no progress line for episode 3 in {text}"));
    assert!(last.contains("replay 3 episodes"), "{last}");
    assert!(last.contains("critic 4 actor 4"), "{last}");

    // The replay holds every episode, with transitions built from the controller's
    // reports: one per reported window that has its successor's report, at most.
    let replay = ReplayStore::open_reader(
        &out.join("replay.sqlite"),
        &Shapes::s1(hil_sim::base_policy::TOKEN_DIMS),
    )
    .expect("replay");
    let episodes = replay.episodes().expect("episodes");
    assert_eq!(episodes.len(), 3);
    for (n, e) in episodes.iter().enumerate() {
        assert_eq!((e.meta.task.as_str(), e.meta.configuration), ("toss", 2));
        let reports = u64::from(reports_of(&text, n as u32 + 1, 2));
        assert!(
            e.transitions > 0 && e.transitions <= reports,
            "episode {n}: {} transitions for {reports} reports",
            e.transitions
        );
    }
    // The learner file is a checkpoint `smoothrl eval` reads.
    let eval = smoothrl()
        .args(["eval", "--task", "toss", "--seed", "0", "--checkpoint"])
        .arg(out.join("learner.pt"))
        .arg("--out")
        .arg(dir.path().join("eval"))
        .output()
        .expect("eval runs");
    assert!(
        eval.status.success(),
        "{}",
        String::from_utf8_lossy(&eval.stderr)
    );
}

#[test]
fn serve_refuses_bad_input_with_a_clear_error() {
    let dir = tempfile::tempdir().expect("tempdir");
    for (args, needle) in [
        (
            vec!["--configuration", "18"],
            "--configuration 18: toss has configurations 0..18",
        ),
        (
            vec!["--checkpoint", "/nonexistent/checkpoint"],
            "/nonexistent/checkpoint",
        ),
        (vec!["--listen", "not-an-address"], "host socket"),
        (vec!["--overrun-probability", "2"], "must be in [0, 1]"),
        (vec!["--config", "x.toml"], "--learn"),
    ] {
        let output = smoothrl()
            .args(["serve", "sim", "--task", "toss", "--accept-timeout-s", "1"])
            .args(&args)
            .current_dir(dir.path())
            .output()
            .expect("serve runs");
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(!output.status.success(), "{args:?} succeeded");
        assert!(
            stderr.contains("error:") && stderr.contains(needle),
            "{args:?}: {stderr}"
        );
    }
}

#[test]
fn keygen_writes_a_private_key_once_and_serve_refuses_a_shared_one() {
    let dir = tempfile::tempdir().expect("tempdir");
    let key = dir.path().join("link.key");
    let run = |args: &[&str], file: &Path| {
        smoothrl()
            .args(args)
            .arg(file)
            .current_dir(dir.path())
            .output()
            .expect("smoothrl runs")
    };
    assert!(run(&["keygen"], &key).status.success());
    let again = run(&["keygen"], &key);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("never overwritten"));
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(&key).expect("key").permissions().mode() & 0o777;
        assert_eq!(mode, 0o600);
        std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o644)).expect("chmod");
        let shared = run(&["serve", "sim", "--task", "toss", "--key"], &key);
        assert!(!shared.status.success());
        let stderr = String::from_utf8_lossy(&shared.stderr);
        assert!(stderr.contains("group or others"), "{stderr}");
    }
    // Without a key, only loopback.
    let open = smoothrl()
        .args(["serve", "sim", "--task", "toss", "--listen", "0.0.0.0:0"])
        .args(["--accept-timeout-s", "1"])
        .output()
        .expect("serve runs");
    assert!(!open.status.success());
    let stderr = String::from_utf8_lossy(&open.stderr);
    assert!(stderr.contains("loopback"), "{stderr}");
}

/// `serve --learn --key`: controllers without the key (none, a wrong one) are refused at
/// the handshake and the server listens on; only the keyed controller's episode enters
/// the replay.
#[test]
fn serve_learn_stores_nothing_from_peers_without_the_key() {
    let dir = tempfile::tempdir().expect("tempdir");
    let key = dir.path().join("link.key");
    let made = smoothrl().arg("keygen").arg(&key).output().expect("keygen");
    assert!(made.status.success());
    let config = dir.path().join("tiny.toml");
    std::fs::write(&config, TINY).expect("config");
    let out = dir.path().join("rt");
    let text = serve_with_controllers(
        &["--task", "toss", "--configuration", "1", "--episodes", "1"],
        &[
            Path::new("--max-frames"),
            Path::new("24"),
            Path::new("--learn"),
            Path::new("--config"),
            &config,
            Path::new("--out"),
            &out,
            Path::new("--key"),
            &key,
        ],
        Some(&key),
        &[Key::PUBLIC, Key::from_bytes([0x77; 32])],
    );
    assert!(text.contains("2 unauthenticated"), "{text}");
    assert!(text.contains("1 sessions"), "{text}");
    let replay = ReplayStore::open_reader(
        &out.join("replay.sqlite"),
        &Shapes::s1(hil_sim::base_policy::TOKEN_DIMS),
    )
    .expect("replay");
    assert_eq!(replay.episodes().expect("episodes").len(), 1);
}
