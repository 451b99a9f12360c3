"""The SLERP law: the seed's identities, sign invariance, limits, and closed-loop flight.

Closed loop: tests/closed_loop.py (rigid body, first-order rotor lag, the real mixer in the loop,
control 2 ms, physics 1 ms). Times below are simulated seconds, never wall-clock.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fc.control.mixer import Mixer
from fc.control.slerp import SlerpAttitudeController, accel_capacity
from fc.params.table import default_params, hover_thrust_fraction, with_param
from geometry import quaternion as qm
from tests.closed_loop import bang_bang_time, simulate, step_metrics

P = default_params()
DEG = math.pi / 180.0

comp = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
quats = st.tuples(comp, comp, comp, comp).filter(lambda c: qm.norm(c) > 0.1).map(qm.normalize)
rates = st.tuples(*(st.floats(-10.0, 10.0, allow_nan=False),) * 3)


def neg(q):
    return tuple(-c for c in q)


# ------------------------------------------------------------------ algebra of one update


@settings(max_examples=200, deadline=None)
@given(quats, quats, rates)
def test_seed_identities_in_body_rates(q, qt, w):
    out = SlerpAttitudeController(P).update(q, w, qt, 0.002)
    v_b = out.axis_body
    if out.angle_remaining < 1e-6:
        return
    # q_step from the quaternion module, independently of the law
    q_step = qm.slerp_direction(q, qt)
    w_dot_vb = sum(a * b for a, b in zip(w, v_b, strict=True))
    assert qm.dot(out.q_dot, q_step) == pytest.approx(0.5 * w_dot_vb, abs=1e-9)
    w_perp = tuple(a - w_dot_vb * b for a, b in zip(w, v_b, strict=True))
    expect_perp = tuple(0.5 * c for c in qm.mul(q, (0.0, *w_perp)))
    assert out.q_dot_perp == pytest.approx(expect_perp, abs=1e-9)
    assert out.q_dot == pytest.approx(qm.rate(q, w), abs=1e-12)
    par_plus_perp = tuple(a + b for a, b in zip(out.q_dot_par, out.q_dot_perp, strict=True))
    assert par_plus_perp == pytest.approx(out.q_dot, abs=1e-12)
    # v_b is the world axis seen in the body; phi is the full remaining angle
    assert qm.rotate(q, v_b) == pytest.approx(out.axis_world, abs=1e-9)
    assert out.angle_remaining == pytest.approx(qm.angle_between(q, qt), abs=1e-6)


@settings(max_examples=200, deadline=None)
@given(quats, quats, rates)
def test_q_and_minus_q_are_the_same_attitude(q, qt, w):
    a = SlerpAttitudeController(P)
    b = SlerpAttitudeController(P)
    c = SlerpAttitudeController(P)
    for _ in range(3):  # with state: integrator and lag model
        oa = a.update(q, w, qt, 0.002)
        ob = b.update(neg(q), w, qt, 0.002)
        oc = c.update(q, w, neg(qt), 0.002)
        assert ob.torque == pytest.approx(oa.torque, abs=1e-9)
        assert oc.torque == pytest.approx(oa.torque, abs=1e-9)
        assert ob.rate_setpoint == pytest.approx(oa.rate_setpoint, abs=1e-9)


def test_zero_rotation_and_exactly_180_degrees():
    ctl = SlerpAttitudeController(P)
    q = qm.from_euler(0.2, -0.1, 0.7)
    out = ctl.update(q, (0.0, 0.0, 0.0), q, 0.002)
    assert out.angle_remaining == 0.0 and out.torque == (0.0, 0.0, 0.0)
    # at the target but rotating: only damping, against the rate
    out = ctl.update(q, (1.0, 0.0, 0.0), q, 0.0)
    assert out.torque[0] < 0.0
    for half_turn in [(0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.6, 0.8)]:
        qt = qm.mul(half_turn, q)
        outs = [
            SlerpAttitudeController(P).update(qq, (0.0, 0.0, 0.0), tt, 0.002)
            for qq in (q, neg(q)) for tt in (qt, neg(qt))
        ]
        for o in outs:
            assert o.angle_remaining == pytest.approx(math.pi)
            assert o.torque == pytest.approx(outs[0].torque, abs=1e-12)
            assert math.hypot(*o.torque) > 0.1
            # torque about the eigen-axis only (rest-to-rest start)
            v = o.axis_body
            along = sum(a * b for a, b in zip(o.torque, v, strict=True))
            assert along > 0.0


def test_rate_setpoint_respects_the_rate_limit():
    for rate_max in (220.0, 720.0):
        ctl = SlerpAttitudeController(with_param(P, "ATT_RATE_MAX", rate_max))
        out = ctl.update(qm.IDENTITY, (0.0, 0.0, 0.0), qm.from_euler(3.0, 0.0, 0.0), 0.002)
        assert math.hypot(*out.rate_setpoint) <= rate_max * DEG + 1e-9
    ctl = SlerpAttitudeController(P)
    out = ctl.update(qm.IDENTITY, (0.0, 0.0, 0.0), qm.from_euler(3.0, 0.0, 0.0), 0.002)
    assert math.hypot(*out.rate_setpoint) == pytest.approx(P.rate_max_dps * DEG)


def test_gyroscopic_rate_cap():
    """ATT_GYRO_MARGIN: about a non-principal axis the along-track setpoint stops where the
    gyroscopic torque s^2 (a x J a) takes that fraction of the torque the rotors have in its
    direction; about a principal axis there is no cap (identical output with it off)."""
    fast = with_param(P, "ATT_RATE_MAX", 3000.0)
    on, off = with_param(fast, "ATT_GYRO_MARGIN", 0.25), with_param(fast, "ATT_GYRO_MARGIN", 0.0)
    mixer = Mixer(P)
    hover = hover_thrust_fraction(P)
    for principal in [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)]:
        goal = qm.from_axis_angle(principal, 3.0)
        a = SlerpAttitudeController(on).update(qm.IDENTITY, (0.0, 0.0, 0.0), goal, 0.002)
        b = SlerpAttitudeController(off).update(qm.IDENTITY, (0.0, 0.0, 0.0), goal, 0.002)
        assert a == b
    goal = qm.from_axis_angle((0.6, -0.3, 0.74), 3.0)
    out = SlerpAttitudeController(on).update(qm.IDENTITY, (0.0, 0.0, 0.0), goal, 0.002)
    free = SlerpAttitudeController(off).update(qm.IDENTITY, (0.0, 0.0, 0.0), goal, 0.002)
    s = math.hypot(*out.rate_setpoint)
    assert s < math.hypot(*free.rate_setpoint)
    v = out.axis_body
    jv = (P.ixx * v[0], P.iyy * v[1], P.izz * v[2])
    g = (v[1] * jv[2] - v[2] * jv[1], v[2] * jv[0] - v[0] * jv[2], v[0] * jv[1] - v[1] * jv[0])
    # the gyroscopic torque at the capped rate, scaled to the whole budget: at the rotor limit
    k = s * s / 0.25
    assert not mixer.mix(hover, (0.999 * k * g[0], 0.999 * k * g[1], 0.999 * k * g[2])).saturated
    assert mixer.mix(hover, (1.01 * k * g[0], 1.01 * k * g[1], 1.01 * k * g[2])).saturated


def test_accel_capacity_matches_the_mixer_limit():
    mixer = Mixer(P)
    hover = hover_thrust_fraction(P)
    inertia = (P.ixx, P.iyy, P.izz)
    for axis in [(1, 0, 0), (0, 1, 0), (0, 0, 1), (0.6, 0.0, 0.8), (0.48, -0.6, 0.64)]:
        a = accel_capacity(P, axis)
        tx, ty, tz = (j * a * c for j, c in zip(inertia, axis, strict=True))
        assert not mixer.mix(hover, (0.999 * tx, 0.999 * ty, 0.999 * tz)).saturated
        assert mixer.mix(hover, (1.01 * tx, 1.01 * ty, 1.01 * tz)).saturated
    # the Iris: ~2.85 N*m of roll torque at hover collective, yaw much weaker
    assert P.ixx * accel_capacity(P, (1, 0, 0)) == pytest.approx(2.85, rel=0.02)
    assert accel_capacity(P, (0, 0, 1)) < 0.25 * accel_capacity(P, (1, 0, 0))


def test_bad_inputs_raise():
    ctl = SlerpAttitudeController(P)
    with pytest.raises(ValueError):
        ctl.update((0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), qm.IDENTITY, 0.002)
    with pytest.raises(ValueError):
        ctl.update(qm.IDENTITY, (0.0, 0.0, 0.0), (math.nan, 0.0, 0.0, 1.0), 0.002)
    with pytest.raises(ValueError):
        ctl.update(qm.IDENTITY, (0.0, 0.0, 0.0), qm.IDENTITY, -0.001)


# ------------------------------------------------------------------ closed loop


def _grid() -> tuple[list[qm.Quat], list[qm.Quat]]:
    rng = np.random.default_rng(20260213)

    def rand_q() -> qm.Quat:
        return qm.normalize(tuple(float(x) for x in rng.normal(size=4)))

    starts = [qm.IDENTITY, qm.from_euler(0.5, -0.3, 2.0)] + [rand_q() for _ in range(6)]
    goals = [
        (0.0, 1.0, 0.0, 0.0),  # exactly 180 deg roll from the identity start
        (0.0, 0.0, 0.0, 1.0),  # exactly 180 deg yaw
        qm.from_euler(0.0, 0.0, 179.0 * DEG),
        qm.from_euler(math.pi / 2, 0.0, 0.0),
    ] + [rand_q() for _ in range(4)]
    return starts, goals


def test_px4_style_grid_converges_without_unwinding():
    """8 x 8 start/goal attitudes, the state quaternion negated every other control step."""
    starts, goals = _grid()
    failures = []
    for q0 in starts:
        for qt in goals:
            tr = simulate(P, q0, qt, 1.8, negate_every_step=True)
            shortest = qm.angle_between(q0, qt)
            tail = tr.angle_to_target[-50:]
            if max(tail) > 1.0 * DEG:
                failures.append(("no convergence", q0, qt, max(tail)))
            if tr.path_length > shortest + 5.0 * DEG:
                failures.append(("unwound", q0, qt, tr.path_length - shortest))
    assert not failures, failures


def test_combined_tilt_and_yaw_step_follows_the_great_circle():
    qt = qm.mul(qm.from_axis_angle((0, 0, 1), 120 * DEG), qm.from_axis_angle((1, 0, 0), 60 * DEG))
    for q0 in (qm.IDENTITY, qm.from_euler(0.0, 0.0, -1.0)):
        target = qm.mul(qt, q0) if q0 != qm.IDENTITY else qt
        tr = simulate(P, q0, target, 1.5, negate_every_step=True)
        overshoot, deviation = step_metrics(tr, q0, target)
        assert deviation < 1.0 * DEG
        assert tr.angle_to_target[-1] < 0.1 * DEG
        assert overshoot < 0.02 * qm.angle_between(q0, target)


@pytest.mark.parametrize("rate_max_dps", [220.0, 720.0])
def test_large_steps_approach_the_time_optimal_bound(rate_max_dps):
    """Roll/pitch steps 30..180 deg: settling to 2 deg within 1.2x the bang-bang bound (full
    hover-collective torque about the axis, rate limit), overshoot < 2% of the step."""
    p = with_param(P, "ATT_RATE_MAX", rate_max_dps)
    ratios = []
    for axis in [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.6, 0.8, 0.0)]:
        for deg in (30.0, 90.0, 180.0):
            qt = qm.from_axis_angle(axis, deg * DEG)
            tr = simulate(p, qm.IDENTITY, qt, 1.2)
            bound = bang_bang_time(deg * DEG, accel_capacity(p, axis), p.rate_max)
            overshoot, deviation = step_metrics(tr, qm.IDENTITY, qt)
            ratios.append(tr.settling_time(2.0 * DEG) / bound)
            assert overshoot < 0.02 * deg * DEG
            assert deviation < 1.0 * DEG
    assert max(ratios) <= 1.2, ratios


def test_small_steps_do_not_overshoot():
    for deg in (1.0, 5.0, 15.0):
        qt = qm.from_axis_angle((0.3, -0.9, 0.3), deg * DEG)
        tr = simulate(P, qm.IDENTITY, qt, 0.6)
        overshoot, _ = step_metrics(tr, qm.IDENTITY, qt)
        assert overshoot < 0.02 * deg * DEG
        assert tr.angle_to_target[-1] < 0.03 * deg * DEG


def test_constant_disturbance_leaves_no_steady_error():
    disturbance = (0.3, -0.25, 0.1)  # N*m, body
    qt = qm.from_euler(0.3, -0.2, 1.0)
    with_i = simulate(P, qm.IDENTITY, qt, 4.0, disturbance=disturbance)
    without_i = simulate(with_param(P, "ATT_RATE_I", 0.0), qm.IDENTITY, qt, 4.0,
                         disturbance=disturbance)
    # a proportional law alone leaves an offset; the integral removes it
    assert without_i.angle_to_target[-1] > 0.3 * DEG
    assert max(with_i.angle_to_target[-100:]) < 0.01 * DEG


def test_integrator_is_clamped_and_frozen_while_saturated():
    p = with_param(P, "ATT_INT_LIM", 0.2)
    ctl = SlerpAttitudeController(p)
    # a disturbance larger than the integral limit: the integral saturates at the limit
    simulate(p, qm.IDENTITY, qm.IDENTITY, 2.0, disturbance=(0.5, 0.0, 0.0), controller=ctl)
    assert max(abs(c) for c in ctl.integral_torque) <= 0.2 + 1e-12
    assert ctl.integral_torque[0] == pytest.approx(-0.2)
    # frozen while the mixer reports saturation
    ctl.reset()
    # (a step small enough that the along-track demand is not clamped, which also freezes it)
    ctl.set_saturated(True)
    ctl.update(qm.IDENTITY, (0.0, 0.0, 0.0), qm.from_euler(0.003, 0.0, 0.0), 0.002)
    assert ctl.integral_torque == (0.0, 0.0, 0.0)
    ctl.set_saturated(False)
    ctl.update(qm.IDENTITY, (0.0, 0.0, 0.0), qm.from_euler(0.003, 0.0, 0.0), 0.002)
    assert ctl.integral_torque[0] > 0.0


def test_hot_path_output_is_a_normal_frozen_dataclass():
    import dataclasses

    out = SlerpAttitudeController(P).update(
        qm.IDENTITY, (0.1, 0.0, 0.0), qm.from_euler(0.2, 0.0, 0.0), 0.002
    )
    rebuilt = type(out)(**{f.name: getattr(out, f.name) for f in dataclasses.fields(out)})
    assert out == rebuilt and repr(out) == repr(rebuilt) and hash(out) == hash(rebuilt)
    with pytest.raises(dataclasses.FrozenInstanceError):
        out.torque = (0.0, 0.0, 0.0)  # type: ignore[misc]


@settings(max_examples=100, deadline=None)
@given(quats, rates, rates)
def test_torque_is_j_alpha_plus_gyroscopic_term(q, w, w_ff):
    """At the target, with the lag model and the integral off, the law is a pure rate loop:
    alpha = k_rate * (w_ff - w) and torque = J alpha + w x (J w), the setpoint w_ff held to
    ATT_RATE_MAX as a magnitude."""
    p = with_param(with_param(P, "ATT_LAG_COMP", 0.0), "ATT_RATE_I", 0.0)
    out = SlerpAttitudeController(p).update(q, w, q, 0.002, w_ff)
    j = np.diag([p.ixx, p.iyy, p.izz])
    wv = np.array(w)
    sp = np.array(w_ff)
    n = float(np.linalg.norm(sp))
    if n > p.rate_max:
        sp *= p.rate_max / n
    alpha = p.rate_gain * (sp - wv)
    expect = j @ alpha + np.cross(wv, j @ wv)
    assert out.torque == pytest.approx(tuple(expect), abs=1e-9)
    assert out.rate_setpoint == pytest.approx(tuple(sp), abs=1e-12)
