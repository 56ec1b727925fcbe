#!/usr/bin/env python3
"""Score a SITL flight: boxtrack's tlog against the ground truth, as `boxtrack sim` scores a run.

    tlog_metrics.py --tlog flight.tlog --target target_truth.csv --vehicle truth.csv [--pretty]

Inputs
* the tlog of ``boxtrack run`` (read with pymavlink): estimator records ``DEBUG_VECT``
  ``TGT_POS`` / ``TGT_VEL`` (``time_usec`` = the step's capture time, UNIX µs), detection
  records ``DET_TIME``, setpoints and HEARTBEATs sent (component 191), STATUSTEXTs, and the
  autopilot's LOCAL_POSITION_NED / ATTITUDE as received (docs/tlog.md);
* the target's truth from ``boxtrack fake-detector --truth`` (one row per camera frame, UNIX
  time, the detector's outcome) and its ``.json`` sidecar (settle time, desired distance);
* the vehicle's truth from the mock (``--truth``: 50 Hz, UNIX time, local NED, attitude).

Definitions (those of ``src/sim/metrics.rs``, on the fake detector's frames at or after
``settle_s`` of scenario time):
* ``pos_err_pct_mean`` / ``_p95``: ``100 |r_est - r| / |r_c - r|``, ``r`` the true target
  centre, ``r_c`` the camera position (the mock's vehicle truth interpolated at the frame's
  capture time, plus the rotated lever arm), ``r_est`` the newest estimate at or before the
  frame, moved on by its own velocity to the frame's time (the runtime's estimate between
  boxes is that prediction). An estimate older than ``MAX_ESTIMATE_AGE_S`` counts as none.
* ``vel_rmse``: horizontal velocity RMSE (m/s) over the same frames.
* ``in_fov_pct``: frames whose outcome is detected, occluded or dropout (the target could be
  seen); ``detected_pct``: frames with a box.
* ``dist_err_rms``: RMS of the true horizontal camera-target distance minus ``d_des_m``.

Detection → setpoint latency (``DetectionLatency``, ``Tlog.latencies``) is defined as
``boxtrack report`` defines it (src/report/mod.rs): for each frame with a selected box
followed by a setpoint before the next frame, the setpoint's record time minus the frame's
capture time, and minus the frame's record time (≈ the in-process latency).

Prints one JSON object. Also importable: ``read_tlog``, ``score``, ``TlogTail`` (the whole
records appended to a growing tlog, for a live reader such as soak.py).
"""

from __future__ import annotations

import argparse
import bisect
import csv
import json
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Tuple

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

OUR_COMPONENT = 191
SETPOINT_TYPES = ("SET_POSITION_TARGET_LOCAL_NED", "SET_ATTITUDE_TARGET")
AUTOPILOT_COMPONENT = 1
# Beyond this, the runtime's coast (1 s by default) is over and its estimate is reset.
MAX_ESTIMATE_AGE_S = 1.0


def _name(m) -> str:
    n = m.name
    if isinstance(n, (bytes, bytearray)):
        n = n.decode("ascii", "replace")
    return n.rstrip("\x00")


def _text(m) -> str:
    t = m.text
    if isinstance(t, (bytes, bytearray)):
        t = t.decode("utf-8", "replace")
    return t.rstrip("\x00")


@dataclass
class Tlog:
    """What a boxtrack tlog holds, by kind. Times are UNIX seconds: `t` of a record is its
    tlog timestamp (receipt / send time), estimates and detections carry their capture time."""
    path: str
    estimates: List[Tuple[float, Tuple[float, float, float], Tuple[float, float, float]]] = field(default_factory=list)
    detections: List[float] = field(default_factory=list)  # DET_TIME capture times
    boxes: List[float] = field(default_factory=list)  # DET_TIME capture times with a selected box
    empty_frames: List[float] = field(default_factory=list)  # DET_TIME capture times of frames with no box
    # DET_TIME capture times of frames with boxes of which none was offered to the estimator
    # (the selection gate left them all out, or the frame had no pose)
    unselected_frames: List[float] = field(default_factory=list)
    # (record t, code) of each TGT_FUSE: 0 predicted, 1 fused, 2 NIS-rejected, 3 initialised,
    # 4 reset, 5 step failed (docs/tlog.md)
    fusion: List[Tuple[float, int]] = field(default_factory=list)
    resets: List[float] = field(default_factory=list)  # TGT_RESET times (the runtime dropped the filter)
    statustexts: List[Tuple[float, str]] = field(default_factory=list)  # sent by boxtrack
    velocity_setpoints: List[Tuple[float, Tuple[float, float, float, float]]] = field(default_factory=list)
    attitude_setpoints: List[Tuple[float, Tuple[float, float, float, float]]] = field(default_factory=list)
    mode_commands: List[float] = field(default_factory=list)  # COMMAND_LONG DO_SET_MODE sent
    stream_requests: List[float] = field(default_factory=list)  # COMMAND_LONG SET_MESSAGE_INTERVAL sent
    heartbeats_out: List[float] = field(default_factory=list)
    heartbeats_in: List[Tuple[float, int]] = field(default_factory=list)  # (t, custom_mode)
    local_position: List[float] = field(default_factory=list)
    attitude: List[float] = field(default_factory=list)
    # (setpoint record t, capture → setpoint s, frame recorded → setpoint s): DetectionLatency
    latencies: List[Tuple[float, float, float]] = field(default_factory=list)
    bad_data: int = 0
    total: int = 0

    def rate_hz(self, kind: str, t0: Optional[float] = None, t1: Optional[float] = None) -> float:
        """Mean rate of the records of `kind` (an attribute holding times or (t, ...) tuples)
        over [t0, t1] (default: from the first to the last of them)."""
        ts = [x[0] if isinstance(x, tuple) else x for x in getattr(self, kind)]
        if t0 is not None:
            ts = [t for t in ts if t >= t0]
        if t1 is not None:
            ts = [t for t in ts if t <= t1]
        if len(ts) < 2:
            return 0.0
        span = (t1 if t1 is not None else ts[-1]) - (t0 if t0 is not None else ts[0])
        return (len(ts) - 1) / span if span > 0 else 0.0

    def statustext_times(self, substring: str) -> List[float]:
        s = substring.lower()
        return [t for t, text in self.statustexts if s in text.lower()]

    def setpoints(self) -> List[Tuple[float, Tuple[float, float, float, float]]]:
        return self.velocity_setpoints or self.attitude_setpoints


class DetectionLatency:
    """Pairs each of boxtrack's DET_TIME records with a selected box to the next setpoint it
    sent, if that comes before the next frame; feed it every message in tlog order."""

    def __init__(self):
        self.pending: Optional[Tuple[float, float]] = None  # (capture t, record t)
        self.samples: List[Tuple[float, float, float]] = []

    def feed(self, t: float, m) -> None:
        if m.get_srcComponent() != OUR_COMPONENT:
            return
        kind = m.get_type()
        if kind == "DEBUG_VECT" and _name(m) == "DET_TIME":
            self.pending = (m.time_usec * 1e-6, t) if m.z >= 0 else None
        elif kind in SETPOINT_TYPES and self.pending is not None:
            t_capture, t_record = self.pending
            self.pending = None
            self.samples.append((t, t - t_capture, t - t_record))


def read_tlog(path) -> Tlog:
    log = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    out = Tlog(path=str(path))
    latency = DetectionLatency()
    out.latencies = latency.samples
    while True:
        m = log.recv_msg()
        if m is None:
            break
        kind = m.get_type()
        if kind == "BAD_DATA":
            out.bad_data += 1
            continue
        out.total += 1
        t = m._timestamp
        latency.feed(t, m)
        comp = m.get_srcComponent()
        ours = comp == OUR_COMPONENT
        if kind == "DEBUG_VECT" and ours:
            name = _name(m)
            if name == "TGT_POS":
                out.estimates.append((m.time_usec * 1e-6, (m.x, m.y, m.z), (math.nan,) * 3))
            elif name == "TGT_VEL" and out.estimates and out.estimates[-1][0] == m.time_usec * 1e-6:
                te, p, _ = out.estimates[-1]
                out.estimates[-1] = (te, p, (m.x, m.y, m.z))
            elif name == "DET_TIME":
                out.detections.append(m.time_usec * 1e-6)
                if m.z >= 0:
                    out.boxes.append(m.time_usec * 1e-6)
                elif m.x == 0:
                    out.empty_frames.append(m.time_usec * 1e-6)
                else:
                    out.unselected_frames.append(m.time_usec * 1e-6)
            elif name == "TGT_RESET":
                out.resets.append(m.time_usec * 1e-6)
        elif kind == "NAMED_VALUE_INT" and ours and _name(m) == "TGT_FUSE":
            out.fusion.append((t, m.value))
        elif kind == "STATUSTEXT" and ours:
            out.statustexts.append((t, _text(m)))
        elif kind == "SET_POSITION_TARGET_LOCAL_NED" and ours:
            out.velocity_setpoints.append((t, (m.vx, m.vy, m.vz, m.yaw_rate)))
        elif kind == "SET_ATTITUDE_TARGET" and ours:
            out.attitude_setpoints.append((t, (m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate, m.thrust)))
        elif kind == "COMMAND_LONG" and ours and m.command == 176:
            out.mode_commands.append(t)
        elif kind == "COMMAND_LONG" and ours and m.command == 511:
            out.stream_requests.append(t)
        elif kind == "HEARTBEAT" and ours:
            out.heartbeats_out.append(t)
        elif kind == "HEARTBEAT" and comp == AUTOPILOT_COMPONENT:
            out.heartbeats_in.append((t, m.custom_mode))
        elif kind == "LOCAL_POSITION_NED" and comp == AUTOPILOT_COMPONENT:
            out.local_position.append(t)
        elif kind == "ATTITUDE" and comp == AUTOPILOT_COMPONENT:
            out.attitude.append(t)
    out.estimates.sort(key=lambda e: e[0])
    return out


def outside_envelope(setpoints, envelope: dict, tol: float = 1e-4) -> List[tuple]:
    """The velocity setpoints (t, (vn, ve, vd, yaw_rate)) that break `envelope`'s (the
    `[envelope]` table) speed, climb, descent or yaw-rate limit, or are not finite (`tol`:
    the wire's f32)."""
    def bad(sp):
        vn, ve, vd, yr = sp
        return (not all(math.isfinite(x) for x in sp)
                or math.hypot(vn, ve) > envelope["max_horizontal_speed_mps"] + tol
                or -vd > envelope["max_climb_speed_mps"] + tol
                or vd > envelope["max_descent_speed_mps"] + tol
                or abs(yr) > envelope["max_yaw_rate_radps"] + tol)
    return [(t, sp) for t, sp in setpoints if bad(sp)]


MSG_DEBUG_VECT, MSG_STATUSTEXT = 250, 253
MSG_SETPOINTS = (84, 82)  # SET_POSITION_TARGET_LOCAL_NED, SET_ATTITUDE_TARGET


class TlogTail:
    """Reads the whole records appended to a tlog since the last `read()` (the file may be
    growing: a partial record at its end waits for the next call). Only frames from
    `component` with an id in `msg_ids` are decoded (cheap on a long flight); every record's
    framing is checked, so `broken` says whether the file read whole to its end so far."""

    def __init__(self, path, msg_ids=(MSG_DEBUG_VECT, MSG_STATUSTEXT) + MSG_SETPOINTS,
                 component: int = OUR_COMPONENT):
        self.path = Path(path)
        self.offset = 0
        self.records = 0
        self.broken: Optional[str] = None  # where the framing failed, if it did
        self.msg_ids, self.component = set(msg_ids), component
        self.mav = mavutil.mavlink.MAVLink(None)

    def read(self) -> List[Tuple[float, object]]:
        """[(record time, message)] of the new wanted frames that decode (CRC-valid)."""
        try:
            with open(self.path, "rb") as f:
                f.seek(self.offset)
                data = f.read()
        except OSError:
            return []
        out, pos = [], 0
        while self.broken is None:
            n = self._record_len(data, pos)
            if n is None or pos + n > len(data):
                break
            self._decode(data[pos:pos + n], out)
            pos += n
            self.records += 1
        self.offset += pos
        return out

    def _record_len(self, data: bytes, pos: int) -> Optional[int]:
        if pos + 10 > len(data):
            return None
        magic, length = data[pos + 8], data[pos + 9]
        if magic == 0xFD:
            signed = pos + 11 <= len(data) and data[pos + 10] & 1
            return 8 + 12 + length + (13 if signed else 0)
        if magic == 0xFE:
            return 8 + 8 + length
        self.broken = f"no frame at byte {self.offset + pos}"
        return None

    def _decode(self, rec: bytes, out: list) -> None:
        frame = rec[8:]
        v2 = frame[0] == 0xFD
        comp = frame[6] if v2 else frame[4]
        msg_id = int.from_bytes(frame[7:10], "little") if v2 else frame[5]
        if comp != self.component or msg_id not in self.msg_ids:
            return
        try:
            m = self.mav.decode(bytearray(frame))
        except Exception:  # pymavlink raises its own MAVError, and others on bad lengths
            return
        t = int.from_bytes(rec[:8], "big") * 1e-6
        m._timestamp = t
        out.append((t, m))


def read_target_truth(path) -> Tuple[List[dict], dict]:
    with open(path) as f:
        rows = list(csv.DictReader(f))
    meta_path = Path(str(path) + ".json")
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    return rows, meta


class VehicleTruth:
    """The mock's truth CSV, interpolated linearly in UNIX time."""

    def __init__(self, path):
        with open(path) as f:
            rows = list(csv.DictReader(f))
        self.t = [float(r["t_unix_s"]) for r in rows]
        self.rows = rows

    def at(self, t: float) -> Optional[dict]:
        i = bisect.bisect_left(self.t, t)
        if i == 0 or i >= len(self.t):
            return None
        t0, t1 = self.t[i - 1], self.t[i]
        a = (t - t0) / (t1 - t0) if t1 > t0 else 0.0
        r0, r1 = self.rows[i - 1], self.rows[i]
        out = {}
        for k in ("x_m", "y_m", "z_m", "roll_rad", "pitch_rad"):
            out[k] = float(r0[k]) + a * (float(r1[k]) - float(r0[k]))
        y0, y1 = float(r0["yaw_rad"]), float(r1["yaw_rad"])
        dy = math.atan2(math.sin(y1 - y0), math.cos(y1 - y0))
        out["yaw_rad"] = y0 + a * dy
        return out


def _rot_nb(roll, pitch, yaw):
    cr, sr, cp, sp, cy, sy = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    return ((cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
            (sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
            (-sp, cp * sr, cp * cr))


def camera_position(v: dict, lever_b_m) -> Tuple[float, float, float]:
    R = _rot_nb(v["roll_rad"], v["pitch_rad"], v["yaw_rad"])
    lv = [sum(R[i][j] * lever_b_m[j] for j in range(3)) for i in range(3)]
    return (v["x_m"] + lv[0], v["y_m"] + lv[1], v["z_m"] + lv[2])


def estimate_at(estimates, times, t: float):
    """The newest estimate at or before t, predicted to t by its velocity; None if too old."""
    i = bisect.bisect_right(times, t) - 1
    if i < 0:
        return None
    te, p, v = estimates[i]
    age = t - te
    if age > MAX_ESTIMATE_AGE_S or any(math.isnan(x) for x in v):
        return None
    return tuple(p[k] + v[k] * age for k in range(3)), v


def _mean(xs):
    return sum(xs) / len(xs) if xs else math.nan


def _p95(xs):
    if not xs:
        return math.nan
    s = sorted(xs)
    return s[max(1, math.ceil(0.95 * len(s))) - 1]


def _round(x, n=3):
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else round(x, n)


def position_error_pct(p_est, truth, rc) -> float:
    """``pos_err_pct``'s definition: 100 |r_est - r| / |r_c - r| (estimate, truth, camera)."""
    return 100.0 * math.dist(p_est, truth) / max(math.dist(truth, rc), 1e-9)


@dataclass
class FrameError:
    """One fake-detector frame scored as ``score`` scores it (every frame, settled or not)."""
    t_unix_s: float  # capture time
    t_s: float  # scenario time
    outcome: str
    pos_err_pct: Optional[float]  # None: no estimate (none yet, or older than MAX_ESTIMATE_AGE_S)
    range_m: Optional[float]  # camera–target distance; None without vehicle truth
    off_axis_m: Optional[float]  # the target centre's horizontal distance from the camera's axis (+ right)


def frame_errors(tlog: Tlog, target_rows: List[dict], meta: dict, vehicle: VehicleTruth) -> List[FrameError]:
    """Per frame: the position error of the target estimate in % of range (``pos_err_pct``'s
    definition: the newest estimate at or before the frame, moved on by its velocity), the
    range, and how far the target is off the camera's axis (horizontally, in the vehicle's
    yaw: the pixel error an operator sees, in metres). Frames without vehicle truth have
    None in all three."""
    lever = meta.get("lever_b_m", [0.0, 0.0, 0.0])
    times = [e[0] for e in tlog.estimates]
    out = []
    for r in target_rows:
        t = float(r["t_unix_s"])
        truth = (float(r["n_m"]), float(r["e_m"]), float(r["d_m"]))
        v = vehicle.at(t)
        err = rng = off = None
        if v is not None:
            rc = camera_position(v, lever)
            rng = math.dist(truth, rc)
            dn, de = truth[0] - rc[0], truth[1] - rc[1]
            off = -math.sin(v["yaw_rad"]) * dn + math.cos(v["yaw_rad"]) * de
            est = estimate_at(tlog.estimates, times, t)
            if est is not None:
                err = position_error_pct(est[0], truth, rc)
        out.append(FrameError(t, float(r["t_s"]), r["outcome"], err, rng, off))
    return out


def score(tlog: Tlog, target_rows: List[dict], meta: dict, vehicle: VehicleTruth) -> dict:
    settle = float(meta.get("settle_s", 5.0))
    d_des = float(meta.get("d_des_m", math.nan))
    lever = meta.get("lever_b_m", [0.0, 0.0, 0.0])
    times = [e[0] for e in tlog.estimates]
    pos_err, vel_err2, dist_err2 = [], [], []
    counted = in_fov = detected = no_estimate = no_vehicle = 0
    for r in target_rows:
        if float(r["t_s"]) < settle:
            continue
        counted += 1
        outcome = r["outcome"]
        in_fov += outcome in ("detected", "occluded", "dropout", "missed")
        detected += outcome == "detected"
        t = float(r["t_unix_s"])
        truth = (float(r["n_m"]), float(r["e_m"]), float(r["d_m"]))
        vt = (float(r["vn_mps"]), float(r["ve_mps"]))
        v = vehicle.at(t)
        if v is None:
            no_vehicle += 1
            continue
        rc = camera_position(v, lever)
        dist_err2.append((math.hypot(truth[0] - rc[0], truth[1] - rc[1]) - d_des) ** 2)
        est = estimate_at(tlog.estimates, times, t)
        if est is None:
            no_estimate += 1
            continue
        p, ve = est
        pos_err.append(position_error_pct(p, truth, rc))
        vel_err2.append((ve[0] - vt[0]) ** 2 + (ve[1] - vt[1]) ** 2)
    pct = (lambda n: 100.0 * n / counted) if counted else (lambda n: math.nan)
    first = float(target_rows[0]["t_unix_s"]) if target_rows else None
    last = float(target_rows[-1]["t_unix_s"]) if target_rows else None
    return {
        "pos_err_pct_mean": _round(_mean(pos_err)),
        "pos_err_pct_p95": _round(_p95(pos_err)),
        "vel_rmse": _round(math.sqrt(_mean(vel_err2)) if vel_err2 else math.nan),
        "in_fov_pct": _round(pct(in_fov), 2),
        "detected_pct": _round(pct(detected), 2),
        "no_estimate_pct": _round(pct(no_estimate), 2),
        "dist_err_rms": _round(math.sqrt(_mean(dist_err2)) if dist_err2 else math.nan),
        "frames": counted,
        "frames_without_vehicle_truth": no_vehicle,
        "rates_hz": {
            "heartbeat_out": _round(tlog.rate_hz("heartbeats_out", first, last), 2),
            "heartbeat_in": _round(tlog.rate_hz("heartbeats_in", first, last), 2),
            "setpoints": _round(len([1 for t, _ in tlog.setpoints() if first <= t <= last]) / (last - first), 2)
            if first is not None and last > first else None,
            "detections": _round(tlog.rate_hz("detections", first, last), 2),
            "estimates": _round(tlog.rate_hz("estimates", first, last), 2),
            "local_position_ned": _round(tlog.rate_hz("local_position", first, last), 2),
            "attitude": _round(tlog.rate_hz("attitude", first, last), 2),
        },
        "tlog": tlog.path,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tlog", required=True)
    p.add_argument("--target", required=True, help="fake-detector --truth CSV (its .json beside it)")
    p.add_argument("--vehicle", required=True, help="mock --truth CSV")
    p.add_argument("--pretty", action="store_true")
    a = p.parse_args(argv)
    rows, meta = read_target_truth(a.target)
    out = score(read_tlog(a.tlog), rows, meta, VehicleTruth(a.vehicle))
    print(json.dumps(out, indent=2 if a.pretty else None))
    return 0


if __name__ == "__main__":
    sys.exit(main())
