//! `boxtrack doctor`: the preflight checklist's judgements.
//!
//! Owns: what each observation of the live autopilot must be for the configuration to fly as
//! intended (parameters that decide what happens when boxtrack stops talking, telemetry
//! rates, time sync, detections), and the fix to print for each failure. Pure: the command
//! (`commands::doctor`) talks to the autopilot and hands the observations here. Must never:
//! suggest writing a parameter for the user (doctor only reads; the fix is the command a
//! person runs in a GCS), or pass a check it could not make (a missing answer is a ✘).
//!
//! Parameter values arrive in PARAM_VALUE's float field: PX4 puts integer parameters there
//! bytewise, ArduPilot as a C cast (`param_value`).

use crate::controller::body_rate::ThrustSemantics;
use crate::link::dialect::MavParamType;
use crate::link::flavour::Autopilot;
use crate::runtime::config::{CommandMode, RunConfig};

/// A checklist line.
#[derive(Debug, Clone, PartialEq)]
pub struct Check {
    pub ok: bool,
    pub name: String,
    /// What was seen.
    pub detail: String,
    /// What to do (failures only).
    pub fix: Option<String>,
}

impl Check {
    pub fn pass(name: impl Into<String>, detail: impl Into<String>) -> Self {
        Self { ok: true, name: name.into(), detail: detail.into(), fix: None }
    }
    pub fn fail(name: impl Into<String>, detail: impl Into<String>, fix: impl Into<String>) -> Self {
        Self { ok: false, name: name.into(), detail: detail.into(), fix: Some(fix.into()) }
    }
}

impl std::fmt::Display for Check {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} {}: {}", if self.ok { "✔" } else { "✘" }, self.name, self.detail)?;
        if let Some(fix) = &self.fix {
            write!(f, "\n    fix: {fix}")?;
        }
        Ok(())
    }
}

/// A parameter's value from PARAM_VALUE's float field and type.
pub fn param_value(autopilot: Autopilot, value: f32, ptype: MavParamType) -> f64 {
    let integer = !matches!(ptype, MavParamType::MAV_PARAM_TYPE_REAL32 | MavParamType::MAV_PARAM_TYPE_REAL64);
    match (autopilot, integer) {
        (Autopilot::Px4, true) => value.to_bits() as i32 as f64,
        _ => value as f64,
    }
}

/// Which link instance of the autopilot boxtrack is wired to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Port {
    /// PX4 `MAV_<n>_*` (1: TELEM2 in PX4's defaults).
    pub px4_instance: u8,
    /// ArduPilot `SERIAL<n>_*` (2: TELEM2).
    pub ardupilot_serial: u8,
}

impl Default for Port {
    fn default() -> Self {
        Self { px4_instance: 1, ardupilot_serial: 2 }
    }
}

/// The parameters doctor reads on this autopilot.
pub fn parameters(autopilot: Autopilot, port: Port) -> Vec<String> {
    match autopilot {
        Autopilot::Px4 => {
            let n = port.px4_instance;
            vec!["COM_OF_LOSS_T".into(), "COM_OBL_RC_ACT".into(), "COM_RCL_EXCEPT".into(), format!("MAV_{n}_MODE"), format!("MAV_{n}_RATE")]
        }
        Autopilot::ArduPilot => {
            let n = port.ardupilot_serial;
            vec!["GUID_TIMEOUT".into(), "FS_GCS_ENABLE".into(), "GUID_OPTIONS".into(), format!("SERIAL{n}_PROTOCOL"), format!("SERIAL{n}_BAUD")]
        }
    }
}

/// Bytes per second the autopilot must send boxtrack: ATTITUDE and LOCAL_POSITION_NED (40
/// bytes each as MAVLink 2 frames) at the requested rate, plus ~300 B/s of everything else.
fn telemetry_bytes_per_s(cfg: &RunConfig) -> f64 {
    2.0 * 40.0 * cfg.link.telemetry_rate_hz + 300.0
}

/// The baud rate of a `serial:DEVICE:BAUD` link URL.
pub fn serial_baud(url: &str) -> Option<u32> {
    let rest = url.strip_prefix("serial:")?;
    rest.rsplit(':').next()?.parse().ok()
}

/// Judges one parameter (`None`: it did not answer).
pub fn judge_param(autopilot: Autopilot, name: &str, value: Option<f64>, cfg: &RunConfig) -> Check {
    let shown = |v: f64| if v.fract() == 0.0 { format!("{name} = {v:.0}") } else { format!("{name} = {v}") };
    let Some(v) = value else {
        return Check::fail(
            name,
            "no PARAM_VALUE after 3 requests",
            format!("the autopilot did not answer PARAM_REQUEST_READ for {name}: check the name for this firmware, or the link"),
        );
    };
    let period = 1.0 / cfg.runtime.control_rate_hz;
    let min_timeout = (5.0 * period).max(0.1);
    let set = |value: &str| match autopilot {
        Autopilot::Px4 => format!("in QGroundControl or the MAVLink shell: param set {name} {value}"),
        Autopilot::ArduPilot => format!("in Mission Planner / MAVProxy: param set {name} {value}"),
    };
    let int = v.round() as i64;
    if name == "COM_OF_LOSS_T" {
        return if v < min_timeout {
            Check::fail(name, format!("{} s: shorter than 5 setpoint periods at {} Hz, one late packet is a failsafe", shown(v), cfg.runtime.control_rate_hz), set("0.5"))
        } else if v > 1.0 {
            Check::fail(name, format!("{} s: after boxtrack stops, the vehicle flies its last velocity setpoint that long", shown(v)), set("0.5"))
        } else {
            Check::pass(name, format!("{} s: offboard loss is acted on within {v} s", shown(v)))
        };
    }
    if name == "COM_OBL_RC_ACT" {
        let what = match int {
            0 => "Position",
            1 => "Altitude",
            2 => "Manual",
            3 => "Return",
            4 => "Land",
            5 => "Hold",
            6 => "Terminate",
            7 => "Disarm",
            _ => "unknown",
        };
        return if (0..=5).contains(&int) {
            Check::pass(name, format!("{} ({what}) on offboard loss", shown(v)))
        } else {
            Check::fail(name, format!("{} ({what}) on offboard loss: the vehicle falls if boxtrack stops in flight", shown(v)), set("5 (Hold) or 4 (Land)"))
        };
    }
    if name == "COM_RCL_EXCEPT" {
        return if int & 4 == 0 {
            Check::pass(name, format!("{}: RC loss is acted on in offboard too", shown(v)))
        } else {
            Check::fail(name, format!("{}: bit 2 set, RC loss is ignored while boxtrack flies (offboard)", shown(v)), set(&format!("{} (clear bit 2) unless the vehicle flies without RC", int & !4)))
        };
    }
    if name.starts_with("MAV_") && name.ends_with("_MODE") {
        return if int == 2 {
            Check::pass(name, format!("{} (Onboard): the companion's stream set", shown(v)))
        } else {
            Check::fail(name, format!("{}: not Onboard (2); the companion port may not stream ATTITUDE/LOCAL_POSITION_NED fast enough", shown(v)), set("2"))
        };
    }
    if name.starts_with("MAV_") && name.ends_with("_RATE") {
        let need = telemetry_bytes_per_s(cfg);
        return if int == 0 || v >= 2.0 * need {
            let what = if int == 0 { "0 (half the port's maximum)".to_owned() } else { format!("{int} B/s") };
            Check::pass(name, format!("{what}; boxtrack needs about {need:.0} B/s"))
        } else {
            Check::fail(name, format!("{} B/s: less than twice the ~{need:.0} B/s boxtrack's telemetry needs", shown(v)), set("0"))
        };
    }
    if name == "GUID_TIMEOUT" {
        return if v < min_timeout {
            Check::fail(name, format!("{} s: shorter than 5 setpoint periods, one late packet stops the vehicle", shown(v)), set("1"))
        } else if v > 3.0 {
            Check::fail(name, format!("{} s: after boxtrack stops, the vehicle flies its last setpoint that long", shown(v)), set("1"))
        } else {
            Check::pass(name, format!("{} s: the vehicle stops {v} s after the last setpoint", shown(v)))
        };
    }
    if name == "FS_GCS_ENABLE" {
        return if int != 0 {
            Check::pass(name, format!("{}: the GCS failsafe is on", shown(v)))
        } else {
            Check::fail(
                name,
                format!("{}: no GCS failsafe; losing the operator's link is not acted on (boxtrack's HEARTBEATs are not the GCS's)", shown(v)),
                set("1 (RTL) or 5 (Land)"),
            )
        };
    }
    if name == "GUID_OPTIONS" {
        let bit3 = int & 8 != 0;
        if cfg.runtime.mode != CommandMode::BodyRate {
            return Check::pass(name, format!("{}: velocity mode does not depend on it", shown(v)));
        }
        let want_bit3 = cfg.body_rate.thrust == Some(ThrustSemantics::Normalised);
        return if bit3 == want_bit3 {
            Check::pass(name, format!("{}: thrust as {} matches [body_rate] thrust", shown(v), if bit3 { "thrust" } else { "climb rate" }))
        } else if want_bit3 {
            Check::fail(name, format!("{}: bit 3 clear, ArduPilot reads thrust as a climb rate but [body_rate] thrust = normalised", shown(v)), set(&(int | 8).to_string()))
        } else {
            Check::fail(
                name,
                format!("{}: bit 3 set, ArduPilot reads thrust as thrust but [body_rate] thrust is climb_rate", shown(v)),
                format!("set [body_rate] thrust = \"normalised\" in the config, or {}", set(&(int & !8).to_string())),
            )
        };
    }
    if name.starts_with("SERIAL") && name.ends_with("_PROTOCOL") {
        return match int {
            2 => Check::pass(name, format!("{} (MAVLink 2)", shown(v))),
            1 => Check::fail(name, format!("{} (MAVLink 1): boxtrack speaks MAVLink 2", shown(v)), set("2")),
            _ => Check::fail(name, format!("{}: not MAVLink on this port", shown(v)), set("2")),
        };
    }
    if name.starts_with("SERIAL") && name.ends_with("_BAUD") {
        return match serial_baud(&cfg.link.url) {
            Some(b) if (b / 1000) as i64 == int => Check::pass(name, format!("{} matches the link's {b} baud", shown(v))),
            Some(b) => Check::fail(name, format!("{}, the link is {b} baud", shown(v)), set(&(b / 1000).to_string())),
            None => Check::pass(name, format!("{} (the link is not a serial port here: a router or network; not compared)", shown(v))),
        };
    }
    Check::pass(name, shown(v))
}

/// The version of AUTOPILOT_VERSION's `flight_sw_version` (major.minor.patch, type).
pub fn firmware_version(flight_sw_version: u32) -> String {
    let (major, minor, patch, kind) =
        (flight_sw_version >> 24, (flight_sw_version >> 16) & 0xff, (flight_sw_version >> 8) & 0xff, flight_sw_version & 0xff);
    let kind = match kind {
        0 => "dev",
        64 => "alpha",
        128 => "beta",
        192 => "rc",
        255 => "official",
        _ => "",
    };
    format!("{major}.{minor}.{patch} {kind}").trim_end().to_owned()
}

/// Judges the measured telemetry rates (Hz) against the requested one.
pub fn judge_rates(cfg: &RunConfig, attitude_hz: f64, position_hz: f64) -> Check {
    let want = cfg.link.telemetry_rate_hz;
    let detail = format!("ATTITUDE {attitude_hz:.1} Hz, LOCAL_POSITION_NED {position_hz:.1} Hz");
    if want <= 0.0 {
        return if attitude_hz > 0.0 && position_hz > 0.0 {
            Check::pass("telemetry", format!("{detail} (no rate requested: [link] telemetry_rate_hz = 0)"))
        } else {
            Check::fail("telemetry", detail, "set [link] telemetry_rate_hz, or the autopilot's stream rates (ArduPilot SRx_POSITION, SRx_EXTRA1)")
        };
    }
    let min = cfg.runtime.telemetry_min_fraction * want;
    if attitude_hz >= min && position_hz >= min {
        Check::pass("telemetry", format!("{detail}, {want} Hz requested"))
    } else {
        Check::fail(
            "telemetry",
            format!("{detail}: below {:.0} % of the {want} Hz requested", 100.0 * cfg.runtime.telemetry_min_fraction),
            "the autopilot does not honour SET_MESSAGE_INTERVAL on this port: raise the port's rate (PX4 MAV_n_RATE, \
             ArduPilot SERIALn_BAUD / SRn_*), or lower [link] telemetry_rate_hz",
        )
    }
}

/// Judges TIMESYNC round trips (s) and the autopilot-boot-time estimates (s) from them.
pub fn judge_timesync(rtts_s: &[f64], offsets_s: &[f64], sent: usize) -> Check {
    if rtts_s.is_empty() {
        return Check::fail(
            "timesync",
            format!("no TIMESYNC answer to {sent} requests"),
            "boxtrack then maps the autopilot's clock from message stamps alone (slower to settle); PX4 and ArduPilot answer TIMESYNC on a MAVLink 2 port",
        );
    }
    let max_rtt = rtts_s.iter().copied().fold(0.0, f64::max);
    let mean = offsets_s.iter().sum::<f64>() / offsets_s.len() as f64;
    let sd = (offsets_s.iter().map(|o| (o - mean).powi(2)).sum::<f64>() / offsets_s.len() as f64).sqrt();
    let mut rs = rtts_s.to_vec();
    rs.sort_by(f64::total_cmp);
    let detail = format!(
        "{}/{sent} answered, round trip median {:.1} ms max {:.1} ms; offset (our UNIX time − the autopilot's clock) {:.3} s, jitter (sd) {:.2} ms",
        rtts_s.len(),
        rs[rs.len() / 2] * 1e3,
        max_rtt * 1e3,
        mean,
        sd * 1e3
    );
    if max_rtt > 0.05 || sd > 0.005 {
        Check::fail("timesync", detail, "a round trip over 50 ms or jitter over 5 ms: a loaded or routed link; wire the companion to TELEM2 directly or check the router")
    } else {
        Check::pass("timesync", detail)
    }
}

/// Judges the detection datagrams seen (ages at receipt, s) in `wait_s`.
pub fn judge_detections(cfg: &RunConfig, where_: &str, received: u64, valid_ages_s: &[f64], dropped: &[(String, u64)], wait_s: f64) -> Check {
    let drops: Vec<String> = dropped.iter().filter(|d| d.1 > 0).map(|(r, n)| format!("{n} {r}")).collect();
    let drops = if drops.is_empty() { String::new() } else { format!("; dropped: {}", drops.join(", ")) };
    if received == 0 {
        return Check::fail(
            "detections",
            format!("nothing on {where_} in {wait_s:.0} s"),
            format!("start the detector sending to {where_} (detectors/yolo_udp.py --send udp:{}; docs/detection.md)", where_.trim_start_matches("udp:")),
        );
    }
    if valid_ages_s.is_empty() {
        return Check::fail(
            "detections",
            format!("{received} datagrams on {where_}, none valid{drops}"),
            "the datagrams do not pass validation: see the reasons, and docs/detection.md for the format",
        );
    }
    let mut a = valid_ages_s.to_vec();
    a.sort_by(f64::total_cmp);
    let (p50, max) = (a[a.len() / 2], a[a.len() - 1]);
    let detail = format!(
        "{} valid frames in {wait_s:.0} s on {where_} ({:.1}/s), age at receipt median {:.1} ms, max {:.1} ms{drops}",
        a.len(),
        a.len() as f64 / wait_s,
        p50 * 1e3,
        max * 1e3
    );
    if p50 > cfg.detection.max_age_s * 0.5 {
        Check::fail("detections", detail, format!("frames are old on arrival (max_age_s {} s): the detector's clock or its latency", cfg.detection.max_age_s))
    } else if drops.is_empty() {
        Check::pass("detections", detail)
    } else {
        Check::fail("detections", detail, "some datagrams were dropped: see the reasons (docs/detection.md)")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn px4_integers_are_bytewise_ardupilot_cast() {
        let bits = f32::from_bits(7u32);
        assert_eq!(param_value(Autopilot::Px4, bits, MavParamType::MAV_PARAM_TYPE_INT32), 7.0);
        assert_eq!(param_value(Autopilot::ArduPilot, 7.0, MavParamType::MAV_PARAM_TYPE_INT8), 7.0);
        assert_eq!(param_value(Autopilot::Px4, 0.5, MavParamType::MAV_PARAM_TYPE_REAL32), 0.5);
    }

    #[test]
    fn catches_the_dangerous_values() {
        let cfg = RunConfig::default();
        assert!(!judge_param(Autopilot::Px4, "COM_OBL_RC_ACT", Some(7.0), &cfg).ok);
        assert!(judge_param(Autopilot::Px4, "COM_OBL_RC_ACT", Some(5.0), &cfg).ok);
        assert!(!judge_param(Autopilot::Px4, "COM_OF_LOSS_T", Some(10.0), &cfg).ok);
        assert!(!judge_param(Autopilot::ArduPilot, "GUID_TIMEOUT", Some(10.0), &cfg).ok);
        assert!(!judge_param(Autopilot::ArduPilot, "SERIAL2_PROTOCOL", Some(1.0), &cfg).ok);
        assert!(!judge_param(Autopilot::ArduPilot, "FS_GCS_ENABLE", None, &cfg).ok);
        let mut serial = RunConfig::default();
        serial.link.url = "serial:/dev/ttyAMA0:921600".into();
        assert!(judge_param(Autopilot::ArduPilot, "SERIAL2_BAUD", Some(921.0), &serial).ok);
        assert!(!judge_param(Autopilot::ArduPilot, "SERIAL2_BAUD", Some(57.0), &serial).ok);
    }

    #[test]
    fn versions_read_as_autopilots_print_them() {
        assert_eq!(firmware_version((1 << 24) | (15 << 16) | 255), "1.15.0 official");
        assert_eq!(firmware_version((4 << 24) | (5 << 16) | (7 << 8) | 192), "4.5.7 rc");
    }
}
