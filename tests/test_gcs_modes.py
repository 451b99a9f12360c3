"""Sticks, vertical modes and ground-station etiquette, with no socket: messages go through the
real MAVLink codec as bytes (tests/test_fc_gcs.py's Bench)."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as mavlink

from fc.control.altitude import GRAVITY, AltitudeController, AltitudeGains, stick_climb_rate
from fc.core import AUTO_LAND, AUTO_LOITER, AUTO_TAKEOFF, MainMode, Vertical
from geometry import quaternion as qm
from tests.test_fc_gcs import Bench, acks, of_type, texts

ROLL20_Y = round(1000 * 20.0 / 35.0)  # 0.571 of MPC_MAN_TILT_MAX (35 deg)


@pytest.fixture
def b() -> Bench:
    bench = Bench()
    bench.telemetry()
    return bench


def sticks(b: Bench, x: int = 0, y: int = 0, z: int = 500, r: int = 0) -> list[object]:
    return [m for m, _ in b.send(mavlink.MAVLink_manual_control_message(1, x, y, z, r, 0))]


def altitude(b: Bench, alt: float, climb: float = 0.0) -> None:
    b.core.on_vertical(Vertical(b.t_sim, alt, climb, vel_ned=(0.0, 0.0, -climb)))


# -- MAVLink FTP -------------------------------------------------------------------------------


def test_ftp_is_answered_with_a_nak_at_once(b: Bench) -> None:
    """MAVProxy's parameter download opens @PARAM/param.pck: a NAK (FileNotFound) comes back
    at once, to the sender, with the request's sequence number + 1, session and opcode."""
    path = b"@PARAM/param.pck"
    req = bytes([7, 0, 3, 4, len(path), 0, 0, 0, 0, 0, 0, 0]) + path  # seq 7, session 3, Open
    msg = mavlink.MAVLink_file_transfer_protocol_message(0, 1, 1, list(req.ljust(251, b"\0")))
    out = b.send(msg)
    assert len(out) == 1
    reply, to_sender = out[0]
    assert to_sender and reply.get_type() == "FILE_TRANSFER_PROTOCOL"
    assert (reply.target_system, reply.target_component) == (255, 190)
    p = bytes(reply.payload)
    seq, session, opcode, size, req_opcode = p[0] | p[1] << 8, p[2], p[3], p[4], p[5]
    assert (seq, session, opcode, size, req_opcode) == (8, 3, 129, 1, 4)
    assert p[12] == 10  # ERR_FileNotFound
    # any other opcode: UnknownCommand; a request for another system: nothing
    other = bytes([1, 0, 0, 9] + [0] * 8)
    assert bytes(b.send(mavlink.MAVLink_file_transfer_protocol_message(
        0, 1, 1, list(other.ljust(251, b"\0"))))[0][0].payload)[12] == 7
    assert b.send(mavlink.MAVLink_file_transfer_protocol_message(
        0, 9, 1, list(req.ljust(251, b"\0")))) == []


# -- STATUSTEXT --------------------------------------------------------------------------------


@pytest.mark.parametrize("length", [1, 50, 51, 100, 137, 250])
def test_long_statustext_is_split_the_mavlink2_way_and_reassembles(b: Bench, length: int) -> None:
    text = "".join(chr(ord("a") + i % 26) for i in range(length))
    decoded = [b.gs_rx.decode(b.fc_tx.encode(m))[0] for m in b.gcs.statustexts(6, text)]
    if length <= 50:
        assert len(decoded) == 1 and decoded[0].id == 0 and decoded[0].text == text
        return
    ids = {m.id for m in decoded}
    assert len(ids) == 1 and ids != {0}
    assert [m.chunk_seq for m in decoded] == list(range(len(decoded)))
    assert all(len(m.text) == 50 for m in decoded[:-1]) and len(decoded[-1].text) < 50
    assert "".join(m.text for m in decoded) == text
    # the next long text gets another id
    assert b.gcs.statustexts(6, text)[0].id != decoded[0].id


def test_refusal_longer_than_50_characters_arrives_whole(b: Bench) -> None:
    out = b.command(mavlink.MAV_CMD_DO_SET_MODE, 1, MainMode.POSCTL, 0)
    chunks = [m for m in out if m.get_type() == "STATUSTEXT"]
    whole = "".join(m.text for m in chunks)
    assert len(chunks) > 1 and "not supported" in whole and whole.endswith("LAND")


# -- SYS_STATUS ----------------------------------------------------------------------------------


def test_sys_status_says_what_exists(b: Bench) -> None:
    fence = mavlink.MAV_SYS_STATUS_GEOFENCE
    rc = mavlink.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
    alt_ctl = mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    battery = mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
    s = b.gcs.make_message(mavlink.MAVLINK_MSG_ID_SYS_STATUS, b.t_sim)
    # no fence: never present or enabled, and healthy (no breach); no battery, said so
    assert not s.onboard_control_sensors_present & (fence | battery | rc | alt_ctl)
    assert not s.onboard_control_sensors_enabled & fence
    assert s.onboard_control_sensors_health & fence
    assert (s.voltage_battery, s.current_battery, s.battery_remaining) == (65535, -1, -1)
    altitude(b, 488.0)
    sticks(b)
    s = b.gcs.make_message(mavlink.MAVLINK_MSG_ID_SYS_STATUS, b.t_sim)
    assert s.onboard_control_sensors_present & rc and s.onboard_control_sensors_health & rc
    assert s.onboard_control_sensors_present & alt_ctl
    b.t_sim += 1.0
    b.t_wall += 1.0
    b.core.check_failsafes(b.t_wall)
    s = b.gcs.make_message(mavlink.MAVLINK_MSG_ID_SYS_STATUS, b.t_sim)
    assert s.onboard_control_sensors_present & rc and not s.onboard_control_sensors_health & rc


# -- sticks ----------------------------------------------------------------------------------------


def test_roll_stick_maps_to_tilt_as_px4(b: Bench) -> None:
    sticks(b, y=ROLL20_Y, z=560)
    r, p, _ = qm.to_euler(b.core.target.q)
    assert math.degrees(r) == pytest.approx(35.0 * ROLL20_Y / 1000, abs=1e-9)
    assert abs(p) < 1e-12
    assert b.core.target.thrust == pytest.approx(0.56)  # thrust straight through (STABILIZED)


def test_forward_stick_pitches_nose_down_and_tilt_is_capped(b: Bench) -> None:
    sticks(b, x=500)
    _, p, _ = qm.to_euler(b.core.target.q)
    assert math.degrees(p) == pytest.approx(-17.5, abs=1e-9)
    sticks(b, x=1000, y=1000)  # the corner: the tilt is limited to MPC_MAN_TILT_MAX
    tilt = qm.angle_between(qm.IDENTITY, b.core.target.q)
    assert math.degrees(tilt) == pytest.approx(35.0, abs=1e-9)


def test_yaw_stick_turns_the_heading_at_most_mpc_man_y_max(b: Bench) -> None:
    b.core.arm(b.t_wall)
    sticks(b, r=1000)
    b.telemetry(n=250)  # 0.5 s
    yaw = math.degrees(qm.to_euler(b.core.target.q)[2])
    assert yaw == pytest.approx(150.0 * 0.5, rel=0.02)
    sticks(b, r=0)
    held = qm.to_euler(b.core.target.q)[2]
    b.telemetry(n=100)
    assert qm.to_euler(b.core.target.q)[2] == pytest.approx(held, abs=1e-12)


def test_out_of_range_sticks_are_refused_and_counted(b: Bench) -> None:
    before = b.core.target
    for axes in ((1500, 0, 500, 0), (0, 0, 1001, 0), (0, 0, 32767, 0), (0, -1001, 500, 0)):
        sticks(b, *axes)
    assert b.core.target == before and b.core.sticks is None
    assert b.gcs.counters.refused_setpoints == 4


def test_stick_loss_lands_in_free_flight_and_holds_level_on_the_stand(b: Bench) -> None:
    b.core.arm(b.t_wall)
    sticks(b, y=ROLL20_Y)
    b.t_wall += 0.4
    b.telemetry(n=150)  # 0.3 s sim, 0.7 s wall: the sim clock has not passed COM_RC_LOSS_T
    assert b.core.main_mode == MainMode.STABILIZED
    b.telemetry(n=150)
    assert (b.core.main_mode, b.core.sub_mode) == (MainMode.AUTO, AUTO_LOITER)
    assert qm.angle_between(b.core.target.q, qm.IDENTITY) < 1e-9, "level"
    events = [e.text for e in b.core.take_events()]
    assert "Manual control lost: Mode: HOLD (level)" in events
    # with an altitude (free flight): LAND
    b2 = Bench()
    b2.telemetry()
    altitude(b2, 500.0)
    b2.core.arm(b2.t_wall)
    sticks(b2, y=ROLL20_Y)
    b2.t_wall += 1.0
    b2.telemetry(n=300)
    assert (b2.core.main_mode, b2.core.sub_mode) == (MainMode.AUTO, AUTO_LAND)


# -- take-off, land, ALTCTL ------------------------------------------------------------------------


def test_takeoff_reads_param7_as_amsl_as_px4(b: Bench) -> None:
    nan = math.nan
    out = b.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, nan, nan, nan, 500.0)
    assert acks(out)[0].result == mavlink.MAV_RESULT_DENIED  # no altitude yet
    assert any("no altitude" in t for t in texts(out))
    altitude(b, 488.0)
    out = b.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, nan, nan, nan, 498.0)
    assert acks(out)[0].result == mavlink.MAV_RESULT_ACCEPTED
    assert (b.core.main_mode, b.core.sub_mode) == (MainMode.AUTO, AUTO_TAKEOFF)
    assert b.core.takeoff_goal == 498.0
    b.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, nan, nan, nan, nan)
    assert b.core.takeoff_goal == pytest.approx(488.0 + 2.5)  # MIS_TAKEOFF_ALT
    b.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, nan, nan, nan, 10.0)  # below: stay
    assert b.core.takeoff_goal == 488.0
    assert "Already higher than takeoff altitude" in [e.text for e in b.core.take_events()]
    # COMMAND_INT carries param7 in z
    msg = mavlink.MAVLink_command_int_message(1, 1, 0, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0,
                                              0, 0, 0, nan, 0, 0, 495.0)
    assert of_type(b.send(msg), "COMMAND_ACK")[0].result == mavlink.MAV_RESULT_ACCEPTED
    assert b.core.takeoff_goal == 495.0
    out = b.command(mavlink.MAV_CMD_NAV_LAND)
    assert acks(out)[0].result == mavlink.MAV_RESULT_ACCEPTED
    assert b.core.mode_name() == "LAND"


def test_vertical_modes_are_refused_without_an_altitude(b: Bench) -> None:
    for main, sub in ((MainMode.ALTCTL, 0), (MainMode.AUTO, AUTO_LAND)):
        ok, reason = b.core.set_mode(main, sub)
        assert not ok and "no altitude" in reason


def test_altctl_stick_maps_to_climb_rate_with_dead_zone() -> None:
    up, dn, dz = 3.0, 1.5, 0.1
    assert stick_climb_rate(0.5, dz, up, dn) == 0.0
    assert stick_climb_rate(0.54, dz, up, dn) == 0.0  # inside the dead zone
    assert stick_climb_rate(1.0, dz, up, dn) == pytest.approx(up)
    assert stick_climb_rate(0.0, dz, up, dn) == pytest.approx(-dn)
    # continuous at the dead zone's edge
    assert stick_climb_rate(0.5 + dz / 2 + 1e-9, dz, up, dn) == pytest.approx(0.0, abs=1e-6)


def test_altitude_loop_climbs_at_the_limit_and_holds_against_a_wrong_hover_estimate() -> None:
    """A point mass under the loop's thrust: the climb rate reaches MPC_Z_VEL_MAX_UP, the hold
    converges on the setpoint although the hover estimate is 20 % low (the integrator)."""
    true_hover = 0.5
    ctl = AltitudeController(AltitudeGains(), hover=0.4)
    alt, vz, dt = 0.0, 0.0, 0.002
    for _ in range(int(6.0 / dt)):
        thrust = ctl.update(None, 3.0, alt, vz, 1.0, dt).thrust
        acc = GRAVITY * (thrust / true_hover - 1.0)
        vz += acc * dt
        alt += vz * dt
    assert vz == pytest.approx(3.0, abs=0.05)
    goal = alt + 5.0
    for _ in range(int(15.0 / dt)):
        thrust = ctl.update(goal, 0.0, alt, vz, 1.0, dt).thrust
        vz += GRAVITY * (thrust / true_hover - 1.0) * dt
        alt += vz * dt
    assert alt == pytest.approx(goal, abs=0.02) and abs(vz) < 0.01


def test_battery_draws_its_hover_current_and_its_voltage_sags_with_the_charge() -> None:
    from sitl.battery import BatteryModel, battery_status
    from sitl.vehicle import load_vehicle

    v = load_vehicle("iris")
    b = v.battery
    assert b is not None
    m = BatteryModel(b, v.mass * GRAVITY)
    full = m.voltage()
    for _ in range(600):
        m.step(v.mass * GRAVITY, 1.0)  # ten minutes of hover
    r = m.reading()
    assert r.current_a == pytest.approx(b.idle_current_a + b.hover_current_a)
    assert r.consumed_mah == pytest.approx(r.current_a * 600 / 3.6)
    assert r.remaining == pytest.approx(1 - r.consumed_mah / b.capacity_mah)
    assert r.voltage_v == pytest.approx(
        b.cells * (b.v_cell_empty + (b.v_cell_full - b.v_cell_empty) * r.remaining)
        - r.current_a * b.resistance_ohm)
    assert r.voltage_v < full
    m.step(2 * v.mass * GRAVITY, 1.0)  # twice the thrust: 2^1.5 the hover current
    assert m.current_a == pytest.approx(b.idle_current_a + b.hover_current_a * 2 ** 1.5)
    msg = battery_status(r, b.cells)
    assert sum(msg.voltages[: b.cells]) == pytest.approx(1000 * r.voltage_v, abs=b.cells)
    assert msg.voltages[b.cells] == 65535 and msg.battery_remaining == round(100 * r.remaining)


def test_a_disarmed_vehicle_falling_and_hitting_the_ground_says_so(b: Bench) -> None:
    alt, vz = 520.0, 0.0
    for _ in range(100):  # 2 s of free fall at 50 Hz, disarmed
        vz -= GRAVITY * 0.02
        alt += vz * 0.02
        altitude(b, alt, vz)
    altitude(b, alt, 0.0)  # the ground stops it
    said = [e.text for e in b.core.take_events()]
    assert said[0].startswith("Falling at ") and said[0].endswith("m/s: disarmed in the air")
    assert float(said[0].split()[2]) > 3.0
    assert said[1] == f"Hit the ground at {-vz:.1f} m/s"
    assert len(said) == 2, "each said once"


def test_a_scenario_step_is_flown_only_armed_and_in_a_mode_that_flies_it(b: Bench) -> None:
    from fc.start import step_not_flown

    assert step_not_flown(b.core) == "disarmed"
    b.core.arm(b.t_wall)
    assert step_not_flown(b.core) is None  # STABILIZED without sticks: the scenario flies
    assert b.core.set_mode(MainMode.AUTO, AUTO_LOITER)[0]
    assert step_not_flown(b.core) is None  # HOLD flies the target it is given
    altitude(b, 500.0)
    assert b.core.land()[0]
    assert step_not_flown(b.core) == "mode LAND"
    assert b.core.set_mode(MainMode.STABILIZED)[0]
    sticks(b, y=100)
    assert step_not_flown(b.core) == "the sticks fly STABILIZED"
