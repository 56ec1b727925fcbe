//! Autopilot flavours and vehicle classes: PX4 and ArduPilot, Copter / Plane / Rover, their
//! custom modes and mode commands.
//!
//! Owns: which autopilot we talk to (from `HEARTBEAT.autopilot`, overridable by config), which
//! vehicle class it flies (from `HEARTBEAT.type`), the encoding of `custom_mode` for each,
//! which modes accept our setpoints, the `MAV_CMD_DO_SET_MODE` parameters that request a
//! mode, and the decision that only multirotors are commanded. Must never: send anything or
//! keep state; it is a table with functions.
//!
//! # Public API
//! - `Autopilot { Px4, ArduPilot }`, `Autopilot::from_mav(MavAutopilot) -> Option<Autopilot>`
//! - `VehicleClass { Copter, Plane, Rover }`, `VehicleClass::from_mav(MavType) -> Option<_>`
//! - `Vehicle { autopilot, class }`:
//!   - `Vehicle::identify(Option<Autopilot>, MavType) -> Result<Vehicle, Unsupported>`: the
//!     gate for commanding; only `Copter` passes.
//!   - `Vehicle::classify(Autopilot, MavType) -> Option<Vehicle>`: any identified class, for
//!     decoding modes only (a Rover in HOLD must read as HOLD in the logs).
//!   - `is_commandable(custom_mode) -> bool` (supported class and its setpoint mode),
//!     `mode_of(custom_mode) -> Mode`, `custom_mode_for(ModeRequest) -> Option<u32>`,
//!     `mode_params(ModeRequest) -> Option<(f32, f32, f32)>` (`None`: the class has no such
//!     mode, e.g. LAND on a Rover)
//! - `Unsupported` (why `identify` refused; `Display` names the type), `.vehicle()` to decode
//!   the refused vehicle's modes
//! - `Mode { autopilot, class, custom_mode }`: `name()`, `Display`, `is_guided()` (the mode
//!   that accepts setpoints on that class), `is_commandable()` (and the class is supported)
//! - `Autopilot::is_commandable`, `mode_of`, `mode_params`, `custom_mode_for`: the Copter
//!   table (`Vehicle::copter(autopilot)`); kept for callers that predate `Vehicle`
//! - `px4_custom_mode(main, sub) -> u32`, `px4_decode(custom_mode) -> (main, sub)`
//! - `AutopilotConfig` (the `[autopilot]` section: flavour, system id, component id),
//!   `FlavourChoice`
//!
//! # Facts (notes/mavlink.md §2, §3; ArduPilot `ArduCopter/mode.h`, `ArduPlane/mode.h`,
//! `Rover/mode.h`, `Mode::Number`)
//! - PX4: `custom_mode = main << 16 | sub << 24`; OFFBOARD is main 6 (0x0006_0000 = 393216)
//!   on every vehicle type. DO_SET_MODE takes `param1 = 1` (custom mode enabled),
//!   `param2 = main`, `param3 = sub` (commander casts them to u8: never put the packed
//!   32-bit value in param2).
//! - ArduPilot: `custom_mode` is the mode number of the *vehicle's own firmware*, and the
//!   numbers differ: 4 is GUIDED on Copter, HOLD on Rover, ACRO on Plane; GUIDED is 15 on
//!   Plane and Rover. DO_SET_MODE takes `param1 = 1`, `param2 = number`. GUIDED_NOGPS (Copter
//!   20) is not commandable for velocity setpoints.
//! - boxtrack flies multirotors: Plane and Rover are decoded (so logs and refusals are right)
//!   but never commanded.

use mavlink::dialects::ardupilotmega::{MavAutopilot, MavType};
use serde::{Deserialize, Serialize};

use super::messages::AUTOPILOT_COMPONENT_ID;
use crate::config::{ConfigError, ConfigErrors, Validate};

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

/// ArduPilot Plane mode numbers (`Mode::Number` in ArduPlane/mode.h). The Q modes exist on
/// QuadPlane builds (the VTOL types).
pub mod plane {
    pub const MANUAL: u32 = 0;
    pub const CIRCLE: u32 = 1;
    pub const STABILIZE: u32 = 2;
    pub const TRAINING: u32 = 3;
    pub const ACRO: u32 = 4;
    pub const FLY_BY_WIRE_A: u32 = 5;
    pub const FLY_BY_WIRE_B: u32 = 6;
    pub const CRUISE: u32 = 7;
    pub const AUTOTUNE: u32 = 8;
    pub const AUTO: u32 = 10;
    pub const RTL: u32 = 11;
    pub const LOITER: u32 = 12;
    pub const TAKEOFF: u32 = 13;
    pub const AVOID_ADSB: u32 = 14;
    pub const GUIDED: u32 = 15;
    pub const INITIALISING: u32 = 16;
    pub const QSTABILIZE: u32 = 17;
    pub const QHOVER: u32 = 18;
    pub const QLOITER: u32 = 19;
    pub const QLAND: u32 = 20;
    pub const QRTL: u32 = 21;
    pub const QAUTOTUNE: u32 = 22;
    pub const QACRO: u32 = 23;
    pub const THERMAL: u32 = 24;
    pub const LOITER_ALT_QLAND: u32 = 25;
}

/// ArduPilot Rover (and boat) mode numbers (`Mode::Number` in Rover/mode.h).
pub mod rover {
    pub const MANUAL: u32 = 0;
    pub const ACRO: u32 = 1;
    pub const STEERING: u32 = 3;
    pub const HOLD: u32 = 4;
    pub const LOITER: u32 = 5;
    pub const FOLLOW: u32 = 6;
    pub const SIMPLE: u32 = 7;
    pub const DOCK: u32 = 8;
    pub const CIRCLE: u32 = 9;
    pub const AUTO: u32 = 10;
    pub const RTL: u32 = 11;
    pub const SMART_RTL: u32 = 12;
    pub const GUIDED: u32 = 15;
    pub const INITIALISING: u32 = 16;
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
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        if self.component_id == 0 {
            errors.push(ConfigError::new(
                ConfigError::key(key, "component_id"),
                "0 is the broadcast id, not a component (the autopilot is normally 1)",
            ));
        }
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
    /// Hold position: PX4 AUTO.LOITER (Hold), ArduPilot Copter LOITER (Plane LOITER, Rover
    /// HOLD).
    Hold,
    /// Land where it is (no such mode on ArduPilot Plane or Rover).
    Land,
    /// Return to launch.
    Rtl,
}

/// What kind of vehicle the autopilot flies, from `HEARTBEAT.type`. The ArduPilot mode
/// numbers depend on it (one firmware per class).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum VehicleClass {
    /// Multirotors and helicopters (ArduCopter): the only class boxtrack commands.
    Copter,
    /// Fixed wing and VTOL (ArduPlane, QuadPlane).
    Plane,
    /// Ground rovers and boats (ArduRover).
    Rover,
}

impl VehicleClass {
    /// The class of a HEARTBEAT's `type`; `None` for anything else (submarine, airship,
    /// GENERIC, a companion's ONBOARD_CONTROLLER, ...).
    pub fn from_mav(mav_type: MavType) -> Option<VehicleClass> {
        use MavType::*;
        match mav_type {
            MAV_TYPE_QUADROTOR | MAV_TYPE_HEXAROTOR | MAV_TYPE_OCTOROTOR | MAV_TYPE_TRICOPTER
            | MAV_TYPE_COAXIAL | MAV_TYPE_HELICOPTER | MAV_TYPE_DODECAROTOR | MAV_TYPE_DECAROTOR => {
                Some(VehicleClass::Copter)
            }
            MAV_TYPE_FIXED_WING
            | MAV_TYPE_VTOL_TAILSITTER_DUOROTOR
            | MAV_TYPE_VTOL_TAILSITTER_QUADROTOR
            | MAV_TYPE_VTOL_TILTROTOR
            | MAV_TYPE_VTOL_FIXEDROTOR
            | MAV_TYPE_VTOL_TAILSITTER
            | MAV_TYPE_VTOL_TILTWING
            | MAV_TYPE_VTOL_RESERVED5
            | MAV_TYPE_VTOL_GYRODYNE => Some(VehicleClass::Plane),
            MAV_TYPE_GROUND_ROVER | MAV_TYPE_SURFACE_BOAT => Some(VehicleClass::Rover),
            _ => None,
        }
    }

    /// Whether boxtrack commands this class: multirotors only (the controller, the body-rate
    /// loop and the mode logic assume a vehicle that hovers).
    pub fn is_supported(self) -> bool {
        self == VehicleClass::Copter
    }

    pub fn name(self) -> &'static str {
        match self {
            VehicleClass::Copter => "Copter",
            VehicleClass::Plane => "Plane",
            VehicleClass::Rover => "Rover",
        }
    }
}

impl std::fmt::Display for VehicleClass {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The vehicle on the other end: firmware and class, which together fix the mode numbers.
///
/// Built by `identify` (only for a class boxtrack commands) or by `classify` (any identified
/// class, to decode its modes). `is_commandable` is false for an unsupported class whatever
/// its mode, so a `Vehicle` built for decoding can never read as commandable.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Vehicle {
    pub autopilot: Autopilot,
    pub class: VehicleClass,
}

/// Why `Vehicle::identify` refused a vehicle. `Display` names the type and says why.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Unsupported {
    /// `None`: neither PX4 nor ArduPilot (and no `[autopilot] flavour` forced).
    pub autopilot: Option<Autopilot>,
    /// `HEARTBEAT.type` as received.
    pub mav_type: MavType,
    /// `None`: a type boxtrack does not know (neither Copter, Plane nor Rover).
    pub class: Option<VehicleClass>,
}

impl Unsupported {
    /// The refused vehicle as a mode decoder, if both firmware and class are known (for logs:
    /// "Rover in HOLD").
    pub fn vehicle(&self) -> Option<Vehicle> {
        Some(Vehicle { autopilot: self.autopilot?, class: self.class? })
    }
}

/// `MAV_TYPE_GROUND_ROVER` -> `GROUND_ROVER`.
fn mav_type_name(mav_type: MavType) -> String {
    let debug = format!("{mav_type:?}");
    debug.strip_prefix("MAV_TYPE_").map(str::to_owned).unwrap_or(debug)
}

impl std::fmt::Display for Unsupported {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let ty = mav_type_name(self.mav_type);
        match (self.autopilot, self.class) {
            (None, _) => write!(
                f,
                "vehicle type {ty} with an autopilot that is neither PX4 nor ArduPilot is not supported \
                 (set [autopilot] flavour if it is one of them); not commanding"
            ),
            (Some(ap), Some(class)) => write!(
                f,
                "vehicle type {ty} ({} {class}) is not supported: boxtrack commands multirotors only; not commanding",
                ap.name()
            ),
            (Some(ap), None) => write!(
                f,
                "vehicle type {ty} ({}, not a Copter, Plane or Rover) is not supported: boxtrack commands \
                 multirotors only; not commanding",
                ap.name()
            ),
        }
    }
}

impl std::error::Error for Unsupported {}

impl Vehicle {
    /// The vehicle boxtrack may command, from the flavour (`HEARTBEAT.autopilot` or the
    /// configured override) and `HEARTBEAT.type`. Refuses an unknown flavour, an unknown type,
    /// and every class but `Copter`.
    pub fn identify(autopilot: Option<Autopilot>, mav_type: MavType) -> Result<Vehicle, Unsupported> {
        let class = VehicleClass::from_mav(mav_type);
        match (autopilot, class) {
            (Some(autopilot), Some(class)) if class.is_supported() => Ok(Vehicle { autopilot, class }),
            _ => Err(Unsupported { autopilot, mav_type, class }),
        }
    }

    /// The vehicle as a mode decoder, for any identified class (supported or not); `None` if
    /// the type is not a Copter, Plane or Rover. Commanding goes through `identify`.
    pub fn classify(autopilot: Autopilot, mav_type: MavType) -> Option<Vehicle> {
        Some(Vehicle { autopilot, class: VehicleClass::from_mav(mav_type)? })
    }

    /// A multirotor on `autopilot` (the table `Autopilot::is_commandable` and friends use).
    pub const fn copter(autopilot: Autopilot) -> Vehicle {
        Vehicle { autopilot, class: VehicleClass::Copter }
    }

    /// Whether boxtrack may command this vehicle in `custom_mode`: the class is supported and
    /// the mode is its setpoint mode (PX4 offboard, ArduPilot Copter GUIDED).
    pub fn is_commandable(self, custom_mode: u32) -> bool {
        self.mode_of(custom_mode).is_commandable()
    }

    /// The decoded mode.
    pub fn mode_of(self, custom_mode: u32) -> Mode {
        Mode { autopilot: self.autopilot, class: self.class, custom_mode }
    }

    /// The `custom_mode` the HEARTBEAT reports once `req` has been entered; `None` if the
    /// class has no such mode (LAND on ArduPilot Plane and Rover).
    pub fn custom_mode_for(self, req: ModeRequest) -> Option<u32> {
        match self.autopilot {
            Autopilot::Px4 => {
                let (main, sub) = px4_main_sub(req);
                Some(px4_custom_mode(main, sub))
            }
            Autopilot::ArduPilot => ardupilot_number(self.class, req),
        }
    }

    /// `(param1, param2, param3)` of `MAV_CMD_DO_SET_MODE` requesting `req`; `None` if the
    /// class has no such mode.
    pub fn mode_params(self, req: ModeRequest) -> Option<(f32, f32, f32)> {
        // param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED for both.
        match self.autopilot {
            Autopilot::Px4 => {
                let (main, sub) = px4_main_sub(req);
                Some((1.0, main as f32, sub as f32))
            }
            Autopilot::ArduPilot => Some((1.0, ardupilot_number(self.class, req)? as f32, 0.0)),
        }
    }
}

/// PX4 `custom_mode` from main and sub mode.
pub const fn px4_custom_mode(main: u8, sub: u8) -> u32 {
    ((main as u32) << 16) | ((sub as u32) << 24)
}

/// PX4 `(main, sub)` from `custom_mode`.
pub const fn px4_decode(custom_mode: u32) -> (u8, u8) {
    (((custom_mode >> 16) & 0xFF) as u8, ((custom_mode >> 24) & 0xFF) as u8)
}

/// PX4's main and sub mode for `req`: the same on every vehicle type.
fn px4_main_sub(req: ModeRequest) -> (u8, u8) {
    match req {
        ModeRequest::Commandable => (px4::MAIN_OFFBOARD, 0),
        ModeRequest::Hold => (px4::MAIN_AUTO, px4::AUTO_LOITER),
        ModeRequest::Land => (px4::MAIN_AUTO, px4::AUTO_LAND),
        ModeRequest::Rtl => (px4::MAIN_AUTO, px4::AUTO_RTL),
    }
}

/// The ArduPilot mode number for `req` on `class`.
fn ardupilot_number(class: VehicleClass, req: ModeRequest) -> Option<u32> {
    match (class, req) {
        (VehicleClass::Copter, req) => Some(copter_number(req)),
        (VehicleClass::Plane, ModeRequest::Commandable) => Some(plane::GUIDED),
        (VehicleClass::Plane, ModeRequest::Hold) => Some(plane::LOITER),
        (VehicleClass::Plane, ModeRequest::Rtl) => Some(plane::RTL),
        (VehicleClass::Rover, ModeRequest::Commandable) => Some(rover::GUIDED),
        (VehicleClass::Rover, ModeRequest::Hold) => Some(rover::HOLD),
        (VehicleClass::Rover, ModeRequest::Rtl) => Some(rover::RTL),
        // A plane lands through AUTO or QLAND (VTOL only); a rover does not land.
        (VehicleClass::Plane | VehicleClass::Rover, ModeRequest::Land) => None,
    }
}

/// The ArduCopter mode number for `req`: a multirotor has every mode boxtrack asks for.
fn copter_number(req: ModeRequest) -> u32 {
    match req {
        ModeRequest::Commandable => copter::GUIDED,
        ModeRequest::Hold => copter::LOITER,
        ModeRequest::Land => copter::LAND,
        ModeRequest::Rtl => copter::RTL,
    }
}

/// A decoded flight mode, for logs and STATUSTEXT.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Mode {
    pub autopilot: Autopilot,
    pub class: VehicleClass,
    pub custom_mode: u32,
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

    pub fn name(self) -> &'static str {
        match self {
            Autopilot::Px4 => "PX4",
            Autopilot::ArduPilot => "ArduPilot",
        }
    }

    /// Whether a *multirotor* in `custom_mode` accepts our setpoints (the Copter table; the
    /// vehicle's class is not checked: use `Vehicle::identify` then `Vehicle::is_commandable`).
    pub fn is_commandable(self, custom_mode: u32) -> bool {
        Vehicle::copter(self).is_commandable(custom_mode)
    }

    /// The `custom_mode` a multirotor's HEARTBEAT reports once `req` has been entered.
    pub fn custom_mode_for(self, req: ModeRequest) -> u32 {
        match self {
            Autopilot::Px4 => {
                let (main, sub) = px4_main_sub(req);
                px4_custom_mode(main, sub)
            }
            Autopilot::ArduPilot => copter_number(req),
        }
    }

    /// `(param1, param2, param3)` of `MAV_CMD_DO_SET_MODE` requesting `req` of a multirotor.
    pub fn mode_params(self, req: ModeRequest) -> (f32, f32, f32) {
        match self {
            Autopilot::Px4 => {
                let (main, sub) = px4_main_sub(req);
                (1.0, main as f32, sub as f32)
            }
            Autopilot::ArduPilot => (1.0, copter_number(req) as f32, 0.0),
        }
    }

    /// The decoded mode of a multirotor.
    pub fn mode_of(self, custom_mode: u32) -> Mode {
        Vehicle::copter(self).mode_of(custom_mode)
    }
}

impl Mode {
    /// A human name such as `OFFBOARD`, `AUTO.LOITER`, `GUIDED`, `HOLD`, or `MODE(123)` if
    /// unknown. ArduPilot names are those of the vehicle's class.
    pub fn name(&self) -> std::borrow::Cow<'static, str> {
        let known = match self.autopilot {
            Autopilot::Px4 => px4_name(self.custom_mode),
            Autopilot::ArduPilot => ardupilot_name(self.class, self.custom_mode),
        };
        match known {
            Some(n) => n.into(),
            None => format!("MODE({})", self.custom_mode).into(),
        }
    }

    /// Whether this is the class's setpoint mode (PX4 offboard, ArduPilot GUIDED), whether
    /// or not boxtrack commands the class.
    pub fn is_guided(&self) -> bool {
        match self.autopilot {
            Autopilot::Px4 => px4_decode(self.custom_mode).0 == px4::MAIN_OFFBOARD,
            Autopilot::ArduPilot => Some(self.custom_mode) == ardupilot_number(self.class, ModeRequest::Commandable),
        }
    }

    /// Whether boxtrack may command the vehicle in this mode: the setpoint mode of a supported
    /// class.
    pub fn is_commandable(&self) -> bool {
        self.class.is_supported() && self.is_guided()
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

fn ardupilot_name(class: VehicleClass, custom_mode: u32) -> Option<&'static str> {
    match class {
        VehicleClass::Copter => copter_name(custom_mode),
        VehicleClass::Plane => plane_name(custom_mode),
        VehicleClass::Rover => rover_name(custom_mode),
    }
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

fn plane_name(custom_mode: u32) -> Option<&'static str> {
    Some(match custom_mode {
        plane::MANUAL => "MANUAL",
        plane::CIRCLE => "CIRCLE",
        plane::STABILIZE => "STABILIZE",
        plane::TRAINING => "TRAINING",
        plane::ACRO => "ACRO",
        plane::FLY_BY_WIRE_A => "FBWA",
        plane::FLY_BY_WIRE_B => "FBWB",
        plane::CRUISE => "CRUISE",
        plane::AUTOTUNE => "AUTOTUNE",
        plane::AUTO => "AUTO",
        plane::RTL => "RTL",
        plane::LOITER => "LOITER",
        plane::TAKEOFF => "TAKEOFF",
        plane::AVOID_ADSB => "AVOID_ADSB",
        plane::GUIDED => "GUIDED",
        plane::INITIALISING => "INITIALISING",
        plane::QSTABILIZE => "QSTABILIZE",
        plane::QHOVER => "QHOVER",
        plane::QLOITER => "QLOITER",
        plane::QLAND => "QLAND",
        plane::QRTL => "QRTL",
        plane::QAUTOTUNE => "QAUTOTUNE",
        plane::QACRO => "QACRO",
        plane::THERMAL => "THERMAL",
        plane::LOITER_ALT_QLAND => "LOITER_ALT_QLAND",
        _ => return None,
    })
}

fn rover_name(custom_mode: u32) -> Option<&'static str> {
    Some(match custom_mode {
        rover::MANUAL => "MANUAL",
        rover::ACRO => "ACRO",
        rover::STEERING => "STEERING",
        rover::HOLD => "HOLD",
        rover::LOITER => "LOITER",
        rover::FOLLOW => "FOLLOW",
        rover::SIMPLE => "SIMPLE",
        rover::DOCK => "DOCK",
        rover::CIRCLE => "CIRCLE",
        rover::AUTO => "AUTO",
        rover::RTL => "RTL",
        rover::SMART_RTL => "SMART_RTL",
        rover::GUIDED => "GUIDED",
        rover::INITIALISING => "INITIALISING",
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

    const ROVER: MavType = MavType::MAV_TYPE_GROUND_ROVER;
    const PLANE: MavType = MavType::MAV_TYPE_FIXED_WING;
    const QUAD: MavType = MavType::MAV_TYPE_QUADROTOR;

    #[test]
    fn vehicle_class_from_heartbeat_type() {
        use MavType::*;
        for t in [
            MAV_TYPE_QUADROTOR,
            MAV_TYPE_HEXAROTOR,
            MAV_TYPE_OCTOROTOR,
            MAV_TYPE_TRICOPTER,
            MAV_TYPE_COAXIAL,
            MAV_TYPE_HELICOPTER,
            MAV_TYPE_DODECAROTOR,
            MAV_TYPE_DECAROTOR,
        ] {
            assert_eq!(VehicleClass::from_mav(t), Some(VehicleClass::Copter), "{t:?}");
        }
        for t in [MAV_TYPE_FIXED_WING, MAV_TYPE_VTOL_TILTROTOR, MAV_TYPE_VTOL_TAILSITTER_QUADROTOR] {
            assert_eq!(VehicleClass::from_mav(t), Some(VehicleClass::Plane), "{t:?}");
        }
        for t in [MAV_TYPE_GROUND_ROVER, MAV_TYPE_SURFACE_BOAT] {
            assert_eq!(VehicleClass::from_mav(t), Some(VehicleClass::Rover), "{t:?}");
        }
        for t in [MAV_TYPE_SUBMARINE, MAV_TYPE_GENERIC, MAV_TYPE_ONBOARD_CONTROLLER, MAV_TYPE_AIRSHIP] {
            assert_eq!(VehicleClass::from_mav(t), None, "{t:?}");
        }
    }

    #[test]
    fn custom_mode_4_is_guided_only_on_a_copter() {
        // WHY: ArduPilot's 4 is Copter GUIDED, Rover HOLD and Plane ACRO; reading a Rover in
        // HOLD as GUIDED would make boxtrack stream setpoints to a parked rover.
        let copter = Vehicle::identify(Some(Autopilot::ArduPilot), QUAD).unwrap();
        assert!(copter.is_commandable(copter::GUIDED));
        assert_eq!(copter.mode_of(4).name(), "GUIDED");

        let rover = Vehicle::classify(Autopilot::ArduPilot, ROVER).unwrap();
        assert_eq!(rover.mode_of(rover::HOLD).name(), "HOLD");
        assert!(!rover.mode_of(4).is_guided() && !rover.is_commandable(4));

        let plane = Vehicle::classify(Autopilot::ArduPilot, PLANE).unwrap();
        assert_eq!(plane.mode_of(plane::ACRO).to_string(), "ACRO");
        assert!(!plane.mode_of(4).is_guided() && !plane.is_commandable(4));
    }

    #[test]
    fn plane_and_rover_guided_15_decode_as_guided_but_are_refused() {
        for (ty, class) in [(PLANE, VehicleClass::Plane), (ROVER, VehicleClass::Rover)] {
            let v = Vehicle::classify(Autopilot::ArduPilot, ty).unwrap();
            assert_eq!(v.class, class);
            let m = v.mode_of(15);
            assert_eq!(m.name(), "GUIDED");
            assert!(m.is_guided(), "{class}");
            assert!(!m.is_commandable() && !v.is_commandable(15), "{class} is never commanded");
            assert_eq!(v.custom_mode_for(ModeRequest::Commandable), Some(15));
            assert_eq!(v.custom_mode_for(ModeRequest::Rtl), Some(11));
            assert_eq!(v.custom_mode_for(ModeRequest::Land), None, "{class} has no LAND");
            let err = Vehicle::identify(Some(Autopilot::ArduPilot), ty).unwrap_err();
            assert_eq!(err.class, Some(class));
            assert_eq!(err.vehicle(), Some(v), "the refusal still decodes modes");
        }
        let rover = Vehicle::classify(Autopilot::ArduPilot, ROVER).unwrap();
        assert_eq!(rover.mode_params(ModeRequest::Hold), Some((1.0, 4.0, 0.0)));
        assert_eq!(rover.mode_of(rover::SMART_RTL).name(), "SMART_RTL");
        let plane = Vehicle::classify(Autopilot::ArduPilot, PLANE).unwrap();
        assert_eq!(plane.mode_params(ModeRequest::Hold), Some((1.0, 12.0, 0.0)));
        assert_eq!(plane.mode_of(plane::AUTO).name(), "AUTO");
    }

    #[test]
    fn px4_offboard_is_main_6_on_every_class_but_only_a_copter_is_commanded() {
        for ty in [QUAD, ROVER, PLANE] {
            let v = Vehicle::classify(Autopilot::Px4, ty).unwrap();
            assert!(v.mode_of(393_216).is_guided());
            assert_eq!(v.mode_of(393_216).name(), "OFFBOARD");
            assert_eq!(v.mode_params(ModeRequest::Commandable), Some((1.0, 6.0, 0.0)));
            assert_eq!(v.is_commandable(393_216), ty == QUAD);
        }
        let copter = Vehicle::identify(Some(Autopilot::Px4), MavType::MAV_TYPE_HEXAROTOR).unwrap();
        assert_eq!(copter, Vehicle::copter(Autopilot::Px4));
        let err = Vehicle::identify(Some(Autopilot::Px4), ROVER).unwrap_err();
        assert_eq!(
            err.to_string(),
            "vehicle type GROUND_ROVER (PX4 Rover) is not supported: boxtrack commands multirotors only; not commanding"
        );
    }

    #[test]
    fn refusals_name_the_type() {
        let msg = |ap, ty| Vehicle::identify(ap, ty).unwrap_err().to_string();
        assert_eq!(
            msg(Some(Autopilot::ArduPilot), ROVER),
            "vehicle type GROUND_ROVER (ArduPilot Rover) is not supported: boxtrack commands multirotors only; \
             not commanding"
        );
        assert_eq!(
            msg(Some(Autopilot::ArduPilot), PLANE),
            "vehicle type FIXED_WING (ArduPilot Plane) is not supported: boxtrack commands multirotors only; \
             not commanding"
        );
        let boat = msg(Some(Autopilot::ArduPilot), MavType::MAV_TYPE_SURFACE_BOAT);
        assert!(boat.starts_with("vehicle type SURFACE_BOAT (ArduPilot Rover)"), "{boat}");
        let sub = msg(Some(Autopilot::ArduPilot), MavType::MAV_TYPE_SUBMARINE);
        assert!(sub.starts_with("vehicle type SUBMARINE (ArduPilot, not a Copter, Plane or Rover)"), "{sub}");
        assert!(sub.contains("multirotors only"), "{sub}");
        let unknown = msg(None, QUAD);
        assert!(unknown.starts_with("vehicle type QUADROTOR with an autopilot that is neither PX4 nor ArduPilot"), "{unknown}");
        assert_eq!(Vehicle::identify(None, QUAD).unwrap_err().vehicle(), None);
    }

    #[test]
    fn the_autopilot_table_is_the_copter_table() {
        for ap in [Autopilot::Px4, Autopilot::ArduPilot] {
            let v = Vehicle::copter(ap);
            for req in [ModeRequest::Commandable, ModeRequest::Hold, ModeRequest::Land, ModeRequest::Rtl] {
                assert_eq!(Some(ap.custom_mode_for(req)), v.custom_mode_for(req));
                assert_eq!(Some(ap.mode_params(req)), v.mode_params(req));
            }
            for m in [0, 4, 5, 15, 393_216] {
                assert_eq!(ap.is_commandable(m), v.is_commandable(m));
                assert_eq!(ap.mode_of(m), v.mode_of(m));
            }
        }
    }
}
