"""Why the SLERP law's 10- and 20-deg steps are 3-7 % above the lag-aware optimum: the rotor-lag
prediction against the robustness overshoot (docs/CONTROL.md, "Targets not met").

Flies the Iris roll 10/20/30/90 and pitch 10/20 deg steps at 220 and 1000 deg/s, and roll 10,
pitch 90 and roll 90 under every robustness case of analysis.stepsim.CASES, for the default
gains and the variants given by --variants; prints the settling times (ms) and the worst
nominal and robustness overshoot.

    .venv/bin/python tools/small_step_probe.py
    .venv/bin/python tools/small_step_probe.py --trace   # roll 10 at 220: law vs optimum
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from analysis.stepsim import CASES, StepJob, fly_batch, params_for_vehicle  # noqa: E402
from fc.params.table import ParamError  # noqa: E402
from geometry import quaternion as qm  # noqa: E402
from sitl.vehicle import Vehicle, load_vehicle  # noqa: E402

DEG = math.pi / 180.0
STEPS = (("roll", (1, 0, 0), 10), ("roll", (1, 0, 0), 20), ("pitch", (0, 1, 0), 10),
         ("pitch", (0, 1, 0), 20), ("roll", (1, 0, 0), 30), ("roll", (1, 0, 0), 90))
ROBUST = (((1, 0, 0), 10), ((0, 1, 0), 90), ((1, 0, 0), 90))
DEFAULT_VARIANTS = ";ATT_LAG_COMP=1.0;ATT_LAG_COMP=0.9;ATT_PHI_PRED=0.3;ATT_ACC_MARGIN=0.95"


def _trace(v: Vehicle) -> int:
    import numpy as np

    from analysis.optimal import OptimalStepError, time_optimal_step
    from analysis.stepsim import fly_step

    try:
        o = time_optimal_step(v, "roll", 10 * DEG, 220 * DEG, collective="hover")
    except OptimalStepError as e:
        print(f"optimum not available: {e}", file=sys.stderr)
        return 2
    p = params_for_vehicle(v, overrides={"ATT_RATE_MAX": 220.0})
    r = fly_step(v, p, qm.IDENTITY, qm.from_axis_angle((1, 0, 0), 10 * DEG), 0.3)
    print(f"band entry: optimum {1000 * o.band_time_s:.1f} ms, law {1000 * r.settling_s:.1f} ms")
    print("| t ms | optimum deg | optimum deg/s | optimum commands (+ pair, - pair) "
          "| law deg | law deg/s | law motors |")
    print("|---:|---:|---:|---|---:|---:|---|")
    for k in range(0, 50, 2):
        t = k * 0.002
        i = min(int(np.searchsorted(o.t, t)), len(o.t) - 1)
        c = o.commands[min(i, len(o.commands) - 1)]
        m = ", ".join(f"{x:.2f}" for x in r.motors[k])
        print(f"| {1000 * t:.0f} | {math.degrees(o.angle[i]):.2f} | "
              f"{math.degrees(o.rate[i]):.1f} | {c[0]:.2f}, {c[1]:.2f} | "
              f"{10 - r.angle_deg[k]:.2f} | {math.degrees(r.w[k][0]):.1f} | {m} |")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variants", default=DEFAULT_VARIANTS,
                    help="';'-separated NAME=VALUE[,NAME=VALUE] sets ('' = the defaults)")
    ap.add_argument("--trace", action="store_true",
                    help="instead: the roll 10 deg step at 220 deg/s, the flown law against "
                         "the lag-aware optimum (needs casadi), every 4 ms")
    a = ap.parse_args(argv)
    v = load_vehicle("iris")
    if a.trace:
        return _trace(v)
    print("| variant | " + " | ".join(f"{n} {d} @{r}" for r in (220, 1000)
                                       for n, _, d in STEPS)
          + " | nominal os % | robustness os % |")
    print("|---|" + "---:|" * (2 * len(STEPS) + 2))
    for var in a.variants.split(";"):
        try:
            ov = {k: float(x) for k, x in (kv.split("=") for kv in var.split(",") if kv)}
            jobs, n_nom = [], 0
            for rate in (220.0, 1000.0):
                p = params_for_vehicle(v, overrides={"ATT_RATE_MAX": rate, **ov})
                jobs += [StepJob(v, p, qm.IDENTITY, qm.from_axis_angle(ax, d * DEG))
                         for _, ax, d in STEPS]
            n_nom = len(jobs)
            for rate in (220.0, 1000.0):
                p = params_for_vehicle(v, overrides={"ATT_RATE_MAX": rate, **ov})
                jobs += [StepJob(v, p, qm.IDENTITY, qm.from_axis_angle(ax, d * DEG), c, seed=17)
                         for c in CASES for ax, d in ROBUST]
        except (ValueError, ParamError) as e:
            print(f"bad variant {var!r}: {e}", file=sys.stderr)
            return 2
        res = fly_batch(jobs, 1.5)
        nom, rob = res[:n_nom], res[n_nom:]
        cells = [var or "defaults"] + [f"{1000 * r.settling_s:.1f}" for r in nom]
        cells += [f"{max(100 * r.overshoot_frac for r in nom):.1f}",
                  f"{max(100 * r.overshoot_frac for r in rob):.1f}"]
        print("| " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
