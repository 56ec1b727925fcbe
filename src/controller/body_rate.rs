//! Body-rate mode: a velocity-tracking outer loop that turns a velocity + yaw-rate setpoint
//! into body rates and a thrust value for `SET_ATTITUDE_TARGET`.
//!
//! Owns: velocity error → desired acceleration → desired attitude (tilt from the
//! acceleration, yaw from integrating the yaw-rate setpoint) → body rates (P law on the
//! attitude error, plus the yaw-rate feed-forward) and the thrust value in the autopilot's
//! semantics. Must never: do I/O, read a clock, or return a non-finite number (bad inputs
//! give the level-hover output and are reported).
//!
//! Thrust semantics (notes/mavlink.md §2, §3):
//! - PX4 (`normalised`): thrust 0..1 along body −z; `hover_thrust` is the value that holds
//!   altitude level (MPC_THR_HOVER), so thrust = hover · (specific force along body up) / g.
//! - ArduPilot default (`climb_rate`): `thrust` is a climb-rate demand, 0.5 = hold, 1 = full
//!   climb at the vehicle's WPNAV_SPEED_UP, 0 = full descent at WPNAV_SPEED_DN.
//! - ArduPilot with GUID_OPTIONS bit 3 (value 8): real thrust, as PX4 (`normalised`).

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::Setpoint;
use crate::config::{ConfigError, ConfigErrors, Validate};
use crate::geometry::{wrap_pi, VehicleState};

/// Standard gravity (m/s²).
pub const G_MPS2: f64 = 9.80665;

/// What the autopilot makes of `SET_ATTITUDE_TARGET.thrust`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ThrustSemantics {
    /// Normalised collective thrust 0..1 (PX4; ArduPilot with GUID_OPTIONS bit 3).
    Normalised,
    /// Climb rate 0..1 with 0.5 = hold (ArduPilot's default).
    ClimbRate,
}

/// Gains and limits of the outer loop (`[body_rate]`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BodyRateConfig {
    /// Horizontal velocity error → acceleration gain (1/s).
    pub k_v_horizontal_per_s: f64,
    /// Vertical velocity error → acceleration gain (1/s).
    pub k_v_vertical_per_s: f64,
    /// Attitude error → body rate gain (1/s), roll/pitch.
    pub k_att_tilt_per_s: f64,
    /// Attitude error → body rate gain (1/s), yaw.
    pub k_att_yaw_per_s: f64,
    /// Largest tilt the loop asks for (deg).
    pub max_tilt_deg: f64,
    /// Largest body rate the loop asks for, per axis (deg/s).
    pub max_rate_dps: f64,
    /// Largest vertical acceleration demand (m/s²).
    pub max_vertical_accel_mps2: f64,
    /// Largest lead of the integrated yaw setpoint over the vehicle's yaw (deg): the yaw
    /// integrator's anti-windup.
    pub max_yaw_lead_deg: f64,
    /// `normalised` or `climb_rate`; `None` takes the flavour's default (PX4: normalised,
    /// ArduPilot: climb_rate).
    pub thrust: Option<ThrustSemantics>,
    /// Normalised thrust that hovers (PX4 MPC_THR_HOVER), for `normalised`.
    pub hover_thrust: f64,
    /// Smallest normalised thrust sent (keeps the motors spinning).
    pub min_thrust: f64,
    /// Climb rate at thrust = 1 (ArduPilot WPNAV_SPEED_UP, m/s), for `climb_rate`.
    pub climb_rate_max_mps: f64,
    /// Descent rate at thrust = 0 (ArduPilot WPNAV_SPEED_DN, m/s), for `climb_rate`.
    pub descent_rate_max_mps: f64,
}

impl Default for BodyRateConfig {
    fn default() -> Self {
        Self {
            k_v_horizontal_per_s: 1.5,
            k_v_vertical_per_s: 2.0,
            k_att_tilt_per_s: 6.0,
            k_att_yaw_per_s: 3.0,
            max_tilt_deg: 25.0,
            max_rate_dps: 120.0,
            max_vertical_accel_mps2: 3.0,
            max_yaw_lead_deg: 30.0,
            thrust: None,
            hover_thrust: 0.5,
            min_thrust: 0.08,
            climb_rate_max_mps: 2.5,
            descent_rate_max_mps: 1.5,
        }
    }
}

impl Validate for BodyRateConfig {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        errors.check(ConfigError::positive(key, "k_v_horizontal_per_s", self.k_v_horizontal_per_s));
        errors.check(ConfigError::positive(key, "k_v_vertical_per_s", self.k_v_vertical_per_s));
        errors.check(ConfigError::positive(key, "k_att_tilt_per_s", self.k_att_tilt_per_s));
        errors.check(ConfigError::positive(key, "k_att_yaw_per_s", self.k_att_yaw_per_s));
        errors.check(ConfigError::in_range(key, "max_tilt_deg", self.max_tilt_deg, 1.0, 60.0));
        errors.check(ConfigError::positive(key, "max_rate_dps", self.max_rate_dps));
        errors.check(ConfigError::positive(key, "max_vertical_accel_mps2", self.max_vertical_accel_mps2));
        errors.check(ConfigError::in_range(key, "max_yaw_lead_deg", self.max_yaw_lead_deg, 1.0, 90.0));
        // The least thrust is judged against the hover thrust only when that one is sane.
        let hover = ConfigError::in_range(key, "hover_thrust", self.hover_thrust, 0.05, 0.95);
        let max_min_thrust = if errors.check(hover) { self.hover_thrust } else { 0.95 };
        errors.check(ConfigError::in_range(key, "min_thrust", self.min_thrust, 0.0, max_min_thrust));
        errors.check(ConfigError::positive(key, "climb_rate_max_mps", self.climb_rate_max_mps));
        errors.check(ConfigError::positive(key, "descent_rate_max_mps", self.descent_rate_max_mps));
    }
}

/// One `SET_ATTITUDE_TARGET` worth of output.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodyRateSetpoint {
    /// Body rates, FRD (rad/s).
    pub w_b_radps: Vector3<f64>,
    /// `thrust` in the configured semantics (0..1).
    pub thrust: f64,
    /// The attitude the loop steers to (body → NED), for the records.
    pub q_nb_desired: UnitQuaternion<f64>,
    /// Whether the inputs were unusable and the level-hover output was returned instead.
    pub fallback: bool,
}

/// The outer loop with its one piece of state, the integrated yaw setpoint.
#[derive(Debug, Clone)]
pub struct BodyRateLoop {
    cfg: BodyRateConfig,
    thrust: ThrustSemantics,
    yaw_sp_rad: Option<f64>,
}

impl BodyRateLoop {
    /// `thrust` is the semantics in force (the config's, or the flavour's default).
    pub fn new(cfg: BodyRateConfig, thrust: ThrustSemantics) -> Result<Self, ConfigError> {
        cfg.validate("body_rate")?;
        Ok(Self { cfg, thrust, yaw_sp_rad: None })
    }

    /// Forgets the yaw setpoint (after a pause in commanding, it restarts from the vehicle's).
    pub fn reset(&mut self) {
        self.yaw_sp_rad = None;
    }

    /// The body-rate setpoint tracking `sp` from `vehicle`, `dt_s` after the previous call.
    pub fn command(&mut self, sp: &Setpoint, vehicle: &VehicleState, dt_s: f64) -> BodyRateSetpoint {
        if !(sp.is_finite() && vehicle.is_finite() && dt_s.is_finite() && dt_s >= 0.0) {
            self.reset();
            return self.level_hover(vehicle);
        }
        let out = self.command_finite(sp, vehicle, dt_s.min(0.5));
        let finite = out.w_b_radps.iter().all(|v| v.is_finite()) && out.thrust.is_finite();
        if finite {
            out
        } else {
            self.reset();
            self.level_hover(vehicle)
        }
    }

    fn command_finite(&mut self, sp: &Setpoint, vehicle: &VehicleState, dt_s: f64) -> BodyRateSetpoint {
        let c = self.cfg;
        let a_ned = self.desired_accel(sp, vehicle);
        // Specific force the thrust must produce: f = a - g (NED, g = +z).
        let f_ned = a_ned - Vector3::new(0.0, 0.0, G_MPS2);
        let yaw = vehicle.yaw_rad();
        let yaw_sp = self.integrate_yaw(yaw, sp.yaw_rate_radps, dt_s);
        let R_nb_des = attitude_from_thrust_and_yaw(&f_ned, yaw_sp);
        let q_des = UnitQuaternion::from_rotation_matrix(&R_nb_des);

        // Attitude error in body axes: the rotation from the current to the desired body.
        let q_err = vehicle.q_nb.inverse() * q_des;
        let e_b = q_err.scaled_axis();
        let k = Vector3::new(c.k_att_tilt_per_s, c.k_att_tilt_per_s, c.k_att_yaw_per_s);
        // Yaw-rate feed-forward about world down, expressed in body axes.
        let ff_b = vehicle.q_nb.inverse() * Vector3::new(0.0, 0.0, sp.yaw_rate_radps);
        let w_max = c.max_rate_dps.to_radians();
        let w_b = (k.component_mul(&e_b) + ff_b).map(|w| w.clamp(-w_max, w_max));

        let thrust = match self.thrust {
            ThrustSemantics::Normalised => {
                // Thrust along the current body up axis that realises f's component there.
                let up_b_ned = vehicle.q_nb * Vector3::new(0.0, 0.0, -1.0);
                let f_up = f_ned.dot(&up_b_ned).max(0.0);
                (c.hover_thrust * f_up / G_MPS2).clamp(c.min_thrust, 1.0)
            }
            ThrustSemantics::ClimbRate => climb_rate_thrust(-sp.v_ned_mps.z, &c),
        };
        BodyRateSetpoint { w_b_radps: w_b, thrust, q_nb_desired: q_des, fallback: false }
    }

    /// Velocity error → acceleration, horizontal limited by the tilt, vertical by its limit.
    fn desired_accel(&self, sp: &Setpoint, vehicle: &VehicleState) -> Vector3<f64> {
        let c = &self.cfg;
        let e = sp.v_ned_mps - vehicle.v_ned_mps;
        let mut a_h = Vector3::new(e.x, e.y, 0.0) * c.k_v_horizontal_per_s;
        let a_h_max = G_MPS2 * c.max_tilt_deg.to_radians().tan();
        if a_h.norm() > a_h_max {
            a_h *= a_h_max / a_h.norm();
        }
        let a_z = (e.z * c.k_v_vertical_per_s).clamp(-c.max_vertical_accel_mps2, c.max_vertical_accel_mps2);
        Vector3::new(a_h.x, a_h.y, a_z)
    }

    /// Integrates the yaw-rate setpoint, starting from the vehicle's yaw and never leading
    /// it by more than `max_yaw_lead_deg`.
    fn integrate_yaw(&mut self, yaw_rad: f64, yaw_rate_radps: f64, dt_s: f64) -> f64 {
        let lead_max = self.cfg.max_yaw_lead_deg.to_radians();
        let prev = self.yaw_sp_rad.unwrap_or(yaw_rad);
        let lead = wrap_pi(prev + yaw_rate_radps * dt_s - yaw_rad).clamp(-lead_max, lead_max);
        let yaw_sp = wrap_pi(yaw_rad + lead);
        self.yaw_sp_rad = Some(yaw_sp);
        yaw_sp
    }

    /// Zero rates and the thrust that holds altitude, for unusable inputs.
    fn level_hover(&self, _vehicle: &VehicleState) -> BodyRateSetpoint {
        let thrust = match self.thrust {
            ThrustSemantics::Normalised => self.cfg.hover_thrust,
            ThrustSemantics::ClimbRate => 0.5,
        };
        BodyRateSetpoint {
            w_b_radps: Vector3::zeros(),
            thrust,
            q_nb_desired: UnitQuaternion::identity(),
            fallback: true,
        }
    }
}

/// ArduPilot climb-rate thrust: 0.5 holds, 1 is full climb, 0 full descent.
fn climb_rate_thrust(climb_mps: f64, c: &BodyRateConfig) -> f64 {
    let t = if climb_mps >= 0.0 {
        0.5 + 0.5 * climb_mps / c.climb_rate_max_mps
    } else {
        0.5 + 0.5 * climb_mps / c.descent_rate_max_mps
    };
    t.clamp(0.0, 1.0)
}

/// The body → NED rotation whose body −z points along the specific force `f_ned` (m/s²,
/// NED) and whose heading is `yaw_rad`.
pub fn attitude_from_thrust_and_yaw(f_ned: &Vector3<f64>, yaw_rad: f64) -> Rotation3<f64> {
    // Body z (down) is opposite the thrust direction.
    let z_b = -f_ned.normalize();
    let x_c = Vector3::new(yaw_rad.cos(), yaw_rad.sin(), 0.0);
    let y_b = z_b.cross(&x_c).normalize();
    let x_b = y_b.cross(&z_b);
    Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x_b, y_b, z_b]))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hover(yaw_rad: f64) -> VehicleState {
        VehicleState {
            r_ned_m: Vector3::new(0.0, 0.0, -10.0),
            v_ned_mps: Vector3::zeros(),
            q_nb: UnitQuaternion::from_euler_angles(0.0, 0.0, yaw_rad),
            w_b_radps: Vector3::zeros(),
        }
    }

    fn sp(vn: f64, ve: f64, vd: f64, yaw_rate: f64) -> Setpoint {
        Setpoint { v_ned_mps: Vector3::new(vn, ve, vd), yaw_rate_radps: yaw_rate }
    }

    fn lp(th: ThrustSemantics) -> BodyRateLoop {
        BodyRateLoop::new(BodyRateConfig::default(), th).unwrap()
    }

    #[test]
    fn at_the_setpoint_in_hover_it_asks_for_nothing_but_hover_thrust() {
        let out = lp(ThrustSemantics::Normalised).command(&Setpoint::HOLD, &hover(0.7), 0.02);
        assert!(out.w_b_radps.norm() < 1e-9, "{:?}", out.w_b_radps);
        assert!((out.thrust - 0.5).abs() < 1e-9);
        assert!(!out.fallback);
        let out = lp(ThrustSemantics::ClimbRate).command(&Setpoint::HOLD, &hover(0.7), 0.02);
        assert!((out.thrust - 0.5).abs() < 1e-12);
    }

    #[test]
    fn forward_velocity_error_pitches_nose_down() {
        // Facing east, wanting to go east: pitch down, i.e. a negative pitch rate (FRD).
        let out = lp(ThrustSemantics::Normalised).command(&sp(0.0, 2.0, 0.0, 0.0), &hover(std::f64::consts::FRAC_PI_2), 0.02);
        assert!(out.w_b_radps.y < -0.1, "{:?}", out.w_b_radps);
        assert!(out.w_b_radps.x.abs() < 1e-9 && out.w_b_radps.z.abs() < 1e-9);
        let (_, pitch, _) = out.q_nb_desired.euler_angles();
        assert!(pitch < 0.0);
    }

    #[test]
    fn at_the_demanded_tilt_thrust_holds_altitude() {
        // Facing north, pitched 10° nose down, with the velocity error that asks for exactly
        // that tilt: thrust = hover / cos(tilt), rates zero.
        let tilt = 10f64.to_radians();
        let mut v = hover(0.0);
        v.q_nb = UnitQuaternion::from_euler_angles(0.0, -tilt, 0.0);
        let e = G_MPS2 * tilt.tan() / BodyRateConfig::default().k_v_horizontal_per_s;
        let out = lp(ThrustSemantics::Normalised).command(&sp(e, 0.0, 0.0, 0.0), &v, 0.02);
        assert!((out.thrust - 0.5 / tilt.cos()).abs() < 1e-9, "{}", out.thrust);
        assert!(out.w_b_radps.norm() < 1e-9, "{:?}", out.w_b_radps);
    }

    #[test]
    fn rightward_velocity_error_rolls_right() {
        let out = lp(ThrustSemantics::Normalised).command(&sp(0.0, 1.0, 0.0, 0.0), &hover(0.0), 0.02);
        assert!(out.w_b_radps.x > 0.1, "{:?}", out.w_b_radps);
    }

    #[test]
    fn tilt_is_bounded() {
        let out = lp(ThrustSemantics::Normalised).command(&sp(50.0, 0.0, 0.0, 0.0), &hover(0.0), 0.02);
        let (r, p, _) = out.q_nb_desired.euler_angles();
        let tilt = (r.powi(2) + p.powi(2)).sqrt();
        assert!((tilt - 25f64.to_radians()).abs() < 1e-6, "{}", tilt.to_degrees());
        assert!(out.w_b_radps.iter().all(|w| w.abs() <= 120f64.to_radians() + 1e-12));
    }

    #[test]
    fn climbing_raises_thrust_in_both_semantics() {
        let up = sp(0.0, 0.0, -1.0, 0.0);
        let n = lp(ThrustSemantics::Normalised).command(&up, &hover(0.0), 0.02);
        assert!(n.thrust > 0.5);
        let c = lp(ThrustSemantics::ClimbRate).command(&up, &hover(0.0), 0.02);
        assert!((c.thrust - (0.5 + 0.5 / 2.5)).abs() < 1e-12);
        let down = lp(ThrustSemantics::ClimbRate).command(&sp(0.0, 0.0, 3.0, 0.0), &hover(0.0), 0.02);
        assert_eq!(down.thrust, 0.0);
    }

    #[test]
    fn yaw_rate_is_fed_forward_and_integrated_with_a_bounded_lead() {
        let mut l = lp(ThrustSemantics::Normalised);
        let v = hover(0.0);
        let first = l.command(&sp(0.0, 0.0, 0.0, 0.5), &v, 0.02);
        assert!((first.w_b_radps.z - (0.5 + 3.0 * 0.01)).abs() < 1e-9, "{:?}", first.w_b_radps);
        // The vehicle does not turn: the lead saturates at 30°.
        for _ in 0..500 {
            l.command(&sp(0.0, 0.0, 0.0, 0.5), &v, 0.02);
        }
        let out = l.command(&sp(0.0, 0.0, 0.0, 0.5), &v, 0.02);
        assert!((out.w_b_radps.z - (0.5 + 3.0 * 30f64.to_radians())).abs() < 1e-9);
    }

    #[test]
    fn closed_loop_on_a_simple_rigid_body_reaches_the_velocity() {
        // Kinematic check: integrate attitude from the commanded rates and velocity from the
        // thrust; the velocity converges to the setpoint.
        let mut l = lp(ThrustSemantics::Normalised);
        let mut v = hover(0.3);
        let target = sp(1.0, -2.0, -0.5, 0.2);
        let dt = 0.01;
        for _ in 0..1500 {
            let out = l.command(&target, &v, dt);
            let thrust_accel = out.thrust / 0.5 * G_MPS2;
            let a = v.q_nb * Vector3::new(0.0, 0.0, -thrust_accel) + Vector3::new(0.0, 0.0, G_MPS2);
            v.v_ned_mps += a * dt;
            v.w_b_radps = out.w_b_radps;
            v.q_nb *= UnitQuaternion::from_scaled_axis(out.w_b_radps * dt);
        }
        assert!((v.v_ned_mps - target.v_ned_mps).norm() < 0.05, "{:?}", v.v_ned_mps);
        assert!((v.w_b_radps.z - 0.2).abs() < 0.05);
    }

    #[test]
    fn unusable_inputs_give_level_hover() {
        let mut l = lp(ThrustSemantics::ClimbRate);
        let out = l.command(&sp(f64::NAN, 0.0, 0.0, 0.0), &hover(0.0), 0.02);
        assert!(out.fallback && out.w_b_radps == Vector3::zeros() && out.thrust == 0.5);
        let mut bad = hover(0.0);
        bad.v_ned_mps.x = f64::INFINITY;
        let out = lp(ThrustSemantics::Normalised).command(&Setpoint::HOLD, &bad, 0.02);
        assert!(out.fallback && out.thrust == 0.5);
    }

    #[test]
    fn bad_config_names_its_key() {
        let cfg = BodyRateConfig { hover_thrust: 1.5, ..Default::default() };
        let e = BodyRateLoop::new(cfg, ThrustSemantics::Normalised).unwrap_err();
        assert_eq!(e.key, "body_rate.hover_thrust");
    }
}
