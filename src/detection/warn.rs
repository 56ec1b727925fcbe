//! Rate-limited warnings: at most one `tracing::warn!` per reason per interval, with the
//! number of drops since the last one.
//!
//! Owns: the limiter state. Must never: read a clock (the caller passes `now`).

use super::DropReason;

#[derive(Debug, Clone)]
pub(crate) struct WarnLimiter {
    interval_s: f64,
    last_s: [Option<f64>; DropReason::COUNT],
    pending: [u64; DropReason::COUNT],
}

impl WarnLimiter {
    pub(crate) fn new(interval_s: f64) -> Self {
        Self { interval_s, last_s: [None; DropReason::COUNT], pending: [0; DropReason::COUNT] }
    }

    /// Records one drop; returns the count to report if a warning is due now.
    pub(crate) fn note(&mut self, reason: DropReason, now_s: f64) -> Option<u64> {
        let i = reason.index();
        self.pending[i] += 1;
        let due = self.last_s[i].is_none_or(|t| now_s - t >= self.interval_s || now_s < t);
        if !due {
            return None;
        }
        self.last_s[i] = Some(now_s);
        Some(std::mem::take(&mut self.pending[i]))
    }

    /// Records a drop and emits the warning when due.
    pub(crate) fn warn(&mut self, what: &str, reason: DropReason, detail: &str, now_s: f64) {
        if let Some(count) = self.note(reason, now_s) {
            tracing::warn!(%reason, count, "{what} dropped ({count} since the last warning): {detail}");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_warning_per_interval_with_the_count() {
        let mut w = WarnLimiter::new(5.0);
        assert_eq!(w.note(DropReason::Stale, 100.0), Some(1));
        assert_eq!(w.note(DropReason::Stale, 101.0), None);
        assert_eq!(w.note(DropReason::Stale, 102.0), None);
        assert_eq!(w.note(DropReason::Future, 102.0), Some(1), "reasons are independent");
        assert_eq!(w.note(DropReason::Stale, 105.0), Some(3));
    }
}
