"""ATT_PX4_ORDER = 1: the Python PX4 chain in PX4's module order, where mc_rate_control runs on a
gyro sample before mc_att_control has EKF2's attitude of it, so the rate loop flies the rate
setpoint of the previous cycle (docs/CONTROL.md, measured against the firmware)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from analysis.stepsim import fly_step, params_for_vehicle
from fc.control.px4.chain import Px4Chain
from fc.params.table import ParamError, default_params, with_param
from geometry import quaternion as qm
from sitl.vehicle import load_vehicle

P0 = with_param(default_params(), "ATT_CONTROLLER", 1)
P1 = with_param(P0, "ATT_PX4_ORDER", 1)
angle = st.floats(-1.2, 1.2, allow_nan=False)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(angle, angle, angle), min_size=3, max_size=12),
       st.tuples(angle, angle, angle))
def test_the_rate_loop_flies_the_previous_cycles_setpoint(
    attitudes: list[tuple[float, float, float]], target: tuple[float, float, float]
) -> None:
    """Same inputs: the ordered chain's rate setpoint at cycle k is the one-cycle chain's at
    k-1 (the attitude rule is stateless), and at the first cycle it is its own."""
    one, ordered = Px4Chain(P0), Px4Chain(P1)
    qt = qm.from_euler(*target)
    prev = None
    for k, e in enumerate(attitudes):
        q = qm.from_euler(*e)
        a = one.update(q, (0.1, -0.2, 0.05), qt, 0.004, 0.5)
        b = ordered.update(q, (0.1, -0.2, 0.05), qt, 0.004, 0.5)
        expect = a.rate_sp if k == 0 else prev
        assert b.rate_sp == pytest.approx(expect, abs=1e-12)
        prev = a.rate_sp


def test_a_new_target_reaches_the_motors_one_cycle_later() -> None:
    """From hover at level, a step in the target: the one-cycle chain's motors answer in the
    cycle of the step; the ordered chain's not until the next cycle."""
    one, ordered = Px4Chain(P0), Px4Chain(P1)
    level, goal = qm.IDENTITY, qm.from_axis_angle((1, 0, 0), 30 * math.pi / 180)
    for _ in range(5):
        m_one = one.update(level, (0, 0, 0), level, 0.004, 0.5).motors
        m_ord = ordered.update(level, (0, 0, 0), level, 0.004, 0.5).motors
    hover = m_ord
    step_one = one.update(level, (0, 0, 0), goal, 0.004, 0.5).motors
    step_ord = ordered.update(level, (0, 0, 0), goal, 0.004, 0.5).motors
    assert max(abs(a - b) for a, b in zip(step_one, m_one, strict=True)) > 0.05
    assert step_ord == pytest.approx(hover, abs=1e-12)
    nxt = ordered.update(level, (0, 0, 0), goal, 0.004, 0.5).motors
    assert max(abs(a - b) for a, b in zip(nxt, hover, strict=True)) > 0.05


def test_reset_forgets_the_held_setpoint() -> None:
    c = Px4Chain(P1)
    goal = qm.from_axis_angle((0, 1, 0), 0.5)
    c.update(qm.IDENTITY, (0, 0, 0), goal, 0.004, 0.5)
    c.reset()
    out = c.update(qm.IDENTITY, (0, 0, 0), qm.IDENTITY, 0.004, 0.5)
    assert out.rate_sp == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)


def test_ordered_chain_still_settles_closed_loop_and_a_little_later() -> None:
    iris = load_vehicle("iris")
    goal = qm.from_axis_angle((1, 0, 0), 45 * math.pi / 180)
    r0 = fly_step(iris, params_for_vehicle(iris, overrides={"ATT_CONTROLLER": 1}),
                  qm.IDENTITY, goal, 2.0)
    r1 = fly_step(iris, params_for_vehicle(iris, overrides={"ATT_CONTROLLER": 1,
                                                            "ATT_PX4_ORDER": 1}),
                  qm.IDENTITY, goal, 2.0)
    assert r1.metrics.settling_time_s is not None
    assert r1.metrics.overshoot_deg >= r0.metrics.overshoot_deg  # one cycle more lag
    assert np.all((r1.motors >= 0.0) & (r1.motors <= 1.0))


def test_only_zero_or_one() -> None:
    with pytest.raises(ParamError):
        with_param(P0, "ATT_PX4_ORDER", 2)
