"""End to end: the autopilot reboots in flight (mock `--reboot-at`: time_boot_ms back to
zero, the same system id, its stream rates back to the defaults, its mode back to the start
mode). boxtrack must map the new boot clock at once (`link::vehicle::BootClock`), so the pose
history and the capture-time interpolation carry no jump into the estimate; it must ask for
its telemetry rates again (the core does on a clock reset); the mode change is an override
like any other, and after the operator re-selects offboard/GUIDED it tracks again.
"""

from __future__ import annotations

import math

import pytest

from e2e import (COMMANDABLE, FLAVOURS, BOXTRACK, airborne_flight, boot_to_unix, events, is_exact_zero,
                 setpoints_from_boxtrack, tlog_metrics)

REBOOT_AT_S = 8.0  # mock time; > 5 s, so the boot clock goes back by more than BootClock's 5 s
OPERATOR_AT_S = 11.0  # the operator re-selects offboard/GUIDED
MAX_STEP_M = 0.5  # the largest move of the estimated target between two estimator steps


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_autopilot_reboot_in_flight(flavour, tmp_path):
    with airborne_flight(tmp_path, flavour, "--reboot-at", f"{REBOOT_AT_S}",
                         "--pilot-mode-change", f"{OPERATOR_AT_S}:{COMMANDABLE[flavour]}",
                         detector_s=OPERATOR_AT_S + 6.0) as f:
        f.boxtrack.wait_line(r"re-engaged by operator", OPERATOR_AT_S + 15.0)
        f.detector.wait_exit(40.0)
        assert f.boxtrack.stop() == 0
        commands = f.mock.commands()
        tlog = tlog_metrics.read_tlog(f.tlog)
    off = boot_to_unix(commands)
    t_reboot, t_operator = off + REBOOT_AT_S, off + OPERATOR_AT_S
    assert events(commands, "REBOOT"), "the mock rebooted"

    # Telemetry rates asked again after the reboot (SET_MESSAGE_INTERVAL, 511).
    asked = [r for r in commands if r["src"] == BOXTRACK and r["type"] == "COMMAND_LONG"
             and r["fields"].get("command") == 511 and r["t_unix_s"] > t_reboot]
    assert asked, "no SET_MESSAGE_INTERVAL after the reboot"

    # No jump in the estimate across the reboot, and no stale pose (the clock mapped at once).
    near = [(t, p) for t, p, _ in tlog.estimates if t_reboot - 2.0 < t < t_operator + 3.0]
    assert len(near) > 100, f"estimates went on through the reboot ({len(near)})"
    steps = [math.dist(a[1], b[1]) for a, b in zip(near, near[1:])]
    assert max(steps) < MAX_STEP_M, f"the estimate jumped {max(steps):.2f} m"
    assert not [t for t in tlog.statustext_times("pose stale") if t > t_reboot]
    assert not [t for t in tlog.statustext_times("reset") if t > t_reboot - 1.0], "the filter was not dropped"

    # The reboot's mode change latched boxtrack off (an override); the operator's edge
    # re-engaged it, and tracking setpoints are applied again.
    assert [t for t in tlog.statustext_times("override") if t > t_reboot]
    moving_after = [r for r in setpoints_from_boxtrack(commands)
                    if r["t_unix_s"] > t_operator and r["result"] == "applied" and not is_exact_zero(r)]
    assert len(moving_after) > 50, f"{len(moving_after)} applied setpoints after the operator's switch"
