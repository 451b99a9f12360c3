"""Real MAVSDK (the ``mavsdk`` 4.x ctypes binding) against the real processes.

The simulator runs in real time on the attitude test stand; the flight controller sends to a
free port on which MAVSDK listens (``udpin://127.0.0.1:PORT``), as it listens on 14540 for PX4
SITL. MAVSDK connects, reads the attitude (quaternion and Euler), arms, flies an offboard
attitude setpoint, and stops offboard (HOLD). Skipped, with the reason, where the package or
its native library cannot load.
"""

from __future__ import annotations

import math
import threading
from pathlib import Path
from typing import Any

import pytest

from geometry import quaternion as qm
from tests.sitl_pair import SitlPair, free_udp_port, wait_for

try:
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.offboard import Attitude, Offboard
    from mavsdk.plugins.telemetry import FlightMode, Telemetry
except Exception as exc:  # ImportError, or the native library failing to load
    pytest.skip(f"MAVSDK (mavsdk 4.x) cannot be loaded: {exc}", allow_module_level=True)


class Attitudes:
    """The attitude quaternions MAVSDK delivers (called from MAVSDK's own thread)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.count = 0
        self.last: qm.Quat | None = None

    def __call__(self, q: Any, _user_data: Any) -> None:
        with self.lock:
            self.count += 1
            self.last = (q.w, q.x, q.y, q.z)

    def latest(self) -> qm.Quat | None:
        with self.lock:
            return self.last


def euler_q(e: Any) -> qm.Quat:
    return qm.from_euler(math.radians(e.roll_deg), math.radians(e.pitch_deg),
                         math.radians(e.yaw_deg))


def error_deg(q: qm.Quat | None, target: qm.Quat) -> float:
    return math.inf if q is None else math.degrees(qm.angle_between(q, target))


def test_mavsdk_connects_reads_attitude_arms_and_flies_offboard(tmp_path: Path) -> None:
    pair = SitlPair(tmp_path)
    pair.gcs_port = free_udp_port()
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        sdk.add_any_connection(f"udpin://127.0.0.1:{pair.gcs_port}")
        pair.start()
        system = sdk.first_autopilot(10.0)
        assert system is not None, "MAVSDK found no autopilot\n" + pair.logs()
        telemetry = Telemetry(system)
        attitudes = Attitudes()
        telemetry.subscribe_attitude_quaternion(attitudes)

        # attitude: quaternions stream, Euler angles are numbers and agree with them
        assert wait_for(lambda: attitudes.count >= 10, 5.0), pair.logs()
        q = attitudes.latest()
        assert q is not None and qm.norm(q) == pytest.approx(1.0, abs=1e-3)
        assert wait_for(lambda: not math.isnan(telemetry.attitude_euler().roll_deg), 5.0)
        e = telemetry.attitude_euler()
        assert not any(math.isnan(v) for v in (e.roll_deg, e.pitch_deg, e.yaw_deg))
        assert error_deg(attitudes.latest(), euler_q(e)) < 1.0
        assert wait_for(lambda: telemetry.flight_mode() == FlightMode.STABILIZED, 5.0)

        # arm (raises on a refusal)
        Action(system).arm()
        assert wait_for(telemetry.armed, 5.0), "HEARTBEAT never showed armed"

        # offboard attitude: MAVSDK streams SET_ATTITUDE_TARGET at 20 Hz after start()
        roll, pitch, yaw = 10.0, -6.0, 30.0
        target = qm.from_euler(math.radians(roll), math.radians(pitch), math.radians(yaw))
        offboard = Offboard(system)
        offboard.set_attitude(Attitude(roll, pitch, yaw, 0.52))
        offboard.start()
        assert wait_for(lambda: telemetry.flight_mode() == FlightMode.OFFBOARD, 5.0), (
            pair.logs()
        )
        assert wait_for(lambda: error_deg(attitudes.latest(), target) < 2.0, 10.0), (
            f"attitude error {error_deg(attitudes.latest(), target):.1f} deg\n" + pair.logs()
        )
        assert error_deg(euler_q(telemetry.attitude_euler()), target) < 2.5
        # still following after the mode has been shown: the stream was not abandoned
        assert wait_for(lambda: attitudes.count >= 200, 5.0)
        assert telemetry.flight_mode() == FlightMode.OFFBOARD
        assert error_deg(attitudes.latest(), target) < 2.0

        # offboard stop asks for HOLD (PX4 AUTO/LOITER); HOLD keeps the attitude
        offboard.stop()
        assert wait_for(lambda: telemetry.flight_mode() == FlightMode.HOLD, 5.0), pair.logs()
        assert not offboard.is_active()
        assert error_deg(attitudes.latest(), target) < 2.0

        Action(system).disarm()
        assert wait_for(lambda: not telemetry.armed(), 5.0)
    finally:
        sdk.destroy()
        pair.stop()
    assert pair.fc is not None and pair.fc.returncode == 0, pair.logs()
    assert pair.sim is not None and pair.sim.returncode is not None
