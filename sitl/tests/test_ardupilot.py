"""ArduPilot Copter flavour: GUIDED rules, GUID_TIMEOUT, frames, targets, body rates, takeoff."""

import math

import pytest

from harness import AP_GUIDED, AP_LAND, AP_LOITER, AP_STABILIZE, mavlink


def guided_airborne(mock, companion, *extra):
    h = mock("--autopilot", "ardupilot", "--start-airborne", "5", "--start-mode", "GUIDED",
             *extra, autopilot="ardupilot", log_commands=True)
    c = companion(h.companion_port)
    hb = c.heartbeat(lambda m: m.base_mode & 128)
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.custom_mode == AP_GUIDED
    return h, c


def test_guided_velocity_then_stops_after_guid_timeout(mock, companion):
    h, c = guided_airborne(mock, companion)
    stream = c.every(0.1, lambda: c.velocity_setpoint(2.0, 0, 0))
    c.wait_for(lambda m: m.vx > 1.95, types=["LOCAL_POSITION_NED"], timeout=3)
    c.cancel(stream)
    # Still flying the last velocity well inside GUID_TIMEOUT (3 s) ...
    c.run_for(0.3)  # let the last setpoints in flight be received and logged
    last = max(r["t_boot_s"] for r in h.setpoints())
    p = c.wait_for(lambda m: m.time_boot_ms / 1000 > last + 2.5, types=["LOCAL_POSITION_NED"], timeout=4)
    assert p.vx > 1.9
    # ... then it stops, and stays in GUIDED.
    stopped = c.wait_for(lambda m: abs(m.vx) < 0.05, types=["LOCAL_POSITION_NED"], timeout=4)
    assert stopped.time_boot_ms / 1000 > last + 3.0
    ev = h.events("GUIDED_TIMEOUT")
    assert len(ev) == 1 and ev[0]["t_boot_s"] - last == pytest.approx(3.0, abs=0.05)
    assert c.heartbeat().custom_mode == AP_GUIDED


def test_guid_timeout_param_is_used(mock, companion):
    h, c = guided_airborne(mock, companion, "--param", "GUID_TIMEOUT=1.0")
    stream = c.every(0.1, lambda: c.velocity_setpoint(0, 1.5, 0))
    c.wait_for(lambda m: m.vy > 1.45, types=["LOCAL_POSITION_NED"], timeout=3)
    c.cancel(stream)
    c.wait_for(lambda m: abs(m.vy) < 0.05, types=["LOCAL_POSITION_NED"], timeout=3)
    last = max(r["t_boot_s"] for r in h.setpoints())
    assert h.events("GUIDED_TIMEOUT")[0]["t_boot_s"] - last == pytest.approx(1.0, abs=0.05)


def test_body_ned_rotated_by_heading(mock, companion):
    h, c = guided_airborne(mock, companion, "--start-yaw", "-90")
    c.every(0.1, lambda: c.velocity_setpoint(1.0, 0, 0, frame=mavlink.MAV_FRAME_BODY_NED))
    p = c.wait_for(lambda m: m.vy < -0.95, types=["LOCAL_POSITION_NED"], timeout=3)  # west
    assert abs(p.vx) < 0.05


def test_setpoints_ignored_outside_guided(mock, companion):
    h = mock("--autopilot", "ardupilot", "--start-airborne", "5", autopilot="ardupilot",
             log_commands=True)
    c = companion(h.companion_port)
    c.heartbeat(lambda m: m.custom_mode == AP_LOITER)
    c.every(0.1, lambda: c.velocity_setpoint(2.0, 0, 0))
    c.run_for(1.0)
    assert abs(c.wait_for(types=["LOCAL_POSITION_NED"]).vx) < 0.02
    assert all(r["result"].startswith("ignored: not in GUIDED") for r in h.setpoints())
    # GUIDED needs no prior stream on ArduPilot.
    assert c.set_mode_ap(AP_GUIDED) == mavlink.MAV_RESULT_ACCEPTED
    c.wait_for(lambda m: m.vx > 1.5, types=["LOCAL_POSITION_NED"], timeout=3)


def test_unsupported_frame_stops_the_vehicle(mock, companion):
    h, c = guided_airborne(mock, companion)
    stream = c.every(0.1, lambda: c.velocity_setpoint(2.0, 0, 0))
    c.wait_for(lambda m: m.vx > 1.9, types=["LOCAL_POSITION_NED"], timeout=3)
    c.cancel(stream)
    c.velocity_setpoint(2.0, 0, 0, frame=mavlink.MAV_FRAME_BODY_FRD)
    c.wait_for(lambda m: abs(m.vx) < 0.05, types=["LOCAL_POSITION_NED"], timeout=3)
    assert h.setpoints()[-1]["result"].startswith("stop: coordinate frame 12")


def test_position_offset_target_no_timeout(mock, companion):
    h, c = guided_airborne(mock, companion, "--param", "GUID_TIMEOUT=0.5")
    p0 = c.wait_for(types=["LOCAL_POSITION_NED"])
    # position only (0x0DF8): 3 m north of where we are, in LOCAL_OFFSET_NED
    c.mav.set_position_target_local_ned_send(0, 1, 1, mavlink.MAV_FRAME_LOCAL_OFFSET_NED, 0x0DF8,
                                            3.0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    p = c.wait_for(lambda m: abs(m.x - (p0.x + 3.0)) < 0.05 and abs(m.vx) < 0.05,
                   types=["LOCAL_POSITION_NED"], timeout=10)
    assert abs(p.z - p0.z) < 0.1
    assert h.events("GUIDED_TIMEOUT") == []  # position targets do not time out


def test_setpoints_for_another_system_ignored(mock, companion):
    h, c = guided_airborne(mock, companion)
    c.every(0.1, lambda: c.velocity_setpoint(2.0, 0, 0, target_system=7))
    c.run_for(1.0)
    assert abs(c.wait_for(types=["LOCAL_POSITION_NED"]).vx) < 0.02
    assert h.setpoints() and all(r["result"].startswith("ignored: target") for r in h.setpoints())


def test_body_rate_climb_rate_thrust(mock, companion):
    h, c = guided_airborne(mock, companion)
    thrust = {"v": 0.5}
    rates = c.every(0.05, lambda: c.attitude_target(rates=(0, 0, 0), thrust=thrust["v"], type_mask=128))
    p0 = c.wait_for(types=["LOCAL_POSITION_NED"])
    c.run_for(0.5)
    p1 = c.wait_for(types=["LOCAL_POSITION_NED"])
    assert abs(p1.z - p0.z) < 0.05  # 0.5 = hold altitude
    thrust["v"] = 0.9  # climb at 0.8 * WPNAV_SPEED_UP (2.5 m/s) = 2 m/s
    p = c.wait_for(lambda m: m.vz < -1.9, types=["LOCAL_POSITION_NED"], timeout=3)
    assert p.z < p1.z
    # Mixed rate ignore bits stop the vehicle (ArduPilot: all three or none).
    c.cancel(rates)
    c.attitude_target(rates=(0, 0, 0), thrust=0.9, type_mask=128 | 4)
    c.wait_for(lambda m: abs(m.vz) < 0.05, types=["LOCAL_POSITION_NED"], timeout=3)


def test_takeoff_needs_guided_and_uses_param7(mock, companion):
    h = mock("--autopilot", "ardupilot", "--param", "LAND_SPEED=150", autopilot="ardupilot",
             log_commands=True)
    c = companion(h.companion_port)
    c.heartbeat(lambda m: m.custom_mode == AP_STABILIZE)
    assert c.arm() == mavlink.MAV_RESULT_ACCEPTED
    assert c.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.0) == mavlink.MAV_RESULT_FAILED
    assert c.set_mode_ap(AP_GUIDED) == mavlink.MAV_RESULT_ACCEPTED
    assert c.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.0) == mavlink.MAV_RESULT_ACCEPTED
    c.wait_for(lambda m: m.landed_state == mavlink.MAV_LANDED_STATE_TAKEOFF, types=["EXTENDED_SYS_STATE"])
    p = c.wait_for(lambda m: abs(m.z + 2.0) < 0.1 and abs(m.vz) < 0.05, types=["LOCAL_POSITION_NED"],
                   timeout=6)
    assert c.heartbeat().custom_mode == AP_GUIDED  # ArduPilot stays in GUIDED after takeoff
    # LAND disarms on touchdown.
    assert c.command(mavlink.MAV_CMD_NAV_LAND) == 0
    c.heartbeat(lambda m: m.custom_mode == AP_LAND)
    c.heartbeat(lambda m: not (m.base_mode & 128), timeout=6)
    assert p is not None


def test_set_mode_message_acked_with_msg_id(mock, companion):
    h = mock("--autopilot", "ardupilot", "--start-airborne", "5", autopilot="ardupilot")
    c = companion(h.companion_port)
    c.heartbeat(lambda m: m.custom_mode == AP_LOITER)
    c.mav.set_mode_send(1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, AP_GUIDED)
    ack = c.wait_for(lambda m: m.command == 11, types=["COMMAND_ACK"], timeout=2)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    c.heartbeat(lambda m: m.custom_mode == AP_GUIDED)
    # An unknown mode number fails.
    assert c.set_mode_ap(42) == mavlink.MAV_RESULT_FAILED


def test_pilot_takes_over_to_loiter(mock, companion):
    h, c = guided_airborne(mock, companion, "--pilot-mode-change", "2.5:LOITER")
    c.every(0.1, lambda: c.velocity_setpoint(1.0, 0, 0))
    c.heartbeat(lambda m: m.custom_mode == AP_LOITER, timeout=5)
    c.wait_for(lambda m: abs(m.vx) < 0.05, types=["LOCAL_POSITION_NED"], timeout=4)
    late = [r for r in h.setpoints() if r["t_boot_s"] > 2.55]
    assert late and all(r["result"].startswith("ignored: not in GUIDED") for r in late)
    assert math.isclose(h.events("MODE_CHANGE")[-1]["t_boot_s"], 2.5, abs_tol=0.02)
