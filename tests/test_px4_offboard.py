"""The offboard driver's messages (protocol/offboard.py) against pymavlink's definitions and
PX4 v1.16.1's reading of them (mavlink_receiver.cpp, Commander.cpp, px4_custom_mode.h): packed
by one pymavlink codec, parsed back by another, read as PX4 reads them."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from protocol import offboard as ob

# PX4's MAVLink (common.xml at its pinned commit) has bit 5; this pymavlink's common has not
ATTITUDE_TARGET_TYPEMASK_THRUST_BODY_SET = getattr(
    mavlink, "ATTITUDE_TARGET_TYPEMASK_THRUST_BODY_SET", 32)


def _round_trip(msg: mavlink.MAVLink_message) -> mavlink.MAVLink_message:
    tx = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    rx = mavlink.MAVLink(None)
    out = rx.parse_buffer(msg.pack(tx))
    assert out is not None and len(out) == 1
    got: mavlink.MAVLink_message = out[0]
    assert got.get_type() == msg.get_type()
    return got


def _px4_reads_attitude_target(m: mavlink.MAVLink_message) -> dict[str, object]:
    """What handle_message_set_attitude_target makes of the message (v1.16.1)."""
    mask = m.type_mask
    attitude = not (mask & mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE)
    body_rates = not (mask & mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE) and not (
        mask & mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE)
    thrust_body = bool(mask & ATTITUDE_TARGET_TYPEMASK_THRUST_BODY_SET)
    yaw_ff = (math.nan if mask & mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
              else m.body_yaw_rate)
    thrust_z = (-m.thrust if not thrust_body
                and not mask & mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE else None)
    return {"attitude": attitude, "body_rates": body_rates, "yaw_sp_move_rate": yaw_ff,
            "thrust_body_z": thrust_z, "q_d": tuple(m.q)}


finite = st.floats(-1.0, 1.0, allow_nan=False)


@given(st.tuples(finite, finite, finite, finite).filter(
    lambda q: math.sqrt(sum(c * c for c in q)) > 1e-3), st.floats(-0.5, 1.5, allow_nan=False),
    st.integers(0, 2**32 - 1), st.integers(1, 255))
def test_attitude_target_is_an_attitude_and_thrust_setpoint_for_px4(
    q: tuple[float, float, float, float], thrust: float, t_ms: int, sysid: int
) -> None:
    got = _round_trip(ob.attitude_target(t_ms, q, thrust, sysid))
    px4 = _px4_reads_attitude_target(got)
    assert px4["attitude"] is True
    assert px4["body_rates"] is False  # else PX4 also publishes a rate setpoint
    assert math.isnan(float(px4["yaw_sp_move_rate"]))  # type: ignore[arg-type]
    assert got.target_system == sysid and got.target_component == 0
    assert got.time_boot_ms == t_ms
    n = math.sqrt(sum(c * c for c in q))
    assert px4["q_d"] == pytest.approx([c / n for c in q], abs=1e-6)
    assert px4["thrust_body_z"] == pytest.approx(-min(max(thrust, 0.0), 1.0), abs=1e-6)


def test_yaw_rate_is_px4s_yaw_feed_forward() -> None:
    got = _round_trip(ob.attitude_target(5, (1, 0, 0, 0), 0.5, 1, yaw_rate=0.7))
    px4 = _px4_reads_attitude_target(got)
    assert px4["yaw_sp_move_rate"] == pytest.approx(0.7)
    assert px4["body_rates"] is False


@pytest.mark.parametrize("q, thrust", [((0, 0, 0, 0), 0.5), ((1, 0, 0), 0.5),
                                       ((1, 0, 0, 0), math.nan), ((math.inf, 0, 0, 0), 0.5)])
def test_bad_setpoints_are_refused(q: tuple[float, ...], thrust: float) -> None:
    with pytest.raises(ValueError):
        ob.attitude_target(0, q, thrust, 1)


@pytest.mark.parametrize("name", sorted(mavutil.px4_map))
def test_set_mode_matches_pymavlinks_px4_mode_map(name: str) -> None:
    base, main, sub = mavutil.px4_map[name]
    got = _round_trip(ob.set_mode(3, main, sub))
    assert got.command == mavlink.MAV_CMD_DO_SET_MODE
    assert got.target_system == 3 and got.target_component == 1
    # Commander: base_mode & CUSTOM_MODE_ENABLED selects PX4's custom main/sub mode
    assert int(got.param1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert (int(got.param2), int(got.param3)) == (main, sub)
    # and the HEARTBEAT word PX4 reports in that mode reads back as the same mode
    word = ob.px4_custom_mode(main, sub)
    assert mavutil.interpret_px4_mode(base, word) == name
    assert ob.px4_mode(word) == ob.Px4Mode(main, sub)


def test_offboard_is_main_mode_6() -> None:
    assert mavutil.px4_map["OFFBOARD"][1] == ob.PX4_CUSTOM_MAIN_MODE_OFFBOARD
    assert ob.px4_mode(ob.px4_custom_mode(ob.PX4_CUSTOM_MAIN_MODE_OFFBOARD)).offboard


@pytest.mark.parametrize("arm, force", [(True, False), (False, False), (False, True)])
def test_arm_disarm(arm: bool, force: bool) -> None:
    got = _round_trip(ob.arm_disarm(2, arm, force))
    assert got.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    assert got.param1 == (1.0 if arm else 0.0)
    assert got.param2 == (21196.0 if force else 0.0)


@given(st.floats(0.1, 2000.0))
def test_message_interval(hz: float) -> None:
    got = _round_trip(ob.message_interval(1, mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, hz))
    assert got.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
    assert int(got.param1) == mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
    assert got.param2 == pytest.approx(1e6 / hz, rel=1e-6)  # float32 on the wire


def test_command_long_refuses_eight_params() -> None:
    with pytest.raises(ValueError):
        ob.command_long(1, 1, 400, *range(8))


def test_param_request_read_by_name() -> None:
    got = _round_trip(ob.param_request_read(4, "MC_ROLLRATE_MAX"))
    assert got.param_id == "MC_ROLLRATE_MAX" and got.param_index == -1
    assert (got.target_system, got.target_component) == (4, 1)
    with pytest.raises(ValueError):
        ob.param_request_read(1, "X" * 17)
