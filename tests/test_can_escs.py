"""sitl/can_escs.py: the source selection (pure) and the ESC nodes over python-can's virtual bus,
talking to the flight controller's CanOutput."""

from __future__ import annotations

import logging
import math
import time
import uuid
from collections.abc import Iterator

import pytest

from fc.link.can_output import CanOutput
from protocol import dronecan as dc
from sitl.can_escs import ESC_NODE_BASE, ActuatorSelector, CanEscs, EscModel
from sitl.vehicle import default_vehicle

PERIOD_US = 2000
TIMEOUT_S = 0.1
MAV = (0.1, 0.2, 0.3, 0.4)
CAN = (0.5, 0.6, 0.7, 0.8)


# ---------------------------------------------------------------------------------------------
# ActuatorSelector


def test_mavlink_mode_ignores_can() -> None:
    sel = ActuatorSelector("mavlink", TIMEOUT_S)
    for k in range(10):
        sel.on_can_command(CAN, k * PERIOD_US)
        assert sel.select(k * PERIOD_US, MAV, True, k * PERIOD_US) == (MAV, True)
    assert sel.source == "mavlink"


def test_can_mode_flies_on_can_and_spins_down_when_it_stops() -> None:
    sel = ActuatorSelector("can", TIMEOUT_S)
    assert sel.select(0, MAV, True, 0) == ((0.0,) * 4, False)  # no CAN command yet
    sel.on_can_command(CAN, 0)
    assert sel.select(0, MAV, True, 0) == (CAN, True)
    timeout_us = int(TIMEOUT_S * 1e6)
    assert sel.select(timeout_us, MAV, True, timeout_us) == (CAN, True)  # still fresh
    assert sel.select(timeout_us + PERIOD_US, MAV, True, timeout_us) == ((0.0,) * 4, False)
    assert [s[1:] for s in sel.switch_log] == [("none", "can"), ("can", "none")]
    # all zeros (the FC disarmed) means the ESCs stop
    sel.on_can_command((0.0,) * 4, 10 * timeout_us)
    assert sel.select(10 * timeout_us, MAV, True, 10 * timeout_us) == ((0.0,) * 4, False)


def test_auto_prefers_fresh_can_falls_back_to_mavlink_and_logs_each_switch(
        caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="sitl.can_escs")
    sel = ActuatorSelector("auto", TIMEOUT_S)
    timeout_periods = int(TIMEOUT_S * 1e6) // PERIOD_US
    got = []
    t = 0
    for k in range(600):
        t = k * PERIOD_US
        if 100 <= k < 300:  # CAN up from period 100 to 299
            sel.on_can_command(CAN, t)
        got.append(sel.select(t, MAV, True, t))
    assert all(g == (MAV, True) for g in got[:100])
    assert all(g == (CAN, True) for g in got[100:300 + timeout_periods])
    assert all(g == (MAV, True) for g in got[300 + timeout_periods + 1:])
    assert [s[1:] for s in sel.switch_log] == [("none", "mavlink"), ("mavlink", "can"),
                                               ("can", "mavlink")]
    assert sel.switch_log[1][0] == 100 * PERIOD_US
    assert sel.switch_log[2][0] == (300 + timeout_periods) * PERIOD_US  # stale after timeout
    assert sel.switches == 3
    lines = [r.getMessage() for r in caplog.records]
    assert sum("source mavlink -> can" in m for m in lines) == 1
    assert sum("source can -> mavlink" in m for m in lines) == 1


def test_cut_mavlink_keeps_auto_on_can_and_stops_a_mavlink_only_vehicle() -> None:
    cut_s = 0.5
    cut_us = int(cut_s * 1e6)
    auto = ActuatorSelector("auto", TIMEOUT_S, cut_mavlink_at_s=cut_s)
    mav_only = ActuatorSelector("mavlink", TIMEOUT_S, cut_mavlink_at_s=cut_s)
    for k in range(500):  # 1 s; HIL_ACTUATOR_CONTROLS keeps arriving every period
        t = k * PERIOD_US
        auto.on_can_command(CAN, t)
        a = auto.select(t, MAV, True, t)
        m = mav_only.select(t, MAV, True, t)
        assert a == (CAN, True)
        if t <= cut_us - PERIOD_US + TIMEOUT_S * 1e6:
            assert m == (MAV, True)  # held; the timeout counts from the last one before the cut
        else:
            assert m == ((0.0,) * 4, False)
    assert [s[1:] for s in auto.switch_log] == [("none", "can")]
    assert auto.mavlink_cut_periods == 250
    # without CAN, an auto vehicle with its MAVLink values cut falls silent as well
    lone = ActuatorSelector("auto", TIMEOUT_S, cut_mavlink_at_s=0.0)
    assert lone.select(0, MAV, True, 0) == ((0.0,) * 4, False)


def test_selector_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="--actuators"):
        ActuatorSelector("both")
    with pytest.raises(ValueError):
        ActuatorSelector("can", 0.0)
    with pytest.raises(ValueError):
        ActuatorSelector("can", 0.1, cut_mavlink_at_s=-1.0)


# ---------------------------------------------------------------------------------------------
# EscModel


def test_esc_model_reports_rpm_and_shaft_power_current() -> None:
    v = default_vehicle()
    model = EscModel()
    slow = model.status(v, 2, 300.0, 0.3)
    fast = model.status(v, 2, 900.0, 0.9)
    assert slow.esc_index == 2 and slow.rpm == round(300.0 * 60 / (2 * math.pi))
    assert fast.rpm == round(900.0 * 60 / (2 * math.pi))
    assert fast.current / slow.current == pytest.approx(27.0, rel=1e-2)  # P ~ omega^3
    assert fast.power_rating_pct == 90
    # what esc.Status can carry: float16 and the wire ranges
    assert dc.EscStatus.decode(fast.encode()).rpm == fast.rpm
    assert model.status(v, 0, 0.0, 0.0).current == 0.0


# ---------------------------------------------------------------------------------------------
# The ESC nodes on a bus, with the flight controller's CanOutput


@pytest.fixture
def bus_pair() -> Iterator[tuple[CanOutput, CanEscs]]:
    spec = f"virtual:escs-{uuid.uuid4().hex[:8]}"
    fc = CanOutput(spec, node_id=10).open()
    escs = CanEscs(spec, default_vehicle()).open()
    try:
        yield fc, escs
    finally:
        fc.close()
        escs.close()


def _quantised(m: tuple[float, ...]) -> tuple[float, ...]:
    return tuple(dc.raw_to_unit(dc.unit_to_raw(x)) for x in m)


def test_lockstep_wait_takes_the_command_of_each_period(
        bus_pair: tuple[CanOutput, CanEscs]) -> None:
    fc, escs = bus_pair
    for k in range(80):  # the FC answers period k: HIL (not here) and then the RawCommand
        m = (0.01 * k, 0.5, 1.0 - 0.01 * k, 0.25)
        fc.send_motors(m, True, k * 0.002)
        assert escs.wait_command(k, timeout_s=1.0)
        assert escs.command == _quantised(m)
    assert escs.stats.lockstep_timeouts == 0 and escs.stats.lockstep_resyncs == 0


def test_lockstep_wait_skips_a_late_command_of_the_previous_period(
        bus_pair: tuple[CanOutput, CanEscs]) -> None:
    fc, escs = bus_pair
    cmds = [(0.1 + 0.01 * k,) * 4 for k in range(10)]
    for k in range(4):
        fc.send_motors(cmds[k], True, k * 0.002)  # type: ignore[arg-type]
        assert escs.wait_command(k, timeout_s=1.0)
    # period 4: its RawCommand is late, the wait gives up (the previous command is held)
    assert not escs.wait_command(4, timeout_s=0.01)
    assert escs.command == _quantised(cmds[3])
    fc.send_motors(cmds[4], True, 4 * 0.002)  # type: ignore[arg-type]  # late, for period 4
    fc.send_motors(cmds[5], True, 5 * 0.002)  # type: ignore[arg-type]
    time.sleep(0.01)  # both are on the bus when period 5 looks
    assert escs.wait_command(5, timeout_s=1.0)
    assert escs.command == _quantised(cmds[5])  # the expected transfer ID, not the late one
    for k in range(6, 10):  # and in step from here on
        fc.send_motors(cmds[k], True, k * 0.002)  # type: ignore[arg-type]
        assert escs.wait_command(k, timeout_s=1.0)
        assert escs.command == _quantised(cmds[k])
    assert escs.stats.lockstep_timeouts == 1 and escs.stats.lockstep_resyncs == 0


def test_lockstep_wait_resyncs_to_a_restarted_sender(
        bus_pair: tuple[CanOutput, CanEscs]) -> None:
    fc, escs = bus_pair
    for k in range(5):
        fc.send_motors((0.2,) * 4, True, k * 0.002)
        assert escs.wait_command(k, timeout_s=1.0)
    fc._raw_tid = 17  # a restarted flight controller: transfer IDs from elsewhere
    fc.send_motors((0.3,) * 4, True, 0.01)
    assert escs.wait_command(5, timeout_s=0.05)  # not the expected ID: taken after the wait
    assert escs.stats.lockstep_resyncs == 1
    fc.send_motors((0.4,) * 4, True, 0.012)
    assert escs.wait_command(6, timeout_s=1.0) and escs.command == _quantised((0.4,) * 4)
    assert escs.stats.lockstep_timeouts == 1  # only the resync period waited in full


def test_poll_takes_the_newest_command(bus_pair: tuple[CanOutput, CanEscs]) -> None:
    fc, escs = bus_pair
    assert not escs.poll()
    for k in range(3):
        fc.send_motors((0.1 * (k + 1),) * 4, True, 0.0)  # type: ignore[arg-type]
    deadline = time.monotonic() + 3.0
    while escs.stats.raw_commands < 3 and time.monotonic() < deadline:
        escs.poll()
    assert escs.command == _quantised((0.3,) * 4)


def test_esc_nodes_publish_to_the_flight_controller(bus_pair: tuple[CanOutput, CanEscs]) -> None:
    fc, escs = bus_pair
    v = default_vehicle()
    speeds = (400.0, 500.0, 600.0, 700.0)
    commands = (0.4, 0.5, 0.6, 0.7)
    t_wall0 = time.monotonic()
    events: list[tuple[int, str]] = []
    n_periods = 1250  # 2.5 s of simulation time at 500 Hz
    for k in range(n_periods):
        escs.publish(k * PERIOD_US, speeds, commands)
        events += fc.service(k * PERIOD_US * 1e-6, t_wall0)
    deadline = time.monotonic() + 3.0
    while len(fc.escs) < 4 and time.monotonic() < deadline:
        events += fc.service(n_periods * PERIOD_US * 1e-6, t_wall0)
    nodes = [ESC_NODE_BASE + i for i in range(4)]
    assert fc.online_nodes == nodes
    assert sorted(text for _, text in events) == [f"CAN node {n} online" for n in nodes]
    for i in range(4):
        e = fc.escs[i]
        assert e.node_id == ESC_NODE_BASE + i
        assert e.rpm == round(speeds[i] * 60 / (2 * math.pi))
        assert e.current == pytest.approx(EscModel().status(v, i, speeds[i], 0).current,
                                          rel=2e-3)  # float16
    assert escs.stats.node_status_sent == 3 * 4  # t = 0, 1, 2 s, four nodes
    assert escs.stats.status_sent == 25 * 4  # 10 Hz for 2.5 s
    msg = fc.esc_status_message(2.5)
    assert msg is not None and msg.rpm == [fc.escs[i].rpm for i in range(4)]
