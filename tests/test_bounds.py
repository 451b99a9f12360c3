"""The time-optimal eigen-axis bound (analysis/bounds.py), checked against independent
computations: a brute-force LP over the rotor thrusts (scipy) and the bang-bang profile flown
in the real dynamics step with an ideal torque."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.optimize import linprog

from analysis.bounds import (
    eigen_axis_accel_limit,
    eigen_axis_torque_limit,
    rest_to_rest_band_time,
    step_bound,
)
from geometry import quaternion as qm
from sitl.dynamics import initial_state, make_stepper
from sitl.vehicle import GRAVITY, Vehicle, load_vehicle

DEG = math.pi / 180.0
IRIS = load_vehicle("iris")
RACER = load_vehicle("racer")


def _lp_accel(v: Vehicle, axis: tuple[float, float, float]) -> float:
    """Max s with rotor thrusts T (bounded) giving sum T = m g and torque s * J a."""
    a = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    ja = np.asarray(v.inertia) @ a
    pos = np.asarray(v.rotor_positions)
    rows = np.vstack([
        np.ones(4),
        -pos[:, 1],
        pos[:, 0],
        np.asarray(v.rotor_directions) * v.k_m / v.k_f,
    ])
    # variables x = (T1..T4, s); maximise s
    a_eq = np.zeros((4, 5))
    a_eq[:, :4] = rows
    a_eq[1:, 4] = -ja
    b_eq = np.array([v.mass * GRAVITY, 0.0, 0.0, 0.0])
    t_lo, t_hi = v.k_f * v.omega_idle**2, v.k_f * v.omega_max**2
    res = linprog(
        c=[0, 0, 0, 0, -1.0], A_eq=a_eq, b_eq=b_eq,
        bounds=[(t_lo, t_hi)] * 4 + [(0.0, None)], method="highs",
    )
    assert res.status == 0
    return float(res.x[4])


@pytest.mark.parametrize("vehicle", [IRIS, RACER], ids=["iris", "racer"])
def test_accel_limit_matches_a_brute_force_lp(vehicle):
    rng = np.random.default_rng(7)
    axes = [(1, 0, 0), (0, 1, 0), (0, 0, 1), (-1, 0, 0), (0.6, 0.8, 0.0)]
    axes += [tuple(rng.normal(size=3)) for _ in range(8)]
    for ax in axes:
        assert eigen_axis_accel_limit(vehicle, ax) == pytest.approx(_lp_accel(vehicle, ax),
                                                                     rel=1e-6)


def test_iris_roll_torque_at_hover_is_about_2_85_nm():
    tau = eigen_axis_torque_limit(IRIS, (1.0, 0.0, 0.0))
    assert tau == pytest.approx(2.85, rel=0.02)  # the figure (airframe sanity)
    # torque along J a for a principal axis is alpha * Ixx
    assert tau == pytest.approx(eigen_axis_accel_limit(IRIS, (1, 0, 0)) * IRIS.inertia[0][0])


def test_more_collective_leaves_less_room():
    hover = IRIS.mass * GRAVITY
    t_hover = eigen_axis_torque_limit(IRIS, (1, 0, 0))
    # the hover point is below mid-range for the Iris: roll authority peaks at mid-range
    t_max = 4 * IRIS.k_f * IRIS.omega_max**2
    assert eigen_axis_torque_limit(IRIS, (1, 0, 0), 0.95 * t_max) < t_hover
    assert eigen_axis_torque_limit(IRIS, (1, 0, 0), 1.01 * t_max) == 0.0
    assert eigen_axis_torque_limit(IRIS, (1, 0, 0), hover) == t_hover


def _fly_bang_bang(v: Vehicle, axis, angle: float, t_total: float) -> tuple[float, float]:
    """Fly +tau then -tau (ideal torque along J a, rotors stopped, no drag) in the pure
    dynamics on the stand; return (angle travelled about the axis, final rate magnitude)."""
    v0 = dataclasses.replace(v, drag_angular=0.0)
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    alpha = eigen_axis_accel_limit(v, tuple(a))
    tau = alpha * (np.asarray(v.inertia) @ a)
    dt = 1e-4
    step = make_stepper(v0, dt)
    s = initial_state(v0, (0.0, 0.0, -10.0))
    n = round(t_total / dt)
    for k in range(n):
        sign = 1.0 if k < n // 2 else -1.0
        torque = tuple(float(sign * c) for c in tau)
        s = step(s, (0.0,) * 4, False, True, (0.0, 0.0, 0.0), torque, (0.0, 0.0, 0.0))
    axis_w, ang = qm.to_axis_angle(s.q)
    along = ang * float(np.dot(axis_w, a))
    return along, math.sqrt(sum(c * c for c in s.w_body))


@pytest.mark.parametrize(
    "vehicle,axis",
    [(IRIS, (1, 0, 0)), (IRIS, (0, 0, 1)), (IRIS, (0.6, 0.8, 0.0)), (RACER, (0, 1, 0))],
)
def test_bang_bang_profile_flown_in_the_dynamics_reaches_the_goal_at_rest(vehicle, axis):
    """Principal axes (the Iris's x-y plane is one: Ixx = Iyy), where the ideal profile is an
    exact eigen-axis rotation (no gyroscopic torque)."""
    angle = 90.0 * DEG
    b = step_bound(vehicle, qm.IDENTITY, qm.from_axis_angle(axis, angle))
    along, rate = _fly_bang_bang(vehicle, axis, angle, b.bang_bang_s)
    assert along == pytest.approx(angle, abs=0.5 * DEG)
    assert rate < 0.02 * math.sqrt(b.alpha_max * angle)  # at rest (vs the peak rate)
    # a shorter bang-bang with the same torque falls short: no faster rest-to-rest exists
    short, _ = _fly_bang_bang(vehicle, axis, angle, 0.9 * b.bang_bang_s)
    assert short < angle - 5.0 * DEG


def test_iris_90_deg_roll_takes_at_least_a_quarter_second():
    b = step_bound(IRIS, qm.IDENTITY, qm.from_axis_angle((1, 0, 0), 90 * DEG))
    assert b.bang_bang_s == pytest.approx(2 * math.sqrt(b.angle_rad / b.alpha_max))
    assert b.bang_bang_s >= 0.24  # the "about 0.25 s"
    assert b.axis_body == pytest.approx((1.0, 0.0, 0.0))
    assert not b.rate_limit_binds


@pytest.mark.parametrize("deg", [10, 30, 60, 90, 135, 180])
@pytest.mark.parametrize("rate_dps", [220.0, 720.0, math.inf])
def test_rate_limited_and_band_times_are_ordered(deg, rate_dps):
    for axis in [(1, 0, 0), (0, 1, 0), (0, 0, 1), (0.2, -0.7, 0.4)]:
        b = step_bound(IRIS, qm.from_euler(0.1, -0.2, 0.3),
                       qm.mul(qm.from_axis_angle(axis, deg * DEG), qm.from_euler(0.1, -0.2, 0.3)),
                       rate_max=math.radians(rate_dps))
        assert b.angle_rad == pytest.approx(deg * DEG, abs=1e-9)
        assert b.rate_limited_s >= b.bang_bang_s - 1e-12
        assert 0.0 < b.bang_bang_band_s < b.bang_bang_s
        assert 0.0 < b.rate_limited_band_s < b.rate_limited_s
        assert b.rate_limited_band_s >= b.bang_bang_band_s - 1e-12
        if not b.rate_limit_binds:
            assert b.rate_limited_s == pytest.approx(b.bang_bang_s)
        assert b.band_s == (b.rate_limited_band_s if b.rate_limit_binds else b.bang_bang_band_s)


def test_band_time_matches_a_sampled_profile():
    """The remaining angle along a sampled accelerate-cruise-brake profile first reaches the
    band at the computed time."""
    alpha, rate, angle, band = 97.7, math.radians(220), math.pi, 2 * DEG
    t_band = rest_to_rest_band_time(angle, alpha, band, rate)
    dt = 1e-5
    w = x = t = 0.0
    while angle - x > band:
        remaining = angle - x
        # brake when the stopping distance reaches what remains; else accelerate to the limit
        acc = -alpha if w * w / (2 * alpha) >= remaining else (alpha if w < rate else 0.0)
        w = min(rate, w + acc * dt)
        x += w * dt
        t += dt
    assert t == pytest.approx(t_band, abs=2e-3)


def test_roll_is_symmetric_and_yaw_is_much_slower():
    q0 = qm.IDENTITY
    plus = step_bound(IRIS, q0, qm.from_axis_angle((1, 0, 0), 90 * DEG))
    minus = step_bound(IRIS, q0, qm.from_axis_angle((1, 0, 0), -90 * DEG))
    assert plus.bang_bang_s == pytest.approx(minus.bang_bang_s)
    assert minus.axis_body == pytest.approx((-1.0, 0.0, 0.0))
    yaw = step_bound(IRIS, q0, qm.from_axis_angle((0, 0, 1), 90 * DEG))
    assert yaw.bang_bang_s > 2.0 * plus.bang_bang_s


def test_zero_step_and_bad_inputs():
    b = step_bound(IRIS, qm.IDENTITY, (-1.0, 0.0, 0.0, 0.0))
    assert b.angle_rad == 0.0 and b.bang_bang_s == 0.0 and b.rate_limited_band_s == 0.0
    with pytest.raises(ValueError):
        eigen_axis_torque_limit(IRIS, (0.0, 0.0, 0.0))
    with pytest.raises(ValueError):
        step_bound(IRIS, qm.IDENTITY, qm.IDENTITY, rate_max=0.0)
