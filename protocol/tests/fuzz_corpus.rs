//! The tracked seed corpus of the fuzz targets (`fuzz/seeds/`): valid frames and payloads of
//! every message kind, both directions, at the S1 sizes.
//!
//! Without seeds the stream fuzzer practically never produces a frame with a valid CRC, so
//! the postcard decoding behind it is not reached. This test generates the seeds and checks
//! that the tracked files are exactly what it generates, so the corpus cannot drift from the
//! messages. After a change to the messages, regenerate them with
//! `SMOOTHRL_WRITE_SEEDS=1 cargo test -p protocol --test fuzz_corpus` and commit the result.
//!
//! - `fuzz/seeds/stream_decoder/`: one byte (where the target splits the stream) followed by
//!   one whole frame, or a stream of every frame of one direction.
//! - `fuzz/seeds/payload_decoder/`: the bare postcard payload (the target adds CRC and COBS).

// In a test a failed unwrap is a failed test, with its location.
#![allow(clippy::unwrap_used, clippy::indexing_slicing)]

use protocol::framing::{self, S1_CONTROLLER_FRAME_MAX, S1_HOST_FRAME_MAX};
use protocol::s1::{ACTION_DIMS, HORIZON, REGION_FRAMES, STATE_DIMS};
use protocol::*;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Set to write the seeds instead of checking them.
const WRITE_VAR: &str = "SMOOTHRL_WRITE_SEEDS";

/// Split byte of the single-frame stream seeds: the target splits the stream in the middle.
const SPLIT_HALF: u8 = 0x80;

/// A deterministic action: small exact values (no libm, so every platform agrees).
fn action(seed: u32) -> Action<ACTION_DIMS> {
    let mut a = Action([0.0; ACTION_DIMS]);
    for (d, x) in a.0.iter_mut().enumerate() {
        let step = (seed as usize * 7 + d * 3) % 41;
        *x = (step as f32 - 20.0) * 0.0125;
    }
    a
}

fn limits() -> Limits<ACTION_DIMS> {
    Limits {
        position_min: Action([-1.5; ACTION_DIMS]),
        position_max: Action([1.5; ACTION_DIMS]),
        velocity_max: Action([2.0; ACTION_DIMS]),
        acceleration_max: Action([20.0; ACTION_DIMS]),
        jerk_max: Action([400.0; ACTION_DIMS]),
    }
}

fn chunk(seq: u32, intervention: Intervention) -> S1Chunk {
    let mut frames = [Action::ZERO; HORIZON];
    for (i, f) in frames.iter_mut().enumerate() {
        *f = action(seq * REGION_FRAMES as u32 + i as u32);
    }
    Chunk {
        episode: 3,
        seq,
        first_frame: seq * REGION_FRAMES as u32,
        frames,
        intervention,
    }
}

fn host_messages() -> Vec<(&'static str, S1HostMessage)> {
    use HostMessage as H;
    vec![
        (
            "host-hello-accepted",
            H::HelloReply(HelloReply::Accepted {
                version: PROTOCOL_VERSION,
                nonce: Nonce([0xA5; 16]),
            }),
        ),
        (
            "host-hello-rejected-version",
            H::HelloReply(HelloReply::Rejected(HandshakeError::VersionMismatch {
                host: PROTOCOL_VERSION,
                controller: PROTOCOL_VERSION + 1,
            })),
        ),
        (
            "host-hello-rejected-config",
            H::HelloReply(HelloReply::Rejected(HandshakeError::ConfigMismatch {
                host: LoopConfig::S1,
            })),
        ),
        (
            "host-hello-rejected-invalid",
            H::HelloReply(HelloReply::Rejected(HandshakeError::InvalidConfig)),
        ),
        (
            "host-episode-start",
            H::EpisodeStart(EpisodeStart { episode: 3 }),
        ),
        ("host-chunk-0", H::Chunk(chunk(0, Intervention::None))),
        (
            "host-chunk-absolute",
            H::Chunk(chunk(2, Intervention::Absolute)),
        ),
        (
            "host-chunk-residual",
            H::Chunk(chunk(300, Intervention::Residual)),
        ),
        (
            "host-episode-end-success",
            H::EpisodeEnd(EpisodeEnd {
                episode: 3,
                frame: 1800,
                outcome: Outcome::Success,
            }),
        ),
        (
            "host-episode-end-failure",
            H::EpisodeEnd(EpisodeEnd {
                episode: 3,
                frame: 90,
                outcome: Outcome::Failure,
            }),
        ),
        ("host-auth", H::Auth(Tag([0x3C; 16]))),
        (
            "host-episode-end-aborted",
            H::EpisodeEnd(EpisodeEnd {
                episode: u32::MAX,
                frame: u32::MAX,
                outcome: Outcome::Aborted,
            }),
        ),
    ]
}

fn controller_messages() -> Vec<(&'static str, S1ControllerMessage)> {
    use ControllerMessage as C;
    let mut state = State([0.0; STATE_DIMS]);
    for (i, x) in state.0.iter_mut().enumerate() {
        *x = (i as f32 - 32.0) * 0.03125;
    }
    let mut committed = [Action::ZERO; REGION_FRAMES];
    let mut issued = [Action::ZERO; REGION_FRAMES];
    for i in 0..REGION_FRAMES {
        committed[i] = action(12 + i as u32);
        issued[i] = action(18 + i as u32);
    }
    let fault = |kind| Fault {
        episode: 3,
        frame: 40,
        kind,
    };
    vec![
        (
            "controller-hello",
            C::Hello(Hello {
                version: PROTOCOL_VERSION,
                config: LoopConfig::S1,
                limits: limits(),
                nonce: Nonce([0x5A; 16]),
            }),
        ),
        (
            "controller-chunk-request",
            C::ChunkRequest(ChunkRequest {
                episode: 3,
                seq: 2,
                frame: 12,
                state,
                committed,
            }),
        ),
        (
            "controller-exec-report",
            C::ExecReport(ExecReport {
                episode: 3,
                seq: 1,
                issued,
                clamps: ClampCounts::default(),
                flags: ReportFlags::default(),
            }),
        ),
        (
            "controller-exec-report-late",
            C::ExecReport(ExecReport {
                episode: 3,
                seq: 200,
                issued,
                clamps: ClampCounts {
                    position: 1,
                    velocity: 2,
                    acceleration: 300,
                    jerk: u16::MAX,
                },
                flags: ReportFlags {
                    late: true,
                    fallback: true,
                    rejected: true,
                },
            }),
        ),
        (
            "controller-episode-end",
            C::EpisodeEnd(EpisodeEnd {
                episode: 3,
                frame: 41,
                outcome: Outcome::Aborted,
            }),
        ),
        (
            "controller-telemetry",
            C::Telemetry(Telemetry {
                frames: 100_000,
                handovers: 16_000,
                late_chunks: 12,
                rejected_chunks: 3,
                safe_stops: 1,
                clamps: 250,
            }),
        ),
        (
            "controller-fault-tail",
            C::Fault(fault(FaultKind::TailExhausted)),
        ),
        ("controller-fault-bus", C::Fault(fault(FaultKind::BusFault))),
        ("controller-auth", C::Auth(Tag([0xC3; 16]))),
        (
            "controller-fault-host-lost",
            C::Fault(fault(FaultKind::HostLost)),
        ),
        (
            "controller-lateness",
            C::Lateness(Lateness {
                tick_rate_hz: 600,
                ticks: 36_000,
                p50_us: 62,
                p99_us: 180,
                p999_us: 1_200,
                max_us: u32::MAX,
                missed: 3,
                skipped: 0,
            }),
        ),
    ]
}

/// One frame of `msg`, checked to decode back to `msg`.
fn frame<T>(msg: &T, max: usize) -> Vec<u8>
where
    T: serde::Serialize + serde::de::DeserializeOwned + PartialEq + core::fmt::Debug,
{
    let mut out = vec![0u8; max];
    let n = framing::encode(msg, &mut out).unwrap();
    out.truncate(n);
    let back: T = framing::decode_frame(&mut out.clone()).unwrap();
    assert_eq!(&back, msg);
    out
}

fn payload<T: serde::Serialize>(msg: &T) -> Vec<u8> {
    let mut buf = vec![0u8; S1_HOST_FRAME_MAX.max(S1_CONTROLLER_FRAME_MAX)];
    postcard::to_slice(msg, &mut buf).unwrap().to_vec()
}

/// Every seed file: `(target, file name) -> bytes`.
fn seeds() -> BTreeMap<(&'static str, String), Vec<u8>> {
    let mut seeds = BTreeMap::new();
    let mut add = |target: &'static str, name: String, bytes: Vec<u8>| {
        assert!(seeds.insert((target, name), bytes).is_none());
    };
    let mut host_stream = vec![0x55];
    for (name, msg) in host_messages() {
        let f = frame(&msg, S1_HOST_FRAME_MAX);
        host_stream.extend_from_slice(&f);
        add(
            "stream_decoder",
            format!("{name}.bin"),
            [&[SPLIT_HALF], &f[..]].concat(),
        );
        add("payload_decoder", format!("{name}.bin"), payload(&msg));
    }
    let mut controller_stream = vec![0x55];
    for (name, msg) in controller_messages() {
        let f = frame(&msg, S1_CONTROLLER_FRAME_MAX);
        controller_stream.extend_from_slice(&f);
        add(
            "stream_decoder",
            format!("{name}.bin"),
            [&[SPLIT_HALF], &f[..]].concat(),
        );
        add("payload_decoder", format!("{name}.bin"), payload(&msg));
    }
    add("stream_decoder", "host-stream.bin".into(), host_stream);
    add(
        "stream_decoder",
        "controller-stream.bin".into(),
        controller_stream,
    );
    seeds
}

fn seeds_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/seeds")
}

/// The `.bin` files of each target folder under `root`.
fn tracked(root: &Path, targets: &[&'static str]) -> BTreeMap<(&'static str, String), Vec<u8>> {
    let mut found = BTreeMap::new();
    for &target in targets {
        let Ok(entries) = std::fs::read_dir(root.join(target)) else {
            continue;
        };
        for entry in entries {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "bin") {
                let name = path.file_name().unwrap().to_string_lossy().into_owned();
                found.insert((target, name), std::fs::read(&path).unwrap());
            }
        }
    }
    found
}

/// Index of a message's variant; exhaustive, so a new variant fails to compile here until
/// it is counted (and given a seed).
fn host_kind(msg: &S1HostMessage) -> usize {
    match msg {
        HostMessage::HelloReply(_) => 0,
        HostMessage::EpisodeStart(_) => 1,
        HostMessage::Chunk(_) => 2,
        HostMessage::EpisodeEnd(_) => 3,
        HostMessage::Auth(_) => 4,
    }
}
const HOST_KINDS: usize = 5;

fn controller_kind(msg: &S1ControllerMessage) -> usize {
    match msg {
        ControllerMessage::Hello(_) => 0,
        ControllerMessage::ChunkRequest(_) => 1,
        ControllerMessage::ExecReport(_) => 2,
        ControllerMessage::EpisodeEnd(_) => 3,
        ControllerMessage::Telemetry(_) => 4,
        ControllerMessage::Fault(_) => 5,
        ControllerMessage::Auth(_) => 6,
        ControllerMessage::Lateness(_) => 7,
    }
}
const CONTROLLER_KINDS: usize = 8;

#[test]
fn every_message_kind_has_a_seed() {
    let mut host = [false; HOST_KINDS];
    for (_, m) in host_messages() {
        host[host_kind(&m)] = true;
    }
    let mut controller = [false; CONTROLLER_KINDS];
    for (_, m) in controller_messages() {
        controller[controller_kind(&m)] = true;
    }
    assert!(
        host.iter().all(|&k| k),
        "host kinds without a seed: {host:?}"
    );
    assert!(
        controller.iter().all(|&k| k),
        "controller kinds without a seed: {controller:?}"
    );
}

#[test]
fn tracked_seeds_match_the_messages() {
    let root = seeds_dir();
    let want = seeds();
    let targets: Vec<&'static str> = {
        let mut t: Vec<_> = want.keys().map(|(t, _)| *t).collect();
        t.dedup();
        t
    };
    if std::env::var_os(WRITE_VAR).is_some() {
        for target in &targets {
            let dir = root.join(target);
            std::fs::create_dir_all(&dir).unwrap();
            for ((t, name), _) in tracked(&root, &[target]) {
                if !want.contains_key(&(t, name.clone())) {
                    std::fs::remove_file(dir.join(name)).unwrap();
                }
            }
        }
        for ((target, name), bytes) in &want {
            std::fs::write(root.join(target).join(name), bytes).unwrap();
        }
        return;
    }
    let have = tracked(&root, &targets);
    let names = |m: &BTreeMap<(&'static str, String), Vec<u8>>| {
        m.keys()
            .map(|(t, n)| format!("{t}/{n}"))
            .collect::<Vec<_>>()
    };
    assert_eq!(
        names(&have),
        names(&want),
        "the seed files under {} differ from the generated ones; rerun with {WRITE_VAR}=1",
        root.display()
    );
    for (key, bytes) in &want {
        assert!(
            have[key] == *bytes,
            "seed {}/{} is out of date; rerun with {WRITE_VAR}=1",
            key.0,
            key.1
        );
    }
}
