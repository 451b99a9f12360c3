"""Property tests for geometry.quaternion: algebra, the seed's kinematics, slerp, conversions."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geometry import quaternion as qm

settings.register_profile("fc", max_examples=150, deadline=None)
settings.load_profile("fc")

comp = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)


@st.composite
def unit_quats(draw: st.DrawFn) -> qm.Quat:
    q = draw(st.tuples(comp, comp, comp, comp).filter(lambda c: qm.norm(c) > 0.1))
    return qm.normalize(q)


vecs = st.tuples(
    st.floats(-20, 20, allow_nan=False), st.floats(-20, 20, allow_nan=False),
    st.floats(-20, 20, allow_nan=False),
)
unit_axes = st.tuples(comp, comp, comp).filter(lambda v: math.hypot(*v) > 0.1)


def close(a, b, tol=1e-9) -> bool:
    return all(abs(x - y) <= tol for x, y in zip(a, b, strict=True))


def close_sign(a, b, tol=1e-9) -> bool:
    """Equal as attitudes: a == b or a == -b."""
    return close(a, b, tol) or close(a, tuple(-x for x in b), tol)


@given(unit_quats(), unit_quats(), unit_quats())
def test_product_associative(a, b, c):
    assert close(qm.mul(qm.mul(a, b), c), qm.mul(a, qm.mul(b, c)), 1e-12)


@given(unit_quats(), unit_quats())
def test_product_of_units_is_unit_and_conj_inverts(a, b):
    assert abs(qm.norm(qm.mul(a, b)) - 1.0) < 1e-12
    assert close(qm.mul(a, qm.conj(a)), qm.IDENTITY, 1e-12)


@given(unit_quats(), vecs)
def test_rotate_is_sandwich_product_and_inverse_undoes(q, v):
    w, x, y, z = qm.mul(qm.mul(q, (0.0, *v)), qm.conj(q))
    assert abs(w) < 1e-9
    assert close(qm.rotate(q, v), (x, y, z), 1e-9)
    assert close(qm.rotate_inverse(q, qm.rotate(q, v)), v, 1e-9)


@given(unit_quats(), vecs)
def test_rate_equals_seed_star_formulas(q, w):
    q0, q1, q2, q3 = q
    wx, wy, wz = w
    # the seed's (star), written out independently
    star = (
        0.5 * (-q1 * wx - q2 * wy - q3 * wz),
        0.5 * (q0 * wx - q3 * wy + q2 * wz),
        0.5 * (q3 * wx + q0 * wy - q1 * wz),
        0.5 * (-q2 * wx + q1 * wy + q0 * wz),
    )
    assert close(qm.rate(q, w), star, 1e-12)
    assert close(qm.rate(q, w), tuple(0.5 * c for c in qm.mul(q, (0.0, *w))), 1e-12)
    # tangent to the unit sphere
    assert abs(qm.dot(qm.rate(q, w), q)) < 1e-12


@given(unit_quats(), vecs, st.floats(1e-4, 0.05))
def test_integrate_is_exact_for_constant_rate(q, w, dt):
    # exact: q(t+dt) = q * exp(0.5 (0, w) dt); compare against many small RK4 steps of rate()
    exact = qm.integrate(q, w, dt)
    n = 200
    h = dt / n
    p = q
    for _ in range(n):
        k1 = qm.rate(p, w)
        k2 = qm.rate(tuple(a + 0.5 * h * b for a, b in zip(p, k1, strict=True)), w)
        k3 = qm.rate(tuple(a + 0.5 * h * b for a, b in zip(p, k2, strict=True)), w)
        k4 = qm.rate(tuple(a + h * b for a, b in zip(p, k3, strict=True)), w)
        p = tuple(
            a + h / 6.0 * (b + 2 * c + 2 * d + e)
            for a, b, c, d, e in zip(p, k1, k2, k3, k4, strict=True)
        )
    assert close(exact, p, 1e-9)


@given(unit_quats(), unit_quats())
def test_difference_round_trip_and_shortest(a, b):
    d = qm.difference(a, b)
    assert d[0] >= 0.0
    assert close_sign(qm.mul(d, a), b, 1e-9)
    # independent of the sign of either input
    assert close(qm.difference(tuple(-x for x in a), b), d, 1e-12)
    assert close(qm.difference(a, tuple(-x for x in b)), d, 1e-12)
    v, theta = qm.axis_half_angle(d)
    assert 0.0 <= theta <= math.pi / 2 + 1e-12
    assert close(d, (math.cos(theta), *(math.sin(theta) * c for c in v)), 1e-9)
    assert abs(2 * theta - qm.angle_between(a, b)) < 1e-6


def test_difference_at_zero_and_exactly_180():
    a = qm.from_euler(0.3, -0.2, 1.0)
    v, theta = qm.axis_half_angle(qm.difference(a, a))
    assert theta == 0.0 and v == (0.0, 0.0, 0.0)
    for q_half_turn in [(0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0, -1.0), (0.0, 0.6, -0.8, 0.0)]:
        b = qm.mul(q_half_turn, a)
        for aa in (a, tuple(-x for x in a)):
            d = qm.difference(aa, b)
            v, theta = qm.axis_half_angle(d)
            assert abs(theta - math.pi / 2) < 1e-9
            assert abs(math.hypot(*v) - 1.0) < 1e-9
            assert close_sign(qm.mul(d, aa), b, 1e-9)
    # the 180-degree tie is broken by the attitude, not the sign it came with
    assert qm.canonical((0.0, 0.0, 0.0, -1.0)) == qm.canonical((-0.0, 0.0, 0.0, 1.0))


@given(unit_quats())
def test_canonical_is_a_function_of_the_attitude(q):
    assert qm.canonical(q) == qm.canonical(tuple(-x for x in q))
    assert qm.canonical(q)[0] >= 0.0


@given(unit_quats(), unit_quats(), st.floats(0.0, 1.0), st.floats(0.0, 1.0))
def test_slerp_endpoints_norm_and_constant_speed(a, b, h1, h2):
    assert close(qm.slerp(a, b, 0.0), a, 1e-12)
    assert close_sign(qm.slerp(a, b, 1.0), b, 1e-9)
    s1, s2 = qm.slerp(a, b, h1), qm.slerp(a, b, h2)
    assert abs(qm.norm(s1) - 1.0) < 1e-12
    total = qm.angle_between(a, b)
    # angle travelled is proportional to h (acos loses precision near 0: compare loosely)
    assert abs(qm.angle_between(s1, s2) - abs(h1 - h2) * total) < 1e-6
    assert abs(qm.angle_between(a, s1) - h1 * total) < 1e-6


@given(unit_quats(), unit_quats())
def test_slerp_direction_is_the_seed_tangent(a, b):
    d = qm.slerp_direction(a, b)
    if qm.angle_between(a, b) < 1e-3:
        return
    assert abs(qm.norm(d) - 1.0) < 1e-9
    assert abs(qm.dot(d, a)) < 1e-9
    # d/dh slerp at h = 0 is theta * q_step
    _v, theta = qm.axis_half_angle(qm.difference(a, b))
    h = 1e-6
    num = tuple((x - y) / h for x, y in zip(qm.slerp(a, b, h), a, strict=True))
    assert close(num, tuple(theta * c for c in d), 1e-5)


@given(unit_quats())
def test_matrix_round_trip_and_rotation(q):
    m = qm.to_matrix(q)
    assert close_sign(qm.from_matrix(m), q, 1e-9)
    v = (0.3, -1.2, 2.0)
    mv = tuple(sum(m[i][j] * v[j] for j in range(3)) for i in range(3))
    assert close(mv, qm.rotate(q, v), 1e-9)


@given(
    st.floats(-math.pi + 1e-6, math.pi - 1e-6),
    st.floats(-math.pi / 2 + 1e-3, math.pi / 2 - 1e-3),
    st.floats(-math.pi + 1e-6, math.pi - 1e-6),
)
def test_euler_round_trip(roll, pitch, yaw):
    q = qm.from_euler(roll, pitch, yaw)
    assert close(qm.to_euler(q), (roll, pitch, yaw), 1e-7)
    # ZYX intrinsic: yaw about z, then pitch about y, then roll about x
    z = qm.from_axis_angle((0, 0, 1), yaw)
    y = qm.from_axis_angle((0, 1, 0), pitch)
    x = qm.from_axis_angle((1, 0, 0), roll)
    assert close_sign(q, qm.mul(qm.mul(z, y), x), 1e-12)


def test_euler_at_gimbal_lock_is_the_same_attitude():
    for pitch in (math.pi / 2, -math.pi / 2):
        q = qm.from_euler(0.4, pitch, -0.7)
        assert qm.angle_between(qm.from_euler(*qm.to_euler(q)), q) < 1e-6


@given(unit_axes, st.floats(0.0, math.pi))
def test_axis_angle_and_rotation_vector_round_trip(axis, angle):
    q = qm.from_axis_angle(axis, angle)
    n = math.hypot(*axis)
    unit = tuple(c / n for c in axis)
    ax2, ang2 = qm.to_axis_angle(q)
    assert abs(ang2 - angle) < 1e-7
    if angle > 1e-6:
        assert close(ax2, unit, 1e-6)
    r = qm.to_rotation_vector(q)
    assert close(r, tuple(angle * c for c in unit), 1e-7)
    assert close_sign(qm.from_rotation_vector(r), q, 1e-9)


@pytest.mark.parametrize(
    "bad",
    [(0.0, 0.0, 0.0, 0.0), (math.nan, 0.0, 0.0, 1.0), (1.0, math.inf, 0.0, 0.0),
     (1e-300, 0.0, 0.0, 0.0), (1.0, 0.0, 0.0)],
)
def test_normalize_raises_on_zero_nan_inf(bad):
    with pytest.raises(ValueError):
        qm.normalize(bad)


def test_validate_unit_refuses_off_norm():
    with pytest.raises(ValueError, match="norm"):
        qm.validate_unit((2.0, 0.0, 0.0, 0.0))
    assert qm.validate_unit((1.001, 0.0, 0.0, 0.0)) == (1.0, 0.0, 0.0, 0.0)
