"""Pure vehicle kinematics of the mock multirotor: no sockets, no clocks, no MAVLink.

Owns the vehicle state (local NED position/velocity, attitude, body rates, on-ground flag)
and how it responds, one fixed step at a time, to one of three kinds of demand:

* ``VelocityCmd`` -- a NED velocity setpoint plus a yaw or yaw-rate setpoint. The velocity
  follows a first-order response (time constant ``tau``) limited in acceleration and speed.
  Roll and pitch are the tilt a multirotor needs for that acceleration (thrust vector
  ``(a_x, a_y, a_z - g)``; at constant altitude ``pitch = -atan(a_fwd/g)``,
  ``roll = atan(a_right/g)`` in yaw-aligned body axes) passed through a first-order attitude
  lag ``tau_att``, so an attached camera tilts like on a real vehicle.
* ``AttitudeCmd`` -- SET_ATTITUDE_TARGET: body rates and/or an attitude, plus a thrust.
  Attitude is integrated from the body rates; acceleration is the thrust along body -z plus
  gravity and a linear drag. Thrust is either normalised (PX4: ``g * thrust / hover``) or an
  ArduPilot climb-rate demand (0.5 = hold altitude, 0 = full descent, 1 = full climb).
* ``IdleCmd`` -- motors off: on the ground it stays; in the air it falls.

The ground is ``z = ground_z`` (NED, so z >= ground_z means on or below the ground).
Position loops (hold, takeoff, land, RTL, position setpoints) are in ``position_velocity``:
they turn a position target into a velocity demand, so they are testable here too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional, Tuple

G = 9.80665

Vec3 = Tuple[float, float, float]


def wrap_pi(a: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def clamp(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


def euler_to_quat(roll: float, pitch: float, yaw: float) -> Tuple[float, float, float, float]:
    """ZYX Euler angles to a Hamilton quaternion (w, x, y, z), body to NED."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def quat_to_euler(q: Tuple[float, float, float, float]) -> Vec3:
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(clamp(2 * (w * y - z * x), -1.0, 1.0))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def quat_mul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def body_to_ned(roll: float, pitch: float, yaw: float, v: Vec3) -> Vec3:
    """Rotate a body-FRD vector into NED with the ZYX rotation Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    x, y, z = v
    # Rx
    y1 = cr * y - sr * z
    z1 = sr * y + cr * z
    # Ry
    x2 = cp * x + sp * z1
    z2 = -sp * x + cp * z1
    # Rz
    return (cy * x2 - sy * y1, sy * x2 + cy * y1, z2)


def yaw_rotate(yaw: float, fwd: float, right: float) -> Tuple[float, float]:
    """Rotate a (forward, right) pair by yaw only into (north, east) -- BODY_NED semantics."""
    c, s = math.cos(yaw), math.sin(yaw)
    return c * fwd - s * right, s * fwd + c * right


def lag_factor(dt: float, tau: float) -> float:
    """Fraction of the remaining error a first-order lag removes in one step."""
    if tau <= 0.0:
        return 1.0
    return 1.0 - math.exp(-dt / tau)


@dataclass
class Limits:
    """Speeds and accelerations (SI units) and response time constants."""

    vxy_max: float = 12.0
    vz_up_max: float = 3.0
    vz_dn_max: float = 1.5
    acc_hor: float = 3.0
    acc_up: float = 4.0
    acc_dn: float = 3.0
    yaw_rate_max: float = math.radians(200.0)
    yaw_p: float = 2.8  # yaw-angle P gain, 1/s
    tilt_max: float = math.radians(35.0)
    body_rate_max: float = math.radians(220.0)
    tau: float = 0.3  # velocity response
    tau_att: float = 0.1  # attitude lag behind the tilt the acceleration needs
    tau_rate: float = 0.05  # body-rate response in body-rate mode
    drag: float = 0.35  # linear drag, 1/s, in body-rate mode and free fall
    hover_thrust: float = 0.5  # normalised thrust that holds altitude (PX4 MPC_THR_HOVER)


@dataclass
class VelocityCmd:
    v: Vec3
    yaw: Optional[float] = None  # absolute yaw target (rad); wins over yaw_rate
    yaw_rate: Optional[float] = None  # rad/s; None and no yaw = hold the current yaw


@dataclass
class AttitudeCmd:
    rates: Optional[Vec3] = None  # body FRD rad/s
    attitude: Optional[Vec3] = None  # roll, pitch, yaw target (rad)
    thrust: float = 0.5
    climb_rate_thrust: bool = False  # ArduPilot: thrust is a climb-rate demand
    yaw_rate: Optional[float] = None  # with an attitude: yaw rate override (rad/s)


@dataclass
class IdleCmd:
    pass


@dataclass
class VehicleState:
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    vz: float = 0.0
    ax: float = 0.0
    ay: float = 0.0
    az: float = 0.0
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0
    p: float = 0.0
    q: float = 0.0
    r: float = 0.0
    landed: bool = True
    ground_z: float = 0.0
    _yaw_dot: float = field(default=0.0, repr=False)

    @property
    def pos(self) -> Vec3:
        return (self.x, self.y, self.z)

    @property
    def vel(self) -> Vec3:
        return (self.vx, self.vy, self.vz)

    @property
    def alt(self) -> float:
        """Height above the ground, m."""
        return self.ground_z - self.z


def position_velocity(
    state: VehicleState,
    target: Vec3,
    limits: Limits,
    kp_xy: float = 0.95,
    kp_z: float = 1.0,
    v_ff: Vec3 = (0.0, 0.0, 0.0),
    vxy_max: Optional[float] = None,
    vz_up: Optional[float] = None,
    vz_dn: Optional[float] = None,
) -> Vec3:
    """P position loop (PX4 MPC_XY_P / MPC_Z_P like) -> velocity demand, speed-limited."""
    vxy_max = limits.vxy_max if vxy_max is None else vxy_max
    vz_up = limits.vz_up_max if vz_up is None else vz_up
    vz_dn = limits.vz_dn_max if vz_dn is None else vz_dn
    vn = kp_xy * (target[0] - state.x) + v_ff[0]
    ve = kp_xy * (target[1] - state.y) + v_ff[1]
    h = math.hypot(vn, ve)
    if h > vxy_max > 0.0:
        vn, ve = vn * vxy_max / h, ve * vxy_max / h
    vd = clamp(kp_z * (target[2] - state.z) + v_ff[2], -vz_up, vz_dn)
    return (vn, ve, vd)


def stopping_point(state: VehicleState, limits: Limits) -> Vec3:
    """Where the vehicle comes to rest braking at the horizontal acceleration limit."""
    v = math.hypot(state.vx, state.vy)
    if v < 1e-3 or limits.acc_hor <= 0.0:
        k = 0.0
    else:
        k = v / (2.0 * limits.acc_hor)  # distance / speed
    return (state.x + state.vx * k, state.y + state.vy * k, state.z)


def _tilt_for_accel(yaw: float, ax: float, ay: float, az: float, tilt_max: float) -> Tuple[float, float]:
    """Roll and pitch whose thrust vector gives the NED acceleration (ax, ay, az)."""
    c, s = math.cos(yaw), math.sin(yaw)
    a_f = c * ax + s * ay
    a_r = -s * ax + c * ay
    up = max(G - az, 0.3 * G)  # thrust must at least carry part of the weight
    pitch = math.atan2(-a_f, up)
    roll = math.atan2(a_r, math.hypot(a_f, up))
    return clamp(roll, -tilt_max, tilt_max), clamp(pitch, -tilt_max, tilt_max)


def _rates_from_euler_dot(roll, pitch, droll, dpitch, dyaw) -> Vec3:
    sr, cr = math.sin(roll), math.cos(roll)
    sp, cp = math.sin(pitch), math.cos(pitch)
    p = droll - sp * dyaw
    q = cr * dpitch + sr * cp * dyaw
    r = -sr * dpitch + cr * cp * dyaw
    return p, q, r


def _touch_ground(s: VehicleState) -> None:
    if s.z >= s.ground_z and s.vz >= 0.0:
        s.z = s.ground_z
        s.vx = s.vy = s.vz = 0.0
        s.ax = s.ay = s.az = 0.0
        s.landed = True


def _settle_on_ground(s: VehicleState, dt: float, limits: Limits) -> None:
    k = lag_factor(dt, limits.tau_att)
    droll = -s.roll * k
    dpitch = -s.pitch * k
    s.roll += droll
    s.pitch += dpitch
    s.p, s.q, s.r = droll / dt, dpitch / dt, 0.0
    s._yaw_dot = 0.0
    s.z = s.ground_z
    s.vx = s.vy = s.vz = 0.0
    s.ax = s.ay = s.az = 0.0


def step(s: VehicleState, cmd, limits: Limits, dt: float) -> VehicleState:
    """Advance the state by dt seconds under cmd. Mutates and returns s."""
    if isinstance(cmd, VelocityCmd):
        _step_velocity(s, cmd, limits, dt)
    elif isinstance(cmd, AttitudeCmd):
        _step_attitude(s, cmd, limits, dt)
    else:
        _step_idle(s, limits, dt)
    return s


def _step_velocity(s: VehicleState, cmd: VelocityCmd, L: Limits, dt: float) -> None:
    vn, ve, vd = (0.0 if not math.isfinite(c) else c for c in cmd.v)
    h = math.hypot(vn, ve)
    if h > L.vxy_max:
        vn, ve = vn * L.vxy_max / h, ve * L.vxy_max / h
    vd = clamp(vd, -L.vz_up_max, L.vz_dn_max)

    if s.landed:
        if vd < -0.05:
            s.landed = False  # lift off
        else:
            _settle_on_ground(s, dt, L)
            return

    ax = (vn - s.vx) / L.tau
    ay = (ve - s.vy) / L.tau
    az = (vd - s.vz) / L.tau
    ah = math.hypot(ax, ay)
    if ah > L.acc_hor:
        ax, ay = ax * L.acc_hor / ah, ay * L.acc_hor / ah
    az = clamp(az, -L.acc_up, L.acc_dn)
    # Never overshoot the setpoint within one step.
    if abs(ax * dt) > abs(vn - s.vx):
        ax = (vn - s.vx) / dt
    if abs(ay * dt) > abs(ve - s.vy):
        ay = (ve - s.vy) / dt
    if abs(az * dt) > abs(vd - s.vz):
        az = (vd - s.vz) / dt
    s.ax, s.ay, s.az = ax, ay, az
    s.vx += ax * dt
    s.vy += ay * dt
    s.vz += az * dt
    s.x += s.vx * dt
    s.y += s.vy * dt
    s.z += s.vz * dt

    # Yaw.
    if cmd.yaw is not None and math.isfinite(cmd.yaw):
        r_sp = L.yaw_p * wrap_pi(cmd.yaw - s.yaw)
    elif cmd.yaw_rate is not None and math.isfinite(cmd.yaw_rate):
        r_sp = cmd.yaw_rate
    else:
        r_sp = 0.0
    r_sp = clamp(r_sp, -L.yaw_rate_max, L.yaw_rate_max)
    s._yaw_dot += (r_sp - s._yaw_dot) * lag_factor(dt, L.tau_att)
    dyaw = s._yaw_dot

    roll_d, pitch_d = _tilt_for_accel(s.yaw, ax, ay, az, L.tilt_max)
    k = lag_factor(dt, L.tau_att)
    droll = (roll_d - s.roll) * k
    dpitch = (pitch_d - s.pitch) * k
    s.roll += droll
    s.pitch += dpitch
    s.yaw = wrap_pi(s.yaw + dyaw * dt)
    s.p, s.q, s.r = _rates_from_euler_dot(s.roll, s.pitch, droll / dt, dpitch / dt, dyaw)

    _touch_ground(s)


def _step_attitude(s: VehicleState, cmd: AttitudeCmd, L: Limits, dt: float) -> None:
    # Body-rate demand: given rates, or an attitude error turned into rates.
    if cmd.attitude is not None:
        kr = 1.0 / max(L.tau_att, 1e-3)
        p_sp = kr * wrap_pi(cmd.attitude[0] - s.roll)
        q_sp = kr * wrap_pi(cmd.attitude[1] - s.pitch)
        if cmd.yaw_rate is not None:
            r_sp = cmd.yaw_rate
        else:
            r_sp = L.yaw_p * wrap_pi(cmd.attitude[2] - s.yaw)
    elif cmd.rates is not None:
        p_sp, q_sp, r_sp = cmd.rates
    else:
        p_sp = q_sp = r_sp = 0.0
    lim = L.body_rate_max
    p_sp, q_sp, r_sp = (clamp(v, -lim, lim) for v in (p_sp, q_sp, r_sp))

    k = lag_factor(dt, L.tau_rate)
    s.p += (p_sp - s.p) * k
    s.q += (q_sp - s.q) * k
    s.r += (r_sp - s.r) * k

    if s.landed:
        # On the ground only yaw is free once airborne; roll/pitch stay level.
        pass
    else:
        qa = euler_to_quat(s.roll, s.pitch, s.yaw)
        wn = math.sqrt(s.p * s.p + s.q * s.q + s.r * s.r)
        if wn > 1e-9:
            half = 0.5 * wn * dt
            sh = math.sin(half) / wn
            dq = (math.cos(half), s.p * sh, s.q * sh, s.r * sh)
            qa = quat_mul(qa, dq)
            n = math.sqrt(sum(c * c for c in qa))
            qa = tuple(c / n for c in qa)
        s.roll, s.pitch, s.yaw = quat_to_euler(qa)

    # Thrust (specific force along body -z, m/s^2).
    tilt_c = max(math.cos(s.roll) * math.cos(s.pitch), 0.2)
    if cmd.climb_rate_thrust:
        th = clamp(cmd.thrust, 0.0, 1.0)
        if th >= 0.5:
            vz_sp = -(th - 0.5) * 2.0 * L.vz_up_max
        else:
            vz_sp = (0.5 - th) * 2.0 * L.vz_dn_max
        az_des = clamp((vz_sp - s.vz) / L.tau, -L.acc_up, L.acc_dn)
        T = clamp((G - az_des) / tilt_c, 0.0, 2.5 * G)
    else:
        th = clamp(cmd.thrust, 0.0, 1.0)
        T = G * th / max(L.hover_thrust, 1e-3)

    fx, fy, fz = body_to_ned(s.roll, s.pitch, s.yaw, (0.0, 0.0, -T))
    ax = fx - L.drag * s.vx
    ay = fy - L.drag * s.vy
    # The climb-rate controller already accounts for everything vertical; raw thrust meets drag.
    az = fz + G - (0.0 if cmd.climb_rate_thrust else L.drag * s.vz)

    if s.landed:
        if az < -0.05:
            s.landed = False
        else:
            _settle_on_ground(s, dt, L)
            return

    s.ax, s.ay, s.az = ax, ay, az
    s.vx += ax * dt
    s.vy += ay * dt
    s.vz += az * dt
    s.x += s.vx * dt
    s.y += s.vy * dt
    s.z += s.vz * dt
    _touch_ground(s)


def _step_idle(s: VehicleState, L: Limits, dt: float) -> None:
    if s.landed:
        _settle_on_ground(s, dt, L)
        return
    s.ax = -L.drag * s.vx
    s.ay = -L.drag * s.vy
    s.az = G - L.drag * s.vz
    s.vx += s.ax * dt
    s.vy += s.ay * dt
    s.vz += s.az * dt
    s.x += s.vx * dt
    s.y += s.vy * dt
    s.z += s.vz * dt
    s._yaw_dot = 0.0
    _touch_ground(s)
