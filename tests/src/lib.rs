//! Shared helpers for SmoothRL's cross-crate and hardware-in-the-loop tests.
//!
//! Tests that need a `vcan` interface are `#[ignore]`d in a plain `cargo test` and say so;
//! `cargo xtask test` runs them on the host's `vcan0` where the kernel has CAN, and inside
//! the QEMU micro-VM otherwise.

/// Name of the virtual CAN interface the hardware-in-the-loop tests use.
pub const VCAN_INTERFACE: &str = "vcan0";

/// Environment variable that names the interface, overriding [`VCAN_INTERFACE`].
pub const VCAN_ENV: &str = "SMOOTHRL_VCAN";

/// The interface the hardware-in-the-loop tests should open.
pub fn vcan_interface() -> String {
    std::env::var(VCAN_ENV).unwrap_or_else(|_| VCAN_INTERFACE.to_owned())
}
