//! Autopilot flavours: PX4 and ArduPilot Copter, their custom modes and mode commands.
//!
//! Owns: which autopilot we talk to (from `HEARTBEAT.autopilot`, overridable by config), the
//! encoding of `custom_mode` for each, which modes accept our setpoints, and the
//! `MAV_CMD_DO_SET_MODE` parameters that request a mode. Must never: send anything or keep
//! state; it is a table with functions.
//!
//! # Public API
//! - `Autopilot { Px4, ArduPilot }`, `Autopilot::from_mav(MavAutopilot) -> Option<Autopilot>`
//! - `Autopilot::is_commandable(custom_mode) -> bool` (PX4 offboard, ArduPilot GUIDED)
//! - `Autopilot::mode_of(custom_mode) -> Mode`, `Mode::name() -> &str`
//! - `Autopilot::mode_params(ModeRequest) -> (f32, f32, f32)` (param1..3 of DO_SET_MODE) and
//!   `Autopilot::custom_mode_for(ModeRequest) -> u32` (what the HEARTBEAT shows once switched)
//! - `px4_custom_mode(main, sub) -> u32`, `px4_decode(custom_mode) -> (main, sub)`
//! - `AutopilotConfig` (the `[autopilot]` section: flavour, system id, component id),
//!   `FlavourChoice`
//!
//! # Facts (notes/mavlink.md §2, §3)
//! - PX4: `custom_mode = main << 16 | sub << 24`; OFFBOARD is main 6 (0x0006_0000 = 393216).
//!   DO_SET_MODE takes `param1 = 1` (custom mode enabled), `param2 = main`, `param3 = sub`
//!   (commander casts them to u8: never put the packed 32-bit value in param2).
//! - ArduPilot Copter: `custom_mode` is the mode number (GUIDED 4, LOITER 5, RTL 6, LAND 9);
//!   DO_SET_MODE takes `param1 = 1`, `param2 = number`. Only Copter numbers are used:
//!   boxtrack flies multirotors. GUIDED_NOGPS (20) is not commandable for velocity setpoints.

use mavlink::dialects::ardupilotmega::MavAutopilot;
use serde::{Deserialize, Serialize};

use super::messages::AUTOPILOT_COMPONENT_ID;
use crate::config::{ConfigError, Validate};

/// PX4 main modes.
pub mod px4 {
    pub const MAIN_MANUAL: u8 = 1;
    pub const MAIN_ALTCTL: u8 = 2;
    pub const MAIN_POSCTL: u8 = 3;
    pub const MAIN_AUTO: u8 = 4;
    pub const MAIN_ACRO: u8 = 5;
    pub const MAIN_OFFBOARD: u8 = 6;
    pub const MAIN_STABILIZED: u8 = 7;
    pub const MAIN_RATTITUDE: u8 = 8;
    /// AUTO sub-modes.
    pub const AUTO_READY: u8 = 1;
    pub const AUTO_TAKEOFF: u8 = 2;
    pub const AUTO_LOITER: u8 = 3;
    pub const AUTO_MISSION: u8 = 4;
    pub const AUTO_RTL: u8 = 5;
    pub const AUTO_LAND: u8 = 6;
}

/// ArduPilot Copter mode numbers (`Mode::Number` in ArduCopter/mode.h).
pub mod copter {
    pub const STABILIZE: u32 = 0;
    pub const ACRO: u32 = 1;
    pub const ALT_HOLD: u32 = 2;
    pub const AUTO: u32 = 3;
    pub const GUIDED: u32 = 4;
    pub const LOITER: u32 = 5;
    pub const RTL: u32 = 6;
    pub const CIRCLE: u32 = 7;
    pub const LAND: u32 = 9;
    pub const POSHOLD: u32 = 16;
    pub const BRAKE: u32 = 17;
    pub const SMART_RTL: u32 = 21;
    pub const GUIDED_NOGPS: u32 = 20;
}

/// The autopilot firmware on the other end of the link.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Autopilot {
    Px4,
    #[serde(alias = "ardupilotmega")]
    ArduPilot,
}

/// Which autopilot the vehicle runs, as configured.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum FlavourChoice {
    /// From HEARTBEAT.autopilot (MAV_AUTOPILOT_PX4 or MAV_AUTOPILOT_ARDUPILOTMEGA).
    #[default]
    Auto,
    Px4,
    Ardupilot,
}

/// The `[autopilot]` section: which autopilot boxtrack serves.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AutopilotConfig {
    /// `auto`, `px4` or `ardupilot`. Default `auto`.
    pub flavour: FlavourChoice,
    /// The vehicle's MAVLink system id; 0 = the first autopilot heard (HEARTBEAT with
    /// autopilot ≠ INVALID from `component_id`), locked for the run. Frames from any other
    /// system are dropped and counted. Default 0.
    pub system_id: u8,
    /// The autopilot's component id. Default 1 (MAV_COMP_ID_AUTOPILOT1).
    pub component_id: u8,
}

impl Default for AutopilotConfig {
    fn default() -> Self {
        Self { flavour: FlavourChoice::Auto, system_id: 0, component_id: AUTOPILOT_COMPONENT_ID }
    }
}

impl Validate for AutopilotConfig {
    fn validate(&self, key: &str) -> Result<(), ConfigError> {
        if self.component_id == 0 {
            return Err(ConfigError::new(
                ConfigError::key(key, "component_id"),
                "0 is the broadcast id, not a component (the autopilot is normally 1)",
            ));
        }
        Ok(())
    }
}

impl AutopilotConfig {
    /// The configured system id, `None` for "the first autopilot heard".
    pub fn system(&self) -> Option<u8> {
        (self.system_id != 0).then_some(self.system_id)
    }

    /// The flavour forced by the configuration, `None` for `auto`.
    pub fn forced(&self) -> Option<Autopilot> {
        match self.flavour {
            FlavourChoice::Auto => None,
            FlavourChoice::Px4 => Some(Autopilot::Px4),
            FlavourChoice::Ardupilot => Some(Autopilot::ArduPilot),
        }
    }
}

/// A mode boxtrack may ask for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModeRequest {
    /// The mode that accepts our setpoints: PX4 offboard, ArduPilot GUIDED.
    Commandable,
    /// Hold position: PX4 AUTO.LOITER (Hold), ArduPilot LOITER.
    Hold,
    /// Land where it is.
    Land,
    /// Return to launch.
    Rtl,
}

/// A decoded flight mode, for logs and STATUSTEXT.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Mode {
    pub autopilot: Autopilot,
    pub custom_mode: u32,
}

/// PX4 `custom_mode` from main and sub mode.
pub const fn px4_custom_mode(main: u8, sub: u8) -> u32 {
    ((main as u32) << 16) | ((sub as u32) << 24)
}

/// PX4 `(main, sub)` from `custom_mode`.
pub const fn px4_decode(custom_mode: u32) -> (u8, u8) {
    (((custom_mode >> 16) & 0xFF) as u8, ((custom_mode >> 24) & 0xFF) as u8)
}

impl Autopilot {
    /// The flavour of a HEARTBEAT's `autopilot` field; `None` for anything we cannot command
    /// (including `MAV_AUTOPILOT_INVALID`, which every non-autopilot component sends).
    pub fn from_mav(autopilot: MavAutopilot) -> Option<Autopilot> {
        match autopilot {
            MavAutopilot::MAV_AUTOPILOT_PX4 => Some(Autopilot::Px4),
            MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA => Some(Autopilot::ArduPilot),
            _ => None,
        }
    }

    /// Whether the vehicle in `custom_mode` accepts our setpoints.
    pub fn is_commandable(self, custom_mode: u32) -> bool {
        match self {
            Autopilot::Px4 => px4_decode(custom_mode).0 == px4::MAIN_OFFBOARD,
            Autopilot::ArduPilot => custom_mode == copter::GUIDED,
        }
    }

    /// The `custom_mode` the HEARTBEAT reports once `req` has been entered.
    pub fn custom_mode_for(self, req: ModeRequest) -> u32 {
        match self {
            Autopilot::Px4 => {
                let (main, sub) = self.px4_main_sub(req);
                px4_custom_mode(main, sub)
            }
            Autopilot::ArduPilot => match req {
                ModeRequest::Commandable => copter::GUIDED,
                ModeRequest::Hold => copter::LOITER,
                ModeRequest::Land => copter::LAND,
                ModeRequest::Rtl => copter::RTL,
            },
        }
    }

    fn px4_main_sub(self, req: ModeRequest) -> (u8, u8) {
        match req {
            ModeRequest::Commandable => (px4::MAIN_OFFBOARD, 0),
            ModeRequest::Hold => (px4::MAIN_AUTO, px4::AUTO_LOITER),
            ModeRequest::Land => (px4::MAIN_AUTO, px4::AUTO_LAND),
            ModeRequest::Rtl => (px4::MAIN_AUTO, px4::AUTO_RTL),
        }
    }

    /// `(param1, param2, param3)` of `MAV_CMD_DO_SET_MODE` requesting `req`.
    pub fn mode_params(self, req: ModeRequest) -> (f32, f32, f32) {
        // param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED for both.
        match self {
            Autopilot::Px4 => {
                let (main, sub) = self.px4_main_sub(req);
                (1.0, main as f32, sub as f32)
            }
            Autopilot::ArduPilot => (1.0, self.custom_mode_for(req) as f32, 0.0),
        }
    }

    /// The decoded mode.
    pub fn mode_of(self, custom_mode: u32) -> Mode {
        Mode { autopilot: self, custom_mode }
    }
}

impl Mode {
    /// A human name such as `OFFBOARD`, `AUTO.LOITER`, `GUIDED`, or `MODE(123)` if unknown.
    pub fn name(&self) -> std::borrow::Cow<'static, str> {
        let known = match self.autopilot {
            Autopilot::Px4 => px4_name(self.custom_mode),
            Autopilot::ArduPilot => copter_name(self.custom_mode),
        };
        match known {
            Some(n) => n.into(),
            None => format!("MODE({})", self.custom_mode).into(),
        }
    }

    pub fn is_commandable(&self) -> bool {
        self.autopilot.is_commandable(self.custom_mode)
    }
}

impl std::fmt::Display for Mode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.name())
    }
}

fn px4_name(custom_mode: u32) -> Option<&'static str> {
    let (main, sub) = px4_decode(custom_mode);
    Some(match (main, sub) {
        (px4::MAIN_MANUAL, _) => "MANUAL",
        (px4::MAIN_ALTCTL, _) => "ALTCTL",
        (px4::MAIN_POSCTL, _) => "POSCTL",
        (px4::MAIN_AUTO, px4::AUTO_READY) => "AUTO.READY",
        (px4::MAIN_AUTO, px4::AUTO_TAKEOFF) => "AUTO.TAKEOFF",
        (px4::MAIN_AUTO, px4::AUTO_LOITER) => "AUTO.LOITER",
        (px4::MAIN_AUTO, px4::AUTO_MISSION) => "AUTO.MISSION",
        (px4::MAIN_AUTO, px4::AUTO_RTL) => "AUTO.RTL",
        (px4::MAIN_AUTO, px4::AUTO_LAND) => "AUTO.LAND",
        (px4::MAIN_AUTO, _) => "AUTO",
        (px4::MAIN_ACRO, _) => "ACRO",
        (px4::MAIN_OFFBOARD, _) => "OFFBOARD",
        (px4::MAIN_STABILIZED, _) => "STABILIZED",
        (px4::MAIN_RATTITUDE, _) => "RATTITUDE",
        _ => return None,
    })
}

fn copter_name(custom_mode: u32) -> Option<&'static str> {
    Some(match custom_mode {
        copter::STABILIZE => "STABILIZE",
        copter::ACRO => "ACRO",
        copter::ALT_HOLD => "ALT_HOLD",
        copter::AUTO => "AUTO",
        copter::GUIDED => "GUIDED",
        copter::LOITER => "LOITER",
        copter::RTL => "RTL",
        copter::CIRCLE => "CIRCLE",
        copter::LAND => "LAND",
        copter::POSHOLD => "POSHOLD",
        copter::BRAKE => "BRAKE",
        copter::GUIDED_NOGPS => "GUIDED_NOGPS",
        copter::SMART_RTL => "SMART_RTL",
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn px4_offboard_is_main_6_in_the_third_byte() {
        // notes/mavlink.md §2: Offboard is 0x00060000 = 393216.
        assert_eq!(Autopilot::Px4.custom_mode_for(ModeRequest::Commandable), 393_216);
        assert!(Autopilot::Px4.is_commandable(393_216));
        assert!(!Autopilot::Px4.is_commandable(px4_custom_mode(px4::MAIN_AUTO, px4::AUTO_LOITER)));
        assert_eq!(px4_decode(px4_custom_mode(4, 6)), (4, 6));
    }

    #[test]
    fn px4_mode_command_uses_main_and_sub_not_the_packed_value() {
        assert_eq!(Autopilot::Px4.mode_params(ModeRequest::Commandable), (1.0, 6.0, 0.0));
        assert_eq!(Autopilot::Px4.mode_params(ModeRequest::Land), (1.0, 4.0, 6.0));
        assert_eq!(Autopilot::Px4.mode_params(ModeRequest::Rtl), (1.0, 4.0, 5.0));
        assert_eq!(Autopilot::Px4.mode_params(ModeRequest::Hold), (1.0, 4.0, 3.0));
    }

    #[test]
    fn ardupilot_guided_is_4_and_only_guided_is_commandable() {
        let ap = Autopilot::ArduPilot;
        assert_eq!(ap.mode_params(ModeRequest::Commandable), (1.0, 4.0, 0.0));
        assert_eq!(ap.mode_params(ModeRequest::Hold), (1.0, 5.0, 0.0));
        assert_eq!(ap.mode_params(ModeRequest::Rtl), (1.0, 6.0, 0.0));
        assert_eq!(ap.mode_params(ModeRequest::Land), (1.0, 9.0, 0.0));
        assert!(ap.is_commandable(4));
        for m in [0, 2, 5, 6, 9, copter::GUIDED_NOGPS] {
            assert!(!ap.is_commandable(m), "mode {m}");
        }
    }

    #[test]
    fn names_and_flavour_detection() {
        assert_eq!(Autopilot::Px4.mode_of(393_216).name(), "OFFBOARD");
        assert_eq!(Autopilot::Px4.mode_of(px4_custom_mode(4, 3)).name(), "AUTO.LOITER");
        assert_eq!(Autopilot::ArduPilot.mode_of(4).to_string(), "GUIDED");
        assert_eq!(Autopilot::ArduPilot.mode_of(99).name(), "MODE(99)");
        assert_eq!(Autopilot::from_mav(MavAutopilot::MAV_AUTOPILOT_PX4), Some(Autopilot::Px4));
        assert_eq!(
            Autopilot::from_mav(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA),
            Some(Autopilot::ArduPilot)
        );
        assert_eq!(Autopilot::from_mav(MavAutopilot::MAV_AUTOPILOT_INVALID), None);
    }
}
