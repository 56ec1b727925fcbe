//! The world the camera sees: the target as a box on the ground, its projection through the
//! real camera, and a detector model that turns the projection into what a detector reports.
//!
//! Owns: the target's geometry, the noise-free box, the detector's noise, dropouts,
//! occlusions and field-of-view clipping. Must never: read the estimator's state (the truth
//! and the detections do not depend on what the filter believes).
//!
//! # Detector model
//! 1. The target is a box `length × width × height` standing on the ground, its long axis
//!    along its heading. Its 8 corners go through the *real* camera at the vehicle's attitude
//!    at capture time (the vehicle's tilt tilts the camera).
//! 2. If any corner is not in front of the camera (depth below `NEAR_M`), there is no
//!    detection. Otherwise the true box is the bounding box of the 8 projected corners.
//! 3. Each of the four edges gets independent Gaussian noise `edge_noise_px` (σ, px).
//! 4. The noisy box is clipped to the image, as a detector reports a target partly outside
//!    the frame. If nothing is inside, or the visible part of the true box is less than
//!    `min_visible_fraction` of it, or the clipped box is narrower than `min_size_px`, there is
//!    no detection.
//! 5. Occlusions (a list of `[start_s, duration_s]` and/or a random process) and random
//!    dropouts (probability `dropout` per frame) remove the detection.
//!
//! Random numbers come from separate streams (edge noise, dropout, occlusion), and every
//! frame draws the same amount from each whether or not the target is seen, so two runs on
//! one seed see the same noise even when the vehicle flies differently.

use nalgebra::{Rotation3, Vector3};
use serde::{Deserialize, Serialize};

use crate::camera::{BoxPx, Intrinsics};
use crate::config::{ConfigError, ConfigErrors, Validate};
use crate::geometry::{CameraMount, VehicleState};
use crate::sim::rng::Rng;
use crate::sim::trajectory::TargetState;

/// Corners closer than this along the optical axis count as not in front (m).
pub const NEAR_M: f64 = 0.1;

/// The target box's size (m).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoxSize {
    /// Along the heading.
    pub length_m: f64,
    /// Across the heading.
    pub width_m: f64,
    /// Vertical.
    pub height_m: f64,
}

impl Validate for BoxSize {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        errors.check(ConfigError::positive(key, "length_m", self.length_m));
        errors.check(ConfigError::positive(key, "width_m", self.width_m));
        errors.check(ConfigError::positive(key, "height_m", self.height_m));
    }
}

/// The target in 3-D: its centre and its 8 corners in NED.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetBody {
    /// Geometric centre of the box in NED (m).
    pub centre_ned_m: Vector3<f64>,
    /// Velocity in NED (m/s); the target stays on the ground, so `D` is 0.
    pub v_ned_mps: Vector3<f64>,
    pub heading_rad: f64,
    pub corners_ned_m: [Vector3<f64>; 8],
}

impl TargetBody {
    /// The box standing on the ground plane `D = ground_d_m` at the target's state.
    pub fn new(state: &TargetState, size: &BoxSize, ground_d_m: f64) -> Self {
        let centre = Vector3::new(state.r_ne_m.x, state.r_ne_m.y, ground_d_m - 0.5 * size.height_m);
        let (s, c) = state.heading_rad.sin_cos();
        let fwd = Vector3::new(c, s, 0.0) * (0.5 * size.length_m);
        let right = Vector3::new(-s, c, 0.0) * (0.5 * size.width_m);
        let up = Vector3::new(0.0, 0.0, -0.5 * size.height_m);
        let mut corners = [Vector3::zeros(); 8];
        for (i, corner) in corners.iter_mut().enumerate() {
            let sx = if i & 1 == 0 { 1.0 } else { -1.0 };
            let sy = if i & 2 == 0 { 1.0 } else { -1.0 };
            let sz = if i & 4 == 0 { 1.0 } else { -1.0 };
            *corner = centre + sx * fwd + sy * right + sz * up;
        }
        Self {
            centre_ned_m: centre,
            v_ned_mps: Vector3::new(state.v_ne_mps.x, state.v_ne_mps.y, 0.0),
            heading_rad: state.heading_rad,
            corners_ned_m: corners,
        }
    }
}

/// The real camera at an instant: where it is and how it is turned.
#[derive(Debug, Clone, Copy)]
pub struct CameraPose {
    pub r_c_ned_m: Vector3<f64>,
    /// Camera → NED.
    pub R_nc: Rotation3<f64>,
}

impl CameraPose {
    pub fn of(vehicle: &VehicleState, mount: &CameraMount) -> Self {
        let R_nb = vehicle.q_nb.to_rotation_matrix();
        Self { r_c_ned_m: vehicle.r_ned_m + R_nb * mount.lever_b_m, R_nc: R_nb * mount.R_bc }
    }

    /// A NED point in camera axes (m).
    pub fn to_camera(&self, p_ned_m: &Vector3<f64>) -> Vector3<f64> {
        self.R_nc.inverse() * (p_ned_m - self.r_c_ned_m)
    }
}

/// The noise-free bounding box of the target's projected corners, unclipped; `None` if a
/// corner is not in front of the camera.
pub fn true_box(target: &TargetBody, cam: &CameraPose, k: &Intrinsics) -> Option<BoxPx> {
    let mut b = BoxPx { x0: f64::INFINITY, y0: f64::INFINITY, x1: f64::NEG_INFINITY, y1: f64::NEG_INFINITY };
    for corner in &target.corners_ned_m {
        let p = cam.to_camera(corner);
        if p.z < NEAR_M {
            return None;
        }
        let (u, v) = k.project(&p)?;
        b = BoxPx { x0: b.x0.min(u), y0: b.y0.min(v), x1: b.x1.max(u), y1: b.y1.max(v) };
    }
    Some(b)
}

/// A burst occlusion process: after `start_s`, blackouts of a random length in
/// `duration_s = [min, max]` separated by gaps of a random length in `gap_s = [min, max]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RandomOcclusions {
    pub start_s: f64,
    pub gap_s: [f64; 2],
    pub duration_s: [f64; 2],
}

/// The detector model (`[detector]` in a scenario).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DetectorConfig {
    /// σ of the independent Gaussian noise on each box edge (px).
    pub edge_noise_px: f64,
    /// Probability that a frame's detection is lost at random.
    #[serde(default)]
    pub dropout: f64,
    /// Occlusions as `[start_s, duration_s]` pairs.
    #[serde(default)]
    pub occlusions: Vec<[f64; 2]>,
    /// A random burst-occlusion process, in addition to `occlusions`.
    #[serde(default)]
    pub random_occlusions: Option<RandomOcclusions>,
    /// Smallest visible fraction of the true box's area for a detection.
    #[serde(default = "default_min_visible_fraction")]
    pub min_visible_fraction: f64,
    /// Smallest width or height of a reported box (px).
    #[serde(default = "default_min_size_px")]
    pub min_size_px: f64,
}

fn default_min_visible_fraction() -> f64 {
    0.3
}
fn default_min_size_px() -> f64 {
    4.0
}

impl Validate for DetectorConfig {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        errors.check(ConfigError::non_negative(key, "edge_noise_px", self.edge_noise_px));
        errors.check(ConfigError::in_range(key, "dropout", self.dropout, 0.0, 1.0));
        for (i, o) in self.occlusions.iter().enumerate() {
            errors.check(ConfigError::non_negative(key, &format!("occlusions[{i}][0]"), o[0]));
            errors.check(ConfigError::positive(key, &format!("occlusions[{i}][1]"), o[1]));
        }
        if let Some(r) = &self.random_occlusions {
            let k = ConfigError::key(key, "random_occlusions");
            errors.check(ConfigError::non_negative(&k, "start_s", r.start_s));
            for (name, range) in [("gap_s", r.gap_s), ("duration_s", r.duration_s)] {
                if !(range[0].is_finite() && range[0] > 0.0 && range[1] >= range[0] && range[1].is_finite()) {
                    errors.push(ConfigError::new(
                        ConfigError::key(&k, name),
                        format!("must be [min, max] with 0 < min ≤ max, got {range:?}"),
                    ));
                }
            }
        }
        errors.check(ConfigError::in_range(key, "min_visible_fraction", self.min_visible_fraction, 0.0, 1.0));
        errors.check(ConfigError::non_negative(key, "min_size_px", self.min_size_px));
    }
}

/// Why a frame has no box (or that it has one).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    Detected,
    /// A corner is not in front of the camera.
    Behind,
    /// Nothing (or too little) of the box is inside the image, or what is inside is smaller
    /// than the detector reports (`min_size_px`).
    OutOfView,
    Occluded,
    Dropout,
    /// In view and large enough, but the edge noise made the box smaller than `min_size_px`:
    /// the detector missed it, as it misses a dropout.
    Missed,
}

impl Outcome {
    pub fn as_str(self) -> &'static str {
        match self {
            Outcome::Detected => "detected",
            Outcome::Behind => "behind",
            Outcome::OutOfView => "out_of_view",
            Outcome::Occluded => "occluded",
            Outcome::Dropout => "dropout",
            Outcome::Missed => "missed",
        }
    }
}

/// One camera frame's result.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    /// The noise-free, unclipped box (None if not in front).
    pub true_box: Option<BoxPx>,
    /// What the detector reports.
    pub bbox: Option<BoxPx>,
    pub outcome: Outcome,
}

/// The detector: turns the true box into reports.
#[derive(Debug, Clone)]
pub struct Detector {
    cfg: DetectorConfig,
    intrinsics: Intrinsics,
    noise: Rng,
    dropout: Rng,
    /// All occlusion intervals `[start, end)` (s), sorted.
    occlusions: Vec<(f64, f64)>,
}

/// Streams of the detector's random numbers (see the module doc).
const STREAM_EDGE_NOISE: u64 = 1;
const STREAM_DROPOUT: u64 = 2;
const STREAM_OCCLUSION: u64 = 3;

impl Detector {
    /// A detector for a run of `duration_s` on `seed`. `cfg` must have been validated.
    pub fn new(cfg: DetectorConfig, intrinsics: Intrinsics, seed: u64, duration_s: f64) -> Self {
        let mut occlusions: Vec<(f64, f64)> = cfg.occlusions.iter().map(|o| (o[0], o[0] + o[1])).collect();
        if let Some(r) = &cfg.random_occlusions {
            let mut rng = Rng::new(seed, STREAM_OCCLUSION);
            let mut t = r.start_s;
            while t < duration_s {
                let d = rng.uniform_in(r.duration_s[0], r.duration_s[1]);
                occlusions.push((t, t + d));
                t += d + rng.uniform_in(r.gap_s[0], r.gap_s[1]);
            }
        }
        occlusions.sort_by(|a, b| a.0.total_cmp(&b.0));
        Self { cfg, intrinsics, noise: Rng::new(seed, STREAM_EDGE_NOISE), dropout: Rng::new(seed, STREAM_DROPOUT), occlusions }
    }

    /// The occlusion intervals `[start, end)` of this run (s).
    pub fn occlusions(&self) -> &[(f64, f64)] {
        &self.occlusions
    }

    pub fn is_occluded(&self, t_s: f64) -> bool {
        self.occlusions.iter().any(|&(a, b)| t_s >= a && t_s < b)
    }

    /// The detector's result for the frame captured at `t_s`.
    pub fn detect(&mut self, t_s: f64, target: &TargetBody, cam: &CameraPose) -> Detection {
        // Draw this frame's random numbers first, whatever happens below.
        let n = [
            self.noise.gaussian(self.cfg.edge_noise_px),
            self.noise.gaussian(self.cfg.edge_noise_px),
            self.noise.gaussian(self.cfg.edge_noise_px),
            self.noise.gaussian(self.cfg.edge_noise_px),
        ];
        let dropped = self.dropout.bernoulli(self.cfg.dropout);
        let k = &self.intrinsics;
        let (w, h) = (k.width_px as f64, k.height_px as f64);
        let Some(tb) = true_box(target, cam, k) else {
            return Detection { true_box: None, bbox: None, outcome: Outcome::Behind };
        };
        let result = |bbox, outcome| Detection { true_box: Some(tb), bbox, outcome };
        let in_image = tb.clipped(w, h);
        let visible = in_image.map_or(0.0, |c| c.area_px2() / tb.area_px2());
        let large_enough = |b: &BoxPx| b.width_px().min(b.height_px()) >= self.cfg.min_size_px;
        if visible < self.cfg.min_visible_fraction.max(1e-12) || !in_image.is_some_and(|c| large_enough(&c)) {
            return result(None, Outcome::OutOfView);
        }
        let noisy = BoxPx { x0: tb.x0 + n[0], y0: tb.y0 + n[1], x1: tb.x1 + n[2], y1: tb.y1 + n[3] };
        let Some(b) = noisy.clipped(w, h).filter(large_enough) else {
            return result(None, Outcome::Missed);
        };
        if self.is_occluded(t_s) {
            return result(None, Outcome::Occluded);
        }
        if dropped {
            return result(None, Outcome::Dropout);
        }
        result(Some(b), Outcome::Detected)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::CameraMount;
    use nalgebra::{UnitQuaternion, Vector2};
    use std::f64::consts::{FRAC_PI_2, PI};

    fn car() -> BoxSize {
        BoxSize { length_m: 4.6, width_m: 1.8, height_m: 1.5 }
    }

    fn target_east_at_origin() -> TargetBody {
        let s = TargetState { r_ne_m: Vector2::zeros(), v_ne_mps: Vector2::new(0.0, 1.0), heading_rad: FRAC_PI_2 };
        TargetBody::new(&s, &car(), 0.0)
    }

    fn vehicle(n: f64, yaw: f64, pitch: f64) -> VehicleState {
        VehicleState {
            r_ned_m: Vector3::new(n, 0.0, -1.0),
            v_ned_mps: Vector3::zeros(),
            q_nb: UnitQuaternion::from_euler_angles(0.0, pitch, yaw),
            w_b_radps: Vector3::zeros(),
        }
    }

    fn cfg(noise: f64) -> DetectorConfig {
        DetectorConfig {
            edge_noise_px: noise,
            dropout: 0.0,
            occlusions: vec![],
            random_occlusions: None,
            min_visible_fraction: 0.3,
            min_size_px: 4.0,
        }
    }

    #[test]
    fn box_corners_span_the_size_and_stand_on_the_ground() {
        let t = target_east_at_origin();
        let min_d = t.corners_ned_m.iter().map(|c| c.z).fold(f64::INFINITY, f64::min);
        let max_d = t.corners_ned_m.iter().map(|c| c.z).fold(f64::NEG_INFINITY, f64::max);
        let max_e = t.corners_ned_m.iter().map(|c| c.y).fold(f64::NEG_INFINITY, f64::max);
        let max_n = t.corners_ned_m.iter().map(|c| c.x).fold(f64::NEG_INFINITY, f64::max);
        assert!((max_d - 0.0).abs() < 1e-12 && (min_d + 1.5).abs() < 1e-12);
        assert!((max_e - 2.3).abs() < 1e-12, "long axis along the heading (east)");
        assert!((max_n - 0.9).abs() < 1e-12);
    }

    /// The paper's start: the drone 5.5 m north, facing south, sees the car's left side
    /// centred horizontally, as wide as the side (plus perspective of the near face).
    #[test]
    fn side_view_box_is_centred_and_sized_by_the_near_face() {
        let k = Intrinsics::default();
        let cam = CameraPose::of(&vehicle(5.5, PI, 0.0), &CameraMount::default());
        let b = true_box(&target_east_at_origin(), &cam, &k).unwrap();
        assert!((b.centre_u() - k.cu).abs() < 1e-9);
        // Near face at 5.5 − 0.9 = 4.6 m: width = fx · 4.6 / 4.6.
        assert!((b.width_px() - k.fx * 4.6 / 4.6).abs() < 1e-9, "{}", b.width_px());
        // The camera is 1 m up; the roof at 1.5 m and the ground: bottom edge from the near face.
        assert!((b.y1 - (k.cv + k.fy * 1.0 / 4.6)).abs() < 1e-9);
    }

    /// Pitching the vehicle nose down moves the target up in the image.
    #[test]
    fn vehicle_tilt_tilts_the_camera() {
        let k = Intrinsics::default();
        let level = true_box(&target_east_at_origin(), &CameraPose::of(&vehicle(5.5, PI, 0.0), &CameraMount::default()), &k).unwrap();
        let nose_down =
            true_box(&target_east_at_origin(), &CameraPose::of(&vehicle(5.5, PI, -0.2), &CameraMount::default()), &k).unwrap();
        assert!(nose_down.centre_v() < level.centre_v() - 50.0, "{} vs {}", nose_down.centre_v(), level.centre_v());
    }

    #[test]
    fn behind_and_out_of_view_give_no_box() {
        let k = Intrinsics::default();
        let mut d = Detector::new(cfg(0.0), k, 1, 10.0);
        let t = target_east_at_origin();
        // Facing north, away from the car.
        let away = d.detect(0.0, &t, &CameraPose::of(&vehicle(5.5, 0.0, 0.0), &CameraMount::default()));
        assert_eq!(away.outcome, Outcome::Behind);
        // Facing west: the car is 90° to the left, outside the 80° field of view.
        let side = d.detect(0.0, &t, &CameraPose::of(&vehicle(5.5, -FRAC_PI_2 + 0.3, 0.0), &CameraMount::default()));
        assert!(matches!(side.outcome, Outcome::OutOfView | Outcome::Behind), "{side:?}");
    }

    #[test]
    fn partly_outside_box_is_clipped_to_the_image() {
        let k = Intrinsics::default();
        let mut d = Detector::new(cfg(0.0), k, 1, 10.0);
        // Turn so the car's box spills over the right edge.
        let det = d.detect(0.0, &target_east_at_origin(), &CameraPose::of(&vehicle(5.5, PI - 0.5, 0.0), &CameraMount::default()));
        let tb = det.true_box.unwrap();
        assert!(tb.x1 > 640.0);
        assert_eq!(det.outcome, Outcome::Detected);
        let b = det.bbox.unwrap();
        assert_eq!(b.x1, 640.0);
        assert!((b.x0 - tb.x0).abs() < 1e-9);
    }

    #[test]
    fn edge_noise_has_the_configured_sigma_and_is_seeded() {
        let k = Intrinsics::default();
        let cam = CameraPose::of(&vehicle(5.5, PI, 0.0), &CameraMount::default());
        let t = target_east_at_origin();
        let mut d = Detector::new(cfg(2.0), k, 9, 10.0);
        let mut d2 = Detector::new(cfg(2.0), k, 9, 10.0);
        let tb = true_box(&t, &cam, &k).unwrap();
        let n = 20_000;
        let mut sq = 0.0;
        for i in 0..n {
            let b = d.detect(i as f64 * 0.02, &t, &cam).bbox.unwrap();
            assert_eq!(Some(b), d2.detect(i as f64 * 0.02, &t, &cam).bbox);
            sq += (b.x0 - tb.x0).powi(2);
        }
        let sigma = (sq / n as f64).sqrt();
        assert!((sigma - 2.0).abs() < 0.05, "σ = {sigma}");
    }

    /// A box a few pixels high: the edge noise sometimes shrinks it under the detector's
    /// minimum, a miss (`Missed`, the world's doing, in view); a true box under the minimum
    /// is not in view at all.
    #[test]
    fn a_box_the_noise_shrinks_under_the_minimum_is_missed_not_out_of_view() {
        let k = Intrinsics::default();
        let cam = CameraPose::of(&vehicle(95.0, PI, 0.0), &CameraMount::default());
        let t = target_east_at_origin();
        let tb = true_box(&t, &cam, &k).unwrap();
        assert!((5.0..7.0).contains(&tb.height_px()), "{tb:?}");
        let count = |min_size_px: f64| {
            let mut d = Detector::new(DetectorConfig { min_size_px, ..cfg(2.0) }, k, 5, 100.0);
            let outcomes: Vec<Outcome> = (0..2000).map(|i| d.detect(i as f64 * 0.02, &t, &cam).outcome).collect();
            (outcomes.iter().filter(|o| **o == Outcome::Missed).count(), outcomes.iter().filter(|o| **o == Outcome::OutOfView).count())
        };
        let (missed, out) = count(4.0);
        assert!(missed > 50 && out == 0, "missed {missed}, out of view {out}");
        assert_eq!(count(8.0), (0, 2000));
    }

    #[test]
    fn occlusions_and_dropouts_remove_boxes() {
        let k = Intrinsics::default();
        let cam = CameraPose::of(&vehicle(5.5, PI, 0.0), &CameraMount::default());
        let t = target_east_at_origin();
        let mut c = cfg(0.0);
        c.dropout = 0.1;
        c.occlusions = vec![[1.0, 0.5]];
        let mut d = Detector::new(c, k, 3, 100.0);
        assert_eq!(d.detect(1.2, &t, &cam).outcome, Outcome::Occluded);
        let mut dropped = 0;
        for i in 0..5000 {
            let o = d.detect(2.0 + i as f64 * 0.01, &t, &cam).outcome;
            dropped += (o == Outcome::Dropout) as usize;
        }
        assert!((dropped as f64 / 5000.0 - 0.1).abs() < 0.015, "{dropped}");
    }

    #[test]
    fn random_occlusions_respect_their_ranges() {
        let mut c = cfg(0.0);
        c.random_occlusions = Some(RandomOcclusions { start_s: 5.0, gap_s: [8.0, 12.0], duration_s: [2.0, 3.0] });
        let d = Detector::new(c, Intrinsics::default(), 4, 200.0);
        let occ = d.occlusions();
        assert!(occ.len() >= 14, "{}", occ.len());
        assert_eq!(occ[0].0, 5.0);
        for w in occ.windows(2) {
            let gap = w[1].0 - w[0].1;
            assert!((8.0..12.0).contains(&gap), "gap {gap}");
        }
        for o in occ {
            assert!((2.0..3.0).contains(&(o.1 - o.0)));
        }
    }
}
