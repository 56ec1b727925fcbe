//! A text trace of what the filter was fed, step by step, so another implementation of the
//! same filter (filterpy, `tests/golden/filterpy_ukf.py`; `benches/filterpy_compare.py`) can
//! replay it, and of what the filter produced, to compare against.
//!
//! Owns: the trace format (documented in `tests/golden/filterpy_ukf.py`). Must never: do I/O
//! (it returns text), or describe anything but the flat model without a reset (the replay
//! has no reset logic: a trace that reset is refused).

use std::fmt::Write as _;

use super::config::{AreaMeasurement, Shape};
use super::synthetic::Sample;
use super::{EstimatorConfig, Fusion, StateCovariance, StateVector, TargetEstimator};
use crate::camera::Intrinsics;
use crate::geometry::CameraMount;

/// What the Rust filter produced at one step (after the first).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TracedStep {
    pub x: StateVector,
    pub P: StateCovariance,
    /// Q per reference step used.
    pub q: StateVector,
    /// 0 camera position only, 1 box fused, 2 box rejected by the gate.
    pub fusion: u8,
    /// NIS of the box rows (NaN without a box).
    pub nis: f64,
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
        out.push(TracedStep { x: e.x, P: e.P, q: e.q_diag, fusion, nis });
    }
    if est.counters().cholesky_jitter > 0 {
        // filterpy has no jitter fallback (it raises): such a trace cannot be replayed.
        return Err(TraceError::Unreplayable { step: samples.len(), what: "a Cholesky needed jitter".into() });
    }
    Ok((text, out))
}
