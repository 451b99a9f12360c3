#!/usr/bin/env python3
"""Lockstep speed of the estimator path against the truth path: both processes for real.

    .venv/bin/python tools/bench_sensor_path.py [--seconds 10] [--rounds 3] [--steady]

Each round flies the same scenario (arm, a 30 deg roll step every second) on the test stand,
``python -m sitl --lockstep`` against ``python -m fc --lockstep``, once on the truth path and
once on the estimator path (``--sensors --truth-divider 1`` / ``--attitude-source
estimator``), alternating so that a change in the machine's load hits both. It reports the
wall time and the CPU time of both processes (user + system, from resource.getrusage of the
children) per control period, and the estimator path's cost as a ratio to the truth path's in
the same round. No tlog, no ground-station traffic beyond the defaults.
"""

from __future__ import annotations

import argparse
import os
import resource
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    p: int = s.getsockname()[1]
    s.close()
    return p


def _scenario(seconds: float, folder: Path) -> Path:
    folder.mkdir(exist_ok=True)
    lines = ['name = "bench"', "thrust = 0.52", f"duration_s = {seconds}", "[[event]]",
             "t = 0.1", "arm = true"]
    t, sign = 0.5, 1
    while t < seconds - 0.5:
        lines += ["[[event]]", f"t = {t}", f"euler_deg = [{30 * sign}, 0, 0]"]
        t, sign = t + 1.0, -sign
    lines += ["[[event]]", f"t = {seconds - 0.2}", "disarm = true"]
    p = folder / "bench.toml"
    p.write_text("\n".join(lines) + "\n")
    return p


def run(estimator: bool, seconds: float, scenario: Path) -> tuple[float, float]:
    """(wall s, CPU s of both children) for one flight."""
    port = _port()
    sim = [sys.executable, "-m", "sitl", "--lockstep", "--stand", "--quiet",
           "--link", f"udpin:127.0.0.1:{port}", "--duration", str(seconds + 10.0)]
    fc = [sys.executable, "-m", "fc", "--lockstep", "--sim", f"udpout:127.0.0.1:{port}",
          "--gcs", f"{_port()}:0", "--no-tlog", "--params", "none", "--scenario", str(scenario),
          "-q"]
    if estimator:
        sim += ["--sensors", "--truth-divider", "1"]
        fc += ["--attitude-source", "estimator"]
    pin = len(os.sched_getaffinity(0)) >= 2
    if pin:
        sim += ["--cpu", "0"]
        fc += ["--cpu", "1"]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.monotonic()
    ps = subprocess.Popen(sim, cwd=ROOT)
    pf = subprocess.Popen(fc, cwd=ROOT)
    rc = pf.wait(timeout=600)
    wall = time.monotonic() - t0
    ps.terminate()
    ps.wait(timeout=30)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    if rc != 0:
        raise SystemExit(f"bench_sensor_path: the flight controller exited with {rc}")
    return wall, cpu


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per flight")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--steady", action="store_true",
                    help="leave the process start-up out: each path also flies a 1-s flight, "
                         "and the figures are the difference (the steady per-period cost)")
    args = ap.parse_args(argv)
    short = 1.0 if args.steady else 0.0
    if args.steady and args.seconds <= short + 1.0:
        ap.error("--steady needs --seconds above 2")
    periods = (args.seconds - short) * 500
    ratios_wall, ratios_cpu = [], []
    with tempfile.TemporaryDirectory() as tmp:
        scen = _scenario(args.seconds, Path(tmp))
        scen_short = _scenario(short, Path(tmp) / "short") if args.steady else scen
        for r in range(args.rounds):
            wt, ct = run(False, args.seconds, scen)
            we, ce = run(True, args.seconds, scen)
            if args.steady:  # minus the same flights' first second and start-up
                w0, c0 = run(False, short, scen_short)
                w1, c1 = run(True, short, scen_short)
                wt, ct, we, ce = wt - w0, ct - c0, we - w1, ce - c1
            ratios_wall.append(we / wt)
            ratios_cpu.append(ce / ct)
            print(f"round {r + 1}: truth {wt / periods * 1e6:.0f} us wall, {ct / periods * 1e6:.0f}"
                  f" us CPU per period; estimator {we / periods * 1e6:.0f} us wall, "
                  f"{ce / periods * 1e6:.0f} us CPU; ratio wall {we / wt:.2f}, CPU {ce / ct:.2f}",
                  flush=True)
    what = ("steady: start-up and the first second left out" if args.steady else
            "includes process start-up, the same for both")
    print(f"estimator path / truth path, median of {args.rounds}: wall "
          f"{statistics.median(ratios_wall):.2f}x, CPU {statistics.median(ratios_cpu):.2f}x "
          f"({what}); load average {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
