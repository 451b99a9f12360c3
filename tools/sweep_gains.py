"""Sweep the SLERP law's gains against the control-quality targets (docs/CONTROL.md).

For every gain set in the grid, flies a representative step set on the Iris (body-rate limit
set not to bind) plus the robustness cases, several gain sets in one batch
(:func:`analysis.campaign.fly_batch_vector`: the law and mixer of all slots and their physics
each in one vectorised step), and scores it by
the worst target: ``score = max(value / limit)`` over

- settling time / bang-bang band time: <= 1.2 roll/pitch 30..180 deg, <= 1.5 at 10 deg,
  <= 1.3 yaw, random-axis and combined steps;
- nominal overshoot <= 2 % of the step, great-circle deviation <= 1 deg;
- every robustness case: settled (else score inf), overshoot <= 10 %.

A score <= 1 meets every target on the set. Ties are broken by the mean settling ratio.

    .venv/bin/python tools/sweep_gains.py --jobs 2 --out docs/sweep.csv
    .venv/bin/python tools/sweep_gains.py --engine dask [--address tcp://HOST:8786]

The gain sets run on the campaign engine (analysis/campaign_engine.py: ``--engine local``
processes, ``dask`` or ``ray``), a few gain sets per task, and each task flies all of its sets'
steps in one batch on the vectorised law (:func:`analysis.campaign.fly_batch_vector`, the
scalar law to the last bit).

``--gyro 0,0.1,0.2`` sweeps ``ATT_GYRO_MARGIN`` instead (the other gains at their defaults):
for each value the Iris score as above, plus the racer's random-axis 135/180-deg steps (the
axes of tools/compare_controllers.py) and its combined 180-deg step with the rate limit at
2000 deg/s: settling ratio, overshoot %, great-circle deviation, peak rate.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from analysis.campaign import fly_batch_vector, resolve_kernel  # noqa: E402
from analysis.campaign_engine import ENGINES, EngineError, map_tasks  # noqa: E402
from analysis.stepsim import CASES, Case, StepJob, params_for_vehicle  # noqa: E402
from geometry import quaternion as qm  # noqa: E402
from sitl.vehicle import load_vehicle  # noqa: E402

DEG = math.pi / 180.0
FREE_RATE_DPS = 2000.0

# (name, axis or None for the combined step, angle deg, ratio limit)
COMBINED = qm.mul(qm.from_axis_angle((0, 0, 1), 60 * DEG), qm.from_axis_angle((1, 0, 0), 45 * DEG))
NOMINAL_STEPS: list[tuple[str, qm.Quat, float]] = [
    ("roll 10", qm.from_axis_angle((1, 0, 0), 10 * DEG), 1.5),
    ("roll 30", qm.from_axis_angle((1, 0, 0), 30 * DEG), 1.2),
    ("roll 90", qm.from_axis_angle((1, 0, 0), 90 * DEG), 1.2),
    ("roll 180", qm.from_axis_angle((1, 0, 0), 180 * DEG), 1.2),
    ("pitch 10", qm.from_axis_angle((0, 1, 0), 10 * DEG), 1.5),
    ("pitch 60", qm.from_axis_angle((0, 1, 0), 60 * DEG), 1.2),
    ("pitch 180", qm.from_axis_angle((0, 1, 0), 180 * DEG), 1.2),
    ("yaw 30", qm.from_axis_angle((0, 0, 1), 30 * DEG), 1.3),
    ("yaw 180", qm.from_axis_angle((0, 0, 1), 180 * DEG), 1.3),
    ("random 90", qm.from_axis_angle((0.3, -0.5, 0.8), 90 * DEG), 1.3),
    ("random 10", qm.from_axis_angle((-0.6, 0.2, 0.7), 10 * DEG), 1.3),
    ("combined", COMBINED, 1.3),
    # small steps: overshoot only (tests/test_attitude.py flies these too)
    ("small 1", qm.from_axis_angle((0.3, -0.9, 0.3), 1 * DEG), math.inf),
    ("small 5", qm.from_axis_angle((0.3, -0.9, 0.3), 5 * DEG), math.inf),
]
ROBUST_STEPS: list[tuple[str, qm.Quat]] = [
    ("roll 10", qm.from_axis_angle((1, 0, 0), 10 * DEG)),
    ("roll 90", qm.from_axis_angle((1, 0, 0), 90 * DEG)),
    ("pitch 30", qm.from_axis_angle((0, 1, 0), 30 * DEG)),
    ("yaw 90", qm.from_axis_angle((0, 0, 1), 90 * DEG)),
]

# Stage 1 (coarse, docs/CONTROL.md): margin 0.65/0.7/0.75 x lag comp 0.75/1/1.25 x angle gain
# 20/25/30 x rate gain 100/150. Stage 2 (the default grid) refines around the stage-1 best.
GRIDS = {
    "coarse": {
        "ATT_ACC_MARGIN": [0.65, 0.7, 0.75],
        "ATT_LAG_COMP": [0.75, 1.0, 1.25],
        "ATT_ANG_K": [20.0, 25.0, 30.0],
        "ATT_RATE_K": [100.0, 150.0],
    },
    "fine": {
        "ATT_ACC_MARGIN": [0.65, 0.7, 0.75],
        "ATT_LAG_COMP": [1.0, 1.15, 1.3],
        "ATT_ANG_K": [22.0, 25.0, 28.0],
        "ATT_RATE_K": [150.0, 200.0, 250.0],
    },
    # Stage 3: with the torque-effectiveness learning (ATT_ACC_ADAPT) the braking curve can
    # plan with more of the authority
    "adapt": {
        "ATT_ACC_ADAPT": [0.5],
        "ATT_ACC_MARGIN": [0.85, 0.9, 0.95],
        "ATT_LAG_COMP": [1.0, 1.25, 1.5],
        "ATT_ANG_K": [22.0, 25.0, 28.0],
        "ATT_RATE_K": [100.0, 150.0, 250.0],
    },
    # Stage 4: with the predicted remaining angle (ATT_PHI_PRED) the approach is damped for
    # any rotor lag, so the angle gain can rise
    "predict": {
        "ATT_ACC_ADAPT": [0.5],
        "ATT_PHI_PRED": [0.5, 0.75, 1.0],
        "ATT_ACC_MARGIN": [0.85, 0.9, 0.95],
        "ATT_LAG_COMP": [1.0],
        "ATT_ANG_K": [30.0, 40.0, 50.0],
        "ATT_RATE_K": [150.0, 250.0],
    },
    # Stage 6: the same with the 1- and 5-degree steps' overshoot in the score
    "final": {
        "ATT_ACC_ADAPT": [0.5],
        "ATT_PHI_PRED": [0.75, 0.9, 1.2],
        "ATT_ACC_MARGIN": [0.85, 0.88],
        "ATT_LAG_COMP": [1.0, 1.2],
        "ATT_ANG_K": [30.0, 40.0, 50.0],
        "ATT_RATE_K": [100.0, 150.0, 250.0],
    },
    # Stage 7: with the prediction near 1 (physically: the body runs one lag ahead of w_p),
    # the braking curve can plan with more of the authority
    "margin": {
        "ATT_ACC_ADAPT": [0.5],
        "ATT_PHI_PRED": [0.9, 1.0],
        "ATT_ACC_MARGIN": [0.92, 0.95, 0.98],
        "ATT_LAG_COMP": [0.9, 1.0],
        "ATT_ANG_K": [40.0, 50.0],
        "ATT_RATE_K": [150.0, 250.0],
    },
    # Stage 8: the integral gain damps the small steps (its integrand is the feedback
    # acceleration, which a lagging approach leaves positive), so the prediction can drop back
    "integral": {
        "ATT_ACC_ADAPT": [0.5],
        "ATT_PHI_PRED": [0.6, 0.75],
        "ATT_RATE_I": [600.0, 900.0, 1200.0],
        "ATT_ACC_MARGIN": [0.85, 0.88],
        "ATT_LAG_COMP": [1.0, 1.1],
        "ATT_ANG_K": [50.0, 60.0],
        "ATT_RATE_K": [250.0],
    },
    # Stage 9: refine stage 8 (more integral, higher angle gain)
    "integral2": {
        "ATT_ACC_ADAPT": [0.5],
        "ATT_PHI_PRED": [0.5, 0.6],
        "ATT_RATE_I": [1200.0, 1600.0, 2000.0],
        "ATT_ACC_MARGIN": [0.85],
        "ATT_LAG_COMP": [1.1, 1.2],
        "ATT_ANG_K": [60.0, 70.0],
        "ATT_RATE_K": [250.0],
    },
    # Stage 5: refine around the stage-4 best (margin 0.85, prediction 0.75, gain 50)
    "refine": {
        "ATT_ACC_ADAPT": [0.5],
        "ATT_PHI_PRED": [0.6, 0.75],
        "ATT_ACC_MARGIN": [0.85, 0.88, 0.9],
        "ATT_LAG_COMP": [0.9, 1.0, 1.1],
        "ATT_ANG_K": [50.0, 60.0, 70.0],
        "ATT_RATE_K": [250.0, 350.0],
    },
}


def _jobs(ov: dict[str, float]) -> list[StepJob]:
    v = load_vehicle("iris")
    jobs = [StepJob(v, params_for_vehicle(v, overrides=ov), qm.IDENTITY, g)
            for _, g, _ in NOMINAL_STEPS]
    robust: list[Case] = list(CASES)
    for c in robust:
        p = params_for_vehicle(v, overrides=ov)
        jobs += [StepJob(v, p, qm.IDENTITY, g, c, seed=1) for _, g in ROBUST_STEPS]
    return jobs


def evaluate_many(sets: list[dict[str, float]], duration: float = 1.6) -> list[dict[str, float]]:
    """:func:`evaluate` for several gain sets, all their steps flown in one batch."""
    ovs = [{"ATT_RATE_MAX": FREE_RATE_DPS, **o} for o in sets]
    per = [_jobs(ov) for ov in ovs]
    res = fly_batch_vector([j for js in per for j in js], duration,
                           kernel=resolve_kernel("auto"))
    out, at = [], 0
    for ov, js in zip(ovs, per, strict=True):
        out.append(_score(ov, res[at:at + len(js)]))
        at += len(js)
    return out


def evaluate(overrides: dict[str, float], duration: float = 1.6) -> dict[str, float]:
    """Fly the sweep set with ``overrides`` (MAVLink names) on the Iris; return the score and
    the worst value of each target family."""
    return evaluate_many([overrides], duration)[0]


def _score(ov: dict[str, float], res: list) -> dict[str, float]:  # type: ignore[type-arg]
    nominal = res[: len(NOMINAL_STEPS)]
    worst_ratio = max(r.ratio / lim for r, (_, _, lim) in zip(nominal, NOMINAL_STEPS,
                                                                strict=True))
    worst_os = max(r.overshoot_frac for r in nominal) / 0.02
    worst_gc = max(r.metrics.max_great_circle_deviation_deg for r in nominal) / 1.0
    rob = res[len(NOMINAL_STEPS):]
    settled = all(r.metrics.settling_time_s is not None for r in rob)
    worst_rob = max(r.overshoot_frac for r in rob) / 0.10 if settled else math.inf
    score = max(worst_ratio, worst_os, worst_gc, worst_rob)
    mean_ratio = sum(r.ratio for r in nominal) / len(nominal)
    return {**ov, "score": score, "ratio": worst_ratio, "overshoot": worst_os,
            "gc": worst_gc, "robust": worst_rob, "mean_ratio": mean_ratio}


def _compare_goal(category: str, angle_deg: int) -> qm.Quat:
    """The random-axis / combined goals of tools/compare_controllers.py (same seeds)."""
    a = angle_deg * DEG
    if category == "random":
        rng = np.random.default_rng(angle_deg + 1000)
        return qm.from_axis_angle(tuple(float(c) for c in rng.normal(size=3)), a)
    rng = np.random.default_rng(angle_deg + 2000)
    az = float(rng.uniform(0, 2 * math.pi))
    return qm.from_axis_angle((math.cos(az), math.sin(az), 1.0), a)


GYRO_RACER_STEPS = (("random", 135), ("random", 180), ("combined", 180))


def evaluate_gyro(margin: float) -> dict[str, float]:
    """``ATT_GYRO_MARGIN = margin``: the Iris sweep score and the racer's large off-axis
    steps (rate limit 2000 deg/s)."""
    row = evaluate({"ATT_GYRO_MARGIN": margin})
    v = load_vehicle("racer")
    p = params_for_vehicle(v, overrides={"ATT_RATE_MAX": FREE_RATE_DPS,
                                         "ATT_GYRO_MARGIN": margin})
    res = fly_batch_vector([StepJob(v, p, qm.IDENTITY, _compare_goal(c, a))
                            for c, a in GYRO_RACER_STEPS], 1.0, kernel=resolve_kernel("auto"))
    for (c, a), r in zip(GYRO_RACER_STEPS, res, strict=True):
        k = f"racer_{c}{a}"
        row[f"{k}_ratio"] = r.ratio
        row[f"{k}_os_pct"] = 100.0 * r.overshoot_frac
        row[f"{k}_gc_deg"] = r.metrics.max_great_circle_deviation_deg
        row[f"{k}_peak_dps"] = r.metrics.peak_rate_dps or 0.0
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--jobs", "--workers", type=int, default=2, dest="jobs",
                    help="worker processes / CPUs (default 2)")
    ap.add_argument("--engine", choices=ENGINES, default="local",
                    help="campaign engine: local processes (default), dask or ray")
    ap.add_argument("--address", help="Dask scheduler / Ray cluster (default: a local one)")
    ap.add_argument("--sets-per-task", type=int, default=4,
                    help="gain sets flown together in one task (default 4)")
    ap.add_argument("--out", type=Path, default=None, help="CSV of every gain set")
    ap.add_argument("--top", type=int, default=15, help="rows to print")
    ap.add_argument("--grid", choices=sorted(GRIDS), default="integral2", help="which grid")
    ap.add_argument("--gyro", default=None,
                    help="comma-separated ATT_GYRO_MARGIN values to sweep instead of --grid")
    args = ap.parse_args(argv)
    if args.gyro is not None:
        margins = [float(x) for x in args.gyro.split(",")]
        try:
            rows = map_tasks(evaluate_gyro, margins, engine=args.engine, workers=args.jobs,
                             address=args.address)
        except EngineError as e:
            print(f"sweep_gains: {e}", file=sys.stderr)
            return 1
        cols = ["ATT_GYRO_MARGIN", "score", *(k for k in rows[0] if k.startswith("racer_"))]
        if args.out:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            with open(args.out, "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=list(rows[0]))
                w.writeheader()
                w.writerows(rows)
        print("| " + " | ".join(cols) + " |")
        print("|" + "---:|" * len(cols))
        for r in rows:
            print("| " + " | ".join(f"{r[c]:.3g}" for c in cols) + " |")
        return 0
    grid = GRIDS[args.grid]
    keys = list(grid)
    combos = [dict(zip(keys, vals, strict=True)) for vals in itertools.product(*grid.values())]
    k = max(1, args.sets_per_task)
    try:
        parts = map_tasks(evaluate_many, [combos[i:i + k] for i in range(0, len(combos), k)],
                          engine=args.engine, workers=args.jobs, address=args.address)
    except EngineError as e:
        print(f"sweep_gains: {e}", file=sys.stderr)
        return 1
    rows = [r for p in parts for r in p]
    rows.sort(key=lambda r: (r["score"], r["mean_ratio"]))
    cols = list(rows[0])
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        with open(args.out, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=cols)
            w.writeheader()
            w.writerows(rows)
    print(" ".join(f"{c:>14}" for c in cols))
    for r in rows[: args.top]:
        print(" ".join(f"{r[c]:>14.3f}" for c in cols))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
