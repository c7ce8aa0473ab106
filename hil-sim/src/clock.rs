//! Simulated time: frames at the control rate and microseconds, never the wall clock.

/// A span of simulated time in microseconds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Default)]
pub struct SimDuration {
    /// Microseconds.
    pub micros: u64,
}

impl SimDuration {
    /// `ms` milliseconds.
    pub const fn from_millis(ms: u64) -> Self {
        Self { micros: ms * 1000 }
    }

    /// `us` microseconds.
    pub const fn from_micros(us: u64) -> Self {
        Self { micros: us }
    }

    /// In milliseconds.
    pub fn as_millis_f64(self) -> f64 {
        self.micros as f64 / 1000.0
    }
}

/// The control clock: converts between frames and simulated time at `rate_hz`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameClock {
    /// Control frames per second.
    pub rate_hz: u32,
}

impl FrameClock {
    /// The S1 clock (30 Hz).
    pub const S1: Self = Self { rate_hz: 30 };

    /// Seconds per frame.
    pub fn dt(self) -> f64 {
        1.0 / f64::from(self.rate_hz)
    }

    /// Start of frame `frame`, in microseconds since the episode began. Integer arithmetic,
    /// so no drift accumulates however long the episode.
    pub fn frame_start(self, frame: u32) -> SimDuration {
        SimDuration::from_micros(u64::from(frame) * 1_000_000 / u64::from(self.rate_hz))
    }

    /// Whole frames that elapse before a span `d` is over (rounded up): how many frames a
    /// robot waiting for `d` stands still.
    pub fn frames_ceil(self, d: SimDuration) -> u32 {
        let frames = (d.micros * u64::from(self.rate_hz)).div_ceil(1_000_000);
        u32::try_from(frames).unwrap_or(u32::MAX)
    }

    /// The span of `frames` frames.
    pub fn span(self, frames: u32) -> SimDuration {
        self.frame_start(frames)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn budget_of_six_frames_is_200_ms() {
        assert_eq!(FrameClock::S1.span(6), SimDuration::from_millis(200));
        assert_eq!(FrameClock::S1.frames_ceil(SimDuration::from_millis(200)), 6);
        assert_eq!(FrameClock::S1.frames_ceil(SimDuration::from_millis(201)), 7);
        assert_eq!(FrameClock::S1.frames_ceil(SimDuration::from_millis(1)), 1);
        assert_eq!(FrameClock::S1.frames_ceil(SimDuration::default()), 0);
    }
}
