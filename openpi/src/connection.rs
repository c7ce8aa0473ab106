//! One blocking websocket connection to a policy server, as openpi's own client opens it:
//! no compression, the server's metadata as the first (binary) frame, then one binary
//! request and one binary reply per inference.
//!
//! Every operation has a deadline as a whole ([`crate::stream`]): opening (name lookup,
//! TCP connect, HTTP upgrade and the metadata frame together within the connect timeout),
//! sending a request, and reading its reply. openpi's protocol has no request ids, so
//! replies are matched to requests by order: replies owed to requests whose deadline
//! passed are read and discarded first, and a reply that the server sends while none is
//! owed (before a request is sent) is [`OpenpiError::OutOfStep`].

use crate::error::{OpenStage, OpenpiError};
use crate::msgpack::{pack, unpack};
use crate::stream::{GuardedStream, MAX_FRAGMENTS, Wait, is_too_fragmented};
use rmpv::Value;
use std::io::ErrorKind;
use std::net::{IpAddr, SocketAddr, TcpStream, ToSocketAddrs};
use std::sync::mpsc;
use std::time::{Duration, Instant};
use tungstenite::client::IntoClientRequest;
use tungstenite::handshake::HandshakeError;
use tungstenite::protocol::WebSocketConfig;
use tungstenite::{Message, WebSocket};

/// Longest text frame kept from a server (a traceback); the rest is cut.
pub const MAX_SERVER_TEXT: usize = 64 * 1024;

/// A connected server.
pub struct Connection {
    ws: WebSocket<GuardedStream>,
    /// Requests sent whose replies have not been read (late ones): the next replies are
    /// theirs, and are discarded.
    stale: u32,
    /// Late replies read and discarded, not yet taken by [`Self::take_discarded`].
    discarded: u64,
    max_reply_bytes: usize,
}

/// What one read found.
enum Frame {
    Binary(Vec<u8>),
    Text(String),
    /// Nothing complete yet (only when polling).
    Nothing,
}

fn millis(d: Duration) -> u64 {
    u64::try_from(d.as_millis()).unwrap_or(u64::MAX)
}

impl Connection {
    /// Connects to `url` (`ws://HOST:PORT[/PATH]`), upgrades, and reads the metadata frame,
    /// all of it within `timeout`. Frames above `max_reply_bytes` are refused.
    pub fn open(
        url: &str,
        timeout: Duration,
        max_reply_bytes: usize,
    ) -> Result<(Self, Value), OpenpiError> {
        let started = Instant::now();
        let deadline = started + timeout;
        let timeout_ms = millis(timeout);
        let fail = |why: String| OpenpiError::Connect {
            url: url.to_owned(),
            why,
        };
        let late = |stage| OpenpiError::OpenTimeout { stage, timeout_ms };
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
        let addrs = resolve(&host, port, deadline)
            .map_err(|e| e.map_or_else(|| late(OpenStage::Resolve), fail))?;
        let mut last = String::from("no address");
        let mut timed_out = false;
        let mut tcp = None;
        for addr in addrs {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                timed_out = true;
                break;
            }
            match TcpStream::connect_timeout(&addr, left) {
                Ok(s) => {
                    tcp = Some(s);
                    break;
                }
                Err(e) => {
                    timed_out = matches!(e.kind(), ErrorKind::TimedOut | ErrorKind::WouldBlock);
                    last = e.to_string();
                }
            }
        }
        let tcp = match tcp {
            Some(tcp) => tcp,
            None if timed_out => return Err(late(OpenStage::Tcp)),
            None => return Err(fail(last)),
        };
        let _ = tcp.set_nodelay(true);
        let config = WebSocketConfig::default()
            .max_message_size(Some(max_reply_bytes))
            .max_frame_size(Some(max_reply_bytes));
        let stream = GuardedStream::new(tcp, Wait::Until(deadline));
        let ws = match tungstenite::client::client_with_config(request, stream, Some(config)) {
            Ok((ws, _response)) => ws,
            // The stream refused to wait past the deadline.
            Err(HandshakeError::Interrupted(_)) => return Err(late(OpenStage::Upgrade)),
            Err(HandshakeError::Failure(tungstenite::Error::Io(e)))
                if e.kind() == ErrorKind::WouldBlock =>
            {
                return Err(late(OpenStage::Upgrade));
            }
            Err(HandshakeError::Failure(e)) => return Err(fail(format!("websocket upgrade: {e}"))),
        };
        let mut conn = Self {
            ws,
            stale: 0,
            discarded: 0,
            max_reply_bytes,
        };
        let metadata = match conn.read_frame(Wait::Until(deadline)) {
            Ok(Frame::Binary(bytes)) => {
                unpack(&bytes).map_err(|e| OpenpiError::Metadata(e.to_string()))?
            }
            Ok(Frame::Text(text)) => return Err(OpenpiError::Server { text }),
            Ok(Frame::Nothing) | Err(OpenpiError::Late { .. }) => {
                return Err(late(OpenStage::Metadata));
            }
            Err(e) => return Err(e),
        };
        Ok((conn, metadata))
    }

    /// Sends one request, all of it by `deadline`.
    pub fn send(&mut self, request: &Value, deadline: Instant) -> Result<(), OpenpiError> {
        let bytes = pack(request);
        self.ws.get_mut().set_wait(Wait::Until(deadline));
        self.ws
            .send(Message::Binary(bytes.into()))
            .map_err(|e| match e {
                tungstenite::Error::ConnectionClosed | tungstenite::Error::AlreadyClosed => {
                    OpenpiError::Closed {
                        code: None,
                        reason: String::new(),
                    }
                }
                tungstenite::Error::Io(e) if e.kind() == ErrorKind::WouldBlock => {
                    OpenpiError::Io("the request could not be sent by its deadline".to_owned())
                }
                other => OpenpiError::Io(other.to_string()),
            })
    }

    /// Reads what the server sent while no reply was owed (before a request is sent, or
    /// after the last reply): the late replies of earlier requests are discarded; a reply
    /// beyond those is [`OpenpiError::OutOfStep`] (the server answers out of step with the
    /// requests, so no later reply could be trusted to be its request's). [`Wait::Poll`]
    /// reads only what has come; [`Wait::Until`] also waits for more until then.
    pub fn check_in_step(&mut self, wait: Wait) -> Result<(), OpenpiError> {
        loop {
            match self.read_frame(wait) {
                Ok(Frame::Nothing) | Err(OpenpiError::Late { .. }) => return Ok(()),
                Ok(Frame::Binary(_)) if self.stale > 0 => {
                    self.stale -= 1;
                    self.discarded += 1;
                }
                Ok(Frame::Binary(_)) => return Err(OpenpiError::OutOfStep),
                Ok(Frame::Text(text)) => return Err(OpenpiError::Server { text }),
                Err(e) => return Err(e),
            }
        }
    }

    /// Reads the reply to the last request sent, first discarding the late replies of
    /// earlier requests. With [`Wait::Until`], by that deadline: on a miss the reply
    /// becomes one more stale one ([`OpenpiError::Late`]). With [`Wait::Poll`], only what
    /// has come: `None` while the reply is not complete. The reply's bytes are returned
    /// undecoded.
    pub fn recv(&mut self, wait: Wait) -> Result<Option<Vec<u8>>, OpenpiError> {
        loop {
            match self.read_frame(wait) {
                Ok(Frame::Binary(bytes)) => {
                    if self.stale > 0 {
                        self.stale -= 1;
                        self.discarded += 1;
                        continue;
                    }
                    return Ok(Some(bytes));
                }
                Ok(Frame::Nothing) => return Ok(None),
                Ok(Frame::Text(text)) => return Err(OpenpiError::Server { text }),
                Err(e @ OpenpiError::Late { .. }) => {
                    self.abandon();
                    return Err(e);
                }
                Err(e) => return Err(e),
            }
        }
    }

    /// The reply to the last request will not be waited for: when it comes it is
    /// discarded as late.
    pub fn abandon(&mut self) {
        self.stale = self.stale.saturating_add(1);
    }

    /// Replies owed by the server to requests whose deadline passed.
    pub fn stale(&self) -> u32 {
        self.stale
    }

    /// Late replies read and discarded since the last call.
    pub fn take_discarded(&mut self) -> u64 {
        std::mem::take(&mut self.discarded)
    }

    /// Closes politely (best effort, without waiting on the server).
    pub fn close(mut self) {
        self.ws.get_mut().set_wait(Wait::Poll);
        let _ = self.ws.close(None);
        let _ = self.ws.flush();
    }

    fn read_frame(&mut self, wait: Wait) -> Result<Frame, OpenpiError> {
        self.ws.get_mut().set_wait(wait);
        loop {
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
                Err(tungstenite::Error::Io(e)) if e.kind() == ErrorKind::WouldBlock => {
                    return match wait {
                        Wait::Poll => Ok(Frame::Nothing),
                        Wait::Until(_) => Err(OpenpiError::Late { deadline_ms: 0 }),
                    };
                }
                Err(tungstenite::Error::Io(e)) if is_too_fragmented(&e) => {
                    return Err(OpenpiError::TooFragmented { max: MAX_FRAGMENTS });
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

/// The addresses of `host`, by `deadline`: an IP address as it is; a name looked up on a
/// thread of its own, so a resolver that does not answer cannot hold the caller past the
/// deadline (`Err(None)`; `Err(Some(why))` for a failed lookup).
fn resolve(host: &str, port: u16, deadline: Instant) -> Result<Vec<SocketAddr>, Option<String>> {
    if let Ok(ip) = host.parse::<IpAddr>() {
        return Ok(vec![SocketAddr::new(ip, port)]);
    }
    let (tx, rx) = mpsc::channel();
    let name = host.to_owned();
    std::thread::Builder::new()
        .name("openpi-resolve".to_owned())
        .spawn(move || {
            let found = (name.as_str(), port)
                .to_socket_addrs()
                .map(Iterator::collect::<Vec<_>>)
                .map_err(|e| e.to_string());
            // The caller may have stopped waiting.
            let _ = tx.send(found);
        })
        .map_err(|e| Some(e.to_string()))?;
    match rx.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
        Ok(found) => found.map_err(Some),
        Err(_) => Err(None),
    }
}
