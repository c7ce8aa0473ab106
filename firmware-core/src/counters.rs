//! Telemetry counters, kept since the executor was built.

use crate::limiter::Clamp;
use crate::reject::RejectReason;
use protocol::{ClampCounts, Telemetry};

/// Rejected inputs by reason.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct RejectCounts {
    /// [`RejectReason::NoEpisode`].
    pub no_episode: u32,
    /// [`RejectReason::WrongEpisode`] and [`RejectReason::SameEpisode`].
    pub wrong_episode: u32,
    /// [`RejectReason::NonFinite`].
    pub non_finite: u32,
    /// [`RejectReason::FutureSeq`].
    pub future_seq: u32,
    /// [`RejectReason::Stale`].
    pub stale: u32,
    /// [`RejectReason::Duplicate`].
    pub duplicate: u32,
    /// [`RejectReason::WrongFirstFrame`].
    pub wrong_first_frame: u32,
}

impl RejectCounts {
    /// All rejects.
    pub fn total(&self) -> u32 {
        self.no_episode
            .saturating_add(self.wrong_episode)
            .saturating_add(self.non_finite)
            .saturating_add(self.future_seq)
            .saturating_add(self.stale)
            .saturating_add(self.duplicate)
            .saturating_add(self.wrong_first_frame)
    }

    fn count(&mut self, reason: &RejectReason) {
        let slot = match reason {
            RejectReason::NoEpisode => &mut self.no_episode,
            RejectReason::WrongEpisode { .. } | RejectReason::SameEpisode(_) => {
                &mut self.wrong_episode
            }
            RejectReason::NonFinite { .. } => &mut self.non_finite,
            RejectReason::FutureSeq { .. } => &mut self.future_seq,
            RejectReason::Stale { .. } => &mut self.stale,
            RejectReason::Duplicate(_) => &mut self.duplicate,
            RejectReason::WrongFirstFrame { .. } => &mut self.wrong_first_frame,
        };
        *slot = slot.saturating_add(1);
    }
}

/// Clamps by limit, over the executor's life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct ClampTotals {
    /// Position range (directly or by the braking reach).
    pub position: u32,
    /// Velocity.
    pub velocity: u32,
    /// Acceleration.
    pub acceleration: u32,
    /// Jerk.
    pub jerk: u32,
}

impl ClampTotals {
    /// All clamps.
    pub fn total(&self) -> u32 {
        self.position
            .saturating_add(self.velocity)
            .saturating_add(self.acceleration)
            .saturating_add(self.jerk)
    }

    /// Adds a window's or a step's counts.
    pub fn add(&mut self, c: &ClampCounts) {
        self.position = self.position.saturating_add(c.position.into());
        self.velocity = self.velocity.saturating_add(c.velocity.into());
        self.acceleration = self.acceleration.saturating_add(c.acceleration.into());
        self.jerk = self.jerk.saturating_add(c.jerk.into());
    }

    /// Count of one kind.
    pub fn get(&self, kind: Clamp) -> u32 {
        match kind {
            Clamp::Position => self.position,
            Clamp::Velocity => self.velocity,
            Clamp::Acceleration => self.acceleration,
            Clamp::Jerk => self.jerk,
        }
    }
}

/// Everything the executor counts. [`Counters::telemetry`] is the wire summary.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Counters {
    /// Frames issued (frame rate; servo ticks are in `servo_ticks`).
    pub frames: u32,
    /// Chunks handed over on schedule.
    pub handovers: u32,
    /// Chunks that missed their handover frame.
    pub late_chunks: u32,
    /// Chunks accepted to wait for their handover.
    pub accepted_chunks: u32,
    /// Rejected inputs by reason.
    pub rejects: RejectCounts,
    /// Chunks among the rejects (episode starts and ends excluded).
    pub rejected_chunks: u32,
    /// Safe stops (tail exhausted).
    pub safe_stops: u32,
    /// Frame-rate limiter clamps, counted when a window is planned (a window cut short by
    /// an episode change still counts its planned frames).
    pub clamps: ClampTotals,
    /// Servo-rate limiter clamps.
    pub servo_clamps: ClampTotals,
    /// Servo ticks issued.
    pub servo_ticks: u32,
    /// Clock polls more than one period late (the grid was re-anchored).
    pub overruns: u32,
    /// Events that did not fit the outbox (never, by construction; counted to prove it).
    pub events_dropped: u32,
    /// CAN packing failures (none expected: setpoints are finite, capacity checked).
    pub can_errors: u32,
    /// CAN channels sent saturated to their `i16` range.
    pub can_saturated: u32,
}

impl Counters {
    /// Counts a refused input.
    pub fn reject(&mut self, reason: &RejectReason, is_chunk: bool) {
        self.rejects.count(reason);
        if is_chunk {
            self.rejected_chunks = self.rejected_chunks.saturating_add(1);
        }
    }

    /// The wire summary.
    pub fn telemetry(&self) -> Telemetry {
        Telemetry {
            frames: self.frames,
            handovers: self.handovers,
            late_chunks: self.late_chunks,
            rejected_chunks: self.rejected_chunks,
            safe_stops: self.safe_stops,
            clamps: self
                .clamps
                .total()
                .saturating_add(self.servo_clamps.total()),
        }
    }
}
