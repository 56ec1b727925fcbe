"""End to end, faults: the pilot takes over, telemetry is lost, boxtrack is killed.

Each flight starts in the air (mock `--start-airborne`, no MAVSDK needed), with boxtrack
engaged and the fake detector sending boxes for the whole flight, so every "stays off"
assertion holds with a target in view. Fault times are the mock's boot times
(`--pilot-mode-change T:MODE`, `--blackout START:DUR`); each test first checks that boxtrack
was flying the vehicle well before its fault.
"""

from __future__ import annotations

import math
import signal
import time

import pytest

from e2e import (CONTROL_PERIOD_S, FLAVOURS, PILOT_MODE, TRANSPORT_MARGIN_S, airborne_flight,
                 boot_to_unix, events, first_applied_setpoint, is_exact_zero, mode_commands_from_boxtrack, rows_in,
                 setpoints_from_boxtrack, tlog_metrics, wait_until)

FAULT_AT_S = 8.0  # mock boot time of the fault; boxtrack engages about 1.5 s after boot
ENGAGED_BEFORE_S = 2.0  # boxtrack must have flown the vehicle at least this long by then


def assert_engaged_well_before(commands, t_fault_boot):
    first = first_applied_setpoint(commands)
    assert first is not None and first["t_boot_s"] <= t_fault_boot - ENGAGED_BEFORE_S, (
        f"boxtrack was not flying the vehicle {ENGAGED_BEFORE_S} s before the fault at {t_fault_boot} s "
        f"(first applied setpoint: {first and first['t_boot_s']}); the machine may be overloaded")


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_pilot_mode_change_stops_commanding_within_a_period_and_never_reengages(flavour, tmp_path):
    pilot = PILOT_MODE[flavour]
    with airborne_flight(tmp_path, flavour, "--pilot-mode-change", f"{FAULT_AT_S}:{pilot}",
                         detector_s=FAULT_AT_S + 8.0) as f:
        f.boxtrack.wait_line(r"pilot override", FAULT_AT_S + 10.0)
        f.detector.wait_exit(30.0)  # boxes keep coming for ~5 s after the override
        f.boxtrack.stop()
        commands = f.mock.commands()
        tlog = tlog_metrics.read_tlog(f.tlog)
    assert_engaged_well_before(commands, FAULT_AT_S)
    change = events(commands, "MODE_CHANGE", source="pilot")
    assert len(change) == 1 and change[0]["fields"]["to"] == pilot, change
    t_change = change[0]["t_unix_s"]
    # boxtrack learns of the change from the first heartbeat showing it (tlog: receipt time).
    engaged_mode = next(cm for t, cm in reversed(tlog.heartbeats_in) if t < t_change)
    t_seen = next(t for t, cm in tlog.heartbeats_in if t >= t_change and cm != engaged_mode)
    assert t_seen - t_change <= 1.5 / f.hb_rate, (t_seen - t_change)
    # Commanding stops: the last setpoint that could move the vehicle reaches the mock within
    # a control period (+ transport) of the heartbeat; after it, only the runtime's latched
    # proof of life — exact zeros, which the autopilot does not apply (PX4 needs a live stream
    # to let the operator re-engage deliberately; docs/run.md).
    stop_by = t_seen + CONTROL_PERIOD_S + TRANSPORT_MARGIN_S
    sps = setpoints_from_boxtrack(commands)
    last_cmd = max(r["t_unix_s"] for r in sps if not is_exact_zero(r))
    assert last_cmd <= stop_by, f"a moving setpoint {last_cmd - t_seen:.3f} s after boxtrack saw the change"
    later = [r for r in sps if r["t_unix_s"] > stop_by]
    assert all(is_exact_zero(r) and r["result"] != "applied" for r in later), later[:3]
    assert all(sp == (0.0, 0.0, 0.0, 0.0) for ts, sp in tlog.setpoints() if ts > t_seen + CONTROL_PERIOD_S)
    # Not re-engaged: no mode request, no mode change, while boxes kept arriving.
    assert not [r for r in mode_commands_from_boxtrack(commands) if r["t_unix_s"] > t_change]
    assert not [r for r in events(commands, "MODE_CHANGE") if r["t_unix_s"] > t_change]
    assert len([t for t in tlog.boxes if t > t_seen + 1.0]) >= 150, "boxes must flow after the override"


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_telemetry_loss_stops_and_stays_disengaged_after_it_returns(flavour, tmp_path):
    blackout_s = 3.0  # > link_timeout_s = 2 (configs/sitl.toml)
    with airborne_flight(tmp_path, flavour, "--blackout", f"{FAULT_AT_S}:{blackout_s}",
                         detector_s=FAULT_AT_S + blackout_s + 6.0) as f:
        f.boxtrack.wait_line(r"link lost", FAULT_AT_S + 10.0)
        f.detector.wait_exit(40.0)  # telemetry back, boxes back, for ~5 s
        f.boxtrack.stop()
        commands = f.mock.commands()
        tlog = tlog_metrics.read_tlog(f.tlog)
    assert_engaged_well_before(commands, FAULT_AT_S)
    off = boot_to_unix(commands)
    t_start, t_end = off + FAULT_AT_S, off + FAULT_AT_S + blackout_s
    # The link timeout: 2 s after the last heartbeat before the blackout.
    last_hb = max(t for t, _ in tlog.heartbeats_in if t < t_start + 0.1)
    lost = [t for t in tlog.statustext_times("link lost") if t > t_start]
    assert lost and 2.0 <= lost[0] - last_hb <= 2.0 + 3 * CONTROL_PERIOD_S, (lost, last_hb)
    # Stopped: nothing that could move the vehicle after the latch. PX4 failed safe to HOLD,
    # so the latched proof of life (exact zeros, not applied) flows once the link is back;
    # ArduPilot is still in GUIDED, where a setpoint would fly: nothing at all.
    assert all(sp == (0.0, 0.0, 0.0, 0.0) for ts, sp in tlog.setpoints() if ts > lost[0] + CONTROL_PERIOD_S)
    after = [r for r in setpoints_from_boxtrack(commands) if r["t_unix_s"] > t_start]
    assert all(is_exact_zero(r) and r["result"] != "applied" for r in after), after[:3]
    if flavour == "px4":
        assert [r for r in after if r["t_unix_s"] > t_end], "PX4 in HOLD: the proof of life resumes"
    else:
        assert not after, after[:3]
    assert not [r for r in mode_commands_from_boxtrack(commands) if r["t_unix_s"] > t_start]
    # Telemetry and boxes did come back, and boxtrack stayed off.
    assert [t for t, _ in tlog.heartbeats_in if t > t_end + 1.0], "telemetry did not return"
    assert len([t for t in tlog.boxes if t > t_end + 1.0]) >= 150, "boxes must flow after the blackout"
    # The autopilot's own reaction to the silence.
    if flavour == "px4":
        fs = events(commands, "MODE_CHANGE", source="failsafe")
        assert fs and fs[0]["fields"]["to"] == "HOLD" and fs[0]["t_unix_s"] > t_start, fs
    else:
        assert [r for r in events(commands, "GUIDED_TIMEOUT") if r["t_unix_s"] > t_start]


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_killed_boxtrack_leaves_the_vehicle_to_the_autopilots_failsafe(flavour, tmp_path):
    with airborne_flight(tmp_path, flavour, detector_s=30.0) as f:
        # Fly on boxes for 3 s of frames, then SIGKILL (no shutdown hold, no goodbye).
        wait_until(lambda: rows_in(f.target_truth) >= 150, 20.0, "150 frames of the fake detector")
        f.boxtrack.wait_line(r"boxtrack: tracking", 5.0)
        t_kill = time.time()
        f.boxtrack.kill()
        assert f.boxtrack.p.returncode == -signal.SIGKILL
        if flavour == "px4":
            kind, fields, timeout_param = "MODE_CHANGE", {"source": "failsafe"}, 1.0  # COM_OF_LOSS_T
        else:
            kind, fields, timeout_param = "GUIDED_TIMEOUT", {}, 3.0  # GUID_TIMEOUT
        ev = wait_until(lambda: events(f.mock.commands(), kind, **fields), 10.0, f"the mock's {kind}")[0]
        wait_until(lambda: [r for r in f.mock.truth_rows() if float(r["t_unix_s"]) > ev["t_unix_s"] + 2.0], 10.0,
                   "2 s of truth after the failsafe")
        commands = f.mock.commands()
        truth = f.mock.truth_rows()
        tlog = tlog_metrics.read_tlog(f.tlog)
    assert_engaged_well_before(commands, ev["t_boot_s"] - timeout_param)
    last_sp = max(r["t_unix_s"] for r in setpoints_from_boxtrack(commands))
    assert last_sp <= t_kill + TRANSPORT_MARGIN_S
    # The failsafe fires one timeout after the last setpoint (the mock's 100 Hz loop: 10 ms).
    assert timeout_param <= ev["t_unix_s"] - last_sp <= timeout_param + 0.05, ev["t_unix_s"] - last_sp
    if flavour == "px4":
        assert ev["fields"]["to"] == "HOLD", ev
    # The vehicle stops (Hold / GUIDED's stop) and stays in the air.
    after = [r for r in truth if float(r["t_unix_s"]) > ev["t_unix_s"] + 1.5]
    assert after and max(math.hypot(float(r["vx_mps"]), float(r["vy_mps"])) for r in after) < 0.2
    assert all(float(r["z_m"]) < -0.5 and r["armed"] == "1" for r in after)
    # SIGKILL cost at most the last second of the tlog, and what is there reads whole.
    assert tlog.bad_data == 0 and tlog.heartbeats_in and tlog.boxes
    assert max(t for t, _ in tlog.heartbeats_in) >= t_kill - 1.5
