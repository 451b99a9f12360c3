"""Unit-quaternion algebra vectorised over many quaternions (numpy), for analysis and benchmarks.

The same conventions and formulas as :mod:`geometry.quaternion` (which works on plain tuples and is
what the control law uses): Hamilton product, scalar first ``(w, x, y, z)``, ``q`` maps body to
world, ``a * b`` applies ``b`` first, angles in radians. Every function takes arrays of shape
``(..., 4)`` (usually ``(N, 4)``, one quaternion per row) and broadcasts like numpy does, so a
single ``(4,)`` quaternion can be combined with a batch.

The difference ``q_ab = q_b * conj(q_a)`` and :func:`slerp` take the shortest path (``w >= 0``,
with the same tie-break at exactly 180 degrees as :func:`geometry.quaternion.canonical`).

scipy's :class:`scipy.spatial.transform.Rotation` stores quaternions scalar last
``(x, y, z, w)``; :func:`to_scipy_xyzw` and :func:`from_scipy_xyzw` are the one place where that
convention is converted.

Not for the flight controller's hot path: numpy's per-call overhead is far larger than the tuple
code for one quaternion.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

# the same threshold as geometry.quaternion.normalize (a smaller norm has no meaningful direction)
_MIN_NORM = 1e-12
# below this vector norm the difference is the identity (as geometry.quaternion.axis_half_angle)
_ZERO_AXIS = 1e-15
# rows per block in long batches: a block's temporaries stay in cache (and out of fresh mmaps)
_BLOCK = 16384


def _as_quat(q: npt.ArrayLike, name: str = "q") -> FloatArray:
    a = np.asarray(q, dtype=np.float64)
    if a.ndim == 0 or a.shape[-1] != 4:
        raise ValueError(f"{name} must have shape (..., 4), got {a.shape}")
    return a


def mul(a: npt.ArrayLike, b: npt.ArrayLike) -> FloatArray:
    """Hamilton product ``a * b`` row by row (applies ``b`` first, then ``a``).

    Raises:
        ValueError: if a last dimension is not 4 or the shapes do not broadcast.
    """
    qa, qb = _as_quat(a, "a"), _as_quat(b, "b")
    aw, ax, ay, az = qa[..., 0], qa[..., 1], qa[..., 2], qa[..., 3]
    bw, bx, by, bz = qb[..., 0], qb[..., 1], qb[..., 2], qb[..., 3]
    return np.stack(
        (
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ),
        axis=-1,
    )


def conj(q: npt.ArrayLike) -> FloatArray:
    """Conjugate ``(w, -x, -y, -z)`` of every row; the inverse of a unit quaternion."""
    a = _as_quat(q)
    out = -a
    out[..., 0] = a[..., 0]
    return out


def norm(q: npt.ArrayLike) -> FloatArray:
    """Euclidean norm of every row (shape ``q.shape[:-1]``)."""
    a = _as_quat(q)
    return np.sqrt(np.einsum("...i,...i->...", a, a))


def normalize(q: npt.ArrayLike) -> FloatArray:
    """Every row divided by its norm.

    Raises:
        ValueError: if a row has a NaN or infinite component, or a zero norm (below 1e-12);
            the message names the first offending rows.
    """
    a = _as_quat(q)
    finite = np.isfinite(a).all(axis=-1)
    if not finite.all():
        bad = np.argwhere(~np.atleast_1d(finite))[:5].tolist()
        raise ValueError(f"quaternion rows with a non-finite component: {bad}")
    n = norm(a)
    small = n < _MIN_NORM
    if small.any():
        bad = np.argwhere(np.atleast_1d(small))[:5].tolist()
        raise ValueError(f"quaternion rows with zero norm: {bad}")
    out: FloatArray = a / n[..., None]
    return out


def canonical(q: npt.ArrayLike) -> FloatArray:
    """The representative of ``{q, -q}`` with ``w >= 0`` for every row.

    At ``w == 0`` the first non-zero vector component is made positive, exactly as
    :func:`geometry.quaternion.canonical`, so ``canonical(q) == canonical(-q)``.
    """
    a = _as_quat(q)
    w, x, y, z = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    first = np.where(x != 0.0, x, np.where(y != 0.0, y, z))
    flip = (w < 0.0) | ((w == 0.0) & (first < 0.0))
    out: FloatArray = np.where(flip[..., None], -a, a) + 0.0  # + 0.0 turns -0.0 into 0.0
    return out


def difference(q_a: npt.ArrayLike, q_b: npt.ArrayLike) -> FloatArray:
    """Difference ``q_ab = q_b * conj(q_a)`` on the shortest path (``w >= 0``), row by row.

    ``q_ab * q_a = +-q_b``: the world-frame rotation that carries attitude A to attitude B.
    """
    return canonical(mul(q_b, conj(q_a)))


def axis_half_angle(q_ab: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Split shortest-path differences into unit world axes ``v`` (``(..., 3)``) and half
    angles ``theta`` in [0, pi/2] (``(...)``), ``q_ab = (cos theta, sin theta * v)``.

    At zero rotation ``v`` is ``(0, 0, 0)`` and ``theta`` is 0, as in :mod:`geometry.quaternion`.
    """
    c = canonical(q_ab)
    vec = c[..., 1:]
    s = np.sqrt(np.einsum("...i,...i->...", vec, vec))
    zero = s < _ZERO_AXIS
    safe = np.where(zero, 1.0, s)
    v = np.where(zero[..., None], 0.0, vec / safe[..., None])
    theta = np.where(zero, 0.0, np.arctan2(s, c[..., 0]))
    return v, theta


def slerp(q_a: npt.ArrayLike, q_b: npt.ArrayLike, h: npt.ArrayLike) -> FloatArray:
    """Spherical linear interpolation on the shortest path, ``(q_b q_a*)^h q_a``, row by row.

    ``h`` (dimensionless, usually in [0, 1]) is a scalar or one value per row. ``slerp(a, b, 0)
    = a``, ``slerp(a, b, 1) = +-b``; unit norm for unit inputs; constant angular speed in ``h``.
    Long ``(N, 4)`` batches are worked through in blocks of rows that stay in cache (the
    result is the same, row by row).
    """
    qa, qb_ = _as_quat(q_a, "q_a"), _as_quat(q_b, "q_b")
    hh = np.asarray(h, dtype=np.float64)
    shape = np.broadcast_shapes(qa.shape, qb_.shape, (*hh.shape, 4))
    if len(shape) != 2 or shape[0] <= _BLOCK:
        return _slerp(qa, qb_, hh)
    qa, qb_ = np.broadcast_to(qa, shape), np.broadcast_to(qb_, shape)
    hh = np.broadcast_to(hh, shape[:1])
    out = np.empty(shape)
    for i in range(0, shape[0], _BLOCK):
        j = i + _BLOCK
        out[i:j] = _slerp(qa[i:j], qb_[i:j], hh[i:j])
    return out


def _slerp(qa: FloatArray, qb_: FloatArray, h: FloatArray) -> FloatArray:
    v, theta = axis_half_angle(difference(qa, qb_))
    ht = h * theta
    s = np.sin(ht)
    step = np.concatenate((np.cos(ht)[..., None], s[..., None] * v), axis=-1)
    return mul(step, qa)


def to_scipy_xyzw(q: npt.ArrayLike) -> FloatArray:
    """Our scalar-first ``(w, x, y, z)`` rows as scipy's scalar-last ``(x, y, z, w)``.

    The one converter into scipy's convention: ``Rotation.from_quat(to_scipy_xyzw(q))``.
    """
    a = _as_quat(q)
    out: FloatArray = a[..., [1, 2, 3, 0]]
    return out


def from_scipy_xyzw(q_xyzw: npt.ArrayLike) -> FloatArray:
    """scipy's scalar-last ``(x, y, z, w)`` rows (``Rotation.as_quat()``) as ``(w, x, y, z)``."""
    a = _as_quat(q_xyzw, "q_xyzw")
    out: FloatArray = a[..., [3, 0, 1, 2]]
    return out
