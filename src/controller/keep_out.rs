//! The keep-out around the target: the range loop sees the closing speed and backs off in
//! time, whatever the rest of the law asks for.
//!
//! Owns: the line-of-sight geometry the keep-out judges (a conservative range and closing
//! speed from the estimate and its covariance), the stopping distance, the largest closing
//! speed it allows, and the projection of a commanded velocity onto it. Must never: do I/O,
//! read a clock, return a non-finite velocity, or add closing speed to a command (it only
//! removes closing speed along the line of sight, and leaves the rest of the command alone
//! unless the retreat needs the speed limit's room).
//!
//! # The law (docs/controller.md, "The keep-out")
//! Along the line of sight `n` (camera → target, NED) the closing speed of a velocity `v` is
//! `c(v) = n · (v − v̂_q)`. The vehicle's velocity follows a setpoint with a time constant τ
//! (`response_time_s`) and the envelope slews the setpoint at `a` (`max_accel_mps2`); for a
//! first-order lag following a command that ramps from `c` to 0 at `a`, the range lost
//! before the relative motion stops is exactly
//!
//! ```text
//! d_stop(c) = τ c + c² / (2a)        (c > 0; 0 otherwise)
//! ```
//!
//! (`∫ y dt = ∫ u dt + τ (y₀ − y∞)` for the lag, and `∫ u dt = c²/2a` for the ramp.) With
//! the keep-out radius `r_ko = fraction · d_exp`, a conservative range
//! `r_lo = r̂ − k_r σ_r` and a conservative present closing speed `c_hi = ĉ + k_c σ_c`
//! (`range_sigmas`, `closing_sigmas`), the margin left once the present motion has been
//! stopped is `x_lo = r_lo − r_ko − d_stop(c_hi)`, and the command may close at most
//!
//! ```text
//! c_max = d_stop⁻¹(x_lo)          if x_lo ≥ 0
//!       = min(0, x̂ / τ)           otherwise, x̂ = r̂ − r_ko − d_stop(ĉ) (the point estimate)
//! ```
//!
//! Why the present closing speed is stopped first: the vehicle does not move at the
//! command but at its own velocity, which the envelope can only slew at `a` and the lag
//! follows τ late — a vehicle still moving with the target's old velocity when the target
//! turns at it is closing much faster than anything commanded. Without the term the braking
//! curve, linearised at the boundary (`c_max ≈ x/τ`), and the lag give
//! `m̈ + ṁ/τ + m/τ² = 0`, damping 0.5 — a 16 % overshoot through the keep-out; with it
//! `m̈ + 2ṁ/τ + m/τ² = 0`, critically damped. At a steady approach it reserves the stopping
//! distance twice (the present motion's and the command's): conservative by design. Why the second
//! branch uses the point estimate: where only the uncertainty puts the vehicle inside, the
//! command stops closing (it never closes further on a range it is unsure of) but does not
//! flee from its own doubt; where the estimate itself is inside, it opens at `x̂/τ`.
//!
//! `apply` removes `(c(v) − c_max)⁺ n` from the command: the smallest change that meets the
//! bound, so the lateral motion (the viewing-angle law going round the target) and the yaw
//! are kept. If the command is faster than the envelope's horizontal speed limit, the part
//! across the line of sight is shortened first, so that the envelope's scaling (which keeps
//! the direction) does not eat the retreat: a target driving at the vehicle at 6 m/s, with
//! the angle law asking 2 m/s sideways and the feedback its share, is otherwise scaled to a
//! retreat slower than the target (measured in `tests/controller_closed_loop.rs`).

use nalgebra::Vector3;

use crate::controller::config::{EnvelopeConfig, KeepOutConfig};
use crate::estimator::{idx, Estimate};
use crate::geometry::VehicleState;

/// The vehicle's limits the stopping distance needs: the envelope's, so that the braking the
/// keep-out plans is the braking the envelope lets through.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleLimits {
    /// The envelope's slew of the commanded velocity (m/s²).
    pub accel_mps2: f64,
    /// The envelope's horizontal speed limit (m/s).
    pub max_horizontal_speed_mps: f64,
}

impl VehicleLimits {
    pub fn from_envelope(cfg: &EnvelopeConfig) -> Self {
        Self { accel_mps2: cfg.max_accel_mps2, max_horizontal_speed_mps: cfg.max_horizontal_speed_mps }
    }
}

/// Range lost before a closing speed `closing_mps` is brought to zero (module doc).
pub fn stopping_distance_m(closing_mps: f64, response_time_s: f64, accel_mps2: f64) -> f64 {
    if closing_mps > 0.0 {
        response_time_s * closing_mps + closing_mps * closing_mps / (2.0 * accel_mps2)
    } else {
        0.0
    }
}

/// The closing speed whose stopping distance is `margin_m` (the inverse of
/// `stopping_distance_m`), continued below zero as `margin_m / τ` (an opening speed).
pub fn closing_speed_for_margin_mps(margin_m: f64, response_time_s: f64, accel_mps2: f64) -> f64 {
    if margin_m >= 0.0 {
        let tau = response_time_s;
        // Root of c²/(2a) + τ c − m = 0, written to stay accurate for small m.
        2.0 * margin_m / (tau + (tau * tau + 2.0 * margin_m / accel_mps2).sqrt())
    } else {
        margin_m / response_time_s
    }
}

/// What the keep-out judges: the line of sight and the range and closing speed along it,
/// each with its conservative bound.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Approach {
    /// Unit vector from the camera to the target's reference point (NED).
    pub los_ned: Vector3<f64>,
    /// Estimated range to the reference point (m).
    pub range_m: f64,
    /// `range_m − k σ_r` (m): the range the keep-out believes.
    pub range_lo_m: f64,
    /// Present closing speed `n · (v_vehicle − v̂_q)` (m/s, positive closing).
    pub closing_mps: f64,
    /// `closing_mps + k σ_c` (m/s).
    pub closing_hi_mps: f64,
    /// The target's estimated velocity (NED, m/s): closing speeds are relative to it.
    pub v_q_ned_mps: Vector3<f64>,
}

impl Approach {
    /// From the estimate (features, their covariance, the target velocity and its
    /// covariance) and the vehicle's measured velocity. `None` if the geometry is unusable
    /// (`x3 ≤ 0` or anything non-finite).
    pub fn from_estimate(est: &Estimate, vehicle: &VehicleState, cfg: &KeepOutConfig) -> Option<Self> {
        let (x1, x2, x3) = (est.x[idx::X1], est.x[idx::X2], est.x[idx::X3]);
        if !(x3 > 0.0) {
            return None;
        }
        let p_e_m = Vector3::new(x1, x2, 1.0) / x3;
        let range_m = p_e_m.norm();
        let los_ned = est.R_ne * (p_e_m / range_m);
        // σ_r from the feature block: r = √(1 + x1² + x2²) / x3.
        let s = (1.0 + x1 * x1 + x2 * x2).sqrt();
        let J_r = Vector3::new(x1 / (s * x3), x2 / (s * x3), -s / (x3 * x3));
        let P_s = est.P.fixed_view::<3, 3>(idx::X1, idx::X1);
        let sigma_r_m = (J_r.transpose() * P_s * J_r)[0].max(0.0).sqrt();
        // σ_c from the target-velocity block (the vehicle's velocity is measured).
        let P_v = est.P.fixed_view::<3, 3>(idx::VEL, idx::VEL);
        let sigma_c_mps = (los_ned.transpose() * P_v * los_ned)[0].max(0.0).sqrt();
        let closing_mps = los_ned.dot(&(vehicle.v_ned_mps - est.v_q_ned_mps));
        let a = Self {
            los_ned,
            range_m,
            range_lo_m: range_m - cfg.range_sigmas * sigma_r_m,
            closing_mps,
            closing_hi_mps: closing_mps + cfg.closing_sigmas * sigma_c_mps,
            v_q_ned_mps: est.v_q_ned_mps,
        };
        a.is_finite().then_some(a)
    }

    fn is_finite(&self) -> bool {
        self.los_ned.iter().all(|v| v.is_finite())
            && self.v_q_ned_mps.iter().all(|v| v.is_finite())
            && [self.range_m, self.range_lo_m, self.closing_mps, self.closing_hi_mps].iter().all(|v| v.is_finite())
    }

    /// The closing speed of a commanded velocity (m/s, positive closing).
    pub fn closing_of(&self, v_ned_mps: &Vector3<f64>) -> f64 {
        self.los_ned.dot(&(v_ned_mps - self.v_q_ned_mps))
    }
}

/// What the keep-out did to a command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeepOutOutcome {
    /// The command after the keep-out (NED, m/s).
    pub v_ned_mps: Vector3<f64>,
    /// The largest closing speed allowed (m/s; negative: the command must open).
    pub allowed_closing_mps: f64,
    /// Whether the command was changed.
    pub acted: bool,
}

/// The keep-out for one controller configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeepOut {
    cfg: KeepOutConfig,
    limits: VehicleLimits,
    radius_m: f64,
}

impl KeepOut {
    pub fn new(cfg: KeepOutConfig, d_exp_m: f64, limits: VehicleLimits) -> Self {
        Self { cfg, limits, radius_m: cfg.fraction_of_d_exp * d_exp_m }
    }

    pub fn config(&self) -> &KeepOutConfig {
        &self.cfg
    }

    /// The keep-out radius `fraction · d_exp` (m).
    pub fn radius_m(&self) -> f64 {
        self.radius_m
    }

    fn tau_s(&self) -> f64 {
        self.cfg.response_time_s
    }

    /// The largest closing speed a command may have (module doc: `c_max`).
    pub fn allowed_closing_mps(&self, a: &Approach) -> f64 {
        let tau = self.tau_s();
        let x_lo = self.margin_after_stopping_m(a.range_lo_m, a.closing_hi_mps);
        if x_lo >= 0.0 {
            closing_speed_for_margin_mps(x_lo, tau, self.limits.accel_mps2)
        } else {
            (self.margin_after_stopping_m(a.range_m, a.closing_mps) / tau).min(0.0)
        }
    }

    /// The margin to the keep-out left at `range_m` once a present closing speed
    /// `closing_mps` has been stopped: `range − r_ko − d_stop(closing)` (m).
    pub fn margin_after_stopping_m(&self, range_m: f64, closing_mps: f64) -> f64 {
        range_m - self.radius_m - stopping_distance_m(closing_mps, self.tau_s(), self.limits.accel_mps2)
    }

    /// The conservative range at which the relative motion would stop if `closing_mps` were
    /// commanded now and then braked within the limits: `r_lo − d_stop(c_hi) − d_stop(c)`.
    pub fn predicted_range_m(&self, a: &Approach, closing_mps: f64) -> f64 {
        let tau = self.tau_s();
        let a_mps2 = self.limits.accel_mps2;
        a.range_lo_m - stopping_distance_m(a.closing_hi_mps, tau, a_mps2) - stopping_distance_m(closing_mps, tau, a_mps2)
    }

    /// The command `v_ned_mps` with its closing speed bounded, and its speed fitted to the
    /// envelope's limit along the line of sight first (module doc).
    pub fn apply(&self, v_ned_mps: Vector3<f64>, a: &Approach) -> KeepOutOutcome {
        let allowed_closing_mps = self.allowed_closing_mps(a);
        if !self.cfg.enabled {
            return KeepOutOutcome { v_ned_mps, allowed_closing_mps, acted: false };
        }
        let excess_mps = (a.closing_of(&v_ned_mps) - allowed_closing_mps).max(0.0);
        let backed_off = v_ned_mps - a.los_ned * excess_mps;
        let fitted = fit_horizontal_speed(backed_off, &a.los_ned, self.limits.max_horizontal_speed_mps);
        let v = if fitted.iter().all(|c| c.is_finite()) { fitted } else { backed_off };
        KeepOutOutcome { v_ned_mps: v, allowed_closing_mps, acted: v != v_ned_mps }
    }
}

/// `v` with its part across `n` shortened (never lengthened) so that its horizontal speed is
/// at most `max_mps`, keeping its part along `n`; if that part alone is faster, it is all
/// that remains (the envelope then scales it, keeping its direction).
fn fit_horizontal_speed(v: Vector3<f64>, n: &Vector3<f64>, max_mps: f64) -> Vector3<f64> {
    if v.xy().norm() <= max_mps {
        return v;
    }
    let along = n * n.dot(&v);
    let across = v - along;
    // |along_h + β across_h|² = max², β ∈ [0, 1]: the larger root, if any.
    let (ah, th) = (along.xy(), across.xy());
    let qa = th.norm_squared();
    let qb = 2.0 * ah.dot(&th);
    let qc = ah.norm_squared() - max_mps * max_mps;
    if qc >= 0.0 || qa <= 0.0 {
        return along;
    }
    let beta = (-qb + (qb * qb - 4.0 * qa * qc).sqrt()) / (2.0 * qa);
    along + across * beta.clamp(0.0, 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const TAU_S: f64 = 0.5;
    const ACCEL_MPS2: f64 = 3.0;

    fn limits() -> VehicleLimits {
        VehicleLimits { accel_mps2: ACCEL_MPS2, max_horizontal_speed_mps: 8.0 }
    }

    fn keep_out() -> KeepOut {
        KeepOut::new(KeepOutConfig::default(), 5.5, limits())
    }

    /// An approach along north (target north of the camera), sure of itself unless told.
    fn approach(range_m: f64, sigma_r_m: f64, closing_mps: f64, sigma_c_mps: f64, v_q: Vector3<f64>) -> Approach {
        Approach {
            los_ned: Vector3::x(),
            range_m,
            range_lo_m: range_m - 2.0 * sigma_r_m,
            closing_mps,
            closing_hi_mps: closing_mps + 2.0 * sigma_c_mps,
            v_q_ned_mps: v_q,
        }
    }

    #[test]
    fn stopping_distance_and_its_inverse_agree() {
        // WHAT: d_stop(c) = τc + c²/2a, and the inverse returns c from it.
        // 2 m/s: 0.5·2 + 4/6 = 1.6667 m.
        assert!((stopping_distance_m(2.0, TAU_S, ACCEL_MPS2) - (1.0 + 4.0 / 6.0)).abs() < 1e-12);
        assert_eq!(stopping_distance_m(-1.0, TAU_S, ACCEL_MPS2), 0.0);
        for c in [0.0, 1e-9, 0.3, 2.0, 7.5] {
            let d = stopping_distance_m(c, TAU_S, ACCEL_MPS2);
            assert!((closing_speed_for_margin_mps(d, TAU_S, ACCEL_MPS2) - c).abs() < 1e-9, "{c}");
        }
        // Below zero it opens at m/τ, continuous at 0 with the slope 1/τ of the curve there.
        assert!((closing_speed_for_margin_mps(-1.0, TAU_S, ACCEL_MPS2) + 2.0).abs() < 1e-12);
        let h = 1e-7;
        let slope = closing_speed_for_margin_mps(h, TAU_S, ACCEL_MPS2) / h;
        assert!((slope - 1.0 / TAU_S).abs() < 1e-5, "{slope}");
    }

    #[test]
    fn far_away_closing_is_free_and_inside_it_opens() {
        let ko = keep_out();
        // 20 m away, hovering relative to the target: the allowed closing is the braking
        // curve at 17.25 m of margin: 2·17.25/(0.5 + √(0.25 + 11.5)) = 9.03 m/s.
        let far = approach(20.0, 0.0, 0.0, 0.0, Vector3::zeros());
        assert!((ko.allowed_closing_mps(&far) - 2.0 * 17.25 / (0.5 + (0.25f64 + 11.5).sqrt())).abs() < 1e-9);
        let v = Vector3::new(1.0, 0.5, 0.0);
        assert_eq!(ko.apply(v, &far), KeepOutOutcome { v_ned_mps: v, allowed_closing_mps: ko.allowed_closing_mps(&far), acted: false });
        // 2 m away (inside 2.75 m): open at (2 − 2.75)/0.5 = 1.5 m/s whatever was asked.
        let inside = approach(2.0, 0.0, 0.0, 0.0, Vector3::zeros());
        let out = ko.apply(Vector3::new(1.0, 0.7, 0.0), &inside);
        assert!(out.acted);
        assert!((out.v_ned_mps - Vector3::new(-1.5, 0.7, 0.0)).norm() < 1e-12, "{:?}", out.v_ned_mps);
    }

    #[test]
    fn an_uncertain_range_counts_as_closer_but_only_the_estimate_makes_it_flee() {
        let ko = keep_out();
        let sure = approach(4.0, 0.0, 0.0, 0.0, Vector3::zeros());
        let unsure = approach(4.0, 0.5, 0.0, 0.0, Vector3::zeros());
        assert!(ko.allowed_closing_mps(&unsure) < ko.allowed_closing_mps(&sure));
        // 4 − 2·1.0 = 2 m believed, inside; the estimate (4 m) is outside: stop closing, no more.
        let very_unsure = approach(4.0, 1.0, 0.0, 0.0, Vector3::zeros());
        assert_eq!(ko.allowed_closing_mps(&very_unsure), 0.0);
        // An uncertain closing speed counts as faster.
        let fast_unsure = approach(6.0, 0.0, 1.0, 1.0, Vector3::zeros());
        assert!(ko.allowed_closing_mps(&fast_unsure) < ko.allowed_closing_mps(&approach(6.0, 0.0, 1.0, 0.0, Vector3::zeros())));
    }

    #[test]
    fn a_retreat_keeps_its_speed_under_the_limit_by_shortening_the_sideways_part() {
        let ko = keep_out();
        // Target 4 m north coming south at 2 m/s at a hovering vehicle; the law asks to
        // close at 1 m/s relative to it while going sideways at 7.9 m/s. Stopping the present
        // 2 m/s takes 0.5·2 + 4/6 = 1.67 m of the 1.25 m margin: the keep-out asks to open at
        // (1.25 − 1.67)/0.5 = 0.83 m/s; the backed-off command (8.39 m/s) must fit 8 m/s with
        // the retreat intact, by shortening the sideways part.
        let v_q = Vector3::new(-2.0, 0.0, 0.0);
        let a = approach(4.0, 0.0, 2.0, 0.0, v_q);
        let out = ko.apply(Vector3::new(-1.0, 7.9, 0.0), &a);
        assert!(out.acted);
        assert!((out.allowed_closing_mps + (5.0 / 3.0 - 1.25) / TAU_S).abs() < 1e-9, "{}", out.allowed_closing_mps);
        assert!((a.closing_of(&out.v_ned_mps) - out.allowed_closing_mps).abs() < 1e-9);
        assert!((out.v_ned_mps.xy().norm() - 8.0).abs() < 1e-9, "{:?}", out.v_ned_mps);
        assert!(out.v_ned_mps.y > 7.0 && out.v_ned_mps.y < 7.9, "{:?}", out.v_ned_mps);
    }

    /// One approach along north under the keep-out's own model: the target at constant
    /// velocity `v_target_n_mps`, a command that always asks to close at `wanted_mps`
    /// relative to it (a law that does not know better), the keep-out, then the envelope's
    /// slew at `ACCEL_MPS2` and a first-order velocity lag `vehicle_tau_s`. Returns the
    /// smallest range (m).
    fn approach_1d(ko: &KeepOut, range0_m: f64, v_target_n_mps: f64, wanted_mps: f64, vehicle_tau_s: f64) -> f64 {
        const DT_S: f64 = 0.02;
        let v_q = Vector3::new(v_target_n_mps, 0.0, 0.0);
        let (mut r_q_n, mut r_c_n, mut v_c_n, mut v_out_n) = (range0_m, 0.0, 0.0f64, 0.0f64);
        let mut min_range_m = f64::INFINITY;
        for _ in 0..(30.0 / DT_S) as usize {
            let range_m = r_q_n - r_c_n;
            min_range_m = min_range_m.min(range_m);
            let a = approach(range_m, 0.0, v_c_n - v_target_n_mps, 0.0, v_q);
            let wanted = Vector3::new(v_target_n_mps + wanted_mps, 0.0, 0.0);
            let v_cmd_n = ko.apply(wanted, &a).v_ned_mps.x;
            v_out_n += (v_cmd_n - v_out_n).clamp(-ACCEL_MPS2 * DT_S, ACCEL_MPS2 * DT_S);
            v_c_n += (v_out_n - v_c_n) * DT_S / vehicle_tau_s;
            r_c_n += v_c_n * DT_S;
            r_q_n += v_target_n_mps * DT_S;
        }
        min_range_m
    }

    #[test]
    fn a_head_on_target_holds_the_keep_out() {
        // WHY: the keep-out's promise, under its own model. GIVEN a target 15 m ahead coming
        // straight at a hovering vehicle at 2.5–6 m/s, a law that keeps asking to close at
        // 3 m/s relative to it, the envelope's 3 m/s² slew and a velocity lag of 0.3 s or the
        // assumed 0.5 s, WHEN the keep-out bounds the command, THEN the range never falls
        // below 0.5 d_exp = 2.75 m (to the 2 cm of one 50 Hz step) — and without it the
        // vehicle flies into the target.
        let ko = keep_out();
        let off = KeepOut::new(KeepOutConfig { enabled: false, ..KeepOutConfig::default() }, 5.5, limits());
        for v_target_mps in [2.5, 4.0, 6.0] {
            for vehicle_tau_s in [0.3, TAU_S] {
                let min_m = approach_1d(&ko, 15.0, -v_target_mps, 3.0, vehicle_tau_s);
                eprintln!("{v_target_mps} m/s, τ {vehicle_tau_s} s: min range {min_m:.3} m");
                assert!(min_m >= ko.radius_m() - 0.02, "{v_target_mps} m/s, τ {vehicle_tau_s} s: {min_m:.3} m");
                assert!(approach_1d(&off, 15.0, -v_target_mps, 3.0, vehicle_tau_s) < 0.0);
            }
        }
    }

    fn vec3(lim: f64) -> impl Strategy<Value = Vector3<f64>> {
        (-lim..lim, -lim..lim, -lim..lim).prop_map(|(x, y, z)| Vector3::new(x, y, z))
    }

    proptest! {
        /// The command after the keep-out never takes the predicted (conservative) range
        /// below the keep-out radius when the margin allows it at all, never closes when it
        /// does not, and opens when the estimate itself is inside. It never adds closing
        /// speed, and it changes nothing of a command within the bound and the speed limit.
        #[test]
        fn the_command_never_takes_the_predicted_range_below_the_keep_out(
            range_m in 0.2f64..30.0,
            sigma_r_m in 0.0f64..3.0,
            sigma_c_mps in 0.0f64..2.0,
            los in vec3(1.0),
            v_q in vec3(6.0),
            v_vehicle in vec3(8.0),
            v_cmd in vec3(10.0),
        ) {
            prop_assume!(los.norm() > 0.1);
            let n = los.normalize();
            let a = Approach {
                los_ned: n,
                range_m,
                range_lo_m: range_m - 2.0 * sigma_r_m,
                closing_mps: n.dot(&(v_vehicle - v_q)),
                closing_hi_mps: n.dot(&(v_vehicle - v_q)) + 2.0 * sigma_c_mps,
                v_q_ned_mps: v_q,
            };
            let ko = keep_out();
            let out = ko.apply(v_cmd, &a);
            prop_assert!(out.v_ned_mps.iter().all(|v| v.is_finite()));
            let c_out = a.closing_of(&out.v_ned_mps);
            let c_in = a.closing_of(&v_cmd);
            prop_assert!(c_out <= c_in + 1e-9, "added closing speed");
            prop_assert!(c_out <= out.allowed_closing_mps + 1e-9, "above the allowed closing speed");
            if c_in <= out.allowed_closing_mps && v_cmd.xy().norm() <= 8.0 {
                prop_assert!(!out.acted && out.v_ned_mps == v_cmd, "changed a command within every bound");
            }
            if ko.margin_after_stopping_m(a.range_lo_m, a.closing_hi_mps) >= 0.0 {
                let r_pred = ko.predicted_range_m(&a, c_out);
                prop_assert!(r_pred >= ko.radius_m() - 1e-9, "predicted {r_pred} < {}", ko.radius_m());
            } else {
                prop_assert!(c_out <= 1e-9, "closes on a range inside the keep-out: {c_out}");
            }
            if ko.margin_after_stopping_m(range_m, a.closing_mps) < 0.0 {
                prop_assert!(c_out < 0.0, "does not open from inside: {c_out}");
            }
        }
    }
}
