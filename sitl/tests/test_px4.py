"""PX4 flavour: offboard rules, failsafe, setpoint handling, body-rate mode, pilot takeover."""

import math

import pytest

from harness import (PX4_HOLD, PX4_OFFBOARD, PX4_POSCTL, mavlink)

FWD = 0x05C7  # velocity + yaw rate


def start_offboard(c, vn=0.0, ve=0.0, vd=0.0, frame=mavlink.MAV_FRAME_LOCAL_NED, yaw_rate=0.0):
    """Stream a velocity setpoint at 20 Hz, then switch to OFFBOARD; return the stream handle."""
    stream = c.every(0.05, lambda: c.velocity_setpoint(vn, ve, vd, yaw_rate, frame=frame))
    c.wait_for(types=["HEARTBEAT"])  # a few setpoints have gone out meanwhile
    assert c.set_mode_px4(6) == mavlink.MAV_RESULT_ACCEPTED
    c.heartbeat(lambda m: m.custom_mode == PX4_OFFBOARD, timeout=3)
    return stream


def test_offboard_refused_without_setpoint_stream(mock, companion):
    h = mock("--start-airborne", "5", log_commands=True)
    c = companion(h.companion_port)
    c.heartbeat(lambda m: m.custom_mode == PX4_HOLD and m.base_mode & 128)
    assert c.set_mode_px4(6) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    c.wait_statustext("Offboard")
    hb = c.heartbeat()
    assert hb.custom_mode == PX4_HOLD
    # ack comes from 1/1, addressed to the requester (1/191)
    acks = [r for r in h.commands() if r["type"] == "COMMAND_LONG"]
    assert acks[-1]["result"].startswith("TEMPORARILY_REJECTED")


def test_offboard_velocity_moves_at_commanded_speed_then_failsafe_to_hold(mock, companion):
    h = mock("--start-airborne", "5", "--start-yaw", "90", log_commands=True)
    c = companion(h.companion_port)
    c.heartbeat(lambda m: m.base_mode & 128)
    # BODY_NED forward 2 m/s with the vehicle facing east: it must fly east.
    stream = start_offboard(c, vn=2.0, frame=mavlink.MAV_FRAME_BODY_NED)
    p0 = c.wait_for(types=["LOCAL_POSITION_NED"])
    c.wait_for(lambda m: m.time_boot_ms - p0.time_boot_ms > 1500, types=["LOCAL_POSITION_NED"])
    a = c.wait_for(types=["LOCAL_POSITION_NED"])
    b = c.wait_for(lambda m: m.time_boot_ms - a.time_boot_ms >= 1000, types=["LOCAL_POSITION_NED"])
    dt = (b.time_boot_ms - a.time_boot_ms) / 1000.0
    assert (b.y - a.y) / dt == pytest.approx(2.0, abs=0.1)  # east at 2 m/s
    assert abs(b.x - a.x) / dt < 0.05
    assert b.vy == pytest.approx(2.0, abs=0.05) and abs(b.z + 5.0) < 0.1
    # Stop streaming: Hold after COM_OF_LOSS_T (1 s), with a STATUSTEXT.
    c.cancel(stream)
    c.heartbeat(lambda m: m.custom_mode == PX4_HOLD, timeout=3)
    c.wait_statustext("offboard signal lost")
    last_sp = max(r["t_boot_s"] for r in h.setpoints())
    fs = [e for e in h.events("MODE_CHANGE") if e["fields"]["source"] == "failsafe"]
    assert len(fs) == 1 and fs[0]["fields"]["to"] == "HOLD"
    assert fs[0]["t_boot_s"] - last_sp == pytest.approx(1.0, abs=0.05)
    # And Hold brakes to a stop.
    c.wait_for(lambda m: math.hypot(m.vx, m.vy) < 0.1, types=["LOCAL_POSITION_NED"], timeout=5)


def test_setpoints_not_applied_outside_offboard_but_count_as_signal(mock, companion):
    h = mock("--start-airborne", "5", log_commands=True)
    c = companion(h.companion_port)
    c.heartbeat(lambda m: m.base_mode & 128)
    c.every(0.05, lambda: c.velocity_setpoint(3.0, 0, 0))
    c.run_for(1.0)  # streaming in HOLD
    p = c.wait_for(types=["LOCAL_POSITION_NED"])
    assert abs(p.vx) < 0.05 and abs(p.x) < 0.05
    recs = [r for r in h.commands() if r["type"] == "SET_POSITION_TARGET_LOCAL_NED"]
    assert recs and all(r["result"] == "not applied (mode HOLD)" for r in recs)
    assert c.set_mode_px4(6) == mavlink.MAV_RESULT_ACCEPTED
    c.wait_for(lambda m: m.vx > 2.5, types=["LOCAL_POSITION_NED"], timeout=3)


def test_unsupported_frame_rejected(mock, companion):
    h = mock("--start-airborne", "5", log_commands=True)
    c = companion(h.companion_port)
    c.heartbeat(lambda m: m.base_mode & 128)
    frd = c.every(0.05, lambda: c.velocity_setpoint(1.0, 0, 0, frame=mavlink.MAV_FRAME_BODY_FRD))
    c.wait_statustext("coordinate frame 12 unsupported")
    # Rejected setpoints are no offboard signal.
    assert c.set_mode_px4(6) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    recs = [r for r in h.commands() if r["type"] == "SET_POSITION_TARGET_LOCAL_NED"]
    assert recs and all(r["result"].startswith("rejected") for r in recs)
    # A yaw-rate-only mask is "invalid" too.
    c.cancel(frd)
    c.every(0.05, lambda: c.velocity_setpoint(0, 0, 0, 0.5, type_mask=0x05FF))
    c.wait_statustext("invalid")
    assert c.set_mode_px4(6) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED


def test_setpoints_for_another_system_ignored(mock, companion):
    h = mock("--start-airborne", "5", log_commands=True)
    c = companion(h.companion_port)
    c.heartbeat(lambda m: m.base_mode & 128)
    other = c.every(0.05, lambda: c.velocity_setpoint(1.0, 0, 0, target_system=2))
    c.wait_for(types=["HEARTBEAT"])
    c.wait_for(types=["HEARTBEAT"])
    assert c.set_mode_px4(6) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    recs = [r for r in h.commands() if r["type"] == "SET_POSITION_TARGET_LOCAL_NED"]
    assert recs and all(r["result"].startswith("ignored") for r in recs)
    # target_system 0 (broadcast) is accepted.
    c.cancel(other)
    c.every(0.05, lambda: c.velocity_setpoint(1.0, 0, 0, target_system=0, target_component=0))
    c.wait_for(types=["HEARTBEAT"])
    assert c.set_mode_px4(6) == mavlink.MAV_RESULT_ACCEPTED


def test_pilot_mode_change_seen_in_heartbeat_and_setpoints_stop_applying(mock, companion):
    h = mock("--start-airborne", "5", "--pilot-mode-change", "3.0:POSCTL", log_commands=True)
    c = companion(h.companion_port)
    c.heartbeat(lambda m: m.base_mode & 128)
    start_offboard(c, vn=1.0)
    c.heartbeat(lambda m: m.custom_mode == PX4_POSCTL, timeout=5)
    att = c.wait_for(types=["ATTITUDE"])
    assert 3.0 <= att.time_boot_ms / 1000.0 < 3.6
    pilot = [e for e in h.events("MODE_CHANGE") if e["fields"]["source"] == "pilot"]
    assert len(pilot) == 1 and pilot[0]["t_boot_s"] == pytest.approx(3.0, abs=0.02)
    c.run_for(0.3)
    after = [r for r in h.commands()
             if r["type"] == "SET_POSITION_TARGET_LOCAL_NED" and r["t_boot_s"] > 3.05]
    assert after and all(r["mode"] == "POSCTL" and r["result"].startswith("not applied") for r in after)
    # POSCTL with centred sticks: the vehicle brakes and holds.
    c.wait_for(lambda m: abs(m.vx) < 0.05, types=["LOCAL_POSITION_NED"], timeout=4)


def test_attitude_tilts_when_accelerating(mock, companion):
    h = mock("--start-airborne", "5")
    c = companion(h.companion_port)
    c.heartbeat(lambda m: m.base_mode & 128)
    c.cancel(start_offboard(c, vn=0.0))
    c.every(0.05, lambda: c.velocity_setpoint(4.0, 0, 0))
    # Accelerating north with yaw 0: nose down by roughly atan(3/9.8) ~ 17 deg.
    a = c.wait_for(lambda m: m.pitch < -math.radians(10), types=["ATTITUDE"], timeout=2)
    assert abs(a.roll) < math.radians(1)
    q = c.wait_for(types=["ATTITUDE_QUATERNION"])
    roll, pitch, _ = _euler(q)
    assert pitch < -math.radians(5)
    # At constant speed it levels again.
    c.wait_for(lambda m: m.vx > 3.95, types=["LOCAL_POSITION_NED"], timeout=4)
    c.wait_for(lambda m: abs(m.pitch) < math.radians(1), types=["ATTITUDE"], timeout=2)


def _euler(q):
    w, x, y, z = q.q1, q.q2, q.q3, q.q4
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1, min(1, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def test_body_rate_mode_climbs_with_thrust_above_hover(mock, companion):
    h = mock("--start-airborne", "5", log_commands=True)
    c = companion(h.companion_port)
    c.heartbeat(lambda m: m.base_mode & 128)
    thrust = {"v": 0.5}
    c.every(0.05, lambda: c.attitude_target(rates=(0, 0, 0), thrust=thrust["v"], type_mask=128))
    c.wait_for(types=["HEARTBEAT"])
    assert c.set_mode_px4(6) == mavlink.MAV_RESULT_ACCEPTED
    c.heartbeat(lambda m: m.custom_mode == PX4_OFFBOARD)
    p0 = c.wait_for(types=["LOCAL_POSITION_NED"])
    assert abs(p0.vz) < 0.05  # hover thrust holds
    thrust["v"] = 0.65
    p = c.wait_for(lambda m: m.z < p0.z - 1.0, types=["LOCAL_POSITION_NED"], timeout=3)
    assert p.vz < -0.5
    recs = [r for r in h.commands() if r["type"] == "SET_ATTITUDE_TARGET"]
    assert any(r["result"] == "applied" for r in recs)


def test_takeoff_nan_altitude_uses_mis_takeoff_alt_and_lands(mock, companion):
    h = mock("--param", "MIS_TAKEOFF_ALT=1.5", "--param", "MPC_LAND_SPEED=1.5",
             "--param", "COM_DISARM_LAND=0.5")
    c = companion(h.companion_port)
    c.heartbeat()
    assert c.arm() == mavlink.MAV_RESULT_ACCEPTED
    nan = float("nan")
    assert c.command(mavlink.MAV_CMD_NAV_TAKEOFF, nan, nan, nan, nan, nan, nan, nan) == 0
    c.wait_for(lambda m: m.landed_state == mavlink.MAV_LANDED_STATE_TAKEOFF, types=["EXTENDED_SYS_STATE"])
    c.heartbeat(lambda m: m.custom_mode == PX4_HOLD, timeout=5)
    p = c.wait_for(types=["LOCAL_POSITION_NED"])
    assert p.z == pytest.approx(-1.5, abs=0.12)
    g = c.wait_for(types=["GLOBAL_POSITION_INT"])
    assert g.relative_alt / 1000 == pytest.approx(1.5, abs=0.12)
    # Disarm in the air is denied, landing ends disarmed.
    assert c.arm(False) == mavlink.MAV_RESULT_DENIED
    assert c.command(mavlink.MAV_CMD_NAV_LAND) == 0
    c.heartbeat(lambda m: not (m.base_mode & 128), timeout=6)
    e = c.wait_for(types=["EXTENDED_SYS_STATE"])
    assert e.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND


def test_reposition_then_rtl_returns_home_and_lands(mock, companion):
    h = mock("--start-airborne", "3", "--param", "RTL_RETURN_ALT=4", "--param", "MPC_LAND_SPEED=2",
             "--param", "COM_DISARM_LAND=0.5", "--param", "MPC_Z_VEL_MAX_DN=2", log_commands=True)
    c = companion(h.companion_port)
    g = c.wait_for(types=["GLOBAL_POSITION_INT"])
    lat = g.lat + int(round(math.degrees(4.0 / 6378137.0) * 1e7))  # 4 m north
    c.mav.command_int_send(1, 1, mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_CMD_DO_REPOSITION, 0, 0,
                           -1, 1, 0, float("nan"), lat, g.lon, g.alt / 1000.0)
    assert c.wait_for(types=["COMMAND_ACK"]).result == 0
    c.wait_for(lambda m: abs(m.x - 4.0) < 0.1 and abs(m.vx) < 0.05, types=["LOCAL_POSITION_NED"],
               timeout=10)
    assert c.command(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH) == 0
    c.wait_for(lambda m: m.z < -3.8, types=["LOCAL_POSITION_NED"], timeout=5)  # climbs to 4 m
    c.heartbeat(lambda m: not (m.base_mode & 128), timeout=15)
    p = c.wait_for(types=["LOCAL_POSITION_NED"])
    assert abs(p.x) < 0.6 and p.z == 0.0
    # RTL is not armable on PX4
    assert c.arm() == mavlink.MAV_RESULT_DENIED


def test_mode_change_by_set_mode_message_and_command_int(mock, companion):
    h = mock("--start-airborne", "3")
    c = companion(h.companion_port)
    c.heartbeat(lambda m: m.custom_mode == PX4_HOLD)
    c.mav.set_mode_send(1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_POSCTL)
    ack = c.wait_for(lambda m: m.command == mavlink.MAV_CMD_DO_SET_MODE, types=["COMMAND_ACK"])
    assert ack.result == 0
    c.heartbeat(lambda m: m.custom_mode == PX4_POSCTL)
    c.mav.command_int_send(1, 1, 0, mavlink.MAV_CMD_DO_SET_MODE, 0, 0, 1, 4, 3, 0, 0, 0, 0)
    assert c.wait_for(types=["COMMAND_ACK"]).result == 0
    c.heartbeat(lambda m: m.custom_mode == PX4_HOLD)
    # Missions are not modelled: AUTO.MISSION is denied.
    assert c.set_mode_px4(4, 4) == mavlink.MAV_RESULT_DENIED
