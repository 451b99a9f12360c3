#!/usr/bin/env python3
"""A/B of the campaign loop against another checkout, alternated in separate processes: the CPU
time of one chunk (``fly_chunk`` on the compiled road) per version, as ratios per pair.

    git archive REV | tar -x -C /tmp/base        # the version to compare with
    .venv/bin/python tools/bench_campaign_ab.py --base /tmp/base [--pairs 7] [--runs 1250]
    .venv/bin/python tools/bench_campaign_ab.py --physics    # the stand physics path, in-process

Each measurement: scenarios/campaigns/iris.toml (``--controller px4``: iris_px4.toml) with
``runs`` and ``duration_s`` replaced, a warm-up chunk of 50 runs (compiles or loads the
kernels), then ``fly_chunk(spec, 0, runs, kernel="compiled")`` timed by ``time.process_time``
(CPU time, which the load of other processes inflates far less than the wall). The base runs
from ``--base`` on ``PYTHONPATH`` with this interpreter. Prints each pair and the median ratio
(this / base: above 1 is faster here), and whether the two versions' pass rates agree.

``--physics``: in this process, the physics of one chunk's plants (the spec's first ``--runs``
runs) stepped 400 times per repetition, alternated 7 times: the compiled kernel integrating the
translation (as before the stand flag) and on the stand, and the loop as campaigns ran it
before (kernel, stand copy, a new array per step) against :class:`sitl.batch.StandStepper`.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

_CHILD = r"""
import sys, time, tomllib
from analysis.campaign import fly_chunk, parse_spec
spec_path, runs, dur = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
with open(spec_path, "rb") as f:
    d = tomllib.load(f)
d["campaign"].update(runs=runs, duration_s=dur)
s = parse_spec(d)
fly_chunk(s, 0, min(50, runs), kernel="compiled")
t = time.process_time()
out = fly_chunk(s, 0, runs, kernel="compiled")
t = time.process_time() - t
print(runs * round(dur / s.dt_ctrl_s) / t, float(out["pass"].mean()))
"""


def _measure(pythonpath: str | None, spec: Path, runs: int, dur: float) -> tuple[float, float]:
    env = dict(os.environ)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    r = subprocess.run([sys.executable, "-c", _CHILD, str(spec), str(runs), str(dur)],
                       capture_output=True, text=True, env=env, cwd="/", check=False)
    if r.returncode != 0:
        raise RuntimeError(r.stderr.strip().splitlines()[-1] if r.stderr else "child failed")
    rate, pass_rate = (float(x) for x in r.stdout.split())
    return rate, pass_rate


def physics(runs: int, reps: int = 7, steps: int = 400) -> None:
    """The in-process A/B of the stand physics path (see the module docstring)."""
    import time
    import tomllib

    import numpy as np

    sys.path.insert(0, str(ROOT))
    import sitl.batch as sb
    from analysis.campaign import _plant, _slots, parse_spec
    from sitl.dynamics import initial_state

    with open(ROOT / "scenarios" / "campaigns" / "iris.toml", "rb") as f:
        spec = parse_spec(tomllib.load(f))
    n = min(runs, spec.runs)
    plants = [_plant(spec.base_vehicle, v) for v in _slots(spec, 0, n).values]
    bv = sb.BatchVehicles(plants, share=False)
    y0 = sb.BatchState.from_states([
        initial_state(p, (0.0, 0.0, -10.0), (1.0, 0.0, 0.0, 0.0),
                      rotor_speed=[p.rotor_speed_for(0.5)] * 4, on_ground=False)
        for p in plants]).y.copy()
    rng = np.random.default_rng(0)
    u = rng.uniform(0.3, 0.7, (4, n))
    tq = rng.normal(0.0, 0.05, (n, 3))
    kern = sb._numba_kernel()
    if kern is None:
        raise RuntimeError("--physics needs numba")
    P = sb._param_rows(bv, 0.001)
    T = np.ascontiguousarray(sb._rows(tq, n, 3))
    out = np.empty_like(y0)
    st = sb.StandStepper(bv, 0.001, tq)

    def k_old() -> None:
        for _ in range(steps):
            kern(y0, u, sb._ONE, sb._ZERO, T, sb._ZERO, P, 0.001, 0, n, out, False)

    def k_new() -> None:
        for _ in range(steps):
            kern(y0, u, sb._ONE, sb._ZERO, T, sb._ZERO, P, 0.001, 0, n, out, True)

    def loop_old() -> None:
        y = y0
        for _ in range(steps):
            o = np.empty_like(y)
            kern(y, u, sb._ONE, sb._ZERO, T, sb._ZERO, P, 0.001, 0, n, o, False)
            o[0:3] = y[0:3]
            o[3:6] = 0.0
            y = o

    def loop_new() -> None:
        y = y0
        for _ in range(steps // 2):
            y = st.step(y, u, 2)

    fs = {"kernel integrating the translation (before)": k_old,
          "kernel on the stand (now)": k_new,
          "loop: kernel + stand copy + new array (before)": loop_old,
          "loop: StandStepper (now)": loop_new}
    res: dict[str, list[float]] = {k: [] for k in fs}
    for _ in range(reps):
        for name, f in fs.items():
            t = time.process_time()
            f()
            res[name].append((time.process_time() - t) / (steps * n) * 1e6)
    med = {k: statistics.median(v) for k, v in res.items()}
    for k, v in med.items():
        print(f"  {k:48s} {v:.4f} us per vehicle-physics-step")
    names = list(fs)
    r1 = statistics.median(a / b for a, b in zip(res[names[0]], res[names[1]], strict=True))
    r2 = statistics.median(a / b for a, b in zip(res[names[2]], res[names[3]], strict=True))
    print(f"  kernel before/now {r1:.3f}x; loop before/now {r2:.3f}x (medians of {reps} pairs)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", type=Path, help="the other checkout's directory")
    ap.add_argument("--physics", action="store_true",
                    help="the in-process A/B of the stand physics path instead")
    ap.add_argument("--pairs", type=int, default=7)
    ap.add_argument("--runs", type=int, default=1250)
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--controller", choices=("slerp", "px4"), default="slerp")
    a = ap.parse_args(argv)
    if a.physics:
        print(f"bench_campaign_ab --physics: {a.runs} plants; load average "
              f"{', '.join(f'{x:.1f}' for x in os.getloadavg())}")
        try:
            physics(a.runs)
        except RuntimeError as e:
            print(f"bench_campaign_ab: {e}", file=sys.stderr)
            return 2
        return 0
    if a.base is None:
        print("bench_campaign_ab: --base DIR (or --physics) is required", file=sys.stderr)
        return 2
    if not (a.base / "analysis" / "campaign.py").is_file():
        print(f"bench_campaign_ab: {a.base} is not a checkout (no analysis/campaign.py)",
              file=sys.stderr)
        return 2
    spec = ROOT / "scenarios" / "campaigns" / (
        "iris_px4.toml" if a.controller == "px4" else "iris.toml")
    ratios = []
    agree = True
    print(f"bench_campaign_ab: {a.runs} runs x {a.duration:g} s, {a.pairs} pairs; load "
          f"average {', '.join(f'{x:.1f}' for x in os.getloadavg())}")
    for i in range(a.pairs):
        try:
            rb, pb = _measure(str(a.base.resolve()), spec, a.runs, a.duration)
            rn, pn = _measure(None, spec, a.runs, a.duration)
        except RuntimeError as e:
            print(f"bench_campaign_ab: {e}", file=sys.stderr)
            return 1
        agree &= pb == pn
        ratios.append(rn / rb)
        print(f"  pair {i + 1}: base {rb / 1e6:.3f} M, this {rn / 1e6:.3f} M vehicle-control-"
              f"steps per CPU-s: {rn / rb:.3f}x")
    print(f"  median this/base {statistics.median(ratios):.3f}x; pass rates "
          f"{'equal' if agree else 'DIFFER'}; load average at the end "
          f"{', '.join(f'{x:.1f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
