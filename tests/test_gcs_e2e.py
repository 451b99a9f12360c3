"""End to end with real processes: a pymavlink ground station flies the vehicle.

The simulator runs in real time on the attitude test stand; the flight controller serves a
ground-station port; the test is the ground station (pymavlink's mavutil, as scripts use it).
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from geometry import quaternion as qm  # noqa: E402
from tests.sitl_pair import SitlPair  # noqa: E402


@pytest.fixture
def pair(tmp_path: Path):  # type: ignore[no-untyped-def]
    p = SitlPair(tmp_path).start()
    yield p
    p.stop()


def connect(port: int):  # type: ignore[no-untyped-def]
    gcs = mavutil.mavlink_connection(
        f"udpin:127.0.0.1:{port}", source_system=255, source_component=190, dialect="common"
    )
    hb = gcs.wait_heartbeat(timeout=10)
    assert hb is not None, "no HEARTBEAT from the vehicle"
    return gcs, hb


def recv(gcs, kind: str, timeout: float = 5.0, cond=None, tick=None):  # type: ignore[no-untyped-def]
    """The first message of ``kind`` satisfying ``cond``; ``tick()`` runs every 50 ms."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if tick is not None:
            tick()
        m = gcs.recv_match(type=kind, blocking=True, timeout=0.05)
        if m is not None and (cond is None or cond(m)):
            return m
    return None


def command(gcs, cmd: int, *params: float):  # type: ignore[no-untyped-def]
    p = list(params) + [0.0] * (7 - len(params))
    gcs.mav.command_long_send(1, 1, cmd, 0, *p)
    return recv(gcs, "COMMAND_ACK", 5.0, lambda m: m.command == cmd)


def test_ground_station_flies_the_vehicle(pair: SitlPair) -> None:
    gcs, hb = connect(pair.gcs_port)
    try:
        # seen as a PX4-style quadrotor, component 1
        assert hb.get_srcComponent() == 1
        assert hb.type == mavlink.MAV_TYPE_QUADROTOR
        assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4  # the default (FLIGHT_CONTROLLER.md)
        assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED

        # parameters: list, read, set (in range accepted, out of range refused with old value)
        gcs.mav.param_request_list_send(1, 1)
        first = recv(gcs, "PARAM_VALUE", 5.0)
        assert first is not None
        total = first.param_count
        seen = {first.param_id}
        while len(seen) < total:
            m = recv(gcs, "PARAM_VALUE", 2.0)
            assert m is not None, f"got {len(seen)} of {total} parameters"
            seen.add(m.param_id)
        assert "COM_OF_LOSS_T" in seen

        gcs.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", 0.7, mavlink.MAV_PARAM_TYPE_REAL32)
        pv = recv(gcs, "PARAM_VALUE", 5.0, lambda m: m.param_id == "COM_OF_LOSS_T")
        assert pv is not None and abs(pv.param_value - 0.7) < 1e-6
        gcs.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", 1e6, mavlink.MAV_PARAM_TYPE_REAL32)
        pv = recv(gcs, "PARAM_VALUE", 5.0, lambda m: m.param_id == "COM_OF_LOSS_T")
        assert pv is not None and abs(pv.param_value - 0.7) < 1e-6, "refused set keeps old value"
        gcs.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", 0.5, mavlink.MAV_PARAM_TYPE_REAL32)
        assert recv(gcs, "PARAM_VALUE", 5.0, lambda m: m.param_id == "COM_OF_LOSS_T") is not None
        # persisted atomically
        assert "COM_OF_LOSS_T" in (pair.tmp / "fc.parm").read_text()

        # an unknown command is answered UNSUPPORTED
        ack = command(gcs, 31999)
        assert ack is not None and ack.result == mavlink.MAV_RESULT_UNSUPPORTED

        # arm, once the vehicle reports its attitude (the pre-arm check wants telemetry)
        assert recv(gcs, "ATTITUDE", 10.0) is not None, pair.logs()
        ack = command(gcs, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED, pair.logs()
        assert recv(
            gcs, "HEARTBEAT", 3.0, lambda m: m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        )

        # stream a setpoint, then OFFBOARD
        target = qm.from_euler(math.radians(25), math.radians(-10), math.radians(40))

        def send_setpoint() -> None:
            gcs.mav.set_attitude_target_send(0, 1, 1, 7, list(target), 0, 0, 0, 0.52)

        send_setpoint()
        ack = command(gcs, mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0)
        assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED
        assert recv(
            gcs, "HEARTBEAT", 3.0, lambda m: (m.custom_mode >> 16) & 0xFF == 6, send_setpoint
        )

        # follow the target: the attitude converges within 2 degrees
        converged = False
        end = time.monotonic() + 8.0
        while time.monotonic() < end:
            m = recv(gcs, "ATTITUDE_QUATERNION", 0.1, tick=send_setpoint)
            if m is not None:
                err = math.degrees(qm.angle_between((m.q1, m.q2, m.q3, m.q4), target))
                if err < 2.0:
                    converged = True
                    break
        assert converged, pair.logs()

        # the stream stops: back to STABILIZED and level within the setpoint timeout
        t_stop = time.monotonic()
        hb = recv(gcs, "HEARTBEAT", 5.0, lambda m: (m.custom_mode >> 16) & 0xFF == 7)
        assert hb is not None, "no fallback to STABILIZED"
        assert time.monotonic() - t_stop < 2.0
        levelled = recv(
            gcs, "ATTITUDE", 6.0,
            lambda m: math.degrees(math.hypot(m.roll, m.pitch)) < 2.0,
        )
        assert levelled is not None, "did not level itself"

        # disarm
        ack = command(gcs, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0)
        assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED
    finally:
        gcs.close()


def test_tlog_reads_back_with_pymavlink(pair: SitlPair) -> None:
    gcs, _ = connect(pair.gcs_port)
    command(gcs, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    time.sleep(1.0)
    gcs.close()
    pair.stop()
    assert pair.tlog is not None and pair.tlog.exists()
    log = mavutil.mavlink_connection(str(pair.tlog), dialect="common")
    counts: dict[str, int] = {}
    last_stamp = 0.0
    while True:
        m = log.recv_match()
        if m is None:
            break
        assert m.get_type() != "BAD_DATA", m
        counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
        assert m._timestamp >= last_stamp - 1e-3
        last_stamp = m._timestamp
    for kind in ("HEARTBEAT", "ATTITUDE_QUATERNION", "HIL_ACTUATOR_CONTROLS", "COMMAND_LONG",
                 "COMMAND_ACK"):
        assert counts.get(kind, 0) > 0, (kind, counts)
