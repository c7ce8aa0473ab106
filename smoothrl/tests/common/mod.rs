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
