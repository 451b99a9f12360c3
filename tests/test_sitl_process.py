"""The simulator process: its core with no socket, its codec fast paths byte by byte, and the
real ``python -m sitl`` process over a real UDP socket (docs/PROTOCOL.md)."""

from __future__ import annotations

import math
import os
import random
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from protocol.mavlink import FastPacker, FastUnpacker, MavCodec
from sitl import dynamics
from sitl.process import (
    ACCEPTED,
    CURRENT,
    FUTURE,
    STALE,
    ConfigError,
    SimConfig,
    SimulatorCore,
    TelemetryEncoder,
    load_environment,
)
from sitl.vehicle import GRAVITY, default_vehicle, hover_command

ROOT = Path(__file__).resolve().parents[1]
PYTHON = str(ROOT / ".venv" / "bin" / "python") if (ROOT / ".venv").exists() else sys.executable

VEHICLE = default_vehicle()
HOVER = hover_command(VEHICLE)
IDLE4 = [0.0] * 16


def controls(c4: list[float]) -> list[float]:
    return list(c4) + [0.0] * 12


# ---------------------------------------------------------------------------------------------
# Core, no socket


def lockstep_core(**kw: Any) -> SimulatorCore:
    return SimulatorCore(VEHICLE, SimConfig(lockstep=True, **kw))


def hover_state(altitude: float, stand: bool = False) -> dynamics.State:
    omega = VEHICLE.rotor_speed_for(HOVER)
    return dynamics.initial_state(
        VEHICLE, position=(0, 0, -altitude), rotor_speed=omega, on_ground=False if stand else None
    )


def test_core_clock_advances_one_period_per_advance_and_never_on_input() -> None:
    core = lockstep_core()
    period_us = 1_000_000 // 500
    assert core.time_us == 0
    for k in range(50):
        t = core.time_us
        assert t == k * period_us
        # Older and newer stamps are refused and change nothing.
        if k:
            assert core.on_actuator(t - period_us, controls([0.3] * 4), 128) == STALE
        assert core.on_actuator(t + period_us, controls([0.3] * 4), 128) == FUTURE
        assert core.time_us == t
        assert core.on_actuator(t, controls([0.3] * 4), 128) == CURRENT
        assert core.time_us == t  # on_actuator never advances by itself
        core.advance_period()
    assert core.stats.commands_applied == 50
    assert core.stats.commands_stale == 49
    assert core.stats.commands_future == 50
    assert core.stats.physics_steps == 100


def test_core_lockstep_matches_on_the_millisecond() -> None:
    core = lockstep_core()
    for _ in range(3):
        core.advance_period()
    t = core.time_us  # 6000 us
    # The FC echoes time_boot_ms * 1000; sub-millisecond differences still match.
    assert core.on_actuator(t + 999, controls([0.1] * 4), 128) == CURRENT


def test_core_telemetry_is_cached_per_period_and_heartbeat_is_1hz_of_sim_time() -> None:
    core = lockstep_core(truth_divider=10)
    beats = truths = 0
    for _ in range(int(2.5 * 500)):
        tel = core.telemetry()
        assert core.telemetry() is tel  # a resend repeats exactly the same values
        beats += tel.heartbeat
        truths += tel.truth is not None
        core.on_actuator(core.time_us, IDLE4, 0)
        core.advance_period()
    assert beats == 3  # t = 0, 1, 2 s
    assert truths == int(2.5 * 500) // 10


def test_core_disarmed_rotors_stay_stopped_and_vehicle_stays_on_ground() -> None:
    core = lockstep_core()
    assert core.state.on_ground
    for _ in range(500):
        core.on_actuator(core.time_us, controls([1.0] * 4), 0)  # full command, not armed
        core.advance_period()
        assert core.state.rotor_speed == (0.0, 0.0, 0.0, 0.0)
    s = core.state
    assert s.on_ground and s.position == (0.0, 0.0, 0.0) and s.velocity == (0.0, 0.0, 0.0)
    tr = core.telemetry().truth
    assert tr is not None
    assert tr.specific_force_body == pytest.approx((0.0, 0.0, -GRAVITY))  # at rest: -g


@pytest.mark.parametrize("stand", [False, True])
def test_core_hover_command_holds_still(stand: bool) -> None:
    core = SimulatorCore(
        VEHICLE,
        SimConfig(lockstep=True, stand=stand, altitude_m=10.0),
        initial=hover_state(10.0, stand),
    )
    for _ in range(1000):  # 2 s
        core.on_actuator(core.time_us, controls([HOVER] * 4), 128)
        core.advance_period()
    s = core.state
    assert abs(s.position[2] + 10.0) < 1e-6
    assert max(abs(v) for v in s.velocity) < 1e-6
    assert max(abs(w) for w in s.w_body) < 1e-9
    assert not s.on_ground


def _rates_after(cmd: list[float], periods: int = 50) -> tuple[float, float, float]:
    core = SimulatorCore(
        VEHICLE, SimConfig(lockstep=True, stand=True), initial=hover_state(0.0, stand=True)
    )
    for _ in range(periods):
        core.on_actuator(core.time_us, controls(cmd), 128)
        core.advance_period()
    return core.state.w_body


def test_core_left_motors_up_rolls_right_wing_down() -> None:
    d = 0.05
    # PX4 quad-X: 1 front-right, 2 rear-left, 3 front-left, 4 rear-right (0-based 0..3).
    p, q, r = _rates_after([HOVER, HOVER + d, HOVER + d, HOVER])
    assert p > 0.0
    assert abs(q) < 0.1 * p  # mostly roll (the Iris rotors are not square)
    p, q, r = _rates_after([HOVER + d, HOVER, HOVER + d, HOVER])  # front motors up
    assert q > 0.0 and abs(p) < 0.1 * q  # nose up
    p, q, r = _rates_after([HOVER + d, HOVER + d, HOVER, HOVER])  # CCW rotors up
    assert r > 0.0  # reaction torque +z (FRD)


def test_core_nan_and_out_of_range_commands_are_sanitized_and_counted() -> None:
    core = SimulatorCore(
        VEHICLE, SimConfig(lockstep=True, stand=True), initial=hover_state(0.0, stand=True)
    )
    bad = [math.nan, math.inf, -math.inf, 2.0]
    core.on_actuator(0, controls(bad), 128)
    assert core.command == (0.0, 0.0, 0.0, 1.0)
    assert core.stats.commands_invalid == 1 and core.stats.commands_clamped == 1
    core.advance_period()
    core.on_actuator(core.time_us, [0.5, -3.0], 128)  # too few values: missing -> 0
    assert core.command == (0.5, 0.0, 0.0, 0.0)
    core.advance_period()
    s = core.state
    assert all(math.isfinite(x) for x in (*s.q, *s.w_body, *s.rotor_speed))


def test_core_realtime_holds_command_then_esc_timeout_stops_rotors() -> None:
    core = SimulatorCore(
        VEHICLE,
        SimConfig(lockstep=False, esc_timeout_s=0.1, stand=True),
        initial=hover_state(0.0, stand=True),
    )
    assert core.on_actuator(0, controls([HOVER] * 4), 128) == ACCEPTED
    timeout_periods = int(0.1 * 500)
    for _ in range(timeout_periods):
        core.advance_period()
    # Still held: the rotors spin at the hover speed.
    assert core.effective_command() == ((HOVER,) * 4, True)
    assert min(core.state.rotor_speed) > 0.9 * VEHICLE.rotor_speed_for(HOVER)
    core.advance_period()  # 102 ms of silence
    assert core.effective_command() == ((0.0,) * 4, False)
    speeds = []
    for _ in range(50):
        core.advance_period()
        speeds.append(core.state.rotor_speed[0])
    assert all(b < a for a, b in zip(speeds, speeds[1:], strict=False))  # spinning down
    assert core.stats.esc_timeouts == 1
    # A fresh command (answering the current telemetry) revives them.
    assert core.on_actuator(core.time_us, controls([HOVER] * 4), 128) == ACCEPTED
    assert core.effective_command()[1]


def test_core_realtime_refuses_reordered_and_future_commands() -> None:
    core = SimulatorCore(VEHICLE, SimConfig(lockstep=False))
    for _ in range(5):
        core.advance_period()
    assert core.on_actuator(8000, controls([0.2] * 4), 128) == ACCEPTED
    assert core.on_actuator(6000, controls([0.9] * 4), 128) == STALE
    assert core.on_actuator(12000, controls([0.9] * 4), 128) == FUTURE
    assert core.command == (0.2,) * 4


def test_config_errors_name_the_flag() -> None:
    with pytest.raises(ConfigError, match="--rate 300 Hz must divide"):
        SimConfig(rate_hz=300)
    with pytest.raises(ConfigError, match="whole number of milliseconds"):
        SimConfig(physics_rate_hz=2000, rate_hz=2000, lockstep=True)
    SimConfig(physics_rate_hz=2000, rate_hz=2000)  # fine in real time
    with pytest.raises(ConfigError, match="--truth-divider"):
        SimConfig(truth_divider=0)
    with pytest.raises(ConfigError, match="--altitude"):
        SimConfig(altitude_m=-1.0)


def _write(tmp_path: Path, text: str) -> str:
    p = tmp_path / "scenario.toml"
    p.write_text(text)
    return str(p)


def test_core_scenario_torque_step_gives_j_alpha(tmp_path: Path) -> None:
    tau = 0.02  # N*m about body x, from t = 0.1 s
    env = load_environment(
        _write(
            tmp_path,
            f"""
[disturbance]
torque_step_body = [{tau}, 0.0, 0.0]
torque_step_time = 0.1
""",
        )
    )
    assert env is not None
    core = SimulatorCore(
        VEHICLE, SimConfig(lockstep=True, stand=True), env, initial=hover_state(0.0, stand=True)
    )
    for _ in range(50):  # 0.1 s: nothing yet
        core.on_actuator(core.time_us, controls([HOVER] * 4), 128)
        core.advance_period()
    assert core.state.w_body == (0.0, 0.0, 0.0)
    for _ in range(25):  # 50 ms of the step
        core.on_actuator(core.time_us, controls([HOVER] * 4), 128)
        core.advance_period()
    p = core.state.w_body[0]
    jxx = VEHICLE.inertia[0][0]
    assert p == pytest.approx(tau / jxx * 0.05, rel=0.02)  # small drag_angular aside


def test_core_sensor_noise_is_reproducible_by_seed_and_truth_stays_clean(tmp_path: Path) -> None:
    path = _write(tmp_path, "[disturbance]\ngyro_noise_std = 0.01\nattitude_noise_std = 0.002\n")

    def run(seed: int) -> list[tuple[float, ...]]:
        core = SimulatorCore(
            VEHICLE, SimConfig(lockstep=True, truth_divider=1), load_environment(path, seed=seed)
        )
        out: list[tuple[float, ...]] = []
        for _ in range(20):
            tel = core.telemetry()
            assert tel.truth is not None and tel.truth.w_body == (0.0, 0.0, 0.0)
            out.append((*tel.q, *tel.rates))
            core.on_actuator(core.time_us, IDLE4, 0)
            core.advance_period()
        return out

    a, b, c = run(1), run(1), run(2)
    assert a == b and a != c
    rates = [r[4:] for r in a]
    assert max(abs(x) for r in rates for x in r) > 0.0


def test_quiet_scenario_is_the_fast_path(tmp_path: Path) -> None:
    assert load_environment(_write(tmp_path, "[disturbance]\n")) is None


# ---------------------------------------------------------------------------------------------
# Codec fast paths: byte-exact against pymavlink


def test_fast_packer_is_byte_identical_to_pymavlink() -> None:
    rng = random.Random(1)
    ref, fast = MavCodec(1, 51), MavCodec(1, 51)
    fp = FastPacker(fast, mavlink.MAVLink_attitude_quaternion_message)
    for i in range(600):  # wraps the sequence number twice
        vals = [rng.randrange(2**32)] + [rng.uniform(-2, 2) for _ in range(7)]
        if i % 4 == 0:
            vals[1:8] = [0.0] * 7  # trailing zeros are stripped
        a = ref.encode(mavlink.MAVLink_attitude_quaternion_message(*vals, [0, 0, 0, 0]))
        assert fp.pack(*vals, 0.0, 0.0, 0.0, 0.0) == a


def test_telemetry_encoder_round_trips_through_pymavlink() -> None:
    core = lockstep_core(truth_divider=1)
    core.state = hover_state(12.5)
    bat = core.vehicle.battery
    assert bat is not None  # the default vehicle has one (sitl/battery.py)
    enc = TelemetryEncoder(MavCodec(1, 51), bat.cells)
    rx = MavCodec(1, 1)
    msgs = [m for p in enc.encode(core.telemetry()) for m in rx.decode(p)]
    assert [m.get_type() for m in msgs] == [
        "ATTITUDE_QUATERNION",
        "HIL_STATE_QUATERNION",
        "HEARTBEAT",
    ]
    assert rx.stats.packets_bad == 0
    aq, hs, hb = msgs
    # BATTERY_STATUS at 1 Hz, half a second after the HEARTBEAT (never in the same period)
    kinds = []
    for _ in range(core.config.rate_hz):
        core.advance_period()
        got = [m for p in enc.encode(core.telemetry()) for m in rx.decode(p)]
        kinds.append([m.get_type() for m in got])
        if "BATTERY_STATUS" in kinds[-1]:
            bs = got[-1]
            assert core.time_us == 500_000 and "HEARTBEAT" not in kinds[-1]
    assert sum("BATTERY_STATUS" in k for k in kinds) == 1, "once a second"
    assert bs.battery_remaining == 100 and bs.voltages[bat.cells] == 65535
    assert sum(bs.voltages[: bat.cells]) == pytest.approx(
        1000 * bat.cells * bat.v_cell_full, rel=0.01)
    assert (aq.q1, aq.q2, aq.q3, aq.q4) == (1.0, 0.0, 0.0, 0.0)
    assert aq.get_srcSystem() == 1 and aq.get_srcComponent() == 51
    assert hs.alt == pytest.approx((488.0 + 12.5) * 1000, abs=1)
    assert hb.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_INVALID


def test_fast_actuator_decoder_agrees_with_pymavlink_and_rejects_the_rest() -> None:
    tx = MavCodec(1, 1)
    rx = MavCodec(1, 51)
    unpacker = FastUnpacker(rx, mavlink.MAVLink_hil_actuator_controls_message)
    rng = random.Random(2)
    for mode in (0, 128):
        for _ in range(50):
            c = [rng.random() for _ in range(4)] + [0.0] * 12
            m = mavlink.MAVLink_hil_actuator_controls_message(rng.randrange(2**40), c, mode, 1)
            buf = tx.encode(m)
            got = unpacker.unpack(buf)
            (ref,) = MavCodec(1, 51).decode(buf)
            assert got is not None
            f = got[2]
            assert (got[0], got[1], f[0], f[2:18], f[18], f[1]) == (
                1,
                1,
                ref.time_usec,
                tuple(ref.controls),
                ref.mode,
                ref.flags,
            )
    ok = rx.stats.packets_ok
    buf = tx.encode(mavlink.MAVLink_hil_actuator_controls_message(5, [0.5] * 16, 128, 0))
    corrupt = bytearray(buf)
    corrupt[20] ^= 0xFF
    hb = tx.encode(mavlink.MAVLink_heartbeat_message(2, 0, 0, 0, 4, 3))
    for bad in (bytes(corrupt), buf[:-1], buf + b"\0", hb, b"", buf + buf):
        assert unpacker.unpack(bad) is None
    assert rx.stats.packets_ok == ok  # nothing counted: the slow path explains it


# ---------------------------------------------------------------------------------------------
# The real process over UDP


def free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port: int = s.getsockname()[1]
    s.close()
    return port


class Sim:
    """A running ``python -m sitl`` and a pymavlink-codec client socket (the test is the FC)."""

    def __init__(self, *args: str) -> None:
        self.port = free_port()
        self.proc = subprocess.Popen(
            [PYTHON, "-m", "sitl", "--link", f"udpin:127.0.0.1:{self.port}", *args],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        assert self.proc.stderr is not None
        line = self.proc.stderr.readline()  # the "listening on" line: the socket is bound
        assert "listening" in line, line + self.proc.stderr.read()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.codec = MavCodec(1, 1)
        self.dest = ("127.0.0.1", self.port)

    def send(self, msg: Any) -> None:
        self.sock.sendto(self.codec.encode(msg), self.dest)

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.dest)

    def heartbeat(self) -> None:
        self.send(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3))

    def actuator(self, time_usec: int, c: list[float], mode: int = 128) -> None:
        self.send(mavlink.MAVLink_hil_actuator_controls_message(time_usec, c, mode, 1))

    def recv(self, timeout: float = 2.0) -> list[Any]:
        """Messages of the next datagram, or [] on timeout."""
        self.sock.settimeout(timeout)
        try:
            data, _ = self.sock.recvfrom(65535)
        except TimeoutError:
            return []
        return self.codec.decode(data)

    def recv_until(self, pred: Callable[[Any], bool], timeout: float = 5.0) -> Any:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for m in self.recv(max(0.01, deadline - time.monotonic())):
                if pred(m):
                    return m
        raise AssertionError("expected message did not arrive")

    def attitude(self, timeout: float = 5.0) -> Any:
        return self.recv_until(lambda m: m.get_type() == "ATTITUDE_QUATERNION", timeout)

    def fly(
        self,
        periods: int,
        cmd: Callable[[int], list[float]],
        mode: int = 128,
        on_msg: Callable[[Any], None] | None = None,
    ) -> Any:
        """Lockstep: answer each new ATTITUDE_QUATERNION ``periods`` times; returns the last."""
        last = None
        for _ in range(periods):
            while True:
                msgs = self.recv(5.0)
                assert msgs, "simulator went silent"
                aq = None
                for m in msgs:
                    if on_msg is not None:
                        on_msg(m)
                    if m.get_type() == "ATTITUDE_QUATERNION":
                        aq = m
                if aq is not None and (last is None or aq.time_boot_ms > last.time_boot_ms):
                    break
            last = aq
            self.actuator(aq.time_boot_ms * 1000, controls(cmd(aq.time_boot_ms)), mode)
        return last

    def stop(self, sig: int = signal.SIGTERM) -> tuple[int, str]:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            _, err = self.proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            _, err = self.proc.communicate()
        self.sock.close()
        return self.proc.returncode, err


@pytest.fixture
def sim_factory() -> Iterator[Callable[..., Sim]]:
    sims: list[Sim] = []

    def make(*args: str) -> Sim:
        s = Sim(*args)
        sims.append(s)
        return s

    yield make
    for s in sims:
        if s.proc.poll() is None:
            s.stop()


def summary_counts(err: str) -> dict[str, int]:
    line = [ln for ln in err.splitlines() if "periods" in ln and "packets in" in ln]
    assert len(line) == 1, err
    m = re.search(
        r"(\d+) periods .*packets in (\d+) \(bad (\d+), foreign (\d+)\), out (\d+)", line[0]
    )
    assert m, line[0]
    keys = ("periods", "in", "bad", "foreign", "out")
    return dict(zip(keys, (int(g) for g in m.groups()), strict=True))


def test_process_silent_until_it_hears_the_fc_then_lockstep_advances_one_period_per_command(
    sim_factory: Callable[..., Sim],
) -> None:
    sim = sim_factory("--lockstep", "--lockstep-resend-ms", "30")
    # Garbage and a foreign (ground station) heartbeat are not the FC: still silent.
    sim.send_raw(b"\x00garbage")
    gcs = MavCodec(255, 190)
    sim.send_raw(gcs.encode(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)))
    assert sim.recv(0.3) == []
    sim.heartbeat()
    first = sim.attitude()
    assert first.time_boot_ms == 0
    t = 0
    for _ in range(40):
        sim.actuator(t * 1000, controls([0.0] * 4), 0)
        aq = sim.attitude()
        assert aq.time_boot_ms == t + 2  # exactly one 2 ms period per command
        t = aq.time_boot_ms
    # Silence: resends of the same time, never an advance.
    resent = [sim.attitude(1.0).time_boot_ms for _ in range(3)]
    assert resent == [t, t, t]
    # A duplicate of an older period and a future stamp change nothing.
    sim.actuator((t - 2) * 1000, controls([0.0] * 4), 0)
    sim.actuator((t + 2) * 1000, controls([0.0] * 4), 0)
    assert sim.attitude(1.0).time_boot_ms == t
    sim.actuator(t * 1000, controls([0.0] * 4), 0)
    assert (
        sim.recv_until(
            lambda m: m.get_type() == "ATTITUDE_QUATERNION" and m.time_boot_ms != t
        ).time_boot_ms
        == t + 2
    )
    rc, err = sim.stop()
    assert rc == 0
    assert summary_counts(err)["foreign"] == 1


def test_process_disarmed_stays_on_ground_and_hover_holds_in_free_flight(
    sim_factory: Callable[..., Sim],
) -> None:
    sim = sim_factory("--lockstep", "--truth-divider", "1")
    sim.heartbeat()
    truth: list[Any] = []

    def keep(m: Any) -> None:
        if m.get_type() == "HIL_STATE_QUATERNION":
            truth.append(m)

    sim.fly(250, lambda _t: [1.0] * 4, mode=0, on_msg=keep)  # full command, disarmed
    assert truth and all(m.alt == truth[0].alt and (m.vx, m.vy, m.vz) == (0, 0, 0) for m in truth)
    assert all(m.zacc == pytest.approx(-1000, abs=2) for m in truth)  # resting: -1 g
    sim.stop()

    sim = sim_factory("--lockstep", "--truth-divider", "1", "--altitude", "20")
    sim.heartbeat()
    truth.clear()
    sim.fly(750, lambda _t: [HOVER] * 4, on_msg=keep)  # 1.5 s
    # After the rotors spin up (from rest, so it sinks a little first), no acceleration:
    # hover thrust equals the weight; no rotation at all.
    late = [m for m in truth if m.time_usec >= 500_000]
    assert late
    vz = [m.vz for m in late]
    assert max(vz) - min(vz) <= 2  # cm/s: constant vertical speed
    assert abs(vz[0]) < 50  # it sank at most a few dm/s during the spin-up
    assert all(m.zacc == pytest.approx(-1000, abs=10) for m in late)
    assert all(abs(m.rollspeed) + abs(m.pitchspeed) + abs(m.yawspeed) < 1e-9 for m in truth)
    assert (late[-1].alt - 488_000) > 19_000  # still up there
    rc, _ = sim.stop()
    assert rc == 0


def test_process_stand_hover_is_steady_and_left_motors_roll_right(
    sim_factory: Callable[..., Sim],
) -> None:
    sim = sim_factory("--lockstep", "--stand")
    sim.heartbeat()
    aq = sim.fly(250, lambda _t: [HOVER] * 4)
    assert (aq.rollspeed, aq.pitchspeed, aq.yawspeed) == (0.0, 0.0, 0.0)
    assert aq.q1 == pytest.approx(1.0)
    d = 0.05
    aq = sim.fly(50, lambda _t: [HOVER, HOVER + d, HOVER + d, HOVER])  # 2 and 3 (left) up
    assert aq.rollspeed > 0.0  # FRD: right wing down
    assert abs(aq.pitchspeed) < 0.1 * aq.rollspeed
    assert aq.q2 > 0.0  # and the attitude follows: positive roll
    rc, _ = sim.stop()
    assert rc == 0


def test_process_survives_and_counts_garbage(sim_factory: Callable[..., Sim]) -> None:
    sim = sim_factory("--lockstep", "--truth-divider", "1")
    rng = random.Random(7)
    good = MavCodec(1, 1).encode(
        mavlink.MAVLink_hil_actuator_controls_message(0, controls([HOVER] * 4), 128, 1)
    )
    sent = 0
    for i in range(300):
        kind = i % 6
        if kind == 0:
            data = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
        elif kind == 1:
            data = good[: rng.randrange(1, len(good))]  # truncated
        elif kind == 2:
            b = bytearray(good)
            b[rng.randrange(10, len(b))] ^= 1 << rng.randrange(8)  # bit flip: bad CRC
            data = bytes(b)
        elif kind == 3:
            data = b"\xfd" + bytes(rng.randrange(256) for _ in range(rng.randrange(11, 280)))
        elif kind == 4:
            data = b"\xfe" + bytes(rng.randrange(256) for _ in range(rng.randrange(7, 270)))
        else:
            data = b"\xfd\xff" + b"\xff" * rng.randrange(0, 4000)
        sim.send_raw(data)
        sent += 1
    sim.send_raw(b"")
    sim.send_raw(b"\x00" * 60000)
    # NaN/inf commands must not poison the physics: the stream stays finite and alive.
    sim.heartbeat()
    sim.fly(100, lambda t: [math.nan, math.inf, -math.inf, 5.0] if t % 4 else [HOVER] * 4)
    aq = sim.fly(20, lambda _t: [HOVER] * 4)
    assert all(math.isfinite(v) for v in (aq.q1, aq.q2, aq.q3, aq.q4, aq.rollspeed))
    assert sim.proc.poll() is None
    rc, err = sim.stop()
    assert rc == 0
    c = summary_counts(err)
    assert c["bad"] >= sent // 2  # most garbage is counted (a few random bytes parse as noise)
    m = re.search(r"invalid (\d+), clamped (\d+)", err)
    assert m and int(m.group(1)) >= 50 and int(m.group(2)) >= 50


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_process_signal_gives_clean_exit_and_summary(
    sim_factory: Callable[..., Sim], sig: int
) -> None:
    sim = sim_factory("--lockstep")
    sim.heartbeat()
    sim.fly(10, lambda _t: [0.0] * 4, mode=0)
    rc, err = sim.stop(sig)
    assert rc == 0
    assert "Traceback" not in err
    c = summary_counts(err)
    assert c["periods"] == 10 and c["in"] == 11 and c["bad"] == 0
    assert signal.Signals(sig).name in err


def test_process_signal_before_contact_exits_cleanly(sim_factory: Callable[..., Sim]) -> None:
    sim = sim_factory()
    rc, err = sim.stop()
    assert rc == 0 and "0 periods" in err


def test_process_duration_exits_zero_by_itself(sim_factory: Callable[..., Sim]) -> None:
    sim = sim_factory("--lockstep", "--duration", "0.1")
    sim.heartbeat()
    sim.fly(50, lambda _t: [0.0] * 4, mode=0)
    assert sim.proc.wait(10) == 0
    rc, err = sim.stop()
    assert rc == 0 and "duration reached" in err


def test_process_udpout_announces_until_the_fc_answers() -> None:
    fc = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    fc.bind(("127.0.0.1", 0))
    fc.settimeout(5.0)
    port = fc.getsockname()[1]
    proc = subprocess.Popen(
        [PYTHON, "-m", "sitl", "--lockstep", "--quiet", "--link", f"udpout:127.0.0.1:{port}"],
        cwd=ROOT,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        codec = MavCodec(1, 1)
        data, addr = fc.recvfrom(65535)
        (hb,) = codec.decode(data)
        assert hb.get_type() == "HEARTBEAT" and hb.get_srcComponent() == 51
        fc.sendto(codec.encode(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3)), addr)
        while True:
            msgs = codec.decode(fc.recvfrom(65535)[0])
            if msgs and msgs[0].get_type() == "ATTITUDE_QUATERNION":
                assert msgs[0].time_boot_ms == 0
                break
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=10)
        fc.close()
    assert proc.returncode == 0, err


def test_process_realtime_runs_its_own_clock(sim_factory: Callable[..., Sim]) -> None:
    sim = sim_factory("--speed", "4")
    sim.heartbeat()
    times = [sim.attitude().time_boot_ms for _ in range(30)]  # no commands sent at all
    assert times[0] == 0
    assert all(b - a == 2 for a, b in zip(times, times[1:], strict=False))
    rc, _ = sim.stop()
    assert rc == 0


def test_process_writes_a_tlog_of_both_directions(
    sim_factory: Callable[..., Sim], tmp_path: Path
) -> None:
    from pymavlink import mavutil

    path = tmp_path / "sim.tlog"
    sim = sim_factory("--lockstep", "--tlog", str(path))
    sim.heartbeat()
    sim.fly(30, lambda _t: [0.0] * 4, mode=0)
    rc, _ = sim.stop()
    assert rc == 0
    conn = mavutil.mavlink_connection(str(path))
    seen: dict[str, int] = {}
    while (m := conn.recv_match()) is not None:
        seen[m.get_type()] = seen.get(m.get_type(), 0) + 1
    assert seen.get("HIL_ACTUATOR_CONTROLS") == 30
    assert seen.get("ATTITUDE_QUATERNION", 0) >= 30
    assert seen.get("HEARTBEAT", 0) >= 2  # ours and the FC's


def test_process_lockstep_tlog_stamps_simulated_time(
    sim_factory: Callable[..., Sim], tmp_path: Path
) -> None:
    """In lockstep the simulator's tlog stamps each record with the run's start plus the
    simulated time, as the flight controller's does (DESIGN.md): the stamps of its
    ATTITUDE_QUATERNION records advance exactly as their time_boot_ms, however long the
    (deliberately slow) flight controller took to answer; --tlog-wall-clock keeps the wall."""
    from protocol.tlog import read_tlog

    def slow_answer(_t: int) -> list[float]:
        time.sleep(0.01)
        return [0.0] * 4

    spans = {}
    for flag in ([], ["--tlog-wall-clock"]):
        path = tmp_path / f"sim{len(flag)}.tlog"
        sim = sim_factory("--lockstep", "--tlog", str(path), *flag)
        sim.heartbeat()
        # 20 periods (40 ms simulated) answered 10 ms of wall clock apart at least
        sim.fly(20, slow_answer, mode=0)
        rc, _ = sim.stop()
        assert rc == 0
        aq = read_tlog(path, message_types=["ATTITUDE_QUATERNION"])["ATTITUDE_QUATERNION"]
        stamp_ms = (aq.timestamp_us - aq.timestamp_us[0]) * 1e-3
        boot_ms = (aq["time_boot_ms"] - aq["time_boot_ms"][0]).astype(float)
        assert len(aq.timestamp_us) >= 20
        spans[len(flag)] = (float(stamp_ms[-1]), float(boot_ms[-1]), stamp_ms, boot_ms)
    _, _, st, bt = spans[0]
    assert abs(st - bt).max() <= 1.0, (st, bt)  # sim time (us stamps, ms messages)
    stamp_wall, boot_wall, _, _ = spans[1]
    assert boot_wall >= 38.0
    assert stamp_wall >= 10.0 * boot_wall / 2.0 - 1.0  # the wall clock: 10 ms per 2 ms period


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--vehicle", "/nonexistent/quad.toml"], "/nonexistent/quad.toml"),
        (["--rate", "300"], "--rate 300 Hz must divide"),
        (["--link", "tcp:1.2.3.4"], "--link"),
        (["--attitude", "1,2"], "--attitude"),
        (["--scenario", "/nonexistent/s.toml"], "--scenario"),
        (["--speed", "0"], "--speed"),
    ],
)
def test_process_bad_flags_exit_nonzero_with_one_clear_line(args: list[str], needle: str) -> None:
    r = subprocess.run(
        [PYTHON, "-m", "sitl", *args], cwd=ROOT, capture_output=True, text=True, timeout=30
    )
    assert r.returncode != 0
    assert "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], r.stderr


def test_process_bad_scenario_field_is_named(tmp_path: Path) -> None:
    bad = _write(tmp_path, "[disturbance]\ngyro_noise_std = -1.0\n")
    r = subprocess.run(
        [PYTHON, "-m", "sitl", "--scenario", bad],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "gyro_noise_std" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_process_help_documents_every_flag_with_units() -> None:
    r = subprocess.run(
        [PYTHON, "-m", "sitl", "--help"], cwd=ROOT, capture_output=True, text=True, timeout=30
    )
    assert r.returncode == 0
    for flag in (
        "--link",
        "--lockstep",
        "--lockstep-resend-ms",
        "--speed",
        "--esc-timeout-ms",
        "--physics-rate",
        "--rate",
        "--truth-divider",
        "--vehicle",
        "--stand",
        "--altitude",
        "--attitude",
        "--rates",
        "--scenario",
        "--seed",
        "--duration",
        "--tlog",
        "--quiet",
        "--verbose",
    ):
        assert flag in r.stdout
    for unit in ("Hz", "deg", "deg/s", " ms", " m"):
        assert unit in r.stdout


if os.name != "posix":  # pragma: no cover
    pytest.skip("POSIX signals and sockets", allow_module_level=True)
