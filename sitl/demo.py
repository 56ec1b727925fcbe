#!/usr/bin/env python3
"""The whole loop on one machine: mock autopilot, MAVSDK operator, fake detector, boxtrack.

    demo.py [--autopilot px4|ardupilot] [--scenario NAME|FILE] [--mode velocity|body-rate]
            [--duration S] [--out DIR] [--boxtrack PATH]

1. ``mock_autopilot.py`` with a ``udpout`` link for MAVSDK and a ``udpin`` link for boxtrack
   and the fake detector (free loopback ports), ``--truth`` and ``--log-commands``;
2. ``fly.py`` (MAVSDK 4.x): arm, take off to the scenario's start height, watch, land;
3. once airborne, ``boxtrack run --config <out>/run.toml --link udpout:... --detections
   udp:... --tlog <out>/flight.tlog``; ``run.toml`` is ``configs/sitl.toml`` with the
   scenario's own ``[estimator]`` (only its target's nominal size: scenarios hold no tuning),
   ``[controller]``, ``[envelope]``, camera and mount tables laid over it, and the command
   mode: the estimator and controller are their defaults, the configuration ``boxtrack sim``
   and ``boxtrack envelope`` run;
4. once boxtrack reports "engaged", ``boxtrack fake-detector --scenario ... --duration S``;
5. when the fake detector has played the scenario, fly.py lands (boxtrack sees the pilot's
   mode change and stops), then everything is stopped: each process is in its own process
   group, SIGTERM then SIGKILL, in ``finally`` — nothing outlives the demo.

Prints one JSON line: ``{"pos_err_pct_mean", "vel_rmse", "in_fov_pct", "dist_err_rms", "tlog",
...}`` from ``tlog_metrics.py`` (boxtrack's tlog against the fake detector's and the mock's
truth). Logs of every process are in ``--out``. Exit 0 if the flight completed.

The ``Flight`` class is what the end-to-end tests (``tests/test_e2e_*.py``) and soak.py drive.
"""

from __future__ import annotations

import argparse
import atexit
import json
import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from pathlib import Path
from typing import Dict, List, Optional, Sequence

SITL = Path(__file__).resolve().parent
ROOT = SITL.parent
sys.path.insert(0, str(SITL / "tests"))
sys.path.insert(0, str(SITL))

from harness import AP_GUIDED, AP_LOITER, PX4_OFFBOARD, Companion, MockHandle, free_udp_port, start_mock  # noqa: E402
from chaos_proxy import ChaosProxy, Profile  # noqa: E402
import tlog_metrics  # noqa: E402

PYTHON = sys.executable
FLY = SITL / "fly.py"
SITL_CONFIG = ROOT / "configs" / "sitl.toml"
SCENARIOS = ROOT / "configs" / "scenarios"

_live: List["Proc"] = []


# ----------------------------------------------------------------------------- processes
class Proc:
    """A child process in its own process group whose stdout/stderr lines are kept (and
    copied to `<log_dir>/<name>.stdout|.stderr`), so one can wait for a line."""

    def __init__(self, name: str, argv: Sequence[str], log_dir: Path, env: Optional[dict] = None):
        self.name = name
        self.argv = [str(a) for a in argv]
        self.lines: Dict[str, List[str]] = {"out": [], "err": []}
        self.cond = threading.Condition()
        self.p = subprocess.Popen(self.argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  stdin=subprocess.DEVNULL, start_new_session=True, env=env)
        self.started = time.monotonic()
        _live.append(self)
        self.threads = [threading.Thread(target=self._pump, args=(s, f, log_dir / f"{name}.{ext}"), daemon=True)
                        for s, f, ext in (("out", self.p.stdout, "stdout"), ("err", self.p.stderr, "stderr"))]
        for t in self.threads:
            t.start()

    def _pump(self, stream: str, f, path: Path) -> None:
        with open(path, "w") as log:
            for raw in iter(f.readline, b""):
                line = raw.decode("utf-8", "replace").rstrip("\n")
                log.write(line + "\n")
                log.flush()
                with self.cond:
                    self.lines[stream].append(line)
                    self.cond.notify_all()
        with self.cond:
            self.cond.notify_all()

    @property
    def pid(self) -> int:
        return self.p.pid

    def alive(self) -> bool:
        return self.p.poll() is None

    def find(self, pattern: str, stream: str = "err") -> Optional[str]:
        rx = re.compile(pattern)
        with self.cond:
            return next((l for l in self.lines[stream] if rx.search(l)), None)

    def wait_line(self, pattern: str, timeout: float, stream: str = "err") -> str:
        """The first line of `stream` matching the regex `pattern` (already printed or next)."""
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout
        seen = 0
        with self.cond:
            while True:
                lines = self.lines[stream]
                for line in lines[seen:]:
                    if rx.search(line):
                        return line
                seen = len(lines)
                remaining = deadline - time.monotonic()
                if remaining <= 0 or (not self.alive() and not any(t.is_alive() for t in self.threads)):
                    break
                self.cond.wait(min(remaining, 0.5))
        raise RuntimeError(f"{self.name}: no line matching {pattern!r} on std{stream} within {timeout:.0f} s "
                           f"(exit code {self.p.poll()}); stderr tail:\n" + "\n".join(self.lines["err"][-15:]))

    def count(self, pattern: str, stream: str = "err") -> int:
        rx = re.compile(pattern)
        with self.cond:
            return sum(1 for line in self.lines[stream] if rx.search(line))

    def wait_count(self, pattern: str, n: int, timeout: float, stream: str = "err") -> None:
        """Until `n` lines of `stream` match `pattern` (the n-th occurrence of an event)."""
        deadline = time.monotonic() + timeout
        with self.cond:
            while self.count(pattern, stream) < n:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or not self.alive():
                    raise RuntimeError(f"{self.name}: fewer than {n} lines matching {pattern!r} within "
                                       f"{timeout:.0f} s (exit code {self.p.poll()})")
                self.cond.wait(min(remaining, 0.5))

    def wait_exit(self, timeout: float) -> int:
        try:
            return self.p.wait(timeout)
        except subprocess.TimeoutExpired:
            raise RuntimeError(f"{self.name} still running after {timeout:.0f} s") from None

    def signal(self, sig: int) -> None:
        try:
            os.killpg(self.p.pid, sig)
        except ProcessLookupError:
            pass

    def stop(self, timeout: float = 5.0) -> Optional[int]:
        """SIGTERM to the group, then SIGKILL; idempotent."""
        if self.p.poll() is None:
            self.signal(signal.SIGTERM)
            try:
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                self.signal(signal.SIGKILL)
                self.p.wait(timeout)
        else:
            self.signal(signal.SIGKILL)  # anything it left in its group
        for t in self.threads:
            t.join(timeout)
        if self in _live:
            _live.remove(self)
        return self.p.returncode

    def kill(self) -> None:
        """SIGKILL now (the "companion crashed" case)."""
        self.signal(signal.SIGKILL)
        self.p.wait(5.0)


@atexit.register
def _stop_all() -> None:
    for p in list(_live):
        p.stop()


# ----------------------------------------------------------------------------- inputs
def boxtrack_bin(path: Optional[str] = None) -> Path:
    """--boxtrack, else $BOXTRACK_BIN, else target/release/boxtrack (built if missing)."""
    p = Path(path or os.environ.get("BOXTRACK_BIN") or ROOT / "target" / "release" / "boxtrack")
    if not p.exists():
        if path or os.environ.get("BOXTRACK_BIN"):
            raise SystemExit(f"demo.py: no boxtrack binary at {p}")
        print("demo.py: building boxtrack (cargo build --release)", file=sys.stderr, flush=True)
        subprocess.run(["cargo", "build", "--release", "--bin", "boxtrack"], cwd=ROOT, check=True)
    return p


def scenario_path(name: str) -> Path:
    p = SCENARIOS / f"{name}.toml"
    if p.exists():
        return p
    p = Path(name)
    if p.exists():
        return p
    raise SystemExit(f"demo.py: no built-in scenario {name!r} in {SCENARIOS} and no such file")


def load_scenario(name: str) -> dict:
    return tomllib.loads(scenario_path(name).read_text())


def start_height_m(scn: dict) -> float:
    """The scenario vehicle's height above the target's ground (fake_detector::start_height_m)."""
    return scn.get("target", {}).get("ground_d_m", 0.0) - scn["vehicle"]["position_ned_m"][2]


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def run_config(scn: dict, mode: str, overrides: Optional[dict] = None,
               base: Path = SITL_CONFIG) -> dict:
    """configs/sitl.toml + the scenario's tables + the command mode + `overrides`. The
    flavour stays `auto` (from the heartbeat), as configs/sitl.toml has it."""
    cfg = tomllib.loads(base.read_text())
    from_scn = {k: scn[k] for k in ("estimator", "controller", "envelope") if k in scn}
    camera = {}
    if "camera" in scn:
        camera["intrinsics"] = scn["camera"]
    if "mount" in scn:
        camera["mount"] = scn["mount"]
    if camera:
        from_scn["camera"] = camera
    if "rates" in scn and "control_hz" in scn["rates"]:
        from_scn["runtime"] = {"control_rate_hz": scn["rates"]["control_hz"]}
    cfg = _merge(cfg, from_scn)
    cfg = _merge(cfg, {"runtime": {"mode": mode}})
    return _merge(cfg, overrides or {})


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def toml_dumps(d: dict, prefix: str = "") -> str:
    """TOML for nested tables of scalars and scalar lists (what run configs hold)."""
    scalars = [f"{k} = {_toml_value(v)}" for k, v in d.items() if not isinstance(v, dict)]
    text = ""
    if scalars:
        text += (f"[{prefix}]\n" if prefix else "") + "\n".join(scalars) + "\n\n"
    for k, v in d.items():
        if isinstance(v, dict):
            text += toml_dumps(v, f"{prefix}.{k}" if prefix else k)
    return text


# ----------------------------------------------------------------------------- the flight
class Flight:
    """One closed-loop flight; each step waits for its evidence (a line, an exit), with a
    timeout. Use as a context manager: everything is stopped on exit."""

    def __init__(self, out: Path, autopilot: str = "px4", scenario: str = "paper", mode: str = "velocity",
                 boxtrack: Optional[str] = None, mock_args: Sequence[str] = (), hb_rate: float = 5.0,
                 run_overrides: Optional[dict] = None):
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.autopilot, self.scenario_name, self.mode = autopilot, scenario, mode
        self.scenario = load_scenario(scenario)
        self.bin = boxtrack_bin(boxtrack)
        self.mock_args = list(mock_args)
        self.hb_rate = hb_rate
        self.run_overrides = run_overrides
        self.mock: Optional[MockHandle] = None
        self.fly: Optional[Proc] = None
        self.boxtrack: Optional[Proc] = None
        self.detector: Optional[Proc] = None
        self.proxy: Optional[ChaosProxy] = None
        self._operator: Optional[Companion] = None
        self.tlog = self.out / "flight.tlog"
        if self.tlog.exists():  # boxtrack run refuses to overwrite a tlog; this one is ours
            self.tlog.unlink()
        self.target_truth = self.out / "target_truth.csv"
        self.det_port = free_udp_port()
        self.t_mock_start = None

    # -- steps
    def start_mock(self, airborne: bool = False) -> MockHandle:
        """The mock; `airborne`: armed in the air at the scenario's height, in the flavour's
        hold mode (no fly.py needed: the fault tests start from there)."""
        extra = ["--start-airborne", f"{max(start_height_m(self.scenario), 1.0):.2f}"] if airborne else []
        self.mock = start_mock("-v", *extra, *self.mock_args, autopilot=self.autopilot, hb_rate=self.hb_rate,
                               mavsdk=True, extra_links=2, workdir=self.out, truth=True, log_commands=True)
        self.t_mock_start = time.time()
        return self.mock

    def start_proxy(self, profile: Profile = Profile(), seed: int = 0) -> ChaosProxy:
        """A chaos proxy between boxtrack and the mock (before start_boxtrack): boxtrack's link
        goes through it. `self.proxy.apply(...)` changes its faults in flight."""
        self.proxy = ChaosProxy(self.mock.companion_port, profile=profile, seed=seed).start()
        return self.proxy

    def link_port(self) -> int:
        """Where boxtrack sends: the proxy if there is one, else the mock."""
        return self.proxy.port if self.proxy is not None else self.mock.companion_port

    def operator(self) -> Companion:
        """A ground station (255/190) on the mock's second extra link, not through any proxy."""
        if self._operator is None:
            self._operator = Companion(self.mock.extra_ports[1], source_system=255, source_component=190)
        return self._operator

    def reselect(self, timeout: float = 10.0, heartbeats_each: int = 1) -> None:
        """The operator's re-selection of offboard/GUIDED (docs/run.md: what re-arms boxtrack).
        PX4 switches straight to OFFBOARD; ArduPilot, whose vehicle may still be in GUIDED,
        goes to LOITER first and back, as an edge into GUIDED is what counts. Each mode is
        held for `heartbeats_each` of the operator's heartbeats: boxtrack sees the edge only
        if a heartbeat of the mode before it reaches it, which a lossy link may not deliver."""
        steps = [(PX4_OFFBOARD, lambda op: op.set_mode_px4(6))] if self.autopilot == "px4" else \
            [(AP_LOITER, lambda op: op.set_mode_ap(AP_LOITER)), (AP_GUIDED, lambda op: op.set_mode_ap(AP_GUIDED))]
        op = self.operator()
        for mode, request in steps:
            self._request_until_accepted(op, mode, request)
            for _ in range(heartbeats_each):
                op.heartbeat(lambda m: m.custom_mode == mode, timeout)

    def reselect_until(self, pattern: str, attempts: int = 3, wait_s: float = 5.0, heartbeats_each: int = 2) -> str:
        """Re-selects, as an operator does who sees nothing happen, until boxtrack prints a
        line matching `pattern` (at most `attempts` times; each waits `wait_s`). Returns
        the line. Through a lossy link one selection can go unseen: every attempt is still
        the operator's, so "only the operator re-engages" holds."""
        for attempt in range(1, attempts + 1):
            self.reselect(heartbeats_each=heartbeats_each)
            try:
                return self.boxtrack.wait_line(pattern, wait_s)
            except RuntimeError:
                if attempt == attempts:
                    raise
        raise AssertionError("unreachable")

    RESELECT_TRIES = 5

    def _request_until_accepted(self, op: Companion, mode: int, request) -> None:
        """A refusal for now (PX4: no setpoint stream yet; boxtrack's proof of life starts at
        the first HOLD heartbeat it hears and may still be in flight) is tried again at the
        next heartbeat, as an operator would; any other refusal is an error."""
        for _ in range(self.RESELECT_TRIES):
            result = request(op)
            if result == 0:  # MAV_RESULT_ACCEPTED
                return
            if result != 1:  # MAV_RESULT_TEMPORARILY_REJECTED
                break
            op.heartbeat(timeout=5.0)
        raise RuntimeError(f"the operator's mode request {mode} was refused (MAV_RESULT {result})")

    def start_fly(self, watch_s: float, timeout: float = 60.0) -> None:
        """fly.py: arm, take off to the scenario's start height; returns once airborne."""
        alt = max(start_height_m(self.scenario), 1.0)
        self.fly = Proc("fly", [PYTHON, FLY, "--url", self.mock.mavsdk_url, "--autopilot", self.autopilot,
                                "--duration", f"{watch_s:.1f}", "--altitude", f"{alt:.2f}"], self.out)
        self.fly.wait_line(r"took off", timeout)

    def start_boxtrack(self, engaged_timeout: float = 20.0, wait_engaged: bool = True) -> None:
        cfg = run_config(self.scenario, self.mode, self.run_overrides)
        path = self.out / "run.toml"
        path.write_text("# generated by sitl/demo.py\n" + toml_dumps(cfg))
        env = dict(os.environ, BOXTRACK_LOG=os.environ.get("BOXTRACK_LOG", "info"), NO_COLOR="1")
        self.boxtrack = Proc("boxtrack", [self.bin, "run", "--config", path,
                                          "--link", f"udpout:127.0.0.1:{self.link_port()}",
                                          "--detections", f"udp:127.0.0.1:{self.det_port}",
                                          "--tlog", self.tlog], self.out, env=env)
        self.boxtrack.wait_line(r"boxtrack run started", 10.0)
        if wait_engaged:
            self.boxtrack.wait_line(r"boxtrack: engaged", engaged_timeout)

    def start_detector(self, duration_s: float, *extra: str, start_timeout: float = 20.0) -> float:
        """The fake detector for `duration_s` of scenario time; returns its t0 (UNIX s)."""
        self.detector = Proc("fake-detector", [self.bin, "fake-detector", "--scenario", str(scenario_path(self.scenario_name)),
                                               "--link", f"udpout:127.0.0.1:{self.mock.extra_ports[0]}",
                                               "--send", f"udp:127.0.0.1:{self.det_port}",
                                               "--truth", self.target_truth, "--duration", f"{duration_s:.2f}", *extra],
                             self.out)
        line = self.detector.wait_line(r"^STARTED ", start_timeout, stream="out")
        return float(line.split()[1])

    def start_airborne(self, detector_s: float, proxy_seed: Optional[int] = None) -> None:
        """Mock in the air, boxtrack engaged, the fake detector playing for `detector_s`; with
        `proxy_seed`, boxtrack's link through a (calm) chaos proxy. Stops all on a failure."""
        try:
            self.start_mock(airborne=True)
            if proxy_seed is not None:
                self.start_proxy(seed=proxy_seed)
            self.start_boxtrack()
            self.start_detector(detector_s)
        except BaseException:
            self.stop()
            raise

    def stop(self) -> None:
        for p in (self.detector, self.boxtrack, self.fly):
            if p is not None:
                p.stop()
        if self._operator is not None:
            self._operator.close()
            self._operator = None
        if self.proxy is not None:
            self.proxy.stop()
        if self.mock is not None:
            self.mock.stop()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()

    # -- results
    def metrics(self) -> dict:
        rows, meta = tlog_metrics.read_target_truth(self.target_truth)
        return tlog_metrics.score(tlog_metrics.read_tlog(self.tlog), rows, meta,
                                  tlog_metrics.VehicleTruth(self.mock.truth))

    def effective_config(self) -> dict:
        """The configuration boxtrack flies: `boxtrack check-config` of run.toml."""
        out = subprocess.run([str(self.bin), "check-config", str(self.out / "run.toml")],
                             capture_output=True, text=True, check=True).stdout
        return tomllib.loads(out)

    def fly_summary(self) -> dict:
        line = self.fly.find(r"^\{", stream="out") if self.fly else None
        return json.loads(line) if line else {}


def _quiet(_msg: str) -> None:
    pass


def fly_scenario(f: Flight, duration_s: float, land_after_s: float = 4.0, detector_args: tuple = (),
                 progress=_quiet) -> dict:
    """Take off, engage, play `duration_s` of the scenario, land `land_after_s` after it
    (about: fly.py's watch starts at take-off), stop everything but the mock; the metrics.
    `progress(text)` hears each step (demo.py prints them; the tests stay quiet)."""
    f.start_mock()
    progress(f"mock {f.autopilot} autopilot up (udp {f.mock.companion_port}); fly.py arming and taking off")
    # fly.py watches for the scenario plus the start-up of boxtrack and the detector (~1.5 s).
    f.start_fly(watch_s=duration_s + 1.5 + land_after_s)
    progress("airborne; starting boxtrack run")
    f.start_boxtrack()
    progress(f"boxtrack engaged; fake detector playing {f.scenario_name} for {duration_s:.0f} s")
    t0 = time.monotonic()
    f.start_detector(duration_s, *detector_args)
    done = threading.Event()

    def tick():
        while not done.wait(10.0):
            progress(f"  {time.monotonic() - t0:.0f} / {duration_s:.0f} s of the scenario")

    ticker = threading.Thread(target=tick, daemon=True)
    ticker.start()
    try:
        f.detector.wait_exit(duration_s + 30.0)
    finally:
        done.set()
    progress("scenario played; fly.py landing")
    rc = f.fly.wait_exit(60.0)
    progress(f"landed (fly.py exit {rc}); stopping boxtrack, scoring the tlog")
    f.boxtrack.stop()
    out = f.metrics()
    out.update({"autopilot": f.autopilot, "scenario": f.scenario_name, "mode": f.mode,
                "duration_s": duration_s, "fly": f.fly_summary(), "fly_exit": rc})
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--autopilot", choices=["px4", "ardupilot"], default="px4")
    p.add_argument("--scenario", default="paper", help="built-in name or a scenario TOML file")
    p.add_argument("--mode", choices=["velocity", "body-rate"], default="velocity")
    p.add_argument("--duration", type=float, default=60.0, help="scenario seconds to fly")
    p.add_argument("--out", help="directory for logs, tlog and truth (default: a new temp dir)")
    p.add_argument("--boxtrack", help="boxtrack binary (default $BOXTRACK_BIN or target/release/boxtrack)")
    p.add_argument("--pose-lag-ms", type=float,
                   help="the fake detector's capture-to-send latency (its default 40 ms; docs/sitl.md)")
    a = p.parse_args(argv)
    out = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="boxtrack-demo-"))
    # SIGTERM as SIGINT, so the finally below runs.
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    t = time.monotonic()
    f = Flight(out, a.autopilot, a.scenario, a.mode, a.boxtrack)

    def progress(text: str) -> None:
        print(f"demo.py [{time.monotonic() - t:5.1f} s] {text}", file=sys.stderr, flush=True)

    progress(f"{a.autopilot}, scenario {a.scenario}, {a.mode} mode, {a.duration:.0f} s; files in {out}")
    try:
        extra = ("--pose-lag-ms", f"{a.pose_lag_ms:g}") if a.pose_lag_ms is not None else ()
        summary = fly_scenario(f, a.duration, detector_args=extra, progress=progress)
    except (RuntimeError, KeyboardInterrupt) as e:
        print(f"demo.py: FAILED: {e}\nlogs in {out}", file=sys.stderr)
        return 1
    finally:
        f.stop()
    summary["wall_s"] = round(time.monotonic() - t, 1)
    progress(f"done: tlog {f.tlog} (boxtrack report {f.tlog} for the flight report), logs in {out}")
    print(json.dumps(summary))
    return 0 if summary.get("fly_exit") == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
