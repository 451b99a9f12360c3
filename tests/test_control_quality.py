"""Control-quality targets (issue 9, docs/CONTROL.md) on a representative subset, flown on the
real simulator dynamics (analysis/stepsim.py: controller + mixer at 500 Hz, RK4 at 1 kHz on the
stand, motor lag, collective at hover). The bound is computed (analysis/bounds.py), never
hard-coded; the full table is tools/compare_controllers.py."""

from __future__ import annotations

import math

import numpy as np
import pytest

from analysis.stepsim import CASES, StepJob, fly_batch, params_for_vehicle
from geometry import quaternion as qm
from sitl.vehicle import load_vehicle

DEG = math.pi / 180.0
IRIS = load_vehicle("iris")
FREE = {"ATT_RATE_MAX": 2000.0}  # >= 720 deg/s and not binding: the torque is the limit

COMBINED = qm.from_axis_angle((0.5, -0.5, 1.0), 90 * DEG)  # tilt and yaw in equal share
NOMINAL = [  # (name, goal, settling-ratio limit)
    ("roll 10", qm.from_axis_angle((1, 0, 0), 10 * DEG), 1.5),
    ("roll 30", qm.from_axis_angle((1, 0, 0), 30 * DEG), 1.2),
    ("roll 90", qm.from_axis_angle((1, 0, 0), 90 * DEG), 1.2),
    ("roll -180", qm.from_axis_angle((-1, 0, 0), 180 * DEG), 1.2),
    ("pitch 90", qm.from_axis_angle((0, 1, 0), 90 * DEG), 1.2),
    ("yaw 90", qm.from_axis_angle((0, 0, 1), 90 * DEG), 1.3),
    ("combined 90", COMBINED, 1.3),
]
ROBUST = ("motor lag x2", "inertia -30%")


@pytest.fixture(scope="module")
def flights():
    p_free = params_for_vehicle(IRIS, overrides=FREE)
    jobs = [StepJob(IRIS, p_free, qm.IDENTITY, g) for _, g, _ in NOMINAL]
    for name in ROBUST:
        case = next(c for c in CASES if c.name == name)
        p = params_for_vehicle(IRIS, overrides=FREE)  # the case perturbs the plant
        jobs.append(StepJob(IRIS, p, qm.IDENTITY, qm.from_axis_angle((1, 0, 0), 90 * DEG), case,
                            seed=3))
    # both laws at PX4's 220 deg/s, same 90 deg roll
    goal = qm.from_axis_angle((1, 0, 0), 90 * DEG)
    # the entry to the rate limit (ATT_RATE_ENTRY) on and off, 135 deg roll at 220 deg/s
    roll135 = qm.from_axis_angle((1, 0, 0), 135 * DEG)
    for entry in (None, 0.0):
        ov = {"ATT_RATE_MAX": 220.0} | ({} if entry is None else {"ATT_RATE_ENTRY": entry})
        jobs.append(StepJob(IRIS, params_for_vehicle(IRIS, overrides=ov), qm.IDENTITY, roll135))
    for ctl in (0, 1):
        p = params_for_vehicle(IRIS, overrides={"ATT_RATE_MAX": 220.0, "ATT_CONTROLLER": ctl})
        jobs.append(StepJob(IRIS, p, qm.IDENTITY, goal))
    return fly_batch(jobs, 2.5)


@pytest.mark.parametrize("k", range(len(NOMINAL)), ids=[n for n, _, _ in NOMINAL])
def test_slerp_law_is_near_the_time_optimal_bound(flights, k):
    name, _, limit = NOMINAL[k]
    r = flights[k]
    assert not r.bound.rate_limit_binds
    assert r.ratio <= limit, (name, r.ratio, r.settling_s, r.bound.band_s)
    assert r.metrics.overshoot_deg <= 0.02 * r.metrics.step_deg, name
    assert r.metrics.max_great_circle_deviation_deg <= 1.0, name
    assert r.metrics.final_error_deg < 0.2


@pytest.mark.parametrize("k", range(len(ROBUST)), ids=list(ROBUST))
def test_robustness_cases_converge_with_bounded_overshoot(flights, k):
    r = flights[len(NOMINAL) + k]
    assert r.metrics.settling_time_s is not None  # entered the 2-deg band and stayed
    assert r.metrics.final_error_deg < 0.5
    assert r.overshoot_frac <= 0.10, (ROBUST[k], r.overshoot_frac)


def test_slerp_law_is_not_slower_than_px4s_chain_at_220_dps(flights):
    """Same plant, same 220 deg/s limit, 90 deg roll: the SLERP law against PX4 v1.16.1's
    chain (fc/control/px4/chain.py; the full comparison is tools/compare_controllers.py)."""
    slerp, px4 = flights[-2], flights[-1]
    assert slerp.bound.rate_limit_binds  # 220 deg/s binds on a 90 deg Iris roll
    assert math.isfinite(px4.settling_s)
    assert slerp.settling_s <= px4.settling_s, (slerp.settling_s, px4.settling_s)
    # and both respect the bound
    assert slerp.settling_s >= slerp.bound.rate_limited_band_s
    assert px4.settling_s >= px4.bound.rate_limited_band_s


def test_entry_to_the_rate_limit_is_faster_and_keeps_the_limit(flights):
    on, off = flights[-4], flights[-3]
    assert on.bound.rate_limit_binds
    for r in (on, off):
        assert r.metrics.peak_rate_dps is not None
        assert r.metrics.peak_rate_dps <= 220.0, r.metrics.peak_rate_dps
        assert r.metrics.overshoot_deg <= 0.02 * r.metrics.step_deg
        assert r.metrics.final_error_deg < 0.2
    assert on.settling_s < off.settling_s, (on.settling_s, off.settling_s)
    assert on.settling_s >= on.bound.rate_limited_band_s


RACER = load_vehicle("racer")


def test_gyroscopic_rate_cap_keeps_the_racer_on_the_great_circle():
    """Racer, rate limit 2000 deg/s, 180-deg random-axis step (the axis of
    tools/compare_controllers.py): without ATT_GYRO_MARGIN the rate reaches ~1400 deg/s, where
    the gyroscopic torque about the non-principal axis takes most of the authority, and the
    body leaves the great circle by ~20 deg; with the default cap it stays within 1 deg and
    does not overshoot, and the step is faster."""
    rng = np.random.default_rng(180 + 1000)
    goal = qm.from_axis_angle(tuple(float(c) for c in rng.normal(size=3)), 180 * DEG)
    jobs = [StepJob(RACER, params_for_vehicle(RACER, overrides=FREE | ov), qm.IDENTITY, goal)
            for ov in ({}, {"ATT_GYRO_MARGIN": 0.0})]
    on, off = fly_batch(jobs, 0.6)
    assert on.metrics.max_great_circle_deviation_deg <= 1.0
    assert on.metrics.overshoot_deg <= 0.02 * on.metrics.step_deg
    assert on.metrics.final_error_deg < 0.2
    assert off.metrics.max_great_circle_deviation_deg > 5.0
    assert on.settling_s < off.settling_s
    assert on.metrics.peak_rate_dps is not None and off.metrics.peak_rate_dps is not None
    assert on.metrics.peak_rate_dps < off.metrics.peak_rate_dps
