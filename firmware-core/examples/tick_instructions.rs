//! The adversarial tick stream of `firmware_core::adversary` (as in `tick_latency`), with
//! each kind of executor call routed through a function of its own, so that valgrind's
//! callgrind can count the instructions of every call of one kind:
//!
//! ```sh
//! cargo build --release -p firmware-core --example tick_instructions
//! valgrind --tool=callgrind --collect-atstart=no --toggle-collect='*decision_tick*' \
//!     --dump-after='*decision_tick*' target/release/examples/tick_instructions 60000
//! ```
//!
//! writes one profile per decision frame, whose total is that tick's instruction count;
//! `cargo xtask bench-compare executor` runs it and reads them. The functions are
//! `servo_tick`, `frame_tick`, `decision_tick` and `on_chunk_call`.
#![allow(missing_docs, clippy::unwrap_used)]

use firmware_core::adversary::{self, Adversary, Call, Meter};

/// Routes each kind of call through its own function (each marked with its own number, so
/// that the compiler does not merge the four identical bodies into one).
struct Route;

#[inline(never)]
fn servo_tick<T>(f: impl FnOnce() -> T) -> T {
    std::hint::black_box(0u8);
    f()
}

#[inline(never)]
fn frame_tick<T>(f: impl FnOnce() -> T) -> T {
    std::hint::black_box(1u8);
    f()
}

#[inline(never)]
fn decision_tick<T>(f: impl FnOnce() -> T) -> T {
    std::hint::black_box(2u8);
    f()
}

#[inline(never)]
fn on_chunk_call<T>(f: impl FnOnce() -> T) -> T {
    std::hint::black_box(3u8);
    f()
}

impl Meter for Route {
    fn measure<T>(&mut self, call: Call, f: impl FnOnce() -> T) -> T {
        match call {
            Call::ServoTick => servo_tick(f),
            Call::FrameTick => frame_tick(f),
            Call::DecisionTick => decision_tick(f),
            Call::OnChunk => on_chunk_call(f),
        }
    }
}

fn main() {
    let ticks: u64 = std::env::args().nth(1).map_or(60_000, |n| {
        n.parse().expect("the tick count is a positive integer")
    });
    let mut servo = adversary::servo_executor().unwrap();
    let mut host = Adversary::new(adversary::SEED);
    for _ in 0..ticks {
        host.step(&mut servo, &mut Route);
    }
    let tally = host.tally();
    assert_eq!(
        tally.mispredicted, 0,
        "a tick's kind was told the meter wrongly"
    );
    assert_eq!(tally.lost, 0, "a chunk found no room on its way");
    let c = servo.frames().counters();
    println!(
        "{ticks} servo ticks, {} frames, {} episodes, {} handovers, {} frame clamps",
        c.frames,
        tally.episodes,
        c.handovers,
        c.clamps.total()
    );
}
