"""Decoding of external setpoints by the real autopilots' rules.

Owns how SET_POSITION_TARGET_LOCAL_NED and SET_ATTITUDE_TARGET are interpreted, copied
from PX4 ``mavlink_receiver.cpp`` and ArduPilot ``GCS_MAVLink_Copter.cpp`` (see
shared/notes/mavlink.md sections 2 and 3):

PX4 -- frames MAV_FRAME_LOCAL_NED (1) and MAV_FRAME_BODY_NED (8) only, anything else is
rejected with a STATUSTEXT and does not count as offboard signal; LOCAL_NED takes each axis
whose IGNORE bit is clear; BODY_NED ignores position, uses the velocity only if none of
VX/VY/VZ is ignored and rotates it by yaw only; FORCE with acceleration is rejected; a
message that sets no position, velocity or acceleration is "invalid" (no signal).
SET_ATTITUDE_TARGET: attitude unless ATTITUDE_IGNORE, else body rates if roll and pitch
rates are used; thrust 0..1 normalised.

ArduPilot -- frames 1, 7, 8, 9; any other frame stops the vehicle; pos/vel/acc groups are
ignored if *any* of their bits is set; pos+vel, vel(+acc), acc, or pos alone are accepted,
any other combination stops the vehicle; body frames rotate x/y by heading, offset frames
add the current position, yaw is relative in body frames. SET_ATTITUDE_TARGET: throttle
must be used, the quaternion must be unit length unless ignored, body rates all or none;
thrust is a climb rate (0.5 = hold) unless GUID_OPTIONS bit 3.

Both: the message is ignored unless target_system is the mock's sysid or 0 (and
target_component 1 or 0).

``decode_*`` return a ``Decoded`` whose ``sp`` is the setpoint resolved into local NED at
receive time, or None with ``action`` "ignore" / "reject" / "stop" and a reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Optional

from .kinematics import VehicleState, wrap_pi, yaw_rotate, quat_to_euler
from .mav import mavlink

M = mavlink
X_IGN, Y_IGN, Z_IGN = 1, 2, 4
VX_IGN, VY_IGN, VZ_IGN = 8, 16, 32
AX_IGN, AY_IGN, AZ_IGN = 64, 128, 256
FORCE = 512
YAW_IGN, YAW_RATE_IGN = 1024, 2048
POS_BITS = X_IGN | Y_IGN | Z_IGN
VEL_BITS = VX_IGN | VY_IGN | VZ_IGN
ACC_BITS = AX_IGN | AY_IGN | AZ_IGN

ATT_ROLL_RATE_IGN, ATT_PITCH_RATE_IGN, ATT_YAW_RATE_IGN = 1, 2, 4
ATT_THRUST_BODY_SET, ATT_THROTTLE_IGN, ATT_ATTITUDE_IGN = 32, 64, 128

FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED, FRAME_BODY_OFFSET_NED = 1, 7, 8, 9


@dataclass
class Setpoint:
    """A setpoint resolved into local NED. Axes are None when not commanded."""

    kind: str  # "posvel" or "attitude"
    t: float  # receive time (mock boot seconds)
    pos: Optional[List[Optional[float]]] = None
    vel: Optional[List[Optional[float]]] = None
    acc: Optional[List[Optional[float]]] = None
    yaw: Optional[float] = None
    yaw_rate: Optional[float] = None
    # attitude kind
    rates: Optional[tuple] = None
    attitude: Optional[tuple] = None
    thrust: float = 0.0
    climb_rate_thrust: bool = False
    hold_yaw: Optional[float] = None  # set by the autopilot when applied

    @property
    def uses_velocity_like(self) -> bool:
        """True for the demands ArduPilot times out (velocity, acceleration, angles)."""
        if self.kind == "attitude":
            return True
        has_pos = self.pos is not None and any(v is not None for v in self.pos)
        return not has_pos


@dataclass
class Decoded:
    sp: Optional[Setpoint]
    action: str  # "accept", "ignore" (not for us), "reject" (PX4: no signal), "stop" (AP)
    reason: str = ""


def _f(v: float) -> Optional[float]:
    return float(v) if math.isfinite(v) else None


def target_ok(msg, sysid: int) -> bool:
    return msg.target_system in (sysid, 0) and msg.target_component in (1, 0)


def decode_position_target(flavour: str, msg, state: VehicleState, t: float, sysid: int) -> Decoded:
    if not target_ok(msg, sysid):
        return Decoded(None, "ignore", f"target {msg.target_system}/{msg.target_component}")
    if flavour == "px4":
        return _px4_position_target(msg, state, t)
    return _ap_position_target(msg, state, t)


def _px4_position_target(msg, s: VehicleState, t: float) -> Decoded:
    m, frame = msg.type_mask, msg.coordinate_frame
    if frame == FRAME_LOCAL_NED:
        pos = [None if m & X_IGN else _f(msg.x), None if m & Y_IGN else _f(msg.y),
               None if m & Z_IGN else _f(msg.z)]
        vel = [None if m & VX_IGN else _f(msg.vx), None if m & VY_IGN else _f(msg.vy),
               None if m & VZ_IGN else _f(msg.vz)]
        acc = [None if m & AX_IGN else _f(msg.afx), None if m & AY_IGN else _f(msg.afy),
               None if m & AZ_IGN else _f(msg.afz)]
    elif frame == FRAME_BODY_NED:
        pos = [None, None, None]
        if m & VEL_BITS:
            vel = [None, None, None]
        else:
            n, e = yaw_rotate(s.yaw, msg.vx, msg.vy)
            vel = [_f(n), _f(e), _f(msg.vz)]
        if m & ACC_BITS:
            acc = [None, None, None]
        else:
            # PX4 rotates body accelerations by the full attitude; yaw-only is close enough
            # for the small tilts of a hovering vehicle.
            n, e = yaw_rotate(s.yaw, msg.afx, msg.afy)
            acc = [_f(n), _f(e), _f(msg.afz)]
    else:
        return Decoded(None, "reject",
                       f"SET_POSITION_TARGET_LOCAL_NED coordinate frame {frame} unsupported")
    yaw = None if m & YAW_IGN else _f(msg.yaw)
    yaw_rate = None if m & YAW_RATE_IGN else _f(msg.yaw_rate)
    has = [any(v is not None for v in g) for g in (pos, vel, acc)]
    if has[2] and (m & FORCE):
        return Decoded(None, "reject", "SET_POSITION_TARGET_LOCAL_NED force not supported")
    if not any(has):
        return Decoded(None, "reject", "SET_POSITION_TARGET_LOCAL_NED invalid")
    sp = Setpoint("posvel", t, pos=pos if has[0] else None, vel=vel if has[1] else None,
                  acc=acc if has[2] else None, yaw=yaw, yaw_rate=yaw_rate)
    return Decoded(sp, "accept")


def _ap_position_target(msg, s: VehicleState, t: float) -> Decoded:
    m, frame = msg.type_mask, msg.coordinate_frame
    if frame not in (FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED, FRAME_BODY_OFFSET_NED):
        return Decoded(None, "stop", f"coordinate frame {frame} unsupported")
    pos_ign, vel_ign, acc_ign = bool(m & POS_BITS), bool(m & VEL_BITS), bool(m & ACC_BITS)
    yaw_ign, yaw_rate_ign, force = bool(m & YAW_IGN), bool(m & YAW_RATE_IGN), bool(m & FORCE)
    if force and not acc_ign:
        return Decoded(None, "reject", "force setpoints not supported")
    body = frame in (FRAME_BODY_NED, FRAME_BODY_OFFSET_NED)
    offset = frame in (FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED, FRAME_BODY_OFFSET_NED)
    pos = vel = acc = None
    if not pos_ign:
        x, y, z = msg.x, msg.y, msg.z
        if not all(math.isfinite(v) for v in (x, y, z)):
            return Decoded(None, "stop", "position not finite")
        if body:
            x, y = yaw_rotate(s.yaw, x, y)
        if offset:
            x, y, z = x + s.x, y + s.y, z + s.z
        pos = [x, y, z]
    if not vel_ign:
        vx, vy, vz = msg.vx, msg.vy, msg.vz
        if not all(math.isfinite(v) for v in (vx, vy, vz)) or math.sqrt(vx * vx + vy * vy + vz * vz) > 1000.0:
            return Decoded(None, "stop", "velocity not valid")
        if body:
            vx, vy = yaw_rotate(s.yaw, vx, vy)
        vel = [vx, vy, vz]
    if not acc_ign:
        ax, ay, az = msg.afx, msg.afy, msg.afz
        if not all(math.isfinite(v) for v in (ax, ay, az)):
            return Decoded(None, "stop", "acceleration not valid")
        if body:
            ax, ay = yaw_rotate(s.yaw, ax, ay)
        acc = [ax, ay, az]
    yaw = None
    if not yaw_ign and math.isfinite(msg.yaw):
        yaw = wrap_pi(msg.yaw + (s.yaw if body else 0.0))
    yaw_rate = None if yaw_rate_ign or not math.isfinite(msg.yaw_rate) else float(msg.yaw_rate)
    ok = ((pos is not None and vel is not None) or (pos is None and vel is not None)
          or (pos is None and vel is None and acc is not None)
          or (pos is not None and vel is None and acc is None))
    if not ok:
        return Decoded(None, "stop", "type_mask combination not supported")
    if pos is not None and vel is None:
        acc = None
    return Decoded(Setpoint("posvel", t, pos=pos, vel=vel, acc=acc, yaw=yaw, yaw_rate=yaw_rate), "accept")


def decode_attitude_target(flavour: str, msg, state: VehicleState, t: float, sysid: int,
                           ap_thrust_is_thrust: bool = False) -> Decoded:
    if not target_ok(msg, sysid):
        return Decoded(None, "ignore", f"target {msg.target_system}/{msg.target_component}")
    m = msg.type_mask
    q = tuple(msg.q)
    if flavour == "px4":
        use_att = not (m & ATT_ATTITUDE_IGN)
        use_rates = not (m & ATT_ROLL_RATE_IGN) and not (m & ATT_PITCH_RATE_IGN)
        thrust = 0.0 if (m & ATT_THROTTLE_IGN) else max(0.0, min(1.0, float(msg.thrust)))
        yaw_rate = None if (m & ATT_YAW_RATE_IGN) else _f(msg.body_yaw_rate)
        if use_att:
            n = math.sqrt(sum(c * c for c in q))
            if not (n > 1e-6 and math.isfinite(n)):
                return Decoded(None, "reject", "attitude quaternion invalid")
            att = quat_to_euler(tuple(c / n for c in q))
            return Decoded(Setpoint("attitude", t, attitude=att, yaw_rate=yaw_rate, thrust=thrust), "accept")
        if use_rates:
            rates = (_f(msg.body_roll_rate) or 0.0, _f(msg.body_pitch_rate) or 0.0, yaw_rate or 0.0)
            return Decoded(Setpoint("attitude", t, rates=rates, thrust=thrust), "accept")
        return Decoded(None, "reject", "neither attitude nor body rates set")
    # ArduPilot
    if m & ATT_THROTTLE_IGN:
        return Decoded(None, "stop", "throttle ignored")
    att = None
    if not (m & ATT_ATTITUDE_IGN):
        n = math.sqrt(sum(c * c for c in q))
        if not (math.isfinite(n) and abs(n - 1.0) <= 1e-3):
            return Decoded(None, "stop", "attitude quaternion not unit length")
        att = quat_to_euler(q)
    ign = [bool(m & b) for b in (ATT_ROLL_RATE_IGN, ATT_PITCH_RATE_IGN, ATT_YAW_RATE_IGN)]
    rates = None
    if not any(ign):
        rates = (float(msg.body_roll_rate), float(msg.body_pitch_rate), float(msg.body_yaw_rate))
    elif not all(ign):
        return Decoded(None, "stop", "body rates must be all used or all ignored")
    if ap_thrust_is_thrust:
        # GUID_OPTIONS bit 3: thrust -1..1 as thrust; negative thrust is not modelled.
        thrust, climb = max(0.0, min(1.0, float(msg.thrust))), False
    else:
        thrust, climb = max(0.0, min(1.0, float(msg.thrust))), True
    yaw_rate = rates[2] if (att is not None and rates is not None) else None
    sp = Setpoint("attitude", t, rates=rates if att is None else None, attitude=att,
                  yaw_rate=yaw_rate, thrust=thrust, climb_rate_thrust=climb)
    return Decoded(sp, "accept")
