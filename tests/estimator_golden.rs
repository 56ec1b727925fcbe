#![allow(non_snake_case)]
//! Golden test: the estimator against filterpy's `UnscentedKalmanFilter` +
//! `MerweScaledSigmaPoints` on the paper's flat model (`tests/golden/filterpy_ukf.py`).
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

use std::fmt::Write as _;
use std::path::PathBuf;
use std::process::Command;

use boxtrack::camera::Intrinsics;
use boxtrack::estimator::config::AreaMeasurement;
use boxtrack::estimator::synthetic::{stream, SyntheticConfig};
use boxtrack::estimator::{EstimatorConfig, Fusion, TargetEstimator};
use boxtrack::geometry::{CameraMount, Frame};

const TOL: f64 = 1e-9;

fn join<'a>(it: impl IntoIterator<Item = &'a f64>) -> String {
    it.into_iter().map(|v| format!("{v:e}")).collect::<Vec<_>>().join(" ")
}

struct RustStep {
    x: Vec<f64>,
    P: Vec<f64>,
    q: Vec<f64>,
    fusion: u8,
    nis: f64,
}

/// Runs the estimator and returns the Python input text and Rust's per-step results.
fn rust_run(cfg: EstimatorConfig, steps: usize) -> (String, Vec<RustStep>) {
    let k = Intrinsics::default();
    let scene = SyntheticConfig { steps, dropout_prob: 0.1, outlier_every: 97, tilt_amplitude_rad: 0.08, ..SyntheticConfig::default() };
    let samples = stream(&scene, &k, &CameraMount::default());
    let mut est = TargetEstimator::new(cfg, k, CameraMount::default()).unwrap();
    let mut text = String::from("# boxtrack golden stream v1\n");
    let a = &cfg.adaptive_q;
    let area_mode = match cfg.area_measurement {
        AreaMeasurement::Area => 0.0,
        AreaMeasurement::Sqrt => 1.0,
    };
    let params = [
        cfg.sigma.alpha, cfg.sigma.beta, cfg.sigma.kappa, k.fx, k.fy, k.cu, k.cv, cfg.target.side_area_m2(),
        area_mode, cfg.x3_min_per_m, cfg.nis_gate_box, a.enabled as u8 as f64, a.window_n as f64,
        a.floor_rel, a.ceil_rel, cfg.q_reference_dt_s,
    ];
    writeln!(text, "params {}", join(&params)).unwrap();
    writeln!(text, "q0 {}", join(&cfg.q0_diag)).unwrap();
    writeln!(text, "rrc {}", join(&cfg.r_diag[3..])).unwrap();
    let mut out = Vec::new();
    for (i, s) in samples.iter().enumerate() {
        let rep = est.step(s.t_s, &s.vehicle, s.bbox.as_ref()).unwrap();
        let e = est.estimate().unwrap();
        if i == 0 {
            assert!(matches!(rep.fusion, Fusion::Initialised { .. }));
            writeln!(text, "x0 {}", join(e.x.iter())).unwrap();
            writeln!(text, "P0 {}", join(e.P.transpose().iter())).unwrap();
            continue;
        }
        let inp = rep.inputs.expect("a tracking step reports its inputs");
        let m = &inp.motion;
        let mut line = format!(
            "step {:e} {} {} {} {} {}",
            rep.dt_s,
            join(m.R_ne0.matrix().transpose().iter()),
            join(m.w_e_radps.iter()),
            join(m.v_c_ned_mps.iter()),
            join(inp.R_ne.matrix().transpose().iter()),
            join(inp.r_c_ned_m.iter()),
        );
        match inp.measured_box {
            Some(b) => write!(line, " 3 {} {}", join(b.z.iter()), join(b.r_diag.iter())).unwrap(),
            None => line.push_str(" 0"),
        }
        writeln!(text, "{line}").unwrap();
        let (fusion, nis) = match rep.fusion {
            Fusion::CameraOnly => (0, f64::NAN),
            Fusion::Fused { nis } => (1, nis),
            Fusion::BoxRejected { nis } => (2, nis),
            other => panic!("unexpected {other:?} at step {i}"),
        };
        out.push(RustStep {
            x: e.x.iter().copied().collect(),
            P: e.P.transpose().iter().copied().collect(),
            q: e.q_diag.iter().copied().collect(),
            fusion,
            nis,
        });
    }
    let c = est.counters();
    assert!(c.camera_only > 50 && c.box_rejected > 5 && c.fused > 1500, "{c:?}");
    assert_eq!(c.resets_numerical + c.resets_gap + c.resets_coast + c.cholesky_jitter, 0, "{c:?}");
    if cfg.adaptive_q.enabled {
        assert!(rep_adapted_somewhere(&out, &cfg), "adaptive Q never left Q0");
    }
    (text, out)
}

fn rep_adapted_somewhere(out: &[RustStep], cfg: &EstimatorConfig) -> bool {
    out.iter().any(|s| s.q.iter().zip(cfg.q0_diag.iter()).any(|(q, q0)| q != q0))
}

fn python() -> String {
    std::env::var("BOXTRACK_PYTHON").unwrap_or_else(|_| "python3".to_owned())
}

fn run_python(input: &str, tag: &str) -> Vec<Vec<f64>> {
    let dir = std::env::temp_dir().join(format!("boxtrack-golden-{}-{tag}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (inp, outp) = (dir.join("in.txt"), dir.join("out.txt"));
    std::fs::write(&inp, input).unwrap();
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/golden/filterpy_ukf.py");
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
    assert!(o.status.success(), "filterpy_ukf.py failed:\n{}", String::from_utf8_lossy(&o.stderr));
    let text = std::fs::read_to_string(&outp).unwrap();
    std::fs::remove_dir_all(&dir).ok();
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
        if r.fusion != 0 {
            assert!((r.nis - p[100]).abs() <= TOL * r.nis.max(1.0), "nis at step {k}: {} vs {}", r.nis, p[100]);
        }
        for i in 0..9 {
            let scale = r.x[i].abs().max(r.P[i * 9 + i].sqrt());
            worst_x = worst_x.max((r.x[i] - px[i]).abs() / scale);
            worst_q = worst_q.max((r.q[i] - pq[i]).abs() / r.q[i]);
            for j in 0..9 {
                let diff = (r.P[i * 9 + j] - pP[i * 9 + j]).abs();
                worst_P = worst_P.max(diff / (prior[i] * prior[j]).sqrt());
                worst_P_post = worst_P_post.max(diff / (r.P[i * 9 + i] * r.P[j * 9 + j]).sqrt());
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
    let mut cfg = EstimatorConfig::default();
    cfg.adaptive_q.enabled = false;
    compare(cfg, "constant-q-level");
}

#[test]
fn matches_filterpy_with_adaptive_q_in_the_camera_frame_measuring_sqrt_area() {
    let mut cfg = EstimatorConfig { frame: Frame::Camera, area_measurement: AreaMeasurement::Sqrt, ..EstimatorConfig::default() };
    cfg.adaptive_q.window_n = 100;
    compare(cfg, "adaptive-q-camera-sqrt");
}

#[test]
fn matches_filterpy_with_the_paper_defaults() {
    compare(EstimatorConfig::default(), "paper-defaults");
}
