//! The divergence guard (`[estimator.guard]`): an estimate outside the physical bounds is
//! never returned, the filter resets with `ResetReason::Diverged`, and no setpoint is computed
//! from such an estimate.

use boxtrack::camera::Intrinsics;
use boxtrack::estimator::synthetic::{stream, SyntheticConfig};
use boxtrack::estimator::config::{AreaNoise, Shape};
use boxtrack::estimator::{EstimatorConfig, Fusion, ResetReason, TargetEstimator};
use boxtrack::geometry::CameraMount;
use boxtrack::sim::closed_loop::{run, Variant};
use boxtrack::sim::scenario::Scenario;

/// With `max_range_m` below the synthetic target's range, the box that would initialise the
/// filter is dropped at once: no estimate, a `Diverged { range }` reset, every step.
#[test]
fn a_box_that_puts_the_target_beyond_the_range_bound_is_not_an_estimate() {
    let cfg = SyntheticConfig { steps: 5, dropout_prob: 0.0, ..SyntheticConfig::default() };
    let s = stream(&cfg, &Intrinsics::default(), &CameraMount::default());
    let mut ecfg = EstimatorConfig::default();
    ecfg.guard.max_range_m = 2.0;
    let mut est = TargetEstimator::new(ecfg, Intrinsics::default(), CameraMount::default()).unwrap();
    for x in &s {
        let rep = est.step(x.t_s, &x.vehicle, x.bbox.as_ref()).unwrap();
        assert!(matches!(rep.fusion, Fusion::Reset { reason: ResetReason::Diverged { what: "range", .. } }), "{rep:?}");
        assert!(est.estimate().is_none());
    }
    assert_eq!(est.counters().resets_diverged, 5);
    // The default bound lets the same stream initialise.
    let mut est = TargetEstimator::new(EstimatorConfig::default(), Intrinsics::default(), CameraMount::default()).unwrap();
    let rep = est.step(s[0].t_s, &s[0].vehicle, s[0].bbox.as_ref()).unwrap();
    assert!(matches!(rep.fusion, Fusion::Initialised { .. }), "{rep:?}");
}

/// A bound tighter than the target's real speed: every time the estimated speed passes it the
/// filter resets, and no estimate above it is ever returned.
#[test]
fn a_speed_bound_is_never_exceeded_by_a_returned_estimate() {
    let cfg = SyntheticConfig { steps: 600, dropout_prob: 0.0, ..SyntheticConfig::default() };
    let s = stream(&cfg, &Intrinsics::default(), &CameraMount::default());
    let mut ecfg = EstimatorConfig::paper();
    ecfg.guard.max_speed_mps = 0.5;
    let mut est = TargetEstimator::new(ecfg, Intrinsics::default(), CameraMount::default()).unwrap();
    for x in &s {
        est.step(x.t_s, &x.vehicle, x.bbox.as_ref()).unwrap();
        if let Some(e) = est.estimate() {
            assert!(e.v_q_ned_mps.norm() <= 0.5, "t {}: {} m/s returned", x.t_s, e.v_q_ned_mps.norm());
        }
    }
    assert!(est.counters().resets_diverged > 0, "{:?}", est.counters());
}

/// The case: the estimator's defaults as they were then (the paper's 500-px⁴ area
/// noise, the flat model, camera position fused while coasting; the defaults are now the box
/// model the scenarios flew) on `paper` with 6 px of edge noise, seed 1 — the
/// target is lost again and again. With today's flight core the worst unguarded estimate is
/// no longer 10⁷⁰ m away, but it says the sedan drives at ~18 m/s (it never exceeds 4): so
/// the guard is set to 10 m/s here and must hold it. Unguarded, the same run returns
/// estimates above 10 m/s; guarded, no estimate the flight core holds (the one its setpoints
/// act on) is ever beyond the bounds, and every setpoint is finite and within the envelope.
#[test]
fn the_defaults_at_6_px_never_fly_an_absurd_estimate() {
    let (mut s, _) = Scenario::load("paper").unwrap();
    s.duration_s = 30.0;
    s.estimator = EstimatorConfig { r_area: AreaNoise::Fixed, coast_fuse_rc: true, ..EstimatorConfig::default() };
    s.estimator.r_diag = [20.0, 20.0, 500.0, 1e-4, 1e-4, 1e-4];
    s.estimator.target.shape = Shape::Flat;
    s.detector.edge_noise_px = 6.0;
    let fastest = |s: &Scenario| {
        let out = run(s, &Variant { seed: Some(1), ..Variant::default() }, &mut |_| {}).unwrap();
        let v = out.samples.iter().filter_map(|x| x.est_v_ned_mps).map(|v| v.norm()).fold(0.0, f64::max);
        (out, v)
    };
    let mut unguarded = s.clone();
    unguarded.estimator.guard.max_speed_mps = 1e4;
    let (_, v) = fastest(&unguarded);
    assert!(v > 10.0, "the case must be absurd without the guard: {v} m/s");

    s.estimator.guard.max_speed_mps = 10.0;
    let g = s.estimator.guard;
    let (out, v) = fastest(&s);
    assert!(v <= 10.0, "{v} m/s returned");
    for x in &out.samples {
        if let Some(r) = x.est_r_ned_m {
            let range = (r - x.r_c_ned_m).norm();
            assert!(range.is_finite() && range <= g.max_range_m, "t {}: range {range} m", x.t_s);
        }
        let sp = x.setpoint;
        assert!(sp.is_finite(), "t {}: {sp:?}", x.t_s);
        assert!(sp.v_ned_mps.xy().norm() <= s.envelope.max_horizontal_speed_mps + 1e-9, "t {}: {sp:?}", x.t_s);
    }
}
