//! The configuration of `boxtrack run`: one TOML file, one section per part.
//!
//! Owns: the file's layout (`RunConfig`), the sections that belong to the runtime (`camera`,
//! `runtime`, `tlog`), their defaults and validation, and the command-line overrides. Every
//! other section is the type of the module that uses it, so each setting exists once:
//! `link` = `link::connection::LinkConfig`, `autopilot` = `link::flavour::AutopilotConfig`,
//! `security` = `link::signing::SecurityConfig`, `detection` = `detection::DetectionConfig`,
//! `estimator`, `controller`, `envelope`, `body_rate` = the estimator's and controller's.
//! Must never: open sockets or touch the vehicle; reading the file is the caller's
//! (`commands::run`, `check_config`).

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::camera::Intrinsics;
use crate::config::{parse_toml, ConfigError, ConfigErrors, Validate};
use crate::controller::body_rate::BodyRateConfig;
use crate::controller::{ControllerConfig, EnvelopeConfig};
use crate::detection::{DetectionConfig, DetectionSource};
use crate::estimator::EstimatorConfig;
use crate::link::connection::LinkConfig;
use crate::link::flavour::AutopilotConfig;
use crate::link::signing::SecurityConfig;

use super::supervisor::{EngageMode, LostAction};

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
    fn check(&self, _key: &str, errors: &mut ConfigErrors) {
        self.link.check("link", errors);
        self.autopilot.check("autopilot", errors);
        self.camera.check("camera", errors);
        self.estimator.check("estimator", errors);
        self.controller.check("controller", errors);
        self.envelope.check("envelope", errors);
        self.body_rate.check("body_rate", errors);
        self.runtime.check("runtime", errors);
        self.detection.check("detection", errors);
        self.tlog.check("tlog", errors);
        self.security.check("security", errors);
    }
}

impl RunConfig {
    /// Parses and validates a configuration file's text (`what` names it in errors); every
    /// problem found, each with its key, line and column.
    pub fn from_toml(text: &str, what: &str) -> Result<Self, ConfigErrors> {
        parse_toml(text, what)
    }

    /// The effective configuration as TOML (what `check-config` prints).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_else(|e| format!("# cannot print the configuration: {e}\n"))
    }

    /// Applies command-line values over the file's, then validates the result again. A
    /// problem with a value from the command line is named by its flag (`--link`), as the
    /// user typed it, not by the file's key (`link.url`).
    pub fn apply(&mut self, o: &Overrides) -> Result<(), ConfigErrors> {
        let mut errors = ConfigErrors::default();
        if let Some(url) = &o.link {
            self.link.url = url.clone();
        }
        if let Some(det) = &o.detections {
            match det.strip_prefix("udp:") {
                Some(bind) => {
                    self.detection.source = DetectionSource::Udp;
                    self.detection.bind = bind.to_owned();
                }
                None => errors.push(ConfigError::new("--detections", format!("expected udp:HOST:PORT, got {det:?}"))),
            }
        }
        if let Some(p) = &o.tlog {
            self.tlog.path = Some(p.clone());
        }
        if o.dry_run {
            self.runtime.dry_run = true;
        }
        let mut checks = ConfigErrors::default();
        self.check("", &mut checks);
        for mut e in checks.iter().cloned() {
            if let Some(flag) = o.flag_for(&e.key) {
                e.key = flag.to_owned();
            }
            errors.push(e);
        }
        errors.into_result()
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

impl Overrides {
    /// The flag that set the file's `key`, when one did.
    fn flag_for(&self, key: &str) -> Option<&'static str> {
        match key {
            "link.url" if self.link.is_some() => Some("--link"),
            "detection.bind" if self.detections.is_some() => Some("--detections"),
            "tlog.path" if self.tlog.is_some() => Some("--tlog"),
            _ => None,
        }
    }
}

pub use crate::camera::MountConfig;

/// `[camera]`: intrinsics and how the camera is fixed to the body.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct CameraConfig {
    pub intrinsics: Intrinsics,
    pub mount: MountConfig,
}

impl Validate for CameraConfig {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        self.intrinsics.check(&ConfigError::key(key, "intrinsics"), errors);
        self.mount.check(&ConfigError::key(key, "mount"), errors);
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

/// `[runtime]`: the loop's timing and the supervisor's policy (`Supervisor::new` takes it).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RuntimeConfig {
    /// Setpoint stream rate (Hz). Default 50.
    pub control_rate_hz: f64,
    /// Without a box for longer than this (s) the target is "coasting". Default 0.2.
    pub track_timeout_s: f64,
    /// Longest coast on the prediction (s, since the last box); then "lost". Default 4.5:
    /// blackouts up to 4 s are flown through on the prediction (docs/envelope.md), with the
    /// keep-out and the envelope limiting what the prediction can ask for.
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
    /// The newest attitude and position samples older than this (s) mean no pose: no
    /// tracking setpoint, velocity mode holds, body-rate mode levels. Default 0.3 (15
    /// samples at 50 Hz; the autopilots stream 30–50 Hz).
    pub pose_max_age_s: f64,
    /// Candidate boxes considered per frame (the first ones; the rest are counted and
    /// dropped), so a frame's cost is bounded. Default 32.
    pub max_boxes_per_frame: usize,
    /// The telemetry rate is measured over this window (s). Default 2.
    pub telemetry_check_s: f64,
    /// Below this fraction of `[link] telemetry_rate_hz`, the streams are asked for again.
    /// Default 0.5.
    pub telemetry_min_fraction: f64,
    /// SCHED_FIFO priority (1–99) for the control loop, with all memory locked (mlockall),
    /// when the process is permitted (root, CAP_SYS_NICE + CAP_IPC_LOCK, or an rtprio
    /// limit); a warning says so when not, and the run goes on at normal priority. 0 = off
    /// (default). `runtime::realtime`, docs/deploy.md.
    pub realtime_priority: u8,
}

impl Default for RuntimeConfig {
    fn default() -> Self {
        Self {
            control_rate_hz: 50.0,
            track_timeout_s: 0.2,
            coast_s: 4.5,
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
            pose_max_age_s: 0.3,
            max_boxes_per_frame: 32,
            telemetry_check_s: 2.0,
            telemetry_min_fraction: 0.5,
            realtime_priority: 0,
        }
    }
}

impl Validate for RuntimeConfig {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        // PX4 needs ≥ 2 Hz to keep offboard; beyond 200 Hz nothing gains.
        // The ages below are judged against the control period only when the rate is sane.
        let rate_ok = errors.check(ConfigError::in_range(key, "control_rate_hz", self.control_rate_hz, 2.0, 200.0));
        let period = if rate_ok { 1.0 / self.control_rate_hz } else { 0.0 };
        let timeout_ok = errors.check(ConfigError::in_range(key, "track_timeout_s", self.track_timeout_s, period, 5.0));
        if timeout_ok && !(self.coast_s.is_finite() && self.coast_s >= self.track_timeout_s) {
            errors.push(ConfigError::new(
                ConfigError::key(key, "coast_s"),
                format!("must be ≥ track_timeout_s ({}), got {}", self.track_timeout_s, self.coast_s),
            ));
        }
        errors.check(ConfigError::non_negative(key, "lost_s", self.lost_s));
        errors.check(ConfigError::in_range(key, "link_timeout_s", self.link_timeout_s, 1.5, 60.0));
        errors.check(ConfigError::in_range(key, "engage_stream_s", self.engage_stream_s, 1.0, 30.0));
        errors.check(ConfigError::in_range(key, "mode_confirm_s", self.mode_confirm_s, 1.1, 30.0));
        if !(1..=10).contains(&self.mode_attempts) {
            errors.push(ConfigError::new(
                ConfigError::key(key, "mode_attempts"),
                format!("must be in [1, 10], got {}", self.mode_attempts),
            ));
        }
        errors.check(ConfigError::in_range(key, "pose_max_age_s", self.pose_max_age_s, period, 5.0));
        if !(1..=1000).contains(&self.max_boxes_per_frame) {
            errors.push(ConfigError::new(
                ConfigError::key(key, "max_boxes_per_frame"),
                format!("must be in [1, 1000], got {}", self.max_boxes_per_frame),
            ));
        }
        errors.check(ConfigError::in_range(key, "telemetry_check_s", self.telemetry_check_s, 0.5, 60.0));
        errors.check(ConfigError::in_range(key, "telemetry_min_fraction", self.telemetry_min_fraction, 0.0, 1.0));
        if self.realtime_priority > 99 {
            errors.push(ConfigError::new(
                ConfigError::key(key, "realtime_priority"),
                format!("must be 0 (off) or a SCHED_FIFO priority in [1, 99], got {}", self.realtime_priority),
            ));
        }
    }
}

/// `[tlog]`: the flight record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TlogConfig {
    /// File to write; none = no log. `{utc}` in the name is replaced by the start time
    /// (`20261213T101502Z`), so every run gets its own file. An existing file is never
    /// overwritten: `run` refuses to start, naming it. Default none.
    pub path: Option<PathBuf>,
    /// Start a new file before the current one passes this many MB (10^6 bytes), named from
    /// `path` at the new file's start time (`{utc}`; a name that exists gets `-2`, `-3`…).
    /// In [0.1, 100000]. Default none (one file per run).
    pub rotate_mb: Option<f64>,
    /// Start a new file when the current one is this many seconds old. In [60, 604800].
    /// Default none.
    pub rotate_s: Option<f64>,
    /// Frames the inbound filter rejects (other systems, unsigned, before the autopilot is
    /// known) are recorded at most this many per second per (system, component); all are
    /// counted. 0 = record none. In [0, 1000]. Default 10.
    pub foreign_per_s: f64,
}

impl Default for TlogConfig {
    fn default() -> Self {
        Self { path: None, rotate_mb: None, rotate_s: None, foreign_per_s: 10.0 }
    }
}

/// What `{utc}` in `[tlog] path` becomes.
pub const TLOG_TIME_PLACEHOLDER: &str = "{utc}";

impl Validate for TlogConfig {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        if self.path.as_ref().is_some_and(|p| p.as_os_str().is_empty()) {
            errors.push(ConfigError::new(ConfigError::key(key, "path"), "must not be empty"));
        }
        if let Some(mb) = self.rotate_mb {
            errors.check(ConfigError::in_range(key, "rotate_mb", mb, 0.1, 100_000.0));
        }
        if let Some(s) = self.rotate_s {
            errors.check(ConfigError::in_range(key, "rotate_s", s, 60.0, 604_800.0));
        }
        errors.check(ConfigError::in_range(key, "foreign_per_s", self.foreign_per_s, 0.0, 1000.0));
    }
}

impl TlogConfig {
    /// The writer's options: rotation (named like the first file), the foreign-frame rate.
    pub fn writer_options(&self) -> crate::tlog::TlogOptions {
        let template = self.clone();
        crate::tlog::TlogOptions {
            rotate_bytes: self.rotate_mb.map(|mb| (mb * 1e6) as u64),
            rotate_us: self.rotate_s.map(|s| (s * 1e6) as u64),
            namer: Some(std::sync::Arc::new(move |t_s| template.resolve(t_s).unwrap_or_default())),
            foreign_per_s: self.foreign_per_s,
            ..Default::default()
        }
    }

    /// The file to create for a run started at `start_unix_s` (`{utc}` filled in).
    pub fn resolve(&self, start_unix_s: f64) -> Option<PathBuf> {
        let p = self.path.as_ref()?;
        match p.to_str() {
            Some(s) if s.contains(TLOG_TIME_PLACEHOLDER) => {
                Some(PathBuf::from(s.replace(TLOG_TIME_PLACEHOLDER, &utc_stamp(start_unix_s))))
            }
            _ => Some(p.clone()),
        }
    }
}

/// `YYYYMMDDTHHMMSSZ` for a UNIX time (civil-from-days, proleptic Gregorian).
pub fn utc_stamp(unix_s: f64) -> String {
    let secs = unix_s.max(0.0).floor() as i64;
    let (days, sod) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!("{year:04}{month:02}{day:02}T{:02}{:02}{:02}Z", sod / 3600, sod % 3600 / 60, sod % 60)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_empty_file_is_the_defaults() {
        let c = RunConfig::from_toml("", "t").unwrap();
        assert_eq!(c, RunConfig::default());
        assert_eq!(c.runtime.control_rate_hz, 50.0);
        assert_eq!(c.runtime.coast_s, 4.5);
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

    /// The key of the one problem of `text`.
    fn key_of(text: &str) -> String {
        let e = RunConfig::from_toml(text, "t").unwrap_err();
        assert_eq!(e.len(), 1, "{text:?}: {e}");
        e.keys()[0].to_owned()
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
        assert_eq!(key_of("[link]\ntelemetry_rate_hz = -1\n"), "link.telemetry_rate_hz");
        assert_eq!(key_of("[autopilot]\ncomponent_id = 0\n"), "autopilot.component_id");
        assert_eq!(key_of("[detection]\nsource = \"radar\"\n"), "detection.source");
        assert_eq!(key_of("[detection]\nmax_age_s = 0\n"), "detection.max_age_s");
        assert_eq!(key_of("[detection]\nstale_s = 0.2\n"), "detection.stale_s");
        assert_eq!(key_of("[tlog]\npath = \"\"\n"), "tlog.path");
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

    /// WHY: a user fixing a file should see every problem at once, each where it is.
    #[test]
    fn a_file_with_several_problems_reports_every_one_at_its_line() {
        // GIVEN a range error, an unknown variant, a cross-field error, a mistyped table and
        // a bad array element.
        let text = "[runtime]\n\
                    control_rate_hz = 500\n\
                    lost_action = \"explode\"\n\
                    coast_s = 0.1\n\
                    [envelop]   # the safety envelope\n\
                    max_speed_mps = 3.0\n\
                    [estimator]\n\
                    r_diag = [20, 20, -1, 1e-4, 1e-4, 1e-4]\n";
        let e = RunConfig::from_toml(text, "t").unwrap_err();
        let places: Vec<_> = e.iter().map(|e| (e.key.as_str(), e.at.map(|p| (p.line, p.column)))).collect();
        // THEN each one, in file order, at its value (the table at its name).
        assert_eq!(
            places,
            [
                ("runtime.control_rate_hz", Some((2, 19))),
                ("runtime.lost_action", Some((3, 15))),
                ("runtime.coast_s", Some((4, 11))),
                ("envelop", Some((5, 2))),
                ("estimator.r_diag[2]", Some((8, 19))),
            ],
            "{e}"
        );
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
        assert_eq!(e.keys(), ["--detections"]);
        // Named as typed on the command line, not as the file's key.
        let e = c.apply(&Overrides { link: Some("udp:1".into()), ..Default::default() }).unwrap_err();
        assert_eq!(e.keys(), ["--link"]);
    }

    #[test]
    fn tlog_names_take_the_start_time() {
        assert_eq!(utc_stamp(0.0), "19700101T000000Z");
        assert_eq!(utc_stamp(951_782_400.0), "20000229T000000Z");
        assert_eq!(utc_stamp(1_765_584_000.9), "20251213T000000Z");
        assert_eq!(utc_stamp(4_107_542_399.0), "21000228T235959Z");
        let t = TlogConfig { path: Some("logs/flight-{utc}.tlog".into()), ..Default::default() };
        assert_eq!(t.resolve(0.0), Some(PathBuf::from("logs/flight-19700101T000000Z.tlog")));
        let fixed = TlogConfig { path: Some("a.tlog".into()), ..Default::default() };
        assert_eq!(fixed.resolve(0.0), Some(PathBuf::from("a.tlog")));
        assert_eq!(TlogConfig::default().resolve(0.0), None);
    }

    #[test]
    fn tlog_rotation_and_foreign_rate_are_checked() {
        let c = RunConfig::from_toml("[tlog]\npath = \"f-{utc}.tlog\"\nrotate_mb = 50\nrotate_s = 3600\nforeign_per_s = 2\n", "t").unwrap();
        let o = c.tlog.writer_options();
        assert_eq!((o.rotate_bytes, o.rotate_us, o.foreign_per_s), (Some(50_000_000), Some(3_600_000_000), 2.0));
        assert_eq!((o.namer.unwrap())(0.0), PathBuf::from("f-19700101T000000Z.tlog"));
        assert_eq!(RunConfig::default().tlog.foreign_per_s, 10.0);
        for (bad, key) in [("rotate_mb = 0", "tlog.rotate_mb"), ("rotate_s = 5", "tlog.rotate_s"), ("foreign_per_s = -1", "tlog.foreign_per_s")] {
            let e = RunConfig::from_toml(&format!("[tlog]\n{bad}\n"), "t").unwrap_err();
            assert_eq!(e.keys(), [key], "{bad}");
        }
    }
}
