//! Configuration of the controller (`[controller]`) and of the safety envelope (`[envelope]`).
//!
//! Owns: the tunables of the IBVS law, the viewing-angle law and the limits, their defaults
//! (with units in the names) and their validation. Must never: read files, or hold defaults of
//! other modules.

use serde::{Deserialize, Serialize};

use crate::config::{ConfigError, ConfigErrors, Validate};

/// Which camera degrees of freedom the least-squares solve may command. The camera's `v_x`
/// is never in the solve: the viewing-angle law sets it. A DOF outside the set is never
/// commanded (its camera velocity is zero).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum DofSet {
    /// `v_y, v_z, ω_y`: vertical, forward and yaw in the level camera — what a multirotor
    /// with a fixed camera realises (3×3, exact where non-singular).
    #[default]
    Multirotor,
    /// `v_y, v_z, ω_x, ω_y, ω_z`: the paper's 3×5 minimum-norm law, for a free camera or a
    /// 3-axis gimbal. A multirotor realises only the yaw part of the angular velocity.
    Paper,
}

/// The camera twist components, in the order of the interaction matrix's columns.
pub const DOF_VX: usize = 0;
pub const DOF_VY: usize = 1;
pub const DOF_VZ: usize = 2;
pub const DOF_WX: usize = 3;
pub const DOF_WY: usize = 4;
pub const DOF_WZ: usize = 5;

impl DofSet {
    /// Which of the six twist components `[v_x, v_y, v_z, ω_x, ω_y, ω_z]` are solved for.
    pub fn mask(self) -> [bool; 6] {
        match self {
            DofSet::Multirotor => [false, true, true, false, true, false],
            DofSet::Paper => [false, true, true, true, true, true],
        }
    }
}

/// When the estimated target velocity is used as feed-forward.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum FeedForward {
    /// Always (the paper). The estimator starts with `v_q = 0`, so an early estimate adds
    /// little; the envelope bounds whatever it adds.
    #[default]
    Always,
    /// Only when the estimate says its velocity is confident.
    Confident,
    /// Never: plain IBVS (for comparison).
    Off,
}

/// Which side of the target the camera is held on (relative to the target's heading).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Side {
    /// The target's left (the paper): `ψ_exp = −90°`.
    #[default]
    Left,
    /// The target's right: `ψ_exp = +90°`.
    Right,
    /// Behind the target: `ψ_exp = 180°`.
    Behind,
}

impl Side {
    /// `ψ_exp` (rad) in the convention of `angle::viewing_angle_rad`.
    pub fn psi_exp_rad(self) -> f64 {
        use std::f64::consts::{FRAC_PI_2, PI};
        match self {
            Side::Left => -FRAC_PI_2,
            Side::Right => FRAC_PI_2,
            Side::Behind => PI,
        }
    }
}

/// The viewing-angle law for the camera's `v_x` (paper eq. `vcx`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AngleLawConfig {
    /// Whether the law acts at all (off: `v_x` is the feed-forward only).
    pub enabled: bool,
    /// Side of the target to hold the camera on.
    pub side: Side,
    /// Gain k (m/s per rad of viewing-angle error). Default 1.3: what a prototype flew well
    /// with on estimated (noisy) headings; the paper's own form `w_im d_exp / (FOV_u f_x)`
    /// gives 6.6 for its camera at 5.5 m (see `angle::paper_gain_mps_per_rad`), a ψ time
    /// constant `d/k` of 0.8 s against 4.2 s.
    pub gain_mps_per_rad: f64,
    /// Bound on the law's contribution to `v_x` (m/s). Default 2.0.
    pub max_mps: f64,
    /// The heading is undefined for a stopped target: below this horizontal speed (m/s) the
    /// law does not act and ψ is not reported. Default 0.5.
    pub min_target_speed_mps: f64,
}

impl Default for AngleLawConfig {
    fn default() -> Self {
        Self { enabled: true, side: Side::Left, gain_mps_per_rad: 1.3, max_mps: 2.0, min_target_speed_mps: 0.5 }
    }
}

impl Validate for AngleLawConfig {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        errors.check(ConfigError::positive(key, "gain_mps_per_rad", self.gain_mps_per_rad));
        errors.check(ConfigError::positive(key, "max_mps", self.max_mps));
        errors.check(ConfigError::positive(key, "min_target_speed_mps", self.min_target_speed_mps));
    }
}

/// The keep-out around the target (`keep_out`; docs/controller.md, "The keep-out"): the
/// commanded closing speed along the line of sight is at most what the vehicle can still
/// stop from before the keep-out radius, judged on a conservative range and closing speed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct KeepOutConfig {
    /// Whether the keep-out acts (off: the law as before, for the ablation).
    pub enabled: bool,
    /// The keep-out radius as a fraction of d_exp. Default 0.5: the envelope's min-range
    /// target, "never a near pass" (issue 9).
    pub fraction_of_d_exp: f64,
    /// The vehicle's velocity response time constant the stopping distance assumes (s): the
    /// range lost while the velocity follows a new setpoint is this × the closing speed.
    /// Default 0.5: a multirotor's velocity loop (~0.3 s) plus its attitude lag and the
    /// setpoint's own delay, rounded up; a slower vehicle is slower to stop.
    pub response_time_s: f64,
    /// Standard deviations of the estimated range held against the margin: an uncertain
    /// range counts as closer. Default 1.
    pub range_sigmas: f64,
    /// Standard deviations of the estimated closing speed (from the target velocity's
    /// covariance) added to it: an uncertain closing speed counts as faster. Default 1.
    pub closing_sigmas: f64,
}

impl Default for KeepOutConfig {
    fn default() -> Self {
        Self { enabled: true, fraction_of_d_exp: 0.5, response_time_s: 0.5, range_sigmas: 1.0, closing_sigmas: 1.0 }
    }
}

impl Validate for KeepOutConfig {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        errors.check(ConfigError::in_range(key, "fraction_of_d_exp", self.fraction_of_d_exp, 0.0, 1.0));
        errors.check(ConfigError::positive(key, "response_time_s", self.response_time_s));
        errors.check(ConfigError::in_range(key, "range_sigmas", self.range_sigmas, 0.0, 10.0));
        errors.check(ConfigError::in_range(key, "closing_sigmas", self.closing_sigmas, 0.0, 10.0));
    }
}

/// The centring gate on closing range (`ibvs`; docs/controller.md): the gain on a range
/// error that asks to close (target too far) is scaled down while the target is off the
/// image centre, so that after a re-engagement or a blackout the vehicle first turns the
/// target back to the centre (aiming at the prediction) and only then closes. Opening range
/// (target too close) is never gated.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ClosingGateConfig {
    /// Whether the gate acts.
    pub enabled: bool,
    /// Image-plane error `|(x1, x2) − (x1*, x2*)|` (normalised coordinates) up to which
    /// range closes at the full gain. Default 0.1 (5.7° off the aim point), beyond what
    /// steady tracking leaves.
    pub full_gain_below: f64,
    /// Image-plane error from which range is not closed at all (the gain falls linearly in
    /// between). Default 0.3 (16.7°): a target that far off is where a re-engagement or a
    /// blackout left it, not where tracking holds it.
    pub zero_gain_above: f64,
}

impl Default for ClosingGateConfig {
    fn default() -> Self {
        Self { enabled: true, full_gain_below: 0.1, zero_gain_above: 0.3 }
    }
}

impl Validate for ClosingGateConfig {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        errors.check(ConfigError::positive(key, "full_gain_below", self.full_gain_below));
        errors.check(ConfigError::finite(key, "zero_gain_above", self.zero_gain_above));
        if self.zero_gain_above <= self.full_gain_below {
            errors.push(ConfigError::new(
                ConfigError::key(key, "zero_gain_above"),
                format!("must be above full_gain_below ({}), got {}", self.full_gain_below, self.zero_gain_above),
            ));
        }
    }
}

/// The IBVS law (DESIGN.md, "Controller").
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControllerConfig {
    /// Convergence rate λ of the feature error, `ė = −λ e` (1/s). Default 1.0: a 1 s time
    /// constant, a few times slower than a multirotor's velocity response (~0.3 s).
    pub gain_lambda_per_s: f64,
    /// Desired `x1*` (normalised image coordinate, 0 = image centre). Default 0.
    pub x1_star: f64,
    /// Desired `x2*` (normalised image coordinate, 0 = image centre). Default 0.
    pub x2_star: f64,
    /// Expected distance to the target d_exp (m); `x3* = 1/d_exp`. Default 5.5 (the paper).
    pub d_exp_m: f64,
    /// Degrees of freedom of the solve. Default `multirotor`.
    pub dofs: DofSet,
    /// When to use the estimated target velocity as feed-forward. Default `always`.
    pub feed_forward: FeedForward,
    /// Bound on the feedback's linear speed relative to the target (m/s). Beyond it the
    /// whole feedback twist is scaled down, which keeps the feature moving straight towards
    /// `s*` (only slower) and leaves the feed-forward and the angle law intact — unlike the
    /// envelope's speed limit, which scales everything. Needed because the `1/Z` feature asks
    /// for a closing speed of about `λ (Z − d_exp) Z / d_exp`: 8 m/s at 10 m, 53 m/s at 20 m.
    /// Default 5.
    pub max_feedback_speed_mps: f64,
    /// Singular values of the solve below this fraction of the largest are treated as zero
    /// (rank deficiency). Default 1e-6: only true singularities; at 100 m range the depth
    /// direction's singular value is still ~1e-4 of the largest.
    pub rank_tol_rel: f64,
    /// The viewing-angle law.
    pub angle_law: AngleLawConfig,
    /// The keep-out around the target.
    pub keep_out: KeepOutConfig,
    /// The centring gate on closing range.
    pub closing_gate: ClosingGateConfig,
    /// The stand-off grows with how badly the target's position is known: the desired
    /// distance is `d_exp + standoff_sigmas · σ_h` (at most `2 d_exp`), σ_h the larger
    /// standard deviation of the estimated horizontal position (m). While boxes come σ_h is
    /// centimetres; through a blackout it grows with the prediction's, and the vehicle stands
    /// back as far as the target could have gone towards it, which also keeps the region it
    /// could be in inside the image. 0: the paper's fixed `d_exp`.
    pub standoff_sigmas: f64,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        Self {
            gain_lambda_per_s: 1.0,
            x1_star: 0.0,
            x2_star: 0.0,
            d_exp_m: 5.5,
            dofs: DofSet::Multirotor,
            feed_forward: FeedForward::Always,
            max_feedback_speed_mps: 5.0,
            rank_tol_rel: 1e-6,
            angle_law: AngleLawConfig::default(),
            keep_out: KeepOutConfig::default(),
            closing_gate: ClosingGateConfig::default(),
            standoff_sigmas: 1.0,
        }
    }
}

impl Validate for ControllerConfig {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        errors.check(ConfigError::positive(key, "gain_lambda_per_s", self.gain_lambda_per_s));
        // |x*| ≤ 2 is a 63° half-angle off the optical axis: beyond any sane camera.
        errors.check(ConfigError::in_range(key, "x1_star", self.x1_star, -2.0, 2.0));
        errors.check(ConfigError::in_range(key, "x2_star", self.x2_star, -2.0, 2.0));
        errors.check(ConfigError::positive(key, "d_exp_m", self.d_exp_m));
        errors.check(ConfigError::positive(key, "max_feedback_speed_mps", self.max_feedback_speed_mps));
        errors.check(ConfigError::in_range(key, "rank_tol_rel", self.rank_tol_rel, 1e-15, 0.1));
        self.angle_law.check(&ConfigError::key(key, "angle_law"), errors);
        self.keep_out.check(&ConfigError::key(key, "keep_out"), errors);
        self.closing_gate.check(&ConfigError::key(key, "closing_gate"), errors);
        errors.check(ConfigError::in_range(key, "standoff_sigmas", self.standoff_sigmas, 0.0, 10.0));
    }
}

/// The safety envelope every setpoint passes through.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvelopeConfig {
    /// Maximum horizontal speed (m/s). Default 8: a 4 m/s target plus the angle law's 2 m/s
    /// plus margin to catch up.
    pub max_horizontal_speed_mps: f64,
    /// Maximum climb speed (m/s). Default 2.
    pub max_climb_speed_mps: f64,
    /// Maximum descent speed (m/s). Default 1 (descending into one's own downwash is slower
    /// to recover from than climbing).
    pub max_descent_speed_mps: f64,
    /// Maximum yaw rate (rad/s). Default 1.0 (57°/s).
    pub max_yaw_rate_radps: f64,
    /// Maximum change of the commanded velocity, as an acceleration (m/s², on the 3-D
    /// vector). Default 3 (about 17° of tilt).
    pub max_accel_mps2: f64,
    /// Maximum change of the commanded yaw rate (rad/s²). Default 3.
    pub max_yaw_accel_radps2: f64,
    /// Minimum altitude above home (m): no descent below it, climb back if below. Default 0.5,
    /// so that the paper's scenario (1 m above a car) flies; raise it for real flights.
    pub min_altitude_m: f64,
    /// Maximum altitude above home (m). Default 120.
    pub max_altitude_m: f64,
    /// Maximum horizontal distance from home (m): no command that increases the distance
    /// beyond it; outside it only inward motion is commanded. Default 200.
    pub max_distance_from_home_m: f64,
    /// How hard the floor, ceiling and fence push back (1/s): the allowed speed towards a
    /// boundary is `min(k·margin, sqrt(2·a_max·margin))`, and beyond it the vehicle is sent
    /// back at `k·excess`. Default 1.
    pub boundary_gain_per_s: f64,
    /// A `dt` larger than this (s) is treated as this for the slew (the first call, a gap).
    /// Default 0.5.
    pub max_dt_s: f64,
}

impl Default for EnvelopeConfig {
    fn default() -> Self {
        Self {
            max_horizontal_speed_mps: 8.0,
            max_climb_speed_mps: 2.0,
            max_descent_speed_mps: 1.0,
            max_yaw_rate_radps: 1.0,
            max_accel_mps2: 3.0,
            max_yaw_accel_radps2: 3.0,
            min_altitude_m: 0.5,
            max_altitude_m: 120.0,
            max_distance_from_home_m: 200.0,
            boundary_gain_per_s: 1.0,
            max_dt_s: 0.5,
        }
    }
}

impl Validate for EnvelopeConfig {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        errors.check(ConfigError::positive(key, "max_horizontal_speed_mps", self.max_horizontal_speed_mps));
        errors.check(ConfigError::positive(key, "max_climb_speed_mps", self.max_climb_speed_mps));
        errors.check(ConfigError::positive(key, "max_descent_speed_mps", self.max_descent_speed_mps));
        errors.check(ConfigError::positive(key, "max_yaw_rate_radps", self.max_yaw_rate_radps));
        errors.check(ConfigError::positive(key, "max_accel_mps2", self.max_accel_mps2));
        errors.check(ConfigError::positive(key, "max_yaw_accel_radps2", self.max_yaw_accel_radps2));
        errors.check(ConfigError::finite(key, "min_altitude_m", self.min_altitude_m));
        errors.check(ConfigError::finite(key, "max_altitude_m", self.max_altitude_m));
        if self.max_altitude_m <= self.min_altitude_m {
            errors.push(ConfigError::new(
                ConfigError::key(key, "max_altitude_m"),
                format!("must be above min_altitude_m ({}), got {}", self.min_altitude_m, self.max_altitude_m),
            ));
        }
        errors.check(ConfigError::positive(key, "max_distance_from_home_m", self.max_distance_from_home_m));
        errors.check(ConfigError::positive(key, "boundary_gain_per_s", self.boundary_gain_per_s));
        errors.check(ConfigError::positive(key, "max_dt_s", self.max_dt_s));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::parse_toml;

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Doc {
        controller: ControllerConfig,
        envelope: EnvelopeConfig,
    }
    impl Validate for Doc {
        fn check(&self, _key: &str, errors: &mut ConfigErrors) {
            self.controller.check("controller", errors);
            self.envelope.check("envelope", errors);
        }
    }

    #[test]
    fn defaults_validate_and_partial_sections_fill_in() {
        ControllerConfig::default().validate("controller").unwrap();
        EnvelopeConfig::default().validate("envelope").unwrap();
        let d: Doc = parse_toml(
            "[controller]\ndofs = \"paper\"\n[controller.angle_law]\nside = \"right\"\n[envelope]\nmax_yaw_rate_radps = 0.5\n",
            "test",
        )
        .unwrap();
        assert_eq!(d.controller.dofs, DofSet::Paper);
        assert_eq!(d.controller.angle_law.side, Side::Right);
        assert_eq!(d.controller.angle_law.gain_mps_per_rad, AngleLawConfig::default().gain_mps_per_rad);
        assert_eq!(d.envelope.max_yaw_rate_radps, 0.5);
        assert_eq!(d.envelope.max_accel_mps2, EnvelopeConfig::default().max_accel_mps2);
    }

    #[test]
    fn bad_values_name_their_key() {
        let cases = [
            ("[controller]\ngain_lambda_per_s = -1.0\n[envelope]\n", "controller.gain_lambda_per_s"),
            ("[controller]\nd_exp_m = 0.0\n[envelope]\n", "controller.d_exp_m"),
            ("[controller.angle_law]\nmax_mps = nan\n[envelope]\n", "controller.angle_law.max_mps"),
            ("[controller]\ndofs = \"gimbal\"\n[envelope]\n", "controller.dofs"),
            ("[controller]\nlambda = 1.0\n[envelope]\n", "controller.lambda"),
            ("[controller]\n[envelope]\nmax_accel_mps2 = 0.0\n", "envelope.max_accel_mps2"),
            ("[controller.keep_out]\nresponse_time_s = 0.0\n[envelope]\n", "controller.keep_out.response_time_s"),
            ("[controller.closing_gate]\nzero_gain_above = 0.05\n[envelope]\n", "controller.closing_gate.zero_gain_above"),
            ("[controller]\n[envelope]\nmin_altitude_m = 200.0\n", "envelope.max_altitude_m"),
        ];
        for (text, key) in cases {
            let e = parse_toml::<Doc>(text, "test").unwrap_err();
            assert_eq!(e.keys(), [key], "{text}: {e}");
        }
    }
}
