"""Timeouts at any speed factor: a wall-clock ground station against a fast lockstep pair.

In lockstep the simulation runs many times faster than real time. A ground station streaming
SET_ATTITUDE_TARGET at 2 Hz of its own (wall) clock (0.5 s apart, well within COM_OF_LOSS_T,
set to 2 s here) then looks like a stream with gaps of several seconds in simulation time; a
setpoint-loss timeout counted in simulation time alone would trip (the trap other SITLs fall
into). Ours needs both clocks to pass the timeout (docs/FLIGHT_CONTROLLER.md).

The ground station paces its stream by both clocks (1.5 timeouts of simulated time apart, at
most half a timeout of wall clock, leaving the other half for a stall of this process on a
loaded machine), so the trap is set on a slow machine too: at any lockstep speed above 2x real
time, not only above 4x.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from fc.core import FcConfig
from geometry import quaternion as qm
from protocol.tlog import read_tlog
from tests.sitl_pair import SitlPair

SETPOINT_PERIOD_S = 0.5  # wall clock (arming)
# COM_OF_LOSS_T for this test (4 s): a 2 s wall-clock stall of this test process on a
# busy machine is still within it, while in simulation time the stream's gaps pass it
LOSS_TIMEOUT_S = 8 * FcConfig().setpoint_timeout_s
TRAPS = 2  # setpoint gaps longer than the timeout in simulation time, shorter in wall time
TRAP_DEADLINE_S = 12.0  # wall clock for them (about 2 s at 7x real time, 4 s at 3x)


@pytest.fixture
def fast_pair(tmp_path: Path):  # type: ignore[no-untyped-def]
    p = SitlPair(tmp_path, lockstep=True, fc_args=["--param", f"COM_OF_LOSS_T={LOSS_TIMEOUT_S}"])
    p.start()
    yield p
    p.stop()


def test_wall_clock_stream_never_trips_the_setpoint_timeout_at_high_speed(
    fast_pair: SitlPair,
) -> None:
    gcs = mavutil.mavlink_connection(
        f"udpin:127.0.0.1:{fast_pair.gcs_port}",
        source_system=255,
        source_component=190,
        dialect="common",
    )
    try:
        assert gcs.wait_heartbeat(timeout=10) is not None
        target = qm.from_euler(math.radians(15), 0.0, math.radians(20))

        def setpoint() -> None:
            gcs.mav.set_attitude_target_send(0, 1, 1, 7, list(target), 0, 0, 0, 0.52)

        def drain_until(deadline: float, stream: bool) -> list:  # type: ignore[type-arg]
            seen = []
            next_sp = 0.0
            while time.monotonic() < deadline:
                if stream and time.monotonic() >= next_sp:
                    setpoint()
                    next_sp = time.monotonic() + SETPOINT_PERIOD_S
                m = gcs.recv_match(blocking=True, timeout=0.02)
                if m is not None:
                    seen.append(m)
            return seen

        def stream_by_both_clocks() -> tuple[list, list[tuple[float, float]]]:  # type: ignore[type-arg]
            """Stream setpoints paced by simulated time (1.5 timeouts apart, read from the
            vehicle's ATTITUDE_QUATERNION) but never more than half a timeout of wall clock
            apart, until TRAPS gaps were longer than the timeout in simulation time while
            shorter in wall time (or TRAP_DEADLINE_S of wall clock passed). Returns the
            messages seen and the (sim, wall) length of each such gap."""
            seen: list = []  # type: ignore[type-arg]
            traps: list[tuple[float, float]] = []
            t_end = time.monotonic() + TRAP_DEADLINE_S
            setpoint()
            sp_wall, sp_sim, t_sim = time.monotonic(), None, None
            while len(traps) < TRAPS and time.monotonic() < t_end:
                m = gcs.recv_match(blocking=True, timeout=0.02)
                if m is not None:
                    seen.append(m)
                    if m.get_type() == "ATTITUDE_QUATERNION":
                        t_sim = m.time_boot_ms / 1000.0
                        if sp_sim is None:
                            sp_sim = t_sim
                now = time.monotonic()
                gap_sim = None if t_sim is None or sp_sim is None else t_sim - sp_sim
                if (gap_sim is not None and gap_sim >= 1.5 * LOSS_TIMEOUT_S) \
                        or now - sp_wall >= 0.5 * LOSS_TIMEOUT_S:
                    setpoint()
                    if gap_sim is not None and gap_sim > LOSS_TIMEOUT_S \
                            and now - sp_wall < LOSS_TIMEOUT_S:
                        traps.append((round(gap_sim, 2), round(now - sp_wall, 2)))
                    sp_wall, sp_sim = now, t_sim
            return seen, traps

        # arm once the vehicle reports its attitude (the pre-arm check wants telemetry; an arm
        # sent before it is denied, and the vehicle would then sit level on the stand)
        assert gcs.recv_match(type="ATTITUDE_QUATERNION", blocking=True, timeout=10) is not None
        gcs.mav.command_long_send(
            1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
        )
        seen = drain_until(time.monotonic() + 0.5, stream=True)
        acks = [m for m in seen if m.get_type() == "COMMAND_ACK"
                and m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM]
        assert acks and acks[-1].result == mavlink.MAV_RESULT_ACCEPTED, (
            [m.to_dict() for m in seen if m.get_type() in ("COMMAND_ACK", "STATUSTEXT")])
        gcs.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)
        seen, traps = stream_by_both_clocks()
        att = [m for m in seen if m.get_type() == "ATTITUDE_QUATERNION"]
        assert len(att) > 10
        # the trap is set when consecutive setpoints are further apart than the timeout in
        # simulation time but not in wall time (any lockstep faster than 2x real time)
        assert len(traps) >= TRAPS, (
            f"only {len(traps)} setpoint gaps of more than {LOSS_TIMEOUT_S} s of simulation "
            f"time within {LOSS_TIMEOUT_S} s of wall time (gaps sim/wall: {traps}): the "
            "lockstep pair ran too slowly for the test to prove anything")
        texts = [m.text for m in seen if m.get_type() == "STATUSTEXT"]
        assert not any("lost" in t for t in texts), texts
        modes = {(m.custom_mode >> 16) & 0xFF for m in seen if m.get_type() == "HEARTBEAT"}
        assert modes == {6}, f"left OFFBOARD while the stream went on: {modes}"
        err = math.degrees(
            qm.angle_between((att[-1].q1, att[-1].q2, att[-1].q3, att[-1].q4), target)
        )
        assert err < 2.0

        # the stream stops: the fallback comes within the timeout of the slower clock (wall)
        t_stop = time.monotonic()
        seen = drain_until(t_stop + LOSS_TIMEOUT_S + 2.0, stream=False)
        falls = [
            m for m in seen if m.get_type() == "HEARTBEAT" and (m.custom_mode >> 16) & 0xFF == 7
        ]
        assert falls, "no fallback to STABILIZED after the stream stopped"
    finally:
        gcs.close()
    # the ground station was told (UDP may drop a packet at this rate: check what was sent)
    fast_pair.stop()
    assert fast_pair.tlog is not None
    data = read_tlog(fast_pair.tlog, message_types=["STATUSTEXT", "SET_ATTITUDE_TARGET"])
    texts = list(data["STATUSTEXT"]["text"]) if "STATUSTEXT" in data else []
    assert sum("Offboard setpoints lost" in t for t in texts) == 1, texts
    # never before the timeout of the wall clock (the slower one here) after the last setpoint
    t_trip = next(t for t, x in zip(data["STATUSTEXT"].timestamp_us, texts, strict=True)
                  if "Offboard setpoints lost" in x)
    t_last = data["SET_ATTITUDE_TARGET"].timestamp_us.max()
    assert (t_trip - t_last) * 1e-6 >= LOSS_TIMEOUT_S - 0.01, (t_trip - t_last) * 1e-6
