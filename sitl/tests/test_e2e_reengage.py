"""The operator's override and re-engagement, end to end (issue 9, "Show it"): the paper's
car, the vehicle tracking it from the air (mock --start-airborne, fake detector); at SETTLE_S
of the scenario the operator (a ground station on its own link) takes over (POSCTL / LOITER:
the vehicle holds position), the car drives on for HOLD_S, and the operator re-engages
(OFFBOARD / LOITER→GUIDED, `Flight.reselect`), with the car ≥ OFF_AXIS_M off the camera's axis
and still in view (checked from the truth).
What must hold, in both flavours:

* the position error of the target estimate is under ERR_PCT % of range within RECOVER_S of
  the re-engagement and stays under it to the end of the window (WINDOW_S);
* the estimator is not re-initialised after the re-engagement (no TGT_FUSE 3 "initialised"
  or 4 "reset", no TGT_RESET, no "target lost");
* no velocity setpoint boxtrack sent during the whole flight is outside the flown config's
  `[envelope]` (speeds and yaw rate), in the tlog and as received by the mock.

Each run prints one `REENGAGE {json}` line (run pytest with `-s` to see it): the time back
under ERR_PCT, the error at re-engagement, the largest setpoint speed in the SPEED_WINDOW_S
after it, and the boxes left out (by the selection gate, and by the NIS gate) in WINDOW_S.

The error is `tlog_metrics.frame_errors` on every frame of the fake detector (50 Hz, capture
time): 100 |r_est - r| / |r_c - r|, r the true target centre, r_c the camera (mock truth at the
capture time), r_est the newest estimate at or before the frame moved on by its velocity
(`pos_err_pct`'s definition in `boxtrack sim` and demo.py); a frame with no estimate counts
as over. "Back under" is the capture time of the first frame after the re-engagement from
which every frame to the end of the window is under ERR_PCT; the re-engagement is the tlog's
"re-engaged by operator" STATUSTEXT (when boxtrack saw the operator's heartbeat).
"""

from __future__ import annotations

import json
import math
import signal
import time
from pathlib import Path

import pytest

from e2e import (COMMANDABLE, FLAVOURS, PILOT_MODE, airborne_flight, setpoints_from_boxtrack, tlog_metrics,
                 wait_until)
from harness import AP_LOITER

SCENARIO = "paper"
SETTLE_S = 10.0  # scenario time of the override: tracking settled (5 s), the car at 2 m/s, turning
# How long the vehicle holds (mock time after the mode change) before the operator
# re-selects; with the re-selection's ~0.1-0.2 s (a heartbeat), the car is then 2.5-3.5 m off the
# camera's axis at 7-8 m range: well off centre, still whole in the image.
HOLD_S = 1.8
OFF_AXIS_M = 2.0  # the premise, checked from the truth at the re-engagement
WINDOW_S = 10.0  # flown and judged after the re-engagement
RECOVER_S = 3.0
ERR_PCT = 2.0
SPEED_WINDOW_S = 5.0
DETECTOR_S = 60.0  # longer than the flight: boxtrack is stopped first
PX4_POSCTL_MAIN = 3
FUSE_INITIALISED, FUSE_RESET, FUSE_REJECTED_NIS = 3, 4, 2


def last_line(path: Path) -> str | None:
    try:
        with open(path, "rb") as f:
            f.seek(0, 2)
            f.seek(max(f.tell() - 4096, 0))
            lines = f.read().decode().splitlines()
    except OSError:
        return None
    # The last line may still be being written: the last one with every column.
    return next((l for l in reversed(lines) if l.count(",") >= 16), None)


def latest_frame_time(f) -> tuple[float, float] | None:
    """(UNIX, scenario) time of the fake detector's newest truth row on disk. Its file is
    block-buffered (up to ~1 s behind): good for "at least this much was flown", not for
    timing an action."""
    line = last_line(f.target_truth)
    if line is None or line.startswith("t_unix_s"):
        return None
    t_unix, t_s = line.split(",")[:2]
    return float(t_unix), float(t_s)


def mock_clock_past(f, t_unix: float) -> bool:
    """The mock's truth (line-buffered, 50 Hz) has reached `t_unix`."""
    rows = f.mock.truth_rows()
    return bool(rows) and float(rows[-1]["t_unix_s"]) >= t_unix


def alive(f, predicate):
    def check():
        assert f.boxtrack.alive(), f"boxtrack exited ({f.boxtrack.p.returncode}): {f.boxtrack.lines['err'][-5:]}"
        return predicate()
    return check


def drain(op) -> None:
    """Reads what the operator's link has received (a ground station keeps its telemetry
    read): otherwise the backlog makes the next command's ack miss its 0.75-s wait, and the
    re-selection is retried that much later."""
    for _ in range(10000):
        if op.conn.recv_match(blocking=False) is None:
            return


def take_over(f) -> None:
    """The operator switches to the flavour's position-holding mode (not boxtrack's)."""
    op = f.operator()
    result = op.set_mode_px4(PX4_POSCTL_MAIN) if f.autopilot == "px4" else op.set_mode_ap(AP_LOITER)
    assert result == 0, f"the operator's switch to {PILOT_MODE[f.autopilot]} was refused ({result})"


def fly_override_and_reengage(tmp_path, flavour: str):
    """The flight; returns (flight, tlog, mock commands, frames, effective envelope)."""
    with airborne_flight(tmp_path, flavour, scenario=SCENARIO, detector_s=DETECTOR_S) as f:
        f.boxtrack.wait_line(r"boxtrack: tracking", 10.0)
        wait_until(alive(f, lambda: (t := latest_frame_time(f)) and t[1] >= SETTLE_S), SETTLE_S + 20.0,
                   f"{SETTLE_S:.0f} s of the scenario tracked")
        take_over(f)
        change = wait_until(alive(f, lambda: [r for r in f.mock.events("MODE_CHANGE")
                                              if r["fields"]["to"] == PILOT_MODE[flavour]]), 5.0,
                            f"the mock in {PILOT_MODE[flavour]}")[0]
        f.boxtrack.wait_line(r"pilot override", 5.0)
        # The vehicle holds while the car drives on (the test checks afterwards how far off
        # the axis it got; the fake detector's truth is written too late to time this on).
        wait_until(alive(f, lambda: drain(f.operator()) or mock_clock_past(f, change["t_unix_s"] + HOLD_S)),
                   HOLD_S + 5.0,
                   f"{HOLD_S} s of mock time in {PILOT_MODE[flavour]}")
        t_reselect = time.time()
        # Loopback, nothing lost: each mode held for one heartbeat is enough (the operator
        # tries again if boxtrack did not see it).
        f.reselect_until(r"re-engaged by operator", heartbeats_each=1)
        wait_until(alive(f, lambda: (t := latest_frame_time(f)) and t[0] >= t_reselect + WINDOW_S + 1.0),
                   WINDOW_S + 20.0, f"{WINDOW_S:.0f} s of frames after the re-engagement")
        f.boxtrack.signal(signal.SIGINT)
        assert f.boxtrack.wait_exit(15.0) == 0, f.boxtrack.lines["err"][-10:]
        f.detector.stop()
        envelope = f.effective_config()["envelope"]
        commands = f.mock.commands()
        tlog = tlog_metrics.read_tlog(f.tlog)
        rows, meta = tlog_metrics.read_target_truth(f.target_truth)
        frames = tlog_metrics.frame_errors(tlog, rows, meta, tlog_metrics.VehicleTruth(f.mock.truth))
    return f, tlog, commands, frames, envelope


def back_under(frames, t0: float, t1: float, limit: float):
    """The capture time of the first frame in [t0, t1] from which every frame to t1 has an
    estimate with an error under `limit` (None if the last one is not under)."""
    ok_from = None
    for fr in frames:
        if not t0 <= fr.t_unix_s <= t1:
            continue
        good = fr.pos_err_pct is not None and fr.pos_err_pct < limit
        if not good:
            ok_from = None
        elif ok_from is None:
            ok_from = fr.t_unix_s
    return ok_from


def in_window(ts, t0: float, t1: float):
    return [t for t in ts if t0 <= t <= t1]


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_reengagement_after_an_override_tracks_again_without_reinitialising(flavour, tmp_path):
    t_start = time.monotonic()
    f, tlog, commands, frames, envelope = fly_override_and_reengage(tmp_path, flavour)
    wall_s = time.monotonic() - t_start
    assert tlog.bad_data == 0, tlog.bad_data
    overrides = tlog.statustext_times("pilot override")
    reengaged = tlog.statustext_times("re-engaged by operator")
    assert len(overrides) == 1 and len(reengaged) == 1, tlog.statustexts
    t_ovr, t_re = overrides[0], reengaged[0]
    t_end = t_re + WINDOW_S
    window = [fr for fr in frames if t_re <= fr.t_unix_s <= t_end]
    assert window and window[-1].t_unix_s >= t_end - 0.1, "the frames do not cover the window"
    at_re = window[0]

    # The figures (printed before the asserts, so a failing run reports them too).
    ok_from = back_under(frames, t_re, t_end, ERR_PCT)
    speeds = [(t, math.hypot(sp[0], sp[1])) for t, sp in tlog.velocity_setpoints if t_re <= t <= t_re + SPEED_WINDOW_S]
    with_boxes = in_window(tlog.boxes, t_re, t_end) + in_window(tlog.unselected_frames, t_re, t_end)
    unselected = in_window(tlog.unselected_frames, t_re, t_end)
    fusion_after = [(t, c) for t, c in tlog.fusion if t >= t_re]
    reinit_after = [(t - t_re, c) for t, c in fusion_after if c in (FUSE_INITIALISED, FUSE_RESET)]
    reinit_during_override = [(t - t_ovr, c) for t, c in tlog.fusion
                              if t_ovr <= t < t_re and c in (FUSE_INITIALISED, FUSE_RESET)]
    resets_after = in_window(tlog.resets, t_re, math.inf)
    lost_after = [t for t in tlog.statustext_times("target lost") if t >= t_re]
    errs = [fr.pos_err_pct for fr in window]
    figures = {
        "flavour": flavour,
        "override_at_scenario_s": round(next(fr.t_s for fr in frames if fr.t_unix_s >= t_ovr), 2),
        "held_s": round(t_re - t_ovr, 2),
        "off_axis_at_reengagement_m": round(at_re.off_axis_m, 2),
        "range_at_reengagement_m": round(at_re.range_m, 2),
        "err_pct_at_reengagement": None if at_re.pos_err_pct is None else round(at_re.pos_err_pct, 3),
        "err_pct_max_in_window": None if None in errs else round(max(errs), 3),
        "err_pct_mean_in_window": None if None in errs else round(sum(errs) / len(errs), 3),
        "time_to_under_2pct_s": None if ok_from is None else round(max(ok_from - t_re, 0.0), 3),
        "max_setpoint_speed_5s_mps": round(max(s for _, s in speeds), 3) if speeds else None,
        "max_setpoint_speed_at_s": round(max(speeds, key=lambda x: x[1])[0] - t_re, 2) if speeds else None,
        "frames_with_boxes_10s": len(with_boxes),
        "not_selected_10s": len(unselected),
        "not_selected_pct_10s": round(100.0 * len(unselected) / max(len(with_boxes), 1), 2),
        "nis_rejected_10s": sum(1 for t, c in fusion_after if t <= t_end and c == FUSE_REJECTED_NIS),
        "reinit_after": len(reinit_after) + len(resets_after),
        "reinit_during_override": len(reinit_during_override),
        "envelope_max_horizontal_speed_mps": envelope["max_horizontal_speed_mps"],
        "wall_s": round(wall_s, 1),
    }
    print("REENGAGE " + json.dumps(figures))
    (tmp_path / "reengage.json").write_text(json.dumps(figures, indent=2) + "\n")

    # The premise: the vehicle held while the car drove on, and was flown again afterwards.
    assert abs(at_re.off_axis_m) >= OFF_AXIS_M and at_re.outcome in ("detected", "dropout"), figures
    moving_after = [r for r in setpoints_from_boxtrack(commands)
                    if r["t_unix_s"] > t_re and r["result"] == "applied"
                    and any(r["fields"][k] != 0.0 for k in ("vx", "vy", "vz", "yaw_rate"))]
    assert len(moving_after) >= 0.8 * 50 * WINDOW_S, f"{len(moving_after)} tracking setpoints applied in {COMMANDABLE[flavour]}"

    # Tracking error back under ERR_PCT within RECOVER_S, and staying there.
    assert ok_from is not None and ok_from - t_re <= RECOVER_S, (
        f"error not under {ERR_PCT} % from {RECOVER_S} s after re-engagement on: "
        f"{[(round(fr.t_unix_s - t_re, 2), fr.pos_err_pct and round(fr.pos_err_pct, 2)) for fr in window if fr.pos_err_pct is None or fr.pos_err_pct >= ERR_PCT][:12]}; {figures}")

    # No re-initialisation after the re-engagement.
    assert not reinit_after and not resets_after and not lost_after, (reinit_after, resets_after, lost_after, figures)

    # No setpoint outside the envelope, at any time: as sent (tlog) and as received (mock).
    assert tlog.velocity_setpoints and not tlog.attitude_setpoints
    bad = tlog_metrics.outside_envelope(tlog.velocity_setpoints, envelope)
    assert not bad, f"{len(bad)} setpoints outside the envelope, e.g. {bad[:3]}"
    received = [(r["t_unix_s"], tuple(r["fields"][k] for k in ("vx", "vy", "vz", "yaw_rate")))
                for r in setpoints_from_boxtrack(commands) if r["type"] == "SET_POSITION_TARGET_LOCAL_NED"]
    assert len(received) >= 0.8 * len(tlog.velocity_setpoints), (len(received), len(tlog.velocity_setpoints))
    bad = tlog_metrics.outside_envelope(received, envelope)
    assert not bad, f"{len(bad)} setpoints received outside the envelope, e.g. {bad[:3]}"
