//! Scenario files: everything a simulated run needs, from one TOML document.
//!
//! Owns: the scenario's schema, its validation and the built-in scenarios (embedded, so
//! `boxtrack sim` works from any directory). Must never: run anything, or hold defaults of
//! the estimator or controller (an `[estimator]`, `[controller]` or `[envelope]` table in a
//! scenario is handed to those modules' own config types).
//!
//! Every table rejects unknown keys, and every error names the full key
//! (`detector.edge_noise_px`, `target.segments[2].duration_s`).

use serde::{Deserialize, Serialize};

use crate::camera::Intrinsics;
use crate::config::{parse_toml, ConfigError, ConfigErrors, Validate};
use crate::controller::{ControllerConfig, EnvelopeConfig};
use crate::estimator::EstimatorConfig;
use crate::sim::trajectory::{Segment, TargetState, Trajectory};
use crate::sim::vehicle::VehicleConfig;
use crate::sim::world::{BoxSize, DetectorConfig};

/// The built-in scenarios, by name.
pub const BUILTIN: &[(&str, &str)] = &[
    ("paper", include_str!("../../configs/scenarios/paper.toml")),
    ("figure8", include_str!("../../configs/scenarios/figure8.toml")),
    ("stop-and-go", include_str!("../../configs/scenarios/stop-and-go.toml")),
    ("occlusions", include_str!("../../configs/scenarios/occlusions.toml")),
    ("sprint", include_str!("../../configs/scenarios/sprint.toml")),
    ("u-turn", include_str!("../../configs/scenarios/u-turn.toml")),
    ("slalom", include_str!("../../configs/scenarios/slalom.toml")),
    ("brake", include_str!("../../configs/scenarios/brake.toml")),
    ("head-on", include_str!("../../configs/scenarios/head-on.toml")),
    ("pedestrian", include_str!("../../configs/scenarios/pedestrian.toml")),
];

/// Loop rates (`[rates]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Rates {
    /// Camera frame rate (Hz): one detector result per frame.
    pub camera_hz: f64,
    /// Control rate (Hz), an integer multiple of the camera rate; the ticks between frames
    /// run the estimator on prediction only.
    pub control_hz: f64,
    /// Physics sub-steps per control tick.
    pub physics_substeps: u32,
}

impl Default for Rates {
    fn default() -> Self {
        Self { camera_hz: 50.0, control_hz: 50.0, physics_substeps: 10 }
    }
}

impl Rates {
    /// Control ticks per camera frame.
    pub fn ticks_per_frame(&self) -> u32 {
        (self.control_hz / self.camera_hz).round() as u32
    }
}

impl Validate for Rates {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        let camera_ok = errors.check(ConfigError::in_range(key, "camera_hz", self.camera_hz, 1.0, 1000.0));
        let control_ok = errors.check(ConfigError::in_range(key, "control_hz", self.control_hz, 1.0, 1000.0));
        let ratio = self.control_hz / self.camera_hz;
        if camera_ok && control_ok && (ratio < 1.0 || (ratio - ratio.round()).abs() > 1e-9) {
            errors.push(ConfigError::new(
                ConfigError::key(key, "control_hz"),
                format!("must be an integer multiple of camera_hz ({}), got {}", self.camera_hz, self.control_hz),
            ));
        }
        if self.physics_substeps == 0 || self.physics_substeps > 1000 {
            errors.push(ConfigError::new(ConfigError::key(key, "physics_substeps"), "must be in 1..=1000"));
        }
    }
}

pub use crate::camera::MountConfig;

/// The target (`[target]` and `[[target.segments]]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TargetConfig {
    /// Box size (m): along the heading, across it, vertical.
    pub length_m: f64,
    pub width_m: f64,
    pub height_m: f64,
    /// Start: ground point under the centre, (north, east) (m).
    #[serde(default)]
    pub position_ne_m: [f64; 2],
    /// Height of the ground in NED (m; the target stands on `D = ground_d_m`).
    #[serde(default)]
    pub ground_d_m: f64,
    /// Start heading (deg, from north towards east).
    #[serde(default)]
    pub heading_deg: f64,
    /// Start speed along the heading (m/s).
    #[serde(default)]
    pub speed_mps: f64,
    /// The motion, one timed segment after another.
    #[serde(default)]
    pub segments: Vec<Segment>,
}

impl TargetConfig {
    pub fn size(&self) -> BoxSize {
        BoxSize { length_m: self.length_m, width_m: self.width_m, height_m: self.height_m }
    }

    pub fn start(&self) -> TargetState {
        let h = self.heading_deg.to_radians();
        TargetState {
            r_ne_m: self.position_ne_m.into(),
            v_ne_mps: nalgebra::Vector2::new(h.cos(), h.sin()) * self.speed_mps,
            heading_rad: h,
        }
    }

    /// The trajectory (validates the segments).
    pub fn trajectory(&self, key: &str) -> Result<Trajectory, ConfigError> {
        Trajectory::new(self.start(), &self.segments, &ConfigError::key(key, "segments"))
    }
}

impl Validate for TargetConfig {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        self.size().check(key, errors);
        errors.check(ConfigError::finite(key, "position_ne_m[0]", self.position_ne_m[0]));
        errors.check(ConfigError::finite(key, "position_ne_m[1]", self.position_ne_m[1]));
        errors.check(ConfigError::finite(key, "ground_d_m", self.ground_d_m));
        errors.check(ConfigError::finite(key, "heading_deg", self.heading_deg));
        errors.check(ConfigError::non_negative(key, "speed_mps", self.speed_mps));
        errors.check(self.trajectory(key).map(|_| ()));
    }
}

/// What the metrics count (`[metrics]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MetricsConfig {
    /// Frames before this time (s) are simulated and recorded but left out of the metrics:
    /// the filter's start-up from one box is not what the metrics are about.
    pub settle_s: f64,
}

impl Default for MetricsConfig {
    fn default() -> Self {
        Self { settle_s: 5.0 }
    }
}

impl Validate for MetricsConfig {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        errors.check(ConfigError::non_negative(key, "settle_s", self.settle_s));
    }
}

fn default_seed() -> u64 {
    1
}

/// A whole scenario.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// Simulated time (s).
    pub duration_s: f64,
    /// Default seed (the command line's `--seed` overrides it).
    #[serde(default = "default_seed")]
    pub seed: u64,
    #[serde(default)]
    pub rates: Rates,
    /// The camera (the real one; the estimator is told the same intrinsics).
    #[serde(default)]
    pub camera: Intrinsics,
    #[serde(default)]
    pub mount: MountConfig,
    pub target: TargetConfig,
    pub detector: DetectorConfig,
    pub vehicle: VehicleConfig,
    #[serde(default)]
    pub metrics: MetricsConfig,
    /// The estimator's configuration for this scenario (its own defaults where absent): the
    /// right measurement noise depends on the scenario's detector.
    #[serde(default)]
    pub estimator: EstimatorConfig,
    #[serde(default)]
    pub controller: ControllerConfig,
    #[serde(default)]
    pub envelope: EnvelopeConfig,
}

impl Validate for Scenario {
    fn check(&self, _key: &str, errors: &mut ConfigErrors) {
        if self.name.trim().is_empty() {
            errors.push(ConfigError::new("name", "must not be empty"));
        }
        errors.check(ConfigError::in_range("", "duration_s", self.duration_s, 0.1, 1e5));
        self.rates.check("rates", errors);
        self.camera.check("camera", errors);
        self.mount.check("mount", errors);
        self.target.check("target", errors);
        self.detector.check("detector", errors);
        self.vehicle.check("vehicle", errors);
        self.metrics.check("metrics", errors);
        self.estimator.check("estimator", errors);
        self.controller.check("controller", errors);
        self.envelope.check("envelope", errors);
    }
}

/// Where a scenario came from, for messages.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Source {
    Builtin(&'static str),
    File(std::path::PathBuf),
}

/// Errors loading a scenario.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    #[error("no built-in scenario `{name}` and no such file (built-ins: {builtins})")]
    NotFound { name: String, builtins: String },
    #[error("reading scenario {path}: {source}")]
    Io { path: String, source: std::io::Error },
    /// Every problem of the file (not a `source`: the message lists them already, and an
    /// error chain would print them twice).
    #[error("bad scenario: {}", .errors.report(.what))]
    Config { what: String, errors: ConfigErrors },
}

impl Scenario {
    /// Parses and validates a scenario document; `what` names it in errors.
    pub fn parse(text: &str, what: &str) -> Result<Self, ConfigErrors> {
        parse_toml(text, what)
    }

    /// A built-in scenario by name, or a file by path (a built-in name wins).
    pub fn load(name_or_path: &str) -> Result<(Self, Source), ScenarioError> {
        if let Some((name, text)) = BUILTIN.iter().find(|(n, _)| *n == name_or_path) {
            let s = Self::parse(text, name).map_err(|errors| ScenarioError::Config { what: format!("`{name}` (built-in)"), errors })?;
            return Ok((s, Source::Builtin(name)));
        }
        let path = std::path::Path::new(name_or_path);
        if !path.exists() {
            return Err(ScenarioError::NotFound {
                name: name_or_path.to_owned(),
                builtins: BUILTIN.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", "),
            });
        }
        let text = std::fs::read_to_string(path).map_err(|source| ScenarioError::Io { path: path.display().to_string(), source })?;
        let s = Self::parse(&text, &path.display().to_string())
            .map_err(|errors| ScenarioError::Config { what: path.display().to_string(), errors })?;
        Ok((s, Source::File(path.to_owned())))
    }

    /// The target's trajectory (the scenario has been validated, so this cannot fail).
    pub fn trajectory(&self) -> Trajectory {
        self.target.trajectory("target").expect("validated scenario")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_builtin_parses() {
        for (name, text) in BUILTIN {
            let s = Scenario::parse(text, name).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(s.name, *name);
            assert!(s.duration_s > 0.0);
        }
    }

    /// The paper's target: under 4 m/s throughout, with time-varying velocity, then a
    /// constant-velocity stretch, then acceleration from 103 s.
    #[test]
    fn paper_trajectory_matches_the_paper() {
        let (s, _) = Scenario::load("paper").unwrap();
        let tr = s.trajectory();
        assert_eq!(s.duration_s, 223.0);
        assert!(tr.max_speed_mps(s.duration_s) < 4.0, "{}", tr.max_speed_mps(s.duration_s));
        // Constant velocity just before 103 s, accelerating after.
        let v = |t: f64| tr.state_at(t).v_ne_mps;
        assert!((v(102.0) - v(80.0)).norm() < 1e-9);
        assert!((v(150.0) - v(110.0)).norm() > 0.5);
        // Time-varying early on.
        assert!((v(30.0) - v(15.0)).norm() > 0.3);
        assert_eq!(s.camera, Intrinsics::default());
        assert_eq!(s.vehicle.position_ned_m, [5.5, 0.0, -1.0]);
        assert_eq!(s.detector.edge_noise_px, 2.0);
        assert_eq!(s.detector.dropout, 0.05);
    }

    fn with(replace: &str, by: &str) -> String {
        let (_, text) = BUILTIN[0];
        assert!(text.contains(replace), "fixture: `{replace}` not in paper.toml");
        text.replacen(replace, by, 1)
    }

    #[test]
    fn errors_name_the_key() {
        let cases = [
            (with("edge_noise_px = 2.0", "edge_noise_px = -2.0"), "detector.edge_noise_px"),
            (with("edge_noise_px = 2.0", "edge_noise_px = 2.0\nedge_nosie = 1"), "detector.edge_nosie"),
            (with("camera_hz = 50.0", "camera_hz = \"fast\""), "rates.camera_hz"),
            (with("control_hz = 50.0", "control_hz = 75.0"), "rates.control_hz"),
            (with("length_m = 4.6", "length_m = 0.0"), "target.length_m"),
            (with("duration_s = 223.0", "duration_s = -1.0"), "duration_s"),
            (with("velocity_tau_s = 0.3", "velocity_tau_s = 0.0"), "vehicle.velocity_tau_s"),
        ];
        for (text, key) in cases {
            let e = Scenario::parse(&text, "paper.toml").unwrap_err();
            assert_eq!(e.keys(), [key], "{e}");
        }
    }

    #[test]
    fn segment_errors_name_the_segment() {
        let text = with("type = \"constant_velocity\"", "type = \"constant_velocity\"\nspeed = 3");
        let e = Scenario::parse(&text, "paper.toml").unwrap_err();
        let e = e.first().unwrap();
        assert!(e.key.starts_with("target.segments"), "{e}");
        assert!(e.reason.contains("speed"), "{e}");
        let text = with("duration_s = 43.0", "duration_s = 0.0");
        let e = Scenario::parse(&text, "paper.toml").unwrap_err();
        let e = e.first().unwrap();
        assert!(e.key.starts_with("target.segments[") && e.key.ends_with("].duration_s"), "{e}");
    }

    #[test]
    fn unknown_scenario_lists_the_builtins() {
        let e = Scenario::load("no-such-scenario").unwrap_err().to_string();
        assert!(e.contains("paper") && e.contains("sprint"), "{e}");
    }
}
