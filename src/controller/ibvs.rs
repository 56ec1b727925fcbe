//! The IBVS law with the estimated target velocity as feed-forward (paper, "Tracking
//! Control"), solved by least squares over the degrees of freedom the vehicle realises.
//!
//! Owns: the interaction matrix, the least-squares solve, the mapping of the camera twist to
//! a setpoint. Must never: do I/O, read a clock, or return a non-finite setpoint (a bad
//! estimate gives the zero hold and a fault).
//!
//! # The law
//! Feature `s = [x1, x2, x3]` in the estimator frame `e`, desired `s* = [x1*, x2*, 1/d_exp]`,
//! error `e = s − s*`. The open-loop error system (paper) is
//! `ė = L_e [V_c − V_q; ω_c]` with the 3×6 interaction matrix `L_e` (`interaction_matrix`).
//! Write the twist `u = [V_c; ω_c]` and split its six components into
//! - `x`: the camera's `v_x`, set outside the solve by the viewing-angle law,
//!   `v_cx = v_ψ + V̂_qx` (`v_ψ` bounded, zero when the law does not act);
//! - `D`: the components the solve commands (`DofSet`);
//! - the rest: never commanded (zero).
//!
//! With `δ_j = u_j − V̂_qj` for the linear components in D and `δ_j = u_j` for the angular
//! ones, and the "fixed" relative twist `r` (`r_x = v_cx − V̂_qx = v_ψ`, `r_j = −V̂_qj` for
//! linear components outside D and x, 0 otherwise), demanding `ė = −λ e` is
//!
//! ```text
//! L_D δ = −λ e − L r      ⇔   L_D u_D = −λ e − L_x v_cx + L_lin V̂_q   (the same system)
//! ```
//!
//! solved for the minimum-norm least-squares `δ = L_D⁺ b` (SVD; singular values below
//! `rank_tol_rel · σ_max` dropped, so rank deficiency gives a finite, reduced command).
//! Minimum norm in `δ` (the velocity *relative to the target*) rather than in `u` is the
//! choice that makes the feed-forward pass through untouched, as in the paper. If the linear
//! part of `δ` exceeds `max_feedback_speed_mps`, all of `δ` is scaled down (far from the
//! target the `1/Z` feature asks for a closing speed growing like `Z²`); then
//! `ė = −λ k e + (1 − k) L r` with the reported `feedback_scale` k.
//!
//! # Centring before closing (`ClosingGateConfig`)
//! The range error is `e3 = x3 − 1/d_exp`; `e3 < 0` (too far) asks to close. Its gain is
//! scaled by `g(|e_xy|)`, `e_xy = (x1 − x1*, x2 − x2*)`: 1 up to `full_gain_below`, falling
//! linearly to 0 at `zero_gain_above`, so that after a re-engagement or a blackout the
//! vehicle turns the target (the prediction, while there are no boxes) back to the centre
//! before it closes range; `e3 > 0` (too close) is never gated. The solve then gives
//! `ė = −λ [e1, e2, g e3]` where it gave `−λ e`. The output's `closing_gain` is `g`.
//!
//! # The keep-out (`keep_out`)
//! Last, the commanded NED velocity's closing speed along the line of sight is bounded so
//! that the vehicle can still stop outside `fraction · d_exp`, on a conservative range and
//! closing speed (`keep_out` module doc). It acts on the whole command — feedback,
//! feed-forward and the viewing-angle law — so the retreat starts as soon as the estimated
//! closing speed needs it, before the angle law has taken the vehicle round the target.
//! `camera_twist` is what is finally commanded (its linear part rotated back from NED).
//!
//! Reduction to the paper: with D = {v_y, v_z, ω_x, ω_y, ω_z} there are no linear
//! components outside D and x, so `r = [v_ψ, 0, …]` and
//! `[v_cy, v_cz, ω] = −λ L̂⁺ e − L̂⁺ L_x v_ψ + [V̂_qy, V̂_qz, 0, 0, 0]`: the paper's law plus
//! the term `−L̂⁺ L_x v_ψ`, which the paper drops (it leaves the angle law's motion to the
//! feedback as a disturbance). With the term the model gives `ė = −λ e` exactly wherever L̂
//! has full row rank; without it `ė = −λ e + L_x v_ψ = −λ e − [x3 v_ψ, 0, 0]`, a lag in
//! `x1` while the angle law acts. With `v_ψ = 0` the two laws are identical.
//!
//! # Output
//! `v_ned = R_ne V_c` and the yaw rate `(R_ne ω_c)_down`. In the level frame (`e` = level
//! camera, only yaw rotates it) `(R_ne ω)_down = ω_y`, exactly what a multirotor realises
//! with `DofSet::Multirotor`. Any other angular component (the `paper` set, or the real
//! camera frame where the camera is tilted) cannot be realised by a multirotor with a fixed
//! camera — its attitude follows its acceleration — and is dropped; `IbvsOutput::
//! unrealised_w_radps` reports how much. (`V_c` is the optical centre's velocity; the lever
//! arm's `ω × l` term is neglected.)

use nalgebra::{linalg::SVD, SMatrix, SVector, Vector3};

use crate::config::{ConfigError, Validate};
use crate::controller::angle::{viewing_angle_rad, AngleLaw};
use crate::controller::config::{ClosingGateConfig, ControllerConfig, FeedForward, DOF_VX};
use crate::controller::keep_out::{Approach, KeepOut, KeepOutOutcome, VehicleLimits};
use crate::controller::Setpoint;
use crate::estimator::{idx, Estimate};
use crate::geometry::VehicleState;

/// A camera twist `[v_x, v_y, v_z, ω_x, ω_y, ω_z]` (m/s, rad/s) in the estimator frame.
pub type Twist = SVector<f64, 6>;
/// The 3×6 interaction matrix of the feature `[x1, x2, x3]`.
pub type InteractionMatrix = SMatrix<f64, 3, 6>;

/// Depths beyond this (`x3` below its inverse, 1/m) are not a usable estimate to servo on.
pub const X3_MIN_PER_M: f64 = 1e-3;

/// The paper's interaction matrix `L_e`: `ṡ = L_e [V_c − V_q; ω_c]` for
/// `s = [x1, x2, x3] = [X/Z, Y/Z, 1/Z]`.
pub fn interaction_matrix(x1: f64, x2: f64, x3: f64) -> InteractionMatrix {
    #[rustfmt::skip]
    let L = InteractionMatrix::new(
        -x3, 0.0, x1 * x3, x1 * x2, -(x1 * x1 + 1.0), x2,
        0.0, -x3, x2 * x3, x2 * x2 + 1.0, -x1 * x2, -x1,
        0.0, 0.0, x3 * x3, x2 * x3, -x1 * x3, 0.0,
    );
    L
}

/// A least-squares solution over a subset of the twist's components.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Solution {
    /// The solution, zero outside the mask.
    pub u: Twist,
    /// Numerical rank of the masked matrix.
    pub rank: usize,
}

/// Minimum-norm least-squares solution of `L_D u_D = b` over the components in `mask`
/// (the others are zero). Singular values below `rank_tol_rel · σ_max` count as zero.
/// `None` only if the SVD does not converge or the result is not finite.
pub fn least_squares(L: &InteractionMatrix, mask: [bool; 6], b: &Vector3<f64>, rank_tol_rel: f64) -> Option<Solution> {
    let mut L_D = *L;
    for (j, keep) in mask.iter().enumerate() {
        if !keep {
            L_D.column_mut(j).fill(0.0);
        }
    }
    // Zeroed columns have zero components in every right singular vector with σ > 0, so the
    // minimum-norm solution of the masked matrix is the minimum-norm solution over D.
    let svd = SVD::try_new(L_D, true, true, f64::EPSILON, 200)?;
    let sigma_max = svd.singular_values.max();
    if sigma_max.is_nan() || sigma_max <= f64::MIN_POSITIVE {
        return Some(Solution { u: Twist::zeros(), rank: 0 });
    }
    let tol = sigma_max * rank_tol_rel;
    let rank = svd.singular_values.iter().filter(|s| **s > tol).count();
    let mut u = svd.solve(b, tol).ok()?;
    // Rounding leaves ~1e-15 in the zeroed columns: a DOF outside the set is exactly zero.
    for (j, keep) in mask.iter().enumerate() {
        if !keep {
            u[j] = 0.0;
        }
    }
    u.iter().all(|v| v.is_finite()).then_some(Solution { u, rank })
}

/// Why the controller returned the hold instead of a law's output.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IbvsFault {
    /// Something in the estimate or the vehicle state is not finite.
    NonFiniteInput,
    /// `x3` is not a usable inverse depth (target behind the camera or beyond 1 km).
    BadDepth,
    /// The solve failed (SVD did not converge) or gave a non-finite result.
    SolveFailed,
}

/// What the controller commands, with what it saw.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IbvsOutput {
    /// Velocity (NED) and yaw rate, before the envelope.
    pub setpoint: Setpoint,
    /// The full camera twist `[v; ω]` in the estimator frame.
    pub camera_twist: Twist,
    /// Feature error `e = s − s*`.
    pub error: Vector3<f64>,
    /// Viewing angle ψ (rad) when the target's heading is defined.
    pub psi_rad: Option<f64>,
    /// Whether the viewing-angle law contributed to `v_x`.
    pub angle_law_active: bool,
    /// Numerical rank of the solve (0 on a fault).
    pub rank: usize,
    /// Factor (≤ 1) the feedback twist δ was scaled by to respect `max_feedback_speed_mps`;
    /// 1 when the bound did not act.
    pub feedback_scale: f64,
    /// Norm of the commanded angular velocity a multirotor cannot realise (rad/s): all of
    /// `ω` except its component about NED down.
    pub unrealised_w_radps: f64,
    /// The centring gate's factor on a closing range error (1: not gated).
    pub closing_gain: f64,
    /// What the keep-out allowed and did (`None` when the geometry gave it nothing to judge).
    pub keep_out: Option<KeepOutOutcome>,
    /// Set when the output is the hold because the law could not run.
    pub fault: Option<IbvsFault>,
}

impl IbvsOutput {
    fn hold(fault: IbvsFault) -> Self {
        Self {
            setpoint: Setpoint::HOLD,
            camera_twist: Twist::zeros(),
            error: Vector3::zeros(),
            psi_rad: None,
            angle_law_active: false,
            rank: 0,
            feedback_scale: 0.0,
            unrealised_w_radps: 0.0,
            closing_gain: 0.0,
            keep_out: None,
            fault: Some(fault),
        }
    }
}

/// The IBVS controller. Stateless: `command` is a pure function of its inputs.
#[derive(Debug, Clone, PartialEq)]
pub struct Ibvs {
    cfg: ControllerConfig,
    angle_law: AngleLaw,
    keep_out: KeepOut,
}

impl Ibvs {
    /// The controller for `cfg`, on a vehicle whose setpoints pass through an envelope with
    /// `limits` (the keep-out plans its braking within them).
    pub fn new(cfg: ControllerConfig, limits: VehicleLimits) -> Result<Self, ConfigError> {
        cfg.validate("controller")?;
        let keep_out = KeepOut::new(cfg.keep_out, cfg.d_exp_m, limits);
        Ok(Self { cfg, angle_law: AngleLaw::new(cfg.angle_law), keep_out })
    }

    /// The same controller with the viewing-angle law's sign reversed (it diverges). Only
    /// for the test that proves the sign matters; not reachable from configuration.
    #[doc(hidden)]
    pub fn with_reversed_angle_law(self) -> Self {
        Self { angle_law: self.angle_law.reversed(), ..self }
    }

    pub fn config(&self) -> &ControllerConfig {
        &self.cfg
    }

    /// The desired feature `s* = [x1*, x2*, 1/d_exp]` of a target known exactly.
    pub fn desired_feature(&self) -> Vector3<f64> {
        Vector3::new(self.cfg.x1_star, self.cfg.x2_star, 1.0 / self.cfg.d_exp_m)
    }

    /// The desired distance for `est` (m): `d_exp` plus `standoff_sigmas` horizontal
    /// position standard deviations, at most `2 d_exp` (`ControllerConfig::standoff_sigmas`).
    pub fn desired_distance_m(&self, est: &Estimate) -> f64 {
        let (a, b, c) = (est.P[(idx::POS, idx::POS)], est.P[(idx::POS, idx::POS + 1)], est.P[(idx::POS + 1, idx::POS + 1)]);
        // The larger eigenvalue of the horizontal block.
        let var_max = 0.5 * (a + c) + (0.25 * (a - c) * (a - c) + b * b).sqrt();
        let margin_m = self.cfg.standoff_sigmas * var_max.max(0.0).sqrt();
        self.cfg.d_exp_m + if margin_m.is_finite() { margin_m.min(self.cfg.d_exp_m) } else { 0.0 }
    }

    /// The command for one estimate (see the module doc for the law).
    pub fn command(&self, est: &Estimate, vehicle: &VehicleState) -> IbvsOutput {
        if !estimate_is_finite(est) || !vehicle.is_finite() {
            return IbvsOutput::hold(IbvsFault::NonFiniteInput);
        }
        let s = Vector3::new(est.x[idx::X1], est.x[idx::X2], est.x[idx::X3]);
        if s.z < X3_MIN_PER_M {
            return IbvsOutput::hold(IbvsFault::BadDepth);
        }
        let error = s - Vector3::new(self.cfg.x1_star, self.cfg.x2_star, 1.0 / self.desired_distance_m(est));
        let closing_gain = closing_gain(&self.cfg.closing_gate, &error);
        let gated_error = Vector3::new(error.x, error.y, error.z * closing_gain);
        let L = interaction_matrix(s.x, s.y, s.z);
        let v_ff_e = self.feed_forward(est);

        // Viewing angle from the estimator's own relative geometry: camera − target in NED.
        let r_cq_ned_m = -(est.R_ne * Vector3::new(s.x / s.z, s.y / s.z, 1.0 / s.z));
        let law_cfg = self.angle_law.config();
        let psi_rad = viewing_angle_rad(&r_cq_ned_m, &est.v_q_ned_mps, law_cfg.min_target_speed_mps);
        let angle_law_active = law_cfg.enabled && est.velocity_confident && psi_rad.is_some();
        let v_psi_mps = match (angle_law_active, psi_rad) {
            (true, Some(psi)) => self.angle_law.v_x_mps(psi),
            _ => 0.0,
        };

        let mask = self.cfg.dofs.mask();
        // The fixed part of the relative twist [V_c − V̂_q; ω] (module doc: `r`).
        let mut r_fixed = Twist::zeros();
        for j in 0..3 {
            if !mask[j] {
                r_fixed[j] = -v_ff_e[j];
            }
        }
        r_fixed[DOF_VX] = v_psi_mps;
        let b = -self.cfg.gain_lambda_per_s * gated_error - L * r_fixed;
        let Some(sol) = least_squares(&L, mask, &b, self.cfg.rank_tol_rel) else {
            return IbvsOutput::hold(IbvsFault::SolveFailed);
        };

        let (delta, feedback_scale) = bound_feedback(sol.u, self.cfg.max_feedback_speed_mps);
        // u = [V̂_q; 0] + r_fixed + δ: linear components in D and x carry the feed-forward.
        let mut twist = r_fixed + delta;
        for j in 0..3 {
            twist[j] += v_ff_e[j];
        }
        let (mut setpoint, unrealised_w_radps) = setpoint_from_twist(est, &twist);
        let keep_out = Approach::from_estimate(est, vehicle, &self.cfg.keep_out)
            .map(|a| self.keep_out.apply(setpoint.v_ned_mps, &a));
        if let Some(k) = keep_out.filter(|k| k.acted) {
            setpoint.v_ned_mps = k.v_ned_mps;
            twist.fixed_rows_mut::<3>(0).copy_from(&(est.R_ne.inverse() * k.v_ned_mps));
        }
        if !setpoint.is_finite() || !unrealised_w_radps.is_finite() {
            return IbvsOutput::hold(IbvsFault::SolveFailed);
        }
        IbvsOutput {
            setpoint,
            camera_twist: twist,
            error,
            psi_rad,
            angle_law_active,
            rank: sol.rank,
            feedback_scale,
            unrealised_w_radps,
            closing_gain,
            keep_out,
            fault: None,
        }
    }

    /// The target velocity used as feed-forward, in `e` axes.
    fn feed_forward(&self, est: &Estimate) -> Vector3<f64> {
        let use_it = match self.cfg.feed_forward {
            FeedForward::Always => true,
            FeedForward::Confident => est.velocity_confident,
            FeedForward::Off => false,
        };
        if use_it {
            est.v_q_e_mps
        } else {
            Vector3::zeros()
        }
    }
}

/// The centring gate's factor on a range error `error.z` (module doc): 1 unless the error
/// asks to close (`< 0`) while the image-plane error is beyond `full_gain_below`.
fn closing_gain(cfg: &ClosingGateConfig, error: &Vector3<f64>) -> f64 {
    if !cfg.enabled || error.z >= 0.0 {
        return 1.0;
    }
    let e_xy = error.x.hypot(error.y);
    let g = (cfg.zero_gain_above - e_xy) / (cfg.zero_gain_above - cfg.full_gain_below);
    if g.is_finite() {
        g.clamp(0.0, 1.0)
    } else {
        0.0
    }
}

/// Scales the feedback twist so that its linear part is at most `max_mps` (module doc of
/// `ControllerConfig::max_feedback_speed_mps`). Returns it and the factor used.
fn bound_feedback(delta: Twist, max_mps: f64) -> (Twist, f64) {
    let speed = delta.fixed_rows::<3>(0).norm();
    if speed > max_mps {
        let k = max_mps / speed;
        (delta * k, k)
    } else {
        (delta, 1.0)
    }
}

fn estimate_is_finite(est: &Estimate) -> bool {
    est.x.iter().all(|v| v.is_finite())
        && est.R_ne.matrix().iter().all(|v| v.is_finite())
        && est.v_q_e_mps.iter().all(|v| v.is_finite())
        && est.v_q_ned_mps.iter().all(|v| v.is_finite())
}

/// The setpoint a camera twist in `e` asks for, and the norm of the angular velocity a
/// multirotor cannot realise.
fn setpoint_from_twist(est: &Estimate, twist: &Twist) -> (Setpoint, f64) {
    let v_ned_mps = est.R_ne * twist.fixed_rows::<3>(0).into_owned();
    let w_ned_radps = est.R_ne * twist.fixed_rows::<3>(3).into_owned();
    let unrealised = w_ned_radps.x.hypot(w_ned_radps.y);
    (Setpoint { v_ned_mps, yaw_rate_radps: w_ned_radps.z }, unrealised)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::controller::config::{DofSet, DOF_VY, DOF_VZ, DOF_WX, DOF_WY, DOF_WZ};
    use crate::controller::config::EnvelopeConfig;
    use nalgebra::{Rotation3, UnitQuaternion};

    fn limits() -> VehicleLimits {
        VehicleLimits::from_envelope(&EnvelopeConfig::default())
    }

    /// The law alone: no keep-out, no centring gate, the fixed `d_exp` (the tests of the
    /// least-squares law check `ė = −λ e` exactly, which all three deliberately change).
    fn law_only(mut cfg: ControllerConfig) -> ControllerConfig {
        cfg.keep_out.enabled = false;
        cfg.closing_gate.enabled = false;
        cfg.standoff_sigmas = 0.0;
        cfg
    }

    /// A tiny deterministic generator (xorshift), so the random tests are reproducible.
    struct Rng(u64);
    impl Rng {
        fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            lo + (hi - lo) * (self.0 >> 11) as f64 / (1u64 << 53) as f64
        }
        fn vec3(&mut self, a: f64) -> Vector3<f64> {
            Vector3::new(self.uniform(-a, a), self.uniform(-a, a), self.uniform(-a, a))
        }
    }

    /// Features of a world point `p_w` seen from a camera at `c_w` with camera→world `R_wc`.
    fn features(p_w: &Vector3<f64>, c_w: &Vector3<f64>, R_wc: &Rotation3<f64>) -> Vector3<f64> {
        let p = R_wc.inverse() * (p_w - c_w);
        Vector3::new(p.x / p.z, p.y / p.z, 1.0 / p.z)
    }

    /// The camera moved for `t` with a constant body twist (v, ω in camera axes at t = 0,
    /// integrated exactly to first order in the rotation via the exponential map).
    fn pose_at(t: f64, v_c: &Vector3<f64>, w_c: &Vector3<f64>) -> (Vector3<f64>, Rotation3<f64>) {
        // Constant twist in body axes: R(t) = exp(t [ω]×), c(t) = ∫ R(τ) v dτ (Simpson).
        let R = |tau: f64| Rotation3::from_scaled_axis(w_c * tau);
        let c = (R(0.0) * v_c + 4.0 * (R(t / 2.0) * v_c) + R(t) * v_c) * (t / 6.0);
        (c, R(t))
    }

    #[test]
    fn interaction_matrix_matches_finite_differences() {
        let mut rng = Rng(0x9e3779b97f4a7c15);
        for _ in 0..200 {
            // A point in front of the camera (which starts at the origin, axes = world).
            let z = rng.uniform(2.0, 30.0);
            let p0 = Vector3::new(rng.uniform(-0.8, 0.8) * z, rng.uniform(-0.6, 0.6) * z, z);
            let v_q = rng.vec3(4.0);
            let v_c = rng.vec3(5.0);
            let w_c = rng.vec3(1.0);
            let h = 1e-5;
            let s_at = |t: f64| {
                let (c, R) = pose_at(t, &v_c, &w_c);
                features(&(p0 + v_q * t), &c, &R)
            };
            let s_dot_fd = (s_at(h) - s_at(-h)) / (2.0 * h);
            let s0 = s_at(0.0);
            let L = interaction_matrix(s0.x, s0.y, s0.z);
            let mut rel = Twist::zeros();
            rel.fixed_rows_mut::<3>(0).copy_from(&(v_c - v_q));
            rel.fixed_rows_mut::<3>(3).copy_from(&w_c);
            let s_dot = L * rel;
            let err = (s_dot - s_dot_fd).norm();
            assert!(err < 1e-6 * (1.0 + s_dot.norm()), "L ṡ {s_dot:?} vs FD {s_dot_fd:?}");
        }
    }

    /// An estimate of a target at `p_e` (camera axes of `e`) moving at `v_q_e`.
    fn estimate(p_e: Vector3<f64>, v_q_e: Vector3<f64>, R_ne: Rotation3<f64>, confident: bool) -> Estimate {
        let mut x = crate::estimator::StateVector::zeros();
        x[idx::X1] = p_e.x / p_e.z;
        x[idx::X2] = p_e.y / p_e.z;
        x[idx::X3] = 1.0 / p_e.z;
        let r_q = R_ne * p_e;
        x.fixed_rows_mut::<3>(idx::POS).copy_from(&r_q);
        x.fixed_rows_mut::<3>(idx::VEL).copy_from(&(R_ne * v_q_e));
        Estimate {
            t_s: 0.0,
            frame: crate::geometry::Frame::Level,
            x,
            // A confident estimate (1 mm, 1 mm/s): the keep-out judges it by its point value.
            P: crate::estimator::StateCovariance::identity() * 1e-6,
            R_ne,
            r_q_ned_m: r_q,
            v_q_ned_mps: R_ne * v_q_e,
            v_q_e_mps: v_q_e,
            velocity_confident: confident,
            range_m: p_e.norm(),
            q_diag: crate::estimator::StateVector::zeros(),
            p_manoeuvre: None,
            P_size_pos_m2: nalgebra::Matrix3::zeros(),
        }
    }

    fn hover() -> VehicleState {
        VehicleState {
            r_ned_m: Vector3::zeros(),
            v_ned_mps: Vector3::zeros(),
            q_nb: UnitQuaternion::identity(),
            w_b_radps: Vector3::zeros(),
        }
    }

    /// The closed-loop error rate the model predicts for a twist, with the true `V_q`.
    fn e_dot(est: &Estimate, twist: &Twist, v_q_e: &Vector3<f64>) -> Vector3<f64> {
        let L = interaction_matrix(est.x[0], est.x[1], est.x[2]);
        let mut rel = *twist;
        for j in 0..3 {
            rel[j] -= v_q_e[j];
        }
        L * rel
    }

    fn check_exact_rate(dofs: DofSet, angle_law: bool) {
        let mut rng = Rng(0x1234_5678_9abc_def1);
        // The feedback bound would (correctly) slow the error down at range: not here.
        let mut cfg = law_only(ControllerConfig { dofs, max_feedback_speed_mps: 1e9, ..ControllerConfig::default() });
        cfg.angle_law.enabled = angle_law;
        let ibvs = Ibvs::new(cfg, limits()).unwrap();
        let mut saw_angle_law = false;
        for _ in 0..200 {
            let z = rng.uniform(2.0, 20.0);
            let p = Vector3::new(rng.uniform(-0.7, 0.7) * z, rng.uniform(-0.5, 0.5) * z, z);
            let v_q = rng.vec3(4.0);
            let R_ne = Rotation3::from_scaled_axis(rng.vec3(3.0));
            let est = estimate(p, v_q, R_ne, true);
            let out = ibvs.command(&est, &hover());
            assert_eq!(out.fault, None);
            assert_eq!(out.rank, 3);
            assert_eq!(out.feedback_scale, 1.0);
            saw_angle_law |= out.angle_law_active && out.camera_twist[DOF_VX] != v_q.x;
            let want = -cfg.gain_lambda_per_s * out.error;
            let got = e_dot(&est, &out.camera_twist, &v_q);
            assert!((got - want).norm() < 1e-9 * (1.0 + want.norm()), "{dofs:?}: ė {got:?} vs −λe {want:?}");
            let mask = dofs.mask();
            for (j, keep) in mask.iter().enumerate().skip(3) {
                if !keep {
                    assert_eq!(out.camera_twist[j], 0.0, "{dofs:?}: DOF {j} commanded");
                }
            }
        }
        assert_eq!(saw_angle_law, angle_law);
    }

    #[test]
    fn multirotor_set_gives_the_designed_error_rate() {
        check_exact_rate(DofSet::Multirotor, true);
        check_exact_rate(DofSet::Multirotor, false);
    }

    #[test]
    fn paper_set_gives_the_designed_error_rate() {
        check_exact_rate(DofSet::Paper, true);
        check_exact_rate(DofSet::Paper, false);
    }

    #[test]
    fn paper_set_is_the_minimum_norm_relative_solution() {
        // The 3×5 solution δ = u − [V̂_q; 0] on D is the minimum-norm one: orthogonal to the
        // null space of L_D, i.e. in the row space: δ_D = L_Dᵀ y for some y.
        let ibvs = Ibvs::new(law_only(ControllerConfig { dofs: DofSet::Paper, ..ControllerConfig::default() }), limits()).unwrap();
        let p = Vector3::new(1.0, -0.5, 6.0);
        let v_q = Vector3::new(1.0, 0.2, -2.0);
        let est = estimate(p, v_q, Rotation3::identity(), true);
        let out = ibvs.command(&est, &hover());
        let L = interaction_matrix(est.x[0], est.x[1], est.x[2]);
        let cols = [DOF_VY, DOF_VZ, DOF_WX, DOF_WY, DOF_WZ];
        let L_D = SMatrix::<f64, 3, 5>::from_fn(|i, k| L[(i, cols[k])]);
        let delta = SVector::<f64, 5>::from_fn(|k, _| {
            let j = cols[k];
            out.camera_twist[j] - if j < 3 { v_q[j] } else { 0.0 }
        });
        let y = (L_D * L_D.transpose()).try_inverse().unwrap() * (L_D * delta);
        assert!((L_D.transpose() * y - delta).norm() < 1e-9, "δ not in the row space");
        // And the feed-forward passes through: at zero error with the angle law off, the
        // camera moves with the target and does not rotate.
        let mut cfg = law_only(ControllerConfig { dofs: DofSet::Paper, ..ControllerConfig::default() });
        cfg.angle_law.enabled = false;
        let est = estimate(Vector3::new(0.0, 0.0, 5.5), v_q, Rotation3::identity(), true);
        let out = Ibvs::new(cfg, limits()).unwrap().command(&est, &hover());
        assert!(out.error.norm() < 1e-12);
        assert!((out.camera_twist.fixed_rows::<3>(0) - v_q).norm() < 1e-12, "{:?}", out.camera_twist);
        assert!(out.camera_twist.fixed_rows::<3>(3).norm() < 1e-12);
    }

    #[test]
    fn rank_deficiency_gives_a_finite_reduced_command() {
        // Only ω_z in the set gives a rank-1 matrix at most; at x1 = x2 = 0 its column is zero.
        let L = interaction_matrix(0.0, 0.0, 0.2);
        let mask = [false, false, false, false, false, true];
        let sol = least_squares(&L, mask, &Vector3::new(1.0, 1.0, 1.0), 1e-6).unwrap();
        assert_eq!(sol.rank, 0);
        assert_eq!(sol.u, Twist::zeros());
        // v_z and the x3 row only: two DOFs that both move x3 and x1 proportionally.
        let L = interaction_matrix(0.3, 0.0, 0.2);
        let mask = [true, false, true, false, false, false];
        let sol = least_squares(&L, mask, &Vector3::new(1.0, -1.0, 1.0), 1e-6).unwrap();
        assert_eq!(sol.rank, 2);
        assert!(sol.u.iter().all(|v| v.is_finite()));
        assert_eq!(sol.u[1], 0.0);
    }

    #[test]
    fn level_frame_setpoint_is_rotated_velocity_and_omega_y() {
        // Level camera of a vehicle facing east: camera z = east, x = south, y = down.
        let R_ne = crate::geometry::R_nv(std::f64::consts::FRAC_PI_2, &crate::geometry::CameraMount::default());
        let est = estimate(Vector3::new(0.5, 0.2, 7.0), Vector3::new(1.0, 0.0, 2.0), R_ne, false);
        let out = Ibvs::new(ControllerConfig::default(), limits()).unwrap().command(&est, &hover());
        let v = out.camera_twist;
        assert!((out.setpoint.v_ned_mps - R_ne * Vector3::new(v[0], v[1], v[2])).norm() < 1e-12);
        assert!((out.setpoint.yaw_rate_radps - v[DOF_WY]).abs() < 1e-12);
        assert_eq!(out.unrealised_w_radps, 0.0);
        // Target right of centre → turn right (clockwise from above: positive yaw rate).
        assert!(out.setpoint.yaw_rate_radps > 0.0);
        // Target further than d_exp → move towards it (east).
        assert!(out.setpoint.v_ned_mps.y > 0.0);
    }

    #[test]
    fn bad_estimates_give_the_hold() {
        let ibvs = Ibvs::new(ControllerConfig::default(), limits()).unwrap();
        let good = estimate(Vector3::new(0.5, 0.2, 7.0), Vector3::new(1.0, 0.0, 2.0), Rotation3::identity(), true);
        let mut nan = good;
        nan.x[idx::X1] = f64::NAN;
        let mut inf_v = good;
        inf_v.v_q_e_mps.z = f64::INFINITY;
        let mut behind = good;
        behind.x[idx::X3] = -0.1;
        let mut far = good;
        far.x[idx::X3] = 1e-4;
        let mut bad_vehicle = hover();
        bad_vehicle.r_ned_m.x = f64::NAN;
        for (est, veh, fault) in [
            (nan, hover(), IbvsFault::NonFiniteInput),
            (inf_v, hover(), IbvsFault::NonFiniteInput),
            (good, bad_vehicle, IbvsFault::NonFiniteInput),
            (behind, hover(), IbvsFault::BadDepth),
            (far, hover(), IbvsFault::BadDepth),
        ] {
            let out = ibvs.command(&est, &veh);
            assert_eq!(out.fault, Some(fault));
            assert_eq!(out.setpoint, Setpoint::HOLD);
        }
        assert_eq!(ibvs.command(&good, &hover()).fault, None);
    }

    #[test]
    fn far_target_feedback_is_bounded_keeping_direction_and_feed_forward() {
        let mut cfg = law_only(ControllerConfig::default());
        cfg.angle_law.enabled = false;
        let ibvs = Ibvs::new(cfg, limits()).unwrap();
        let v_q = Vector3::new(1.5, 0.0, 2.0);
        let est = estimate(Vector3::new(3.0, 2.0, 30.0), v_q, Rotation3::identity(), true);
        let out = ibvs.command(&est, &hover());
        assert!(out.feedback_scale < 0.5, "{}", out.feedback_scale);
        let rel = out.camera_twist.fixed_rows::<3>(0) - v_q;
        assert!((rel.norm() - cfg.max_feedback_speed_mps).abs() < 1e-9, "{rel:?}");
        // With the angle law off `r` is zero, so the error still decays along −e.
        let got = e_dot(&est, &out.camera_twist, &v_q);
        let want = -cfg.gain_lambda_per_s * out.feedback_scale * out.error;
        assert!((got - want).norm() < 1e-9 * want.norm(), "{got:?} vs {want:?}");
    }

    #[test]
    fn angle_law_acts_only_on_a_confident_moving_target() {
        let ibvs = Ibvs::new(ControllerConfig::default(), limits()).unwrap();
        // Level camera facing east (R_nv for yaw 90°), target ahead moving north at 3 m/s:
        // the camera is west of it, on its left (ψ = −90°) — then rotate the target's
        // velocity so that ψ is off by 30°.
        let R_ne = crate::geometry::R_nv(std::f64::consts::FRAC_PI_2, &crate::geometry::CameraMount::default());
        let v_ned = crate::geometry::rot_z(30f64.to_radians()) * Vector3::new(3.0, 0.0, 0.0);
        let v_e = R_ne.inverse() * v_ned;
        let p = Vector3::new(0.0, 0.0, 5.5);
        let on = ibvs.command(&estimate(p, v_e, R_ne, true), &hover());
        assert!(on.angle_law_active);
        let psi = on.psi_rad.unwrap();
        assert!((psi - (-120f64).to_radians()).abs() < 1e-9, "{}", psi.to_degrees());
        // ψ − ψ_exp = −30°: move left (negative camera x) relative to the target.
        assert!(on.camera_twist[DOF_VX] - v_e.x < -0.5);
        let unsure = ibvs.command(&estimate(p, v_e, R_ne, false), &hover());
        assert!(!unsure.angle_law_active && unsure.psi_rad.is_some());
        assert_eq!(unsure.camera_twist[DOF_VX], v_e.x);
        let slow = ibvs.command(&estimate(p, v_e * 0.1, R_ne, true), &hover());
        assert!(!slow.angle_law_active && slow.psi_rad.is_none());
    }

    #[test]
    fn camera_frame_output_keeps_the_yaw_part_and_reports_the_rest() {
        // Real camera pitched down 20° on a vehicle rolled 5°, yawed 30°.
        let mount = crate::geometry::CameraMount::forward(-20f64.to_radians(), Vector3::zeros());
        let q_nb = UnitQuaternion::from_euler_angles(5f64.to_radians(), 0.0, 30f64.to_radians());
        let R_ne = q_nb.to_rotation_matrix() * mount.R_bc;
        let mut est = estimate(Vector3::new(0.4, -0.1, 8.0), Vector3::new(0.5, 0.0, 1.0), R_ne, true);
        est.frame = crate::geometry::Frame::Camera;
        for dofs in [DofSet::Multirotor, DofSet::Paper] {
            let out = Ibvs::new(ControllerConfig { dofs, ..ControllerConfig::default() }, limits()).unwrap().command(&est, &hover());
            let w_ned = R_ne * out.camera_twist.fixed_rows::<3>(3);
            assert!((out.setpoint.yaw_rate_radps - w_ned.z).abs() < 1e-12);
            assert!((out.unrealised_w_radps - w_ned.xy().norm()).abs() < 1e-12);
            // The tilted camera's ω_y is not pure yaw: part of the command is lost.
            assert!(out.unrealised_w_radps > 1e-3, "{dofs:?}");
            assert!((out.setpoint.v_ned_mps - R_ne * out.camera_twist.fixed_rows::<3>(0)).norm() < 1e-12);
        }
    }

    #[test]
    fn an_off_centre_target_is_centred_before_range_is_closed() {
        // WHY: after a re-engagement or a blackout the target can be far off the centre;
        // closing range then swings the vehicle at a target it is not looking at. GIVEN a
        // target too far (10 m for d_exp 5.5) at x1 = 0.4, 0.2 and 0.05 off the centre, WHEN
        // the law commands, THEN the centring proceeds at −λ e in every case while the range
        // error is driven at −λ g e3 with g = 0, 0.5, 1; and a target too close (4 m) is
        // opened from at the full gain however far off the centre it is.
        let mut cfg = ControllerConfig { max_feedback_speed_mps: 1e9, ..ControllerConfig::default() };
        cfg.angle_law.enabled = false;
        cfg.keep_out.enabled = false;
        let ibvs = Ibvs::new(cfg, limits()).unwrap();
        let lambda = cfg.gain_lambda_per_s;
        // The level camera of a vehicle facing north: ω_y is the yaw rate.
        let level_north = crate::geometry::R_nv(0.0, &crate::geometry::CameraMount::default());
        for (z_m, x1, want_gain) in [(10.0, 0.4, 0.0), (10.0, 0.2, 0.5), (10.0, 0.05, 1.0), (4.0, 0.4, 1.0)] {
            let est = estimate(Vector3::new(x1 * z_m, 0.0, z_m), Vector3::zeros(), level_north, true);
            let out = ibvs.command(&est, &hover());
            assert!((out.closing_gain - want_gain).abs() < 1e-12, "z {z_m} x1 {x1}: gain {}", out.closing_gain);
            let got = e_dot(&est, &out.camera_twist, &Vector3::zeros());
            let e = out.error;
            let want = -lambda * Vector3::new(e.x, e.y, want_gain * e.z);
            assert!((got - want).norm() < 1e-9, "z {z_m} x1 {x1}: ė {got:?} vs {want:?}");
            // Centring always proceeds: the vehicle turns towards the target (right, +yaw).
            assert!(out.setpoint.yaw_rate_radps > 0.0, "z {z_m} x1 {x1}");
        }
    }

    #[test]
    fn the_stand_off_grows_with_the_position_uncertainty_up_to_twice_d_exp() {
        let c = Ibvs::new(ControllerConfig::default(), limits()).unwrap();
        let d_exp = c.config().d_exp_m;
        let mut est = estimate(Vector3::new(0.0, 0.0, d_exp), Vector3::zeros(), Rotation3::identity(), true);
        // Known to a millimetre: d_exp.
        assert!((c.desired_distance_m(&est) - d_exp).abs() < 1e-2);
        // σ 2 m along one horizontal axis, 1 m along the other, correlated: the larger
        // eigenvalue's σ, times `standoff_sigmas`.
        let (p, q) = (idx::POS, idx::POS + 1);
        est.P[(p, p)] = 4.0;
        est.P[(q, q)] = 4.0;
        est.P[(p, q)] = 2.0;
        est.P[(q, p)] = 2.0;
        let expected = d_exp + c.config().standoff_sigmas * 6.0_f64.sqrt();
        assert!((c.desired_distance_m(&est) - expected).abs() < 1e-9, "{} vs {expected}", c.desired_distance_m(&est));
        // A lost position: at most twice d_exp; off: d_exp.
        est.P[(p, p)] = 1e6;
        assert_eq!(c.desired_distance_m(&est), 2.0 * d_exp);
        let off = Ibvs::new(ControllerConfig { standoff_sigmas: 0.0, ..ControllerConfig::default() }, limits()).unwrap();
        assert_eq!(off.desired_distance_m(&est), d_exp);
    }

    #[test]
    fn feed_forward_modes() {
        let v_q = Vector3::new(0.0, 0.0, 3.0);
        let at_goal = |confident| estimate(Vector3::new(0.0, 0.0, 5.5), v_q, Rotation3::identity(), confident);
        let fwd = |ff, confident| {
            let mut cfg = law_only(ControllerConfig { feed_forward: ff, ..ControllerConfig::default() });
            cfg.angle_law.enabled = false;
            Ibvs::new(cfg, limits()).unwrap().command(&at_goal(confident), &hover()).camera_twist[DOF_VZ]
        };
        assert!((fwd(FeedForward::Always, false) - 3.0).abs() < 1e-12);
        assert!((fwd(FeedForward::Confident, true) - 3.0).abs() < 1e-12);
        assert!(fwd(FeedForward::Confident, false).abs() < 1e-12);
        assert!(fwd(FeedForward::Off, true).abs() < 1e-12);
    }
}
