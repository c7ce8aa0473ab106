//! What the `smoothrl` binary's tests share: the binary, the simulated base policy served
//! over openpi's protocol, and `smoothrl serve` with an in-process real-time controller.
// Each test binary uses a part of this module.
#![allow(dead_code)]

use hil_sim::base_policy::LatencyModel;
use hil_sim::host_core::session::LISTENING_LINE;
use hil_sim::policy_server::ServedSimPolicy;
use hil_sim::protocol::Key;
use hil_sim::protocol::can::CanMode;
use hil_sim::realtime::controller::{BusBackend, ControllerConfig, OutputStage};
use hil_sim::sim_loop::s1_motor_config;
use hil_sim::tasks::TaskKind;
use std::io::{BufRead, BufReader, Read};
use std::process::{Child, ChildStdout, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;

/// The binary under test.
pub fn smoothrl() -> Command {
    Command::new(env!("CARGO_BIN_EXE_smoothrl"))
}

/// A tiny toss run in `dir/run` with learner keys `config`: `--seed seed --episodes
/// episodes`, evaluated at the last episode, updates inline (so it repeats exactly).
pub fn train_tiny(
    dir: &std::path::Path,
    config: &str,
    seed: u64,
    episodes: u32,
) -> std::path::PathBuf {
    let file = dir.join("tiny.toml");
    std::fs::write(&file, config).expect("config");
    let out = dir.join("run");
    let (seed, episodes) = (seed.to_string(), episodes.to_string());
    let output = smoothrl()
        .args([
            "train",
            "--task",
            "toss",
            "--seed",
            &seed,
            "--episodes",
            &episodes,
        ])
        .args(["--eval-at", &episodes, "--sync-updates", "--config"])
        .arg(&file)
        .arg("--out")
        .arg(&out)
        .output()
        .expect("train runs");
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    out
}

/// The simulated toss policy served over openpi's protocol on loopback until dropped.
pub struct PolicyServer {
    /// `ws://127.0.0.1:PORT`.
    pub url: String,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl Drop for PolicyServer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Runs `command` to its end; its stdout once it has exited successfully (else the test
/// fails with both its outputs).
pub fn stdout_of_success(command: &mut Command) -> String {
    let out = command.output().expect("runs");
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

/// Serves the simulated toss policy; `wait`: its drawn latency as a real wait, else it
/// replies at once (a late chunk would then be the machine's, not the test's).
pub fn policy_server(wait: bool) -> PolicyServer {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
    let url = format!("ws://{}", listener.local_addr().expect("addr"));
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    let metadata = openpi::rmpv::Value::Map(vec![(
        openpi::rmpv::Value::from("task"),
        openpi::rmpv::Value::from("toss"),
    )]);
    let thread = std::thread::spawn(move || {
        openpi::server::serve(
            listener,
            metadata,
            move || ServedSimPolicy::new(TaskKind::Toss, LatencyModel::S1, wait),
            s,
        )
    });
    PolicyServer {
        url,
        stop,
        thread: Some(thread),
    }
}

/// A `smoothrl serve` process that has printed its listening line.
pub struct Serving {
    child: Child,
    stdout: BufReader<ChildStdout>,
    /// What it printed so far.
    pub text: String,
    /// The address it listens on.
    pub addr: String,
}

/// Starts `command` (a `smoothrl serve …`) with its output piped, and reads up to the
/// line that names its address.
pub fn start_serve(mut command: Command) -> Serving {
    let mut child = command
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("serve starts");
    let mut stdout = BufReader::new(child.stdout.take().expect("stdout"));
    let mut text = String::new();
    let addr = loop {
        let mut line = String::new();
        if stdout.read_line(&mut line).expect("stdout") == 0 {
            let mut err = String::new();
            let _ = child.stderr.take().map(|mut e| e.read_to_string(&mut err));
            panic!("serve ended before listening:\n{text}{err}");
        }
        text.push_str(&line);
        if let Some(addr) = line.strip_prefix(LISTENING_LINE) {
            break addr.trim().to_owned();
        }
    };
    Serving {
        child,
        stdout,
        text,
        addr,
    }
}

impl Serving {
    /// Reads the rest of its output and waits for it; it must exit successfully. Returns
    /// all it printed.
    pub fn finish(mut self) -> String {
        let mut text = self.text;
        self.stdout.read_to_string(&mut text).expect("stdout");
        let status = self.child.wait().expect("serve exits");
        let mut err = String::new();
        let _ = self
            .child
            .stderr
            .take()
            .map(|mut e| e.read_to_string(&mut err));
        assert!(status.success(), "{text}{err}");
        text
    }
}

/// The real-time controller for `addr` holding `key`, its motor nodes on the in-process
/// bus (no vcan needed).
pub fn in_process_controller(addr: &str, key: Key) -> ControllerConfig {
    ControllerConfig {
        bus: BusBackend::InProcess(s1_motor_config(CanMode::Classic)),
        output: OutputStage::Frame(CanMode::Classic),
        key,
        ..ControllerConfig::s1(addr, "unused")
    }
}

/// A stock openpi server (`tests/fixtures/stock_openpi_server.py`: openpi's own
/// `WebsocketPolicyServer`) in front of the simulated toss policy, its replies cut to
/// `actions` and a token of `token_dims` values (0: none); both stop when dropped.
pub struct StockServer {
    /// `ws://127.0.0.1:PORT` of the stock server.
    pub url: String,
    child: Child,
    _upstream: PolicyServer,
}

impl Drop for StockServer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// `python3` with openpi's python packages (`.deps/python-openpi`, or `OPENPI_PYTHONPATH`)
/// on its path. Without them the test fails, unless `OPENPI_PYTHON_SKIP=1` makes it a loud
/// skip (`None`).
pub fn openpi_python() -> Option<Command> {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let path = std::env::var_os("OPENPI_PYTHONPATH")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| root.join(".deps/python-openpi"));
    let probe = Command::new("python3")
        .env("PYTHONPATH", &path)
        .args([
            "-c",
            "import openpi_client.websocket_client_policy, openpi_server",
        ])
        .output();
    let why = match probe {
        Ok(o) if o.status.success() => {
            let mut c = Command::new("python3");
            c.env("PYTHONPATH", &path);
            return Some(c);
        }
        Ok(o) => String::from_utf8_lossy(&o.stderr).into_owned(),
        Err(e) => format!("python3: {e}"),
    };
    let text = format!(
        "openpi's python packages are not importable from {} ({}). Run `cargo xtask setup` \
         or set OPENPI_PYTHONPATH.",
        path.display(),
        why.trim()
    );
    if std::env::var("OPENPI_PYTHON_SKIP").as_deref() == Ok("1") {
        eprintln!("\n*** SKIPPED (OPENPI_PYTHON_SKIP=1): {text}\n");
        return None;
    }
    panic!("{text}");
}

/// Starts a [`StockServer`] and waits until it answers `GET /healthz`.
pub fn stock_openpi_server(token_dims: usize) -> Option<StockServer> {
    use std::io::Write;
    let mut python = openpi_python()?;
    let upstream = policy_server(false);
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port();
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/stock_openpi_server.py");
    let child = python
        .arg(script)
        .arg(port.to_string())
        .arg(&upstream.url)
        .arg(token_dims.to_string())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("python3 starts");
    let server = StockServer {
        url: format!("ws://127.0.0.1:{port}"),
        child,
        _upstream: upstream,
    };
    let healthy = || {
        let Ok(mut s) = std::net::TcpStream::connect(("127.0.0.1", port)) else {
            return false;
        };
        let _ = s.set_read_timeout(Some(std::time::Duration::from_secs(2)));
        let mut head = [0u8; 12];
        s.write_all(b"GET /healthz HTTP/1.1\r\nHost: localhost\r\n\r\n")
            .is_ok()
            && s.read_exact(&mut head).is_ok()
            && &head == b"HTTP/1.1 200"
    };
    let until = std::time::Instant::now() + std::time::Duration::from_secs(30);
    while !healthy() {
        assert!(
            std::time::Instant::now() < until,
            "the stock openpi server did not come up"
        );
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    Some(server)
}
