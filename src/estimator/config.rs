//! The estimator's configuration: every tunable, its unit, default and meaning.
//!
//! Owns: `EstimatorConfig` (TOML section `[estimator]`) and its validation. Must never:
//! read files or hold another module's defaults.
//!
//! The defaults are the one configuration boxtrack flies and `boxtrack envelope` measures
//! (docs/envelope.md): the paper's Q0 = diag(0.08, 0.08, 0.02, 5, 5, 5, 1, 1, 1) × 1e-2 per
//! 50 Hz step in boxtrack's structured form with NIS-matched adaptive Q, the 3-D box target
//! model (a 4.6 × 1.8 × 1.5 m sedan), the box-area variance from 2 px of edge noise per box,
//! 2 px² on the box centre, 1 cm on the camera position, the 99 % NIS gate, and prediction
//! only while no box arrives. Which keys are tuning (a user's file should not set them) and
//! which the user knows (the target's size, the guard's physical bounds) is
//! `crate::config::TUNING_KEYS` / `USER_KEYS`. `EstimatorConfig::paper()` is the paper's
//! whole filter (DESIGN.md corrects its swapped matrices).

use serde::{Deserialize, Serialize};

use crate::config::{ConfigError, ConfigErrors, Validate};
use crate::geometry::Frame;

pub use super::adaptive_r::AdaptiveRConfig;
pub use super::size::SizeConfig;

/// `[estimator.manoeuvre]`: the interacting multiple model (`imm.rs`) over the paper's
/// constant velocity, quiet and manoeuvring.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ManoeuvreConfig {
    pub enabled: bool,
    /// Mean time the target keeps to each model (s): `[quiet, manoeuvring]`.
    pub sojourn_s: [f64; 2],
    /// The manoeuvre model's white acceleration relative to the quiet model's (the
    /// adaptive Q's, which both share): its spectral density, so `√accel_scale` times the
    /// acceleration.
    pub accel_scale: f64,
    /// The manoeuvre model's white acceleration is at least this times the prior's
    /// (`q0_diag`'s velocity rows), whatever the adaptive Q has learnt of the quiet model:
    /// a quiet cruise teaches the adaptive Q a near-zero acceleration — the less detector
    /// noise, the nearer zero — and `accel_scale` times that cannot follow a brake.
    pub accel_floor_rel: f64,
}

impl Default for ManoeuvreConfig {
    fn default() -> Self {
        Self { enabled: true, sojourn_s: [8.0, 4.0], accel_scale: 4.0, accel_floor_rel: 4.0 }
    }
}

impl Validate for ManoeuvreConfig {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        for (i, s) in self.sojourn_s.iter().enumerate() {
            errors.check(ConfigError::in_range(key, &format!("sojourn_s[{i}]"), *s, 0.01, 1e6));
        }
        errors.check(ConfigError::in_range(key, "accel_scale", self.accel_scale, 1.0, 1e4));
        errors.check(ConfigError::in_range(key, "accel_floor_rel", self.accel_floor_rel, 0.0, 1e4));
    }
}

/// Which area channel the filter measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum AreaMeasurement {
    /// The paper: `a = A fx fy x3² sgn(x3)` (px²), quadratic in `x3`.
    #[default]
    Area,
    /// `sqrt(a) = sqrt(A fx fy) x3` (px), linear in `x3`. Its variance is derived from the
    /// area variance by the delta method, `σ² = σ_a² / (4 a)`.
    Sqrt,
}

/// Where the area entry of R comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum AreaNoise {
    /// `r_diag_px[2]` as configured (px⁴), the paper's 500. That is a standard deviation of
    /// ≈ 22 px² — far below what a detector gives on a box of thousands of px².
    Fixed,
    /// From box-edge pixel noise for the current box: `σ_a² ≈ 2 σ_e² (w² + h²)`, with
    /// `σ_e = edge_noise_px` (independent noise on each of the four edges). The default.
    #[default]
    EdgeNoise,
}

/// How the angular velocity of the estimator frame over a predict interval is obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum RateSource {
    /// From the relative rotation of the estimator frame between the two steps' poses
    /// (exactly consistent with the frames the measurements are expressed in; in `level`
    /// that is the yaw change).
    #[default]
    PoseDelta,
    /// The mean of the two reported angular velocities (`ATTITUDE` rates), as the paper.
    Reported,
}

/// The form of the process noise.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum ProcessNoise {
    /// The paper: `Q = diag(q0_diag)`, every state driven by its own independent noise.
    /// That contradicts the model: `r_c = r_q − R_ne [x1, x2, 1]/x3` is measured to 1 cm, so
    /// the features and the target position are one thing seen twice, and independent noise
    /// on the features moves the image without moving the target (the r_c row then drags the
    /// target along). Kept for the paper's adaptive-Q method and the golden test.
    Diagonal,
    /// The target's unknown acceleration, white with spectral density `q_a` per NED axis
    /// (`q0_diag[6..9] / q_reference_dt_s`, m²/s³), drives its velocity, its position and —
    /// through the same relative motion — the features: `Q = T Σ Tᵀ` with
    /// `Σ = q_a [[dt³/3, dt²/2], [dt²/2, dt]]` (position, velocity) and
    /// `T = [[J_f, 0], [I, 0], [0, I]]`, `J_f = ∂[x1, x2, x3]/∂r_q`. Plus independent feature
    /// noise `feature_noise_rel × q0_diag[0..3]` for what moves the image and not the target
    /// (errors of the camera-motion input, the shape model). `q0_diag[3..6]` is not used: a
    /// constant-velocity target has no position noise of its own.
    #[default]
    Structured,
}

/// The target's shape model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Shape {
    /// The paper: a flat rectangle `length × height` facing the camera; the state's point is
    /// the centre of the side the camera sees.
    Flat,
    /// A box `length × width × height`; the state's point is the target's centre and the
    /// measurement is the bounding box of the 8 projected corners (the default: a real
    /// detector's box encloses the near end and the roof, not a flat side).
    #[default]
    Box,
}

/// The target's size and shape model.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TargetConfig {
    pub shape: Shape,
    /// Along the target's heading (m).
    pub length_m: f64,
    /// Across the heading (m).
    pub width_m: f64,
    /// Vertical (m).
    pub height_m: f64,
    /// Below this estimated horizontal speed (m/s) the target counts as standing: the box
    /// model's heading is held and the point its next heading is measured from follows the
    /// target.
    pub heading_min_speed_mps: f64,
    /// With `heading_from_aspect` off: the box model's heading is the direction of the
    /// target's estimated displacement over its last `heading_baseline_m` of travel (m), not
    /// of its instantaneous velocity: the
    /// heading is the box model's input, not a state, and velocity noise fed straight into it
    /// moves the predicted box, which moves the velocity — a loop that lost the target on
    /// `paper` (an 11° error at 0.8 m/s changes a car side's box area by 5%, 2.4σ). Over
    /// 1.5 m, 3 cm of position noise is 1°; a car turning on a 20 m radius lags by 2°.
    pub heading_baseline_m: f64,
    /// Standard deviation of the box model's heading (deg) once it comes from the target's
    /// travel, at least: the chord's lag in a turn and the box not being the car. The
    /// position noise over the baseline is added to it. The box rows' R then carries the
    /// heading's effect, `R_box += J_ψ J_ψᵀ σ_ψ²` with `J_ψ = ∂h/∂ψ` — the heading is a
    /// parameter of h that the filter does not estimate, so its error is measurement error.
    pub heading_std_deg: f64,
    /// With `heading_from_aspect` off: above the speed at which the velocity's direction is
    /// known to this (deg, σ_v/speed), the heading is the velocity's: no lag in a turn (the chord of `heading_baseline_m`
    /// lags by half its angle, 4.5° on a 9.5-m circle).
    pub heading_velocity_std_deg: f64,
    /// The same before the target has moved, while its long side is assumed to face the
    /// camera (deg).
    pub heading_std_unknown_deg: f64,
    /// The box model's heading is a belief of its own, measured by each box's shape and by
    /// the velocity's direction (`TargetEstimator::update_heading_bayes`), instead of the
    /// chord of travel. Off: the chord (`heading_baseline_m`).
    pub heading_from_aspect: bool,
    /// How fast the heading's belief loses what it knew (deg per √s: a random walk), for
    /// the reference car ([`REFERENCE_LENGTH_M`] long): a car's turn of 20 °/s is followed
    /// within about a second. A target `length_m` long yaws `REFERENCE_LENGTH_M /
    /// length_m` times as fast — its ends swing at the same speed (a pedestrian's 0.5 m:
    /// 184 °/√s, a 12-m lorry's 7.7).
    pub heading_rate_std_dps: f64,
    /// The least radius the reference car turns on (m; 0: no bound): a car's yaw rate is its
    /// speed times its path's curvature, so a slow car turns slowly and a stopped one not at
    /// all. The heading's random walk is at most `(speed + σ_v) / radius` per √s (the
    /// spread of that yaw rate over one second), with the radius scaled to the target's
    /// length like its wheelbase (`length_m / REFERENCE_LENGTH_M` times this; a
    /// pedestrian's 0.54 m: it turns on the spot).
    pub heading_turn_radius_m: f64,
    /// The velocity's direction measures the heading only where the speed is at least this
    /// many times the velocity's standard deviation (and `heading_min_speed_mps`). Below,
    /// its direction is not the Gaussian of σ `σ_v / speed` the update assumes: with
    /// Gaussian velocity noise its spread is 1.21 × that at 2, 1.24 × at 1.5 and 1.12 ×
    /// at 1 (where it points backwards one time in six; 2.3 % at 2), and the filter's
    /// velocity, a smoothed state whose error persists from step to step, then walks the
    /// heading by many small steps — a braking car's range-rate noise turned into a heading
    /// 30° off, held while it stood (docs/estimator.md).
    pub heading_velocity_snr: f64,
    /// The velocity's direction measures the heading only from this age of the track (s;
    /// carried over a re-initialisation, which keeps the velocity). A fresh track's
    /// velocity is made of its first boxes' range error while its σ_v already says it is
    /// known: at the start of `paper` with a car 1.3 times the model's, seed 9, it dragged
    /// the heading 70° off in 0.1 s, the shape's search window followed, and the track was
    /// lost in every scenario (docs/estimator.md, "The heading of a fresh track").
    pub heading_velocity_min_age_s: f64,
}

/// The length of the car whose yaw the heading's walk is configured for (m): the default
/// target's (`heading_rate_std_dps`, `heading_turn_radius_m`).
pub const REFERENCE_LENGTH_M: f64 = 4.6;

impl Default for TargetConfig {
    fn default() -> Self {
        Self { shape: Shape::Box, length_m: REFERENCE_LENGTH_M, width_m: 1.8, height_m: 1.5, heading_min_speed_mps: 0.5, heading_baseline_m: 1.5, heading_std_deg: 0.5, heading_velocity_std_deg: 3.0, heading_std_unknown_deg: 10.0, heading_from_aspect: true, heading_rate_std_dps: 20.0, heading_turn_radius_m: 5.0, heading_velocity_snr: 2.0, heading_velocity_min_age_s: 1.0 }
    }
}

impl TargetConfig {
    /// The side area the flat model uses, `A = length × height` (m²).
    pub fn side_area_m2(&self) -> f64 {
        self.length_m * self.height_m
    }

    /// How far the footprint's corner nearest a camera can lie from its centre, over every
    /// heading, minus how near (m): `(√(L² + W²) − min(L, W)) / 2`. The ground row measures
    /// that corner, so this is what a wrong heading can move it by: 1.57 m for the reference
    /// car, 0.10 m for a 0.5-m pedestrian.
    pub fn corner_offset_spread_m(&self) -> f64 {
        0.5 * (self.length_m.hypot(self.width_m) - self.length_m.min(self.width_m))
    }

    /// The target's length over the reference car's: how much slower it yaws and how much
    /// wider it turns (`heading_rate_std_dps`, `heading_turn_radius_m`).
    pub fn length_scale(&self) -> f64 {
        self.length_m / REFERENCE_LENGTH_M
    }
}

impl Validate for TargetConfig {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        errors.check(ConfigError::positive(key, "length_m", self.length_m));
        errors.check(ConfigError::positive(key, "width_m", self.width_m));
        errors.check(ConfigError::positive(key, "height_m", self.height_m));
        errors.check(ConfigError::non_negative(key, "heading_min_speed_mps", self.heading_min_speed_mps));
        errors.check(ConfigError::positive(key, "heading_baseline_m", self.heading_baseline_m));
        errors.check(ConfigError::in_range(key, "heading_std_deg", self.heading_std_deg, 0.0, 90.0));
        errors.check(ConfigError::in_range(key, "heading_velocity_std_deg", self.heading_velocity_std_deg, 0.0, 90.0));
        errors.check(ConfigError::in_range(key, "heading_std_unknown_deg", self.heading_std_unknown_deg, 0.0, 90.0));
        errors.check(ConfigError::in_range(key, "heading_rate_std_dps", self.heading_rate_std_dps, 0.0, 360.0));
        errors.check(ConfigError::in_range(key, "heading_turn_radius_m", self.heading_turn_radius_m, 0.0, 1e4));
        errors.check(ConfigError::in_range(key, "heading_velocity_snr", self.heading_velocity_snr, 0.0, 100.0));
        errors.check(ConfigError::in_range(key, "heading_velocity_min_age_s", self.heading_velocity_min_age_s, 0.0, 60.0));
    }
}

/// Scaled sigma-point parameters (van der Merwe).
///
/// Default α = 1, β = 2, κ = 0: λ = 0, so the weights are W0m = 0, W0c = 2 and Wi = 1/(2n),
/// all non-negative; the predicted covariance is then a non-negatively weighted sum of
/// outer products and cannot lose positive semi-definiteness in the transform. The paper's
/// code used α = 1e-3, which gives W0 ≈ −10⁶ and Wi ≈ 5.6·10⁴ for n = 9: P becomes a
/// difference of numbers a million times larger than itself (six digits lost). The price
/// of α = 1 is a spread of 3σ; `x3` is guarded inside `h` for the points that cross zero.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SigmaConfig {
    pub alpha: f64,
    pub beta: f64,
    pub kappa: f64,
}

impl Default for SigmaConfig {
    fn default() -> Self {
        Self { alpha: 1.0, beta: 2.0, kappa: 0.0 }
    }
}

impl Validate for SigmaConfig {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        let alpha_ok = errors.check(ConfigError::in_range(key, "alpha", self.alpha, 1e-4, 10.0));
        errors.check(ConfigError::finite(key, "beta", self.beta));
        let kappa_ok = errors.check(ConfigError::finite(key, "kappa", self.kappa));
        let n = crate::estimator::N_X as f64;
        let lambda = self.alpha * self.alpha * (n + self.kappa) - n;
        if alpha_ok && kappa_ok && !(n + lambda > 0.0) {
            errors.push(ConfigError::new(
                ConfigError::key(key, "kappa"),
                format!("n + λ = α²(n + κ) must be > 0 (n = {n}), got {}", n + lambda),
            ));
        }
    }
}

/// How the window's samples are weighted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum QWeighting {
    /// The paper: `v_j = 1/N` over the last `window_n` accepted updates.
    #[default]
    Uniform,
    /// Sage–Husa fading memory: `Q̂_k = (1 − d_k) Q̂_{k−1} + d_k D_k`,
    /// `d_k = (1 − b)/(1 − b^{k+1})` (memory ≈ 1/(1 − b) updates).
    Fading,
}

/// How the adaptive Q is estimated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum QMethod {
    /// The paper (eq. `Q_estimate`): the window mean of `D_k = P_k + K ε εᵀ Kᵀ − S_pred`,
    /// `Q* = diag(|Q̂_ii|)`, nine independent entries, applied as a diagonal Q. Each sample
    /// is `Q_used + K(εεᵀ − S)Kᵀ`: only directions in range(K) are corrected and the rest
    /// integrate (notes/ukf.md §3).
    Paper,
    /// Covariance matching on the whitened innovations: one scalar `s` scales the whole
    /// process noise (`Q = s · Q(Q0)`, in the configured `process_noise` form), driven so that
    /// the box rows' mean NIS equals its dimension, `E[νᵀ S⁻¹ ν] = m` — an integrator in
    /// `ln s` on the fading mean of NIS/m. One parameter is identifiable from 3 innovation
    /// rows; nine are not.
    #[default]
    NisScale,
}

/// Adaptive process noise (paper eq. `Q_estimate`, or NIS covariance matching).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdaptiveQConfig {
    pub enabled: bool,
    pub method: QMethod,
    /// Window length N (accepted updates). Also the warm-up: Q0 is used until N samples
    /// have entered.
    pub window_n: usize,
    pub weighting: QWeighting,
    /// Fading factor b (only with `weighting = "fading"`), in (0, 1).
    pub fading_b: f64,
    /// Per-axis floor of Q*, relative to Q0.
    pub floor_rel: f64,
    /// Per-axis ceiling of Q*, relative to Q0.
    pub ceil_rel: f64,
    /// `nis_scale`: gain of the integrator, `ln s += nis_gain · ln(mean NIS / m)` per box
    /// (the mean over the fading memory `fading_b`). 0.02 at 50 Hz: a factor 100 in ≈ 5 s.
    pub nis_gain: f64,
}

impl Default for AdaptiveQConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            method: QMethod::NisScale,
            window_n: 150,
            weighting: QWeighting::Uniform,
            fading_b: 0.98,
            floor_rel: 1e-4,
            ceil_rel: 1e4,
            nis_gain: 0.02,
        }
    }
}

impl Validate for AdaptiveQConfig {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        if self.window_n == 0 || self.window_n > 1_000_000 {
            errors.push(ConfigError::new(ConfigError::key(key, "window_n"), format!("must be in 1..=1000000, got {}", self.window_n)));
        }
        errors.check(ConfigError::in_range(key, "fading_b", self.fading_b, 1e-6, 1.0 - 1e-9));
        errors.check(ConfigError::positive(key, "floor_rel", self.floor_rel));
        errors.check(ConfigError::positive(key, "ceil_rel", self.ceil_rel));
        errors.check(ConfigError::in_range(key, "nis_gain", self.nis_gain, 0.0, 1.0));
        if self.ceil_rel < self.floor_rel {
            errors.push(ConfigError::new(
                ConfigError::key(key, "ceil_rel"),
                format!("must be ≥ floor_rel ({}), got {}", self.floor_rel, self.ceil_rel),
            ));
        }
    }
}

/// The estimator's configuration (`[estimator]`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EstimatorConfig {
    /// The frame the features live in: `level` (default) or `camera` (the paper).
    pub frame: Frame,
    pub area_measurement: AreaMeasurement,
    pub r_area: AreaNoise,
    /// Box-edge pixel noise σ_e (px): with `adaptive_r` on, the prior of the online
    /// estimate; the box centre's `r_diag[0..2]` and (`r_area = "edge_noise"`) the area's
    /// variance scale with (σ̂_e / edge_noise_px)².
    pub edge_noise_px: f64,
    /// In the level frame, undo the camera's roll on the box's size before mapping it: a
    /// rolled camera's axis-aligned box encloses the rotated target and over-states its
    /// area by ≈ (w² + h²)·|roll| (27% for a car side at 0.08 rad). Flat model in `level`
    /// only: the box model predicts the real camera's box itself.
    pub box_deroll: bool,
    /// Measurement noise variances `[u (px²), v (px²), a (px⁴), r_c (m², ×3)]`.
    pub r_diag: [f64; 6],
    /// Initial process noise variances per `q_reference_dt_s` step, state order.
    /// Scaled by `dt / q_reference_dt_s` for other intervals.
    pub q0_diag: [f64; 9],
    /// The step Q0 is specified for (s): 0.02 (50 Hz), the paper's.
    pub q_reference_dt_s: f64,
    /// The form of Q built from Q0 (`diagonal`: the paper's; `structured`: see `ProcessNoise`).
    pub process_noise: ProcessNoise,
    /// `structured`: independent feature noise, relative to `q0_diag[0..3]`.
    pub feature_noise_rel: f64,
    /// Vertical acceleration spectral density relative to the horizontal (`structured`; the
    /// target drives on the ground: its vertical motion is the terrain's).
    pub vertical_accel_rel: f64,
    /// After this many consecutive boxes outside the NIS gate, the filter re-initialises its
    /// features and position from the box (keeping its velocity): a prediction that drifted
    /// in a blackout would otherwise reject every box that could correct it. 0: never.
    pub reinit_after_rejected: u32,
    /// Fuse the camera position on steps without a box (the paper's "may still fuse r_c").
    /// Off by default: the unscented mean of `1/x3` through a coasting covariance is biased,
    /// and fusing it "corrects" the velocity by that bias (see `tracker.rs`, `advance`;
    /// measured on `occlusions`: 51 of 54 blackouts re-acquired with it, 54 of 54 without).
    /// A long coast without it is ended by `max_coast_s` and the divergence guard.
    pub coast_fuse_rc: bool,
    pub sigma: SigmaConfig,
    pub adaptive_q: AdaptiveQConfig,
    /// The detector's noise estimated online (`adaptive_r.rs`).
    pub adaptive_r: AdaptiveRConfig,
    pub target: TargetConfig,
    /// The target's size scaled online from the ground it stands on (`size.rs`; box model
    /// only, and only once a home position gives the ground).
    pub size: SizeConfig,
    /// Manoeuvres: the constant-velocity model quiet and manoeuvring, mixed (`imm.rs`).
    pub manoeuvre: ManoeuvreConfig,
    /// NIS gate on the three box rows (χ², 3 dof); 11.345 is the 99% quantile. A box above it
    /// is rejected and only the camera position is fused.
    pub nis_gate_box: f64,
    /// A box with an NIS above `nis_gate_box` but at most this is fused with its R inflated
    /// until its NIS is the gate's (Chang 2014; `tracker::inflation_to_gate`); above it, it
    /// is rejected. At or below `nis_gate_box`: the hard gate (the paper).
    pub nis_inflate_max: f64,
    /// A step interval longer than this is not integrated: the filter resets and
    /// reinitialises from the next box (s).
    pub max_dt_s: f64,
    /// With no box fused for this long, the estimate is dropped (s).
    pub max_coast_s: f64,
    pub rates: RateSource,
    /// Velocity is "confident" when the larger horizontal standard deviation is below this
    /// (m/s).
    pub velocity_confident_std_mps: f64,
    /// Lower guard of `x3` (1/m) inside the measurement model (1e-3: 1 km).
    pub x3_min_per_m: f64,
    /// Initial relative standard deviation of `x3` (the side-area model's uncertainty).
    pub init_x3_rel_std: f64,
    /// Initial standard deviation of each velocity component (m/s).
    pub init_velocity_std_mps: f64,
    /// Physical bounds on the estimate: outside them the filter resets (`guard`).
    pub guard: GuardConfig,
}

/// The divergence guard (`[estimator.guard]`): an estimate outside these bounds is not a
/// target that exists, so the filter drops it (`ResetReason::Diverged`) and the controller
/// holds until the next box initialises it afresh. A non-finite state always resets.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GuardConfig {
    /// Largest camera-to-target range (m). Default 2000: twice the depth `x3_min_per_m` lets
    /// a box start a track at (1 km, where a 4.6-m car is under 2 px wide behind a 640-px 80°
    /// lens), so only a filter that ran away from its boxes reaches it.
    pub max_range_m: f64,
    /// Largest target speed (m/s, 3-D). Default 60 (216 km/h).
    pub max_speed_mps: f64,
    /// Largest standard deviation of the target position along any axis (m): the square
    /// root of the largest diagonal entry of the position block of P. Default 10⁵: a box
    /// that starts a track at 1 km gives an honest ~11 km along the ray (the depth's 30 %
    /// through the flat model's Jacobian), so this catches a covariance that blew up, not one
    /// that is merely uncertain.
    pub max_position_std_m: f64,
    /// Largest standard deviation of the target velocity along any axis (m/s). Default 100
    /// (the initial velocity's is `init_velocity_std_mps`, 5).
    pub max_velocity_std_mps: f64,
}

impl Default for GuardConfig {
    fn default() -> Self {
        Self { max_range_m: 2000.0, max_speed_mps: 60.0, max_position_std_m: 1e5, max_velocity_std_mps: 100.0 }
    }
}

impl Validate for GuardConfig {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        errors.check(ConfigError::in_range(key, "max_range_m", self.max_range_m, 1.0, 1e6));
        errors.check(ConfigError::in_range(key, "max_speed_mps", self.max_speed_mps, 0.1, 1e4));
        errors.check(ConfigError::in_range(key, "max_position_std_m", self.max_position_std_m, 0.01, 1e8));
        errors.check(ConfigError::in_range(key, "max_velocity_std_mps", self.max_velocity_std_mps, 0.01, 1e4));
    }
}

impl Default for EstimatorConfig {
    fn default() -> Self {
        Self {
            frame: Frame::Level,
            area_measurement: AreaMeasurement::Area,
            r_area: AreaNoise::EdgeNoise,
            edge_noise_px: 2.0,
            box_deroll: true,
            r_diag: [2.0, 2.0, 500.0, 1e-4, 1e-4, 1e-4],
            q0_diag: [0.08e-2, 0.08e-2, 0.02e-2, 5e-2, 5e-2, 5e-2, 1e-2, 1e-2, 1e-2],
            q_reference_dt_s: 0.02,
            process_noise: ProcessNoise::Structured,
            feature_noise_rel: 1e-3,
            vertical_accel_rel: 0.01,
            reinit_after_rejected: 10,
            coast_fuse_rc: false,
            sigma: SigmaConfig::default(),
            adaptive_q: AdaptiveQConfig::default(),
            adaptive_r: AdaptiveRConfig::default(),
            target: TargetConfig::default(),
            size: SizeConfig::default(),
            manoeuvre: ManoeuvreConfig::default(),
            nis_gate_box: 11.345,
            nis_inflate_max: 100.0,
            max_dt_s: 0.5,
            max_coast_s: 10.0,
            rates: RateSource::PoseDelta,
            velocity_confident_std_mps: 0.5,
            x3_min_per_m: 1e-3,
            init_x3_rel_std: 0.3,
            init_velocity_std_mps: 5.0,
            guard: GuardConfig::default(),
        }
    }
}

impl EstimatorConfig {
    /// The paper's filter exactly: its flat target, its fixed R (`diag(20, 20, 500, 1e-4 ×3)`),
    /// diagonal Q, the paper's windowed adaptive Q, the camera position fused on every step,
    /// no re-initialisation after rejected boxes (what the filterpy golden test replays).
    pub fn paper() -> Self {
        let mut c = Self::default();
        c.target.shape = Shape::Flat;
        c.r_area = AreaNoise::Fixed;
        c.r_diag = [20.0, 20.0, 500.0, 1e-4, 1e-4, 1e-4];
        c.process_noise = ProcessNoise::Diagonal;
        c.adaptive_q.method = QMethod::Paper;
        c.adaptive_q.floor_rel = 0.01;
        c.adaptive_q.ceil_rel = 100.0;
        c.coast_fuse_rc = true;
        c.reinit_after_rejected = 0;
        c.adaptive_r.enabled = false;
        c.nis_inflate_max = c.nis_gate_box;
        c.size.enabled = false;
        c.size.ground_fuse = false;
        c.size.ground_direct = false;
        c.manoeuvre.enabled = false;
        c
    }
}

impl Validate for EstimatorConfig {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        errors.check(ConfigError::positive(key, "edge_noise_px", self.edge_noise_px));
        for (i, r) in self.r_diag.iter().enumerate() {
            errors.check(ConfigError::positive(key, &format!("r_diag[{i}]"), *r));
        }
        for (i, q) in self.q0_diag.iter().enumerate() {
            errors.check(ConfigError::positive(key, &format!("q0_diag[{i}]"), *q));
        }
        errors.check(ConfigError::positive(key, "q_reference_dt_s", self.q_reference_dt_s));
        errors.check(ConfigError::non_negative(key, "feature_noise_rel", self.feature_noise_rel));
        errors.check(ConfigError::non_negative(key, "vertical_accel_rel", self.vertical_accel_rel));
        self.sigma.check(&ConfigError::key(key, "sigma"), errors);
        self.adaptive_q.check(&ConfigError::key(key, "adaptive_q"), errors);
        self.adaptive_r.check(&ConfigError::key(key, "adaptive_r"), errors);
        self.target.check(&ConfigError::key(key, "target"), errors);
        self.size.check(&ConfigError::key(key, "size"), errors);
        self.manoeuvre.check(&ConfigError::key(key, "manoeuvre"), errors);
        errors.check(ConfigError::positive(key, "nis_gate_box", self.nis_gate_box));
        errors.check(ConfigError::positive(key, "nis_inflate_max", self.nis_inflate_max));
        errors.check(ConfigError::positive(key, "max_dt_s", self.max_dt_s));
        errors.check(ConfigError::positive(key, "max_coast_s", self.max_coast_s));
        errors.check(ConfigError::positive(key, "velocity_confident_std_mps", self.velocity_confident_std_mps));
        errors.check(ConfigError::in_range(key, "x3_min_per_m", self.x3_min_per_m, 1e-9, 1.0));
        errors.check(ConfigError::in_range(key, "init_x3_rel_std", self.init_x3_rel_std, 1e-6, 10.0));
        errors.check(ConfigError::positive(key, "init_velocity_std_mps", self.init_velocity_std_mps));
        self.guard.check(&ConfigError::key(key, "guard"), errors);
        if self.init_velocity_std_mps >= self.guard.max_velocity_std_mps {
            errors.push(ConfigError::new(
                ConfigError::key(key, "guard.max_velocity_std_mps"),
                format!("must be above init_velocity_std_mps ({}), got {}", self.init_velocity_std_mps, self.guard.max_velocity_std_mps),
            ));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::parse_toml;

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct File {
        estimator: EstimatorConfig,
    }
    impl Validate for File {
        fn check(&self, _key: &str, errors: &mut ConfigErrors) {
            self.estimator.check("estimator", errors);
        }
    }

    #[test]
    fn defaults_are_valid_and_partial_sections_fill_in() {
        EstimatorConfig::default().validate("estimator").unwrap();
        let f = parse_toml::<File>(
            "[estimator]\nframe = \"camera\"\n[estimator.adaptive_q]\nwindow_n = 50\n[estimator.target]\nshape = \"box\"\n",
            "test",
        )
        .unwrap();
        assert_eq!(f.estimator.frame, Frame::Camera);
        assert_eq!(f.estimator.adaptive_q.window_n, 50);
        assert!(f.estimator.adaptive_q.enabled);
        assert_eq!(f.estimator.target.shape, Shape::Box);
        assert_eq!(f.estimator.r_diag, EstimatorConfig::default().r_diag);
    }

    #[test]
    fn bad_values_name_their_key() {
        let e = parse_toml::<File>("[estimator.adaptive_q]\nwindow_n = 0\n", "test").unwrap_err();
        assert_eq!(e.keys(), ["estimator.adaptive_q.window_n"], "{e}");
        let e = parse_toml::<File>("[estimator]\nr_diag = [20, 20, -1, 1e-4, 1e-4, 1e-4]\n", "test").unwrap_err();
        assert_eq!(e.keys(), ["estimator.r_diag[2]"], "{e}");
        let e = parse_toml::<File>("[estimator.sigma]\nalpha = 0.1\nkappa = -9.5\n", "test").unwrap_err();
        assert_eq!(e.keys(), ["estimator.sigma.kappa"], "{e}");
        let e = parse_toml::<File>("[estimator]\nnis_gait_box = 3.0\n", "test").unwrap_err();
        assert_eq!(e.keys(), ["estimator.nis_gait_box"], "{e}");
        let e = parse_toml::<File>("[estimator.target]\nwidth_m = 0\n", "test").unwrap_err();
        assert_eq!(e.keys(), ["estimator.target.width_m"], "{e}");
    }
}
