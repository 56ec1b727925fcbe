"""Command line and event loop of the mock autopilot.

Owns argument parsing, wiring (links, faults, autopilot, record files) and the
single-threaded loop: fixed-rate physics on the monotonic clock, per-link telemetry
streams, delayed (latency) sends, garbage injection, and select() on the link sockets.
Prints exactly one line, ``READY``, on stdout once every socket is bound; diagnostics go
to stderr. SIGINT/SIGTERM end the loop; files are flushed and sockets closed on the way out.
"""

from __future__ import annotations

import argparse
import math
import random
import select
import signal
import sys
import time
from typing import List, Optional

from .autopilot import Autopilot, Config
from .faults import Faults, parse_mode_change, parse_window
from .link import UdpLink
from .modes import VEHICLE_TYPES
from .records import CommandLog, TruthWriter


def _triple(text: str):
    parts = [float(x) for x in text.split(",")]
    if len(parts) != 3:
        raise argparse.ArgumentTypeError("expected N,E,D")
    return tuple(parts)


def _param(text: str):
    try:
        k, v = text.split("=", 1)
        return k.strip(), float(v)
    except ValueError:
        raise argparse.ArgumentTypeError("expected NAME=VALUE") from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="mock_autopilot.py",
        description="pymavlink stand-in for a PX4 / ArduPilot flight controller (a multirotor; "
                    "--vehicle-type changes only what it reports) "
                    "(system 1, component 1, MAVLink 2, loopback UDP only).")
    p.add_argument("--autopilot", choices=["px4", "ardupilot"], default="px4")
    p.add_argument("--vehicle-type", choices=list(VEHICLE_TYPES), default="quadrotor",
                   help="HEARTBEAT.type (QUADROTOR, GROUND_ROVER, FIXED_WING) and, for ArduPilot, "
                        "that firmware's mode numbers (Rover HOLD is 4, GUIDED 15). The kinematics "
                        "stay a multirotor's. Default quadrotor.")
    p.add_argument("--link", action="append", default=[], metavar="SPEC",
                   help="udpout:127.0.0.1:PORT (send to a listener, e.g. MAVSDK udpin://) or "
                        "udpin:127.0.0.1:PORT (listen; reply to peers). Repeatable.")
    p.add_argument("--sysid", type=int, default=1)
    p.add_argument("--hb-rate", type=float, default=1.0, help="heartbeat rate, Hz (default 1)")
    p.add_argument("--sim-rate", type=float, default=100.0, help="kinematics rate, Hz")
    p.add_argument("--tau", type=float, default=0.3, help="velocity response time constant, s")
    p.add_argument("--tau-att", type=float, default=0.1, help="attitude lag time constant, s")
    p.add_argument("--start-airborne", type=float, default=None, metavar="ALT",
                   help="start armed, ALT m above the ground, in the flavour's hold mode")
    p.add_argument("--start-pos", type=_triple, default=(0.0, 0.0, 0.0), metavar="N,E,D",
                   help="start point in local NED; D is the (flat) ground there (default 0,0,0)")
    p.add_argument("--start-yaw", type=float, default=0.0, metavar="DEG")
    p.add_argument("--start-mode", default=None, metavar="MODE",
                   help="initial mode (default: PX4 HOLD; ArduPilot Copter STABILIZE, LOITER "
                        "airborne; Rover MANUAL, HOLD airborne; Plane MANUAL, LOITER airborne)")
    p.add_argument("--home", type=_triple, default=None, metavar="LAT,LON,ALT",
                   help="geodetic origin of the local frame (default: the autopilot's SITL home)")
    p.add_argument("--param", type=_param, action="append", default=[], metavar="NAME=VALUE",
                   help="set a parameter at start, e.g. COM_OF_LOSS_T=0.5. Repeatable.")
    p.add_argument("--deny-arm", action="store_true", help="fail the prearm check")
    p.add_argument("--ignore-set-interval", action="store_true",
                   help="ack SET_MESSAGE_INTERVAL but keep the default rates")
    # faults
    p.add_argument("--blackout", action="append", default=[], metavar="START:DURATION",
                   help="no telemetry out and nothing received in that window. Repeatable.")
    p.add_argument("--hb-pause", action="append", default=[], metavar="START:DURATION",
                   help="only heartbeats stop in that window. Repeatable.")
    p.add_argument("--latency", type=float, default=0.0, metavar="MS", help="outgoing delay")
    p.add_argument("--jitter", type=float, default=0.0, metavar="MS",
                   help="extra outgoing delay U(0, MS), order kept")
    p.add_argument("--loss", type=float, default=0.0, metavar="FRACTION",
                   help="random drop of datagrams in and out")
    p.add_argument("--garbage", type=float, default=0.0, metavar="RATE",
                   help="garbage datagrams per second per link (some are frames with a bad CRC)")
    p.add_argument("--pilot-mode-change", action="append", default=[], metavar="T:MODE",
                   help="at T s the pilot switches to MODE (e.g. 12.0:POSCTL, 12.0:LOITER)")
    p.add_argument("--reboot-at", type=float, action="append", default=[], metavar="T",
                   help="at T s the autopilot reboots in flight: time_boot_ms (and TIMESYNC, "
                        "SYSTEM_TIME) start again from zero, the same system id, every link's "
                        "stream rates back to the defaults, the mode back to the flavour's "
                        "start mode (the vehicle keeps flying: a simulation convenience). "
                        "Repeatable.")
    p.add_argument("--seed", type=int, default=None)
    # records
    p.add_argument("--truth", default=None, metavar="FILE", help="ground-truth CSV at 50 Hz")
    p.add_argument("--log-commands", default=None, metavar="FILE",
                   help="JSON lines of every received command/setpoint")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="exit by itself after S seconds")
    p.add_argument("-v", "--verbose", action="store_true", help="log events on stderr")
    return p


def main(argv: Optional[List[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    if not args.link:
        print("mock_autopilot: at least one --link is needed", file=sys.stderr)
        return 2
    if not (0.0 <= args.loss < 1.0):
        print("mock_autopilot: --loss must be in [0, 1)", file=sys.stderr)
        return 2
    try:
        faults = Faults(
            blackouts=[parse_window(w) for w in args.blackout],
            hb_pauses=[parse_window(w) for w in args.hb_pause],
            mode_changes=[parse_mode_change(m) for m in args.pilot_mode_change],
            loss=args.loss, latency_s=args.latency / 1000.0, jitter_s=args.jitter / 1000.0,
            garbage_rate=args.garbage, reboots=sorted(args.reboot_at), rng=random.Random(args.seed))
        if any(t < 0 for t in args.reboot_at):
            raise ValueError("--reboot-at: negative time")
        cfg = Config(autopilot=args.autopilot, vehicle_type=args.vehicle_type, sysid=args.sysid, hb_rate=args.hb_rate,
                     tau=args.tau, tau_att=args.tau_att, start_airborne=args.start_airborne,
                     start_pos=args.start_pos, start_yaw_deg=args.start_yaw,
                     start_mode=args.start_mode, home=args.home, deny_arm=args.deny_arm,
                     ignore_set_interval=args.ignore_set_interval, params=dict(args.param),
                     verbose=args.verbose)
    except ValueError as e:
        print(f"mock_autopilot: {e}", file=sys.stderr)
        return 2

    links: List[UdpLink] = []
    truth = cmdlog = None
    stop = {"flag": False}

    def on_signal(signum, frame):
        stop["flag"] = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        try:
            for i, spec in enumerate(args.link):
                links.append(UdpLink(i, spec, faults, args.sysid, 1))
        except (ValueError, OSError) as e:
            print(f"mock_autopilot: {e}", file=sys.stderr)
            return 2
        truth = TruthWriter(args.truth) if args.truth else None
        cmdlog = CommandLog(args.log_commands) if args.log_commands else None
        try:
            ap = Autopilot(cfg, links, faults, truth, cmdlog)
        except ValueError as e:
            print(f"mock_autopilot: {e}", file=sys.stderr)
            return 2
        for link in links:
            print(f"mock_autopilot: {args.autopilot} {args.vehicle_type} sysid {args.sysid}: "
                  f"{link.describe()} ({link.spec})",
                  file=sys.stderr, flush=True)
        t0 = time.monotonic()
        print("READY", flush=True)
        _loop(ap, links, faults, t0, 1.0 / args.sim_rate, stop, args.duration)
        return 0
    finally:
        for link in links:
            link.close()
        if truth is not None:
            truth.close()
        if cmdlog is not None:
            cmdlog.close()


def _loop(ap: Autopilot, links, faults: Faults, t0: float, dt: float, stop, duration) -> None:
    next_phys = 0.0
    next_garbage = faults.next_garbage_interval()
    fds = [link.sock for link in links]
    garbage_frame = b""
    while not stop["flag"]:
        now = time.monotonic() - t0
        if duration is not None and now >= duration:
            break
        steps = 0
        while next_phys <= now:
            ap.physics_step(next_phys, dt)
            next_phys += dt
            steps += 1
            if steps > 50:  # starved (e.g. suspended): do not replay the past at full speed
                next_phys = now + dt
                break
        ap.telemetry(now)
        for link in links:
            link.flush(now)
        if now >= next_garbage:
            if not garbage_frame:
                garbage_frame = links[0].pack(ap.heartbeat())
            for link in links:
                link.send_garbage(garbage_frame, now)
            next_garbage = now + faults.next_garbage_interval()
        wake = min(next_phys, ap.next_due(), next_garbage, now + 0.05,
                   *(link.next_flush() for link in links))
        timeout = wake - (time.monotonic() - t0)
        try:
            ready, _, _ = select.select(fds, [], [], max(0.0, timeout))
        except InterruptedError:
            continue
        if ready:
            now = time.monotonic() - t0
            for link in links:
                if link.sock in ready:
                    for msg, addr in link.receive(now):
                        ap.handle(msg, link, addr, now)
