#!/usr/bin/env python3
"""Times filterpy on the same model and stream as `boxtrack bench --json`, in the same run,
and prints both medians and the ratio.

Usage: filterpy_compare.py [--steps N] [--py-steps M] [--runs R]
  BOXTRACK_BIN: the boxtrack binary (default: target/release/boxtrack, built if missing).

Each run: `boxtrack bench --json --steps N --write-trace T` times the Rust step (predict +
full update + adaptive Q, N = 150; the default configuration, and the paper's filter exactly,
`EstimatorConfig::paper()`, which is what filterpy can replay) and writes the trace of the
paper-filter run; then filterpy
(tests/golden/filterpy_ukf.py's Replay: UnscentedKalmanFilter + MerweScaledSigmaPoints on
the paper's flat model with the same adaptive Q) replays the first M steps, timing
predict + update + the adaptive-Q bookkeeping of each. filterpy has no NIS gate, so the
gate's extra unscented transform is left out of its time (timed separately as "with gate").
"""
import argparse
import importlib.util
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def load_replay():
    spec = importlib.util.spec_from_file_location("filterpy_ukf", ROOT / "tests/golden/filterpy_ukf.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def boxtrack_bin():
    b = os.environ.get("BOXTRACK_BIN")
    if b:
        return b
    path = ROOT / "target/release/boxtrack"
    if not path.exists():
        subprocess.run(["cargo", "build", "--release"], cwd=ROOT, check=True)
    return str(path)


def time_filterpy(mod, trace, steps, gate):
    rec, all_steps = mod.read_trace(trace)
    r = mod.Replay(rec, gate=gate)
    ns = []
    for s in all_steps[:steps]:
        t0 = time.perf_counter_ns()
        r.step(s)
        ns.append(time.perf_counter_ns() - t0)
    return statistics.median(ns)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=20000, help="Rust timed steps")
    ap.add_argument("--py-steps", type=int, default=3000, help="filterpy timed steps")
    ap.add_argument("--runs", type=int, default=3)
    a = ap.parse_args()
    mod = load_replay()
    exe = boxtrack_bin()
    rows = []
    with tempfile.TemporaryDirectory() as d:
        trace = os.path.join(d, "trace.txt")
        for run in range(a.runs):
            out = subprocess.run([exe, "bench", "--json", "--steps", str(a.steps), "--write-trace", trace],
                                 check=True, capture_output=True, text=True).stdout
            rust = json.loads(out)
            py = time_filterpy(mod, trace, a.py_steps, gate=False)
            py_gate = time_filterpy(mod, trace, a.py_steps, gate=True)
            paper = rust["step_ns_median_paper"]
            rows.append((rust["step_ns_median"], rust["step_ns_median_n1500"], rust["step_ns_median_constant_q"], py, py_gate, paper))
            print(f"run {run + 1}: rust median {rust['step_ns_median']} ns (N=1500 {rust['step_ns_median_n1500']} ns, "
                  f"constant Q {rust['step_ns_median_constant_q']} ns, p99 {rust['step_ns_p99']} ns; paper's filter {paper} ns); "
                  f"filterpy median {py / 1000:.1f} µs (with gate {py_gate / 1000:.1f} µs); "
                  f"ratio {py / paper:.0f}x (paper's filter), {py / rust['step_ns_median']:.0f}x (default)")
    med = [statistics.median(c) for c in zip(*rows)]
    print(f"median over {a.runs} runs: rust {med[0]:.0f} ns (paper's filter {med[5]:.0f} ns), filterpy {med[3] / 1000:.1f} µs, "
          f"filterpy / rust = {med[3] / med[5]:.0f}x on the same filter ({med[3] / med[0]:.0f}x against the default); "
          f"N=1500 / N=150 = {med[1] / med[0]:.3f}; constant Q {med[2]:.0f} ns")


if __name__ == "__main__":
    sys.exit(main())
