"""Protocol behaviour common to both flavours, faults, records and process hygiene."""

import math
import os
import signal
import struct
import subprocess
import time
from pathlib import Path

import pytest

from harness import (MOCK, PYTHON, Companion, PX4_HOLD, free_udp_port, mavlink,
                     wait_for_line)


def rate(c, mtype, seconds):
    """Messages per second of mtype, counted on the mock's boot clock."""
    first = c.wait_for(types=[mtype])
    n = 0
    t_end = first.time_boot_ms + seconds * 1000
    while True:
        m = c.wait_for(types=[mtype], timeout=seconds + 2)
        if m.time_boot_ms > t_end:
            return n / seconds
        n += 1


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_acks_addressed_to_requester_and_unsupported_commands(mock, companion, autopilot):
    h = mock("--autopilot", autopilot, autopilot=autopilot)
    c = companion(h.companion_port, source_system=1, source_component=191)
    hb = c.heartbeat()
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert hb.type == mavlink.MAV_TYPE_QUADROTOR
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    c.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_CAM_TRIGG_DIST, 0, 0, 0, 0, 0, 0, 0, 0)
    ack = c.wait_for(types=["COMMAND_ACK"])
    assert ack.command == mavlink.MAV_CMD_DO_SET_CAM_TRIGG_DIST
    assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED
    assert (ack.target_system, ack.target_component) == (1, 191)
    assert (ack.get_srcSystem(), ack.get_srcComponent()) == (1, 1)
    # Idempotent on retries: arming twice is accepted twice, and the heartbeat shows it.
    assert c.arm() == mavlink.MAV_RESULT_ACCEPTED
    assert c.arm() == mavlink.MAV_RESULT_ACCEPTED
    c.heartbeat(lambda m: m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    # Commands for another system get no ack at all.
    c.mav.command_long_send(3, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0)
    assert c.wait_for(types=["COMMAND_ACK"], timeout=0.5, raise_on_timeout=False) is None
    # COMMAND_INT works too.
    c.mav.command_int_send(1, 1, 0, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    ack = c.wait_for(types=["COMMAND_ACK"])
    assert ack.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and ack.result == 0
    c.heartbeat(lambda m: not (m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED))


def test_px4_params_bytewise_and_set(mock, companion):
    h = mock()
    c = companion(h.companion_port)
    c.mav.param_request_read_send(1, 1, b"COM_OF_LOSS_T", -1)
    p = c.wait_for(lambda m: m.param_id == "COM_OF_LOSS_T", types=["PARAM_VALUE"])
    assert p.param_value == pytest.approx(1.0) and p.param_type == mavlink.MAV_PARAM_TYPE_REAL32
    c.mav.param_request_read_send(1, 1, b"COM_OBL_RC_ACT", -1)
    p = c.wait_for(lambda m: m.param_id == "COM_OBL_RC_ACT", types=["PARAM_VALUE"])
    assert p.param_type == mavlink.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", p.param_value))[0] == 5  # bytewise
    c.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 4.0, mavlink.MAV_PARAM_TYPE_REAL32)
    p = c.wait_for(lambda m: m.param_id == "MIS_TAKEOFF_ALT", types=["PARAM_VALUE"])
    assert p.param_value == pytest.approx(4.0)
    c.mav.param_request_list_send(1, 1)
    names = set()
    first = c.wait_for(types=["PARAM_VALUE"])
    names.add(first.param_id)
    while len(names) < first.param_count:
        names.add(c.wait_for(types=["PARAM_VALUE"], timeout=2).param_id)
    assert {"MIS_TAKEOFF_ALT", "COM_OF_LOSS_T", "COM_OBL_RC_ACT", "MPC_XY_VEL_MAX",
            "MPC_Z_VEL_MAX_UP", "MPC_LAND_SPEED"} <= names


def test_ardupilot_params_c_cast(mock, companion):
    h = mock("--autopilot", "ardupilot", autopilot="ardupilot")
    c = companion(h.companion_port)
    c.mav.param_request_read_send(1, 1, b"GUID_TIMEOUT", -1)
    p = c.wait_for(lambda m: m.param_id == "GUID_TIMEOUT", types=["PARAM_VALUE"])
    assert p.param_value == pytest.approx(3.0)
    c.mav.param_request_read_send(1, 1, b"LAND_SPEED", -1)
    p = c.wait_for(lambda m: m.param_id == "LAND_SPEED", types=["PARAM_VALUE"])
    assert p.param_value == 50.0 and p.param_type == mavlink.MAV_PARAM_TYPE_INT16


def test_set_message_interval_per_link(mock, tmp_path):
    h = mock(extra_links=1)
    c1 = Companion(h.companion_port)
    c2 = Companion(h.extra_ports[0])
    try:
        c1.wait_for(types=["ATTITUDE"])
        c2.wait_for(types=["ATTITUDE"])
        assert c1.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE,
                          100000) == mavlink.MAV_RESULT_ACCEPTED
        c1.wait_for(types=["HEARTBEAT"])
        assert rate(c1, "ATTITUDE", 1.0) == pytest.approx(10, abs=1.5)
        assert rate(c2, "ATTITUDE", 1.0) == pytest.approx(50, abs=3)  # other link unchanged
        assert c1.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, -1) == 0
        c1.wait_for(types=["HEARTBEAT"])
        assert c1.wait_for(types=["ATTITUDE"], timeout=0.5, raise_on_timeout=False) is None
        assert c1.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 0) == 0
        assert rate(c1, "ATTITUDE", 1.0) == pytest.approx(50, abs=3)  # 0 = default
        assert c1.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000) == \
            mavlink.MAV_RESULT_UNSUPPORTED
    finally:
        c1.close()
        c2.close()


def test_default_rates(mock, companion):
    h = mock(hb_rate=1)
    c = companion(h.companion_port)
    assert rate(c, "ATTITUDE_QUATERNION", 2.0) == pytest.approx(50, abs=3)
    assert 29 <= rate(c, "LOCAL_POSITION_NED", 1.0) <= 51
    assert 29 <= rate(c, "GLOBAL_POSITION_INT", 1.0) <= 51


def test_request_message_and_timesync(mock, companion):
    h = mock()
    c = companion(h.companion_port)
    assert c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
    v = c.wait_for(types=["AUTOPILOT_VERSION"])
    assert v.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert v.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION) == 0
    c.wait_for(types=["HOME_POSITION"])
    assert c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 12345) == mavlink.MAV_RESULT_UNSUPPORTED
    c.mav.timesync_send(0, 123456789)
    ts = c.wait_for(lambda m: m.ts1 == 123456789, types=["TIMESYNC"])
    att = c.wait_for(types=["ATTITUDE"])
    assert ts.tc1 > 0 and abs(ts.tc1 / 1e6 - att.time_boot_ms) < 200  # mock boot clock, ns
    c.mav.ping_send(42, 7, 0, 0)
    ping = c.wait_for(types=["PING"])
    assert (ping.time_usec, ping.seq, ping.target_system, ping.target_component) == (42, 7, 1, 191)


def test_sys_status_health_and_home(mock, companion):
    h = mock()
    c = companion(h.companion_port)
    s = c.wait_for(types=["SYS_STATUS"])
    need = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_GPS
            | mavlink.MAV_SYS_STATUS_PREARM_CHECK)
    for f in (s.onboard_control_sensors_present, s.onboard_control_sensors_enabled,
              s.onboard_control_sensors_health):
        assert f & need == need
    hp = c.wait_for(types=["HOME_POSITION"], timeout=3)
    g = c.wait_for(types=["GLOBAL_POSITION_INT"])
    assert (hp.latitude, hp.longitude) == (g.lat, g.lon)
    c.wait_for(types=["BATTERY_STATUS"], timeout=2)
    c.wait_for(types=["SYSTEM_TIME"], timeout=2)
    e = c.wait_for(types=["EXTENDED_SYS_STATE"])
    assert e.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND


def test_deny_arm(mock, companion):
    h = mock("--deny-arm")
    c = companion(h.companion_port)
    s = c.wait_for(types=["SYS_STATUS"])
    assert not (s.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK)
    assert c.arm() == mavlink.MAV_RESULT_TEMPORARILY_REJECTED


def test_blackout_stops_telemetry_and_input(mock, companion):
    h = mock("--blackout", "2.0:1.5", log_commands=True)
    c = companion(h.companion_port)
    before = c.wait_for(lambda m: m.time_boot_ms > 1500, types=["ATTITUDE"])
    prev = before.time_boot_ms
    gap = 0
    while prev < 4000:
        m = c.wait_for(types=["ATTITUDE"], timeout=3)
        gap = max(gap, m.time_boot_ms - prev)
        prev = m.time_boot_ms
    assert 1400 <= gap <= 1600
    # Nothing received during the blackout: a command sent then is lost (no ack, not logged).
    h2 = mock("--blackout", "0:30", log_commands=True)
    c2 = companion(h2.companion_port)
    c2.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    assert c2.wait_for(timeout=1.0, raise_on_timeout=False) is None
    assert h2.commands() == []


def test_hb_pause_only_heartbeats(mock, companion):
    h = mock("--hb-pause", "1.0:2.0", hb_rate=5)
    c = companion(h.companion_port)
    c.wait_for(lambda m: m.time_boot_ms > 1200, types=["ATTITUDE"])
    counts = {"HEARTBEAT": 0, "ATTITUDE": 0}

    def count_until_late(m):
        counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
        return m.get_type() == "ATTITUDE" and m.time_boot_ms > 2800

    c.wait_for(count_until_late, timeout=4)
    assert counts["HEARTBEAT"] == 0 and counts["ATTITUDE"] > 50
    c.heartbeat(timeout=2)


def test_latency_delays_replies(mock, companion):
    h = mock("--latency", "300", "--jitter", "50")
    c = companion(h.companion_port)
    c.wait_for(types=["HEARTBEAT"])
    t0 = time.monotonic()
    c.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_CAM_TRIGG_DIST, 0, 0, 0, 0, 0, 0, 0, 0)
    c.wait_for(types=["COMMAND_ACK"])
    assert 0.29 <= time.monotonic() - t0 <= 0.6


def test_loss_and_garbage_survivable(mock, companion):
    h = mock("--loss", "0.3", "--garbage", "30", "--seed", "1")
    c = companion(h.companion_port)
    # 30% loss each way: one round trip succeeds with p = 0.49, so 4 tries fail 7% of the
    # time; 16 tries fail with p = 2e-5.
    assert c.arm(attempts=16) == mavlink.MAV_RESULT_ACCEPTED
    # The client's own garbage and a bad-CRC frame do not break the mock's parser.
    c.conn.write(b"\xfd\x09garbage" * 5)
    frame = bytearray(c.mav.heartbeat_encode(18, 8, 0, 0, 4).pack(c.mav))
    frame[-1] ^= 0xFF
    c.conn.write(bytes(frame))
    assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, attempts=16) == mavlink.MAV_RESULT_ACCEPTED
    n = sum(1 for _ in range(200) if c.wait_for(types=["ATTITUDE"], timeout=1))
    assert n == 200
    assert h.proc.poll() is None


def test_truth_csv_rate_and_clean_shutdown(mock, companion):
    h = mock("--start-airborne", "3", truth=True)
    c = companion(h.companion_port)
    c.wait_for(lambda m: m.time_boot_ms > 2500, types=["ATTITUDE"])
    # Single-threaded process.
    threads = [l for l in Path(f"/proc/{h.proc.pid}/status").read_text().splitlines()
               if l.startswith("Threads:")]
    assert threads == ["Threads:\t1"]
    assert h.stop() == 0  # SIGTERM -> clean exit
    rows = h.truth_rows()
    header = Path(h.truth).read_text().splitlines()[0]
    assert header == ("t_unix_s,t_boot_s,x_m,y_m,z_m,vx_mps,vy_mps,vz_mps,roll_rad,pitch_rad,"
                      "yaw_rad,p_radps,q_radps,r_radps,mode,armed")
    t = [float(r["t_boot_s"]) for r in rows]
    span = t[-1] - t[0]
    assert span > 2.4 and (len(t) - 1) / span == pytest.approx(50, abs=1)
    assert rows[-1]["mode"] == "HOLD" and rows[-1]["armed"] == "1"
    assert float(rows[-1]["z_m"]) == pytest.approx(-3.0, abs=0.05)
    tu = [float(r["t_unix_s"]) for r in rows]
    assert abs(tu[-1] - time.time()) < 60


def test_rejects_non_loopback_and_bad_args(tmp_path):
    for args in (["--link", "udpin:0.0.0.0:14999"], ["--link", "udpout:10.0.0.1:14550"],
                 ["--link", "udpin:127.0.0.1:1", "--pilot-mode-change", "1:NOPE"], []):
        p = subprocess.run([PYTHON, str(MOCK), *args], capture_output=True, text=True, timeout=20)
        assert p.returncode == 2 and "READY" not in p.stdout, (args, p.stderr)


def test_udpout_link_and_sigint(tmp_path):
    """A udpout link sends to a listener; SIGINT exits cleanly too."""
    import socket
    lst = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    lst.bind(("127.0.0.1", 0))
    lst.settimeout(3)
    port = lst.getsockname()[1]
    p = subprocess.Popen([PYTHON, str(MOCK), "--link", f"udpout:127.0.0.1:{port}"],
                         stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        wait_for_line(p, "READY", 15)
        data, addr = lst.recvfrom(2048)
        assert addr[0] == "127.0.0.1" and data[0] == 0xFD  # MAVLink 2
        os.kill(p.pid, signal.SIGINT)
        assert p.wait(5) == 0
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
        p.stdout.close()
        lst.close()


def test_reboot_at_restarts_the_boot_clock_and_the_streams(mock, companion):
    """--reboot-at: time_boot_ms starts again from zero, the same system id, a requested
    rate is forgotten (the default again), the mode is the start mode again."""
    h = mock("--reboot-at", "6", "--start-airborne", "10")
    c = companion(h.companion_port)
    c.heartbeat()
    # Ask LOCAL_POSITION_NED at 5 Hz (default 30 Hz) and see it take effect.
    assert c.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 200_000) == 0
    assert rate(c, "LOCAL_POSITION_NED", 1.0) < 8
    before = c.wait_for(types=["LOCAL_POSITION_NED"]).time_boot_ms
    assert before < 6000
    # Across the reboot: the boot clock jumps back by ~6 s.
    after = c.wait_for(lambda m: m.time_boot_ms < before, types=["LOCAL_POSITION_NED"], timeout=10.0)
    assert after.get_srcSystem() == 1 and after.time_boot_ms < 1500
    assert rate(c, "LOCAL_POSITION_NED", 1.0) > 20, "the stream is back at its default rate"
    hb = c.heartbeat()
    assert hb.custom_mode == PX4_HOLD
