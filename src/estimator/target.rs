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

use std::ops::{Add, Mul, Sub};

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
pub const MAX_SUBSTEPS: usize = 10;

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

/// The arithmetic the feature derivative and RK4 need, so one text serves one state
/// (`f64`) and many at once (`Lanes`, the same operation across sigma points, which the
/// compiler vectorises).
pub trait Real:
    Copy
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Add<f64, Output = Self>
    + Sub<f64, Output = Self>
    + Mul<f64, Output = Self>
{
}

impl Real for f64 {}

/// `C` values operated on element by element.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lanes<const C: usize>(pub [f64; C]);

macro_rules! lanes_op {
    ($tr:ident, $f:ident, $op:tt) => {
        impl<const C: usize> $tr for Lanes<C> {
            type Output = Self;
            #[inline(always)]
            fn $f(mut self, o: Self) -> Self {
                for (a, b) in self.0.iter_mut().zip(o.0) {
                    *a $op b;
                }
                self
            }
        }
        impl<const C: usize> $tr<f64> for Lanes<C> {
            type Output = Self;
            #[inline(always)]
            fn $f(mut self, o: f64) -> Self {
                for a in self.0.iter_mut() {
                    *a $op o;
                }
                self
            }
        }
    };
}
lanes_op!(Add, add, +=);
lanes_op!(Sub, sub, -=);
lanes_op!(Mul, mul, *=);

impl<const C: usize> Real for Lanes<C> {}

/// Time derivative of the image features `[x1, x2, x3]` (paper eq. `dynamic`, DESIGN.md
/// "Estimator"), with the target and camera velocities in `e` axes.
pub fn feature_derivative(f: &Vector3<f64>, vq_e: &Vector3<f64>, vc_e: &Vector3<f64>, w_e: &Vector3<f64>) -> Vector3<f64> {
    Vector3::from(features_rate(&[f.x, f.y, f.z], &[vq_e.x, vq_e.y, vq_e.z], vc_e, w_e))
}

/// `feature_derivative` on any `Real`, regrouped around the target's velocity relative to
/// the camera (the same polynomial in fewer products: 16 instead of 27).
#[inline(always)]
fn features_rate<T: Real>(f: &[T; 3], vq_e: &[T; 3], vc_e: &Vector3<f64>, w_e: &Vector3<f64>) -> [T; 3] {
    let [x1, x2, x3] = *f;
    let (wx, wy, wz) = (w_e.x, w_e.y, w_e.z);
    let (vx, vy, vz) = (vq_e[0] - vc_e.x, vq_e[1] - vc_e.y, vq_e[2] - vc_e.z);
    // x1' = x3 (vx − vz x1) + wz x2 − wy (1 + x1²) + wx x1 x2, and symmetrically for x2;
    // x3' = −x3 (vz x3 + wy x1 − wx x2).
    [
        x3 * (vx - vz * x1) + x2 * (x1 * wx + wz) - (x1 * x1 + 1.0) * wy,
        x3 * (vy - vz * x2) + (x2 * x2 + 1.0) * wx - x1 * (x2 * wy + wz),
        x3 * (x2 * wx - x1 * wy - vz * x3),
    ]
}

/// Time derivative of the whole state: the features', `r_q' = v_q`, `v_q' = 0`.
pub fn state_derivative(x: &StateVector, vq_e: &Vector3<f64>, vc_e: &Vector3<f64>, w_e: &Vector3<f64>) -> StateVector {
    let f = feature_derivative(&x.fixed_rows::<3>(X1).into_owned(), vq_e, vc_e, w_e);
    let mut d = StateVector::zeros();
    d.fixed_rows_mut::<3>(X1).copy_from(&f);
    d.fixed_rows_mut::<3>(POS).copy_from(&x.fixed_rows::<3>(VEL));
    d
}

/// The process model for one interval: RK4 on the features with the frame's rotation
/// precomputed at every stage time. The target's position and velocity are linear
/// (`r_q += v_q dt`, which RK4 reproduces exactly), so only the features are integrated
/// stage by stage, and the target velocity in `e` axes at a stage does not depend on the
/// stage's state.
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
        let mut p = Self {
            substeps,
            h_s,
            w_e: motion.w_e_radps,
            R_en: [Matrix3::identity(); 2 * MAX_SUBSTEPS + 1],
            vc_e: [Vector3::zeros(); 2 * MAX_SUBSTEPS + 1],
        };
        // R_ne(k h/2) = R_ne0 exp([w]× h/2)^k: one exponential, then products.
        let half_step = Rotation3::new(motion.w_e_radps * (0.5 * h_s));
        let mut R_ne = motion.R_ne0;
        for k in 0..=2 * substeps {
            if k > 0 {
                R_ne *= half_step;
            }
            let R = R_ne.inverse();
            p.R_en[k] = *R.matrix();
            p.vc_e[k] = R * motion.v_c_ned_mps;
        }
        p
    }
}

impl ProcessModel<N_X> for TargetProcess {
    /// `r_q += v_q dt`, `v_q` constant: the rows from the position on are linear.
    const AFFINE_FROM: usize = POS;

    #[inline(always)]
    fn linear(&self, dx: &StateVector) -> StateVector {
        let T = self.h_s * self.substeps as f64;
        let mut y = StateVector::zeros();
        for i in 0..3 {
            y[POS + i] = dx[POS + i] + T * dx[VEL + i];
            y[VEL + i] = dx[VEL + i];
        }
        y
    }

    fn propagate(&self, x0: &StateVector) -> StateVector {
        self.propagate_columns(&SMatrix::<f64, N_X, 1>::from(x0.data.0)).column(0).into_owned()
    }

    /// Many states at once: the RK4 runs on `Lanes` of `W` states (what fits the vector
    /// registers; the last group is padded with copies of its first state).
    fn propagate_columns<const C: usize>(&self, xs: &SMatrix<f64, N_X, C>) -> SMatrix<f64, N_X, C> {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx") {
            // SAFETY: the CPU has AVX (checked just above).
            return unsafe { self.propagate_columns_avx(xs) };
        }
        self.propagate_lanes(xs)
    }
}

impl TargetProcess {
    /// `propagate_lanes` compiled for AVX: 4-wide registers with three-operand forms. No FMA,
    /// so every lane computes exactly what the portable code does, bit for bit.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx")]
    fn propagate_columns_avx<const C: usize>(&self, xs: &SMatrix<f64, N_X, C>) -> SMatrix<f64, N_X, C> {
        self.propagate_lanes(xs)
    }

    #[inline(always)]
    fn propagate_lanes<const C: usize>(&self, xs: &SMatrix<f64, N_X, C>) -> SMatrix<f64, N_X, C> {
        const W: usize = 4;
        let T = self.h_s * self.substeps as f64;
        let mut out = *xs;
        for p0 in (0..C).step_by(W) {
            let col = |l: usize| if p0 + l < C { p0 + l } else { p0 };
            let row = |i: usize| Lanes::<W>(std::array::from_fn(|l| xs[(i, col(l))]));
            let f = self.integrate_features([row(X1), row(X2), row(X3)], &[row(VEL), row(VEL + 1), row(VEL + 2)]);
            for l in 0..W.min(C - p0) {
                for i in 0..3 {
                    out[(X1 + i, p0 + l)] = f[i].0[l];
                    out[(POS + i, p0 + l)] = xs[(POS + i, p0 + l)] + xs[(VEL + i, p0 + l)] * T;
                }
            }
        }
        out
    }
}

impl TargetProcess {
    /// RK4 of the features over the interval, the target velocity `v_q` (NED) constant.
    #[inline(always)]
    fn integrate_features<T: Real>(&self, mut f: [T; 3], v_q: &[T; 3]) -> [T; 3] {
        let h = self.h_s;
        let rotate = |k: usize| -> [T; 3] {
            let R = &self.R_en[k];
            std::array::from_fn(|i| v_q[0] * R[(i, 0)] + v_q[1] * R[(i, 1)] + v_q[2] * R[(i, 2)])
        };
        let d = |k: usize, f: &[T; 3], vq_e: &[T; 3]| features_rate(f, vq_e, &self.vc_e[k], &self.w_e);
        let step = |f: &[T; 3], k: &[T; 3], t: f64| -> [T; 3] { std::array::from_fn(|i| f[i] + k[i] * t) };
        let mut vq_a = rotate(0);
        for s in 0..self.substeps {
            let (a, m, b) = (2 * s, 2 * s + 1, 2 * s + 2);
            let vq_m = rotate(m);
            let vq_b = rotate(b);
            let k1 = d(a, &f, &vq_a);
            let k2 = d(m, &step(&f, &k1, 0.5 * h), &vq_m);
            let k3 = d(m, &step(&f, &k2, 0.5 * h), &vq_m);
            let k4 = d(b, &step(&f, &k3, h), &vq_b);
            f = std::array::from_fn(|i| f[i] + (k1[i] + (k2[i] + k3[i]) * 2.0 + k4[i]) * (h / 6.0));
            vq_a = vq_b;
        }
        f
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
    /// Where the box model's box is clipped, `[u_min, u_max, v_min, v_max]` (real camera,
    /// normalised; infinite on a side that is not): the image's edge on the sides where the
    /// measured box touches it (`BoxMeasurement::clip_nc`), since a detector reports only the
    /// visible part of a target that overflows the image.
    pub clip_nc: [f64; 4],
}

/// The target's shape as the measurement model sees it at one instant.
#[allow(clippy::large_enum_variant)] // built once per step on the stack; boxing would allocate
#[derive(Debug, Clone, Copy)]
pub enum ShapeGeometry {
    /// A flat side of area `A` (m²) facing the camera.
    Flat { area_m2: f64 },
    /// The 8 corners of the target box relative to its centre, in the REAL camera's axes (m),
    /// and the rotation from `e` to the real camera: the model predicts the box the REAL
    /// camera's detector reports (axis-aligned in its rolled image) and maps it into `e`
    /// exactly as the measurement is mapped (`geometry::rotate_feature`), so no de-rolling is
    /// needed. The corners are kept in the camera's axes so that a box's projection rotates
    /// its centre alone, not each corner.
    Box { corners_c_m: [Vector3<f64>; 8], R_ce: Matrix3<f64> },
}

impl ShapeGeometry {
    /// The geometry of `target` with heading `heading_rad` (NED yaw of the length axis),
    /// seen from a frame with rotation `R_ne`, by a real camera with `R_ec` (real → `e`).
    pub fn new(target: &TargetConfig, heading_rad: f64, R_ne: &Matrix3<f64>, R_ec: &Matrix3<f64>) -> Self {
        match target.shape {
            Shape::Flat => ShapeGeometry::Flat { area_m2: target.side_area_m2() },
            Shape::Box => Self::turned_box(target, heading_rad, &(R_ec.transpose() * R_ne.transpose()), R_ec.transpose()),
        }
    }

    /// The box model with heading `heading_rad`, from NED → real camera `R_cn`.
    fn turned_box(target: &TargetConfig, heading_rad: f64, R_cn: &Matrix3<f64>, R_ce: Matrix3<f64>) -> Self {
        ShapeGeometry::Box { corners_c_m: box_corners_c_m(target, heading_rad, R_cn), R_ce }
    }
}

/// The box model's 8 corners about its centre in the real camera's axes (m), heading
/// `heading_rad`, NED → real camera `R_cn`. Its length, width and height axes in the camera
/// are `R_cn` times the target's axes `[c, s, 0]`, `[−s, c, 0]` and `[0, 0, 1]`; the corners
/// are their ± half-extents summed.
fn box_corners_c_m(target: &TargetConfig, heading_rad: f64, R_cn: &Matrix3<f64>) -> [Vector3<f64>; 8] {
    let (s, c) = heading_rad.sin_cos();
    let (n0, n1) = (R_cn.column(0), R_cn.column(1));
    let length = (n0 * c + n1 * s) * (0.5 * target.length_m);
    let width = (n1 * c - n0 * s) * (0.5 * target.width_m);
    let height = R_cn.column(2) * (0.5 * target.height_m);
    std::array::from_fn(|k| {
        let sign = |bit: usize| if k & bit == 0 { -1.0 } else { 1.0 };
        length * sign(1) + width * sign(2) + height * sign(4)
    })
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
        match &self.shape {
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
            ShapeGeometry::Box { corners_c_m, R_ce } => {
                let x3g = self.guarded_x3(x3.abs());
                let p = Vector3::new(x1, x2, 1.0) / x3g;
                let [umin, umax, vmin, vmax] = self.clipped_to_image(real_camera_bounds(&(R_ce * p), corners_c_m));
                // Mapped into `e` like a measured box: centre through the rotation, area by
                // the homography's Jacobian 1/q3³ (geometry::rotate_feature).
                let q = R_ce.transpose() * Vector3::new(0.5 * (umin + umax), 0.5 * (vmin + vmax), 1.0);
                let q3 = q.z.max(1e-6);
                let area = self.fx * self.fy * (umax - umin) * (vmax - vmin) / (q3 * q3 * q3);
                let sgn = if x3 < 0.0 { -1.0 } else { 1.0 };
                let a = match self.area {
                    AreaMeasurement::Area => area * sgn,
                    AreaMeasurement::Sqrt => area.sqrt() * sgn,
                };
                Vector3::new(self.fx * q.x / q3 + self.cu, self.fy * q.y / q3 + self.cv, a)
            }
        }
    }

    /// This context with the box model's box clipped where `m`'s box is.
    pub fn clipped_like(mut self, m: &BoxMeasurement) -> Self {
        self.clip_nc = m.clip_nc;
        self
    }

    /// `[u_min, u_max, v_min, v_max]` clipped at `clip_nc`: what a detector reports of a
    /// target that overflows the image. Without it a clipped box reads as a smaller, farther
    /// target off to the side, and a large or close target drags the estimate away. Only the
    /// sides the measured box is clipped on are clipped: elsewhere a prediction beyond the
    /// edge keeps its gradient (clipping it would shrink the predicted spread exactly when
    /// the prediction is poor, after a blackout).
    fn clipped_to_image(&self, b: [f64; 4]) -> [f64; 4] {
        let [u0, u1, v0, v1] = self.clip_nc;
        [b[0].max(u0).min(u1), b[1].min(u1).max(u0), b[2].max(v0).min(v1), b[3].min(v1).max(v0)]
    }

    /// `ln(width/height)` of the box the real camera sees for the box model `target` at `x`,
    /// as a function of its heading (rad): what a detector's box's shape is compared with
    /// to measure the heading. `None` for the flat model; the function's `None` for a
    /// degenerate projection. What does not depend on the heading is computed once.
    pub fn aspect_ln_by_heading<'a>(&'a self, target: &'a TargetConfig, x: &StateVector) -> Option<impl Fn(f64) -> Option<f64> + 'a> {
        let ShapeGeometry::Box { R_ce, .. } = &self.shape else { return None };
        let p_c_m = R_ce * (Vector3::new(x[X1], x[X2], 1.0) / self.guarded_x3(x[X3].abs()));
        let R_cn = R_ce * self.R_ne.transpose();
        Some(move |heading_rad: f64| {
            let [umin, umax, vmin, vmax] = real_camera_bounds(&p_c_m, &box_corners_c_m(target, heading_rad, &R_cn));
            let (w, h) = (self.fx * (umax - umin), self.fy * (vmax - vmin));
            (w > 0.0 && h > 0.0).then(|| (w / h).ln())
        })
    }

    /// Camera position `r_c = r_q − R_ne [x1, x2, 1] / x3` (NED, m).
    pub fn camera_position(&self, x: &StateVector) -> Vector3<f64> {
        let p = Vector3::new(x[X1], x[X2], 1.0) / self.guarded_x3(x[X3]);
        Vector3::new(x[POS], x[POS + 1], x[POS + 2]) - self.R_ne * p
    }
}

/// The bounding box `[u_min, u_max, v_min, v_max]` (real camera, normalised) of the box
/// model's corners `corners_c_m` about the centre `p_c_m` (both real-camera axes, m).
fn real_camera_bounds(p_c_m: &Vector3<f64>, corners_c_m: &[Vector3<f64>; 8]) -> [f64; 4] {
    let (mut umin, mut umax, mut vmin, mut vmax) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for c in corners_c_m.iter() {
        let q = p_c_m + c;
        let z = q.z.max(MIN_CORNER_DEPTH_M);
        let (u, v) = (q.x / z, q.y / z);
        umin = umin.min(u);
        umax = umax.max(u);
        vmin = vmin.min(v);
        vmax = vmax.max(v);
    }
    [umin, umax, vmin, vmax]
}

/// The full measurement `[u, v, a, r_c]`.
pub struct FullMeasurement<'a>(pub &'a MeasurementContext);

impl MeasurementModel<N_X, Z_ROWS> for FullMeasurement<'_> {
    /// The box depends on the features only, the camera position on the features and,
    /// with coefficient 1, on the target's position.
    const AFFINE_FROM: usize = POS;

    #[inline(always)]
    fn linear(&self, dx: &StateVector) -> SVector<f64, Z_ROWS> {
        SVector::<f64, Z_ROWS>::from([0.0, 0.0, 0.0, dx[POS], dx[POS + 1], dx[POS + 2]])
    }

    fn measure(&self, x: &StateVector) -> SVector<f64, Z_ROWS> {
        let b = self.0.box_rows(x);
        let r = self.0.camera_position(x);
        SVector::<f64, Z_ROWS>::from([b.x, b.y, b.z, r.x, r.y, r.z])
    }
}

/// The ground row (`size.rs`, `[estimator.size] ground_fuse`): the forward distance, along
/// `fwd_e` (the estimator frame's optical axis made horizontal, in `e` axes), from the camera
/// to the box model's lowest corner in the real camera's image. A detector's box's bottom
/// edge is that corner, and it stands on the ground: the bottom edge's ray intersected with
/// the ground is the measurement, which needs no size; only the corner's offset from the
/// centre (half a width or length, a far smaller lever than the range) carries the size.
pub struct GroundRow<'a> {
    pub ctx: &'a MeasurementContext,
    pub fwd_e: Vector3<f64>,
}

impl GroundRow<'_> {
    /// The offset (e axes, m) of the box model's corner lowest in the real image from the
    /// centre at `p_e_m`; `None` for the flat model.
    pub fn lowest_corner(&self, p_e_m: &Vector3<f64>) -> Option<Vector3<f64>> {
        let ShapeGeometry::Box { corners_c_m, R_ce } = &self.ctx.shape else { return None };
        let p_c_m = R_ce * p_e_m;
        let mut best = (f64::MIN, Vector3::zeros());
        for c in corners_c_m.iter() {
            let q = p_c_m + c;
            let v = q.y / q.z.max(MIN_CORNER_DEPTH_M);
            if v > best.0 {
                best = (v, *c);
            }
        }
        Some(R_ce.transpose() * best.1)
    }

    pub fn centre(&self, x: &StateVector) -> Vector3<f64> {
        Vector3::new(x[X1], x[X2], 1.0) / self.ctx.guarded_x3(x[X3].abs())
    }
}

impl MeasurementModel<N_X, 1> for GroundRow<'_> {
    /// The features only.
    const AFFINE_FROM: usize = POS;

    #[inline(always)]
    fn linear(&self, _dx: &StateVector) -> SVector<f64, 1> {
        SVector::<f64, 1>::zeros()
    }

    fn measure(&self, x: &StateVector) -> SVector<f64, 1> {
        let p = self.centre(x);
        let c = self.lowest_corner(&p).unwrap_or_else(Vector3::zeros);
        SVector::<f64, 1>::new(self.fwd_e.dot(&(p + c)))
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
    /// `ln(width/height)` of the box as the real camera's detector reported it, and its
    /// variance, if the box is clear of the image's edges (a clipped box's shape is the
    /// image's): the box model's heading is measured from it (`tracker`, aspect heading).
    pub aspect_ln: Option<(f64, f64)>,
    /// The ray (e axes, unnormalised) through the box's bottom edge at its centre column, if
    /// the bottom edge is clear of the image's edge: the ground row's measurement.
    pub bottom_ray_e: Option<Vector3<f64>>,
    /// The image's edge (real camera, normalised) on each side `[u_min, u_max, v_min,
    /// v_max]` the box touches, infinite on the others (`UNCLIPPED` for a box clear of
    /// them): the box model is clipped there too (`MeasurementContext::clipped_like`).
    pub clip_nc: [f64; 4],
}

impl BoxMeasurement {
    /// Whether the box touches an edge of the image (its shape and size are then partly
    /// the image's).
    pub fn is_clipped(&self) -> bool {
        self.clip_nc != UNCLIPPED
    }
}

/// Largest roll (rad) at which a box is de-rolled: beyond it the inversion below becomes
/// ill-conditioned (it is singular at 45°).
pub const MAX_DEROLL_RAD: f64 = 0.5;

/// The extents `(w', h')` of an axis-aligned rectangle that, rotated by `roll_rad` in the
/// image, has the axis-aligned bounding box `w × h`:
/// `w = w' |cos| + h' |sin|`, `h = w' |sin| + h' |cos|`, inverted. A detector's box in a
/// rolled camera encloses the rotated target, so its area over-states the target's by
/// ≈ (w'² + h'²)·|roll| — first order in the roll, where the level mapping is exact for
/// the centre. `None` when the roll is too large or the box is inconsistent with it.
pub fn derolled_extents(w: f64, h: f64, roll_rad: f64) -> Option<(f64, f64)> {
    if !(roll_rad.abs() <= MAX_DEROLL_RAD) {
        return None;
    }
    let (s, c) = (roll_rad.sin().abs(), roll_rad.cos().abs());
    let det = c * c - s * s;
    let wp = (w * c - h * s) / det;
    let hp = (h * c - w * s) / det;
    (wp > 0.0 && hp > 0.0).then_some((wp, hp))
}

/// The in-image rotation of the real camera's image relative to the estimator frame's, at
/// the principal point: the angle at which the estimator frame's x axis appears in the real
/// image (`R_ec` maps real-camera coordinates into the estimator frame).
pub fn image_roll_rad(R_ec: &Matrix3<f64>) -> f64 {
    // The estimator frame's x axis in real-camera coordinates is the first row of R_ec.
    R_ec[(0, 1)].atan2(R_ec[(0, 0)])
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

/// `MeasurementContext::clip_nc` of a box clear of the image's edges.
pub const UNCLIPPED: [f64; 4] = [f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY];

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
        clip_nc: UNCLIPPED,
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
        let m = BoxMeasurement { z: b, r_diag: Vector3::repeat(1.0), area_px2: b.z, aspect_ln: None, bottom_ray_e: None, clip_nc: UNCLIPPED };
        let f = initial_features(&ctx, &m, 6.9);
        assert!((f - Vector3::new(0.1, -0.05, 0.2)).norm() < 1e-12);
    }

    #[test]
    fn box_initialisation_converges_to_the_generating_features() {
        let target = TargetConfig { shape: Shape::Box, ..TargetConfig::default() };
        let R_ne = *crate::geometry::R_bc_forward().matrix();
        let shape = ShapeGeometry::new(&target, 0.7, &R_ne, &Matrix3::identity());
        let ctx = context(&Intrinsics::default(), &R_ne, AreaMeasurement::Sqrt, 1e-3, shape);
        let mut x = StateVector::zeros();
        x[X1] = 0.08;
        x[X2] = 0.12;
        x[X3] = 1.0 / 9.0;
        let b = ctx.box_rows(&x);
        let m = BoxMeasurement { z: b, r_diag: Vector3::repeat(1.0), area_px2: b.z * b.z, aspect_ln: None, bottom_ray_e: None, clip_nc: UNCLIPPED };
        let f = initial_features(&ctx, &m, target.side_area_m2());
        assert!((f - Vector3::new(0.08, 0.12, 1.0 / 9.0)).norm() < 1e-6, "{f}");
    }

    #[test]
    fn derolling_recovers_a_rotated_rectangle() {
        for roll in [-0.4, -0.1, 0.0, 0.05, 0.3] {
            let (wp, hp) = (120.0, 40.0);
            // Bounding box of the rectangle rotated by `roll`.
            let (s, c) = (f64::sin(roll).abs(), f64::cos(roll).abs());
            let (w, h) = (wp * c + hp * s, wp * s + hp * c);
            let (a, b) = derolled_extents(w, h, roll).unwrap();
            assert!((a - wp).abs() < 1e-9 && (b - hp).abs() < 1e-9, "{roll}: {a} {b}");
        }
        assert_eq!(derolled_extents(100.0, 100.0, 0.7), None);
        // A square box cannot come from a thin rectangle rolled by 0.3 rad.
        assert_eq!(derolled_extents(100.0, 10.0, 0.3), None);
    }

    #[test]
    fn image_roll_of_a_camera_rolled_about_its_optical_axis() {
        let roll = 0.2;
        // Real camera rolled by +0.2 about its z axis relative to the level one.
        let R_ec = *nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), roll).matrix();
        // The level x axis appears at −roll in the real image... or +roll, as defined:
        let phi = image_roll_rad(&R_ec);
        assert!((phi.abs() - roll).abs() < 1e-12, "{phi}");
    }

    /// What `ukf` relies on: the rows (process) and states (measurement) declared affine are,
    /// with `linear` as their linear part.
    #[test]
    fn the_declared_affine_parts_are_affine_with_the_given_linear_part() {
        let motion = CameraMotion {
            R_ne0: Rotation3::new(Vector3::new(0.3, -0.2, 1.1)),
            w_e_radps: Vector3::new(0.2, -0.4, 0.3),
            v_c_ned_mps: Vector3::new(1.0, -2.0, 0.5),
        };
        let x = StateVector::from([0.1, -0.05, 0.15, 3.0, -4.0, 1.0, 1.5, -0.5, 0.2]);
        let dx = StateVector::from([0.02, 0.01, -0.01, 0.3, -0.2, 0.1, 0.4, 0.3, -0.2]);
        for dt in [0.02, 0.13] {
            let f = TargetProcess::new(&motion, dt);
            let diff = f.propagate(&(x + dx)) - f.propagate(&x);
            let lin = f.linear(&dx);
            assert!((diff.rows(POS, 6) - lin.rows(POS, 6)).norm() < 1e-12, "{diff} {lin}");
        }
        let target = TargetConfig { shape: Shape::Box, ..TargetConfig::default() };
        let R_ne = *motion.R_ne0.matrix();
        for shape in [ShapeGeometry::Flat { area_m2: 6.9 }, ShapeGeometry::new(&target, 0.4, &R_ne, &Matrix3::identity())] {
            let ctx = context(&Intrinsics::default(), &R_ne, AreaMeasurement::Area, 1e-3, shape);
            let h = FullMeasurement(&ctx);
            let mut tail = dx;
            tail.rows_mut(0, POS).fill(0.0);
            let diff = h.measure(&(x + tail)) - h.measure(&x);
            assert!((diff - h.linear(&tail)).norm() < 1e-12, "{diff}");
        }
    }

    #[test]
    fn many_states_at_once_propagate_as_each_alone() {
        let motion = CameraMotion {
            R_ne0: Rotation3::new(Vector3::new(-0.4, 0.1, 2.0)),
            w_e_radps: Vector3::new(0.3, 0.2, -0.5),
            v_c_ned_mps: Vector3::new(-1.0, 0.5, 0.3),
        };
        let f = TargetProcess::new(&motion, 0.12);
        // 7 columns: one full group of lanes and a padded one.
        let xs = SMatrix::<f64, N_X, 7>::from_fn(|i, p| 0.1 * (i as f64 + 1.0) * (1.0 + 0.3 * p as f64) - 0.2 * (i % 3) as f64);
        let all = f.propagate_columns(&xs);
        for p in 0..7 {
            let one = f.propagate(&xs.column(p).into_owned());
            assert_eq!(all.column(p), one.column(0), "column {p}");
        }
    }

    /// The dispatched path (AVX where the CPU has it) computes exactly the portable lanes.
    #[test]
    fn the_dispatched_propagation_is_bit_identical_to_the_portable_one() {
        let motion = CameraMotion {
            R_ne0: Rotation3::new(Vector3::new(0.7, -0.3, -1.2)),
            w_e_radps: Vector3::new(-0.2, 0.4, 0.1),
            v_c_ned_mps: Vector3::new(2.0, 0.5, -0.4),
        };
        for dt in [0.02, 0.17] {
            let f = TargetProcess::new(&motion, dt);
            let xs = SMatrix::<f64, N_X, 19>::from_fn(|i, p| 0.07 * (i as f64 + 1.0) * (1.0 + 0.11 * p as f64) - 0.1 * (p % 4) as f64);
            assert_eq!(f.propagate_columns(&xs), f.propagate_lanes(&xs), "dt {dt}");
        }
    }

    #[test]
    fn h_stays_finite_for_any_x3() {
        let target = TargetConfig { shape: Shape::Box, ..TargetConfig::default() };
        for shape in [ShapeGeometry::Flat { area_m2: 6.9 }, ShapeGeometry::new(&target, 0.0, &Matrix3::identity(), &Matrix3::identity())] {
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
