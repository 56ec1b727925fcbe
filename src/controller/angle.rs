//! The viewing-angle law (paper eq. `vcx`): the camera's `v_x` holds it on a chosen side of
//! the target, square to the target's side where the box-area model holds.
//!
//! Owns: the definition of the viewing angle ψ and the bounded law on it. Must never: act on
//! a heading that is undefined (a stopped target), or return a non-finite number.
//!
//! # Convention (DESIGN.md, "Controller"), verified here rather than trusted
//! `β = atan2(E_c − E_q, N_c − N_q)` is the bearing from the target to the camera,
//! `θ = atan2(v_E, v_N)` the target's heading, `ψ = wrap(β − θ)`. The target's left is
//! `ψ_exp = −90°`. With the camera looking at the target (yaw `β + π`) its x axis (right)
//! points along `[sin β, −cos β]` in (N, E), so moving it right at `u` relative to the target
//! gives `β̇ = −u/d` (d: horizontal range). With `u = +k (ψ − ψ_exp)` and a straight-moving
//! target (`θ̇ = 0`): `ψ̇ = −(k/d)(ψ − ψ_exp)`, which converges with time constant `d/k`; the
//! opposite sign diverges. `tests/controller_closed_loop.rs` checks both in closed loop.
//!
//! The paper writes the law with a minus sign, `v_cx = −w_im d_exp (ψ − ψ_exp)/(FOV_u f_x)`:
//! its ψ is measured the other way round. Only the product sign × convention matters.

use nalgebra::Vector3;

use crate::camera::Intrinsics;
use crate::controller::config::AngleLawConfig;
use crate::geometry::wrap_pi;

/// Viewing angle ψ (rad, in (−π, π]) of a camera at `r_cq_ned_m` from the target (camera
/// minus target, NED) for a target moving at `v_q_ned_mps`. `None` when the heading is
/// undefined (horizontal speed below `min_speed_mps`) or the camera is above the target.
pub fn viewing_angle_rad(r_cq_ned_m: &Vector3<f64>, v_q_ned_mps: &Vector3<f64>, min_speed_mps: f64) -> Option<f64> {
    let speed_mps = v_q_ned_mps.x.hypot(v_q_ned_mps.y);
    let range_m = r_cq_ned_m.x.hypot(r_cq_ned_m.y);
    if !(speed_mps >= min_speed_mps && range_m > 1e-6) {
        return None;
    }
    let beta = r_cq_ned_m.y.atan2(r_cq_ned_m.x);
    let theta = v_q_ned_mps.y.atan2(v_q_ned_mps.x);
    let psi = wrap_pi(beta - theta);
    psi.is_finite().then_some(psi)
}

/// The bounded law `v_x = clamp(s · k · wrap(ψ − ψ_exp), ±max)` (m/s, camera x axis),
/// `s = +1` in the convention above.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AngleLaw {
    cfg: AngleLawConfig,
    sign: f64,
}

impl AngleLaw {
    pub fn new(cfg: AngleLawConfig) -> Self {
        Self { cfg, sign: 1.0 }
    }

    /// The same law with the sign reversed — it diverges. Exists only so that a test can
    /// prove the sign matters; not reachable from configuration.
    pub fn reversed(self) -> Self {
        Self { sign: -self.sign, ..self }
    }

    pub fn config(&self) -> &AngleLawConfig {
        &self.cfg
    }

    /// The law's contribution to the camera's `v_x` (m/s) for the viewing angle `psi_rad`.
    pub fn v_x_mps(&self, psi_rad: f64) -> f64 {
        let err = wrap_pi(psi_rad - self.cfg.side.psi_exp_rad());
        let v = self.sign * self.cfg.gain_mps_per_rad * err;
        if v.is_finite() {
            v.clamp(-self.cfg.max_mps, self.cfg.max_mps)
        } else {
            0.0
        }
    }
}

/// The paper's own gain `w_im d_exp / (FOV_u f_x)` (m/s per rad, FOV in rad), for
/// comparison with the configured one. Since `w_im / f_x = 2 tan(FOV_u/2)`, it is
/// `d_exp · 2 tan(FOV_u/2) / FOV_u`: about 1.2 `d_exp` for the paper's 80° camera, i.e.
/// 6.6 m/s per rad at 5.5 m — a ψ time constant `d/k` of 0.83 s. The default 1.3 m/s per
/// rad (4.2 s) is what a prototype tracked well with on *estimated* velocities: the noise of
/// the estimated heading reaches `v_x` multiplied by k. With the true state (the kinematic
/// test in `tests/controller_closed_loop.rs`, 0.3 s velocity lag) both converge; the paper's
/// gain moved the target further off-centre on the way (0.47 against 0.33 normalised,
/// measured by setting the gain in that test).
pub fn paper_gain_mps_per_rad(intrinsics: &Intrinsics, d_exp_m: f64) -> f64 {
    intrinsics.width_px as f64 * d_exp_m / (intrinsics.hfov_rad() * intrinsics.fx)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    #[test]
    fn camera_on_the_left_of_a_north_going_target_is_minus_90() {
        // Target heading north, camera to its west (its left).
        let psi = viewing_angle_rad(&Vector3::new(0.0, -5.0, -1.0), &Vector3::new(3.0, 0.0, 0.0), 0.5).unwrap();
        assert!((psi + FRAC_PI_2).abs() < 1e-12, "{psi}");
        // Target heading east, camera to its north (its left).
        let psi = viewing_angle_rad(&Vector3::new(5.0, 0.0, 0.0), &Vector3::new(0.0, 3.0, 0.0), 0.5).unwrap();
        assert!((psi + FRAC_PI_2).abs() < 1e-12, "{psi}");
    }

    #[test]
    fn stopped_target_has_no_viewing_angle() {
        assert!(viewing_angle_rad(&Vector3::new(0.0, -5.0, 0.0), &Vector3::new(0.3, 0.2, 0.0), 0.5).is_none());
        assert!(viewing_angle_rad(&Vector3::new(0.0, 0.0, -5.0), &Vector3::new(3.0, 0.0, 0.0), 0.5).is_none());
        assert!(viewing_angle_rad(&Vector3::new(f64::NAN, 0.0, 0.0), &Vector3::new(3.0, 0.0, 0.0), 0.5).is_none());
    }

    #[test]
    fn law_is_bounded_and_wraps() {
        let law = AngleLaw::new(AngleLawConfig::default());
        let k = AngleLawConfig::default().gain_mps_per_rad;
        assert!((law.v_x_mps(-FRAC_PI_2 + 0.1) - k * 0.1).abs() < 1e-12);
        assert!((law.reversed().v_x_mps(-FRAC_PI_2 + 0.1) + k * 0.1).abs() < 1e-12);
        assert_eq!(law.v_x_mps(0.0), AngleLawConfig::default().max_mps);
        // ψ = +170° is 100° past −90° the short way round (through ±180°): negative error.
        let v = law.v_x_mps(170f64.to_radians());
        assert_eq!(v, -AngleLawConfig::default().max_mps);
        assert_eq!(law.v_x_mps(f64::NAN), 0.0);
    }

    #[test]
    fn paper_gain_for_the_paper_camera() {
        let k = Intrinsics::default();
        let g = paper_gain_mps_per_rad(&k, 5.5);
        // 640·5.5 / (2·atan(320/381.36)·381.36), computed independently of hfov_rad:
        let fov = 2.0 * (320.0f64 / 381.36).atan();
        assert!((g - 640.0 * 5.5 / (fov * 381.36)).abs() < 1e-12);
        assert!((6.0..7.0).contains(&g), "{g}");
    }
}
