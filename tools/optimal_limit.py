"""The lag-aware limit of Iris roll and pitch steps at a body-rate limit, against both laws.

For each step: the lag-free rate-limited band time (analysis.bounds), the lag-aware optimum
(analysis.optimal: the simulator's own rotor lag, collective held at hover and collective free),
the SLERP law and PX4 v1.16.1's chain flown in the same in-process simulation as
tools/compare_controllers.py (both limited to ``--rate`` deg/s: ATT_RATE_MAX, and every
MC_*RATE_MAX), and each law's settling time over the best optimum. Prints a markdown table
(docs/CONTROL.md quotes it). Each optimum takes IPOPT 3 to 20 s on this machine.

    .venv/bin/python tools/optimal_limit.py --jobs 2
    .venv/bin/python tools/optimal_limit.py --steps roll:135 --collective hover --rate 720

``--axes`` does the same for the steps of tools/compare_controllers.py that are not a roll or
pitch (yaw 30-180, 90 and 180 deg about the three fixed random axes, the combined targets) with
analysis/optimal_axes.py (the full rigid body, four rotor states; IPOPT started from the flown
SLERP law, ``--start bang`` from the lag-free bang-cruise-bang profile), at every ``--rates``
limit; ``--json FILE`` keeps the optima for ``tools/compare_controllers.py --axes-optimum FILE``.
A solve takes IPOPT 0.5 to 5 minutes on this machine.

    .venv/bin/python tools/optimal_limit.py --axes --jobs 2 --json docs/optimal_axes.json
    .venv/bin/python tools/optimal_limit.py --axes --steps "yaw 90" --rates 220 --start flown,bang
"""

from __future__ import annotations

import argparse
import math
import shlex
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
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


AxesJob = tuple[str, str, int, str]  # vehicle, step name, rate dps, start


def _axes_optimum(job: AxesJob, max_iter: int,
                  great_circle_deg: float | None = None) -> tuple[AxesJob, dict[str, object]]:
    from analysis.optimal_axes import axes_step_goal, bang_guess, flown_guess, time_optimal_rotation

    veh, name, rate, start = job
    v = load_vehicle(veh)
    goal = axes_step_goal(name)
    t0 = time.perf_counter()
    gc = None if great_circle_deg is None else great_circle_deg * DEG
    try:
        guess = (flown_guess(v, goal, float(rate)) if start == "flown"
                 else bang_guess(v, goal, rate * DEG))
        o = time_optimal_rotation(v, goal, rate * DEG, guess, max_iter=max_iter,
                                  great_circle_rad=gc)
        rec: dict[str, object] = {
            "band_time_s": o.band_time_s, "status": o.status, "iterations": o.iterations,
            "peak_rate_dps": o.peak_rate / DEG, "replay_error_deg": o.replay_error_rad / DEG,
            "gc_dev_deg": float(o.great_circle_dev.max()) / DEG,
            "guess_band_time_s": o.guess_band_time_s}
    except OptimalStepError as e:
        print(f"{name} at {rate} deg/s from the {start} start: {e}", file=sys.stderr)
        rec = {"band_time_s": math.nan, "status": f"failed: {e}"[:200]}
    rec["wall_s"] = time.perf_counter() - t0
    return job, rec


def _flown_goal(veh: str, goal: qm.Quat, rate: float) -> tuple[float, float, float]:
    """(lag-free band time, SLERP settling, PX4 settling), s, for any goal."""
    v = load_vehicle(veh)
    bound = step_bound(v, qm.IDENTITY, goal, rate_max=rate * DEG).band_s
    out = []
    for law in (0, 1):
        p = params_for_vehicle(v, overrides={
            "ATT_RATE_MAX": rate, "MC_ROLLRATE_MAX": rate, "MC_PITCHRATE_MAX": rate,
            "MC_YAWRATE_MAX": rate, "ATT_CONTROLLER": law})
        out.append(fly_step(v, p, qm.IDENTITY, goal, 4.0).settling_s)
    return bound, out[0], out[1]


def axes_render(path: Path) -> int:
    """Print the table of a ``--json`` file: per step and rate, the lag-free bound, the
    optimum, both laws over it, the bound over it (what a law that keeps to the great circle
    can at best reach, as far as the bound is one) and the replay error (the optimum's
    commands flown through the simulator's RK4 step: its largest distance from the
    optimum's attitude; large when IPOPT stopped far from feasible). When the file has the
    great-circle optima (``--great-circle``), :func:`axes_targets` follows."""
    import json

    from analysis.optimal_axes import AXES_STEPS, optimum_key

    try:
        optima = json.loads(path.read_text())["optima"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        print(f"cannot read {path}: {e}", file=sys.stderr)
        return 2
    rates = sorted({int(k.rsplit(" @ ", 1)[1]) for k in optima})
    print("| rate dps | step | lag-free bound s | optimum s | gc dev deg | peak dps | SLERP s "
          "| SLERP / optimum | within 5 % | bound / optimum | PX4 s | PX4 / optimum | IPOPT "
          "| replay deg |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|---|---:|---:|---:|---|---:|")
    n_ok = n = 0
    for r in rates:
        for name in AXES_STEPS:
            rec = optima.get(optimum_key(name, r))
            if rec is None or "band_time_s" not in rec:
                continue
            t = float(rec["band_time_s"])
            if not math.isfinite(t):
                print(f"| {r} | {name} | - | failed | | | | | | | | | {rec.get('status')} | |")
                continue
            q = rec["slerp_s"] / t
            n += 1
            n_ok += q <= 1.05
            print(f"| {r} | {name} | {rec['bound_s']:.4f} | {t:.4f} | {rec['gc_dev_deg']:.1f} "
                  f"| {rec['peak_rate_dps']:.0f} | {rec['slerp_s']:.4f} | {q:.3f} | "
                  f"{'yes' if q <= 1.05 else 'NO'} | {rec['bound_s'] / t:.3f} | "
                  f"{rec['px4_s']:.4f} | {rec['px4_s'] / t:.2f} | {rec['status']} | "
                  f"{rec['replay_error_deg']:.2f} |")
    print(f"\n{n_ok}/{n} within 5 % of the optimum.")
    if any("gc_band_time_s" in rec for rec in optima.values()):
        print()
        print(axes_targets(optima))
    return 0


def target_verdict(slerp: float, free: float, gc: float, bound: float) -> str:
    """One step's verdict on the 5 % target: ``met``; ``infeasible`` when even the
    great-circle optimum ``gc`` (or, where it is not known, the lag-free eigen-axis ``bound``)
    is more than 5 % above the free optimum, so no law that keeps to the great circle can
    meet it; ``open`` when a great-circle law could (the SLERP law is slower than it need
    be). Times in s; ``gc`` may be nan."""
    if slerp <= 1.05 * free:
        return "met"
    floor = gc if math.isfinite(gc) else bound
    return "infeasible" if floor > 1.05 * free else "open"


def axes_targets(optima: dict[str, dict[str, object]]) -> str:
    """The targets table: per step and rate the free optimum, the great-circle optimum, the
    SLERP law, their ratios and the verdict of :func:`target_verdict`."""
    from analysis.optimal_axes import AXES_STEPS, optimum_key

    lim = sorted({float(v["gc_limit_deg"]) for v in optima.values()  # type: ignore[arg-type]
                  if "gc_limit_deg" in v})
    out = [f"Great-circle optimum: the path held within {', '.join(f'{x:g}' for x in lim)} deg "
           "of the great circle in each of the two directions across it (`--great-circle`; "
           "at most 1.41x that off it), the same model otherwise.", "",
           "| rate dps | step | free optimum s | great-circle optimum s | gc opt / free "
           "| SLERP s | SLERP / free | SLERP / gc opt | bound / free | verdict | gc IPOPT "
           "| gc replay deg |",
           "|---:|---|---:|---:|---:|---:|---:|---:|---:|---|---|---:|"]
    count: dict[str, int] = {}
    rates = sorted({int(k.rsplit(" @ ", 1)[1]) for k in optima})
    for r in rates:
        for name in AXES_STEPS:
            rec = optima.get(optimum_key(name, r))
            if rec is None or "band_time_s" not in rec:
                continue
            free = float(rec["band_time_s"])  # type: ignore[arg-type]
            slerp, bound = float(rec["slerp_s"]), float(rec["bound_s"])  # type: ignore[arg-type]
            gc = float(rec.get("gc_band_time_s", math.nan))  # type: ignore[arg-type]
            v = target_verdict(slerp, free, gc, bound)
            count[v] = count.get(v, 0) + 1
            note = " (law below it)" if math.isfinite(gc) and slerp < gc else ""
            gcs = (f"{gc:.4f}", f"{gc / free:.3f}", f"{slerp / gc:.3f}{note}") if math.isfinite(
                gc) else ("-", "-", "-")
            out.append(
                f"| {r} | {name} | {free:.4f} | {gcs[0]} | {gcs[1]} | {slerp:.4f} | "
                f"{slerp / free:.3f} | {gcs[2]} | {bound / free:.3f} | {v} | "
                f"{rec.get('gc_status', '-')} | "
                + (f"{float(rec['gc_replay_error_deg']):.2f} |"  # type: ignore[arg-type]
                   if "gc_replay_error_deg" in rec else "- |"))
    out += ["", ", ".join(f"{k} {count.get(k, 0)}" for k in ("met", "open", "infeasible"))
            + f" of {sum(count.values())}."]
    return "\n".join(out)


def axes_main(a: argparse.Namespace, argv: list[str] | None) -> int:
    from analysis.optimal_axes import AXES_STEPS

    names = list(AXES_STEPS) if a.steps == DEFAULT_STEPS else [
        s.strip() for s in a.steps.split(",") if s.strip()]
    bad = [n for n in names if n not in AXES_STEPS]
    if bad or not names:
        print(f"bad --steps {a.steps!r} with --axes: names among {', '.join(AXES_STEPS)}",
              file=sys.stderr)
        return 2
    try:
        rates = [int(r) for r in a.rates.split(",")]
        if any(not 1 <= r <= 1800 for r in rates):
            raise ValueError
    except ValueError:
        print(f"bad --rates {a.rates!r}: comma-separated deg/s in 1..1800", file=sys.stderr)
        return 2
    starts = [s for s in a.start.split(",") if s]
    if not starts or any(s not in ("flown", "bang") for s in starts):
        print(f"bad --start {a.start!r}: flown, bang or flown,bang", file=sys.stderr)
        return 2
    jobs = [(a.vehicle, n, r, s) for r in rates for n in names for s in starts]
    args = " ".join(shlex.quote(x) for x in (argv or sys.argv[1:]))
    if a.great_circle is not None:
        return _great_circle_main(a, jobs, args)
    print(f"`python tools/optimal_limit.py {args}` ({a.vehicle}; times in s; body-rate "
          "magnitude limited, collective at hover; rows in the order the solves end)\n")
    head = ["rate dps", "step", "lag-free bound"] + [f"optimum ({s} start)" for s in starts] + [
        "IPOPT", "peak dps", "gc dev deg", "SLERP", "SLERP / optimum", "PX4", "PX4 / optimum",
        "IPOPT wall s"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head), flush=True)
    opt: dict[AxesJob, dict[str, object]] = {}
    with ProcessPoolExecutor(max_workers=max(1, a.jobs)) as ex:
        futs = [ex.submit(_axes_optimum, j, a.max_iter) for j in jobs]
        for f in as_completed(futs):
            job, rec = f.result()
            opt[job] = rec
            _, n, r, _ = job
            if all((a.vehicle, n, r, s) in opt for s in starts):
                _axes_row(a, n, r, starts, opt)
    return 0


GC_KEYS = ("band_time_s", "status", "iterations", "peak_rate_dps", "replay_error_deg",
           "gc_dev_deg", "wall_s")
"""The fields of a great-circle optimum kept in ``--json`` (each as ``gc_`` + the name)."""


def _great_circle_main(a: argparse.Namespace, jobs: list[AxesJob], args: str) -> int:
    """``--great-circle DEG``: the same optima with the path held within DEG of the great
    circle; each merged into ``--json`` as ``gc_*`` fields of the step's record (the free
    optimum's fields are left as they are)."""
    import json

    if not (0.0 <= a.great_circle < 180.0):
        print(f"bad --great-circle {a.great_circle!r}: deg in [0, 180)", file=sys.stderr)
        return 2
    print(f"`python tools/optimal_limit.py {args}` ({a.vehicle}; the path held within "
          f"{a.great_circle:g} deg of the great circle; rows in the order the solves end)\n")
    print("| rate dps | step | start | great-circle optimum s | IPOPT | peak dps | gc dev deg "
          "| replay deg | IPOPT wall s |")
    print("|---:|---|---|---:|---|---:|---:|---:|---:|", flush=True)
    best: dict[tuple[str, int], dict[str, object]] = {}
    left = {(n, r): sum(1 for j in jobs if j[1:3] == (n, r)) for _, n, r, _ in jobs}
    with ProcessPoolExecutor(max_workers=max(1, a.jobs)) as ex:
        futs = [ex.submit(_axes_optimum, j, a.max_iter, a.great_circle) for j in jobs]
        for f in as_completed(futs):
            (_, n, r, start), rec = f.result()
            t = float(rec["band_time_s"])  # type: ignore[arg-type]
            print(f"| {r} | {n} | {start} | {t:.4f} | {rec['status']} | "
                  f"{float(rec.get('peak_rate_dps', math.nan)):.0f} | "
                  f"{float(rec.get('gc_dev_deg', math.nan)):.2f} | "
                  f"{float(rec.get('replay_error_deg', math.nan)):.2f} | "
                  f"{float(rec['wall_s']):.0f} |", flush=True)  # type: ignore[arg-type]
            old = best.get((n, r))
            if old is None or not t >= float(old["band_time_s"]):  # type: ignore[arg-type]
                best[(n, r)] = rec
            left[(n, r)] -= 1
            if left[(n, r)] or a.json is None:
                continue
            data: dict[str, object] = {}
            if a.json.exists():
                try:
                    data = json.loads(a.json.read_text()).get("optima", {})
                except (OSError, ValueError, AttributeError) as e:
                    print(f"cannot merge into {a.json}: {e}", file=sys.stderr)
                    continue
            key = _optimum_key(n, r)
            entry = dict(data.get(key, {}))  # type: ignore[call-overload]
            entry.update({f"gc_{k}": best[(n, r)][k] for k in GC_KEYS if k in best[(n, r)]})
            entry["gc_limit_deg"] = a.great_circle
            data[key] = entry
            a.json.write_text(json.dumps({"vehicle": a.vehicle, "command":
                                          "python tools/optimal_limit.py --axes --jobs 2 "
                                          "--json FILE", "optima": data},
                                         indent=1, sort_keys=True) + "\n")
    return 0


def _refly_one(job: tuple[str, str, int]) -> tuple[str, int, tuple[float, float, float]]:
    from analysis.optimal_axes import axes_step_goal

    veh, name, rate = job
    return name, rate, _flown_goal(veh, axes_step_goal(name), float(rate))


def refly_main(a: argparse.Namespace) -> int:
    """``--refly``: fly both laws again (today's parameters) on every step of ``--json`` and
    update its ``slerp_s``, ``px4_s`` and ``bound_s``; the optima are left as they are."""
    import json

    if a.json is None or not a.json.exists():
        print("--refly needs an existing --json file", file=sys.stderr)
        return 2
    try:
        doc = json.loads(a.json.read_text())
        keys = [k.rsplit(" @ ", 1) for k in doc["optima"]]
        jobs = [(a.vehicle, n, int(r)) for n, r in keys]
    except (OSError, ValueError, KeyError, TypeError) as e:
        print(f"cannot read {a.json}: {e}", file=sys.stderr)
        return 2
    with ProcessPoolExecutor(max_workers=max(1, a.jobs)) as ex:
        for name, rate, (bound, slerp, px4) in ex.map(_refly_one, jobs):
            rec = doc["optima"][_optimum_key(name, rate)]
            print(f"{name} @ {rate}: SLERP {rec.get('slerp_s', math.nan):.4f} -> {slerp:.4f} s, "
                  f"PX4 {rec.get('px4_s', math.nan):.4f} -> {px4:.4f} s")
            rec.update({"slerp_s": slerp, "px4_s": px4, "bound_s": bound})
    a.json.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    return 0


def _optimum_key(n: str, r: int) -> str:
    from analysis.optimal_axes import optimum_key

    return optimum_key(n, r)


def _axes_row(a: argparse.Namespace, n: str, r: int, starts: list[str],
              opt: dict[AxesJob, dict[str, object]]) -> None:
    """Print one step's row and merge its optimum into ``--json``."""
    from analysis.optimal_axes import axes_step_goal, optimum_key

    bound, slerp, px4 = _flown_goal(a.vehicle, axes_step_goal(n), float(r))
    recs = [opt[(a.vehicle, n, r, s)] for s in starts]
    ts = [float(x["band_time_s"]) for x in recs]  # type: ignore[arg-type]
    fin = [(t, x) for t, x in zip(ts, recs, strict=True) if math.isfinite(t)]
    best_t, best = min(fin, key=lambda p: p[0]) if fin else (math.nan, recs[0])

    def num(key: str, fmt: str) -> str:
        v = best.get(key)
        return format(float(v), fmt) if isinstance(v, int | float) else "-"

    cells = [str(r), n, f"{bound:.4f}"] + [f"{t:.4f}" for t in ts] + [
        str(best.get("status", "-")), num("peak_rate_dps", ".0f"), num("gc_dev_deg", ".2f"),
        f"{slerp:.4f}", f"{slerp / best_t:.3f}", f"{px4:.4f}", f"{px4 / best_t:.3f}",
        f"{sum(float(x['wall_s']) for x in recs):.0f}"]  # type: ignore[arg-type]
    print("| " + " | ".join(cells) + " |", flush=True)
    if a.json is None:
        return
    import json

    data: dict[str, object] = {}
    if a.json.exists():  # merge: runs per rate limit or per step fill one file
        try:
            data = json.loads(a.json.read_text()).get("optima", {})
        except (OSError, ValueError, AttributeError) as e:
            print(f"cannot merge into {a.json}: {e}", file=sys.stderr)
            return
    data[optimum_key(n, r)] = {**best, "band_time_s": best_t, "bound_s": bound,
                               "slerp_s": slerp, "px4_s": px4,
                               "starts": dict(zip(starts, ts, strict=True))}
    a.json.write_text(json.dumps({"vehicle": a.vehicle, "command":
                                  "python tools/optimal_limit.py --axes --jobs 2 --json FILE",
                                  "optima": data}, indent=1, sort_keys=True) + "\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--axes", action="store_true",
                    help="yaw, random-axis and combined steps (analysis/optimal_axes.py)")
    ap.add_argument("--rates", default="220,720,1000",
                    help="with --axes: body-rate limits, deg/s (default 220,720,1000)")
    ap.add_argument("--start", default="flown",
                    help="with --axes: IPOPT's start, flown, bang or flown,bang")
    ap.add_argument("--json", type=Path, help="with --axes: write the optima to this file")
    ap.add_argument("--render", type=Path,
                    help="with --axes: print the table of a --json file (no solving)")
    ap.add_argument("--max-iter", type=int, default=250,
                    help="with --axes: IPOPT's iteration limit per solve (default 250)")
    ap.add_argument("--great-circle", type=float, metavar="DEG",
                    help="with --axes: hold the path within DEG of the great circle in each "
                         "direction across it (0: on it) and merge these optima into --json "
                         "as gc_* fields")
    ap.add_argument("--refly", action="store_true",
                    help="with --axes --json FILE: fly both laws again and update the file's "
                         "SLERP and PX4 times (no solving)")
    ap.add_argument("--vehicle", default="iris")
    ap.add_argument("--steps", default=DEFAULT_STEPS, help="axis:deg,... (axes roll, pitch)")
    ap.add_argument("--collective", default="hover,free", help="hover, free or both")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--rate", type=float, default=RATE_DPS,
                    help=f"body-rate limit, deg/s (default {RATE_DPS:g})")
    a = ap.parse_args(argv)
    if a.axes:
        try:
            load_vehicle(a.vehicle)
        except VehicleError as e:
            print(f"cannot load vehicle {a.vehicle!r}: {e}", file=sys.stderr)
            return 2
        if a.render is not None:
            return axes_render(a.render)
        if a.refly:
            return refly_main(a)
        return axes_main(a, argv)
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
