//! The serving side of the same protocol, as openpi's `WebsocketPolicyServer` behaves:
//! the metadata as the first binary frame; per binary request, the policy's reply map with
//! `server_timing` (`infer_ms`, and `prev_total_ms` from the second request on) and the
//! request's `s1/episode` and `s1/seq` if it had them (so the client can match the reply
//! to its request); on an
//! error in the policy, its text as a text frame, then a close with code 1011. `GET
//! /healthz` answers 200. One thread per connection, each with its own policy.

use crate::msgpack::{pack, unpack};
use rmpv::Value;
use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use tungstenite::protocol::WebSocketConfig;
use tungstenite::protocol::frame::CloseFrame;
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::{Message, WebSocket};

/// Largest request frame a server built here reads (images included).
pub const MAX_REQUEST_BYTES: usize = 64 << 20;

/// A policy behind the server: one observation map in, one reply map out, or the error
/// text the client receives (openpi sends a Python traceback).
pub trait ServedPolicy {
    /// Answers `observation` (the decoded request).
    fn infer(&mut self, observation: &Value) -> Result<Vec<(Value, Value)>, String>;
}

/// Serves `make()`'s policies on `listener` until `stop` is set (checked every 20 ms
/// while idle, and every 200 ms by each connection).
pub fn serve<P, F>(listener: TcpListener, metadata: Value, make: F, stop: Arc<AtomicBool>)
where
    P: ServedPolicy + Send + 'static,
    F: Fn() -> P,
{
    let _ = listener.set_nonblocking(true);
    let metadata = Arc::new(metadata);
    while !stop.load(Ordering::Relaxed) {
        match listener.accept() {
            Ok((stream, _peer)) => {
                let _ = stream.set_nonblocking(false);
                let policy = make();
                let metadata = Arc::clone(&metadata);
                let stop = Arc::clone(&stop);
                std::thread::spawn(move || handle(stream, &metadata, policy, &stop));
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(20));
            }
            Err(_) => std::thread::sleep(Duration::from_millis(100)),
        }
    }
}

/// Whether the connection is a plain `GET /healthz`; if so it is answered 200 and closed.
fn health_check(stream: &mut TcpStream) -> bool {
    let mut head = [0u8; 16];
    let _ = stream.set_read_timeout(Some(Duration::from_secs(5)));
    let Ok(n) = stream.peek(&mut head) else {
        return false;
    };
    let prefix = b"GET /healthz";
    if n < prefix.len().min(head.len()) || &head[..prefix.len()] != prefix {
        return false;
    }
    // Read the request head (bounded), then answer.
    let mut seen = Vec::new();
    let mut buf = [0u8; 512];
    while seen.len() < 8192 && !seen.windows(4).any(|w| w == b"\r\n\r\n") {
        match stream.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(k) => seen.extend_from_slice(&buf[..k]),
        }
    }
    let _ =
        stream.write_all(b"HTTP/1.1 200 OK\r\nContent-Length: 3\r\nConnection: close\r\n\r\nOK\n");
    true
}

fn handle<P: ServedPolicy>(
    mut stream: TcpStream,
    metadata: &Value,
    mut policy: P,
    stop: &AtomicBool,
) {
    if health_check(&mut stream) {
        return;
    }
    let _ = stream.set_read_timeout(None);
    let _ = stream.set_nodelay(true);
    let config = WebSocketConfig::default()
        .max_message_size(Some(MAX_REQUEST_BYTES))
        .max_frame_size(Some(MAX_REQUEST_BYTES));
    let Ok(mut ws) = tungstenite::accept_with_config(stream, Some(config)) else {
        return;
    };
    if ws.send(Message::Binary(pack(metadata).into())).is_err() {
        return;
    }
    // Wake up now and then to notice `stop`.
    let _ = ws
        .get_mut()
        .set_read_timeout(Some(Duration::from_millis(200)));
    let mut prev_total: Option<Duration> = None;
    while !stop.load(Ordering::Relaxed) {
        let message = match ws.read() {
            Ok(m) => m,
            Err(tungstenite::Error::Io(e))
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                continue;
            }
            Err(_) => return,
        };
        let start = Instant::now();
        let observation = match message {
            Message::Binary(b) => unpack(&b).map_err(|e| format!("request: {e}")),
            Message::Text(_) => {
                Err("request: a text frame; requests are binary msgpack".to_owned())
            }
            Message::Close(_) => return,
            Message::Ping(_) | Message::Pong(_) | Message::Frame(_) => continue,
        };
        let infer_start = Instant::now();
        let echo = observation.as_ref().map(echo_of).unwrap_or_default();
        let reply = observation.and_then(|o| policy.infer(&o));
        let infer = infer_start.elapsed();
        match reply {
            Ok(mut fields) => {
                for (key, value) in echo {
                    if crate::msgpack::get(&fields, key.as_str().unwrap_or_default()).is_none() {
                        fields.push((key, value));
                    }
                }
                let mut timing = vec![(Value::from("infer_ms"), Value::from(ms(infer)))];
                if let Some(p) = prev_total {
                    timing.push((Value::from("prev_total_ms"), Value::from(ms(p))));
                }
                fields.push((Value::from("server_timing"), Value::Map(timing)));
                if ws
                    .send(Message::Binary(pack(&Value::Map(fields)).into()))
                    .is_err()
                {
                    return;
                }
                prev_total = Some(start.elapsed());
            }
            Err(text) => {
                let _ = ws.send(Message::Text(text.into()));
                let _ = ws.close(Some(CloseFrame {
                    code: CloseCode::Error,
                    reason: "Internal server error. Traceback included in previous frame.".into(),
                }));
                finish(&mut ws);
                return;
            }
        }
    }
}

/// The request's `s1/episode` and `s1/seq`, echoed in its reply so the client can match
/// the reply to its request (openpi's protocol has no request ids).
fn echo_of(observation: &Value) -> Vec<(Value, Value)> {
    let Value::Map(fields) = observation else {
        return Vec::new();
    };
    ["s1/episode", "s1/seq"]
        .into_iter()
        .filter_map(|key| {
            crate::msgpack::get(fields, key)
                .filter(|v| v.as_u64().is_some())
                .map(|v| (Value::from(key), v.clone()))
        })
        .collect()
}

/// Flushes a close and waits briefly for the peer's.
fn finish(ws: &mut WebSocket<TcpStream>) {
    let until = Instant::now() + Duration::from_millis(500);
    while Instant::now() < until {
        match ws.read() {
            Ok(_) => {}
            Err(tungstenite::Error::Io(e))
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(_) => return,
        }
    }
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1000.0
}
