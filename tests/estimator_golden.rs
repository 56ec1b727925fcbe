#![allow(non_snake_case)]
//! Golden test: the estimator against filterpy's `UnscentedKalmanFilter` +
//! `MerweScaledSigmaPoints` on the paper's flat model (`tests/golden/filterpy_ukf.py`), and an
//! oracle for the default filter (below).
//!
//! Rust runs a ≥ 2000-step synthetic stream (dropouts, so partial updates happen; outliers,
//! so the gate rejects some boxes; tilt, so the level frame's mapping is exercised), writes
//! what the filter was fed each step, runs the Python script on it with
//! `$BOXTRACK_PYTHON` (default `python3`), and compares every step's state, covariance, Q
//! and fusion decision. Agreement: relative 1e-9, where "relative" is per element against
//! its natural scale — `|Δx_i| / max(|x_i|, σ_i)` and `|ΔP_ij| / sqrt(P⁻_ii P⁻_jj)`, with
//! `P⁻` the predicted covariance: the update computes `P = P⁻ − K S Kᵀ`, and where a
//! measurement is far more precise than the prior (the paper's R on `sqrt(a)` shrinks the
//! variance of `x3` a million-fold) both implementations can only agree to rounding of `P⁻`.
//! The worst difference against the posterior's own scale is printed as well.
//!
//! Without filterpy the test FAILS (run `bash .ci/run`, which builds `sitl/.venv`).
//!
//! # The oracle for the default filter (`the_default_filter_…`, `the_flat_variant_…`)
//!
//! `EstimatorConfig::default()` — the one configuration that flies (3-D box model, level
//! frame, structured Q, `nis_scale`, edge-noise area R, 2 px² centre variances, NIS gate,
//! re-initialisation after 10 rejected boxes, prediction only while coasting) — and its flat
//! variant (the paper's flat target and fixed R, the camera position fused while coasting:
//! the code paths the default does not reach) are replayed
//! through `tests/golden/filterpy_default.py` (trace v2, `trace::record_replay`) over the golden
//! stream with dropouts, single outliers and one burst of 16 shifted boxes (two
//! re-initialisations each).
//!
//! Checked against an independent reference — filterpy's sigma points, transforms and
//! update, with everything else written in numpy from its definition: the process model
//! (paper eq. `dynamic`, RK4), the structured (or diagonal) Q at the prior mean, the
//! `nis_scale` rule (fading NIS mean, integrator, clip), the measured box's mapping into the
//! estimator frame (rotation of the centre, 1/q3³ on the area, de-roll for the flat model),
//! the box rows of h (flat closed form, or the bounding box of the 8 projected corners), R
//! (fixed or from edge noise, plus the heading term `J Jᵀ σ_ψ²` of the box model), the NIS
//! gate decision, what is fused with and without a box, and the re-initialisation decision
//! (after `reinit_after_rejected` rejections in a row). Compared each step: the decision,
//! NIS, x, P, Q per reference step, the measured box and its detector variances.
//!
//! Held fixed (taken from the Rust through the trace, for want of a meaningful independent
//! reference: they are the tracker's own heuristics or frame bookkeeping): the camera motion
//! over each interval and the frames (`R_ne`, `w_e`, `v_c`, `r_c`, `R_ec`), the box model's
//! heading and its σ (derived from the track's travel), the initial belief, and the belief
//! after a re-initialisation — of which the oracle checks what the definition fixes: the
//! velocity block kept, `r_q = r_c + R_ne [x1, x2, 1]/x3`, and (flat) the features from the
//! box. The central-difference step of the heading term (0.01 rad) is a constant of the
//! definition, restated in the script.

use std::path::PathBuf;
use std::process::Command;

use boxtrack::camera::Intrinsics;
use boxtrack::estimator::config::{AreaMeasurement, AreaNoise, Shape};
use boxtrack::estimator::synthetic::{stream, SyntheticConfig};
use boxtrack::estimator::trace::{record, record_replay, TracedStep};
use boxtrack::estimator::EstimatorConfig;
use boxtrack::geometry::{CameraMount, Frame};

const TOL: f64 = 1e-9;

/// Runs the estimator and returns the trace text and Rust's per-step results.
fn rust_run(cfg: EstimatorConfig, steps: usize) -> (String, Vec<TracedStep>) {
    let k = Intrinsics::default();
    let scene = SyntheticConfig { steps, dropout_prob: 0.1, outlier_every: 97, tilt_amplitude_rad: 0.08, ..SyntheticConfig::default() };
    let samples = stream(&scene, &k, &CameraMount::default());
    let (text, out) = record(&cfg, &k, &CameraMount::default(), &samples).unwrap();
    let count = |f: u8| out.iter().filter(|s| s.fusion == f).count();
    assert!(count(0) > 50 && count(2) > 5 && count(1) > 1500, "partial updates and gating must be covered");
    if cfg.adaptive_q.enabled {
        let moved = out.iter().any(|s| s.q.iter().zip(cfg.q0_diag.iter()).any(|(q, q0)| q != q0));
        assert!(moved, "adaptive Q never left Q0");
    }
    (text, out)
}

fn python() -> String {
    std::env::var("BOXTRACK_PYTHON").unwrap_or_else(|_| "python3".to_owned())
}

fn run_python(input: &str, tag: &str) -> Vec<Vec<f64>> {
    run_script("filterpy_ukf.py", input, tag)
}

fn run_script(name: &str, input: &str, tag: &str) -> Vec<Vec<f64>> {
    let dir = std::env::temp_dir().join(format!("boxtrack-golden-{}-{tag}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (inp, outp) = (dir.join("in.txt"), dir.join("out.txt"));
    std::fs::write(&inp, input).unwrap();
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/golden").join(name);
    let py = python();
    let probe = Command::new(&py).args(["-c", "import filterpy, numpy"]).output();
    match probe {
        Ok(o) if o.status.success() => {}
        _ => panic!(
            "the golden test needs Python with filterpy: `{py}` cannot import it. Run `bash .ci/run` \
             (it builds sitl/.venv) or set BOXTRACK_PYTHON to an interpreter with sitl/requirements.txt"
        ),
    }
    let o = Command::new(&py).arg(&script).arg(&inp).arg(&outp).output().unwrap();
    assert!(o.status.success(), "{name} failed:\n{}", String::from_utf8_lossy(&o.stderr));
    let text = std::fs::read_to_string(&outp).unwrap();
    if std::env::var_os("BOXTRACK_GOLDEN_KEEP").is_none() {
        std::fs::remove_dir_all(&dir).ok();
    }
    text.lines().map(|l| l.split_whitespace().map(|t| t.parse::<f64>().unwrap()).collect()).collect()
}

fn compare(cfg: EstimatorConfig, tag: &str) {
    let (input, rust) = rust_run(cfg, 2500);
    let py = run_python(&input, tag);
    assert_eq!(py.len(), rust.len());
    let (mut worst_x, mut worst_P, mut worst_q, mut worst_P_post) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    for (k, (r, p)) in rust.iter().zip(py.iter()).enumerate() {
        let (px, pP, pq, prior) = (&p[0..9], &p[9..90], &p[90..99], &p[101..110]);
        assert_eq!(r.fusion as f64, p[99], "fusion decision differs at step {k}");
        let (rx, rP, rq) = (r.x.as_slice(), r.P.transpose(), r.q.as_slice());
        let rP = rP.as_slice();
        if r.fusion != 0 {
            assert!((r.nis - p[100]).abs() <= TOL * r.nis.max(1.0), "nis at step {k}: {} vs {}", r.nis, p[100]);
        }
        for i in 0..9 {
            let scale = rx[i].abs().max(rP[i * 9 + i].sqrt());
            worst_x = worst_x.max((rx[i] - px[i]).abs() / scale);
            worst_q = worst_q.max((rq[i] - pq[i]).abs() / rq[i]);
            for j in 0..9 {
                let diff = (rP[i * 9 + j] - pP[i * 9 + j]).abs();
                worst_P = worst_P.max(diff / (prior[i] * prior[j]).sqrt());
                worst_P_post = worst_P_post.max(diff / (rP[i * 9 + i] * rP[j * 9 + j]).sqrt());
            }
        }
    }
    println!(
        "{tag}: worst relative difference x {worst_x:.2e}, P {worst_P:.2e} (against P's own scale {worst_P_post:.2e}), \
         Q {worst_q:.2e} over {} steps",
        rust.len()
    );
    assert!(worst_x < TOL && worst_P < TOL && worst_q < TOL, "{tag}: x {worst_x:e} P {worst_P:e} Q {worst_q:e}");
}

#[test]
fn matches_filterpy_with_constant_q_in_the_level_frame() {
    let mut cfg = EstimatorConfig::paper();
    cfg.adaptive_q.enabled = false;
    compare(cfg, "constant-q-level");
}

#[test]
fn matches_filterpy_with_adaptive_q_in_the_camera_frame_measuring_sqrt_area() {
    let mut cfg = EstimatorConfig { frame: Frame::Camera, area_measurement: AreaMeasurement::Sqrt, ..EstimatorConfig::paper() };
    cfg.adaptive_q.window_n = 100;
    compare(cfg, "adaptive-q-camera-sqrt");
}

#[test]
fn matches_filterpy_with_the_paper_defaults() {
    compare(EstimatorConfig::paper(), "paper-defaults");
}

// ---------------------------------------------------------------------------------------
// The oracle for the default filter (`tests/golden/filterpy_default.py`, trace v2).

/// Runs `cfg` over the golden stream with a burst of shifted boxes (so that
/// `reinit_after_rejected` fires) and replays it through the oracle.
/// Agreement for the default filter, in the same per-element relative measure as `TOL`.
/// Looser than the paper's 1e-9 because rounding is amplified more: the structured Q gives
/// the target position no noise of its own, so right after an initialisation the prior's
/// correlation matrix has a condition number up to 1.6e5 (default) / 6e4 (flat), against
/// ≈ 60 at the median, and the fixed 500 px⁴ area R (flat) shrinks x3's variance by ~10⁶
/// in one update. Measured: Rust against the oracle 2.1e-10 (x) / 6.5e-10 (P) worst over
/// 2,499 steps (default), 1.4e-9 / 4.2e-10 (flat); and the oracle against ITSELF with x0
/// and P0 perturbed by one ulp, 1e-11 (default) / 2.5e-10 (flat) — that is the rounding
/// floor of two exact implementations. 1e-7 is 70× the worst measured; the smallest model
/// error tried moves the NIS within the first steps by ≥ 9e-5 relative (edge-noise R 1% high:
/// 9e-5; `nis_scale` gain 1% high: 2.5e-4 at its first adaptation; heading-term step 0.02
/// instead of 0.01: 7e-3; heading rotation sign flipped, in either implementation: 1e-1),
/// three orders above the tolerance, each of which fails the test.
const TOL_DEFAULT: f64 = 1e-7;

fn compare_default(cfg: EstimatorConfig, scene: SyntheticConfig, tag: &str) {
    let k = Intrinsics::default();
    let mut samples = stream(&scene, &k, &CameraMount::default());
    // 16 frames of boxes 100 px lower (and clear of the image's edge, from which no track
    // starts): beyond the inflation's reach, the gate rejects them until the filter
    // re-initialises from one, then rejects the true boxes after the burst until it
    // re-initialises again.
    for s in &mut samples[1300..1316] {
        if let Some(b) = s.bbox.as_mut() {
            b.y0 += 100.0;
            b.y1 += 100.0;
            assert!(b.y1 < 470.0, "{b:?}");
        }
    }
    let (input, rust) = record_replay(&cfg, &k, &CameraMount::default(), &samples).unwrap();
    let count = |f: u8| rust.iter().filter(|s| s.fusion == f).count();
    println!("{tag}: fusion counts none {} fused {} rejected {} reinit {}", count(0), count(1), count(2), count(3));
    assert!(count(0) > 50 && count(1) > 1500 && count(2) > 15 && count(3) >= 1, "dropouts, gating and re-initialisation must be covered");
    let inflated = rust.iter().filter(|s| s.fusion == 1 && s.nis > cfg.nis_gate_box).count();
    println!("{tag}: {inflated} boxes fused with an inflated R");
    assert!(cfg.nis_inflate_max <= cfg.nis_gate_box || inflated > 5, "the inflated update must be covered ({inflated})");
    let q_moved = rust.iter().filter(|s| s.q.iter().zip(cfg.q0_diag.iter()).any(|(q, q0)| q != q0)).count();
    assert!(q_moved > 1000, "nis_scale must be active for most of the stream ({q_moved} steps)");
    let py = run_script("filterpy_default.py", &input, tag);
    assert_eq!(py.len(), rust.len());
    let (mut worst_x, mut worst_P, mut worst_q, mut worst_z, mut worst_reinit) = (0.0f64, 0.0f64, 0.0f64, 0.0f64, 0.0f64);
    for (k, (r, p)) in rust.iter().zip(py.iter()).enumerate() {
        let (px, pP, pq, prior) = (&p[0..9], &p[9..90], &p[90..99], &p[101..110]);
        assert_eq!(r.fusion as f64, p[99], "{tag}: fusion decision differs at step {k} (Rust NIS {}, oracle {})", r.nis, p[100]);
        if r.fusion == 1 || r.fusion == 2 {
            assert!((r.nis - p[100]).abs() <= TOL_DEFAULT * r.nis.max(1.0), "{tag}: nis at step {k}: {} vs {}", r.nis, p[100]);
        }
        if r.fusion == 3 {
            worst_reinit = worst_reinit.max(p[116]);
        }
        match r.measured_box {
            Some((z, rd)) => {
                for i in 0..3 {
                    worst_z = worst_z.max((z[i] - p[110 + i]).abs() / z[i].abs().max(rd[i].sqrt()));
                    worst_z = worst_z.max((rd[i] - p[113 + i]).abs() / rd[i]);
                }
            }
            None => assert!(p[110].is_nan(), "{tag}: the oracle mapped a box the Rust did not use at step {k}"),
        }
        let (rx, rP, rq) = (r.x.as_slice(), r.P.transpose(), r.q.as_slice());
        let rP = rP.as_slice();
        for i in 0..9 {
            let scale = rx[i].abs().max(rP[i * 9 + i].sqrt());
            worst_x = worst_x.max((rx[i] - px[i]).abs() / scale);
            worst_q = worst_q.max((rq[i] - pq[i]).abs() / rq[i]);
            for j in 0..9 {
                worst_P = worst_P.max((rP[i * 9 + j] - pP[i * 9 + j]).abs() / (prior[i] * prior[j]).sqrt());
            }
        }
    }
    println!(
        "{tag}: worst relative difference x {worst_x:.2e}, P {worst_P:.2e}, Q {worst_q:.2e}, measured box {worst_z:.2e}, \
         re-initialisation {worst_reinit:.2e} over {} steps",
        rust.len()
    );
    assert!(
        worst_x < TOL_DEFAULT && worst_P < TOL_DEFAULT && worst_q < TOL_DEFAULT && worst_z < TOL_DEFAULT && worst_reinit < TOL_DEFAULT,
        "{tag}: x {worst_x:e} P {worst_P:e} Q {worst_q:e} box {worst_z:e} reinit {worst_reinit:e}"
    );
}

fn golden_scene() -> SyntheticConfig {
    SyntheticConfig { steps: 2500, dropout_prob: 0.1, outlier_every: 97, tilt_amplitude_rad: 0.08, ..SyntheticConfig::default() }
}

/// The one configuration boxtrack flies (`EstimatorConfig::default()`, what every scenario and
/// shipped config runs and `boxtrack envelope` measures): the box model, edge-noise area R,
/// 2 px² centre variances, no camera-position fusion while coasting.
///
/// Without its second model (`[estimator.manoeuvre]`): the oracle replays one filter. The
/// IMM's own arithmetic (mixing, likelihoods, combination) is tested in `estimator::imm`,
/// and each of its two filters is this one (the manoeuvre model only scales Q's
/// acceleration).
#[test]
fn the_default_filter_matches_its_filterpy_oracle() {
    let mut cfg = EstimatorConfig::default();
    cfg.manoeuvre.enabled = false;
    assert_eq!((cfg.target.shape, cfg.r_area, cfg.coast_fuse_rc), (Shape::Box, AreaNoise::EdgeNoise, false), "the oracle's scene is the box model's");
    let scene = SyntheticConfig { edge_noise_px: cfg.edge_noise_px, target: cfg.target, ..golden_scene() };
    compare_default(cfg, scene, "default");
}

/// The same filter with the paper's measurement model: the flat target, the fixed R
/// (`20, 20, 500 px⁴`) and the camera position fused while coasting — the oracle's flat rows
/// of h, the box de-roll, the fixed area R and the box-less r_c update, which the default
/// does not reach.
#[test]
fn the_flat_variant_matches_its_filterpy_oracle() {
    let mut cfg = EstimatorConfig { r_area: AreaNoise::Fixed, coast_fuse_rc: true, ..EstimatorConfig::default() };
    cfg.r_diag = [20.0, 20.0, 500.0, 1e-4, 1e-4, 1e-4];
    cfg.target.shape = Shape::Flat;
    cfg.manoeuvre.enabled = false;
    compare_default(cfg, golden_scene(), "flat");
}
