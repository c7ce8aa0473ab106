//! Interoperability with the `WebsocketPolicyServer` of the `openpi-server` PyPI package
//! (openpi's server protocol) serving a small Python policy (`tests/fixtures/fixture_policy_server.py`):
//! the probe, inference through the client, and a policy that raises, whose traceback
//! reaches the client while the controller's executor ends the episode in a safe stop.
//! Needs openpi's python packages (see `tests/golden.rs`).

#![allow(clippy::unwrap_used)]

mod support;

use firmware_core::{Event, S1Executor};
use host_core::BasePolicy;
use openpi::probe::probe;
use openpi::{ClientConfig, OpenpiError, OpenpiPolicy};
use protocol::s1::{ACTION_DIMS, REGION_FRAMES};
use protocol::{Action, EpisodeStart, FaultKind, Limits, State};
use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::process::Child;
use std::time::{Duration, Instant};

/// The fixture server, killed on drop.
struct Server {
    child: Child,
    url: String,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn healthz(port: u16) -> bool {
    let Ok(mut s) = TcpStream::connect(("127.0.0.1", port)) else {
        return false;
    };
    let _ = s.set_read_timeout(Some(Duration::from_secs(2)));
    if s.write_all(b"GET /healthz HTTP/1.1\r\nHost: localhost\r\n\r\n")
        .is_err()
    {
        return false;
    }
    let mut head = [0u8; 12];
    s.read_exact(&mut head).is_ok() && &head == b"HTTP/1.1 200"
}

fn start_server() -> Option<Server> {
    let mut python = support::openpi_python()?;
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let script =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/fixture_policy_server.py");
    let child = python
        .arg(script)
        .arg(port.to_string())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let server = Server {
        child,
        url: format!("ws://127.0.0.1:{port}"),
    };
    let until = Instant::now() + Duration::from_secs(20);
    while !healthz(port) {
        assert!(Instant::now() < until, "the fixture server did not come up");
        std::thread::sleep(Duration::from_millis(100));
    }
    Some(server)
}

fn config(url: &str) -> ClientConfig {
    ClientConfig {
        url: url.to_owned(),
        // Python on a shared machine: a generous deadline for the tests.
        deadline_ms: 2000,
        ..ClientConfig::default()
    }
}

#[test]
fn probe_reads_openpis_server() {
    let Some(server) = start_server() else { return };
    let report = probe(&config(&server.url), 5, None, Duration::from_secs(5)).unwrap();
    assert_eq!(
        report.metadata,
        serde_json::json!({"name": "fixture", "action_horizon": 32})
    );
    assert_eq!(report.action_shape, vec![32, 31]);
    assert_eq!(report.rl_token_dims, 16);
    assert_eq!(report.latencies_ms.len(), 5);
    let line = report.to_json();
    assert!(line["latency_ms"]["p50"].as_f64().unwrap() > 0.0);
}

#[test]
fn the_client_infers_through_openpis_server() {
    let Some(server) = start_server() else { return };
    let mut policy = OpenpiPolicy::new(config(&server.url)).unwrap();
    let mut request = openpi::client::zero_request();
    request.state.0[0] = 0.2;
    for seq in 0..3 {
        request.seq = seq;
        let inference = policy.infer(&request).unwrap();
        let f = inference.reference.frames[10].0[0];
        assert!((f - 0.3).abs() < 1e-6, "{f}");
        assert_eq!(inference.token, vec![0.5; 16]);
    }
    // openpi's server reports its timing; prev_total_ms from the second request on.
    let t = policy.server_timing();
    assert!(t.infer_ms.is_some() && t.prev_total_ms.is_some(), "{t:?}");
    assert_eq!(policy.counters().ok, 3);
}

fn limits() -> Limits<ACTION_DIMS> {
    Limits {
        position_min: Action([-10.0; ACTION_DIMS]),
        position_max: Action([10.0; ACTION_DIMS]),
        velocity_max: Action([10.0; ACTION_DIMS]),
        acceleration_max: Action([1000.0; ACTION_DIMS]),
        jerk_max: Action([100_000.0; ACTION_DIMS]),
    }
}

/// Runs the S1 executor for up to `frames` frames, every request answered by `policy`;
/// returns the frame of a safe stop (`Fault{TailExhausted}`), if one came, and the number
/// of chunks accepted.
fn run_episode(policy: &mut OpenpiPolicy, frames: u32) -> (Option<u32>, u32) {
    let mut exec = S1Executor::new(protocol::s1::LOOP, &limits(), &Action::ZERO).unwrap();
    exec.start_episode(&EpisodeStart { episode: 1 }).unwrap();
    let state = State([0.0; protocol::s1::STATE_DIMS]);
    let mut accepted = 0;
    for f in 0..frames {
        exec.step_frame(&state);
        let events: Vec<_> = exec.events().to_vec();
        for e in events {
            match e {
                Event::ChunkRequest(r) => {
                    if let Ok(inference) = policy.infer(&r)
                        && exec.on_chunk(&inference.reference).is_ok()
                    {
                        accepted += 1;
                    }
                }
                Event::Fault(fault) if fault.kind == FaultKind::TailExhausted => {
                    return (Some(f), accepted);
                }
                _ => {}
            }
        }
    }
    (None, accepted)
}

#[test]
fn a_policy_that_raises_surfaces_its_traceback_and_the_episode_safe_stops() {
    let Some(server) = start_server() else { return };
    let mut c = config(&server.url);
    // The probe reports the server's text.
    c.request.prompt = Some("raise".to_owned());
    let e = probe(&c, 1, None, Duration::from_secs(5)).unwrap_err();
    let OpenpiError::Server { text } = &e else {
        panic!("{e:?}")
    };
    assert!(
        text.contains("Traceback")
            && text.contains("ValueError: the fixture policy failed on purpose"),
        "{text}"
    );

    // An episode whose policy raises from its fourth request on: three chunks, then none;
    // the executor runs the last chunk's tail and then stops safely.
    c.request.prompt = Some("raise-from-seq-3".to_owned());
    c.reconnect_min_ms = 10;
    c.reconnect_max_ms = 20;
    let mut policy = OpenpiPolicy::new(c).unwrap();
    let (stop, accepted) = run_episode(&mut policy, 120);
    assert_eq!(accepted, 3);
    // Chunk 2 (first frame 12) covers frames up to 12 + 32: the stop comes within it.
    let stop = stop.expect("no safe stop");
    assert!(stop > 3 * REGION_FRAMES as u32 && stop <= 12 + 32, "{stop}");
    assert!(
        matches!(policy.last_error(), Some(OpenpiError::Server { text }) if text.contains("ValueError"))
            || matches!(policy.last_error(), Some(OpenpiError::Backoff { .. }))
    );
    assert!(policy.counters().server_errors >= 1);

    // The same loop with a policy that answers runs without a stop.
    let mut good = OpenpiPolicy::new(config(&server.url)).unwrap();
    let (stop, accepted) = run_episode(&mut good, 60);
    assert_eq!(stop, None);
    assert!(accepted >= 8, "{accepted}");
}

/// A Rust policy behind this crate's server: actions from `observation/state[0]`, an
/// error text for the prompt "raise".
struct EchoPolicy;

impl openpi::server::ServedPolicy for EchoPolicy {
    fn infer(
        &mut self,
        observation: &openpi::rmpv::Value,
    ) -> Result<Vec<(openpi::rmpv::Value, openpi::rmpv::Value)>, String> {
        use openpi::msgpack::{NdArray, get};
        use openpi::rmpv::Value;
        let Value::Map(m) = observation else {
            return Err("not a map".to_owned());
        };
        if get(m, "prompt").and_then(Value::as_str) == Some("raise") {
            return Err("Traceback: the echo policy failed on purpose".to_owned());
        }
        let state = get(m, "observation/state")
            .and_then(|v| NdArray::from_value(v).ok().flatten())
            .and_then(|a| a.to_f32())
            .ok_or("no observation/state")?;
        let actions = NdArray::from_f32(vec![32, 31], &vec![state[0]; 32 * 31]).unwrap();
        Ok(vec![(Value::from("actions"), actions.to_value())])
    }
}

#[test]
fn openpis_client_talks_to_this_crates_server() {
    let Some(mut python) = support::openpi_python() else {
        return;
    };
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let metadata = openpi::rmpv::Value::Map(vec![(
        openpi::rmpv::Value::from("name"),
        openpi::rmpv::Value::from("echo"),
    )]);
    let s = stop.clone();
    let server =
        std::thread::spawn(move || openpi::server::serve(listener, metadata, || EchoPolicy, s));
    let script = r#"
import json, sys, urllib.request
import numpy as np
from openpi_client.websocket_client_policy import WebsocketClientPolicy
port = int(sys.argv[1])
health = urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz").status
client = WebsocketClientPolicy("127.0.0.1", port)
reply = client.infer({"observation/state": np.full(64, 0.75, dtype=np.float32)})
second = client.infer({"observation/state": np.full(64, 0.5, dtype=np.float32)})
try:
    client.infer({"observation/state": np.zeros(64, dtype=np.float32), "prompt": "raise"})
    error = None
except RuntimeError as e:
    error = str(e)
print(json.dumps({
    "health": health,
    "metadata": client.get_server_metadata(),
    "dtype": reply["actions"].dtype.str,
    "shape": list(reply["actions"].shape),
    "value": float(second["actions"][3, 4]),
    "timing": sorted(second["server_timing"].keys()),
    "error": error,
}))
"#;
    let out = python
        .args(["-c", script, &port.to_string()])
        .output()
        .unwrap();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    server.join().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let seen: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(seen["health"], 200);
    assert_eq!(seen["metadata"], serde_json::json!({"name": "echo"}));
    assert_eq!(seen["dtype"], "<f4");
    assert_eq!(seen["shape"], serde_json::json!([32, 31]));
    assert_eq!(seen["value"], 0.5);
    assert_eq!(
        seen["timing"],
        serde_json::json!(["infer_ms", "prev_total_ms"])
    );
    let error = seen["error"].as_str().unwrap();
    assert!(
        error.contains("Error in inference server") && error.contains("failed on purpose"),
        "{error}"
    );
}
