//! SocketCAN backend (Linux): `vcan0` in tests, a real adapter on a robot.

use super::{BusError, CanBus, Micros};
use core::fmt;
use protocol::can::{
    CLASSIC_DATA_LEN, CanFrame, FD_MAX_DATA_LEN, FEEDBACK_FD_BASE, SETPOINT_FD_BASE,
};
use socketcan::{
    CanAnyFrame, CanDataFrame, CanFdFrame, CanFdSocket, EmbeddedFrame, Frame, Socket,
    SocketOptions, StandardId,
};
use std::io::ErrorKind;
use std::time::{Duration, Instant};

/// Why a frame could not be converted between protocol's [`CanFrame`] and socketcan's.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConvertError {
    /// Not a length a frame of this kind can have (over 8 classic, over 64 or not a valid
    /// FD length).
    Length(u8),
    /// Not an 11-bit standard identifier.
    Id(u32),
    /// A received frame with a 29-bit identifier (the layout uses standard ids only).
    Extended(u32),
    /// A received remote or error frame.
    NotData,
}

impl fmt::Display for ConvertError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Length(len) => write!(f, "data length {len} is not valid for this frame"),
            Self::Id(id) => write!(f, "{id:#x} is not an 11-bit identifier"),
            Self::Extended(id) => write!(f, "extended identifier {id:#x}"),
            Self::NotData => f.write_str("remote or error frame"),
        }
    }
}

impl std::error::Error for ConvertError {}

/// Whether `id` is one of the layout's CAN FD ids (setpoint `0x3..`, feedback `0x4..`);
/// those travel as FD frames whatever their length (S1's 6-byte gripper and head frames).
pub fn is_fd_id(id: u32) -> bool {
    let base = id & !0xFF;
    base == SETPOINT_FD_BASE || base == FEEDBACK_FD_BASE
}

const fn is_valid_fd_len(len: usize) -> bool {
    matches!(len, 0..=8 | 12 | 16 | 20 | 24 | 32 | 48 | 64)
}

/// A socketcan frame for `frame`: FD when its id is an FD id of the layout or it is longer
/// than 8 bytes, classic otherwise. FD frames are sent without bit-rate switching.
pub fn to_socketcan(frame: &CanFrame) -> Result<CanAnyFrame, ConvertError> {
    let len = usize::from(frame.len);
    let id = u16::try_from(frame.id)
        .ok()
        .and_then(StandardId::new)
        .ok_or(ConvertError::Id(frame.id))?;
    let data = frame
        .data
        .get(..len)
        .ok_or(ConvertError::Length(frame.len))?;
    if is_fd_id(frame.id) || len > CLASSIC_DATA_LEN {
        // socketcan would pad an odd length up silently; the receiver would then see a
        // length the sender never meant.
        if !is_valid_fd_len(len) {
            return Err(ConvertError::Length(frame.len));
        }
        CanFdFrame::new(id, data)
            .map(CanAnyFrame::Fd)
            .ok_or(ConvertError::Length(frame.len))
    } else {
        CanDataFrame::new(id, data)
            .map(CanAnyFrame::Normal)
            .ok_or(ConvertError::Length(frame.len))
    }
}

/// Protocol's [`CanFrame`] for a received socketcan frame (classic or FD data frames with
/// a standard id).
pub fn from_socketcan(frame: &CanAnyFrame) -> Result<CanFrame, ConvertError> {
    let (id, extended, data) = match frame {
        CanAnyFrame::Normal(f) => (f.raw_id(), f.is_extended(), f.data()),
        CanAnyFrame::Fd(f) => (f.raw_id(), f.is_extended(), f.data()),
        CanAnyFrame::Remote(_) | CanAnyFrame::Error(_) => return Err(ConvertError::NotData),
    };
    if extended {
        return Err(ConvertError::Extended(id));
    }
    let len = u8::try_from(data.len())
        .ok()
        .filter(|&l| usize::from(l) <= FD_MAX_DATA_LEN)
        .ok_or(ConvertError::Length(u8::MAX))?;
    let mut out = CanFrame::zeroed(id, len);
    if let Some(dst) = out.data.get_mut(..data.len()) {
        dst.copy_from_slice(data);
    }
    Ok(out)
}

/// The error class of a CAN error frame that says the controller went bus-off
/// (`CAN_ERR_BUSOFF` of `linux/can/error.h`).
pub const CAN_ERR_BUSOFF: u32 = 0x0000_0040;

/// What a [`SocketCanBus`] saw of the bus's own state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct BusHealth {
    /// Error frames received (any class; the socket asks the kernel for all of them).
    pub error_frames: u64,
    /// Error frames whose class says bus-off ([`CAN_ERR_BUSOFF`]).
    pub bus_off_frames: u64,
    /// Reads and writes refused because the interface is down (`ENETDOWN`: a driver
    /// that went bus-off, or `ip link set down`).
    pub net_down: u64,
}

/// A SocketCAN raw socket with CAN FD enabled (it carries classic frames too), in
/// non-blocking mode, receiving the kernel's error frames too.
///
/// Bus-off reaches the owner as [`BusError::BusOff`]: a received error frame of class
/// [`CAN_ERR_BUSOFF`], and a read or write the kernel refuses with `ENETDOWN` (what a
/// driver does while it is bus-off, and what `vcan` does while the interface is down).
/// Other error frames are counted ([`Self::health`]) and skipped.
#[derive(Debug)]
pub struct SocketCanBus {
    socket: CanFdSocket,
    iface: String,
    skipped: u64,
    health: BusHealth,
}

impl SocketCanBus {
    /// Opens `iface` (`vcan0`, `can0`, ...). Fails where the kernel has no CAN or the
    /// interface does not exist.
    pub fn open(iface: &str) -> std::io::Result<Self> {
        let socket = CanFdSocket::open(iface)?;
        socket.set_nonblocking(true)?;
        socket.set_error_filter_accept_all()?;
        Ok(Self {
            socket,
            iface: iface.to_owned(),
            skipped: 0,
            health: BusHealth::default(),
        })
    }

    /// Error frames and refusals seen so far.
    pub fn health(&self) -> BusHealth {
        self.health
    }

    /// `e` as a bus error: `ENETDOWN` is bus-off (counted), anything else as it is.
    fn io_error(&mut self, e: std::io::Error) -> BusError {
        if e.raw_os_error() == Some(libc::ENETDOWN) {
            self.health.net_down = self.health.net_down.saturating_add(1);
            BusError::BusOff
        } else {
            BusError::Io(e)
        }
    }

    /// The interface name.
    pub fn iface(&self) -> &str {
        &self.iface
    }

    /// Received frames that were skipped: remote, error or extended-id frames (other
    /// traffic on the bus, not the layout's).
    pub fn skipped(&self) -> u64 {
        self.skipped
    }

    /// The underlying socket (filters, timestamps, ...).
    pub fn socket(&self) -> &CanFdSocket {
        &self.socket
    }

    /// The next frame, waiting up to `timeout` for one.
    pub fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<CanFrame>, BusError> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(frame) = self.try_recv()? {
                return Ok(Some(frame));
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Ok(None);
            }
            match self.socket.read_frame_timeout(left) {
                Ok(any) => {
                    if let Some(frame) = self.accept(&any)? {
                        return Ok(Some(frame));
                    }
                }
                Err(e) if matches!(e.kind(), ErrorKind::TimedOut | ErrorKind::WouldBlock) => {}
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) => return Err(self.io_error(e)),
            }
        }
    }

    /// A data frame of the layout's kind; `None` for one skipped; bus-off for an error
    /// frame that says so.
    fn accept(&mut self, any: &CanAnyFrame) -> Result<Option<CanFrame>, BusError> {
        if let CanAnyFrame::Error(e) = any {
            self.health.error_frames = self.health.error_frames.saturating_add(1);
            self.skipped = self.skipped.saturating_add(1);
            if e.error_bits() & CAN_ERR_BUSOFF != 0 {
                self.health.bus_off_frames = self.health.bus_off_frames.saturating_add(1);
                return Err(BusError::BusOff);
            }
            return Ok(None);
        }
        match from_socketcan(any) {
            Ok(frame) => Ok(Some(frame)),
            Err(_) => {
                self.skipped = self.skipped.saturating_add(1);
                Ok(None)
            }
        }
    }

    fn try_recv(&mut self) -> Result<Option<CanFrame>, BusError> {
        loop {
            match self.socket.read_frame() {
                Ok(any) => {
                    if let Some(frame) = self.accept(&any)? {
                        return Ok(Some(frame));
                    }
                }
                Err(e) if e.kind() == ErrorKind::WouldBlock => return Ok(None),
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) => return Err(self.io_error(e)),
            }
        }
    }
}

impl CanBus for SocketCanBus {
    /// Writes the frame now (`now` is not used: the kernel timestamps it).
    fn send(&mut self, _now: Micros, frame: &CanFrame) -> Result<(), BusError> {
        let any = to_socketcan(frame)?;
        match self.socket.write_frame(&any) {
            Ok(()) => Ok(()),
            Err(e) => Err(self.io_error(e)),
        }
    }

    /// A frame already in the socket's receive queue, if any.
    fn recv(&mut self, _now: Micros) -> Result<Option<CanFrame>, BusError> {
        self.try_recv()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::can::{CanLayout, CanMode, NodeStatus};

    #[test]
    fn classic_and_fd_frames_convert_both_ways() {
        let layout = CanLayout::S1;
        let mut frames = Vec::new();
        for mode in [CanMode::Classic, CanMode::Fd] {
            let setpoints = [0.25f32; 31];
            layout
                .pack_setpoints_with(7, &setpoints, mode, |f| frames.push(f))
                .expect("pack");
            layout
                .pack_feedback(4, 9, NodeStatus::default(), &[0.1, 0.9], mode, |f| {
                    frames.push(f)
                })
                .expect("pack");
        }
        for frame in &frames {
            let any = to_socketcan(frame).expect("to socketcan");
            let fd = matches!(any, CanAnyFrame::Fd(_));
            assert_eq!(fd, frame.id >= 0x300, "id {:#x}", frame.id);
            assert_eq!(from_socketcan(&any).expect("back"), *frame);
        }
        // S1 node 4's FD frame is 6 bytes long and still an FD frame.
        let gripper = frames
            .iter()
            .find(|f| f.id == 0x340)
            .expect("FD setpoint of node 4");
        assert_eq!(gripper.len, 6);
        assert!(matches!(
            to_socketcan(gripper).expect("convert"),
            CanAnyFrame::Fd(_)
        ));
    }

    #[test]
    fn bad_frames_are_refused() {
        assert_eq!(
            to_socketcan(&CanFrame::zeroed(0x800, 8)),
            Err(ConvertError::Id(0x800))
        );
        assert_eq!(
            to_socketcan(&CanFrame::zeroed(0x310, 10)),
            Err(ConvertError::Length(10))
        );
        assert_eq!(
            to_socketcan(&CanFrame::zeroed(0x123, 65)),
            Err(ConvertError::Length(65))
        );
        // A long frame on a classic id goes as FD.
        assert!(matches!(
            to_socketcan(&CanFrame::zeroed(0x123, 12)),
            Ok(CanAnyFrame::Fd(_))
        ));
        let remote = socketcan::CanRemoteFrame::new_remote(StandardId::new(0x100).expect("id"), 0)
            .expect("remote frame");
        assert_eq!(
            from_socketcan(&CanAnyFrame::Remote(remote)),
            Err(ConvertError::NotData)
        );
        let extended = CanDataFrame::new(
            socketcan::ExtendedId::new(0x1234_5678).expect("id"),
            &[1, 2],
        )
        .expect("frame");
        assert_eq!(
            from_socketcan(&CanAnyFrame::Normal(extended)),
            Err(ConvertError::Extended(0x1234_5678))
        );
    }
}
