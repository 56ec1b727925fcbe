"""--vehicle-type: HEARTBEAT.type and ArduPilot's per-firmware mode numbers.

WHY: ArduPilot's custom_mode 4 is GUIDED on Copter but HOLD on Rover (and ACRO on Plane). The
mock must report a Rover's HOLD as 4 so boxtrack's refusal of non-multirotors can be tested
against a heartbeat that would otherwise read as "GUIDED".
"""

import pytest

from harness import AP_GUIDED, mavlink

ROVER_MANUAL, ROVER_HOLD, ROVER_GUIDED = 0, 4, 15
PLANE_ACRO, PLANE_GUIDED = 4, 15


def test_ardupilot_rover_reports_ground_rover_and_hold_is_4(mock, companion):
    h = mock("--autopilot", "ardupilot", "--vehicle-type", "rover", autopilot="ardupilot",
             log_commands=True)
    c = companion(h.companion_port)
    hb = c.heartbeat()
    assert hb.type == mavlink.MAV_TYPE_GROUND_ROVER
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert hb.custom_mode == ROVER_MANUAL  # Rover's ground start mode
    # DO_SET_MODE 4 is HOLD on a Rover, and the heartbeat shows 4.
    assert c.set_mode_ap(ROVER_HOLD) == mavlink.MAV_RESULT_ACCEPTED
    hb = c.heartbeat(lambda m: m.custom_mode == ROVER_HOLD, timeout=3)
    assert hb.type == mavlink.MAV_TYPE_GROUND_ROVER
    assert h.events("MODE_CHANGE")[-1]["fields"]["to"] == "HOLD"
    # GUIDED is 15 on a Rover.
    assert c.set_mode_ap(ROVER_GUIDED) == mavlink.MAV_RESULT_ACCEPTED
    c.heartbeat(lambda m: m.custom_mode == ROVER_GUIDED, timeout=3)
    assert h.events("MODE_CHANGE")[-1]["fields"]["to"] == "GUIDED"
    # A rover does not land.
    assert c.command(mavlink.MAV_CMD_NAV_LAND) == mavlink.MAV_RESULT_UNSUPPORTED


def test_rover_start_mode_hold_heartbeats_4(mock, companion):
    h = mock("--autopilot", "ardupilot", "--vehicle-type", "rover", "--start-mode", "HOLD",
             autopilot="ardupilot")
    hb = companion(h.companion_port).heartbeat()
    assert (hb.type, hb.custom_mode) == (mavlink.MAV_TYPE_GROUND_ROVER, ROVER_HOLD)


def test_ardupilot_plane_acro_is_4_and_guided_15(mock, companion):
    h = mock("--autopilot", "ardupilot", "--vehicle-type", "plane", "--start-mode", "ACRO",
             autopilot="ardupilot")
    c = companion(h.companion_port)
    hb = c.heartbeat()
    assert (hb.type, hb.custom_mode) == (mavlink.MAV_TYPE_FIXED_WING, PLANE_ACRO)
    assert c.set_mode_ap(PLANE_GUIDED) == mavlink.MAV_RESULT_ACCEPTED
    c.heartbeat(lambda m: m.custom_mode == PLANE_GUIDED, timeout=3)


@pytest.mark.parametrize("extra, mav_type", [
    ((), mavlink.MAV_TYPE_QUADROTOR),
    (("--vehicle-type", "rover"), mavlink.MAV_TYPE_GROUND_ROVER),
])
def test_px4_vehicle_type_sets_only_the_heartbeat_type(mock, companion, extra, mav_type):
    h = mock("--autopilot", "px4", *extra, autopilot="px4")
    c = companion(h.companion_port)
    assert c.heartbeat().type == mav_type
    # PX4's offboard is main mode 6 whatever the type.
    assert c.set_mode_px4(6) != mavlink.MAV_RESULT_UNSUPPORTED


def test_quadrotor_is_the_default_and_unknown_types_are_refused(mock, companion):
    h = mock("--autopilot", "ardupilot", "--start-mode", "GUIDED", autopilot="ardupilot")
    hb = companion(h.companion_port).heartbeat()
    assert (hb.type, hb.custom_mode) == (mavlink.MAV_TYPE_QUADROTOR, AP_GUIDED)
    with pytest.raises(RuntimeError):
        mock("--autopilot", "ardupilot", "--vehicle-type", "submarine", autopilot="ardupilot",
             timeout=5)
