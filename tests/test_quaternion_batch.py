"""geometry.quaternion_batch: row-by-row agreement with geometry.quaternion and scipy's Slerp."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation, Slerp

from geometry import quaternion as qm
from geometry import quaternion_batch as qb

# componentwise agreement with the tuple code: the same formulas, so only the last few ulps of
# numpy's vectorised sin/cos/atan2 against libm's may differ
ROW_TOL = 1e-14

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
quat4 = st.tuples(finite, finite, finite, finite).filter(lambda q: qm.norm(q) > 1e-3)
unit = quat4.map(qm.normalize)


def random_unit(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def rotation_distance(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Per-row distance between quaternions as rotations (``q`` and ``-q`` are the same)."""
    return np.minimum(np.abs(p - q).max(axis=-1), np.abs(p + q).max(axis=-1))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(quat4, quat4), min_size=1, max_size=8))
def test_mul_conj_normalize_match_tuple_code(pairs: list[tuple[qm.Quat, qm.Quat]]) -> None:
    a = np.array([p[0] for p in pairs])
    b = np.array([p[1] for p in pairs])
    m, c, n = qb.mul(a, b), qb.conj(a), qb.normalize(a)
    for i, (x, y) in enumerate(pairs):
        np.testing.assert_allclose(m[i], qm.mul(x, y), rtol=0, atol=ROW_TOL)
        np.testing.assert_array_equal(c[i], qm.conj(x))
        np.testing.assert_allclose(n[i], qm.normalize(x), rtol=0, atol=ROW_TOL)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(unit, unit, st.floats(0.0, 1.0)), min_size=1, max_size=8))
def test_difference_and_slerp_match_tuple_code(
    rows: list[tuple[qm.Quat, qm.Quat, float]],
) -> None:
    a = np.array([r[0] for r in rows])
    b = np.array([r[1] for r in rows])
    h = np.array([r[2] for r in rows])
    d, s = qb.difference(a, b), qb.slerp(a, b, h)
    for i, (x, y, hh) in enumerate(rows):
        np.testing.assert_allclose(d[i], qm.difference(x, y), rtol=0, atol=ROW_TOL)
        np.testing.assert_allclose(s[i], qm.slerp(x, y, hh), rtol=0, atol=ROW_TOL)
    assert (d[:, 0] >= 0.0).all()


def test_corner_cases_match_tuple_code() -> None:
    """Identity pair, exactly 180 degrees (w == 0 tie-break), q vs -q, and signed zeros."""
    yaw180 = qm.from_axis_angle((0.0, 0.0, 1.0), math.pi)
    cases = [
        (qm.IDENTITY, qm.IDENTITY),
        (qm.IDENTITY, (-1.0, 0.0, 0.0, 0.0)),
        (qm.IDENTITY, (0.0, 0.0, 0.0, 1.0)),
        (qm.IDENTITY, (0.0, 0.0, -1.0, 0.0)),
        (qm.IDENTITY, (0.0, -0.6, 0.0, 0.8)),
        (yaw180, qm.IDENTITY),
        (qm.from_euler(0.3, -0.2, 1.0), tuple(-c for c in qm.from_euler(0.3, -0.2, 1.0))),
    ]
    a = np.array([c[0] for c in cases])
    b = np.array([c[1] for c in cases])
    d = qb.difference(a, b)
    for h in (0.0, 0.25, 0.5, 1.0):
        s = qb.slerp(a, b, h)
        for i, (x, y) in enumerate(cases):
            np.testing.assert_allclose(s[i], qm.slerp(x, y, h), rtol=0, atol=ROW_TOL)
    for i, (x, y) in enumerate(cases):
        assert tuple(d[i]) == pytest.approx(qm.difference(x, y), abs=ROW_TOL)
        assert np.array_equal(qb.canonical(d[i]), qb.canonical(-d[i]))


def test_slerp_matches_scipy_as_rotations() -> None:
    """Random pairs: our slerp and scipy's Slerp agree to 1e-12 up to the sign of q.

    scipy's Slerp also takes the shortest path (it interpolates the rotation vector of
    ``r_a^-1 r_b``, whose angle is in [0, pi]); its quaternions' sign is its own, hence the
    comparison as rotations.
    """
    rng = np.random.default_rng(7)
    n = 2000
    a, b = random_unit(rng, n), random_unit(rng, n)
    h = rng.uniform(0.0, 1.0, n)
    ours = qb.slerp(a, b, h)
    theirs = np.empty_like(ours)
    for i in range(0, n, 97):  # one Slerp per pair (the plain use of the API) on a subset
        sl = Slerp([0.0, 1.0], Rotation.from_quat(qb.to_scipy_xyzw(np.stack((a[i], b[i])))))
        theirs[i] = qb.from_scipy_xyzw(sl([h[i]]).as_quat())[0]
        assert rotation_distance(ours[i], theirs[i]) < 1e-12
    # all pairs at once: keyframes a0, b0, a1, b1, ... at times 0, 1, 2, 3, ...
    keys = np.empty((2 * n, 4))
    keys[0::2], keys[1::2] = a, b
    # scipy sees h_i as (2 i + h_i) - 2 i, rounded near 2 i: give our slerp exactly that h
    t_eval = 2.0 * np.arange(n) + h
    h_seen = t_eval - 2.0 * np.arange(n)
    sl = Slerp(np.arange(2 * n, dtype=float), Rotation.from_quat(qb.to_scipy_xyzw(keys)))
    theirs = qb.from_scipy_xyzw(sl(t_eval).as_quat())
    assert rotation_distance(qb.slerp(a, b, h_seen), theirs).max() < 1e-12


def test_long_batches_equal_short_ones() -> None:
    """slerp works through long batches in blocks: the same values as row-wise calls."""
    rng = np.random.default_rng(13)
    n = 40_000
    a, b = random_unit(rng, n), random_unit(rng, n)
    h = rng.uniform(0.0, 1.0, n)
    whole = qb.slerp(a, b, h)
    for i in (0, 16383, 16384, 39999):
        np.testing.assert_array_equal(whole[i], qb.slerp(a[i], b[i], h[i]))
    np.testing.assert_array_equal(qb.slerp(a, b[0], 0.5)[20000], qb.slerp(a[20000], b[0], 0.5))


def test_slerp_endpoints_unit_norm_and_constant_speed() -> None:
    rng = np.random.default_rng(3)
    a, b = random_unit(rng, 500), random_unit(rng, 500)
    np.testing.assert_allclose(qb.slerp(a, b, 0.0), a, rtol=0, atol=1e-15)
    assert rotation_distance(qb.slerp(a, b, 1.0), b).max() < 1e-14
    for h in (0.1, 0.5, 0.9):
        np.testing.assert_allclose(qb.norm(qb.slerp(a, b, h)), 1.0, rtol=0, atol=1e-14)
    # shortest path: the angle travelled is h times the (<= pi) angle between A and B
    total = 2.0 * np.arccos(np.minimum(1.0, np.abs(np.einsum("ij,ij->i", a, b))))
    part = qb.slerp(a, b, 0.3)
    moved = 2.0 * np.arccos(np.minimum(1.0, np.abs(np.einsum("ij,ij->i", a, part))))
    np.testing.assert_allclose(moved, 0.3 * total, rtol=0, atol=1e-7)
    assert (total <= math.pi + 1e-12).all()


def test_broadcasting_single_against_batch() -> None:
    rng = np.random.default_rng(5)
    a = random_unit(rng, 10)
    q = qm.from_euler(0.1, 0.2, 0.3)
    np.testing.assert_allclose(qb.mul(q, a), [qm.mul(q, tuple(r)) for r in a], atol=ROW_TOL)
    np.testing.assert_allclose(qb.slerp(q, a, 0.5), [qm.slerp(q, tuple(r), 0.5) for r in a],
                               atol=ROW_TOL)


def test_normalize_rejects_zero_and_nan_rows() -> None:
    good = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 2.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="zero norm"):
        qb.normalize(np.vstack((good, np.zeros(4))))
    with pytest.raises(ValueError, match="non-finite"):
        qb.normalize(np.vstack((good, [np.nan, 0.0, 0.0, 1.0])))
    with pytest.raises(ValueError, match="non-finite"):
        qb.normalize([np.inf, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="shape"):
        qb.normalize(np.ones((3, 3)))


def test_scipy_converter_round_trip_and_meaning() -> None:
    rng = np.random.default_rng(11)
    q = random_unit(rng, 100)
    np.testing.assert_array_equal(qb.from_scipy_xyzw(qb.to_scipy_xyzw(q)), q)
    # the same rotation: scipy's matrix equals ours (v_world = R v_body)
    mats = Rotation.from_quat(qb.to_scipy_xyzw(q)).as_matrix()
    for i in range(0, 100, 10):
        np.testing.assert_allclose(mats[i], qm.to_matrix(tuple(q[i])), atol=1e-14)
