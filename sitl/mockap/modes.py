"""The two autopilot flavours: flight-mode names, custom-mode encoding, and what each mode does.

PX4 packs ``custom_mode = main << 16 | sub << 24`` (px4_custom_mode.h); MAV_CMD_DO_SET_MODE
carries main in param2 and sub in param3 (cast to uint8), the same on every vehicle type.
ArduPilot's custom_mode is the plain Mode::Number, in param2 of DO_SET_MODE and in
SET_MODE.custom_mode, and the numbers are those of the vehicle's firmware: 4 is GUIDED on
Copter but HOLD on Rover and ACRO on Plane, whose GUIDED is 15 (ArduCopter/mode.h,
Rover/mode.h, ArduPlane/mode.h).

``--vehicle-type`` (``VEHICLE_TYPES``) picks HEARTBEAT.type and, for ArduPilot, the mode table
(ArduCopter, ArduRover, ArduPlane). The kinematics stay a multirotor's: a rover or plane mock
exists to check that a companion reads the heartbeat right and refuses the vehicle, not to
drive or fly like one.

Every mode maps onto one *behaviour* the mock knows how to fly:

* ``hold``     -- hold position and yaw (PX4 Hold, ArduPilot LOITER/BRAKE). The pilot modes
                  (PX4 POSCTL/ALTCTL/MANUAL/STABILIZED/ACRO, ArduPilot STABILIZE/ALT_HOLD/
                  POSHOLD/ACRO) also hold: the mock has no RC, so its "pilot" keeps the
                  sticks centred.
* ``takeoff``  -- climb to the takeoff altitude (PX4 AUTO.TAKEOFF, then Hold).
* ``land``     -- descend at the land speed and disarm after touchdown.
* ``rtl``      -- climb to the return altitude, fly home, land.
* ``external`` -- follow the companion's setpoints (PX4 OFFBOARD, ArduPilot GUIDED).

Rover and Plane have no LAND mode (``land_mode = ""``): MAV_CMD_NAV_LAND is unsupported there.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional, Tuple

from .mav import mavlink

HOLD, TAKEOFF, LAND, RTL, EXTERNAL = "hold", "takeoff", "land", "rtl", "external"

# --vehicle-type -> HEARTBEAT.type
VEHICLE_TYPES: Dict[str, int] = {
    "quadrotor": mavlink.MAV_TYPE_QUADROTOR,
    "rover": mavlink.MAV_TYPE_GROUND_ROVER,
    "plane": mavlink.MAV_TYPE_FIXED_WING,
}


@dataclass(frozen=True)
class Mode:
    name: str
    custom_mode: int  # as in HEARTBEAT.custom_mode
    behaviour: str
    armable: bool = True  # may the vehicle be armed in this mode


def px4_custom(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


class Flavour:
    """Base class; see Px4 and ArduCopter."""

    name = ""
    autopilot_type = 0
    mav_type = mavlink.MAV_TYPE_QUADROTOR  # HEARTBEAT.type; set per instance by flavour()
    external_mode = ""  # OFFBOARD / GUIDED
    hold_mode = ""
    land_mode = ""
    rtl_mode = ""
    takeoff_mode = ""  # the mode the vehicle is in while a takeoff command climbs
    ground_start_mode = ""
    air_start_mode = ""
    modes: Dict[str, Mode] = {}
    aliases: Dict[str, str] = {}

    def mode(self, name: str) -> Mode:
        return self.modes[name]

    def lookup(self, text: str) -> Optional[Mode]:
        """A mode by name or alias, case-insensitive (for --pilot-mode-change etc.)."""
        key = text.strip().upper()
        key = self.aliases.get(key, key)
        return self.modes.get(key)

    def by_custom_mode(self, custom_mode: int) -> Optional[Mode]:
        for m in self.modes.values():
            if m.custom_mode == custom_mode:
                return m
        return None

    def from_do_set_mode(self, p1: float, p2: float, p3: float) -> Tuple[Optional[Mode], str]:
        raise NotImplementedError

    def from_set_mode_msg(self, base_mode: int, custom_mode: int) -> Tuple[Optional[Mode], str]:
        raise NotImplementedError


class Px4(Flavour):
    name = "px4"
    autopilot_type = mavlink.MAV_AUTOPILOT_PX4
    MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_ACRO, MAIN_OFFBOARD, MAIN_STABILIZED = (
        1, 2, 3, 4, 5, 6, 7)
    SUB_READY, SUB_TAKEOFF, SUB_LOITER, SUB_MISSION, SUB_RTL, SUB_LAND = 1, 2, 3, 4, 5, 6

    modes = {
        m.name: m
        for m in [
            Mode("MANUAL", px4_custom(1), HOLD),
            Mode("ALTCTL", px4_custom(2), HOLD),
            Mode("POSCTL", px4_custom(3), HOLD),
            Mode("ACRO", px4_custom(5), HOLD),
            Mode("OFFBOARD", px4_custom(6), EXTERNAL),
            Mode("STABILIZED", px4_custom(7), HOLD),
            Mode("HOLD", px4_custom(4, 3), HOLD),  # AUTO.LOITER
            Mode("TAKEOFF", px4_custom(4, 2), TAKEOFF),
            Mode("LAND", px4_custom(4, 6), LAND),
            Mode("RTL", px4_custom(4, 5), RTL, armable=False),
        ]
    }
    aliases = {
        "AUTO.LOITER": "HOLD", "LOITER": "HOLD", "AUTO.TAKEOFF": "TAKEOFF",
        "AUTO.LAND": "LAND", "AUTO.RTL": "RTL", "RETURN": "RTL", "POSITION": "POSCTL",
        "ALTITUDE": "ALTCTL", "STABILIZE": "STABILIZED",
    }
    external_mode = "OFFBOARD"
    hold_mode = "HOLD"
    land_mode = "LAND"
    rtl_mode = "RTL"
    takeoff_mode = "TAKEOFF"
    ground_start_mode = "HOLD"
    air_start_mode = "HOLD"

    def from_do_set_mode(self, p1, p2, p3):
        if not (int(p1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
            return None, "base mode without CUSTOM_MODE_ENABLED is not supported"
        main, sub = int(p2) & 0xFF, int(p3) & 0xFF  # PX4 casts to uint8
        return self._from_main_sub(main, sub)

    def from_set_mode_msg(self, base_mode, custom_mode):
        if not (base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
            return None, "base mode without CUSTOM_MODE_ENABLED is not supported"
        return self._from_main_sub((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)

    def _from_main_sub(self, main, sub):
        if main == self.MAIN_AUTO:
            if sub in (0, self.SUB_LOITER, self.SUB_READY):
                return self.modes["HOLD"], ""
            if sub == self.SUB_MISSION:
                return None, "missions are not modelled"
            m = self.by_custom_mode(px4_custom(main, sub))
            return (m, "") if m else (None, f"AUTO sub mode {sub} not supported")
        m = self.by_custom_mode(px4_custom(main, 0))
        return (m, "") if m else (None, f"main mode {main} not supported")


class ArduCopter(Flavour):
    name = "ardupilot"
    autopilot_type = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    modes = {
        m.name: m
        for m in [
            Mode("STABILIZE", 0, HOLD),
            Mode("ACRO", 1, HOLD),
            Mode("ALT_HOLD", 2, HOLD),
            Mode("GUIDED", 4, EXTERNAL),
            Mode("LOITER", 5, HOLD),
            Mode("RTL", 6, RTL, armable=False),
            Mode("LAND", 9, LAND, armable=False),
            Mode("POSHOLD", 16, HOLD),
            Mode("BRAKE", 17, HOLD),
        ]
    }
    aliases = {"HOLD": "LOITER", "OFFBOARD": "GUIDED", "POSCTL": "POSHOLD", "ALTCTL": "ALT_HOLD"}
    external_mode = "GUIDED"
    hold_mode = "LOITER"
    land_mode = "LAND"
    rtl_mode = "RTL"
    takeoff_mode = "GUIDED"  # ArduPilot takes off inside GUIDED and stays there
    ground_start_mode = "STABILIZE"
    air_start_mode = "LOITER"

    def from_do_set_mode(self, p1, p2, p3):
        if not (int(p1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
            return None, "only custom modes are supported"
        return self._from_number(int(p2))

    def from_set_mode_msg(self, base_mode, custom_mode):
        return self._from_number(int(custom_mode))

    def _from_number(self, n):
        m = self.by_custom_mode(n)
        return (m, "") if m else (None, f"mode {n} not supported by the mock")


class ArduRover(ArduCopter):
    """ArduPilot Rover numbers (Rover/mode.h). HOLD is 4, the number that is GUIDED on Copter."""

    modes = {
        m.name: m
        for m in [
            Mode("MANUAL", 0, HOLD),
            Mode("ACRO", 1, HOLD),
            Mode("STEERING", 3, HOLD),
            Mode("HOLD", 4, HOLD),
            Mode("LOITER", 5, HOLD),
            Mode("AUTO", 10, HOLD),  # missions are not modelled
            Mode("RTL", 11, RTL, armable=False),
            Mode("SMART_RTL", 12, RTL, armable=False),
            Mode("GUIDED", 15, EXTERNAL),
        ]
    }
    aliases = {"OFFBOARD": "GUIDED", "POSCTL": "HOLD"}
    hold_mode = "HOLD"
    land_mode = ""
    ground_start_mode = "MANUAL"
    air_start_mode = "HOLD"


class ArduPlane(ArduCopter):
    """ArduPilot Plane numbers (ArduPlane/mode.h). 4 is ACRO, GUIDED is 15."""

    modes = {
        m.name: m
        for m in [
            Mode("MANUAL", 0, HOLD),
            Mode("CIRCLE", 1, HOLD),
            Mode("STABILIZE", 2, HOLD),
            Mode("ACRO", 4, HOLD),
            Mode("FBWA", 5, HOLD),
            Mode("FBWB", 6, HOLD),
            Mode("CRUISE", 7, HOLD),
            Mode("AUTO", 10, HOLD),  # missions are not modelled
            Mode("RTL", 11, RTL, armable=False),
            Mode("LOITER", 12, HOLD),
            Mode("GUIDED", 15, EXTERNAL),
        ]
    }
    aliases = {"OFFBOARD": "GUIDED", "HOLD": "LOITER", "FLY_BY_WIRE_A": "FBWA", "FLY_BY_WIRE_B": "FBWB"}
    hold_mode = "LOITER"
    land_mode = ""
    ground_start_mode = "MANUAL"
    air_start_mode = "LOITER"


def flavour(name: str, vehicle_type: str = "quadrotor") -> Flavour:
    """The mode table of autopilot `name` flying a `vehicle_type` (a VEHICLE_TYPES key)."""
    if vehicle_type not in VEHICLE_TYPES:
        raise ValueError(f"unknown vehicle type {vehicle_type!r} (one of {', '.join(VEHICLE_TYPES)})")
    if name == "px4":
        fl: Flavour = Px4()  # PX4's custom_mode encoding does not depend on the vehicle type
    else:
        fl = {"quadrotor": ArduCopter, "rover": ArduRover, "plane": ArduPlane}[vehicle_type]()
    fl.mav_type = VEHICLE_TYPES[vehicle_type]
    return fl
