"""End to end, closed loop: mock autopilot + fly.py (MAVSDK) + boxtrack run + fake detector.

One 60-s flight of the paper's scenario per autopilot flavour (a module-scoped fixture) is
shared by the tracking, tlog and detection-loss assertions: the fake detector plays 60 s of
the scenario and then stops, which is a detection loss that boxtrack must ride out (coast,
then hold) until fly.py lands. boxtrack runs with `lost_action = "hold"` there, so the hold
lasts until the landing. Body-rate mode flies a short flight of its own.
"""

from __future__ import annotations

import math

import pytest

from e2e import COMMANDABLE, FLAVOURS, boxtrack_bin, demo, setpoints_from_boxtrack, tlog_metrics

DURATION_S = 60.0
HOLD_AFTER_LOSS_S = 14.0  # fly.py lands this long (about) after the detector stops
COAST_S = 4.5  # configs/sitl.toml: the runtime default


class FlightResult:
    def __init__(self, flight: demo.Flight, metrics: dict):
        self.flight = flight
        self.metrics = metrics
        self.tlog = tlog_metrics.read_tlog(flight.tlog)
        self.commands = flight.mock.commands()
        self.target_rows, self.meta = tlog_metrics.read_target_truth(flight.target_truth)


@pytest.fixture(scope="module", params=FLAVOURS)
def long_flight(request, tmp_path_factory):
    flavour = request.param
    f = demo.Flight(tmp_path_factory.mktemp(f"flight-{flavour}"), flavour, "paper", "velocity", boxtrack_bin(),
                    run_overrides={"runtime": {"lost_action": "hold"}})
    try:
        metrics = demo.fly_scenario(f, DURATION_S, land_after_s=HOLD_AFTER_LOSS_S)
        yield FlightResult(f, metrics)
    finally:
        f.stop()


def test_the_flight_completes(long_flight):
    m = long_flight.metrics
    assert m["fly_exit"] == 0, m["fly"]
    assert m["fly"]["landed"] and m["fly"]["engaged"], m["fly"]
    # The scenario was played whole, at the camera rate.
    assert m["frames"] >= 0.95 * (DURATION_S - long_flight.meta["settle_s"]) * long_flight.meta["camera_hz"], m


def test_closed_loop_keeps_the_target_in_view_and_estimates_it(long_flight):
    m = long_flight.metrics
    assert m["in_fov_pct"] >= 95.0, m
    assert m["pos_err_pct_mean"] <= 8.0, m
    assert m["no_estimate_pct"] <= 1.0, m
    assert m["frames_without_vehicle_truth"] == 0, m


def test_tlog_holds_every_stream_at_its_rate(long_flight):
    t = long_flight.tlog
    r = long_flight.metrics["rates_hz"]
    assert t.total > 10_000 and t.bad_data == 0, (t.total, t.bad_data)
    assert 0.9 <= r["heartbeat_out"] <= 1.1, r  # ours, 1 Hz
    hb_in = long_flight.flight.hb_rate
    assert 0.9 * hb_in <= r["heartbeat_in"] <= 1.1 * hb_in, r  # the mock's --hb-rate
    assert 45.0 <= r["setpoints"] <= 55.0, r  # the 50 Hz control rate
    assert 48.0 <= r["detections"] <= 51.0, r  # one DET_TIME per camera frame (50 Hz)
    # One estimate record per box the runtime selected (and so stepped the filter with), and
    # most frames give one: the detector drops 5%, the selection's NIS gate some more.
    # One estimate per frame that reached the estimator: each frame with a selected box, and
    # each frame that saw nothing (the filter steps on the camera position alone).
    # (Empty frames before the first box find no filter to step.)
    empty = [x for x in t.empty_frames if t.boxes and x > min(t.boxes)]
    assert len(t.estimates) == len(t.boxes) + len(empty), (len(t.estimates), len(t.boxes), len(empty))
    assert len(t.boxes) >= 0.75 * len(t.detections), (len(t.boxes), len(t.detections))
    # The 50 Hz boxtrack asks for (the mock's defaults are 50 and 30 Hz).
    assert 45.0 <= r["local_position_ned"] <= 55.0, r
    assert 45.0 <= r["attitude"] <= 55.0, r
    assert t.estimates and not any(math.isnan(x) for e in t.estimates for x in e[1] + e[2])


def test_detection_loss_coasts_then_holds(long_flight):
    t = long_flight.tlog
    last_box = max(t.boxes)
    coasting = [x for x in t.statustext_times("coasting") if x > last_box]
    holding = [x for x in t.statustext_times("target lost, holding") if x > last_box]
    assert coasting and holding, t.statustexts[-8:]
    # track_timeout_s = 0.2, coast_s = 4.5 (configs/sitl.toml defaults), one tick of slack.
    assert 0.2 <= coasting[0] - last_box <= 0.4, coasting[0] - last_box
    assert COAST_S <= holding[0] - last_box <= COAST_S + 0.2, holding[0] - last_box
    # The hold streams on, slewing to zero velocity and staying there, until the landing
    # (fly.py's mode change latches boxtrack off).
    end = min(t.statustext_times("pilot override") or [math.inf])
    hold = [(ts, sp) for ts, sp in t.velocity_setpoints if holding[0] <= ts < end]
    assert len(hold) >= 0.9 * 50 * (HOLD_AFTER_LOSS_S - COAST_S - 2.0), len(hold)
    speeds = [math.sqrt(sp[0] ** 2 + sp[1] ** 2 + sp[2] ** 2) for _, sp in hold]
    assert all(b <= a + 1e-6 for a, b in zip(speeds, speeds[1:])), "the hold must slew down, not up"
    settled = [(ts, sp) for ts, sp in hold if ts > holding[0] + 2.0]
    assert settled and all(abs(x) < 1e-3 for _, sp in settled for x in sp), settled[:3]
    # The vehicle did stop: the mock's truth, 3 s into the hold.
    truth = [r for r in long_flight.flight.mock.truth_rows()
             if holding[0] + 3.0 <= float(r["t_unix_s"]) < min(end, holding[0] + 6.0)]
    assert truth and max(math.hypot(float(r["vx_mps"]), float(r["vy_mps"])) for r in truth) < 0.1
    assert all(r["mode"] == COMMANDABLE[long_flight.flight.autopilot] for r in truth)


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_body_rate_mode_flies_a_short_scenario(flavour, tmp_path):
    with demo.Flight(tmp_path, flavour, "paper", "body-rate", boxtrack_bin()) as f:
        m = demo.fly_scenario(f, 20.0)
        commands = f.mock.commands()
    assert m["fly_exit"] == 0, m["fly"]
    assert m["in_fov_pct"] >= 95.0, m
    assert m["pos_err_pct_mean"] <= 8.0, m
    t = tlog_metrics.read_tlog(f.tlog)
    assert len(t.attitude_setpoints) >= 0.9 * 50 * 20.0 and not t.velocity_setpoints
    applied = [r for r in setpoints_from_boxtrack(commands) if r["result"] == "applied"]
    assert applied and all(r["type"] == "SET_ATTITUDE_TARGET" for r in applied)
    assert len(applied) >= 0.9 * 50 * 20.0, len(applied)
