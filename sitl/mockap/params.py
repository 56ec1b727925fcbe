"""The mock's parameters and their encoding in the MAVLink parameter protocol.

Owns the parameter table of each flavour (names, types, PX4/ArduPilot defaults) and the
float-field encoding of PARAM_VALUE / PARAM_SET:

* PX4 encodes integers *bytewise*: the int32 bits are put into the float field
  (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE). MAVSDK decodes them that way for PX4.
* ArduPilot uses a C cast: the float field holds float(int) (PARAM_ENCODE_C_CAST).

Values are stored as Python int or float in their declared type. Units are the
autopilots' own (ArduPilot cm, cm/s, centidegrees).
"""

from __future__ import annotations

import math
import struct
from collections import OrderedDict
from typing import Dict, Iterator, Optional, Tuple

from .mav import mavlink

REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
INT32 = mavlink.MAV_PARAM_TYPE_INT32
INT16 = mavlink.MAV_PARAM_TYPE_INT16
INT8 = mavlink.MAV_PARAM_TYPE_INT8

# name, type, default
PX4_PARAMS = [
    ("MAV_SYS_ID", INT32, 1),
    ("MAV_FWDEXTSP", INT32, 1),
    ("SYS_AUTOSTART", INT32, 10015),
    ("CAL_ACC0_ID", INT32, 1310988),
    ("CAL_GYRO0_ID", INT32, 1310988),
    ("CAL_MAG0_ID", INT32, 197388),
    ("COM_RC_IN_MODE", INT32, 4),
    ("MIS_TAKEOFF_ALT", REAL32, 2.5),
    ("MPC_TKO_SPEED", REAL32, 1.5),
    ("MPC_LAND_SPEED", REAL32, 0.7),
    ("MPC_XY_VEL_MAX", REAL32, 12.0),
    ("MPC_XY_CRUISE", REAL32, 5.0),
    ("MPC_Z_VEL_MAX_UP", REAL32, 3.0),
    ("MPC_Z_VEL_MAX_DN", REAL32, 1.5),
    ("MPC_ACC_HOR", REAL32, 3.0),
    ("MPC_ACC_UP_MAX", REAL32, 4.0),
    ("MPC_ACC_DOWN_MAX", REAL32, 3.0),
    ("MPC_TILTMAX_AIR", REAL32, 45.0),
    ("MPC_THR_HOVER", REAL32, 0.5),
    ("MPC_XY_P", REAL32, 0.95),
    ("MPC_Z_P", REAL32, 1.0),
    ("MPC_YAWRAUTO_MAX", REAL32, 45.0),
    ("MC_YAWRATE_MAX", REAL32, 200.0),
    ("RTL_RETURN_ALT", REAL32, 30.0),
    ("COM_OF_LOSS_T", REAL32, 1.0),
    # Real PX4 defaults to 0 (Position), which needs RC; the mock has no RC, so its default
    # is 5 (Hold), what PX4 does without RC. 0/1/2 -> POSCTL/ALTCTL/STABILIZED, 3 RTL,
    # 4 Land, 5 Hold, 6 Terminate (modelled as disarm), 7 Disarm.
    ("COM_OBL_RC_ACT", INT32, 5),
    # What happens on RC loss in offboard (bit 2 set: ignored) and the companion port's MAVLink
    # instance (MAV_1 = TELEM2): only read (boxtrack doctor), not modelled.
    ("COM_RCL_EXCEPT", INT32, 0),
    ("MAV_1_CONFIG", INT32, 102),
    ("MAV_1_MODE", INT32, 2),
    ("MAV_1_RATE", INT32, 0),
    ("COM_DISARM_LAND", REAL32, 2.0),
    ("COM_DISARM_PRFLT", REAL32, 10.0),
]

ARDUPILOT_PARAMS = [
    ("SYSID_THISMAV", INT16, 1),
    ("GUID_TIMEOUT", REAL32, 3.0),
    ("GUID_OPTIONS", INT32, 0),
    # The GCS failsafe (ArduPilot's default: off) and TELEM2's protocol (2 = MAVLink 2) and
    # baud (57 = 57600): only read (boxtrack doctor), not modelled.
    ("FS_GCS_ENABLE", INT8, 0),
    ("SERIAL2_PROTOCOL", INT8, 2),
    ("SERIAL2_BAUD", INT32, 57),
    ("WPNAV_SPEED", REAL32, 1000.0),
    ("WPNAV_SPEED_UP", REAL32, 250.0),
    ("WPNAV_SPEED_DN", REAL32, 150.0),
    ("WPNAV_ACCEL", REAL32, 250.0),
    ("PILOT_ACCEL_Z", INT16, 250),
    ("PILOT_TKOFF_ALT", REAL32, 0.0),
    ("LAND_SPEED", INT16, 50),
    ("RTL_ALT", INT32, 1500),
    ("RTL_SPEED", INT16, 0),
    ("ANGLE_MAX", INT16, 3000),
    ("MOT_THST_HOVER", REAL32, 0.35),
    ("PSC_POSXY_P", REAL32, 1.0),
    ("PSC_POSZ_P", REAL32, 1.0),
    ("DISARM_DELAY", INT8, 10),
]


def _int_bits_to_float(i: int) -> float:
    return struct.unpack("<f", struct.pack("<i", int(i)))[0]


def _float_bits_to_int(f: float) -> int:
    return struct.unpack("<i", struct.pack("<f", f))[0]


class ParamStore:
    def __init__(self, flavour_name: str):
        table = PX4_PARAMS if flavour_name == "px4" else ARDUPILOT_PARAMS
        self.bytewise = flavour_name == "px4"
        self._p: "OrderedDict[str, Tuple[int, float]]" = OrderedDict()
        for name, ptype, default in table:
            self._p[name] = (ptype, default)

    def __contains__(self, name: str) -> bool:
        return name in self._p

    def __len__(self) -> int:
        return len(self._p)

    def get(self, name: str, default=None):
        e = self._p.get(name)
        return default if e is None else e[1]

    def f(self, name: str) -> float:
        return float(self._p[name][1])

    def set(self, name: str, value) -> bool:
        """Set by native value (from the command line or code). False if unknown."""
        if name not in self._p:
            return False
        ptype, _ = self._p[name]
        self._p[name] = (ptype, float(value) if ptype == REAL32 else int(round(float(value))))
        return True

    def index_of(self, name: str) -> int:
        return list(self._p.keys()).index(name)

    def by_index(self, i: int) -> Optional[str]:
        keys = list(self._p.keys())
        return keys[i] if 0 <= i < len(keys) else None

    def items(self) -> Iterator[Tuple[int, str]]:
        return enumerate(self._p.keys())

    # -- wire encoding ----------------------------------------------------------------------
    def wire_value(self, name: str) -> Tuple[float, int]:
        ptype, v = self._p[name]
        if ptype == REAL32:
            return float(v), ptype
        if self.bytewise:
            return _int_bits_to_float(v), ptype
        return float(v), ptype

    def set_from_wire(self, name: str, value: float, wire_type: int) -> bool:
        if name not in self._p:
            return False
        ptype, _ = self._p[name]
        if ptype == REAL32:
            if not math.isfinite(value):
                return False
            self._p[name] = (ptype, float(value))
        elif self.bytewise:
            self._p[name] = (ptype, _float_bits_to_int(value))
        else:
            if not math.isfinite(value):
                return False
            self._p[name] = (ptype, int(round(value)))
        return True

    def param_value_msg(self, name: str):
        value, ptype = self.wire_value(name)
        return mavlink.MAVLink_param_value_message(
            name.encode("ascii"), value, ptype, len(self._p), self.index_of(name))

    def snapshot(self) -> Dict[str, float]:
        return {k: v for k, (_, v) in self._p.items()}
