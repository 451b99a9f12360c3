"""Unit-quaternion algebra on plain tuples (no numpy on the hot path).

Conventions (see DESIGN.md): Hamilton product, scalar first ``(w, x, y, z)``; a quaternion
``q`` maps body-frame vectors to the world frame (``v_world = q * v_body * conj(q)``); the product
``a * b`` applies ``b`` first. Angles are radians. World frame NED, body frame FRD.

The difference quaternion of the seed notes is ``q_ab = q_b * conj(q_a)`` on the shortest path
(``w >= 0``), written ``q_ab = (cos theta_ab, sin theta_ab * v_ab)``: ``theta_ab`` is *half* the
rotation angle and ``v_ab`` the world-frame unit axis.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

Quat = tuple[float, float, float, float]
Vec3 = tuple[float, float, float]

IDENTITY: Quat = (1.0, 0.0, 0.0, 0.0)

_NORM_TOLERANCE = 1e-6


def mul(a: Sequence[float], b: Sequence[float]) -> Quat:
    """Hamilton product ``a * b`` (applies ``b`` first, then ``a``)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def conj(q: Sequence[float]) -> Quat:
    """Conjugate ``(w, -x, -y, -z)``; the inverse of a unit quaternion."""
    return (q[0], -q[1], -q[2], -q[3])


def dot(a: Sequence[float], b: Sequence[float]) -> float:
    """4-D Euclidean dot product."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]


def norm(q: Sequence[float]) -> float:
    """Euclidean norm of the 4-vector."""
    return math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])


def normalize(q: Sequence[float]) -> Quat:
    """Return ``q / |q|``.

    Raises:
        ValueError: if any component is NaN or infinite, or the norm is zero (or so small that
            the direction is meaningless).
    """
    if len(q) != 4:
        raise ValueError(f"a quaternion has 4 components, got {len(q)}")
    w, x, y, z = (float(c) for c in q)
    if not (math.isfinite(w) and math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise ValueError(f"quaternion has a non-finite component: {tuple(q)}")
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if n < 1e-12:
        raise ValueError(f"quaternion has zero norm: {tuple(q)}")
    return (w / n, x / n, y / n, z / n)


def validate_unit(q: Sequence[float], tolerance: float = 0.01) -> Quat:
    """Check that ``q`` is finite and within ``tolerance`` of unit norm; return it normalized.

    Raises:
        ValueError: naming what is wrong (non-finite, zero, or off unit norm by more than
            ``tolerance``).
    """
    if len(q) == 4:
        w, x, y, z = q
        n = math.sqrt(w * w + x * x + y * y + z * z)
        # NaN fails this comparison, inf lands far outside it
        if abs(n - 1.0) <= tolerance:
            return (w / n, x / n, y / n, z / n)
    normalize(q)  # raises the precise error for non-finite or zero input
    raise ValueError(f"quaternion norm {norm(q):.6g} is not within {tolerance} of 1")


def canonical(q: Sequence[float]) -> Quat:
    """The representative of ``{q, -q}`` with ``w >= 0`` (the same attitude).

    At ``w == 0`` (exactly 180 degrees) both signs have ``w >= 0``; the tie is broken so that
    the first non-zero vector component is positive, making ``canonical(q) == canonical(-q)``
    always (a function of the attitude, not of the sign it arrived with).
    """
    w = q[0]
    if w < 0.0 or (w == 0.0 and _vector_negative(q)):
        return (-w + 0.0, -q[1] + 0.0, -q[2] + 0.0, -q[3] + 0.0)
    return (w + 0.0, q[1] + 0.0, q[2] + 0.0, q[3] + 0.0)


def _vector_negative(q: Sequence[float]) -> bool:
    """True if the first non-zero of ``q[1:]`` is negative (tie-break at 180 degrees)."""
    for c in (q[1], q[2], q[3]):
        if c != 0.0:
            return c < 0.0
    return False


def rotate(q: Sequence[float], v: Sequence[float]) -> Vec3:
    """Rotate vector ``v`` by unit quaternion ``q``: ``q * (0, v) * conj(q)`` (body to world)."""
    w, x, y, z = q
    vx, vy, vz = v
    # t = 2 * cross(q_vec, v); v' = v + w * t + cross(q_vec, t)
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (
        vx + w * tx + (y * tz - z * ty),
        vy + w * ty + (z * tx - x * tz),
        vz + w * tz + (x * ty - y * tx),
    )


def rotate_inverse(q: Sequence[float], v: Sequence[float]) -> Vec3:
    """Rotate ``v`` by ``conj(q)`` (world to body for an attitude quaternion)."""
    return rotate(conj(q), v)


def from_axis_angle(axis: Sequence[float], angle: float) -> Quat:
    """Quaternion rotating by ``angle`` (rad) about ``axis`` (need not be unit).

    Raises:
        ValueError: if the axis is zero or non-finite while the angle is not zero.
    """
    ax, ay, az = (float(c) for c in axis)
    n = math.sqrt(ax * ax + ay * ay + az * az)
    if not math.isfinite(angle) or not math.isfinite(n):
        raise ValueError("axis-angle has a non-finite component")
    if n < 1e-15:
        if angle == 0.0:
            return IDENTITY
        raise ValueError("axis-angle has a zero axis")
    s = math.sin(0.5 * angle) / n
    return (math.cos(0.5 * angle), ax * s, ay * s, az * s)


def to_axis_angle(q: Sequence[float]) -> tuple[Vec3, float]:
    """Unit axis and angle in [0, pi] of the shortest rotation equal to ``q``.

    At zero rotation the axis is ``(1, 0, 0)`` by convention.
    """
    w, x, y, z = canonical(q)
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-15:
        return (1.0, 0.0, 0.0), 0.0
    angle = 2.0 * math.atan2(s, w)
    return (x / s, y / s, z / s), angle


def from_rotation_vector(r: Sequence[float]) -> Quat:
    """Exponential map: the quaternion of rotation vector ``r`` (axis * angle, rad)."""
    rx, ry, rz = r
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    half = 0.5 * angle
    # sin(half)/angle, with its series near zero so tiny rotations stay exact.
    k = 0.5 - angle * angle / 48.0 if angle < 1e-4 else math.sin(half) / angle
    return (math.cos(half), rx * k, ry * k, rz * k)


def to_rotation_vector(q: Sequence[float]) -> Vec3:
    """Logarithm map on the shortest path: axis * angle (rad), angle in [0, pi]."""
    w, x, y, z = canonical(q)
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-15:
        return (2.0 * x, 2.0 * y, 2.0 * z)
    k = 2.0 * math.atan2(s, w) / s
    return (x * k, y * k, z * k)


def from_euler(roll: float, pitch: float, yaw: float) -> Quat:
    """Quaternion from intrinsic ZYX Euler angles (yaw, then pitch, then roll), rad.

    For CLI and reports only; the control law never uses Euler angles.
    """
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def to_euler(q: Sequence[float]) -> Vec3:
    """ZYX Euler angles ``(roll, pitch, yaw)`` in rad of unit quaternion ``q``.

    Pitch is in [-pi/2, pi/2]; at gimbal lock roll is set to zero and yaw carries the rest.
    """
    w, x, y, z = q
    sinp = 2.0 * (w * y - z * x)
    if sinp >= 1.0 - 1e-12 or sinp <= -1.0 + 1e-12:
        pitch = math.copysign(0.5 * math.pi, sinp)
        yaw = -2.0 * math.atan2(x, w) if sinp > 0 else 2.0 * math.atan2(x, w)
        yaw = math.atan2(math.sin(yaw), math.cos(yaw))
        return 0.0, pitch, yaw
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(sinp)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def to_matrix(q: Sequence[float]) -> tuple[Vec3, Vec3, Vec3]:
    """Rotation matrix (rows) of unit quaternion ``q``: ``v_world = R @ v_body``."""
    w, x, y, z = q
    return (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def from_matrix(m: Sequence[Sequence[float]]) -> Quat:
    """Unit quaternion (``w >= 0``) of a proper rotation matrix (Shepperd's method).

    Raises:
        ValueError: if the matrix has a non-finite entry.
    """
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = m
    trace = m00 + m11 + m22
    if not math.isfinite(trace + m01 + m02 + m10 + m12 + m20 + m21):
        raise ValueError("rotation matrix has a non-finite entry")
    if trace > 0.0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = (0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s)
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        q = ((m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s)
    elif m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        q = ((m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        q = ((m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s)
    return canonical(normalize(q))


def difference(q_a: Sequence[float], q_b: Sequence[float]) -> Quat:
    """Difference quaternion ``q_ab = q_b * conj(q_a)`` on the shortest path (``w >= 0``).

    ``q_ab * q_a = +-q_b``: the world-frame rotation that carries attitude A to attitude B.
    """
    return canonical(mul(q_b, conj(q_a)))


def axis_half_angle(q_ab: Sequence[float]) -> tuple[Vec3, float]:
    """Split a shortest-path difference into ``(v_ab, theta_ab)``, ``q_ab = (cos t, sin t v)``.

    ``theta_ab`` is half the rotation angle, in [0, pi/2]. At zero rotation ``v_ab`` is
    ``(0, 0, 0)`` (no direction to travel). At exactly 180 degrees ``w = 0`` and the axis is
    still the (unit) vector part, so it is well defined.
    """
    w, x, y, z = canonical(q_ab)
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-15:
        return (0.0, 0.0, 0.0), 0.0
    return (x / s, y / s, z / s), math.atan2(s, w)


def angle_between(q_a: Sequence[float], q_b: Sequence[float]) -> float:
    """Rotation angle (rad, in [0, pi]) of the shortest rotation from A to B."""
    c = abs(dot(q_a, q_b))
    return 2.0 * math.acos(min(1.0, c))


def slerp(q_a: Sequence[float], q_b: Sequence[float], h: float) -> Quat:
    """Spherical linear interpolation on the shortest path: ``(q_b q_a*)^h q_a``.

    ``slerp(a, b, 0) = a``, ``slerp(a, b, 1) = +-b``, unit norm and constant angular speed in h.
    """
    v, theta = axis_half_angle(difference(q_a, q_b))
    ht = h * theta
    s = math.sin(ht)
    return mul((math.cos(ht), s * v[0], s * v[1], s * v[2]), q_a)


def slerp_direction(q_a: Sequence[float], q_b: Sequence[float]) -> Quat:
    """Unit tangent ``q_step = (0, v_ab) * q_a`` of the great circle from A toward B.

    Zero at zero rotation (no direction). It is orthogonal to ``q_a`` in R^4.
    """
    v, _theta = axis_half_angle(difference(q_a, q_b))
    return mul((0.0, v[0], v[1], v[2]), q_a)


def rate(q: Sequence[float], w_body: Sequence[float]) -> Quat:
    """Kinematics ``q_dot = 0.5 * q * (0, w_body)``, body rates in rad/s (the seed's (star))."""
    w, x, y, z = q
    p, r_, s = w_body
    return (
        0.5 * (-x * p - y * r_ - z * s),
        0.5 * (w * p - z * r_ + y * s),
        0.5 * (z * p + w * r_ - x * s),
        0.5 * (-y * p + x * r_ + w * s),
    )


def integrate(q: Sequence[float], w_body: Sequence[float], dt: float) -> Quat:
    """Exact attitude after ``dt`` seconds at constant body rate ``w_body`` (rad/s).

    ``q(t + dt) = q(t) * exp(0.5 * (0, w) * dt)``, renormalized against round-off.
    """
    step = from_rotation_vector((w_body[0] * dt, w_body[1] * dt, w_body[2] * dt))
    return normalize(mul(q, step))
