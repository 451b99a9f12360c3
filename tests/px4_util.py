"""Helpers for the end-to-end tests with the real PX4 v1.16.1 SITL binary (tests/test_px4_e2e.py)
and tools/bench_px4.py: our simulator (``python -m sitl --px4``) and PX4 (sitl/px4_process.py)
as real processes, and a pymavlink ground station on PX4's ground-station port.

The build is the one ``$PX4_BUILD_DIR`` names (docs/PX4_SITL.md says how to make one); without
it the tests skip and say so, as tests/test_px4_fly_e2e.py does.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from sitl.px4_params import px4_param_env, px4_params
from sitl.px4_process import Px4NotFound, Px4Sitl, find_px4_binary
from sitl.vehicle import default_vehicle, load_vehicle

REPO = Path(__file__).resolve().parent.parent


def px4_build_dir() -> str | None:
    """The PX4 build to test against, or None (then: skip)."""
    cand = os.environ.get("PX4_BUILD_DIR")
    if not cand:
        return None
    try:
        find_px4_binary(cand)
    except Px4NotFound:
        return None
    return cand


def why_no_px4() -> str:
    try:
        find_px4_binary(os.environ.get("PX4_BUILD_DIR"))
    except Px4NotFound as exc:
        return f"no PX4 SITL build: {exc}"
    return ""


class Gcs:
    """A pymavlink ground station talking to PX4's ground-station link (UDP 18570 + N): it
    sends first, so PX4 answers to its port, and never binds the shared 14550."""

    def __init__(self, instance: int, auto_send: bool = True) -> None:
        self.instance = instance
        #: False: nothing is sent in the background (heartbeats, setpoints): call `send_now`
        #: (a gated driver sends only while the simulation is held)
        self.auto_send = auto_send
        self.sysid = instance + 1
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{18570 + instance}",
                                               source_system=255, source_component=190)
        self.attitudes: list[tuple[int, tuple[float, float, float, float]]] = []
        #: wall-clock (time.monotonic) receipt of each of `attitudes`
        self.attitude_wall: list[float] = []
        self.statustexts: list[str] = []
        self.heartbeat = None
        self._stop = threading.Event()
        self._setpoint: tuple[tuple[float, float, float, float], float] | None = None
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    def start(self) -> Gcs:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.conn.close()

    def _loop(self) -> None:
        last_hb = 0.0
        last_sp = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if not self.auto_send:
                last_hb = last_sp = now + 1e9
            if now - last_hb > 0.5:
                self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                             0, 0, 0)
                last_hb = now
            sp = self._setpoint
            if sp is not None and now - last_sp > 0.02:
                q, thrust = sp
                self.conn.mav.set_attitude_target_send(0, self.sysid, 1, 0b00000111, list(q),
                                                       0, 0, 0, thrust)
                last_sp = now
            m = self.conn.recv_match(blocking=True, timeout=0.01)
            while m is not None:
                self._handle(m)
                m = self.conn.recv_match(blocking=False)

    def _handle(self, m: object) -> None:
        t = m.get_type()  # type: ignore[attr-defined]
        if m.get_srcSystem() != self.sysid:  # type: ignore[attr-defined]
            return
        with self._lock:
            if t == "ATTITUDE_QUATERNION":
                self.attitudes.append((m.time_boot_ms, (m.q1, m.q2, m.q3, m.q4)))  # type: ignore
                self.attitude_wall.append(time.monotonic())
            elif t == "HEARTBEAT" and m.get_srcComponent() == 1:  # type: ignore[attr-defined]
                self.heartbeat = m
            elif t == "STATUSTEXT":
                self.statustexts.append(m.text)  # type: ignore[attr-defined]
            elif t == "COMMAND_ACK":
                self.acks.append(m)
        return

    acks: list = []

    def speed(self, after_s: float = 0.0) -> float:
        """Simulated time over wall time between the first ATTITUDE_QUATERNION at or after
        ``after_s`` of simulated time and the last one received (from outside, as a passive
        ground station sees it)."""
        with self._lock:
            pairs = [(ms, w) for (ms, _), w in zip(self.attitudes, self.attitude_wall,
                                                   strict=True) if ms / 1000.0 >= after_s]
        if len(pairs) < 2 or pairs[-1][1] <= pairs[0][1]:
            return float("nan")
        return (pairs[-1][0] - pairs[0][0]) / 1000.0 / (pairs[-1][1] - pairs[0][1])

    def send_now(self) -> None:
        """One HEARTBEAT and the current setpoint (if any), now."""
        self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        sp = self._setpoint
        if sp is not None:
            self.conn.mav.set_attitude_target_send(0, self.sysid, 1, 0b00000111, list(sp[0]),
                                                   0, 0, 0, sp[1])

    def command_once(self, command: int, *params: float) -> None:
        """One COMMAND_LONG, no wait for its ACK."""
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(self.sysid, 1, command, 0, *p)

    def set_attitude_setpoint(self, q: tuple[float, float, float, float], thrust: float) -> None:
        """Stream SET_ATTITUDE_TARGET (type_mask 7: attitude and thrust only) at 50 Hz."""
        self._setpoint = (q, thrust)

    def command(self, command: int, *params: float, timeout_s: float = 10.0) -> int:
        """COMMAND_LONG to PX4 (resent every 0.5 s); returns the COMMAND_ACK result."""
        p = list(params) + [0.0] * (7 - len(params))
        self.acks = []
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.conn.mav.command_long_send(self.sysid, 1, command, 0, *p)
            t_end = time.monotonic() + 0.5
            while time.monotonic() < t_end:
                for a in list(self.acks):
                    if a.command == command:
                        return int(a.result)
                time.sleep(0.01)
        raise TimeoutError(f"no COMMAND_ACK for command {command} within {timeout_s} s")

    def wait_heartbeat(self, timeout_s: float = 20.0) -> None:
        deadline = time.monotonic() + timeout_s
        while self.heartbeat is None:
            if time.monotonic() > deadline:
                raise TimeoutError("no HEARTBEAT from PX4")
            time.sleep(0.05)

    def armed(self) -> bool:
        hb = self.heartbeat
        return hb is not None and bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    def main_mode(self) -> int:
        hb = self.heartbeat
        return -1 if hb is None else (hb.custom_mode >> 16) & 0xFF

    def sim_time_s(self) -> float:
        with self._lock:
            return self.attitudes[-1][0] / 1000.0 if self.attitudes else 0.0

    def wait_sim_time(self, t_s: float, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while self.sim_time_s() < t_s:
            if time.monotonic() > deadline:
                raise TimeoutError(f"simulation time did not reach {t_s} s "
                                   f"(at {self.sim_time_s():.2f} s)")
            time.sleep(0.02)

    def arm_offboard(self, thrust: float, timeout_s: float = 40.0) -> float:
        """Stream a level setpoint, switch to OFFBOARD and arm, retrying while PX4's preflight
        checks settle (EKF2 alignment, GPS checks); returns the simulation time of arming."""
        self.set_attitude_setpoint((1.0, 0.0, 0.0, 0.0), thrust)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.main_mode() != 6:
                self.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0)
            if self.main_mode() == 6 and not self.armed():
                self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            t_end = time.monotonic() + 0.5
            while time.monotonic() < t_end:
                if self.armed() and self.main_mode() == 6:
                    return self.sim_time_s()
                time.sleep(0.02)
        raise TimeoutError("PX4 did not arm in OFFBOARD; its messages: "
                           + " | ".join(self.statustexts[-10:]))


def tilt_deg(q: tuple[float, float, float, float]) -> float:
    """Angle between body z and world z, deg."""
    w, x, y, z = q
    c = 1.0 - 2.0 * (x * x + y * y)
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


@contextmanager
def px4_in_our_simulator(instance: int, workdir: Path, *sim_args: str,
                         vehicle: str | None = None, extra_params: dict[str, float] | None = None,
                         ) -> Iterator[tuple[subprocess.Popen[bytes], Px4Sitl]]:
    """Our simulator (``python -m sitl --px4 -i N``) and PX4 for instance N, both stopped on
    exit whatever happens. The simulator's output goes to ``workdir/sim.log``, PX4's to
    ``workdir/px4.log``."""
    build = px4_build_dir()
    if build is None:
        raise Px4NotFound(why_no_px4())
    workdir.mkdir(parents=True, exist_ok=True)
    v = default_vehicle() if vehicle is None else load_vehicle(vehicle)
    params = px4_params(v)
    params.update(extra_params or {})
    veh = [] if vehicle is None else ["--vehicle", vehicle]
    sim_log = open(workdir / "sim.log", "wb")  # noqa: SIM115 - closed below
    sim = subprocess.Popen(
        [sys.executable, "-m", "sitl", "--px4", "-i", str(instance), "--px4-build", build,
         "--px4-connect-timeout", "30", *veh, *sim_args],
        cwd=REPO, stdout=sim_log, stderr=subprocess.STDOUT)
    px4 = Px4Sitl(build, instance=instance, workdir=workdir / "px4",
                  param_env=px4_param_env(params))
    try:
        px4.start()
        yield sim, px4
    finally:
        px4.stop()
        if sim.poll() is None:
            sim.terminate()
            try:
                sim.wait(10)
            except subprocess.TimeoutExpired:
                sim.kill()
                sim.wait(5)
        sim_log.close()
