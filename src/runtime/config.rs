//! The configuration of `boxtrack run`: one TOML file, one section per part.
//!
//! Owns: the file's layout (`RunConfig`), the sections that belong to the runtime (`link`,
//! `autopilot`, `camera`, `runtime`, `detection`, `tlog`, `security`), their defaults and
//! validation, and the command-line overrides. The `estimator`, `controller`, `envelope`
//! and `body_rate` sections are the types of their own modules. Must never: open sockets or
//! touch the vehicle; reading the file is the caller's (`commands::run`, `check_config`).

use std::path::PathBuf;

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::camera::Intrinsics;
use crate::config::{parse_toml, ConfigError, Validate};
use crate::controller::body_rate::BodyRateConfig;
use crate::controller::{ControllerConfig, EnvelopeConfig};
use crate::estimator::EstimatorConfig;
use crate::geometry::CameraMount;

use super::supervisor::{EngageMode, LostAction, SupervisorConfig};

/// The whole file. Every section is optional; what is missing takes its defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    pub link: LinkConfig,
    pub autopilot: AutopilotConfig,
    pub camera: CameraConfig,
    pub estimator: EstimatorConfig,
    pub controller: ControllerConfig,
    pub envelope: EnvelopeConfig,
    pub body_rate: BodyRateConfig,
    pub runtime: RuntimeConfig,
    pub detection: DetectionConfig,
    pub tlog: TlogConfig,
    pub security: SecurityConfig,
}

impl Validate for RunConfig {
    fn validate(&self, _key: &str) -> Result<(), ConfigError> {
        self.link.validate("link")?;
        self.autopilot.validate("autopilot")?;
        self.camera.validate("camera")?;
        self.estimator.validate("estimator")?;
        self.controller.validate("controller")?;
        self.envelope.validate("envelope")?;
        self.body_rate.validate("body_rate")?;
        self.runtime.validate("runtime")?;
        self.detection.validate("detection")?;
        self.tlog.validate("tlog")?;
        self.security.validate("security")?;
        Ok(())
    }
}

impl RunConfig {
    /// Parses and validates a configuration file's text (`what` names it in errors).
    pub fn from_toml(text: &str, what: &str) -> Result<Self, ConfigError> {
        parse_toml(text, what)
    }

    /// The effective configuration as TOML (what `check-config` prints).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_else(|e| format!("# cannot print the configuration: {e}\n"))
    }

    /// Applies command-line values over the file's, then validates the result again.
    pub fn apply(&mut self, o: &Overrides) -> Result<(), ConfigError> {
        if let Some(url) = &o.link {
            self.link.url = url.clone();
        }
        if let Some(det) = &o.detections {
            let bind = det.strip_prefix("udp:").ok_or_else(|| {
                ConfigError::new("--detections", format!("expected udp:HOST:PORT, got {det:?}"))
            })?;
            self.detection.source = DetectionSource::Udp;
            self.detection.bind = bind.to_owned();
        }
        if let Some(p) = &o.tlog {
            self.tlog.path = Some(p.clone());
        }
        if o.dry_run {
            self.runtime.dry_run = true;
        }
        self.validate("")
    }
}

/// Command-line values that override the file.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Overrides {
    pub link: Option<String>,
    pub detections: Option<String>,
    pub tlog: Option<PathBuf>,
    pub dry_run: bool,
}

/// `[link]`: how to reach the autopilot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LinkConfig {
    /// `udpin:HOST:PORT` (listen; replies to the last peer), `udpout:HOST:PORT`,
    /// `tcpout:HOST:PORT` or `serial:DEVICE:BAUD`. Default `udpin:0.0.0.0:14540`, where PX4
    /// SITL's offboard link sends.
    pub url: String,
    /// Rate requested for ATTITUDE and LOCAL_POSITION_NED with MAV_CMD_SET_MESSAGE_INTERVAL
    /// (Hz); 0 sends no request (the autopilot's stream settings apply). Default 50.
    pub telemetry_rate_hz: f64,
}

impl Default for LinkConfig {
    fn default() -> Self {
        Self { url: "udpin:0.0.0.0:14540".into(), telemetry_rate_hz: 50.0 }
    }
}

impl Validate for LinkConfig {
    fn validate(&self, key: &str) -> Result<(), ConfigError> {
        validate_link_url(&self.url).map_err(|r| ConfigError::new(ConfigError::key(key, "url"), r))?;
        ConfigError::in_range(key, "telemetry_rate_hz", self.telemetry_rate_hz, 0.0, 1000.0)
    }
}

fn validate_link_url(url: &str) -> Result<(), String> {
    let (scheme, rest) = url.split_once(':').ok_or_else(|| format!("expected SCHEME:ADDRESS, got {url:?}"))?;
    let (addr, last) = rest.rsplit_once(':').ok_or_else(|| format!("expected {scheme}:HOST:PORT, got {url:?}"))?;
    match scheme {
        "udpin" | "udpout" | "tcpout" | "tcpin" => {
            if addr.is_empty() {
                return Err(format!("missing host in {url:?}"));
            }
            last.parse::<u16>().map(|_| ()).map_err(|_| format!("bad port {last:?} in {url:?}"))
        }
        "serial" => {
            if addr.is_empty() {
                return Err(format!("missing device in {url:?}"));
            }
            match last.parse::<u32>() {
                Ok(b) if b > 0 => Ok(()),
                _ => Err(format!("bad baud rate {last:?} in {url:?}")),
            }
        }
        other => Err(format!("unknown link scheme {other:?} (udpin, udpout, tcpout, tcpin, serial)")),
    }
}

/// Which autopilot the vehicle runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum FlavourChoice {
    /// From HEARTBEAT.autopilot (MAV_AUTOPILOT_PX4 or MAV_AUTOPILOT_ARDUPILOTMEGA).
    #[default]
    Auto,
    Px4,
    Ardupilot,
}

/// `[autopilot]`: which system boxtrack serves.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AutopilotConfig {
    /// `auto`, `px4` or `ardupilot`. Default `auto`.
    pub flavour: FlavourChoice,
    /// The vehicle's MAVLink system id; 0 = the first autopilot heard. Telemetry and command
    /// acknowledgements from any other system are ignored (and counted). Default 0.
    pub system_id: u8,
    /// The autopilot's component id; 0 = the first autopilot component heard. Default 1.
    pub component_id: u8,
}

impl Default for AutopilotConfig {
    fn default() -> Self {
        Self { flavour: FlavourChoice::Auto, system_id: 0, component_id: 1 }
    }
}

impl Validate for AutopilotConfig {
    fn validate(&self, _key: &str) -> Result<(), ConfigError> {
        Ok(())
    }
}

/// `[camera]`: intrinsics and how the camera is fixed to the body.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct CameraConfig {
    pub intrinsics: Intrinsics,
    pub mount: MountConfig,
}

impl Validate for CameraConfig {
    fn validate(&self, key: &str) -> Result<(), ConfigError> {
        self.intrinsics.validate(&ConfigError::key(key, "intrinsics"))?;
        self.mount.validate(&ConfigError::key(key, "mount"))
    }
}

/// `[camera.mount]`: a forward camera tilted about the body's y axis, at a lever arm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct MountConfig {
    /// Tilt of the optical axis above the body's forward axis (deg); −90 looks straight
    /// down. Default 0.
    pub pitch_up_deg: f64,
    /// Optical centre from the vehicle's reference point, body FRD (m). Default 0.
    pub lever_b_m: [f64; 3],
}

impl Validate for MountConfig {
    fn validate(&self, key: &str) -> Result<(), ConfigError> {
        ConfigError::in_range(key, "pitch_up_deg", self.pitch_up_deg, -90.0, 90.0)?;
        if !self.lever_b_m.iter().all(|v| v.is_finite() && v.abs() <= 10.0) {
            return Err(ConfigError::new(ConfigError::key(key, "lever_b_m"), "must be 3 finite numbers within ±10 m"));
        }
        Ok(())
    }
}

impl MountConfig {
    pub fn mount(&self) -> CameraMount {
        CameraMount::forward(self.pitch_up_deg.to_radians(), Vector3::from(self.lever_b_m))
    }
}

/// What the runtime streams.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum CommandMode {
    /// SET_POSITION_TARGET_LOCAL_NED, velocity + yaw rate (type_mask 0x05C7).
    #[default]
    Velocity,
    /// SET_ATTITUDE_TARGET with body rates and thrust from `controller::body_rate`.
    BodyRate,
}

/// `[runtime]`: the loop's timing and the supervisor's policy.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RuntimeConfig {
    /// Setpoint stream rate (Hz). Default 50.
    pub control_rate_hz: f64,
    /// Without a box for longer than this (s) the target is "coasting". Default 0.2.
    pub track_timeout_s: f64,
    /// Longest coast on the prediction (s, since the last box); then "lost". Default 1.
    pub coast_s: f64,
    /// Time lost (s) before `lost_action`. Default 5.
    pub lost_s: f64,
    /// `hold`, `land`, `return` or `none`. Default `hold`.
    pub lost_action: LostAction,
    /// No autopilot heartbeat for this long (s) is link loss. Default 3.
    pub link_timeout_s: f64,
    /// `auto` (request offboard/GUIDED) or `manual` (wait for the operator). Default `manual`.
    pub engage: EngageMode,
    /// How long setpoints stream before `auto` requests the mode (s, ≥ 1). Default 1.
    pub engage_stream_s: f64,
    /// `auto` requests the mode only while the vehicle is armed. Default true.
    pub engage_requires_armed: bool,
    /// How long a mode request waits for the heartbeat to confirm it (s). Default 2.5.
    pub mode_confirm_s: f64,
    /// Mode requests before giving up. Default 3.
    pub mode_attempts: u32,
    /// `velocity` or `body-rate`. Default `velocity`.
    pub mode: CommandMode,
    /// Run everything but send no setpoint and no mode command (they go to the tlog only).
    pub dry_run: bool,
}

impl Default for RuntimeConfig {
    fn default() -> Self {
        Self {
            control_rate_hz: 50.0,
            track_timeout_s: 0.2,
            coast_s: 1.0,
            lost_s: 5.0,
            lost_action: LostAction::Hold,
            link_timeout_s: 3.0,
            engage: EngageMode::Manual,
            engage_stream_s: 1.0,
            engage_requires_armed: true,
            mode_confirm_s: 2.5,
            mode_attempts: 3,
            mode: CommandMode::Velocity,
            dry_run: false,
        }
    }
}

impl Validate for RuntimeConfig {
    fn validate(&self, key: &str) -> Result<(), ConfigError> {
        // PX4 needs ≥ 2 Hz to keep offboard; beyond 200 Hz nothing gains.
        ConfigError::in_range(key, "control_rate_hz", self.control_rate_hz, 2.0, 200.0)?;
        let period = 1.0 / self.control_rate_hz;
        ConfigError::in_range(key, "track_timeout_s", self.track_timeout_s, period, 5.0)?;
        if !(self.coast_s.is_finite() && self.coast_s >= self.track_timeout_s) {
            return Err(ConfigError::new(
                ConfigError::key(key, "coast_s"),
                format!("must be ≥ track_timeout_s ({}), got {}", self.track_timeout_s, self.coast_s),
            ));
        }
        ConfigError::non_negative(key, "lost_s", self.lost_s)?;
        ConfigError::in_range(key, "link_timeout_s", self.link_timeout_s, 1.5, 60.0)?;
        ConfigError::in_range(key, "engage_stream_s", self.engage_stream_s, 1.0, 30.0)?;
        ConfigError::in_range(key, "mode_confirm_s", self.mode_confirm_s, 1.1, 30.0)?;
        if !(1..=10).contains(&self.mode_attempts) {
            return Err(ConfigError::new(
                ConfigError::key(key, "mode_attempts"),
                format!("must be in [1, 10], got {}", self.mode_attempts),
            ));
        }
        Ok(())
    }
}

impl RuntimeConfig {
    pub fn supervisor(&self) -> SupervisorConfig {
        SupervisorConfig {
            control_period_s: 1.0 / self.control_rate_hz,
            track_timeout_s: self.track_timeout_s,
            coast_s: self.coast_s,
            lost_s: self.lost_s,
            lost_action: self.lost_action,
            link_timeout_s: self.link_timeout_s,
            engage: self.engage,
            engage_stream_s: self.engage_stream_s,
            engage_requires_armed: self.engage_requires_armed,
            mode_confirm_s: self.mode_confirm_s,
            mode_attempts: self.mode_attempts,
        }
    }
}

/// Where boxes come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum DetectionSource {
    /// JSON datagrams on `bind`.
    #[default]
    Udp,
    /// CAMERA_TRACKING_IMAGE_STATUS from a camera component of the vehicle.
    Camera,
}

/// `[detection]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DetectionConfig {
    /// `udp` or `camera`. Default `udp`.
    pub source: DetectionSource,
    /// HOST:PORT the UDP source binds. Default `127.0.0.1:5010` (this machine only).
    pub bind: String,
    /// Classes accepted; empty accepts any. Default empty.
    pub classes: Vec<String>,
    /// Boxes captured longer ago than this (s) are dropped. Default 0.25.
    pub stale_s: f64,
    /// Component id of the camera for `camera`; 0 = any component of the vehicle. Default 0.
    pub camera_component: u8,
}

impl Default for DetectionConfig {
    fn default() -> Self {
        Self {
            source: DetectionSource::Udp,
            bind: "127.0.0.1:5010".into(),
            classes: Vec::new(),
            stale_s: 0.25,
            camera_component: 0,
        }
    }
}

impl Validate for DetectionConfig {
    fn validate(&self, key: &str) -> Result<(), ConfigError> {
        if self.source == DetectionSource::Udp && self.bind.parse::<std::net::SocketAddr>().is_err() {
            return Err(ConfigError::new(
                ConfigError::key(key, "bind"),
                format!("expected IP:PORT (e.g. 127.0.0.1:5010), got {:?}", self.bind),
            ));
        }
        ConfigError::in_range(key, "stale_s", self.stale_s, 0.001, 10.0)
    }
}

/// `[tlog]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct TlogConfig {
    /// File to write (created or truncated); none = no log. Default none.
    pub path: Option<PathBuf>,
}

impl Validate for TlogConfig {
    fn validate(&self, key: &str) -> Result<(), ConfigError> {
        if self.path.as_ref().is_some_and(|p| p.as_os_str().is_empty()) {
            return Err(ConfigError::new(ConfigError::key(key, "path"), "must not be empty"));
        }
        Ok(())
    }
}

/// `[security]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct SecurityConfig {
    /// MAVLink 2 signing key: a file holding 64 hex digits (the 32-byte secret). With a key,
    /// outgoing frames are signed. Default none.
    pub signing_key_file: Option<PathBuf>,
    /// Drop unsigned (and badly signed) incoming frames. Needs a key. Default false.
    pub require_signed: bool,
    /// The signing link id of this end. Default 0.
    pub link_id: u8,
}

impl Validate for SecurityConfig {
    fn validate(&self, key: &str) -> Result<(), ConfigError> {
        if self.require_signed && self.signing_key_file.is_none() {
            return Err(ConfigError::new(
                ConfigError::key(key, "require_signed"),
                "needs security.signing_key_file",
            ));
        }
        Ok(())
    }
}

impl SecurityConfig {
    /// Reads the key file: 64 hex digits, whitespace around them ignored.
    pub fn read_key(&self) -> Result<Option<[u8; 32]>, ConfigError> {
        let Some(path) = &self.signing_key_file else { return Ok(None) };
        let err = |r: String| ConfigError::new("security.signing_key_file", r);
        let text = std::fs::read_to_string(path).map_err(|e| err(format!("cannot read {}: {e}", path.display())))?;
        parse_hex_key(text.trim()).map(Some).map_err(err)
    }
}

fn parse_hex_key(hex: &str) -> Result<[u8; 32], String> {
    if hex.len() != 64 || !hex.is_ascii() {
        return Err(format!("expected 64 hex digits (32 bytes), got {} characters", hex.chars().count()));
    }
    let mut key = [0u8; 32];
    for (i, b) in key.iter_mut().enumerate() {
        *b = u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).map_err(|_| format!("not hex at character {}", 2 * i + 1))?;
    }
    Ok(key)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_empty_file_is_the_defaults() {
        let c = RunConfig::from_toml("", "t").unwrap();
        assert_eq!(c, RunConfig::default());
        assert_eq!(c.runtime.control_rate_hz, 50.0);
        assert_eq!(c.runtime.coast_s, 1.0);
        assert_eq!(c.runtime.mode, CommandMode::Velocity);
    }

    #[test]
    fn the_effective_configuration_reads_back_identically() {
        let mut c = RunConfig::default();
        c.runtime.lost_action = LostAction::Land;
        c.runtime.mode = CommandMode::BodyRate;
        c.tlog.path = Some("x.tlog".into());
        c.detection.classes = vec!["car".into()];
        let again = RunConfig::from_toml(&c.to_toml(), "printed").unwrap();
        assert_eq!(again, c);
    }

    fn key_of(text: &str) -> String {
        RunConfig::from_toml(text, "t").unwrap_err().key
    }

    #[test]
    fn bad_values_name_their_key() {
        assert_eq!(key_of("[runtime]\ncontrol_rate_hz = 0\n"), "runtime.control_rate_hz");
        assert_eq!(key_of("[runtime]\nlost_action = \"explode\"\n"), "runtime.lost_action");
        assert_eq!(key_of("[runtime]\nmode = \"position\"\n"), "runtime.mode");
        assert_eq!(key_of("[runtime]\ncoast_s = 0.1\n"), "runtime.coast_s");
        assert_eq!(key_of("[runtime]\nengage_stream_s = 0.5\n"), "runtime.engage_stream_s");
        assert_eq!(key_of("[link]\nurl = \"http://x:1\"\n"), "link.url");
        assert_eq!(key_of("[link]\nurl = \"udpin:0.0.0.0:99999\"\n"), "link.url");
        assert_eq!(key_of("[link]\nurl = \"serial:/dev/ttyS0:0\"\n"), "link.url");
        assert_eq!(key_of("[autopilot]\nflavour = \"inav\"\n"), "autopilot.flavour");
        assert_eq!(key_of("[autopilot]\nsystem_id = 300\n"), "autopilot.system_id");
        assert_eq!(key_of("[detection]\nbind = \"localhost\"\n"), "detection.bind");
        assert_eq!(key_of("[security]\nrequire_signed = true\n"), "security.require_signed");
        assert_eq!(key_of("[camera.mount]\npitch_up_deg = 120\n"), "camera.mount.pitch_up_deg");
        assert_eq!(key_of("[camera.intrinsics]\nfx = -1\nfy = 1\ncu = 1\ncv = 1\nwidth_px = 1\nheight_px = 1\n"), "camera.intrinsics.fx");
        assert_eq!(key_of("[envelope]\nmax_accel_mps2 = -3\n"), "envelope.max_accel_mps2");
        assert_eq!(key_of("[body_rate]\nhover_thrust = 2\n"), "body_rate.hover_thrust");
        assert_eq!(key_of("[runtime]\ncontrol_rat_hz = 50\n"), "runtime.control_rat_hz");
        assert_eq!(key_of("[runtme]\n"), "runtme");
    }

    #[test]
    fn command_line_values_override_the_file() {
        let mut c = RunConfig::from_toml("[link]\nurl = \"udpin:0.0.0.0:14540\"\n[tlog]\npath = \"a.tlog\"\n", "t").unwrap();
        c.apply(&Overrides {
            link: Some("tcpout:127.0.0.1:5760".into()),
            detections: Some("udp:127.0.0.1:6000".into()),
            tlog: Some("b.tlog".into()),
            dry_run: true,
        })
        .unwrap();
        assert_eq!(c.link.url, "tcpout:127.0.0.1:5760");
        assert_eq!(c.detection.bind, "127.0.0.1:6000");
        assert_eq!(c.tlog.path, Some("b.tlog".into()));
        assert!(c.runtime.dry_run);
        let e = c.apply(&Overrides { detections: Some("tcp:1.2.3.4:5".into()), ..Default::default() }).unwrap_err();
        assert_eq!(e.key, "--detections");
        let e = c.apply(&Overrides { link: Some("udp:1".into()), ..Default::default() }).unwrap_err();
        assert_eq!(e.key, "link.url");
    }

    #[test]
    fn signing_keys_are_64_hex_digits() {
        let k = parse_hex_key(&"0f".repeat(32)).unwrap();
        assert_eq!(k, [0x0f; 32]);
        assert!(parse_hex_key("abc").is_err());
        assert!(parse_hex_key(&"zz".repeat(32)).is_err());
    }
}
