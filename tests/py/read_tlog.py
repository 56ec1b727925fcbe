#!/usr/bin/env python3
"""Reads a .tlog with pymavlink and prints what it holds, as JSON, for boxtrack's tests.

usage: read_tlog.py PATH

Output: {"total": N, "bad_data": B, "types": {TYPE: n}, "sources": {"TYPE@SYS:COMP": n},
         "named": {"DEBUG_VECT:DET_TIME": n, ...}, "first_time_s": t0, "last_time_s": t1,
         "mavlogdump": {"available": bool, "messages": n}}

`types` counts every decoded message by type, `sources` by type and sender (system and
component id); `named` counts DEBUG_VECT / NAMED_VALUE_FLOAT / NAMED_VALUE_INT by their
`name`. If pymavlink's `mavlogdump.py` sits next to this interpreter (a venv's bin/), it is
run too and its message lines counted. Exits 2 if pymavlink is missing.
"""
import json
import os
import subprocess
import sys
from collections import Counter

# MAVLink 2 frames need pymavlink's v2.0 dialects.
os.environ.setdefault("MAVLINK20", "1")

try:
    from pymavlink import mavutil
except ImportError:
    print("pymavlink is not installed for %s (pip install pymavlink)" % sys.executable, file=sys.stderr)
    sys.exit(2)

NAMED = ("DEBUG_VECT", "NAMED_VALUE_FLOAT", "NAMED_VALUE_INT")


def read(path):
    log = mavutil.mavlink_connection(path, dialect="ardupilotmega")
    types, sources, named = Counter(), Counter(), Counter()
    bad, first, last = 0, None, None
    while True:
        msg = log.recv_msg()
        if msg is None:
            break
        kind = msg.get_type()
        if kind == "BAD_DATA":
            bad += 1
            continue
        types[kind] += 1
        sources["%s@%d:%d" % (kind, msg.get_srcSystem(), msg.get_srcComponent())] += 1
        if kind in NAMED:
            name = msg.name if isinstance(msg.name, str) else msg.name.decode("ascii", "replace")
            named["%s:%s" % (kind, name.rstrip("\x00"))] += 1
        t = getattr(msg, "_timestamp", None)
        if t is not None:
            first = t if first is None else first
            last = t
    return {"total": sum(types.values()), "bad_data": bad, "types": dict(types), "sources": dict(sources),
            "named": dict(named),
            "first_time_s": first, "last_time_s": last}


def mavlogdump(path):
    tool = os.path.join(os.path.dirname(sys.executable), "mavlogdump.py")
    if not os.path.exists(tool):
        return {"available": False, "messages": 0}
    out = subprocess.run([sys.executable, tool, "--no-bad-data", "--dialect", "ardupilotmega", path],
                         capture_output=True, text=True, env=dict(os.environ), check=True).stdout
    # One line per message: "2026-12-13 01:02:03.45: HEARTBEAT {...}".
    lines = [l for l in out.splitlines() if ": " in l and "{" in l]
    return {"available": True, "messages": len(lines)}


def main():
    if len(sys.argv) != 2:
        print(__doc__, file=sys.stderr)
        sys.exit(1)
    report = read(sys.argv[1])
    report["mavlogdump"] = mavlogdump(sys.argv[1])
    print(json.dumps(report, sort_keys=True))


if __name__ == "__main__":
    main()
