//! Framing cost of a full S1 chunk (31 dims x 32 frames): postcard, CRC-32 and COBS.

use criterion::{Criterion, criterion_group, criterion_main};
use protocol::framing::{self, FrameDecoder, S1_HOST_FRAME_MAX};
use protocol::{Action, Chunk, Intervention, S1HostMessage};
use std::hint::black_box;

/// A chunk with smooth, varied values (few zero bytes, like a real trajectory).
fn chunk() -> S1HostMessage {
    let mut frames = [Action::<31>::ZERO; 32];
    for (i, frame) in frames.iter_mut().enumerate() {
        for (j, x) in frame.0.iter_mut().enumerate() {
            *x = ((i as f32) * 0.05 + (j as f32) * 0.3).sin() * 0.8;
        }
    }
    S1HostMessage::Chunk(Chunk {
        episode: 12,
        seq: 345,
        first_frame: 2070,
        frames,
        intervention: Intervention::None,
    })
}

fn bench(c: &mut Criterion) {
    let msg = chunk();
    let mut out = vec![0u8; S1_HOST_FRAME_MAX];
    let len = framing::encode(&msg, &mut out).expect("an S1 chunk fits its frame");
    let frame = out[..len].to_vec();

    let mut group = c.benchmark_group("protocol");
    group.bench_function("chunk_encode", |b| {
        b.iter(|| framing::encode(black_box(&msg), black_box(&mut out[..])))
    });
    let mut decoder = Box::new(FrameDecoder::<S1_HOST_FRAME_MAX>::new());
    group.bench_function("chunk_decode", |b| {
        b.iter(|| {
            let (decoded, _) = decoder.feed::<S1HostMessage>(black_box(&frame));
            decoded
        })
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
