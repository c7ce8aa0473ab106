//! `probe`: connect to a server, send a few requests and summarise what it answers.

use crate::client::{build_request, check_reply, float_array, zero_request};
use crate::config::ClientConfig;
use crate::connection::Connection;
use crate::error::OpenpiError;
use crate::msgpack::{Dtype, NdArray, NpScalar, unpack};
use crate::stream::Wait;
use rmpv::Value;
use serde_json::json;
use std::time::{Duration, Instant};

/// What a probe found.
#[derive(Debug, Clone, PartialEq)]
pub struct ProbeReport {
    /// The server's metadata, as JSON.
    pub metadata: serde_json::Value,
    /// The shape of the last reply's actions, as sent (before any mapping).
    pub action_shape: Vec<usize>,
    /// The length of the last reply's RL token (0: none).
    pub rl_token_dims: usize,
    /// Round-trip times of every request, ms, in order.
    pub latencies_ms: Vec<f64>,
}

impl ProbeReport {
    /// The line the probe command prints: [`Self::to_json`] with its keys in the documented
    /// order (`metadata`, `action_shape`, `rl_token_dims`, `latency_ms`).
    pub fn to_json_line(&self) -> String {
        let j = self.to_json();
        let part = |k: &str| serde_json::to_string(&j[k]).unwrap_or_default();
        format!(
            "{{\"metadata\": {}, \"action_shape\": {}, \"rl_token_dims\": {}, \"latency_ms\": {}}}",
            part("metadata"),
            part("action_shape"),
            part("rl_token_dims"),
            part("latency_ms")
        )
    }

    /// The probe's summary as JSON: metadata, action shape, token width, and the p50 and
    /// p99 round trip (nearest rank).
    pub fn to_json(&self) -> serde_json::Value {
        json!({
            "metadata": self.metadata,
            "action_shape": self.action_shape,
            "rl_token_dims": self.rl_token_dims,
            "latency_ms": {
                "p50": percentile(&self.latencies_ms, 50.0),
                "p99": percentile(&self.latencies_ms, 99.0),
            },
        })
    }
}

/// Nearest-rank percentile of `values` (0 for none).
pub fn percentile(values: &[f64], p: f64) -> f64 {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    let rank = ((p / 100.0) * v.len() as f64).ceil() as usize;
    v[rank.clamp(1, v.len()) - 1]
}

/// How long the probe listens after the last reply for one more that no request asked
/// for (a server that answers twice is out of step).
pub const QUIET_AFTER_MS: u64 = 100;

/// Connects to `config.url`, sends `requests` requests (`request`, or by default the
/// configured mapping's zero-filled S1 request) and waits up to `timeout` for each reply
/// as a whole. Each reply is checked as the client checks it ([`check_reply`]: actions'
/// shape, dtype, finiteness and magnitude; the token's dtype, finiteness, magnitude and
/// width), so a server the client would refuse fails the probe with the client's error.
/// A reply no request asked for, up to [`QUIET_AFTER_MS`] after the last, fails it too
/// ([`OpenpiError::OutOfStep`]).
pub fn probe(
    config: &ClientConfig,
    requests: usize,
    request: Option<&Value>,
    timeout: Duration,
) -> Result<ProbeReport, OpenpiError> {
    let (mut conn, metadata) = Connection::open(
        &config.url,
        Duration::from_millis(config.connect_timeout_ms),
        config.max_reply_bytes,
    )?;
    let s1 = zero_request();
    let default = build_request(config, &s1, None, &[]);
    // A request of the caller's own is not the S1 request the echo check compares with.
    let mut check = config.clone();
    if request.is_some() {
        check.request.s1_fields = false;
    }
    let request = request.unwrap_or(&default);
    let mut report = ProbeReport {
        metadata: to_json(&metadata),
        action_shape: Vec::new(),
        rl_token_dims: 0,
        latencies_ms: Vec::new(),
    };
    let timeout_ms = u64::try_from(timeout.as_millis()).unwrap_or(u64::MAX);
    let late = || OpenpiError::Late {
        deadline_ms: timeout_ms,
    };
    let mut token_dims = None;
    for _ in 0..requests.max(1) {
        let start = Instant::now();
        let deadline = start.checked_add(timeout).ok_or_else(|| {
            OpenpiError::Config(format!("a timeout of {timeout_ms} ms is out of range"))
        })?;
        conn.check_in_step(Wait::Poll)?;
        conn.send(request, deadline)?;
        let bytes = match conn.recv(Wait::Until(deadline)) {
            Ok(Some(bytes)) => bytes,
            Ok(None) | Err(OpenpiError::Late { .. }) => return Err(late()),
            Err(e) => return Err(e),
        };
        report
            .latencies_ms
            .push(start.elapsed().as_secs_f64() * 1000.0);
        let (_, token, _) = check_reply(&check, &bytes, &s1, &mut token_dims)?;
        report.rl_token_dims = token.len();
        report.action_shape = sent_shape(config, &bytes)?;
    }
    conn.check_in_step(Wait::Until(
        Instant::now() + Duration::from_millis(QUIET_AFTER_MS),
    ))?;
    conn.close();
    Ok(report)
}

/// The shape of a reply's actions as sent (before any mapping).
fn sent_shape(config: &ClientConfig, bytes: &[u8]) -> Result<Vec<usize>, OpenpiError> {
    let reply = unpack(bytes).map_err(|e| OpenpiError::Malformed(e.to_string()))?;
    let Value::Map(fields) = &reply else {
        return Err(OpenpiError::Malformed("the reply is not a map".to_owned()));
    };
    let key = config.reply.actions_key.as_str();
    let actions = float_array(fields, key)?.ok_or_else(|| OpenpiError::MissingActions {
        key: key.to_owned(),
    })?;
    Ok(actions.shape().to_vec())
}

/// A msgpack value as JSON: numpy arrays and scalars become
/// `{"__ndarray__": true, "dtype", "shape", "data": [numbers]}` (data only for up to 64
/// elements) and `{"__npgeneric__": true, "dtype", "data"}`; other binary as a byte list.
pub fn to_json(value: &Value) -> serde_json::Value {
    if let Ok(Some(a)) = NdArray::from_value(value) {
        let mut out = json!({
            "__ndarray__": true,
            "dtype": a.dtype().as_numpy(),
            "shape": a.shape(),
        });
        if a.len() <= 64
            && let Some(values) = a.to_f32()
        {
            out["data"] = json!(values);
        }
        return out;
    }
    if let Ok(Some(s)) = NpScalar::from_value(value) {
        return json!({"__npgeneric__": true, "dtype": s.dtype.as_numpy(), "data": to_json(&s.value)});
    }
    match value {
        Value::Nil => serde_json::Value::Null,
        Value::Boolean(b) => json!(b),
        Value::Integer(i) => match (i.as_u64(), i.as_i64()) {
            (Some(u), _) => json!(u),
            (_, Some(s)) => json!(s),
            _ => serde_json::Value::Null,
        },
        Value::F32(x) => json!(x),
        Value::F64(x) => json!(x),
        Value::String(s) => json!(s.as_str().unwrap_or_default()),
        Value::Binary(b) => json!(b),
        Value::Array(items) => serde_json::Value::Array(items.iter().map(to_json).collect()),
        Value::Map(fields) => {
            let mut map = serde_json::Map::new();
            for (k, v) in fields {
                let key = match k {
                    Value::String(s) => s.as_str().unwrap_or_default().to_owned(),
                    Value::Binary(b) => String::from_utf8_lossy(b).into_owned(),
                    other => other.to_string(),
                };
                map.insert(key, to_json(v));
            }
            serde_json::Value::Object(map)
        }
        Value::Ext(_, _) => serde_json::Value::Null,
    }
}

/// A JSON request as msgpack: objects with `"__ndarray__": true` and `dtype`, `shape` and
/// `data` (a flat list of numbers) become numpy arrays; other values map one to one.
pub fn from_json(value: &serde_json::Value) -> Result<Value, String> {
    use serde_json::Value as J;
    Ok(match value {
        J::Null => Value::Nil,
        J::Bool(b) => Value::Boolean(*b),
        J::Number(n) => match (n.as_u64(), n.as_i64(), n.as_f64()) {
            (Some(u), _, _) => Value::from(u),
            (_, Some(i), _) => Value::from(i),
            (_, _, Some(f)) => Value::F64(f),
            _ => return Err(format!("number {n}")),
        },
        J::String(s) => Value::from(s.as_str()),
        J::Array(items) => Value::Array(items.iter().map(from_json).collect::<Result<_, _>>()?),
        J::Object(map) if map.get("__ndarray__") == Some(&J::Bool(true)) => {
            json_array(map)?.to_value()
        }
        J::Object(map) => Value::Map(
            map.iter()
                .map(|(k, v)| Ok((Value::from(k.as_str()), from_json(v)?)))
                .collect::<Result<_, String>>()?,
        ),
    })
}

fn json_array(map: &serde_json::Map<String, serde_json::Value>) -> Result<NdArray, String> {
    let dtype = map
        .get("dtype")
        .and_then(|d| d.as_str())
        .ok_or("an __ndarray__ needs a dtype string")?;
    let dtype = Dtype::parse(dtype).map_err(|e| e.to_string())?;
    let shape = map
        .get("shape")
        .and_then(|s| s.as_array())
        .ok_or("an __ndarray__ needs a shape list")?
        .iter()
        .map(|n| {
            n.as_u64()
                .and_then(|n| usize::try_from(n).ok())
                .ok_or("shape entries are sizes")
        })
        .collect::<Result<Vec<_>, _>>()?;
    let data = map
        .get("data")
        .and_then(|s| s.as_array())
        .ok_or("an __ndarray__ needs a data list")?;
    let mut bytes = Vec::new();
    for x in data {
        let f = x.as_f64().ok_or("data entries are numbers")?;
        match (dtype.kind, dtype.itemsize) {
            (crate::msgpack::Kind::Float, 4) => bytes.extend((f as f32).to_le_bytes()),
            (crate::msgpack::Kind::Float, 8) => bytes.extend(f.to_le_bytes()),
            (crate::msgpack::Kind::Uint, 1) | (crate::msgpack::Kind::Bool, 1) => {
                bytes.push(f.clamp(0.0, 255.0) as u8)
            }
            (crate::msgpack::Kind::Int, 4) => bytes.extend((f as i32).to_le_bytes()),
            (crate::msgpack::Kind::Int, 8) => bytes.extend((f as i64).to_le_bytes()),
            _ => {
                return Err(format!(
                    "dtype {} is not written from JSON",
                    dtype.as_numpy()
                ));
            }
        }
    }
    if dtype.order == crate::msgpack::ByteOrder::Big {
        return Err("big-endian arrays are not written from JSON".to_owned());
    }
    NdArray::new(dtype, shape, bytes).map_err(|e| e.to_string())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::msgpack::get;

    #[test]
    fn the_line_has_the_documented_keys_in_order() {
        let r = ProbeReport {
            metadata: json!({"b": 1, "a": 2}),
            action_shape: vec![32, 31],
            rl_token_dims: 0,
            latencies_ms: vec![1.0, 3.0],
        };
        let line = r.to_json_line();
        assert!(line.starts_with("{\"metadata\": "), "{line}");
        let order: Vec<_> = ["metadata", "action_shape", "rl_token_dims", "latency_ms"]
            .iter()
            .map(|k| line.find(&format!("\"{k}\"")).unwrap())
            .collect();
        assert!(order.windows(2).all(|w| w[0] < w[1]), "{line}");
        let back: serde_json::Value = serde_json::from_str(&line).unwrap();
        assert_eq!(back, r.to_json());
        assert_eq!(back["latency_ms"], json!({"p50": 1.0, "p99": 3.0}));
    }

    #[test]
    fn percentiles_are_nearest_rank() {
        let v = [5.0, 1.0, 3.0, 2.0, 4.0];
        assert_eq!(percentile(&v, 50.0), 3.0);
        assert_eq!(percentile(&v, 99.0), 5.0);
        assert_eq!(percentile(&[], 50.0), 0.0);
    }

    #[test]
    fn json_requests_carry_numpy_arrays() {
        let j: serde_json::Value = serde_json::from_str(
            r#"{"observation/state": {"__ndarray__": true, "dtype": "<f4", "shape": [2],
                "data": [1.0, 2.5]}, "prompt": "toss"}"#,
        )
        .unwrap();
        let v = from_json(&j).unwrap();
        let Value::Map(fields) = &v else { panic!() };
        let a = NdArray::from_value(get(fields, "observation/state").unwrap())
            .unwrap()
            .unwrap();
        assert_eq!(a.to_f32(), Some(vec![1.0, 2.5]));
        assert_eq!(get(fields, "prompt").and_then(Value::as_str), Some("toss"));
        assert_eq!(to_json(&v), j);
        let short: serde_json::Value = serde_json::from_str(
            r#"{"__ndarray__": true, "dtype": "<f4", "shape": [3], "data": [1.0]}"#,
        )
        .unwrap();
        assert!(from_json(&short).is_err());
    }
}
