//! Adaptive Q: stays within its bounds whatever Q0 is; only accepted updates enter the
//! window; and a step costs the same for N = 150 and N = 1500 — shown by counting the
//! window's scalar operations, not by timing.

use boxtrack::camera::Intrinsics;
use boxtrack::estimator::config::{QMethod, QWeighting};
use boxtrack::estimator::synthetic::{stream, Sample, SyntheticConfig};
use boxtrack::estimator::{EstimatorConfig, Fusion, TargetEstimator};
use boxtrack::geometry::CameraMount;

fn samples(n: usize) -> Vec<Sample> {
    let cfg = SyntheticConfig { steps: n, dropout_prob: 0.1, outlier_every: 53, ..SyntheticConfig::default() };
    stream(&cfg, &Intrinsics::default(), &CameraMount::default())
}

fn estimator(cfg: EstimatorConfig) -> TargetEstimator {
    TargetEstimator::new(cfg, Intrinsics::default(), CameraMount::default()).unwrap()
}

#[test]
fn q_stays_within_its_bounds_for_q0_wrong_by_100x_either_way() {
    let s = samples(2000);
    for (scale, weighting, method) in [
        (100.0, QWeighting::Uniform, QMethod::Paper),
        (0.01, QWeighting::Uniform, QMethod::Paper),
        (100.0, QWeighting::Fading, QMethod::Paper),
        (0.01, QWeighting::Fading, QMethod::Paper),
        (100.0, QWeighting::Uniform, QMethod::NisScale),
        (0.01, QWeighting::Uniform, QMethod::NisScale),
    ] {
        let mut cfg = EstimatorConfig::default();
        cfg.adaptive_q.method = method;
        cfg.q0_diag.iter_mut().for_each(|q| *q *= scale);
        cfg.adaptive_q.window_n = 100;
        cfg.adaptive_q.weighting = weighting;
        let (lo, hi) = (cfg.adaptive_q.floor_rel, cfg.adaptive_q.ceil_rel);
        let mut est = estimator(cfg);
        let mut adapted = 0;
        let mut moved = false;
        for x in &s {
            let rep = est.step(x.t_s, &x.vehicle, x.bbox.as_ref()).unwrap();
            adapted += rep.q_adapted as usize;
            let e = est.estimate().unwrap();
            for (i, q) in e.q_diag.iter().enumerate() {
                let q0 = cfg.q0_diag[i];
                assert!(*q >= lo * q0 * (1.0 - 1e-12) && *q <= hi * q0 * (1.0 + 1e-12), "{scale} {weighting:?} {method:?}: axis {i}: {q} vs Q0 {q0}");
                moved |= (*q - q0).abs() > 1e-3 * q0;
            }
            assert!(e.x.iter().chain(e.P.iter()).all(|v| v.is_finite()));
        }
        assert!(adapted > 1000 && moved, "{scale} {weighting:?} {method:?}: adapted {adapted} steps");
        println!("Q0 × {scale} {weighting:?}: counters {:?}", est.counters());
    }
}

#[test]
fn only_steps_that_fused_a_box_enter_the_window() {
    let s = samples(1000);
    let mut cfg = EstimatorConfig::default();
    cfg.adaptive_q.method = QMethod::Paper;
    let mut est = estimator(cfg);
    let mut fused = 0;
    for x in &s {
        if let Fusion::Fused { .. } = est.step(x.t_s, &x.vehicle, x.bbox.as_ref()).unwrap().fusion {
            fused += 1;
        }
    }
    let c = est.counters();
    assert!(c.camera_only > 0 && c.box_rejected > 0, "{c:?}");
    assert_eq!(c.q_samples, fused);
    assert_eq!(c.q_samples, c.fused);
}

#[test]
fn a_step_costs_the_same_for_a_window_of_150_and_of_1500() {
    // 4000 steps: ≈ 3500 fused, so both windows are full well before the end.
    let s = samples(4000);
    let mut per_step = Vec::new();
    for n in [150, 1500] {
        let mut cfg = EstimatorConfig::default();
        cfg.adaptive_q.window_n = n;
        cfg.adaptive_q.method = QMethod::Paper;
        let mut est = estimator(cfg);
        let mut ops = Vec::new();
        for x in &s {
            let before = est.q_window_ops();
            let rep = est.step(x.t_s, &x.vehicle, x.bbox.as_ref()).unwrap();
            if matches!(rep.fusion, Fusion::Fused { .. }) && rep.q_adapted {
                ops.push(est.q_window_ops() - before);
            }
        }
        assert!(ops.len() > 1000, "window {n}: {} adapted fused steps", ops.len());
        let (min, max) = (*ops.iter().min().unwrap(), *ops.iter().max().unwrap());
        assert_eq!(min, max, "window {n}: the cost of a full-window step varies: {min}..{max}");
        per_step.push(min);
    }
    assert_eq!(per_step[0], per_step[1], "operations per step: N=150 {} vs N=1500 {}", per_step[0], per_step[1]);
    assert!(per_step[0] > 0);
}
