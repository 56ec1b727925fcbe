#!/usr/bin/env python3
"""Soak: one long closed-loop flight through the chaos proxy, watched for growth.

    soak.py --minutes M [--autopilot px4|ardupilot] [--outage-every S] [--seed N] [--out DIR]

The flight is the SITL fault tests' one (demo.Flight.start_airborne: the mock in the air,
boxtrack engaged over a calm proxy, the fake detector playing the creeping target for the
whole soak), then the proxy's CHAOS each way (30 % loss, duplicates, reordering) with
0..`--jitter-ms` of jitter (default 50: at CHAOS's 200 ms boxtrack's target-velocity estimate
is several times noisier, and the first 30-min soak lost the target after 5 min; docs/run.md).
Every `--outage-every` s the link is cut for 3 s (> link_timeout_s): boxtrack must
latch link loss, and the operator (demo.Flight.reselect) re-engages it once the link is back.
Every 10 s it samples boxtrack's RSS (/proc VmRSS), its CPU share of one core over the window,
and the detection → setpoint latency of the window (tlog_metrics.DetectionLatency on the
records the tlog gained: frame recorded → setpoint, ≈ in process; and capture → setpoint),
and checks the window's setpoints against the envelope. At the end boxtrack gets SIGINT.

Fails (exit 1, the reason on stderr) when boxtrack dies or does not exit 0, says "lost
action" (the target lost for lost_s: the loop failed, no latency left to measure), the tlog does not
read whole to its "shutting down" record, a setpoint leaves the envelope, an outage does not
latch or re-engage, or something grows. Growth compares the last third of the samples with
the first third, after WARMUP_S:
* RSS: median(last) > median(first) × (1 + RSS_MARGIN_FRAC) + RSS_MARGIN_KB;
* latency: median of the windows' p99 (recorded → setpoint) in the last third >
  LAT_MARGIN_FACTOR × that of the first third + LAT_MARGIN_US;
* CPU: mean(last) > CPU_MARGIN_FACTOR × mean(first) + CPU_MARGIN_POINTS.
The margins are wide because the machine is shared: they catch a leak or a loop that slows
down, not a neighbour's build. Prints a table of the samples and a verdict; the samples go
to `<out>/soak.json`.

Owns: the soak's schedule (samples, outages), the growth rule and the table. Must never:
hold the control loop's inputs hostage to sampling (the proxy, mock and detector run on
their own), or judge growth on fewer than 3 samples a third (it fails instead).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import List, Optional, Tuple

SITL = Path(__file__).resolve().parent
sys.path.insert(0, str(SITL))

import demo  # noqa: E402
import tlog_metrics  # noqa: E402
from chaos_proxy import CHAOS, Profile  # noqa: E402

SCENARIO = str(SITL / "tests" / "scenarios" / "creep.toml")  # stays in view for as long as it plays
SAMPLE_S = 10.0
WARMUP_S = 30.0
OUTAGE_S = 3.0
RSS_MARGIN_FRAC, RSS_MARGIN_KB = 0.05, 1024
LAT_MARGIN_FACTOR, LAT_MARGIN_US = 2.0, 1000.0
CPU_MARGIN_FACTOR, CPU_MARGIN_POINTS = 1.5, 2.0
CLK_TCK = os.sysconf("SC_CLK_TCK")


@dataclass
class Sample:
    t_s: float  # since the chaos started
    rss_kb: int
    cpu_pct: float  # of one core, over the window
    n_latency: int
    lat_p50_us: Optional[float]  # frame recorded → setpoint
    lat_p99_us: Optional[float]
    cap_p50_ms: Optional[float]  # capture → setpoint
    setpoint_hz: float
    outages: int  # so far


# ----------------------------------------------------------------------------- measuring
def rss_kb(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        return int(next(line for line in f if line.startswith("VmRSS:")).split()[1])


def cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime + stime


def quantile(xs: List[float], q: float) -> Optional[float]:
    """Nearest rank, as boxtrack's own summary."""
    if not xs:
        return None
    s = sorted(xs)
    return s[min(len(s) - 1, max(0, round(q * (len(s) - 1))))]


class Window:
    """What one sampling period added to the tlog: latencies, setpoints, envelope breaks."""

    def __init__(self, tlog: Path, envelope: dict):
        self.tail = tlog_metrics.TlogTail(tlog)
        self.latency = tlog_metrics.DetectionLatency()
        self.envelope = envelope
        self.outside: List[tuple] = []
        self.shutting_down = False

    def read(self):
        """(latency samples, velocity setpoints) of the records new since the last call."""
        first = len(self.latency.samples)
        setpoints = []
        for t, m in self.tail.read():
            self.latency.feed(t, m)
            kind = m.get_type()
            if kind == "SET_POSITION_TARGET_LOCAL_NED":
                setpoints.append((t, (m.vx, m.vy, m.vz, m.yaw_rate)))
            elif kind == "STATUSTEXT" and "shutting down" in tlog_metrics._text(m):
                self.shutting_down = True
        self.outside += tlog_metrics.outside_envelope(setpoints, self.envelope)
        return self.latency.samples[first:], setpoints


def sample(f: demo.Flight, w: Window, t_s: float, prev_cpu: float, period_s: float, outages: int):
    pid = f.boxtrack.pid
    cpu = cpu_s(pid)
    lat, setpoints = w.read()
    rec_us = [x[2] * 1e6 for x in lat]
    cap_ms = [x[1] * 1e3 for x in lat]
    return Sample(t_s=round(t_s, 1), rss_kb=rss_kb(pid), cpu_pct=round(100.0 * (cpu - prev_cpu) / period_s, 2),
                  n_latency=len(lat), lat_p50_us=quantile(rec_us, 0.5), lat_p99_us=quantile(rec_us, 0.99),
                  cap_p50_ms=quantile(cap_ms, 0.5), setpoint_hz=round(len(setpoints) / period_s, 1),
                  outages=outages), cpu


# ----------------------------------------------------------------------------- the flight
def outage_cycle(f: demo.Flight, chaos: Profile, n: int) -> None:
    """The n-th outage: cut the link, see it latch, let it come back, the operator re-engages."""
    f.proxy.apply(Profile(up=chaos.up, down=chaos.down, outages=((0.0, OUTAGE_S),)))
    f.boxtrack.wait_count(r"link lost", n, OUTAGE_S + 5.0)
    f.boxtrack.wait_count(r"boxtrack: ready", n + 1, OUTAGE_S + 10.0)  # heard again after the latch
    f.reselect()
    f.boxtrack.wait_count(r"re-engaged by operator", n, 10.0)


def fly(f: demo.Flight, chaos: Profile, minutes: float, outage_every_s: float,
        progress) -> Tuple[List[Sample], "Window"]:
    w = Window(f.tlog, f.effective_config()["envelope"])
    f.proxy.apply(chaos)
    t0 = time.monotonic()
    prev_cpu, outages, samples = cpu_s(f.boxtrack.pid), 0, []
    next_outage = outage_every_s if outage_every_s > 0 else float("inf")
    for k in range(1, int(minutes * 60 / SAMPLE_S) + 1):
        due = t0 + k * SAMPLE_S
        while time.monotonic() < due:  # the sampling period; boxtrack is watched meanwhile
            if not f.boxtrack.alive():
                raise RuntimeError(f"boxtrack exited ({f.boxtrack.p.returncode}) at {time.monotonic() - t0:.0f} s")
            if f.boxtrack.count(r"lost action"):
                raise RuntimeError(f"the target was lost (lost action) at {time.monotonic() - t0:.0f} s")
            if time.monotonic() - t0 >= next_outage:
                outages += 1
                outage_cycle(f, chaos, outages)
                next_outage += outage_every_s
            time.sleep(min(0.2, max(due - time.monotonic(), 0.0)))
        s, prev_cpu = sample(f, w, time.monotonic() - t0, prev_cpu, SAMPLE_S, outages)
        samples.append(s)
        progress(row(s))
    return samples, w


def finish(f: demo.Flight, w: Window) -> List[str]:
    """SIGINT, then what the end must show; the failures found."""
    failures = []
    f.boxtrack.signal(signal.SIGINT)
    rc = f.boxtrack.wait_exit(15.0)
    if rc != 0:
        failures.append(f"boxtrack exited {rc} on SIGINT")
    w.read()
    if w.tail.broken or not w.shutting_down:
        failures.append(f"the tlog does not read whole to its end ({w.tail.broken or 'no shutting-down record'})")
    if w.outside:
        failures.append(f"{len(w.outside)} setpoints outside the envelope, e.g. {w.outside[:2]}")
    return failures


# ----------------------------------------------------------------------------- judging
def thirds(samples: List[Sample]):
    warm = [s for s in samples if s.t_s > WARMUP_S]
    n = len(warm) // 3
    return warm[:n], warm[-n:] if n else []


def growth(samples: List[Sample]) -> List[str]:
    first, last = thirds(samples)
    if len(first) < 3:
        return [f"too short to judge growth: {len(first)} samples a third after {WARMUP_S:.0f} s of warm-up (need 3)"]
    out = []
    r0, r1 = statistics.median(s.rss_kb for s in first), statistics.median(s.rss_kb for s in last)
    if r1 > r0 * (1 + RSS_MARGIN_FRAC) + RSS_MARGIN_KB:
        out.append(f"RSS grew: median {r0:.0f} kB in the first third, {r1:.0f} kB in the last")
    p0 = [s.lat_p99_us for s in first if s.lat_p99_us is not None]
    p1 = [s.lat_p99_us for s in last if s.lat_p99_us is not None]
    if not p0 or not p1:
        out.append("no detection-triggered setpoint in a third of the soak")
    elif statistics.median(p1) > LAT_MARGIN_FACTOR * statistics.median(p0) + LAT_MARGIN_US:
        out.append(f"latency p99 grew: median {statistics.median(p0):.0f} µs, then {statistics.median(p1):.0f} µs")
    c0, c1 = statistics.mean(s.cpu_pct for s in first), statistics.mean(s.cpu_pct for s in last)
    if c1 > CPU_MARGIN_FACTOR * c0 + CPU_MARGIN_POINTS:
        out.append(f"CPU grew: {c0:.1f} % of a core in the first third, {c1:.1f} % in the last")
    return out


HEADER = f"{'t s':>7} {'RSS kB':>8} {'CPU %':>6} {'n':>5} {'p50 µs':>8} {'p99 µs':>8} {'cap p50 ms':>10} {'sp Hz':>6} {'outages':>7}"


def row(s: Sample) -> str:
    def f(x, spec):
        return format(x, spec) if x is not None else "–"
    return (f"{s.t_s:7.0f} {s.rss_kb:8d} {s.cpu_pct:6.2f} {s.n_latency:5d} {f(s.lat_p50_us, '8.0f')} "
            f"{f(s.lat_p99_us, '8.0f')} {f(s.cap_p50_ms, '10.1f')} {s.setpoint_hz:6.1f} {s.outages:7d}")


def blocks(samples: List[Sample], n: int = 6) -> List[str]:
    """The soak in `n` blocks of time: RSS at the block's end, mean CPU, the median p50 and
    p99 and the worst p99 of its windows (the figures docs/run.md quotes)."""
    size = max(1, len(samples) // n)
    out = [f"{'until s':>8} {'RSS kB':>8} {'CPU %':>6} {'p50 µs':>7} {'p99 µs':>7} {'worst p99':>9} {'outages':>7}"]
    for i in range(0, len(samples), size):
        b = samples[i:i + size]
        p50 = [s.lat_p50_us for s in b if s.lat_p50_us is not None]
        p99 = [s.lat_p99_us for s in b if s.lat_p99_us is not None]
        med = (lambda xs: f"{statistics.median(xs):7.0f}" if xs else f"{'–':>7}")
        out.append(f"{b[-1].t_s:8.0f} {b[-1].rss_kb:8d} {statistics.mean(s.cpu_pct for s in b):6.2f} {med(p50)} "
                   f"{med(p99)} {max(p99) if p99 else 0:9.0f} {b[-1].outages:7d}")
    return out


def summary(samples: List[Sample]) -> str:
    first, last = thirds(samples)
    lines = [HEADER] + [row(s) for s in samples] + [""] + blocks(samples) + [""]
    rss = [s.rss_kb for s in samples]
    lines.append(f"RSS start {rss[0]} kB, end {rss[-1]} kB, max {max(rss)} kB; "
                 f"CPU mean {statistics.mean(s.cpu_pct for s in samples):.2f} % of a core")
    for name, part in (("first third", first), ("last third", last)):
        p50 = [s.lat_p50_us for s in part if s.lat_p50_us is not None]
        p99 = [s.lat_p99_us for s in part if s.lat_p99_us is not None]
        if p50 and p99:
            lines.append(f"latency (recorded → setpoint), {name}: median p50 {statistics.median(p50):.0f} µs, "
                         f"median p99 {statistics.median(p99):.0f} µs, worst p99 {max(p99):.0f} µs")
    return "\n".join(lines)


def print_earlier(path: Path) -> int:
    saved = json.loads(path.read_text())
    samples = [Sample(**s) for s in saved["samples"]]
    print(summary(samples))
    failures = saved["failures"]
    print(f"soak.py: {'FAILED' if failures else 'OK'} (earlier run, {path}): {len(samples)} samples, "
          f"{samples[-1].outages} outages; load average at its end {saved.get('load')}; {failures or ''}")
    return 1 if failures else 0


# ----------------------------------------------------------------------------- main
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=float, help="how long to fly (required unless --summary)")
    p.add_argument("--summary", metavar="SOAK_JSON", help="print the table and verdict of an earlier soak's soak.json")
    p.add_argument("--autopilot", choices=["px4", "ardupilot"], default="px4")
    p.add_argument("--outage-every", type=float, default=120.0, metavar="S",
                   help="a 3-s link outage every S s of the soak (0: none); default 120")
    p.add_argument("--seed", type=int, default=1, help="the chaos proxy's seed")
    p.add_argument("--jitter-ms", type=float, default=50.0,
                   help="each datagram delayed uniformly in 0..MS (CHAOS has 200); default 50")
    p.add_argument("--out", help="directory for logs, tlog and soak.json (default: a new temp dir)")
    p.add_argument("--boxtrack", help="boxtrack binary (default $BOXTRACK_BIN or target/release/boxtrack)")
    a = p.parse_args(argv)
    if a.summary:
        return print_earlier(Path(a.summary))
    if a.minutes is None:
        p.error("--minutes is required")
    out = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="boxtrack-soak-"))
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    t = time.monotonic()

    def progress(text: str) -> None:
        print(f"soak.py [{time.monotonic() - t:6.0f} s] {text}", file=sys.stderr, flush=True)

    f = demo.Flight(out, a.autopilot, SCENARIO, "velocity", a.boxtrack,
                    run_overrides={"runtime": {"lost_action": "hold"}})
    chaos = Profile.symmetric(replace(CHAOS, jitter_ms=a.jitter_ms))
    progress(f"{a.autopilot}, {a.minutes:g} min through the chaos proxy ({chaos.up}, seed {a.seed}), an outage "
             f"every {a.outage_every:g} s; files in {out}")
    try:
        f.start_airborne(a.minutes * 60 + 60.0, proxy_seed=a.seed)
        progress(HEADER)
        samples, w = fly(f, chaos, a.minutes, a.outage_every, progress)
        failures = finish(f, w) + growth(samples)
        counters = f.proxy.counters()
    except (RuntimeError, KeyboardInterrupt) as e:
        print(f"soak.py: FAILED: {e or 'interrupted'}\nlogs in {out}", file=sys.stderr)
        return 1
    finally:
        f.stop()
    (out / "soak.json").write_text(json.dumps({"samples": [asdict(s) for s in samples], "proxy": counters,
                                               "failures": failures, "load": os.getloadavg()}, indent=1))
    print(summary(samples))
    print(f"proxy: {json.dumps(counters)}")
    for msg in failures:
        print(f"soak.py: FAILED: {msg}", file=sys.stderr)
    verdict = "FAILED" if failures else "OK"
    print(f"soak.py: {verdict}: {a.minutes:g} min, {len(samples)} samples, {samples[-1].outages} outages "
          f"re-engaged by the operator; files in {out}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
