//! One blocking websocket connection to a policy server, as openpi's own client opens it:
//! no compression, the server's metadata as the first (binary) frame, then one binary
//! request and one binary reply per inference.

use crate::error::OpenpiError;
use crate::msgpack::{pack, unpack};
use rmpv::Value;
use std::io::ErrorKind;
use std::net::{TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};
use tungstenite::client::IntoClientRequest;
use tungstenite::protocol::WebSocketConfig;
use tungstenite::{Message, WebSocket};

/// Longest text frame kept from a server (a traceback); the rest is cut.
pub const MAX_SERVER_TEXT: usize = 64 * 1024;

/// A connected server.
pub struct Connection {
    ws: WebSocket<TcpStream>,
    /// Requests sent whose replies have not been read (late ones): the next replies are
    /// theirs, and are discarded.
    stale: u32,
    max_reply_bytes: usize,
}

/// What reading a reply found besides the reply itself.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct ReadStats {
    /// Late replies to earlier requests read and discarded first.
    pub discarded: u32,
}

fn io_error(e: &std::io::Error) -> bool {
    matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut)
}

impl Connection {
    /// Connects to `url` (`ws://HOST:PORT[/PATH]`), upgrades, and reads the metadata frame,
    /// all within `timeout`. Frames above `max_reply_bytes` are refused.
    pub fn open(
        url: &str,
        timeout: Duration,
        max_reply_bytes: usize,
    ) -> Result<(Self, Value), OpenpiError> {
        let fail = |why: String| OpenpiError::Connect {
            url: url.to_owned(),
            why,
        };
        let request = url
            .into_client_request()
            .map_err(|e| OpenpiError::Config(format!("url {url:?}: {e}")))?;
        let uri = request.uri();
        if uri.scheme_str() != Some("ws") {
            return Err(OpenpiError::Config(format!(
                "url {url:?}: only ws:// is spoken"
            )));
        }
        let host = uri
            .host()
            .ok_or_else(|| OpenpiError::Config(format!("url {url:?}: no host")))?
            .trim_start_matches('[')
            .trim_end_matches(']')
            .to_owned();
        let port = uri.port_u16().unwrap_or(80);
        let started = Instant::now();
        let addrs: Vec<_> = (host.as_str(), port)
            .to_socket_addrs()
            .map_err(|e| fail(e.to_string()))?
            .collect();
        let mut last = String::from("no address");
        let mut stream = None;
        for addr in addrs {
            match TcpStream::connect_timeout(&addr, timeout) {
                Ok(s) => {
                    stream = Some(s);
                    break;
                }
                Err(e) => last = e.to_string(),
            }
        }
        let stream = stream.ok_or_else(|| fail(last))?;
        let _ = stream.set_nodelay(true);
        let left = timeout
            .saturating_sub(started.elapsed())
            .max(Duration::from_millis(1));
        stream
            .set_read_timeout(Some(left))
            .and_then(|()| stream.set_write_timeout(Some(left)))
            .map_err(|e| fail(e.to_string()))?;
        let config = WebSocketConfig::default()
            .max_message_size(Some(max_reply_bytes))
            .max_frame_size(Some(max_reply_bytes));
        let (ws, _response) =
            tungstenite::client::client_with_config(request, stream, Some(config))
                .map_err(|e| fail(format!("websocket upgrade: {e}")))?;
        let mut conn = Self {
            ws,
            stale: 0,
            max_reply_bytes,
        };
        let deadline = started + timeout;
        let metadata = match conn.read_frame(deadline) {
            Ok(Frame::Binary(bytes)) => {
                unpack(&bytes).map_err(|e| OpenpiError::Metadata(e.to_string()))?
            }
            Ok(Frame::Text(text)) => return Err(OpenpiError::Server { text }),
            Err(OpenpiError::Late { .. }) => {
                return Err(OpenpiError::Metadata(format!(
                    "none within {} ms",
                    timeout.as_millis()
                )));
            }
            Err(e) => return Err(e),
        };
        Ok((conn, metadata))
    }

    /// Sends one request.
    pub fn send(&mut self, request: &Value) -> Result<(), OpenpiError> {
        let bytes = pack(request);
        self.ws
            .send(Message::Binary(bytes.into()))
            .map_err(|e| match e {
                tungstenite::Error::ConnectionClosed | tungstenite::Error::AlreadyClosed => {
                    OpenpiError::Closed {
                        code: None,
                        reason: String::new(),
                    }
                }
                other => OpenpiError::Io(other.to_string()),
            })
    }

    /// Reads the reply to the last request sent by `deadline`, first discarding the late
    /// replies of earlier requests. On a deadline miss the reply becomes one more stale
    /// one. The reply's bytes are returned undecoded.
    pub fn recv(&mut self, deadline: Instant) -> Result<(Vec<u8>, ReadStats), OpenpiError> {
        let mut stats = ReadStats::default();
        loop {
            match self.read_frame(deadline) {
                Ok(Frame::Binary(bytes)) => {
                    if self.stale > 0 {
                        self.stale -= 1;
                        stats.discarded += 1;
                        continue;
                    }
                    return Ok((bytes, stats));
                }
                Ok(Frame::Text(text)) => return Err(OpenpiError::Server { text }),
                Err(e @ OpenpiError::Late { .. }) => {
                    self.stale = self.stale.saturating_add(1);
                    return Err(e);
                }
                Err(e) => return Err(e),
            }
        }
    }

    /// Replies owed by the server to requests whose deadline passed.
    pub fn stale(&self) -> u32 {
        self.stale
    }

    /// Closes politely (best effort).
    pub fn close(mut self) {
        let _ = self.ws.close(None);
        let _ = self.ws.flush();
    }

    fn read_frame(&mut self, deadline: Instant) -> Result<Frame, OpenpiError> {
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(OpenpiError::Late { deadline_ms: 0 });
            }
            self.ws
                .get_mut()
                .set_read_timeout(Some(left))
                .map_err(|e| OpenpiError::Io(e.to_string()))?;
            match self.ws.read() {
                Ok(Message::Binary(b)) => return Ok(Frame::Binary(b.to_vec())),
                Ok(Message::Text(t)) => {
                    let text: &str = t.as_str();
                    let mut end = text.len().min(MAX_SERVER_TEXT);
                    while !text.is_char_boundary(end) {
                        end -= 1;
                    }
                    return Ok(Frame::Text(text[..end].to_owned()));
                }
                Ok(Message::Close(frame)) => {
                    return Err(OpenpiError::Closed {
                        code: frame.as_ref().map(|f| u16::from(f.code)),
                        reason: frame.map(|f| f.reason.to_string()).unwrap_or_default(),
                    });
                }
                Ok(Message::Ping(_) | Message::Pong(_) | Message::Frame(_)) => {}
                Err(tungstenite::Error::Io(e)) if io_error(&e) => {
                    return Err(OpenpiError::Late { deadline_ms: 0 });
                }
                Err(tungstenite::Error::ConnectionClosed | tungstenite::Error::AlreadyClosed) => {
                    return Err(OpenpiError::Closed {
                        code: None,
                        reason: String::new(),
                    });
                }
                Err(tungstenite::Error::Io(e)) => {
                    return Err(
                        if e.kind() == ErrorKind::UnexpectedEof
                            || e.kind() == ErrorKind::ConnectionReset
                        {
                            OpenpiError::Closed {
                                code: None,
                                reason: e.to_string(),
                            }
                        } else {
                            OpenpiError::Io(e.to_string())
                        },
                    );
                }
                Err(tungstenite::Error::Capacity(_)) => {
                    return Err(OpenpiError::TooLarge {
                        max: self.max_reply_bytes,
                    });
                }
                Err(tungstenite::Error::Protocol(
                    tungstenite::error::ProtocolError::ResetWithoutClosingHandshake,
                )) => {
                    return Err(OpenpiError::Closed {
                        code: None,
                        reason: "reset without a closing handshake".to_owned(),
                    });
                }
                Err(e) => return Err(OpenpiError::Io(e.to_string())),
            }
        }
    }
}

enum Frame {
    Binary(Vec<u8>),
    Text(String),
}
