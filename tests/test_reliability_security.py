"""Who may command the vehicle, end to end with real processes (real time, test stand).

- Hostile values in valid messages (NaN, inf, zero and non-unit quaternions, thrust outside
  [0, 1], unknown and out-of-range parameters, non-finite command parameters, commands for
  another system ID): each is refused, reported (STATUSTEXT / DENIED / the kept value) and
  counted in SYS_STATUS, and nothing changes (target, mode, arming, parameter file).
- MAVLink 2 signing (``--signing-key``): unsigned, wrong-key and replayed commands, setpoints
  and parameter writes are rejected and counted (SYS_STATUS ``errors_comm``), each one tested;
  unsigned HEARTBEATs are still accepted.
- Every socket of both processes binds to 127.0.0.1 by default.
"""

from __future__ import annotations

import hashlib
import math
import os
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import psutil
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from geometry import quaternion as qm  # noqa: E402
from protocol.tlog import read_tlog  # noqa: E402
from tests.reliability_util import (  # noqa: E402
    Gcs,
    Procs,
    angle_deg,
    free_ports,
    processes,
    record,
    sim_argv,
)

NAN, INF = float("nan"), float("inf")
GOOD_Q = qm.from_euler(math.radians(10.0), 0.0, 0.0)
GOOD_THRUST = 0.52


def _fc_argv(sim_port: int, gcs_port: int, fc_local: int, tmp: Path, *extra: str) -> list[str]:
    return ["-m", "fc", "--sim", f"udpout:127.0.0.1:{sim_port}",
            "--gcs", f"{gcs_port}:{fc_local}", "--tlog", str(tmp / "fc.tlog"),
            "--params", str(tmp / "fc.parm"), *extra]


@contextmanager
def flying(tmp: Path, key: bytes | None = None,
           fc_extra: tuple[str, ...] = ()) -> Iterator[tuple[Procs, Gcs, int]]:
    """Simulator (real time, stand) + FC; yields (processes, a ground station, FC port)."""
    sim_port, gcs_port, fc_local = free_ports(3)
    with processes(tmp) as procs:
        procs.start("sim", sim_argv(sim_port, lockstep=False))
        time.sleep(0.2)
        procs.start("fc", _fc_argv(sim_port, gcs_port, fc_local, tmp, *fc_extra))
        gcs = Gcs(gcs_port, ("127.0.0.1", fc_local), key=key)
        try:
            hb = gcs.recv("HEARTBEAT", 10.0, lambda m: m.get_srcComponent() == 1)
            assert hb is not None, procs.logs()
            # the vehicle reports its attitude: telemetry flows, so arming is not denied for
            # the lack of it (the FC announces itself before the simulator answers)
            assert gcs.recv("ATTITUDE", 10.0) is not None, procs.logs()
            yield procs, gcs, fc_local
        finally:
            gcs.close()


def setpoint(q: tuple[float, ...] = GOOD_Q, thrust: float = GOOD_THRUST, mask: int = 7,
             rates: tuple[float, float, float] = (0.0, 0.0, 0.0),
             target: int = 1) -> mavlink.MAVLink_message:
    return mavlink.MAVLink_set_attitude_target_message(0, target, 1, mask, list(q), rates[0],
                                                       rates[1], rates[2], thrust)


def command(cmd: int, *p: float, target: int = 1) -> mavlink.MAVLink_message:
    params = list(p) + [0.0] * (7 - len(p))
    return mavlink.MAVLink_command_long_message(target, 1, cmd, 0, *params)


def param_set(name: bytes, value: float, target: int = 1) -> mavlink.MAVLink_message:
    return mavlink.MAVLink_param_set_message(target, 1, name, value,
                                             mavlink.MAV_PARAM_TYPE_REAL32)


class Streamer:
    """Streams a good setpoint at 20 Hz from ``gcs`` whenever ``tick()`` is called."""

    def __init__(self, gcs: Gcs) -> None:
        self.gcs = gcs
        self.last = 0.0

    def __call__(self) -> None:
        now = time.monotonic()
        if now - self.last >= 0.05:
            self.gcs.send(setpoint())
            self.last = now


def arm_offboard(gcs: Gcs, tick: Callable[[], None]) -> None:
    ack = _cmd(gcs, command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1), tick)
    assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED
    tick()
    ack = _cmd(gcs, command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0), tick)
    assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert gcs.recv("HEARTBEAT", 3.0, lambda m: (m.custom_mode >> 16) & 0xFF == 6, tick)


def _cmd(gcs: Gcs, msg: mavlink.MAVLink_message, tick: Callable[[], None] | None = None):  # type: ignore[no-untyped-def]
    gcs.send(msg)
    return gcs.recv("COMMAND_ACK", 3.0, lambda m: m.command == msg.command, tick)


def sys_status(gcs: Gcs, tick: Callable[[], None] | None = None):  # type: ignore[no-untyped-def]
    gcs.collect(0.3, tick)  # drop what is queued: the next SYS_STATUS is fresh
    m = gcs.recv("SYS_STATUS", 3.0, tick=tick)
    assert m is not None
    return m


def read_param(gcs: Gcs, name: bytes, tick: Callable[[], None] | None = None) -> float:
    gcs.send(mavlink.MAVLink_param_request_read_message(1, 1, name, -1))
    pv = gcs.recv("PARAM_VALUE", 3.0, lambda m: m.param_id == name.decode(), tick)
    assert pv is not None
    return float(pv.param_value)


def state_unchanged(gcs: Gcs, tick: Callable[[], None], seconds: float = 0.4) -> list[str]:
    """What changed over ``seconds``: target, thrust, mode, arming (empty = nothing)."""
    problems = []
    for m in gcs.collect(seconds, tick):
        t = m.get_type()  # type: ignore[attr-defined]
        if t == "ATTITUDE_TARGET":
            if not all(math.isfinite(c) for c in m.q) or angle_deg(tuple(m.q), GOOD_Q) > 0.01:  # type: ignore[attr-defined]
                problems.append(f"target changed to {list(m.q)}")  # type: ignore[attr-defined]
            if abs(m.thrust - GOOD_THRUST) > 1e-6:  # type: ignore[attr-defined]
                problems.append(f"thrust changed to {m.thrust}")  # type: ignore[attr-defined]
        elif t == "HEARTBEAT" and m.get_srcComponent() == 1:  # type: ignore[attr-defined]
            if not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED:  # type: ignore[attr-defined]
                problems.append("disarmed")
            if (m.custom_mode >> 16) & 0xFF != 6:  # type: ignore[attr-defined]
                problems.append(f"mode changed to {m.custom_mode >> 16}")  # type: ignore[attr-defined]
    return problems


def refused_count(m) -> int:  # type: ignore[no-untyped-def]
    """The FC reports refused setpoints/params/foreign commands in SYS_STATUS (errors_count1;
    docs/FLIGHT_CONTROLLER.md says drop_rate_comm): read both, whichever carries it."""
    return int(m.errors_count1) + int(m.drop_rate_comm)


@pytest.mark.slow
def test_hostile_values_are_refused_reported_and_change_nothing(tmp_path: Path) -> None:
    with flying(tmp_path) as (procs, gcs, _port):
        tick = Streamer(gcs)
        arm_offboard(gcs, tick)
        # an accepted change first, so that the parameter file exists
        gcs.send(param_set(b"COM_OF_LOSS_T", 0.6))
        assert gcs.recv("PARAM_VALUE", 3.0, lambda m: m.param_id == "COM_OF_LOSS_T", tick)
        parm = tmp_path / "fc.parm"
        assert parm.exists()
        parm_bytes, parm_mtime = parm.read_bytes(), parm.stat().st_mtime_ns
        assert gcs.recv("ATTITUDE_TARGET", 2.0, tick=tick) is not None
        before = sys_status(gcs, tick)
        refused = 0
        outcomes: dict[str, str] = {}

        # setpoints: refused with a STATUSTEXT to the sender, target unchanged
        hostile_setpoints = {
            "q NaN": setpoint(q=(NAN, 0, 0, 0)), "q inf": setpoint(q=(INF, 0, 0, 0)),
            "q zero": setpoint(q=(0, 0, 0, 0)), "q norm 2": setpoint(q=(2, 0, 0, 0)),
            "q norm 0.71": setpoint(q=(0.5, 0.5, 0, 0)),
            "thrust -0.1": setpoint(thrust=-0.1), "thrust 1.5": setpoint(thrust=1.5),
            "thrust NaN": setpoint(thrust=NAN), "thrust inf": setpoint(thrust=INF),
            "rates NaN": setpoint(mask=0, rates=(NAN, 0, 0)),
            "rates 1e6": setpoint(mask=0, rates=(0, 1e6, 0)),
        }
        for name, msg in hostile_setpoints.items():
            gcs.send(msg)
            st = gcs.recv("STATUSTEXT", 2.0, lambda m: "refused" in m.text.lower(), tick)
            assert st is not None, f"{name}: no refusal reported"
            assert state_unchanged(gcs, tick, 0.2) == [], name
            refused += 1
            outcomes[f"SET_ATTITUDE_TARGET {name}"] = st.text

        # parameters: unknown refused; out of range and non-finite answered with the old value
        gcs.send(param_set(b"NO_SUCH_PARAM", 1.0))
        st = gcs.recv("STATUSTEXT", 2.0, lambda m: "NO_SUCH_PARAM" in m.text, tick)
        assert st is not None
        outcomes["PARAM_SET unknown"] = st.text
        refused += 1
        for value in (NAN, INF, -INF, 1e6, -1.0, 0.0):
            gcs.send(param_set(b"COM_OF_LOSS_T", value))
            pv = gcs.recv("PARAM_VALUE", 2.0, lambda m: m.param_id == "COM_OF_LOSS_T", tick)
            assert pv is not None and abs(pv.param_value - 0.6) < 1e-6, (value, pv)
            st = gcs.recv("STATUSTEXT", 2.0, lambda m: "Refused" in m.text, tick)
            assert st is not None, value
            outcomes[f"PARAM_SET COM_OF_LOSS_T {value}"] = f"kept 0.6; {st.text}"
            refused += 1
        assert read_param(gcs, b"COM_OF_LOSS_T", tick) == pytest.approx(0.6)
        assert parm.read_bytes() == parm_bytes and parm.stat().st_mtime_ns == parm_mtime

        # non-finite or absurd command parameters: DENIED, nothing changes
        for name, msg in {
            "arm param1 NaN": command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, NAN),
            "arm param1 0.5": command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.5),
            "mode NaN": command(mavlink.MAV_CMD_DO_SET_MODE, NAN, NAN, NAN),
            "mode 1e9": command(mavlink.MAV_CMD_DO_SET_MODE, 1, 1e9, 0),
            "mode inf": command(mavlink.MAV_CMD_DO_SET_MODE, 1, INF, 0),
            "interval NaN": command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, NAN, NAN),
        }.items():
            ack = _cmd(gcs, msg, tick)
            assert ack is not None and ack.result == mavlink.MAV_RESULT_DENIED, name
            assert state_unchanged(gcs, tick, 0.2) == [], name
            outcomes[f"COMMAND_LONG {name}"] = "DENIED"

        # commands, setpoints and parameter writes for another system: ignored, counted
        for name, msg in {
            "disarm for sysid 42": command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196,
                                           target=42),
            "mode STABILIZED for sysid 42": command(mavlink.MAV_CMD_DO_SET_MODE, 1, 7, 0,
                                                    target=42),
            "setpoint for sysid 42": setpoint(q=(1, 0, 0, 0), target=42),
            "param for sysid 42": param_set(b"COM_OF_LOSS_T", 0.9, target=42),
        }.items():
            gcs.send(msg)
            replies = [m for m in gcs.collect(0.3, tick)
                       if m.get_type() in ("COMMAND_ACK", "PARAM_VALUE")]  # type: ignore[attr-defined]
            assert replies == [], (name, replies)
            assert state_unchanged(gcs, tick, 0.2) == [], name
            outcomes[name] = "ignored (no reply)"
            refused += 1
        assert read_param(gcs, b"COM_OF_LOSS_T", tick) == pytest.approx(0.6)

        after = sys_status(gcs, tick)
        assert refused_count(after) - refused_count(before) == refused
        assert after.errors_comm == before.errors_comm  # valid frames: not malformed
        # still flying the good target
        att = gcs.recv("ATTITUDE_QUATERNION", 3.0, tick=tick)
        assert att is not None
        assert angle_deg((att.q1, att.q2, att.q3, att.q4), GOOD_Q) < 2.0
        assert procs.procs["fc"].poll() is None
    assert "Traceback" not in procs.log("fc")
    delta = refused_count(after) - refused_count(before)
    record("hostile_values", {"refused_and_counted": refused, "outcomes": outcomes,
                              "refused_counter_delta": delta})


def _signed(key: bytes, sysid: int = 255, compid: int = 190) -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = 0
    mav.signing.timestamp = int((time.time() - 1420070400) * 100000)
    return mav


@pytest.mark.slow
def test_signing_rejects_unsigned_wrong_key_and_replayed(tmp_path: Path) -> None:
    key_file = tmp_path / "signing.key"
    key_file.write_text("correct horse battery staple\n")
    key = hashlib.sha256(b"correct horse battery staple").digest()
    wrong = hashlib.sha256(b"wrong key").digest()
    with flying(tmp_path, key=key, fc_extra=("--signing-key", str(key_file))) as (procs, gcs,
                                                                                   fc_port):
        tick = Streamer(gcs)
        dest = ("127.0.0.1", fc_port)
        # attackers, each on its own socket: the same identity as the ground station
        unsigned = Gcs(0, dest)
        wrong_key = Gcs(0, dest, key=wrong)
        attacks = 0
        outcomes: dict[str, str] = {}
        try:
            # the FC signs what it sends: the ground station verified the HEARTBEAT already
            assert gcs.bad == 0
            before = sys_status(gcs, tick)

            # -- parameter writes
            captured_param = gcs.send(param_set(b"COM_OF_LOSS_T", 0.6))
            assert gcs.recv("PARAM_VALUE", 3.0, lambda m: abs(m.param_value - 0.6) < 1e-6)
            gcs.send(param_set(b"COM_OF_LOSS_T", 0.7))
            assert gcs.recv("PARAM_VALUE", 3.0, lambda m: abs(m.param_value - 0.7) < 1e-6)
            for name, send in (
                ("unsigned", lambda: unsigned.send(param_set(b"COM_OF_LOSS_T", 0.9))),
                ("wrong key", lambda: wrong_key.send(param_set(b"COM_OF_LOSS_T", 0.9))),
                ("replayed", lambda: unsigned.send_raw(captured_param)),
            ):
                send()
                attacks += 1
                pv = gcs.recv("PARAM_VALUE", 0.5)
                assert pv is None, f"{name} parameter write answered: {pv}"
                assert read_param(gcs, b"COM_OF_LOSS_T") == pytest.approx(0.7), name
                outcomes[f"PARAM_SET {name}"] = "rejected, value kept"

            # a forged packet with a far-future timestamp must not lock the real sender out
            wrong_key.mav.signing.timestamp += 100_000 * 3600 * 24 * 365  # a year ahead
            wrong_key.send(param_set(b"COM_OF_LOSS_T", 0.9))
            attacks += 1
            gcs.send(param_set(b"COM_OF_LOSS_T", 0.65))
            assert gcs.recv("PARAM_VALUE", 3.0, lambda m: abs(m.param_value - 0.65) < 1e-6), (
                "a forged future-timestamp packet locked the ground station out")
            outcomes["PARAM_SET wrong key, future timestamp"] = "rejected; sender not locked out"

            # -- commands (disarm)
            ack = _cmd(gcs, command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1))
            assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED
            captured_disarm = gcs.send(command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0))
            assert gcs.recv("COMMAND_ACK", 3.0)
            # a setpoint captured now, replayed later (when it is old)
            captured_setpoint = gcs.send(setpoint(q=(1.0, 0.0, 0.0, 0.0)))
            arm_offboard(gcs, tick)
            assert gcs.recv("ATTITUDE_TARGET", 2.0,
                            lambda m: angle_deg(tuple(m.q), GOOD_Q) < 0.01, tick)
            for name, send in (
                ("unsigned", lambda: unsigned.send(
                    command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196))),
                ("wrong key", lambda: wrong_key.send(
                    command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196))),
                ("replayed", lambda: unsigned.send_raw(captured_disarm)),
            ):
                send()
                attacks += 1
                assert gcs.recv("COMMAND_ACK", 0.4, tick=tick) is None, name
                # (the FC streams telemetry to any peer that spoke; signing authenticates, it
                # does not hide) but no answer to the forged command
                got = unsigned.poll() + wrong_key.poll()
                assert not [m for m in got if m.get_type() == "COMMAND_ACK"], name  # type: ignore[attr-defined]
                assert state_unchanged(gcs, tick, 0.3) == [], f"disarm {name}"
                outcomes[f"COMMAND_LONG disarm {name}"] = "rejected, still armed"

            # -- setpoints (in OFFBOARD, the good stream goes on)
            for name, send in (
                ("unsigned", lambda: unsigned.send(setpoint(q=(1.0, 0.0, 0.0, 0.0)))),
                ("wrong key", lambda: wrong_key.send(setpoint(q=(1.0, 0.0, 0.0, 0.0)))),
                ("replayed", lambda: unsigned.send_raw(captured_setpoint)),
            ):
                send()
                attacks += 1
                assert state_unchanged(gcs, tick, 0.4) == [], f"setpoint {name}"
                outcomes[f"SET_ATTITUDE_TARGET {name}"] = "rejected, target kept"

            # unsigned HEARTBEATs may still be seen: accepted, not counted as bad
            hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS,
                                                   mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
            other = Gcs(0, dest, sysid=250)
            try:
                other.send(hb)
                other.send(hb)
            finally:
                other.close()
            after = sys_status(gcs, tick)
            assert after.errors_comm - before.errors_comm == attacks
            assert gcs.bad == 0  # everything the FC sent verified
        finally:
            unsigned.close()
            wrong_key.close()
        assert procs.stop("fc") == 0
    record("signing", {"attacks": attacks, "errors_comm_delta": after.errors_comm
                       - before.errors_comm, "outcomes": outcomes})
    data = read_tlog(tmp_path / "fc.tlog", {"HEARTBEAT"})
    hbs = data["HEARTBEAT"]
    assert (hbs["sysid"] == 250).sum() == 2, "unsigned heartbeats not accepted"


def _udp_tcp_addresses(pid: int) -> list[tuple[str, str, int]]:
    out = []
    for c in psutil.Process(pid).net_connections(kind="inet"):
        out.append(("udp" if c.type == 2 else "tcp", c.laddr.ip, c.laddr.port))
    return out


def test_every_socket_binds_loopback_by_default(tmp_path: Path) -> None:
    """Default flags (with our own ports): every socket of both processes is on 127.0.0.1."""
    sim_port, gcs_a, local_a, gcs_b, local_b = free_ports(5)
    with processes(tmp_path) as procs:
        sim = procs.start("sim", ["-m", "sitl", "--link", f"udpin:127.0.0.1:{sim_port}"])
        time.sleep(0.2)
        fc = procs.start("fc", ["-m", "fc", "--sim", f"udpout:127.0.0.1:{sim_port}",
                                "--gcs", f"{gcs_a}:{local_a}", "--gcs", f"{gcs_b}:{local_b}",
                                "--params", "none", "--tlog", str(tmp_path / "fc.tlog")])
        gcs = Gcs(gcs_a)
        try:
            assert gcs.recv("HEARTBEAT", 10.0) is not None, procs.logs()
        finally:
            gcs.close()
        found = {"sim": _udp_tcp_addresses(sim.pid), "fc": _udp_tcp_addresses(fc.pid)}
    assert len(found["fc"]) >= 3 and len(found["sim"]) >= 1, found
    for name, socks in found.items():
        for proto, ip, port in socks:
            assert ip == "127.0.0.1", f"{name} {proto} socket on {ip}:{port}"
