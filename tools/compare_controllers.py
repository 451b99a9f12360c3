"""Compare the SLERP law with PX4 v1.16.1's multicopter chain on one plant, and write every table.

Both controllers fly the same simulated Iris (analysis/stepsim.py: controller at 500 Hz, the
simulator's RK4 dynamics at 1 kHz on the test stand, rotor lag, collective at hover; PX4's chain
is fc/control/px4/chain.py: gyro filters, attitude and rate control, its own allocator). At each
body-rate limit R in 220, 720 and 1000 deg/s (SLERP: ATT_RATE_MAX = R on the eigen-axis rate;
PX4: MC_ROLLRATE_MAX = MC_PITCHRATE_MAX = MC_YAWRATE_MAX = R per axis, PX4's own rule) they fly
roll and pitch 10-180 deg, yaw 30-180 deg, 90 and 180 deg about three fixed random axes,
combined targets, and the robustness cases of :data:`analysis.stepsim.CASES` (the plant
perturbed, the same for both). Reported: settling time to 2 deg, overshoot, great-circle
deviation, peak body rate, the ratio to the lag-free bound (analysis/bounds.py, magnitude limit
R) and, for roll and pitch, to the lag-aware optimum (analysis/optimal.py, collective at hover).
Then moving targets and disturbance rejection (analysis/tracking.py), and the targets of issue
14. Writes docs/CONTROL.md between the GENERATED markers.

    .venv/bin/python tools/compare_controllers.py --workers 2
    .venv/bin/python tools/compare_controllers.py --workers 2 --no-optimum   # about 3x faster
    .venv/bin/python tools/compare_controllers.py --engine dask|ray [--address ADDR]

Runs on the campaign engine (analysis/campaign_engine.py ``map_tasks``: local processes, Dask or
Ray); the steps fly on the vectorised roads (``analysis.campaign.fly_batch_vector``: the SLERP
law and PX4's chain for many steps at once, each the scalar controller bit for bit).
"""

from __future__ import annotations

import argparse
import math
import pickle
import shlex
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from analysis.campaign import fly_batch_vector  # noqa: E402
from analysis.campaign_engine import ENGINES, EngineError, map_tasks  # noqa: E402
from analysis.stepsim import (  # noqa: E402
    CASES,
    Case,
    StepJob,
    StepResult,
    params_for_vehicle,  # noqa: E402
)
from analysis.tracking import (  # noqa: E402
    DISTURBANCE_NM,
    TRACKS,
    DisturbanceResult,
    TrackResult,
    fly_disturbance,
    fly_track,
)
from geometry import quaternion as qm  # noqa: E402
from geometry.quaternion import Quat  # noqa: E402
from sitl.vehicle import load_vehicle  # noqa: E402

DEG = math.pi / 180.0
VEHICLE = "iris"
RATES = (220, 720, 1000)
LAWS = {0: "SLERP", 1: "PX4"}
RP_ANGLES = (10, 20, 30, 45, 60, 90, 135, 180)
YAW_ANGLES = (30, 60, 90, 135, 180)
N_RANDOM_AXES = 3
RANDOM_ANGLES = (90, 180)
COMBINED = (  # (name, roll, pitch, yaw) deg, one target each (q = yaw * pitch * roll)
    ("roll 60 + yaw 90", 60, 0, 90),
    ("pitch 45 + yaw 90", 0, 45, 90),
    ("roll 30 + pitch 30 + yaw 60", 30, 30, 60),
    ("roll 90 + pitch 45 + yaw 135", 90, 45, 135),
)
ROBUST_STEPS = ("roll 90", "pitch 90", "yaw 90", "axis A 90", "roll 60 + yaw 90")
DURATION = 4.0
BEGIN, END = "<!-- BEGIN GENERATED -->", "<!-- END GENERATED -->"


@dataclass(frozen=True)
class Step:
    category: str  # roll, pitch, yaw, random, combined
    name: str
    angle: float  # deg (eigen-angle of the step)
    goal: Quat


def random_axis(k: int) -> tuple[float, float, float]:
    """Fixed random axis ``k`` (A, B, C): a seeded normal draw, normalized."""
    v = np.random.default_rng(1000 + k).normal(size=3)
    v /= np.linalg.norm(v)
    return (float(v[0]), float(v[1]), float(v[2]))


def steps() -> list[Step]:
    out = []
    for cat, ax in (("roll", (1.0, 0.0, 0.0)), ("pitch", (0.0, 1.0, 0.0))):
        out += [Step(cat, f"{cat} {a}", a, qm.from_axis_angle(ax, a * DEG)) for a in RP_ANGLES]
    out += [Step("yaw", f"yaw {a}", a, qm.from_axis_angle((0, 0, 1), a * DEG))
            for a in YAW_ANGLES]
    for k in range(N_RANDOM_AXES):
        ax = random_axis(k)
        out += [Step("random", f"axis {'ABC'[k]} {a}", a, qm.from_axis_angle(ax, a * DEG))
                for a in RANDOM_ANGLES]
    for name, r, p, y in COMBINED:
        g = qm.from_euler(r * DEG, p * DEG, y * DEG)
        out.append(Step("combined", name, math.degrees(qm.angle_between(qm.IDENTITY, g)), g))
    return out


def overrides(rate: float, law: int) -> dict[str, float]:
    return {"ATT_CONTROLLER": law, "ATT_RATE_MAX": rate, "MC_ROLLRATE_MAX": rate,
            "MC_PITCHRATE_MAX": rate, "MC_YAWRATE_MAX": rate}


@dataclass(frozen=True)
class Row:
    law: str
    rate: int
    case: str
    step: str
    category: str
    result: StepResult


Spec = tuple[int, int, str, str]  # law, rate, case name, step name


def _run_chunk(specs: list[Spec]) -> list[Row]:
    v = load_vehicle(VEHICLE)
    by_name = {s.name: s for s in steps()}
    jobs = []
    for law, rate, case_name, step_name in specs:
        case = next((c for c in CASES if c.name == case_name), Case())
        st = by_name[step_name]
        jobs.append(StepJob(v, params_for_vehicle(v, overrides=overrides(rate, law)),
                            qm.IDENTITY, st.goal, case, seed=17, bound_rate_max=rate * DEG))
    res = fly_batch_vector(jobs, DURATION)
    return [Row(LAWS[s[0]], s[1], s[2], s[3], by_name[s[3]].category, r)
            for s, r in zip(specs, res, strict=True)]


def _optimum(job: tuple[str, float, int]) -> tuple[tuple[str, float, int], float]:
    from analysis.optimal import OptimalStepError, time_optimal_step

    axis, deg, rate = job
    try:
        t = time_optimal_step(load_vehicle(VEHICLE), axis, deg * DEG, rate * DEG,
                              collective="hover").band_time_s
    except OptimalStepError:
        t = math.nan
    return job, t


def _track_job(job: tuple[int, int, str]) -> tuple[tuple[int, int, str], TrackResult]:
    law, rate, name = job
    v = load_vehicle(VEHICLE)
    return job, fly_track(v, params_for_vehicle(v, overrides=overrides(rate, law)), name)


def _dist_job(job: tuple[int, int, int]) -> tuple[tuple[int, int, int], DisturbanceResult]:
    law, rate, axis = job
    v = load_vehicle(VEHICLE)
    return job, fly_disturbance(v, params_for_vehicle(v, overrides=overrides(rate, law)), axis)


@dataclass
class Results:
    rows: list[Row]
    optimum: dict[tuple[str, float, int], float]
    tracks: dict[tuple[int, int, str], TrackResult]
    dist: dict[tuple[int, int, int], DisturbanceResult]
    wall_s: float


def _task(item: tuple[str, object]) -> object:
    """One engine task: ``("steps", specs)``, ``("optimum", job)``, ``("track", job)`` or
    ``("dist", job)``."""
    kind, job = item
    if kind == "steps":
        return _run_chunk(job)  # type: ignore[arg-type]
    if kind == "optimum":
        return _optimum(job)  # type: ignore[arg-type]
    if kind == "track":
        return _track_job(job)  # type: ignore[arg-type]
    return _dist_job(job)  # type: ignore[arg-type]


def run_all(n_jobs: int, with_optimum: bool, engine: str = "local",
            address: str | None = None) -> Results:
    t0 = time.perf_counter()
    specs: list[Spec] = []
    for rate in RATES:
        for law in LAWS:
            specs += [(law, rate, "nominal", s.name) for s in steps()]
            specs += [(law, rate, c.name, s) for c in CASES for s in ROBUST_STEPS]
    n = max(1, n_jobs * 6)
    items: list[tuple[str, object]] = [("steps", specs[i::n]) for i in range(n)]
    ojobs = [(ax, float(a), r) for r in RATES for ax in ("roll", "pitch") for a in RP_ANGLES]
    if with_optimum:
        items += [("optimum", j) for j in ojobs]
    items += [("track", (law, r, name)) for r in RATES for law in LAWS for name in TRACKS]
    items += [("dist", (law, r, ax)) for r in RATES for law in LAWS for ax in (0, 1, 2)]
    out = map_tasks(_task, items, engine=engine, workers=n_jobs, address=address)
    rows: list[Row] = []
    opt: dict[tuple[str, float, int], float] = {}
    tracks: dict[tuple[int, int, str], TrackResult] = {}
    dist: dict[tuple[int, int, int], DisturbanceResult] = {}
    for (kind, _), r in zip(items, out, strict=True):
        if kind == "steps":
            rows += r  # type: ignore[arg-type]
        elif kind == "optimum":
            opt[r[0]] = r[1]  # type: ignore[index]
        elif kind == "track":
            tracks[r[0]] = r[1]  # type: ignore[index]
        else:
            dist[r[0]] = r[1]  # type: ignore[index]
    return Results(rows, opt, tracks, dist, time.perf_counter() - t0)


# -- tables ------------------------------------------------------------------------------------
def _f(x: float | None, nd: int = 2) -> str:
    return "never" if x is None or not math.isfinite(x) else f"{x:.{nd}f}"


def _sel(res: Results, rate: int, case: str = "nominal") -> dict[tuple[str, str], StepResult]:
    return {(r.law, r.step): r.result for r in res.rows if r.rate == rate and r.case == case}


AXES_OPTIMA: dict[tuple[str, int], float] = {}
"""Lag-aware optima of the other steps (``--axes-optimum``: tools/optimal_limit.py --axes)."""


def _opt_of(res: Results, step: Step, rate: int) -> float:
    if step.category not in ("roll", "pitch"):
        return AXES_OPTIMA.get((step.name, rate), math.nan)
    return res.optimum.get((step.category, float(step.angle), rate), math.nan)


def step_table(res: Results, rate: int) -> str:
    sel = _sel(res, rate)
    out = [
        "| step | bound s | optimum s | SLERP s | /bound | /opt | os % | gc deg | peak dps "
        "| PX4 s | /bound | /opt | os % | gc deg | peak dps | SLERP/PX4 |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for st in steps():
        s, p = sel[("SLERP", st.name)], sel[("PX4", st.name)]
        opt = _opt_of(res, st, rate)
        cells = [st.name, f"{s.bound.band_s:.3f}", _f(opt, 3) if math.isfinite(opt) else "-"]
        for r in (s, p):
            m = r.metrics
            cells += [_f(r.settling_s, 3), _f(r.ratio),
                      _f(r.settling_s / opt) if math.isfinite(opt) else "-",
                      f"{100 * r.overshoot_frac:.1f}",
                      f"{m.max_great_circle_deviation_deg:.1f}",
                      f"{m.peak_rate_dps or 0.0:.0f}"]
        cells.append(_f(s.settling_s / p.settling_s))
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def summary_table(res: Results) -> str:
    """Per rate and category: the median and worst SLERP/PX4 time ratio, the worst ratio to
    the bound of each law, and the worst overshoot."""
    out = ["| rate dps | steps | SLERP/PX4 median | SLERP/PX4 worst (step) | SLERP faster on "
           "| SLERP worst /bound | PX4 worst /bound | SLERP worst os % | PX4 worst os % |",
           "|---:|---|---:|---|---:|---:|---:|---:|---:|"]
    cats = ("roll", "pitch", "yaw", "random", "combined")
    for rate in RATES:
        sel = _sel(res, rate)
        for cat in cats:
            names = [s.name for s in steps() if s.category == cat]
            q = [(sel[("SLERP", n)].settling_s / sel[("PX4", n)].settling_s, n) for n in names]
            worst = max(q)
            faster = sum(1 for x, _ in q if x < 1.0)
            out.append(
                f"| {rate} | {cat} | {_f(statistics.median(x for x, _ in q))} | "
                f"{_f(worst[0])} ({worst[1]}) | {faster}/{len(q)} | "
                f"{_f(max(sel[('SLERP', n)].ratio for n in names))} | "
                f"{_f(max(sel[('PX4', n)].ratio for n in names))} | "
                f"{max(100 * sel[('SLERP', n)].overshoot_frac for n in names):.1f} | "
                f"{max(100 * sel[('PX4', n)].overshoot_frac for n in names):.1f} |")
    return "\n".join(out)


def robust_table(res: Results, rate: int) -> str:
    out = ["| case | " + " | ".join(f"{s} SLERP / PX4 s" for s in ROBUST_STEPS)
           + " | worst os % SLERP / PX4 | worst gc deg SLERP / PX4 |",
           "|---|" + "---:|" * (len(ROBUST_STEPS) + 2)]
    for case in CASES:
        sel = _sel(res, rate, case.name)
        cells = [case.name]
        for s in ROBUST_STEPS:
            a, b = sel[("SLERP", s)], sel[("PX4", s)]
            mark = "" if a.settling_s <= b.settling_s else " **"
            cells.append(f"{_f(a.settling_s, 3)} / {_f(b.settling_s, 3)}{mark}")
        os_s = max(100 * sel[("SLERP", s)].overshoot_frac for s in ROBUST_STEPS)
        os_p = max(100 * sel[("PX4", s)].overshoot_frac for s in ROBUST_STEPS)
        gc_s = max(sel[("SLERP", s)].metrics.max_great_circle_deviation_deg for s in ROBUST_STEPS)
        gc_p = max(sel[("PX4", s)].metrics.max_great_circle_deviation_deg for s in ROBUST_STEPS)
        cells += [f"{os_s:.1f} / {os_p:.1f}", f"{gc_s:.1f} / {gc_p:.1f}"]
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def track_table(res: Results) -> str:
    out = ["| rate dps | target | SLERP RMS deg | PX4 RMS deg | SLERP/PX4 | SLERP max deg "
           "| PX4 max deg |", "|---:|---|---:|---:|---:|---:|---:|"]
    for rate in RATES:
        for name in TRACKS:
            s, p = res.tracks[(0, rate, name)], res.tracks[(1, rate, name)]
            out.append(f"| {rate} | {name} | {s.rms_deg:.3f} | {p.rms_deg:.3f} | "
                       f"{_f(s.rms_deg / p.rms_deg)} | {s.max_deg:.2f} | {p.max_deg:.2f} |")
    return "\n".join(out)


def _rec(t: float) -> str:
    if t == 0.0:
        return "never left"
    return "not back" if not math.isfinite(t) else f"{t:.3f}"


def _time_ratio(t_px4: float, t_slerp: float) -> str:
    if t_slerp == 0.0:
        return "SLERP never left 2 deg"
    if not math.isfinite(t_px4):
        return "PX4 not back"
    return f"{t_px4 / t_slerp:.2f}"


def dist_table(res: Results) -> str:
    out = ["| rate dps | axis | SLERP peak deg | PX4 peak deg | SLERP/PX4 peak "
           "| SLERP back in 2 deg s | PX4 back in 2 deg s | PX4/SLERP time |",
           "|---:|---|---:|---:|---:|---:|---:|---:|"]
    for rate in RATES:
        for ax in (0, 1, 2):
            s, p = res.dist[(0, rate, ax)], res.dist[(1, rate, ax)]
            out.append(f"| {rate} | {'xyz'[ax]} | {s.peak_deg:.2f} | {p.peak_deg:.2f} | "
                       f"{_f(s.peak_deg / p.peak_deg)} | {_rec(s.recover_s)} | "
                       f"{_rec(p.recover_s)} | {_time_ratio(p.recover_s, s.recover_s)} |")
    return "\n".join(out)


def targets_table(res: Results) -> str:
    """The targets of issue 14, each met or not, with the worst case."""
    rows = []
    # 1. never slower than PX4 (nominal steps, every rate; robustness cases)
    worst, n_bad, n = 0.0, 0, 0
    worst_name = ""
    for r in RATES:
        for case in ["nominal"] + [c.name for c in CASES]:
            sel = _sel(res, r, case)
            for (law, name), s in sel.items():
                if law != "SLERP":
                    continue
                q = s.settling_s / sel[("PX4", name)].settling_s
                n += 1
                n_bad += q > 1.0
                if q > worst:
                    worst, worst_name = q, f"{name}, {r} dps, {case}"
    rows.append(("never slower than PX4 (every nominal step and robustness case, every rate)",
                 n_bad == 0, f"slower on {n_bad}/{n}; worst SLERP/PX4 {worst:.2f} ({worst_name})"))
    # 2. within 5 % of the lag-aware optimum on roll/pitch 10-180
    if res.optimum:
        q = []
        for r in RATES:
            sel = _sel(res, r)
            for st in steps():
                if st.category not in ("roll", "pitch"):  # the next row's (--axes-optimum)
                    continue
                o = _opt_of(res, st, r)
                if math.isfinite(o):
                    q.append((sel[("SLERP", st.name)].settling_s / o, f"{st.name}, {r} dps"))
        w = max(q)
        n_ok = sum(1 for x, _ in q if x <= 1.05)
        rows.append(("within 5 % of the lag-aware optimum, roll/pitch 10-180, every rate",
                     n_ok == len(q), f"{n_ok}/{len(q)} within; worst {w[0]:.3f} ({w[1]})"))
    if AXES_OPTIMA:  # yaw, random-axis and combined steps (analysis/optimal_axes.py)
        q = [(_sel(res, r)[("SLERP", st.name)].settling_s / AXES_OPTIMA[(st.name, r)],
              f"{st.name}, {r} dps") for r in RATES for st in steps()
             if (st.name, r) in AXES_OPTIMA]
        n_all = sum(1 for st in steps() if st.category not in ("roll", "pitch")) * len(RATES)
        if q:
            w = max(q)
            n_ok = sum(1 for x, _ in q if x <= 1.05)
            rows.append(("within 5 % of the lag-aware optimum, yaw / random-axis / combined",
                         n_ok == n_all, f"{n_ok}/{len(q)} within ({len(q)} of {n_all} "
                         f"optima computed); worst {w[0]:.3f} ({w[1]})"))
    # 3. moving targets: RMS at most half PX4's
    q = [(res.tracks[(0, r, t)].rms_deg / res.tracks[(1, r, t)].rms_deg, f"{t}, {r} dps")
         for r in RATES for t in TRACKS]
    w = max(q)
    rows.append(("moving targets: RMS error <= 0.5 x PX4's", w[0] <= 0.5,
                 f"{sum(1 for x, _ in q if x <= 0.5)}/{len(q)} met; worst {w[0]:.2f} ({w[1]})"))
    # 4. disturbance: back within 2 deg >= 2x as fast, peak <= 0.5 x
    tq, pk = [], []
    for r in RATES:
        for ax in (0, 1, 2):
            s, p = res.dist[(0, r, ax)], res.dist[(1, r, ax)]
            tq.append((p.recover_s / s.recover_s if s.recover_s > 0 else math.inf,
                       f"{'xyz'[ax]}, {r} dps"))
            pk.append((s.peak_deg / p.peak_deg, f"{'xyz'[ax]}, {r} dps"))
    wt, wp = min(tq), max(pk)
    never = sum(1 for r in RATES for ax in (0, 1, 2) if res.dist[(0, r, ax)].recover_s == 0.0)
    msg = (f"SLERP never leaves the 2-deg band in {never}/{len(tq)}; " if never else "") + (
        f"worst PX4/SLERP time {_f(wt[0])} ({wt[1]})" if math.isfinite(wt[0]) else
        "PX4: " + ", ".join(f"{'xyz'[ax]} {_rec(res.dist[(1, RATES[0], ax)].recover_s)}"
                            for ax in (0, 1, 2)) + f" at {RATES[0]} dps")
    rows.append((f"{DISTURBANCE_NM} N*m step: back within 2 deg >= 2x as fast as PX4",
                 wt[0] >= 2.0, msg))
    rows.append((f"{DISTURBANCE_NM} N*m step: peak error <= 0.5 x PX4's", wp[0] <= 0.5,
                 f"worst SLERP/PX4 peak {wp[0]:.2f} ({wp[1]})"))
    out = ["| target | met | measured |", "|---|---|---|"]
    out += [f"| {t} | {'yes' if ok else 'NO'} | {m} |" for t, ok, m in rows]
    return "\n".join(out)


def render(res: Results, command: str) -> str:
    parts = [
        f"Produced by `{command}` ({VEHICLE}; simulated time only, deterministic; "
        f"{res.wall_s:.0f} s wall on this machine).",
        "",
        "### Targets (issue 14)",
        "",
        targets_table(res),
        "",
        "### Summary: SLERP settling time over PX4's, per category",
        "",
        "SLERP/PX4 < 1: the SLERP law settles (2 deg, for good) sooner. /bound: settling over "
        "the lag-free time-optimal band time with the body-rate magnitude limited to R.",
        "",
        summary_table(res),
        "",
    ]
    for rate in RATES:
        parts += [f"### Every step at {rate} deg/s", "", step_table(res, rate), ""]
    for rate in RATES:
        parts += [f"### Robustness at {rate} deg/s (settling s, SLERP / PX4; ** SLERP slower)",
                  "", robust_table(res, rate), ""]
    parts += ["### Moving targets (streamed setpoints, analysis/tracking.py)", "",
              track_table(res), "",
              f"### Disturbance rejection ({DISTURBANCE_NM} N*m step torque while holding level)",
              "", dist_table(res), ""]
    return "\n".join(parts)


def _clean_command(command: str) -> str:
    """The command as a reader reruns it: without --save/--load and their files."""
    toks = shlex.split(command)
    out = []
    skip = False
    for t in toks:
        if skip:
            skip = False
            continue
        if t in ("--save", "--load"):
            skip = True
            continue
        if t.startswith(("--save=", "--load=")):
            continue
        out.append(t)
    return " ".join(shlex.quote(t) for t in out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--engine", choices=ENGINES, default="local",
                    help="campaign engine (default local processes)")
    ap.add_argument("--address", help="dask scheduler or ray cluster address")
    ap.add_argument("--workers", "--jobs", dest="jobs", type=int, default=2,
                    help="workers (default 2; --jobs is the old name)")
    ap.add_argument("--no-optimum", action="store_true",
                    help="skip the lag-aware optimum (IPOPT, most of the time)")
    ap.add_argument("--axes-optimum", type=Path,
                    help="the yaw/random/combined optima of tools/optimal_limit.py --axes --json")
    ap.add_argument("--doc", type=Path, default=ROOT / "docs" / "CONTROL.md")
    ap.add_argument("--save", type=Path, help="also keep the flown results in this pickle")
    ap.add_argument("--load", type=Path,
                    help="render from a --save pickle instead of flying (tables only)")
    args = ap.parse_args(argv)
    if args.jobs < 1:
        print("--workers must be >= 1", file=sys.stderr)
        return 2
    if args.axes_optimum is not None:
        from analysis.optimal import OptimalStepError
        from analysis.optimal_axes import load_axes_optima

        try:
            AXES_OPTIMA.update(load_axes_optima(args.axes_optimum))
        except OptimalStepError as e:
            print(str(e), file=sys.stderr)
            return 2
    command = "python tools/compare_controllers.py " + " ".join(
        shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))
    if args.load is not None:
        try:
            with args.load.open("rb") as fh:
                res, command = pickle.load(fh)  # the command that flew them
        except (OSError, pickle.UnpicklingError, EOFError, ValueError, TypeError) as e:
            print(f"cannot load {args.load}: {e}", file=sys.stderr)
            return 2
    else:
        try:
            res = run_all(args.jobs, not args.no_optimum, args.engine, args.address)
        except EngineError as e:
            print(f"compare_controllers: {e}", file=sys.stderr)
            return 1
        if args.save is not None:
            with args.save.open("wb") as fh:
                pickle.dump((res, command), fh)
    body = render(res, _clean_command(command))
    text = args.doc.read_text() if args.doc.exists() else f"# Control quality\n\n{BEGIN}\n{END}\n"
    if BEGIN not in text or END not in text:
        text += f"\n{BEGIN}\n{END}\n"
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    args.doc.write_text(f"{head}{BEGIN}\n{body}\n{END}{tail}")
    print(targets_table(res))
    print(summary_table(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
