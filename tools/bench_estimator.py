#!/usr/bin/env python3
"""Benchmark: the onboard attitude estimator against off-the-shelf anchors on the same seeded
IMU streams, and its cost per update.

    .venv/bin/python tools/bench_estimator.py              # calibrated IMU (iris.toml) and raw
    .venv/bin/python tools/bench_estimator.py --quick      # shorter streams, fewer anchor gains
    .venv/bin/python tools/bench_estimator.py --json FILE  # the figures as JSON too

Streams (analysis/imu_streams.py, seed 1): hover, the default demo's steps (220 deg/s), the big
steps (720 deg/s), free flight with large accelerations; for two IMUs: ``calibrated`` (the
vehicle file's [sensors], the ICM-42688-P after a PX4 accelerometer calibration) and ``raw``
(the datasheet part: +-20 mg zero-g offset, 0.5 % scale, 1 % cross-axis). Every estimator gets
the same samples; the error is the total rotation angle between its attitude and the truth,
RMS after the first 2 s (each filter's start-up excluded). The anchors get the declination
(their heading is turned by it) and, where they take one, the home field:

- ours: fc/estimation/ekf.py with its default parameters (nothing tuned per stream; on the
  raw IMU ``EKF2_ABIAS_INIT`` = 0.2 m/s^2, PX4's default, for an uncalibrated accelerometer);
- imufusion (x-io Fusion, C): NED convention, gyro range 2000 deg/s, rejection 10 deg, gain
  the best of a grid per stream (generous to it);
- ahrs Madgwick (MARG, NWU earth: data given in FLU), gain the best of a grid;
- ahrs Mahony (MARG, ENU earth: FLU data), k_P the best of a grid;
- ahrs EKF (NED, gravity direction = -accel, magnetic reference = the home field), accel
  noise the best of a grid.

Cost: our update (one IMU sample, the 25 Hz fusion amortized) and imufusion's in microseconds,
next to a baseline measured in the same run (one ``geometry.quaternion.integrate`` call, the
cheapest possible attitude update in Python), so the ratio compares across machines.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from analysis.imu_streams import STREAMS, ImuStream, attitude_error_deg, make_stream  # noqa: E402
from fc.estimation.ekf import AttitudeEkf, attitude_from_accel_mag  # noqa: E402
from fc.estimation.params import EstimatorParams  # noqa: E402
from geometry import quaternion as qm  # noqa: E402
from sitl.sensors import SensorSpec, load_sensor_spec  # noqa: E402
from sitl.vehicle import VEHICLES_DIR  # noqa: E402

SKIP_S = 2.0
G = 9.80665


def _decl_turn(spec: SensorSpec) -> qm.Quat:
    h = 0.5 * math.radians(spec.mag_declination_deg)
    return (math.cos(h), 0.0, 0.0, math.sin(h))


def _rms(s: ImuStream, q: np.ndarray) -> float:
    e = attitude_error_deg(q, s.q_true)[int(SKIP_S / s.dt):]
    return float(np.sqrt(np.mean(e ** 2)))


def initial_attitude(s: ImuStream) -> qm.Quat:
    """What every estimator starts from: the attitude of the first accelerometer and
    magnetometer reading (fc/estimation/ekf.py attitude_from_accel_mag)."""
    return attitude_from_accel_mag(tuple(s.accel[0]), tuple(s.mag[0]),
                                   math.radians(s.spec.mag_declination_deg))


def run_ours(s: ImuStream, params: EstimatorParams | None = None) -> np.ndarray:
    ekf = AttitudeEkf(params)
    ekf.initialize(tuple(s.accel[0]), tuple(s.mag[0]))
    out = np.empty((len(s.t), 4))
    g, a, m, mn, dt = s.gyro.tolist(), s.accel.tolist(), s.mag.tolist(), s.mag_new.tolist(), s.dt
    upd = ekf.update_imu
    for i in range(len(s.t)):
        upd(g[i], a[i], dt, m[i] if mn[i] else None)
        out[i] = ekf.q
    return out


def run_imufusion(s: ImuStream, gain: float) -> np.ndarray:
    import imufusion

    ahrs = imufusion.Ahrs()
    ahrs.set_settings(imufusion.AhrsSettings(
        convention=imufusion.CONVENTION_NED, gain=gain, gyroscope_range=2000.0,
        acceleration_rejection=10.0, magnetic_rejection=10.0,
        sample_rate=int(round(1.0 / s.dt))))
    gyro_dps = np.degrees(s.gyro)
    acc_g = -s.accel / G  # Fusion's NED convention takes the sign opposite to an FRD IMU's
    turn = _decl_turn(s.spec)
    ahrs.set_quaternion(np.array(qm.mul(qm.conj(turn), initial_attitude(s))))
    out = np.empty((len(s.t), 4))
    mag = s.mag
    for i in range(len(s.t)):
        ahrs.update(gyro_dps[i], acc_g[i], mag[i])
        q = ahrs.get_quaternion()
        out[i] = qm.mul(turn, (float(q[0]), float(q[1]), float(q[2]), float(q[3])))
    return out


_FLU = np.array([1.0, -1.0, -1.0])  # FRD <-> FLU (and NED <-> NWU): diag(1, -1, -1)
_ENU_TO_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def _from_nwu_flu(q: np.ndarray) -> qm.Quat:
    """q (FLU body -> NWU earth) as FRD -> NED: conjugation by diag(1, -1, -1)."""
    return (float(q[0]), float(q[1]), -float(q[2]), -float(q[3]))


def _from_enu_flu(q: np.ndarray) -> qm.Quat:
    r = np.array(qm.to_matrix((float(q[0]), float(q[1]), float(q[2]), float(q[3]))))
    return qm.from_matrix((_ENU_TO_NED @ r) * _FLU)


def run_ahrs(s: ImuStream, kind: str, gain: float) -> np.ndarray:
    from ahrs.filters import EKF, Madgwick, Mahony

    freq = 1.0 / s.dt
    turn = _decl_turn(s.spec)
    out = np.empty((len(s.t), 4))
    q0 = initial_attitude(s)
    if kind == "ekf":
        f = EKF(frequency=freq, frame="NED", magnetic_ref=np.array(s.spec.mag_world),
                noises=[(0.0028 * math.pi / 180) ** 2 * freq, gain ** 2, 0.002 ** 2])
        f.mag = np.zeros((1, 3))  # update() with a magnetometer needs the attribute
        q = np.array(q0)
        for i in range(len(s.t)):
            q = f.update(q, s.gyro[i], -s.accel[i], s.mag[i], dt=s.dt)
            out[i] = q
        return out
    gyr, acc, mag = s.gyro * _FLU, s.accel * _FLU, s.mag * _FLU
    start = qm.mul(qm.conj(turn), q0)  # their heading is magnetic
    if kind == "madgwick":
        f = Madgwick(frequency=freq, gain=gain)
        conv = _from_nwu_flu
    else:
        f = Mahony(frequency=freq, k_P=gain, k_I=0.1 * gain)
        conv = _from_enu_flu
    q = np.array(conv(np.array(start)))  # both conversions are their own inverse
    for i in range(len(s.t)):
        q = f.updateMARG(q, gyr=gyr[i], acc=acc[i], mag=mag[i], dt=s.dt)
        out[i] = qm.mul(turn, conv(q))
    return out


def best_of(s: ImuStream, fn: Callable[[float], np.ndarray],
            gains: list[float]) -> tuple[float, float]:
    """(RMS, gain) of the best gain."""
    best = (math.inf, math.nan)
    for k in gains:
        r = _rms(s, fn(k))
        if r < best[0]:
            best = (r, k)
    return best


def _cpu_us(step: Callable[[int], object], n: int) -> float:
    """Cost of ``step(i)`` for i < n, us per call, in this thread's CPU time
    (``time.thread_time``). On a loaded machine the process loses whole time slices (about
    11 ms at load 9 on 2 cores) at random moments; in wall time a mean over 10,000 samples is
    then mostly those, not the code's cost. CPU time leaves them out (what the load still
    costs, cache and memory contention, stays in)."""
    tt = time.thread_time
    t0 = tt()
    for i in range(n):
        step(i)
    return (tt() - t0) / n * 1e6


def cost_us(s: ImuStream, repeats: int = 3) -> dict[str, float]:
    """Cost per update, us: ours (one IMU sample, the 25 Hz fusion amortized), imufusion's and
    the baseline's (one ``geometry.quaternion.integrate``), each the median over chunks
    (`_chunked`), in paired rounds (ours and the baseline back to back, so a change of the
    machine's load hits both); ``ratio`` is the median of the rounds' ratios."""
    n = min(len(s.t), 10000)
    g, a, m, mn, dt = s.gyro.tolist(), s.accel.tolist(), s.mag.tolist(), s.mag_new.tolist(), s.dt
    mags = [m[i] if mn[i] else None for i in range(n)]

    def ours() -> float:
        ekf = AttitudeEkf()
        ekf.initialize(tuple(a[0]), tuple(m[0]))
        upd = ekf.update_imu
        return _cpu_us(lambda i: upd(g[i], a[i], dt, mags[i]), n)

    def base() -> float:
        q = [qm.IDENTITY]
        integ = qm.integrate

        def one(i: int) -> None:
            q[0] = integ(q[0], g[i], dt)
        return _cpu_us(one, n)

    def fusion() -> float:
        import imufusion

        ahrs = imufusion.Ahrs()
        gd, ag, mg = np.degrees(s.gyro[:n]), s.accel[:n] / G, s.mag[:n]
        upd = ahrs.update
        return _cpu_us(lambda i: upd(gd[i], ag[i], mg[i]), n)

    rounds: dict[str, list[float]] = {"ours": [], "baseline": [], "imufusion": []}
    ratios = []
    for _ in range(repeats):
        o, b = ours(), base()
        rounds["ours"].append(o)
        rounds["baseline"].append(b)
        rounds["imufusion"].append(fusion())
        ratios.append(o / b)
    out = {name: float(np.median(v)) for name, v in rounds.items()}
    out["ratio"] = float(np.median(ratios))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="8 s streams, fewer anchor gains")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--imu", choices=("calibrated", "raw", "both"), default="both")
    p.add_argument("--json", type=Path, help="also write the figures to this file")
    p.add_argument("--cost", action="store_true",
                   help="only the cost per update (paired rounds against the baseline)")
    p.add_argument("--rounds", type=int, default=3, help="cost rounds (median; default 3)")
    args = p.parse_args(argv)
    cal = load_sensor_spec(VEHICLES_DIR / "iris.toml")
    raw = replace(cal, accel_bias_mg=SensorSpec().accel_bias_mg,
                  accel_scale=SensorSpec().accel_scale,
                  accel_misalignment=SensorSpec().accel_misalignment,
                  gyro_misalignment=SensorSpec().gyro_misalignment)
    imus = {"calibrated": cal, "raw": raw}
    # ours: the defaults (a calibrated IMU); on the raw part EKF2_ABIAS_INIT back to PX4's
    # default 0.2 m/s^2, the prior for an accelerometer nobody calibrated
    params = {"calibrated": EstimatorParams(), "raw": EstimatorParams(abias_init=0.2)}
    if args.imu != "both":
        imus = {args.imu: imus[args.imu]}
    duration = 8.0 if args.quick else None
    grids = {
        "imufusion": [0.05, 0.1, 0.2, 0.5, 1.0],
        "madgwick": [0.01, 0.033, 0.1] if not args.quick else [0.01, 0.033],
        "mahony": [0.3, 1.0, 3.0] if not args.quick else [0.3, 1.0],
        "ekf": [0.05, 0.2] if not args.quick else [0.2],
    }
    results: dict[str, dict[str, dict[str, float]]] = {}
    for imu, spec in (imus.items() if not args.cost else ()):
        results[imu] = {}
        print(f"\nIMU: {imu} (accel offset +-{spec.accel_bias_mg:g} mg, scale "
              f"{spec.accel_scale * 100:g} %, cross-axis {spec.accel_misalignment * 100:g} %; "
              f"gyro offset +-{spec.gyro_bias_dps:g} deg/s)")
        print(f"{'stream':<11} {'peak dps':>8} {'b/g deg':>8} {'ours':>7} {'imufusion':>10} "
              f"{'madgwick':>9} {'mahony':>7} {'ahrs ekf':>9}   (RMS deg after {SKIP_S:g} s)")
        for name in STREAMS:
            s = make_stream(name, seed=args.seed, spec=spec, duration_s=duration)
            b_h = math.hypot(s.accel_bias[0], s.accel_bias[1])
            row = {"peak_dps": s.peak_rate_dps, "bias_tilt_deg": math.degrees(b_h / G),
                   "ours": _rms(s, run_ours(s, params[imu]))}
            row["imufusion"], row["imufusion_gain"] = best_of(
                s, lambda k, s=s: run_imufusion(s, k), grids["imufusion"])
            for kind in ("madgwick", "mahony", "ekf"):
                row[kind], row[f"{kind}_gain"] = best_of(
                    s, lambda k, s=s, kind=kind: run_ahrs(s, kind, k), grids[kind])
            results[imu][name] = row
            print(f"{name:<11} {row['peak_dps']:8.0f} {row['bias_tilt_deg']:8.2f} "
                  f"{row['ours']:7.3f} {row['imufusion']:10.3f} {row['madgwick']:9.3f} "
                  f"{row['mahony']:7.3f} {row['ekf']:9.3f}", flush=True)
    s = make_stream("steps220", seed=args.seed, spec=cal, duration_s=10.0)
    c = cost_us(s, max(1, args.rounds))
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else math.nan
    print(f"\ncost per update: ours {c['ours']:.2f} us ({c['ratio']:.2f}x the "
          f"baseline, median of {max(1, args.rounds)} paired rounds), imufusion "
          f"{c['imufusion']:.2f} us; baseline (one geometry.quaternion.integrate) "
          f"{c['baseline']:.2f} us; load average {load:.1f}")
    c["load"] = load
    if args.json:
        args.json.write_text(json.dumps({"results": results, "cost_us": c}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
