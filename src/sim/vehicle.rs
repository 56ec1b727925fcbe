//! A multirotor that follows velocity and yaw-rate setpoints, as a flight controller's
//! velocity loop makes it do.
//!
//! Owns: the simulated vehicle's position, velocity, attitude and body rates. Must never:
//! look at the target, or accept a non-finite setpoint (it is replaced by a hold).
//!
//! # Model
//! - Commanded acceleration `a* = sat((v_sp − v) / τ_v)`: the horizontal part limited to
//!   `accel_max_mps2` in norm, the vertical part to `vert_accel_max_mps2`.
//! - A multirotor accelerates by tilting. The tilt that produces the horizontal part of
//!   `a*` in the heading frame (forward, right) is `pitch* = −atan(a_fwd/g)`,
//!   `roll* = atan(a_right/g)`, limited to `tilt_max_deg`; roll and pitch follow it through a
//!   first-order lag `τ_att`.
//! - The horizontal acceleration actually applied is the one the *current* tilt produces
//!   (`a_fwd = −g tan(pitch)`, `a_right = g tan(roll)`, the inverse of the map above), so the
//!   attitude lag delays the velocity response as on a real vehicle. The vertical
//!   acceleration is `a*_D` (thrust acts directly).
//! - Yaw rate follows its setpoint through a lag `τ_yaw`, limited to `yaw_rate_max_dps`.
//! - Body rates are the exact kinematic image of the Euler-angle rates (ZYX), so the
//!   attitude, the rates and the estimator's camera-frame motion agree.
//!
//! Integration is explicit Euler at the physics sub-step (small against every τ).

use nalgebra::{UnitQuaternion, Vector2, Vector3};
use serde::{Deserialize, Serialize};

use crate::config::{ConfigError, ConfigErrors, Validate};
use crate::controller::Setpoint;
use crate::geometry::{wrap_pi, VehicleState};

/// Standard gravity (m/s²).
pub const G_MPS2: f64 = 9.80665;

/// Parameters and initial pose of the simulated multirotor (`[vehicle]` in a scenario).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VehicleConfig {
    /// Initial position of the reference point in NED (m).
    pub position_ned_m: [f64; 3],
    /// Initial yaw (deg, from north towards east).
    pub yaw_deg: f64,
    /// Time constant of the velocity response (s).
    #[serde(default = "defaults::velocity_tau_s")]
    pub velocity_tau_s: f64,
    /// Limit on the horizontal acceleration (m/s²).
    #[serde(default = "defaults::accel_max_mps2")]
    pub accel_max_mps2: f64,
    /// Limit on the vertical acceleration (m/s²).
    #[serde(default = "defaults::vert_accel_max_mps2")]
    pub vert_accel_max_mps2: f64,
    /// Time constant of roll and pitch following the tilt the acceleration asks for (s).
    #[serde(default = "defaults::attitude_tau_s")]
    pub attitude_tau_s: f64,
    /// Largest roll or pitch (deg).
    #[serde(default = "defaults::tilt_max_deg")]
    pub tilt_max_deg: f64,
    /// Time constant of the yaw-rate response (s).
    #[serde(default = "defaults::yaw_rate_tau_s")]
    pub yaw_rate_tau_s: f64,
    /// Largest yaw rate (deg/s).
    #[serde(default = "defaults::yaw_rate_max_dps")]
    pub yaw_rate_max_dps: f64,
}

mod defaults {
    pub fn velocity_tau_s() -> f64 {
        0.3
    }
    pub fn accel_max_mps2() -> f64 {
        4.0
    }
    pub fn vert_accel_max_mps2() -> f64 {
        2.0
    }
    pub fn attitude_tau_s() -> f64 {
        0.1
    }
    pub fn tilt_max_deg() -> f64 {
        35.0
    }
    pub fn yaw_rate_tau_s() -> f64 {
        0.15
    }
    pub fn yaw_rate_max_dps() -> f64 {
        90.0
    }
}

impl Validate for VehicleConfig {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        for (i, v) in self.position_ned_m.iter().enumerate() {
            errors.check(ConfigError::finite(key, &format!("position_ned_m[{i}]"), *v));
        }
        errors.check(ConfigError::finite(key, "yaw_deg", self.yaw_deg));
        errors.check(ConfigError::positive(key, "velocity_tau_s", self.velocity_tau_s));
        errors.check(ConfigError::positive(key, "accel_max_mps2", self.accel_max_mps2));
        errors.check(ConfigError::positive(key, "vert_accel_max_mps2", self.vert_accel_max_mps2));
        errors.check(ConfigError::positive(key, "attitude_tau_s", self.attitude_tau_s));
        errors.check(ConfigError::in_range(key, "tilt_max_deg", self.tilt_max_deg, 1.0, 60.0));
        errors.check(ConfigError::positive(key, "yaw_rate_tau_s", self.yaw_rate_tau_s));
        errors.check(ConfigError::positive(key, "yaw_rate_max_dps", self.yaw_rate_max_dps));
    }
}

/// The simulated multirotor.
#[derive(Debug, Clone)]
pub struct Multirotor {
    cfg: VehicleConfig,
    r_ned_m: Vector3<f64>,
    v_ned_mps: Vector3<f64>,
    roll_rad: f64,
    pitch_rad: f64,
    yaw_rad: f64,
    yaw_rate_radps: f64,
    /// Euler-angle rates of the last step (roll', pitch'), for the body rates.
    roll_rate_radps: f64,
    pitch_rate_radps: f64,
}

impl Multirotor {
    /// At rest, level, at the configured pose. `cfg` must have been validated.
    pub fn new(cfg: VehicleConfig) -> Self {
        let p = cfg.position_ned_m;
        let yaw = wrap_pi(cfg.yaw_deg.to_radians());
        Self {
            cfg,
            r_ned_m: Vector3::new(p[0], p[1], p[2]),
            v_ned_mps: Vector3::zeros(),
            roll_rad: 0.0,
            pitch_rad: 0.0,
            yaw_rad: yaw,
            yaw_rate_radps: 0.0,
            roll_rate_radps: 0.0,
            pitch_rate_radps: 0.0,
        }
    }

    /// Advances by `dt_s` towards `sp` (a non-finite setpoint is treated as a hold).
    pub fn step(&mut self, sp: &Setpoint, dt_s: f64) {
        let sp = if sp.is_finite() { *sp } else { Setpoint::HOLD };
        let c = &self.cfg;
        // Commanded acceleration, limited.
        let a_cmd = (sp.v_ned_mps - self.v_ned_mps) / c.velocity_tau_s;
        let mut a_h = Vector2::new(a_cmd.x, a_cmd.y);
        if a_h.norm() > c.accel_max_mps2 {
            a_h *= c.accel_max_mps2 / a_h.norm();
        }
        let a_d = a_cmd.z.clamp(-c.vert_accel_max_mps2, c.vert_accel_max_mps2);
        // The tilt that acceleration needs, in the heading frame.
        let (s, co) = self.yaw_rad.sin_cos();
        let a_fwd = co * a_h.x + s * a_h.y;
        let a_right = -s * a_h.x + co * a_h.y;
        let tilt_max = c.tilt_max_deg.to_radians();
        let pitch_want = (-(a_fwd / G_MPS2).atan()).clamp(-tilt_max, tilt_max);
        let roll_want = (a_right / G_MPS2).atan().clamp(-tilt_max, tilt_max);
        self.roll_rate_radps = (roll_want - self.roll_rad) / c.attitude_tau_s;
        self.pitch_rate_radps = (pitch_want - self.pitch_rad) / c.attitude_tau_s;
        let yaw_rate_max = c.yaw_rate_max_dps.to_radians();
        let yaw_rate_want = sp.yaw_rate_radps.clamp(-yaw_rate_max, yaw_rate_max);
        let yaw_acc = (yaw_rate_want - self.yaw_rate_radps) / c.yaw_rate_tau_s;
        // The acceleration the current attitude produces.
        let a_fwd_now = -G_MPS2 * self.pitch_rad.tan();
        let a_right_now = G_MPS2 * self.roll_rad.tan();
        let a_ned = Vector3::new(co * a_fwd_now - s * a_right_now, s * a_fwd_now + co * a_right_now, a_d);
        // Integrate.
        self.r_ned_m += self.v_ned_mps * dt_s + 0.5 * a_ned * dt_s * dt_s;
        self.v_ned_mps += a_ned * dt_s;
        self.roll_rad += self.roll_rate_radps * dt_s;
        self.pitch_rad += self.pitch_rate_radps * dt_s;
        self.yaw_rad = wrap_pi(self.yaw_rad + self.yaw_rate_radps * dt_s);
        self.yaw_rate_radps += yaw_acc * dt_s;
    }

    /// The vehicle's state now: pose, velocity, and body rates from the Euler rates.
    pub fn state(&self) -> VehicleState {
        let (phi, theta) = (self.roll_rad, self.pitch_rad);
        let (dphi, dtheta, dpsi) = (self.roll_rate_radps, self.pitch_rate_radps, self.yaw_rate_radps);
        // ZYX Euler rates → body rates.
        let w_b = Vector3::new(
            dphi - theta.sin() * dpsi,
            phi.cos() * dtheta + phi.sin() * theta.cos() * dpsi,
            -phi.sin() * dtheta + phi.cos() * theta.cos() * dpsi,
        );
        VehicleState {
            r_ned_m: self.r_ned_m,
            v_ned_mps: self.v_ned_mps,
            q_nb: UnitQuaternion::from_euler_angles(phi, theta, self.yaw_rad),
            w_b_radps: w_b,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> VehicleConfig {
        crate::config::parse_toml::<Wrapper>("[v]\nposition_ned_m = [0.0, 0.0, -1.0]\nyaw_deg = 0.0\n", "test").unwrap().v
    }

    #[derive(Deserialize)]
    struct Wrapper {
        v: VehicleConfig,
    }
    impl Validate for Wrapper {
        fn check(&self, _key: &str, errors: &mut ConfigErrors) {
            self.v.check("v", errors);
        }
    }

    fn run(m: &mut Multirotor, sp: Setpoint, seconds: f64) {
        let dt = 0.002;
        for _ in 0..(seconds / dt).round() as usize {
            m.step(&sp, dt);
        }
    }

    #[test]
    fn reaches_the_velocity_setpoint_and_levels_out() {
        let mut m = Multirotor::new(cfg());
        run(&mut m, Setpoint { v_ned_mps: Vector3::new(2.0, -1.0, 0.5), yaw_rate_radps: 0.0 }, 5.0);
        let s = m.state();
        assert!((s.v_ned_mps - Vector3::new(2.0, -1.0, 0.5)).norm() < 1e-3, "{:?}", s.v_ned_mps);
        let (r, p, _) = s.euler_rad();
        assert!(r.abs() < 1e-3 && p.abs() < 1e-3);
    }

    /// Accelerating north while facing north pitches the nose down; accelerating east
    /// (to the right) rolls right. Signs of the brief: pitch = −atan(a_fwd/g), roll = atan(a_right/g).
    #[test]
    fn tilts_into_the_acceleration() {
        let mut m = Multirotor::new(cfg());
        run(&mut m, Setpoint { v_ned_mps: Vector3::new(3.0, 0.0, 0.0), yaw_rate_radps: 0.0 }, 0.3);
        let (r, p, _) = m.state().euler_rad();
        assert!(p < -0.1 && r.abs() < 1e-9, "pitch {p}, roll {r}");
        let mut m = Multirotor::new(cfg());
        run(&mut m, Setpoint { v_ned_mps: Vector3::new(0.0, 3.0, 0.0), yaw_rate_radps: 0.0 }, 0.3);
        let (r, p, _) = m.state().euler_rad();
        assert!(r > 0.1 && p.abs() < 1e-9, "pitch {p}, roll {r}");
    }

    #[test]
    fn acceleration_limit_holds() {
        let mut m = Multirotor::new(cfg());
        let dt = 0.002;
        let mut v_prev = m.state().v_ned_mps;
        for _ in 0..2000 {
            m.step(&Setpoint { v_ned_mps: Vector3::new(30.0, 30.0, 0.0), yaw_rate_radps: 0.0 }, dt);
            let v = m.state().v_ned_mps;
            // The attitude lag may overshoot the limit transiently only by the lag's dynamics:
            // the tilt never exceeds the one the limit asks for.
            assert!(((v - v_prev) / dt).xy().norm() <= 4.0 + 1e-6);
            v_prev = v;
        }
    }

    /// The body rates must be the attitude's true rate of change: compare with the finite
    /// difference of the attitude over one step.
    #[test]
    fn body_rates_match_the_attitude_change() {
        let mut m = Multirotor::new(cfg());
        let dt = 1e-4;
        let sp = Setpoint { v_ned_mps: Vector3::new(2.0, 1.0, 0.0), yaw_rate_radps: 0.8 };
        run(&mut m, sp, 0.25);
        let before = m.state();
        m.step(&sp, dt);
        let after = m.state();
        // w_b ≈ log(q_before⁻¹ q_after) / dt (body-frame increment).
        let dq = before.q_nb.inverse() * after.q_nb;
        let w_fd = dq.scaled_axis() / dt;
        let w = 0.5 * (before.w_b_radps + after.w_b_radps);
        assert!((w_fd - w).norm() < 2e-2 * w.norm().max(0.1), "fd {w_fd:?} vs model {w:?}");
        assert!(w.norm() > 0.3, "the test must exercise rotation: {w:?}");
    }

    #[test]
    fn yaw_rate_follows_and_is_limited() {
        let mut m = Multirotor::new(cfg());
        run(&mut m, Setpoint { v_ned_mps: Vector3::zeros(), yaw_rate_radps: 0.5 }, 2.0);
        assert!((m.state().yaw_rate_radps() - 0.5).abs() < 1e-3);
        run(&mut m, Setpoint { v_ned_mps: Vector3::zeros(), yaw_rate_radps: 100.0 }, 2.0);
        assert!((m.state().yaw_rate_radps() - 90f64.to_radians()).abs() < 1e-3);
    }

    #[test]
    fn non_finite_setpoint_is_a_hold() {
        let mut m = Multirotor::new(cfg());
        run(&mut m, Setpoint { v_ned_mps: Vector3::new(f64::NAN, 0.0, 0.0), yaw_rate_radps: 0.0 }, 1.0);
        assert!(m.state().is_finite());
        assert!(m.state().v_ned_mps.norm() < 1e-12);
    }
}
