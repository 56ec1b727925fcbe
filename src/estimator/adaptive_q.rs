//! Online process-noise estimation: the paper's (eq. `Q_estimate`, after Gao et al.) and
//! covariance matching on the whitened innovations (`method = "nis_scale"`, the default).
//!
//! Owns: the window of per-update samples `D_k = P_k + K ε εᵀ Kᵀ − S_pred` (their diagonals
//! only, since `Q* = diag(|Q̂_ii|)` needs nothing else), its running sums, the NIS scale
//! integrator, and the bounds. Must never: allocate after construction, cost more per step
//! for a longer window, or return a Q outside `[floor_rel, ceil_rel] × Q0`.
//!
//! # `nis_scale`
//! `Q = s · Q(Q0)`. A Q that is too small makes the prediction over-confident and the
//! normalised innovations `NIS = νᵀ S⁻¹ ν` (box rows, m = 3) larger than m on average; too
//! large, smaller. `E[NIS] = m` is the one equation the innovations give reliably, so one
//! scalar is estimated: `r̄ = fading mean of min(NIS/m, 10)` (memory `1/(1 − fading_b)`
//! boxes), `ln s += nis_gain · ln r̄` per box once `window_n` boxes have entered. Every box
//! counts, fused or gated out (a Q too small gets every box rejected: those are exactly the
//! samples that say so); the cap keeps one outlier from moving `s` by more than
//! `nis_gain · ln 10`. Its fixed point does not depend on Q0, only on the structure of Q:
//! a Q0 wrong by any factor inside the bounds converges to the same Q.
//!
//! Samples are stored per reference step (`D / (dt / dt_ref)`), so a window that mixes
//! intervals still estimates one rate, and the Q applied over `dt` is `Q* · dt / dt_ref`.
//!
//! Why the bounds: each sample equals `Q_used + K(εεᵀ − S)Kᵀ`, a rank-one PSD term minus a
//! rank-m one, so single samples are indefinite and the estimator is an integrator in the
//! weakly observable directions; it can run away (notes/ukf.md §3). The warm-up uses Q0
//! until a full window has entered.

use super::config::{AdaptiveQConfig, QMethod, QWeighting};
use super::StateVector;
use super::N_X;

/// A sum kept with Neumaier's compensation, so that a running window sum (added to and
/// subtracted from for ever) does not drift from the sum of what is in the window.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct CompensatedSum {
    sum: f64,
    carry: f64,
}

impl CompensatedSum {
    fn add(&mut self, v: f64) {
        let t = self.sum + v;
        if self.sum.abs() >= v.abs() {
            self.carry += (self.sum - t) + v;
        } else {
            self.carry += (v - t) + self.sum;
        }
        self.sum = t;
    }
    fn value(&self) -> f64 {
        self.sum + self.carry
    }
}

/// What the estimator applies this step and why.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QStatus {
    /// Q per reference step (diagonal; for `nis_scale` the scaled Q0 the configured form is
    /// built from).
    pub q_diag: StateVector,
    /// `nis_scale`: the scale on Q0 (1 otherwise).
    pub scale: f64,
    /// Whether the estimate (rather than Q0) is in use.
    pub adapted: bool,
    /// Axes held at the floor / ceiling.
    pub at_floor: usize,
    pub at_ceiling: usize,
}

/// The window and its sums.
#[derive(Debug, Clone)]
pub struct AdaptiveQ {
    cfg: AdaptiveQConfig,
    q0: StateVector,
    /// Ring buffer of the last `window_n` samples (uniform weighting only).
    ring: Vec<[f64; N_X]>,
    head: usize,
    /// Samples that have entered since the last reset.
    entered: u64,
    sums: [CompensatedSum; N_X],
    /// Fading-memory estimate.
    fading: StateVector,
    /// `b^k` for the fading weight `d_k`.
    b_pow: f64,
    /// Scalar operations on the window (reads, writes, adds of window data), for tests that
    /// show the cost does not depend on the window length.
    ops: u64,
    /// `nis_scale`: ln s, the fading mean of NIS/m, and the boxes seen.
    ln_scale: f64,
    nis_ratio: f64,
    nis_b_pow: f64,
    nis_entered: u64,
}

/// Largest NIS/m one box contributes to the `nis_scale` mean.
const NIS_RATIO_CAP: f64 = 10.0;

impl AdaptiveQ {
    /// `q0` per reference step.
    pub fn new(cfg: AdaptiveQConfig, q0: StateVector) -> Self {
        let len = match cfg.weighting {
            QWeighting::Uniform => cfg.window_n,
            QWeighting::Fading => 0,
        };
        Self {
            cfg,
            q0,
            ring: vec![[0.0; N_X]; len],
            head: 0,
            entered: 0,
            sums: [CompensatedSum::default(); N_X],
            fading: StateVector::zeros(),
            b_pow: 1.0,
            ops: 0,
            ln_scale: 0.0,
            nis_ratio: 1.0,
            nis_b_pow: 1.0,
            nis_entered: 0,
        }
    }

    /// Forget every sample (after a filter reset).
    pub fn reset(&mut self) {
        self.head = 0;
        self.entered = 0;
        self.sums = [CompensatedSum::default(); N_X];
        self.fading = StateVector::zeros();
        self.b_pow = 1.0;
        // The scale is what was learnt about the process, not about this track: it is kept
        // across resets (a blackout must not undo it); its NIS memory restarts.
        self.nis_ratio = 1.0;
        self.nis_b_pow = 1.0;
        self.nis_entered = 0;
    }

    /// The method in use (`None` when adaptation is off).
    pub fn method(&self) -> Option<QMethod> {
        self.cfg.enabled.then_some(self.cfg.method)
    }

    /// `nis_scale`: one box's NIS over `m` rows, fused or gated out.
    pub fn push_nis(&mut self, nis: f64, m: usize) {
        if !(self.cfg.enabled && self.cfg.method == QMethod::NisScale && nis.is_finite() && nis >= 0.0 && m > 0) {
            return;
        }
        let r = (nis / m as f64).min(NIS_RATIO_CAP);
        let b = self.cfg.fading_b;
        self.nis_b_pow *= b;
        let d = (1.0 - b) / (1.0 - self.nis_b_pow);
        self.nis_ratio = self.nis_ratio * (1.0 - d) + r * d;
        self.nis_entered += 1;
        if self.nis_entered >= self.cfg.window_n as u64 {
            let lo = self.cfg.floor_rel.ln();
            let hi = self.cfg.ceil_rel.ln();
            self.ln_scale = (self.ln_scale + self.cfg.nis_gain * self.nis_ratio.max(1e-6).ln()).clamp(lo, hi);
        }
    }

    pub fn q0(&self) -> &StateVector {
        &self.q0
    }

    /// Samples that have entered since the last reset.
    pub fn samples(&self) -> u64 {
        self.entered
    }

    /// Scalar window operations so far.
    pub fn ops(&self) -> u64 {
        self.ops
    }

    /// Adds the diagonal of one sample `D_k`, already divided by `dt / dt_ref`.
    pub fn push(&mut self, d_diag: &StateVector) {
        if !self.cfg.enabled || self.cfg.method != QMethod::Paper || !d_diag.iter().all(|v| v.is_finite()) {
            return;
        }
        match self.cfg.weighting {
            QWeighting::Uniform => {
                let full = self.entered >= self.ring.len() as u64;
                let slot = &mut self.ring[self.head];
                for i in 0..N_X {
                    if full {
                        self.sums[i].add(-slot[i]);
                    }
                    self.sums[i].add(d_diag[i]);
                    slot[i] = d_diag[i];
                }
                // read + subtract (when full), add, write: per axis.
                self.ops += N_X as u64 * if full { 4 } else { 2 };
                self.head = (self.head + 1) % self.ring.len();
            }
            QWeighting::Fading => {
                let b = self.cfg.fading_b;
                self.b_pow *= b;
                // d_k = (1 − b) / (1 − b^{k+1}), k counted from 0.
                let d = (1.0 - b) / (1.0 - self.b_pow);
                self.fading = self.fading * (1.0 - d) + d_diag * d;
                self.ops += 2 * N_X as u64;
            }
        }
        self.entered += 1;
    }

    /// The Q (per reference step) to use now.
    pub fn status(&self) -> QStatus {
        if self.cfg.enabled && self.cfg.method == QMethod::NisScale {
            let scale = self.ln_scale.exp();
            let (lo, hi) = (self.cfg.floor_rel.ln(), self.cfg.ceil_rel.ln());
            let n = N_X;
            return QStatus {
                q_diag: self.q0 * scale,
                scale,
                adapted: self.ln_scale != 0.0,
                at_floor: if self.ln_scale <= lo { n } else { 0 },
                at_ceiling: if self.ln_scale >= hi { n } else { 0 },
            };
        }
        let warm = self.entered >= self.cfg.window_n as u64;
        if !(self.cfg.enabled && warm) {
            return QStatus { q_diag: self.q0, scale: 1.0, adapted: false, at_floor: 0, at_ceiling: 0 };
        }
        let estimate = match self.cfg.weighting {
            QWeighting::Uniform => {
                let n = self.ring.len() as f64;
                StateVector::from_fn(|i, _| self.sums[i].value() / n)
            }
            QWeighting::Fading => self.fading,
        };
        let (mut at_floor, mut at_ceiling) = (0, 0);
        let q_diag = StateVector::from_fn(|i, _| {
            let (lo, hi) = (self.cfg.floor_rel * self.q0[i], self.cfg.ceil_rel * self.q0[i]);
            let q = estimate[i].abs();
            if !(q >= lo) {
                at_floor += 1;
                lo
            } else if q > hi {
                at_ceiling += 1;
                hi
            } else {
                q
            }
        });
        QStatus { q_diag, scale: 1.0, adapted: true, at_floor, at_ceiling }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(n: usize) -> AdaptiveQConfig {
        AdaptiveQConfig { window_n: n, method: QMethod::Paper, floor_rel: 0.01, ceil_rel: 100.0, ..AdaptiveQConfig::default() }
    }

    #[test]
    fn nis_scale_moves_q_towards_nis_equal_to_m_and_stops_there() {
        let q0 = StateVector::repeat(1.0);
        let c = AdaptiveQConfig { window_n: 10, ..AdaptiveQConfig::default() };
        // Innovations 4× too large for S (NIS/m = 4): Q must grow; then NIS/m = 1: it holds.
        let mut a = AdaptiveQ::new(c, q0);
        for _ in 0..100 {
            a.push_nis(12.0, 3);
        }
        let grown = a.status().scale;
        assert!(grown > 5.0 && grown < c.ceil_rel, "{grown}");
        for _ in 0..300 {
            a.push_nis(3.0, 3);
        }
        let settled = a.status().scale;
        for _ in 0..300 {
            a.push_nis(3.0, 3);
        }
        let held = a.status().scale;
        assert!(settled >= grown && (held / settled - 1.0).abs() < 0.02, "{grown} → {settled} → {held}");
        // Too small innovations shrink Q; the floor holds.
        let mut a = AdaptiveQ::new(c, q0);
        for _ in 0..100_000 {
            a.push_nis(0.0, 3);
        }
        let st = a.status();
        assert!((st.scale - c.floor_rel).abs() < 1e-9 * c.floor_rel && st.at_floor == N_X, "{st:?}");
    }

    #[test]
    fn uniform_window_is_the_mean_of_the_last_n_samples() {
        let q0 = StateVector::repeat(1.0);
        let mut a = AdaptiveQ::new(cfg(4), q0);
        let samples = [3.0, -5.0, 7.0, 2.0, 11.0, -13.0];
        for (k, s) in samples.iter().enumerate() {
            assert_eq!(a.status().adapted, k >= 4);
            a.push(&StateVector::repeat(*s));
        }
        let mean: f64 = samples[2..].iter().sum::<f64>() / 4.0;
        let st = a.status();
        assert!(st.adapted);
        assert!((st.q_diag[0] - mean.abs()).abs() < 1e-15);
    }

    #[test]
    fn bounds_hold_and_are_counted() {
        let q0 = StateVector::repeat(1.0);
        let mut a = AdaptiveQ::new(cfg(2), q0);
        let mut d = StateVector::repeat(1.0);
        d[0] = 1e9;
        d[1] = 1e-9;
        d[2] = -0.5;
        a.push(&d);
        a.push(&d);
        let st = a.status();
        assert_eq!((st.q_diag[0], st.q_diag[1], st.q_diag[2]), (100.0, 0.01, 0.5));
        assert_eq!((st.at_floor, st.at_ceiling), (1, 1));
    }

    #[test]
    fn running_sums_do_not_drift() {
        // A huge transient followed by small samples: a naive running sum keeps the
        // transient's rounding error for ever.
        let q0 = StateVector::repeat(1e-6);
        let mut a = AdaptiveQ::new(AdaptiveQConfig { ceil_rel: 1e12, floor_rel: 1e-12, ..cfg(10) }, q0);
        a.push(&StateVector::repeat(1e8));
        for k in 0..1000 {
            a.push(&StateVector::repeat(1e-6 * (1.0 + (k % 3) as f64)));
        }
        let exact: f64 = (990..1000).map(|k| 1e-6 * (1.0 + (k % 3) as f64)).sum::<f64>() / 10.0;
        assert!((a.status().q_diag[0] - exact).abs() < 1e-15 * 1e3, "{} vs {exact}", a.status().q_diag[0]);
    }

    #[test]
    fn fading_memory_tracks_a_step_change() {
        let q0 = StateVector::repeat(1.0);
        let mut a = AdaptiveQ::new(AdaptiveQConfig { weighting: QWeighting::Fading, fading_b: 0.9, ..cfg(5) }, q0);
        for _ in 0..50 {
            a.push(&StateVector::repeat(2.0));
        }
        assert!((a.status().q_diag[0] - 2.0).abs() < 1e-12);
        for _ in 0..200 {
            a.push(&StateVector::repeat(4.0));
        }
        assert!((a.status().q_diag[0] - 4.0).abs() < 1e-6);
    }
}
