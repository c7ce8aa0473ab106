//! Time as the caller passes it in: microseconds since an arbitrary origin (smoltcp's habit).
//!
//! The executor never reads a clock; every `tick` takes the current [`Instant`].

use core::ops::{Add, Sub};

/// A point in time, microseconds since the caller's origin.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Instant {
    micros: u64,
}

impl Instant {
    /// The origin.
    pub const ZERO: Self = Self { micros: 0 };

    /// `micros` microseconds after the origin.
    pub const fn from_micros(micros: u64) -> Self {
        Self { micros }
    }

    /// `millis` milliseconds after the origin (saturating).
    pub const fn from_millis(millis: u64) -> Self {
        Self {
            micros: millis.saturating_mul(1_000),
        }
    }

    /// Microseconds since the origin.
    pub const fn total_micros(self) -> u64 {
        self.micros
    }

    /// Time from `earlier` to `self`, zero if `earlier` is later.
    pub const fn saturating_duration_since(self, earlier: Self) -> Duration {
        Duration::from_micros(self.micros.saturating_sub(earlier.micros))
    }
}

/// A span of time in microseconds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Duration {
    micros: u64,
}

impl Duration {
    /// No time.
    pub const ZERO: Self = Self { micros: 0 };

    /// `micros` microseconds.
    pub const fn from_micros(micros: u64) -> Self {
        Self { micros }
    }

    /// `millis` milliseconds (saturating).
    pub const fn from_millis(millis: u64) -> Self {
        Self {
            micros: millis.saturating_mul(1_000),
        }
    }

    /// The span in microseconds.
    pub const fn total_micros(self) -> u64 {
        self.micros
    }
}

impl Add<Duration> for Instant {
    type Output = Instant;

    /// Saturates instead of overflowing: time far beyond any run stays put.
    fn add(self, rhs: Duration) -> Instant {
        Instant::from_micros(self.micros.saturating_add(rhs.micros))
    }
}

impl Sub<Instant> for Instant {
    type Output = Duration;

    /// Saturates at zero when `rhs` is later.
    fn sub(self, rhs: Instant) -> Duration {
        self.saturating_duration_since(rhs)
    }
}

impl Add for Duration {
    type Output = Duration;

    fn add(self, rhs: Duration) -> Duration {
        Duration::from_micros(self.micros.saturating_add(rhs.micros))
    }
}

/// A fixed-rate clock on caller-supplied time: tick `k` is due `k / rate` seconds after the
/// anchor, computed from the tick index so rounding never accumulates into drift.
///
/// It never bursts to catch up: a poll that comes more than one period late issues one tick
/// and re-anchors the grid at that instant (counted in [`Ticker::overruns`]). The wall time
/// between two issued ticks is therefore never shorter than a period, so the limiter's
/// `dt` is a lower bound on the real time between its steps and its rate limits stay
/// conservative on a late loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Ticker {
    rate_hz: u32,
    anchor: Option<Instant>,
    anchor_tick: u64,
    next_tick: u64,
    overruns: u32,
}

impl Ticker {
    /// A clock of `rate_hz` ticks per second (callers check it is non-zero; zero is read as
    /// one tick per second rather than dividing by it).
    pub const fn new(rate_hz: u32) -> Self {
        Self {
            rate_hz: if rate_hz == 0 { 1 } else { rate_hz },
            anchor: None,
            anchor_tick: 0,
            next_tick: 0,
            overruns: 0,
        }
    }

    /// Ticks per second.
    pub const fn rate_hz(&self) -> u32 {
        self.rate_hz
    }

    /// Index of the next tick to issue.
    pub const fn next_tick(&self) -> u64 {
        self.next_tick
    }

    /// Polls that came more than one period late and re-anchored the grid.
    pub const fn overruns(&self) -> u32 {
        self.overruns
    }

    /// When tick `tick` is due, or `None` before the first poll.
    pub fn due(&self, tick: u64) -> Option<Instant> {
        let anchor = self.anchor?;
        let since = tick.saturating_sub(self.anchor_tick);
        let micros = u128::from(since) * 1_000_000 / u128::from(self.rate_hz);
        Some(anchor + Duration::from_micros(u64::try_from(micros).unwrap_or(u64::MAX)))
    }

    /// Issues the next tick if it is due at `now` and returns its index. The first poll
    /// starts the clock and issues tick 0.
    pub fn poll(&mut self, now: Instant) -> Option<u64> {
        let due = match self.due(self.next_tick) {
            Some(due) => due,
            None => {
                self.anchor = Some(now);
                self.anchor_tick = self.next_tick;
                now
            }
        };
        if now < due {
            return None;
        }
        let issued = self.next_tick;
        self.next_tick = issued.saturating_add(1);
        if self.due(self.next_tick).is_some_and(|next| now >= next) {
            self.overruns = self.overruns.saturating_add(1);
            self.anchor = Some(now);
            self.anchor_tick = issued;
        }
        Some(issued)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thirty_hz_grid_has_no_drift() {
        let mut t = Ticker::new(30);
        assert_eq!(t.poll(Instant::ZERO), Some(0));
        assert_eq!(t.poll(Instant::from_micros(33_332)), None);
        assert_eq!(t.poll(Instant::from_micros(33_333)), Some(1));
        // Tick 30 is due exactly one second after the anchor.
        assert_eq!(t.due(30), Some(Instant::from_micros(1_000_000)));
        assert_eq!(t.overruns(), 0);
    }

    #[test]
    fn late_poll_reanchors_instead_of_bursting() {
        let mut t = Ticker::new(100);
        assert_eq!(t.poll(Instant::ZERO), Some(0));
        // Three periods late: one tick, then the next is a full period later.
        assert_eq!(t.poll(Instant::from_micros(35_000)), Some(1));
        assert_eq!(t.overruns(), 1);
        assert_eq!(t.poll(Instant::from_micros(35_000)), None);
        assert_eq!(t.poll(Instant::from_micros(44_999)), None);
        assert_eq!(t.poll(Instant::from_micros(45_000)), Some(2));
    }

    #[test]
    fn time_going_backwards_issues_nothing() {
        let mut t = Ticker::new(30);
        assert_eq!(t.poll(Instant::from_micros(1_000_000)), Some(0));
        assert_eq!(t.poll(Instant::ZERO), None);
    }
}
