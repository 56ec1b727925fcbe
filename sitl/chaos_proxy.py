#!/usr/bin/env python3
"""A loopback UDP chaos proxy between a MAVLink client (boxtrack) and an autopilot (the mock).

    chaos_proxy.py --to PORT [--listen PORT] [--loss F] [--duplicate F] [--reorder F]
                   [--jitter-ms MS] [--outage START:DURATION]... [--seed N]

The client sends to the proxy's `listen` port as it would to the autopilot (boxtrack
`--link udpout:127.0.0.1:LISTEN`); the proxy forwards from its own socket to the autopilot's
udpin port `to`, and the autopilot's replies back to the last client address heard. Each
direction (``up``: client → autopilot, ``down``: autopilot → client) has its own
`Impairment`: per datagram, loss, duplication (the copy delayed on its own), a hold-back that
lets later datagrams overtake it (reordering), and a uniform 0..jitter_ms delay; a `Profile`
adds outages (both directions dropped) at times after the profile was applied. Decisions
come from one seeded RNG per direction, so the same input sequence meets the same fate.
Counters per direction say what was done (`ChaosProxy.counters()`).

Owns: its two sockets, one forwarding thread, the fault decisions and their counters.
Must never: bind, accept or send outside 127.0.0.1; parse or alter a datagram's bytes (it
forwards whole datagrams or none); block the caller (everything runs on its thread).

As a CLI it prints ``READY <listen port>`` once bound, and on SIGINT/SIGTERM one JSON line of
counters on stdout, exit 0. Importable: ``ChaosProxy``, ``Profile``, ``Impairment``.
"""

from __future__ import annotations

import argparse
import heapq
import json
import random
import select
import signal
import socket
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from typing import Dict, List, Optional, Tuple

LOOPBACK = "127.0.0.1"
DIRECTIONS = ("up", "down")  # up: client -> autopilot, down: autopilot -> client
MAX_DATAGRAM = 65535
IDLE_WAIT_S = 0.05  # the longest select() wait, so stop() is seen promptly


@dataclass(frozen=True)
class Impairment:
    """What happens to each datagram of one direction (probabilities are per datagram)."""
    loss: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0  # held back `reorder_hold_ms` more, so later datagrams overtake it
    reorder_hold_ms: float = 50.0
    jitter_ms: float = 0.0  # each copy is delayed uniformly in [0, jitter_ms]

    def __post_init__(self):
        for name in ("loss", "duplicate", "reorder"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {v}")
        if self.jitter_ms < 0 or self.reorder_hold_ms < 0:
            raise ValueError("jitter_ms and reorder_hold_ms must be >= 0")


@dataclass(frozen=True)
class Profile:
    up: Impairment = Impairment()
    down: Impairment = Impairment()
    # (start_s, duration_s) after the profile is applied: every datagram, both ways, dropped.
    outages: Tuple[Tuple[float, float], ...] = ()

    @staticmethod
    def symmetric(imp: Impairment, outages=()) -> "Profile":
        return Profile(up=imp, down=imp, outages=tuple(outages))


CALM = Profile()
# What the SITL chaos flights and the soak fly through, each way: the brief's worst case.
CHAOS = Impairment(loss=0.30, duplicate=0.05, reorder=0.05, reorder_hold_ms=50.0, jitter_ms=200.0)


@dataclass(frozen=True)
class Fate:
    """What becomes of one datagram: the delay (s) of each copy sent ([] = lost), and
    whether it was held back for reordering."""
    delays: Tuple[float, ...]
    held: bool


def fate(imp: Impairment, rng: random.Random) -> Fate:
    """Pure: the same RNG state gives the same fate (always five draws per datagram, so one
    datagram's fate never shifts the next one's)."""
    lost, dup, held, j0, j1 = (rng.random() for _ in range(5))
    if lost < imp.loss:
        return Fate((), False)
    is_held = held < imp.reorder
    hold_s = imp.reorder_hold_ms * 1e-3 if is_held else 0.0
    delays = [hold_s + j0 * imp.jitter_ms * 1e-3]
    if dup < imp.duplicate:
        delays.append(hold_s + j1 * imp.jitter_ms * 1e-3)
    return Fate(tuple(delays), is_held)


@dataclass
class Counters:
    """One direction's account. `out_of_order` is measured at delivery: a copy sent after a
    datagram that arrived later than it."""
    received: int = 0
    delivered: int = 0
    dropped_loss: int = 0
    dropped_outage: int = 0
    dropped_no_client: int = 0  # down, before the client was heard
    duplicated: int = 0
    held_back: int = 0
    out_of_order: int = 0
    max_delay_ms: float = 0.0
    _max_arrival_sent: int = field(default=-1, repr=False)

    def public(self) -> dict:
        return {k: v for k, v in asdict(self).items() if not k.startswith("_")}


class ChaosProxy:
    """Start with `start()` (or `with`); `port` is where the client sends. `apply(profile)`
    changes the faults at once (outage times count from then)."""

    def __init__(self, to_port: int, listen_port: int = 0, profile: Profile = CALM, seed: int = 0):
        self.seed = seed
        self.rng = {d: random.Random(f"{seed}:{d}") for d in DIRECTIONS}
        self.counters_by_dir: Dict[str, Counters] = {d: Counters() for d in DIRECTIONS}
        self.server = (LOOPBACK, to_port)
        self.client: Optional[Tuple[str, int]] = None
        self.front = self._socket(listen_port)  # the client talks to this one
        self.back = self._socket(0)  # this one talks to the autopilot
        self.port = self.front.getsockname()[1]
        self._queue: list = []  # (due_monotonic, n, direction, data, arrival_index)
        self._n = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="chaos-proxy", daemon=True)
        self.outage_log: List[Tuple[float, float]] = []  # (start, end) UNIX s, as scheduled
        self.apply(profile)

    @staticmethod
    def _socket(port: int) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((LOOPBACK, port))
        s.setblocking(False)
        return s

    # -- control (any thread)
    def apply(self, profile: Profile) -> None:
        """Use `profile` from now on; its outages are scheduled from this moment."""
        now_m, now_u = time.monotonic(), time.time()
        with self._lock:
            self.profile = profile
            self._outages_m = [(now_m + s, now_m + s + d) for s, d in profile.outages]
            self.outage_log.extend((now_u + s, now_u + s + d) for s, d in profile.outages)

    def start(self) -> "ChaosProxy":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        self.front.close()
        self.back.close()

    def pending(self) -> int:
        """Copies scheduled and not yet sent."""
        with self._lock:
            return len(self._queue)

    def counters(self) -> Dict[str, dict]:
        with self._lock:
            return {d: c.public() for d, c in self.counters_by_dir.items()}

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    # -- the forwarding thread
    def _loop(self) -> None:
        while not self._stop.is_set():
            readable, _, _ = select.select([self.front, self.back], [], [], self._wait_s())
            for sock in readable:
                self._drain(sock)
            self._send_due()

    def _wait_s(self) -> float:
        if not self._queue:
            return IDLE_WAIT_S
        return min(max(self._queue[0][0] - time.monotonic(), 0.0), IDLE_WAIT_S)

    def _drain(self, sock: socket.socket) -> None:
        while True:
            try:
                data, addr = sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionRefusedError:
                continue  # an ICMP error for an earlier send (the peer not up yet)
            if sock is self.front:
                self.client = addr
                self._arrive("up", data)
            elif addr == self.server:
                self._arrive("down", data)

    def _in_outage(self, now_m: float) -> bool:
        return any(a <= now_m < b for a, b in self._outages_m)

    def _arrive(self, direction: str, data: bytes) -> None:
        now = time.monotonic()
        with self._lock:
            c = self.counters_by_dir[direction]
            index = c.received
            c.received += 1
            f = fate(getattr(self.profile, direction), self.rng[direction])
            if self._in_outage(now):
                c.dropped_outage += 1
                return
            if not f.delays:
                c.dropped_loss += 1
                return
            if direction == "down" and self.client is None:
                c.dropped_no_client += 1
                return
            c.duplicated += len(f.delays) - 1
            c.held_back += f.held
            for d in f.delays:
                self._n += 1
                heapq.heappush(self._queue, (now + d, self._n, direction, data, index))
                c.max_delay_ms = max(c.max_delay_ms, d * 1e3)

    def _send_due(self) -> None:
        now = time.monotonic()
        while self._queue and self._queue[0][0] <= now:
            with self._lock:
                _, _, direction, data, index = heapq.heappop(self._queue)
            dest = self.server if direction == "up" else self.client
            sock = self.back if direction == "up" else self.front
            try:
                sock.sendto(data, dest)
            except OSError:
                continue  # e.g. ECONNREFUSED: the peer is not (yet) there; UDP loses it
            with self._lock:
                c = self.counters_by_dir[direction]
                c.delivered += 1
                if index < c._max_arrival_sent:
                    c.out_of_order += 1
                c._max_arrival_sent = max(c._max_arrival_sent, index)


# ----------------------------------------------------------------------------- command line
def parse_outage(text: str) -> Tuple[float, float]:
    try:
        start, dur = (float(x) for x in text.split(":", 1))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START:DURATION in seconds, got {text!r}") from None
    if start < 0 or dur <= 0:
        raise argparse.ArgumentTypeError(f"START must be >= 0 and DURATION > 0 in {text!r}")
    return start, dur


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="chaos_proxy.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--to", type=int, required=True, help="the autopilot's udpin port on 127.0.0.1")
    p.add_argument("--listen", type=int, default=0, help="the port the client sends to (0: any free one)")
    p.add_argument("--loss", type=float, default=0.0, help="probability a datagram is dropped (each way)")
    p.add_argument("--duplicate", type=float, default=0.0, help="probability a datagram is sent twice")
    p.add_argument("--reorder", type=float, default=0.0, help="probability a datagram is held back")
    p.add_argument("--reorder-hold-ms", type=float, default=50.0, help="how long a held-back datagram waits")
    p.add_argument("--jitter-ms", type=float, default=0.0, help="each copy delayed uniformly in [0, MS]")
    p.add_argument("--outage", type=parse_outage, action="append", default=[], metavar="START:DURATION",
                   help="both directions dropped from START for DURATION s after start (repeatable)")
    p.add_argument("--seed", type=int, default=0)
    return p


def profile_from_args(a: argparse.Namespace) -> Profile:
    imp = Impairment(loss=a.loss, duplicate=a.duplicate, reorder=a.reorder,
                     reorder_hold_ms=a.reorder_hold_ms, jitter_ms=a.jitter_ms)
    return Profile.symmetric(imp, a.outage)


def main(argv=None) -> int:
    p = build_parser()
    a = p.parse_args(argv)
    try:
        profile = profile_from_args(a)
    except ValueError as e:
        p.error(str(e))
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    with ChaosProxy(a.to, a.listen, profile, a.seed) as proxy:
        print(f"READY {proxy.port}", flush=True)
        done.wait()
    print(json.dumps(proxy.counters()), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
