//! Degenerate and hostile inputs: no panic, no non-finite output, and the counters say what
//! happened. (A non-positive-definite covariance is injected in `tracker`'s unit tests,
//! which can reach the state.)
//!
//! The paper's filter (`EstimatorConfig::paper()`): these tests exercise gating, coasting and
//! resets on the synthetic stream, whose flat model and paper R only the paper's large diagonal
//! feature Q makes consistent (with the structured default, 80 of 250 boxes fall outside the
//! gate: the flat model's bias on a 3-D box against a 500-px⁴ area variance).

use boxtrack::camera::{BoxPx, Intrinsics};
use boxtrack::estimator::synthetic::{stream, Sample, SyntheticConfig};
use boxtrack::estimator::{EstimatorConfig, EstimatorError, Fusion, ResetReason, TargetEstimator};
use boxtrack::geometry::CameraMount;

fn samples(n: usize) -> Vec<Sample> {
    let cfg = SyntheticConfig { steps: n, dropout_prob: 0.0, ..SyntheticConfig::default() };
    stream(&cfg, &Intrinsics::default(), &CameraMount::default())
}

fn estimator() -> TargetEstimator {
    TargetEstimator::new(EstimatorConfig::paper(), Intrinsics::default(), CameraMount::default()).unwrap()
}

fn assert_finite(est: &TargetEstimator) {
    if let Some(e) = est.estimate() {
        let all = e.x.iter().chain(e.P.iter()).chain(e.r_q_ned_m.iter()).chain(e.v_q_e_mps.iter()).chain(e.q_diag.iter());
        assert!(all.copied().all(f64::is_finite) && e.range_m.is_finite(), "{e:?}");
    }
}

/// Runs the first `n` samples; returns the estimator.
fn warmed(s: &[Sample], n: usize) -> TargetEstimator {
    let mut est = estimator();
    for x in &s[..n] {
        est.step(x.t_s, &x.vehicle, x.bbox.as_ref()).unwrap();
    }
    est
}

#[test]
fn non_finite_and_malformed_inputs_are_rejected_and_change_nothing() {
    let s = samples(200);
    let mut est = warmed(&s, 100);
    let before = est.estimate().unwrap();
    let x = &s[100];
    let nan_box = BoxPx { x0: f64::NAN, ..x.bbox.unwrap() };
    let inverted = BoxPx { x0: 300.0, x1: 200.0, y0: 100.0, y1: 200.0 };
    let mut nan_vehicle = x.vehicle;
    nan_vehicle.v_ned_mps.x = f64::INFINITY;
    assert!(matches!(est.step(x.t_s, &x.vehicle, Some(&nan_box)), Err(EstimatorError::MalformedBox(_))));
    assert!(matches!(est.step(x.t_s, &x.vehicle, Some(&inverted)), Err(EstimatorError::MalformedBox(_))));
    assert!(matches!(est.step(x.t_s, &nan_vehicle, x.bbox.as_ref()), Err(EstimatorError::NonFiniteInput { .. })));
    assert!(matches!(est.step(f64::NAN, &x.vehicle, x.bbox.as_ref()), Err(EstimatorError::NonFiniteInput { .. })));
    assert!(matches!(est.step(s[50].t_s, &x.vehicle, x.bbox.as_ref()), Err(EstimatorError::TimeWentBackwards { .. })));
    assert_eq!(est.estimate().unwrap(), before, "a rejected input must leave the state untouched");
    assert_eq!(est.counters().rejected_inputs, 5);
    assert_eq!(est.box_nis(x.t_s, &x.vehicle, &nan_box), None);
    // And the stream continues normally.
    est.step(x.t_s, &x.vehicle, x.bbox.as_ref()).unwrap();
    assert_finite(&est);
}

#[test]
fn a_100_sigma_outlier_is_gated_and_the_camera_position_still_fused() {
    let s = samples(300);
    let mut est = warmed(&s, 250);
    let x = &s[250];
    let b = x.bbox.unwrap();
    // 100 σ of the u row (σ_u = √20 px) to the right, and an area 100 σ off as well.
    let shift = 100.0 * 20f64.sqrt();
    let outlier = BoxPx { x0: b.x0 + shift, x1: b.x1 + shift + 30.0, ..b };
    let nis = est.box_nis(x.t_s, &x.vehicle, &outlier).unwrap();
    let good = est.box_nis(x.t_s, &x.vehicle, &b).unwrap();
    assert!(nis > 1000.0 && good < 11.345, "outlier nis {nis}, good nis {good}");
    let before = est.estimate().unwrap();
    let rep = est.step(x.t_s, &x.vehicle, Some(&outlier)).unwrap();
    assert!(matches!(rep.fusion, Fusion::BoxRejected { nis: n } if (n - nis).abs() < 1e-9 * nis), "{rep:?}");
    assert_eq!(est.counters().box_rejected, 1);
    let after = est.estimate().unwrap();
    // The position moved by no more than a prediction step's worth (the target drives at ≤ 3 m/s).
    assert!((after.r_q_ned_m - before.r_q_ned_m).norm() < 0.2, "{:?}", after.r_q_ned_m - before.r_q_ned_m);
    assert!((after.r_q_ned_m - x.target_centre_ned_m).norm() < 0.5);
    assert_finite(&est);
}

#[test]
fn dt_zero_and_a_ten_second_gap() {
    let s = samples(200);
    let mut est = warmed(&s, 100);
    let x = &s[99];
    // The same instant again: nothing to integrate, the box is fused again.
    let rep = est.step(x.t_s, &x.vehicle, x.bbox.as_ref()).unwrap();
    assert_eq!(rep.dt_s, 0.0);
    assert!(matches!(rep.fusion, Fusion::Fused { .. }), "{rep:?}");
    assert_finite(&est);
    // Ten seconds later: not integrated blindly; reset and restart from this box.
    let y = &s[150];
    let rep = est.step(x.t_s + 10.0, &y.vehicle, y.bbox.as_ref()).unwrap();
    assert!(matches!(rep.fusion, Fusion::Initialised { after_reset: Some(ResetReason::Gap { .. }) }), "{rep:?}");
    assert_eq!(est.counters().resets_gap, 1);
    assert_eq!(est.counters().initialisations, 2);
    assert_finite(&est);
    // Ten more seconds without a box: reset with nothing to restart from.
    let rep = est.step(x.t_s + 20.0, &y.vehicle, None).unwrap();
    assert!(matches!(rep.fusion, Fusion::Reset { reason: ResetReason::Gap { .. } }), "{rep:?}");
    assert!(est.estimate().is_none());
    assert_eq!(est.counters().resets_gap, 2);
}

#[test]
fn a_long_dropout_coasts_then_drops_the_estimate() {
    let s = samples(1500);
    let mut est = warmed(&s, 200);
    let mut coasted = 0;
    let mut reset_at = None;
    for x in &s[200..1500] {
        let rep = est.step(x.t_s, &x.vehicle, None).unwrap();
        assert_finite(&est);
        match rep.fusion {
            Fusion::CameraOnly => coasted += 1,
            Fusion::Reset { reason: ResetReason::Coast { .. } } => {
                reset_at.get_or_insert(x.t_s);
            }
            Fusion::Waiting => {}
            other => panic!("{other:?}"),
        }
    }
    let cfg = EstimatorConfig::paper();
    let reset_at = reset_at.expect("a coast longer than max_coast_s drops the estimate");
    assert!((reset_at - s[199].t_s - cfg.max_coast_s).abs() < 0.05, "reset at {reset_at}");
    assert!(coasted >= 495, "{coasted}");
    assert_eq!(est.counters().resets_coast, 1);
    assert_eq!(est.counters().camera_only, coasted);
    // A box brings it back.
    let x = &s[1499];
    let rep = est.step(x.t_s + 0.02, &x.vehicle, x.bbox.as_ref()).unwrap();
    assert!(matches!(rep.fusion, Fusion::Initialised { .. }));
}

#[test]
fn x3_near_zero_far_targets_and_tiny_boxes() {
    let s = samples(10);
    let x = &s[0];
    let mut est = estimator();
    // A 0.01 px² box means x3 < x3_min (a target beyond 1 km): not a usable first box.
    let (u, v) = (320.0, 240.0);
    let tiny = BoxPx { x0: u, y0: v, x1: u + 0.1, y1: v + 0.1 };
    let rep = est.step(x.t_s, &x.vehicle, Some(&tiny)).unwrap();
    assert_eq!(rep.fusion, Fusion::Waiting);
    // A 1 px² box: a target ≈ 317 m away. Track it while the camera races towards and away.
    let small = BoxPx { x0: u, y0: v, x1: u + 1.0, y1: v + 1.0 };
    let rep = est.step(x.t_s + 0.02, &x.vehicle, Some(&small)).unwrap();
    assert!(matches!(rep.fusion, Fusion::Initialised { .. }), "{rep:?}");
    let mut t = x.t_s + 0.02;
    let mut vehicle = x.vehicle;
    for k in 0..500 {
        t += 0.02;
        vehicle.v_ned_mps = nalgebra::Vector3::new(0.0, 0.0, if k % 100 < 50 { 30.0 } else { -30.0 });
        vehicle.r_ned_m += vehicle.v_ned_mps * 0.02;
        let b = (k % 7 != 0).then_some(small);
        est.step(t, &vehicle, b.as_ref()).unwrap();
        assert_finite(&est);
        if let Some(e) = est.estimate() {
            assert!(e.x[2].is_finite());
        }
    }
}

/// A box at the image's edge measures only the part inside the image, so a track started
/// from it sets a target the image cuts in half at √2 its range and off its centre (found
/// on `paper` with 4-s blackouts: a box cut on three sides started a track 14 m above the
/// ground, and the vehicle chased it to 0.26 d_exp of the car). No track starts from one,
/// on any side; the first box clear of the edges starts it.
#[test]
fn no_track_starts_from_a_box_cut_by_the_image_edge() {
    let s = samples(8);
    let b = s[0].bbox.unwrap();
    let cuts = [BoxPx { x0: 0.0, ..b }, BoxPx { x1: 640.0, ..b }, BoxPx { y0: 0.0, ..b }, BoxPx { y1: 480.0, ..b }];
    let mut est = estimator();
    for (x, cut) in s.iter().zip(cuts.iter()) {
        let rep = est.step(x.t_s, &x.vehicle, Some(cut)).unwrap();
        assert_eq!(rep.fusion, Fusion::Waiting, "{cut:?}");
        assert!(est.estimate().is_none());
    }
    let rep = est.step(s[4].t_s, &s[4].vehicle, s[4].bbox.as_ref()).unwrap();
    assert_eq!(rep.fusion, Fusion::Initialised { after_reset: None });
    assert!(est.estimate().is_some());
}
