//! A fixed-size, allocation-free histogram of tick lateness in microseconds.
//!
//! Log-linear buckets, HdrHistogram's layout: values below [`EXACT`] (64 µs) have a bucket
//! each; above, every power of two is split into [`SUB_BUCKETS`] (32) equal buckets, so a
//! bucket is at most 1/32 of its values wide. Values from 2^[`TOP_BIT`] µs (about 67 s) up
//! share the last bucket; the largest value is also kept exactly. Only `core` is used (no
//! allocation, no `std`), so the module could move into a `no_std` crate as it is.
//!
//! A quantile is the highest value of the bucket holding the sample of that rank (the
//! nearest-rank definition: the smallest sample with at least `q` of all samples at or
//! below it), capped at the exact maximum. It is never below the true quantile and at most
//! 1/32 above it.

use protocol::Lateness;

/// Bits of the sub-bucket index above the exact range: 32 buckets per power of two.
pub const SUB_BITS: u32 = 5;
/// Buckets per power of two above the exact range.
pub const SUB_BUCKETS: usize = 1 << SUB_BITS;
/// Values below this have a bucket each.
pub const EXACT: u64 = 2 << SUB_BITS;
/// Values from `2^TOP_BIT` up share the last bucket.
pub const TOP_BIT: u32 = 26;
/// Number of buckets.
pub const BUCKETS: usize = EXACT as usize + (TOP_BIT - SUB_BITS - 1) as usize * SUB_BUCKETS + 1;

/// The bucket of `v`.
#[allow(clippy::cast_possible_truncation)] // v < EXACT in the first arm, msb < 64 after
pub const fn bucket_of(v: u64) -> usize {
    if v < EXACT {
        return v as usize;
    }
    let msb = 63 - v.leading_zeros();
    if msb >= TOP_BIT {
        return BUCKETS - 1;
    }
    let shift = msb - SUB_BITS;
    let sub = (v >> shift) as usize - SUB_BUCKETS;
    EXACT as usize + (msb - SUB_BITS - 1) as usize * SUB_BUCKETS + sub
}

/// The highest value of bucket `b` (`u64::MAX` for the last one).
pub const fn bucket_high(b: usize) -> u64 {
    if b < EXACT as usize {
        return b as u64;
    }
    if b >= BUCKETS - 1 {
        return u64::MAX;
    }
    let over = b - EXACT as usize;
    let msb = (over / SUB_BUCKETS) as u32 + SUB_BITS + 1;
    let sub = (over % SUB_BUCKETS) as u64 + SUB_BUCKETS as u64;
    let shift = msb - SUB_BITS;
    ((sub + 1) << shift) - 1
}

/// Quantiles as parts per million.
const P50: u64 = 500_000;
const P99: u64 = 990_000;
const P999: u64 = 999_000;

/// Tick lateness, µs: the histogram, the maximum and the missed-deadline count.
#[derive(Clone, PartialEq, Eq)]
pub struct LatenessHistogram {
    counts: [u32; BUCKETS],
    total: u64,
    max: u64,
    /// Lateness at or above which a tick counts as missed (one tick period), µs.
    period_us: u64,
    missed: u64,
    skipped: u64,
}

impl core::fmt::Debug for LatenessHistogram {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("LatenessHistogram")
            .field("ticks", &self.total)
            .field("p50_us", &self.quantile_ppm(P50))
            .field("p99_us", &self.quantile_ppm(P99))
            .field("p999_us", &self.quantile_ppm(P999))
            .field("max_us", &self.max)
            .field("missed", &self.missed)
            .field("skipped", &self.skipped)
            .finish()
    }
}

impl LatenessHistogram {
    /// An empty histogram for a loop whose ticks are `period_us` apart: a tick at least
    /// that late started at or after the next tick's deadline, and counts as missed.
    pub const fn new(period_us: u64) -> Self {
        Self {
            counts: [0; BUCKETS],
            total: 0,
            max: 0,
            period_us: if period_us == 0 { 1 } else { period_us },
            missed: 0,
            skipped: 0,
        }
    }

    /// Records one tick that started `lateness_us` after its deadline; missed when that is
    /// at least the period.
    pub fn record(&mut self, lateness_us: u64) {
        self.record_tick(lateness_us, lateness_us >= self.period_us);
    }

    /// Records one tick that started `lateness_us` after its deadline, `missed` when it
    /// started at or after the next tick's deadline (for deadlines that are not exactly one
    /// period apart, such as whole microseconds at 600 Hz: 1666 or 1667 µs).
    pub fn record_tick(&mut self, lateness_us: u64, missed: bool) {
        let b = bucket_of(lateness_us);
        if let Some(c) = self.counts.get_mut(b) {
            *c = c.saturating_add(1);
        }
        self.total += 1;
        self.max = self.max.max(lateness_us);
        if missed {
            self.missed += 1;
        }
    }

    /// Counts `n` ticks the loop skipped (never ran).
    pub fn skip(&mut self, n: u64) {
        self.skipped += n;
    }

    /// Ticks recorded.
    pub fn ticks(&self) -> u64 {
        self.total
    }

    /// Ticks that started at or after the next tick's deadline.
    pub fn missed(&self) -> u64 {
        self.missed
    }

    /// Ticks skipped.
    pub fn skipped(&self) -> u64 {
        self.skipped
    }

    /// The largest lateness recorded, µs (0 when empty).
    pub fn max(&self) -> u64 {
        self.max
    }

    /// The tick period the missed count is measured against, µs.
    pub fn period_us(&self) -> u64 {
        self.period_us
    }

    /// The `q`-quantile (`0.0..=1.0`), µs; 0 when empty. See the module's definition.
    pub fn quantile(&self, q: f64) -> u64 {
        // q is clamped to [0, 1], so the product fits.
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let ppm = (q.clamp(0.0, 1.0) * 1_000_000.0).round() as u64;
        self.quantile_ppm(ppm)
    }

    /// The quantile `ppm` parts per million.
    fn quantile_ppm(&self, ppm: u64) -> u64 {
        if self.total == 0 {
            return 0;
        }
        // Nearest rank: ceil(total · q), at least 1.
        let rank = (self.total.saturating_mul(ppm)).div_ceil(1_000_000).max(1);
        let mut seen = 0u64;
        for (b, &c) in self.counts.iter().enumerate() {
            seen += u64::from(c);
            if seen >= rank {
                return bucket_high(b).min(self.max);
            }
        }
        self.max
    }

    /// The wire summary, for a loop at `tick_rate_hz` (counts saturate at `u32::MAX`).
    pub fn summary(&self, tick_rate_hz: u32) -> Lateness {
        let c = |v: u64| u32::try_from(v).unwrap_or(u32::MAX);
        Lateness {
            tick_rate_hz,
            ticks: c(self.total),
            p50_us: c(self.quantile_ppm(P50)),
            p99_us: c(self.quantile_ppm(P99)),
            p999_us: c(self.quantile_ppm(P999)),
            max_us: c(self.max),
            missed: c(self.missed),
            skipped: c(self.skipped),
        }
    }
}

/// One line: `tick lateness at 600 Hz: 36000 ticks, p50 62 µs, p99 …, 3 missed, 0 skipped`.
pub struct LatenessLine<'a>(pub &'a Lateness);

impl core::fmt::Display for LatenessLine<'_> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let l = self.0;
        write!(
            f,
            "tick lateness at {} Hz: {} ticks, p50 {} us, p99 {} us, p99.9 {} us, max {} us; \
             {} missed deadlines (started at or after the next tick's deadline), {} skipped",
            l.tick_rate_hz, l.ticks, l.p50_us, l.p99_us, l.p999_us, l.max_us, l.missed, l.skipped
        )
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::indexing_slicing)]
mod tests {
    use super::*;

    /// The nearest-rank quantile of sorted data.
    fn reference(sorted: &[u64], q: f64) -> u64 {
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let ppm = (q * 1_000_000.0).round() as u64;
        let rank = (sorted.len() as u64 * ppm).div_ceil(1_000_000).max(1);
        sorted[usize::try_from(rank).unwrap() - 1]
    }

    #[test]
    fn buckets_tile_the_range() {
        assert_eq!(bucket_of(0), 0);
        assert_eq!(bucket_of(EXACT - 1), EXACT as usize - 1);
        assert_eq!(bucket_of(EXACT), EXACT as usize);
        assert_eq!(bucket_of(u64::MAX), BUCKETS - 1);
        assert_eq!(bucket_of(1 << TOP_BIT), BUCKETS - 1);
        assert_eq!(bucket_of((1 << TOP_BIT) - 1), BUCKETS - 2);
        // Every bucket's highest value is in it, and the next value in the next one.
        for b in 0..BUCKETS - 1 {
            let high = bucket_high(b);
            assert_eq!(bucket_of(high), b, "bucket {b}");
            assert_eq!(bucket_of(high + 1), b + 1, "bucket {b}");
            // At most 1/32 wide.
            let low = if b == 0 { 0 } else { bucket_high(b - 1) + 1 };
            assert!(
                (high - low) * SUB_BUCKETS as u64 <= low.max(1),
                "bucket {b}"
            );
        }
    }

    #[test]
    fn quantiles_match_a_sorted_reference() {
        // Known data: a deterministic spread over five decades plus a long tail.
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut data = Vec::new();
        for i in 0..100_000u64 {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            let v = match i % 10 {
                0..=6 => state % 200,
                7 | 8 => 200 + state % 5_000,
                _ => state % 3_000_000,
            };
            data.push(v);
        }
        data.extend([0, 1, 63, 64, 65, 1 << 27, u64::from(u32::MAX) + 7]);
        let mut h = LatenessHistogram::new(1_667);
        for &v in &data {
            h.record(v);
        }
        let mut sorted = data.clone();
        sorted.sort_unstable();
        for q in [0.0, 0.001, 0.1, 0.5, 0.9, 0.99, 0.999, 0.9999, 1.0] {
            let exact = reference(&sorted, q);
            let got = h.quantile(q);
            assert!(got >= exact, "q {q}: {got} < {exact}");
            if exact < EXACT {
                assert_eq!(got, exact, "q {q}");
            } else if exact < 1 << TOP_BIT {
                assert!(
                    (got - exact) * SUB_BUCKETS as u64 <= exact,
                    "q {q}: {got} vs {exact}"
                );
            }
        }
        assert_eq!(h.quantile(1.0), *sorted.last().unwrap());
        assert_eq!(h.max(), *sorted.last().unwrap());
        assert_eq!(h.ticks(), data.len() as u64);
        let missed = data.iter().filter(|&&v| v >= 1_667).count() as u64;
        assert_eq!(h.missed(), missed);
        let s = h.summary(600);
        assert_eq!(s.ticks, u32::try_from(data.len()).unwrap());
        assert_eq!(u64::from(s.p99_us), h.quantile(0.99));
        assert_eq!(s.max_us, u32::MAX);
    }

    #[test]
    fn small_exact_data() {
        let mut h = LatenessHistogram::new(100);
        assert_eq!(h.quantile(0.5), 0);
        for v in 1..=10 {
            h.record(v);
        }
        h.skip(4);
        assert_eq!(h.quantile(0.5), 5);
        assert_eq!(h.quantile(0.99), 10);
        assert_eq!(h.quantile(0.0), 1);
        let s = h.summary(30);
        assert_eq!((s.p50_us, s.p99_us, s.p999_us, s.max_us), (5, 10, 10, 10));
        assert_eq!((s.ticks, s.missed, s.skipped), (10, 0, 4));
        h.record(100);
        assert_eq!(h.missed(), 1);
        // The caller's own missed test (deadlines not exactly one period apart).
        h.record_tick(99, true);
        h.record_tick(100, false);
        assert_eq!((h.missed(), h.ticks(), h.max()), (2, 13, 100));
    }
}
