//! Builders for every message boxtrack sends, with every field set explicitly.
//!
//! Owns: the exact content of our HEARTBEAT, setpoints, commands and STATUSTEXT. Must never:
//! use `..Default::default()` (the generated bitflag defaults are NOT empty:
//! `MavModeFlag::default()` is SAFETY_ARMED, `PositionTargetTypemask::default()` is X_IGNORE),
//! send anything, or let a non-finite number into a setpoint (builders return an error).
//!
//! # Public API
//! - `OUR_COMPONENT_ID = 191` (MAV_COMP_ID_ONBOARD_COMPUTER), `AUTOPILOT_COMPONENT_ID = 1`
//! - `Target { system, component }`, `Target::autopilot(sysid)`
//! - `heartbeat()`
//! - `velocity_setpoint(target, time_boot_ms, &Setpoint) -> Result<MavMessage, NonFinite>`
//!   (SET_POSITION_TARGET_LOCAL_NED, MAV_FRAME_LOCAL_NED, `type_mask` 1479)
//! - `body_rate_setpoint(target, time_boot_ms, w_b_radps, thrust) -> Result<_, NonFinite>`
//!   (SET_ATTITUDE_TARGET, `type_mask` 128 = ATTITUDE_IGNORE, q = identity)
//! - `command_long(target, MavCmd, [f32; 7])`, `set_mode(target, Autopilot, ModeRequest)`,
//!   `set_message_interval(target, msg_id, interval_us)`, `arm_disarm(target, arm)`
//! - `statustext(MavSeverity, &str)` (truncated to 50 bytes at a character boundary)
//! - `timesync_request(t_unix_us)`: TIMESYNC with `tc1 = 0`, `ts1` = our UNIX time in ns, so
//!   the reply carries our send time back (`vehicle::VehicleTracker` uses it, no state kept)
//!
//! Ignored setpoint fields are 0, not NaN: PX4 replaces ignored axes by NaN itself and
//! ArduPilot never reads an ignored group (notes/mavlink.md §2, §3), and zeros keep the
//! tlog readable by every tool.

use mavlink::dialects::ardupilotmega::{
    AttitudeTargetTypemask, MavAutopilot, MavCmd, MavFrame, MavMessage, MavModeFlag, MavSeverity,
    MavState, MavType, PositionTargetTypemask, COMMAND_LONG_DATA, HEARTBEAT_DATA,
    SET_ATTITUDE_TARGET_DATA, SET_POSITION_TARGET_LOCAL_NED_DATA, STATUSTEXT_DATA, TIMESYNC_DATA,
};
use nalgebra::{UnitQuaternion, Vector3};

use super::flavour::{Autopilot, ModeRequest};
use crate::controller::Setpoint;

/// Our component id: MAV_COMP_ID_ONBOARD_COMPUTER.
pub const OUR_COMPONENT_ID: u8 = 191;
/// The autopilot's component id: MAV_COMP_ID_AUTOPILOT1.
pub const AUTOPILOT_COMPONENT_ID: u8 = 1;

/// `type_mask` for velocity + yaw rate: ignore position (1|2|4), acceleration (64|128|256)
/// and yaw (1024); use vx, vy, vz and yaw_rate. 0x05C7 = 1479 (PX4 and ArduPilot docs).
pub const VELOCITY_YAW_RATE_MASK: u16 = 0x05C7;
/// `type_mask` for body rates + thrust: ATTITUDE_IGNORE only.
pub const BODY_RATES_MASK: u8 = 128;
/// STATUSTEXT text field length (bytes).
pub const STATUSTEXT_LEN: usize = 50;

/// Where a command goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Target {
    pub system: u8,
    pub component: u8,
}

impl Target {
    /// The autopilot component of `system`.
    pub const fn autopilot(system: u8) -> Target {
        Target { system, component: AUTOPILOT_COMPONENT_ID }
    }
}

/// A setpoint builder was given a non-finite number; `what` names the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("refusing to encode a non-finite {what}")]
pub struct NonFinite {
    pub what: &'static str,
}

fn finite_f32(what: &'static str, v: f64) -> Result<f32, NonFinite> {
    let x = v as f32;
    if x.is_finite() {
        Ok(x)
    } else {
        Err(NonFinite { what })
    }
}

/// Our HEARTBEAT: an onboard controller, not an autopilot (mavlink.io heartbeat service).
pub fn heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

/// SET_POSITION_TARGET_LOCAL_NED with a NED velocity and a yaw rate, everything else ignored.
pub fn velocity_setpoint(target: Target, time_boot_ms: u32, sp: &Setpoint) -> Result<MavMessage, NonFinite> {
    let vx = finite_f32("velocity north", sp.v_ned_mps.x)?;
    let vy = finite_f32("velocity east", sp.v_ned_mps.y)?;
    let vz = finite_f32("velocity down", sp.v_ned_mps.z)?;
    let yaw_rate = finite_f32("yaw rate", sp.yaw_rate_radps)?;
    Ok(MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
        time_boot_ms,
        x: 0.0,
        y: 0.0,
        z: 0.0,
        vx,
        vy,
        vz,
        afx: 0.0,
        afy: 0.0,
        afz: 0.0,
        yaw: 0.0,
        yaw_rate,
        type_mask: PositionTargetTypemask::from_bits_retain(VELOCITY_YAW_RATE_MASK),
        target_system: target.system,
        target_component: target.component,
        coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
    }))
}

/// SET_ATTITUDE_TARGET with body rates (FRD, rad/s) and thrust, attitude ignored.
///
/// `thrust` is what the autopilot expects: PX4 normalised thrust 0..1; ArduPilot a climb
/// rate 0..1 (0.5 = hold) unless GUID_OPTIONS bit 3 is set (notes/mavlink.md §3).
pub fn body_rate_setpoint(
    target: Target,
    time_boot_ms: u32,
    w_b_radps: &Vector3<f64>,
    thrust: f64,
) -> Result<MavMessage, NonFinite> {
    Ok(MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
        time_boot_ms,
        q: [1.0, 0.0, 0.0, 0.0],
        body_roll_rate: finite_f32("roll rate", w_b_radps.x)?,
        body_pitch_rate: finite_f32("pitch rate", w_b_radps.y)?,
        body_yaw_rate: finite_f32("yaw rate", w_b_radps.z)?,
        thrust: finite_f32("thrust", thrust)?,
        target_system: target.system,
        target_component: target.component,
        type_mask: AttitudeTargetTypemask::from_bits_retain(BODY_RATES_MASK),
    }))
}

/// `type_mask` for an attitude + thrust setpoint: the three body rates ignored.
pub const ATTITUDE_ONLY_MASK: u8 = 1 | 2 | 4;

/// SET_ATTITUDE_TARGET with attitude `q_nb` (body → NED) and `thrust`, body rates ignored:
/// what the core sends to level the vehicle when it cannot close a rate loop.
pub fn attitude_setpoint(target: Target, time_boot_ms: u32, q_nb: &UnitQuaternion<f64>, thrust: f64) -> Result<MavMessage, NonFinite> {
    let q = q_nb.quaternion();
    Ok(MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
        time_boot_ms,
        q: [finite_f32("q.w", q.w)?, finite_f32("q.x", q.i)?, finite_f32("q.y", q.j)?, finite_f32("q.z", q.k)?],
        body_roll_rate: 0.0,
        body_pitch_rate: 0.0,
        body_yaw_rate: 0.0,
        thrust: finite_f32("thrust", thrust)?,
        target_system: target.system,
        target_component: target.component,
        type_mask: AttitudeTargetTypemask::from_bits_retain(ATTITUDE_ONLY_MASK),
    }))
}

/// MAV_CMD_REQUEST_MESSAGE for `message_id` (e.g. HOME_POSITION), to the requester.
pub fn request_message(target: Target, message_id: u32) -> MavMessage {
    command_long(target, MavCmd::MAV_CMD_REQUEST_MESSAGE, [message_id as f32, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
}

/// COMMAND_LONG with `params` = param1..param7 and confirmation 0.
pub fn command_long(target: Target, command: MavCmd, params: [f32; 7]) -> MavMessage {
    let [param1, param2, param3, param4, param5, param6, param7] = params;
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1,
        param2,
        param3,
        param4,
        param5,
        param6,
        param7,
        command,
        target_system: target.system,
        target_component: target.component,
        confirmation: 0,
    })
}

/// MAV_CMD_DO_SET_MODE asking `autopilot` for `req` (parameters from `flavour`).
pub fn set_mode(target: Target, autopilot: Autopilot, req: ModeRequest) -> MavMessage {
    let (p1, p2, p3) = autopilot.mode_params(req);
    command_long(target, MavCmd::MAV_CMD_DO_SET_MODE, [p1, p2, p3, 0.0, 0.0, 0.0, 0.0])
}

/// MAV_CMD_SET_MESSAGE_INTERVAL: stream `message_id` every `interval_us` µs (−1 disables,
/// 0 = the autopilot's default). param7 = 0: to the requester's link.
pub fn set_message_interval(target: Target, message_id: u32, interval_us: f32) -> MavMessage {
    command_long(
        target,
        MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
        [message_id as f32, interval_us, 0.0, 0.0, 0.0, 0.0, 0.0],
    )
}

/// MAV_CMD_COMPONENT_ARM_DISARM (never forced).
pub fn arm_disarm(target: Target, arm: bool) -> MavMessage {
    command_long(
        target,
        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        [if arm { 1.0 } else { 0.0 }, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    )
}

/// STATUSTEXT; text longer than 50 bytes is cut at the last character boundary that fits.
pub fn statustext(severity: MavSeverity, text: &str) -> MavMessage {
    let mut end = text.len().min(STATUSTEXT_LEN);
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    MavMessage::STATUSTEXT(STATUSTEXT_DATA { severity, text: text[..end].into() })
}

/// A TIMESYNC request: `tc1 = 0`, `ts1` = our UNIX time (ns). PX4 and ArduPilot answer with
/// `tc1` = their boot time (ns) and our `ts1` echoed (notes/mavlink.md §5). Without the
/// MAVLink 2 extension fields the request is not targeted; autopilots answer it anyway.
pub fn timesync_request(t_unix_us: u64) -> MavMessage {
    MavMessage::TIMESYNC(TIMESYNC_DATA { tc1: 0, ts1: (t_unix_us as i64).saturating_mul(1000) })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use mavlink::{MAVLinkV2MessageRaw, MavHeader, MavlinkVersion, Message};

    /// Serialises `msg` into a MAVLink 2 frame and decodes it back, as a receiver would.
    pub(crate) fn roundtrip(msg: &MavMessage) -> MavMessage {
        let mut raw = MAVLinkV2MessageRaw::new();
        raw.serialize_message(MavHeader { system_id: 1, component_id: 191, sequence: 7 }, msg);
        assert!(raw.has_valid_crc::<MavMessage>());
        MavMessage::parse(MavlinkVersion::V2, raw.message_id(), raw.payload()).expect("decodes")
    }

    #[test]
    fn heartbeat_is_an_onboard_controller_with_no_mode_flags() {
        let MavMessage::HEARTBEAT(h) = roundtrip(&heartbeat()) else { panic!("not a heartbeat") };
        assert_eq!(h.mavtype, MavType::MAV_TYPE_ONBOARD_CONTROLLER);
        assert_eq!(h.autopilot, MavAutopilot::MAV_AUTOPILOT_INVALID);
        assert_eq!(h.base_mode.bits(), 0, "base_mode must be empty (the default is ARMED)");
        assert_eq!(h.custom_mode, 0);
        assert_eq!(h.system_status, MavState::MAV_STATE_ACTIVE);
        assert_eq!(h.mavlink_version, 3);
    }

    #[test]
    fn velocity_setpoint_uses_mask_1479_in_local_ned() {
        let sp = Setpoint { v_ned_mps: Vector3::new(1.5, -2.0, 0.25), yaw_rate_radps: 0.3 };
        let msg = velocity_setpoint(Target::autopilot(7), 1234, &sp).unwrap();
        let MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) = roundtrip(&msg) else { panic!() };
        assert_eq!(d.type_mask.bits(), 1479);
        assert_eq!(d.coordinate_frame, MavFrame::MAV_FRAME_LOCAL_NED);
        assert_eq!((d.target_system, d.target_component), (7, 1));
        assert_eq!(d.time_boot_ms, 1234);
        assert_eq!((d.vx, d.vy, d.vz, d.yaw_rate), (1.5, -2.0, 0.25, 0.3));
        assert_eq!((d.x, d.y, d.z, d.afx, d.afy, d.afz, d.yaw), (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0));
    }

    #[test]
    fn setpoints_refuse_non_finite_values() {
        let sp = Setpoint { v_ned_mps: Vector3::new(f64::NAN, 0.0, 0.0), yaw_rate_radps: 0.0 };
        assert_eq!(velocity_setpoint(Target::autopilot(1), 0, &sp).unwrap_err().what, "velocity north");
        let sp = Setpoint { v_ned_mps: Vector3::zeros(), yaw_rate_radps: f64::INFINITY };
        assert!(velocity_setpoint(Target::autopilot(1), 0, &sp).is_err());
        // Finite in f64 but not in f32.
        let sp = Setpoint { v_ned_mps: Vector3::new(0.0, 1e300, 0.0), yaw_rate_radps: 0.0 };
        assert!(velocity_setpoint(Target::autopilot(1), 0, &sp).is_err());
        assert!(body_rate_setpoint(Target::autopilot(1), 0, &Vector3::zeros(), f64::NAN).is_err());
    }

    #[test]
    fn body_rate_setpoint_ignores_attitude_only() {
        let msg = body_rate_setpoint(Target::autopilot(3), 99, &Vector3::new(0.1, -0.2, 0.3), 0.55).unwrap();
        let MavMessage::SET_ATTITUDE_TARGET(d) = roundtrip(&msg) else { panic!() };
        assert_eq!(d.type_mask.bits(), 128);
        assert_eq!(d.q, [1.0, 0.0, 0.0, 0.0]);
        assert_eq!((d.body_roll_rate, d.body_pitch_rate, d.body_yaw_rate), (0.1, -0.2, 0.3));
        assert_eq!(d.thrust, 0.55);
        assert_eq!((d.target_system, d.target_component, d.time_boot_ms), (3, 1, 99));
    }

    #[test]
    fn mode_commands_per_flavour() {
        let MavMessage::COMMAND_LONG(c) =
            roundtrip(&set_mode(Target::autopilot(1), Autopilot::Px4, ModeRequest::Commandable))
        else {
            panic!()
        };
        assert_eq!(c.command, MavCmd::MAV_CMD_DO_SET_MODE);
        assert_eq!((c.param1, c.param2, c.param3), (1.0, 6.0, 0.0));
        assert_eq!((c.param4, c.param5, c.param6, c.param7, c.confirmation), (0.0, 0.0, 0.0, 0.0, 0));
        assert_eq!((c.target_system, c.target_component), (1, 1));
        let MavMessage::COMMAND_LONG(c) =
            roundtrip(&set_mode(Target::autopilot(2), Autopilot::ArduPilot, ModeRequest::Commandable))
        else {
            panic!()
        };
        assert_eq!((c.param1, c.param2, c.param3), (1.0, 4.0, 0.0));
        assert_eq!(c.target_system, 2);
    }

    #[test]
    fn message_interval_command() {
        let MavMessage::COMMAND_LONG(c) = roundtrip(&set_message_interval(Target::autopilot(1), 30, 20_000.0))
        else {
            panic!()
        };
        assert_eq!(c.command, MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL);
        assert_eq!(c.command as u32, 511);
        assert_eq!((c.param1, c.param2, c.param3, c.param7), (30.0, 20_000.0, 0.0, 0.0));
        let MavMessage::COMMAND_LONG(c) = roundtrip(&arm_disarm(Target::autopilot(1), true)) else { panic!() };
        assert_eq!((c.command as u32, c.param1, c.param2), (400, 1.0, 0.0));
    }

    #[test]
    fn statustext_truncates_at_a_character_boundary() {
        let MavMessage::STATUSTEXT(s) = roundtrip(&statustext(MavSeverity::MAV_SEVERITY_WARNING, "target lost"))
        else {
            panic!()
        };
        assert_eq!(s.severity, MavSeverity::MAV_SEVERITY_WARNING);
        assert_eq!(s.text.to_str().unwrap(), "target lost");
        // 49 ASCII bytes then a 2-byte character: the character must not be split.
        let long = format!("{}é and more", "a".repeat(49));
        let MavMessage::STATUSTEXT(s) = statustext(MavSeverity::MAV_SEVERITY_INFO, &long) else { panic!() };
        assert_eq!(s.text.to_str().unwrap(), "a".repeat(49));
        let exact = "b".repeat(60);
        let MavMessage::STATUSTEXT(s) = roundtrip(&statustext(MavSeverity::MAV_SEVERITY_INFO, &exact)) else {
            panic!()
        };
        assert_eq!(s.text.to_str().unwrap(), "b".repeat(50));
    }
}
