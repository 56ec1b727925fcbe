"""The flight controller of the mock: modes, commands, failsafes, guidance and telemetry.

Owns everything an autopilot decides; it never touches a socket (links are handed in and
only their ``send`` is used) and never reads a clock (every entry point gets ``t``, the
seconds since mock start, i.e. its boot clock).

* ``physics_step(t, dt)`` -- mode logic (takeoff complete, offboard/GUIDED timeouts,
  auto-disarm, the pilot's scheduled mode changes), then one kinematics step.
* ``handle(msg, link, addr, t)`` -- every received message: COMMAND_LONG/COMMAND_INT (each
  addressed one gets a COMMAND_ACK from 1/1 to the requester), SET_MODE, the parameter
  protocol, setpoints, TIMESYNC, PING.
* ``telemetry(t)`` -- the per-link message streams (rates settable per link with
  MAV_CMD_SET_MESSAGE_INTERVAL).

The autopilot rules implemented are listed in shared/notes/mavlink.md and
shared/notes/mavsdk_mock.md; what differs between PX4 and ArduPilot is selected by
``self.px4``. Not modelled: RC, missions, geofence, EKF, battery/datalink failsafes,
real preflight checks (only ``--deny-arm``), SET_POSITION_TARGET_GLOBAL_INT.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Tuple

from . import kinematics as kin
from .faults import Faults
from .kinematics import AttitudeCmd, IdleCmd, Limits, VehicleState, VelocityCmd
from .mav import mavlink
from .modes import EXTERNAL, HOLD, LAND, RTL, TAKEOFF, Flavour, Mode, flavour
from .params import ParamStore
from .setpoints import Setpoint, decode_attitude_target, decode_position_target

M = mavlink
EARTH_R = 6378137.0
AP_LAND_DISARM_S = 1.5  # ArduPilot disarms in LAND once the motors have spooled down

# Default stream intervals (s) -- PX4-like rates. None = not streamed unless requested.
DEFAULT_STREAMS: Dict[int, Optional[float]] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,  # replaced by 1/--hb-rate
    M.MAVLINK_MSG_ID_SYS_STATUS: 0.2,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: 0.2,
    M.MAVLINK_MSG_ID_ATTITUDE: 0.02,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 0.02,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0 / 30.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 1.0 / 30.0,
    M.MAVLINK_MSG_ID_VFR_HUD: 0.25,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
    M.MAVLINK_MSG_ID_HOME_POSITION: 2.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 0.2,
    M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: None,
    M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: None,
}
MIN_INTERVAL = 0.002

SENSOR_BITS = (
    M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | M.MAV_SYS_STATUS_SENSOR_3D_MAG | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | M.MAV_SYS_STATUS_AHRS
    | M.MAV_SYS_STATUS_SENSOR_BATTERY | M.MAV_SYS_STATUS_PREARM_CHECK
)

HOMES = {  # the autopilots' own SITL default homes: lat, lon, alt AMSL
    "px4": (47.397742, 8.545594, 488.0),
    "ardupilot": (-35.363261, 149.165230, 584.0),
}


@dataclass
class Config:
    autopilot: str = "px4"
    vehicle_type: str = "quadrotor"  # modes.VEHICLE_TYPES: HEARTBEAT.type and ArduPilot's mode table
    sysid: int = 1
    hb_rate: float = 1.0
    tau: float = 0.3
    tau_att: float = 0.1
    start_airborne: Optional[float] = None
    start_pos: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    start_yaw_deg: float = 0.0
    start_mode: Optional[str] = None
    home: Optional[Tuple[float, float, float]] = None
    deny_arm: bool = False
    ignore_set_interval: bool = False
    params: Dict[str, float] = field(default_factory=dict)
    verbose: bool = False


def _nan_to(v: float, default: float) -> float:
    return v if (v is not None and math.isfinite(v)) else default


class Autopilot:
    def __init__(self, cfg: Config, links, faults: Faults, truth=None, cmdlog=None,
                 unix_time: Callable[[], float] = time.time):
        self.cfg = cfg
        self.fl: Flavour = flavour(cfg.autopilot, cfg.vehicle_type)
        self.px4 = cfg.autopilot == "px4"
        self.links = links
        self.faults = faults
        self.truth = truth
        self.cmdlog = cmdlog
        self.unix_time = unix_time
        self.params = ParamStore(cfg.autopilot)
        for k, v in cfg.params.items():
            if not self.params.set(k, v):
                raise ValueError(f"unknown parameter {k} for {cfg.autopilot}")
        self.sysid = cfg.sysid
        self.params.set("MAV_SYS_ID" if cfg.autopilot == "px4" else "SYSID_THISMAV", cfg.sysid)
        self.origin = cfg.home or HOMES[cfg.autopilot]  # local NED origin (lat, lon, alt)

        n, e, d = cfg.start_pos
        s = VehicleState(x=n, y=e, z=d, ground_z=d, yaw=kin.wrap_pi(math.radians(cfg.start_yaw_deg)))
        self.armed = False
        if cfg.start_airborne is not None:
            s.z = d - float(cfg.start_airborne)
            s.landed = False
            self.armed = True
        self.state = s
        self.home = (n, e, d)
        self.limits = Limits()
        self._update_limits()

        if cfg.start_mode:
            m = self.fl.lookup(cfg.start_mode)
            if m is None:
                raise ValueError(f"unknown {cfg.autopilot} mode {cfg.start_mode!r}")
        else:
            m = self.fl.mode(self.fl.air_start_mode if not s.landed else self.fl.ground_start_mode)
        self.mode: Mode = m
        self._enter_mode(m, 0.0)

        self.armed_at = 0.0 if self.armed else None
        self.flew_since_arm = not s.landed
        self.landed_at: Optional[float] = None if not s.landed else 0.0
        self.last_signal_t = -1e9  # PX4: last valid offboard setpoint (any mode)
        self.sp: Optional[Setpoint] = None  # the applied external setpoint
        self.ap_timed_out = False
        self.pending_mode_changes = sorted(faults.mode_changes)
        for _, name in self.pending_mode_changes:
            if self.fl.lookup(name) is None:
                raise ValueError(f"--pilot-mode-change: unknown {cfg.autopilot} mode {name!r}")
        self._tick = 0
        # The boot clock is the mock's time minus this (a reboot restarts it from zero).
        self.boot_t0 = 0.0
        self.pending_reboots = list(faults.reboots)
        self.reboots = 0
        self._statustext_last: Dict[str, float] = {}
        self._pending_text: List[Tuple[int, str]] = []
        self._msg_cache: Dict[int, object] = {}

        for link in links:
            for mid, iv in DEFAULT_STREAMS.items():
                link.intervals[mid] = self._default_interval(mid)
                if link.intervals[mid] is not None:
                    link.next_due[mid] = 0.0

    # ------------------------------------------------------------------ helpers
    def _default_interval(self, mid: int) -> Optional[float]:
        if mid == M.MAVLINK_MSG_ID_HEARTBEAT:
            return 1.0 / max(self.cfg.hb_rate, 0.01)
        return DEFAULT_STREAMS.get(mid)

    def _log(self, text: str) -> None:
        if self.cfg.verbose:
            print(f"[mock] {text}", file=sys.stderr, flush=True)

    def _update_limits(self) -> None:
        P = self.params
        L = Limits(tau=self.cfg.tau, tau_att=self.cfg.tau_att)
        if self.px4:
            L.vxy_max = P.f("MPC_XY_VEL_MAX")
            L.vz_up_max = P.f("MPC_Z_VEL_MAX_UP")
            L.vz_dn_max = P.f("MPC_Z_VEL_MAX_DN")
            L.acc_hor = P.f("MPC_ACC_HOR")
            L.acc_up = P.f("MPC_ACC_UP_MAX")
            L.acc_dn = P.f("MPC_ACC_DOWN_MAX")
            L.tilt_max = math.radians(P.f("MPC_TILTMAX_AIR"))
            L.yaw_rate_max = math.radians(P.f("MC_YAWRATE_MAX"))
            L.hover_thrust = P.f("MPC_THR_HOVER")
            self.kp_xy, self.kp_z = P.f("MPC_XY_P"), P.f("MPC_Z_P")
            self.takeoff_speed = P.f("MPC_TKO_SPEED")
            self.land_speed = P.f("MPC_LAND_SPEED")
            self.rtl_alt = P.f("RTL_RETURN_ALT")
            self.cruise = P.f("MPC_XY_CRUISE")
        else:
            L.vxy_max = P.f("WPNAV_SPEED") / 100.0
            L.vz_up_max = P.f("WPNAV_SPEED_UP") / 100.0
            L.vz_dn_max = P.f("WPNAV_SPEED_DN") / 100.0
            L.acc_hor = P.f("WPNAV_ACCEL") / 100.0
            L.acc_up = L.acc_dn = P.f("PILOT_ACCEL_Z") / 100.0
            L.tilt_max = math.radians(P.f("ANGLE_MAX") / 100.0)
            L.hover_thrust = P.f("MOT_THST_HOVER")
            self.kp_xy, self.kp_z = P.f("PSC_POSXY_P"), P.f("PSC_POSZ_P")
            self.takeoff_speed = L.vz_up_max
            self.land_speed = P.f("LAND_SPEED") / 100.0
            self.rtl_alt = P.f("RTL_ALT") / 100.0
            rs = P.f("RTL_SPEED") / 100.0
            self.cruise = rs if rs > 0 else L.vxy_max
        self.limits = L

    def unix(self) -> float:
        return self.unix_time()

    def statustext(self, severity: int, text: str, t: float, key: Optional[str] = None) -> None:
        """Queue a STATUSTEXT for all links; the same key is sent at most once a second."""
        key = key or text
        last = self._statustext_last.get(key, -1e9)
        if t - last < 1.0:
            return
        self._statustext_last[key] = t
        self._pending_text.append((severity, text))
        self._log(f"STATUSTEXT {text}")

    def _record(self, t: float, link, msg, result: str) -> None:
        if self.cmdlog is not None:
            self.cmdlog.write(t, self.unix(), link.index if link is not None else -1, msg,
                              self.mode.name, result)

    def _event(self, t: float, kind: str, fields: dict) -> None:
        if self.cmdlog is not None:
            self.cmdlog.event(t, self.unix(), (self.sysid, 1), kind, fields, self.mode.name)

    # ------------------------------------------------------------------ modes
    def set_mode(self, m: Mode, t: float, source: str) -> None:
        if m.name == self.mode.name:
            return
        self._log(f"mode {self.mode.name} -> {m.name} ({source}) at {t:.2f}")
        self._event(t, "MODE_CHANGE", {"from": self.mode.name, "to": m.name, "source": source})
        self.mode = m
        self._enter_mode(m, t)

    def _enter_mode(self, m: Mode, t: float) -> None:
        s = self.state
        self.hold_target = kin.stopping_point(s, self.limits) if not s.landed else s.pos
        self.hold_yaw = s.yaw
        self.sp = None
        self.ap_timed_out = False
        self.ext_takeoff_z: Optional[float] = None  # ArduPilot GUIDED takeoff in progress
        if m.behaviour == TAKEOFF:
            self.takeoff_target = (s.x, s.y, self.home[2] - self.params.f("MIS_TAKEOFF_ALT")) \
                if self.px4 else (s.x, s.y, s.z)
        if m.behaviour == RTL:
            self.rtl_phase = "land" if s.landed else "climb"
            self.rtl_z = min(s.z, self.home[2] - self.rtl_alt)

    def _failsafe_offboard_loss(self, t: float) -> None:
        act = int(self.params.get("COM_OBL_RC_ACT"))
        target = {0: "POSCTL", 1: "ALTCTL", 2: "STABILIZED", 3: "RTL", 4: "LAND"}.get(act, "HOLD")
        self.statustext(M.MAV_SEVERITY_CRITICAL,
                        f"Failsafe: offboard signal lost, {target}", t)
        if act in (6, 7):
            self.statustext(M.MAV_SEVERITY_CRITICAL, "Failsafe: disarming", t)
            self.set_mode(self.fl.mode("HOLD"), t, "failsafe")
            self._disarm(t, "failsafe")
            return
        self.set_mode(self.fl.mode(target), t, "failsafe")

    # ------------------------------------------------------------------ arming
    def _arm(self, t: float) -> None:
        self.armed = True
        self.armed_at = t
        self.flew_since_arm = not self.state.landed
        self.landed_at = t if self.state.landed else None
        if self.state.landed:
            self.home = self.state.pos  # PX4 and ArduPilot set home on arming
        self._log(f"armed at {t:.2f}")
        self._event(t, "ARMED", {"armed": True, "reason": "command"})

    def _disarm(self, t: float, why: str) -> None:
        if not self.armed:
            return
        self.armed = False
        self.armed_at = None
        self._log(f"disarmed ({why}) at {t:.2f}")
        self._event(t, "ARMED", {"armed": False, "reason": why})

    # ------------------------------------------------------------------ physics + logic
    def physics_step(self, t: float, dt: float) -> None:
        self._mode_logic(t)
        cmd = self._guidance(t)
        was_landed = self.state.landed
        kin.step(self.state, cmd, self.limits, dt)
        s = self.state
        if was_landed and not s.landed:
            self.flew_since_arm = True
            self.landed_at = None
        elif not was_landed and s.landed:
            self.landed_at = t
        self._tick += 1
        if self.truth is not None and self._tick % 2 == 0:
            self.truth.write(self.unix(), t, s, self.mode.name, self.armed)

    def boot_s(self, t: float) -> float:
        """The autopilot's boot clock at mock time t (what time_boot_ms says)."""
        return t - self.boot_t0

    def _reboot(self, t: float) -> None:
        """An in-flight reboot: the boot clock starts again, the stream table is the
        defaults again on every link (what a companion asked for is gone), and the mode is
        the start mode; the system id stays. The kinematic state carries on."""
        self.boot_t0 = t
        self.reboots += 1
        for link in self.links:
            link.intervals.clear()
            link.next_due.clear()
            for mid in DEFAULT_STREAMS:
                link.intervals[mid] = self._default_interval(mid)
                if link.intervals[mid] is not None:
                    link.next_due[mid] = t
        self.sp = None
        self.last_signal_t = -1e9
        self.ap_timed_out = False
        self._log(f"reboot at {t:.2f}")
        self._event(t, "REBOOT", {"n": self.reboots})
        start = self.fl.air_start_mode if not self.state.landed else self.fl.ground_start_mode
        self.set_mode(self.fl.mode(start), t, "reboot")

    def _mode_logic(self, t: float) -> None:
        while self.pending_reboots and self.pending_reboots[0] <= t:
            self.pending_reboots.pop(0)
            self._reboot(t)
        while self.pending_mode_changes and self.pending_mode_changes[0][0] <= t:
            _, name = self.pending_mode_changes.pop(0)
            self.set_mode(self.fl.lookup(name), t, "pilot")
        s = self.state
        b = self.mode.behaviour
        # PX4 offboard loss.
        if self.px4 and b == EXTERNAL and t - self.last_signal_t > self.params.f("COM_OF_LOSS_T"):
            self._failsafe_offboard_loss(t)
            b = self.mode.behaviour
        # ArduPilot GUIDED timeout (velocity/accel/angle demands only).
        if (not self.px4 and b == EXTERNAL and self.sp is not None and not self.ap_timed_out
                and self.sp.uses_velocity_like
                and t - self.sp.t > self.params.f("GUID_TIMEOUT")):
            self.ap_timed_out = True
            self._log(f"GUIDED timeout at {t:.2f}: stopping")
            self._event(t, "GUIDED_TIMEOUT", {"last_update_t": self.sp.t})
        # Takeoff complete.
        if b == TAKEOFF and self.armed and not s.landed and abs(s.z - self.takeoff_target[2]) < 0.1:
            self.set_mode(self.fl.mode(self.fl.hold_mode), t, "takeoff complete")
            self.hold_target = (s.x, s.y, self.takeoff_target[2])
        if b == EXTERNAL and self.ext_takeoff_z is not None and not s.landed \
                and abs(s.z - self.ext_takeoff_z) < 0.1:
            self.hold_target = (s.x, s.y, self.ext_takeoff_z)
            self.ext_takeoff_z = None
        # RTL phases.
        if b == RTL and self.armed:
            if self.rtl_phase == "climb" and s.z <= self.rtl_z + 0.2:
                self.rtl_phase = "return"
            if self.rtl_phase == "return" and math.hypot(s.x - self.home[0], s.y - self.home[1]) < 0.5:
                self.rtl_phase = "land"
        # Auto-disarm on the ground: PX4 COM_DISARM_LAND after a flight, COM_DISARM_PRFLT
        # if it never took off; ArduPilot disarms in LAND/RTL on touchdown, else after
        # DISARM_DELAY.
        if self.armed and s.landed and self.landed_at is not None:
            on_ground = t - self.landed_at
            if self.px4:
                lim = self.params.f("COM_DISARM_LAND" if self.flew_since_arm else "COM_DISARM_PRFLT")
                if lim > 0 and on_ground > lim:
                    self._disarm(t, "auto disarm")
            elif b in (LAND, RTL) and self.flew_since_arm:
                if on_ground > AP_LAND_DISARM_S:
                    self._disarm(t, "landed")
            else:
                lim = float(self.params.get("DISARM_DELAY"))
                if lim > 0 and on_ground > lim and self.ext_takeoff_z is None:
                    self._disarm(t, "auto disarm (DISARM_DELAY)")

    def _pos_vel(self, target, **kw) -> Tuple[float, float, float]:
        return kin.position_velocity(self.state, target, self.limits, self.kp_xy, self.kp_z, **kw)

    def _guidance(self, t: float):
        s = self.state
        if not self.armed:
            return IdleCmd()
        b = self.mode.behaviour
        if b == HOLD:
            return VelocityCmd(self._pos_vel(self.hold_target), yaw=self.hold_yaw)
        if b == TAKEOFF:
            return VelocityCmd(self._pos_vel(self.takeoff_target, vz_up=self.takeoff_speed),
                               yaw=self.hold_yaw)
        if b == LAND:
            v = self._pos_vel((self.hold_target[0], self.hold_target[1], s.z))
            return VelocityCmd((v[0], v[1], self.land_speed), yaw=self.hold_yaw)
        if b == RTL:
            if self.rtl_phase == "climb":
                return VelocityCmd(self._pos_vel((self.hold_target[0], self.hold_target[1], self.rtl_z)),
                                   yaw=self.hold_yaw)
            if self.rtl_phase == "return":
                v = self._pos_vel((self.home[0], self.home[1], self.rtl_z), vxy_max=self.cruise)
                return VelocityCmd(v, yaw=self.hold_yaw)
            v = self._pos_vel((self.home[0], self.home[1], s.z))
            return VelocityCmd((v[0], v[1], self.land_speed), yaw=self.hold_yaw)
        # EXTERNAL (OFFBOARD / GUIDED)
        if self.ext_takeoff_z is not None:
            return VelocityCmd(self._pos_vel((self.hold_target[0], self.hold_target[1], self.ext_takeoff_z),
                                             vz_up=self.takeoff_speed), yaw=self.hold_yaw)
        sp = self.sp
        if sp is None:
            return VelocityCmd(self._pos_vel(self.hold_target), yaw=self.hold_yaw)
        if sp.kind == "attitude":
            if self.ap_timed_out:  # ArduPilot: return to level, hold altitude
                return AttitudeCmd(attitude=(0.0, 0.0, s.yaw), thrust=0.5, climb_rate_thrust=True)
            return AttitudeCmd(rates=sp.rates, attitude=sp.attitude, thrust=sp.thrust,
                               climb_rate_thrust=sp.climb_rate_thrust, yaw_rate=sp.yaw_rate)
        if self.ap_timed_out:
            return VelocityCmd((0.0, 0.0, 0.0), yaw_rate=0.0)
        v = []
        cur = s.vel
        for i in range(3):
            p = sp.pos[i] if sp.pos is not None else None
            vv = sp.vel[i] if sp.vel is not None else None
            a = sp.acc[i] if sp.acc is not None else None
            kp = self.kp_z if i == 2 else self.kp_xy
            if p is not None:
                v.append(kp * (p - s.pos[i]) + (vv or 0.0))
            elif vv is not None:
                v.append(vv)
            elif a is not None:
                v.append(cur[i] + a * self.limits.tau)
            else:
                v.append(kp * (self.hold_target[i] - s.pos[i]))
        if sp.yaw is not None:
            return VelocityCmd(tuple(v), yaw=sp.yaw)
        if sp.yaw_rate is not None:
            return VelocityCmd(tuple(v), yaw_rate=sp.yaw_rate)
        return VelocityCmd(tuple(v), yaw=sp.hold_yaw if sp.hold_yaw is not None else s.yaw)

    # ------------------------------------------------------------------ landed state
    def landed_state(self) -> int:
        s, b = self.state, self.mode.behaviour
        if s.landed:
            return M.MAV_LANDED_STATE_ON_GROUND
        if b == TAKEOFF or (b == EXTERNAL and self.ext_takeoff_z is not None):
            return M.MAV_LANDED_STATE_TAKEOFF
        if b == LAND or (b == RTL and self.rtl_phase == "land"):
            return M.MAV_LANDED_STATE_LANDING
        return M.MAV_LANDED_STATE_IN_AIR

    # ------------------------------------------------------------------ receive
    def handle(self, msg, link, addr, t: float) -> None:
        mtype = msg.get_type()
        h = getattr(self, "_on_" + mtype, None)
        if h is not None:
            h(msg, link, addr, t)

    def _reply(self, link, addr, msg, t: float) -> None:
        link.send(msg, t, addr)

    def _ack(self, link, addr, src, command: int, result: int, t: float) -> None:
        self._reply(link, addr, M.MAVLink_command_ack_message(
            command, result, 0, 0, src[0], src[1]), t)

    def _on_HEARTBEAT(self, msg, link, addr, t):
        pass

    def _on_PING(self, msg, link, addr, t):
        if msg.target_system == 0 and msg.target_component == 0:
            self._reply(link, addr, M.MAVLink_ping_message(
                msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()), t)

    def _on_TIMESYNC(self, msg, link, addr, t):
        if msg.tc1 == 0:
            self._reply(link, addr, M.MAVLink_timesync_message(int(self.boot_s(t) * 1e9), msg.ts1), t)

    # -- commands
    def _on_COMMAND_LONG(self, msg, link, addr, t):
        p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        self._command(msg, link, addr, t, msg.command, p, is_int=False)

    def _on_COMMAND_INT(self, msg, link, addr, t):
        p = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
        self._command(msg, link, addr, t, msg.command, p, is_int=True, frame=msg.frame)

    def _command(self, msg, link, addr, t, cmd, p, is_int, frame=None):
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        self._current_link = link
        if msg.target_system not in (self.sysid, 0) or msg.target_component not in (1, 0):
            self._record(t, link, msg, f"ignored: target {msg.target_system}/{msg.target_component}")
            return
        after: List = []
        try:
            result, why = self._do_command(cmd, p, is_int, frame, t, after)
        except (ValueError, OverflowError) as e:  # e.g. int(NaN)
            result, why = M.MAV_RESULT_DENIED, f"bad parameter: {e}"
        self._ack(link, addr, src, cmd, result, t)
        name = M.enums["MAV_RESULT"][result].name.replace("MAV_RESULT_", "") \
            if result in M.enums["MAV_RESULT"] else str(result)
        self._record(t, link, msg, name + (f": {why}" if why else ""))
        if result != M.MAV_RESULT_ACCEPTED:
            self._log(f"command {cmd} -> {name} {why}")
        for m in after:
            self._reply(link, addr, m, t)

    def _do_command(self, cmd, p, is_int, frame, t, after) -> Tuple[int, str]:
        R = M
        if cmd == R.MAV_CMD_COMPONENT_ARM_DISARM:
            return self._cmd_arm(p, t)
        if cmd == R.MAV_CMD_NAV_TAKEOFF:
            return self._cmd_takeoff(p, t)
        if cmd == R.MAV_CMD_NAV_LAND:
            if not self.fl.land_mode:
                return R.MAV_RESULT_UNSUPPORTED, f"no LAND mode on {self.cfg.vehicle_type}"
            self.set_mode(self.fl.mode(self.fl.land_mode), t, "NAV_LAND")
            return R.MAV_RESULT_ACCEPTED, ""
        if cmd == R.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            self.set_mode(self.fl.mode(self.fl.rtl_mode), t, "NAV_RTL")
            return R.MAV_RESULT_ACCEPTED, ""
        if cmd == R.MAV_CMD_NAV_LOITER_UNLIM:
            self.set_mode(self.fl.mode(self.fl.hold_mode), t, "LOITER_UNLIM")
            return R.MAV_RESULT_ACCEPTED, ""
        if cmd == R.MAV_CMD_DO_SET_MODE:
            mode, why = self.fl.from_do_set_mode(_nan_to(p[0], 0), _nan_to(p[1], 0), _nan_to(p[2], 0))
            return self._request_mode(mode, why, t)
        if cmd == R.MAV_CMD_DO_REPOSITION:
            return self._cmd_reposition(p, is_int, t)
        if cmd == R.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._cmd_set_interval(p, t)
        if cmd == R.MAV_CMD_GET_MESSAGE_INTERVAL:
            mid = int(p[0])
            iv = self._current_link.intervals.get(mid, "unknown")
            us = 0 if iv == "unknown" else (-1 if iv is None else int(iv * 1e6))
            after.append(M.MAVLink_message_interval_message(mid, us))
            return R.MAV_RESULT_ACCEPTED, ""
        if cmd == R.MAV_CMD_REQUEST_MESSAGE:
            mid = int(p[0])
            m = self._build_on_request(mid, t)
            if m is None:
                return R.MAV_RESULT_UNSUPPORTED, f"message {mid} not available"
            after.append(m)
            return R.MAV_RESULT_ACCEPTED, ""
        if cmd == R.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            after.append(self._autopilot_version())
            return R.MAV_RESULT_ACCEPTED, ""
        if cmd == R.MAV_CMD_GET_HOME_POSITION:
            after.append(self._home_position(t))
            return R.MAV_RESULT_ACCEPTED, ""
        if cmd == R.MAV_CMD_DO_SET_HOME:
            if _nan_to(p[0], 0) >= 0.5:
                self.home = (self.state.x, self.state.y, self.state.ground_z)
            else:
                self.home = self._local_from_global(p[4], p[5], p[6], is_int)
            return R.MAV_RESULT_ACCEPTED, ""
        if cmd == R.MAV_CMD_DO_CHANGE_SPEED:
            sp = _nan_to(p[1], -1)
            if sp > 0:
                self.cruise = sp
            return R.MAV_RESULT_ACCEPTED, ""
        return R.MAV_RESULT_UNSUPPORTED, "not implemented by the mock"

    def _request_mode(self, mode: Optional[Mode], why: str, t: float) -> Tuple[int, str]:
        fail = M.MAV_RESULT_DENIED if self.px4 else M.MAV_RESULT_FAILED
        if mode is None:
            return fail, why
        if self.px4 and mode.behaviour == EXTERNAL and mode.name != self.mode.name:
            if t - self.last_signal_t > self.params.f("COM_OF_LOSS_T"):
                self.statustext(M.MAV_SEVERITY_CRITICAL,
                                "Switching to Offboard is currently not available", t)
                return M.MAV_RESULT_TEMPORARILY_REJECTED, "no offboard signal"
        self.set_mode(mode, t, "command")
        return M.MAV_RESULT_ACCEPTED, ""

    def _cmd_arm(self, p, t) -> Tuple[int, str]:
        arm = _nan_to(p[0], 0.0) >= 0.5
        force = abs(_nan_to(p[1], 0.0) - 21196.0) < 0.5
        fail = M.MAV_RESULT_DENIED if self.px4 else M.MAV_RESULT_FAILED
        if arm:
            if self.armed:
                return M.MAV_RESULT_ACCEPTED, ""
            if not force:
                if self.cfg.deny_arm:
                    self.statustext(M.MAV_SEVERITY_CRITICAL, "Preflight Fail: arming denied (--deny-arm)", t)
                    return M.MAV_RESULT_TEMPORARILY_REJECTED, "prearm check failed"
                if not self.mode.armable:
                    self.statustext(M.MAV_SEVERITY_CRITICAL, f"Arming denied: not in {self.mode.name}", t)
                    return fail, f"mode {self.mode.name} not armable"
                if self.px4 and self.mode.behaviour == EXTERNAL and \
                        t - self.last_signal_t > self.params.f("COM_OF_LOSS_T"):
                    return M.MAV_RESULT_TEMPORARILY_REJECTED, "offboard signal missing"
            self._arm(t)
            return M.MAV_RESULT_ACCEPTED, ""
        if not self.armed:
            return M.MAV_RESULT_ACCEPTED, ""
        if not self.state.landed and not force:
            self.statustext(M.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed", t)
            return fail, "in air"
        self._disarm(t, "command")
        return M.MAV_RESULT_ACCEPTED, ""

    def _cmd_takeoff(self, p, t) -> Tuple[int, str]:
        s = self.state
        if self.px4:
            if self.mode.behaviour == TAKEOFF:
                return M.MAV_RESULT_ACCEPTED, ""  # a retry
            if not s.landed:
                return M.MAV_RESULT_TEMPORARILY_REJECTED, "already flying"
            alt = p[6]
            if alt is not None and math.isfinite(alt):
                rel = alt - (self.origin[2] - self.home[2])
            else:
                rel = self.params.f("MIS_TAKEOFF_ALT")
            self.set_mode(self.fl.mode("TAKEOFF"), t, "NAV_TAKEOFF")
            self.takeoff_target = (s.x, s.y, self.home[2] - max(rel, 0.5))
            return M.MAV_RESULT_ACCEPTED, ""
        # ArduPilot: GUIDED, armed, on the ground, p7 = altitude above home (m)
        if self.mode.behaviour != EXTERNAL:
            return M.MAV_RESULT_FAILED, "takeoff needs GUIDED"
        if self.ext_takeoff_z is not None:
            return M.MAV_RESULT_ACCEPTED, ""  # a retry
        if not self.armed:
            return M.MAV_RESULT_FAILED, "not armed"
        if not s.landed:
            return M.MAV_RESULT_FAILED, "already flying"
        alt = p[6]
        if alt is None or not math.isfinite(alt) or alt <= 0.0:
            return M.MAV_RESULT_FAILED, "takeoff altitude must be > 0"
        self.sp = None
        self.ap_timed_out = False
        self.hold_target = s.pos
        self.ext_takeoff_z = self.home[2] - alt
        return M.MAV_RESULT_ACCEPTED, ""

    def _local_from_global(self, lat, lon, alt, is_int: bool) -> Tuple[float, float, float]:
        s = self.state
        lat0, lon0, alt0 = self.origin
        if is_int:
            lat, lon = lat / 1e7, lon / 1e7
        if not (math.isfinite(lat) and math.isfinite(lon)) or (lat == 0 and lon == 0):
            n, e = s.x, s.y
        else:
            n = math.radians(lat - lat0) * EARTH_R
            e = math.radians(lon - lon0) * EARTH_R * math.cos(math.radians(lat0))
        d = alt0 - alt if (alt is not None and math.isfinite(alt)) else s.z
        return (n, e, d)

    def _cmd_reposition(self, p, is_int, t) -> Tuple[int, str]:
        target = self._local_from_global(p[4], p[5], p[6], is_int)
        yaw = p[3] if math.isfinite(p[3]) else self.state.yaw
        if self.state.landed:
            return M.MAV_RESULT_DENIED if self.px4 else M.MAV_RESULT_FAILED, "on the ground"
        if self.px4:
            self.set_mode(self.fl.mode("HOLD"), t, "DO_REPOSITION")
            self.hold_target, self.hold_yaw = target, yaw
        else:
            self.set_mode(self.fl.mode("GUIDED"), t, "DO_REPOSITION")
            self.sp = Setpoint("posvel", t, pos=list(target), yaw=yaw)
        return M.MAV_RESULT_ACCEPTED, ""

    def _cmd_set_interval(self, p, t) -> Tuple[int, str]:
        mid = int(p[0])
        us = _nan_to(p[1], 0.0)
        link = self._current_link
        if mid not in DEFAULT_STREAMS:
            return M.MAV_RESULT_UNSUPPORTED, f"message {mid} is not streamable"
        if self.cfg.ignore_set_interval:
            return M.MAV_RESULT_ACCEPTED, "ignored (--ignore-set-interval)"
        if us < 0:
            link.intervals[mid] = None
            link.next_due.pop(mid, None)
        else:
            iv = self._default_interval(mid) if us == 0 else max(us / 1e6, MIN_INTERVAL)
            link.intervals[mid] = iv
            if iv is None:
                link.next_due.pop(mid, None)
            else:
                link.next_due[mid] = t
        return M.MAV_RESULT_ACCEPTED, ""

    # -- mode message
    def _on_SET_MODE(self, msg, link, addr, t):
        if msg.target_system not in (self.sysid, 0):
            self._record(t, link, msg, "ignored: target")
            return
        mode, why = self.fl.from_set_mode_msg(msg.base_mode, msg.custom_mode)
        result, why2 = self._request_mode(mode, why, t)
        ack_cmd = M.MAV_CMD_DO_SET_MODE if self.px4 else M.MAVLINK_MSG_ID_SET_MODE
        self._ack(link, addr, (msg.get_srcSystem(), msg.get_srcComponent()), ack_cmd, result, t)
        self._record(t, link, msg, M.enums["MAV_RESULT"][result].name.replace("MAV_RESULT_", "")
                     + (f": {why2}" if why2 else ""))

    # -- parameters
    def _param_target_ok(self, msg) -> bool:
        return msg.target_system in (self.sysid, 0) and msg.target_component in (1, 0)

    @staticmethod
    def _pid(msg) -> str:
        pid = msg.param_id
        if isinstance(pid, bytes):
            pid = pid.decode("ascii", "replace")
        return pid.rstrip("\x00")

    def _on_PARAM_REQUEST_LIST(self, msg, link, addr, t):
        if not self._param_target_ok(msg):
            return
        for _, name in self.params.items():
            self._reply(link, addr, self.params.param_value_msg(name), t)

    def _on_PARAM_REQUEST_READ(self, msg, link, addr, t):
        if not self._param_target_ok(msg):
            return
        name = self._pid(msg) if msg.param_index < 0 else self.params.by_index(msg.param_index)
        if name and name in self.params:
            self._reply(link, addr, self.params.param_value_msg(name), t)

    def _on_PARAM_SET(self, msg, link, addr, t):
        if not self._param_target_ok(msg):
            return
        name = self._pid(msg)
        ok = self.params.set_from_wire(name, msg.param_value, msg.param_type)
        self._record(t, link, msg, "set" if ok else "unknown parameter")
        if ok:
            self._update_limits()
            self._reply(link, addr, self.params.param_value_msg(name), t)

    # -- setpoints
    def _on_SET_POSITION_TARGET_LOCAL_NED(self, msg, link, addr, t):
        self._setpoint(msg, link, t, decode_position_target(
            self.cfg.autopilot, msg, self.state, t, self.sysid))

    def _on_SET_ATTITUDE_TARGET(self, msg, link, addr, t):
        thrust_is_thrust = (not self.px4) and (int(self.params.get("GUID_OPTIONS")) & 8) != 0
        self._setpoint(msg, link, t, decode_attitude_target(
            self.cfg.autopilot, msg, self.state, t, self.sysid, thrust_is_thrust))

    def _setpoint(self, msg, link, t, dec) -> None:
        if dec.action == "ignore":
            self._record(t, link, msg, f"ignored: {dec.reason}")
            return
        in_ext = self.mode.behaviour == EXTERNAL
        if self.px4:
            if int(self.params.get("MAV_FWDEXTSP")) == 0:
                self._record(t, link, msg, "ignored: MAV_FWDEXTSP=0")
                return
            if dec.action != "accept":
                self.statustext(M.MAV_SEVERITY_CRITICAL, dec.reason, t)
                self._record(t, link, msg, f"rejected: {dec.reason}")
                return
            self.last_signal_t = t
            if in_ext:
                self._apply(dec.sp)
                self._record(t, link, msg, "applied")
            else:
                self._record(t, link, msg, f"not applied (mode {self.mode.name})")
            return
        # ArduPilot: nothing happens outside GUIDED
        if not in_ext:
            self._record(t, link, msg, f"ignored: not in GUIDED (mode {self.mode.name})")
            return
        if dec.action == "stop":
            self.sp = None
            self.ext_takeoff_z = None
            self.hold_target = kin.stopping_point(self.state, self.limits)
            self.hold_yaw = self.state.yaw
            self._record(t, link, msg, f"stop: {dec.reason}")
            return
        if dec.action != "accept":
            self._record(t, link, msg, f"rejected: {dec.reason}")
            return
        self.ext_takeoff_z = None
        self._apply(dec.sp)
        self._record(t, link, msg, "applied")

    def _apply(self, sp: Setpoint) -> None:
        # Without yaw or yaw rate the vehicle keeps the yaw it had when such a stream began.
        prev = self.sp
        if prev is not None and prev.yaw is None and prev.yaw_rate is None and prev.hold_yaw is not None:
            sp.hold_yaw = prev.hold_yaw
        elif prev is not None and prev.yaw is not None:
            sp.hold_yaw = prev.yaw
        else:
            sp.hold_yaw = self.state.yaw
        self.sp = sp
        self.ap_timed_out = False

    # ------------------------------------------------------------------ telemetry
    def next_due(self) -> float:
        best = float("inf")
        for link in self.links:
            for due in link.next_due.values():
                if due < best:
                    best = due
        return best if not self._pending_text else 0.0

    def telemetry(self, t: float) -> None:
        self._msg_cache.clear()
        if self._pending_text:
            for sev, text in self._pending_text:
                for msg in self._statustext_chunks(sev, text):
                    for link in self.links:
                        link.send(msg, t)
            self._pending_text.clear()
        hb_paused = self.faults.hb_paused(t)
        for link in self.links:
            for mid, due in list(link.next_due.items()):
                if due > t:
                    continue
                iv = link.intervals.get(mid)
                if iv is None:
                    link.next_due.pop(mid, None)
                    continue
                nd = due + iv
                link.next_due[mid] = nd if nd > t else t + iv
                if mid == M.MAVLINK_MSG_ID_HEARTBEAT and hb_paused:
                    continue
                msg = self._msg_cache.get(mid)
                if msg is None:
                    msg = self._build(mid, t)
                    self._msg_cache[mid] = msg
                if msg is not None:
                    link.send(msg, t)

    def _statustext_chunks(self, sev: int, text: str):
        """STATUSTEXT, split into 50-byte chunks with a common id when longer (MAVLink 2)."""
        raw = text.encode("ascii", "replace")
        if len(raw) <= 50:
            return [M.MAVLink_statustext_message(sev, raw, 0, 0)]
        self._text_id = getattr(self, "_text_id", 0) % 65535 + 1
        parts = [raw[i:i + 50] for i in range(0, len(raw), 50)]
        if len(parts[-1]) == 50:
            parts.append(b"")
        return [M.MAVLink_statustext_message(sev, p, self._text_id, i) for i, p in enumerate(parts)]

    def _build_on_request(self, mid: int, t: float):
        if mid == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self._autopilot_version()
        if mid in DEFAULT_STREAMS:
            return self._build(mid, t)
        return None

    def heartbeat(self):
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        status = M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY
        return M.MAVLink_heartbeat_message(self.fl.mav_type, self.fl.autopilot_type, base,
                                           self.mode.custom_mode, status, 3)

    def _global(self) -> Tuple[int, int, float]:
        s = self.state
        lat0, lon0, alt0 = self.origin
        lat = lat0 + math.degrees(s.x / EARTH_R)
        lon = lon0 + math.degrees(s.y / (EARTH_R * math.cos(math.radians(lat0))))
        return int(round(lat * 1e7)), int(round(lon * 1e7)), alt0 - s.z

    def _home_position(self, t: float):
        lat0, lon0, alt0 = self.origin
        hx, hy, hz = self.home
        lat = lat0 + math.degrees(hx / EARTH_R)
        lon = lon0 + math.degrees(hy / (EARTH_R * math.cos(math.radians(lat0))))
        return M.MAVLink_home_position_message(
            int(round(lat * 1e7)), int(round(lon * 1e7)), int(round((alt0 - hz) * 1000)),
            hx, hy, hz, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(self.unix() * 1e6))

    def _autopilot_version(self):
        C = M
        caps = (C.MAV_PROTOCOL_CAPABILITY_MISSION_INT | C.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | C.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | C.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | C.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | C.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT)
        if self.px4:
            caps |= C.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            ver = (1 << 24) | (15 << 16) | (0 << 8) | 255
        else:
            caps |= C.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
            ver = (4 << 24) | (5 << 16) | (0 << 8) | 255
        return M.MAVLink_autopilot_version_message(
            caps, ver, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x4D4F434B, [0] * 18)

    def _build(self, mid: int, t: float):
        s = self.state
        boot_ms = int(self.boot_s(t) * 1000) & 0xFFFFFFFF
        if mid == M.MAVLINK_MSG_ID_HEARTBEAT:
            return self.heartbeat()
        if mid == M.MAVLINK_MSG_ID_ATTITUDE:
            return M.MAVLink_attitude_message(boot_ms, s.roll, s.pitch, s.yaw, s.p, s.q, s.r)
        if mid == M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            q = kin.euler_to_quat(s.roll, s.pitch, s.yaw)
            return M.MAVLink_attitude_quaternion_message(boot_ms, q[0], q[1], q[2], q[3],
                                                         s.p, s.q, s.r, [0.0, 0.0, 0.0, 0.0])
        if mid == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return M.MAVLink_local_position_ned_message(boot_ms, s.x, s.y, s.z, s.vx, s.vy, s.vz)
        if mid == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            lat, lon, alt = self._global()
            hdg = int(round(math.degrees(s.yaw) * 100)) % 36000
            return M.MAVLink_global_position_int_message(
                boot_ms, lat, lon, int(round(alt * 1000)), int(round((self.home[2] - s.z) * 1000)),
                int(round(s.vx * 100)), int(round(s.vy * 100)), int(round(s.vz * 100)), hdg)
        if mid == M.MAVLINK_MSG_ID_SYS_STATUS:
            health = SENSOR_BITS & ~(M.MAV_SYS_STATUS_PREARM_CHECK if self.cfg.deny_arm else 0)
            return M.MAVLink_sys_status_message(SENSOR_BITS, SENSOR_BITS, health, 250, 16200, 900 if self.armed else 50,
                                                self._battery_pct(t), 0, 0, 0, 0, 0, 0, 0, 0, 0)
        if mid == M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return M.MAVLink_extended_sys_state_message(M.MAV_VTOL_STATE_UNDEFINED, self.landed_state())
        if mid == M.MAVLINK_MSG_ID_HOME_POSITION:
            return self._home_position(t)
        if mid == M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
            lat0, lon0, alt0 = self.origin
            return M.MAVLink_gps_global_origin_message(int(lat0 * 1e7), int(lon0 * 1e7),
                                                       int(alt0 * 1000), int(self.unix() * 1e6))
        if mid == M.MAVLINK_MSG_ID_GPS_RAW_INT:
            lat, lon, alt = self._global()
            vel = int(round(math.hypot(s.vx, s.vy) * 100))
            cog = int(round(math.degrees(math.atan2(s.vy, s.vx)) * 100)) % 36000 if vel > 0 else 65535
            return M.MAVLink_gps_raw_int_message(int(self.unix() * 1e6), 3, lat, lon,
                                                 int(round(alt * 1000)), 70, 100, vel, cog, 12)
        if mid == M.MAVLINK_MSG_ID_VFR_HUD:
            gs = math.hypot(s.vx, s.vy)
            hdg = int(round(math.degrees(s.yaw))) % 360
            thr = 0 if not self.armed else 50
            return M.MAVLink_vfr_hud_message(gs, gs, hdg, thr, self._global()[2], -s.vz)
        if mid == M.MAVLINK_MSG_ID_BATTERY_STATUS:
            pct = self._battery_pct(t)
            return M.MAVLink_battery_status_message(
                0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, 32767,
                [4050, 4050, 4050, 4050] + [65535] * 6, 900 if self.armed else 50, -1, -1, pct)
        if mid == M.MAVLINK_MSG_ID_SYSTEM_TIME:
            return M.MAVLink_system_time_message(int(self.unix() * 1e6), boot_ms)
        if mid == M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED:
            sp = self.sp
            if sp is None or sp.kind != "posvel":
                return None
            def g(a, i):
                return float("nan") if a is None or a[i] is None else a[i]
            return M.MAVLink_position_target_local_ned_message(
                boot_ms, M.MAV_FRAME_LOCAL_NED, 0, g(sp.pos, 0), g(sp.pos, 1), g(sp.pos, 2),
                g(sp.vel, 0), g(sp.vel, 1), g(sp.vel, 2), g(sp.acc, 0), g(sp.acc, 1), g(sp.acc, 2),
                sp.yaw if sp.yaw is not None else float("nan"),
                sp.yaw_rate if sp.yaw_rate is not None else float("nan"))
        return None

    def _battery_pct(self, t: float) -> int:
        return max(20, 95 - int(t / 60.0))  # drains 1 %/min; no battery failsafe is modelled
