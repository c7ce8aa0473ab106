//! Hardware-in-the-loop tests on a real SocketCAN `vcan` interface.
//!
//! Ignored in a plain `cargo test` (they need `vcan0`); `cargo xtask test` runs them with
//! `--ignored`, directly where the host kernel has vcan, else inside the QEMU micro-VM.

use socketcan::{
    CanAnyFrame, CanFdFrame, CanFdSocket, CanFrame, EmbeddedFrame, Frame, Socket, StandardId,
};
use std::time::Duration;

fn open() -> CanFdSocket {
    let iface = tests::vcan_interface();
    let socket = CanFdSocket::open(&iface)
        .unwrap_or_else(|e| panic!("cannot open CAN FD socket on {iface}: {e}"));
    socket
        .set_read_timeout(Duration::from_secs(2))
        .expect("set read timeout");
    socket
}

/// A classic and an FD frame sent on one socket arrive, byte for byte, on another.
#[test]
#[ignore = "needs vcan0: run by `cargo xtask test` (QEMU micro-VM where the kernel has no CAN)"]
fn classic_and_fd_frames_round_trip_on_vcan() {
    let tx = open();
    let rx = open();

    let classic_id = StandardId::new(0x123).expect("valid id");
    let classic = CanFrame::new(classic_id, &[0xDE, 0xAD, 0xBE, 0xEF, 1, 2, 3, 4]).expect("frame");
    tx.write_frame(&classic).expect("send classic frame");

    let fd_payload: Vec<u8> = (0..64u8).collect();
    let fd_id = StandardId::new(0x456).expect("valid id");
    let fd = CanFdFrame::new(fd_id, &fd_payload).expect("fd frame");
    tx.write_frame(&fd).expect("send FD frame");

    match rx.read_frame().expect("receive first frame") {
        CanAnyFrame::Normal(frame) => {
            assert_eq!(frame.raw_id(), 0x123);
            assert_eq!(frame.data(), &[0xDE, 0xAD, 0xBE, 0xEF, 1, 2, 3, 4]);
        }
        other => panic!("expected a classic frame first, got {other:?}"),
    }
    match rx.read_frame().expect("receive second frame") {
        CanAnyFrame::Fd(frame) => {
            assert_eq!(frame.raw_id(), 0x456);
            assert_eq!(frame.data(), fd_payload.as_slice());
        }
        other => panic!("expected an FD frame second, got {other:?}"),
    }
}
