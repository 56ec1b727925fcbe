"""Pure kinematics of the mock (no sockets, no processes)."""

import math

import pytest

from mockap import kinematics as kin
from mockap.kinematics import AttitudeCmd, IdleCmd, Limits, VehicleState, VelocityCmd

DT = 0.01


def airborne(**kw):
    return VehicleState(z=-10.0, landed=False, **kw)


def run(s, cmd, seconds, limits=None, record=None):
    L = limits or Limits()
    for _ in range(int(round(seconds / DT))):
        kin.step(s, cmd, L, DT)
        if record is not None:
            record.append((s.vx, s.vy, s.vz, s.roll, s.pitch, s.yaw))
    return s


def test_velocity_first_order_response_reaches_setpoint():
    # Small step: never acceleration-limited, so it is a pure first-order lag.
    L = Limits(tau=0.3, acc_hor=100.0)
    s = run(airborne(), VelocityCmd((0.5, 0.0, 0.0)), 0.3, L)
    assert s.vx == pytest.approx(0.5 * (1 - math.exp(-1)), rel=0.05)
    run(s, VelocityCmd((0.5, 0.0, 0.0)), 2.0, L)
    assert s.vx == pytest.approx(0.5, abs=1e-3)


def test_acceleration_and_speed_limits():
    L = Limits(acc_hor=3.0, vxy_max=5.0)
    rec = []
    s = run(airborne(), VelocityCmd((20.0, 0.0, 0.0)), 4.0, L, rec)
    accs = [(b[0] - a[0]) / DT for a, b in zip(rec, rec[1:])]
    assert max(accs) <= 3.0 + 1e-6
    assert s.vx == pytest.approx(5.0, abs=0.01)


@pytest.mark.parametrize("yaw_deg", [0.0, 90.0, -135.0])
def test_tilt_follows_body_acceleration(yaw_deg):
    yaw = math.radians(yaw_deg)
    s = airborne(yaw=yaw)
    # Accelerate forward (along the heading): nose down, no roll.
    n, e = kin.yaw_rotate(yaw, 3.0, 0.0)
    run(s, VelocityCmd((n, e, 0.0), yaw=yaw), 0.4)
    assert s.pitch < -0.15 and abs(s.roll) < 0.02
    # Decelerating: nose up.
    run(s, VelocityCmd((0.0, 0.0, 0.0), yaw=yaw), 0.4)
    assert s.pitch > 0.1
    # Accelerate to the right: roll right (positive).
    s2 = airborne(yaw=yaw)
    n, e = kin.yaw_rotate(yaw, 0.0, 3.0)
    run(s2, VelocityCmd((n, e, 0.0), yaw=yaw), 0.4)
    assert s2.roll > 0.15 and abs(s2.pitch) < 0.02


def test_tilt_magnitude_matches_acceleration_after_lag():
    L = Limits(acc_hor=2.0, tau_att=0.1)
    s = run(airborne(), VelocityCmd((10.0, 0.0, 0.0)), 1.0, L)  # steady 2 m/s^2
    assert s.pitch == pytest.approx(-math.atan(2.0 / kin.G), abs=0.01)


def test_attitude_lags_the_acceleration():
    L = Limits(acc_hor=3.0, tau_att=0.2)
    s = airborne()
    kin.step(s, VelocityCmd((10.0, 0.0, 0.0)), L, DT)
    # The acceleration is there at once, the tilt only after the lag.
    assert s.ax == pytest.approx(3.0)
    assert abs(s.pitch) < 0.5 * math.atan(3.0 / kin.G)


def test_yaw_rate_and_body_rate():
    s = run(airborne(), VelocityCmd((0.0, 0.0, 0.0), yaw_rate=math.radians(30)), 3.0)
    assert math.degrees(s.yaw) == pytest.approx(90 - 30 * 0.1, abs=2.0)
    assert s.r == pytest.approx(math.radians(30), rel=0.01)


def test_ground_contact_and_liftoff():
    s = VehicleState()  # landed at z = 0
    run(s, VelocityCmd((1.0, 0.0, 1.0)), 1.0)
    assert s.landed and s.z == 0.0 and s.vx == 0.0
    run(s, VelocityCmd((0.0, 0.0, -1.0)), 1.0)
    assert not s.landed and s.z < -0.5
    run(s, VelocityCmd((0.0, 0.0, 1.0)), 3.0)
    assert s.landed and s.z == 0.0 and s.vz == 0.0


def test_motors_off_in_air_falls_to_the_ground():
    s = airborne()
    run(s, IdleCmd(), 3.0)
    assert s.landed and s.z == 0.0


def test_body_rate_mode_thrust_above_hover_climbs():
    L = Limits(hover_thrust=0.5)
    s = run(airborne(), AttitudeCmd(rates=(0.0, 0.0, 0.0), thrust=0.6), 2.0, L)
    assert s.z < -10.0 - 2.0  # a = g*(0.6/0.5 - 1) ~ 1.96 m/s^2 -> ~3.9 m in 2 s
    s = run(airborne(), AttitudeCmd(rates=(0.0, 0.0, 0.0), thrust=0.5), 2.0, L)
    assert s.z == pytest.approx(-10.0, abs=0.01)


def test_body_rate_mode_pitch_rate_integrates_and_accelerates_forward():
    s = airborne()
    run(s, AttitudeCmd(rates=(0.0, -0.2, 0.0), thrust=0.5), 1.0)
    assert s.pitch == pytest.approx(-0.2, abs=0.03)
    run(s, AttitudeCmd(rates=(0.0, 0.0, 0.0), thrust=0.5), 1.0)
    assert s.vx > 1.0  # nose down -> forward


def test_climb_rate_thrust_ardupilot():
    L = Limits(vz_up_max=2.5, vz_dn_max=1.5)
    s = run(airborne(), AttitudeCmd(rates=(0, 0, 0), thrust=1.0, climb_rate_thrust=True), 3.0, L)
    assert s.vz == pytest.approx(-2.5, abs=0.1)
    s = run(airborne(), AttitudeCmd(rates=(0, 0, 0), thrust=0.5, climb_rate_thrust=True), 2.0, L)
    assert s.z == pytest.approx(-10.0, abs=0.05)


def test_position_loop_converges():
    s = airborne()
    L = Limits()
    for _ in range(1000):
        v = kin.position_velocity(s, (5.0, -3.0, -12.0), L)
        kin.step(s, VelocityCmd(v), L, DT)
    assert kin.VehicleState(x=5, y=-3, z=-12).pos == pytest.approx(s.pos, abs=0.05)


def test_quaternion_round_trip():
    for e in [(0.1, -0.2, 2.5), (-0.5, 0.3, -3.0)]:
        assert kin.quat_to_euler(kin.euler_to_quat(*e)) == pytest.approx(e, abs=1e-9)
