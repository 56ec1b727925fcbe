"""End to end through the chaos proxy (sitl/chaos_proxy.py): boxtrack's MAVLink link to the
mock loses 30 % of its datagrams each way, duplicates and reorders some, and delays every
one by 0-200 ms; in the second flight it is also cut for 3 s, longer than link_timeout_s.

Each flight starts in the air with the link calm until boxtrack is tracking (engaging is
not what is tested here), then the chaos is applied and lasts until the end. What must hold,
in both flavours (docs/run.md):
* boxtrack stays alive and exits 0 on SIGINT, with its tlog readable to the end (its
  "shutting down" record is in it);
* every SET_POSITION_TARGET_LOCAL_NED it sent is inside the configured envelope (speeds and
  yaw rate, made tight here so that the controller meets them);
* a lossy link that still carries heartbeats is not a link loss: boxtrack keeps flying;
* an outage longer than link_timeout_s latches link loss link_timeout_s after the last
  heartbeat; boxtrack asks for its telemetry streams again, and commands nothing and
  requests no mode, after the link is back too, until the operator re-selects
  offboard/GUIDED; then it tracks again.
"""

from __future__ import annotations

import math
import signal
import time

import pytest

from chaos_proxy import CHAOS, Profile
from e2e import (CONTROL_PERIOD_S, FLAVOURS, airborne_flight, boot_to_unix, events, is_exact_zero,
                 mode_commands_from_boxtrack, setpoints_from_boxtrack, tlog_metrics, wait_until)
CHAOS_S = 15.0  # how long the first flight flies through the chaos
OUTAGE_AT_S, OUTAGE_S = 2.0, 3.0  # after the chaos starts; 3 s > link_timeout_s = 2 (configs/sitl.toml)
LINK_TIMEOUT_S = 2.0
QUIET_S = 4.0  # how long boxtrack must stay off after the link is back before the operator acts
# Tight limits, so the envelope acts: the creeping target needs 0.2 m/s; the start (5.5 m
# away) and the lateral offset ask for more.
ENVELOPE = {"max_horizontal_speed_mps": 0.6, "max_climb_speed_mps": 0.3, "max_descent_speed_mps": 0.2,
            "max_yaw_rate_radps": 0.15}
SEEDS = {"px4": 1, "ardupilot": 2}


def chaos_flight(tmp_path, flavour: str, detector_s: float):
    """Engaged and tracking over a calm proxy; the caller applies the chaos."""
    f = airborne_flight(tmp_path, flavour, detector_s=detector_s, proxy_seed=SEEDS[flavour],
                        run_overrides={"envelope": ENVELOPE})
    f.boxtrack.wait_line(r"boxtrack: tracking", 10.0)
    return f


def while_alive(f, predicate):
    """predicate() for wait_until, failing at once if boxtrack died."""
    def check():
        assert f.boxtrack.alive(), f"boxtrack exited ({f.boxtrack.p.returncode})"
        return predicate()
    return check


def mock_clock_past(f, t_unix: float) -> bool:
    rows = f.mock.truth_rows()
    return bool(rows) and float(rows[-1]["t_unix_s"]) >= t_unix


def stop_with_sigint(f) -> float:
    t = time.time()
    f.boxtrack.signal(signal.SIGINT)
    assert f.boxtrack.wait_exit(15.0) == 0, f.boxtrack.lines["err"][-10:]
    return t


def assert_tlog_whole_and_inside_envelope(f, tlog, t_sigint: float) -> None:
    assert tlog.bad_data == 0 and tlog.total > 1000, (tlog.bad_data, tlog.total)
    assert [t for t in tlog.statustext_times("shutting down") if t >= t_sigint], tlog.statustexts[-3:]
    envelope = f.effective_config()["envelope"]
    assert all(envelope[k] == v for k, v in ENVELOPE.items()), envelope
    assert tlog.velocity_setpoints and not tlog.attitude_setpoints
    bad = tlog_metrics.outside_envelope(tlog.velocity_setpoints, envelope)
    assert not bad, f"{len(bad)} setpoints outside the envelope, e.g. {bad[:3]}"
    # The check is not vacuous: the controller asked for the limits. How close it comes to
    # each depends on how the car moves while it is seen and on the estimator (with the IMM's
    # smoother velocity, one ArduPilot outage run peaked at 0.81 of the yaw-rate limit, one PX4
    # lossy run at 0.85 of the speed limit), so both channels must be well exercised (half
    # their limits) and one of them pushed to 0.8 of its limit.
    top_h = max(math.hypot(sp[0], sp[1]) for _, sp in tlog.velocity_setpoints) / ENVELOPE["max_horizontal_speed_mps"]
    top_yaw = max(abs(sp[3]) for _, sp in tlog.velocity_setpoints) / ENVELOPE["max_yaw_rate_radps"]
    assert min(top_h, top_yaw) >= 0.5 and max(top_h, top_yaw) >= 0.8, f"the limits hardly acted (speed {top_h:.2f}, yaw rate {top_yaw:.2f} of the limit)"


def since(counters: dict, before: dict) -> dict:
    """The proxy's counts since `before` (a snapshot): what the chaos alone did."""
    return {d: {k: v - before[d][k] for k, v in c.items() if k != "max_delay_ms"} for d, c in counters.items()}


def assert_every_fault_happened(counters: dict, *kinds: str) -> None:
    for direction, c in counters.items():
        assert all(c[k] > 0 for k in kinds), (direction, c)


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_a_lossy_jittery_link_is_flown_through_inside_the_envelope(flavour, tmp_path):
    with chaos_flight(tmp_path, flavour, detector_s=CHAOS_S + 10.0) as f:
        calm = f.proxy.counters()
        t_chaos = time.time()
        f.proxy.apply(Profile.symmetric(CHAOS))
        wait_until(while_alive(f, lambda: mock_clock_past(f, t_chaos + CHAOS_S)), CHAOS_S + 10.0,
                   f"{CHAOS_S:.0f} s of chaos")
        t_sigint = stop_with_sigint(f)
        counters = since(f.proxy.counters(), calm)
        commands = f.mock.commands()
        tlog = tlog_metrics.read_tlog(f.tlog)
    assert_every_fault_happened(counters, "dropped_loss", "duplicated", "held_back", "out_of_order")
    # 30 % of ~750 datagrams up and ~2000 down: ±0.08 is more than 4.5 standard deviations.
    assert all(0.22 <= c["dropped_loss"] / c["received"] <= 0.38 for c in counters.values()), counters
    assert_tlog_whole_and_inside_envelope(f, tlog, t_sigint)
    # Heartbeats still arrive often enough: no link loss, no override; boxtrack kept flying.
    said = [text for t, text in tlog.statustexts if t > t_chaos]
    assert not [s for s in said if "link lost" in s or "override" in s], said
    moving = [r for r in setpoints_from_boxtrack(commands)
              if t_chaos < r["t_unix_s"] < t_sigint and r["result"] == "applied" and not is_exact_zero(r)]
    # 50 Hz, 30 % lost on the way: about 36 a second reach the mock.
    assert len(moving) >= 0.5 * 50 * CHAOS_S, len(moving)


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_an_outage_latches_link_loss_and_only_the_operator_reengages(flavour, tmp_path):
    with chaos_flight(tmp_path, flavour, detector_s=OUTAGE_AT_S + OUTAGE_S + QUIET_S + 20.0) as f:
        f.proxy.apply(Profile.symmetric(CHAOS, outages=[(OUTAGE_AT_S, OUTAGE_S)]))
        t_out, t_back = f.proxy.outage_log[-1]
        f.boxtrack.wait_line(r"link lost", OUTAGE_AT_S + LINK_TIMEOUT_S + 5.0)
        # The link is back; boxtrack must stay off on its own while boxes keep coming.
        wait_until(while_alive(f, lambda: mock_clock_past(f, t_back + QUIET_S)), OUTAGE_S + QUIET_S + 10.0,
                   f"{QUIET_S:.0f} s of mock time after the outage")
        t_reselect = time.time()
        # 30 % of the heartbeats are lost on boxtrack's side: the LOITER before GUIDED may not
        # reach it (no edge, no re-engagement: as it should be), so the operator tries again.
        f.reselect_until(r"re-engaged by operator")
        wait_until(while_alive(f, lambda: len(applied_moving_after(f.mock.commands(), t_reselect)) >= 100), 15.0,
                   "100 tracking setpoints applied after the operator's re-selection")
        t_sigint = stop_with_sigint(f)
        counters = f.proxy.counters()
        commands = f.mock.commands()
        tlog = tlog_metrics.read_tlog(f.tlog)
    assert_every_fault_happened(counters, "dropped_loss", "dropped_outage")
    assert_tlog_whole_and_inside_envelope(f, tlog, t_sigint)
    # Latched link_timeout_s after the last heartbeat heard (one tick and a margin late at most).
    lost = [t for t in tlog.statustext_times("link lost") if t > t_out]
    assert lost, tlog.statustexts[-5:]
    last_hb = max(t for t, _ in tlog.heartbeats_in if t < lost[0])
    assert LINK_TIMEOUT_S <= lost[0] - last_hb <= LINK_TIMEOUT_S + 3 * CONTROL_PERIOD_S, (lost[0], last_hb)
    assert [t for t, _ in tlog.heartbeats_in if t_back + 1.0 < t < t_reselect], "telemetry did not come back"
    # After a link loss the telemetry streams are asked for again (SET_MESSAGE_INTERVAL, sent).
    assert [t for t in tlog.stream_requests if t > lost[0]], "no stream request after the link loss"
    # Off from the latch until the operator: nothing that could move the vehicle, no mode request.
    reengaged = [t for t in tlog.statustext_times("re-engaged by operator") if t > t_reselect]
    assert reengaged, tlog.statustexts[-5:]
    off = [sp for t, sp in tlog.velocity_setpoints if lost[0] + CONTROL_PERIOD_S < t < reengaged[0]]
    assert all(sp == (0.0, 0.0, 0.0, 0.0) for sp in off), [sp for sp in off if sp != (0.0, 0.0, 0.0, 0.0)][:3]
    assert not [r for r in setpoints_from_boxtrack(commands)
                if lost[0] < r["t_unix_s"] < t_reselect and r["result"] == "applied" and not is_exact_zero(r)]
    assert not [r for r in mode_commands_from_boxtrack(commands) if r["t_unix_s"] > t_out]
    assert not [t for t in tlog.mode_commands if t > t_out]
    # The autopilot's own reaction to the silence (the mock's PX4 holds; ArduPilot's GUIDED times out).
    off_unix = boot_to_unix(commands)
    if flavour == "px4":
        fs = events(commands, "MODE_CHANGE", source="failsafe")
        assert fs and fs[0]["fields"]["to"] == "HOLD" and fs[0]["t_unix_s"] > t_out, fs
    else:
        assert [r for r in events(commands, "GUIDED_TIMEOUT") if r["t_boot_s"] + off_unix > t_out]
    # No mode change between the outage and the operator but the failsafe's.
    changes = [r for r in events(commands, "MODE_CHANGE") if t_out < r["t_unix_s"] < t_reselect]
    assert all(r["fields"]["source"] == "failsafe" for r in changes), changes
    assert len(applied_moving_after(commands, t_reselect)) >= 100


def applied_moving_after(commands, t_unix: float):
    return [r for r in setpoints_from_boxtrack(commands)
            if r["t_unix_s"] > t_unix and r["result"] == "applied" and not is_exact_zero(r)]
