//! The target's size, estimated online from the ground it stands on.
//!
//! Owns: the scale `k` of the target's size relative to the configured one (length, width
//! and height together) and its uncertainty. Must never: change faster than
//! `max_step_rel` per sample, leave `[1/max_scale, max_scale]`, or act without a ground
//! height (no home position: the configured size stays).
//!
//! # Why it works
//! One box cannot tell a big car far away from a small one near: the image of the scene
//! scaled about the camera by any factor is the same. The filter, told a size `1/k` of the
//! truth, converges to exactly that scaled scene — except that the scaled target no longer
//! stands on the ground. Its bottom (the state's centre plus half the height in use) lies
//! `(g − z_c)/k` below the camera instead of `g − z_c`, where `g − z_c` is the camera's
//! height above the ground (NED down, from the home position: flat ground is assumed). So
//! one sample of the remaining scale error is
//!
//! `y = ln[(g − z_c) / (ẑ_q + H/2 − z_c)]`,
//!
//! whatever the camera's tilt and the target's heading, with variance
//! `P_zz / (ẑ_q + H/2 − z_c)² + (σ_terrain / (g − z_c))²` (the filter's vertical
//! uncertainty, and ground that is not flat). A scalar Kalman filter on `ln k` takes the
//! samples; a rescaled size then makes the paper's area channel give the right range.
//!
//! Where it is informative (the documented threshold): the camera at least
//! `min_height_m` above the ground, and the filter's bottom at least a tenth of that below
//! the camera. A camera at the target's height sees the ground edge-on: nothing is learned
//! and the configured size stays. Where the area channel and the ground disagree for a
//! reason other than size (the box model seen from far above), the same correction takes
//! the range to the ground's: `k` is then an effective size, and the range is what flies.

use serde::{Deserialize, Serialize};

use crate::config::{ConfigError, ConfigErrors, Validate};

/// `[estimator.size]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SizeConfig {
    pub enabled: bool,
    /// Standard deviation of the ground's height under the target relative to home (m).
    pub terrain_std_m: f64,
    /// Least camera height above the ground for a sample (m).
    pub min_height_m: f64,
    /// Least time between samples (s): the filter's state is smooth, so samples close in
    /// time are one sample, and the area channel needs a few boxes to follow a new size.
    pub sample_interval_s: f64,
    /// Largest change of `k` per sample (relative).
    pub max_step_rel: f64,
    /// Standard deviation of the configured size (relative): the prior of `ln k`.
    pub prior_std_rel: f64,
    /// `k` stays within `[1/max_scale, max_scale]`.
    pub max_scale: f64,
    /// Least standard deviation of `ln k` kept (relative): the samples are not independent
    /// (the filter's state is smooth, the ground the same), so the filter on `ln k` must not
    /// believe it knows the size better than this, or it stops following.
    pub min_std_rel: f64,
    /// Fuse the ground as a pseudo-measurement inside the UKF (`tracker`, the ground row):
    /// the bottom edge of each fused box, intersected with the ground, is the forward
    /// distance of the box model's lowest corner. Needs the box model and a ground height,
    /// and is fused only where the footprint's unknown heading moves that corner by at most
    /// the row's own noise (`TargetConfig::corner_offset_spread_m` against the terrain's and
    /// the bottom edge's σ): a pedestrian's, or any target far enough away; a car's near
    /// one is not.
    pub ground_fuse: bool,
    /// The documented threshold: the ground row is fused only where its standard deviation
    /// (terrain, the bottom edge's pixel noise, the size's and heading's uncertainty in the
    /// corner's offset from the centre) is at most this fraction of the forward distance
    /// it measures, the camera at least `min_height_m` above the ground, and the bottom
    /// edge clear of the image's edge.
    pub ground_max_std_rel: f64,
    /// Take the size from the ground row directly (`TargetEstimator::update_size`): each
    /// fused box whose ground row passes the threshold gives a sample of `ln k` that does
    /// not depend on the filter's range (the size that makes the box's area agree with the
    /// range the bottom edge gives), so it may be fast.
    pub ground_direct: bool,
    /// The direct sample's threshold: the filter's ray to the target's centre at least this
    /// far below the horizon (deg). The sample reads the size from where the centre stands
    /// between the camera and the ground; with the centre at the camera's height it rests
    /// on the filter's vertical estimate alone, which follows the camera's climbs (measured
    /// at ×1.3 on the 1-m camera: k ran to 1.6 within 1.3 s and the car was lost). The
    /// angle is the same in every scaled scene, so it does not depend on the size in use.
    pub direct_min_depression_deg: f64,
    /// Largest change of `k` per second from the direct samples (relative).
    pub ground_max_rate_rel_per_s: f64,
}

impl Default for SizeConfig {
    fn default() -> Self {
        Self { enabled: true, terrain_std_m: 0.1, min_height_m: 0.5, sample_interval_s: 0.5, max_step_rel: 0.05, prior_std_rel: 0.3, max_scale: 2.0, min_std_rel: 0.02, ground_fuse: true, ground_max_std_rel: 0.15, ground_direct: true, direct_min_depression_deg: 2.0, ground_max_rate_rel_per_s: 0.5 }
    }
}

impl Validate for SizeConfig {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        errors.check(ConfigError::non_negative(key, "terrain_std_m", self.terrain_std_m));
        errors.check(ConfigError::positive(key, "min_height_m", self.min_height_m));
        errors.check(ConfigError::non_negative(key, "sample_interval_s", self.sample_interval_s));
        errors.check(ConfigError::in_range(key, "max_step_rel", self.max_step_rel, 1e-6, 1.0));
        errors.check(ConfigError::in_range(key, "prior_std_rel", self.prior_std_rel, 1e-6, 10.0));
        errors.check(ConfigError::in_range(key, "max_scale", self.max_scale, 1.0, 100.0));
        errors.check(ConfigError::in_range(key, "min_std_rel", self.min_std_rel, 0.0, self.prior_std_rel));
        errors.check(ConfigError::in_range(key, "ground_max_std_rel", self.ground_max_std_rel, 1e-6, 10.0));
        errors.check(ConfigError::in_range(key, "direct_min_depression_deg", self.direct_min_depression_deg, 0.0, 90.0));
        errors.check(ConfigError::in_range(key, "ground_max_rate_rel_per_s", self.ground_max_rate_rel_per_s, 1e-6, 100.0));
    }
}

/// What one sample needs, all NED down (m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroundView {
    /// The ground's down coordinate (home's).
    pub ground_d_m: f64,
    /// The camera's.
    pub camera_d_m: f64,
    /// The filter's target centre and its variance (m²).
    pub target_d_m: f64,
    pub target_d_var_m2: f64,
    /// The target height in use (m).
    pub height_m: f64,
}

/// The online size scale.
#[derive(Debug, Clone, Copy)]
pub struct SizeScale {
    cfg: SizeConfig,
    ln_k: f64,
    var: f64,
    t_last_s: Option<f64>,
    samples: u64,
}

impl SizeScale {
    pub fn new(cfg: SizeConfig) -> Self {
        Self { cfg, ln_k: 0.0, var: cfg.prior_std_rel * cfg.prior_std_rel, t_last_s: None, samples: 0 }
    }

    /// The scale of the configured size in use.
    pub fn scale(&self) -> f64 {
        self.ln_k.exp()
    }

    /// Standard deviation of `ln k` (relative size).
    pub fn std_rel(&self) -> f64 {
        self.var.sqrt()
    }

    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// The sample `(y, var_y)` a view gives, if the geometry is informative.
    pub fn sample(&self, g: &GroundView) -> Option<(f64, f64)> {
        let height_m = g.ground_d_m - g.camera_d_m;
        let bottom_m = g.target_d_m + 0.5 * g.height_m - g.camera_d_m;
        let finite = [height_m, bottom_m, g.target_d_var_m2].iter().all(|v| v.is_finite());
        if !(finite && height_m >= self.cfg.min_height_m && bottom_m >= 0.1 * height_m && g.target_d_var_m2 >= 0.0) {
            return None;
        }
        let y = (height_m / bottom_m).ln();
        let var_y = g.target_d_var_m2 / (bottom_m * bottom_m) + (self.cfg.terrain_std_m / height_m).powi(2);
        Some((y, var_y))
    }

    /// Takes in a direct sample `y` of `ln k` itself (not of the remaining error) with
    /// variance `var_y`, `dt_s` after the previous box: a Kalman step on `ln k`, its change
    /// at most `ground_max_rate_rel_per_s × dt_s`.
    pub fn update_direct(&mut self, t_s: f64, dt_s: f64, y: f64, var_y: f64) {
        if !self.cfg.enabled || !(y.is_finite() && var_y.is_finite() && var_y >= 0.0 && dt_s >= 0.0) {
            return;
        }
        self.t_last_s = Some(t_s);
        // The samples are not independent from box to box (the heading's and the box
        // model's errors last): their information is counted as one sample per
        // `sample_interval_s`, whatever the frame rate.
        let var_y = var_y * (self.cfg.sample_interval_s / dt_s.max(1e-3)).max(1.0);
        let gain = self.var / (self.var + var_y.max(1e-12));
        let step_max = (self.cfg.ground_max_rate_rel_per_s * dt_s.min(1.0)).ln_1p();
        let bound = self.cfg.max_scale.ln();
        self.ln_k = (self.ln_k + (gain * (y - self.ln_k)).clamp(-step_max, step_max)).clamp(-bound, bound);
        self.var = (self.var * (1.0 - gain)).max(self.cfg.min_std_rel * self.cfg.min_std_rel);
        self.samples += 1;
    }

    /// Takes in the view at `t_s` (after a fused box), at most once per `sample_interval_s`.
    pub fn update(&mut self, t_s: f64, g: &GroundView) {
        if !self.cfg.enabled || self.t_last_s.is_some_and(|t| t_s - t < self.cfg.sample_interval_s) {
            return;
        }
        let Some((y, var_y)) = self.sample(g) else { return };
        self.t_last_s = Some(t_s);
        let gain = self.var / (self.var + var_y.max(1e-12));
        let step_max = self.cfg.max_step_rel.ln_1p();
        let bound = self.cfg.max_scale.ln();
        self.ln_k = (self.ln_k + (gain * y).clamp(-step_max, step_max)).clamp(-bound, bound);
        self.var = (self.var * (1.0 - gain)).max(self.cfg.min_std_rel * self.cfg.min_std_rel);
        self.samples += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A camera `h` m above flat ground sees a target `k` times the configured size; the
    /// filter (told the configured size) converges to the scaled scene, as the module doc
    /// says: every length from the camera divided by the remaining scale error.
    fn view(k_true: f64, k_used: f64, h: f64, var: f64) -> GroundView {
        let (g, z_c, height) = (0.0, -h, 1.5);
        let true_centre = g - 0.5 * k_true * height;
        let r = k_true / k_used;
        GroundView { ground_d_m: g, camera_d_m: z_c, target_d_m: z_c + (true_centre - z_c) / r, target_d_var_m2: var, height_m: k_used * height }
    }

    #[test]
    fn the_sample_is_the_remaining_scale_error_for_any_height() {
        let s = SizeScale::new(SizeConfig::default());
        for (k, h) in [(0.7, 1.0), (1.3, 1.0), (0.7, 20.0), (1.0, 6.0)] {
            let (y, _) = s.sample(&view(k, 1.0, h, 0.0)).unwrap();
            assert!((y - k.ln()).abs() < 1e-12, "k {k} h {h}: {y}");
        }
    }

    #[test]
    fn converges_to_the_true_size_and_stops_there() {
        for k_true in [0.7, 1.3] {
            let mut s = SizeScale::new(SizeConfig::default());
            for i in 0..60 {
                s.update(i as f64 * 0.5, &view(k_true, s.scale(), 1.0, 1e-4));
            }
            assert!((s.scale() / k_true - 1.0).abs() < 0.01, "{k_true}: {}", s.scale());
        }
    }

    #[test]
    fn an_uninformative_view_changes_nothing() {
        let mut s = SizeScale::new(SizeConfig::default());
        // The camera at ground level, the filter's bottom above the camera, no ground.
        for v in [view(0.7, 1.0, 0.2, 1e-4), GroundView { target_d_m: -5.0, ..view(0.7, 1.0, 1.0, 1e-4) }, GroundView { ground_d_m: f64::NAN, ..view(0.7, 1.0, 1.0, 1e-4) }] {
            s.update(0.0, &v);
        }
        assert_eq!((s.scale(), s.samples()), (1.0, 0));
        let mut off = SizeScale::new(SizeConfig { enabled: false, ..SizeConfig::default() });
        off.update(0.0, &view(0.7, 1.0, 1.0, 1e-4));
        assert_eq!(off.scale(), 1.0);
    }

    #[test]
    fn steps_are_bounded_and_so_is_the_scale() {
        let mut s = SizeScale::new(SizeConfig::default());
        s.update(0.0, &view(0.3, 1.0, 1.0, 1e-4));
        assert!((s.scale() - 1.0 / 1.05).abs() < 1e-12, "{}", s.scale());
        for i in 1..200 {
            s.update(i as f64, &view(0.3, s.scale(), 1.0, 1e-4));
        }
        assert!((s.scale() - 0.5).abs() < 1e-12, "{}", s.scale());
    }
}
