//! Mapping a remote clock onto the local monotonic clock.
//!
//! Owns: `ClockMap`, which turns times stamped by another process or device (the detector's
//! capture times, the autopilot's `time_boot_ms`) into local time, from the receipt time of
//! each stamped message and, when available, MAVLink TIMESYNC round trips.
//! Must never: do I/O or read a clock (every time is an argument), or return a non-finite
//! time (non-finite or absurd inputs are refused with `None` / `false`, state untouched).
//!
//! # Model
//! A message stamped `t_remote` on the remote clock and received at local `t_rx` gives
//! `d = t_rx − t_remote = offset + latency`, with `offset = local − remote` (changing slowly
//! with crystal drift, or jumping when the remote clock is stepped or restarts) and
//! `latency ≥ 0` (fixed minimum plus jitter). The map keeps a line `offset(t_remote) =
//! offset₀ + drift · (t_remote − t₀)` and returns `t_remote + offset(t_remote)`.
//!
//! # Method
//! - **Lower envelope.** The fastest samples bound the offset best, so the line is the lowest
//!   one (with slope `drift`) that no sample of the current epoch lies under: receipt times
//!   are binned (`window_s / 16` wide), each bin keeps its minimum `d`, and `offset₀` is the
//!   minimum over bins of `d_k + drift · (t₀ − t_k)`. Bins older than `window_s` are dropped.
//!   A sample under the line (its mapped time would be after its receipt: the remote clock
//!   stepped forward a little, or drift) lowers the line at once.
//! - **Drift** is the least-squares slope of the bin minima (complete bins only, at least 3,
//!   spanning at least `window_s / 4`), clamped to ±`max_drift_ppm`; refitted each time a
//!   bin completes; kept across re-anchorings (it is the crystal's, not the epoch's).
//! - **Forward step**: a sample more than `step_threshold_s` under the line re-anchors at once
//!   (new epoch from that sample).
//! - **Backward step / latency jump**: a sample whose excess latency (`d` − line) exceeds the
//!   typical excess (median of the last 32 accepted samples) by more than `step_threshold_s`
//!   is a slow packet or a backward step. It is mapped `Provisional`, at `t_rx − typical
//!   excess`, and not learnt from; `step_confirm` such samples in a row re-anchor on them.
//! - **Reboot**: a remote time more than 5 s before the previous one re-anchors at once.
//! - **Round trip** (TIMESYNC, `round_trip`): when the round trip is under 20 ms and at most
//!   twice the best of the last 16 offered, `offset = (t_send + t_recv)/2 − t_remote` becomes
//!   the line directly (carried forward by `drift`); later one-way samples only lower it (if
//!   one falls under it). If it is more than `step_threshold_s` above the envelope, the
//!   envelope predates a backward step: the epoch restarts (counted in `steps`).
//!
//! # What one-way samples cannot see
//! Without round trips the mapped time is the true time plus the *minimum* latency of the
//! epoch (the constant part of the latency is unobservable from one direction); the jitter
//! above it is removed. A lasting latency increase of more than `step_threshold_s` looks
//! exactly like a backward step and is re-anchored the same way (mapped times then run late by
//! the increase). `step_threshold_s` must exceed the latency jitter (max − min), or ordinary
//! slow packets become provisional. Steps smaller than `step_threshold_s` are followed by the
//! envelope (forward) or by window expiry (backward, within `window_s`), and bend the drift
//! estimate for up to one window (bounded by `max_drift_ppm`).
//!
//! # Guarantees
//! `observe` never returns a time after its `t_local_rx_s`. Inputs must be finite with
//! `|t| ≤ 1e12 s` (UNIX seconds are ~1.8e9), which keeps every intermediate finite.
//! Local receipt times should come from a monotonic clock; they may arrive slightly out of
//! order (such a sample joins the newest bin).
//!
//! # Public API
//! - `ClockMapConfig { step_threshold_s, step_confirm, max_drift_ppm, window_s }` (serde,
//!   `Validate`), `ClockMap::new(cfg)` (`Default`: the default settings)
//! - `observe(t_local_rx_s, t_remote_s) -> Option<Mapped>` (`None`: input refused),
//!   `Mapped { t_local_s, quality: MapQuality { Mapped, Provisional, Reanchored } }`
//! - `to_local(t_remote_s) -> Option<f64>` (no learning; `None` before the first sample)
//! - `round_trip(t_send_s, t_recv_s, t_remote_s) -> bool` (whether used)
//! - `offset_s() -> Option<f64>`, `drift_ppm()`, `steps()`

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::config::{ConfigError, ConfigErrors, Validate};

/// Settings of a `ClockMap`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ClockMapConfig {
    /// A residual beyond this (s) is a candidate step. Must exceed the latency jitter.
    /// Default 0.1.
    pub step_threshold_s: f64,
    /// Consecutive candidate samples that confirm a backward step / latency jump. Default 5.
    pub step_confirm: u32,
    /// Bound on the drift estimate (ppm). Default 500.
    pub max_drift_ppm: f64,
    /// History the drift fit and the envelope use (s). Default 30.
    pub window_s: f64,
}

impl Default for ClockMapConfig {
    fn default() -> Self {
        Self { step_threshold_s: 0.1, step_confirm: 5, max_drift_ppm: 500.0, window_s: 30.0 }
    }
}

impl Validate for ClockMapConfig {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        errors.check(ConfigError::in_range(key, "step_threshold_s", self.step_threshold_s, 0.001, 4.0));
        if !(1..=1000).contains(&self.step_confirm) {
            errors.push(ConfigError::new(
                ConfigError::key(key, "step_confirm"),
                format!("must be in [1, 1000], got {}", self.step_confirm),
            ));
        }
        errors.check(ConfigError::in_range(key, "max_drift_ppm", self.max_drift_ppm, 0.0, 10_000.0));
        errors.check(ConfigError::in_range(key, "window_s", self.window_s, 1.0, 3600.0));
    }
}

/// How a time was mapped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MapQuality {
    /// From the current mapping.
    Mapped,
    /// A suspected backward step or slow packet, not yet confirmed: receipt time minus the
    /// typical latency. Not learnt from.
    Provisional,
    /// The mapping was restarted at this sample (remote clock step, reboot); times mapped
    /// before it are still valid local times, but remote times from before it no longer map.
    Reanchored,
}

/// A remote time mapped onto the local clock.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mapped {
    pub t_local_s: f64,
    pub quality: MapQuality,
}

/// The minimum `d = t_rx − t_remote` of the samples received in one bin.
#[derive(Debug, Clone, Copy)]
struct Bin {
    start_rx_s: f64,
    t_remote_s: f64,
    d_s: f64,
}

/// `offset(t) = offset_s + drift · (t − t0_remote_s)`.
#[derive(Debug, Clone, Copy)]
struct Line {
    t0_remote_s: f64,
    offset_s: f64,
}

/// Ring of the last `N` values.
#[derive(Debug, Clone)]
struct Ring<const N: usize> {
    v: [f64; N],
    n: usize,
    next: usize,
}

impl<const N: usize> Ring<N> {
    fn new() -> Self {
        Self { v: [0.0; N], n: 0, next: 0 }
    }
    fn push(&mut self, x: f64) {
        self.v[self.next] = x;
        self.next = (self.next + 1) % N;
        self.n = (self.n + 1).min(N);
    }
    fn median(&self) -> Option<f64> {
        if self.n == 0 {
            return None;
        }
        let mut s = self.v;
        let s = &mut s[..self.n];
        s.sort_unstable_by(f64::total_cmp);
        Some(s[self.n / 2])
    }
    fn min(&self) -> Option<f64> {
        self.v[..self.n].iter().copied().reduce(f64::min)
    }
}

/// Maps one remote clock onto the local monotonic clock (module doc).
#[derive(Debug, Clone)]
pub struct ClockMap {
    cfg: ClockMapConfig,
    /// Bins of the current epoch, oldest first.
    bins: VecDeque<Bin>,
    /// Latest receipt time of the current epoch.
    newest_rx_s: f64,
    /// d(offset)/d(t_remote), s/s.
    drift: f64,
    line: Option<Line>,
    /// The last round trip used: (t_remote, offset). Cleared on re-anchoring.
    round_trip: Option<(f64, f64)>,
    /// Lowest one-way sample since that round trip: (t_remote, d).
    since_round_trip: Option<(f64, f64)>,
    last_remote_s: Option<f64>,
    /// Excess latency (d − line) of recent accepted samples.
    excess: Ring<32>,
    /// Recent round-trip times offered.
    rtts: Ring<16>,
    /// Candidate samples of a suspected backward step: (t_rx, t_remote).
    pending: Vec<(f64, f64)>,
    steps: u64,
}

/// Largest accepted |time| (s).
const MAX_ABS_S: f64 = 1e12;
/// A remote time going back by more than this (s) is a restart of the remote clock.
const REBOOT_BACK_S: f64 = 5.0;
/// Round trips at least this long (s) are not used.
const MAX_RTT_S: f64 = 0.02;
const N_BINS: usize = 16;
const MIN_FIT_BINS: usize = 3;

fn ok(t: f64) -> bool {
    t.is_finite() && t.abs() <= MAX_ABS_S
}

impl Default for ClockMap {
    fn default() -> Self {
        Self::new(ClockMapConfig::default())
    }
}

impl ClockMap {
    pub fn new(cfg: ClockMapConfig) -> Self {
        Self {
            cfg,
            bins: VecDeque::with_capacity(N_BINS + 2),
            newest_rx_s: f64::NEG_INFINITY,
            drift: 0.0,
            line: None,
            round_trip: None,
            since_round_trip: None,
            last_remote_s: None,
            excess: Ring::new(),
            rtts: Ring::new(),
            pending: Vec::with_capacity(cfg.step_confirm as usize),
            steps: 0,
        }
    }

    /// Offset (local − remote) at the newest sample (one-way or round trip), if any.
    pub fn offset_s(&self) -> Option<f64> {
        self.line.map(|l| l.offset_s)
    }

    /// Drift estimate: how fast the offset (local − remote) changes, ppm of remote time
    /// (positive when the remote clock runs slow).
    pub fn drift_ppm(&self) -> f64 {
        self.drift * 1e6
    }

    /// Re-anchorings so far (steps, reboots, contradicting round trips; not the first anchor).
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Maps `t_remote_s` with the current mapping, learning nothing. `None` before the first
    /// sample or for a refused input.
    pub fn to_local(&self, t_remote_s: f64) -> Option<f64> {
        if !ok(t_remote_s) {
            return None;
        }
        self.line.map(|l| t_remote_s + self.offset_at(l, t_remote_s))
    }

    fn offset_at(&self, l: Line, t_remote_s: f64) -> f64 {
        l.offset_s + self.drift * (t_remote_s - l.t0_remote_s)
    }

    /// An event stamped `t_remote_s` on the remote clock, received at local `t_local_rx_s`.
    /// Returns its local time, never later than `t_local_rx_s`; `None` (nothing learnt) if
    /// either input is non-finite or beyond ±1e12 s.
    pub fn observe(&mut self, t_local_rx_s: f64, t_remote_s: f64) -> Option<Mapped> {
        if !ok(t_local_rx_s) || !ok(t_remote_s) {
            return None;
        }
        let (t_rx, t_rem) = (t_local_rx_s, t_remote_s);
        let last = self.last_remote_s.replace(t_rem);
        let Some(line) = self.line else {
            return Some(self.reanchor(&[(t_rx, t_rem)], false));
        };
        if last.is_some_and(|l| t_rem < l - REBOOT_BACK_S) {
            return Some(self.reanchor(&[(t_rx, t_rem)], true));
        }
        let d = t_rx - t_rem;
        let excess = d - self.offset_at(line, t_rem);
        if excess < -self.cfg.step_threshold_s {
            return Some(self.reanchor(&[(t_rx, t_rem)], true));
        }
        let typical = self.excess.median().unwrap_or(0.0);
        if excess - typical > self.cfg.step_threshold_s {
            self.pending.push((t_rx, t_rem));
            if self.pending.len() >= self.cfg.step_confirm as usize {
                let samples = std::mem::take(&mut self.pending);
                return Some(self.reanchor(&samples, true));
            }
            return Some(Mapped { t_local_s: t_rx - typical, quality: MapQuality::Provisional });
        }
        self.pending.clear();
        self.learn(t_rx, t_rem);
        let t_local_s = self.to_local(t_rem).map_or(t_rx, |t| t.min(t_rx));
        Some(Mapped { t_local_s, quality: MapQuality::Mapped })
    }

    /// Starts a new epoch from `samples` (non-empty; the last is the one being mapped).
    fn reanchor(&mut self, samples: &[(f64, f64)], count: bool) -> Mapped {
        self.restart_epoch();
        if count {
            self.steps += 1;
        }
        for &(t_rx, t_rem) in samples {
            self.learn(t_rx, t_rem);
        }
        let &(t_rx, t_rem) = samples.last().expect("non-empty");
        let t_local_s = self.to_local(t_rem).map_or(t_rx, |t| t.min(t_rx));
        let quality = if count { MapQuality::Reanchored } else { MapQuality::Mapped };
        Mapped { t_local_s, quality }
    }

    fn restart_epoch(&mut self) {
        self.bins.clear();
        self.newest_rx_s = f64::NEG_INFINITY;
        self.line = None;
        self.round_trip = None;
        self.since_round_trip = None;
        self.pending.clear();
    }

    /// Adds an accepted one-way sample to the envelope and moves the line.
    fn learn(&mut self, t_rx: f64, t_rem: f64) {
        let d = t_rx - t_rem;
        let width = self.cfg.window_s / N_BINS as f64;
        self.newest_rx_s = self.newest_rx_s.max(t_rx);
        match self.bins.back_mut() {
            Some(b) if t_rx < b.start_rx_s + width => {
                if d < b.d_s {
                    (b.t_remote_s, b.d_s) = (t_rem, d);
                }
            }
            _ => {
                self.fit_drift();
                self.bins.push_back(Bin { start_rx_s: t_rx, t_remote_s: t_rem, d_s: d });
            }
        }
        let horizon = self.newest_rx_s - self.cfg.window_s;
        while self.bins.len() > N_BINS + 1 || (self.bins.len() > 1 && self.bins[0].start_rx_s < horizon) {
            self.bins.pop_front();
        }
        if self.round_trip.is_some() {
            let drift = self.drift;
            let key = |(t, d): (f64, f64)| d - drift * t;
            if self.since_round_trip.is_none_or(|s| key((t_rem, d)) < key(s)) {
                self.since_round_trip = Some((t_rem, d));
            }
        }
        self.set_line(t_rem);
        if let Some(l) = self.line {
            self.excess.push((d - self.offset_at(l, t_rem)).max(0.0));
        }
    }

    /// Least-squares slope of the (complete) bin minima, clamped.
    fn fit_drift(&mut self) {
        let n = self.bins.len();
        if n < MIN_FIT_BINS {
            return;
        }
        let t_ref = self.bins[n - 1].t_remote_s;
        let xm = self.bins.iter().map(|b| b.t_remote_s - t_ref).sum::<f64>() / n as f64;
        let ym = self.bins.iter().map(|b| b.d_s).sum::<f64>() / n as f64;
        let (mut sxy, mut sxx) = (0.0, 0.0);
        for b in &self.bins {
            let x = b.t_remote_s - t_ref - xm;
            sxy += x * (b.d_s - ym);
            sxx += x * x;
        }
        let span = self.bins[n - 1].t_remote_s - self.bins[0].t_remote_s;
        if span < self.cfg.window_s / 4.0 || sxx <= 0.0 {
            return;
        }
        let max = self.cfg.max_drift_ppm * 1e-6;
        let slope = sxy / sxx;
        if slope.is_finite() {
            self.drift = slope.clamp(-max, max);
        }
    }

    /// The line at `t0`: the round trip's offset (lowered by any one-way sample since) if one
    /// is in use, else the lower envelope of the bins.
    fn set_line(&mut self, t0: f64) {
        let drift = self.drift;
        let at = |(t, d): (f64, f64)| d + drift * (t0 - t);
        let offset = match self.round_trip {
            Some(rt) => Some(self.since_round_trip.map_or(at(rt), |s| at(rt).min(at(s)))),
            None => self.bins.iter().map(|b| at((b.t_remote_s, b.d_s))).reduce(f64::min),
        };
        self.line = offset.map(|offset_s| Line { t0_remote_s: t0, offset_s });
    }

    /// A round trip: request sent at local `t_send_s`, reply received at local `t_recv_s`,
    /// the remote clock read `t_remote_s` in between. Used (returns true) when the round
    /// trip is under 20 ms and at most twice the best of the last 16 offered; it then sets
    /// the offset to `(t_send_s + t_recv_s)/2 − t_remote_s`.
    pub fn round_trip(&mut self, t_send_s: f64, t_recv_s: f64, t_remote_s: f64) -> bool {
        if !ok(t_send_s) || !ok(t_recv_s) || !ok(t_remote_s) {
            return false;
        }
        let rtt = t_recv_s - t_send_s;
        if rtt < 0.0 {
            return false;
        }
        self.rtts.push(rtt);
        if rtt >= MAX_RTT_S || self.rtts.min().is_some_and(|best| rtt > 2.0 * best) {
            return false;
        }
        let offset = 0.5 * (t_send_s + t_recv_s) - t_remote_s;
        let last = self.last_remote_s.replace(t_remote_s);
        let contradicts = match self.line {
            Some(l) => {
                last.is_some_and(|l| t_remote_s < l - REBOOT_BACK_S)
                    || offset > self.offset_at(l, t_remote_s) + self.cfg.step_threshold_s
            }
            None => false,
        };
        if contradicts {
            self.restart_epoch();
            self.steps += 1;
        }
        self.pending.clear();
        self.round_trip = Some((t_remote_s, offset));
        self.since_round_trip = None;
        self.set_line(t_remote_s);
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic uniform numbers in [0, 1) (Knuth's MMIX LCG, top 53 bits).
    struct Lcg(u64);
    impl Lcg {
        fn next(&mut self) -> f64 {
            self.0 = self.0.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
            (self.0 >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    const L_MIN_S: f64 = 0.020; // minimum simulated latency
    const L_SPAN_S: f64 = 0.040; // latency is L_MIN_S + [0, L_SPAN_S)

    /// A remote clock: `remote = r0 + t·(1 + rate_ppm·1e-6) + step`, `t` true local time.
    struct Remote {
        r0: f64,
        rate_ppm: f64,
        step_s: f64,
    }
    impl Remote {
        fn at(&self, t: f64) -> f64 {
            self.r0 + t * (1.0 + self.rate_ppm * 1e-6) + self.step_s
        }
    }

    fn cfg() -> ClockMapConfig {
        ClockMapConfig::default()
    }

    #[test]
    fn steps_of_the_remote_clock_are_followed_within_latency() {
        // WHY: ntpd steps the detector's wall clock; detections must keep finding poses.
        // GIVEN a 30 Hz stream, 20–60 ms latency, 100 ppm drift, six steps mid-stream.
        let mut rng = Lcg(7);
        let mut remote = Remote { r0: 1_765_584_000.0, rate_ppm: 100.0, step_s: 0.0 };
        let steps = [(15.0, 0.2), (30.0, -0.2), (45.0, 0.5), (60.0, -0.5), (75.0, 5.0), (90.0, -5.0)];
        let mut next_step = 0;
        let mut m = ClockMap::new(cfg());
        let mut since_back: Option<usize> = None; // samples since the last backward step
        let (mut provisional, mut reanchored) = (0, 0);
        for i in 0..(120 * 30) {
            let t_c = 100.0 + i as f64 / 30.0;
            if next_step < steps.len() && t_c - 100.0 >= steps[next_step].0 {
                remote.step_s += steps[next_step].1;
                since_back = (steps[next_step].1 < 0.0).then_some(0);
                next_step += 1;
            }
            let t_rx = t_c + L_MIN_S + L_SPAN_S * rng.next();
            let r = m.observe(t_rx, remote.at(t_c)).unwrap();
            // THEN never after receipt, and close to the capture time.
            assert!(r.t_local_s <= t_rx, "sample {i}: mapped after receipt");
            let err = r.t_local_s - t_c;
            match r.quality {
                MapQuality::Provisional => {
                    provisional += 1;
                    let k = since_back.expect("provisional only after a backward step");
                    assert!(k < cfg().step_confirm as usize, "sample {i}: provisional {k} samples after the step");
                    // Receipt minus the typical excess: the latency jitter is the error.
                    assert!((-0.005..0.045).contains(&err), "sample {i}: provisional error {err}");
                }
                _ => {
                    if r.quality == MapQuality::Reanchored {
                        reanchored += 1;
                    }
                    assert!((-0.005..0.070).contains(&err), "sample {i} ({:?}): error {err}", r.quality);
                }
            }
            since_back = since_back.map(|k| k + 1);
        }
        // Each backward step: step_confirm − 1 provisional samples, then a re-anchoring.
        assert_eq!(provisional, 3 * (cfg().step_confirm - 1));
        assert_eq!(reanchored, 6);
        assert_eq!(m.steps(), 6);
        assert!((m.drift_ppm() + 100.0).abs() < 30.0, "drift {}", m.drift_ppm());
    }

    #[test]
    fn ten_minutes_of_200_ppm_drift_stay_within_a_few_ms() {
        // WHY: a fixed creep either lags the drift or lets the offset float; the fit must not.
        for rate_ppm in [200.0, -200.0] {
            let mut rng = Lcg(11);
            let remote = Remote { r0: 1000.0, rate_ppm, step_s: 0.0 };
            let mut m = ClockMap::new(cfg());
            let mut worst: f64 = 0.0;
            for i in 0..(600 * 50) {
                let t_c = i as f64 / 50.0;
                let t_rx = t_c + L_MIN_S + L_SPAN_S * rng.next();
                let r = m.observe(t_rx, remote.at(t_c)).unwrap();
                assert!(r.t_local_s <= t_rx);
                assert_eq!(r.quality, MapQuality::Mapped, "sample {i} at {rate_ppm} ppm");
                if t_c > 10.0 {
                    // One-way samples cannot see the minimum latency: the error is L_MIN_S.
                    worst = worst.max((r.t_local_s - t_c - L_MIN_S).abs());
                }
            }
            assert!(worst < 0.002, "{rate_ppm} ppm: worst error {worst}");
            // The offset (local − remote) changes at −rate.
            assert!((m.drift_ppm() + rate_ppm).abs() < 20.0, "{rate_ppm} ppm: estimate {}", m.drift_ppm());
            assert_eq!(m.steps(), 0);
        }
    }

    #[test]
    fn drift_estimate_is_bounded() {
        let cfg = ClockMapConfig { max_drift_ppm: 50.0, ..cfg() };
        let mut m = ClockMap::new(cfg);
        let remote = Remote { r0: 0.0, rate_ppm: -300.0, step_s: 0.0 };
        for i in 0..(120 * 10) {
            let t = i as f64 / 10.0;
            m.observe(t + 0.01, remote.at(t)).unwrap();
        }
        assert!((m.drift_ppm() - 50.0).abs() < 1e-9, "{}", m.drift_ppm());
    }

    #[test]
    fn a_single_slow_packet_is_provisional_and_not_learnt() {
        let mut rng = Lcg(3);
        let mut m = ClockMap::new(cfg());
        let mut feed = |m: &mut ClockMap, t_c: f64, extra: f64| {
            let t_rx = t_c + L_MIN_S + L_SPAN_S * rng.next() + extra;
            (t_rx, m.observe(t_rx, 5_000.0 + t_c).unwrap())
        };
        for i in 0..100 {
            feed(&mut m, i as f64 * 0.05, 0.0);
        }
        let before = m.offset_s().unwrap();
        let (t_rx, slow) = feed(&mut m, 5.0, 0.3);
        assert_eq!(slow.quality, MapQuality::Provisional);
        // Receipt minus the typical excess latency, not receipt time minus nothing.
        assert!(slow.t_local_s < t_rx - 0.005 && slow.t_local_s > 5.0 + 0.2, "{slow:?}");
        assert_eq!(m.offset_s().unwrap(), before, "a provisional sample teaches nothing");
        let (_, next) = feed(&mut m, 5.05, 0.0);
        assert_eq!(next.quality, MapQuality::Mapped);
        assert_eq!(m.steps(), 0);
    }

    #[test]
    fn a_forward_step_is_followed_at_once() {
        let mut m = ClockMap::new(cfg());
        for i in 0..100 {
            let t = i as f64 * 0.02;
            m.observe(t + 0.03, t).unwrap();
        }
        // The remote clock jumps 0.3 s ahead: the old mapping would put this after receipt.
        let r = m.observe(2.03, 2.3).unwrap();
        assert_eq!(r.quality, MapQuality::Reanchored);
        assert!(r.t_local_s <= 2.03 && r.t_local_s > 2.03 - 1e-9);
        assert_eq!(m.steps(), 1);
        let r = m.observe(2.05, 2.32).unwrap();
        assert_eq!(r.quality, MapQuality::Mapped);
        assert!((r.t_local_s - 2.05).abs() < 1e-9);
    }

    #[test]
    fn a_small_lead_lowers_the_envelope_without_a_step() {
        let mut m = ClockMap::new(cfg());
        m.observe(10.05, 10.0).unwrap();
        // 30 ms faster than the first: the first sample's offset was too large.
        let r = m.observe(10.12, 10.1).unwrap();
        assert_eq!(r.quality, MapQuality::Mapped);
        assert!((r.t_local_s - 10.12).abs() < 1e-9);
        assert!((m.offset_s().unwrap() - 0.02).abs() < 1e-9);
        assert!((m.to_local(10.0).unwrap() - 10.02).abs() < 1e-9);
        assert_eq!(m.steps(), 0);
    }

    #[test]
    fn a_reboot_reanchors_at_once() {
        let mut rng = Lcg(5);
        let mut m = ClockMap::new(cfg());
        for i in 0..500 {
            let t_c = 50.0 + i as f64 * 0.02;
            m.observe(t_c + L_MIN_S + L_SPAN_S * rng.next(), 1000.0 + t_c).unwrap();
        }
        // The autopilot restarts: boot time back to 0.4 s.
        let t_c = 60.5;
        let t_rx = t_c + 0.045;
        let r = m.observe(t_rx, 0.4).unwrap();
        assert_eq!(r.quality, MapQuality::Reanchored);
        assert_eq!(r.t_local_s, t_rx);
        assert_eq!(m.steps(), 1);
        let r = m.observe(t_c + 0.02 + 0.025, 0.42).unwrap();
        assert_eq!(r.quality, MapQuality::Mapped);
        assert!((r.t_local_s - (t_c + 0.02)).abs() < 0.030);
    }

    #[test]
    fn round_trips_set_the_offset_and_remove_the_latency_bias() {
        let mut rng = Lcg(9);
        let remote = Remote { r0: 300.0, rate_ppm: 0.0, step_s: 0.0 };
        let mut m = ClockMap::new(cfg());
        for i in 0..200 {
            let t_c = i as f64 * 0.02;
            m.observe(t_c + L_MIN_S + L_SPAN_S * rng.next(), remote.at(t_c)).unwrap();
        }
        // One-way only: the map runs ~L_MIN_S late.
        assert!((m.offset_s().unwrap() - (-300.0 + L_MIN_S)).abs() < 0.002);
        // Request at 4.000, reply at 4.002, remote read at 4.001 (true).
        assert!(m.round_trip(4.0, 4.002, remote.at(4.001)));
        assert!((m.offset_s().unwrap() + 300.0).abs() < 1e-6);
        for i in 0..50 {
            let t_c = 4.01 + i as f64 * 0.02;
            let t_rx = t_c + L_MIN_S + L_SPAN_S * rng.next();
            let r = m.observe(t_rx, remote.at(t_c)).unwrap();
            assert_eq!(r.quality, MapQuality::Mapped);
            assert!((r.t_local_s - t_c).abs() < 1e-6, "sample {i}: error {}", r.t_local_s - t_c);
        }
        // Too slow, more than twice the best, negative: refused, offset unchanged.
        assert!(!m.round_trip(5.0, 5.03, remote.at(5.015) + 1.0));
        assert!(!m.round_trip(5.1, 5.105, remote.at(5.1025) + 1.0));
        assert!(!m.round_trip(5.2, 5.19, remote.at(5.2) + 1.0));
        assert!((m.offset_s().unwrap() + 300.0).abs() < 1e-6);
        assert!(m.round_trip(5.3, 5.303, remote.at(5.3015)));
        assert_eq!(m.steps(), 0);
    }

    #[test]
    fn a_round_trip_above_the_envelope_restarts_the_epoch() {
        // The remote clock went back 0.5 s; a round trip sees it before the one-way samples.
        let mut m = ClockMap::new(cfg());
        for i in 0..100 {
            let t = i as f64 * 0.02;
            m.observe(t + 0.03, t).unwrap();
        }
        assert!(m.round_trip(2.0, 2.002, 1.501));
        assert!((m.offset_s().unwrap() - 0.5).abs() < 1e-9);
        assert_eq!(m.steps(), 1);
        let r = m.observe(2.05, 1.52).unwrap();
        assert_eq!(r.quality, MapQuality::Mapped);
        assert!((r.t_local_s - 2.02).abs() < 1e-9);
    }

    #[test]
    fn refused_inputs_change_nothing() {
        let mut m = ClockMap::new(cfg());
        assert_eq!(m.to_local(1.0), None);
        assert_eq!(m.observe(f64::NAN, 1.0), None);
        assert_eq!(m.observe(1.0, f64::INFINITY), None);
        assert_eq!(m.observe(1.0, 1e300), None);
        assert!(!m.round_trip(0.0, f64::NAN, 1.0));
        assert_eq!(m.offset_s(), None);
        let r = m.observe(1e12, -1e12).unwrap();
        assert!(r.t_local_s.is_finite() && m.offset_s().unwrap().is_finite());
        assert_eq!(m.to_local(f64::NAN), None);
    }

    #[test]
    fn config_defaults_parse_and_validate() {
        let c: ClockMapConfig = toml::from_str("step_confirm = 3").unwrap();
        assert_eq!(c, ClockMapConfig { step_confirm: 3, ..ClockMapConfig::default() });
        assert!(toml::from_str::<ClockMapConfig>("step_confrim = 3").is_err());
        assert!(ClockMapConfig::default().validate("clock").is_ok());
        let e = ClockMapConfig { step_confirm: 0, ..cfg() }.validate("clock").unwrap_err();
        assert_eq!(e.key, "clock.step_confirm");
        let e = ClockMapConfig { window_s: f64::NAN, ..cfg() }.validate("clock").unwrap_err();
        assert_eq!(e.key, "clock.window_s");
    }
}
