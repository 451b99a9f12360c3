"""End to end with real processes in lockstep: a pymavlink ground station flies a whole flight.

Take-off with MAV_CMD_NAV_TAKEOFF (param7 AMSL, as PX4 reads it) to 10 m above the ground,
hold it in ALTCTL on centred sticks, fly STABILIZED on MANUAL_CONTROL (a 20 deg roll stick held,
then released), land with MAV_CMD_NAV_LAND and be disarmed by the land detector.

Lockstep: the simulation runs as fast as the two processes hand over (several times real
time), so the flight takes a few seconds and does not depend on the machine's load. Every
assertion is on simulation time, from the flight controller's messages (sim-time stamps), and
the ground station waits on simulation time, never on the wall clock.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from fc.airframe import airframe_values  # noqa: E402
from fc.params.table import hover_thrust_fraction, params_from_mapping  # noqa: E402
from sitl.vehicle import VEHICLES_DIR  # noqa: E402
from tests.sitl_pair import SitlPair  # noqa: E402

ALTCTL, AUTO, STABILIZED = 2, 4, 7
AUTO_TAKEOFF, AUTO_LOITER = 2, 3


class Gcs:
    """A pymavlink ground station that keeps the latest of every message and the sim clock."""

    def __init__(self, port: int, pair: SitlPair | None = None) -> None:
        self.pair = pair
        self.conn = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{port}", source_system=255, source_component=190,
            dialect="common",
        )
        self.last: dict[str, Any] = {}
        self.t_sim = 0.0  # s, from the vehicle's ATTITUDE time_boot_ms
        self.texts: list[str] = []
        self.sticks: tuple[int, int, int, int] | None = None
        self._next_stick = 0.0
        self.alt: list[tuple[float, float]] = []  # (t_sim, relative altitude m)
        self.roll: list[tuple[float, float]] = []  # (t_sim, roll deg)

    def pump(self, timeout: float = 0.02) -> None:
        now = time.monotonic()
        if self.sticks is not None and now >= self._next_stick:
            x, y, z, r = self.sticks
            self.conn.mav.manual_control_send(1, x, y, z, r, 0)
            self._next_stick = now + 0.05  # 20 Hz, as QGroundControl's joystick
        m = self.conn.recv_match(blocking=True, timeout=timeout)
        while m is not None:
            kind = m.get_type()
            self.last[kind] = m
            if kind == "ATTITUDE" and m.get_srcComponent() == 1:
                self.t_sim = m.time_boot_ms * 1e-3
                self.roll.append((self.t_sim, math.degrees(m.roll)))
            elif kind == "GLOBAL_POSITION_INT":
                self.alt.append((m.time_boot_ms * 1e-3, m.relative_alt * 1e-3))
            elif kind == "STATUSTEXT":
                self.texts.append(m.text)
            m = self.conn.recv_match(blocking=False)

    def until(self, what: str, cond: Callable[[], bool], wall_s: float = 30.0) -> None:
        end = time.monotonic() + wall_s
        while not cond():
            assert time.monotonic() < end, f"timed out waiting for {what}; said: {self.texts}"
            if self.pair is not None:
                dead = [p for p in (self.pair.sim, self.pair.fc) if p is not None
                        and p.poll() is not None]
                assert not dead, f"a process died waiting for {what}:\n{self.pair.logs()}"
            self.pump()

    def wait_sim(self, seconds: float) -> None:
        t_end = self.t_sim + seconds
        self.until(f"{seconds} s of simulation", lambda: self.t_sim >= t_end)

    def command(self, cmd: int, *params: float) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        self.last.pop("COMMAND_ACK", None)
        self.conn.mav.command_long_send(1, 1, cmd, 0, *p)
        self.until(
            f"COMMAND_ACK {cmd}",
            lambda: "COMMAND_ACK" in self.last and self.last["COMMAND_ACK"].command == cmd,
        )
        return int(self.last["COMMAND_ACK"].result)

    def mode(self) -> tuple[int, int]:
        hb = self.last["HEARTBEAT"]
        return (hb.custom_mode >> 16) & 0xFF, hb.custom_mode >> 24

    def armed(self) -> bool:
        return bool(self.last["HEARTBEAT"].base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)


def window(series: list[tuple[float, float]], t0: float, t1: float) -> list[float]:
    return [v for t, v in series if t0 <= t <= t1]


@pytest.fixture
def free_flight(tmp_path: Path):  # type: ignore[no-untyped-def]
    # no spin-wait: the ground station (this process) needs a CPU too, on two cores
    pair = SitlPair(tmp_path, lockstep=True, stand=False,
                    sim_args=["--lockstep-spin-us", "0"],
                    fc_args=["--params", "none", "--no-tlog", "--lockstep-spin-us", "0"])
    pair.start()
    gcs = Gcs(pair.gcs_port, pair)
    yield pair, gcs
    gcs.conn.close()
    pair.stop()


def test_takeoff_altitude_hold_sticks_and_landing(free_flight) -> None:  # type: ignore[no-untyped-def]
    pair, gcs = free_flight
    try:
        gcs.until("the vehicle's altitude", lambda: "GLOBAL_POSITION_INT" in gcs.last
                  and "HEARTBEAT" in gcs.last)
        gp = gcs.last["GLOBAL_POSITION_INT"]
        home_amsl = (gp.alt - gp.relative_alt) * 1e-3
        assert abs(gp.relative_alt) < 100, "starts on the ground"
        # the simulator's battery, full, as SYS_STATUS and BATTERY_STATUS show it
        gcs.until("BATTERY_STATUS", lambda: "BATTERY_STATUS" in gcs.last)
        full = gcs.last["BATTERY_STATUS"].battery_remaining
        assert full == 100
        assert gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
        # PX4's param7 is AMSL: home + 10 m
        ack = gcs.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                          home_amsl + 10.0)
        assert ack == mavlink.MAV_RESULT_ACCEPTED
        wall0, sim0 = time.monotonic(), gcs.t_sim
        gcs.until("TAKEOFF", lambda: gcs.mode() == (AUTO, AUTO_TAKEOFF))
        gcs.until("take-off complete (HOLD)", lambda: gcs.mode() == (AUTO, AUTO_LOITER),
                  wall_s=60.0)
        gcs.until("'Takeoff complete'", lambda: any("Takeoff complete" in t for t in gcs.texts))
        print(f"take-off to 10 m: {gcs.t_sim - sim0:.2f} s simulated")

        # ALTCTL on centred sticks holds the altitude for 10 s
        gcs.sticks = (0, 0, 500, 0)
        gcs.pump()
        assert gcs.command(mavlink.MAV_CMD_DO_SET_MODE, 1, ALTCTL, 0) == 0
        gcs.until("ALTCTL", lambda: gcs.mode() == (ALTCTL, 0))
        t0 = gcs.t_sim
        gcs.wait_sim(10.0)
        alts = window(gcs.alt, t0, t0 + 10.0)
        assert len(alts) > 20, alts
        worst = max(abs(a - 10.0) for a in alts)
        print(f"ALTCTL hold, 10 s: worst {worst:.3f} m from 10 m ({len(alts)} samples)")
        assert worst < 0.5, f"ALTCTL held 10 m within {worst:.2f} m"

        # STABILIZED: a 20 deg roll stick (0.571 of MPC_MAN_TILT_MAX 35), thrust straight
        # through at what holds the altitude at that tilt
        p = params_from_mapping(airframe_values(VEHICLES_DIR / "iris.toml"))
        z = int(round(1000 * hover_thrust_fraction(p) / math.cos(math.radians(20.0))))
        y = int(round(1000 * 20.0 / 35.0))
        gcs.sticks = (0, y, z, 0)
        gcs.pump()
        assert gcs.command(mavlink.MAV_CMD_DO_SET_MODE, 1, STABILIZED, 0) == 0
        gcs.until("STABILIZED", lambda: gcs.mode() == (STABILIZED, 0))
        t1 = gcs.t_sim
        gcs.wait_sim(2.0)
        held = window(gcs.roll, t1 + 1.0, t1 + 2.0)
        assert held and max(abs(r - 35.0 * y / 1000) for r in held) < 2.0, held
        print(f"roll stick {y}: roll {min(held):.2f}..{max(held):.2f} deg "
              f"(asked {35.0 * y / 1000:.2f})")
        gcs.sticks = (0, 0, z, 0)  # released
        t2 = gcs.t_sim
        gcs.wait_sim(2.0)
        level = window(gcs.roll, t2 + 1.0, t2 + 2.0)
        assert level and max(abs(r) for r in level) < 2.0, level
        print(f"released: roll within {max(abs(r) for r in level):.2f} deg of level")

        # land: descend, touch down, disarmed by the land detector
        t_land = gcs.t_sim
        assert gcs.command(mavlink.MAV_CMD_NAV_LAND) == mavlink.MAV_RESULT_ACCEPTED
        gcs.until("disarmed by landing", lambda: not gcs.armed(), wall_s=60.0)
        gcs.until("'Disarmed by landing'",
                  lambda: any("Disarmed by landing" in t for t in gcs.texts))
        assert abs(gcs.last["GLOBAL_POSITION_INT"].vz) < 30  # cm/s: at rest
        bat, ss = gcs.last["BATTERY_STATUS"], gcs.last["SYS_STATUS"]
        cells = [v for v in bat.voltages if v != 65535]
        assert ss.voltage_battery == sum(cells) and ss.battery_remaining == bat.battery_remaining
        assert ss.onboard_control_sensors_present & mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
        assert bat.current_consumed > 0 and bat.battery_remaining < full
        print(f"battery: {bat.current_consumed} mAh used, {bat.battery_remaining} % left, "
              f"{ss.voltage_battery / 1000:.2f} V")
        print(f"landed and disarmed {gcs.t_sim - t_land:.2f} s after NAV_LAND; whole flight "
              f"{gcs.t_sim - sim0:.1f} s simulated in {time.monotonic() - wall0:.1f} s wall")
    except AssertionError:
        print(pair.logs())
        raise


def test_a_start_in_the_air_without_arming_falls_and_says_so(tmp_path: Path) -> None:
    """The simulator at 20 m and a flight controller not told to start armed (the launcher
    always tells it): the vehicle falls, and the ground station hears it fall and land hard."""
    pair = SitlPair(tmp_path, lockstep=True, stand=False,
                    sim_args=["--lockstep-spin-us", "0", "--altitude", "20"],
                    fc_args=["--params", "none", "--no-tlog", "--lockstep-spin-us", "0"])
    pair.start()
    gcs = Gcs(pair.gcs_port, pair)
    try:
        gcs.until("'Hit the ground'", lambda: any("Hit the ground" in t for t in gcs.texts))
        falling = [t for t in gcs.texts if t.startswith("Falling at")]
        assert falling and falling[0].endswith("disarmed in the air"), gcs.texts
        hit = float(next(t for t in gcs.texts if "Hit the ground" in t).split()[4])
        assert hit > 15.0, f"{hit} m/s: 20 m of free fall (less drag) is about 19 m/s"
    finally:
        gcs.conn.close()
        pair.stop()
