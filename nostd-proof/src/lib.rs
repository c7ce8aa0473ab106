//! Proof that `firmware-core` and `protocol` need neither `std` nor `alloc`.
//!
//! Built by `cargo xtask test` (its own workspace, release, `panic = "abort"`). This crate is
//! `#![no_std]`, brings its own `#[panic_handler]` and has no global allocator, so:
//! - `std` anywhere in the dependency graph brings std's panic handler: a duplicate
//!   `panic_impl` lang item, and the build fails;
//! - `alloc` anywhere needs a global allocator: none exists, and the link fails.
//!
//! The exported functions drive the real executor, so the proof covers its code paths
//! (limiter, braking, servo interpolation, CAN packing) and not just its types.
#![no_std]

use firmware_core::{Instant, S1ServoExecutor, request_frame};
use protocol::can::{CanLayout, CanMode};
use protocol::{Action, Chunk, EpisodeStart, Intervention, Limits, LoopConfig, State};

/// Validates the S1 loop configuration and returns the request frame of decision `k`,
/// or `u32::MAX` when the configuration is rejected. Exported so the linker keeps the
/// code paths it exercises.
#[unsafe(no_mangle)]
pub extern "C" fn smoothrl_nostd_proof(decision: u32) -> u32 {
    let config = LoopConfig::S1;
    match config.validate() {
        Ok(()) => request_frame(&config, decision),
        Err(_) => u32::MAX,
    }
}

/// Builds the S1 servo executor (30 Hz frames, 600 Hz servo, CAN FD), starts an episode,
/// answers every chunk request with a chunk holding `target` on every dimension, and runs
/// `ticks` servo ticks. Returns the frames issued, or `u32::MAX` if construction fails.
#[unsafe(no_mangle)]
pub extern "C" fn smoothrl_nostd_executor(ticks: u32, target: f32) -> u32 {
    let limits = Limits {
        position_min: Action([-3.5; 31]),
        position_max: Action([3.5; 31]),
        velocity_max: Action([1.0; 31]),
        acceleration_max: Action([4.0; 31]),
        jerk_max: Action([40.0; 31]),
    };
    let Ok(mut servo) = S1ServoExecutor::new(
        LoopConfig::S1,
        &limits,
        &Action([0.0; 31]),
        20,
        CanLayout::S1,
        CanMode::Fd,
    ) else {
        return u32::MAX;
    };
    let _ = servo
        .frames_mut()
        .start_episode(&EpisodeStart { episode: 1 });
    let state = State([0.0; 64]);
    for tick in 0..u64::from(ticks) {
        let now = Instant::from_micros(tick * 1_000_000 / 600);
        let out = servo.tick(now, &state);
        let request = out.events.iter().find_map(|e| match e {
            firmware_core::Event::ChunkRequest(r) => Some((r.seq, r.frame)),
            _ => None,
        });
        if let Some((seq, first_frame)) = request {
            let chunk = Chunk {
                episode: 1,
                seq,
                first_frame,
                frames: [Action([target; 31]); 32],
                intervention: Intervention::None,
            };
            // A bad `target` (NaN, say) is refused and counted: the executor holds.
            let _ = servo.frames_mut().on_chunk(&chunk);
        }
    }
    servo.frames().counters().frames
}

#[cfg(not(test))]
#[panic_handler]
fn panic(_info: &core::panic::PanicInfo<'_>) -> ! {
    loop {
        core::hint::spin_loop();
    }
}
