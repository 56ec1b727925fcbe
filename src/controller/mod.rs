//! The controller: image-based visual servoing with the estimated target velocity as
//! feed-forward, then the safety envelope.
//!
//! Owns: the IBVS law (`ibvs`), the viewing-angle law, the keep-out around the target
//! (`keep_out`), and the limits every setpoint passes
//! through (`envelope`). Must never: do I/O, read a clock, or output a non-finite number.
//!
//! # Public interface (the contract `sim` and `run` are written against)
//! - `Ibvs::new(cfg: ControllerConfig, limits: VehicleLimits) -> Result<Ibvs, ConfigError>`
//!   (`VehicleLimits::from_envelope(&EnvelopeConfig)`: the keep-out brakes within them);
//!   `Ibvs::command(&self, est: &Estimate, vehicle: &VehicleState) -> IbvsOutput`
//!   (`IbvsOutput.setpoint: Setpoint` plus diagnostics: feature error, ψ, whether the angle
//!   law acted, the centring gate's factor, what the keep-out allowed and did).
//! - `Envelope::new(cfg: EnvelopeConfig) -> Result<Envelope, ConfigError>`;
//!   `Envelope::limit(&mut self, wanted: Setpoint, vehicle: &VehicleState, home_ned_m:
//!   Vector3<f64>, dt_s: f64) -> Limited` (the setpoint to send and which limits acted);
//!   `Envelope::hold(&mut self, vehicle: &VehicleState, home_ned_m: Vector3<f64>, dt_s: f64)
//!   -> Limited`: the zero-velocity hold, slewed (the runtime's lost state);
//!   `Envelope::reset(&mut self)`: forget the last output (the next call slews from the
//!   vehicle's measured velocity).
//! - Configuration: `[controller]` → `ControllerConfig`, `[envelope]` → `EnvelopeConfig`
//!   (serde, `deny_unknown_fields`, every field defaulted; `Validate` names the bad key).
//!
//! Layout: `ibvs` (the law and the interaction matrix), `angle` (the viewing-angle law),
//! `keep_out` (the stopping-distance bound on the closing speed),
//! `envelope` (the limits), `config` (serde + validation of `[controller]` and `[envelope]`).

use nalgebra::Vector3;

pub mod angle;
pub mod body_rate;
pub mod config;
pub mod envelope;
pub mod ibvs;
pub mod keep_out;

pub use config::{AngleLawConfig, ClosingGateConfig, ControllerConfig, DofSet, EnvelopeConfig, FeedForward, KeepOutConfig, Side};
pub use envelope::{Envelope, LimitFlags, Limited};
pub use ibvs::{Ibvs, IbvsFault, IbvsOutput, Twist};
pub use keep_out::{KeepOut, KeepOutOutcome, VehicleLimits};

/// What the vehicle is asked to do: a velocity in NED and a yaw rate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Setpoint {
    /// Velocity in NED (m/s).
    pub v_ned_mps: Vector3<f64>,
    /// Yaw rate (rad/s), positive clockwise seen from above (NED).
    pub yaw_rate_radps: f64,
}

impl Setpoint {
    pub const HOLD: Setpoint = Setpoint { v_ned_mps: Vector3::new(0.0, 0.0, 0.0), yaw_rate_radps: 0.0 };

    pub fn is_finite(&self) -> bool {
        self.v_ned_mps.iter().all(|v| v.is_finite()) && self.yaw_rate_radps.is_finite()
    }
}
