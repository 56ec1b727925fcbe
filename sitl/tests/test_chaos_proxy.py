"""The chaos proxy on its own (sitl/chaos_proxy.py): a synthetic stream of numbered datagrams
through it, each way, and what arrives is compared with the configured rates and with the
proxy's own counters.

Rates are checked within 4 standard deviations of a binomial count (N = 3000: ±0.034 at
p = 0.3), so a correct proxy fails about once in 15 000 runs, and the seed is fixed anyway.
"""

from __future__ import annotations

import json
import random
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from chaos_proxy import ChaosProxy, Impairment, Profile, fate
from e2e import wait_until

PACKET = struct.Struct("<Id")  # sequence number, monotonic send time
SEND_PERIOD_S = 0.0004  # the stream's pacing (2.5 kHz), well inside the sockets' buffers
LATE_S = 0.03  # scheduling slack of the proxy's thread and the sink on a loaded machine
EDGE_S = 0.05  # how far from an outage's edge the sender may be when it stalls


class Sink:
    """A bound socket that records every datagram (seq, send time, receipt time) on a thread."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.got = []
        self.peer = None
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(2048)
            except socket.timeout:
                continue
            self.peer = addr
            if len(data) == PACKET.size:
                seq, t_sent = PACKET.unpack(data)
                self.got.append((seq, t_sent, time.monotonic()))

    def close(self):
        self._stop.set()
        self._t.join(1.0)
        self.sock.close()


def stream(sock: socket.socket, dest, n: int) -> None:
    for i in range(n):
        sock.sendto(PACKET.pack(i, time.monotonic()), dest)
        time.sleep(SEND_PERIOD_S)  # pacing the synthetic stream, not waiting for anything


def run_stream(profile: Profile, direction: str, n: int, seed: int = 7):
    """n datagrams through a proxy in `direction`; (what the far end got, the proxy's counters)."""
    server, client = Sink(), Sink()
    proxy = ChaosProxy(server.port, profile=Profile(), seed=seed).start()
    try:
        # The proxy learns the client, the server learns the proxy's back socket.
        client.sock.sendto(b"hello", ("127.0.0.1", proxy.port))
        wait_until(lambda: server.peer, 5.0, "the hello through the proxy")
        proxy.apply(profile)
        t0 = time.monotonic()
        if direction == "up":
            src, dest, sink = client.sock, ("127.0.0.1", proxy.port), server
        else:
            src, dest, sink = server.sock, server.peer, client
        stream(src, dest, n)
        target = 1 if direction == "up" else 0  # the hello went up
        wait_until(lambda: proxy.counters()[direction]["received"] == n + target and proxy.pending() == 0
                   and len(sink.got) == proxy.counters()[direction]["delivered"] - target, 10.0,
                   "every datagram judged and every copy received")
        return sink.got, proxy.counters()[direction], t0, proxy.outage_log
    finally:
        proxy.stop()
        server.close()
        client.close()


def inversions(seqs):
    """Datagrams that arrived after one sent later than them (the proxy's `out_of_order`)."""
    top, n = -1, 0
    for s in seqs:
        n += s < top
        top = max(top, s)
    return n


def within(observed: float, p: float, n: int, sigmas: float = 4.0) -> bool:
    return abs(observed - p) <= sigmas * (p * (1 - p) / n) ** 0.5 + 1e-9


@pytest.mark.parametrize("direction", ["up", "down"])
def test_calm_forwards_every_datagram_once_and_in_order(direction):
    got, c, _, _ = run_stream(Profile(), direction, 500)
    seqs = [s for s, _, _ in got]
    assert seqs == list(range(500))
    assert c["dropped_loss"] == c["dropped_outage"] == c["duplicated"] == c["out_of_order"] == 0, c


@pytest.mark.parametrize("direction", ["up", "down"])
def test_loss_duplication_and_reordering_at_the_configured_rates(direction):
    n = 3000
    imp = Impairment(loss=0.3, duplicate=0.1, reorder=0.1, reorder_hold_ms=20.0)
    got, c, _, _ = run_stream(Profile.symmetric(imp), direction, n)
    seqs = [s for s, _, _ in got]
    unique = set(seqs)
    assert within(1 - len(unique) / n, 0.3, n), 1 - len(unique) / n
    dups = len(seqs) - len(unique)
    assert within(dups / len(unique), 0.1, len(unique)), dups / len(unique)
    # Held back 20 ms at 2.5 kHz: later datagrams overtake each held one.
    assert within(c["held_back"] / len(unique), 0.1, len(unique)), c
    assert inversions(seqs) >= 0.5 * c["held_back"], (inversions(seqs), c)
    # The counters are what the far end saw.
    assert c["dropped_loss"] == n - len(unique), c
    assert c["duplicated"] == dups and c["out_of_order"] == inversions(seqs), c


@pytest.mark.parametrize("direction", ["up", "down"])
def test_jitter_spreads_delays_uniformly_up_to_its_bound(direction):
    got, c, _, _ = run_stream(Profile.symmetric(Impairment(jitter_ms=200.0)), direction, 1000)
    delays = sorted(t_rx - t_tx for _, t_tx, t_rx in got)
    assert len(delays) == 1000
    assert delays[0] >= 0.0 and delays[-1] <= 0.200 + EDGE_S, (delays[0], delays[-1])
    # Uniform on [0, 200 ms]: deciles at 20 and 180 ms, the mean at 100 ms.
    assert delays[100] <= 0.020 + LATE_S and delays[900] >= 0.180 - LATE_S, (delays[100], delays[900])
    assert abs(sum(delays) / len(delays) - 0.100) <= 0.010 + LATE_S / 2
    assert c["max_delay_ms"] <= 200.0 and c["out_of_order"] > 100, c  # 200 ms at 2.5 kHz reorders


@pytest.mark.parametrize("direction", ["up", "down"])
def test_an_outage_drops_exactly_its_window_both_ways(direction):
    start_s, dur_s = 0.3, 0.5
    got, c, t0, log = run_stream(Profile(outages=((start_s, dur_s),)), direction, 2500)
    assert len(log) == 1 and abs(log[0][1] - log[0][0] - dur_s) < 1e-6
    seen = {s for s, _, _ in got}
    sent_at = {s: t_tx - t0 for s, t_tx, _ in got}
    # The sink knows the send time only of what arrived; the stream is paced, so a lost
    # datagram's send time lies between its neighbours'.
    assert c["dropped_outage"] == 2500 - len(seen) and c["dropped_loss"] == 0, c
    assert all(not (start_s + LATE_S < t < start_s + dur_s - LATE_S) for t in sent_at.values()), \
        "a datagram sent inside the outage arrived"
    before = [s for s in seen if sent_at[s] < start_s - LATE_S]
    after = [s for s in seen if sent_at[s] > start_s + dur_s + LATE_S]
    assert before and after
    lost = set(range(2500)) - seen
    assert min(lost) > max(before) and max(lost) < min(after), "only the outage's datagrams are lost"
    # The gap is the outage, not longer: the datagrams on either side of it were sent at its
    # edges (give or take the sender's scheduling on a loaded machine; the count inside it
    # depends on that scheduling too, so it is not checked).
    last_before, first_after = sent_at[min(lost) - 1], sent_at[max(lost) + 1]
    assert abs(last_before - start_s) <= EDGE_S and abs(first_after - (start_s + dur_s)) <= EDGE_S, \
        (last_before, first_after)


def test_the_same_seed_gives_the_same_fates_and_another_seed_others():
    imp = Impairment(loss=0.3, duplicate=0.2, reorder=0.2, jitter_ms=200.0)

    def fates(seed):
        rng = random.Random(f"{seed}:up")
        return [fate(imp, rng) for _ in range(500)]

    assert fates(3) == fates(3)
    assert fates(3) != fates(4)


def test_the_same_seed_loses_the_same_datagrams_through_the_sockets():
    imp = Impairment(loss=0.3, duplicate=0.1)
    runs = [sorted(s for s, _, _ in run_stream(Profile.symmetric(imp), "up", 600, seed=11)[0]) for _ in range(2)]
    assert runs[0] == runs[1]
    assert len(set(runs[0])) < 600


def test_the_command_line_prints_ready_and_its_counters_on_sigint():
    server = Sink()
    proxy_py = Path(__file__).resolve().parent.parent / "chaos_proxy.py"
    p = subprocess.Popen([sys.executable, str(proxy_py), "--to", str(server.port), "--loss", "0.5", "--seed", "1"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready = p.stdout.readline().split()
        assert ready[0] == "READY", ready
        client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        stream(client, ("127.0.0.1", int(ready[1])), 200)
        wait_until(lambda: server.got, 5.0, "datagrams through the CLI proxy")
        client.close()
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()
        server.close()
    assert p.returncode == 0, err
    c = json.loads(out.strip().splitlines()[-1])
    assert c["up"]["received"] == 200 and c["up"]["dropped_loss"] + c["up"]["delivered"] == 200, c
    assert 50 <= c["up"]["dropped_loss"] <= 150, c


def test_the_command_line_rejects_a_probability_above_one():
    proxy_py = Path(__file__).resolve().parent.parent / "chaos_proxy.py"
    r = subprocess.run([sys.executable, str(proxy_py), "--to", "9", "--loss", "1.5"], capture_output=True, text=True)
    assert r.returncode == 2 and "loss" in r.stderr, r.stderr
