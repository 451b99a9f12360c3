"""PX4 v1.16.1's ``AttitudeControl`` (``src/modules/mc_att_control/AttitudeControl/``), pure:
the body-rate setpoint from the attitude error, tilt prioritized over yaw.

``qd_red = Quat(e_z, e_z_d) * q`` is the reduced target (the current attitude tilted so its body
z axis meets the target's, yaw unchanged); the yaw left over, ``q_mix = qd_red^-1 qd``, is mixed
back in scaled by ``MC_YAW_WEIGHT``: ``qd' = qd_red * (cos(w acos(q_mix.w)), 0, 0,
sin(w asin(q_mix.z)))``. The error ``qe = q^-1 qd'`` gives ``e = 2 * canonical(qe).xyz`` and
``w_sp = K .* e`` with ``K = (MC_ROLL_P, MC_PITCH_P, MC_YAW_P / MC_YAW_WEIGHT)`` (PX4 divides
the yaw gain by the weight to compensate it); the yaw-rate feed-forward (a rate about the world
z axis, PX4's ``yawspeed_setpoint``) is added in the body frame; each axis is clamped to
``MC_ROLLRATE_MAX``/``MC_PITCHRATE_MAX``/``MC_YAWRATE_MAX``.

Frames: quaternions body->world (NED/FRD), rates body FRD; SI units.
"""

from __future__ import annotations

import math

from fc.control.slerp import AttitudeOutput
from fc.params.table import AttitudeParams
from geometry import quaternion as qm
from geometry.quaternion import Quat, Vec3, canonical

__all__ = ["AttitudeControl", "attitude_diagnostics"]

_ZERO3: Vec3 = (0.0, 0.0, 0.0)


def _dcm_z(q: Quat) -> Vec3:
    """Third column of R(q): the body z axis in the world frame."""
    w, x, y, z = q
    return (2.0 * (x * z + w * y), 2.0 * (y * z - w * x), w * w - x * x - y * y + z * z)


def _quat_between(src: Vec3, dst: Vec3, eps: float = 1e-5) -> Quat:
    """PX4 matrix::Quaternion(src, dst): shortest rotation taking ``src`` to ``dst``."""
    cx = src[1] * dst[2] - src[2] * dst[1]
    cy = src[2] * dst[0] - src[0] * dst[2]
    cz = src[0] * dst[1] - src[1] * dst[0]
    d = src[0] * dst[0] + src[1] * dst[1] + src[2] * dst[2]
    if math.sqrt(cx * cx + cy * cy + cz * cz) < eps and d < 0.0:
        # opposite vectors: rotate by 180 deg about an axis orthogonal to src
        a = (abs(src[0]), abs(src[1]), abs(src[2]))
        if a[0] < a[1]:
            o = (1.0, 0.0, 0.0) if a[0] < a[2] else (0.0, 0.0, 1.0)
        else:
            o = (0.0, 1.0, 0.0) if a[1] < a[2] else (0.0, 0.0, 1.0)
        cx = src[1] * o[2] - src[2] * o[1]
        cy = src[2] * o[0] - src[0] * o[2]
        cz = src[0] * o[1] - src[1] * o[0]
        w = 0.0
    else:
        n2 = (src[0] ** 2 + src[1] ** 2 + src[2] ** 2) * (dst[0] ** 2 + dst[1] ** 2 + dst[2] ** 2)
        w = d + math.sqrt(n2)
    n = math.sqrt(w * w + cx * cx + cy * cy + cz * cz)
    return (w / n, cx / n, cy / n, cz / n)


class AttitudeControl:
    """PX4's ``AttitudeControl``: gains and limits from ``params``; :meth:`update` is pure."""

    def __init__(self, params: AttitudeParams) -> None:
        p = params
        yaw_w = min(max(p.px4_yaw_weight, 0.0), 1.0)
        yaw_p = p.px4_yaw_p / yaw_w if yaw_w > 1e-4 else p.px4_yaw_p
        self.yaw_weight = yaw_w
        self.gain = (p.px4_roll_p, p.px4_pitch_p, yaw_p)
        self.rate_limit = (
            math.radians(p.px4_rollrate_max_dps),
            math.radians(p.px4_pitchrate_max_dps),
            math.radians(p.px4_yawrate_max_dps),
        )

    def update(self, q: Quat, q_target: Quat, yawspeed_sp: float = math.nan) -> Vec3:
        """Body-rate setpoint (rad/s) for unit ``q`` and ``q_target`` (body->world);
        ``yawspeed_sp`` rad/s about the world z axis (NaN: none, PX4's default)."""
        qd = q_target
        e_z = _dcm_z(q)
        e_z_d = _dcm_z(qd)
        qd_red = _quat_between(e_z, e_z_d)
        if abs(qd_red[1]) > 1.0 - 1e-5 or abs(qd_red[2]) > 1.0 - 1e-5:
            # thrust axes exactly opposite: full attitude control already gives the right yaw
            qd_red = qd
        else:
            qd_red = qm.mul(qd_red, q)
        inv_red = (qd_red[0], -qd_red[1], -qd_red[2], -qd_red[3])
        q_mix = canonical(qm.mul(inv_red, qd))
        mw = min(max(q_mix[0], -1.0), 1.0)
        mz = min(max(q_mix[3], -1.0), 1.0)
        yw = self.yaw_weight
        qd = qm.mul(qd_red, (math.cos(yw * math.acos(mw)), 0.0, 0.0, math.sin(yw * math.asin(mz))))
        qe = canonical(qm.mul((q[0], -q[1], -q[2], -q[3]), qd))
        k = self.gain
        r = [2.0 * qe[1] * k[0], 2.0 * qe[2] * k[1], 2.0 * qe[3] * k[2]]
        if math.isfinite(yawspeed_sp):
            # world z seen in the body frame: third column of R(q)^T = third row of R(q)
            w, x, y, z = q
            zb = (2.0 * (x * z - w * y), 2.0 * (y * z + w * x), w * w - x * x - y * y + z * z)
            for i in range(3):
                r[i] += zb[i] * yawspeed_sp
        lim = self.rate_limit
        return (min(max(r[0], -lim[0]), lim[0]), min(max(r[1], -lim[1]), lim[1]),
                min(max(r[2], -lim[2]), lim[2]))


def attitude_diagnostics(q: Quat, w: Vec3, qt: Quat, torque: Vec3, w_sp: Vec3) -> AttitudeOutput:
    """The SLERP law's diagnostic fields for this step (difference, eigen-axis, the seed's
    split of ``q_dot``), computed the same way, so logs of both controllers compare."""
    qw, qx, qy, qz = q
    d = canonical(qm.mul(qt, (qw, -qx, -qy, -qz)))
    s = math.sqrt(d[1] * d[1] + d[2] * d[2] + d[3] * d[3])
    if s > 1e-15:
        phi = 2.0 * math.atan2(s, d[0])
        v = (d[1] / s, d[2] / s, d[3] / s)
        vb4 = qm.mul(qm.mul((qw, -qx, -qy, -qz), (0.0, *v)), q)
        b = (vb4[1], vb4[2], vb4[3])
    else:
        phi = 0.0
        v = b = _ZERO3
    wx, wy, wz = w
    qd = (
        0.5 * (-qx * wx - qy * wy - qz * wz),
        0.5 * (qw * wx - qz * wy + qy * wz),
        0.5 * (qz * wx + qw * wy - qx * wz),
        0.5 * (-qy * wx + qx * wy + qw * wz),
    )
    qs = qm.mul(q, (0.0, *b))
    k = sum(a * c for a, c in zip(qd, qs, strict=True))
    qpar = (k * qs[0], k * qs[1], k * qs[2], k * qs[3])
    qperp = (qd[0] - qpar[0], qd[1] - qpar[1], qd[2] - qpar[2], qd[3] - qpar[3])
    return AttitudeOutput(torque, phi, v, b, qd, qpar, qperp, w_sp)
