//! Proof that `firmware-core` and `protocol` need neither `std` nor `alloc`.
//!
//! Built by `cargo xtask test` (its own workspace, release, `panic = "abort"`). This crate is
//! `#![no_std]`, brings its own `#[panic_handler]` and has no global allocator, so:
//! - `std` anywhere in the dependency graph brings std's panic handler: a duplicate
//!   `panic_impl` lang item, and the build fails;
//! - `alloc` anywhere needs a global allocator: none exists, and the link fails.
#![no_std]

use firmware_core::request_frame;
use protocol::LoopConfig;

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

/// Decodes the host frames in `bytes[..len]` and packs the last chunk's first frame as S1
/// classic CAN setpoints; returns the number of CAN frames, or `u32::MAX` on any error.
/// Exported so the framing and CAN paths are instantiated and linked without std or alloc.
///
/// # Safety
/// `bytes` must be valid for reads of `len` bytes.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn smoothrl_nostd_proof_protocol(bytes: *const u8, len: usize) -> u32 {
    use protocol::framing::{FrameDecoder, S1_HOST_FRAME_MAX};
    use protocol::{CanLayout, CanMode, S1HostMessage};

    static mut DECODER: FrameDecoder<S1_HOST_FRAME_MAX> = FrameDecoder::new();
    // SAFETY: the caller guarantees `bytes`/`len`; the decoder is only touched here, and the
    // proof is single-threaded.
    let (input, decoder) = unsafe {
        (
            core::slice::from_raw_parts(bytes, len),
            &mut *core::ptr::addr_of_mut!(DECODER),
        )
    };
    let mut frames = 0u32;
    for msg in decoder.decode_iter::<S1HostMessage>(input) {
        let Ok(S1HostMessage::Chunk(chunk)) = msg else {
            return u32::MAX;
        };
        let Some(first) = chunk.frames.first() else {
            return u32::MAX;
        };
        let mut count = 0u32;
        let packed = CanLayout::S1.pack_setpoints_with(0, &first.0, CanMode::Classic, |_| {
            count += 1;
        });
        if packed.is_err() {
            return u32::MAX;
        }
        frames = count;
    }
    frames
}

#[cfg(not(test))]
#[panic_handler]
fn panic(_info: &core::panic::PanicInfo<'_>) -> ! {
    loop {
        core::hint::spin_loop();
    }
}
