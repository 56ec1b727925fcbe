"""UDP links of the mock, and the I/O half of the fault injection.

Owns the sockets. A link is given in pymavlink's spelling:

* ``udpout:127.0.0.1:14540`` -- bind 127.0.0.1:<ephemeral>, send to that address (MAVSDK
  listens there with ``udpin://127.0.0.1:14540``); replies come back to our socket.
* ``udpin:127.0.0.1:14541`` -- bind that address, send to every peer heard from (boxtrack
  connects with ``udpout:127.0.0.1:14541``). ``udp:`` is an alias of ``udpin:``.

Only loopback addresses are accepted. Each link has its own MAVLink encoder (own sequence
numbers, like a real autopilot's channels), one decoder per peer, its own message-interval
table (SET_MESSAGE_INTERVAL is per link on PX4), and applies the faults: blackout (nothing
out, everything in discarded), random loss in both directions, latency + jitter on the way
out (order kept per destination), and garbage datagrams. Non-blocking, no threads.
"""

from __future__ import annotations

import ipaddress
import socket
from collections import OrderedDict, deque
from typing import Dict, List, Optional, Tuple

from .faults import Faults
from .mav import new_codec

Addr = Tuple[str, int]
MAX_PEERS = 8


def parse_link(spec: str) -> Tuple[str, str, int]:
    try:
        kind, host, port_s = spec.split(":")
        port = int(port_s)
    except ValueError:
        raise ValueError(f"link {spec!r}: expected udpin:HOST:PORT or udpout:HOST:PORT") from None
    kind = {"udp": "udpin"}.get(kind, kind)
    if kind not in ("udpin", "udpout"):
        raise ValueError(f"link {spec!r}: only udpin/udpout are supported")
    if host == "localhost":
        host = "127.0.0.1"
    try:
        if not ipaddress.ip_address(host).is_loopback:
            raise ValueError
    except ValueError:
        raise ValueError(f"link {spec!r}: only loopback addresses (127.0.0.0/8) are allowed") from None
    if not (0 <= port <= 65535) or (kind == "udpout" and port == 0):
        raise ValueError(f"link {spec!r}: bad port")
    return kind, host, port


class UdpLink:
    def __init__(self, index: int, spec: str, faults: Faults, src_system: int, src_component: int):
        self.index = index
        self.spec = spec
        self.kind, host, port = parse_link(spec)
        self.faults = faults
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.peers: "OrderedDict[Addr, None]" = OrderedDict()
        if self.kind == "udpin":
            self.sock.bind((host, port))
        else:
            self.sock.bind((host, 0))
            self.peers[(host, port)] = None
        self.local = self.sock.getsockname()
        self.codec = new_codec(src_system, src_component)
        self._parsers: Dict[Addr, object] = {}
        self._src = (src_system, src_component)
        self._delayed: deque = deque()  # (due, data, addr)
        self._last_due: Dict[Addr, float] = {}
        # Message-interval table, managed by the autopilot: msg id -> interval s (None = off)
        self.intervals: Dict[int, Optional[float]] = {}
        self.next_due: Dict[int, float] = {}
        self.rx_count = 0
        self.tx_count = 0
        self.bad_count = 0

    def fileno(self) -> int:
        return self.sock.fileno()

    def describe(self) -> str:
        return f"link {self.index} {self.kind} local {self.local[0]}:{self.local[1]}"

    # -- receive -------------------------------------------------------------------------
    def receive(self, now: float) -> List[Tuple[object, Addr]]:
        out = []
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break  # e.g. ECONNREFUSED surfaced from an ICMP error
            if self.faults.blackout(now) or self.faults.drop():
                continue
            addr = (addr[0], addr[1])
            if self.kind == "udpin":
                self.peers.pop(addr, None)
                self.peers[addr] = None
                while len(self.peers) > MAX_PEERS:
                    self.peers.popitem(last=False)
            parser = self._parsers.get(addr)
            if parser is None:
                parser = new_codec(*self._src)
                self._parsers[addr] = parser
            try:
                msgs = parser.parse_buffer(data) or []
            except Exception:  # pymavlink may still raise on pathological input
                self.bad_count += 1
                continue
            for m in msgs:
                if m.get_type() == "BAD_DATA":
                    self.bad_count += 1
                    continue
                self.rx_count += 1
                out.append((m, addr))
        return out

    # -- send ----------------------------------------------------------------------------
    def pack(self, msg) -> bytes:
        buf = msg.pack(self.codec)
        self.codec.seq = (self.codec.seq + 1) % 256
        return buf

    def send(self, msg, now: float, addr: Optional[Addr] = None) -> None:
        """Send to one peer (a reply) or to all peers (telemetry)."""
        if self.faults.blackout(now):
            return
        dests = [addr] if addr is not None else list(self.peers.keys())
        if not dests:
            return
        buf = self.pack(msg)
        for d in dests:
            self.send_raw(buf, d, now)

    def send_raw(self, buf: bytes, dest: Addr, now: float) -> None:
        if self.faults.blackout(now) or self.faults.drop():
            return
        delay = self.faults.delay()
        if delay > 0.0:
            due = max(now + delay, self._last_due.get(dest, 0.0))
            self._last_due[dest] = due
            self._delayed.append((due, buf, dest))
            return
        self._sendto(buf, dest)

    def _sendto(self, buf: bytes, dest: Addr) -> None:
        try:
            self.sock.sendto(buf, dest)
            self.tx_count += 1
        except OSError:
            pass  # nobody listening yet, or buffer full: UDP drops, so do we

    def flush(self, now: float) -> None:
        if not self._delayed:
            return
        # Due times are not globally sorted (per destination only); scan the queue.
        keep = deque()
        while self._delayed:
            due, buf, dest = self._delayed.popleft()
            if due <= now:
                self._sendto(buf, dest)
            else:
                keep.append((due, buf, dest))
        self._delayed = keep

    def next_flush(self) -> float:
        return min((d for d, _, _ in self._delayed), default=float("inf"))

    def send_garbage(self, valid_frame: bytes, now: float) -> None:
        if self.faults.blackout(now):
            return
        for d in list(self.peers.keys()):
            self._sendto(self.faults.garbage_datagram(valid_frame), d)

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass
