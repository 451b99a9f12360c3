#!/usr/bin/env python3
"""A/B of the campaign loop against another checkout, alternated in separate processes: the CPU
time of one chunk (``fly_chunk`` on the compiled road) per version, as ratios per pair.

    git archive REV | tar -x -C /tmp/base        # the version to compare with
    .venv/bin/python tools/bench_campaign_ab.py --base /tmp/base [--pairs 7] [--runs 1250]

Each measurement: scenarios/campaigns/iris.toml (``--controller px4``: iris_px4.toml) with
``runs`` and ``duration_s`` replaced, a warm-up chunk of 50 runs (compiles or loads the
kernels), then ``fly_chunk(spec, 0, runs, kernel="compiled")`` timed by ``time.process_time``
(CPU time, which the load of other processes inflates far less than the wall). The base runs
from ``--base`` on ``PYTHONPATH`` with this interpreter. Prints each pair and the median ratio
(this / base: above 1 is faster here), and whether the two versions' pass rates agree.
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", type=Path, required=True, help="the other checkout's directory")
    ap.add_argument("--pairs", type=int, default=7)
    ap.add_argument("--runs", type=int, default=1250)
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--controller", choices=("slerp", "px4"), default="slerp")
    a = ap.parse_args(argv)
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
