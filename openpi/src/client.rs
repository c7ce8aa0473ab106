//! [`OpenpiPolicy`]: an openpi policy server as the host's [`BasePolicy`].

use crate::config::ClientConfig;
use crate::connection::Connection;
use crate::error::OpenpiError;
use crate::msgpack::{Dtype, NdArray, get, unpack};
use crate::stream::Wait;
use host_core::{BasePolicy, EpisodeInfo, Inference, PolicyError, Submitted};
use protocol::s1::{ACTION_DIMS, HORIZON, REGION_FRAMES, STATE_DIMS};
use protocol::{Action, Chunk, Intervention, S1ChunkRequest};
use rmpv::Value;
use std::time::{Duration, Instant};

/// Requests left unanswered after which the server counts as not answering and the
/// connection is dropped (and reopened with backoff).
pub const MAX_STALE: u32 = 3;

/// What happened so far, one counter per outcome.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Counters {
    /// Requests sent.
    pub requests: u64,
    /// Replies used (on time and well-formed).
    pub ok: u64,
    /// Requests whose reply missed the deadline.
    pub late: u64,
    /// Late replies read afterwards and discarded.
    pub discarded_late: u64,
    /// Connections opened.
    pub connects: u64,
    /// Connection attempts that failed.
    pub connect_failures: u64,
    /// Requests refused while waiting to reconnect.
    pub backoff_refusals: u64,
    /// Connections lost (closed, reset, I/O error, unresponsive server).
    pub connection_losses: u64,
    /// Text frames (server errors).
    pub server_errors: u64,
    /// Replies without the actions key.
    pub missing_actions: u64,
    /// Actions or token that are not numpy arrays, or malformed numpy values.
    pub not_arrays: u64,
    /// Actions or token of a non-float dtype.
    pub wrong_dtype: u64,
    /// Actions or token of the wrong shape.
    pub wrong_shape: u64,
    /// Actions or token with NaN or infinity.
    pub non_finite: u64,
    /// Actions or token beyond the configured magnitude limits.
    pub out_of_range: u64,
    /// Replies the server sent while none was owed (out of step with the requests).
    pub out_of_step: u64,
    /// Replies that are not msgpack maps.
    pub malformed: u64,
    /// Reply frames over the size cap, or split into more websocket frames than the cap.
    pub too_large: u64,
}

/// Timing the server reported with its last reply (openpi's `server_timing`).
#[derive(Debug, Default, Clone, Copy, PartialEq)]
pub struct ServerTiming {
    /// The policy's inference time, ms.
    pub infer_ms: Option<f64>,
    /// The server's whole previous request, ms.
    pub prev_total_ms: Option<f64>,
}

/// An openpi policy server (websocket, msgpack-numpy) as a [`BasePolicy`].
///
/// Every request has [`ClientConfig::deadline_ms`] to be answered, as a whole, counted
/// from the request: a later reply is reported as an error (the controller then runs its
/// late-chunk path: the previous chunk's tail, then a safe stop) and discarded when it
/// comes. A lost connection is reopened on a later request, after a backoff that doubles
/// from `reconnect_min_ms` to `reconnect_max_ms`. Every unusable reply is a typed
/// [`OpenpiError`] (kept as [`OpenpiPolicy::last_error`]) and a counter; the next request
/// goes on normally. [`BasePolicy::submit`] and [`BasePolicy::poll`] send a request and
/// read its reply without blocking, so a real-time loop keeps serving its controller
/// while the request is out.
pub struct OpenpiPolicy {
    config: ClientConfig,
    conn: Option<Connection>,
    metadata: Option<Value>,
    counters: Counters,
    last_error: Option<OpenpiError>,
    backoff: Duration,
    next_attempt: Option<Instant>,
    episode: Option<EpisodeInfo>,
    camera: Vec<(String, Value)>,
    token_dims: Option<usize>,
    token_width: Option<usize>,
    timing: ServerTiming,
    pending: Option<Pending>,
}

/// The request that is out.
#[derive(Debug, Clone, Copy)]
struct Pending {
    request: S1ChunkRequest,
    started: Instant,
    deadline: Instant,
}

impl OpenpiPolicy {
    /// A client for `config` (validated); it connects on the first use.
    pub fn new(config: ClientConfig) -> Result<Self, OpenpiError> {
        config
            .validate()
            .map_err(|e| OpenpiError::Config(e.to_string()))?;
        let backoff = Duration::from_millis(config.reconnect_min_ms);
        Ok(Self {
            config,
            conn: None,
            metadata: None,
            counters: Counters::default(),
            last_error: None,
            backoff,
            next_attempt: None,
            episode: None,
            camera: Vec::new(),
            token_dims: None,
            token_width: None,
            timing: ServerTiming::default(),
            pending: None,
        })
    }

    /// Connects now (if not connected) and returns the server's metadata.
    pub fn connect(&mut self) -> Result<&Value, OpenpiError> {
        self.ensure_connected(Duration::from_millis(self.config.connect_timeout_ms))?;
        Ok(self.metadata.get_or_insert(Value::Map(Vec::new())))
    }

    /// The configuration.
    pub fn config(&self) -> &ClientConfig {
        &self.config
    }

    /// The counters.
    pub fn counters(&self) -> Counters {
        self.counters
    }

    /// The last error, if any.
    pub fn last_error(&self) -> Option<&OpenpiError> {
        self.last_error.as_ref()
    }

    /// The metadata of the current (or last) connection.
    pub fn metadata(&self) -> Option<&Value> {
        self.metadata.as_ref()
    }

    /// The token width the server's replies carry, once one arrived (0: no token).
    pub fn token_dims(&self) -> Option<usize> {
        self.token_dims
    }

    /// Gives every inference's token `width` values, whatever width the server sends: its
    /// first `width` values, then zeros. A learner is built for one token width; a stock
    /// openpi policy sends no token at all, and another policy may send a narrower or a
    /// wider one. [`Self::token_dims`] still says what the server sends.
    pub fn with_token_width(mut self, width: usize) -> Self {
        self.token_width = Some(width);
        self
    }

    /// The width every inference's token is given ([`Self::with_token_width`]); `None`:
    /// the server's own.
    pub fn token_width(&self) -> Option<usize> {
        self.token_width
    }

    /// The server's timing of the last reply.
    pub fn server_timing(&self) -> ServerTiming {
        self.timing
    }

    /// Whether a request is out (submitted, not yet answered or given up).
    pub fn is_pending(&self) -> bool {
        self.pending.is_some()
    }

    /// Gives the next requests what the cameras show: `value` under `key` (replacing a
    /// configured zero-filled image of that key). It goes to the policy server only.
    pub fn see(&mut self, key: &str, value: Value) {
        match self.camera.iter_mut().find(|(k, _)| k == key) {
            Some(slot) => slot.1 = value,
            None => self.camera.push((key.to_owned(), value)),
        }
    }

    /// The request map for `request`, as it is sent.
    pub fn request_value(&self, request: &S1ChunkRequest) -> Value {
        build_request(&self.config, request, self.episode.as_ref(), &self.camera)
    }

    /// Connects if not connected, the whole opening within `budget`.
    fn ensure_connected(&mut self, budget: Duration) -> Result<(), OpenpiError> {
        if self.conn.is_some() {
            return Ok(());
        }
        if let Some(at) = self.next_attempt {
            let now = Instant::now();
            if now < at {
                self.counters.backoff_refusals += 1;
                return Err(OpenpiError::Backoff {
                    wait_ms: u64::try_from((at - now).as_millis()).unwrap_or(u64::MAX),
                });
            }
        }
        match Connection::open(&self.config.url, budget, self.config.max_reply_bytes) {
            Ok((conn, metadata)) => {
                self.counters.connects += 1;
                self.conn = Some(conn);
                self.metadata = Some(metadata);
                self.next_attempt = None;
                self.backoff = Duration::from_millis(self.config.reconnect_min_ms);
                Ok(())
            }
            Err(e) => {
                self.counters.connect_failures += 1;
                self.schedule_reconnect();
                Err(e)
            }
        }
    }

    fn schedule_reconnect(&mut self) {
        self.next_attempt = Some(Instant::now() + self.backoff);
        let max = Duration::from_millis(self.config.reconnect_max_ms);
        self.backoff = self.backoff.saturating_mul(2).min(max);
    }

    fn drop_connection(&mut self) {
        if let Some(mut conn) = self.conn.take() {
            self.counters.discarded_late += conn.take_discarded();
            conn.close();
        }
        self.counters.connection_losses += 1;
        self.schedule_reconnect();
    }

    /// One inference, with the typed error: [`Self::try_submit`], then the reply by the
    /// request's deadline.
    pub fn try_infer(&mut self, request: &S1ChunkRequest) -> Result<Inference, OpenpiError> {
        self.try_submit(request)?;
        let result = self.wait_reply();
        self.record(result)
    }

    /// Sends `request`; its reply is read by [`Self::try_poll`] (or by [`Self::try_infer`]).
    /// Its deadline counts from now; if the connection must be opened first, that gets at
    /// most the connect timeout and what is left of the deadline. A request still out is
    /// abandoned first (its reply, when it comes, is discarded as late).
    pub fn try_submit(&mut self, request: &S1ChunkRequest) -> Result<(), OpenpiError> {
        if self.pending.is_some() {
            self.abandon_pending();
        }
        let started = Instant::now();
        let deadline = started + Duration::from_millis(self.config.deadline_ms);
        let sent = self.send(request, deadline);
        match sent {
            Ok(()) => {
                self.pending = Some(Pending {
                    request: *request,
                    started,
                    deadline,
                });
                Ok(())
            }
            Err(e) => self.record(Err(e)).map(|_| ()),
        }
    }

    /// The reply to the submitted request, if it has come (`None`: still out, and its
    /// deadline not passed; also `None` when nothing is out). Never blocks.
    pub fn try_poll(&mut self) -> Option<Result<Inference, OpenpiError>> {
        let pending = self.pending?;
        let Some(conn) = self.conn.as_mut() else {
            self.pending = None;
            let lost = OpenpiError::Io("the connection went while a request was out".to_owned());
            return Some(self.record(Err(lost)));
        };
        let received = conn.recv(Wait::Poll);
        self.counters.discarded_late += conn.take_discarded();
        let late = Instant::now() > pending.deadline;
        let result = match received {
            Ok(Some(_)) if late => {
                // Come, but polled only after the deadline: late all the same, not used.
                self.pending = None;
                self.counters.discarded_late += 1;
                Err(OpenpiError::Late {
                    deadline_ms: self.config.deadline_ms,
                })
            }
            Ok(Some(bytes)) => {
                self.pending = None;
                self.accept_reply(&pending, &bytes)
            }
            Ok(None) if late => {
                conn.abandon();
                self.pending = None;
                Err(OpenpiError::Late {
                    deadline_ms: self.config.deadline_ms,
                })
            }
            Ok(None) => return None,
            Err(e) => {
                self.pending = None;
                self.drop_connection();
                Err(e)
            }
        };
        Some(self.record(result))
    }

    /// Gives up the request that is out: its reply, when it comes, is discarded as late.
    pub fn abandon_pending(&mut self) {
        if self.pending.take().is_some() {
            if let Some(conn) = self.conn.as_mut() {
                conn.abandon();
            }
            let e = OpenpiError::Late {
                deadline_ms: self.config.deadline_ms,
            };
            self.count(&e);
            self.last_error = Some(e);
        }
    }

    /// Connects if needed, checks that the server is in step, and sends the request.
    fn send(&mut self, request: &S1ChunkRequest, deadline: Instant) -> Result<(), OpenpiError> {
        let connect = Duration::from_millis(self.config.connect_timeout_ms)
            .min(deadline.saturating_duration_since(Instant::now()));
        self.ensure_connected(connect)?;
        let value = self.request_value(request);
        let Some(conn) = self.conn.as_mut() else {
            return Err(OpenpiError::Io("not connected".to_owned()));
        };
        if conn.stale() >= MAX_STALE {
            let owed = conn.stale();
            self.drop_connection();
            return Err(OpenpiError::Unresponsive(owed));
        }
        // Late replies owed are read and discarded; anything more is out of step.
        let checked = conn.check_in_step(Wait::Poll);
        self.counters.discarded_late += conn.take_discarded();
        let sent = checked.and_then(|()| conn.send(&value, deadline));
        if let Err(e) = sent {
            // Out of step, a text frame (openpi closes after it), a close, or a broken
            // socket: this connection is done.
            self.drop_connection();
            return Err(e);
        }
        self.counters.requests += 1;
        Ok(())
    }

    /// Blocks for the reply of the pending request, until its deadline.
    fn wait_reply(&mut self) -> Result<Inference, OpenpiError> {
        let Some(pending) = self.pending.take() else {
            return Err(OpenpiError::Io("no request is out".to_owned()));
        };
        let Some(conn) = self.conn.as_mut() else {
            return Err(OpenpiError::Io("not connected".to_owned()));
        };
        let received = conn.recv(Wait::Until(pending.deadline));
        self.counters.discarded_late += conn.take_discarded();
        match received {
            Ok(Some(bytes)) => self.accept_reply(&pending, &bytes),
            Ok(None) | Err(OpenpiError::Late { .. }) => Err(OpenpiError::Late {
                deadline_ms: self.config.deadline_ms,
            }),
            Err(e) => {
                self.drop_connection();
                Err(e)
            }
        }
    }

    /// Decodes and checks the reply of `pending`. A reply that echoes another request is
    /// out of step: the connection is dropped (no later reply could be trusted).
    fn accept_reply(&mut self, pending: &Pending, bytes: &[u8]) -> Result<Inference, OpenpiError> {
        let latency = pending.started.elapsed();
        let checked = check_reply(&self.config, bytes, &pending.request, &mut self.token_dims);
        if let Err(OpenpiError::OutOfStep) = checked {
            self.drop_connection();
        }
        let (reference, mut token, timing) = checked?;
        self.timing = timing;
        if let Some(width) = self.token_width {
            fit_token(&mut token, width);
        }
        Ok(Inference {
            reference,
            token,
            latency,
        })
    }

    /// Counts the outcome and keeps its error.
    fn record(&mut self, result: Result<Inference, OpenpiError>) -> Result<Inference, OpenpiError> {
        match &result {
            Ok(_) => self.counters.ok += 1,
            Err(e) => {
                self.count(e);
                self.last_error = Some(e.clone());
            }
        }
        result
    }

    fn count(&mut self, e: &OpenpiError) {
        let c = &mut self.counters;
        match e {
            OpenpiError::Late { .. } => c.late += 1,
            OpenpiError::Server { .. } => c.server_errors += 1,
            OpenpiError::MissingActions { .. } => c.missing_actions += 1,
            OpenpiError::NotAnArray { .. } | OpenpiError::BadArray { .. } => c.not_arrays += 1,
            OpenpiError::WrongDtype { .. } => c.wrong_dtype += 1,
            OpenpiError::WrongShape { .. } => c.wrong_shape += 1,
            OpenpiError::NonFinite { .. } => c.non_finite += 1,
            OpenpiError::OutOfRange { .. } => c.out_of_range += 1,
            OpenpiError::Malformed(_) => c.malformed += 1,
            OpenpiError::TooLarge { .. } | OpenpiError::TooFragmented { .. } => c.too_large += 1,
            OpenpiError::OutOfStep => c.out_of_step += 1,
            // Connection outcomes are counted where they happen.
            OpenpiError::Config(_)
            | OpenpiError::Connect { .. }
            | OpenpiError::OpenTimeout { .. }
            | OpenpiError::Backoff { .. }
            | OpenpiError::Metadata(_)
            | OpenpiError::Closed { .. }
            | OpenpiError::Unresponsive(_)
            | OpenpiError::Io(_) => {}
        }
    }
}

impl BasePolicy for OpenpiPolicy {
    /// Remembers the episode (its seed goes with `s1_fields`) and connects if needed, so the
    /// first request's deadline is not spent on the connection.
    fn begin(&mut self, episode: &EpisodeInfo) {
        self.episode = Some(*episode);
        if let Err(e) = self.ensure_connected(Duration::from_millis(self.config.connect_timeout_ms))
        {
            self.last_error = Some(e);
        }
    }

    fn infer(&mut self, request: &S1ChunkRequest) -> Result<Inference, PolicyError> {
        self.try_infer(request).map_err(PolicyError::from)
    }

    fn submit(&mut self, request: &S1ChunkRequest) -> Submitted {
        match self.try_submit(request) {
            Ok(()) => Submitted::Pending,
            Err(e) => Submitted::Done(Err(PolicyError::from(e))),
        }
    }

    fn poll(&mut self) -> Option<Result<Inference, PolicyError>> {
        self.try_poll().map(|r| r.map_err(PolicyError::from))
    }

    fn abandon(&mut self) {
        self.abandon_pending();
    }
}

/// Decodes and checks reply frame `bytes` for `request` as the client checks every reply
/// ([`decode_reply`]), and that its token has the width of the earlier replies
/// (`token_dims`, set by the first reply). The probe runs this same check.
pub fn check_reply(
    config: &ClientConfig,
    bytes: &[u8],
    request: &S1ChunkRequest,
    token_dims: &mut Option<usize>,
) -> Result<(protocol::S1Chunk, Vec<f32>, ServerTiming), OpenpiError> {
    let (reference, token, timing) = decode_reply(config, bytes, request)?;
    match *token_dims {
        Some(k) if k != token.len() => {
            return Err(OpenpiError::WrongShape {
                key: config.reply.token_key.clone(),
                shape: vec![token.len()],
                expected: format!("[{k}] as in the earlier replies"),
            });
        }
        Some(_) => {}
        None => *token_dims = Some(token.len()),
    }
    Ok((reference, token, timing))
}

/// Makes `token` `width` values long: truncated past `width`, zero-padded below it (an
/// empty token becomes `width` zeros).
pub fn fit_token(token: &mut Vec<f32>, width: usize) {
    token.resize(width, 0.0);
}

/// Decodes reply frame `bytes` for `request` as the client does every reply: the S1
/// chunk (mapped and checked), the RL token (empty if none) and the server's timing.
pub fn decode_reply(
    config: &ClientConfig,
    bytes: &[u8],
    request: &S1ChunkRequest,
) -> Result<(protocol::S1Chunk, Vec<f32>, ServerTiming), OpenpiError> {
    let reply = unpack(bytes).map_err(|e| OpenpiError::Malformed(e.to_string()))?;
    let Value::Map(fields) = &reply else {
        return Err(OpenpiError::Malformed("the reply is not a map".to_owned()));
    };
    if config.request.s1_fields {
        check_echo(fields, request)?;
    }
    let timing = server_timing(fields);
    let reference = read_actions(config, fields, request)?;
    let token = read_token(config, fields)?;
    Ok((reference, token, timing))
}

/// The request map for `request` under `config`: the state, the configured images
/// (`camera` frames where given, zeros elsewhere), the prompt, the S1 fields and any
/// other camera values, in that order.
pub fn build_request(
    config: &ClientConfig,
    request: &S1ChunkRequest,
    episode: Option<&EpisodeInfo>,
    camera: &[(String, Value)],
) -> Value {
    let r = &config.request;
    let state: Vec<f32> = if r.state_dims.is_empty() {
        request.state.0.to_vec()
    } else {
        r.state_dims
            .iter()
            .map(|&d| request.state.0.get(d).copied().unwrap_or(0.0))
            .collect()
    };
    let mut map = Vec::new();
    if let Ok(a) = NdArray::from_f32(vec![state.len()], &state) {
        map.push((Value::from(r.state_key.as_str()), a.to_value()));
    }
    let seen = |key: &str| {
        camera
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.clone())
    };
    for image in &r.images {
        let value = seen(&image.key).or_else(|| {
            NdArray::zeros(Dtype::U8, image.shape.clone())
                .ok()
                .map(|a| a.to_value())
        });
        if let Some(v) = value {
            map.push((Value::from(image.key.as_str()), v));
        }
    }
    if let Some(prompt) = &r.prompt {
        map.push((
            Value::from(r.prompt_key.as_str()),
            Value::from(prompt.as_str()),
        ));
    }
    if r.s1_fields {
        let committed: Vec<f32> = request.committed.iter().flat_map(|a| a.0).collect();
        map.push((Value::from("s1/episode"), Value::from(request.episode)));
        map.push((Value::from("s1/seq"), Value::from(request.seq)));
        map.push((Value::from("s1/frame"), Value::from(request.frame)));
        let seed = episode.map_or(u64::from(request.episode), |e| e.seed);
        map.push((Value::from("s1/seed"), Value::from(seed)));
        if let Ok(a) = NdArray::from_f32(vec![REGION_FRAMES, ACTION_DIMS], &committed) {
            map.push((Value::from("s1/committed"), a.to_value()));
        }
    }
    for (key, value) in camera {
        if !r.images.iter().any(|i| &i.key == key) {
            map.push((Value::from(key.as_str()), value.clone()));
        }
    }
    Value::Map(map)
}

/// A float array under `key`, checked: a numpy array, of a float dtype, all finite.
pub(crate) fn float_array(
    fields: &[(Value, Value)],
    key: &str,
) -> Result<Option<NdArray>, OpenpiError> {
    let Some(value) = get(fields, key) else {
        return Ok(None);
    };
    let array = NdArray::from_value(value)
        .map_err(|error| OpenpiError::BadArray {
            key: key.to_owned(),
            error,
        })?
        .ok_or_else(|| OpenpiError::NotAnArray {
            key: key.to_owned(),
        })?;
    Ok(Some(array))
}

fn finite_f32(array: &NdArray, key: &str) -> Result<Vec<f32>, OpenpiError> {
    let values = array.to_f32().ok_or_else(|| OpenpiError::WrongDtype {
        key: key.to_owned(),
        dtype: array.dtype().as_numpy(),
    })?;
    if let Some(index) = values.iter().position(|x| !x.is_finite()) {
        return Err(OpenpiError::NonFinite {
            key: key.to_owned(),
            index,
        });
    }
    Ok(values)
}

/// The S1 chunk from the reply's actions: rows are frames from the request's frame, mapped
/// per dim (`scale * reply[map[d]] + offset`), the committed region kept if configured.
fn read_actions(
    config: &ClientConfig,
    fields: &[(Value, Value)],
    request: &S1ChunkRequest,
) -> Result<protocol::S1Chunk, OpenpiError> {
    let reply = &config.reply;
    let key = reply.actions_key.as_str();
    let array = float_array(fields, key)?.ok_or_else(|| OpenpiError::MissingActions {
        key: key.to_owned(),
    })?;
    let shape = array.shape().to_vec();
    let expected = || format!("[H >= {}, {}]", reply.min_frames, reply.action_dims);
    let (rows, cols) = match shape.as_slice() {
        &[h, d] if d == reply.action_dims && h >= reply.min_frames => (h, d),
        _ => {
            return Err(OpenpiError::WrongShape {
                key: key.to_owned(),
                shape,
                expected: expected(),
            });
        }
    };
    let values = finite_f32(&array, key)?;
    let held = request.committed[REGION_FRAMES - 1];
    let mut frames = [Action::<ACTION_DIMS>::ZERO; HORIZON];
    for (i, frame) in frames.iter_mut().enumerate() {
        if reply.keep_committed && i < REGION_FRAMES {
            *frame = request.committed[i];
            continue;
        }
        let row = i.min(rows - 1);
        for (d, x) in frame.0.iter_mut().enumerate() {
            *x = match config.column(d) {
                Some(c) => {
                    let v = values.get(row * cols + c).copied().unwrap_or(f32::NAN);
                    let scale = reply.scale.get(d).copied().unwrap_or(1.0);
                    let offset = reply.offset.get(d).copied().unwrap_or(0.0);
                    scale * v + offset
                }
                None => held.0[d],
            };
            let index = row * cols + config.column(d).unwrap_or(0);
            if !x.is_finite() {
                return Err(OpenpiError::NonFinite {
                    key: key.to_owned(),
                    index,
                });
            }
            if x.abs() > reply.max_abs_action {
                return Err(OpenpiError::OutOfRange {
                    key: key.to_owned(),
                    index,
                    value: *x,
                    limit: reply.max_abs_action,
                });
            }
        }
    }
    Ok(Chunk {
        episode: request.episode,
        seq: request.seq,
        first_frame: request.frame,
        frames,
        intervention: Intervention::None,
    })
}

/// The RL token (flattened), empty where none is configured or sent.
fn read_token(config: &ClientConfig, fields: &[(Value, Value)]) -> Result<Vec<f32>, OpenpiError> {
    let key = config.reply.token_key.as_str();
    if key.is_empty() {
        return Ok(Vec::new());
    }
    match float_array(fields, key)? {
        Some(a) if a.shape().len() == 1 || a.shape().iter().filter(|&&n| n != 1).count() <= 1 => {
            let values = finite_f32(&a, key)?;
            let limit = config.reply.max_abs_token;
            match values.iter().position(|x| x.abs() > limit) {
                Some(index) => Err(OpenpiError::OutOfRange {
                    key: key.to_owned(),
                    index,
                    value: values[index],
                    limit,
                }),
                None => Ok(values),
            }
        }
        Some(a) => Err(OpenpiError::WrongShape {
            key: key.to_owned(),
            shape: a.shape().to_vec(),
            expected: "a vector [K]".to_owned(),
        }),
        None => Ok(Vec::new()),
    }
}

/// A reply that echoes the request's `s1/episode` and `s1/seq` (this crate's server does;
/// openpi's stock server does not) must echo this request's: another's is out of step.
fn check_echo(fields: &[(Value, Value)], request: &S1ChunkRequest) -> Result<(), OpenpiError> {
    for (key, want) in [
        ("s1/episode", u64::from(request.episode)),
        ("s1/seq", u64::from(request.seq)),
    ] {
        if let Some(v) = get(fields, key)
            && v.as_u64() != Some(want)
        {
            return Err(OpenpiError::OutOfStep);
        }
    }
    Ok(())
}

fn server_timing(fields: &[(Value, Value)]) -> ServerTiming {
    let Some(Value::Map(t)) = get(fields, "server_timing") else {
        return ServerTiming::default();
    };
    let num = |k| get(t, k).and_then(Value::as_f64).filter(|x| x.is_finite());
    ServerTiming {
        infer_ms: num("infer_ms"),
        prev_total_ms: num("prev_total_ms"),
    }
}

/// An all-zero S1 request (state, committed actions) for probing a server.
pub fn zero_request() -> S1ChunkRequest {
    S1ChunkRequest {
        episode: 0,
        seq: 0,
        frame: 0,
        state: protocol::State([0.0; STATE_DIMS]),
        committed: [Action::ZERO; REGION_FRAMES],
    }
}
