"""Physics step-rate benchmark: single-vehicle steps/s and batch vehicle-steps/s.

Each figure comes with a baseline measured in the same run, reported as a ratio:

* single vehicle: :func:`sitl.dynamics.step` against a naive numpy-per-step implementation of
  the same model (numpy arrays, ``J @ w``, ``np.cross``, a rotation matrix per stage);
* batch at N: :func:`sitl.batch.step_batch` against a Python loop of N single-vehicle steps;
  with numba installed (extra ``fast``), large batches run the compiled kernel, and the numpy
  path is timed as well.

Usage::

    .venv/bin/python tools/bench_sim.py            # full run (about a minute)
    .venv/bin/python tools/bench_sim.py --quick    # smoke run (a few seconds)
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np

import sitl.batch as batch_mod
from sitl.batch import BatchState, BatchVehicles, step_batch
from sitl.dynamics import initial_state, make_stepper, step
from sitl.vehicle import GRAVITY, Vehicle, default_vehicle, hover_command

DT = 0.001


def _naive_numpy_stepper(v: Vehicle, dt: float):
    """The same model written the obvious way with small numpy arrays (the baseline)."""
    J = np.array(v.inertia)
    Jinv = np.linalg.inv(J)
    pos = np.array(v.rotor_positions)
    dirs = np.array(v.rotor_directions, dtype=float)
    g = np.array([0.0, 0.0, GRAVITY])

    def rot(q):
        w, x, y, z = q
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )

    def rhs(y, om):
        vel, q, w = y[3:6], y[6:10], y[10:13]
        f = v.k_f * om**2
        torque = np.cross(pos, np.stack([np.zeros(4), np.zeros(4), -f], 1)).sum(0)
        torque[2] += (dirs * v.k_m * om**2).sum()
        acc = g + (rot(q) @ np.array([0, 0, -f.sum()]) - v.drag_linear * vel) / v.mass
        wd = Jinv @ (torque - v.drag_angular * w - np.cross(w, J @ w))
        qd = 0.5 * np.array(
            [
                -q[1] * w[0] - q[2] * w[1] - q[3] * w[2],
                q[0] * w[0] + q[2] * w[2] - q[3] * w[1],
                q[0] * w[1] - q[1] * w[2] + q[3] * w[0],
                q[0] * w[2] + q[1] * w[1] - q[2] * w[0],
            ]
        )
        return np.concatenate([vel, acc, qd, wd])

    def stepper(y, om, cmds):
        target = v.omega_idle + (v.omega_max - v.omega_idle) * np.clip(cmds, 0, 1)
        tau = np.where(target >= om, v.tau_up, v.tau_down)
        om_mid = target + (om - target) * np.exp(-0.5 * dt / tau)
        om_end = target + (om - target) * np.exp(-dt / tau)
        k1 = rhs(y, om)
        k2 = rhs(y + 0.5 * dt * k1, om_mid)
        k3 = rhs(y + 0.5 * dt * k2, om_mid)
        k4 = rhs(y + dt * k3, om_end)
        y = y + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        y[6:10] /= np.linalg.norm(y[6:10])
        return y, om_end

    return stepper


def _rate(fn, n_items: int, min_seconds: float) -> float:
    """Items per second of ``fn`` (which processes ``n_items``), best of 3 timed rounds."""
    reps = 1
    while True:  # calibrate
        t0 = time.perf_counter()
        for _ in range(reps):
            fn()
        el = time.perf_counter() - t0
        if el > min_seconds / 5:
            break
        reps *= 2
    best = 0.0
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(reps):
            fn()
        best = max(best, reps * n_items / (time.perf_counter() - t0))
    return best


def bench_single(v: Vehicle, min_seconds: float) -> tuple[float, float, float]:
    """(step() steps/s, make_stepper() steps/s, naive numpy steps/s)."""
    u = hover_command(v)
    cmds = (u, u + 0.01, u, u - 0.01)
    s0 = initial_state(v, (0, 0, -100), w_body=(0.1, 0.2, 0.3), rotor_speed=v.rotor_speed_for(u))
    box = [s0]

    def run_step(n: int = 1000) -> None:
        s = box[0]
        for _ in range(n):
            s = step(v, s, cmds, DT)
        box[0] = s

    fast = make_stepper(v, DT)
    zero = (0.0, 0.0, 0.0)

    def run_fast(n: int = 1000) -> None:
        s = box[0]
        for _ in range(n):
            s = fast(s, cmds, True, False, zero, zero, zero)
        box[0] = s

    naive = _naive_numpy_stepper(v, DT)
    yb = [np.concatenate([s0.position, s0.velocity, s0.q, s0.w_body]), np.array(s0.rotor_speed)]
    c = np.array(cmds)

    def run_naive(n: int = 100) -> None:
        y, om = yb
        for _ in range(n):
            y, om = naive(y, om, c)
        yb[0], yb[1] = y, om

    return (
        _rate(run_step, 1000, min_seconds),
        _rate(run_fast, 1000, min_seconds),
        _rate(run_naive, 100, min_seconds),
    )


def bench_batch(v: Vehicle, n: int, min_seconds: float) -> tuple[float, float, float]:
    """(step_batch, step_batch numpy path only, loop of single steps) vehicle-steps/s at N = n."""
    u = hover_command(v)
    rng = np.random.default_rng(0)
    states = [
        initial_state(
            v, (0, 0, -100), w_body=tuple(rng.normal(0, 0.3, 3)), rotor_speed=v.rotor_speed_for(u)
        )
        for _ in range(n)
    ]
    params = BatchVehicles.replicate(v, n)
    cmds = np.clip(u + rng.normal(0, 0.02, (n, 4)), 0, 1)
    box = [BatchState.from_states(states)]

    def run_batch() -> None:
        box[0] = step_batch(params, box[0], cmds, DT)

    fast = make_stepper(v, DT)
    zero = (0.0, 0.0, 0.0)
    ctuples = [tuple(float(x) for x in r) for r in cmds]
    m = min(n, 1000)  # the loop baseline scales linearly: time up to 1000 vehicles

    def run_loop() -> None:
        for i in range(m):
            states[i] = fast(states[i], ctuples[i], True, False, zero, zero, zero)

    auto = _rate(run_batch, n, min_seconds)
    keep = batch_mod.NUMBA_MIN_N
    batch_mod.NUMBA_MIN_N = 1 << 62  # numpy path only
    try:
        plain = _rate(run_batch, n, min_seconds)
    finally:
        batch_mod.NUMBA_MIN_N = keep
    return auto, plain, _rate(run_loop, m, min_seconds)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: short timings")
    args = ap.parse_args(argv)
    min_seconds = 0.1 if args.quick else 1.0
    v = default_vehicle()
    print(
        f"python {platform.python_version()}, numpy {np.__version__}, "
        f"{platform.machine()}, dt = {DT * 1000:g} ms, vehicle {v.name}"
    )
    sps, fps, nps = bench_single(v, min_seconds)
    print("\nsingle vehicle (steps/s)")
    print(f"  sitl.dynamics.step           {sps:12,.0f}   {sps / nps:6.1f}x naive numpy")
    print(f"  make_stepper() function      {fps:12,.0f}   {fps / nps:6.1f}x naive numpy")
    print(f"  naive numpy per step         {nps:12,.0f}   (baseline)")
    print(f"  real-time factor of step()   {sps * DT:12,.1f}x")
    kern = batch_mod._numba_kernel() is not None
    print(
        f"\nbatch (vehicle-steps/s); compiled kernel (numba) "
        f"{'for N >= ' + str(batch_mod.NUMBA_MIN_N) if kern else 'not installed'}"
    )
    print(
        f"  {'N':>6}  {'step_batch':>14}  {'numpy path':>14}  {'loop of steps':>14}  {'ratio':>7}"
    )
    for n in (1, 100, 1000, 10000):
        b, plain, loop = bench_batch(v, n, min_seconds)
        print(f"  {n:>6}  {b:14,.0f}  {plain:14,.0f}  {loop:14,.0f}  {b / loop:6.1f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
