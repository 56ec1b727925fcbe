//! The target estimator: the paper's 9-state UKF with online process-noise estimation.
//!
//! Owns: the filter state, its covariance, the adaptive-Q window and the counters of
//! everything that went wrong. Must never: do I/O, read a clock, or return a non-finite
//! estimate (bad inputs are rejected with an error value, never a panic).
//!
//! Layout: `ukf` (generic, statically sized UKF), `target` (the paper's process and
//! measurement models), `adaptive_q` (the windowed Q estimate), `adaptive_r` (the detector's
//! edge noise from the boxes' second differences), `size` (the target's size from the ground
//! it stands on), `imm` (the manoeuvre models' probabilities and mixing), `config` (serde +
//! validation),
//! `tracker` (`TargetEstimator`: time, frames, fusion decisions, resets, counters),
//! `synthetic` (a deterministic stream of the paper's geometry for tests and benches).
//!
//! # State (in the estimator frame `e`: the level virtual camera or the real camera)
//! `x = [x1, x2, x3, xq, yq, zq, vqx, vqy, vqz]`: `x1 = X/Z, x2 = Y/Z, x3 = 1/Z` of the
//! target's reference point relative to the camera in `e` axes, then the target's position
//! (m) and velocity (m/s) in NED.
//!
//! # Public interface (the contract the controller, `sim` and `run` are written against)
//! - `TargetEstimator::new(cfg: EstimatorConfig, intrinsics: Intrinsics, mount: CameraMount)
//!   -> Result<TargetEstimator, ConfigError>`
//! - `TargetEstimator::step(&mut self, t_s: f64, vehicle: &VehicleState, bbox: Option<&BoxPx>)
//!   -> Result<StepReport, EstimatorError>`: advance from the last step to `t_s` (s, any
//!   monotonic clock) with the camera motion taken from `vehicle` (the pose at `t_s`, i.e. at
//!   the box's capture time), then fuse the box (real-camera pixels) if any, else the camera
//!   position only. The first box initialises the filter. The report says what was fused
//!   (`Fusion`), the innovation, and the step's model inputs.
//! - `TargetEstimator::box_nis(&self, t_s, vehicle, bbox) -> Option<f64>`: the NIS of a
//!   candidate box against the prediction, without changing anything (target selection).
//! - `TargetEstimator::estimate(&self) -> Option<Estimate>` (None until initialised).
//! - `TargetEstimator::counters(&self) -> &Counters`, `reset(&mut self)`.

// Comparisons are written `!(a > b)` on purpose where a NaN must take the safe branch.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod adaptive_q;
pub mod adaptive_r;
pub mod config;
pub mod imm;
pub mod size;
pub mod synthetic;
pub mod target;
pub mod trace;
pub mod tracker;
pub mod ukf;

use nalgebra::{Matrix3, Rotation3, SMatrix, SVector, Vector3};

use crate::geometry::Frame;

pub use config::EstimatorConfig;
pub use tracker::{BoxGate, Counters, EstimatorError, Fusion, Innovation, ResetReason, StepInputs, StepReport, TargetEstimator};

/// Number of states.
pub const N_X: usize = 9;
/// Number of sigma points, `2 N_X + 1`.
pub const N_SIGMA: usize = 2 * N_X + 1;

/// Named state indices.
pub mod idx {
    pub const X1: usize = 0;
    pub const X2: usize = 1;
    pub const X3: usize = 2;
    pub const POS: usize = 3;
    pub const VEL: usize = 6;
}

pub type StateVector = SVector<f64, N_X>;
pub type StateCovariance = SMatrix<f64, N_X, N_X>;

/// The estimate after a step, with everything the controller and the records need.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    /// Time of the estimate (s, the caller's clock).
    pub t_s: f64,
    /// The frame of the image features `x1, x2, x3`.
    pub frame: Frame,
    /// State (see the module doc).
    pub x: StateVector,
    /// State covariance.
    pub P: StateCovariance,
    /// Estimator frame → NED at `t_s`.
    pub R_ne: Rotation3<f64>,
    /// Target centre in NED (m) (what a user wants: the reference point corrected for the
    /// target's size where the model has one).
    pub r_q_ned_m: Vector3<f64>,
    /// Target velocity in NED (m/s).
    pub v_q_ned_mps: Vector3<f64>,
    /// Target velocity in the estimator frame's axes (m/s): the controller's feed-forward.
    pub v_q_e_mps: Vector3<f64>,
    /// Whether the velocity estimate is confident enough to act on (horizontal velocity
    /// standard deviation below the configured threshold).
    pub velocity_confident: bool,
    /// Distance from the camera to the target centre (m).
    pub range_m: f64,
    /// Diagonal of the process noise in use this step, per `q_reference_dt_s` step (the
    /// applied Q is this × dt / q_reference_dt_s).
    pub q_diag: StateVector,
    /// The manoeuvre model's probability (`imm.rs`; `None` without `[estimator.manoeuvre]`).
    pub p_manoeuvre: Option<f64>,
    /// What the size estimate's uncertainty adds to the position's covariance (NED, m²), not
    /// in `P` (the filter's, given the size): the range scales with the size, so a relative
    /// size error σ_k moves the target along the camera → target vector `r` by σ_k |r|, and
    /// this is `σ_k² r rᵀ` (σ_k the prior's until the ground has measured the size; zero for
    /// the flat model or with `[estimator.size]` off, where the size is taken as known).
    /// `position_covariance` is the sum; the consistency of the estimate (NEES) is judged on
    /// it. The controller's stand-off reads `P` alone (docs/controller.md).
    pub P_size_pos_m2: Matrix3<f64>,
}

impl Estimate {
    /// The position's whole covariance (NED, m²): the filter's and the size's.
    pub fn position_covariance(&self) -> Matrix3<f64> {
        self.P.fixed_view::<3, 3>(idx::POS, idx::POS) + self.P_size_pos_m2
    }
}
