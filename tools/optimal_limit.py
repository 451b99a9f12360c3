"""The lag-aware limit of Iris roll and pitch steps at a body-rate limit, against both laws.

For each step: the lag-free rate-limited band time (analysis.bounds), the lag-aware optimum
(analysis.optimal: the simulator's own rotor lag, collective held at hover and collective free),
the SLERP law and PX4 v1.16.1's chain flown in the same in-process simulation as
tools/compare_controllers.py (both limited to ``--rate`` deg/s: ATT_RATE_MAX, and every
MC_*RATE_MAX), and each law's settling time over the best optimum. Prints a markdown table
(docs/CONTROL.md quotes it). Each optimum takes IPOPT 3 to 20 s on this machine.

    .venv/bin/python tools/optimal_limit.py --jobs 2
    .venv/bin/python tools/optimal_limit.py --steps roll:135 --collective hover --rate 720
"""

from __future__ import annotations

import argparse
import math
import shlex
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from analysis.bounds import step_bound  # noqa: E402
from analysis.optimal import OptimalStepError, time_optimal_step  # noqa: E402
from analysis.stepsim import fly_step, params_for_vehicle  # noqa: E402
from geometry import quaternion as qm  # noqa: E402
from sitl.vehicle import VehicleError, load_vehicle  # noqa: E402

DEG = math.pi / 180.0
RATE_DPS = 220.0
AXES = {"roll": (1.0, 0.0, 0.0), "pitch": (0.0, 1.0, 0.0)}
DEFAULT_STEPS = "roll:60,roll:90,roll:135,roll:180,pitch:60,pitch:90,pitch:135,pitch:180"


Job = tuple[str, str, float, str, float]


def _optimum(job: Job) -> tuple[Job, float, float]:
    veh, axis, deg, collective, rate = job
    t0 = time.perf_counter()
    try:
        o = time_optimal_step(load_vehicle(veh), axis, deg * DEG, rate * DEG,
                              collective=collective)
        t = o.band_time_s
    except OptimalStepError as e:
        print(f"{axis} {deg:g} deg, {collective}: {e}", file=sys.stderr)
        t = math.nan
    return job, t, time.perf_counter() - t0


def _flown(veh: str, axis: str, deg: float, rate: float) -> tuple[float, float, float]:
    """(lag-free band time, SLERP settling, PX4 settling), s."""
    v = load_vehicle(veh)
    goal = qm.from_axis_angle(AXES[axis], deg * DEG)
    bound = step_bound(v, qm.IDENTITY, goal, rate_max=rate * DEG).band_s
    out = []
    for law in (0, 1):
        p = params_for_vehicle(v, overrides={
            "ATT_RATE_MAX": rate, "MC_ROLLRATE_MAX": rate, "MC_PITCHRATE_MAX": rate,
            "MC_YAWRATE_MAX": rate, "ATT_CONTROLLER": law})
        out.append(fly_step(v, p, qm.IDENTITY, goal, 4.0).settling_s)
    return bound, out[0], out[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicle", default="iris")
    ap.add_argument("--steps", default=DEFAULT_STEPS, help="axis:deg,... (axes roll, pitch)")
    ap.add_argument("--collective", default="hover,free", help="hover, free or both")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--rate", type=float, default=RATE_DPS,
                    help=f"body-rate limit, deg/s (default {RATE_DPS:g})")
    a = ap.parse_args(argv)
    try:
        steps = [(s.split(":")[0], float(s.split(":")[1])) for s in a.steps.split(",")]
        if any(ax not in AXES or not 2.0 < d <= 180.0 for ax, d in steps):
            raise ValueError
    except (ValueError, IndexError):
        print(f"bad --steps {a.steps!r}: axis:deg with axis roll or pitch, 2 < deg <= 180",
              file=sys.stderr)
        return 2
    try:
        load_vehicle(a.vehicle)
    except VehicleError as e:
        print(f"cannot load vehicle {a.vehicle!r}: {e}", file=sys.stderr)
        return 2
    cols = [c for c in a.collective.split(",") if c]
    if not cols or any(c not in ("hover", "free") for c in cols):
        print(f"bad --collective {a.collective!r}: hover, free or hover,free", file=sys.stderr)
        return 2
    if not 1.0 <= a.rate <= 1800.0:
        print(f"bad --rate {a.rate!r}: 1..1800 deg/s", file=sys.stderr)
        return 2
    jobs = [(a.vehicle, ax, d, c, a.rate) for ax, d in steps for c in cols]
    with ProcessPoolExecutor(max_workers=max(1, a.jobs)) as ex:
        opt = {j: (t, w) for j, t, w in ex.map(_optimum, jobs)}
    args = " ".join(shlex.quote(x) for x in (argv or sys.argv[1:]))
    cmd = f"python tools/optimal_limit.py {args}"
    print(f"`{cmd.strip()}` ({a.vehicle}, body-rate limit {a.rate:g} deg/s; times in s)\n")
    head = ["step", "lag-free bound"] + [f"optimum, collective {c}" for c in cols] + [
        "SLERP", "SLERP / best optimum", "PX4", "PX4 / best optimum", "IPOPT wall s"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for ax, d in steps:
        bound, slerp, px4 = _flown(a.vehicle, ax, d, a.rate)
        ts = [opt[(a.vehicle, ax, d, c, a.rate)][0] for c in cols]
        best = min(ts)
        wall = sum(opt[(a.vehicle, ax, d, c, a.rate)][1] for c in cols)
        cells = [f"{ax} {d:g}", f"{bound:.4f}"] + [f"{t:.4f}" for t in ts] + [
            f"{slerp:.4f}", f"{slerp / best:.3f}", f"{px4:.4f}", f"{px4 / best:.3f}",
            f"{wall:.0f}"]
        print("| " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
