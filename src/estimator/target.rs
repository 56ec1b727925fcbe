//! The paper's target model: inverse-depth image features plus the target's NED position and
//! velocity, the camera's motion as input, and the box / camera-position measurement.
//!
//! Owns: the process model (paper eq. `dynamic`, RK4 over the real interval), the
//! measurement models (flat side or 3-D box), the measurement's noise, and the
//! initialisation from a first box. Must never: hold filter state, read a clock, or produce
//! a non-finite value from finite inputs (`x3` is guarded inside `h`).
//!
//! Frame `e` is the estimator frame (level virtual camera or real camera, OpenCV axes). The
//! camera turns at a constant angular velocity `w_e` (in `e` axes) over an interval, so
//! `R_ne(τ) = R_ne(0) exp([w_e]× τ)`, and moves at a constant NED velocity `v_c`.

use nalgebra::{Matrix3, Rotation3, SMatrix, SVector, Vector3};

use super::config::{AreaMeasurement, Shape, TargetConfig};
use super::idx::{POS, VEL, X1, X2, X3};
use super::ukf::{MeasurementModel, ProcessModel};
use super::{StateVector, N_X};
use crate::camera::Intrinsics;

/// Longest RK4 sub-step (s). 50 Hz steps are integrated in one sub-step.
pub const MAX_SUBSTEP_S: f64 = 0.05;
/// Upper bound on sub-steps (the rotations are precomputed into a fixed array). Intervals
/// longer than `MAX_SUBSTEPS × MAX_SUBSTEP_S` use longer sub-steps (the estimator's
/// `max_dt_s` keeps them out in practice).
pub const MAX_SUBSTEPS: usize = 16;

/// The camera's motion over one predict interval.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraMotion {
    /// Estimator frame → NED at the start of the interval.
    pub R_ne0: Rotation3<f64>,
    /// Angular velocity of `e` in `e` axes (rad/s), constant over the interval.
    pub w_e_radps: Vector3<f64>,
    /// Camera velocity in NED (m/s), constant over the interval.
    pub v_c_ned_mps: Vector3<f64>,
}

impl CameraMotion {
    /// `R_ne` at `τ` seconds into the interval.
    pub fn R_ne_at(&self, tau_s: f64) -> Rotation3<f64> {
        self.R_ne0 * Rotation3::new(self.w_e_radps * tau_s)
    }
}

/// Time derivative of the state (paper eq. `dynamic`; DESIGN.md "Estimator"), with the
/// target and camera velocities already in `e` axes.
pub fn state_derivative(x: &StateVector, vq_e: &Vector3<f64>, vc_e: &Vector3<f64>, w_e: &Vector3<f64>) -> StateVector {
    let (x1, x2, x3) = (x[X1], x[X2], x[X3]);
    let (wx, wy, wz) = (w_e.x, w_e.y, w_e.z);
    let z1 = wz * x2 - wy - wy * x1 * x1 + wx * x1 * x2;
    let z2 = -wz * x1 + wx + wx * x2 * x2 - wy * x1 * x2;
    let e1 = (vc_e.z * x1 - vc_e.x) * x3;
    let e2 = (vc_e.z * x2 - vc_e.y) * x3;
    let mut d = StateVector::zeros();
    d[X1] = vq_e.x * x3 - vq_e.z * x1 * x3 + z1 + e1;
    d[X2] = vq_e.y * x3 - vq_e.z * x2 * x3 + z2 + e2;
    d[X3] = -vq_e.z * x3 * x3 + vc_e.z * x3 * x3 - (wy * x1 - wx * x2) * x3;
    d[POS] = x[VEL];
    d[POS + 1] = x[VEL + 1];
    d[POS + 2] = x[VEL + 2];
    d
}

/// The process model for one interval: RK4 with the frame's rotation precomputed at every
/// stage time, so propagating a sigma point costs only the derivative evaluations.
#[derive(Debug, Clone, Copy)]
pub struct TargetProcess {
    substeps: usize,
    h_s: f64,
    w_e: Vector3<f64>,
    /// `R_en` at the stage times `k h / 2`, `k = 0..=2 substeps`.
    R_en: [Matrix3<f64>; 2 * MAX_SUBSTEPS + 1],
    /// Camera velocity in `e` axes at the same times.
    vc_e: [Vector3<f64>; 2 * MAX_SUBSTEPS + 1],
}

impl TargetProcess {
    pub fn new(motion: &CameraMotion, dt_s: f64) -> Self {
        let substeps = ((dt_s / MAX_SUBSTEP_S).ceil() as usize).clamp(1, MAX_SUBSTEPS);
        let h_s = dt_s / substeps as f64;
        let mut R_en = [Matrix3::identity(); 2 * MAX_SUBSTEPS + 1];
        let mut vc_e = [Vector3::zeros(); 2 * MAX_SUBSTEPS + 1];
        for k in 0..=2 * substeps {
            let R = motion.R_ne_at(0.5 * h_s * k as f64).inverse();
            R_en[k] = *R.matrix();
            vc_e[k] = R * motion.v_c_ned_mps;
        }
        Self { substeps, h_s, w_e: motion.w_e_radps, R_en, vc_e }
    }

    fn derivative(&self, stage: usize, x: &StateVector) -> StateVector {
        let v_q = Vector3::new(x[VEL], x[VEL + 1], x[VEL + 2]);
        state_derivative(x, &(self.R_en[stage] * v_q), &self.vc_e[stage], &self.w_e)
    }
}

impl ProcessModel<N_X> for TargetProcess {
    fn propagate(&self, x0: &StateVector) -> StateVector {
        let h = self.h_s;
        let mut x = *x0;
        for s in 0..self.substeps {
            let (a, m, b) = (2 * s, 2 * s + 1, 2 * s + 2);
            let k1 = self.derivative(a, &x);
            let k2 = self.derivative(m, &(x + k1 * (0.5 * h)));
            let k3 = self.derivative(m, &(x + k2 * (0.5 * h)));
            let k4 = self.derivative(b, &(x + k3 * h));
            x += (k1 + (k2 + k3) * 2.0 + k4) * (h / 6.0);
        }
        x
    }
}

/// Number of box rows `[u, v, area]` and of camera-position rows.
pub const BOX_ROWS: usize = 3;
pub const RC_ROWS: usize = 3;
pub const Z_ROWS: usize = BOX_ROWS + RC_ROWS;
/// Rows of the camera position in the full measurement.
pub const RC_IDX: [usize; RC_ROWS] = [3, 4, 5];
/// Rows of the box in the full measurement.
pub const BOX_IDX: [usize; BOX_ROWS] = [0, 1, 2];

/// Everything `h` needs besides the state, at one measurement instant.
#[derive(Debug, Clone, Copy)]
pub struct MeasurementContext {
    pub fx: f64,
    pub fy: f64,
    pub cu: f64,
    pub cv: f64,
    /// Estimator frame → NED at the measurement.
    pub R_ne: Matrix3<f64>,
    pub area: AreaMeasurement,
    pub x3_min_per_m: f64,
    pub shape: ShapeGeometry,
}

/// The target's shape as the measurement model sees it at one instant.
#[derive(Debug, Clone, Copy)]
pub enum ShapeGeometry {
    /// A flat side of area `A` (m²) facing the camera.
    Flat { area_m2: f64 },
    /// The 8 corners of the target box relative to its centre, in `e` axes (m).
    Box { corners_e_m: [Vector3<f64>; 8] },
}

impl ShapeGeometry {
    /// The geometry of `target` with heading `heading_rad` (NED yaw of the length axis),
    /// seen from a frame with rotation `R_ne`.
    pub fn new(target: &TargetConfig, heading_rad: f64, R_ne: &Matrix3<f64>) -> Self {
        match target.shape {
            Shape::Flat => ShapeGeometry::Flat { area_m2: target.side_area_m2() },
            Shape::Box => {
                let (s, c) = heading_rad.sin_cos();
                let R_nt = Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0);
                let R_et = R_ne.transpose() * R_nt;
                let half = Vector3::new(target.length_m, target.width_m, target.height_m) * 0.5;
                let mut corners_e_m = [Vector3::zeros(); 8];
                for (k, c) in corners_e_m.iter_mut().enumerate() {
                    let sign = |bit: usize| if k & bit == 0 { -1.0 } else { 1.0 };
                    *c = R_et * Vector3::new(sign(1) * half.x, sign(2) * half.y, sign(4) * half.z);
                }
                ShapeGeometry::Box { corners_e_m }
            }
        }
    }
}

/// Depth below which a projected corner is clamped (m), so a sigma point cannot put a
/// corner behind the camera and blow up the projection.
const MIN_CORNER_DEPTH_M: f64 = 0.05;

impl MeasurementContext {
    /// The guarded inverse depth: `x3` is kept ≥ `x3_min_per_m` wherever `1/x3` appears.
    fn guarded_x3(&self, x3: f64) -> f64 {
        x3.max(self.x3_min_per_m)
    }

    /// The three box rows `[u (px), v (px), area (px²) or sqrt(area) (px)]`.
    pub fn box_rows(&self, x: &StateVector) -> Vector3<f64> {
        let (x1, x2, x3) = (x[X1], x[X2], x[X3]);
        match self.shape {
            ShapeGeometry::Flat { area_m2 } => {
                let k = area_m2 * self.fx * self.fy;
                let a = match self.area {
                    // The paper's sgn(x3): a stays an odd function of x3, so a negative x3
                    // is pulled back up instead of aliasing a positive one.
                    AreaMeasurement::Area => k * x3 * x3.abs(),
                    AreaMeasurement::Sqrt => k.sqrt() * x3,
                };
                Vector3::new(self.fx * x1 + self.cu, self.fy * x2 + self.cv, a)
            }
            ShapeGeometry::Box { corners_e_m } => {
                let x3g = self.guarded_x3(x3.abs());
                let p = Vector3::new(x1, x2, 1.0) / x3g;
                let (mut umin, mut umax, mut vmin, mut vmax) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
                for c in corners_e_m.iter() {
                    let q = p + c;
                    let z = q.z.max(MIN_CORNER_DEPTH_M);
                    let (u, v) = (self.fx * q.x / z + self.cu, self.fy * q.y / z + self.cv);
                    umin = umin.min(u);
                    umax = umax.max(u);
                    vmin = vmin.min(v);
                    vmax = vmax.max(v);
                }
                let area = (umax - umin) * (vmax - vmin);
                let sgn = if x3 < 0.0 { -1.0 } else { 1.0 };
                let a = match self.area {
                    AreaMeasurement::Area => area * sgn,
                    AreaMeasurement::Sqrt => area.sqrt() * sgn,
                };
                Vector3::new(0.5 * (umin + umax), 0.5 * (vmin + vmax), a)
            }
        }
    }

    /// Camera position `r_c = r_q − R_ne [x1, x2, 1] / x3` (NED, m).
    pub fn camera_position(&self, x: &StateVector) -> Vector3<f64> {
        let p = Vector3::new(x[X1], x[X2], 1.0) / self.guarded_x3(x[X3]);
        Vector3::new(x[POS], x[POS + 1], x[POS + 2]) - self.R_ne * p
    }
}

/// The full measurement `[u, v, a, r_c]`.
pub struct FullMeasurement<'a>(pub &'a MeasurementContext);

impl MeasurementModel<N_X, Z_ROWS> for FullMeasurement<'_> {
    fn measure(&self, x: &StateVector) -> SVector<f64, Z_ROWS> {
        let b = self.0.box_rows(x);
        let r = self.0.camera_position(x);
        SVector::<f64, Z_ROWS>::from([b.x, b.y, b.z, r.x, r.y, r.z])
    }
}

/// A box as the filter measures it: in the estimator frame, in pixels of the (same)
/// intrinsics, with the variances of its three rows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoxMeasurement {
    /// `[u, v, area or sqrt(area)]`.
    pub z: Vector3<f64>,
    /// Variances of the three rows.
    pub r_diag: Vector3<f64>,
    /// The area (px²) in the estimator frame, whatever channel is measured.
    pub area_px2: f64,
}

/// The initial features `[x1, x2, x3]` that reproduce a box measurement: exact for the flat
/// model; for the box model a fixed-point iteration from the flat guess (the effective
/// area of a 3-D box depends on the view).
pub fn initial_features(ctx: &MeasurementContext, m: &BoxMeasurement, flat_area_m2: f64) -> Vector3<f64> {
    let x1 = (m.z.x - ctx.cu) / ctx.fx;
    let x2 = (m.z.y - ctx.cv) / ctx.fy;
    let x3 = (m.area_px2 / (flat_area_m2 * ctx.fx * ctx.fy)).sqrt();
    let mut f = Vector3::new(x1, x2, x3);
    if let ShapeGeometry::Box { .. } = ctx.shape {
        for _ in 0..20 {
            let mut x = StateVector::zeros();
            x[X1] = f.x;
            x[X2] = f.y;
            x[X3] = f.z;
            let b = ctx.box_rows(&x);
            let area_pred = match ctx.area {
                AreaMeasurement::Area => b.z,
                AreaMeasurement::Sqrt => b.z * b.z,
            };
            f.x += (m.z.x - b.x) / ctx.fx;
            f.y += (m.z.y - b.y) / ctx.fy;
            if area_pred > 0.0 {
                f.z *= (m.area_px2 / area_pred).sqrt();
            }
        }
    }
    f
}

/// Jacobian of `r_q = r_c + R_ne [x1, x2, 1]/x3` with respect to `(x1, x2, x3)`.
pub fn position_jacobian(R_ne: &Matrix3<f64>, f: &Vector3<f64>) -> SMatrix<f64, 3, 3> {
    let x3 = f.z;
    let p = Vector3::new(f.x, f.y, 1.0) / x3;
    let dp = Matrix3::from_columns(&[Vector3::new(1.0 / x3, 0.0, 0.0), Vector3::new(0.0, 1.0 / x3, 0.0), -p / x3]);
    R_ne * dp
}

/// The box measurement's pixel feature → state features, used by the tests: project a
/// camera-relative point `p_e` (m) to `[x1, x2, x3]`.
pub fn features_of_point(p_e: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(p_e.x / p_e.z, p_e.y / p_e.z, 1.0 / p_e.z)
}

/// A measurement context for `intrinsics`.
pub fn context(
    intrinsics: &Intrinsics,
    R_ne: &Matrix3<f64>,
    area: AreaMeasurement,
    x3_min_per_m: f64,
    shape: ShapeGeometry,
) -> MeasurementContext {
    MeasurementContext {
        fx: intrinsics.fx,
        fy: intrinsics.fy,
        cu: intrinsics.cu,
        cv: intrinsics.cv,
        R_ne: *R_ne,
        area,
        x3_min_per_m,
        shape,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flat_initialisation_inverts_the_box_rows() {
        let ctx = context(&Intrinsics::default(), &Matrix3::identity(), AreaMeasurement::Area, 1e-3, ShapeGeometry::Flat { area_m2: 6.9 });
        let mut x = StateVector::zeros();
        x[X1] = 0.1;
        x[X2] = -0.05;
        x[X3] = 0.2;
        let b = ctx.box_rows(&x);
        let m = BoxMeasurement { z: b, r_diag: Vector3::repeat(1.0), area_px2: b.z };
        let f = initial_features(&ctx, &m, 6.9);
        assert!((f - Vector3::new(0.1, -0.05, 0.2)).norm() < 1e-12);
    }

    #[test]
    fn box_initialisation_converges_to_the_generating_features() {
        let target = TargetConfig { shape: Shape::Box, ..TargetConfig::default() };
        let R_ne = *crate::geometry::R_bc_forward().matrix();
        let shape = ShapeGeometry::new(&target, 0.7, &R_ne);
        let ctx = context(&Intrinsics::default(), &R_ne, AreaMeasurement::Sqrt, 1e-3, shape);
        let mut x = StateVector::zeros();
        x[X1] = 0.08;
        x[X2] = 0.12;
        x[X3] = 1.0 / 9.0;
        let b = ctx.box_rows(&x);
        let m = BoxMeasurement { z: b, r_diag: Vector3::repeat(1.0), area_px2: b.z * b.z };
        let f = initial_features(&ctx, &m, target.side_area_m2());
        assert!((f - Vector3::new(0.08, 0.12, 1.0 / 9.0)).norm() < 1e-6, "{f}");
    }

    #[test]
    fn h_stays_finite_for_any_x3() {
        let target = TargetConfig { shape: Shape::Box, ..TargetConfig::default() };
        for shape in [ShapeGeometry::Flat { area_m2: 6.9 }, ShapeGeometry::new(&target, 0.0, &Matrix3::identity())] {
            let ctx = context(&Intrinsics::default(), &Matrix3::identity(), AreaMeasurement::Area, 1e-3, shape);
            for x3 in [-1.0, -1e-300, 0.0, 1e-300, 1e-12, 10.0] {
                let mut x = StateVector::zeros();
                x[X3] = x3;
                let z = FullMeasurement(&ctx).measure(&x);
                assert!(z.iter().all(|v| v.is_finite()), "x3 = {x3}: {z}");
            }
        }
    }
}
