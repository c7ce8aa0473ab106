//! Golden vectors: bytes packed by openpi's own `msgpack_numpy` (tracked, written by
//! `tests/golden/generate.py`) decode here, and what this crate packs is byte for byte the
//! same. With python and the openpi packages (`cargo xtask setup` installs them into
//! `.deps/python-openpi`), the tests also regenerate the vectors and have openpi decode
//! this crate's bytes. Without them those tests fail, unless `OPENPI_PYTHON_SKIP=1` is
//! set, which turns them into a loud skip.

#![allow(clippy::unwrap_used)]

mod support;

use host_core::EpisodeInfo;
use openpi::ClientConfig;
use openpi::client::build_request;
use openpi::config::ImageKey;
use openpi::msgpack::{Dtype, NdArray, NpScalar, get, pack, unpack};
use openpi::rmpv::Value;
use protocol::s1::{ACTION_DIMS, REGION_FRAMES};
use std::path::Path;
use support::openpi_python;

fn golden(name: &str) -> Vec<u8> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/golden")
        .join(name);
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn map(bytes: &[u8]) -> Vec<(Value, Value)> {
    match unpack(bytes).unwrap() {
        Value::Map(m) => m,
        other => panic!("not a map: {other}"),
    }
}

fn array(m: &[(Value, Value)], key: &str) -> NdArray {
    NdArray::from_value(get(m, key).unwrap()).unwrap().unwrap()
}

/// The request the S1 client builds for the golden request's content.
fn our_request() -> Value {
    let mut config = ClientConfig::default();
    config.request.prompt = Some("toss the ball".to_owned());
    config.request.images = vec![ImageKey {
        key: "observation/image".to_owned(),
        shape: vec![4, 4, 3],
    }];
    let mut r = openpi::client::zero_request();
    (r.episode, r.seq, r.frame) = (3, 2, 12);
    for (i, x) in r.state.0.iter_mut().enumerate() {
        *x = i as f32 / 8.0;
    }
    for (f, a) in r.committed.iter_mut().enumerate() {
        for (d, x) in a.0.iter_mut().enumerate() {
            *x = (f * ACTION_DIMS + d) as f32 / 64.0;
        }
    }
    let info = EpisodeInfo {
        episode: 3,
        configuration: 0,
        seed: 77,
        phase: host_core::EpisodePhase::Online,
        reset: host_core::Reset::Nominal,
    };
    build_request(&config, &r, Some(&info), &[])
}

/// A reply as `hil-policy-server` and the test peers build it.
fn our_reply() -> Value {
    let actions: Vec<f32> = (0..32 * 31).map(|i| i as f32 / 16.0).collect();
    let token: Vec<f32> = (0..256).map(|i| (i as f32 - 128.0) / 128.0).collect();
    Value::Map(vec![
        (
            Value::from("actions"),
            NdArray::from_f32(vec![32, 31], &actions)
                .unwrap()
                .to_value(),
        ),
        (
            Value::from("rl_token"),
            NdArray::from_f32(vec![256], &token).unwrap().to_value(),
        ),
        (
            Value::from("policy_timing"),
            Value::Map(vec![(Value::from("infer_ms"), Value::F64(10.5))]),
        ),
        (
            Value::from("server_timing"),
            Value::Map(vec![
                (Value::from("infer_ms"), Value::F64(11.25)),
                (Value::from("prev_total_ms"), Value::F64(20.0)),
            ]),
        ),
    ])
}

#[test]
fn openpi_requests_decode_and_ours_are_the_same_bytes() {
    let bytes = golden("request.msgpack");
    let m = map(&bytes);
    let state = array(&m, "observation/state");
    assert_eq!((state.dtype(), state.shape()), (Dtype::F32, &[64usize][..]));
    assert_eq!(state.to_f32().unwrap()[9], 9.0 / 8.0);
    let image = array(&m, "observation/image");
    assert_eq!(
        (image.dtype(), image.shape()),
        (Dtype::U8, &[4usize, 4, 3][..])
    );
    assert_eq!(
        get(&m, "prompt").and_then(Value::as_str),
        Some("toss the ball")
    );
    assert_eq!(get(&m, "s1/seed").and_then(Value::as_u64), Some(77));
    let committed = array(&m, "s1/committed");
    assert_eq!(committed.shape(), &[REGION_FRAMES, ACTION_DIMS]);
    assert_eq!(
        pack(&our_request()),
        bytes,
        "the client's request differs from openpi's packing"
    );
}

#[test]
fn openpi_replies_decode_and_ours_are_the_same_bytes() {
    let bytes = golden("reply.msgpack");
    let m = map(&bytes);
    let actions = array(&m, "actions");
    assert_eq!(actions.shape(), &[32, 31]);
    assert_eq!(actions.to_f32().unwrap()[100], 100.0 / 16.0);
    assert_eq!(array(&m, "rl_token").to_f32().unwrap()[0], -1.0);
    let Some(Value::Map(t)) = get(&m, "server_timing") else {
        panic!()
    };
    assert_eq!(get(t, "prev_total_ms").and_then(Value::as_f64), Some(20.0));
    assert_eq!(
        pack(&our_reply()),
        bytes,
        "the reply differs from openpi's packing"
    );
}

#[test]
fn openpi_arrays_and_scalars_of_every_dtype_decode() {
    let m = map(&golden("dtypes.msgpack"));
    let f = |k| array(&m, k).to_f32();
    assert_eq!(f("f8"), Some(vec![1.5, -2.0]));
    assert_eq!(f("f2"), Some(vec![1.0, -2.0]));
    assert_eq!(f("be_f4"), Some(vec![1.5, 3.0]));
    assert_eq!(array(&m, "u1").data(), &[1, 2, 3, 255]);
    assert_eq!(array(&m, "u1").dtype().as_numpy(), "|u1");
    // Integer and boolean arrays decode, but are not float data.
    assert_eq!(f("i8"), None);
    assert_eq!(array(&m, "i8").data()[8..], (1i64 << 40).to_le_bytes());
    assert_eq!(array(&m, "b1").data(), &[1, 0]);
    assert_eq!(array(&m, "empty").shape(), &[0, 31]);
    let s = |k| NpScalar::from_value(get(&m, k).unwrap()).unwrap().unwrap();
    assert_eq!(s("scalar_f4").dtype.as_numpy(), "<f4");
    assert_eq!(s("scalar_f4").value.as_f64(), Some(2.5));
    assert_eq!(s("scalar_i8").value.as_i64(), Some(-7));
    assert_eq!(s("scalar_b").value, Value::Boolean(true));
}

#[test]
fn python_openpi_regenerates_the_tracked_vectors() {
    let Some(mut python) = openpi_python() else {
        return;
    };
    let out = tempfile::tempdir().unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/generate.py");
    let status = python.arg(script).arg(out.path()).status().unwrap();
    assert!(status.success());
    for name in ["request.msgpack", "reply.msgpack", "dtypes.msgpack"] {
        let fresh = std::fs::read(out.path().join(name)).unwrap();
        assert_eq!(
            fresh,
            golden(name),
            "{name}: openpi now packs it differently"
        );
    }
}

#[test]
fn python_openpi_decodes_our_bytes() {
    let Some(mut python) = openpi_python() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("ours.msgpack");
    let mut fields = match our_request() {
        Value::Map(m) => m,
        _ => unreachable!(),
    };
    let wide = NdArray::new(
        Dtype::parse(">f8").unwrap(),
        vec![1],
        (-0.5f64).to_be_bytes().to_vec(),
    )
    .unwrap();
    fields.push((Value::from("wide"), wide.to_value()));
    let scalar = NpScalar {
        dtype: Dtype::parse("<i8").unwrap(),
        value: Value::from(-7),
    };
    fields.push((Value::from("count"), scalar.to_value()));
    std::fs::write(&file, pack(&Value::Map(fields))).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/describe.py");
    let out = python.arg(script).arg(&file).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let seen: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(seen["observation/state"]["dtype"], "<f4");
    assert_eq!(seen["observation/state"]["shape"], serde_json::json!([64]));
    assert_eq!(seen["observation/state"]["values"][9], 9.0 / 8.0);
    assert_eq!(seen["observation/image"]["dtype"], "|u1");
    assert_eq!(
        seen["observation/image"]["shape"],
        serde_json::json!([4, 4, 3])
    );
    assert_eq!(seen["s1/committed"]["shape"], serde_json::json!([6, 31]));
    assert_eq!(seen["s1/committed"]["values"][31], 31.0 / 64.0);
    assert_eq!(seen["prompt"], "toss the ball");
    assert_eq!(seen["s1/seed"], 77);
    assert_eq!(seen["wide"]["dtype"], ">f8");
    assert_eq!(seen["wide"]["values"][0], -0.5);
    assert_eq!(
        seen["count"],
        serde_json::json!({"scalar": true, "dtype": "<i8", "value": -7})
    );
}
