//! A scripted websocket peer for the client tests: it speaks the framing of openpi's
//! server and answers each request as the test's script says, including wrongly.

#![allow(dead_code, clippy::unwrap_used)]

use openpi::msgpack::{NdArray, get, pack, unpack};
use openpi::rmpv::Value;
use std::net::{SocketAddr, TcpListener};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tungstenite::Message;
use tungstenite::protocol::frame::CloseFrame;
use tungstenite::protocol::frame::coding::CloseCode;

/// What the peer does with one request.
pub enum Step {
    /// Sends these bytes as a binary frame.
    Binary(Vec<u8>),
    /// Waits, then sends the bytes.
    After(Duration, Vec<u8>),
    /// Sends a text frame, then closes with 1011 (openpi's server on an exception).
    Traceback(String),
    /// Closes with this code.
    Close(u16),
    /// Drops the TCP connection without a close frame.
    Drop,
    /// Never answers (keeps reading).
    Silence,
    /// Sends these bytes as a binary frame twice (a server out of step).
    Twice(Vec<u8>),
}

pub type Script = dyn Fn(usize, &Value) -> Step + Send + Sync;

/// A running peer.
pub struct Peer {
    pub addr: SocketAddr,
    pub connections: Arc<AtomicUsize>,
    pub requests: Arc<Mutex<Vec<Value>>>,
}

impl Peer {
    pub fn url(&self) -> String {
        format!("ws://{}", self.addr)
    }
}

/// Starts a peer whose metadata is `metadata` and which answers request `i` (counted over
/// all connections) with `script(i, request)`.
pub fn start(metadata: Value, script: Box<Script>) -> Peer {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    let connections = Arc::new(AtomicUsize::new(0));
    let requests = Arc::new(Mutex::new(Vec::new()));
    let script: Arc<Script> = Arc::from(script);
    let (c, r) = (connections.clone(), requests.clone());
    std::thread::spawn(move || {
        for stream in listener.incoming() {
            let Ok(stream) = stream else { continue };
            c.fetch_add(1, Ordering::SeqCst);
            let (script, requests, metadata) = (script.clone(), r.clone(), metadata.clone());
            std::thread::spawn(move || {
                let Ok(mut ws) = tungstenite::accept(stream) else {
                    return;
                };
                if ws.send(Message::Binary(pack(&metadata).into())).is_err() {
                    return;
                }
                loop {
                    let request = match ws.read() {
                        Ok(Message::Binary(b)) => unpack(&b).unwrap(),
                        Ok(Message::Close(_)) | Err(_) => return,
                        Ok(_) => continue,
                    };
                    let index = {
                        let mut all = requests.lock().unwrap();
                        all.push(request.clone());
                        all.len() - 1
                    };
                    let sent = match script(index, &request) {
                        Step::Binary(b) => ws.send(Message::Binary(b.into())),
                        Step::After(d, b) => {
                            std::thread::sleep(d);
                            ws.send(Message::Binary(b.into()))
                        }
                        Step::Traceback(text) => {
                            let _ = ws.send(Message::Text(text.into()));
                            let _ = ws.close(Some(CloseFrame {
                                code: CloseCode::Error,
                                reason: "Internal server error".into(),
                            }));
                            let _ = ws.flush();
                            std::thread::sleep(Duration::from_millis(50));
                            return;
                        }
                        Step::Close(code) => {
                            let _ = ws.close(Some(CloseFrame {
                                code: CloseCode::from(code),
                                reason: "bye".into(),
                            }));
                            let _ = ws.flush();
                            std::thread::sleep(Duration::from_millis(50));
                            return;
                        }
                        Step::Twice(b) => ws
                            .send(Message::Binary(b.clone().into()))
                            .and_then(|()| ws.send(Message::Binary(b.into()))),
                        Step::Drop => return,
                        Step::Silence => Ok(()),
                    };
                    if sent.is_err() {
                        return;
                    }
                }
            });
        }
    });
    Peer {
        addr,
        connections,
        requests,
    }
}

/// `s1/seq` of a request.
pub fn seq_of(request: &Value) -> u64 {
    let Value::Map(m) = request else {
        return u64::MAX;
    };
    get(m, "s1/seq").and_then(Value::as_u64).unwrap_or(u64::MAX)
}

/// A reply map: `actions` of `shape` and dtype `<f4`, every element `fill`, plus
/// `rl_token` of `token` elements (none for 0) and openpi's `server_timing`.
pub fn reply(shape: &[usize], fill: f32, token: usize) -> Vec<(Value, Value)> {
    let n: usize = shape.iter().product();
    let actions = NdArray::from_f32(shape.to_vec(), &vec![fill; n]).unwrap();
    let mut m = vec![(Value::from("actions"), actions.to_value())];
    if token > 0 {
        let t: Vec<f32> = (0..token).map(|i| i as f32 * 0.1).collect();
        m.push((
            Value::from("rl_token"),
            NdArray::from_f32(vec![token], &t).unwrap().to_value(),
        ));
    }
    m.push((
        Value::from("server_timing"),
        Value::Map(vec![(Value::from("infer_ms"), Value::F64(12.5))]),
    ));
    m
}

/// `reply` packed.
pub fn reply_bytes(shape: &[usize], fill: f32, token: usize) -> Vec<u8> {
    pack(&Value::Map(reply(shape, fill, token)))
}

/// `python3` with openpi's packages on its path, or why not. `Err` fails the test unless
/// `OPENPI_PYTHON_SKIP=1`, which makes it a loud skip.
pub fn openpi_python() -> Option<Command> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let path = std::env::var_os("OPENPI_PYTHONPATH")
        .map(PathBuf::from)
        .unwrap_or_else(|| root.join(".deps/python-openpi"));
    let mut probe = Command::new("python3");
    probe
        .env("PYTHONPATH", &path)
        .args(["-c", "import openpi_client.msgpack_numpy, openpi_server"]);
    let why = match probe.output() {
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
         (it installs them there) or set OPENPI_PYTHONPATH.",
        path.display(),
        why.trim()
    );
    if std::env::var("OPENPI_PYTHON_SKIP").as_deref() == Ok("1") {
        eprintln!("\n*** SKIPPED (OPENPI_PYTHON_SKIP=1): {text}\n");
        return None;
    }
    panic!("{text}");
}
