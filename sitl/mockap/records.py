"""Files the mock writes for tests: ground truth (CSV) and received commands (JSON lines).

Owns the formats:

* ``--truth FILE``: one row per 20 ms of the vehicle's true state,
  ``t_unix_s,t_boot_s,x_m,y_m,z_m,vx_mps,vy_mps,vz_mps,roll_rad,pitch_rad,yaw_rad,
  p_radps,q_radps,r_radps,mode,armed`` (local NED, body FRD rates, mode name, armed 0/1).
* ``--log-commands FILE``: one JSON object per received command, setpoint, mode or param
  message: ``{"t_boot_s", "t_unix_s", "link", "src": [sys, comp], "type", "fields",
  "mode" (mode when received), "result"}`` where result is e.g. "ACCEPTED",
  "UNSUPPORTED", "applied", "not applied (mode HOLD)", "rejected: ...", "ignored: ...".
  Events of the mock itself are logged the same way with ``"src": [sysid, 1]``, e.g.
  ``"type": "MODE_CHANGE"`` with fields ``from``, ``to``, ``source`` (command, pilot,
  failsafe, takeoff complete, ...) and ``"type": "ARMED"`` with ``armed``, ``reason``.
  NaN and infinities become null so every line is strict JSON. Lines are flushed at once,
  so a test can read the file while the mock runs.
"""

from __future__ import annotations

import json
import math

TRUTH_HEADER = ("t_unix_s,t_boot_s,x_m,y_m,z_m,vx_mps,vy_mps,vz_mps,roll_rad,pitch_rad,"
                "yaw_rad,p_radps,q_radps,r_radps,mode,armed")


def _clean(v):
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, bytes):
        return v.decode("ascii", "replace").rstrip("\x00")
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    return v


class TruthWriter:
    def __init__(self, path: str):
        self.f = open(path, "w", buffering=1)  # line buffered: readable while running
        self.f.write(TRUTH_HEADER + "\n")

    def write(self, t_unix, t_boot, s, mode: str, armed: bool) -> None:
        self.f.write(
            f"{t_unix:.6f},{t_boot:.4f},{s.x:.4f},{s.y:.4f},{s.z:.4f},{s.vx:.4f},{s.vy:.4f},"
            f"{s.vz:.4f},{s.roll:.5f},{s.pitch:.5f},{s.yaw:.5f},{s.p:.5f},{s.q:.5f},{s.r:.5f},"
            f"{mode},{1 if armed else 0}\n")

    def close(self) -> None:
        self.f.flush()
        self.f.close()


class CommandLog:
    def __init__(self, path: str):
        self.f = open(path, "w", buffering=1)  # line buffered

    def write(self, t_boot, t_unix, link: int, msg, mode: str, result: str) -> None:
        fields = {k: _clean(getattr(msg, k)) for k in msg.get_fieldnames()}
        rec = {"t_boot_s": round(t_boot, 6), "t_unix_s": round(t_unix, 6), "link": link,
               "src": [msg.get_srcSystem(), msg.get_srcComponent()], "type": msg.get_type(),
               "fields": fields, "mode": mode, "result": result}
        self.f.write(json.dumps(rec, allow_nan=False) + "\n")

    def event(self, t_boot, t_unix, src, kind: str, fields: dict, mode: str) -> None:
        rec = {"t_boot_s": round(t_boot, 6), "t_unix_s": round(t_unix, 6), "link": -1,
               "src": list(src), "type": kind, "fields": _clean(fields), "mode": mode,
               "result": "event"}
        self.f.write(json.dumps(rec, allow_nan=False) + "\n")

    def close(self) -> None:
        self.f.flush()
        self.f.close()
