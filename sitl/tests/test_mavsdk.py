"""MAVSDK-Python 4.x against the mock, through fly.py: connect, health, arm, takeoff, land."""

import json
import subprocess
import time

import pytest

from harness import FLY, PYTHON, mavlink

FAST_LANDING = {"px4": ["--param", "MPC_LAND_SPEED=1.5", "--param", "COM_DISARM_LAND=0.5"],
                "ardupilot": ["--param", "LAND_SPEED=150"]}


def run_fly(url, *args, timeout=60):
    return subprocess.Popen([PYTHON, str(FLY), "--url", url, *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL)


def finish(proc, timeout=60):
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"fly.py did not finish: {err[-3000:]}")
    lines = [l for l in out.splitlines() if l.strip()]
    assert lines, f"fly.py printed nothing; stderr: {err[-3000:]}"
    return proc.returncode, json.loads(lines[-1]), err


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_mavsdk_arm_takeoff_land(mock, autopilot):
    h = mock("--autopilot", autopilot, *FAST_LANDING[autopilot], autopilot=autopilot,
             companion=False, mavsdk=True, log_commands=True)
    proc = run_fly(h.mavsdk_url, "--autopilot", autopilot, "--duration", "1", "--altitude", "2.5")
    rc, summary, err = finish(proc)
    assert rc == 0, err[-3000:]
    assert summary["ok"] and summary["armed_ok"] and summary["took_off"] and summary["landed"]
    assert 2.3 <= summary["max_alt_m"] <= 2.8
    # MAVSDK's names: ArduPilot GUIDED is OFFBOARD, STABILIZE is STABILIZED.
    expected = {"px4": ["HOLD", "TAKEOFF", "HOLD", "LAND"],
                "ardupilot": ["STABILIZED", "OFFBOARD", "HOLD", "LAND"]}[autopilot]  # GUIDED takeoff, then LOITER
    assert summary["modes_seen"] == expected
    cmds = [r["fields"]["command"] for r in h.commands() if r["type"] == "COMMAND_LONG"]
    assert mavlink.MAV_CMD_COMPONENT_ARM_DISARM in cmds and mavlink.MAV_CMD_NAV_TAKEOFF in cmds
    assert [e["fields"]["armed"] for e in h.events("ARMED")] == [True, False]


def test_mavsdk_engage_manual_offboard_with_companion_stream(mock, companion):
    h = mock(*FAST_LANDING["px4"], mavsdk=True, log_commands=True)
    c = companion(h.companion_port)
    # The companion streams (zero velocity) all along, so PX4 accepts OFFBOARD once asked.
    c.every(0.05, lambda: c.velocity_setpoint(0, 0, 0))
    proc = run_fly(h.mavsdk_url, "--duration", "2", "--engage", "manual", "--altitude", "2")
    c.wait_for(lambda m: proc.poll() is not None, timeout=60, raise_on_timeout=False)
    rc, summary, err = finish(proc, timeout=5)
    assert rc == 0, err[-3000:]
    assert summary["engaged"] and "OFFBOARD" in summary["modes_seen"] and summary["landed"]
    engage = [r for r in h.commands() if r["type"] == "COMMAND_LONG"
              and r["fields"]["command"] == mavlink.MAV_CMD_DO_SET_MODE]
    assert engage and engage[-1]["fields"]["param2"] == 6.0 and engage[-1]["result"] == "ACCEPTED"


def test_fly_fails_cleanly_without_autopilot():
    from harness import free_udp_port
    t0 = time.monotonic()
    proc = run_fly(f"udpin://127.0.0.1:{free_udp_port()}", "--connect-timeout", "1.5")
    rc, summary, err = finish(proc, timeout=20)
    assert rc == 1 and not summary["ok"] and "no autopilot" in summary["error"]
    assert time.monotonic() - t0 < 15
