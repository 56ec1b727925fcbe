//! Foreign frames in the tlog at a bounded rate: a flood from another system is counted per
//! source and sampled, not written frame by frame (a way to fill the disk).
//!
//! Owns: the per-source token buckets and their counters. A source is a frame's (system,
//! component). Must never: read a clock (the caller passes the record's time), or grow: at
//! most `MAX_SOURCES` sources are tracked one by one; frames from any further source share
//! one bucket (`ForeignSource::OTHERS`), so a spoofer cycling through ids is bounded too.
//!
//! The bound: at most `(MAX_SOURCES + 1) × (burst + rate × t)` foreign records in `t`
//! seconds, whatever arrives.

/// Sources tracked one by one; the rest share the `OTHERS` bucket.
pub const MAX_SOURCES: usize = 16;

/// Who sent a foreign frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ForeignSource {
    pub system: u8,
    pub component: u8,
    /// True for the shared bucket of sources beyond `MAX_SOURCES` (system and component 0).
    pub others: bool,
}

impl ForeignSource {
    pub const OTHERS: ForeignSource = ForeignSource { system: 0, component: 0, others: true };

    pub fn new(system: u8, component: u8) -> Self {
        Self { system, component, others: false }
    }
}

/// Per source: recorded and skipped frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ForeignCount {
    pub source: ForeignSource,
    pub recorded: u64,
    pub skipped: u64,
}

#[derive(Debug, Clone)]
struct Bucket {
    count: ForeignCount,
    tokens: f64,
    last_us: u64,
}

/// Token bucket per source: `rate_per_s` records a second, bursts of `burst`.
#[derive(Debug, Clone)]
pub struct ForeignGate {
    rate_per_s: f64,
    burst: f64,
    buckets: Vec<Bucket>,
    others: Option<Bucket>,
}

impl ForeignGate {
    /// `rate_per_s` = 0 records no foreign frame (all are counted). The burst is one second's
    /// worth (at least 1).
    pub fn new(rate_per_s: f64) -> Self {
        let rate_per_s = if rate_per_s.is_finite() { rate_per_s.max(0.0) } else { 0.0 };
        Self { rate_per_s, burst: rate_per_s.max(1.0), buckets: Vec::with_capacity(MAX_SOURCES), others: None }
    }

    /// Whether a frame from (`system`, `component`) at `t_us` is recorded; counts it either way.
    pub fn admit(&mut self, system: u8, component: u8, t_us: u64) -> bool {
        let key = ForeignSource::new(system, component);
        let (rate, burst) = (self.rate_per_s, self.burst);
        let fresh = |source| Bucket { count: ForeignCount { source, recorded: 0, skipped: 0 }, tokens: burst, last_us: t_us };
        let bucket = match self.buckets.iter().position(|b| b.count.source == key) {
            Some(i) => &mut self.buckets[i],
            None if self.buckets.len() < MAX_SOURCES => {
                self.buckets.push(fresh(key));
                self.buckets.last_mut().expect("just pushed")
            }
            None => self.others.get_or_insert_with(|| fresh(ForeignSource::OTHERS)),
        };
        // A clock that went back refills nothing (and does not panic).
        let dt_s = t_us.saturating_sub(bucket.last_us) as f64 * 1e-6;
        bucket.last_us = bucket.last_us.max(t_us);
        bucket.tokens = (bucket.tokens + dt_s * rate).min(burst);
        if rate > 0.0 && bucket.tokens >= 1.0 {
            bucket.tokens -= 1.0;
            bucket.count.recorded += 1;
            true
        } else {
            bucket.count.skipped += 1;
            false
        }
    }

    /// Counts per source (first seen first; the shared bucket last).
    pub fn counts(&self) -> Vec<ForeignCount> {
        self.buckets.iter().chain(self.others.iter()).map(|b| b.count).collect()
    }

    /// Foreign frames recorded and skipped, all sources.
    pub fn totals(&self) -> (u64, u64) {
        self.buckets.iter().chain(self.others.iter()).fold((0, 0), |(r, s), b| (r + b.count.recorded, s + b.count.skipped))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_flood_is_sampled_at_the_rate_and_counted() {
        // GIVEN 5 records/s per source, WHEN one source sends 10 000 frames/s for 10 s
        let mut g = ForeignGate::new(5.0);
        let mut recorded = 0;
        for k in 0..100_000u64 {
            recorded += u64::from(g.admit(42, 1, 1_000_000 + k * 100));
        }
        // THEN the burst plus 5 a second are recorded, every frame is counted
        assert!((50..=56).contains(&recorded), "{recorded}");
        let c = g.counts();
        assert_eq!(c.len(), 1);
        assert_eq!(c[0].recorded + c[0].skipped, 100_000);
        assert_eq!(c[0].source, ForeignSource::new(42, 1));
    }

    #[test]
    fn sources_are_independent_and_bounded_in_number() {
        let mut g = ForeignGate::new(2.0);
        // A GCS heartbeat at 1 Hz is recorded whole while a spoofer floods
        let mut gcs = 0;
        for s in 0..20u64 {
            for k in 0..1000u64 {
                g.admit(1, 1, s * 1_000_000 + k * 1000);
            }
            gcs += u64::from(g.admit(255, 190, s * 1_000_000));
        }
        assert_eq!(gcs, 20);
        // A spoofer cycling through 200 system ids lands in MAX_SOURCES buckets plus one
        for k in 0..10_000u64 {
            g.admit((k % 200) as u8, 7, 20_000_000 + k);
        }
        let c = g.counts();
        assert_eq!(c.len(), MAX_SOURCES + 1);
        assert_eq!(c.last().unwrap().source, ForeignSource::OTHERS);
        let (recorded, skipped) = g.totals();
        assert_eq!(recorded + skipped, 20 * 1000 + 20 + 10_000);
        assert!(recorded <= ((MAX_SOURCES + 1) as u64) * (2 + 2 * 21), "{recorded}");
    }

    #[test]
    fn rate_zero_records_nothing_and_a_clock_going_back_is_harmless() {
        let mut g = ForeignGate::new(0.0);
        assert!(!g.admit(3, 1, 10));
        let mut g = ForeignGate::new(1.0);
        assert!(g.admit(3, 1, 5_000_000));
        assert!(!g.admit(3, 1, 1_000_000), "no refill from a step back");
        assert!(g.admit(3, 1, 6_000_000));
    }
}
