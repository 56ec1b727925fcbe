#!/usr/bin/env python3
"""Fly a vehicle with MAVSDK-Python 4.x (native, in-process binding): the "operator" script.

    fly.py --url udpin://127.0.0.1:14540 --duration 20 [--engage auto|manual]
           [--autopilot px4|ardupilot] [--altitude 3]

Connects, waits until healthy, arms and takes off (PX4: action.takeoff with the altitude
set through MIS_TAKEOFF_ALT; ArduPilot: GUIDED first, then action.takeoff with the
altitude in param 7). Then, for --duration seconds, it watches and prints state changes on
stderr:

* ``--engage auto`` (default): boxtrack switches to OFFBOARD/GUIDED by itself.
* ``--engage manual``: this script requests OFFBOARD (PX4) / GUIDED (ArduPilot) with
  MAV_CMD_DO_SET_MODE, sent through MAVSDK's MavlinkDirect plugin (``send_command`` waits
  for the COMMAND_ACK and retransmits). MAVSDK's own ``offboard.start()`` is not used: it
  needs MAVSDK itself to stream setpoints, and here the companion does. Action has no
  "set flight mode". PX4 refuses OFFBOARD until the companion's setpoints flow, so the
  request is repeated once a second until accepted or the watch ends.

Finally it lands, waits for the disarm and prints one JSON line on stdout:
``{"armed_ok", "took_off", "max_alt_m", "modes_seen", "landed", "engaged", "ok", "error"}``.
Exit status 0 only if everything succeeded; otherwise 1 with the reason on stderr.
MAVSDK's own log goes to stderr.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
import time

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync, MavlinkMessage
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync
from mavsdk.logging import log_subscribe

MAV_CMD_DO_SET_MODE = 176
PX4_MAIN_OFFBOARD = 6
AP_COPTER_GUIDED = 4
AP_COPTER_LOITER = 5
MAV_RESULT_NAMES = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED",
                    4: "FAILED", 5: "IN_PROGRESS", 6: "CANCELLED"}


class FlightFailed(Exception):
    pass


def log(text: str) -> None:
    print(f"[fly {time.strftime('%H:%M:%S')}] {text}", file=sys.stderr, flush=True)


def _mavsdk_log(level, message, file, line) -> bool:
    print(f"[mavsdk {level.name}] {message}", file=sys.stderr, flush=True)
    return True


async def set_mode(direct: MavlinkDirectAsync, sysid: int, base: int, main: int, sub: int = 0) -> int:
    """DO_SET_MODE through MavlinkDirect; returns the ack's MAV_RESULT."""
    fields = {"target_system": sysid, "target_component": 1, "command": MAV_CMD_DO_SET_MODE,
              "confirmation": 0, "param1": float(base), "param2": float(main),
              "param3": float(sub), "param4": 0.0, "param5": 0.0, "param6": 0.0, "param7": 0.0}
    msg = MavlinkMessage(message_name="COMMAND_LONG", target_system_id=sysid,
                         target_component_id=1, fields_json=json.dumps(fields))
    ack = await direct.send_command(msg)
    return int(json.loads(ack.fields_json).get("result", -1))


class Watch:
    """Background subscriptions: flight mode, armed, altitude, landed state."""

    def __init__(self, tel: TelemetryAsync):
        self.tel = tel
        self.mode = None
        self.modes_seen = []
        self.armed = None
        self.alt = float("nan")
        self.max_alt = 0.0
        self.landed_state = None
        self.changed = asyncio.Event()
        self.tasks = []

    def start(self):
        self.tasks = [asyncio.create_task(c) for c in
                      (self._modes(), self._armed(), self._position(), self._landed())]

    async def stop(self):
        for t in self.tasks:
            t.cancel()
        await asyncio.gather(*self.tasks, return_exceptions=True)

    def _poke(self):
        self.changed.set()

    async def _modes(self):
        async for fm in self.tel.subscribe_flight_mode():
            name = FlightMode(fm).name
            if name != self.mode:
                log(f"flight mode {self.mode} -> {name}")
                self.mode = name
                if not self.modes_seen or self.modes_seen[-1] != name:
                    self.modes_seen.append(name)
                self._poke()

    async def _armed(self):
        async for a in self.tel.subscribe_armed():
            if a != self.armed:
                log(f"armed {self.armed} -> {a}")
                self.armed = a
                self._poke()

    async def _position(self):
        async for p in self.tel.subscribe_position():
            if math.isfinite(p.relative_altitude_m):
                self.alt = p.relative_altitude_m
                self.max_alt = max(self.max_alt, self.alt)
                self._poke()

    async def _landed(self):
        async for ls in self.tel.subscribe_landed_state():
            name = LandedState(ls).name
            if name != self.landed_state:
                log(f"landed state {self.landed_state} -> {name}")
                self.landed_state = name
                self._poke()

    async def until(self, predicate, timeout: float, what: str):
        deadline = time.monotonic() + timeout
        while not predicate():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise FlightFailed(f"timed out after {timeout:.0f} s waiting for {what}")
            self.changed.clear()
            try:
                await asyncio.wait_for(self.changed.wait(), remaining)
            except asyncio.TimeoutError:
                pass


async def wait_healthy(tel: TelemetryAsync, timeout: float) -> None:
    async def loop():
        async for h in tel.subscribe_health():
            if (h.is_gyrometer_calibration_ok and h.is_accelerometer_calibration_ok
                    and h.is_magnetometer_calibration_ok and h.is_local_position_ok
                    and h.is_global_position_ok and h.is_home_position_ok and h.is_armable):
                return
    try:
        await asyncio.wait_for(loop(), timeout)
    except asyncio.TimeoutError:
        raise FlightFailed(f"vehicle not healthy within {timeout:.0f} s") from None


async def fly(args, summary: dict) -> None:
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as mavsdk:
        await mavsdk.add_any_connection(args.url)
        log(f"listening on {args.url}")
        drone = await mavsdk.first_autopilot(timeout_s=args.connect_timeout)
        if drone is None:
            raise FlightFailed(f"no autopilot on {args.url} within {args.connect_timeout:.0f} s")
        sysid = await drone.get_system_id()
        log(f"autopilot found: system {sysid}")
        tel, action, direct = TelemetryAsync(drone), ActionAsync(drone), MavlinkDirectAsync(drone)
        watch = Watch(tel)
        watch.start()
        try:
            await wait_healthy(tel, args.health_timeout)
            log("healthy")
            await action.set_takeoff_altitude(args.altitude)
            if args.autopilot == "ardupilot":
                r = await set_mode(direct, sysid, 1, AP_COPTER_GUIDED)
                if r != 0:
                    raise FlightFailed(f"GUIDED refused: {MAV_RESULT_NAMES.get(r, r)}")
                await watch.until(lambda: watch.mode == "OFFBOARD", 5, "GUIDED in the heartbeat")
            await action.arm()
            await watch.until(lambda: watch.armed, 5, "armed")
            summary["armed_ok"] = True
            await action.takeoff()
            await watch.until(lambda: watch.alt >= 0.9 * args.altitude, args.altitude / 0.5 + 15,
                              f"{0.9 * args.altitude:.1f} m")
            summary["took_off"] = True
            if args.autopilot == "ardupilot":
                # ArduPilot takes off in GUIDED; the pilot then holds in LOITER, as PX4 holds
                # in AUTO.LOITER after its takeoff. boxtrack never takes a vehicle that is
                # already in GUIDED when it starts: the handover is the switch into GUIDED
                # (boxtrack's request with engage = auto, the pilot's with manual).
                r = await set_mode(direct, sysid, 1, AP_COPTER_LOITER)
                if r != 0:
                    raise FlightFailed(f"LOITER refused: {MAV_RESULT_NAMES.get(r, r)}")
                await watch.until(lambda: watch.mode != "OFFBOARD", 5, "LOITER in the heartbeat")
            log(f"took off: {watch.alt:.2f} m")

            deadline = time.monotonic() + args.duration
            engaged = False
            while time.monotonic() < deadline:
                if args.engage == "manual" and not engaged:
                    if args.autopilot == "px4":
                        r = await set_mode(direct, sysid, 1 | 128, PX4_MAIN_OFFBOARD)
                    else:
                        r = await set_mode(direct, sysid, 1 | 128, AP_COPTER_GUIDED)
                    log(f"engage request: {MAV_RESULT_NAMES.get(r, r)}")
                    engaged = r == 0
                if watch.mode == "OFFBOARD":
                    engaged = True
                remaining = deadline - time.monotonic()
                await asyncio.sleep(max(0.0, min(1.0, remaining)))  # pacing the watch, not a sync
            summary["engaged"] = engaged or "OFFBOARD" in watch.modes_seen
            if args.engage == "manual" and not summary["engaged"]:
                log("never got into OFFBOARD/GUIDED")

            if not watch.armed:
                raise FlightFailed("vehicle disarmed during the flight")
            await action.land()
            log("landing")
            await watch.until(lambda: watch.armed is False, args.land_timeout, "disarm after landing")
            summary["landed"] = True
        finally:
            summary["max_alt_m"] = round(watch.max_alt, 2)
            summary["modes_seen"] = list(watch.modes_seen)
            await watch.stop()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--url", required=True, help="MAVSDK connection URL, e.g. udpin://127.0.0.1:14540")
    p.add_argument("--duration", type=float, default=10.0, help="seconds to watch after takeoff")
    p.add_argument("--engage", choices=["auto", "manual"], default="auto")
    p.add_argument("--autopilot", choices=["px4", "ardupilot"], default="px4")
    p.add_argument("--altitude", type=float, default=3.0, help="takeoff altitude, m")
    p.add_argument("--connect-timeout", type=float, default=15.0)
    p.add_argument("--health-timeout", type=float, default=20.0)
    p.add_argument("--land-timeout", type=float, default=60.0)
    args = p.parse_args(argv)
    if not args.url.startswith(("udpin://127.", "udpout://127.")):
        print("fly.py: only loopback udpin://127.x / udpout://127.x URLs are allowed", file=sys.stderr)
        return 2
    log_subscribe(_mavsdk_log)
    summary = {"armed_ok": False, "took_off": False, "max_alt_m": 0.0, "modes_seen": [],
               "landed": False, "engaged": False, "ok": False, "error": None}
    code = 0
    try:
        asyncio.run(fly(args, summary))
        summary["ok"] = True
    except (FlightFailed, ActionError) as e:
        summary["error"] = str(e)
        code = 1
    except KeyboardInterrupt:
        summary["error"] = "interrupted"
        code = 1
    except Exception as e:  # anything unexpected: still print the summary
        summary["error"] = f"{type(e).__name__}: {e}"
        code = 1
    if code:
        print(f"fly.py: FAILED: {summary['error']}", file=sys.stderr, flush=True)
    print(json.dumps(summary), flush=True)
    return code


if __name__ == "__main__":
    sys.exit(main())
