"""Helpers of the end-to-end tests (test_e2e_*.py): the boxtrack binary, waiting on files,
and reading the mock's records in UNIX time.

Every wait has a deadline and polls its evidence (a file's content, a process's output);
nothing waits a fixed time in the hope that something has happened.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Callable, List, Optional

import pytest

SITL = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(SITL))

import demo  # noqa: E402
import tlog_metrics  # noqa: E402

FLAVOURS = ["px4", "ardupilot"]
# What the pilot switches to, per flavour (a position-holding mode, sticks centred).
PILOT_MODE = {"px4": "POSCTL", "ardupilot": "LOITER"}
COMMANDABLE = {"px4": "OFFBOARD", "ardupilot": "GUIDED"}
BOXTRACK = [1, 191]
# The fault tests' scenario: a slow target that stays in view while the vehicle does not follow.
CREEP = str(Path(__file__).resolve().parent / "scenarios" / "creep.toml")
CONTROL_PERIOD_S = 0.02  # configs/sitl.toml / the scenarios: 50 Hz
# Loopback, the mock's 100 Hz loop (it reads its socket once per 10 ms step) and scheduling
# on a loaded 2-core machine.
TRANSPORT_MARGIN_S = 0.06


def boxtrack_bin() -> str:
    env = os.environ.get("BOXTRACK_BIN")
    if env:
        assert Path(env).exists(), f"BOXTRACK_BIN={env} does not exist"
        return env
    p = demo.ROOT / "target" / "release" / "boxtrack"
    if not p.exists():
        pytest.skip("no boxtrack binary: set BOXTRACK_BIN or run cargo build --release")
    return str(p)


def wait_until(predicate: Callable[[], object], timeout: float, what: str, poll_s: float = 0.05):
    """predicate()'s first truthy value, polled until `timeout`; fails the test otherwise."""
    deadline = time.monotonic() + timeout
    while True:
        v = predicate()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(poll_s)  # the polling period of a wait with a deadline


def rows_in(path: Path) -> int:
    try:
        with open(path) as f:
            return max(sum(1 for _ in f) - 1, 0)
    except OSError:
        return 0


def boot_to_unix(commands: List[dict]) -> float:
    """The mock's UNIX time minus its boot time (every record carries both)."""
    r = commands[0]
    return r["t_unix_s"] - r["t_boot_s"]


def setpoints_from_boxtrack(commands: List[dict]) -> List[dict]:
    kinds = ("SET_POSITION_TARGET_LOCAL_NED", "SET_ATTITUDE_TARGET")
    return [r for r in commands if r["type"] in kinds and r["src"] == BOXTRACK]


def is_exact_zero(r: dict) -> bool:
    """A velocity setpoint of exactly zero velocity and yaw rate: the runtime's latched
    "proof of life" (docs/run.md), which autopilots ignore outside offboard/GUIDED."""
    f = r["fields"]
    return r["type"] == "SET_POSITION_TARGET_LOCAL_NED" and all(f[k] == 0.0 for k in ("vx", "vy", "vz", "yaw_rate"))


def mode_commands_from_boxtrack(commands: List[dict]) -> List[dict]:
    return [r for r in commands if r["src"] == BOXTRACK and r["type"] in ("COMMAND_LONG", "SET_MODE")
            and (r["type"] == "SET_MODE" or r["fields"].get("command") == 176)]


def events(commands: List[dict], kind: str, **fields) -> List[dict]:
    return [r for r in commands if r["type"] == kind and all(r["fields"].get(k) == v for k, v in fields.items())]


def first_applied_setpoint(commands: List[dict]) -> Optional[dict]:
    return next((r for r in setpoints_from_boxtrack(commands) if r["result"] == "applied"), None)


def airborne_flight(tmp_path: Path, flavour: str, *mock_args: str, detector_s: float, mode: str = "velocity",
                    scenario: str = CREEP, run_overrides: Optional[dict] = None,
                    proxy_seed: Optional[int] = None) -> demo.Flight:
    """A flight that starts in the air (mock --start-airborne), boxtrack engaged and the fake
    detector running for `detector_s`. With `proxy_seed`, boxtrack's link goes through a
    chaos proxy (calm until the caller applies a profile). The caller stops it (use it in a
    `with`)."""
    f = demo.Flight(tmp_path, flavour, scenario, mode, boxtrack_bin(), mock_args=mock_args,
                    run_overrides=run_overrides)
    f.start_airborne(detector_s, proxy_seed)
    return f
