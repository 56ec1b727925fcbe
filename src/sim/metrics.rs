//! What a simulated run measured: the per-tick record and the summary metrics.
//!
//! Owns: the definitions of every reported figure (below) and the χ² bounds used to judge
//! consistency. Must never: change what it measures depending on the estimator's opinion of
//! itself (everything is against the ground truth, except NIS, which is by definition the
//! filter's own innovation statistic).
//!
//! # Definitions
//! Only camera frames at or after `[metrics] settle_s` count ("counted frames").
//! - `pos_err_pct_mean`, `pos_err_pct_p95`: over counted frames with an estimate,
//!   `100 · |r̂ − r| / |r_c − r|`, with `r` the true centre of the target box, `r̂` the
//!   estimator's target centre (`Estimate::r_q_ned_m`), `r_c` the camera's optical centre:
//!   the position error as a percentage of the camera-to-target range. Mean and 95th
//!   percentile (nearest rank).
//! - `vel_rmse`: `sqrt(mean |v̂_NE − v_NE|²)` over the same frames (m/s, horizontal).
//! - `in_fov_pct`: percentage of counted frames in which the detector *could* see the target:
//!   every corner in front of the camera, at least `min_visible_fraction` of the true box
//!   inside the image and the true box's part inside it at least `min_size_px` — i.e. every
//!   outcome except `behind` and `out_of_view` (occlusions, random dropouts and boxes the
//!   edge noise shrank below `min_size_px`, `missed`, do not count against it: they are the
//!   world's doing, not the tracker's). `full_view_pct`: the true box entirely inside.
//! - `dist_err_rms`: RMS over counted frames of `d − d_des`, `d` the true horizontal distance
//!   from the camera to the target's centre, `d_des` the distance the controller is told to
//!   hold to the estimator's reference point (`d_exp_m`) plus that point's offset from the
//!   centre (half the width for the flat model, whose point is the near side's centre; 0 for
//!   the box model).
//! - `anees`: the time average over counted frames of the NEES of the world-frame block of
//!   the state, target centre position and velocity (n = 6), `ε = x̃ᵀ P⁻¹ x̃` with `P` the
//!   corresponding 6×6 block of the filter's covariance (the reference point is the centre for
//!   the box model, the near side's centre for the flat one: what `x[3..6]` estimates). One run's time average has no exact
//!   χ² band (its errors are autocorrelated); over M seeds the per-frame average of ε is
//!   χ²(6M)/M, whose 95% band `anees_band(M)` gives. `nees_out_pct`: percentage of frames
//!   whose ε lies outside the per-step two-sided 95% band of χ²(6) ([1.237, 14.449]).
//! - `anees9`, `anees_feat`: the same for the whole state (n = 9, band χ²(9M)/M) and for the
//!   features `[x1, x2, x3]` (n = 3), the truth being the features of the true reference point
//!   in the estimate's own frame (`Estimate::R_ne`) from the true camera position.
//! - `nis_out_pct`: percentage of box updates whose NIS (the estimator's normalised
//!   innovation squared over its box rows, m as reported) lies outside the two-sided 95% band
//!   of χ²(m); 5% is what a consistent filter gives. `nis_mean` is their average (expect m).
//! - `steps`: control ticks simulated; `frames`: counted frames; `wall_s`: wall-clock time.

use nalgebra::{SMatrix, SVector, Vector3};
use serde::Serialize;

use crate::camera::BoxPx;
use crate::controller::Setpoint;
use crate::estimator::{idx, Estimate};
use crate::geometry::VehicleState;
use crate::sim::world::Outcome;

/// One control tick of a run.
#[derive(Debug, Clone, Copy)]
pub struct Sample {
    pub t_s: f64,
    /// Whether a camera frame was captured at this tick (else: prediction-only tick).
    pub is_frame: bool,
    /// The detector's outcome, on frames.
    pub outcome: Option<Outcome>,
    pub true_box: Option<BoxPx>,
    /// Whether the true box lies entirely inside the image.
    pub full_view: bool,
    pub bbox: Option<BoxPx>,
    pub truth_centre_ned_m: Vector3<f64>,
    pub truth_v_ned_mps: Vector3<f64>,
    pub vehicle: VehicleState,
    pub r_c_ned_m: Vector3<f64>,
    /// Estimated target centre and velocity (NED), if the filter has an estimate.
    pub est_r_ned_m: Option<Vector3<f64>>,
    pub est_v_ned_mps: Option<Vector3<f64>>,
    /// NEES of the world block (n = 6), when there is an estimate.
    pub nees: Option<f64>,
    /// NEES of the whole state (n = 9) and of its feature block (n = 3), against the true
    /// features of the state's reference point in the estimator frame.
    pub nees9: Option<f64>,
    pub nees_feat: Option<f64>,
    /// NIS and its dimension, on ticks with a box update.
    pub nis: Option<(f64, usize)>,
    pub setpoint: Setpoint,
    /// Viewing angle ψ (rad) as the controller saw it.
    pub psi_rad: Option<f64>,
    /// The desired horizontal distance to the target's centre (m) (see `dist_err_rms`).
    pub d_des_m: f64,
    /// Process-noise diagonal in use (velocity axes), for the record.
    pub q_vel: Option<f64>,
    /// The detector's edge noise the estimator uses (px, its online estimate).
    pub edge_noise_px: f64,
    /// The estimator's online scale of the configured target size.
    pub size_scale: f64,
    /// The manoeuvre model's probability (`imm.rs`), while tracking with the IMM.
    pub p_manoeuvre: Option<f64>,
    /// The true target's heading (rad, from north) and the box model's, while tracking.
    pub truth_heading_rad: f64,
    pub est_heading_rad: Option<f64>,
}

impl Sample {
    /// Horizontal distance from the camera to the true centre (m).
    pub fn true_distance_m(&self) -> f64 {
        (self.truth_centre_ned_m - self.r_c_ned_m).xy().norm()
    }
    /// Position error as a percentage of range.
    pub fn pos_err_pct(&self) -> Option<f64> {
        let range = (self.truth_centre_ned_m - self.r_c_ned_m).norm();
        self.est_r_ned_m.map(|r| 100.0 * (r - self.truth_centre_ned_m).norm() / range.max(1e-9))
    }
    /// Horizontal velocity error (m/s).
    pub fn vel_err_mps(&self) -> Option<f64> {
        self.est_v_ned_mps.map(|v| (v - self.truth_v_ned_mps).xy().norm())
    }
    /// Whether the detector could see the target on this frame (see `in_fov_pct`).
    pub fn in_fov(&self) -> bool {
        matches!(self.outcome, Some(Outcome::Detected | Outcome::Occluded | Outcome::Dropout | Outcome::Missed))
    }
}

/// The true state the filter estimates: the features of its reference point in the
/// estimator frame, the reference point (NED) and the velocity. The reference point is the
/// target's centre for the box model and the centre of the side the camera sees for the flat
/// one (half a width back along the horizontal ray from the camera to the centre, as
/// `TargetEstimator::estimate` maps it).
pub fn true_state(est: &Estimate, truth_centre_ned_m: &Vector3<f64>, truth_v_ned_mps: &Vector3<f64>, r_c_ned_m: &Vector3<f64>, flat_half_width_m: Option<f64>) -> Option<SVector<f64, 9>> {
    let mut r_ref = *truth_centre_ned_m;
    if let Some(hw) = flat_half_width_m {
        let ray = truth_centre_ned_m - r_c_ned_m;
        let horizontal = Vector3::new(ray.x, ray.y, 0.0);
        let n = horizontal.norm();
        if n > 1e-6 {
            r_ref -= horizontal * (hw / n);
        }
    }
    let p_e = est.R_ne.inverse() * (r_ref - r_c_ned_m);
    if !(p_e.z > 1e-6) {
        return None;
    }
    let mut x = SVector::<f64, 9>::zeros();
    x.fixed_rows_mut::<3>(idx::X1).copy_from(&Vector3::new(p_e.x / p_e.z, p_e.y / p_e.z, 1.0 / p_e.z));
    x.fixed_rows_mut::<3>(idx::POS).copy_from(&r_ref);
    x.fixed_rows_mut::<3>(idx::VEL).copy_from(truth_v_ned_mps);
    Some(x)
}

/// NEES `x̃ᵀ P⁻¹ x̃` of the `D` states from `start` (the matching block of `P`, the size's
/// share of the position's included: `Estimate::position_covariance`). `None` if the
/// block is not invertible.
pub fn nees_block<const D: usize>(est: &Estimate, truth: &SVector<f64, 9>, start: usize) -> Option<f64> {
    let err: SVector<f64, D> = (est.x - truth).fixed_rows::<D>(start).into_owned();
    // The size's share of the position's covariance counts (`Estimate::P_size_pos_m2`).
    let mut P_all = est.P;
    let mut P_pos = P_all.fixed_view_mut::<3, 3>(idx::POS, idx::POS);
    P_pos += est.P_size_pos_m2;
    let P: SMatrix<f64, D, D> = P_all.fixed_view::<D, D>(start, start).into_owned();
    let chol = P.cholesky()?;
    let e = err.dot(&chol.solve(&err));
    e.is_finite().then_some(e)
}

/// NEES of the world-frame block (target reference point, velocity; n = 6).
pub fn nees_world(est: &Estimate, truth: &SVector<f64, 9>) -> Option<f64> {
    nees_block::<6>(est, truth, idx::POS)
}

/// Two-sided 95% band of χ²(dof): exact quantiles (scipy) up to 9 dof, Wilson–Hilferty above
/// (relative error < 0.5% from 10 dof).
pub fn chi2_band_95(dof: usize) -> (f64, f64) {
    const TABLE: [(f64, f64); 9] = [
        (0.000982, 5.0239),
        (0.0506, 7.3778),
        (0.2158, 9.3484),
        (0.4844, 11.1433),
        (0.8312, 12.8325),
        (1.2373, 14.4494),
        (1.6899, 16.0128),
        (2.1797, 17.5345),
        (2.7004, 19.0228),
    ];
    if (1..=9).contains(&dof) {
        return TABLE[dof - 1];
    }
    let k = dof.max(1) as f64;
    let wh = |z: f64| k * (1.0 - 2.0 / (9.0 * k) + z * (2.0 / (9.0 * k)).sqrt()).powi(3);
    const Z_975: f64 = 1.959_964;
    (wh(-Z_975), wh(Z_975))
}

/// The 95% band of an ANEES (n = 6) averaged over `runs` independent runs: χ²(6M)/M.
pub fn anees_band(runs: usize) -> (f64, f64) {
    anees_band_n(6, runs)
}

/// The 95% band of an ANEES of `n` states averaged over `runs` runs: χ²(nM)/M.
pub fn anees_band_n(n: usize, runs: usize) -> (f64, f64) {
    let m = runs.max(1);
    let (lo, hi) = chi2_band_95(n * m);
    (lo / m as f64, hi / m as f64)
}

/// The summary of one run (the `--json` object).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Metrics {
    pub scenario: String,
    pub seed: u64,
    pub pos_err_pct_mean: f64,
    pub pos_err_pct_p95: f64,
    pub vel_rmse: f64,
    pub in_fov_pct: f64,
    pub full_view_pct: f64,
    pub dist_err_rms: f64,
    pub anees: f64,
    pub nees_out_pct: f64,
    /// Time mean of the NEES of the whole state (n = 9) and of the feature block (n = 3).
    pub anees9: f64,
    pub anees_feat: f64,
    pub nis_mean: f64,
    pub nis_out_pct: f64,
    /// Percentage of counted frames with a box reported by the detector.
    pub detected_pct: f64,
    /// Percentage of counted frames with no estimate at all (the filter had dropped it).
    pub no_estimate_pct: f64,
    /// Occlusions that ended before the run did, and how many were followed by a detection
    /// before the next one began (or the run ended).
    pub occlusions: usize,
    pub reacquired: usize,
    /// Longest time from the end of an occlusion to the next detection (s).
    pub max_reacquire_s: f64,
    /// Largest vehicle tilt (deg).
    pub max_tilt_deg: f64,
    /// Estimator resets and reinitialisations reported by its counters.
    pub estimator_resets: u64,
    pub steps: usize,
    pub frames: usize,
    pub wall_s: f64,
}

fn mean(xs: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = xs.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    if n == 0 {
        f64::NAN
    } else {
        s / n as f64
    }
}

fn pct(count: usize, of: usize) -> f64 {
    if of == 0 {
        f64::NAN
    } else {
        100.0 * count as f64 / of as f64
    }
}

/// Nearest-rank percentile (`p` in 0..=100) of unsorted values.
pub fn percentile(mut xs: Vec<f64>, p: f64) -> f64 {
    if xs.is_empty() {
        return f64::NAN;
    }
    xs.sort_by(f64::total_cmp);
    let rank = ((p / 100.0) * xs.len() as f64).ceil().max(1.0) as usize;
    xs[rank.min(xs.len()) - 1]
}

/// Summarises a run's samples. `occlusions` are the run's `[start, end)` intervals (s).
pub fn summarise(samples: &[Sample], settle_s: f64, occlusions: &[(f64, f64)]) -> Metrics {
    let counted: Vec<&Sample> = samples.iter().filter(|s| s.is_frame && s.t_s >= settle_s).collect();
    let with_est: Vec<&&Sample> = counted.iter().filter(|s| s.est_r_ned_m.is_some()).collect();
    let pos: Vec<f64> = with_est.iter().filter_map(|s| s.pos_err_pct()).collect();
    let nees: Vec<f64> = counted.iter().filter_map(|s| s.nees).collect();
    let (nees_lo, nees_hi) = chi2_band_95(6);
    let nis: Vec<(f64, usize)> = counted.iter().filter_map(|s| s.nis).collect();
    let nis_out = nis.iter().filter(|(v, m)| {
        let (lo, hi) = chi2_band_95(*m);
        *v < lo || *v > hi
    });
    let (occ, reacq, max_re) = reacquisition(samples, occlusions);
    let max_tilt = samples
        .iter()
        .map(|s| {
            let (r, p, _) = s.vehicle.euler_rad();
            // Tilt of the body z axis from vertical.
            (r.cos() * p.cos()).clamp(-1.0, 1.0).acos().to_degrees()
        })
        .fold(0.0, f64::max);
    Metrics {
        pos_err_pct_mean: mean(pos.iter().copied()),
        pos_err_pct_p95: percentile(pos.clone(), 95.0),
        vel_rmse: mean(with_est.iter().filter_map(|s| s.vel_err_mps()).map(|e| e * e)).sqrt(),
        in_fov_pct: pct(counted.iter().filter(|s| s.in_fov()).count(), counted.len()),
        full_view_pct: pct(counted.iter().filter(|s| s.full_view).count(), counted.len()),
        dist_err_rms: mean(counted.iter().map(|s| (s.true_distance_m() - s.d_des_m).powi(2))).sqrt(),
        anees: mean(nees.iter().copied()),
        nees_out_pct: pct(nees.iter().filter(|&&e| e < nees_lo || e > nees_hi).count(), nees.len()),
        anees9: mean(counted.iter().filter_map(|s| s.nees9)),
        anees_feat: mean(counted.iter().filter_map(|s| s.nees_feat)),
        nis_mean: mean(nis.iter().map(|(v, _)| *v)),
        nis_out_pct: pct(nis_out.count(), nis.len()),
        detected_pct: pct(counted.iter().filter(|s| s.bbox.is_some()).count(), counted.len()),
        no_estimate_pct: pct(counted.len() - with_est.len(), counted.len()),
        occlusions: occ,
        reacquired: reacq,
        max_reacquire_s: max_re,
        max_tilt_deg: max_tilt,
        steps: samples.len(),
        frames: counted.len(),
        ..Metrics::default()
    }
}

/// (occlusions that ended during the run, how many were followed by a detection before the
/// next began or the run ended, the longest wait for it (s)).
fn reacquisition(samples: &[Sample], occlusions: &[(f64, f64)]) -> (usize, usize, f64) {
    let t_end = samples.last().map_or(0.0, |s| s.t_s);
    let mut ended = 0;
    let mut reacquired = 0;
    let mut longest: f64 = 0.0;
    for (i, &(_, end)) in occlusions.iter().enumerate() {
        if end > t_end {
            continue;
        }
        ended += 1;
        let next_start = occlusions.get(i + 1).map_or(f64::INFINITY, |o| o.0);
        let first = samples.iter().find(|s| s.t_s >= end && s.t_s < next_start && s.bbox.is_some());
        match first {
            Some(s) => {
                reacquired += 1;
                longest = longest.max(s.t_s - end);
            }
            None => longest = longest.max(next_start.min(t_end) - end),
        }
    }
    (ended, reacquired, longest)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chi2_bands_match_the_reference_quantiles() {
        // notes/ukf.md §4 (scipy): χ²(3) [0.216, 9.348], χ²(6) [1.237, 14.449].
        let (lo, hi) = chi2_band_95(3);
        assert!((lo - 0.216).abs() < 1e-3 && (hi - 9.348).abs() < 1e-3);
        // Wilson–Hilferty above the table: χ²(30)/5 = [3.359, 9.395] (scipy: 16.791, 46.979).
        let (lo, hi) = anees_band(5);
        assert!((lo - 16.791 / 5.0).abs() < 0.02 && (hi - 46.979 / 5.0).abs() < 0.02, "{lo} {hi}");
    }

    #[test]
    fn percentile_is_nearest_rank() {
        let xs: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(percentile(xs.clone(), 95.0), 95.0);
        assert_eq!(percentile(xs, 100.0), 100.0);
        assert!(percentile(vec![], 50.0).is_nan());
    }
}
