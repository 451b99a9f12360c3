"""Per-period CPU cost of the simulator process in lockstep, with and without the physics.

Runs ``python -m sitl --lockstep`` on a free port, plays a minimal flight controller (answers
every ATTITUDE_QUATERNION with a hover HIL_ACTUATOR_CONTROLS) for N periods, and reads the
simulator's CPU time (user + system) from /proc. The physics share is measured in this process
by running the same number of dynamics steps; the difference is the simulator's own overhead
(codec, sockets, loop). Prints a small report; no assertions.

    .venv/bin/python tools/bench_sitl_process.py [--periods 5000] [--stand]
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import psutil
from pymavlink.dialects.v20 import common as mavlink

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from protocol.mavlink import MavCodec  # noqa: E402
from sitl import dynamics  # noqa: E402
from sitl.vehicle import default_vehicle, hover_command  # noqa: E402


def free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port: int = s.getsockname()[1]
    s.close()
    return port


def physics_cost_us(steps_per_period: int, periods: int, stand: bool) -> float:
    v = default_vehicle()
    u = hover_command(v)
    fn = dynamics.make_stepper(v, 0.001)
    st = dynamics.initial_state(v, position=(0, 0, -10.0), on_ground=False if stand else None)
    cmd = (u, u, u, u)
    z = (0.0, 0.0, 0.0)
    t = time.process_time()
    for _ in range(periods * steps_per_period):
        st = fn(st, cmd, True, stand, z, z, z)
    return (time.process_time() - t) / periods * 1e6


def run_once(args: argparse.Namespace) -> tuple[float, float]:
    """One run: (wall us per period round trip, simulator CPU us per period)."""
    port = free_port()
    launcher = os.environ.get("SITL_BENCH_CMD", "-m sitl").split()  # e.g. a profiler script
    cmd = [sys.executable, *launcher, "--lockstep", "--quiet", "--altitude", "10",
           "--link", f"udpin:127.0.0.1:{port}"] + (["--stand"] if args.stand else [])
    proc = subprocess.Popen(cmd, cwd=ROOT)
    ps = psutil.Process(proc.pid)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.2)
    codec = MavCodec(1, 1)
    dest = ("127.0.0.1", port)
    u = hover_command(default_vehicle())
    controls = [u] * 4 + [0.0] * 12
    hb = codec.encode(mavlink.MAVLink_heartbeat_message(2, 0, 0, 0, 4, 3))
    try:
        got_first = False
        while not got_first:  # wait for the process to come up
            sock.sendto(hb, dest)
            try:
                sock.recvfrom(4096)
                got_first = True
            except TimeoutError:
                pass
        n = 0
        cpu0 = wall0 = 0.0
        period_ms = -1
        act = mavlink.MAVLink_hil_actuator_controls_message(0, controls, 128, 1)
        while n < args.periods + 200:
            data, _ = sock.recvfrom(4096)
            for m in codec.decode(data):
                if m.id != mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
                    continue
                if m.time_boot_ms == period_ms:
                    continue
                period_ms = m.time_boot_ms
                n += 1
                if n == 200:  # warm-up done
                    c = ps.cpu_times()
                    cpu0 = c.user + c.system
                    wall0 = time.perf_counter()
                act.time_usec = m.time_boot_ms * 1000
                sock.sendto(codec.encode(act), dest)
        c = ps.cpu_times()
        cpu = (c.user + c.system - cpu0) / args.periods * 1e6
        wall = (time.perf_counter() - wall0) / args.periods * 1e6
    finally:
        proc.terminate()
        proc.wait(5)
    return wall, cpu


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--periods", type=int, default=5000)
    ap.add_argument("--repeat", type=int, default=3, help="runs; the best is reported")
    ap.add_argument("--stand", action="store_true")
    args = ap.parse_args()
    runs = [run_once(args) for _ in range(args.repeat)]
    wall = min(r[0] for r in runs)
    cpu = min(r[1] for r in runs)
    phys = min(physics_cost_us(2, args.periods, args.stand) for _ in range(args.repeat))
    print(f"periods {args.periods} x {args.repeat} runs (best), cores {os.cpu_count()}, "
          f"load {os.getloadavg()[0]:.2f}")
    print(f"wall per period (round trip, both sides): {wall:7.1f} us  "
          f"({2000.0 / wall:.1f}x real time at 500 Hz)")
    print(f"simulator CPU per period:                 {cpu:7.1f} us")
    print(f"  physics (2 steps, measured here):       {phys:7.1f} us")
    print(f"  simulator's own share:                  {cpu - phys:7.1f} us")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
