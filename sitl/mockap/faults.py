"""The command-line fault schedule: what is broken, and when.

Owns parsing of ``--blackout START:DURATION``, ``--hb-pause START:DURATION``,
``--pilot-mode-change T:MODE``, ``--reboot-at T`` and the random I/O faults (``--loss``, ``--latency``,
``--jitter``, ``--garbage``), and answers "is X active at time t" (t = seconds since mock
start, the mock's boot clock). The link layer and the autopilot ask; nothing here does I/O.
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field
from typing import List, Tuple


def parse_window(text: str) -> Tuple[float, float]:
    try:
        a, b = text.split(":", 1)
        start, dur = float(a), float(b)
    except ValueError:
        raise ValueError(f"expected START:DURATION in seconds, got {text!r}") from None
    if start < 0 or dur < 0:
        raise ValueError(f"negative time in {text!r}")
    return start, dur


def parse_mode_change(text: str) -> Tuple[float, str]:
    try:
        a, b = text.split(":", 1)
        return float(a), b.strip()
    except ValueError:
        raise ValueError(f"expected T:MODE, got {text!r}") from None


@dataclass
class Faults:
    blackouts: List[Tuple[float, float]] = field(default_factory=list)
    hb_pauses: List[Tuple[float, float]] = field(default_factory=list)
    mode_changes: List[Tuple[float, str]] = field(default_factory=list)
    loss: float = 0.0  # probability of dropping each datagram, in and out
    latency_s: float = 0.0  # added to every outgoing datagram
    jitter_s: float = 0.0  # plus U(0, jitter) (order preserved per destination)
    garbage_rate: float = 0.0  # garbage datagrams per second per link
    reboots: List[float] = field(default_factory=list)  # mock times of autopilot reboots
    rng: random.Random = field(default_factory=random.Random)

    @staticmethod
    def _in(windows, t: float) -> bool:
        return any(s <= t < s + d for s, d in windows)

    def blackout(self, t: float) -> bool:
        return self._in(self.blackouts, t)

    def hb_paused(self, t: float) -> bool:
        return self._in(self.hb_pauses, t)

    def drop(self) -> bool:
        return self.loss > 0.0 and self.rng.random() < self.loss

    def delay(self) -> float:
        if self.jitter_s > 0.0:
            return self.latency_s + self.rng.uniform(0.0, self.jitter_s)
        return self.latency_s

    def next_garbage_interval(self) -> float:
        return self.rng.expovariate(self.garbage_rate) if self.garbage_rate > 0 else float("inf")

    def garbage_datagram(self, valid_frame: bytes) -> bytes:
        """Random bytes, or (one time in four) a real frame with a corrupted CRC."""
        if valid_frame and self.rng.random() < 0.25:
            b = bytearray(valid_frame)
            b[-1] ^= 0x5A
            b[-2] ^= 0xA5
            return bytes(b)
        n = self.rng.randint(1, 80)
        data = bytearray(self.rng.getrandbits(8) for _ in range(n))
        if self.rng.random() < 0.3:
            data[0] = 0xFD  # looks like a MAVLink 2 start byte
        return bytes(data)
