#!/usr/bin/env python3
"""MAVSDK's classic offboard-attitude example, on MAVSDK 4.x, against a running PX4.

As MAVSDK-Python's ``examples/offboard_attitude.py`` does: connect on PX4's API port
(``udpin://127.0.0.1:14540+i``), arm, send a first setpoint, start offboard, roll, pitch, yaw
and level (an attitude plus thrust each, held for ``--hold`` s), stop offboard (MAVSDK asks for
HOLD), disarm. Here it also reads the attitude (ATTITUDE_QUATERNION) and reports how far from
each target PX4 held the vehicle at the end of its hold; exit 0 only if every one was within
``--tolerance`` degrees.

Start PX4 on our simulator's test stand first, e.g.

    bash scripts/fly.sh --px4 BUILD_DIR --gcs -i 6      # PX4 instance 6, ports 4566, 14546
    .venv/bin/python tools/mavsdk_offboard_attitude.py -i 6

Exit codes: 0 every target held; 1 a target not held; 2 MAVSDK cannot be loaded; 3 PX4 refused
(arm, offboard) or was not found.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from geometry import quaternion as qm  # noqa: E402

STEPS = (  # roll, pitch, yaw (deg), as in the example: roll, pitch, yaw and back
    (30.0, 0.0, 0.0),
    (0.0, -20.0, 0.0),
    (0.0, 0.0, 60.0),
    (0.0, 0.0, 0.0),
)


class _Latest:
    """The last attitude quaternion MAVSDK delivered (from MAVSDK's thread)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.q: qm.Quat | None = None
        self.count = 0

    def __call__(self, q: Any, _user: Any) -> None:
        with self.lock:
            self.q = (q.w, q.x, q.y, q.z)
            self.count += 1

    def get(self) -> qm.Quat | None:
        with self.lock:
            return self.q


def _wait(pred: Callable[[], bool], timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.05)
    return pred()


def fly(instance: int, thrust: float, hold_s: float, tolerance_deg: float,
        timeout_s: float, say: Callable[[str], None]) -> int:
    try:
        from mavsdk import ComponentType, Configuration, Mavsdk
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.offboard import Attitude, Offboard
        from mavsdk.plugins.telemetry import FlightMode, Telemetry
    except Exception as exc:  # ImportError or the native library
        say(f"MAVSDK (mavsdk 4.x) cannot be loaded: {exc}")
        return 2
    port = 14540 + min(instance, 9)
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    worst = 0.0
    try:
        sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        say(f"waiting for PX4 on udpin://127.0.0.1:{port}")
        system = sdk.first_autopilot(timeout_s)
        if system is None:
            say(f"no autopilot on UDP {port} within {timeout_s:g} s")
            return 3
        telemetry = Telemetry(system)
        latest = _Latest()
        telemetry.subscribe_attitude_quaternion(latest)
        if not _wait(lambda: latest.count > 0, timeout_s):
            say("no attitude from PX4")
            return 3
        action = Action(system)
        say("arming")
        deadline = time.monotonic() + timeout_s
        while True:  # PX4 refuses until its estimator is ready
            try:
                action.arm()
                break
            except Exception as exc:
                if time.monotonic() > deadline:
                    say(f"PX4 refused to arm: {exc}")
                    return 3
                time.sleep(1.0)
        offboard = Offboard(system)
        say("setting the initial setpoint and starting offboard")
        offboard.set_attitude(Attitude(0.0, 0.0, 0.0, thrust))
        try:
            offboard.start()
        except Exception as exc:
            say(f"starting offboard failed: {exc}")
            action.disarm()
            return 3
        if not _wait(lambda: telemetry.flight_mode() == FlightMode.OFFBOARD, 10.0):
            say(f"PX4 did not show OFFBOARD (mode {telemetry.flight_mode()})")
            return 3
        for roll, pitch, yaw in STEPS:
            offboard.set_attitude(Attitude(roll, pitch, yaw, thrust))
            time.sleep(hold_s)
            target = qm.from_euler(math.radians(roll), math.radians(pitch), math.radians(yaw))
            q = latest.get()
            err = math.inf if q is None else math.degrees(qm.angle_between(q, target))
            worst = max(worst, err)
            say(f"roll {roll:g} pitch {pitch:g} yaw {yaw:g} deg, thrust {thrust:g}: "
                f"{err:.2f} deg from the target after {hold_s:g} s")
        say("stopping offboard")
        try:
            offboard.stop()
        except Exception as exc:
            say(f"stopping offboard: {exc}")
        try:
            action.disarm()
        except Exception:
            action.kill()  # PX4 refuses to disarm what it believes flies (the test stand)
    finally:
        sdk.destroy()
    ok = worst <= tolerance_deg
    say(f"every target held within {tolerance_deg:g} deg" if ok
        else f"a target was missed by {worst:.2f} deg (tolerance {tolerance_deg:g})")
    return 0 if ok else 1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="MAVSDK's offboard-attitude example against PX4.")
    p.add_argument("-i", "--instance", type=int, default=0, help="PX4 instance (UDP 14540+i)")
    p.add_argument("--thrust", type=float, default=0.6,
                   help="PX4's normalized thrust (on the stand: about hover; default %(default)g)")
    p.add_argument("--hold", type=float, default=2.0, help="wall s per setpoint")
    p.add_argument("--tolerance", type=float, default=2.0, help="deg")
    p.add_argument("--timeout", type=float, default=30.0, help="s to find PX4 and arm")
    a = p.parse_args(argv)
    return fly(a.instance, a.thrust, a.hold, a.tolerance, a.timeout,
               lambda s: print(f"mavsdk_offboard_attitude: {s}", file=sys.stderr, flush=True))


if __name__ == "__main__":
    sys.exit(main())
