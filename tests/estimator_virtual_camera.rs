#![allow(non_snake_case)]
//! The level virtual camera: a feature seen by a tilted camera and de-rotated into the
//! level camera (`geometry::rotate_feature` with `geometry::R_ec`) equals the same point
//! seen by the level camera — the centre exactly, the area to first order.
//!
//! Area bound tested: for a square patch of side `s` at depth `Z`, facing the level camera,
//! the de-rotated projected area (the true projected polygon, not a bounding box) differs
//! from the level camera's by a relative error ≤ 0.5·tilt·(s/Z)² (tilt in rad; observed
//! worst over these cases ≈ 0.21·tilt·(s/Z)²). The homography's Jacobian is exact at the
//! centre; over a symmetric patch its first-order variation cancels, leaving a term second
//! order in the patch's angular size and first order in the tilt.

use boxtrack::camera::{BoxPx, Intrinsics};
use boxtrack::estimator::synthetic::Rng;
use boxtrack::estimator::{EstimatorConfig, Fusion, TargetEstimator};
use boxtrack::geometry::{self, CameraMount, Frame, ImageFeature, VehicleState};
use nalgebra::{Rotation3, UnitQuaternion, Vector3};

fn vehicle(roll: f64, pitch: f64, yaw: f64) -> VehicleState {
    VehicleState {
        r_ned_m: Vector3::new(3.0, -2.0, -10.0),
        v_ned_mps: Vector3::zeros(),
        q_nb: UnitQuaternion::from_euler_angles(roll, pitch, yaw),
        w_b_radps: Vector3::zeros(),
    }
}

/// Normalised projection of a NED point into a camera with rotation `R_cn` at `r_c`.
fn project(R_cn: &Rotation3<f64>, r_c: &Vector3<f64>, p: &Vector3<f64>) -> (f64, f64) {
    let q = R_cn * (p - r_c);
    (q.x / q.z, q.y / q.z)
}

fn polygon_area(pts: &[(f64, f64)]) -> f64 {
    let n = pts.len();
    0.5 * (0..n).map(|i| pts[i].0 * pts[(i + 1) % n].1 - pts[(i + 1) % n].0 * pts[i].1).sum::<f64>().abs()
}

#[test]
fn centre_maps_exactly_and_area_to_first_order() {
    let mount = CameraMount::forward(-0.2, Vector3::new(0.1, 0.0, 0.05));
    let mut rng = Rng::new(3);
    for case in 0..400 {
        let tilt = rng.range(0.0, 0.35);
        let dir = rng.range(0.0, std::f64::consts::TAU);
        let v = vehicle(tilt * dir.cos(), tilt * dir.sin(), rng.range(-3.0, 3.0));
        let k = geometry::camera_kinematics(Frame::Level, &v, &mount);
        let R_vn = k.R_ne.inverse();
        let R_cn = geometry::R_nc(&v, &mount).inverse();
        let r_c = k.r_c_ned_m;
        let z = rng.range(3.0, 30.0);
        let centre = r_c + k.R_ne * Vector3::new(rng.range(-0.4, 0.4) * z, rng.range(-0.3, 0.3) * z, z);
        // A square patch facing the level camera.
        let s = rng.range(0.5, 5.0);
        let (ex, ey) = (k.R_ne * Vector3::x(), k.R_ne * Vector3::y());
        let corners: Vec<_> = [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
            .iter()
            .map(|(a, b)| centre + ex * (0.5 * s * a) + ey * (0.5 * s * b))
            .collect();
        let seen: Vec<_> = corners.iter().map(|p| project(&R_cn, &r_c, p)).collect();
        let level: Vec<_> = corners.iter().map(|p| project(&R_vn, &r_c, p)).collect();
        let (x1, x2) = project(&R_cn, &r_c, &centre);
        let f = ImageFeature { x1, x2, area_px2: polygon_area(&seen) };
        let g = geometry::rotate_feature(&f, &geometry::R_ec(Frame::Level, &v, &mount)).expect("in front");
        let (l1, l2) = project(&R_vn, &r_c, &centre);
        assert!((g.x1 - l1).abs() < 1e-12 && (g.x2 - l2).abs() < 1e-12, "case {case}: centre");
        let depth = (centre - r_c).dot(&(k.R_ne * Vector3::z()));
        let rel = (g.area_px2 - polygon_area(&level)).abs() / polygon_area(&level);
        let bound = 0.5 * tilt * (s / depth).powi(2);
        assert!(rel <= bound + 1e-12, "case {case}: tilt {tilt:.3}, s/Z {:.3}: relative area error {rel:.2e} > {bound:.2e}", s / depth);
    }
}

#[test]
fn the_level_estimator_sees_the_same_box_whatever_the_tilt() {
    // Two vehicles at the same place and yaw, one level and one tilted, looking at the same
    // point: the estimator's level-frame box centre is the same for both.
    let k = Intrinsics::default();
    let mount = CameraMount::default();
    let target = Vector3::new(10.0, 1.0, -9.0);
    let mut centres = Vec::new();
    for (roll, pitch) in [(0.0, 0.0), (0.15, -0.1)] {
        let v = vehicle(roll, pitch, 0.3);
        let R_cn = geometry::R_nc(&v, &mount).inverse();
        let (x1, x2) = project(&R_cn, &v.r_ned_m, &target);
        let (u, vv) = k.to_pixels(x1, x2);
        let b = BoxPx { x0: u - 20.0, y0: vv - 10.0, x1: u + 20.0, y1: vv + 10.0 };
        let mut est = TargetEstimator::new(EstimatorConfig::paper(), k, mount).unwrap();
        let rep = est.step(0.0, &v, Some(&b)).unwrap();
        assert!(matches!(rep.fusion, Fusion::Initialised { .. }));
        let e = est.estimate().unwrap();
        centres.push((e.x[0], e.x[1]));
    }
    assert!((centres[0].0 - centres[1].0).abs() < 1e-12 && (centres[0].1 - centres[1].1).abs() < 1e-12, "{centres:?}");
}
