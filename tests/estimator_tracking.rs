//! Tracking without a controller: a target driving with varying speed and heading past a
//! camera whose motion is known (the synthetic stream: stand-off on the target's left,
//! roll/pitch/yaw wobble, 1 px edge noise, 5% dropouts). The filter must converge — position
//! error small after a few seconds — in both frames, both shapes and both area channels.

#![allow(non_snake_case)] // frames in names: R_nc

use boxtrack::camera::Intrinsics;
use boxtrack::estimator::config::{AreaMeasurement, Shape, TargetConfig};
use boxtrack::estimator::synthetic::{stream, Sample, SyntheticConfig};
use boxtrack::estimator::{EstimatorConfig, Fusion, TargetEstimator};
use boxtrack::geometry::{CameraMount, Frame};

struct Errors {
    pos_rms_m: f64,
    vel_rms_mps: f64,
    first_pos_err_m: f64,
}

/// Runs the stream; RMS position (target centre) and velocity errors over `t ≥ from_s`.
fn run(cfg: EstimatorConfig, samples: &[Sample], from_s: f64) -> Errors {
    let mut est = TargetEstimator::new(cfg, Intrinsics::default(), CameraMount::default()).unwrap();
    let (mut sp, mut sv, mut n) = (0.0, 0.0, 0.0);
    let mut first_pos_err_m = None;
    for s in samples {
        let rep = est.step(s.t_s, &s.vehicle, s.bbox.as_ref()).unwrap();
        assert!(!matches!(rep.fusion, Fusion::Reset { .. }), "{rep:?}");
        let e = est.estimate().expect("the stream starts with a box");
        assert!(e.x.iter().chain(e.P.iter()).all(|v| v.is_finite()));
        first_pos_err_m.get_or_insert((e.r_q_ned_m - s.target_centre_ned_m).norm());
        if s.t_s >= from_s {
            sp += (e.r_q_ned_m - s.target_centre_ned_m).norm_squared();
            sv += (e.v_q_ned_mps - s.target_velocity_ned_mps).norm_squared();
            n += 1.0;
        }
    }
    assert_eq!(est.counters().resets_numerical + est.counters().resets_gap, 0);
    Errors { pos_rms_m: (sp / n).sqrt(), vel_rms_mps: (sv / n).sqrt(), first_pos_err_m: first_pos_err_m.unwrap() }
}

fn scene(shape: Shape) -> Vec<Sample> {
    let cfg = SyntheticConfig {
        steps: 1000,
        target: TargetConfig { shape, ..TargetConfig::default() },
        tilt_amplitude_rad: 0.02,
        ..SyntheticConfig::default()
    };
    stream(&cfg, &Intrinsics::default(), &CameraMount::default())
}

#[test]
fn converges_in_both_frames_both_shapes_and_both_area_channels() {
    for shape in [Shape::Flat, Shape::Box] {
        let samples = scene(shape);
        assert!(samples[0].bbox.is_some());
        for frame in [Frame::Level, Frame::Camera] {
            for area in [AreaMeasurement::Area, AreaMeasurement::Sqrt] {
                let mut cfg = EstimatorConfig { frame, area_measurement: area, ..EstimatorConfig::paper() };
                cfg.target.shape = shape;
                cfg.adaptive_q.enabled = false;
                let e = run(cfg, &samples, 5.0);
                let what = format!("{shape:?} {frame:?} {area:?}");
                println!("{what}: pos rms {:.3} m, vel rms {:.3} m/s, first {:.3} m", e.pos_rms_m, e.vel_rms_mps, e.first_pos_err_m);
                // Range ≈ 5.5 m: 0.25 m is 4.5%; the paper reports 7–14%.
                assert!(e.pos_rms_m < 0.25, "{what}: position rms {} m", e.pos_rms_m);
                assert!(e.vel_rms_mps < 0.4, "{what}: velocity rms {} m/s", e.vel_rms_mps);
            }
        }
    }
}

#[test]
fn converges_with_adaptive_q() {
    for shape in [Shape::Flat, Shape::Box] {
        let samples = scene(shape);
        let mut cfg = EstimatorConfig::paper();
        cfg.target.shape = shape;
        cfg.adaptive_q.window_n = 150;
        let e = run(cfg, &samples, 5.0);
        println!("{shape:?} adaptive: pos rms {:.3} m, vel rms {:.3} m/s", e.pos_rms_m, e.vel_rms_mps);
        assert!(e.pos_rms_m < 0.4, "{shape:?}: position rms {} m", e.pos_rms_m);
        assert!(e.vel_rms_mps < 1.0, "{shape:?}: velocity rms {} m/s", e.vel_rms_mps);
    }
}

#[test]
fn the_flat_model_reports_the_centre_not_the_visible_side() {
    let samples = scene(Shape::Flat);
    let mut cfg = EstimatorConfig::paper();
    cfg.adaptive_q.enabled = false;
    let mut est = TargetEstimator::new(cfg, Intrinsics::default(), CameraMount::default()).unwrap();
    let (mut to_centre, mut to_side, mut n) = (0.0, 0.0, 0.0);
    for s in &samples {
        est.step(s.t_s, &s.vehicle, s.bbox.as_ref()).unwrap();
        let e = est.estimate().unwrap();
        if s.t_s > 5.0 {
            to_centre += (e.r_q_ned_m - s.target_centre_ned_m).norm();
            to_side += (e.r_q_ned_m - s.visible_side_centre_ned_m).norm();
            n += 1.0;
        }
    }
    // The side centre is 0.9 m from the centre: the report must sit near the centre.
    assert!(to_centre / n < 0.5 * to_side / n, "centre {} side {}", to_centre / n, to_side / n);
}

#[test]
fn under_tilt_derolling_fixes_the_flat_model_and_the_box_model_needs_none() {
    // A multirotor wobbling by ±0.08 rad in roll and pitch: the rolled camera's box encloses
    // the rotated target. Without de-rolling, the flat model reads the inflated area as a
    // nearer target; the box model predicts the real camera's box, so it is unaffected.
    let tilted = |shape| {
        let cfg = SyntheticConfig { steps: 1000, tilt_amplitude_rad: 0.08, target: TargetConfig { shape, ..TargetConfig::default() }, ..SyntheticConfig::default() };
        stream(&cfg, &Intrinsics::default(), &CameraMount::default())
    };
    let rms = |shape, deroll, samples: &[Sample]| {
        let mut cfg = EstimatorConfig { box_deroll: deroll, ..EstimatorConfig::paper() };
        cfg.target.shape = shape;
        cfg.adaptive_q.enabled = false;
        run(cfg, samples, 5.0).pos_rms_m
    };
    let flat = tilted(Shape::Flat);
    let (raw, derolled) = (rms(Shape::Flat, false, &flat), rms(Shape::Flat, true, &flat));
    let boxed = rms(Shape::Box, false, &tilted(Shape::Box));
    println!("tilt 0.08 rad: flat {raw:.3} m without de-roll, {derolled:.3} m with; box model {boxed:.3} m");
    assert!(derolled < 0.4 * raw, "flat: {raw} -> {derolled}");
    assert!(boxed < 0.4 * raw && boxed < 0.12, "box model {boxed}");
}

/// A camera 6 m up, tilted 30° down, 10.8 m from a car driving across its view at 1 m/s,
/// 2 px of edge noise, the vehicle hovering alongside: mean position error (% of range)
/// after 20 s, with the box model's heading from the box's shape (the default) and from
/// the chord of travel. Seen from above, the range error of the area channel lies along
/// the ground, so a 1.5-m chord of travel turned the box model by 50–70°, the model then
/// predicted a car seen end-on, and range was 10–20 % out (docs/estimator.md, "Tracking
/// with no tuning").
fn tilted_camera_error_pct(heading_from_aspect: bool) -> f64 {
    use boxtrack::estimator::synthetic::{project_box, Rng};
    use boxtrack::geometry::VehicleState;
    use nalgebra::{UnitQuaternion, Vector3};
    let k = Intrinsics::default();
    let mount = CameraMount::forward(-30f64.to_radians(), Vector3::zeros());
    let mut cfg = EstimatorConfig::default();
    cfg.target.heading_from_aspect = heading_from_aspect;
    let t = cfg.target;
    let mut est = TargetEstimator::new(cfg, k, mount).unwrap();
    est.set_ground_d(Some(0.0));
    let mut rng = Rng::new(7);
    let dt_s = 1.0 / 30.0;
    let (mut sum, mut n) = (0.0, 0.0);
    for i in 0..3000 {
        let t_s = i as f64 * dt_s;
        let centre = Vector3::new(0.0, t_s, -0.5 * t.height_m);
        let r_c = Vector3::new(10.8, t_s, -6.0);
        let q_nb = UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::PI);
        let vehicle = VehicleState { r_ned_m: r_c, v_ned_mps: Vector3::new(0.0, 1.0, 0.0), q_nb, w_b_radps: Vector3::zeros() };
        let mut corners = Vec::new();
        for a in [-0.5, 0.5] {
            for b in [-0.5, 0.5] {
                for c in [-0.5, 0.5] {
                    corners.push(centre + Vector3::new(b * t.width_m, a * t.length_m, c * t.height_m));
                }
            }
        }
        let R_nc = q_nb.to_rotation_matrix() * mount.R_bc;
        let mut bbox = project_box(&k, &R_nc.inverse(), &r_c, &corners);
        if let Some(b) = bbox.as_mut() {
            b.x0 += 2.0 * rng.normal();
            b.x1 += 2.0 * rng.normal();
            b.y0 += 2.0 * rng.normal();
            b.y1 += 2.0 * rng.normal();
        }
        est.step(t_s, &vehicle, bbox.as_ref()).unwrap();
        let e = est.estimate().expect("a box in every frame");
        if t_s >= 20.0 {
            sum += (e.r_q_ned_m - centre).norm() / (centre - r_c).norm() * 100.0;
            n += 1.0;
        }
    }
    sum / n
}

#[test]
fn a_tilted_camera_holds_range_with_the_heading_from_the_box_shape() {
    let aspect = tilted_camera_error_pct(true);
    let chord = tilted_camera_error_pct(false);
    println!("tilted camera: box-shape heading {aspect:.2} %, chord heading {chord:.2} %");
    assert!(aspect < 1.0, "box-shape heading: mean position error {aspect:.2} % of range");
    // What the mechanism is for: the chord's heading loses range here.
    assert!(chord > 3.0 * aspect, "chord heading {chord:.2} % against box-shape heading {aspect:.2} %");
}
