//! A deterministic synthetic stream of the paper's geometry, for the estimator's tests, the
//! golden test, `boxtrack bench` and the criterion bench.
//!
//! Owns: a small PRNG and a closed-form scene — a car-sized target driving with varying
//! speed and heading, a multirotor holding a stand-off on the target's left side (the
//! paper's start: drone 5.5 m north of the car, 1 m up, facing it) with roll, pitch and yaw
//! wobble, and the boxes a detector would report (projected corners, edge noise, dropouts,
//! optional outliers). Must never: read a clock or the environment (same seed → same
//! stream, bit for bit). Not the simulator (`sim` owns the product's scenarios).

use nalgebra::{UnitQuaternion, Vector3};

use super::config::{Shape, TargetConfig};
use crate::camera::{BoxPx, Intrinsics};
use crate::geometry::{CameraMount, VehicleState};

/// SplitMix64: tiny, fast, and good enough for test noise.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }
    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = 1.0 - self.uniform();
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

/// The scene and the detector.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SyntheticConfig {
    pub steps: usize,
    pub dt_s: f64,
    /// The target's size; `shape` decides what the detector boxes (the flat side or the
    /// 3-D box's 8 corners).
    pub target: TargetConfig,
    /// Standard deviation of each box edge (px).
    pub edge_noise_px: f64,
    /// Probability that a frame has no box.
    pub dropout_prob: f64,
    /// Every `outlier_every`-th box is shifted by `outlier_shift_px` (0: none).
    pub outlier_every: usize,
    pub outlier_shift_px: f64,
    /// Roll and pitch wobble amplitude (rad).
    pub tilt_amplitude_rad: f64,
    /// Yaw wobble amplitude around facing the target (rad).
    pub yaw_wobble_rad: f64,
    /// Horizontal stand-off from the target centre (m).
    pub standoff_m: f64,
    /// Mean target speed (m/s) and its variation.
    pub speed_mps: f64,
    pub speed_variation_mps: f64,
    pub seed: u64,
}

impl Default for SyntheticConfig {
    fn default() -> Self {
        Self {
            steps: 3000,
            dt_s: 0.02,
            // The paper's flat side, what this stream was written for (the estimator's
            // default target is the box model: a test of it sets `target` to its own).
            target: TargetConfig { shape: super::config::Shape::Flat, ..TargetConfig::default() },
            edge_noise_px: 1.0,
            dropout_prob: 0.05,
            outlier_every: 0,
            outlier_shift_px: 80.0,
            tilt_amplitude_rad: 0.08,
            yaw_wobble_rad: 0.05,
            standoff_m: 5.5,
            speed_mps: 2.0,
            speed_variation_mps: 1.0,
            seed: 1,
        }
    }
}

/// One frame of the stream.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    pub t_s: f64,
    pub vehicle: VehicleState,
    pub bbox: Option<BoxPx>,
    /// Target centre (m, NED).
    pub target_centre_ned_m: Vector3<f64>,
    /// Centre of the target's side that faces the camera (the flat model's point).
    pub visible_side_centre_ned_m: Vector3<f64>,
    pub target_velocity_ned_mps: Vector3<f64>,
    /// NED yaw of the target's length axis (rad).
    pub target_heading_rad: f64,
}

/// Target heading and speed as functions of time (closed form), and their rates.
fn target_heading(t: f64) -> (f64, f64) {
    (std::f64::consts::FRAC_PI_2 + 0.25 * (0.1 * t).sin(), 0.025 * (0.1 * t).cos())
}

fn target_speed(cfg: &SyntheticConfig, t: f64) -> f64 {
    cfg.speed_mps + cfg.speed_variation_mps * (0.3 * t).sin()
}

fn target_velocity(cfg: &SyntheticConfig, t: f64) -> Vector3<f64> {
    let (h, _) = target_heading(t);
    target_speed(cfg, t) * Vector3::new(h.cos(), h.sin(), 0.0)
}

/// The 8 corners (box) or 4 corners of the visible side (flat) in NED, and the visible
/// side's centre.
fn corners(target: &TargetConfig, centre: &Vector3<f64>, heading: f64, camera: &Vector3<f64>) -> ([Vector3<f64>; 8], usize, Vector3<f64>) {
    let along = Vector3::new(heading.cos(), heading.sin(), 0.0);
    let mut across = Vector3::new(-heading.sin(), heading.cos(), 0.0);
    if across.dot(&(camera - centre)) < 0.0 {
        across = -across;
    }
    let down = Vector3::z();
    let (hl, hw, hh) = (0.5 * target.length_m, 0.5 * target.width_m, 0.5 * target.height_m);
    let side = centre + across * hw;
    let mut out = [Vector3::zeros(); 8];
    let sign = |k: usize, bit: usize| if k & bit == 0 { -1.0 } else { 1.0 };
    let n = match target.shape {
        Shape::Box => {
            for (k, c) in out.iter_mut().enumerate() {
                *c = centre + along * (sign(k, 1) * hl) + across * (sign(k, 2) * hw) + down * (sign(k, 4) * hh);
            }
            8
        }
        Shape::Flat => {
            for (k, c) in out.iter_mut().take(4).enumerate() {
                *c = side + along * (sign(k, 1) * hl) + down * (sign(k, 2) * hh);
            }
            4
        }
    };
    (out, n, side)
}

/// Euler angles (roll, pitch, yaw) and their rates → body rates (ZYX).
fn body_rates(euler: (f64, f64, f64), rates: (f64, f64, f64)) -> Vector3<f64> {
    let (phi, theta, _) = euler;
    let (dphi, dtheta, dpsi) = rates;
    Vector3::new(
        dphi - dpsi * theta.sin(),
        dtheta * phi.cos() + dpsi * phi.sin() * theta.cos(),
        -dtheta * phi.sin() + dpsi * phi.cos() * theta.cos(),
    )
}

/// The stream.
pub fn stream(cfg: &SyntheticConfig, intrinsics: &Intrinsics, mount: &CameraMount) -> Vec<Sample> {
    let mut rng = Rng::new(cfg.seed);
    let mut out = Vec::with_capacity(cfg.steps);
    // Target position: integrated with fine midpoint steps (the velocity is closed form).
    let mut p = Vector3::new(0.0, 0.0, -0.5 * cfg.target.height_m);
    let fine = 8;
    for k in 0..cfg.steps {
        let t = k as f64 * cfg.dt_s;
        if k > 0 {
            let h = cfg.dt_s / fine as f64;
            for j in 0..fine {
                p += target_velocity(cfg, t - cfg.dt_s + (j as f64 + 0.5) * h) * h;
            }
        }
        let v_q = target_velocity(cfg, t);
        let (heading, dheading) = target_heading(t);
        // The drone holds a stand-off on the target's left side, with a slow wobble along
        // the ray, and faces the target.
        let left = heading - std::f64::consts::FRAC_PI_2;
        let wob = 0.6 * (0.7 * t).sin();
        let dwob = 0.42 * (0.7 * t).cos();
        let dist = cfg.standoff_m + wob;
        let dir = Vector3::new(left.cos(), left.sin(), 0.0);
        let ddir = Vector3::new(-left.sin(), left.cos(), 0.0) * dheading;
        let alt = Vector3::new(0.0, 0.0, -1.0 + 0.5 * cfg.target.height_m + 0.2 * (0.4 * t).sin());
        let dalt = Vector3::new(0.0, 0.0, 0.08 * (0.4 * t).cos());
        let r = p + dir * dist + alt;
        let v = v_q + dir * dwob + ddir * dist + dalt;
        let yaw = left + std::f64::consts::PI + cfg.yaw_wobble_rad * (0.5 * t).sin();
        let dyaw = dheading + 0.5 * cfg.yaw_wobble_rad * (0.5 * t).cos();
        let roll = cfg.tilt_amplitude_rad * (1.3 * t).sin();
        let droll = 1.3 * cfg.tilt_amplitude_rad * (1.3 * t).cos();
        let pitch = cfg.tilt_amplitude_rad * (0.9 * t + 1.0).sin();
        let dpitch = 0.9 * cfg.tilt_amplitude_rad * (0.9 * t + 1.0).cos();
        let q_nb = UnitQuaternion::from_euler_angles(roll, pitch, yaw);
        let vehicle = VehicleState {
            r_ned_m: r,
            v_ned_mps: v,
            q_nb,
            w_b_radps: body_rates((roll, pitch, yaw), (droll, dpitch, dyaw)),
        };
        let R_nc = q_nb.to_rotation_matrix() * mount.R_bc;
        let r_c = r + q_nb * mount.lever_b_m;
        let (pts, n, side) = corners(&cfg.target, &p, heading, &r_c);
        let mut bbox = project_box(intrinsics, &R_nc.inverse(), &r_c, &pts[..n]);
        if let Some(b) = bbox.as_mut() {
            b.x0 += cfg.edge_noise_px * rng.normal();
            b.x1 += cfg.edge_noise_px * rng.normal();
            b.y0 += cfg.edge_noise_px * rng.normal();
            b.y1 += cfg.edge_noise_px * rng.normal();
            if cfg.outlier_every > 0 && k % cfg.outlier_every == cfg.outlier_every - 1 {
                b.x0 += cfg.outlier_shift_px;
                b.x1 += cfg.outlier_shift_px;
            }
        }
        if rng.uniform() < cfg.dropout_prob || !bbox.is_some_and(|b| b.is_well_formed()) {
            bbox = None;
        }
        out.push(Sample {
            t_s: t,
            vehicle,
            bbox,
            target_centre_ned_m: p,
            visible_side_centre_ned_m: side,
            target_velocity_ned_mps: v_q,
            target_heading_rad: heading,
        });
    }
    out
}

/// Steps run before timing in the benches, so that a window of 1500 is full and adaptive Q
/// is active in every timed step.
pub const BENCH_WARMUP_STEPS: usize = 2000;

/// The benches' stream: the paper's geometry with a box in every frame (each step is a
/// predict, a full six-row update and an adaptive-Q sample), with tilt so the level
/// mapping runs.
pub fn bench_stream(steps: usize, intrinsics: &Intrinsics, mount: &CameraMount) -> Vec<Sample> {
    // The target the default estimator is told about (its box model).
    let cfg = SyntheticConfig { steps, dropout_prob: 0.0, target: super::EstimatorConfig::default().target, ..SyntheticConfig::default() };
    stream(&cfg, intrinsics, mount)
}

/// The benches' estimator configuration: the defaults, with adaptive Q on or off
/// and a window of `window_n`.
pub fn bench_config(adaptive_q: bool, window_n: usize) -> super::EstimatorConfig {
    let mut cfg = super::EstimatorConfig::default();
    cfg.adaptive_q.enabled = adaptive_q;
    cfg.adaptive_q.window_n = window_n;
    cfg
}

/// The bounding box of points projected into a camera (`None` if any is behind it).
pub fn project_box(
    intrinsics: &Intrinsics,
    R_cn: &nalgebra::Rotation3<f64>,
    r_c_ned_m: &Vector3<f64>,
    points_ned_m: &[Vector3<f64>],
) -> Option<BoxPx> {
    let mut b = BoxPx { x0: f64::MAX, y0: f64::MAX, x1: f64::MIN, y1: f64::MIN };
    for p in points_ned_m {
        let (u, v) = intrinsics.project(&(R_cn * (p - r_c_ned_m)))?;
        b.x0 = b.x0.min(u);
        b.x1 = b.x1.max(u);
        b.y0 = b.y0.min(v);
        b.y1 = b.y1.max(v);
    }
    b.is_well_formed().then_some(b)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_stream_and_boxes_stay_in_view() {
        let cfg = SyntheticConfig { steps: 500, ..SyntheticConfig::default() };
        let k = Intrinsics::default();
        let a = stream(&cfg, &k, &CameraMount::default());
        let b = stream(&cfg, &k, &CameraMount::default());
        assert_eq!(a, b);
        let boxes: Vec<_> = a.iter().filter_map(|s| s.bbox).collect();
        assert!(boxes.len() > 400, "{}", boxes.len());
        for bx in boxes {
            assert!(bx.x0 > 0.0 && bx.x1 < 640.0 && bx.y0 > 0.0 && bx.y1 < 480.0, "{bx:?}");
        }
    }

    #[test]
    fn normal_has_unit_variance() {
        let mut r = Rng::new(7);
        let n = 20000;
        let xs: Vec<f64> = (0..n).map(|_| r.normal()).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.03 && (var - 1.0).abs() < 0.05, "{mean} {var}");
    }
}
