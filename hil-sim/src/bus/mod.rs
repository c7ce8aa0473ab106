//! The CAN bus between the controller and the motor nodes.
//!
//! [`CanBus`] is one endpoint's view of a bus: it sends [`CanFrame`]s and receives the frames
//! the other endpoints sent. Backends:
//!
//! * [`InProcessBus`] (the default): a deterministic bus in simulated time, no threads.
//! * [`SocketCanBus`]: a SocketCAN interface (`vcan0`, or a real adapter), classic and FD.
//! * [`FaultyBus`]: wraps any backend and injects drops, delays, duplicates, reordering,
//!   bit flips and bus-off windows from a seeded schedule.
//!
//! Time is passed in (microseconds, simulated or since the process started) and never read
//! from a clock here, so the same code runs in simulated and in real time.

mod faults;
mod in_process;
mod socket;

pub use faults::{
    Direction, FaultCounters, FaultKind, FaultPlan, FaultPlanError, FaultRates, FaultStats,
    FaultWindow, FaultyBus,
};
pub use in_process::{BusConfig, BusEndpoint, InProcessBus};
pub use socket::{
    BusHealth, CAN_ERR_BUSOFF, ConvertError, SocketCanBus, from_socketcan, is_fd_id, to_socketcan,
};

use core::fmt;
pub use protocol::can::CanFrame;

/// A point in time or a span, in microseconds.
pub type Micros = u64;

/// Why a bus operation failed.
#[derive(Debug)]
pub enum BusError {
    /// The operating system refused (SocketCAN).
    Io(std::io::Error),
    /// The controller is bus-off: nothing can be sent or received now (a fault window,
    /// a bus-off error frame, or an interface that is down).
    BusOff,
    /// A frame that the backend cannot carry (or a received frame that is not a
    /// standard-id data frame).
    Convert(ConvertError),
}

impl fmt::Display for BusError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Io(e) => write!(f, "CAN socket error: {e}"),
            Self::BusOff => f.write_str("CAN controller is bus-off"),
            Self::Convert(e) => write!(f, "CAN frame conversion: {e}"),
        }
    }
}

impl std::error::Error for BusError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Self::Io(e) => Some(e),
            Self::Convert(e) => Some(e),
            Self::BusOff => None,
        }
    }
}

impl From<std::io::Error> for BusError {
    fn from(e: std::io::Error) -> Self {
        Self::Io(e)
    }
}

impl From<ConvertError> for BusError {
    fn from(e: ConvertError) -> Self {
        Self::Convert(e)
    }
}

/// One endpoint of a CAN bus.
///
/// An endpoint never receives its own frames (SocketCAN's default: `recv_own_msgs` off).
/// Frames of one sender arrive in the order sent unless a fault layer reorders them.
pub trait CanBus {
    /// Puts `frame` on the bus at time `now`.
    fn send(&mut self, now: Micros, frame: &CanFrame) -> Result<(), BusError>;

    /// The next frame delivered to this endpoint by time `now`, if any; never blocks.
    fn recv(&mut self, now: Micros) -> Result<Option<CanFrame>, BusError>;

    /// When the next frame is due for this endpoint, where the backend knows it (simulated
    /// backends); lets a simulation jump straight to the next event. `None`: nothing
    /// pending, or not known (SocketCAN).
    fn next_due(&self) -> Option<Micros> {
        None
    }
}

impl<B: CanBus + ?Sized> CanBus for &mut B {
    fn send(&mut self, now: Micros, frame: &CanFrame) -> Result<(), BusError> {
        (**self).send(now, frame)
    }

    fn recv(&mut self, now: Micros) -> Result<Option<CanFrame>, BusError> {
        (**self).recv(now)
    }

    fn next_due(&self) -> Option<Micros> {
        (**self).next_due()
    }
}

impl<B: CanBus + ?Sized> CanBus for Box<B> {
    fn send(&mut self, now: Micros, frame: &CanFrame) -> Result<(), BusError> {
        (**self).send(now, frame)
    }

    fn recv(&mut self, now: Micros) -> Result<Option<CanFrame>, BusError> {
        (**self).recv(now)
    }

    fn next_due(&self) -> Option<Micros> {
        (**self).next_due()
    }
}
