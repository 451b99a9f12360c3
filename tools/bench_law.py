"""Benchmark: cost of one SLERP attitude-law update plus one mixer mix, in microseconds.

Usage: .venv/bin/python tools/bench_law.py [--steps N] [--rounds R] [--quick]

Times many consecutive steps with ``time.perf_counter_ns`` and reports the median per-step cost
over R rounds, next to baselines measured in the same run (a bare Python function-call loop and
one ``geometry.quaternion.mul``), so the ratio is comparable across machines. The states cycle
through a precomputed set of attitudes/rates (small and large errors, a saturating step), so both
the mixer's fast path and its desaturation path are exercised.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fc.control.mixer import Mixer  # noqa: E402
from fc.control.slerp import SlerpAttitudeController  # noqa: E402
from fc.params.table import default_params, hover_thrust_fraction  # noqa: E402
from geometry import quaternion as qm  # noqa: E402


def _states(n: int, big: bool) -> list[tuple[qm.Quat, qm.Vec3, qm.Quat]]:
    """``n`` (attitude, body rate, target) triples.

    ``big=False``: tracking errors of a few tenths of a degree and small rates (the mixer's
    fast path, the usual case). ``big=True``: large steps at speed (the mixer desaturates).
    """
    out = []
    for i in range(n):
        a = 2.0 * math.pi * i / n
        q = qm.from_euler(0.3 * math.sin(a), 0.2 * math.cos(3 * a), a)
        if big:
            w = (6.0 * math.sin(5 * a), -5.0 * math.cos(2 * a), 2.0 * math.sin(a))
            qt = qm.from_euler(2.5, -0.1, a + 1.5)
        else:
            w = (0.05 * math.sin(5 * a), -0.04 * math.cos(2 * a), 0.02 * math.sin(a))
            qt = qm.from_euler(0.3 * math.sin(a) + 0.004, 0.2 * math.cos(3 * a) - 0.003, a + 0.003)
        out.append((q, w, qt))
    return out


def _time_per_step(
    fns: list[Callable[[int], None]], steps: int, rounds: int
) -> list[tuple[float, float]]:
    """``(median, best)`` microseconds per step of each ``fn(steps)`` over the rounds; rounds
    are interleaved across the functions so a change in machine load hits all alike."""
    per: list[list[float]] = [[] for _ in fns]
    for _ in range(rounds):
        for k, fn in enumerate(fns):
            t0 = time.perf_counter_ns()
            fn(steps)
            per[k].append((time.perf_counter_ns() - t0) / steps / 1000.0)
    return [(statistics.median(p), min(p)) for p in per]


def _load() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:  # pragma: no cover - not on every platform
        return "n/a"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=50_000, help="steps per round")
    ap.add_argument("--rounds", type=int, default=7, help="timed rounds (median reported)")
    ap.add_argument("--quick", action="store_true", help="5,000 steps x 3 rounds")
    ap.add_argument("--settling", action="store_true",
                    help="also fly steps in the test integrator and compare with the bound")
    args = ap.parse_args()
    steps, rounds = (5_000, 3) if args.quick else (args.steps, args.rounds)

    p = default_params()
    law = SlerpAttitudeController(p)
    mixer = Mixer(p)
    hover = hover_thrust_fraction(p)
    mask = 63
    dt = 0.002

    def stepper(states: list[tuple[qm.Quat, qm.Vec3, qm.Quat]]) -> Callable[[int], None]:
        def run(n: int) -> None:
            # the states are not a trajectory: restart the law's state (integrator, lag model)
            # every pass so it does not drift into states the loop would never reach
            upd, mix, reset = law.update, mixer.mix, law.reset
            for i in range(n):
                j = i & mask
                if not j:
                    reset()
                q, w, qt = states[j]
                mix(hover, upd(q, w, qt, dt).torque)

        return run

    typical, big = _states(64, big=False), _states(64, big=True)

    def law_only(n: int) -> None:
        upd, reset = law.update, law.reset
        for i in range(n):
            j = i & mask
            if not j:
                reset()
            q, w, qt = typical[j]
            upd(q, w, qt, dt)

    law.reset()
    torques = [law.update(q, w, qt, dt).torque for q, w, qt in typical]
    n_sat_typ = sum(mixer.mix(hover, t).saturated for t in torques)
    law.reset()
    n_sat_big = sum(mixer.mix(hover, law.update(q, w, qt, dt).torque).saturated
                    for q, w, qt in big)

    def mix_only(n: int) -> None:
        mix = mixer.mix
        for i in range(n):
            mix(hover, torques[i & mask])

    def noop(_a: object, _b: object, _c: object, _d: float) -> None:
        return None

    def call_loop(n: int) -> None:
        for i in range(n):
            q, w, qt = typical[i & mask]
            noop(q, w, qt, dt)

    def mul_loop(n: int) -> None:
        mul = qm.mul
        for i in range(n):
            q, _w, qt = typical[i & mask]
            mul(q, qt)

    stepper(typical)(1000)  # warm up
    named = [
        ("law update + mixer mix (the step, tracking)", stepper(typical)),
        ("law update + mixer mix (large steps, mixer desaturating)", stepper(big)),
        ("law update only", law_only),
        ("mixer mix only (fast path)", mix_only),
        ("baseline: bare Python call loop (4 args)", call_loop),
        ("baseline: one geometry.quaternion.mul", mul_loop),
    ]
    costs = _time_per_step([fn for _, fn in named], steps, rounds)
    rows = [(name, us, best) for (name, _), (us, best) in zip(named, costs, strict=True)]
    step_us = rows[0][1]
    mul_us = rows[5][1]
    call_us = rows[4][1]
    print(f"Python {platform.python_version()} on {platform.machine()}, "
          f"{steps} steps x {rounds} rounds (median); mixer saturates on {n_sat_typ}/64 "
          f"tracking states and {n_sat_big}/64 large-step states")
    print()
    print("| what | median us per step | best round | x quaternion.mul | x call loop |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for name, us, best in rows:
        print(f"| {name} | {us:.2f} | {best:.2f} | {us / mul_us:.1f} | {us / call_us:.1f} |")
    print()
    budget = 10.0
    verdict = "within" if step_us <= budget else "OVER"
    print(f"step = {step_us:.2f} us median: {verdict} the {budget:g} us target "
          f"({100 * step_us / 1000:.2f}% of a 1 kHz loop); "
          f"load average {_load():s} while measuring")
    if args.settling:
        print()
        _settling_table()
    return 0


def _settling_table() -> None:
    """Rest-to-rest steps flown in tests/closed_loop.py (rotor lag, mixer in the loop):
    settling to 2 deg vs the bang-bang bound (hover-collective torque, rate limit)."""
    from fc.control.slerp import accel_capacity
    from fc.params.table import with_param
    from tests.closed_loop import bang_bang_time, simulate, step_metrics

    print("| step | ATT_RATE_MAX | settle to 2 deg | bang-bang bound | ratio | overshoot "
          "| great-circle dev |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    base = default_params()
    yaw120 = qm.from_axis_angle((0.0, 0.0, 1.0), math.radians(120))
    tilt60 = qm.from_axis_angle((1.0, 0.0, 0.0), math.radians(60))
    combo_axis, combo_half = qm.axis_half_angle(qm.mul(yaw120, tilt60))
    cases = [(f"{name} {deg:g} deg", axis, math.radians(deg))
             for name, axis in (("roll", (1.0, 0.0, 0.0)), ("pitch", (0.0, 1.0, 0.0)))
             for deg in (30.0, 90.0, 180.0)]
    cases += [("yaw 90 deg", (0.0, 0.0, 1.0), math.radians(90)),
              ("60 tilt + 120 yaw", combo_axis, 2 * combo_half)]
    for rate in (220.0, 720.0):
        p = with_param(base, "ATT_RATE_MAX", rate)
        for name, axis, ang in cases:
            qt = qm.from_axis_angle(axis, ang)
            tr = simulate(p, qm.IDENTITY, qt, 2.0)
            ts = tr.settling_time(math.radians(2.0))
            bound = bang_bang_time(ang, accel_capacity(p, axis), p.rate_max)
            over, dev = step_metrics(tr, qm.IDENTITY, qt)
            print(f"| {name} | {rate:g} deg/s | {ts:.3f} s | {bound:.3f} s | {ts / bound:.2f} "
                  f"| {100 * over / ang:.2f}% | {math.degrees(dev):.2f} deg |")


if __name__ == "__main__":
    raise SystemExit(main())
