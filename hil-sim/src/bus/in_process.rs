//! A CAN bus inside one process, in simulated time.
//!
//! Every endpoint sees every frame the others send, in one global order, like the single
//! wire of a real bus. A frame sent at `now` occupies the bus for `frame_time` once the bus
//! is free (frames queue behind each other: bus load), then reaches the other endpoints
//! `latency` later. Nothing here reads a clock or spawns a thread, so a run is reproducible.

use super::{BusError, CanBus, ConvertError, Micros};
use protocol::can::{CanFrame, FD_MAX_DATA_LEN};
use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};

/// Timing and buffering of an [`InProcessBus`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BusConfig {
    /// From the end of a frame's transmission to its delivery (driver and stack latency).
    pub latency: Micros,
    /// How long one frame occupies the bus; 0 is a bus of unlimited bandwidth.
    pub frame_time: Micros,
    /// Frames an endpoint's receive queue holds; further frames are dropped and counted,
    /// as a full SocketCAN receive buffer does.
    pub rx_capacity: usize,
}

impl Default for BusConfig {
    /// 50 µs of latency, no bandwidth limit, 4096 frames of receive queue.
    fn default() -> Self {
        Self {
            latency: 50,
            frame_time: 0,
            rx_capacity: 4096,
        }
    }
}

#[derive(Debug, Default)]
struct RxQueue {
    /// (delivery time, frame), delivery times non-decreasing.
    frames: VecDeque<(Micros, CanFrame)>,
    overflowed: u64,
}

#[derive(Debug)]
struct Medium {
    config: BusConfig,
    /// When the frame on the wire (if any) ends.
    bus_free_at: Micros,
    /// One slot per endpoint ever made; `None` once it is dropped.
    queues: Vec<Option<RxQueue>>,
    sent: u64,
}

/// A shared in-process bus; [`Self::endpoint`] attaches a node or a controller to it.
#[derive(Debug, Clone)]
pub struct InProcessBus {
    medium: Arc<Mutex<Medium>>,
}

// A panic while the lock was held cannot leave the medium half-updated in a way that
// matters to a simulation, so a poisoned lock is used as is.
fn lock(medium: &Mutex<Medium>) -> MutexGuard<'_, Medium> {
    medium.lock().unwrap_or_else(PoisonError::into_inner)
}

impl InProcessBus {
    /// A bus with no endpoints yet.
    pub fn new(config: BusConfig) -> Self {
        Self {
            medium: Arc::new(Mutex::new(Medium {
                config,
                bus_free_at: 0,
                queues: Vec::new(),
                sent: 0,
            })),
        }
    }

    /// A new endpoint; it receives every frame sent after this call by the other endpoints.
    pub fn endpoint(&self) -> BusEndpoint {
        let mut medium = lock(&self.medium);
        medium.queues.push(Some(RxQueue::default()));
        BusEndpoint {
            medium: Arc::clone(&self.medium),
            slot: medium.queues.len() - 1,
        }
    }

    /// The bus's timing.
    pub fn config(&self) -> BusConfig {
        lock(&self.medium).config
    }

    /// Frames put on the bus so far, by all endpoints.
    pub fn frames_sent(&self) -> u64 {
        lock(&self.medium).sent
    }
}

impl Default for InProcessBus {
    fn default() -> Self {
        Self::new(BusConfig::default())
    }
}

/// One endpoint of an [`InProcessBus`].
#[derive(Debug)]
pub struct BusEndpoint {
    medium: Arc<Mutex<Medium>>,
    slot: usize,
}

impl BusEndpoint {
    /// Frames dropped because this endpoint's receive queue was full.
    pub fn overflowed(&self) -> u64 {
        let medium = lock(&self.medium);
        medium
            .queues
            .get(self.slot)
            .and_then(Option::as_ref)
            .map_or(0, |q| q.overflowed)
    }

    /// Frames on their way to this endpoint (due or not).
    pub fn pending(&self) -> usize {
        let medium = lock(&self.medium);
        medium
            .queues
            .get(self.slot)
            .and_then(Option::as_ref)
            .map_or(0, |q| q.frames.len())
    }
}

impl CanBus for BusEndpoint {
    fn send(&mut self, now: Micros, frame: &CanFrame) -> Result<(), BusError> {
        if usize::from(frame.len) > FD_MAX_DATA_LEN {
            return Err(ConvertError::Length(frame.len).into());
        }
        let mut medium = lock(&self.medium);
        let config = medium.config;
        let end = now.max(medium.bus_free_at) + config.frame_time;
        medium.bus_free_at = end;
        medium.sent += 1;
        let at = end + config.latency;
        for (slot, queue) in medium.queues.iter_mut().enumerate() {
            let Some(queue) = queue else { continue };
            if slot == self.slot {
                continue;
            }
            if queue.frames.len() >= config.rx_capacity {
                queue.overflowed += 1;
            } else {
                queue.frames.push_back((at, *frame));
            }
        }
        Ok(())
    }

    fn recv(&mut self, now: Micros) -> Result<Option<CanFrame>, BusError> {
        let mut medium = lock(&self.medium);
        let Some(Some(queue)) = medium.queues.get_mut(self.slot) else {
            return Ok(None);
        };
        match queue.frames.front() {
            Some(&(at, _)) if at <= now => Ok(queue.frames.pop_front().map(|(_, f)| f)),
            _ => Ok(None),
        }
    }

    fn next_due(&self) -> Option<Micros> {
        let medium = lock(&self.medium);
        medium
            .queues
            .get(self.slot)
            .and_then(Option::as_ref)
            .and_then(|q| q.frames.front())
            .map(|&(at, _)| at)
    }
}

impl Drop for BusEndpoint {
    fn drop(&mut self) {
        let mut medium = lock(&self.medium);
        if let Some(slot) = medium.queues.get_mut(self.slot) {
            *slot = None;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(id: u32, byte: u8) -> CanFrame {
        let mut f = CanFrame::zeroed(id, 8);
        f.data[0] = byte;
        f
    }

    fn drain(ep: &mut BusEndpoint, now: Micros) -> Vec<CanFrame> {
        std::iter::from_fn(|| ep.recv(now).expect("in-process recv")).collect()
    }

    #[test]
    fn frames_arrive_in_order_after_the_latency_and_not_at_the_sender() {
        let bus = InProcessBus::new(BusConfig {
            latency: 100,
            frame_time: 0,
            rx_capacity: 16,
        });
        let mut a = bus.endpoint();
        let mut b = bus.endpoint();
        let mut c = bus.endpoint();
        for i in 0..3 {
            a.send(1_000, &frame(0x110 + i, i as u8)).expect("send");
        }
        b.send(1_010, &frame(0x210, 9)).expect("send");

        assert_eq!(b.recv(1_099).expect("recv"), None, "not before the latency");
        assert_eq!(b.next_due(), Some(1_100));
        let at_b = drain(&mut b, 1_100);
        assert_eq!(
            at_b.iter().map(|f| f.id).collect::<Vec<_>>(),
            [0x110, 0x111, 0x112]
        );
        assert_eq!(
            drain(&mut a, 10_000),
            [frame(0x210, 9)],
            "a sees only b's frame"
        );
        let at_c: Vec<u32> = drain(&mut c, 10_000).iter().map(|f| f.id).collect();
        assert_eq!(
            at_c,
            [0x110, 0x111, 0x112, 0x210],
            "c sees all, in send order"
        );
        assert_eq!(bus.frames_sent(), 4);
    }

    #[test]
    fn frame_time_serialises_frames_on_the_wire() {
        let bus = InProcessBus::new(BusConfig {
            latency: 10,
            frame_time: 100,
            rx_capacity: 16,
        });
        let mut tx = bus.endpoint();
        let mut rx = bus.endpoint();
        for i in 0..3 {
            tx.send(0, &frame(0x100, i)).expect("send");
        }
        // Ends of transmission at 100, 200, 300; delivered 10 later.
        let mut arrivals = Vec::new();
        for t in 0..=400 {
            while let Some(f) = rx.recv(t).expect("recv") {
                arrivals.push((t, f.data[0]));
            }
        }
        assert_eq!(arrivals, [(110, 0), (210, 1), (310, 2)]);
    }

    #[test]
    fn a_full_receive_queue_drops_and_counts() {
        let bus = InProcessBus::new(BusConfig {
            latency: 0,
            frame_time: 0,
            rx_capacity: 2,
        });
        let mut tx = bus.endpoint();
        let mut rx = bus.endpoint();
        for i in 0..5 {
            tx.send(0, &frame(0x100, i)).expect("send");
        }
        assert_eq!(rx.overflowed(), 3);
        assert_eq!(rx.pending(), 2);
        let got: Vec<u8> = drain(&mut rx, 0).iter().map(|f| f.data[0]).collect();
        assert_eq!(got, [0, 1], "the oldest frames are kept");
        assert_eq!(tx.overflowed(), 0);
    }

    #[test]
    fn a_dropped_endpoint_stops_receiving_and_late_joiners_see_only_new_frames() {
        let bus = InProcessBus::default();
        let mut tx = bus.endpoint();
        let gone = bus.endpoint();
        drop(gone);
        tx.send(0, &frame(0x100, 1)).expect("send");
        let mut late = bus.endpoint();
        tx.send(0, &frame(0x100, 2)).expect("send");
        let got: Vec<u8> = drain(&mut late, 1_000).iter().map(|f| f.data[0]).collect();
        assert_eq!(got, [2]);
    }

    #[test]
    fn an_oversized_frame_is_refused() {
        let bus = InProcessBus::default();
        let mut tx = bus.endpoint();
        let bad = CanFrame::zeroed(0x100, 65);
        assert!(matches!(
            tx.send(0, &bad),
            Err(BusError::Convert(ConvertError::Length(65)))
        ));
    }
}
