"""The ground-station protocol (fc/link/gcs.py) with no socket: messages go through the real MAVLink
codec as bytes (a ground station's packer, the flight controller's decoder) and back."""

from __future__ import annotations

import math
import struct
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from fc.core import AUTO_LOITER, FlightCore, MainMode
from fc.link.gcs import (
    CAPABILITIES,
    DEFAULT_INTERVALS_US,
    GcsProtocol,
    decode_param_value,
    encode_param_value,
    float32_decimal,
)
from fc.params.store import ParamStore
from geometry import quaternion as qm
from protocol.mavlink import MavCodec

GCS_SYS, GCS_COMP = 255, 190
LEVEL = qm.IDENTITY


class Bench:
    """A GcsProtocol with its core and store, fed bytes as a ground station would send them."""

    def __init__(self) -> None:
        self.store = ParamStore(None)
        self.core = FlightCore(self.store.attitude, self.store.config)
        self.saved = 0
        self.gcs = GcsProtocol(self.core, self.store, 1, on_params_changed=self._saved)
        self.gs = mavlink.MAVLink(None, srcSystem=GCS_SYS, srcComponent=GCS_COMP)
        self.fc_rx = MavCodec(1, 1)
        self.fc_tx = MavCodec(1, 1)
        self.gs_rx = MavCodec(GCS_SYS, GCS_COMP)
        self.t_sim = 0.0
        self.t_wall = 100.0

    def _saved(self) -> None:
        self.saved += 1

    def telemetry(self, q: qm.Quat = LEVEL, n: int = 5) -> None:
        """``n`` control periods of attitude telemetry (2 ms each, both clocks advance)."""
        for _ in range(n):
            self.t_sim += 0.002
            self.t_wall += 0.002
            self.core.on_attitude(self.t_sim, q, (0.0, 0.0, 0.0), self.t_wall)

    def packet(self, msg: Any) -> bytes:
        buf: bytes = msg.pack(self.gs)
        self.gs.seq = (self.gs.seq + 1) % 256
        return buf

    def send(self, msg: Any) -> list[tuple[Any, bool]]:
        """Send ``msg`` as bytes; return the replies, each re-encoded and decoded by the
        ground station (so every reply is a valid packet)."""
        return self.send_bytes(self.packet(msg))

    def send_bytes(self, buf: bytes) -> list[tuple[Any, bool]]:
        msgs = self.fc_rx.decode(buf)
        assert len(msgs) == 1, self.fc_rx.stats
        out = []
        for reply, to_sender in self.gcs.handle(msgs[0], self.t_sim, self.t_wall):
            back = self.gs_rx.decode(self.fc_tx.encode(reply))
            assert len(back) == 1
            out.append((back[0], to_sender))
        return out

    def command(
        self, cmd: int, *params: float, kind: str = "long", target: tuple[int, int] = (1, 1)
    ) -> list[Any]:
        p = [*params] + [0.0] * (7 - len(params))
        if kind == "long":
            msg = mavlink.MAVLink_command_long_message(target[0], target[1], cmd, 0, *p)
        else:
            msg = mavlink.MAVLink_command_int_message(
                target[0], target[1], 0, cmd, 0, 0, p[0], p[1], p[2], p[3], 0, 0, 0.0
            )
        return [m for m, _ in self.send(msg)]

    def setpoint(self, q: Any, thrust: float = 0.5, mask: int = 7, rates: Any = (0, 0, 0)) -> Any:
        return self.send(
            mavlink.MAVLink_set_attitude_target_message(
                0, 1, 1, mask, list(q), rates[0], rates[1], rates[2], thrust
            )
        )


def acks(msgs: list[Any]) -> list[Any]:
    return [m for m in msgs if m.get_type() == "COMMAND_ACK"]


def texts(msgs: list[Any]) -> list[str]:
    return [m.text for m in msgs if m.get_type() == "STATUSTEXT"]


def of_type(out: list[tuple[Any, bool]], kind: str) -> list[Any]:
    return [m for m, _ in out if m.get_type() == kind]


@pytest.fixture
def b() -> Bench:
    return Bench()


# -- parameter encoding ----------------------------------------------------------------------


@pytest.mark.parametrize("value", [0, 1, 2, 3, 7, 255, 65535, 2**31 - 1, -1, -2**31, 123456789])
def test_integers_travel_as_int32_bits(value: int) -> None:
    f, ptype = encode_param_value(value, is_int=True)
    assert ptype == mavlink.MAV_PARAM_TYPE_INT32
    assert struct.pack("<f", f) == struct.pack("<i", value)
    assert decode_param_value(f, ptype, is_int=True) == value


@pytest.mark.parametrize(
    ("ptype", "fmt", "value"),
    [
        (mavlink.MAV_PARAM_TYPE_INT8, "<bxxx", -5),
        (mavlink.MAV_PARAM_TYPE_UINT8, "<Bxxx", 200),
        (mavlink.MAV_PARAM_TYPE_INT16, "<hxx", -300),
        (mavlink.MAV_PARAM_TYPE_UINT16, "<Hxx", 60000),
        (mavlink.MAV_PARAM_TYPE_UINT32, "<I", 4_000_000_000),
    ],
)
def test_narrow_integer_types_decode_bytewise_with_their_sign(
    ptype: int, fmt: str, value: int
) -> None:
    (f,) = struct.unpack("<f", struct.pack(fmt, value))
    assert decode_param_value(f, ptype, is_int=True) == value


@pytest.mark.parametrize("typed", [0.8, 5.84e-06, 220.0, 0.0125, 1e-4, 0.3, 1100.0])
def test_float_params_keep_the_decimal_that_was_typed(typed: float) -> None:
    (as_f32,) = struct.unpack("<f", struct.pack("<f", typed))  # what PARAM_SET carries
    got = decode_param_value(as_f32, mavlink.MAV_PARAM_TYPE_REAL32, is_int=False)
    assert got == typed
    assert struct.pack("<f", got) == struct.pack("<f", as_f32)  # the same float32 bits
    assert math.isnan(float32_decimal(math.nan))


def test_param_value_of_an_int_param_is_bytewise_on_the_wire(b: Bench) -> None:
    out = b.send(mavlink.MAVLink_param_request_read_message(1, 1, b"ATT_CONTROLLER", -1))
    (pv,) = of_type(out, "PARAM_VALUE")
    assert pv.param_type == mavlink.MAV_PARAM_TYPE_INT32
    value = int(b.store.value("ATT_CONTROLLER"))
    assert struct.pack("<f", pv.param_value) == struct.pack("<i", value)


def test_param_set_of_an_int_param_bytewise_round_trip(b: Bench) -> None:
    (f,) = struct.unpack("<f", struct.pack("<i", 1))
    out = b.send(
        mavlink.MAVLink_param_set_message(1, 1, b"ATT_CONTROLLER", f, mavlink.MAV_PARAM_TYPE_INT32)
    )
    (pv,) = of_type(out, "PARAM_VALUE")
    assert b.store.value("ATT_CONTROLLER") == 1
    assert struct.pack("<f", pv.param_value) == struct.pack("<i", 1)
    assert pv.param_id == "ATT_CONTROLLER" and b.saved == 1


def test_param_set_of_a_float_is_stored_as_typed(b: Bench) -> None:
    out = b.send(
        mavlink.MAVLink_param_set_message(
            1, 1, b"COM_OF_LOSS_T", 0.8, mavlink.MAV_PARAM_TYPE_REAL32
        )
    )
    (pv,) = of_type(out, "PARAM_VALUE")
    assert b.store.value("COM_OF_LOSS_T") == 0.8
    assert b.core.config.setpoint_timeout_s == 0.8  # the core got it
    assert pv.param_value == pytest.approx(0.8)
    assert not out[0][1], "the new value goes to every ground station"


# -- parameter refusals ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "value", "ptype"),
    [
        ("COM_OF_LOSS_T", 1e6, mavlink.MAV_PARAM_TYPE_REAL32),  # out of range
        ("COM_OF_LOSS_T", -1.0, mavlink.MAV_PARAM_TYPE_REAL32),
        ("COM_OF_LOSS_T", math.nan, mavlink.MAV_PARAM_TYPE_REAL32),
        ("COM_OF_LOSS_T", math.inf, mavlink.MAV_PARAM_TYPE_REAL32),
        ("ATT_CONTROLLER", 0.5, mavlink.MAV_PARAM_TYPE_REAL32),  # not an integer
        ("ATT_CONTROLLER", 1.0, mavlink.MAV_PARAM_TYPE_INT32),  # C-cast 1.0 = 1065353216
    ],
)
def test_refused_param_set_answers_the_old_value(
    b: Bench, name: str, value: float, ptype: int
) -> None:
    old = b.store.value(name)
    out = b.send(mavlink.MAVLink_param_set_message(1, 1, name.encode(), value, ptype))
    (pv,) = of_type(out, "PARAM_VALUE")
    expected, _ = encode_param_value(old, b.store.spec(name).is_int)  # type: ignore[union-attr]
    assert struct.pack("<f", pv.param_value) == struct.pack("<f", expected)
    assert b.store.value(name) == old
    assert texts([m for m, _ in out]), "a refusal says why"
    assert b.gcs.counters.refused_params == 1 and b.saved == 0


def test_unknown_param_set_gets_statustext_only(b: Bench) -> None:
    out = b.send(mavlink.MAVLink_param_set_message(1, 1, b"NO_SUCH_PARAM", 1.0, 9))
    assert not of_type(out, "PARAM_VALUE")
    assert any("NO_SUCH_PARAM" in t for t in texts([m for m, _ in out]))
    assert b.gcs.counters.refused_params == 1


def test_param_request_read_by_name_and_by_index(b: Bench) -> None:
    for i, name in enumerate(b.store.names):
        (by_name,) = of_type(
            b.send(mavlink.MAVLink_param_request_read_message(1, 1, name.encode(), -1)),
            "PARAM_VALUE",
        )
        (by_index,) = of_type(
            b.send(mavlink.MAVLink_param_request_read_message(1, 1, b"", i)), "PARAM_VALUE"
        )
        assert by_name.param_id == by_index.param_id == name
        assert by_name.param_index == by_index.param_index == i
        assert by_name.param_count == len(b.store)
        assert struct.pack("<f", by_name.param_value) == struct.pack("<f", by_index.param_value)
    assert not b.send(mavlink.MAVLink_param_request_read_message(1, 1, b"", len(b.store)))
    assert not b.send(mavlink.MAVLink_param_request_read_message(1, 1, b"NOPE", -1))


def test_param_request_list_sends_every_parameter_once(b: Bench) -> None:
    out = of_type(b.send(mavlink.MAVLink_param_request_list_message(1, 1)), "PARAM_VALUE")
    assert [m.param_index for m in out] == list(range(len(b.store)))
    assert [m.param_id for m in out] == b.store.names
    assert {m.param_count for m in out} == {len(b.store)}
    for m in out:
        spec = b.store.spec(m.param_id)
        assert spec is not None
        got = decode_param_value(m.param_value, m.param_type, spec.is_int)
        assert got == pytest.approx(b.store.value(m.param_id), rel=1e-6)


def test_sixteen_character_param_id_round_trips() -> None:
    name = b"ABCDEFGHIJKLMNOP"
    mav = mavlink.MAVLink(None, 1, 1)
    buf = mavlink.MAVLink_param_value_message(name, 1.0, 9, 1, 0).pack(mav)
    (m,) = MavCodec(255, 190).decode(buf)
    assert m.param_id == name.decode()


# -- commands ----------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["long", "int"])
@pytest.mark.parametrize("target", [(7, 1), (1, 42)])
def test_commands_for_someone_else_are_ignored_and_counted(
    b: Bench, kind: str, target: tuple[int, int]
) -> None:
    b.telemetry()
    assert b.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, kind=kind, target=target) == []
    assert not b.core.armed
    assert b.gcs.counters.foreign_target == 1


@pytest.mark.parametrize("kind", ["long", "int"])
@pytest.mark.parametrize(
    ("cmd", "params"),
    [
        (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1,)),
        (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (0,)),
        (mavlink.MAV_CMD_DO_SET_MODE, (1, 6, 0)),
        (mavlink.MAV_CMD_DO_SET_MODE, (1, 3, 0)),
        (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (30, 100_000)),
        (mavlink.MAV_CMD_REQUEST_MESSAGE, (148,)),
        (mavlink.MAV_CMD_REQUEST_MESSAGE, (242,)),
        (mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, (1,)),
        (mavlink.MAV_CMD_NAV_TAKEOFF, ()),
        (31999, ()),
    ],
)
def test_every_command_for_us_gets_one_ack_with_its_id(
    b: Bench, kind: str, cmd: int, params: tuple[float, ...]
) -> None:
    b.telemetry()
    (ack,) = acks(b.command(cmd, *params, kind=kind))
    assert ack.command == cmd
    assert (ack.target_system, ack.target_component) == (GCS_SYS, GCS_COMP)


def test_unknown_command_is_unsupported(b: Bench) -> None:
    (ack,) = acks(b.command(31999))
    assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED
    assert b.gcs.counters.unsupported_commands == 1


def test_arm_prearm_checks(b: Bench) -> None:
    arm = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    # no telemetry yet
    out = b.command(arm, 1)
    assert acks(out)[0].result == mavlink.MAV_RESULT_DENIED
    assert any("telemetry" in t for t in texts(out))
    # tilted beyond COM_ARM_TILT
    tilt = math.radians(b.store.value("COM_ARM_TILT") + 5)
    b.telemetry(qm.from_euler(tilt, 0.0, 0.0))
    out = b.command(arm, 1)
    assert acks(out)[0].result == mavlink.MAV_RESULT_DENIED
    assert any("tilted" in t for t in texts(out))
    # level but stale (no telemetry for longer than COM_TEL_LOSS_T, failsafe not yet run)
    b.telemetry(LEVEL)
    b.t_wall += b.store.value("COM_TEL_LOSS_T") + 0.05
    out = b.command(arm, 1)
    assert acks(out)[0].result == mavlink.MAV_RESULT_DENIED
    assert any("stale" in t for t in texts(out))
    assert not b.core.armed
    # fresh and level: armed, and HEARTBEAT says so
    b.telemetry(LEVEL)
    assert acks(b.command(arm, 1))[0].result == mavlink.MAV_RESULT_ACCEPTED
    assert b.core.armed
    assert b.gcs.heartbeat().base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert acks(b.command(arm, 0))[0].result == mavlink.MAV_RESULT_ACCEPTED
    assert not b.core.armed
    assert not b.gcs.heartbeat().base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED


def test_force_arm_skips_the_checks(b: Bench) -> None:
    (ack,) = acks(b.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196))
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and b.core.armed


def custom(main: int, sub: int = 0) -> int:
    return (sub << 24) | (main << 16)


def test_heartbeat_in_px4_layout(b: Bench) -> None:
    hb = b.gcs.heartbeat()
    assert hb.type == mavlink.MAV_TYPE_QUADROTOR
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_GENERIC
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert hb.custom_mode == custom(MainMode.STABILIZED)
    b.telemetry()
    b.setpoint(LEVEL)  # OFFBOARD needs a live setpoint stream
    for main, sub in ((6, 0), (4, AUTO_LOITER), (7, 0)):
        (ack,) = acks(b.command(mavlink.MAV_CMD_DO_SET_MODE, 1, main, sub))
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED
        hb = b.gcs.heartbeat()
        assert hb.custom_mode == custom(main, sub)
        assert (hb.custom_mode >> 16) & 0xFF == main and hb.custom_mode >> 24 == sub


@pytest.mark.parametrize(
    ("main", "sub"), [(1, 0), (2, 0), (3, 0), (4, 4), (4, 2), (5, 0), (99, 0)]
)
def test_unsupported_modes_are_denied_and_said(b: Bench, main: int, sub: int) -> None:
    b.telemetry()
    before = b.gcs.heartbeat().custom_mode
    out = b.command(mavlink.MAV_CMD_DO_SET_MODE, 1, main, sub)
    assert acks(out)[0].result == mavlink.MAV_RESULT_DENIED
    assert texts(out)
    assert b.gcs.heartbeat().custom_mode == before


def test_set_mode_without_custom_flag_is_denied(b: Bench) -> None:
    out = b.command(mavlink.MAV_CMD_DO_SET_MODE, 0, 6, 0)
    assert acks(out)[0].result == mavlink.MAV_RESULT_DENIED and texts(out)
    assert b.core.main_mode == MainMode.STABILIZED


def test_offboard_needs_a_live_setpoint_stream(b: Bench) -> None:
    b.telemetry()
    (ack,) = acks(b.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0))
    assert ack.result == mavlink.MAV_RESULT_DENIED
    assert b.core.main_mode == MainMode.STABILIZED
    b.setpoint(LEVEL)
    b.t_sim += 1.0
    b.t_wall += 1.0  # the stream stopped on both clocks: still refused
    (ack,) = acks(b.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0))
    assert ack.result == mavlink.MAV_RESULT_DENIED
    b.setpoint(LEVEL)
    (ack,) = acks(b.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0))
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert b.core.main_mode == MainMode.OFFBOARD


def test_heartbeat_is_due_at_once_after_a_mode_change(b: Bench) -> None:
    b.telemetry()
    kinds = [m.get_type() for m in b.gcs.streams(b.t_sim, b.t_wall)]
    assert "HEARTBEAT" in kinds
    b.t_wall += 0.01
    assert "HEARTBEAT" not in [m.get_type() for m in b.gcs.streams(b.t_sim, b.t_wall)]
    b.setpoint(LEVEL)
    b.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0)
    hbs = [m for m in b.gcs.streams(b.t_sim, b.t_wall) if m.get_type() == "HEARTBEAT"]
    assert hbs and hbs[0].custom_mode == custom(6)


# -- requests and streams ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("cmd", "p1"),
    [(mavlink.MAV_CMD_REQUEST_MESSAGE, 148), (mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)],
)
def test_autopilot_version_has_the_capability_bits(b: Bench, cmd: int, p1: float) -> None:
    out = b.command(cmd, p1)
    assert acks(out)[0].result == mavlink.MAV_RESULT_ACCEPTED
    (av,) = [m for m in out if m.get_type() == "AUTOPILOT_VERSION"]
    for bit in (8192, 16, 8, 4, 64):  # MAVLINK2, PARAM_ENCODE_BYTEWISE, COMMAND_INT, MISSION_INT,
        assert av.capabilities & bit, bit  # SET_ATTITUDE_TARGET
    assert av.capabilities == CAPABILITIES


def test_home_position_is_denied_without_a_position_estimate(b: Bench) -> None:
    b.telemetry()
    out = b.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 242, math.nan, math.nan)
    assert [m.get_type() for m in out] == ["COMMAND_ACK"]
    assert out[0].result == mavlink.MAV_RESULT_DENIED


def test_request_message_unknown_is_unsupported_known_is_sent(b: Bench) -> None:
    (ack,) = acks(b.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 9999))
    assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED
    # attitude before any telemetry: known but not available
    (ack,) = acks(b.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 30))
    assert ack.result == mavlink.MAV_RESULT_DENIED
    b.telemetry(qm.from_euler(0.1, -0.05, 0.3))
    out = b.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 30)
    (att,) = [m for m in out if m.get_type() == "ATTITUDE"]
    assert att.roll == pytest.approx(0.1, abs=1e-6) and att.yaw == pytest.approx(0.3, abs=1e-6)


def count_streamed(b: Bench, kind: str, seconds: float) -> int:
    n = 0
    for _ in range(int(round(seconds / 0.002))):
        b.telemetry(n=1)
        n += sum(1 for m in b.gcs.streams(b.t_sim, b.t_wall) if m.get_type() == kind)
    return n


def test_set_message_interval_changes_a_stream_rate(b: Bench) -> None:
    b.telemetry()
    default_hz = 1e6 / DEFAULT_INTERVALS_US[mavlink.MAVLINK_MSG_ID_ATTITUDE]
    assert abs(count_streamed(b, "ATTITUDE", 2.0) - 2.0 * default_hz) <= 1
    (ack,) = acks(b.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 200_000))
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    count_streamed(b, "ATTITUDE", 0.3)  # let the old phase run out
    assert abs(count_streamed(b, "ATTITUDE", 2.0) - 2.0 * 5.0) <= 1
    acks(b.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 30, -1))
    assert count_streamed(b, "ATTITUDE", 1.0) == 0
    acks(b.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 0))
    assert abs(count_streamed(b, "ATTITUDE", 2.0) - 2.0 * default_hz) <= 1
    (ack,) = acks(b.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 100_000))
    assert ack.result == mavlink.MAV_RESULT_DENIED
    (ack,) = acks(b.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 30, math.nan))
    assert ack.result == mavlink.MAV_RESULT_DENIED


def test_extended_sys_state_is_streamed_and_its_rate_settable(b: Bench) -> None:
    (ack,) = acks(b.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 245, 1_000_000))
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    b.telemetry()
    ext = [m for m in b.gcs.streams(b.t_sim, b.t_wall) if m.get_type() == "EXTENDED_SYS_STATE"]
    assert ext and ext[0].landed_state == mavlink.MAV_LANDED_STATE_UNDEFINED


def test_sys_status_does_not_claim_a_battery(b: Bench) -> None:
    b.telemetry()
    st = b.gcs.make_message(mavlink.MAVLINK_MSG_ID_SYS_STATUS, b.t_sim)
    assert st is not None
    assert st.voltage_battery == 65535 and st.current_battery == -1
    assert st.battery_remaining == -1


def test_mission_request_list_gets_count_zero(b: Bench) -> None:
    out = b.send(mavlink.MAVLink_mission_request_list_message(1, 1, 0))
    (mc,) = of_type(out, "MISSION_COUNT")
    assert mc.count == 0 and (mc.target_system, mc.target_component) == (GCS_SYS, GCS_COMP)
    assert out[0][1]
    assert not b.send(mavlink.MAVLink_mission_request_list_message(9, 1, 0))
    assert b.gcs.counters.foreign_target == 1


def test_ping_is_answered_to_the_sender(b: Bench) -> None:
    out = b.send(mavlink.MAVLink_ping_message(123456, 7, 0, 0))
    (p,) = of_type(out, "PING")
    assert (p.time_usec, p.seq, p.target_system, p.target_component) == (123456, 7, 255, 190)
    assert not b.send(mavlink.MAVLink_ping_message(1, 1, 1, 1)), "a reply is not a request"


# -- setpoints ---------------------------------------------------------------------------------


def offboard(b: Bench) -> None:
    b.telemetry()
    b.setpoint(LEVEL, 0.5)
    (ack,) = acks(b.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0))
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED


TARGET = qm.from_euler(math.radians(20), math.radians(-10), math.radians(45))


@pytest.mark.parametrize(
    "q",
    [
        (math.nan, 0.0, 0.0, 0.0),
        (1.0, math.inf, 0.0, 0.0),
        (0.0, 0.0, 0.0, 0.0),
        (1.2, 0.0, 0.0, 0.0),
        (0.5, 0.5, 0.0, 0.0),
    ],
)
def test_bad_quaternion_is_refused_and_target_unchanged(b: Bench, q: Any) -> None:
    offboard(b)
    b.setpoint(TARGET, 0.6)
    before = b.core.target
    out = b.setpoint(q, 0.5)
    assert texts([m for m, _ in out])
    assert b.core.target == before
    assert b.gcs.counters.refused_setpoints == 1


@pytest.mark.parametrize("thrust", [-0.01, 1.01, math.nan, math.inf])
def test_thrust_outside_0_1_is_refused(b: Bench, thrust: float) -> None:
    offboard(b)
    b.setpoint(TARGET, 0.6)
    before = b.core.target
    out = b.setpoint(LEVEL, thrust)
    assert texts([m for m, _ in out]) and b.core.target == before


def test_setpoint_is_flown_in_offboard_normalized(b: Bench) -> None:
    offboard(b)
    slightly_off = tuple(1.02 * c for c in TARGET)
    assert b.setpoint(slightly_off, 0.6) == []
    assert qm.angle_between(b.core.target.q, TARGET) < 1e-6
    assert qm.norm(b.core.target.q) == pytest.approx(1.0)
    assert b.core.target.thrust == pytest.approx(0.6)


def test_thrust_ignored_when_bit_64_set(b: Bench) -> None:
    offboard(b)
    b.setpoint(LEVEL, 0.6)
    b.setpoint(TARGET, 0.9, mask=7 | 64)
    assert qm.angle_between(b.core.target.q, TARGET) < 1e-6
    assert b.core.target.thrust == pytest.approx(0.6)
    b.setpoint(TARGET, math.nan, mask=7 | 64)  # a masked field is not checked either
    assert b.core.target.thrust == pytest.approx(0.6)


def test_body_rates_are_feed_forward_unless_masked(b: Bench) -> None:
    offboard(b)
    rates = (0.1, -0.2, 0.3)
    b.setpoint(TARGET, 0.5, mask=0, rates=rates)
    assert b.core.target.w_ff == pytest.approx(rates)
    b.setpoint(TARGET, 0.5, mask=1 | 4, rates=rates)  # only pitch rate used
    assert b.core.target.w_ff == pytest.approx((0.0, -0.2, 0.0))
    b.setpoint(TARGET, 0.5, mask=7, rates=rates)
    assert b.core.target.w_ff == (0.0, 0.0, 0.0)
    before = b.core.target
    out = b.setpoint(TARGET, 0.5, mask=0, rates=(math.nan, 0, 0))
    assert texts([m for m, _ in out]) and b.core.target == before


def test_attitude_ignored_keeps_q(b: Bench) -> None:
    offboard(b)
    b.setpoint(TARGET, 0.5)
    b.setpoint((0.0, 0.0, 0.0, 0.0), 0.7, mask=7 | 128)  # q not looked at
    assert qm.angle_between(b.core.target.q, TARGET) < 1e-6
    assert b.core.target.thrust == pytest.approx(0.7)


def test_setpoint_before_offboard_is_flown_only_after_the_switch(b: Bench) -> None:
    b.telemetry()
    b.setpoint(TARGET, 0.6)
    assert qm.angle_between(b.core.target.q, LEVEL) < 1e-9, "not flown outside OFFBOARD"
    b.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0)
    assert qm.angle_between(b.core.target.q, TARGET) < 1e-6
    assert b.core.target.thrust == pytest.approx(0.6)


def test_setpoint_with_thrust_body_extension_is_accepted(b: Bench) -> None:
    """MAVSDK's SET_ATTITUDE_TARGET carries ``thrust_body`` (3 floats), unknown to the
    installed common.xml: the packet must still decode, and ``thrust`` is flown."""
    offboard(b)
    cls = mavlink.MAVLink_set_attitude_target_message
    payload = cls.unpacker.pack(
        0, TARGET[0], TARGET[1], TARGET[2], TARGET[3], 0.0, 0.0, 0.0, 0.6, 1, 1, 7
    ) + struct.pack("<3f", 0.0, 0.1, -0.6)
    header = struct.pack("<BBBBBBBHB", 253, len(payload), 0, 0, 0, GCS_SYS, GCS_COMP, cls.id, 0)
    crc = mavlink.x25crc(header[1:] + payload + bytes([cls.crc_extra])).crc
    assert b.send_bytes(header + payload + struct.pack("<H", crc)) == []
    assert qm.angle_between(b.core.target.q, TARGET) < 1e-5
    assert b.core.target.thrust == pytest.approx(0.6)


def test_setpoint_for_someone_else_is_ignored(b: Bench) -> None:
    offboard(b)
    msg = mavlink.MAVLink_set_attitude_target_message(0, 3, 1, 7, list(TARGET), 0, 0, 0, 0.6)
    assert b.send(msg) == []
    assert qm.angle_between(b.core.target.q, LEVEL) < 1e-9
    assert b.gcs.counters.foreign_target == 1
