//! `smoothrl serve robot --base-policy ws://…`: a real robot's session with no simulated plant on
//! the host. The base policy is an openpi server (the simulated policy served over
//! openpi's protocol, as `hil-policy-server` does, on a thread here), the controller is
//! the real-time one with its motor nodes on the in-process bus, and a scripted operator
//! (`--operator script:FILE`, stdin not a terminal) resets the scene, intervenes and
//! labels every outcome. The keyboard operator runs on a pseudo-terminal (util-linux
//! `script`): keys typed in raw mode, and the terminal restored after a quit and after
//! SIGTERM.

use hil_sim::host_core::session::{LISTENING_LINE, key_or_public};
use hil_sim::protocol::Outcome;
use hil_sim::realtime::controller;
use host_learner::learner::{ReplayStore, Shapes};
use std::io::{BufRead, BufReader, Read};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::atomic::AtomicBool;

mod common;
use common::{PolicyServer, in_process_controller, policy_server, smoothrl, start_serve};

const TINY: &str = "hidden_layers = 1\nhidden_width = 32\ncritics = 3\nbatch_size = 16\n\
                    seed_episodes = 2\ncritic_iterations_per_episode = 2\nactor_delay = 1\n";

/// Runs `smoothrl serve robot --task toss --base-policy URL --operator script:SCRIPT ARGS` (stdin
/// not a terminal) against an in-process real-time controller; its stdout once it has
/// exited successfully.
fn serve_with_controller(url: &str, script: &std::path::Path, args: &[&str]) -> String {
    let mut command = smoothrl();
    command
        .args([
            "serve",
            "robot",
            "--task",
            "toss",
            "--base-policy",
            url,
            "--operator",
        ])
        .arg(format!("script:{}", script.display()))
        .args(args)
        .args(["--listen", "127.0.0.1:0", "--accept-timeout-s", "30"])
        .stdin(Stdio::null());
    let serving = start_serve(command);
    let config = in_process_controller(&serving.addr, key_or_public(None).expect("key"));
    let controller = std::thread::spawn(move || controller::run(&config, &AtomicBool::new(false)));
    let text = serving.finish();
    controller
        .join()
        .expect("controller thread")
        .expect("controller ran");
    text
}

/// The frames of episode `n` on the host's summary line, whose outcome must be `outcome`.
fn frames_of(text: &str, n: u32, outcome: &str) -> u32 {
    let prefix = format!("episode {n}: {outcome} after ");
    let line = text
        .lines()
        .find(|l| l.starts_with(&prefix))
        .unwrap_or_else(|| panic!("no line `{prefix}…` in {text}"));
    line[prefix.len()..]
        .split(' ')
        .next()
        .and_then(|f| f.parse().ok())
        .unwrap_or_else(|| panic!("no frame count in {line}"))
}

#[test]
fn a_real_robot_session_takes_its_outcomes_from_the_operator_and_learns_them() {
    let server = policy_server(false);
    let dir = tempfile::tempdir().expect("tempdir");
    let config = dir.path().join("tiny.toml");
    std::fs::write(&config, TINY).expect("config");
    // Three episodes labelled success, failure (after a gamepad residual), abort; the
    // fourth's scene is never reset, so the session stops there.
    let script = dir.path().join("operator.txt");
    std::fs::write(
        &script,
        "1 reset key enter\n1 30 key s\n\
         2 reset key enter\n2 12 button LeftTrigger down\n2 12 axis LeftStickX 0.8\n\
         2 36 button LeftTrigger up\n2 42 key f\n\
         3 reset key enter\n3 18 key a\n",
    )
    .expect("script");
    let out = dir.path().join("robot");
    let text = serve_with_controller(
        &server.url,
        &script,
        &[
            "--episodes",
            "4",
            "--max-frames",
            "120",
            "--learn",
            "--config",
            config.to_str().expect("utf-8"),
            "--out",
            out.to_str().expect("utf-8"),
        ],
    );
    assert!(
        text.contains("a real robot, outcomes from the operator"),
        "{text}"
    );
    assert!(text.contains("base policy: openpi server ws://"), "{text}");
    assert!(text.contains("operator keys: [s] success"), "{text}");
    assert!(
        text.contains("operator: reset the scene for episode 1"),
        "{text}"
    );
    assert!(
        text.contains("no more input before episode 4: stopping"),
        "{text}"
    );
    // Each episode ends on the frame the operator labelled it at (not at the limit).
    for (n, outcome, at) in [(1, "Success", 30), (2, "Failure", 42), (3, "Aborted", 18)] {
        let frames = frames_of(&text, n, outcome);
        assert_eq!(frames, at + 1, "episode {n}: {text}");
        assert!(
            text.contains(&format!("operator: episode {n} marked {outcome}")),
            "{text}"
        );
    }
    assert!(text.contains("host: 1/3 succeeded"), "{text}");
    assert!(text.contains("base policy server: "), "{text}");
    assert!(
        !text.contains(" 0 used"),
        "the server's chunks were used: {text}"
    );

    // The replay holds the three episodes with the operator's outcomes; the second's
    // chunks under the dead-man button are its interventions.
    let replay = ReplayStore::open_reader(
        &out.join("replay.sqlite"),
        &Shapes::s1(hil_sim::base_policy::TOKEN_DIMS),
    )
    .expect("replay");
    let episodes = replay.episodes().expect("episodes");
    let outcomes: Vec<Outcome> = episodes.iter().map(|e| e.outcome).collect();
    assert_eq!(
        outcomes,
        [Outcome::Success, Outcome::Failure, Outcome::Aborted]
    );
    let interventions: Vec<u32> = episodes.iter().map(|e| e.interventions).collect();
    assert_eq!(interventions[0], 0);
    assert!(
        (3..=5).contains(&interventions[1]),
        "frames 12-35 under the dead-man: about 4 chunks, {interventions:?}"
    );
    assert_eq!(interventions[2], 0);
    assert!(episodes.iter().all(|e| e.transitions > 0), "{episodes:?}");
    assert!(out.join("learner.pt").exists());
}

#[test]
fn a_leader_arm_streaming_over_udp_drives_the_absolute_intervention() {
    let server = policy_server(false);
    let dir = tempfile::tempdir().expect("tempdir");
    // A free loopback port for the stream (taken, then given back for the session).
    let port = std::net::UdpSocket::bind("127.0.0.1:0")
        .and_then(|s| s.local_addr())
        .expect("free port")
        .port();
    let mapping = dir.path().join("leader.toml");
    std::fs::write(
        &mapping,
        format!(
            "[teleop]\nsource = \"udp\"\n[teleop.udp]\nlisten = \"127.0.0.1:{port}\"\n\
             timeout_ms = 2000\nmap = [{{ dim = 0 }}, {{ dim = 1 }}, {{ dim = 2 }}]\n"
        ),
    )
    .expect("mapping");
    let script = dir.path().join("operator.txt");
    std::fs::write(
        &script,
        "1 reset key enter\n1 6 key i\n1 42 key i\n1 60 key s\n",
    )
    .expect("script");
    // The leader: one pose every 10 ms until the session ends.
    let done = std::sync::Arc::new(AtomicBool::new(false));
    let leader = {
        let done = std::sync::Arc::clone(&done);
        std::thread::spawn(move || {
            let socket = std::net::UdpSocket::bind("127.0.0.1:0").expect("leader socket");
            let mut sequence = 0u32;
            while !done.load(std::sync::atomic::Ordering::Relaxed) {
                let datagram =
                    host_operator::pose_stream::encode_packet(sequence, &[0.4, 0.1, 0.3]);
                let _ = socket.send_to(&datagram, ("127.0.0.1", port));
                sequence = sequence.wrapping_add(1);
                std::thread::sleep(std::time::Duration::from_millis(10));
            }
        })
    };
    let text = serve_with_controller(
        &server.url,
        &script,
        &[
            "--operator-config",
            mapping.to_str().expect("utf-8"),
            "--episodes",
            "1",
            "--max-frames",
            "90",
        ],
    );
    done.store(true, std::sync::atomic::Ordering::Relaxed);
    leader.join().expect("leader thread");
    assert!(
        text.contains(&format!(
            "operator teleop: leader poses over udp on 127.0.0.1:{port}"
        )),
        "{text}"
    );
    assert!(
        text.contains("intervention started (absolute: following the leader's poses"),
        "{text}"
    );
    assert_eq!(frames_of(&text, 1, "Success"), 61, "{text}");
    let report = text
        .lines()
        .find(|l| l.starts_with("leader pose stream: "))
        .unwrap_or_else(|| panic!("no pose stream report in {text}"));
    let count = |after: &str| -> u64 {
        let head = report.split(after).next().expect("field");
        head.rsplit(' ')
            .find(|w| !w.is_empty())
            .and_then(|w| w.parse().ok())
            .unwrap_or_else(|| panic!("{after} in {report}"))
    };
    // Frames 6 to 41 under the intervention: about six chunks, each on a fresh pose.
    assert!(count(" datagrams accepted") > 10, "{report}");
    assert!((4..=8).contains(&count(" chunks followed")), "{report}");
    assert_eq!(count(" held"), 0, "{report}");
}

#[test]
fn a_real_robot_session_without_a_terminal_fails_at_once_and_bad_options_are_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let bad_script = dir.path().join("bad.txt");
    std::fs::write(&bad_script, "1 reset key enter\n1 3 key nope\n").expect("script");
    let bad_map = dir.path().join("map.toml");
    std::fs::write(&bad_map, "[keys]\nsuccess = \"f\"\n").expect("map");
    let script = format!("script:{}", bad_script.display());
    for (args, needle) in [
        (
            vec!["--operator", "keyboard"],
            "stdin is not a terminal: the keyboard operator needs one",
        ),
        (vec!["--operator", "gamepad"], "stdin is not a terminal"),
        (
            vec!["--operator", "joystick"],
            "one of keyboard, gamepad, script:FILE",
        ),
        (
            vec!["--operator", &script],
            "script line 2: unknown key `nope`",
        ),
        (
            vec!["--operator-config", bad_map.to_str().expect("utf-8")],
            "key `f` is mapped twice",
        ),
        // The simulated world's flags are not a robot session's.
        (
            vec!["--configuration", "2"],
            "unexpected argument '--configuration'",
        ),
    ] {
        let output = smoothrl()
            .args([
                "serve",
                "robot",
                "--task",
                "toss",
                "--accept-timeout-s",
                "1",
            ])
            .args(["--base-policy", "ws://127.0.0.1:9"])
            .args(&args)
            .stdin(Stdio::null())
            .current_dir(dir.path())
            .output()
            .expect("serve runs");
        let stdout = String::from_utf8_lossy(&output.stdout);
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(!output.status.success(), "{args:?} succeeded");
        assert!(stderr.contains(needle), "{args:?}: {stderr}");
        assert!(
            !stdout.contains(LISTENING_LINE),
            "{args:?} listened: {stdout}"
        );
    }
    // A robot session without its base policy is refused, and the simulated world has no
    // person at the robot.
    for (args, needle) in [
        (
            vec!["serve", "robot", "--task", "toss", "--operator", "keyboard"],
            "serve robot needs --base-policy",
        ),
        (
            vec!["serve", "sim", "--task", "toss", "--operator", "keyboard"],
            "unexpected argument '--operator'",
        ),
    ] {
        let output = smoothrl().args(&args).output().expect("serve runs");
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(!output.status.success(), "{args:?}");
        assert!(stderr.contains(needle), "{args:?}: {stderr}");
    }
}

/// Lines of a child's output, read on a thread, waited for with a timeout.
struct Lines {
    rx: std::sync::mpsc::Receiver<String>,
    seen: String,
}

impl Lines {
    fn new(out: impl Read + Send + 'static) -> Self {
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines() {
                let Ok(line) = line else { break };
                if tx.send(line.trim_end_matches('\r').to_owned()).is_err() {
                    break;
                }
            }
        });
        Self {
            rx,
            seen: String::new(),
        }
    }

    /// Waits for a line containing `needle`; that line.
    fn wait_for(&mut self, needle: &str) -> String {
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
        loop {
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            match self.rx.recv_timeout(left) {
                Ok(line) => {
                    self.seen.push_str(&line);
                    self.seen.push('\n');
                    if line.contains(needle) {
                        return line;
                    }
                }
                Err(_) => panic!("no line with `{needle}` in:\n{}", self.seen),
            }
        }
    }
}

/// Whether util-linux's `script` is there to give a test a pseudo-terminal; says plainly
/// that the test is skipped when it is not.
fn pseudo_terminal_available() -> bool {
    let there = Command::new("script").arg("--version").output().is_ok();
    if !there {
        eprintln!(
            "\n*** SKIPPED: `script` (util-linux) is not installed: this test needs it for a \
             pseudo-terminal\n"
        );
    }
    there
}

/// `script FLAGS SHELL /dev/null`: `shell` on a pseudo-terminal; the child, what is
/// typed into the terminal, and its output's lines.
fn on_terminal(flags: &str, shell: &str) -> (Child, ChildStdin, Lines) {
    let mut child = Command::new("script")
        .args([flags, shell, "/dev/null"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("script starts");
    let keys = child.stdin.take().expect("stdin");
    let lines = Lines::new(child.stdout.take().expect("stdout"));
    (child, keys, lines)
}

/// Types `key` into the terminal.
fn type_key(keys: &mut ChildStdin, key: &[u8]) {
    use std::io::Write;
    keys.write_all(key).expect("type");
    keys.flush().expect("flush");
}

/// The simulated toss policy server, if a pseudo-terminal can be had for the session
/// (else the test says it skipped).
fn policy_server_for_a_terminal() -> Option<PolicyServer> {
    pseudo_terminal_available().then(|| policy_server(false))
}

/// `smoothrl serve` on toss against `server`, with `operator` for `episodes` episodes and
/// an address of the system's choosing, as a shell command line.
fn serve_line(server: &PolicyServer, operator: &str, episodes: u32) -> String {
    format!(
        "\"{}\" serve robot --task toss --base-policy {} --operator {operator} --episodes {episodes} \
         --listen 127.0.0.1:0",
        env!("CARGO_BIN_EXE_smoothrl"),
        server.url
    )
}

/// Waits for the `stty` line of `icanon` and checks the terminal is in canonical mode.
fn assert_canonical(lines: &mut Lines) {
    let mode = lines.wait_for("icanon");
    assert_eq!(
        mode.trim(),
        "icanon",
        "the terminal is left in raw mode:\n{}",
        lines.seen
    );
}

/// `--operator gamepad` with no gamepad: the session says so and goes on with the
/// keyboard, whose quit key then ends it at the first reset prompt.
#[test]
fn without_a_gamepad_the_gamepad_operator_says_so_and_the_keyboard_works() {
    let Some(server) = policy_server_for_a_terminal() else {
        return;
    };
    let serve = format!(
        "{} --accept-timeout-s 30",
        serve_line(&server, "gamepad", 1)
    );
    let (mut child, mut keys, mut lines) = on_terminal("-qfec", &serve);
    // The keys' line names no gamepad; the next line says what was found.
    let found = lines.wait_for("gamepad");
    if found.starts_with("operator: gamepad ") {
        let _ = child.kill();
        let _ = child.wait();
        eprintln!("\n*** SKIPPED: a gamepad is connected ({found}): no fallback to see\n");
        return;
    }
    assert!(
        found.starts_with("operator: no gamepad (gamepad: ")
            && found.ends_with("the keyboard alone"),
        "{}",
        lines.seen
    );
    lines.wait_for("reset the scene for episode 1");
    type_key(&mut keys, b"q");
    lines.wait_for("quit: the session stops");
    let status = child.wait().expect("script exits");
    assert!(status.success(), "{}", lines.seen);
}

/// The keyboard operator on a real terminal (a pseudo-terminal from util-linux's
/// `script`): raw-mode keys reset the scene and label the episode, Ctrl-C quits at the
/// next prompt, and the terminal is back in canonical mode afterwards.
#[test]
fn the_keyboard_operator_on_a_terminal_labels_episodes_and_restores_the_terminal() {
    let Some(server) = policy_server_for_a_terminal() else {
        return;
    };
    let serve = format!(
        "{} --accept-timeout-s 30; rc=$?; stty -a | grep -o -- '-\\?icanon '; exit $rc",
        serve_line(&server, "keyboard", 3)
    );
    let (mut child, mut keys, mut lines) = on_terminal("-qfec", &serve);
    let mut type_key = |k: &[u8]| type_key(&mut keys, k);
    assert!(lines.wait_for("operator keys:").contains("[s] success"));
    let listening = lines.wait_for(LISTENING_LINE);
    let addr = listening
        .split(LISTENING_LINE)
        .nth(1)
        .expect("address")
        .trim()
        .to_owned();
    lines.wait_for("reset the scene for episode 1");
    let config = in_process_controller(&addr, key_or_public(None).expect("key"));
    let controller = std::thread::spawn(move || controller::run(&config, &AtomicBool::new(false)));
    type_key(b"\r");
    lines.wait_for("episode 1 running");
    type_key(b"i");
    lines.wait_for("intervention started");
    type_key(b"S"); // upper case: the same key
    lines.wait_for("episode 1 marked Success");
    lines.wait_for("reset the scene for episode 2");
    type_key(b"\x03"); // Ctrl-C: raw mode delivers it as a key, not a signal
    let summary = lines.wait_for("host: ");
    assert!(summary.contains("host: 1/1 succeeded"), "{}", lines.seen);
    assert_canonical(&mut lines);
    let status = child.wait().expect("script exits");
    assert!(status.success(), "{}", lines.seen);
    assert!(
        lines.seen.contains("episode 1: Success after"),
        "{}",
        lines.seen
    );
    controller
        .join()
        .expect("controller thread")
        .expect("controller ran");
}

/// A termination signal while the keyboard operator has the terminal in raw mode: the
/// process still ends by the signal, and the terminal is back in canonical mode.
#[test]
fn a_termination_signal_restores_the_terminal() {
    let Some(server) = policy_server_for_a_terminal() else {
        return;
    };
    // In the background with the terminal as its stdin, so the shell can say its pid.
    let shell = format!(
        "{} < /dev/tty & p=$!; echo \"serve pid $p\"; wait $p; echo \"serve rc $?\"; \
         stty -a | grep -o -- '-\\?icanon '",
        serve_line(&server, "keyboard", 1)
    );
    let (mut child, _keys, mut lines) = on_terminal("-qfc", &shell);
    let pid = lines
        .wait_for("serve pid ")
        .rsplit(' ')
        .next()
        .expect("pid")
        .trim()
        .to_owned();
    assert!(pid.parse::<u32>().is_ok(), "{pid}");
    // The prompt: the keyboard is in raw mode by now.
    lines.wait_for("reset the scene for episode 1");
    let killed = Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .expect("kill runs");
    assert!(killed.success());
    // 128 + SIGTERM: it ended by the signal.
    let rc = lines.wait_for("serve rc");
    assert_eq!(rc.trim(), "serve rc 143", "{}", lines.seen);
    assert_canonical(&mut lines);
    child.wait().expect("script exits");
}
