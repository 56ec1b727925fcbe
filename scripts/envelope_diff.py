#!/usr/bin/env python3
"""Compare two `boxtrack envelope --json` outputs cell by cell.

Usage: scripts/envelope_diff.py BEFORE.json AFTER.json

Prints the summary of each (cells meeting every target, cells meeting each target), the
cells whose `misses` changed, and exits 1 if a cell that met every target before misses one
after, or if a cell that met a target before misses it after (a regression per metric).
Only the worst seed per cell is compared, as the envelope's targets are judged on it.
"""
import json
import sys


def load(path):
    with open(path) as f:
        d = json.load(f)
    return d, {c["name"]: c for c in d["cells"]}


def misses(cell):
    return set(cell.get("misses") or [])


def main(before_path, after_path):
    before, b = load(before_path)
    after, a = load(after_path)
    metrics = sorted(before["summary"]["meeting_by_metric"])
    print(f"{'':10} {'all':>4} " + " ".join(f"{m[:10]:>10}" for m in metrics))
    for label, d in (("before", before), ("after", after)):
        s = d["summary"]
        print(f"{label:10} {s['meeting_targets']:>4} " + " ".join(f"{s['meeting_by_metric'][m]:>10}" for m in metrics))
    regressed_all, regressed_metric, improved = [], [], []
    for name in sorted(b):
        if name not in a:
            print(f"missing after: {name}")
            continue
        mb, ma = misses(b[name]), misses(a[name])
        if mb == ma:
            continue
        lost, gained = ma - mb, mb - ma
        if not mb and ma:
            regressed_all.append(name)
        if lost:
            regressed_metric.append((name, sorted(lost)))
        if gained:
            improved.append((name, sorted(gained)))
    for name, ms in improved:
        wb, wa = b[name]["worst"], a[name]["worst"]
        print(f"now meets  {name:38} {','.join(ms):40} minR {wb['min_range']:.2f} -> {wa['min_range']:.2f}")
    for name, ms in regressed_metric:
        wb, wa = b[name]["worst"], a[name]["worst"]
        detail = " ".join(f"{m} {wb.get(m)!s:.6} -> {wa.get(m)!s:.6}" for m in ms)
        print(f"REGRESSED  {name:38} {detail}")
    for name in regressed_all:
        print(f"REGRESSED (met every target before) {name}")
    return 1 if regressed_metric else 0


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    sys.exit(main(sys.argv[1], sys.argv[2]))
