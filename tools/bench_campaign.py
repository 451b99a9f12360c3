#!/usr/bin/env python3
"""Campaign throughput: vehicle-control-steps per second (law + mixer + physics + metrics, 2 ms
control step, 1 ms physics step) of the campaign engine, with ratios measured in the same run.

    .venv/bin/python tools/bench_campaign.py            # 10,000 Iris runs of 3 s (the target)
    .venv/bin/python tools/bench_campaign.py --quick    # 2,000 runs of 1 s
    .venv/bin/python tools/bench_campaign.py --json FILE
    .venv/bin/python tools/bench_campaign.py --controller px4 --no-dask   # PX4's chain
    .venv/bin/python tools/bench_campaign.py --dask-ab 5   # Dask against local, alternated
    .venv/bin/python tools/bench_campaign.py --per-run 2000   # CPU per run, SLERP and PX4

Measures, on scenarios/campaigns/iris.toml with ``runs`` and ``duration_s`` replaced:

1. the scalar baseline: the per-vehicle law and mixer objects (as tools/sweep_gains.py flew
   before the engine) with the same batch physics, on a small batch;
2. the local engine with 1 worker, then 2 (ratio: the parallel speed-up);
3. Dask distributed on a LocalCluster of 2 worker processes (ratio against the local engine).

Each campaign's wall time covers everything from the call to the last chunk on disk (pool or
cluster start-up, setup of every run, flying, metrics, Parquet writes), not the report. Targets
(issue 16): >= 2 M vehicle-control-steps/s with 2 local workers at 10,000 runs, >= 1.8x from 1
worker to 2, Dask within 15 % of local. The machine is shared: run it when it is quiet, and read
the ratios rather than the absolute figures.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from analysis.campaign import parse_spec, resolve_kernel  # noqa: E402
from analysis.campaign_engine import run_campaign  # noqa: E402


def _random_goals(n: int) -> list[tuple[float, float, float, float]]:
    """``n`` step goals from level (seed 0): a uniform random axis, 10-180 deg about it."""
    rng = np.random.default_rng(0)
    goals = []
    for _ in range(n):
        a = rng.normal(size=3)
        a /= np.linalg.norm(a)
        ang = np.radians(rng.uniform(10, 180))
        x, y, z = (float(c) for c in np.sin(ang / 2) * a)
        goals.append((float(np.cos(ang / 2)), x, y, z))
    return goals


def scalar_baseline_px4(n: int = 200, steps: int = 100) -> float:
    """Vehicle-control-steps/s of the scalar PX4 chain objects over the batch physics."""
    from analysis.stepsim import params_for_vehicle
    from fc.control.px4.chain import Px4Chain, collective_command
    from fc.params.table import hover_thrust_fraction
    from sitl.batch import BatchState, BatchVehicles, step_batch
    from sitl.dynamics import initial_state
    from sitl.vehicle import default_vehicle

    v = default_vehicle()
    p = params_for_vehicle(v, overrides={"ATT_CONTROLLER": 1})
    c = collective_command(p, hover_thrust_fraction(p))
    st = initial_state(v, (0.0, 0.0, -10.0), (1.0, 0.0, 0.0, 0.0),
                       rotor_speed=[v.rotor_speed_for(c)] * 4, on_ground=False)
    bs = BatchState.from_states([st] * n)
    bv = BatchVehicles([v] * n, share=False)
    goals = _random_goals(n)
    chains = [Px4Chain(p) for _ in range(n)]
    cmd = np.empty((n, 4))
    t0 = time.perf_counter()
    for _ in range(steps):
        y = bs.y
        for i in range(n):
            cmd[i] = chains[i].update((y[6, i], y[7, i], y[8, i], y[9, i]),
                                      (y[10, i], y[11, i], y[12, i]), goals[i], 0.002, c).motors
        for _ in range(2):
            bs = step_batch(bv, bs, cmd, 0.001, stand=True, kernel="numpy")
    return n * steps / (time.perf_counter() - t0)


def scalar_baseline(n: int = 200, steps: int = 100) -> float:
    """Vehicle-control-steps/s of the scalar law + mixer objects over the batch physics."""
    from analysis.stepsim import params_for_vehicle
    from fc.control.mixer import Mixer
    from fc.control.slerp import SlerpAttitudeController
    from fc.params.table import hover_thrust_fraction
    from sitl.batch import BatchState, BatchVehicles, step_batch
    from sitl.dynamics import initial_state
    from sitl.vehicle import default_vehicle

    v = default_vehicle()
    p = params_for_vehicle(v)
    h = hover_thrust_fraction(p)
    hm = Mixer(p).mix(h, (0.0, 0.0, 0.0)).motors
    st = initial_state(v, (0.0, 0.0, -10.0), (1.0, 0.0, 0.0, 0.0),
                       rotor_speed=[v.rotor_speed_for(u) for u in hm], on_ground=False)
    bs = BatchState.from_states([st] * n)
    bv = BatchVehicles([v] * n, share=False)
    goals = _random_goals(n)
    ctl = [SlerpAttitudeController(p) for _ in range(n)]
    mx = [Mixer(p) for _ in range(n)]
    cmd = np.empty((n, 4))
    t0 = time.perf_counter()
    for _ in range(steps):
        y = bs.y
        for i in range(n):
            o = ctl[i].update((y[6, i], y[7, i], y[8, i], y[9, i]), (y[10, i], y[11, i], y[12, i]),
                              goals[i], 0.002)
            m = mx[i].mix(h, o.torque)
            ctl[i].set_saturated(m.saturated, m.torque)
            cmd[i] = m.motors
        for _ in range(2):
            bs = step_batch(bv, bs, cmd, 0.001, stand=True, kernel="numpy")
    return n * steps / (time.perf_counter() - t0)


def campaign_rate(spec: object, engine: str, workers: int, chunk_runs: int) -> dict[str, float]:
    """Wall-clock rate, and the rate per CPU-second of the workers (their user + system time,
    which the load of other processes on a shared machine inflates far less than the wall).
    The wall ends with the last chunk on disk; ``close_s`` is the engine's teardown after it
    (``wall_close_s`` the two together), ``driver_cpu_s`` this process's CPU meanwhile (the
    LocalCluster's scheduler and nannies run in it)."""
    import resource

    def cpu(who: int) -> float:
        r = resource.getrusage(who)
        return r.ru_utime + r.ru_stime

    c0, d0 = cpu(resource.RUSAGE_CHILDREN), cpu(resource.RUSAGE_SELF)
    with tempfile.TemporaryDirectory(prefix="bench_campaign_") as d:
        res = run_campaign(spec, d, engine=engine, workers=workers,  # type: ignore[arg-type]
                           chunk_runs=chunk_runs, report=False)
    rate = float(res.extra["vehicle_control_steps_per_s"])
    c, dc = cpu(resource.RUSAGE_CHILDREN) - c0, cpu(resource.RUSAGE_SELF) - d0
    # a LocalCluster's workers report their own CPU (forked by a forkserver, they are not
    # this process's children); the same measure for both Dask variants
    c = float(res.extra.get("workers_cpu_s", c))
    close = float(res.extra.get("close_s", 0.0))
    return {"wall_s": res.wall_s, "rate": rate, "worker_cpu_s": c,
            "rate_per_cpu_s": rate * res.wall_s / c if c > 0 else float("nan"),
            "close_s": close, "wall_close_s": res.wall_s + close, "driver_cpu_s": dc}


def dask_ab(spec: object, chunk: int, rounds: int) -> dict[str, object]:
    """``rounds`` alternated triples in this process: the local engine (2 workers), Dask with
    the engine's settings, Dask on a LocalCluster with distributed's default settings (the
    engine before ``DASK_LOCAL_CONFIG``); medians of each figure. The first round's engine
    Dask starts the forkserver (cold, as a one-campaign CLI run); later rounds reuse it."""
    import analysis.campaign_engine as ce

    mine = dict(ce.DASK_LOCAL_CONFIG)
    # the engine's Dask before distributed's defaults: their nannies leave
    # MALLOC_TRIM_THRESHOLD_ in this process's environment, which the forkserver (started by
    # the first round's engine Dask) would otherwise inherit
    rows: dict[str, list[dict[str, float]]] = {"local": [], "dask": [], "dask_defaults": []}
    for i in range(rounds):
        for name in rows:
            ce.DASK_LOCAL_CONFIG = {} if name == "dask_defaults" else mine
            la = os.getloadavg()[0]
            r = campaign_rate(spec, "dask" if name != "local" else "local", 2, chunk)
            ce.DASK_LOCAL_CONFIG = mine
            r["load"] = la
            rows[name].append(r)
            print(f"  round {i + 1} {name:13s} load {la:4.1f}: {r['rate'] / 1e6:6.3f} M/s, wall "
                  f"{r['wall_s']:5.1f} s + close {r['close_s']:4.1f} s, workers "
                  f"{r['worker_cpu_s']:5.1f} CPU-s, driver {r['driver_cpu_s']:4.1f} CPU-s",
                  flush=True)
    med = {n: {k: float(np.median([r[k] for r in v])) for k in v[0]} for n, v in rows.items()}
    ratio = {n: float(np.median([d["rate"] / lo["rate"] for d, lo in zip(rows[n], rows["local"],
                                                                          strict=True)]))
             for n in ("dask_defaults", "dask")}
    ratio_close = {n: float(np.median([lo["wall_close_s"] / d["wall_close_s"]
                                       for d, lo in zip(rows[n], rows["local"], strict=True)]))
                   for n in ("dask_defaults", "dask")}
    for n, m in med.items():
        print(f"  median {n:13s}: {m['rate'] / 1e6:6.3f} M/s, wall {m['wall_s']:5.1f} s + close "
              f"{m['close_s']:4.1f} s, workers {m['worker_cpu_s']:5.1f} CPU-s, driver "
              f"{m['driver_cpu_s']:4.1f} CPU-s")
    for n in ("dask_defaults", "dask"):
        print(f"  {n} / local (median of the rounds' ratios): {ratio[n]:.3f} to the last chunk, "
              f"{ratio_close[n]:.3f} with the teardown (target >= 0.85)")
    return {"rows": rows, "median": med, "ratio": ratio, "ratio_with_close": ratio_close}


def _line(name: str, r: dict[str, float]) -> str:
    return (f"  {name}: {r['rate'] / 1e6:8.3f} M/s  ({r['wall_s']:.1f} s wall; workers "
            f"{r['worker_cpu_s']:.1f} CPU-s, {r['rate_per_cpu_s'] / 1e6:.3f} M per CPU-s)")


def per_run(runs: int, reps: int) -> dict[str, object]:
    """CPU per run of each controller on the campaign's chunk (``fly_chunk``, what a worker
    runs; the example specs, 3 s runs): ``reps`` alternated chunks of ``runs`` runs in this
    process after a warm-up (``time.process_time``), medians; and the peak RSS of a fresh
    process flying one such chunk of each."""
    import subprocess

    from analysis.campaign import fly_chunk

    def load(name: str) -> object:
        with open(ROOT / "scenarios" / "campaigns" / name, "rb") as f:
            data = tomllib.load(f)
        data["campaign"]["runs"] = runs
        data["campaign"]["duration_s"] = 3.0
        return parse_spec(data)

    specs = {"slerp": load("iris.toml"), "px4": load("iris_px4.toml")}
    for sp in specs.values():
        fly_chunk(sp, 0, 20)  # type: ignore[arg-type]  (kernels loaded)
    cost: dict[str, list[float]] = {k: [] for k in specs}
    for r in range(reps):
        for k, sp in specs.items():
            la = os.getloadavg()[0]
            c0 = time.process_time()
            fly_chunk(sp, 0, runs)  # type: ignore[arg-type]
            c = (time.process_time() - c0) / runs
            cost[k].append(c)
            print(f"  rep {r + 1} {k:5s} load {la:4.1f}: {1e3 * c:.3f} ms CPU per run", flush=True)
    med = {k: float(np.median(v)) for k, v in cost.items()}
    ratios = [p / q for p, q in zip(cost["px4"], cost["slerp"], strict=True)]
    out: dict[str, object] = {**med, "px4_over_slerp": float(np.median(ratios))}
    print(f"  median CPU per run: SLERP {1e3 * med['slerp']:.3f} ms, PX4 {1e3 * med['px4']:.3f} "
          "ms; PX4 / SLERP per pair " + ", ".join(f"{x:.2f}" for x in ratios))
    code = ("import resource, sys, tomllib; sys.path.insert(0, sys.argv[1]); "
            "from analysis.campaign import parse_spec, fly_chunk; "
            "d = tomllib.load(open(sys.argv[2], 'rb')); d['campaign']['runs'] = int(sys.argv[3]); "
            "d['campaign']['duration_s'] = 3.0; s = parse_spec(d); fly_chunk(s, 0, s.runs); "
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)")
    for k, name in (("slerp", "iris.toml"), ("px4", "iris_px4.toml")):
        r = subprocess.run([sys.executable, "-c", code, str(ROOT),
                            str(ROOT / "scenarios" / "campaigns" / name), str(runs)],
                           capture_output=True, text=True, check=True)
        out[f"{k}_peak_rss_mb"] = float(r.stdout.split()[-1])
        print(f"  peak RSS of a fresh process flying one {runs}-run chunk, {k}: "
              f"{out[f'{k}_peak_rss_mb']:.0f} MB")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="2,000 runs of 1 s")
    ap.add_argument("--runs", type=int, help="runs (default 10,000; --quick 2,000)")
    ap.add_argument("--duration", type=float, help="seconds per run (default 3; --quick 1)")
    ap.add_argument("--no-dask", action="store_true", help="skip the Dask measurement")
    ap.add_argument("--per-run", type=int, metavar="RUNS",
                    help="only the CPU per run of each controller (chunks of RUNS runs of 3 s, "
                         "3 alternated) and a chunk's peak RSS")
    ap.add_argument("--ray", action="store_true",
                    help="also a local Ray of 2 CPUs (its ratio to local; wall only: Ray's "
                         "workers are not this process's children)")
    ap.add_argument("--dask-ab", type=int, metavar="ROUNDS",
                    help="only the A/B of Dask against local: ROUNDS alternated rounds of the "
                         "local engine, Dask with distributed's defaults, Dask with the "
                         "engine's settings (2 workers each); medians")
    ap.add_argument("--json", help="also write the figures to this file")
    ap.add_argument("--controller", choices=("slerp", "px4"), default="slerp",
                    help="the law (px4: scenarios/campaigns/iris_px4.toml, PX4's chain)")
    a = ap.parse_args(argv)
    runs = a.runs or (2000 if a.quick else 10_000)
    duration = a.duration or (1.0 if a.quick else 3.0)
    name = "iris_px4.toml" if a.controller == "px4" else "iris.toml"
    with open(ROOT / "scenarios" / "campaigns" / name, "rb") as f:
        data = tomllib.load(f)
    data["campaign"]["runs"] = runs
    data["campaign"]["duration_s"] = duration
    spec = parse_spec(data)
    kernel = resolve_kernel(spec.kernel)
    chunk = max(1, runs // 8)  # 8 equal chunks: both workers get the same share
    steps = runs * round(duration / spec.dt_ctrl_s)
    print(f"bench_campaign: {runs} Iris runs x {duration:g} s = {steps / 1e6:.1f} M "
          f"vehicle-control-steps per campaign, controller {spec.controller}, kernel {kernel}, "
          f"chunks of {chunk} runs")
    print("  load average (1, 5, 15 min) at the start: "
          + ", ".join(f"{x:.1f}" for x in os.getloadavg()))
    out: dict[str, object] = {"runs": runs, "duration_s": duration, "kernel": kernel,
                              "chunk_runs": chunk, "controller": spec.controller}
    if a.per_run:
        out["per_run"] = per_run(a.per_run, 3)
        if a.json:
            Path(a.json).write_text(json.dumps(out, indent=1))
        return 0
    if a.dask_ab:
        out["dask_ab"] = dask_ab(spec, chunk, a.dask_ab)
        print("  load average (1, 5, 15 min) at the end: "
              + ", ".join(f"{x:.1f}" for x in os.getloadavg()))
        if a.json:
            Path(a.json).write_text(json.dumps(out, indent=1))
        return 0
    if a.controller == "px4":
        base = scalar_baseline_px4()
        print(f"  scalar PX4 chain objects, batch physics: {base / 1e6:8.3f} M/s")
    else:
        base = scalar_baseline()
        print(f"  scalar law + mixer objects, batch physics: {base / 1e6:8.3f} M/s")
    out["scalar_law_rate"] = base
    one = campaign_rate(spec, "local", 1, chunk)
    print(_line("local engine, 1 worker ", one))
    two = campaign_rate(spec, "local", 2, chunk)
    print(_line("local engine, 2 workers", two))
    out["local_1"], out["local_2"] = one, two
    out["speedup_1_to_2"] = two["rate"] / one["rate"]
    out["vector_over_scalar"] = one["rate"] / base
    print(f"  speed-up 1 -> 2 workers: {out['speedup_1_to_2']:.2f}x (target >= 1.8x)")
    print("  load average (1, 5, 15 min) at the end: "
          + ", ".join(f"{x:.1f}" for x in os.getloadavg()))
    print(f"  one worker over the scalar objects: {out['vector_over_scalar']:.1f}x")
    if not a.no_dask:
        try:
            dk = campaign_rate(spec, "dask", 2, chunk)
        except Exception as e:  # no dask installed, or it could not start
            print(f"  dask: skipped ({e})")
        else:
            out["dask_2"] = dk
            out["dask_over_local"] = dk["rate"] / two["rate"]
            print(_line("dask LocalCluster, 2 workers", dk) + f" + {dk['close_s']:.1f} s "
                  "teardown")
            print(f"  dask / local = {out['dask_over_local']:.2f} (target >= 0.85)")
    if a.ray:
        try:
            ry = campaign_rate(spec, "ray", 2, chunk)
        except Exception as e:  # no ray installed, or it could not start
            print(f"  ray: skipped ({e})")
        else:
            out["ray_2"] = ry
            out["ray_over_local"] = ry["rate"] / two["rate"]
            print(f"  ray (local, 2 CPUs): {ry['rate'] / 1e6:8.3f} M/s  ({ry['wall_s']:.1f} s "
                  f"wall, start-up included; + {ry['close_s']:.1f} s shutdown)")
            print(f"  ray / local = {out['ray_over_local']:.2f}")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
