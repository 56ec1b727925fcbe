//! `TargetEstimator`: the paper's UKF driven by vehicle poses and boxes.
//!
//! Owns: time (the interval since the last step), the estimator frame (each box is mapped
//! into it, the camera's motion is derived in it), the fusion decision (NIS gate, partial
//! updates), resets, the box model's heading, and the counters. Must never: do I/O, read a
//! clock, panic on any input, or leave a non-finite state (inputs that are not finite are
//! rejected before anything changes; numerical failures reset the filter and say so).

use nalgebra::{Matrix3, Rotation3, SMatrix, SVector, Vector3};
use serde::Serialize;

use super::adaptive_q::AdaptiveQ;
use super::adaptive_r::EdgeNoise;
use super::config::TargetConfig;
use super::imm::{self, Probabilities, CV, MANOEUVRE, N_MODELS};
use super::size::{GroundView, SizeScale};
use super::config::{AreaMeasurement, AreaNoise, EstimatorConfig, ProcessNoise, QMethod, RateSource, Shape};
use super::idx::{POS, VEL, X1, X2, X3};
use super::target::{
    context, derolled_extents, image_roll_rad, initial_features, position_jacobian, BoxMeasurement, CameraMotion,
    features_of_point, FullMeasurement, GroundRow, MeasurementContext, ShapeGeometry, TargetProcess, BOX_IDX, RC_IDX, UNCLIPPED, Z_ROWS,
};
use super::ukf::{Belief, MeasurementPrediction, Prediction, Ukf, UkfError};
use super::{Estimate, StateCovariance, StateVector, N_SIGMA, N_X};
use crate::camera::{BoxPx, Intrinsics};
use crate::config::{ConfigError, Validate};
use crate::geometry::{self, camera_kinematics, CameraKinematics, CameraMount, Frame, ImageFeature, VehicleState};

/// Inputs the estimator refuses (the state is left untouched).
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum EstimatorError {
    #[error("non-finite input: {what}")]
    NonFiniteInput { what: &'static str },
    #[error("malformed box (needs finite corners with x1 > x0 and y1 > y0): {0:?}")]
    MalformedBox(BoxPx),
    #[error("time went backwards: t = {t_s} s after {last_s} s")]
    TimeWentBackwards { t_s: f64, last_s: f64 },
}

/// Why the filter dropped its state.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub enum ResetReason {
    /// The interval since the last step exceeded `max_dt_s`.
    Gap { dt_s: f64 },
    /// No box had been fused for longer than `max_coast_s`.
    Coast { since_box_s: f64 },
    /// A Cholesky failed even with jitter, or a model went non-finite.
    Numerical { error: &'static str },
    /// `boxes` consecutive boxes fell outside the NIS gate: the prediction had drifted (after
    /// a blackout, typically). Features and position restart from the box; the velocity is
    /// kept.
    Rejected { boxes: u32 },
    /// The estimate left the physical bounds of `[estimator.guard]` (or went non-finite):
    /// `what` is `range`, `speed`, `position_std`, `velocity_std` or `non_finite`, `value`
    /// the offending figure (m, m/s).
    Diverged { what: &'static str, value: f64 },
}

/// What a step did with its measurement.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub enum Fusion {
    /// Not initialised and no usable box.
    Waiting,
    /// (Re)initialised from this step's box, after a reset if `after_reset`.
    Initialised { after_reset: Option<ResetReason> },
    /// Box and camera position fused; `nis` of the three box rows.
    Fused { nis: f64 },
    /// Box outside the NIS gate; the camera position was fused.
    BoxRejected { nis: f64 },
    /// No box (or one that could not be mapped): camera position fused.
    CameraOnly,
    /// The state was dropped and there was no box to restart from.
    Reset { reason: ResetReason },
}

/// The predicted measurement of a step and its innovation (estimator frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Innovation {
    /// Predicted `[u (px), v (px), a (px²) or sqrt(a) (px), r_c (m, NED)]`.
    pub z_pred: SVector<f64, Z_ROWS>,
    /// Innovation covariance of all six rows (`Pzz + R`; the box rows' R is this step's
    /// box's, or the configured one without a box).
    pub S: SMatrix<f64, Z_ROWS, Z_ROWS>,
    /// `z − ẑ` of the box rows, when a box was measured.
    pub nu_box: Option<Vector3<f64>>,
    /// `z − ẑ` of the camera position.
    pub nu_rc: Vector3<f64>,
}

/// The outcome of one step, as data.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepReport {
    pub t_s: f64,
    /// Interval integrated this step (s; 0 at initialisation).
    pub dt_s: f64,
    pub fusion: Fusion,
    pub innovation: Option<Innovation>,
    /// Whether Q came from the adaptive estimate (rather than Q0) this step.
    pub q_adapted: bool,
    /// What the filter was fed this step (absent at initialisation and resets; present at a
    /// re-initialisation after rejected boxes, for the step that rejected the last one):
    /// enough to replay the step through another implementation of the same filter.
    pub inputs: Option<StepInputs>,
}

/// The model inputs of one step, in the estimator frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepInputs {
    /// The camera's motion over the interval (`dt_s = 0`: nothing was integrated).
    pub motion: CameraMotion,
    /// Estimator frame → NED at the measurement.
    pub R_ne: Rotation3<f64>,
    /// The measured camera position (m, NED), fused with the `r_diag` variances.
    pub r_c_ned_m: Vector3<f64>,
    /// The box as measured in the estimator frame, if there was a usable one.
    pub measured_box: Option<BoxMeasurement>,
    /// Real camera → estimator frame at the measurement (`geometry::R_ec`).
    pub R_ec: Rotation3<f64>,
    /// The box model's heading (NED yaw of the length axis, rad) and its standard deviation
    /// (rad) used this step (set but unused with the flat model).
    pub heading_rad: f64,
    pub heading_std_rad: f64,
}

/// Counts of everything that happened, for the records and the tests.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Counters {
    pub steps: u64,
    pub rejected_inputs: u64,
    pub initialisations: u64,
    pub fused: u64,
    pub box_rejected: u64,
    pub camera_only: u64,
    /// Boxes whose centre maps behind the level camera.
    pub boxes_unmappable: u64,
    pub resets_gap: u64,
    pub resets_coast: u64,
    pub resets_numerical: u64,
    /// Re-initialisations from a box after `reinit_after_rejected` consecutive rejections.
    pub reinit_rejected: u64,
    /// Resets by the divergence guard (`ResetReason::Diverged`).
    pub resets_diverged: u64,
    /// Cholesky factorisations that needed jitter.
    pub cholesky_jitter: u64,
    /// Samples that entered the adaptive-Q window.
    pub q_samples: u64,
    /// Axis-steps at which Q* sat at its floor / ceiling.
    pub q_at_floor: u64,
    pub q_at_ceiling: u64,
    /// Fused boxes whose ground row was fused too (`[estimator.size] ground_fuse`).
    pub ground_fused: u64,
}

#[derive(Debug, Clone, Copy)]
struct Pose {
    t_s: f64,
    kin: CameraKinematics,
    /// Real camera → estimator frame (`geometry::R_ec`).
    R_ec: Rotation3<f64>,
}

#[derive(Debug, Clone, Copy)]
struct Track {
    belief: Belief<N_X>,
    pose: Pose,
    /// NED yaw of the target's length axis (box model).
    heading_rad: f64,
    /// Whether the heading has been measured yet (from travel, the velocity or a box's shape).
    heading_from_velocity: bool,
    /// Horizontal NED position the next heading is measured from (box model).
    heading_anchor: Vector3<f64>,
    /// Standard deviation of the heading (rad).
    heading_std_rad: f64,
    t_last_box_s: f64,
    /// Q per reference step in use.
    q_diag: StateVector,
    /// Consecutive boxes outside the NIS gate.
    rejected_in_row: u32,
    /// When the track started (s).
    t_start_s: f64,
    /// The manoeuvre models' beliefs (`belief` is their mixture), with `[estimator.manoeuvre]`.
    models: Option<Models>,
}

/// The interacting multiple model's part of a track (`imm.rs`).
#[derive(Debug, Clone, Copy)]
struct Models {
    beliefs: [Belief<N_X>; N_MODELS],
    mu: Probabilities,
}

impl Models {
    fn start(belief: Belief<N_X>, mu: Probabilities) -> Self {
        Self { beliefs: [belief; N_MODELS], mu }
    }
}

/// One step's prediction by every model in use (one without the IMM), and their mixture.
struct BankPrediction {
    /// Models in use: 1 (the paper's) or `N_MODELS`.
    n: usize,
    preds: [Prediction<N_X>; N_MODELS],
    mps: [MeasurementPrediction<N_X, Z_ROWS>; N_MODELS],
    /// The models' predicted probabilities (`[1, 0]` with one model).
    c: Probabilities,
    motion: CameraMotion,
    /// The mixture's predicted state and measurement: model 0's with one model.
    x_pred: StateVector,
    mp: MeasurementPrediction<N_X, Z_ROWS>,
}

/// Result of advancing a track by one step (nothing committed yet).
struct Advance {
    track: Track,
    inputs: StepInputs,
    fusion: Fusion,
    innovation: Innovation,
    /// Diagonal of `D_k` per reference step, for the adaptive-Q window.
    q_sample: Option<StateVector>,
    jitters: u64,
    q_adapted: bool,
    q_at_floor: usize,
    q_at_ceiling: usize,
    ground_fused: bool,
}

/// The heading's part of one box's noise (`TargetEstimator::box_noise`): the measurement
/// contexts at the heading ± `HEADING_DIFF_RAD`, clipped like the box, and the heading's σ
/// (rad); `None` where the heading does not shape the box (the flat model, or a heading
/// known exactly).
struct HeadingSpread(Option<(MeasurementContext, MeasurementContext, f64)>);

/// Step (rad) of the central differences in the heading.
const HEADING_DIFF_RAD: f64 = 0.01;

/// The ground row's measurement for one box (`TargetEstimator::ground_obs`).
struct GroundObs {
    /// Forward distance (m) of the bottom edge's ground point from the camera.
    y: f64,
    /// Its variance from the terrain and the bottom edge's pixel noise (m²).
    var: f64,
    /// The horizontal forward axis in `e` axes.
    fwd_e: Vector3<f64>,
}

/// One prediction of the box rows, against which candidate boxes are judged
/// (`TargetEstimator::gate`). Borrowing the estimator, it cannot outlive a step.
pub struct BoxGate<'a> {
    est: &'a TargetEstimator,
    track: Track,
    pose: Pose,
    x_pred: StateVector,
    mp: MeasurementPrediction<N_X, 3>,
}

impl BoxGate<'_> {
    /// The NIS `box` would have (three box rows, with its own measurement noise); `None` if
    /// the box is malformed or cannot be mapped into the estimator frame.
    pub fn nis(&self, bbox: &BoxPx) -> Option<f64> {
        if !bbox.is_well_formed() {
            return None;
        }
        let m = self.est.box_measurement(&self.pose, bbox)?;
        let spread = self.est.heading_spread(&self.track, &self.pose, &m);
        let R_box = self.est.box_noise(&spread, &self.x_pred, &m);
        self.mp.nis(&m.z, &R_box).ok()
    }
}

/// The target estimator.
#[derive(Debug, Clone)]
pub struct TargetEstimator {
    cfg: EstimatorConfig,
    intrinsics: Intrinsics,
    mount: CameraMount,
    ukf: Ukf<N_X, N_SIGMA>,
    adaptive: AdaptiveQ,
    /// The detector's edge noise, estimated from the boxes (kept across resets).
    noise: EdgeNoise,
    /// The target's size relative to the configured one (kept across resets: the same
    /// target is likeliest found again).
    size: SizeScale,
    /// The ground's down coordinate (NED, m), once known.
    ground_d_m: Option<f64>,
    track: Option<Track>,
    counters: Counters,
}

impl TargetEstimator {
    pub fn new(cfg: EstimatorConfig, intrinsics: Intrinsics, mount: CameraMount) -> Result<Self, ConfigError> {
        cfg.validate("estimator")?;
        intrinsics.validate("camera")?;
        let s = cfg.sigma;
        let ukf = Ukf::new(s.alpha, s.beta, s.kappa)
            .map_err(|e| ConfigError::new("estimator.sigma", e.to_string()))?;
        let adaptive = AdaptiveQ::new(cfg.adaptive_q, StateVector::from(cfg.q0_diag));
        let noise = EdgeNoise::new(cfg.adaptive_r, cfg.edge_noise_px);
        let size = SizeScale::new(cfg.size);
        Ok(Self { cfg, intrinsics, mount, ukf, adaptive, noise, size, ground_d_m: None, track: None, counters: Counters::default() })
    }

    pub fn config(&self) -> &EstimatorConfig {
        &self.cfg
    }

    pub fn counters(&self) -> &Counters {
        &self.counters
    }

    /// Scalar operations on the adaptive-Q window so far (cost accounting for tests).
    pub fn q_window_ops(&self) -> u64 {
        self.adaptive.ops()
    }

    /// The box model's heading (NED yaw of the length axis, rad), when tracking.
    pub fn heading_rad(&self) -> Option<f64> {
        self.track.map(|t| t.heading_rad)
    }

    /// The box-edge noise σ_e the filter uses now (px): the online estimate
    /// (`adaptive_r`), or the configured one.
    pub fn edge_noise_px(&self) -> f64 {
        self.noise.sigma_px()
    }

    /// The ground's down coordinate (NED, m; the home position's), or `None`: what the size
    /// estimate (`size.rs`) measures against. Non-finite values are ignored.
    pub fn set_ground_d(&mut self, ground_d_m: Option<f64>) {
        self.ground_d_m = ground_d_m.filter(|g| g.is_finite());
    }

    /// The models' probabilities `[quiet, manoeuvring]` (`imm.rs`), while tracking with
    /// `[estimator.manoeuvre]`.
    pub fn model_probabilities(&self) -> Option<Probabilities> {
        self.track.and_then(|t| t.models).map(|m| m.mu)
    }

    /// The online scale of the configured target size (`size.rs`).
    pub fn size_scale(&self) -> f64 {
        self.size.scale()
    }

    /// The target's size in use: the configured one scaled by the online estimate.
    pub fn target_model(&self) -> TargetConfig {
        let k = self.size.scale();
        let t = self.cfg.target;
        TargetConfig { length_m: t.length_m * k, width_m: t.width_m * k, height_m: t.height_m * k, ..t }
    }

    /// Drop the state (the next box reinitialises). Counters and the detector's noise
    /// estimate are kept.
    pub fn reset(&mut self) {
        self.track = None;
        self.adaptive.reset();
        self.noise.break_sequence();
    }

    /// Advance to `t_s` with the vehicle's pose at `t_s` and fuse `bbox` (real-camera pixels)
    /// if any, else the camera position only. See the module doc of `estimator`.
    ///
    /// The divergence guard: if the state this step leaves is outside `[estimator.guard]`'s
    /// bounds, it is dropped (`Fusion::Reset { reason: Diverged }`), so `estimate()` never
    /// returns such an estimate; the next box initialises afresh.
    pub fn step(&mut self, t_s: f64, vehicle: &VehicleState, bbox: Option<&BoxPx>) -> Result<StepReport, EstimatorError> {
        let report = self.step_unguarded(t_s, vehicle, bbox)?;
        match self.estimate().and_then(|e| self.out_of_bounds(&e)) {
            None => Ok(report),
            Some((what, value)) => {
                self.counters.resets_diverged += 1;
                self.reset();
                Ok(StepReport { t_s, dt_s: report.dt_s, fusion: Fusion::Reset { reason: ResetReason::Diverged { what, value } }, innovation: None, q_adapted: false, inputs: None })
            }
        }
    }

    /// Which bound of `[estimator.guard]` an estimate breaks, and by what value.
    fn out_of_bounds(&self, e: &Estimate) -> Option<(&'static str, f64)> {
        let g = &self.cfg.guard;
        if !(e.x.iter().all(|v| v.is_finite()) && e.P.iter().all(|v| v.is_finite()) && e.range_m.is_finite()) {
            return Some(("non_finite", f64::NAN));
        }
        if e.range_m > g.max_range_m {
            return Some(("range", e.range_m));
        }
        // Image features of a target in view: |X/Z|, |Y/Z| ≤ 100 (within 89.4° of the axis,
        // beyond any lens), 1/Z ≤ 100 (1 cm). A filter whose features ran away while its NED
        // part looks sane must not fly: the controller steers on the features.
        let (x1, x2, x3) = (e.x[X1], e.x[X2], e.x[X3]);
        if !(x1.abs() <= MAX_FEATURE && x2.abs() <= MAX_FEATURE && x3 <= MAX_FEATURE) {
            return Some(("features", x1.abs().max(x2.abs()).max(x3)));
        }
        let speed = e.v_q_ned_mps.norm();
        if speed > g.max_speed_mps {
            return Some(("speed", speed));
        }
        let max_std = |start: usize| (start..start + 3).map(|i| e.P[(i, i)]).fold(0.0, f64::max).sqrt();
        let p_std = max_std(POS);
        if p_std > g.max_position_std_m {
            return Some(("position_std", p_std));
        }
        let v_std = max_std(VEL);
        if v_std > g.max_velocity_std_mps {
            return Some(("velocity_std", v_std));
        }
        None
    }

    fn step_unguarded(&mut self, t_s: f64, vehicle: &VehicleState, bbox: Option<&BoxPx>) -> Result<StepReport, EstimatorError> {
        if let Err(e) = self.check_inputs(t_s, vehicle, bbox) {
            self.counters.rejected_inputs += 1;
            return Err(e);
        }
        self.counters.steps += 1;
        let pose = self.pose(t_s, vehicle);
        let meas = bbox.and_then(|b| {
            let m = self.box_measurement(&pose, b);
            if m.is_none() {
                self.counters.boxes_unmappable += 1;
            }
            m
        });
        // The box's centre enters the noise estimate after its own R was set from the boxes
        // before it.
        if let Some(m) = &meas {
            let i = &self.intrinsics;
            self.noise.push(t_s, (m.z.x - i.cu) / i.fx, (m.z.y - i.cv) / i.fy, pose.kin.R_ne.matrix(), i.fx, i.fy);
        }
        let Some(track) = self.track.as_ref() else {
            return Ok(self.start(pose, meas.as_ref(), None));
        };
        let dt_s = t_s - track.pose.t_s;
        if dt_s > self.cfg.max_dt_s {
            self.counters.resets_gap += 1;
            return Ok(self.start(pose, meas.as_ref(), Some(ResetReason::Gap { dt_s })));
        }
        let since_box_s = t_s - track.t_last_box_s;
        if meas.is_none() && since_box_s > self.cfg.max_coast_s {
            self.counters.resets_coast += 1;
            return Ok(self.start(pose, None, Some(ResetReason::Coast { since_box_s })));
        }
        match self.advance(track, &pose, meas.as_ref()) {
            Ok(adv) => {
                let k = self.cfg.reinit_after_rejected;
                match meas {
                    Some(m) if k > 0 && adv.track.rejected_in_row >= k => Ok(self.reinit_from_box(&adv, &pose, &m)),
                    _ => {
                        let report = self.commit(adv, dt_s);
                        if matches!(report.fusion, Fusion::Fused { .. }) {
                            self.update_size(t_s, dt_s, &pose, meas.as_ref());
                        }
                        Ok(report)
                    }
                }
            }
            Err(e) => {
                self.counters.resets_numerical += 1;
                let reason = ResetReason::Numerical { error: ukf_error_name(e) };
                Ok(self.start(pose, meas.as_ref(), Some(reason)))
            }
        }
    }

    /// The NIS of a candidate box against the prediction at `t_s` (three box rows), without
    /// changing anything; `None` when not tracking or when the inputs are unusable. To judge
    /// several boxes of one frame, use `gate` (one prediction for all of them).
    pub fn box_nis(&self, t_s: f64, vehicle: &VehicleState, bbox: &BoxPx) -> Option<f64> {
        self.check_inputs(t_s, vehicle, Some(bbox)).ok()?;
        self.gate(t_s, vehicle)?.nis(bbox)
    }

    /// The prediction at `t_s` from `vehicle`, ready to judge any number of candidate boxes
    /// (`BoxGate::nis`) at the cost of one predict; `None` when not tracking or when the
    /// inputs are unusable.
    pub fn gate(&self, t_s: f64, vehicle: &VehicleState) -> Option<BoxGate<'_>> {
        self.check_inputs(t_s, vehicle, None).ok()?;
        let track = self.track?;
        if t_s - track.pose.t_s > self.cfg.max_dt_s {
            return None;
        }
        let pose = self.pose(t_s, vehicle);
        let q = self.adaptive.status();
        let ctx = self.context(&pose, track.heading_rad);
        let bank = self.predict_bank(&track, &pose, &q.q_diag, &ctx).ok()?;
        Some(BoxGate { est: self, track, pose, x_pred: bank.x_pred, mp: bank.mp.rows(BOX_IDX) })
    }

    /// The box rows' noise: the detector's (`BoxMeasurement::r_diag`) plus, for the box model,
    /// what the heading's uncertainty does to the predicted box, `J_ψ J_ψᵀ σ_ψ²` (central
    /// difference at `x`; see `TargetConfig::heading_std_deg`).
    fn box_noise(&self, spread: &HeadingSpread, x: &StateVector, m: &BoxMeasurement) -> Matrix3<f64> {
        let mut R = Matrix3::from_diagonal(&m.r_diag);
        if let Some((plus, minus, sigma)) = &spread.0 {
            let J = (plus.box_rows(x) - minus.box_rows(x)) / (2.0 * HEADING_DIFF_RAD);
            if J.iter().all(|v| v.is_finite()) {
                R += J * J.transpose() * (sigma * sigma);
            }
        }
        R
    }

    /// The contexts `box_noise` differences for the box `m`, built once for every model of
    /// a step.
    fn heading_spread(&self, track: &Track, pose: &Pose, m: &BoxMeasurement) -> HeadingSpread {
        let sigma = self.heading_std_rad(track);
        HeadingSpread((self.cfg.target.shape == Shape::Box && sigma > 0.0).then(|| {
            let at = |d: f64| self.context(pose, track.heading_rad + d).clipped_like(m);
            (at(HEADING_DIFF_RAD), at(-HEADING_DIFF_RAD), sigma)
        }))
    }

    /// After a fused box: the size estimate takes in where the filter's target stands
    /// relative to the ground (box model, ground known). With `ground_direct` and a ground
    /// row that passes the threshold, the sample is direct: the centre's forward distance
    /// the bottom edge gives (`y − offset` of the lowest corner) over the filter's, times the
    /// measured box's linear size over the predicted one, is the remaining scale error with
    /// the filter's range cancelled to first order (the predicted box shrinks as the
    /// filter's range grows), so it does not chase the filter's transients.
    fn update_size(&mut self, t_s: f64, dt_s: f64, pose: &Pose, meas: Option<&BoxMeasurement>) {
        let (Some(ground_d_m), Some(t), Shape::Box) = (self.ground_d_m, self.track, self.cfg.target.shape) else { return };
        if self.cfg.size.ground_direct {
            if let Some(sample) = meas.and_then(|m| self.direct_size_sample(&t, pose, m)) {
                self.size.update_direct(t_s, dt_s, sample.0, sample.1);
                return;
            }
        }
        let view = GroundView {
            ground_d_m,
            camera_d_m: t.pose.kin.r_c_ned_m.z,
            target_d_m: t.belief.x[POS + 2],
            target_d_var_m2: t.belief.P[(POS + 2, POS + 2)],
            height_m: self.target_model().height_m,
        };
        self.size.update(t_s, &view);
    }

    /// The direct sample `(ln k, variance)` of the size: the ground sample of `size.rs`
    /// (where the box model's bottom stands relative to the ground) taken on the filter's
    /// scene rescaled about the camera until its box has the measured area, so that it
    /// does not depend on whether the filter's range has followed the size yet.
    fn direct_size_sample(&self, t: &Track, pose: &Pose, m: &BoxMeasurement) -> Option<(f64, f64)> {
        let g = self.ground_d_m?;
        let z_c = pose.kin.r_c_ned_m.z;
        let h_cam = g - z_c;
        // A clipped box's area is partly the image's.
        if !(h_cam >= self.cfg.size.min_height_m) || m.is_clipped() {
            return None;
        }
        let ctx = self.context(pose, t.heading_rad);
        let x = &t.belief.x;
        let a_pred = ctx.box_rows(x).z;
        // The scale about the camera that gives the measured area (area ∝ 1/range²).
        let (s, var_ln_s) = match self.cfg.area_measurement {
            AreaMeasurement::Area => ((a_pred / m.z.z).sqrt(), 0.25 * m.r_diag.z / (m.z.z * m.z.z)),
            AreaMeasurement::Sqrt => (a_pred / m.z.z, m.r_diag.z / (m.z.z * m.z.z)),
        };
        let d = x[POS + 2] - z_c;
        let range = (Vector3::new(x[POS], x[POS + 1], x[POS + 2]) - pose.kin.r_c_ned_m).norm();
        if !(d >= range * self.cfg.size.direct_min_depression_deg.to_radians().sin()) {
            return None;
        }
        let half_h = 0.5 * self.target_model().height_m;
        let bottom = s * d + half_h;
        let var_z = t.belief.P[(POS + 2, POS + 2)];
        if !(s.is_finite() && s > 0.0 && bottom >= 0.1 * h_cam) {
            return None;
        }
        let y = self.size.scale().ln() + (h_cam / bottom).ln();
        let var = (s * s * var_z + (s * d).powi(2) * var_ln_s) / (bottom * bottom) + (self.cfg.size.terrain_std_m / h_cam).powi(2);
        (y.is_finite() && var.is_finite()).then_some((y, var))
    }

    /// The box model heading's standard deviation (rad).
    fn heading_std_rad(&self, track: &Track) -> f64 {
        track.heading_std_rad
    }

    /// The current estimate (`None` until initialised).
    pub fn estimate(&self) -> Option<Estimate> {
        let t = self.track?;
        let x = t.belief.x;
        let R_ne = t.pose.kin.R_ne;
        let r_ref = Vector3::new(x[POS], x[POS + 1], x[POS + 2]);
        let v_q_ned_mps = Vector3::new(x[VEL], x[VEL + 1], x[VEL + 2]);
        let r_c = t.pose.kin.r_c_ned_m;
        let r_q_ned_m = match self.cfg.target.shape {
            Shape::Box => r_ref,
            Shape::Flat => {
                // The state's point is the centre of the visible side: the centre is half a
                // width further along the horizontal viewing ray.
                let ray = r_ref - r_c;
                let horizontal = Vector3::new(ray.x, ray.y, 0.0);
                let n = horizontal.norm();
                if n > 1e-6 { r_ref + horizontal * (0.5 * self.target_model().width_m / n) } else { r_ref }
            }
        };
        let P = t.belief.P;
        let P_size_pos_m2 = if self.cfg.target.shape == Shape::Box && self.cfg.size.enabled {
            let r = r_ref - r_c;
            r * r.transpose() * self.size.std_rel().powi(2)
        } else {
            Matrix3::zeros()
        };
        Some(Estimate {
            t_s: t.pose.t_s,
            frame: self.cfg.frame,
            x,
            P,
            R_ne,
            r_q_ned_m,
            v_q_ned_mps,
            v_q_e_mps: R_ne.inverse() * v_q_ned_mps,
            velocity_confident: horizontal_velocity_std(&P) < self.cfg.velocity_confident_std_mps,
            range_m: (r_q_ned_m - r_c).norm(),
            q_diag: t.q_diag,
            p_manoeuvre: t.models.map(|m| m.mu[MANOEUVRE]),
            P_size_pos_m2,
        })
    }

    fn check_inputs(&self, t_s: f64, vehicle: &VehicleState, bbox: Option<&BoxPx>) -> Result<(), EstimatorError> {
        if !t_s.is_finite() {
            return Err(EstimatorError::NonFiniteInput { what: "t_s" });
        }
        if !vehicle.is_finite() {
            return Err(EstimatorError::NonFiniteInput { what: "vehicle state" });
        }
        if let Some(b) = bbox {
            if !b.is_well_formed() {
                return Err(EstimatorError::MalformedBox(*b));
            }
        }
        if let Some(t) = &self.track {
            if t_s < t.pose.t_s {
                return Err(EstimatorError::TimeWentBackwards { t_s, last_s: t.pose.t_s });
            }
        }
        Ok(())
    }

    /// The box as the filter measures it: mapped into the estimator frame (exact centre,
    /// first-order area), with the variances of its rows. `None` if it maps behind the
    /// level camera.
    fn pose(&self, t_s: f64, vehicle: &VehicleState) -> Pose {
        let kin = camera_kinematics(self.cfg.frame, vehicle, &self.mount);
        // geometry::R_ec, from the kinematics already at hand (one attitude decomposition
        // per step instead of two).
        let R_ec = match self.cfg.frame {
            Frame::Camera => Rotation3::identity(),
            Frame::Level => kin.R_ne.inverse() * geometry::R_nc(vehicle, &self.mount),
        };
        Pose { t_s, kin, R_ec }
    }

    fn box_measurement(&self, pose: &Pose, b: &BoxPx) -> Option<BoxMeasurement> {
        let mut f: ImageFeature = self.intrinsics.feature(b);
        let R_ec = pose.R_ec;
        if self.cfg.box_deroll && self.cfg.frame == Frame::Level && self.cfg.target.shape == Shape::Flat {
            // The box encloses the target as the rolled camera sees it; the level camera
            // sees it unrolled (a flat side facing it is an axis-aligned rectangle there).
            let roll = image_roll_rad(R_ec.matrix());
            if let Some((w, h)) = derolled_extents(b.width_px(), b.height_px(), roll) {
                f.area_px2 = w * h;
            }
        }
        let g = geometry::rotate_feature(&f, &R_ec)?;
        let (u, v) = self.intrinsics.to_pixels(g.x1, g.x2);
        let area_scale = g.area_px2 / f.area_px2;
        let edge_var_px2 = self.noise.sigma_px().powi(2);
        let var_area = match self.cfg.r_area {
            AreaNoise::Fixed => self.cfg.r_diag[2],
            AreaNoise::EdgeNoise => {
                let (w, h) = (b.width_px(), b.height_px());
                2.0 * edge_var_px2 * (w * w + h * h) * area_scale * area_scale
            }
        };
        // The centre's configured variance is for the configured edge noise.
        let centre_scale = edge_var_px2 / self.cfg.edge_noise_px.powi(2);
        let (z3, r3) = match self.cfg.area_measurement {
            AreaMeasurement::Area => (g.area_px2, var_area),
            AreaMeasurement::Sqrt => (g.area_px2.sqrt(), var_area / (4.0 * g.area_px2)),
        };
        let clip_nc = self.clip_sides(b);
        let m = BoxMeasurement {
            z: Vector3::new(u, v, z3),
            r_diag: Vector3::new(self.cfg.r_diag[0] * centre_scale, self.cfg.r_diag[1] * centre_scale, r3),
            area_px2: g.area_px2,
            aspect_ln: Self::measured_aspect(b, &clip_nc, edge_var_px2),
            bottom_ray_e: (clip_nc[3] == f64::INFINITY).then(|| self.bottom_ray(b, &R_ec)),
            clip_nc,
        };
        (m.z.iter().chain(m.r_diag.iter()).all(|v| v.is_finite()) && r3 > 0.0).then_some(m)
    }

    /// The ray (e axes) through the box's bottom edge at its centre column.
    fn bottom_ray(&self, b: &BoxPx, R_ec: &Rotation3<f64>) -> Vector3<f64> {
        let k = &self.intrinsics;
        R_ec * Vector3::new((b.centre_u() - k.cu) / k.fx, (b.y1 - k.cv) / k.fy, 1.0)
    }

    /// The ground row's measurement for a box (`GroundObs`), if the feature is on, the box
    /// model in use, the ground known, the camera at least `min_height_m` above it and the
    /// bottom edge's ray pointing down at it.
    fn ground_obs(&self, pose: &Pose, m: &BoxMeasurement) -> Option<GroundObs> {
        self.cfg.size.ground_fuse.then(|| self.ground_obs_any(pose, m)).flatten()
    }

    /// `ground_obs` whether or not the row is fused (the direct size sample's too).
    fn ground_obs_any(&self, pose: &Pose, m: &BoxMeasurement) -> Option<GroundObs> {
        let sc = &self.cfg.size;
        let (Shape::Box, Some(g), Some(ray_e)) = (self.cfg.target.shape, self.ground_d_m, m.bottom_ray_e) else { return None };
        let R_ne = pose.kin.R_ne;
        let h_cam = g - pose.kin.r_c_ned_m.z;
        if !(h_cam >= sc.min_height_m) {
            return None;
        }
        let axis = R_ne * Vector3::z();
        let fwd_n = Vector3::new(axis.x, axis.y, 0.0);
        if !(fwd_n.norm() > 0.1) {
            return None;
        }
        let fwd_n = fwd_n.normalize();
        let forward = |ray_e: &Vector3<f64>| {
            let d = R_ne * ray_e;
            (d.z > 1e-3).then(|| h_cam * fwd_n.dot(&d) / d.z)
        };
        let y = forward(&ray_e)?;
        // One pixel down the image, in e axes.
        let dray = pose.R_ec * Vector3::new(0.0, 1.0 / self.intrinsics.fy, 0.0);
        let J_px = (forward(&(ray_e + dray))? - forward(&(ray_e - dray))?) * 0.5;
        let var = (sc.terrain_std_m * y / h_cam).powi(2) + J_px * J_px * self.noise.sigma_px().powi(2);
        (y > 0.0 && var.is_finite()).then(|| GroundObs { y, var, fwd_e: R_ne.inverse() * fwd_n })
    }

    /// Fuses the ground row into `belief` (after its box) where it is informative (the
    /// threshold `ground_max_std_rel`); the belief unchanged otherwise.
    fn fuse_ground(&self, belief: Belief<N_X>, obs: &GroundObs, track: &Track, pose: &Pose, ctx: &MeasurementContext) -> Result<(Belief<N_X>, bool), UkfError> {
        // Where the footprint's heading could move the measured corner by more than the row's
        // own noise, its errors are the heading's, which persist from box to box: not fused.
        if self.target_model().corner_offset_spread_m() > obs.var.sqrt() {
            return Ok((belief, false));
        }
        let row = GroundRow { ctx, fwd_e: obs.fwd_e };
        let p = row.centre(&belief.x);
        let Some(c) = row.lowest_corner(&p) else { return Ok((belief, false)) };
        // The corner's offset from the centre carries the size's and the heading's
        // uncertainty into the row.
        let offset = obs.fwd_e.dot(&c);
        let mut var = obs.var + (offset * self.size.std_rel()).powi(2);
        let sigma_psi = self.heading_std_rad(track);
        if sigma_psi > 0.0 {
            let at = |d: f64| {
                let ctx_d = self.context(pose, track.heading_rad + d);
                let r = GroundRow { ctx: &ctx_d, fwd_e: obs.fwd_e };
                r.lowest_corner(&p).map(|c| obs.fwd_e.dot(&c))
            };
            if let (Some(a), Some(b)) = (at(HEADING_DIFF_RAD), at(-HEADING_DIFF_RAD)) {
                let J = (a - b) / (2.0 * HEADING_DIFF_RAD);
                var += (J * sigma_psi).powi(2).min((0.5 * offset).powi(2) + 1.0);
            }
        }
        if !(var.sqrt() <= self.cfg.size.ground_max_std_rel * obs.y) {
            return Ok((belief, false));
        }
        let mp = self.ukf.predict_measurement(&belief, &row)?;
        let c = self.ukf.correct(&belief, &mp, &SVector::<f64, 1>::new(obs.y), &SMatrix::<f64, 1, 1>::new(var))?;
        Ok((c.belief, true))
    }

    /// `ln(w/h)` of a detector's box and its variance (each edge independent with variance
    /// `edge_var_px2`), unless the box touches the image's edge (then its shape is the
    /// image's) or is a few pixels across.
    fn measured_aspect(b: &BoxPx, clip_nc: &[f64; 4], edge_var_px2: f64) -> Option<(f64, f64)> {
        let (w, h) = (b.width_px(), b.height_px());
        (*clip_nc == UNCLIPPED && w > ASPECT_MIN_SIZE_PX && h > ASPECT_MIN_SIZE_PX).then(|| ((w / h).ln(), 2.0 * edge_var_px2 * (1.0 / (w * w) + 1.0 / (h * h))))
    }

    /// The image's edge (normalised) on each side of `b` within `ASPECT_EDGE_MARGIN_PX` of
    /// it, infinite on the others (`BoxMeasurement::clip_nc`).
    fn clip_sides(&self, b: &BoxPx) -> [f64; 4] {
        let k = &self.intrinsics;
        let (w, h) = (k.width_px as f64, k.height_px as f64);
        let m = ASPECT_EDGE_MARGIN_PX;
        let (l, r, t, bo) = (b.x0 <= m, b.x1 >= w - m, b.y0 <= m, b.y1 >= h - m);
        [
            if l { -k.cu / k.fx } else { f64::NEG_INFINITY },
            if r { (w - k.cu) / k.fx } else { f64::INFINITY },
            if t { -k.cv / k.fy } else { f64::NEG_INFINITY },
            if bo { (h - k.cv) / k.fy } else { f64::INFINITY },
        ]
    }

    fn context(&self, pose: &Pose, heading_rad: f64) -> MeasurementContext {
        let R_ne = pose.kin.R_ne.matrix();
        let shape = ShapeGeometry::new(&self.target_model(), heading_rad, R_ne, pose.R_ec.matrix());
        context(&self.intrinsics, R_ne, self.cfg.area_measurement, self.cfg.x3_min_per_m, shape)
    }

    /// The camera's motion between the track's pose and `now`.
    fn motion(&self, prev: &Pose, now: &Pose) -> CameraMotion {
        let dt = now.t_s - prev.t_s;
        let w_e_radps = match self.cfg.rates {
            RateSource::PoseDelta if dt > 0.0 => (prev.kin.R_ne.inverse() * now.kin.R_ne).scaled_axis() / dt,
            _ => 0.5 * (prev.kin.w_e_radps + now.kin.w_e_radps),
        };
        let v_c_ned_mps = 0.5 * (prev.kin.R_ne * prev.kin.v_e_mps + now.kin.R_ne * now.kin.v_e_mps);
        CameraMotion { R_ne0: prev.kin.R_ne, w_e_radps, v_c_ned_mps }
    }

    /// Predicts `belief` over `dt` (a zero interval predicts nothing) with the process noise
    /// `q` (per reference step).
    fn predict(&self, belief: &Belief<N_X>, motion: &CameraMotion, dt: f64, q: &StateVector) -> Result<Prediction<N_X>, UkfError> {
        if !(dt > 0.0) {
            return Ok(Prediction { belief: *belief, spread_diag: belief.P.diagonal(), jittered: false });
        }
        let f = TargetProcess::new(motion, dt);
        let Q = self.process_noise(&belief.x, motion.R_ne0.matrix(), q, dt);
        self.ukf.predict(belief, &f, &Q)
    }

    /// The manoeuvre model's process noise from the quiet model's `q_ref`: the velocity rows
    /// (the white acceleration) `accel_scale` times stronger, and at least `accel_floor_rel`
    /// times the prior's.
    fn manoeuvre_q(&self, q_ref: &StateVector) -> StateVector {
        let m = &self.cfg.manoeuvre;
        let mut q = *q_ref;
        for i in VEL..VEL + 3 {
            q[i] = (q[i] * m.accel_scale).max(self.cfg.q0_diag[i] * m.accel_floor_rel);
        }
        q
    }

    /// Every model's prediction of the track to `pose` and its measurement, from the mixed
    /// beliefs (IMM step 1), and their mixture. Inlined: out of line, its ~3 KB result was
    /// copied out of the `Result` on every step.
    #[inline(always)]
    fn predict_bank(&self, track: &Track, pose: &Pose, q_ref: &StateVector, ctx: &MeasurementContext) -> Result<BankPrediction, UkfError> {
        let dt = pose.t_s - track.pose.t_s;
        let motion = self.motion(&track.pose, pose);
        let m = &self.cfg.manoeuvre;
        let (n, c, starts) = match &track.models {
            None => (1, [1.0, 0.0], [track.belief; N_MODELS]),
            Some(models) => {
                let (c, mixed) = imm::mix(&models.beliefs, &models.mu, &imm::transition(dt, &m.sojourn_s));
                (N_MODELS, c, mixed)
            }
        };
        let mut preds = [Prediction { belief: track.belief, spread_diag: track.belief.P.diagonal(), jittered: false }; N_MODELS];
        let mut mps = [MeasurementPrediction { z: SVector::zeros(), Pzz: SMatrix::zeros(), Pxz: SMatrix::zeros(), jittered: false }; N_MODELS];
        for j in 0..n {
            let q = if j == MANOEUVRE { self.manoeuvre_q(q_ref) } else { *q_ref };
            preds[j] = self.predict(&starts[j], &motion, dt, &q)?;
            mps[j] = self.ukf.predict_measurement(&preds[j].belief, &FullMeasurement(ctx))?;
        }
        let (x_pred, mp) = if n == 1 {
            (preds[0].belief.x, mps[0])
        } else {
            let x = imm::mean(&[preds[0].belief, preds[1].belief], &c);
            // A predicted measurement's mean and spread mix as a belief's do.
            let Belief { x: z, P: Pzz } = imm::combine(&[Belief { x: mps[0].z, P: mps[0].Pzz }, Belief { x: mps[1].z, P: mps[1].Pzz }], &c);
            let Pxz = (0..n).fold(SMatrix::zeros(), |acc, j| acc + (mps[j].Pxz + (preds[j].belief.x - x) * (mps[j].z - z).transpose()) * c[j]);
            (x, MeasurementPrediction { z, Pzz, Pxz, jittered: mps[0].jittered || mps[1].jittered })
        };
        Ok(BankPrediction { n, preds, mps, c, motion, x_pred, mp })
    }

    /// The process noise over `dt` from `q_ref` (per reference step), in the configured form
    /// (config `ProcessNoise`). The paper's adaptive method estimates nine independent
    /// variances and so always applies them as a diagonal.
    fn process_noise(&self, x: &StateVector, R_ne: &Matrix3<f64>, q_ref: &StateVector, dt: f64) -> StateCovariance {
        let per_ref = dt / self.cfg.q_reference_dt_s;
        let diagonal = self.cfg.process_noise == ProcessNoise::Diagonal || self.adaptive.method() == Some(QMethod::Paper);
        if diagonal {
            return StateCovariance::from_diagonal(&(q_ref * per_ref));
        }
        // White acceleration of spectral density q_a (m²/s³) per NED axis.
        let q_a = Vector3::new(q_ref[VEL], q_ref[VEL + 1], q_ref[VEL + 2] * self.cfg.vertical_accel_rel) / self.cfg.q_reference_dt_s;
        let A = Matrix3::from_diagonal(&q_a);
        let Q_pp = A * (dt * dt * dt / 3.0);
        let Q_pv = A * (dt * dt / 2.0);
        let Q_vv = A * dt;
        // J_f = ∂[x1, x2, x3]/∂r_q: the features of p_e = R_neᵀ (r_q − r_c).
        let (x1, x2, x3) = (x[X1], x[X2], x[X3]);
        let J = Matrix3::new(1.0, 0.0, -x1, 0.0, 1.0, -x2, 0.0, 0.0, -x3) * (x3 * R_ne.transpose());
        let Q_fp = J * Q_pp;
        let mut Q = StateCovariance::zeros();
        let feature = Matrix3::from_diagonal(&Vector3::new(q_ref[X1], q_ref[X2], q_ref[X3])) * (self.cfg.feature_noise_rel * per_ref);
        Q.fixed_view_mut::<3, 3>(X1, X1).copy_from(&(Q_fp * J.transpose() + feature));
        Q.fixed_view_mut::<3, 3>(X1, POS).copy_from(&Q_fp);
        Q.fixed_view_mut::<3, 3>(X1, VEL).copy_from(&(J * Q_pv));
        Q.fixed_view_mut::<3, 3>(POS, POS).copy_from(&Q_pp);
        Q.fixed_view_mut::<3, 3>(POS, VEL).copy_from(&Q_pv);
        Q.fixed_view_mut::<3, 3>(VEL, VEL).copy_from(&Q_vv);
        // The lower blocks mirror the upper ones.
        for i in 0..N_X {
            for j in 0..i {
                Q[(i, j)] = Q[(j, i)];
            }
        }
        Q
    }

    fn r_rc(&self) -> Matrix3<f64> {
        Matrix3::from_diagonal(&Vector3::new(self.cfg.r_diag[3], self.cfg.r_diag[4], self.cfg.r_diag[5]))
    }

    fn advance(&self, track: &Track, pose: &Pose, meas: Option<&BoxMeasurement>) -> Result<Advance, UkfError> {
        let dt = pose.t_s - track.pose.t_s;
        let q = self.adaptive.status();
        let ctx = self.context(pose, track.heading_rad);
        let ctx = meas.map_or(ctx, |m| ctx.clipped_like(m));
        let bank = self.predict_bank(track, pose, &q.q_diag, &ctx)?;
        let n = bank.n;
        let jitters = (0..n).map(|j| bank.preds[j].jittered as u64 + bank.mps[j].jittered as u64).sum::<u64>();
        let r_c = pose.kin.r_c_ned_m;
        let R_rc = self.r_rc();
        let spread = meas.map(|m| self.heading_spread(track, pose, m));
        let R_box_at = |x: &StateVector| match (meas, &spread) {
            (Some(m), Some(spread)) => self.box_noise(spread, x, m),
            _ => Matrix3::from_diagonal(&Vector3::new(self.cfg.r_diag[0], self.cfg.r_diag[1], self.cfg.r_diag[2])),
        };
        let R_full_with = |R_box: Matrix3<f64>| {
            let mut R = SMatrix::<f64, Z_ROWS, Z_ROWS>::zeros();
            R.fixed_view_mut::<3, 3>(0, 0).copy_from(&R_box);
            R.fixed_view_mut::<3, 3>(3, 3).copy_from(&R_rc);
            R
        };
        // The fusion decision is the mixture's (the one model's without the IMM).
        let R_box = R_box_at(&bank.x_pred);
        let box_nis = match meas {
            Some(m) => Some(bank.mp.rows(BOX_IDX).nis(&m.z, &R_box)?),
            None => None,
        };
        // A box beyond the gate but within `nis_inflate_max` is fused with its R inflated
        // until its NIS is the gate's (`inflation_to_gate`), in each model by its own NIS.
        let inflation = |mp: &MeasurementPrediction<N_X, Z_ROWS>, m: &BoxMeasurement, R: &Matrix3<f64>, nis: f64| {
            if nis > self.cfg.nis_gate_box { inflation_to_gate(&mp.rows(BOX_IDX), &m.z, R, nis, self.cfg.nis_gate_box) } else { 1.0 }
        };
        let R_full = R_full_with(match (meas, box_nis) {
            (Some(m), Some(nis)) if nis <= self.cfg.nis_inflate_max => R_box * inflation(&bank.mp, m, &R_box, nis),
            _ => R_box,
        });
        let mut beliefs = [track.belief; N_MODELS];
        let mut mu = bank.c;
        let ground = meas.and_then(|m| self.ground_obs(pose, m));
        let mut ground_fused = false;
        // The adaptive Q's sample is the box's update alone (the paper's method).
        let mut box_P_cv = track.belief.P;
        let (fusion, delta_x, nu_box) = match (meas, box_nis) {
            (Some(m), Some(nis)) if nis <= self.cfg.nis_gate_box.max(self.cfg.nis_inflate_max) => {
                let z = SVector::<f64, Z_ROWS>::from([m.z.x, m.z.y, m.z.z, r_c.x, r_c.y, r_c.z]);
                let mut log_likelihood = [f64::NEG_INFINITY; N_MODELS];
                let mut delta_x = None;
                for j in 0..n {
                    let (mp_j, x_j) = (&bank.mps[j], &bank.preds[j].belief.x);
                    let R_j = if n == 1 { R_box } else { R_box_at(x_j) };
                    let (nis_j, log_det_j) = mp_j.rows(BOX_IDX).nis_log_det(&m.z, &R_j)?;
                    log_likelihood[j] = -0.5 * (nis_j + log_det_j);
                    let R_j = if n == 1 { R_full } else { R_full_with(R_j * inflation(mp_j, m, &R_j, nis_j)) };
                    let c = self.ukf.correct(&bank.preds[j].belief, mp_j, &z, &R_j)?;
                    beliefs[j] = c.belief;
                    if j == CV {
                        delta_x = Some(c.K * c.innovation);
                        box_P_cv = c.belief.P;
                    }
                    if let Some(obs) = &ground {
                        let (b, fused) = self.fuse_ground(beliefs[j], obs, track, pose, &ctx)?;
                        beliefs[j] = b;
                        ground_fused |= fused;
                    }
                }
                if n > 1 {
                    mu = imm::posterior(&bank.c, &log_likelihood).unwrap_or(bank.c);
                }
                let nu_box = m.z - Vector3::new(bank.mp.z[0], bank.mp.z[1], bank.mp.z[2]);
                (Fusion::Fused { nis }, delta_x, Some(nu_box))
            }
            (m, nis) => {
                // Without a box, the camera position says nothing about the target that the
                // prediction does not already hold (r_c = r_q − R p is the model's own
                // constraint, and r_c is measured to 1 cm), but with a coasting covariance
                // the unscented mean of the 1/x3 in r_c is biased, and fusing it to 1 cm
                // "corrects" the velocity with that bias: measured on `occlusions`, the
                // velocity ran away within a 2-s blackout. So by default a box-less step only
                // predicts (`coast_fuse_rc`).
                for j in 0..n {
                    let pred = &bank.preds[j].belief;
                    beliefs[j] = if self.cfg.coast_fuse_rc {
                        self.ukf.correct(pred, &bank.mps[j].rows(RC_IDX), &r_c, &R_rc)?.belief
                    } else {
                        self.reanchored(pred, pose, &q.q_diag, dt).ok_or(UkfError::NonFinite)?
                    };
                }
                let nu_box = m.map(|m| m.z - Vector3::new(bank.mp.z[0], bank.mp.z[1], bank.mp.z[2]));
                let fusion = match nis {
                    Some(nis) => Fusion::BoxRejected { nis },
                    None => Fusion::CameraOnly,
                };
                (fusion, None, nu_box)
            }
        };
        let belief = if n == 1 { beliefs[0] } else { imm::combine(&beliefs, &mu) };
        // D_k = P_k + K ε εᵀ Kᵀ − S_pred (diagonal), per reference step; only from steps
        // that fused a box and integrated an interval. The constant-velocity model's: the
        // paper's adaptive Q estimates that model's noise.
        let q_sample = match delta_x {
            Some(dx) if dt > 0.0 => {
                let per_ref = self.cfg.q_reference_dt_s / dt;
                let (P, spread) = (&box_P_cv, &bank.preds[CV].spread_diag);
                Some(StateVector::from_fn(|i, _| (P[(i, i)] + dx[i] * dx[i] - spread[i]) * per_ref))
            }
            _ => None,
        };
        let fused_box = matches!(fusion, Fusion::Fused { .. });
        let rejected_in_row = match fusion {
            Fusion::Fused { .. } => 0,
            Fusion::BoxRejected { .. } => track.rejected_in_row + 1,
            _ => track.rejected_in_row,
        };
        let models = track.models.map(|_| Models { beliefs, mu });
        let mut next = Track {
            rejected_in_row,
            t_start_s: track.t_start_s,
            belief,
            pose: *pose,
            heading_rad: track.heading_rad,
            heading_from_velocity: track.heading_from_velocity,
            heading_anchor: track.heading_anchor,
            heading_std_rad: track.heading_std_rad,
            t_last_box_s: if fused_box { pose.t_s } else { track.t_last_box_s },
            q_diag: q.q_diag,
            models,
        };
        self.update_heading(&mut next, if fused_box { meas } else { None }, dt);
        let nu_rc = r_c - Vector3::new(bank.mp.z[3], bank.mp.z[4], bank.mp.z[5]);
        Ok(Advance {
            track: next,
            inputs: StepInputs {
                motion: bank.motion,
                R_ne: pose.kin.R_ne,
                r_c_ned_m: r_c,
                measured_box: meas.copied(),
                R_ec: pose.R_ec,
                heading_rad: track.heading_rad,
                heading_std_rad: track.heading_std_rad,
            },
            fusion,
            innovation: Innovation { z_pred: bank.mp.z, S: bank.mp.Pzz + R_full, nu_box, nu_rc },
            q_sample,
            jitters,
            q_adapted: q.adapted,
            q_at_floor: q.at_floor,
            q_at_ceiling: q.at_ceiling,
            ground_fused,
        })
    }

    /// The prediction with its features recomputed from its NED part, `f = features(R_en
    /// (r_q − r_c))`, and their covariance carried through the Jacobian (`J P_pp Jᵀ` plus
    /// this step's independent feature noise), for a step that fused no box. Without a box
    /// the features are only the target's position seen from the camera, but predicted on
    /// their own (RK4 of a ratio through a growing spread) they run away from it: measured
    /// on `paper` with 4-s blackouts, x3 reached −10⁸⁵ within 1.2 s of coasting while the NED
    /// prediction stayed within a metre, and the track was lost. `None` if the target is
    /// not in front of the camera plane.
    fn reanchored(&self, b: &Belief<N_X>, pose: &Pose, q_ref: &StateVector, dt: f64) -> Option<Belief<N_X>> {
        let x = &b.x;
        let R_en = *pose.kin.R_ne.inverse().matrix();
        let p_e = R_en * (Vector3::new(x[POS], x[POS + 1], x[POS + 2]) - pose.kin.r_c_ned_m);
        if !(p_e.z * self.cfg.x3_min_per_m < 1.0 && p_e.z > 1e-3) {
            return None;
        }
        let f = features_of_point(&p_e);
        let J = Matrix3::new(f.z, 0.0, -f.x * f.z, 0.0, f.z, -f.y * f.z, 0.0, 0.0, -f.z * f.z) * R_en;
        let mut T = StateCovariance::identity();
        T.fixed_view_mut::<3, 3>(X1, X1).fill(0.0);
        T.fixed_view_mut::<3, 3>(X1, POS).copy_from(&J);
        let mut P = T * b.P * T.transpose();
        let per_ref = dt / self.cfg.q_reference_dt_s;
        for i in 0..3 {
            P[(X1 + i, X1 + i)] += self.cfg.feature_noise_rel * q_ref[X1 + i] * per_ref;
        }
        let P = 0.5 * (P + P.transpose());
        let mut x_new = *x;
        x_new.fixed_rows_mut::<3>(X1).copy_from(&f);
        let out = Belief { x: x_new, P };
        out.is_finite().then_some(out)
    }

    /// Inlined, so the `Advance` is not copied into its frame.
    #[inline(always)]
    fn commit(&mut self, adv: Advance, dt_s: f64) -> StepReport {
        let c = &mut self.counters;
        c.cholesky_jitter += adv.jitters;
        c.q_at_floor += adv.q_at_floor as u64;
        c.q_at_ceiling += adv.q_at_ceiling as u64;
        c.ground_fused += adv.ground_fused as u64;
        match adv.fusion {
            Fusion::Fused { .. } => c.fused += 1,
            Fusion::BoxRejected { .. } => c.box_rejected += 1,
            Fusion::CameraOnly => c.camera_only += 1,
            _ => {}
        }
        if let Some(d) = adv.q_sample {
            self.adaptive.push(&d);
            c.q_samples += 1;
        }
        if let Fusion::Fused { nis } | Fusion::BoxRejected { nis } = adv.fusion {
            self.adaptive.push_nis(nis, BOX_IDX.len());
        }
        self.track = Some(adv.track);
        StepReport {
            t_s: adv.track.pose.t_s,
            dt_s,
            fusion: adv.fusion,
            innovation: Some(adv.innovation),
            q_adapted: adv.q_adapted,
            inputs: Some(adv.inputs),
        }
    }

    /// Drops any state (after `reason`) and starts from the box, if there is one.
    fn start(&mut self, pose: Pose, meas: Option<&BoxMeasurement>, reason: Option<ResetReason>) -> StepReport {
        if reason.is_some() {
            self.reset();
        }
        let fusion = match (meas.and_then(|m| self.initial_track(&pose, m)), reason) {
            (Some(track), _) => {
                self.track = Some(track);
                self.counters.initialisations += 1;
                Fusion::Initialised { after_reset: reason }
            }
            (None, Some(reason)) => Fusion::Reset { reason },
            (None, None) => Fusion::Waiting,
        };
        StepReport { t_s: pose.t_s, dt_s: 0.0, fusion, innovation: None, q_adapted: false, inputs: None }
    }

    /// The track a first box gives: features from the box, position from the camera and
    /// the ray, zero velocity with a large variance; the covariance of the position follows
    /// the features' through the Jacobian (so `r_c = r_q − R p` holds from the start).
    fn initial_track(&self, pose: &Pose, m: &BoxMeasurement) -> Option<Track> {
        if m.clip_nc != UNCLIPPED {
            return None;
        }
        let R_ne = pose.kin.R_ne;
        let flat_area = self.target_model().side_area_m2();
        // The box model's heading before any velocity: the long side faces the camera.
        let guess = initial_features(&self.context(pose, 0.0), m, flat_area);
        let heading_rad = facing_heading(&(R_ne * Vector3::new(guess.x, guess.y, 1.0)));
        let f = initial_features(&self.context(pose, heading_rad), m, flat_area);
        if !(f.z > self.cfg.x3_min_per_m && f.iter().all(|v| v.is_finite())) {
            return None;
        }
        let fx = self.intrinsics.fx;
        let fy = self.intrinsics.fy;
        let rel_meas = m.r_diag.z.sqrt() / m.z.z
            * match self.cfg.area_measurement {
                AreaMeasurement::Area => 0.5,
                AreaMeasurement::Sqrt => 1.0,
            };
        let rel_x3 = (self.cfg.init_x3_rel_std.powi(2) + rel_meas * rel_meas).sqrt();
        let Pf = Matrix3::from_diagonal(&Vector3::new(m.r_diag.x / (fx * fx), m.r_diag.y / (fy * fy), (rel_x3 * f.z).powi(2)));
        let J = position_jacobian(R_ne.matrix(), &f);
        let r_q = pose.kin.r_c_ned_m + R_ne * (Vector3::new(f.x, f.y, 1.0) / f.z);
        let mut x = StateVector::zeros();
        x[X1] = f.x;
        x[X2] = f.y;
        x[X3] = f.z;
        x.fixed_rows_mut::<3>(POS).copy_from(&r_q);
        let mut P = StateCovariance::zeros();
        P.fixed_view_mut::<3, 3>(X1, X1).copy_from(&Pf);
        P.fixed_view_mut::<3, 3>(POS, X1).copy_from(&(J * Pf));
        P.fixed_view_mut::<3, 3>(X1, POS).copy_from(&(Pf * J.transpose()));
        P.fixed_view_mut::<3, 3>(POS, POS).copy_from(&(J * Pf * J.transpose() + self.r_rc()));
        P.fixed_view_mut::<3, 3>(VEL, VEL).copy_from(&(Matrix3::identity() * self.cfg.init_velocity_std_mps.powi(2)));
        let belief = Belief { x, P };
        belief.is_finite().then_some(Track {
            belief,
            pose: *pose,
            heading_rad,
            heading_from_velocity: false,
            heading_anchor: Vector3::new(r_q.x, r_q.y, 0.0),
            heading_std_rad: self.cfg.target.heading_std_unknown_deg.to_radians(),
            t_last_box_s: pose.t_s,
            q_diag: self.adaptive.status().q_diag,
            rejected_in_row: 0,
            t_start_s: pose.t_s,
            models: self.cfg.manoeuvre.enabled.then(|| Models::start(belief, imm::stationary(&self.cfg.manoeuvre.sojourn_s))),
        })
    }

    /// After `reinit_after_rejected` consecutive rejected boxes: features and position from
    /// this box, velocity (and the box model's heading) kept from the drifted track — a
    /// blackout loses where the target is, not how it moves.
    fn reinit_from_box(&mut self, adv: &Advance, pose: &Pose, m: &BoxMeasurement) -> StepReport {
        let boxes = adv.track.rejected_in_row;
        self.counters.reinit_rejected += 1;
        let reason = Some(ResetReason::Rejected { boxes });
        let Some(mut track) = self.initial_track(pose, m) else {
            // The box cannot start a track: keep the prediction.
            let mut adv_track = adv.track;
            adv_track.rejected_in_row = 0;
            self.track = Some(adv_track);
            return StepReport { t_s: pose.t_s, dt_s: 0.0, fusion: adv.fusion, innovation: Some(adv.innovation), q_adapted: adv.q_adapted, inputs: Some(adv.inputs) };
        };
        let old = &adv.track.belief;
        track.belief.x.fixed_rows_mut::<3>(VEL).copy_from(&old.x.fixed_rows::<3>(VEL));
        track.belief.P.fixed_view_mut::<3, 3>(VEL, VEL).copy_from(&old.P.fixed_view::<3, 3>(VEL, VEL));
        // The velocity kept is as old as the track it comes from.
        track.t_start_s = adv.track.t_start_s;
        // The models restart from the new belief with what they knew of the motion.
        if let (Some(models), Some(old)) = (track.models.as_mut(), adv.track.models) {
            *models = Models::start(track.belief, old.mu);
        }
        if adv.track.heading_from_velocity {
            track.heading_rad = adv.track.heading_rad;
            track.heading_std_rad = adv.track.heading_std_rad;
            track.heading_from_velocity = true;
        }
        // The heading is measured afresh from where the target was found.
        self.track = Some(track);
        self.counters.initialisations += 1;
        // The inputs of the step that led here (predict and the rejected box), so a replay can
        // follow the decision.
        StepReport { t_s: pose.t_s, dt_s: 0.0, fusion: Fusion::Initialised { after_reset: reason }, innovation: None, q_adapted: adv.q_adapted, inputs: Some(adv.inputs) }
    }

    /// The box model's heading and its standard deviation. Three regimes:
    /// - moving fast enough that the velocity's direction is known to `heading_velocity_std_deg`
    ///   (speed ≥ σ_v / that): the velocity's direction, σ_ψ = σ_v / speed — no lag in a turn;
    /// - moving, but slowly: the direction of the estimated horizontal displacement over the
    ///   last `heading_baseline_m` of travel (`TargetConfig::heading_baseline_m`);
    /// - standing (speed below `heading_min_speed_mps`): the last heading is held and the
    ///   chord's anchor follows the target. A stopped car keeps the heading it stopped with: its
    ///   velocity is noise around zero, whose direction says nothing.
    /// Before the target has moved, its long side faces the camera. A box turned by π is the
    /// same box, so a reversing target needs nothing special.
    /// The box model's heading as a belief of its own (mean and variance, modulo π: a box is
    /// the same turned by π), updated on a grid (docs/estimator.md, "Tracking with
    /// no tuning"): it drifts as a random walk of `heading_rate_std_dps`; a fused box's shape
    /// (`ln w/h` against the box model's at each heading of the grid, at the state just
    /// fused) and, when the velocity's direction is known to `heading_velocity_std_deg`, the
    /// velocity's direction are measurements of it. The shape is what the box model needs
    /// the heading for, and it does not depend on the range, so unlike a chord of travel it
    /// does not carry the range's error into the heading; where the shape barely changes
    /// with the heading (a side seen square-on), neither does the box model's prediction.
    fn update_heading_bayes(&self, t: &mut Track, fused: Option<&BoxMeasurement>, dt_s: f64) {
        let tc = &self.cfg.target;
        let floor = tc.heading_std_deg.to_radians();
        let x = &t.belief.x;
        let v = Vector3::new(x[VEL], x[VEL + 1], 0.0);
        let speed = v.norm();
        let sigma_v = horizontal_velocity_std(&t.belief.P);
        let mut var = t.heading_std_rad.powi(2) + heading_walk_rad(tc, speed + sigma_v).powi(2) * dt_s.max(0.0);
        let mut mean = t.heading_rad;
        let ray = Vector3::new(x[POS], x[POS + 1], x[POS + 2]) - t.pose.kin.r_c_ned_m;
        let los_rad = ray.y.atan2(ray.x);
        let moving = speed >= tc.heading_min_speed_mps.max(tc.heading_velocity_snr * sigma_v) && t.pose.t_s - t.t_start_s >= tc.heading_velocity_min_age_s;
        if moving {
            // A box turned by δ either way from the line of sight has the same shape, so
            // the shape cannot tell the two apart, but the centre of its box can (the nearer
            // end looks bigger): the side is the velocity's, which a car drives along.
            let heading_v = v.y.atan2(v.x);
            let mirrored = 2.0 * los_rad - mean;
            // Only on a clear verdict: the mirror nearer the velocity's direction by twice
            // that direction's uncertainty (a standing or braking car's velocity points anywhere).
            let sigma_dir = (sigma_v / speed).hypot(floor);
            if wrap_half_turn(mirrored - heading_v).abs() + 2.0 * sigma_dir < wrap_half_turn(mean - heading_v).abs() {
                mean = mirrored;
            }
            // The velocity's direction, weighted by how well it is known, and gated like
            // any measurement: a direction beyond HEADING_GATE_SIGMAS of the heading's
            // belief is the velocity's error, not a turn (a braking car's velocity swings
            // about while its σ says it is known; the heading cannot follow that fast).
            let innovation = wrap_half_turn(heading_v - mean);
            let s = var + sigma_dir * sigma_dir;
            if innovation * innovation <= HEADING_GATE_SIGMAS * HEADING_GATE_SIGMAS * s {
                let k = var / s;
                mean += k * innovation;
                var *= 1.0 - k;
            }
            t.heading_from_velocity = true;
        }
        if let Some((a_meas, a_var)) = fused.and_then(|m| m.aspect_ln) {
            let a_var = a_var + floor.powi(2);
            let sign = if wrap_half_turn(mean - los_rad) >= 0.0 { 1.0 } else { -1.0 };
            // total(δ) = (a − a(ψ))²/σ_a² + wrap(ψ − mean)²/var, ψ = los + sign·δ on the grid,
            // within ASPECT_WINDOW_SIGMAS of the prior (beyond, the prior term alone is more
            // than their square: such a heading cannot be the best).
            let mut totals = [f64::INFINITY; ASPECT_GRID_N];
            let k_mean = wrap_half_turn(mean - los_rad).abs() / ASPECT_GRID_STEP_RAD;
            let half_width = ASPECT_WINDOW_SIGMAS * var.sqrt() / ASPECT_GRID_STEP_RAD + 2.0;
            let k_lo = (k_mean - half_width).floor().max(0.0) as usize;
            let k_hi = ((k_mean + half_width).ceil() as usize).min(ASPECT_GRID_N - 1);
            let (ctx, target) = (self.context(&t.pose, mean), self.target_model());
            if let Some(aspect_ln) = ctx.aspect_ln_by_heading(&target, x) {
                for (k, total) in totals.iter_mut().enumerate().take(k_hi + 1).skip(k_lo) {
                    let psi = los_rad + sign * k as f64 * ASPECT_GRID_STEP_RAD;
                    if let Some(a) = aspect_ln(psi) {
                        *total = (a_meas - a).powi(2) / a_var + wrap_half_turn(psi - mean).powi(2) / var;
                    }
                }
            }
            let k = (0..ASPECT_GRID_N).fold(0, |best, k| if totals[k] < totals[best] { k } else { best });
            if totals[k].is_finite() && k > 0 && k + 1 < ASPECT_GRID_N {
                let (tm, t0, tp) = (totals[k - 1], totals[k], totals[k + 1]);
                let second = tp - 2.0 * t0 + tm;
                if second.is_finite() && second > 0.0 {
                    // The parabola's vertex and its curvature (total = (ψ − ψ̂)²/var + c).
                    let offset = (0.5 * (tm - tp) / second).clamp(-1.0, 1.0);
                    mean = los_rad + sign * (k as f64 + offset) * ASPECT_GRID_STEP_RAD;
                    var = var.min(2.0 * ASPECT_GRID_STEP_RAD.powi(2) / second);
                    t.heading_from_velocity = true;
                }
            }
        }
        if !t.heading_from_velocity {
            mean = facing_heading(&ray);
            var = tc.heading_std_unknown_deg.to_radians().powi(2);
        }
        t.heading_rad = wrap_half_turn(mean);
        t.heading_std_rad = var.sqrt().max(floor);
    }

    fn update_heading(&self, t: &mut Track, fused: Option<&BoxMeasurement>, dt_s: f64) {
        let tc = &self.cfg.target;
        if tc.heading_from_aspect && tc.shape == Shape::Box {
            self.update_heading_bayes(t, fused, dt_s);
            return;
        }
        let x = &t.belief.x;
        let r = Vector3::new(x[POS], x[POS + 1], 0.0);
        let v = Vector3::new(x[VEL], x[VEL + 1], 0.0);
        let speed = v.norm();
        let sigma_v = horizontal_velocity_std(&t.belief.P);
        let d = r - t.heading_anchor;
        let floor = tc.heading_std_deg.to_radians();
        if speed < tc.heading_min_speed_mps {
            t.heading_anchor = r;
        } else if sigma_v < speed * tc.heading_velocity_std_deg.to_radians() {
            t.heading_rad = v.y.atan2(v.x);
            t.heading_from_velocity = true;
            t.heading_std_rad = floor.hypot(sigma_v / speed);
            t.heading_anchor = r;
        } else if d.norm() >= tc.heading_baseline_m {
            t.heading_rad = d.y.atan2(d.x);
            t.heading_from_velocity = true;
            let P = &t.belief.P;
            // Both ends of the chord carry the horizontal position error.
            let pos_var = 0.5 * (P[(POS, POS)] + P[(POS + 1, POS + 1)]);
            t.heading_std_rad = floor.hypot((2.0 * pos_var.max(0.0)).sqrt() / tc.heading_baseline_m);
            t.heading_anchor = r;
        }
        if !t.heading_from_velocity {
            let ray = Vector3::new(x[POS], x[POS + 1], x[POS + 2]) - t.pose.kin.r_c_ned_m;
            t.heading_rad = facing_heading(&ray);
            t.heading_std_rad = tc.heading_std_unknown_deg.to_radians();
        }
    }
}

/// Grid of the box model's heading relative to the line of sight searched for the one that
/// explains a box's shape (rad): 0 to 90° in 3° steps on the side of the line of sight the
/// heading is on (a box looks the same turned either way by the same angle), refined by a
/// parabola through the best three (6° steps: 89 envelope cells against 96).
const ASPECT_GRID_STEP_RAD: f64 = 3.0 * std::f64::consts::PI / 180.0;
const ASPECT_GRID_N: usize = 31;
/// The heading grid is searched this many prior standard deviations either side of the
/// prior's mean.
const ASPECT_WINDOW_SIGMAS: f64 = 5.0;
/// A box this close to the image's edge (px) may be clipped: its shape says nothing.
const ASPECT_EDGE_MARGIN_PX: f64 = 1.0;
/// A box smaller than this (px) has no shape worth measuring.
const ASPECT_MIN_SIZE_PX: f64 = 6.0;

/// The gate on the velocity's direction as a measurement of the box model's heading (σ of
/// the innovation).
const HEADING_GATE_SIGMAS: f64 = 6.0;

/// The heading's random walk (rad per √s) of a target moving at up to `speed_mps`: the
/// configured one, bounded by the yaw rate of the tightest turn at that speed
/// (`TargetConfig::heading_turn_radius_m`), both scaled from the reference car to the
/// target's length (`TargetConfig::length_scale`): a target half as long yaws twice as
/// fast on a turn half as tight (a pedestrian turns on the spot).
fn heading_walk_rad(tc: &TargetConfig, speed_mps: f64) -> f64 {
    let k = tc.length_scale();
    let walk = tc.heading_rate_std_dps.to_radians() / k;
    let radius_m = tc.heading_turn_radius_m * k;
    if radius_m > 0.0 { walk.min(speed_mps.max(0.0) / radius_m) } else { walk }
}

/// `x` wrapped into `(−π/2, π/2]`: a box is the same turned by π.
fn wrap_half_turn(x: f64) -> f64 {
    let h = std::f64::consts::FRAC_PI_2;
    let y = (x + h).rem_euclid(std::f64::consts::PI) - h;
    if y <= -h { y + std::f64::consts::PI } else { y }
}

/// The larger standard deviation of the horizontal (north, east) velocity (m/s).
/// Bound on the image features the divergence guard accepts (see `out_of_bounds`).
const MAX_FEATURE: f64 = 100.0;

/// The factor `λ ≥ 1` by which a box's R must grow for its NIS to come down to `gate`
/// (Chang 2014, "Robust Kalman filtering based on Mahalanobis distance as outlier judging
/// criterion"): `νᵀ (Pzz + λR)⁻¹ ν = gate`, by the fixed point `λ ← λ · NIS(λ)/gate`
/// (exact in one step when Pzz ≪ λR, monotone otherwise). A box a little outside the gate —
/// a burst of the box model's non-Gaussian error, the first boxes of a manoeuvre — then
/// moves the state by at most what a box on the gate's edge would, instead of being thrown
/// away; ten thrown away in a row re-initialise the track (a reset), which is what a hard
/// gate did to a filter lagging a turn. Boxes far outside (`nis_inflate_max`) are still
/// rejected: those are another object or a track that drifted in a blackout.
fn inflation_to_gate(mp: &MeasurementPrediction<N_X, 3>, z: &Vector3<f64>, R: &Matrix3<f64>, nis: f64, gate: f64) -> f64 {
    let mut lambda = nis / gate;
    for _ in 0..6 {
        match mp.nis(z, &(R * lambda)) {
            Ok(n) if n > gate * 1.01 => lambda *= n / gate,
            _ => break,
        }
    }
    lambda
}

pub fn horizontal_velocity_std(P: &StateCovariance) -> f64 {
    let (a, b, d) = (P[(VEL, VEL)], P[(VEL, VEL + 1)], P[(VEL + 1, VEL + 1)]);
    (0.5 * (a + d) + (0.25 * (a - d) * (a - d) + b * b).sqrt()).max(0.0).sqrt()
}

/// The heading that puts the target's long side square to a horizontal viewing ray (NED).
fn facing_heading(ray_ned: &Vector3<f64>) -> f64 {
    ray_ned.y.atan2(ray_ned.x) + std::f64::consts::FRAC_PI_2
}

fn ukf_error_name(e: UkfError) -> &'static str {
    match e {
        UkfError::CovarianceNotPositiveDefinite => "covariance not positive definite",
        UkfError::InnovationNotPositiveDefinite => "innovation covariance not positive definite",
        UkfError::NonFinite => "non-finite model output",
        UkfError::BadParameters => "bad sigma-point parameters",
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimator::synthetic::{stream, Sample, SyntheticConfig};

    /// The mean position error (% of range) over `[t0, t1]` s of an estimator told the
    /// default car while the truth is `scale` times it, camera about 1 m above the ground.
    fn size_error_pct(scale: f64, ground: bool, direct: bool, t0: f64, t1: f64) -> (f64, f64) {
        let k = Intrinsics::default();
        let told = TargetConfig { shape: Shape::Box, ..TargetConfig::default() };
        let truth = TargetConfig { length_m: told.length_m * scale, width_m: told.width_m * scale, height_m: told.height_m * scale, ..told };
        let s = stream(&SyntheticConfig { steps: (t1 / 0.02) as usize + 1, dropout_prob: 0.0, edge_noise_px: 2.0, target: truth, ..SyntheticConfig::default() }, &k, &CameraMount::default());
        let mut cfg = EstimatorConfig { target: told, ..EstimatorConfig::default() };
        cfg.size.ground_direct = direct;
        let mut est = TargetEstimator::new(cfg, k, CameraMount::default()).unwrap();
        if ground {
            // The stream's ground: the target's centre stands half its height above D = 0.
            est.set_ground_d(Some(0.0));
        }
        let (mut sum, mut n) = (0.0, 0);
        for x in &s {
            est.step(x.t_s, &x.vehicle, x.bbox.as_ref()).unwrap();
            if let (Some(e), true) = (est.estimate(), x.t_s >= t0) {
                sum += 100.0 * (e.r_q_ned_m - x.target_centre_ned_m).norm() / e.range_m.max(1e-3);
                n += 1;
            }
        }
        (sum / n.max(1) as f64, est.size_scale())
    }

    /// Issue 9, "Range without a known size": told a car 1/0.7 times too large, the direct
    /// ground sample of the size brings the range within 4 % (mean over 3–10 s; measured
    /// 2.6 %) and the size within 3 % of the truth; the slow sample of the filter's own
    /// range does not in that time (measured 6.1 %), and without a ground height the range
    /// stays ~30 % out.
    #[test]
    fn the_ground_gives_the_range_of_a_car_of_unknown_size() {
        let (direct, k_direct) = size_error_pct(0.7, true, true, 3.0, 10.0);
        let (slow, k_slow) = size_error_pct(0.7, true, false, 3.0, 10.0);
        let (none, _) = size_error_pct(0.7, false, true, 3.0, 10.0);
        eprintln!("direct {direct:.2} % (k {k_direct:.3}), slow {slow:.2} % (k {k_slow:.3}), no ground {none:.2} %");
        assert!(direct < 4.0 && (k_direct / 0.7 - 1.0).abs() < 0.03, "direct {direct} k {k_direct}");
        assert!(slow > 5.0 && slow > 1.5 * direct, "slow {slow} direct {direct}");
        assert!(none > 20.0, "{none}");
    }

    /// Over 3–20 s of a 3-px stream of `target` (camera ~1 m up, the ground at D = 0, the
    /// estimator told the right size): the mean position error (% of range) and the share of
    /// the fused boxes whose ground row was fused, with the row on or off.
    fn ground_row_error_pct(target: TargetConfig, ground_fuse: bool) -> (f64, f64) {
        let k = Intrinsics::default();
        let s = stream(&SyntheticConfig { steps: 1001, dropout_prob: 0.0, edge_noise_px: 3.0, target, ..SyntheticConfig::default() }, &k, &CameraMount::default());
        let mut cfg = EstimatorConfig { target, ..EstimatorConfig::default() };
        cfg.size.ground_fuse = ground_fuse;
        let mut est = TargetEstimator::new(cfg, k, CameraMount::default()).unwrap();
        est.set_ground_d(Some(0.0));
        let (mut sum, mut n) = (0.0, 0);
        for x in &s {
            est.step(x.t_s, &x.vehicle, x.bbox.as_ref()).unwrap();
            if let (Some(e), true) = (est.estimate(), x.t_s >= 3.0) {
                sum += 100.0 * (e.r_q_ned_m - x.target_centre_ned_m).norm() / e.range_m.max(1e-3);
                n += 1;
            }
        }
        let c = est.counters();
        (sum / n.max(1) as f64, c.ground_fused as f64 / c.fused.max(1) as f64)
    }

    /// Issue 9, "Range without a known size": the ground row is fused where the footprint's
    /// heading cannot move the corner it measures by more than the row's noise — a
    /// pedestrian's (0.10 m of spread), where it measures the range better than the box's
    /// area, whose noise a 35-px-wide box's width dominates (measured: every fused box, 1.31
    /// → 1.04 % of range) — and not a near car's (1.57 m: none of its boxes).
    #[test]
    fn the_ground_row_is_fused_for_a_pedestrian_s_footprint_and_not_a_car_s() {
        let walker = TargetConfig { shape: Shape::Box, length_m: 0.5, width_m: 0.5, height_m: 1.75, ..TargetConfig::default() };
        let car = TargetConfig { shape: Shape::Box, ..TargetConfig::default() };
        let (with_row, share) = ground_row_error_pct(walker, true);
        let (without_row, _) = ground_row_error_pct(walker, false);
        let (_, car_share) = ground_row_error_pct(car, true);
        eprintln!("pedestrian {with_row:.2} % with the row ({:.0} % of boxes), {without_row:.2} % without; car {:.0} %", 100.0 * share, 100.0 * car_share);
        assert!(share > 0.9, "{share}");
        assert!(with_row < 0.9 * without_row, "{with_row} {without_row}");
        assert_eq!(car_share, 0.0);
    }

    /// Over the last half of a 10-s stream of a car `scale` times the one the estimator is
    /// told, with no ground height to measure it: the mean squared position error along the
    /// camera → target line in units of the variance there, judged on the filter's `P` alone
    /// and on `position_covariance` (the size's share added).
    fn size_normalised_error(scale: f64) -> (f64, f64) {
        let k = Intrinsics::default();
        let told = TargetConfig { shape: Shape::Box, ..TargetConfig::default() };
        let truth = TargetConfig { length_m: told.length_m * scale, width_m: told.width_m * scale, height_m: told.height_m * scale, ..told };
        let s = stream(&SyntheticConfig { steps: 500, dropout_prob: 0.0, edge_noise_px: 2.0, target: truth, ..SyntheticConfig::default() }, &k, &CameraMount::default());
        let mut est = TargetEstimator::new(EstimatorConfig { target: told, ..EstimatorConfig::default() }, k, CameraMount::default()).unwrap();
        let (mut filter, mut whole, mut n) = (0.0, 0.0, 0);
        for (i, x) in s.iter().enumerate() {
            est.step(x.t_s, &x.vehicle, x.bbox.as_ref()).unwrap();
            if let (Some(e), true) = (est.estimate(), i >= s.len() / 2) {
                let u = (e.r_q_ned_m - x.vehicle.r_ned_m).normalize();
                let along_m2 = (e.r_q_ned_m - x.target_centre_ned_m).dot(&u).powi(2);
                filter += along_m2 / (u.transpose() * e.P.fixed_view::<3, 3>(POS, POS) * u)[0];
                whole += along_m2 / (u.transpose() * e.position_covariance() * u)[0];
                n += 1;
            }
        }
        (filter / n as f64, whole / n as f64)
    }

    /// A car 1.3 times the configured one, with no ground to measure it: the range is 30 %
    /// short, which the filter, given the size, cannot know (along the line of sight its error
    /// is thousands of its σ²), but the size's prior σ (30 %) along that line covers it
    /// (measured 1.0). With the right size the filter is consistent on its own (measured
    /// 0.97), and the share, the prior's 30 % that nothing has yet measured, only widens it.
    #[test]
    fn the_size_the_filter_is_given_is_counted_in_the_position_s_covariance() {
        let (filter, whole) = size_normalised_error(1.3);
        let (filter_1, whole_1) = size_normalised_error(1.0);
        eprintln!("x1.3: {filter:.1} on P, {whole:.2} on P + size; x1.0: {filter_1:.2} / {whole_1:.3}");
        assert!(filter > 100.0, "{filter}");
        assert!((0.5..2.0).contains(&whole), "{whole}");
        assert!(filter_1 < 3.0 && whole_1 <= filter_1, "{whole_1} {filter_1}");
    }

    /// The mean position error (% of range) over the last half of the synthetic stream of
    /// the box target with every box cut at the column `edge_px`, by an estimator that
    /// knows the image ends there (`knows_edge`) or takes it to be the default's width.
    fn clipped_error_pct(edge_px: f64, knows_edge: bool) -> f64 {
        let k = Intrinsics::default();
        let target = EstimatorConfig::default().target;
        let s = stream(&SyntheticConfig { steps: 500, dropout_prob: 0.0, target, ..SyntheticConfig::default() }, &k, &CameraMount::default());
        let k_est = if knows_edge { Intrinsics { width_px: edge_px as u32, ..k } } else { k };
        let mut est = TargetEstimator::new(EstimatorConfig::default(), k_est, CameraMount::default()).unwrap();
        let (mut sum, mut n) = (0.0, 0);
        for (i, x) in s.iter().enumerate() {
            let b = x.bbox.map(|b| BoxPx { x1: b.x1.min(edge_px), ..b }).filter(|b| b.is_well_formed());
            est.step(x.t_s, &x.vehicle, b.as_ref()).unwrap();
            if let (Some(e), true) = (est.estimate(), i >= s.len() / 2) {
                sum += 100.0 * (e.r_q_ned_m - x.target_centre_ned_m).norm() / e.range_m.max(1e-3);
                n += 1;
            }
        }
        sum / n.max(1) as f64
    }

    /// A target that overflows the image's edge: the detector reports the visible part, and
    /// the box model clipped on that side predicts the same, so the position stays right
    /// (measured 0.55 % of range). Read as a whole box, the cut box is a smaller target
    /// farther off to the side (measured 32 %).
    #[test]
    fn a_box_cut_by_the_image_edge_is_measured_as_the_visible_part() {
        let k = Intrinsics::default();
        let target = EstimatorConfig::default().target;
        let s = stream(&SyntheticConfig { steps: 500, dropout_prob: 0.0, target, ..SyntheticConfig::default() }, &k, &CameraMount::default());
        // The column that cuts the box at 60 % of its width, on average.
        let boxes: Vec<BoxPx> = s.iter().filter_map(|x| x.bbox).collect();
        let edge = boxes.iter().map(|b| b.x0 + 0.6 * b.width_px()).sum::<f64>() / boxes.len() as f64;
        let cut = boxes.iter().filter(|b| b.x1 > edge).count();
        assert!(cut > boxes.len() * 9 / 10, "{cut} of {} boxes cut", boxes.len());
        let (knows, blind) = (clipped_error_pct(edge.round(), true), clipped_error_pct(edge.round(), false));
        eprintln!("edge at {edge:.0} px: {knows:.2} % knowing the edge, {blind:.2} % not");
        assert!(knows < 3.0, "{knows}");
        assert!(blind > 3.0 * knows, "{blind} against {knows}");
    }

    fn warmed(n: usize) -> (TargetEstimator, Vec<Sample>) {
        let k = Intrinsics::default();
        let s = stream(&SyntheticConfig { steps: n + 10, dropout_prob: 0.0, ..SyntheticConfig::default() }, &k, &CameraMount::default());
        let mut est = TargetEstimator::new(EstimatorConfig::default(), k, CameraMount::default()).unwrap();
        for x in &s[..n] {
            est.step(x.t_s, &x.vehicle, x.bbox.as_ref()).unwrap();
        }
        (est, s)
    }

    #[test]
    fn a_half_turn_wraps_into_its_half_open_interval() {
        use std::f64::consts::{FRAC_PI_2, PI};
        for (x, want) in [(0.0, 0.0), (FRAC_PI_2, FRAC_PI_2), (-FRAC_PI_2, FRAC_PI_2), (PI, 0.0), (0.75 * PI, -0.25 * PI), (-2.6 * PI, 0.4 * PI)] {
            let y = wrap_half_turn(x);
            assert!((y - want).abs() < 1e-12, "{x}: {y} (want {want})");
            assert!(y > -FRAC_PI_2 && y <= FRAC_PI_2);
        }
    }

    /// The box model's heading thrown 50° off mid-stream comes back from the boxes' shape
    /// and the velocity within a second (the synthetic stream's box target, 1 px noise),
    /// on the right side of the line of sight.
    #[test]
    fn a_wrong_heading_is_pulled_back_by_the_box_shape_within_a_second() {
        let k = Intrinsics::default();
        let target = EstimatorConfig::default().target;
        let cfg = SyntheticConfig { steps: 900, dropout_prob: 0.0, target, ..SyntheticConfig::default() };
        let s = stream(&cfg, &k, &CameraMount::default());
        let mut est = TargetEstimator::new(EstimatorConfig::default(), k, CameraMount::default()).unwrap();
        let off = |est: &TargetEstimator, x: &Sample| wrap_half_turn(est.heading_rad().unwrap() - x.target_heading_rad).abs().to_degrees();
        let thrown_at = 600;
        for (i, x) in s.iter().enumerate() {
            est.step(x.t_s, &x.vehicle, x.bbox.as_ref()).unwrap();
            if i == thrown_at - 1 {
                assert!(off(&est, x) < 5.0, "before: {:.1}° off", off(&est, x));
                est.track.as_mut().unwrap().heading_rad += 50f64.to_radians();
            }
            if i >= thrown_at + 50 {
                assert!(off(&est, x) < 5.0, "{:.2} s after: {:.1}° off", (i - thrown_at) as f64 * cfg.dt_s, off(&est, x));
            }
        }
    }

    /// How far (deg) one step moves a heading of 90° (σ 1°) with the velocity at 1.15 m/s
    /// (σ 0.1 m/s) pointing `dir_deg`, the target broadside to the camera, no box.
    fn heading_moved_by_velocity(dir_deg: f64) -> f64 {
        let (est, _) = warmed(200);
        let mut t = est.track.unwrap();
        let heading = 90f64.to_radians();
        t.heading_rad = wrap_half_turn(heading);
        t.heading_std_rad = 1f64.to_radians();
        t.heading_from_velocity = true;
        let r_q = t.pose.kin.r_c_ned_m + Vector3::new(10.0, 0.0, 0.0);
        t.belief.x.fixed_rows_mut::<3>(POS).copy_from(&r_q);
        let dir = dir_deg.to_radians();
        t.belief.x.fixed_rows_mut::<3>(VEL).copy_from(&Vector3::new(1.15 * dir.cos(), 1.15 * dir.sin(), 0.0));
        t.belief.P.fixed_view_mut::<3, 3>(VEL, VEL).copy_from(&(Matrix3::identity() * 0.01));
        est.update_heading_bayes(&mut t, None, 0.02);
        wrap_half_turn(t.heading_rad - heading).to_degrees()
    }

    /// The velocity's direction measures the heading, gated: 5° off (within its σ of ~5°) it
    /// pulls the heading; 68° off — a braking car's velocity swinging while its σ says it is
    /// known, `stop-and-go` at 5 px — it is the velocity's error and moves nothing.
    #[test]
    fn a_velocity_pointing_where_the_car_cannot_turn_is_not_its_heading() {
        let near = heading_moved_by_velocity(95.0);
        let far = heading_moved_by_velocity(158.0);
        eprintln!("5° off moved {near:.3}°, 68° off moved {far:.3}°");
        assert!(near > 0.01 && near < 5.0, "{near}");
        assert_eq!(far, 0.0);
    }

    /// Over the last half of 20 s of a car standing still (2-px boxes): the RMS heading
    /// error (deg) and the mean position error (% of range), with the heading's walk bounded
    /// by the turning radius `radius_m` (0: unbounded).
    fn standing_car_errors(radius_m: f64) -> (f64, f64) {
        let k = Intrinsics::default();
        let target = EstimatorConfig::default().target;
        let cfg = SyntheticConfig { steps: 1000, dropout_prob: 0.0, edge_noise_px: 2.0, speed_mps: 0.0, speed_variation_mps: 0.0, target, ..SyntheticConfig::default() };
        let s = stream(&cfg, &k, &CameraMount::default());
        let mut est_cfg = EstimatorConfig::default();
        est_cfg.target.heading_turn_radius_m = radius_m;
        let mut est = TargetEstimator::new(est_cfg, k, CameraMount::default()).unwrap();
        let (mut sq, mut pos, mut n) = (0.0, 0.0, 0);
        for (i, x) in s.iter().enumerate() {
            est.step(x.t_s, &x.vehicle, x.bbox.as_ref()).unwrap();
            if let (Some(e), true) = (est.estimate(), i >= s.len() / 2) {
                sq += wrap_half_turn(est.heading_rad().unwrap() - x.target_heading_rad).to_degrees().powi(2);
                pos += 100.0 * (e.r_q_ned_m - x.target_centre_ned_m).norm() / e.range_m.max(1e-3);
                n += 1;
            }
        }
        ((sq / n as f64).sqrt(), pos / n as f64)
    }

    /// A standing car does not turn: with the heading's walk bounded by its speed over the
    /// turning radius the box shape's noise no longer walks the heading about, and the
    /// position it biases follows (measured: heading 1.7° RMS / position 0.50 % of range with
    /// the bound, 9.4° / 2.2 % without).
    #[test]
    fn a_standing_car_keeps_its_heading() {
        let (heading_bounded, pos_bounded) = standing_car_errors(EstimatorConfig::default().target.heading_turn_radius_m);
        let (heading_free, pos_free) = standing_car_errors(0.0);
        eprintln!("bounded: {heading_bounded:.2}° {pos_bounded:.3} %; free: {heading_free:.2}° {pos_free:.3} %");
        assert!(heading_bounded < 0.5 * heading_free, "{heading_bounded} against {heading_free}");
        assert!(pos_bounded < 0.5 * pos_free, "{pos_bounded} against {pos_free}");
    }

    fn finite(est: &TargetEstimator) -> bool {
        est.estimate().is_some_and(|e| e.x.iter().chain(e.P.iter()).all(|v| v.is_finite()))
    }

    /// Sets the covariance of the track's belief and of every model's.
    fn set_covariance(est: &mut TargetEstimator, P: StateCovariance) {
        let track = est.track.as_mut().unwrap();
        track.belief.P = P;
        for b in track.models.iter_mut().flat_map(|m| m.beliefs.iter_mut()) {
            b.P = P;
        }
    }

    #[test]
    fn a_semidefinite_covariance_is_rescued_by_jitter() {
        let (mut est, s) = warmed(100);
        // Rank one: Cholesky fails without jitter.
        let v = StateVector::from_fn(|i, _| est.track.unwrap().belief.P[(i, i)].sqrt());
        set_covariance(&mut est, v * v.transpose());
        let x = &s[100];
        let rep = est.step(x.t_s, &x.vehicle, x.bbox.as_ref()).unwrap();
        assert!(est.counters().cholesky_jitter >= 1, "{:?}", est.counters());
        assert!(!matches!(rep.fusion, Fusion::Reset { .. } | Fusion::Initialised { .. }), "{rep:?}");
        assert!(finite(&est));
    }

    #[test]
    fn an_indefinite_or_non_finite_covariance_resets_and_restarts_from_the_box() {
        for bad in [-StateCovariance::identity(), StateCovariance::from_element(f64::NAN)] {
            let (mut est, s) = warmed(100);
            set_covariance(&mut est, bad);
            let x = &s[100];
            let rep = est.step(x.t_s, &x.vehicle, x.bbox.as_ref()).unwrap();
            assert!(
                matches!(rep.fusion, Fusion::Initialised { after_reset: Some(ResetReason::Numerical { .. }) }),
                "{rep:?}"
            );
            assert_eq!(est.counters().resets_numerical, 1);
            assert!(finite(&est));
            // Without a box, the same failure leaves no estimate rather than a bad one.
            let (mut est, s) = warmed(100);
            set_covariance(&mut est, bad);
            let rep = est.step(s[100].t_s, &s[100].vehicle, None).unwrap();
            assert!(matches!(rep.fusion, Fusion::Reset { reason: ResetReason::Numerical { .. } }), "{rep:?}");
            assert!(est.estimate().is_none());
        }
    }

    /// Four seconds without a box, the vehicle yawing: each model's features stay its target
    /// position seen from the camera (re-anchored every box-less step; their mixture's, to the
    /// curvature of the features between the models' positions), the track is not dropped,
    /// and the prediction's position error stays that of its velocity error.
    #[test]
    fn a_four_second_coast_keeps_the_features_on_the_predicted_position() {
        let (mut est, s) = warmed(300);
        let last = s[299].clone();
        for k in 1..=200 {
            let mut v = last.vehicle;
            v.q_nb = nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.0, 0.001 * k as f64) * v.q_nb;
            let t = last.t_s + 0.02 * k as f64;
            let r = est.step(t, &v, None).unwrap();
            assert!(!matches!(r.fusion, Fusion::Reset { .. }), "dropped at step {k}: {:?}", r.fusion);
            let kin = camera_kinematics(est.config().frame, &v, &CameraMount::default());
            let track = est.track.unwrap();
            let models = track.models.expect("the IMM is on by default");
            for (b, tol) in models.beliefs.iter().map(|b| (b, 1e-9)).chain([(&track.belief, 1e-6)]) {
                let p_e = kin.R_ne.inverse() * (Vector3::new(b.x[POS], b.x[POS + 1], b.x[POS + 2]) - kin.r_c_ned_m);
                let f = features_of_point(&p_e);
                for i in 0..3 {
                    assert!((b.x[X1 + i] - f[i]).abs() <= tol * f[i].abs().max(1.0), "step {k}: {} vs {}", b.x[X1 + i], f[i]);
                }
            }
        }
        assert!(finite(&est));
    }
}
