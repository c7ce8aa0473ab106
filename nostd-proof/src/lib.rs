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

#[cfg(not(test))]
#[panic_handler]
fn panic(_info: &core::panic::PanicInfo<'_>) -> ! {
    loop {
        core::hint::spin_loop();
    }
}
