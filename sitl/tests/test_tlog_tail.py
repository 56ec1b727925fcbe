"""tlog_metrics' live reader and latency pairing (what soak.py samples with), on a synthetic
tlog: boxtrack's DET_TIME records and setpoints, the autopilot's heartbeats, written in pieces
as a growing file is."""

from __future__ import annotations

import struct

import pytest

import tlog_metrics
from harness import mavlink

CAPTURE_LAG_S = 0.040


def record(t_s: float, msg, comp: int) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=comp)
    return struct.pack(">Q", round(t_s * 1e6)) + bytes(msg.pack(mav))


def det_time(t_s: float, selected: bool) -> bytes:
    m = mavlink.MAVLink_debug_vect_message(b"DET_TIME", round((t_s - CAPTURE_LAG_S) * 1e6), 1.0, 0.0,
                                           0.0 if selected else -1.0)
    return record(t_s, m, 191)


def setpoint(t_s: float, vn: float = 0.1) -> bytes:
    m = mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0x05C7, 0, 0, 0, vn, 0, 0, 0, 0, 0, 0, 0)
    return record(t_s, m, 191)


def heartbeat(t_s: float) -> bytes:
    return record(t_s, mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3), 1)


# A box and its setpoint; a frame without a box (no latency); two frames before one setpoint
# (only the second counts, as in `boxtrack report`); a setpoint with no frame before it.
STREAM = [heartbeat(0.99), det_time(1.000, True), setpoint(1.0002), det_time(1.020, False), setpoint(1.0201),
          det_time(1.040, True), heartbeat(1.041), det_time(1.060, True), setpoint(1.0603), setpoint(1.08)]
EXPECTED = [(1.0002, 0.0402, 0.0002), (1.0603, 0.0403, 0.0003)]


def feed_all(tail, latency):
    for t, m in tail.read():
        latency.feed(t, m)


def assert_latencies(got):
    assert len(got) == len(EXPECTED)
    for g, e in zip(got, EXPECTED):
        assert g == pytest.approx(e, abs=2e-6)


def test_a_growing_tlog_is_read_in_whole_records_and_paired_as_the_report_does(tmp_path):
    path = tmp_path / "flight.tlog"
    data = b"".join(STREAM)
    tail, latency = tlog_metrics.TlogTail(path), tlog_metrics.DetectionLatency()
    cut = len(b"".join(STREAM[:4])) + 5  # four records and the start of the fifth
    path.write_bytes(data[:cut])
    feed_all(tail, latency)
    assert tail.records == 4 and tail.offset == cut - 5
    with open(path, "ab") as f:
        f.write(data[cut:])
    feed_all(tail, latency)
    assert tail.records == len(STREAM) and tail.broken is None
    assert_latencies(latency.samples)
    # The whole-file reader agrees.
    t = tlog_metrics.read_tlog(path)
    assert_latencies(t.latencies)
    assert t.bad_data == 0 and len(t.velocity_setpoints) == 4


def test_only_the_asked_component_and_messages_are_decoded(tmp_path):
    path = tmp_path / "flight.tlog"
    path.write_bytes(b"".join(STREAM))
    got = tlog_metrics.TlogTail(path).read()
    assert {m.get_type() for _, m in got} == {"DEBUG_VECT", "SET_POSITION_TARGET_LOCAL_NED"}
    assert all(m.get_srcComponent() == 191 for _, m in got)


def test_bytes_that_are_no_record_say_where_the_file_broke(tmp_path):
    path = tmp_path / "flight.tlog"
    good = b"".join(STREAM[:3])
    path.write_bytes(good + b"\x00" * 20 + b"".join(STREAM[3:]))
    tail = tlog_metrics.TlogTail(path)
    tail.read()
    assert tail.records == 3 and tail.broken == f"no frame at byte {len(good)}"


def test_setpoints_outside_the_envelope_are_named():
    env = {"max_horizontal_speed_mps": 1.0, "max_climb_speed_mps": 0.5, "max_descent_speed_mps": 0.2,
           "max_yaw_rate_radps": 0.3}
    sps = [(0, (0.6, 0.8, 0.0, 0.0)), (1, (0.8, 0.8, 0.0, 0.0)), (2, (0, 0, -0.6, 0)), (3, (0, 0, 0.21, 0)),
           (4, (0, 0, 0, -0.31)), (5, (float("nan"), 0, 0, 0)), (6, (0, 0, 0.2, 0.3))]
    assert [t for t, _ in tlog_metrics.outside_envelope(sps, env)] == [1, 2, 3, 4, 5]
