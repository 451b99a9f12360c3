"""The SLERP law and the quad-X mixer for N vehicles at once (numpy, one column per vehicle).

The same rules as :class:`fc.control.slerp.SlerpAttitudeController` and
:class:`fc.control.mixer.Mixer` (read their docstrings for the why), written as named stages
over rows of N values instead of one 200-line method over floats. Each stage is one idea:

==========================  ==================================================================
:func:`lag_prediction`      the rotor-lag model: the torque the rotors deliver now (a first-
                            order lag of what was asked) and the rate it carries the body to,
                            ``w_p = w + T (tau_est - w x J w) / J``
:func:`attitude_error`      ``q_ab = q_B * conj(q_A)`` on the shortest path: the remaining
                            angle ``phi`` and the eigen-axis in the world and in the body
:func:`accel_capacity`      the largest angular acceleration about a body axis with the
                            collective at hover (rotor headroom over the mixer's columns)
:meth:`VectorSlerp._learn`  torque effectiveness: measured over modelled acceleration, a
                            least-squares ratio with a 1 s memory, clamped to ``[min, 1]``,
                            fitted jointly with the rotor lag (the two stages below)
:func:`lag_candidates`      the slower candidate rotor-lag models (1.5x and 2x the mean rotor
                            lag; the nominal one is the physical lag model) and their means
                            over the interval
:func:`lag_fit`             one least-squares effectiveness per lag model; the model whose fit
                            leaves the least residual wins and scales the lag horizon
:func:`braking_curve`       the along-track speed profile ``min(rate_max, sqrt(2 a (phi_p -
                            phi_lin/2)))``, linear near the target, on the predicted angle
:meth:`VectorSlerp._gyro`   the gyroscopic rate cap ``sqrt(f * eff * t(b))`` (memo per axis)
:func:`rate_entry`          entry to the rate limit: steer on the rate left after reversing
                            the torque, not after letting it fade
:func:`rate_loop`           the along-track loop (feedback + the curve's deceleration, clamped
                            to ``+-a_max``) and the across-track loop (off-axis rate to zero)
:meth:`VectorSlerp._integrate`  the integral with its anti-windup rules
:class:`VectorMixer`        collective + torque to motor commands, prioritized desaturation
==========================  ==================================================================

Exactness: every stage is elementwise IEEE arithmetic in the scalar code's order (no BLAS, no
reduction across vehicles), so a vehicle's result depends only on its own inputs, whatever N
or chunk it is computed in, bit for bit. The only library functions whose last bit could
depend on the CPU are ``arctan2`` (the remaining angle) and ``log1p`` (the rate entry);
everything else is ``+ - * /`` and ``sqrt``. The constants of each parameter set are taken
from the scalar controller and mixer themselves (one derivation of each), so the two agree to
rounding (tests: attitudes within 1e-9 rad, settling times within 1 ms, over sampled runs).

Feed-forward: campaigns fly steps to a fixed target, so these roads take no feed-forward
rate. The scalar law's moving target (a streamed setpoint carried forward by its rate, its
acceleration feed-forward, the angle prediction and the brake relative to the target's rate,
the setpoint's magnitude clamp) is not implemented here: :meth:`VectorSlerp.update` refuses a
non-zero ``w_ff`` with a clear error rather than fly a different law.

Rotor-lag learning: as the scalar law's ``learn_lag`` (on by default; ``learn_lag=False``, per
vehicle or for all, keeps the nominal lag model, as the flight core does under link-delay
compensation).

Layout: quaternions ``(4, N)`` (w, x, y, z; body->world), rates and torques ``(3, N)`` body
FRD, SI units. Pure: no clock, socket or I/O.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fc.control.mixer import FEASIBLE_TOL_N, Mixer
from fc.control.slerp import SlerpAttitudeController
from fc.params.table import AttitudeParams

__all__ = [
    "VectorMixer",
    "VectorSlerp",
    "accel_capacity",
    "attitude_error",
    "braking_curve",
    "lag_candidates",
    "lag_fit",
    "lag_prediction",
    "rate_entry",
    "rate_loop",
]

F64 = NDArray[np.float64]
B = NDArray[np.bool_]
Rows = tuple[F64, F64, F64]
_INF = math.inf
_LAG_SCALES = (1.0, 1.5, 2.0)  # as fc.control.slerp: candidate multiples of the nominal lag


def _table(params: Sequence[AttitudeParams]) -> tuple[list[AttitudeParams], NDArray[np.intp]]:
    """The distinct parameter sets and, per vehicle, the index of its set."""
    uniq: list[AttitudeParams] = []
    where: dict[AttitudeParams, int] = {}
    by_id: dict[int, int] = {}  # a campaign's vehicles share a few objects: hash each once
    idx = np.empty(len(params), dtype=np.intp)
    for i, p in enumerate(params):
        k = by_id.get(id(p))
        if k is None:
            k = where.get(p)
            if k is None:
                k = where[p] = len(uniq)
                uniq.append(p)
            by_id[id(p)] = k
        idx[i] = k
    return uniq, idx


def _col(values: Sequence[float], idx: NDArray[np.intp]) -> F64:
    """One per-vehicle constant row from its value per parameter set."""
    return np.ascontiguousarray(np.asarray(values, dtype=np.float64)[idx])


def _rows4(values: Sequence[Sequence[float]], idx: NDArray[np.intp]) -> F64:
    """``(4, N)`` per-rotor constants from one 4-tuple per parameter set."""
    return np.ascontiguousarray(np.asarray(values, dtype=np.float64)[idx].T)


# ------------------------------------------------------------------------------- stages


def lag_prediction(
    w: Rows, j: Rows, lag: F64, te: Rows, tc: Rows, dt: float
) -> tuple[Rows, Rows, Rows]:
    """The rotor-lag model, one control interval.

    ``w`` measured body rates (rad/s), ``j`` the inertia estimate's diagonal (kg m^2), ``lag``
    the model's time constant (s; 0 = off), ``te`` the modelled delivered torque (N m, advanced
    here toward ``tc``, the last demand without the integral). Returns ``(w_p, g, te_new)``:
    the predicted rate ``w + lag (te - g) / J`` (``w`` where ``lag`` is 0), the gyroscopic
    torque ``g = w x (J w)`` and the new model state.
    """
    wx, wy, wz = w
    jx, jy, jz = j
    hx, hy, hz = jx * wx, jy * wy, jz * wz
    g = (wy * hz - wz * hy, wz * hx - wx * hz, wx * hy - wy * hx)
    f = dt / (lag + dt)
    te_new = (te[0] + f * (tc[0] - te[0]), te[1] + f * (tc[1] - te[1]),
              te[2] + f * (tc[2] - te[2]))
    on = lag > 0.0
    p = (
        np.where(on, wx + lag * (te_new[0] - g[0]) / jx, wx),
        np.where(on, wy + lag * (te_new[1] - g[1]) / jy, wy),
        np.where(on, wz + lag * (te_new[2] - g[2]) / jz, wz),
    )
    keep = (np.where(on, te_new[0], te[0]), np.where(on, te_new[1], te[1]),
            np.where(on, te_new[2], te[2]))
    return p, g, keep


def attitude_error(q: F64, q_target: F64) -> tuple[F64, Rows, Rows, B]:
    """The difference ``q_ab = q_B * conj(q_A)`` on the shortest path.

    ``q`` ``(4, N)`` the attitude (normalized here), ``q_target`` ``(4, N)`` or ``(4, 1)`` (its
    scale cancels). Returns ``(phi, v, b, valid)``: the remaining angle ``2 theta_ab`` (rad,
    [0, pi]), the eigen-axis in the world ``v`` and in the body ``b = conj(q) v q``, and where
    there is an axis at all (elsewhere ``phi``, ``v`` and ``b`` are 0). At exactly 180 degrees
    the sign tie is broken as :func:`geometry.quaternion.canonical` does.

    Raises:
        ValueError: if a quaternion is zero or not finite (naming the first vehicle).
    """
    qw, qx, qy, qz = q[0], q[1], q[2], q[3]
    n = np.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    bad = ~((n > 1e-12) & (n < _INF))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"attitude quaternion of vehicle {i} is zero or not finite: {q[:, i]}")
    qw, qx, qy, qz = qw / n, qx / n, qy / n, qz / n
    tw, tx, ty, tz = q_target[0], q_target[1], q_target[2], q_target[3]
    tn = tw * tw + tx * tx + ty * ty + tz * tz
    bad = ~((tn > 1e-24) & (tn < _INF))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"target quaternion of vehicle {i} is zero or not finite")
    dw = tw * qw + tx * qx + ty * qy + tz * qz
    dx = -tw * qx + tx * qw - ty * qz + tz * qy
    dy = -tw * qy + tx * qz + ty * qw - tz * qx
    dz = -tw * qz - tx * qy + ty * qx + tz * qw
    # canonical() where dw <= 0: negate when w < 0 or (w == 0 and the first non-zero vector
    # component is negative); "+ 0.0" turns -0.0 into 0.0 as the scalar code does
    first = np.where(dx != 0.0, dx, np.where(dy != 0.0, dy, dz))
    neg = (dw < 0.0) | ((dw == 0.0) & (first < 0.0))
    canon = dw <= 0.0
    sg = np.where(neg, -1.0, 1.0)
    dw = np.where(canon, sg * dw + 0.0, dw)
    dx = np.where(canon, sg * dx + 0.0, dx)
    dy = np.where(canon, sg * dy + 0.0, dy)
    dz = np.where(canon, sg * dz + 0.0, dz)
    s = np.sqrt(dx * dx + dy * dy + dz * dz)
    valid = s > 1e-15 * (s + np.abs(dw))
    with np.errstate(divide="ignore", invalid="ignore"):
        phi = np.where(valid, 2.0 * np.arctan2(s, dw), 0.0)
        vx = np.where(valid, dx / s, 0.0)
        vy = np.where(valid, dy / s, 0.0)
        vz = np.where(valid, dz / s, 0.0)
    t_x = 2.0 * (-qy * vz + qz * vy)
    t_y = 2.0 * (-qz * vx + qx * vz)
    t_z = 2.0 * (-qx * vy + qy * vx)
    bx = vx + qw * t_x + (-qy * t_z + qz * t_y)
    by = vy + qw * t_y + (-qz * t_x + qx * t_z)
    bz = vz + qw * t_z + (-qx * t_y + qy * t_x)
    return phi, (vx, vy, vz), (bx, by, bz), valid


def accel_capacity(cap: tuple[F64, F64, F64, F64, F64], d: Rows) -> F64:
    """The largest scale ``a`` with ``a * d`` (a body angular acceleration direction) within
    every rotor's headroom at hover: ``min_i up_i / c_i`` (``c_i > 0``) or ``-dn_i / c_i``
    (``c_i < 0``), ``c_i = A_i . (J d)``; ``inf`` where no rotor is involved. ``cap`` is the
    ``(4, N)`` rows ``(ax, ay, az, up, dn)`` of the scalar law's ``_Capacity``."""
    ax, ay, az, up, dn = cap
    dx, dy, dz = d
    a = np.full(dx.shape, _INF)
    with np.errstate(divide="ignore", invalid="ignore"):
        for i in range(4):
            c = ax[i] * dx + ay[i] * dy + az[i] * dz
            s = np.where(c > 1e-15, up[i] / c, np.where(c < -1e-15, -dn[i] / c, _INF))
            a = np.where(s < a, s, a)
    return a


def braking_curve(
    phi: F64, w_along: F64, a: F64, k_ang: F64, phi_lead: F64
) -> tuple[F64, F64]:
    """The along-track speed profile before the rate limit, rad/s, and its slope
    ``d w_sp / d phi`` (1/s).

    ``phi`` remaining angle (rad), ``w_along`` the measured rate about the body step axis
    (rad/s), ``a`` the planned acceleration (``margin * effectiveness * a_max``, rad/s^2),
    ``k_ang`` the linear gain near the target (1/s), ``phi_lead`` the prediction horizon (s):
    the curve is evaluated at ``phi_p = phi - phi_lead * w_along``, linear (``k_ang phi_p``)
    below ``phi_lin = a / k_ang^2`` and ``sqrt(2 a (phi_p - phi_lin / 2))`` above.
    """
    phi_lin = a / (k_ang * k_ang)
    phi_p = phi - phi_lead * w_along
    lin = phi_p <= phi_lin
    with np.errstate(divide="ignore", invalid="ignore"):
        root = np.sqrt(2.0 * a * (phi_p - 0.5 * phi_lin))
        w_sp = np.where(lin, k_ang * phi_p, root)
        slope = np.where(lin, k_ang, a / root)
    return w_sp, slope


def rate_entry(
    a_par: F64, target_along: F64, w_c: F64, slope: F64, w_par: F64, w_meas_along: F64,
    ta_net_along: F64, a_full: F64, lag: F64, p: _LawConsts,
) -> F64:
    """Entry to the rate limit (``ATT_RATE_ENTRY``): where the curve is clamped at the limit
    with room above the passive prediction (``w_c >= w_par + lag a_max / 2``) and the modelled
    along-track acceleration ``x a_max`` is positive (``ta_net_along`` is ``x a_max``, the
    lag model's torque net of the gyroscopic term over the inertia, along the axis), the
    along-track demand becomes ``k_rate (w_sp + ff - w - tau a_max ln(1 + k x) / k)``
    (``target_along = w_sp + ff . b``); elsewhere ``a_par`` is kept. ``lag`` is the lag
    horizon at the start of the step (s; the learned one, as the scalar law reads it)."""
    ke = p.entry_k
    cond = (ke > 0.0) & (slope == 0.0) & (w_par > 0.0) & (w_c >= w_par + 0.5 * lag * a_full)
    if not cond.any():
        return a_par
    with np.errstate(divide="ignore", invalid="ignore"):
        x = ta_net_along / a_full
        cond &= x > 0.0
        alt = p.k_rate * (
            target_along - w_meas_along - p.tau_phys * a_full * np.log1p(ke * x) / ke
        )
    return np.where(cond, alt, a_par)


def lag_candidates(lm: tuple[F64, ...], tc: Rows, tau_phys: F64, dt: float
                   ) -> tuple[tuple[F64, ...], tuple[Rows, Rows]]:
    """The slower candidate rotor-lag models, one control interval.

    ``lm`` the six rows ``(x, y, z)`` of the 1.5x model then the 2x model (N m; first-order
    lags of ``tc``, the demands without the integral, at 1.5 and 2 times ``tau_phys``, the
    mean rotor lag in s). Returns the advanced rows and, per model, the interval's mean torque
    ``l + f/2 (tc - l)`` (the mean of its two ends; N m).
    """
    out: list[F64] = []
    means: list[Rows] = []
    for m in (1, 2):
        t = _LAG_SCALES[m] * tau_phys
        f = np.where(t > 0.0, dt / (t + dt), 1.0)
        h = 0.5 * f
        o = 3 * (m - 1)
        l0, l1, l2 = lm[o], lm[o + 1], lm[o + 2]
        out += [l0 + f * (tc[0] - l0), l1 + f * (tc[1] - l1), l2 + f * (tc[2] - l2)]
        means.append((l0 + h * (tc[0] - l0), l1 + h * (tc[1] - l1), l2 + h * (tc[2] - l2)))
    return tuple(out), (means[0], means[1])


def lag_fit(
    am: Rows, models: tuple[Rows, Rows, Rows], smp: Rows, spp: Rows, smm: F64, lam: float,
    learn_lag: B,
) -> tuple[Rows, Rows, F64, F64, NDArray[np.intp]]:
    """Effectiveness and rotor lag fitted together, one sample.

    ``am`` the measured angular acceleration (rad/s^2), ``models`` the modelled one under the
    nominal, 1.5x and 2x lag models (rad/s^2), ``smp``/``spp`` their running sums ``sum am .
    ap`` and ``sum ap . ap`` (one row per model), ``smm`` ``sum am . am``, ``lam`` the
    forgetting factor. Each model's least-squares ratio is ``smp / spp`` with the residual
    ``smm - smp^2 / spp``; where ``learn_lag``, the least residual wins (ties: the faster
    model); elsewhere only the nominal model's sums move and it is kept. Returns the new
    ``(smp, spp, smm)``, the winner's ratio (unclamped) and the winner's index into
    ``(1, 1.5, 2)``.
    """
    amx, amy, amz = am
    nsmp: list[F64] = []
    nspp: list[F64] = []
    for k, (qx, qy, qz) in enumerate(models):
        nsmp.append(lam * smp[k] + amx * qx + amy * qy + amz * qz)
        nspp.append(lam * spp[k] + qx * qx + qy * qy + qz * qz)
    nsmm = lam * smm + amx * amx + amy * amy + amz * amz
    k_best = np.zeros(smm.shape, dtype=np.intp)
    with np.errstate(divide="ignore", invalid="ignore"):
        best = nsmm - nsmp[0] * nsmp[0] / nspp[0]
        for k in (1, 2):
            res = nsmm - nsmp[k] * nsmp[k] / nspp[k]
            win = learn_lag & (res < best)
            best = np.where(win, res, best)
            k_best = np.where(win, k, k_best)
        e = np.where(k_best == 2, nsmp[2] / nspp[2],
                     np.where(k_best == 1, nsmp[1] / nspp[1], nsmp[0] / nspp[0]))
    keep = ~learn_lag
    out_smp = (nsmp[0], np.where(keep, smp[1], nsmp[1]), np.where(keep, smp[2], nsmp[2]))
    out_spp = (nspp[0], np.where(keep, spp[1], nspp[1]), np.where(keep, spp[2], nspp[2]))
    return out_smp, out_spp, np.where(keep, smm, nsmm), e, k_best


def rate_loop(
    w_sp: F64, slope: F64, b: Rows, w_p: Rows, w_ff: Rows, k_rate: F64
) -> tuple[Rows, F64, F64, F64]:
    """The rate setpoint ``s = w_sp b + w_ff`` and the loop's demand before the clamp:
    returns ``(e, e_par, a_par, w_par)`` with ``e = s - w_p`` (rad/s), its along-track part,
    the along-track acceleration ``k_rate e_par - slope max(w_par, 0)`` (rad/s^2: feedback and
    the curve's own deceleration) and ``w_par = w_p . b``."""
    bx, by, bz = b
    px, py, pz = w_p
    w_par = px * bx + py * by + pz * bz
    sx, sy, sz = w_sp * bx + w_ff[0], w_sp * by + w_ff[1], w_sp * bz + w_ff[2]
    e = (sx - px, sy - py, sz - pz)
    e_par = e[0] * bx + e[1] * by + e[2] * bz
    a_par = k_rate * e_par - slope * np.where(w_par > 0.0, w_par, 0.0)
    return e, e_par, a_par, w_par


# ------------------------------------------------------------------------------- the law


@dataclass(frozen=True)
class _LawConsts:
    """Per-vehicle constants of the law (``(N,)`` rows), as the scalar controller derives them."""

    j: Rows
    rate_max: F64
    margin: F64
    margin_dz: F64  # ATT_YAW_MARGIN - ATT_ACC_MARGIN (0: off)
    k_ang: F64
    k_rate: F64
    lag: F64  # the nominal lag horizon (ATT_LAG_COMP * mean rotor lag; learning scales it)
    phi_lead: F64  # the nominal angle-prediction horizon
    phi_pred: F64
    entry_k: F64
    k_i: F64
    int_zone: F64
    ilim: Rows
    adapt_min: F64
    tau_phys: F64
    inv_cap2: Rows
    gyro_margin: F64
    gyro_floor: F64
    cap: tuple[F64, F64, F64, F64, F64]
    learn: B
    phys: B
    learn_lag: B

    @classmethod
    def build(
        cls, params: Sequence[AttitudeParams], learn_lag: bool | Sequence[bool] = True
    ) -> _LawConsts:
        ll = np.asarray(learn_lag, dtype=bool)
        if ll.ndim > 1 or (ll.ndim == 1 and ll.shape[0] != len(params)):
            raise ValueError(
                f"learn_lag: one flag for all or one per vehicle ({len(params)}), got "
                f"shape {ll.shape}"
            )
        uniq, idx = _table(params)
        ctl = [SlerpAttitudeController(p) for p in uniq]

        def c(name: str) -> F64:
            return _col([float(getattr(k, name)) for k in ctl], idx)

        def c3(name: str) -> Rows:
            v = [getattr(k, name) for k in ctl]
            return (_col([x[0] for x in v], idx), _col([x[1] for x in v], idx),
                    _col([x[2] for x in v], idx))

        cap = tuple(_rows4([k._cap_rows[r] for k in ctl], idx) for r in range(5))
        adapt_min = c("_adapt_min")
        entry_k = c("_entry_k")
        return cls(
            j=(c("_jx"), c("_jy"), c("_jz")),
            rate_max=c("_rate_max"), margin=c("_margin"), margin_dz=c("_margin_dz"),
            k_ang=c("_k_ang"),
            k_rate=c("_k_rate"), lag=c("_lag0"), phi_lead=c("_phi_lead"),
            phi_pred=c("_phi_pred"), entry_k=entry_k,
            k_i=c("_k_i"), int_zone=c("_int_zone"), ilim=c3("_ilim"), adapt_min=adapt_min,
            tau_phys=c("_tau_phys"), inv_cap2=c3("_inv_cap2"), gyro_margin=c("_gyro_margin"),
            gyro_floor=c("_gyro_floor"),
            cap=cap,  # type: ignore[arg-type]
            learn=adapt_min < 1.0, phys=(adapt_min < 1.0) | (entry_k > 0.0),
            learn_lag=np.ascontiguousarray(np.broadcast_to(ll, (len(params),))),
        )


def _zeros3(n: int) -> Rows:
    return (np.zeros(n), np.zeros(n), np.zeros(n))


class VectorSlerp:
    """The SLERP law for N vehicles (one parameter set each; see the module docstring).

    State per vehicle: the rotor-lag models, the integrator, the effectiveness and rotor-lag
    learning and the gyroscopic-cap memo (all cleared by :meth:`reset`). :meth:`update` then
    :meth:`set_saturated` once per control step, as the scalar controller is used.
    ``learn_lag``: the scalar law's switch of the same name, for all vehicles or one each.
    """

    def __init__(
        self, params: Sequence[AttitudeParams], learn_lag: bool | Sequence[bool] = True
    ) -> None:
        if not params:
            raise ValueError("need at least one vehicle")
        for p in params:
            if p.controller != 0:
                raise ValueError(
                    "VectorSlerp flies the SLERP law (ATT_CONTROLLER = 0); the vectorised PX4 "
                    "chain (ATT_CONTROLLER = 1) is not there yet"
                )
        self.n = len(params)
        self.c = _LawConsts.build(params, learn_lag)
        self.reset()

    def reset(self) -> None:
        """Clear every vehicle's integrator, lag models, learning and saturation flag."""
        n = self.n
        self._te = _zeros3(n)  # lag model at ATT_LAG_COMP (N m)
        self._tc = _zeros3(n)  # last demand without the integral (N m)
        self._ta = _zeros3(n)  # lag model at the physical mean rotor lag (N m)
        self._i = _zeros3(n)  # integral (rad/s^2)
        self._wp = _zeros3(n)  # rates at the last learning step
        self._w_seen = False
        self._lm: tuple[F64, ...] = tuple(np.zeros(n) for _ in range(6))  # 1.5x, 2x models
        self._smp: Rows = _zeros3(n)  # learning sums per lag model (nominal, 1.5x, 2x)
        self._spp: Rows = _zeros3(n)
        self._smm = np.zeros(n)
        self._eff = np.ones(n)
        self._lag_scale = np.ones(n)  # the winning lag model's multiple of the nominal lag
        self._lag = self.c.lag * self._lag_scale  # the lag horizon in use (s)
        self._phi_lead = self.c.phi_pred * self._lag
        self._sat = np.zeros(n, dtype=bool)
        self._gyro_axis = (np.full(n, 2.0), np.zeros(n), np.zeros(n))
        self._gyro_t = np.full(n, _INF)

    @property
    def effectiveness(self) -> F64:
        """Learned torque effectiveness per vehicle, in ``[ATT_ACC_ADAPT, 1]``."""
        return self._eff.copy()

    @property
    def lag_scale(self) -> F64:
        """Learned rotor lag per vehicle, as a multiple of the nominal one (1, 1.5 or 2)."""
        return self._lag_scale.copy()

    @property
    def integral_torque(self) -> F64:
        """``(3, N)`` integral term as body torque, N m."""
        j, i = self.c.j, self._i
        return np.array([i[0] * j[0], i[1] * j[1], i[2] * j[2]])

    # -- stages that carry state --------------------------------------------------------
    def _phys_lag(self, dt: float, on: B) -> tuple[Rows, Rows]:
        """Advance the torque model at the physical mean rotor lag where ``on``; returns the
        old and the new model."""
        ta, tc, tau = self._ta, self._tc, self.c.tau_phys
        fa = dt / (tau + dt)
        pos = tau > 0.0
        new = tuple(
            np.where(on, np.where(pos, ta[k] + fa * (tc[k] - ta[k]), tc[k]), ta[k])
            for k in range(3)
        )
        old = ta
        self._ta = new  # type: ignore[assignment]
        return old, new  # type: ignore[return-value]

    def _learn(self, w: Rows, g: Rows, dt: float) -> None:
        """Torque effectiveness and rotor lag (``ATT_ACC_ADAPT``): see the scalar ``_learn``."""
        c = self.c
        old, ta = self._phys_lag(dt, c.phys)
        learn = c.learn
        lm, means = lag_candidates(self._lm, self._tc, c.tau_phys, dt)
        self._lm = tuple(np.where(learn, new, o) for new, o in zip(lm, self._lm, strict=True))
        if self._w_seen and learn.any():
            jx, jy, jz = c.j
            apx = (0.5 * (old[0] + ta[0]) - g[0]) / jx
            apy = (0.5 * (old[1] + ta[1]) - g[1]) / jy
            apz = (0.5 * (old[2] + ta[2]) - g[2]) / jz
            ix, iy, iz = c.inv_cap2
            big = learn & (apx * apx * ix + apy * apy * iy + apz * apz * iz > 0.09)
            if big.any():
                wpx, wpy, wpz = self._wp
                am = ((w[0] - wpx) / dt, (w[1] - wpy) / dt, (w[2] - wpz) / dt)
                lam = math.exp(-dt)  # 1 s memory
                models = [(apx, apy, apz)] + [
                    ((mx - g[0]) / jx, (my - g[1]) / jy, (mz - g[2]) / jz)
                    for mx, my, mz in means
                ]
                smp, spp, smm, e, k_best = lag_fit(
                    am, (models[0], models[1], models[2]), self._smp, self._spp, self._smm,
                    lam, c.learn_lag,
                )
                lo = c.adapt_min
                eff = np.where(e < lo, lo, np.where(e > 1.0, 1.0, e))
                self._smp = tuple(np.where(big, a, b)  # type: ignore[assignment]
                                  for a, b in zip(smp, self._smp, strict=True))
                self._spp = tuple(np.where(big, a, b)  # type: ignore[assignment]
                                  for a, b in zip(spp, self._spp, strict=True))
                self._smm = np.where(big, smm, self._smm)
                self._eff = np.where(big, eff, self._eff)
                scale = np.asarray(_LAG_SCALES)[k_best]
                self._lag_scale = np.where(big, scale, self._lag_scale)
                self._lag = c.lag * self._lag_scale
                self._phi_lead = c.phi_pred * self._lag
        self._wp = (np.where(learn, w[0], self._wp[0]), np.where(learn, w[1], self._wp[1]),
                    np.where(learn, w[2], self._wp[2]))
        self._w_seen = True

    def _gyro(self, b: Rows, on: B) -> F64:
        """The gyroscopic rate cap where ``on`` (rad/s; ``inf`` elsewhere), refreshing the
        per-axis memo ``t(b)`` where the axis moved (as the scalar ``_gyro_rate``)."""
        c = self.c
        bx, by, bz = b
        ox, oy, oz = self._gyro_axis
        ex, ey, ez = bx - ox, by - oy, bz - oz
        moved = on & (ex * ex + ey * ey + ez * ez > 1e-8)
        if moved.any():
            jx, jy, jz = c.j
            hx, hy, hz = jx * bx, jy * by, jz * bz
            d = ((by * hz - bz * hy) / jx, (bz * hx - bx * hz) / jy, (bx * hy - by * hx) / jz)
            t = accel_capacity(c.cap, d)
            self._gyro_t = np.where(moved, t, self._gyro_t)
            self._gyro_axis = (np.where(moved, bx, ox), np.where(moved, by, oy),
                               np.where(moved, bz, oz))
        return np.where(on, np.sqrt(c.gyro_margin * self._eff * self._gyro_t), _INF)

    def _integrate(self, alpha: Rows, phi: F64, clamped: B, dt: float) -> Rows:
        """The integral on the rate error (anti-windup: frozen outside ``ATT_INT_ZONE``, while
        clamped or saturated; each axis clamped to ``ATT_INT_LIM``); returns it (rad/s^2)."""
        c = self.c
        if dt > 0.0:
            on = (phi < c.int_zone) & ~clamped & ~self._sat & (c.k_i > 0.0)
            if on.any():
                ki_dt = c.k_i * dt / c.k_rate
                new = []
                for k in range(3):
                    lim = c.ilim[k]
                    v = self._i[k] + ki_dt * alpha[k]
                    v = np.where(v > lim, lim, np.where(v < -lim, -lim, v))
                    new.append(np.where(on, v, self._i[k]))
                self._i = (new[0], new[1], new[2])
        return self._i

    # -- one step ------------------------------------------------------------------------
    def update(
        self, q: F64, w_body: F64, q_target: F64, dt: float, w_ff: F64 | None = None
    ) -> F64:
        """One step of the law for every vehicle; returns the ``(3, N)`` body torque demand
        (N m). ``q`` ``(4, N)`` (either sign), ``w_body`` ``(3, N)`` rad/s, ``q_target``
        ``(4, N)`` or ``(4, 1)``, ``dt`` s (>= 0), ``w_ff`` ``(3, N)`` feed-forward rate: zero
        only (see the module docstring: the scalar law's moving target is not on this road).

        Raises:
            ValueError: on a zero or non-finite quaternion, a negative/non-finite ``dt`` or a
                non-zero feed-forward rate.
        """
        if not 0.0 <= dt < _INF:
            raise ValueError(f"dt must be finite and >= 0, got {dt}")
        if w_ff is not None and np.any(np.asarray(w_ff) != 0.0):
            bad = int(np.flatnonzero(np.any(np.asarray(w_ff).reshape(3, -1) != 0.0, axis=0))[0])
            raise ValueError(
                f"feed-forward rate of vehicle {bad} is not zero: the vectorised law flies fixed "
                "targets only (the scalar law's moving target is not implemented here; use "
                "fc.control.slerp.SlerpAttitudeController for a streamed setpoint)"
            )
        c = self.c
        n = self.n
        w: Rows = (w_body[0], w_body[1], w_body[2])
        ff: Rows = _zeros3(n)
        jx, jy, jz = c.j

        lag = self._lag  # the lag horizon at the start of the step (learning may change it)
        w_p, g, self._te = lag_prediction(w, c.j, lag, self._te, self._tc, dt)
        phi, _v, b, valid = attitude_error(q, q_target)
        a_full = np.where(valid, accel_capacity(c.cap, b), _INF)
        if dt > 0.0 and c.phys.any():
            self._learn(w, g, dt)
        bx, by, bz = b
        w_along = w[0] * bx + w[1] * by + w[2] * bz

        # the braking curve, then the rate limit (ATT_RATE_MAX and the gyroscopic cap)
        moving = phi > 0.0
        a = (c.margin + c.margin_dz * bz * bz) * self._eff * a_full
        w_sp, slope = braking_curve(phi, w_along, a, c.k_ang, self._phi_lead)
        r_max = c.rate_max
        gyro_on = moving & (w_sp > c.gyro_floor)
        if gyro_on.any():
            w_g = self._gyro(b, gyro_on)
            r_max = np.where(gyro_on & (w_g < r_max), w_g, r_max)
        w_c = w_sp
        at_limit = w_sp >= r_max
        w_sp = np.where(moving, np.where(at_limit, r_max, w_sp), 0.0)
        slope = np.where(moving, np.where(at_limit, 0.0, slope), 0.0)
        w_c = np.where(moving, w_c, 0.0)

        e, e_par, a_par, w_par = rate_loop(w_sp, slope, b, w_p, ff, c.k_rate)
        ta = self._ta
        ta_net = ((ta[0] - g[0]) / jx * bx + (ta[1] - g[1]) / jy * by
                  + (ta[2] - g[2]) / jz * bz)
        target = w_sp + ff[0] * bx + ff[1] * by + ff[2] * bz
        a_par = rate_entry(a_par, target, w_c, slope, w_par, w_along, ta_net, a_full, lag, c)
        clamped = (a_par > a_full) | (a_par < -a_full)
        a_par = np.where(a_par > a_full, a_full, np.where(a_par < -a_full, -a_full, a_par))
        kr = c.k_rate
        alpha = (kr * (e[0] - e_par * bx) + a_par * bx, kr * (e[1] - e_par * by) + a_par * by,
                 kr * (e[2] - e_par * bz) + a_par * bz)

        i = self._integrate(alpha, phi, clamped, dt)
        ax, ay, az = alpha[0] + i[0], alpha[1] + i[1], alpha[2] + i[2]
        torque = np.array([jx * ax + g[0], jy * ay + g[1], jz * az + g[2]])
        # the lag model sees the command without the integral (see the scalar law)
        self._tc = (torque[0] - jx * i[0], torque[1] - jy * i[1], torque[2] - jz * i[2])
        return torque

    def set_saturated(self, saturated: B, achieved_torque: F64) -> None:
        """The mixer's result for the last demand: ``saturated`` ``(N,)`` freezes those
        integrators, and there ``achieved_torque`` ``(3, N)`` (N m) replaces the demand as the
        lag model's input."""
        c = self.c
        self._sat = np.asarray(saturated, dtype=bool)
        i = self._i
        self._tc = tuple(  # type: ignore[assignment]
            np.where(self._sat, achieved_torque[k] - c.j[k] * i[k], self._tc[k])
            for k in range(3)
        )


# ------------------------------------------------------------------------------- the mixer


class VectorMixer:
    """:class:`fc.control.mixer.Mixer` for N vehicles (the same rules, rows of N values)."""

    def __init__(self, params: Sequence[AttitudeParams]) -> None:
        uniq, idx = _table(params)
        mx = [Mixer(p) for p in uniq]
        self.n = len(params)
        self._c0 = _rows4([m._c0 for m in mx], idx)
        self._cx = _rows4([m._cx for m in mx], idx)
        self._cy = _rows4([m._cy for m in mx], idx)
        self._cz = _rows4([m._cz for m in mx], idx)
        self._r = [_rows4([m._rows[k] for m in mx], idx) for k in range(4)]
        self._lo4 = _rows4([m._lo for m in mx], idx)
        self._hi4 = _rows4([m._hi for m in mx], idx)

        def c(name: str) -> F64:
            return _col([float(getattr(m, name)) for m in mx], idx)

        self._k_f, self._t_min, self._t_max = c("_k_f"), c("_t_min"), c("_t_max")
        self._s_full, self._w_idle, self._w_span = c("_s_full"), c("_w_idle"), c("_w_span")
        self._s_min0, self._s_max0, self._eps = c("_s_min0"), c("_s_max0"), c("_eps")
        self._may_rise = _col([float(m._may_rise) for m in mx], idx) > 0.5
        self._tby = _col([float(m._thrust_before_yaw) for m in mx], idx) > 0.5

    def mix(self, thrust: F64, torque: F64) -> tuple[F64, F64, B]:
        """Collective (``(N,)`` fraction of max total thrust, clipped to [0, 1]) and body torque
        (``(3, N)`` N m) to ``(motors (4, N) in [0, 1], achieved torque (3, N), saturated
        (N,))``.

        Raises:
            ValueError: if an input is not finite (naming the first vehicle).
        """
        tx, ty, tz = torque[0], torque[1], torque[2]
        bad = ~(np.isfinite(thrust) & np.isfinite(tx + ty + tz))
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(f"mixer input of vehicle {i} not finite")
        thrust = np.where(thrust < 0.0, 0.0, np.where(thrust > 1.0, 1.0, thrust))
        s_req = thrust * self._s_full
        c0, cx, cy, cz = self._c0, self._cx, self._cy, self._cz
        lo, hi = self._t_min, self._t_max
        lo_tol, hi_tol = lo - FEASIBLE_TOL_N, hi + FEASIBLE_TOL_N
        t = [c0[i] * s_req + cx[i] * tx + cy[i] * ty + cz[i] * tz for i in range(4)]
        ok = np.ones(self.n, dtype=bool)
        for ti in t:
            ok &= (lo_tol <= ti) & (ti <= hi_tol)
        motors = np.empty((4, self.n))
        k_f, w0, span = self._k_f, self._w_idle, self._w_span
        for i in range(4):  # fast path: min(max(t, lo), hi), then the inverse motor model
            ti = np.minimum(np.maximum(t[i], lo), hi)
            motors[i] = (np.sqrt(ti / k_f) - w0) / span
        achieved = np.array([tx, ty, tz], dtype=np.float64)
        sat = np.zeros(self.n, dtype=bool)
        if not ok.all():
            k = np.flatnonzero(~ok)
            m, a, s = self._saturated(k, s_req[k], tx[k], ty[k], tz[k])
            motors[:, k] = m
            achieved[:, k] = a
            sat[k] = s
        return motors, achieved, sat

    def _saturated(
        self, k: NDArray[np.intp], s_req: F64, tx: F64, ty: F64, tz: F64
    ) -> tuple[F64, F64, B]:
        """The prioritized desaturation of ``Mixer._mix_saturated`` for vehicles ``k``."""
        c0, cx, cy, cz = self._c0[:, k], self._cx[:, k], self._cy[:, k], self._cz[:, k]
        lo4, hi4 = self._lo4[:, k], self._hi4[:, k]
        rho = [(cx[i] * tx + cy[i] * ty) / c0[i] for i in range(4)]
        zeta = [cz[i] * tz / c0[i] for i in range(4)]
        s_cap = np.minimum(np.maximum(s_req, self._s_min0[k]), self._s_max0[k])
        upper = np.where(self._may_rise[k], _INF, s_cap)
        zero = [np.zeros(len(k))] * 4
        g_rp = _max_gain_free(lo4, hi4, zero, rho, upper)
        base = [g_rp * r for r in rho]
        s1 = _closest_s(lo4, hi4, base, s_cap, upper)
        # bit 1 set: thrust moves to keep yaw; clear: yaw is scaled at the thrust s1
        g_free = _max_gain_free(lo4, hi4, base, zeta, upper)
        g_fix = _max_gain_fixed(lo4, hi4, base, zeta, s1)
        tby = self._tby[k]
        g_y = np.where(tby, g_free, g_fix)
        base = [b + g_y * z for b, z in zip(base, zeta, strict=True)]
        s = np.where(tby, _closest_s(lo4, hi4, base, s_cap, upper), s1)

        lo, hi = self._t_min[k], self._t_max[k]
        k_f, w0, span = self._k_f[k], self._w_idle[k], self._w_span[k]
        t = []
        motors = np.empty((4, len(k)))
        for i in range(4):
            ti = c0[i] * (s + base[i])
            ti = np.where(ti < lo, lo, np.where(ti > hi, hi, ti))
            t.append(ti)
            u = (np.sqrt(ti / k_f) - w0) / span
            motors[i] = np.where(u < 0.0, 0.0, np.where(u > 1.0, 1.0, u))
        _, rx, ry, rz = (r[:, k] for r in self._r)
        achieved = np.array([
            rx[0] * t[0] + rx[1] * t[1] + rx[2] * t[2] + rx[3] * t[3],
            ry[0] * t[0] + ry[1] * t[1] + ry[2] * t[2] + ry[3] * t[3],
            rz[0] * t[0] + rz[1] * t[1] + rz[2] * t[2] + rz[3] * t[3],
        ])
        eps = self._eps[k]
        sat = (
            (s < s_req - eps)
            | (s > s_req + eps)
            | ((g_y < 1.0 - 1e-12) & (tz != 0.0))
            | ((g_rp < 1.0 - 1e-12) & ((tx != 0.0) | (ty != 0.0)))
        )
        return motors, achieved, sat


def _max_gain_fixed(lo: F64, hi: F64, base: list[F64], d: list[F64], s: F64) -> F64:
    """Largest g in [0, 1] with every rotor in range at the thrust ``s`` (per vehicle)."""
    g = np.ones_like(s)
    with np.errstate(divide="ignore", invalid="ignore"):
        for i in range(4):
            di = d[i]
            x = np.where(di > 0.0, (hi[i] - s - base[i]) / di, (lo[i] - s - base[i]) / di)
            g = np.where((di != 0.0) & (x < g), x, g)
    return np.where(g > 0.0, g, 0.0)


def _max_gain_free(lo: F64, hi: F64, base: list[F64], d: list[F64], upper: F64) -> F64:
    """Largest g in [0, 1] for which some thrust (<= ``upper``) keeps every rotor in range:
    the two-variable LP of the scalar mixer, solved exactly per vehicle."""
    l1 = np.maximum(np.maximum(lo[0] - base[0] - d[0], lo[1] - base[1] - d[1]),
                    np.maximum(lo[2] - base[2] - d[2], lo[3] - base[3] - d[3]))
    u1 = np.minimum(np.minimum(hi[0] - base[0] - d[0], hi[1] - base[1] - d[1]),
                    np.minimum(hi[2] - base[2] - d[2], hi[3] - base[3] - d[3]))
    accept = (l1 <= u1) & (l1 <= upper)
    g = np.ones_like(upper)
    finite = upper < _INF
    with np.errstate(divide="ignore", invalid="ignore"):
        for i in range(4):
            di = d[i]
            low_i = lo[i] - base[i]
            for j in range(4):
                dd = d[j] - di
                x = (hi[j] - base[j] - low_i) / dd
                g = np.where((dd > 0.0) & (x < g), x, g)
            x = (upper - low_i) / -di
            g = np.where((di < 0.0) & finite & (x < g), x, g)
    return np.where(accept, 1.0, np.where(g > 0.0, g, 0.0))


def _closest_s(lo: F64, hi: F64, base: list[F64], s_cap: F64, upper: F64) -> F64:
    """Thrust closest to ``s_cap`` keeping every rotor in range (and <= ``upper``)."""
    s_lo = np.maximum(np.maximum(lo[0] - base[0], lo[1] - base[1]),
                      np.maximum(lo[2] - base[2], lo[3] - base[3]))
    s_hi = np.minimum(np.minimum(np.minimum(hi[0] - base[0], hi[1] - base[1]),
                                 np.minimum(hi[2] - base[2], hi[3] - base[3])), upper)
    return np.minimum(np.maximum(s_cap, s_lo), s_hi)
