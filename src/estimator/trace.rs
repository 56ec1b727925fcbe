//! A text trace of what the filter was fed, step by step, so another implementation of the
//! same filter (filterpy, `tests/golden/filterpy_ukf.py`; `benches/filterpy_compare.py`) can
//! replay it, and of what the filter produced, to compare against.
//!
//! Owns: the trace formats — v1 (`record`, documented in `tests/golden/filterpy_ukf.py`: the
//! paper's filter, flat model, no reset) and v2 (`record_replay`, documented in
//! `tests/golden/filterpy_default.py`: any shape, Q form, `nis_scale` and re-initialisation
//! after rejected boxes). Must never: do I/O (it returns text), or describe a stream the
//! replays cannot follow (a reset, a jittered Cholesky: such a trace is refused).

use std::fmt::Write as _;

use super::config::{AreaMeasurement, AreaNoise, ProcessNoise, QMethod, Shape};
use super::ResetReason;
use super::synthetic::Sample;
use super::{EstimatorConfig, Fusion, StateCovariance, StateVector, TargetEstimator};
use crate::camera::Intrinsics;
use crate::geometry::{self, CameraMount, Frame};

/// What the Rust filter produced at one step (after the first).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TracedStep {
    pub x: StateVector,
    pub P: StateCovariance,
    /// Q per reference step used.
    pub q: StateVector,
    /// 0 camera position only (or nothing), 1 box fused, 2 box rejected by the gate,
    /// 3 re-initialised from the box after `reinit_after_rejected` rejections (v2 only).
    pub fusion: u8,
    /// NIS of the box rows (NaN without a box, and at a re-initialisation).
    pub nis: f64,
    /// The box as the filter measured it (estimator frame) and its rows' detector variances
    /// (before the box model's heading term), when there was one (v2).
    pub measured_box: Option<(nalgebra::Vector3<f64>, nalgebra::Vector3<f64>)>,
}

/// Why a stream cannot be traced.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TraceError {
    #[error("the trace describes the flat model only")]
    NotFlat,
    #[error("the stream's first sample has no usable box")]
    NoFirstBox,
    #[error("step {step}: {what}")]
    Unreplayable { step: usize, what: String },
}

fn join<'a>(it: impl IntoIterator<Item = &'a f64>) -> String {
    it.into_iter().map(|v| format!("{v:e}")).collect::<Vec<_>>().join(" ")
}

/// Runs `samples` through a fresh estimator and returns the trace text and the results.
pub fn record(
    cfg: &EstimatorConfig,
    intrinsics: &Intrinsics,
    mount: &CameraMount,
    samples: &[Sample],
) -> Result<(String, Vec<TracedStep>), TraceError> {
    if cfg.target.shape != Shape::Flat {
        return Err(TraceError::NotFlat);
    }
    if cfg.manoeuvre.enabled {
        return Err(TraceError::Unreplayable { step: 0, what: "the manoeuvre models: trace v1 replays one filter".into() });
    }
    let mut est = TargetEstimator::new(*cfg, *intrinsics, *mount)
        .map_err(|e| TraceError::Unreplayable { step: 0, what: e.to_string() })?;
    let k = intrinsics;
    let a = &cfg.adaptive_q;
    let area_mode = match cfg.area_measurement {
        AreaMeasurement::Area => 0.0,
        AreaMeasurement::Sqrt => 1.0,
    };
    let params = [
        cfg.sigma.alpha,
        cfg.sigma.beta,
        cfg.sigma.kappa,
        k.fx,
        k.fy,
        k.cu,
        k.cv,
        cfg.target.side_area_m2(),
        area_mode,
        cfg.x3_min_per_m,
        cfg.nis_gate_box,
        a.enabled as u8 as f64,
        a.window_n as f64,
        a.floor_rel,
        a.ceil_rel,
        cfg.q_reference_dt_s,
    ];
    let mut text = String::from("# boxtrack estimator trace v1\n");
    // Writing to a String cannot fail.
    let _ = writeln!(text, "params {}", join(&params));
    let _ = writeln!(text, "q0 {}", join(&cfg.q0_diag));
    let _ = writeln!(text, "rrc {}", join(&cfg.r_diag[3..]));
    let mut out = Vec::with_capacity(samples.len());
    for (i, s) in samples.iter().enumerate() {
        let bad = |what: String| TraceError::Unreplayable { step: i, what };
        let rep = est.step(s.t_s, &s.vehicle, s.bbox.as_ref()).map_err(|e| bad(e.to_string()))?;
        let e = est.estimate().ok_or(TraceError::NoFirstBox)?;
        if i == 0 {
            let _ = writeln!(text, "x0 {}", join(e.x.iter()));
            let _ = writeln!(text, "P0 {}", join(e.P.transpose().iter()));
            continue;
        }
        let (fusion, nis) = match rep.fusion {
            Fusion::CameraOnly => (0, f64::NAN),
            Fusion::Fused { nis } => (1, nis),
            Fusion::BoxRejected { nis } => (2, nis),
            other => return Err(bad(format!("{other:?}"))),
        };
        let inp = rep.inputs.ok_or_else(|| bad("no inputs reported".into()))?;
        if !(rep.dt_s > 0.0) {
            return Err(bad("a zero interval".into()));
        }
        let m = &inp.motion;
        let _ = write!(
            text,
            "step {:e} {} {} {} {} {}",
            rep.dt_s,
            join(m.R_ne0.matrix().transpose().iter()),
            join(m.w_e_radps.iter()),
            join(m.v_c_ned_mps.iter()),
            join(inp.R_ne.matrix().transpose().iter()),
            join(inp.r_c_ned_m.iter()),
        );
        let _ = match inp.measured_box {
            Some(b) => writeln!(text, " 3 {} {}", join(b.z.iter()), join(b.r_diag.iter())),
            None => writeln!(text, " 0"),
        };
        out.push(TracedStep { x: e.x, P: e.P, q: e.q_diag, fusion, nis, measured_box: None });
    }
    if est.counters().cholesky_jitter > 0 {
        // filterpy has no jitter fallback (it raises): such a trace cannot be replayed.
        return Err(TraceError::Unreplayable { step: samples.len(), what: "a Cholesky needed jitter".into() });
    }
    Ok((text, out))
}

/// Runs `samples` through a fresh estimator with any configuration the v2 replay
/// (`tests/golden/filterpy_default.py`) follows, and returns the trace text and the results.
/// Refused: the paper's adaptive-Q method (v1 covers it), resets (gap, coast, numerical), a
/// zero interval, and any jittered Cholesky (filterpy has no fallback).
pub fn record_replay(
    cfg: &EstimatorConfig,
    intrinsics: &Intrinsics,
    mount: &CameraMount,
    samples: &[Sample],
) -> Result<(String, Vec<TracedStep>), TraceError> {
    let unreplayable = |step: usize, what: &str| TraceError::Unreplayable { step, what: what.to_owned() };
    if cfg.adaptive_q.enabled && cfg.adaptive_q.method == QMethod::Paper {
        return Err(unreplayable(0, "the paper's adaptive Q: trace v1 (`record`) replays it"));
    }
    if cfg.manoeuvre.enabled {
        return Err(unreplayable(0, "the manoeuvre models (`[estimator.manoeuvre]`, `imm.rs`): trace v2 replays one filter"));
    }
    // The size from the ground (`[estimator.size]`: the slow and direct samples, the ground
    // row) needs a ground height, which a trace never sets (`set_ground_d`): it is off here.

    let mut est = TargetEstimator::new(*cfg, *intrinsics, *mount).map_err(|e| unreplayable(0, &e.to_string()))?;
    let k = intrinsics;
    let a = &cfg.adaptive_q;
    let t = &cfg.target;
    let flag = |b: bool| if b { 1.0 } else { 0.0 };
    let r = &cfg.adaptive_r;
    let params: [(&str, f64); 39] = [
        ("alpha", cfg.sigma.alpha),
        ("beta", cfg.sigma.beta),
        ("kappa", cfg.sigma.kappa),
        ("fx", k.fx),
        ("fy", k.fy),
        ("cu", k.cu),
        ("cv", k.cv),
        ("width_px", k.width_px as f64),
        ("height_px", k.height_px as f64),
        ("level_frame", flag(cfg.frame == Frame::Level)),
        ("box_shape", flag(t.shape == Shape::Box)),
        ("length_m", t.length_m),
        ("width_m", t.width_m),
        ("height_m", t.height_m),
        ("sqrt_area", flag(cfg.area_measurement == AreaMeasurement::Sqrt)),
        ("edge_noise_r", flag(cfg.r_area == AreaNoise::EdgeNoise)),
        ("edge_noise_px", cfg.edge_noise_px),
        ("box_deroll", flag(cfg.box_deroll)),
        ("x3_min", cfg.x3_min_per_m),
        ("gate", cfg.nis_gate_box),
        ("structured_q", flag(cfg.process_noise == ProcessNoise::Structured)),
        ("feature_noise_rel", cfg.feature_noise_rel),
        ("vertical_accel_rel", cfg.vertical_accel_rel),
        ("ref_dt", cfg.q_reference_dt_s),
        ("nis_scale", flag(a.enabled && a.method == QMethod::NisScale)),
        ("window_n", a.window_n as f64),
        ("fading_b", a.fading_b),
        ("floor_rel", a.floor_rel),
        ("ceil_rel", a.ceil_rel),
        ("nis_gain", a.nis_gain),
        ("reinit_after_rejected", cfg.reinit_after_rejected as f64),
        ("coast_fuse_rc", flag(cfg.coast_fuse_rc)),
        ("inflate_max", cfg.nis_inflate_max),
        ("adaptive_r", flag(r.enabled)),
        ("ar_prior_samples", r.prior_samples),
        ("ar_memory_samples", r.memory_samples),
        ("ar_max_gap_s", r.max_gap_s),
        ("ar_floor_px", r.floor_px),
        ("ar_clip_sigma", r.clip_sigma),
    ];
    let mut text = String::from("# boxtrack estimator trace v2\n");
    for (name, v) in params {
        let _ = writeln!(text, "cfg {name} {v:e}");
    }
    let _ = writeln!(text, "q0 {}", join(&cfg.q0_diag));
    let _ = writeln!(text, "rdiag {}", join(&cfg.r_diag));
    let mut out = Vec::with_capacity(samples.len());
    let mut t_prev = f64::NAN;
    for (i, s) in samples.iter().enumerate() {
        let rep = est.step(s.t_s, &s.vehicle, s.bbox.as_ref()).map_err(|e| unreplayable(i, &e.to_string()))?;
        let e = est.estimate().ok_or(TraceError::NoFirstBox)?;
        let dt = s.t_s - t_prev;
        t_prev = s.t_s;
        if i == 0 {
            let _ = writeln!(text, "x0 {}", join(e.x.iter()));
            let _ = writeln!(text, "P0 {}", join(e.P.transpose().iter()));
            // The first box, which the detector-noise estimate has already taken in.
            if let Some(b) = s.bbox {
                let R_ec = geometry::R_ec(cfg.frame, &s.vehicle, mount);
                let _ = writeln!(text, "box0 {} {} {}", join(e.R_ne.matrix().transpose().iter()), join(R_ec.matrix().transpose().iter()), join(&[b.x0, b.y0, b.x1, b.y1]));
            }
            continue;
        }
        let (fusion, nis) = match rep.fusion {
            Fusion::CameraOnly => (0, f64::NAN),
            Fusion::Fused { nis } => (1, nis),
            Fusion::BoxRejected { nis } => (2, nis),
            Fusion::Initialised { after_reset: Some(ResetReason::Rejected { .. }) } => (3, f64::NAN),
            other => return Err(unreplayable(i, &format!("{other:?}"))),
        };
        let inp = rep.inputs.ok_or_else(|| unreplayable(i, "no inputs reported"))?;
        if !(dt > 0.0) {
            return Err(unreplayable(i, "a zero interval"));
        }
        let m = &inp.motion;
        let _ = write!(
            text,
            "step {:e} {} {} {} {} {} {} {:e} {:e}",
            dt,
            join(m.R_ne0.matrix().transpose().iter()),
            join(m.w_e_radps.iter()),
            join(m.v_c_ned_mps.iter()),
            join(inp.R_ne.matrix().transpose().iter()),
            join(inp.r_c_ned_m.iter()),
            join(inp.R_ec.matrix().transpose().iter()),
            inp.heading_rad,
            inp.heading_std_rad,
        );
        // The detector's box in real-camera pixels: the replay maps it itself.
        let _ = match (inp.measured_box, s.bbox) {
            (Some(_), Some(b)) => writeln!(text, " 1 {}", join(&[b.x0, b.y0, b.x1, b.y1])),
            _ => writeln!(text, " 0"),
        };
        if fusion == 3 {
            // Re-initialised from the box (held fixed in the replay: see the script).
            let _ = writeln!(text, "reinit {} {}", join(e.x.iter()), join(e.P.transpose().iter()));
        }
        let measured_box = inp.measured_box.map(|b| (b.z, b.r_diag));
        out.push(TracedStep { x: e.x, P: e.P, q: e.q_diag, fusion, nis, measured_box });
    }
    if est.counters().cholesky_jitter > 0 {
        return Err(unreplayable(samples.len(), "a Cholesky needed jitter"));
    }
    Ok((text, out))
}
