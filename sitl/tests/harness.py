"""Test harness for the mock autopilot: start it, talk to it, tear it down.

* ``free_udp_port()`` -- a currently free UDP port on 127.0.0.1 (bind port 0, read, close).
* ``start_mock(*args, ...) -> MockHandle`` -- starts ``sitl/mock_autopilot.py`` in its own
  process group, waits for its ``READY`` line (with a timeout), and guarantees teardown:
  ``handle.stop()`` (SIGTERM, then SIGKILL) is idempotent, runs at interpreter exit as a
  last resort, and the pytest fixtures in conftest.py call it in their finalisers.
* ``Companion`` -- a tiny pymavlink client (a stand-in for boxtrack): heartbeat, commands
  with ack, periodic senders (e.g. a 20 Hz setpoint stream) serviced while it waits, and
  ``wait_for(predicate, timeout)`` for a message matching a predicate.

No sleeps as synchronisation: everything waits on a line or a message, with a timeout.
"""

from __future__ import annotations

import atexit
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable, Dict, List, Optional

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

SITL_DIR = Path(__file__).resolve().parent.parent
MOCK = SITL_DIR / "mock_autopilot.py"
FLY = SITL_DIR / "fly.py"
PYTHON = sys.executable
mavlink = mavutil.mavlink

_live: List["MockHandle"] = []


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
    finally:
        s.close()


def wait_for_line(proc: subprocess.Popen, expected: str, timeout: float) -> None:
    """Wait until proc prints `expected` as a stdout line; raise with its exit code otherwise.

    Reads the raw pipe with select(), so it never blocks past the deadline.
    """
    import selectors
    fd = proc.stdout.fileno()
    buf = b""
    deadline = time.monotonic() + timeout
    with selectors.DefaultSelector() as sel:
        sel.register(fd, selectors.EVENT_READ)
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            if not sel.select(remaining):
                continue
            chunk = os.read(fd, 4096)
            if not chunk:
                break  # EOF: the process exited
            buf += chunk
            if any(line.strip() == expected.encode() for line in buf.split(b"\n")[:-1]):
                return
    raise RuntimeError(f"no {expected!r} line from {proc.args!r} within {timeout} s "
                       f"(exit code {proc.poll()})")


class MockHandle:
    """A running mock. `companion_port`: its udpin port for a pymavlink/boxtrack client;
    `mavsdk_port`: the port its udpout link sends to (MAVSDK listens there), if any."""

    def __init__(self, proc, argv, companion_port, mavsdk_port, truth, log_commands, stderr_path):
        self.proc = proc
        self.argv = argv
        self.companion_port = companion_port
        self.mavsdk_port = mavsdk_port
        self.truth = truth
        self.log_commands = log_commands
        self.stderr_path = stderr_path
        self.own_stderr = False  # a temp file of ours, removed at stop()

    @property
    def mavsdk_url(self) -> str:
        return f"udpin://127.0.0.1:{self.mavsdk_port}"

    def stop(self, timeout: float = 5.0) -> int:
        p = self.proc
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                p.wait(timeout)
        for f in (p.stdout, p.stderr):
            if f is not None:
                try:
                    f.close()
                except OSError:
                    pass
        if self in _live:
            _live.remove(self)
        if self.own_stderr:
            try:
                os.unlink(self.stderr_path)
            except OSError:
                pass
            self.own_stderr = False
        return p.returncode

    def stderr_text(self) -> str:
        try:
            return Path(self.stderr_path).read_text()
        except OSError:
            return ""

    def commands(self) -> List[dict]:
        """The --log-commands records written so far."""
        if not self.log_commands or not Path(self.log_commands).exists():
            return []
        out = []
        for line in Path(self.log_commands).read_text().splitlines():
            if line.strip():
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError:
                    pass  # a line being written
        return out

    def events(self, kind: str) -> List[dict]:
        """The mock's own events from the command log: MODE_CHANGE, ARMED, GUIDED_TIMEOUT."""
        return [r for r in self.commands() if r["type"] == kind]

    def setpoints(self, kind: str = "SET_POSITION_TARGET_LOCAL_NED") -> List[dict]:
        return [r for r in self.commands() if r["type"] == kind]

    def truth_rows(self) -> List[dict]:
        import csv
        with open(self.truth) as f:
            return list(csv.DictReader(f))

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()


def start_mock(*args: str, autopilot: str = "px4", hb_rate: float = 5.0,
               companion: bool = True, mavsdk: bool = False, extra_links: int = 0,
               workdir: Optional[Path] = None, truth: bool = False, log_commands: bool = False,
               timeout: float = 15.0) -> MockHandle:
    """Start the mock with a udpin link for a companion and/or a udpout link for MAVSDK.

    `extra_links` more udpin links (e.g. boxtrack plus a pymavlink observer) get their
    ports in `handle.extra_ports`. Extra CLI arguments go in `args`. Record files go into
    `workdir` (required for truth/log_commands). Returns once READY was printed.
    """
    argv = [PYTHON, str(MOCK), "--autopilot", autopilot, "--hb-rate", str(hb_rate)]
    companion_port = mavsdk_port = None
    if companion:
        companion_port = free_udp_port()
        argv += ["--link", f"udpin:127.0.0.1:{companion_port}"]
    if mavsdk:
        mavsdk_port = free_udp_port()
        argv += ["--link", f"udpout:127.0.0.1:{mavsdk_port}"]
    extra_ports = [free_udp_port() for _ in range(extra_links)]
    for port in extra_ports:
        argv += ["--link", f"udpin:127.0.0.1:{port}"]
    truth_path = log_path = None
    workdir = Path(workdir) if workdir else None
    if truth or log_commands:
        assert workdir is not None, "truth/log_commands need a workdir"
    if truth:
        truth_path = str(workdir / "truth.csv")
        argv += ["--truth", truth_path]
    if log_commands:
        log_path = str(workdir / "commands.jsonl")
        argv += ["--log-commands", log_path]
    argv += list(args)
    if workdir is not None:
        stderr_path = str(workdir / f"mock-{len(_live)}-{os.getpid()}-{time.monotonic_ns()}.stderr")
    else:
        import tempfile
        fd, stderr_path = tempfile.mkstemp(prefix="mock-", suffix=".stderr")
        os.close(fd)
    err = open(stderr_path, "w")
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=err, stdin=subprocess.DEVNULL,
                            start_new_session=True)
    err.close()
    h = MockHandle(proc, argv, companion_port, mavsdk_port, truth_path, log_path, stderr_path)
    h.own_stderr = workdir is None
    h.extra_ports = extra_ports
    _live.append(h)
    try:
        wait_for_line(proc, "READY", timeout)
    except RuntimeError as e:
        text = h.stderr_text()
        h.stop()
        raise RuntimeError(f"{e}\n{text}") from None
    return h


@atexit.register
def _stop_all() -> None:
    for h in list(_live):
        h.stop()


# ---------------------------------------------------------------------------- companion
class Companion:
    """A pymavlink client on `udpout:127.0.0.1:PORT`, as boxtrack would connect."""

    def __init__(self, port: int, source_system: int = 1, source_component: int = 191,
                 heartbeat: bool = True):
        self.conn = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{port}", source_system=source_system,
            source_component=source_component, dialect="ardupilotmega")
        self.mav = self.conn.mav
        self._periodic: List[list] = []  # [period, next_due, fn]
        self.latest: Dict[str, object] = {}
        self.statustexts: List[str] = []  # complete texts (chunks reassembled)
        self._chunks: Dict[int, Dict[int, str]] = {}
        if heartbeat:
            self.every(1.0, self.send_heartbeat)
        self.send_heartbeat()

    def close(self) -> None:
        self._periodic.clear()
        self.conn.close()

    # -- sending
    def send_heartbeat(self) -> None:
        self.mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                0, 0, mavlink.MAV_STATE_ACTIVE)

    def every(self, period: float, fn: Callable[[], None]) -> list:
        """Call fn every `period` s while this client waits (returns a handle for cancel)."""
        entry = [period, time.monotonic(), fn]
        self._periodic.append(entry)
        return entry

    def cancel(self, entry: list) -> None:
        if entry in self._periodic:
            self._periodic.remove(entry)

    def pump(self) -> float:
        """Run due periodic senders; return seconds until the next one is due."""
        now = time.monotonic()
        nxt = 0.05
        for e in list(self._periodic):
            if now >= e[1]:
                e[2]()
                e[1] = max(e[1] + e[0], now)
            nxt = min(nxt, e[1] - now)
        return max(nxt, 0.0)

    def velocity_setpoint(self, vn: float, ve: float, vd: float, yaw_rate: float = 0.0,
                          frame: int = mavlink.MAV_FRAME_LOCAL_NED, type_mask: int = 0x05C7,
                          target_system: int = 1, target_component: int = 1) -> None:
        self.mav.set_position_target_local_ned_send(
            0, target_system, target_component, frame, type_mask,
            0, 0, 0, vn, ve, vd, 0, 0, 0, 0, yaw_rate)

    def attitude_target(self, rates=(0.0, 0.0, 0.0), thrust=0.5, type_mask=128, q=(1, 0, 0, 0),
                        target_system=1, target_component=1) -> None:
        self.mav.set_attitude_target_send(0, target_system, target_component, type_mask, list(q),
                                          rates[0], rates[1], rates[2], thrust)

    def command(self, command: int, *params: float, timeout: float = 3.0,
                target_system: int = 1, target_component: int = 1, attempts: int = 4) -> int:
        """COMMAND_LONG with MAVSDK-like retries (4 tries by default); returns the ack's result."""
        p = list(params) + [0.0] * (7 - len(params))
        for attempt in range(attempts):
            self.mav.command_long_send(target_system, target_component, command, min(attempt, 255), *p)
            ack = self.wait_for(lambda m: m.command == command, timeout=timeout / 4,
                                types=["COMMAND_ACK"], raise_on_timeout=False)
            if ack is not None:
                return ack.result
        raise TimeoutError(f"no COMMAND_ACK for command {command}")

    def set_mode_px4(self, main: int, sub: int = 0) -> int:
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, 1, main, sub)

    def set_mode_ap(self, number: int) -> int:
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, 1, number)

    def arm(self, arm: bool = True, attempts: int = 4) -> int:
        return self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1 if arm else 0, attempts=attempts)

    # -- receiving
    def _recv(self, timeout: float):
        m = self.conn.recv_match(blocking=True, timeout=timeout)
        if m is not None:
            t = m.get_type()
            self.latest[t] = m
            if t == "STATUSTEXT":
                self._statustext(m)
        return m

    def _statustext(self, m) -> None:
        text = m.text if isinstance(m.text, str) else m.text.decode("ascii", "replace")
        text = text.rstrip("\x00")
        if getattr(m, "id", 0) == 0:
            self.statustexts.append(text)
            return
        parts = self._chunks.setdefault(m.id, {})
        parts[m.chunk_seq] = text
        if len(text) < 50:  # last chunk
            self.statustexts.append("".join(parts[i] for i in sorted(parts)))
            del self._chunks[m.id]

    def wait_for(self, predicate: Callable = lambda m: True, timeout: float = 5.0,
                 types: Optional[List[str]] = None, raise_on_timeout: bool = True):
        """The next message (of `types`, from the autopilot 1/1) for which predicate(m) holds."""
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                if raise_on_timeout:
                    raise TimeoutError(f"no {types or 'message'} matching the predicate in {timeout} s")
                return None
            nxt = self.pump()
            m = self._recv(min(remaining, max(nxt, 0.001), 0.05))
            if m is None or m.get_type() == "BAD_DATA":
                continue
            if m.get_srcComponent() != 1:
                continue
            if types is not None and m.get_type() not in types:
                continue
            if predicate(m):
                return m

    def wait_statustext(self, substring: str, timeout: float = 3.0) -> str:
        """A STATUSTEXT containing substring (case-insensitive), already received or next."""
        sub = substring.lower()

        def found():
            return next((t for t in self.statustexts if sub in t.lower()), None)

        if found() is None:
            self.wait_for(lambda m: found() is not None, timeout, types=["STATUSTEXT"])
        return found()

    def run_for(self, seconds: float) -> None:
        """Keep the periodic senders going for `seconds` while consuming telemetry."""
        self.wait_for(lambda m: False, timeout=seconds, raise_on_timeout=False)

    def heartbeat(self, predicate=lambda m: True, timeout: float = 5.0):
        return self.wait_for(predicate, timeout, types=["HEARTBEAT"])


def px4_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


PX4_OFFBOARD = px4_mode(6)
PX4_HOLD = px4_mode(4, 3)
PX4_TAKEOFF = px4_mode(4, 2)
PX4_LAND = px4_mode(4, 6)
PX4_POSCTL = px4_mode(3)
AP_GUIDED, AP_LOITER, AP_LAND, AP_STABILIZE = 4, 5, 9, 0


def dist(a, b) -> float:
    return math.sqrt(sum((x - y) ** 2 for x, y in zip(a, b)))
