//! The framing's CRC-32 against other implementations of the same CRC, on the payloads of
//! real S1 messages (`ExecReport`, `ChunkRequest` and `Chunk`: about 0.8, 1 and 4 KB).
//!
//! - `framing`: what the framing uses, `protocol::framing::crc32` (the `crc` crate with
//!   sixteen 1 KiB tables, slice-by-16).
//! - `table1`: the `crc` crate with one table (a byte at a time, 1 KiB of tables).
//! - `bitwise`: the `crc` crate without tables (a bit at a time).
//! - `crc32fast`: the `crc32fast` crate, a peer for the same CRC: carry-less multiply
//!   (PCLMULQDQ) folding on x86-64 where the CPU has it, the ARMv8 CRC32 instructions on
//!   aarch64, its own slice-by-16 elsewhere.
//!
//! No hardware CRC instruction is compared on x86: SSE4.2's `crc32` computes CRC-32C
//! (Castagnoli, polynomial `0x1EDC6F41`), and the framing's CRC is CRC-32/ISO-HDLC
//! (polynomial `0x04C11DB7`), so it cannot compute it (WIRE.md §2). Every implementation
//! is checked against the framing's on every payload before it is timed.
#![allow(missing_docs, clippy::unwrap_used)]

use crc::{CRC_32_ISO_HDLC, Crc, NoTable, Table};
use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use protocol::framing;
use protocol::{
    Action, Chunk, ChunkRequest, ClampCounts, ExecReport, Intervention, ReportFlags,
    S1ControllerMessage, S1HostMessage, State,
};
use std::hint::black_box;

static TABLE1: Crc<u32, Table<1>> = Crc::<u32, Table<1>>::new(&CRC_32_ISO_HDLC);
static BITWISE: Crc<u32, NoTable> = Crc::<u32, NoTable>::new(&CRC_32_ISO_HDLC);

/// Smooth, varied values (few zero bytes, like a real trajectory).
fn value(i: usize, j: usize) -> f32 {
    ((i as f32) * 0.05 + (j as f32) * 0.3).sin() * 0.8
}

fn actions<const N: usize>() -> [Action<31>; N] {
    let mut frames = [Action::<31>::ZERO; N];
    for (i, frame) in frames.iter_mut().enumerate() {
        for (j, x) in frame.0.iter_mut().enumerate() {
            *x = value(i, j);
        }
    }
    frames
}

/// The postcard payloads of three S1 messages, named.
fn payloads() -> Vec<(&'static str, Vec<u8>)> {
    let report = S1ControllerMessage::ExecReport(ExecReport {
        episode: 12,
        seq: 345,
        issued: actions(),
        clamps: ClampCounts::default(),
        flags: ReportFlags::default(),
    });
    let mut state = State([0.0; 64]);
    for (i, x) in state.0.iter_mut().enumerate() {
        *x = value(i, 7);
    }
    let request = S1ControllerMessage::ChunkRequest(ChunkRequest {
        episode: 12,
        seq: 345,
        frame: 2070,
        state,
        committed: actions(),
    });
    let chunk = S1HostMessage::Chunk(Chunk {
        episode: 12,
        seq: 345,
        first_frame: 2070,
        frames: actions(),
        intervention: Intervention::None,
    });
    vec![
        ("exec_report", encode(&report)),
        ("chunk_request", encode(&request)),
        ("chunk", encode(&chunk)),
    ]
}

/// The postcard payload of `msg`: what the framing computes the CRC over.
fn encode<T: serde::Serialize>(msg: &T) -> Vec<u8> {
    let mut buf = vec![0u8; framing::S1_HOST_FRAME_MAX];
    postcard::to_slice(msg, &mut buf).unwrap().to_vec()
}

fn crc32fast(bytes: &[u8]) -> u32 {
    let mut h = crc32fast::Hasher::new();
    h.update(bytes);
    h.finalize()
}

/// A CRC-32 implementation under test.
type Checksum = fn(&[u8]) -> u32;

fn bench(c: &mut Criterion) {
    let impls: [(&str, Checksum); 4] = [
        ("framing", framing::crc32),
        ("table1", |b| TABLE1.checksum(b)),
        ("bitwise", |b| BITWISE.checksum(b)),
        ("crc32fast", crc32fast),
    ];
    let mut group = c.benchmark_group("crc32");
    for (name, payload) in payloads() {
        let reference = framing::crc32(&payload);
        let size = format!("{name}_{}B", payload.len());
        group.throughput(Throughput::Bytes(payload.len() as u64));
        for (implementation, f) in impls {
            assert_eq!(f(&payload), reference, "{implementation} on {name}");
            group.bench_with_input(BenchmarkId::new(implementation, &size), &payload, |b, p| {
                b.iter(|| f(black_box(p)))
            });
        }
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
