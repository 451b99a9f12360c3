"""The onboard attitude estimator (fc/estimation/) on seeded simulated IMU streams."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from analysis.imu_streams import ImuStream, attitude_error_deg, calibrated, make_stream
from fc.estimation.ekf import AttitudeEkf
from fc.estimation.params import EstimatorParams
from fc.estimation.sensor_input import FIELDS_ACCEL, FIELDS_GYRO, FIELDS_MAG, SensorInput
from geometry import quaternion as qm


@pytest.fixture(scope="module")
def steps() -> ImuStream:
    """8 s of the default demo on the stand (30 deg roll step and back, then a pitch step)."""
    return make_stream("steps220", seed=4, spec=calibrated(), duration_s=8.0)


@pytest.fixture(scope="module")
def hover() -> ImuStream:
    return make_stream("hover", seed=5, spec=calibrated(), duration_s=8.0)


def run_ekf(s: ImuStream, ekf: AttitudeEkf) -> np.ndarray:
    qs = np.empty((len(s.t), 4))
    g, a, m, mn = s.gyro.tolist(), s.accel.tolist(), s.mag.tolist(), s.mag_new.tolist()
    for i in range(len(s.t)):
        ekf.update_imu(g[i], a[i], s.dt, m[i] if mn[i] else None)
        qs[i] = ekf.q
    return qs


@pytest.mark.parametrize("axis, angle_deg", [((1, 0, 0), 40.0), ((0.3, -0.5, 0.8), 60.0),
                                             ((0, 0, 1), 120.0)])
def test_converges_from_a_wrong_attitude_and_a_wrong_gyro_bias(
        steps: ImuStream, axis: tuple[float, float, float], angle_deg: float) -> None:
    q_true0 = tuple(steps.q_true[0])
    q0 = qm.mul(qm.from_axis_angle(axis, math.radians(angle_deg)), q_true0)
    wrong_bias = tuple(-2.0 * b for b in steps.gyro_bias)  # 3x the true bias away
    ekf = AttitudeEkf(q0=q0, gyro_bias0=wrong_bias, attitude_sigma0=math.radians(angle_deg))
    err = attitude_error_deg(run_ekf(steps, ekf), steps.q_true)
    assert err[0] == pytest.approx(angle_deg, abs=0.5)
    tail = err[int(5.0 / steps.dt):]
    assert float(np.max(tail)) < 1.0, f"error {np.max(tail):.2f} deg after 5 s"
    bias_err = np.degrees(np.abs(np.array(ekf.bg) - np.array(steps.gyro_bias)))
    assert float(np.max(bias_err)) < 0.1  # deg/s, from 1.4 deg/s off


def test_hover_accuracy_with_a_calibrated_imu(hover: ImuStream) -> None:
    ekf = AttitudeEkf()
    ekf.initialize(tuple(hover.accel[0]), tuple(hover.mag[0]))
    err = attitude_error_deg(run_ekf(hover, ekf), hover.q_true)
    rms = float(np.sqrt(np.mean(err[int(2.0 / hover.dt):] ** 2)))
    assert rms < 0.3
    assert np.degrees(np.max(np.abs(np.array(ekf.bg) - np.array(hover.gyro_bias)))) < 0.05


# -- the sensor path with bad input -----------------------------------------------------------

Mutate = Callable[[int, list[float], list[float], list[float], int],
                  tuple[list[float], list[float], list[float], int] | None]


def feed(s: ImuStream, mutate: Mutate | None = None, params: EstimatorParams | None = None,
         ) -> tuple[SensorInput, np.ndarray, list[tuple[float, str]], list[bool]]:
    """Feed a stream through SensorInput, ticking every 2 samples (500 Hz) as the FC does.
    ``mutate(i, accel, gyro, mag, fields)`` may change a sample or drop it (None). Returns the
    input, the error at each tick (NaN while invalid), the events with their times, and
    whether each tick had an attitude."""
    si = SensorInput(params)
    errs, events, valid = [], [], []
    g, a, m, mn = s.gyro.tolist(), s.accel.tolist(), s.mag.tolist(), s.mag_new.tolist()
    for i in range(len(s.t)):
        fields = FIELDS_ACCEL | FIELDS_GYRO | (FIELDS_MAG if mn[i] else 0)
        sample = (a[i], g[i], m[i], fields)
        if mutate is not None:
            sample = mutate(i, list(a[i]), list(g[i]), list(m[i]), fields)
        t_us = int(round(s.t[i] * 1e6))
        if sample is not None:
            si.on_hil_sensor(t_us, tuple(sample[0]), tuple(sample[1]), tuple(sample[2]),
                             sample[3])
        if i % 2 == 0:
            est = si.tick(t_us)
            valid.append(est is not None)
            if est is not None:
                q, w = est
                assert all(math.isfinite(c) for c in q) and all(math.isfinite(c) for c in w)
                assert abs(qm.norm(q) - 1.0) < 1e-9
                errs.append(float(attitude_error_deg(np.array([q]), s.q_true[i:i + 1])[0]))
            else:
                errs.append(math.nan)
        for _sev, text in si.take_events():
            events.append((float(s.t[i]), text))
    return si, np.array(errs), events, valid


def texts(events: list[tuple[float, str]]) -> str:
    return " | ".join(t for _, t in events)


def test_clean_stream_gives_no_warnings(steps: ImuStream) -> None:
    si, err, events, valid = feed(steps)
    assert all(valid)
    assert [t for _, t in events] == ["EKF: attitude initialized"]
    assert np.nanmax(err[int(2.0 / (2 * steps.dt)):]) < 1.0
    assert si.stats.samples == len(steps.t)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_samples_are_dropped_and_reported(steps: ImuStream, bad: float) -> None:
    def mutate(i: int, a: list[float], g: list[float], m: list[float], f: int):  # type: ignore[no-untyped-def]
        if i % 7 == 3:
            g[i % 3] = bad
        if i % 11 == 5:
            a[1] = bad
        if f & FIELDS_MAG and i % 13 == 0:
            m[2] = bad
        return a, g, m, f
    si, err, events, valid = feed(steps, mutate)
    assert all(valid)
    assert si.stats.non_finite > 0.2 * len(steps.t)
    assert "IMU NaN/inf sample dropped" in texts(events)
    assert np.nanmax(err[int(2.0 / (2 * steps.dt)):]) < 1.0  # still a good attitude


def test_saturated_gyro_is_reported_and_the_estimate_survives(steps: ImuStream) -> None:
    lim = math.radians(2000.0)

    def mutate(i: int, a: list[float], g: list[float], m: list[float], f: int):  # type: ignore[no-untyped-def]
        if 3000 <= i < 3010:  # a 10 ms hit: the gyro pinned at full scale (as the model does)
            g = [lim, -lim, 0.0]
        if 3500 <= i < 3505:
            a = [16 * 9.80665, 0.0, -16 * 9.80665]
        return a, g, m, f
    si, err, events, valid = feed(steps, mutate)
    assert si.stats.gyro_clipped == 10 and si.stats.accel_clipped == 5
    assert "Gyro saturated" in texts(events) and "Accel saturated" in texts(events)
    assert all(valid)
    # the clipped samples turned the estimate far off (20 deg/ms of false rate)...
    assert np.nanmax(err) > 10.0
    # ... and gravity, magnetometer and the gate reset bring it back
    assert np.nanmax(err[-500:]) < 2.0


def test_frozen_sensor_is_a_fault_until_it_moves_again(steps: ImuStream) -> None:
    frozen: dict[str, tuple] = {}

    def mutate(i: int, a: list[float], g: list[float], m: list[float], f: int):  # type: ignore[no-untyped-def]
        if 2000 <= i < 2400:
            frozen.setdefault("s", (a, g, m, f))
            return frozen["s"]
        return a, g, m, f
    si, err, events, valid = feed(steps, mutate)
    t_fault = [t for t, x in events if "IMU frozen" in x]
    assert len(t_fault) == 1 and 2.0 < t_fault[0] < 2.0 + 0.06
    assert si.stats.stale == 1
    tick_of = lambda t: int(t / (2 * steps.dt))  # noqa: E731
    assert not any(valid[tick_of(2.06):tick_of(2.39)])  # invalid while frozen (and stale)
    assert "IMU back: EKF restarted" in texts(events)
    assert all(valid[tick_of(2.45):])
    assert np.nanmax(err[tick_of(3.5):]) < 1.5


def test_dropouts_are_bridged_and_reported(steps: ImuStream) -> None:
    def mutate(i: int, a: list[float], g: list[float], m: list[float], f: int):  # type: ignore[no-untyped-def]
        return None if 1000 <= i < 1030 or 2500 <= i < 2520 else (a, g, m, f)
    si, err, events, valid = feed(steps, mutate)
    assert si.stats.gaps == 2
    assert "IMU dropout: 31 ms gap (1)" in texts(events)
    assert all(valid)  # 30 ms is within COM_IMU_LOSS_T (100 ms)
    assert np.nanmax(err[int(1.0 / (2 * steps.dt)):]) < 1.0


def test_stale_stream_fails_safe_and_recovers(steps: ImuStream) -> None:
    def mutate(i: int, a: list[float], g: list[float], m: list[float], f: int):  # type: ignore[no-untyped-def]
        return None if 2000 <= i < 2500 else (a, g, m, f)  # 0.5 s without samples
    si, err, events, valid = feed(steps, mutate)
    stale = [t for t, x in events if "IMU stale" in x]
    assert len(stale) == 1 and stale[0] == pytest.approx(2.1, abs=0.01)
    tick_of = lambda t: int(t / (2 * steps.dt))  # noqa: E731
    assert not any(valid[tick_of(2.11):tick_of(2.49)])
    assert all(valid[tick_of(2.52):])
    assert "IMU back: EKF restarted" in texts(events)


def test_magnetic_disturbance_is_rejected(hover: ImuStream) -> None:
    def mutate(i: int, a: list[float], g: list[float], m: list[float], f: int):  # type: ignore[no-untyped-def]
        if 4000 <= i < 6000:  # 2 s next to a power cable: +0.3 G on body x
            m = [m[0] + 0.3, m[1], m[2]]
        return a, g, m, f
    si, err, events, valid = feed(hover, mutate)
    assert any("EKF: mag rejected" in x and 4.0 <= t < 4.6 for t, x in events)
    assert any("EKF: mag used again" in x and t > 6.0 for t, x in events)
    assert np.nanmax(err[int(3.0 / (2 * hover.dt)):]) < 0.5  # heading held on the gyro


def test_accelerometer_that_does_not_see_gravity_is_rejected(hover: ImuStream) -> None:
    def mutate(i: int, a: list[float], g: list[float], m: list[float], f: int):  # type: ignore[no-untyped-def]
        if 2000 <= i < 3500:  # 1.5 s of free-fall readings
            a = [0.01, -0.02, 0.05]
        return a, g, m, f
    si, err, events, valid = feed(hover, mutate)
    assert any("EKF: accel rejected: accel 0.1 m/s^2, not g" in x for _, x in events)
    assert any("EKF: accel used again" in x and t > 3.5 for t, x in events)
    assert all(valid)
    assert np.nanmax(err[int(2.0 / (2 * hover.dt)):]) < 0.5
