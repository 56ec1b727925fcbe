//! The detector's noise, estimated online from the boxes themselves.
//!
//! Owns: the estimate of the box-edge noise σ_e (px) and the last two box centres it is
//! computed from. Must never: look at the filter's innovations or state. That separation
//! is the point (Mehra 1970): excess innovation that is white is measurement noise, excess
//! that is correlated over time is model error, and only the Q adaptation may explain the
//! latter. An R estimated from the innovations absorbs a lagging model as "noise" and a Q
//! estimated from them absorbs noise as "motion" (the 3-px velocity failure of NIS-scaled Q
//! alone); a difference-based estimate sees the white part only.
//!
//! # The estimator
//! A difference-based variance estimate (Rice 1984; Gasser, Sroka & Jennen-Steinmetz 1986),
//! in the form a filter needs: the second divided difference of the box centre over three
//! consecutive boxes at `t0 < t1 < t2` (`h1 = t1 − t0`, `h2 = t2 − t1`),
//! `D = (x2 − x1)/h2 − (x1 − x0)/h1`, has for white noise of variance σ_c² on `x` the
//! variance `σ_c² (1/h1² + (1/h1 + 1/h2)² + 1/h2²)`, whatever the spacing; the smooth
//! motion of the target contributes only its acceleration × h (0.15 px at 30 Hz for 3 m/s²
//! of relative acceleration at 5.5 m, against σ_c = 0.35 px at the smallest noise measured).
//! The centres are rays in NED, re-projected into the middle box's estimator frame, so any
//! rotation of the camera between the three captures (yaw of the level frame, the gimbal)
//! cancels exactly. A box centre is the mean of two edges, `σ_c² = σ_e² / 2`.
//!
//! The update is a clipped running mean of the samples `y = 2 D² / c`: weight
//! `1 / (prior_samples + n)` (the configured σ_e counts as `prior_samples` samples), never
//! below `1 / memory_samples` (a fading memory for a detector whose noise changes with the
//! range and the light), each sample clipped at `clip_sigma²` times the current estimate and
//! the clipping's bias divided out (an outlier box — a partial occlusion, a wrong detection —
//! moves the estimate by at most `clip_sigma²/memory_samples` of itself).

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use crate::config::{ConfigError, ConfigErrors, Validate};

/// `[estimator.adaptive_r]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdaptiveRConfig {
    pub enabled: bool,
    /// How many samples the configured `edge_noise_px` counts for at the start.
    pub prior_samples: f64,
    /// The fading memory (samples; two per box): 300 is ≈ 5 s of boxes at 30 Hz.
    pub memory_samples: f64,
    /// A triple of boxes is used only when both intervals are at most this (s): across a gap
    /// the target's acceleration is no longer negligible.
    pub max_gap_s: f64,
    /// Least σ_e the filter is given (px): what the model gets wrong even with a perfect
    /// detector (the box model is not the car, the pose is not exact).
    pub floor_px: f64,
    /// Samples are clipped at `clip_sigma²` × the current variance.
    pub clip_sigma: f64,
}

impl Default for AdaptiveRConfig {
    fn default() -> Self {
        Self { enabled: true, prior_samples: 20.0, memory_samples: 300.0, max_gap_s: 0.1, floor_px: 0.3, clip_sigma: 3.0 }
    }
}

impl Validate for AdaptiveRConfig {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        errors.check(ConfigError::in_range(key, "prior_samples", self.prior_samples, 1.0, 1e6));
        errors.check(ConfigError::in_range(key, "memory_samples", self.memory_samples, 2.0, 1e7));
        errors.check(ConfigError::positive(key, "max_gap_s", self.max_gap_s));
        errors.check(ConfigError::non_negative(key, "floor_px", self.floor_px));
        errors.check(ConfigError::in_range(key, "clip_sigma", self.clip_sigma, 1.5, 100.0));
    }
}

/// One box centre as a ray: capture time and direction in NED (unnormalised).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Centre {
    t_s: f64,
    ray_ned: Vector3<f64>,
}

/// The online estimate of the box-edge noise.
#[derive(Debug, Clone, Copy)]
pub struct EdgeNoise {
    cfg: AdaptiveRConfig,
    /// Estimated σ_e² (px²).
    var_px2: f64,
    /// Samples taken in so far (for the prior's weight).
    samples: u64,
    /// The last two centres, oldest first.
    last: [Option<Centre>; 2],
    /// `E[min(y, c²)] / σ²` for `y ~ σ² χ²(1)`: the clipping's bias.
    clip_mean: f64,
}

impl EdgeNoise {
    pub fn new(cfg: AdaptiveRConfig, prior_px: f64) -> Self {
        Self { cfg, var_px2: prior_px * prior_px, samples: 0, last: [None, None], clip_mean: clipped_chi2_1_mean(cfg.clip_sigma) }
    }

    /// The σ_e (px) the filter should use: the estimate, not below the floor; the prior when
    /// adaptation is off.
    pub fn sigma_px(&self) -> f64 {
        if self.cfg.enabled { self.var_px2.sqrt().max(self.cfg.floor_px) } else { self.var_px2.sqrt() }
    }

    /// Samples taken in so far.
    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// Forget the last centres (the next box may be another target), keep the estimate: the
    /// noise belongs to the detector, not to the track.
    pub fn break_sequence(&mut self) {
        self.last = [None, None];
    }

    /// Take in a box centre: `x1, x2` (normalised, estimator frame `e`), `R_ne` at its
    /// capture, `fx, fy` (px). Non-finite input breaks the sequence and changes nothing.
    pub fn push(&mut self, t_s: f64, x1: f64, x2: f64, R_ne: &Matrix3<f64>, fx: f64, fy: f64) {
        if !self.cfg.enabled {
            return;
        }
        let c = Centre { t_s, ray_ned: R_ne * Vector3::new(x1, x2, 1.0) };
        if !(t_s.is_finite() && c.ray_ned.iter().all(|v| v.is_finite())) {
            self.break_sequence();
            return;
        }
        if let [Some(a), Some(b)] = self.last {
            if let Some(ys) = second_difference_samples(&a, &b, &c, R_ne, fx, fy, self.cfg.max_gap_s) {
                for y in ys {
                    self.take(y);
                }
            }
        }
        // A centre not after the last one starts a new sequence.
        self.last = match self.last[1] {
            Some(b) if t_s > b.t_s => [Some(b), Some(c)],
            _ => [None, Some(c)],
        };
    }

    /// One sample of σ_e² (px²), clipped.
    fn take(&mut self, y_px2: f64) {
        let w = (1.0 / (self.cfg.prior_samples + self.samples as f64)).max(1.0 / self.cfg.memory_samples);
        let clip = self.cfg.clip_sigma * self.cfg.clip_sigma * self.var_px2;
        let y = y_px2.min(clip) / self.clip_mean;
        self.var_px2 += w * (y - self.var_px2);
        self.samples += 1;
    }
}

/// The two samples of σ_e² (px²) that three centres give (u and v), or `None` when the
/// spacing is out of bounds or the geometry degenerate. The differences are taken in one
/// frame for all three rays, `R_ne` (the newest capture's): rotation cancels in the rays.
fn second_difference_samples(a: &Centre, b: &Centre, c: &Centre, R_ne: &Matrix3<f64>, fx: f64, fy: f64, max_gap_s: f64) -> Option<[f64; 2]> {
    let (h1, h2) = (b.t_s - a.t_s, c.t_s - b.t_s);
    if !(h1 > 0.0 && h2 > 0.0 && h1 <= max_gap_s && h2 <= max_gap_s) {
        return None;
    }
    let R_en = R_ne.transpose();
    let project = |r: &Vector3<f64>| -> Option<(f64, f64)> {
        let p = R_en * r;
        (p.z > 1e-6).then(|| (fx * p.x / p.z, fy * p.y / p.z))
    };
    let (pa, pb, pc) = (project(&a.ray_ned)?, project(&b.ray_ned)?, project(&c.ray_ned)?);
    let coef = 1.0 / (h1 * h1) + (1.0 / h1 + 1.0 / h2).powi(2) + 1.0 / (h2 * h2);
    let d = |x0: f64, x1: f64, x2: f64| (x2 - x1) / h2 - (x1 - x0) / h1;
    let du = d(pa.0, pb.0, pc.0);
    let dv = d(pa.1, pb.1, pc.1);
    // σ_c² = D²/coef and σ_e² = 2 σ_c².
    Some([2.0 * du * du / coef, 2.0 * dv * dv / coef])
}

/// `E[min(X², c²)]` for `X ~ N(0, 1)`: `2∫₀ᶜ x² φ(x) dx + c² (1 − 2∫₀ᶜ φ(x) dx)`, by
/// composite Simpson over 2000 intervals (error ≈ 1e-12; computed once per estimator).
fn clipped_chi2_1_mean(c: f64) -> f64 {
    const N: usize = 2000;
    let phi = |x: f64| (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt();
    let h = c / N as f64;
    let (mut m2, mut m0) = (0.0, 0.0);
    for i in 0..=N {
        let x = i as f64 * h;
        let w = if i == 0 || i == N { 1.0 } else if i % 2 == 1 { 4.0 } else { 2.0 };
        m2 += w * x * x * phi(x);
        m0 += w * phi(x);
    }
    let (m2, m0) = (m2 * h / 3.0, m0 * h / 3.0);
    2.0 * m2 + c * c * (1.0 - 2.0 * m0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::rng::Rng;

    /// A box centre moving smoothly across the image, seen by a camera that yaws back and
    /// forth, with white edge noise σ_e, at 30 Hz with dropped frames.
    fn run(sigma_e_px: f64, prior_px: f64, boxes: usize, seed: u64) -> EdgeNoise {
        let mut est = EdgeNoise::new(AdaptiveRConfig::default(), prior_px);
        let mut rng = Rng::new(seed, 0);
        let f = 600.0;
        for k in 0..boxes {
            let t = k as f64 / 30.0;
            if rng.uniform() < 0.1 {
                continue;
            }
            // The target's direction in NED (north-east plane, slowly turning), and the
            // camera's yaw oscillating ±0.3 rad at 0.5 Hz.
            let bearing = 0.2 * (0.3 * t).sin();
            let yaw = 0.3 * (std::f64::consts::PI * t).sin();
            let R_ne = *nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), yaw).matrix()
                * *crate::geometry::R_bc_forward().matrix();
            let ray_ned = Vector3::new(bearing.cos(), bearing.sin(), 0.1);
            let p = R_ne.transpose() * ray_ned;
            let (mut u, mut v) = (f * p.x / p.z, f * p.y / p.z);
            // Centre noise: the mean of two edges.
            u += 0.5 * (rng.gaussian(sigma_e_px) + rng.gaussian(sigma_e_px));
            v += 0.5 * (rng.gaussian(sigma_e_px) + rng.gaussian(sigma_e_px));
            est.push(t, u / f, v / f, &R_ne, f, f);
        }
        est
    }

    #[test]
    fn converges_to_the_detector_noise_within_ten_percent_from_a_wrong_prior() {
        for (truth, prior) in [(0.5, 2.0), (1.0, 2.0), (2.0, 2.0), (5.0, 2.0), (8.0, 2.0), (3.0, 8.0)] {
            for seed in 1..=3 {
                // 30 s of boxes (≈ 1600 samples, five memories).
                let est = run(truth, prior, 900, seed);
                let s = est.var_px2.sqrt();
                assert!((s / truth - 1.0).abs() < 0.10, "truth {truth} prior {prior} seed {seed}: {s:.3}");
            }
        }
    }

    #[test]
    fn moves_most_of_the_way_within_seconds() {
        // 2 px told, 8 px true: clipping at 3σ lets it grow ×1.4 per early sample, so within
        // 3 s of boxes it is within 25 %.
        let est = run(8.0, 2.0, 90, 7);
        assert!(est.var_px2.sqrt() > 6.0, "{}", est.var_px2.sqrt());
        // 2 px told, 0.5 px true: the prior's 20 samples fade as a running mean, then by the
        // fading memory: within 10 s it is within 30 %.
        let est = run(0.5, 2.0, 300, 7);
        assert!(est.var_px2.sqrt() < 0.65, "{}", est.var_px2.sqrt());
    }

    #[test]
    fn an_outlier_box_moves_the_estimate_by_little() {
        let mut est = run(2.0, 2.0, 600, 3);
        let before = est.var_px2;
        let R = *crate::geometry::R_bc_forward().matrix();
        // Three centres, the middle one 200 px off.
        for (k, u) in [0.0, 200.0, 0.0].iter().enumerate() {
            est.push(100.0 + k as f64 / 30.0, u / 600.0, 0.0, &R, 600.0, 600.0);
        }
        assert!(est.var_px2 < before * 1.1, "{before} → {}", est.var_px2);
    }

    #[test]
    fn gaps_rotation_and_disabled_use_no_samples() {
        let R = *crate::geometry::R_bc_forward().matrix();
        let mut est = EdgeNoise::new(AdaptiveRConfig::default(), 2.0);
        for k in 0..10 {
            est.push(k as f64 * 0.5, 0.01 * k as f64, 0.0, &R, 600.0, 600.0);
        }
        assert_eq!(est.samples(), 0, "half-second gaps are not differences of noise");
        let mut off = EdgeNoise::new(AdaptiveRConfig { enabled: false, ..AdaptiveRConfig::default() }, 2.0);
        for k in 0..10 {
            off.push(k as f64 / 30.0, 0.3 * (k % 2) as f64, 0.0, &R, 600.0, 600.0);
        }
        assert_eq!((off.samples(), off.sigma_px()), (0, 2.0));
        // A camera turning at 1 rad/s with a fixed target: no noise, nothing measured.
        let mut turn = EdgeNoise::new(AdaptiveRConfig { floor_px: 0.0, ..AdaptiveRConfig::default() }, 2.0);
        for k in 0..1500 {
            let t = k as f64 / 30.0;
            let R_ne = *nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), 0.3 * (3.0 * t).sin()).matrix() * R;
            let p = R_ne.transpose() * Vector3::new(1.0, 0.1, 0.05);
            turn.push(t, p.x / p.z, p.y / p.z, &R_ne, 600.0, 600.0);
        }
        assert!(turn.sigma_px() < 0.1, "{}", turn.sigma_px());
    }

    #[test]
    fn the_clipping_bias_is_the_normal_integral() {
        // E[min(X², 9)] for X ~ N(0,1) = 0.99501 (numerically).
        assert!((clipped_chi2_1_mean(3.0) - 0.995_01).abs() < 1e-4, "{}", clipped_chi2_1_mean(3.0));
        assert!((clipped_chi2_1_mean(50.0) - 1.0).abs() < 1e-9);
    }
}
