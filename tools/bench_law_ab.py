#!/usr/bin/env python3
"""The law step of another checkout against this one: identical results, and the time paired.

    .venv/bin/python tools/bench_law_ab.py --before /tmp/main          # e.g. git archive of main
    .venv/bin/python tools/bench_law_ab.py --before /tmp/main --rounds 15

Loads ``fc/control/slerp.py`` and ``fc/control/mixer.py`` of the ``--before`` checkout beside
this checkout's (the rest, parameters and geometry, is this checkout's), then

1. flies both through the same 4,000 steps (random attitudes, rates and targets, with and
   without a feed-forward rate, plus ``tools/bench_law.py``'s tracking and large-step sets):
   every output field (``q_dot``, ``q_dot_par``, ``q_dot_perp`` included), the mixer's output
   and the learned state must be identical, bit for bit (``repr`` of the floats); exit 1 if not;
2. times law update + mixer mix + ``set_saturated`` on the tracking set, the two alternating
   round by round, and prints both medians and the median of the per-round ratios (after /
   before): on a shared machine the paired ratio is the figure to read.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import os
import random
import statistics
import sys
import time
from pathlib import Path
from types import ModuleType
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))

import bench_law  # noqa: E402

import fc.control.mixer as new_mixer  # noqa: E402
import fc.control.slerp as new_slerp  # noqa: E402
from fc.params.table import AttitudeParams, default_params, hover_thrust_fraction  # noqa: E402


def _load(name: str, path: Path) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"bench_law_ab: cannot load {path}")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def _fly(slerp: Any, mixer: Any, p: AttitudeParams, states: list[Any], ff: bool) -> list[str]:
    law, mix = slerp.SlerpAttitudeController(p), mixer.Mixer(p)
    hover = hover_thrust_fraction(p)
    out = []
    for k, (q, w, t) in enumerate(states):
        o = law.update(q, w, t, 0.002, (0.1, -0.2, 0.3) if ff and k % 3 else (0.0, 0.0, 0.0))
        m = mix.mix(hover, o.torque)
        law.set_saturated(m.saturated, m.torque)
        out.append(repr((o.torque, o.angle_remaining, o.axis_world, o.axis_body, o.q_dot,
                         o.q_dot_par, o.q_dot_perp, o.rate_setpoint, sorted(vars(m).items()),
                         law.effectiveness, law.integral_torque, o)))
    return out


def _time(slerp: Any, mixer: Any, p: AttitudeParams, track: list[Any], n: int) -> float:
    law, mix = slerp.SlerpAttitudeController(p), mixer.Mixer(p)
    hover = hover_thrust_fraction(p)
    m_track = len(track)
    pc = time.perf_counter_ns
    t0 = pc()
    for k in range(n):
        q, w, tg = track[k % m_track]
        o = law.update(q, w, tg, 0.002)
        mm = mix.mix(hover, o.torque)
        law.set_saturated(mm.saturated, mm.torque)
    return (pc() - t0) / n / 1000.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", type=Path, required=True, metavar="DIR",
                    help="a checkout (e.g. git archive of main) whose law to compare")
    ap.add_argument("--rounds", type=int, default=9, help="alternating timing rounds (9)")
    ap.add_argument("--steps", type=int, default=20_000, help="steps per round (20,000)")
    args = ap.parse_args(argv)
    src = args.before / "fc" / "control"
    if not (src / "slerp.py").is_file() or not (src / "mixer.py").is_file():
        print(f"bench_law_ab: {src} has no slerp.py and mixer.py", file=sys.stderr)
        return 2
    old_slerp = _load("_before_slerp", src / "slerp.py")
    old_mixer = _load("_before_mixer", src / "mixer.py")
    p = default_params()
    rng = random.Random(1)

    def unit_q() -> tuple[float, ...]:
        v = [rng.gauss(0.0, 1.0) for _ in range(4)]
        n = math.sqrt(sum(x * x for x in v))
        return tuple(x / n for x in v)

    states: list[Any] = [(unit_q(), tuple(rng.gauss(0.0, 3.0) for _ in range(3)), unit_q())
                         for _ in range(3000)]
    states += bench_law._states(500, False) + bench_law._states(500, True)
    for ff in (False, True):
        a = _fly(old_slerp, old_mixer, p, states, ff)
        b = _fly(new_slerp, new_mixer, p, states, ff)
        if a != b:
            k = next(i for i, (x, y) in enumerate(zip(a, b, strict=True)) if x != y)
            print(f"bench_law_ab: results differ at step {k} (feed-forward {ff}):\n"
                  f"  before {a[k]}\n  after  {b[k]}", file=sys.stderr)
            return 1
    print(f"identical: {len(states)} steps, with and without a feed-forward rate, bit for bit")
    track = bench_law._states(200, False)
    ra, rb = [], []
    for _ in range(args.rounds):
        ra.append(_time(old_slerp, old_mixer, p, track, args.steps))
        rb.append(_time(new_slerp, new_mixer, p, track, args.steps))
    ratio = statistics.median(y / x for x, y in zip(ra, rb, strict=True))
    print(f"law + mixer step (tracking): before {statistics.median(ra):.2f} us, after "
          f"{statistics.median(rb):.2f} us, median of paired ratios (after / before) "
          f"{ratio:.3f}; load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
