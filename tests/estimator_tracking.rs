//! Tracking without a controller: a target driving with varying speed and heading past a
//! camera whose motion is known (the synthetic stream: stand-off on the target's left,
//! roll/pitch/yaw wobble, 1 px edge noise, 5% dropouts). The filter must converge — position
//! error small after a few seconds — in both frames, both shapes and both area channels.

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
