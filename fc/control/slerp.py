"""The SLERP attitude law of the seed notes, in body rates (pure: no clock, socket, I/O).

Reading (see DESIGN.md "Reading the seed in body rates"): with the shortest-path difference
``q_ab = q_B * conj(q_A) = (cos theta, sin theta * v_ab)``, the unit step direction on the
3-sphere is ``q_step = (0, v_ab) * q_A = q_A * (0, v_b)`` with ``v_b = conj(q_A) v_ab q_A`` the
eigen-axis seen in the body. Since ``q_dot = 0.5 * q_A * (0, w)``,

- ``q_dot . q_step = 0.5 * (w . v_b)``: the along-track speed is the body rate about ``v_b``;
- ``q_dot_perp = 0.5 * q_A * (0, w - (w . v_b) v_b)``: the across-track part is the body rate
  off the eigen-axis.

The law therefore

1. drives the across-track body rate to zero (``q_dot_perp -> 0``), and
2. drives the along-track rate to a speed profile that carries the remaining angle
   ``phi = 2 * theta_ab`` to zero and stops: the time-optimal braking curve
   ``w_sp = min(rate_max, sqrt(2 * a * (phi - phi_lin / 2)))`` with a linear region
   ``w_sp = k_ang * phi`` for ``phi < phi_lin = a / k_ang^2`` (value and slope continuous), where
   ``a = ATT_ACC_MARGIN * a_max(v_b)`` and ``a_max(v_b)`` is the angular acceleration the
   airframe can produce about ``v_b`` with the collective at hover (through the mixer geometry
   and rotor limits, divided by the inertia about that axis).

The rate loop is ``alpha = k_rate * (w_sp_vec - w_p) + dw_sp/dt (the curve's own deceleration,
feed-forward) + integral``, the along-track part clamped to ``+-a_max(v_b)`` so a large step
accelerates at the full bound, cruises at the rate limit and brakes on the curve, without
asking the mixer for torque it cannot give. Torque demand is ``J * alpha + w x (J w)``.

Rotor lag: the rotors reach a new speed only after ``MOT_TAU_UP``/``MOT_TAU_DN``, so the torque
the body feels trails the demand. The law keeps a first-order model of that lag (time constant
``T = ATT_LAG_COMP * mean(MOT_TAU_UP, MOT_TAU_DN)``) driven by its own demands, and steers on
the predicted rate ``w_p = w + T * alpha_est`` instead of the measured ``w``; for a first-order
lag this cancels the lag pole, so braking starts on time and the approach does not overshoot.
(The integral part is kept out of the model: at rest under a constant disturbance ``w_p = w``.)

Predicted angle (``ATT_PHI_PRED``): the body rate itself trails the lag-free rate ``w_p`` by
the rotor lag, so steering the curve on the current angle leaves a second-order approach whose
damping ``1 / (2 sqrt(k_ang T))`` falls as the lag grows (an overshoot of a few percent at the
nominal lag, more when the rotors are slower than estimated). The curve is therefore evaluated
at the predicted remaining angle ``phi_p = phi - c T (w . v_b)`` (``c = ATT_PHI_PRED``); near
the target this gives ``T w'' + (1 + c k_ang T) w' + k_ang w = 0``, well damped even when the
true lag is twice the estimate, and on large steps it starts braking earlier by the angle the
lag will still carry the body.

Entry to the rate limit (``ATT_RATE_ENTRY``, ``k``): ``w_p = w + T alpha_est`` is the rate
the body reaches if the torque is left to fade through the lag, so a step that accelerates to
the rate limit would cut its torque when ``w_p`` reaches the limit and then creep up to it
over several lag times (on a 135-deg Iris roll at 220 deg/s that creep is most of the time
lost to the bound). The rotors can take the torque down faster: commanding the full opposite
torque brings it to zero with only ``tau a_max (x - ln(1 + x))`` of rate still to come
(``x = alpha / a_max``, ``tau`` the lag) instead of ``tau a_max x``. While the curve is clamped
at the rate limit with room to spare (its unclamped value at least ``w_p + T a_max / 2``, so
the brake is never affected) and the modelled along-track acceleration is positive, the
along-track loop steers on ``w + tau a_max ln(1 + k x) / k``, with ``tau`` the physical mean
rotor lag and ``alpha`` from the torque model at that lag (the one the learning keeps): equal
to the faded prediction to first order (the same lag cancellation and damping at the limit),
between the faded (``k -> 0``) and the fully reversed prediction for large ``x``, so the
acceleration is held longer and the rate loop then reverses the torque. ``k`` is small enough
that the nominal body rate does not pass the limit (the real rotor torque falls more slowly
than the first-order model says: the rotors that spun up must now spin down, at
``MOT_TAU_DN``); 0 switches it off.

Gyroscopic rate cap (``ATT_GYRO_MARGIN``, ``f``): rotating about the body step axis ``b`` at
along-track rate ``s`` needs the gyroscopic torque ``s^2 (b x J b)`` (``J`` the law's inertia
estimate; the torque demand feeds it forward), which is zero about a principal axis and grows
with ``s^2`` about any other. With the collective at hover it competes with the along-track and
across-track torques for the same rotor headroom; a fast enough random-axis step on an airframe
with unequal inertias (the racer at 1300-1400 deg/s) asks for more than the rotors have, the
mixer gives up yaw first, and the body leaves the great circle. The along-track setpoint is
therefore capped at ``s_g = sqrt(f * effectiveness * t(b))``, where ``t(b)`` is the largest
scale with ``t (b x J b)`` within the rotors' headroom at hover (the same ratio test as
``a_max``, in the direction of the gyroscopic torque): at ``s_g`` that torque takes the
fraction ``f`` of what the rotors can give in its direction. ``s_g`` is ``inf`` for a
principal axis, so pure roll, pitch and yaw steps are untouched; it only ever lowers the rate
limit. Cost: ``t(b)`` depends on the axis only and is kept for the last axis (constant along a
great-circle step); it is evaluated only when the curve is above a lower bound of ``s_g`` over
all axes (``|b x J b| <= (J_max - J_min) / 2``, each rotor's share ``|A_i| |tau|``), so the
tracking path never pays for it. 0 switches it off.

Torque effectiveness (``ATT_ACC_ADAPT``): while the modelled acceleration is large, the law
compares it (the lag model's torque over the estimated inertia) with the measured one (the gyro
difference) and keeps a least-squares ratio with a 1 s memory, clamped to ``[ATT_ACC_ADAPT,
1]``. The braking curve plans with ``ATT_ACC_MARGIN * effectiveness * a_max``: an airframe
with less authority than estimated (inertia under-estimated, thrust coefficient
over-estimated, weaker or slower rotors) is braked on a curve it can follow, so the margin can
stay small for the nominal airframe. Never above 1: more authority than estimated is simply
not used by the plan. ``ATT_ACC_ADAPT = 1`` switches the learning off.

Rotor lag, learned with it (issue 14): a slower rotor looks, at the start of a manoeuvre, like
less authority, so the two are fitted together. Three torque models run side by side, first-
order lags of the demands at 1, 1.5 and 2 times the mean rotor time constant; each gets its own
least-squares effectiveness over the same samples, and the model whose fit leaves the least
residual wins: its effectiveness is the one the plan uses, and its lag scales the lag horizon
(``ATT_LAG_COMP`` times the mean rotor lag, and the angle prediction with it). On the nominal
airframe the nominal model wins and nothing changes; with the rotor lag doubled the 2x model
wins within about 30 ms of a step's acceleration. ``learn_lag = False`` keeps the nominal model
(FlightCore does so while it compensates a real-time link's delay: the link's delay and jitter
would otherwise be learned as rotor lag).

The integral term removes the steady error under a constant disturbance torque. Its integrand
is the feedback acceleration over ``k_rate`` (the rate error net of the curve's feed-forward),
which integrates to about zero along a nominal approach (so the integral does not cause
overshoot) and equals ``k_ang * phi * v_b`` at rest. Anti-windup: each axis is clamped to
``ATT_INT_LIM`` (as torque), and integration freezes while the remaining angle exceeds
``ATT_INT_ZONE``, while the along-track acceleration is clamped, or while the caller reports
mixer saturation (:meth:`SlerpAttitudeController.set_saturated`).

``q`` and ``-q`` give identical outputs (the difference is canonicalized, and ``v_b`` is even in
``q``), so the law never unwinds; at exactly 180 degrees the tie is broken by the attitude, not
by the sign of the quaternion. Frames: quaternions body->world (NED/FRD), rates and torques
in body FRD; SI units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from fc.control.mixer import allocation_inverse
from fc.params.table import AttitudeParams, hover_thrust_fraction, max_total_thrust
from geometry.quaternion import Quat, Vec3, canonical

__all__ = ["AttitudeOutput", "SlerpAttitudeController", "accel_capacity", "max_axis_torques"]

_INF = math.inf
# the hot path's math functions, bound once (a global read instead of a global and an
# attribute read per call)
_sqrt = math.sqrt
_atan2 = math.atan2
_log1p = math.log1p
_ZERO3: Vec3 = (0.0, 0.0, 0.0)
_LAG_SCALES = (1.0, 1.5, 2.0)  # rotor-lag learning: candidate multiples of the nominal lag


@dataclass(frozen=True)
class AttitudeOutput:
    """One law update.

    ``torque``: body torque demand, N*m, FRD. ``angle_remaining``: ``2*theta_ab``, rad in
    [0, pi]. ``axis_world``: ``v_ab`` (zero at zero rotation). ``axis_body``: ``v_b``.
    ``q_dot``: ``0.5 q (0, w)``; ``q_dot_par``/``q_dot_perp``: its parts along/across
    ``q_step``. ``rate_setpoint``: body rate the law steers toward, rad/s.
    """

    torque: Vec3
    angle_remaining: float
    axis_world: Vec3
    axis_body: Vec3
    q_dot: Quat
    q_dot_par: Quat
    q_dot_perp: Quat
    rate_setpoint: Vec3

    def __getattr__(self, name: str) -> Quat:
        # only for a missing attribute: the law's output (_fast_output) leaves the three
        # kinematic diagnostics to be computed on first read, from the attitude and rates
        # it was given (the flight controller never reads them)
        d = self.__dict__
        if name in ("q_dot", "q_dot_par", "q_dot_perp") and "_diag" in d:
            d.update(_kinematics(*d["_diag"]))
            return d[name]  # type: ignore[no-any-return]
        raise AttributeError(f"'AttitudeOutput' object has no attribute '{name}'")


_new = object.__new__
_set = object.__setattr__


def _kinematics(
    qw: float, qx: float, qy: float, qz: float, wx: float, wy: float, wz: float, bx: float,
    by: float, bz: float,
) -> dict[str, Quat]:
    """The seed's split (diagnostics): ``q_dot = 0.5 q (0, w)`` and its parts along and
    across ``q_step = q (0, v_b)``, for the unit attitude ``q``, body rates ``w`` (rad/s) and
    the body step axis ``v_b`` (zero at zero rotation)."""
    qd0 = 0.5 * (-qx * wx - qy * wy - qz * wz)
    qd1 = 0.5 * (qw * wx - qz * wy + qy * wz)
    qd2 = 0.5 * (qz * wx + qw * wy - qx * wz)
    qd3 = 0.5 * (-qy * wx + qx * wy + qw * wz)
    qs0 = -qx * bx - qy * by - qz * bz
    qs1 = qw * bx + qy * bz - qz * by
    qs2 = qw * by - qx * bz + qz * bx
    qs3 = qw * bz + qx * by - qy * bx
    k = qd0 * qs0 + qd1 * qs1 + qd2 * qs2 + qd3 * qs3
    qpar = (k * qs0, k * qs1, k * qs2, k * qs3)
    return {
        "q_dot": (qd0, qd1, qd2, qd3), "q_dot_par": qpar,
        "q_dot_perp": (qd0 - qpar[0], qd1 - qpar[1], qd2 - qpar[2], qd3 - qpar[3]),
    }


def _fast_output(
    torque: Vec3, phi: float, axis_world: Vec3, axis_body: Vec3, rate_setpoint: Vec3,
    diag: tuple[float, ...],
) -> AttitudeOutput:
    """``AttitudeOutput(...)`` built without the frozen dataclass's per-field
    ``object.__setattr__`` calls (half the cost on the hot path), its kinematic diagnostics
    (``q_dot``, ``q_dot_par``, ``q_dot_perp``) computed on first read from ``diag``, the
    arguments of :func:`_kinematics`; identical values."""
    out = _new(AttitudeOutput)
    _set(out, "__dict__", {
        "torque": torque, "angle_remaining": phi, "axis_world": axis_world,
        "axis_body": axis_body, "rate_setpoint": rate_setpoint, "_diag": diag,
    })
    return out


def accel_capacity(params: AttitudeParams, axis_body: Vec3) -> float:
    """Largest angular acceleration (rad/s^2) about unit body axis ``axis_body`` the airframe
    can produce with the collective at hover (rotor thrusts within their limits), ignoring
    gyroscopic terms. ``inf`` for a zero axis."""
    return _Capacity(params).about(axis_body[0], axis_body[1], axis_body[2])


class _Capacity:
    """Precomputed rotor headroom at hover for :func:`accel_capacity` (plain floats)."""

    def __init__(self, p: AttitudeParams) -> None:
        c0, cx, cy, cz = allocation_inverse(p)
        s_hover = hover_thrust_fraction(p) * max_total_thrust(p)
        t_min = p.k_f * p.omega_idle**2
        t_max = p.k_f * p.omega_max**2
        hover = [c * s_hover for c in c0]
        self.up = tuple(max(t_max - h, 0.0) for h in hover)
        self.dn = tuple(max(h - t_min, 0.0) for h in hover)
        # rotor thrust change per unit angular acceleration about body axis d: A_i . (J d)
        self.ax = tuple(cx[i] * p.ixx for i in range(4))
        self.ay = tuple(cy[i] * p.iyy for i in range(4))
        self.az = tuple(cz[i] * p.izz for i in range(4))

    def about(self, dx: float, dy: float, dz: float) -> float:
        a = _INF
        ax, ay, az, up, dn = self.ax, self.ay, self.az, self.up, self.dn
        for i in range(4):
            c = ax[i] * dx + ay[i] * dy + az[i] * dz
            if c > 1e-15:
                s = up[i] / c
            elif c < -1e-15:
                s = -dn[i] / c
            else:
                continue
            if s < a:
                a = s
        return a


class SlerpAttitudeController:
    """The SLERP attitude law; see the module docstring. State: the integrator and the rotor-lag
    model (both cleared by :meth:`reset`)."""

    def __init__(self, params: AttitudeParams) -> None:
        self.params = params
        self._cap = _Capacity(params)
        self._cap_rows = (self._cap.ax, self._cap.ay, self._cap.az, self._cap.up, self._cap.dn)
        self._jx, self._jy, self._jz = params.ixx, params.iyy, params.izz
        self._rate_max = math.radians(params.rate_max_dps)
        self._margin = params.accel_margin
        # ATT_YAW_MARGIN: the margin about body yaw; the plan uses margin + margin_dz * b_z^2
        self._margin_dz = (params.yaw_margin - params.accel_margin
                           if params.yaw_margin > 0.0 else 0.0)
        self._k_ang = params.angle_gain
        self._k_rate = params.rate_gain
        # torque lag estimate: mean rotor time constant, scaled by ATT_LAG_COMP
        self._lag0 = params.lag_comp * 0.5 * (params.motor_tau_up + params.motor_tau_down)
        # rotor-lag learning (with ATT_ACC_ADAPT); off: the nominal lag model only. The flight
        # core turns it off on a real-time link with delay compensation, where transport
        # delay and jitter would be read as rotor lag.
        self.learn_lag = True
        # the measured rates' own lag (a gyro low pass on the sensor path; set_rate_lag)
        self._rate_lag = 0.0
        self._lag = self._lag0
        self._phi_pred = params.phi_pred
        self._phi_lead = params.phi_pred * self._lag
        self._entry_k = params.rate_entry
        self._tex = self._tey = self._tez = 0.0
        self._tcx = self._tcy = self._tcz = 0.0
        self._k_i = params.rate_int_gain
        self._int_zone = math.radians(params.int_zone_deg)
        self._ilim = (
            params.int_limit / params.ixx,
            params.int_limit / params.iyy,
            params.int_limit / params.izz,
        )
        self._saturated = False
        self._ix = self._iy = self._iz = 0.0
        # torque-effectiveness learning (ATT_ACC_ADAPT): a first-order model of the delivered
        # torque at the physical mean rotor lag, compared with the measured acceleration
        self._adapt_min = params.accel_adapt_min
        self._tau_phys = 0.5 * (params.motor_tau_up + params.motor_tau_down)
        caps = (self._cap.about(1.0, 0.0, 0.0), self._cap.about(0.0, 1.0, 0.0),
                self._cap.about(0.0, 0.0, 1.0))
        self._inv_cap2 = tuple(1.0 / (c * c) if 0.0 < c < _INF else 0.0 for c in caps)
        self._gyro_init(params)
        self._adapt_reset()
        self._track_reset()

    def _gyro_init(self, p: AttitudeParams) -> None:
        """Precompute the gyroscopic rate cap (ATT_GYRO_MARGIN, see the module docstring): a
        lower bound of the cap over every axis (rad/s, ``inf`` when off or when the inertia
        estimate is isotropic), below which the along-track curve never needs the exact cap,
        and an empty one-axis memo of ``t(b)``."""
        self._gyro_margin = p.gyro_margin
        self._gyro_axis: Vec3 = (2.0, 0.0, 0.0)  # memo of the last axis (none yet)
        self._gyro_t = _INF
        cap = self._cap
        # allocation rows: rotor thrust change per N*m of body torque
        rows = [(cap.ax[i] / p.ixx, cap.ay[i] / p.iyy, cap.az[i] / p.izz) for i in range(4)]
        j_spread = max(p.ixx, p.iyy, p.izz) - min(p.ixx, p.iyy, p.izz)
        if self._gyro_margin <= 0.0 or j_spread <= 0.0:
            self._gyro_floor = _INF
            return
        # |b x J b| <= (J_max - J_min) / 2 for a unit b, and a torque tau is feasible at hover
        # if |A_i| |tau| <= min(up_i, dn_i) for every rotor (A_i its row): so the gyroscopic
        # torque of rate s is within budget for any axis while s^2 (J_max - J_min) / 2 <=
        # margin * ATT_ACC_ADAPT * min_i min(up_i, dn_i) / |A_i|
        t_min = _INF
        for i in range(4):
            n = math.sqrt(sum(c * c for c in rows[i]))
            if n > 0.0:
                t_min = min(t_min, min(cap.up[i], cap.dn[i]) / n)
        self._gyro_floor = math.sqrt(
            self._gyro_margin * self._adapt_min * t_min / (0.5 * j_spread)
        )

    def _gyro_t_about(self, bx: float, by: float, bz: float) -> float:
        """Largest ``t`` with ``t (b x J b)`` (N*m) within the rotors' headroom at hover, for the
        body step axis ``b`` (``inf`` for a principal axis of the estimated inertia): the
        gyroscopic torque of along-track rate ``s`` is ``s^2 (b x J b)``."""
        jx, jy, jz = self._jx, self._jy, self._jz
        hx, hy, hz = jx * bx, jy * by, jz * bz
        # b x J b as the angular acceleration J^-1 (b x J b), so the capacity rows apply
        dx = (by * hz - bz * hy) / jx
        dy = (bz * hx - bx * hz) / jy
        dz = (bx * hy - by * hx) / jz
        return self._cap.about(dx, dy, dz)  # once per step axis (memo in _gyro_rate)

    def _gyro_rate(self, bx: float, by: float, bz: float) -> float:
        """The gyroscopic rate cap about body step axis ``b``, rad/s: the along-track rate at
        which the gyroscopic torque ``s^2 (b x J b)`` takes ``ATT_GYRO_MARGIN`` of the torque
        available in its direction (times the learned effectiveness). The axis-only part is
        kept for the last axis (it is constant along a great-circle step)."""
        ox, oy, oz = self._gyro_axis
        ex, ey, ez = bx - ox, by - oy, bz - oz
        if ex * ex + ey * ey + ez * ez > 1e-8:
            self._gyro_t = self._gyro_t_about(bx, by, bz)
            self._gyro_axis = (bx, by, bz)
        return math.sqrt(self._gyro_margin * self._eff * self._gyro_t)

    def _adapt_reset(self) -> None:
        self._lag_models = [0.0] * 6  # torque of the 1.5x and 2x lag models, x y z each
        self._lag_dt = -1.0
        self._lag_f = (1.0, 1.0)
        self._lag_smp = [0.0 for _ in _LAG_SCALES]
        self._lag_spp = [0.0 for _ in _LAG_SCALES]
        self._lag_smm = 0.0
        self._rate_lag_models = (0.0,) * 9  # the three torque models through the rate lag
        self._rate_lag_dt = -1.0
        self._rate_lag_f = 1.0
        self._lag_scale = 1.0
        self._set_lag(1.0)
        self._tax = self._tay = self._taz = 0.0
        self._wpx = self._wpy = self._wpz = 0.0
        self._w_seen = False
        self._eff = 1.0

    @property
    def effectiveness(self) -> float:
        """Learned torque effectiveness (measured / modelled acceleration while the demand is
        large), clamped to ``[ATT_ACC_ADAPT, 1]``; the braking curve plans with
        ``ATT_ACC_MARGIN * effectiveness * a_max``. 1 until learned (or with learning off)."""
        return self._eff

    @property
    def rate_lag_s(self) -> float:
        """The lag of the measured body rates behind the true ones, s (0: none; see
        :meth:`set_rate_lag`)."""
        return self._rate_lag

    def set_rate_lag(self, seconds: float) -> None:
        """Tell the law that the body rates it is given trail the true ones by a known
        low-frequency lag ``seconds`` (the group delay of a gyro low pass, e.g. PX4's
        ``IMU_GYRO_CUTOFF`` filter on the sensor path: about ``sqrt(2) / (2 pi f_c)``).

        The learning of torque effectiveness and rotor lag compares the modelled acceleration
        with the measured one (the rate difference); a filtered rate would make every model
        look late and weak, and the slower lag candidates win (measured on the default demo's
        30-degree rolls: 1.5x and 2x learned, 10 % slower settling). With the lag known, each
        candidate torque model is passed through the same first-order lag before the fit, so
        the comparison is like for like. The rotor-lag prediction itself is left alone (the
        angle prediction's damping covers the filter). 0 (the default, the truth path) leaves
        the law exactly as it was. Clears the learning state.

        Raises:
            ValueError: ``seconds`` negative or not finite.
        """
        if not 0.0 <= seconds < _INF:
            raise ValueError(f"rate lag must be finite and >= 0 s, got {seconds}")
        self._rate_lag = float(seconds)
        self._adapt_reset()

    def reset(self) -> None:
        """Clear the integrator, the rotor-lag model, the learned effectiveness and the
        saturation flag."""
        self._ix = self._iy = self._iz = 0.0
        self._saturated = False
        self._tex = self._tey = self._tez = 0.0
        self._tcx = self._tcy = self._tcz = 0.0
        self._adapt_reset()
        self._track_reset()

    def _track_reset(self) -> None:
        self._tg_in: Quat | None = None  # the last setpoint as given
        self._ff_in: Vec3 = _ZERO3
        self._tg: Quat = (1.0, 0.0, 0.0, 0.0)  # the setpoint carried forward by its rate
        self._t_since = 0.0
        self._aff: Vec3 = _ZERO3  # the setpoint's angular acceleration (rate differences)

    def _moving_target(self, q_target: Quat, w_ff: Vec3, dt: float) -> tuple[Quat, Vec3]:
        """A streamed target between its updates (only when it carries a rate): carry the last
        setpoint forward by its rate, ``q <- q (1, w dt / 2)``, and estimate its angular
        acceleration from the rate change between setpoints (backward difference, used only
        when the previous setpoint carried a rate too and came at most 0.1 s earlier).
        Returns the target to steer on and the acceleration feed-forward (body, rad/s^2)."""
        if q_target != self._tg_in or w_ff != self._ff_in:
            f0 = self._ff_in
            ts = self._t_since + dt
            if self._tg_in is not None and (f0[0] or f0[1] or f0[2]) and 0.0 < ts <= 0.1:
                self._aff = ((w_ff[0] - f0[0]) / ts, (w_ff[1] - f0[1]) / ts,
                             (w_ff[2] - f0[2]) / ts)
            else:
                self._aff = _ZERO3
            self._tg_in, self._ff_in = q_target, w_ff
            tw, tx, ty, tz = q_target
            n = math.sqrt(tw * tw + tx * tx + ty * ty + tz * tz)
            self._tg = (tw / n, tx / n, ty / n, tz / n)
            self._t_since = 0.0
            return self._tg, self._aff
        self._t_since += dt
        a = self._aff
        h = 0.5 * dt
        fx, fy, fz = (w_ff[0] + a[0] * self._t_since, w_ff[1] + a[1] * self._t_since,
                      w_ff[2] + a[2] * self._t_since)
        w, x, y, z = self._tg
        w, x, y, z = (w - h * (x * fx + y * fy + z * fz), x + h * (w * fx + y * fz - z * fy),
                      y + h * (w * fy + z * fx - x * fz), z + h * (w * fz + x * fy - y * fx))
        n = math.sqrt(w * w + x * x + y * y + z * z)
        self._tg = (w / n, x / n, y / n, z / n)
        return self._tg, a

    def _set_lag(self, scale: float) -> None:
        """Use ``scale`` times the nominal lag horizon (rotor-lag learning)."""
        self._lag_scale = scale
        self._lag = self._lag0 * scale
        self._phi_lead = self._phi_pred * self._lag

    def _phys_lag(self, dt: float) -> None:
        """Advance the torque model at the physical mean rotor lag (``_tax``...: a first-order
        lag of the demands, N*m), used by the learning and by the entry to the rate limit."""
        ta = self._tau_phys
        if ta > 0.0:
            fa = dt / (ta + dt)
            self._tax += fa * (self._tcx - self._tax)
            self._tay += fa * (self._tcy - self._tay)
            self._taz += fa * (self._tcz - self._taz)
        else:
            self._tax, self._tay, self._taz = self._tcx, self._tcy, self._tcz

    def _learn(
        self, wx: float, wy: float, wz: float, gx: float, gy: float, gz: float, dt: float
    ) -> None:
        """Update the torque-effectiveness estimate from the last control interval.

        The model torque over the interval is the mean of a first-order lag (mean rotor time
        constant) of the demands at its two ends; the modelled acceleration is that net of the
        gyroscopic term over the estimated inertia; the measured one is the gyro difference.
        Only intervals whose modelled acceleration is a sizeable fraction of the airframe's
        authority (normalized per axis > 0.3) count, so noise and small corrections do not;
        the least-squares ratio has a 1 s memory. Only ever lowers the plan (clamped to 1):
        an airframe with more authority than estimated is simply flown with the estimate.
        """
        ox, oy, oz = self._tax, self._tay, self._taz
        self._phys_lag(dt)
        # the slower candidate lag models (1.5x and 2x; the nominal one is _ta above): the
        # interval's mean torque of each, then the update (unrolled: this runs every step)
        lm = self._lag_models
        if dt != self._lag_dt:
            self._lag_dt = dt
            t1, t2 = _LAG_SCALES[1] * self._tau_phys, _LAG_SCALES[2] * self._tau_phys
            self._lag_f = (dt / (t1 + dt) if t1 > 0.0 else 1.0,
                           dt / (t2 + dt) if t2 > 0.0 else 1.0)
        f1, f2 = self._lag_f
        cx, cy, cz = self._tcx, self._tcy, self._tcz
        l0, l1, l2, l3, l4, l5 = lm
        lm[0] = l0 + f1 * (cx - l0)
        lm[1] = l1 + f1 * (cy - l1)
        lm[2] = l2 + f1 * (cz - l2)
        lm[3] = l3 + f2 * (cx - l3)
        lm[4] = l4 + f2 * (cy - l4)
        lm[5] = l5 + f2 * (cz - l5)
        if self._rate_lag > 0.0:
            # the measured rates come through a known lag: so do the models (set_rate_lag)
            cands = self._through_rate_lag(dt, lm)
            if not self._w_seen:
                self._wpx, self._wpy, self._wpz = wx, wy, wz
                self._w_seen = True
                return
            (ox, oy, oz), c1o, c2o = cands[0], cands[1], cands[2]
            apx = (ox - gx) / self._jx
            apy = (oy - gy) / self._jy
            apz = (oz - gz) / self._jz
            means = ((1, c1o[0], c1o[1], c1o[2]), (2, c2o[0], c2o[1], c2o[2]))
        else:
            means = None
        if self._w_seen:
            if means is None:
                apx = (0.5 * (ox + self._tax) - gx) / self._jx
                apy = (0.5 * (oy + self._tay) - gy) / self._jy
                apz = (0.5 * (oz + self._taz) - gz) / self._jz
            ix, iy, iz = self._inv_cap2
            if apx * apx * ix + apy * apy * iy + apz * apz * iz > 0.09:
                amx = (wx - self._wpx) / dt
                amy = (wy - self._wpy) / dt
                amz = (wz - self._wpz) / dt
                lam = math.exp(-dt)  # 1 s memory
                lo = self._adapt_min
                # rotor-lag learning: each candidate lag model gets its own least-squares
                # effectiveness; the one whose fit leaves the least residual wins, and its
                # effectiveness is the one the plan uses
                smp, spp = self._lag_smp, self._lag_spp
                smp[0] = lam * smp[0] + amx * apx + amy * apy + amz * apz
                spp[0] = lam * spp[0] + apx * apx + apy * apy + apz * apz
                k_best = 0
                if self.learn_lag:
                    smm = self._lag_smm = (lam * self._lag_smm
                                           + amx * amx + amy * amy + amz * amz)
                    best = smm - smp[0] * smp[0] / spp[0]
                    if means is None:
                        h1, h2 = 0.5 * f1, 0.5 * f2
                        means = ((1, l0 + h1 * (cx - l0), l1 + h1 * (cy - l1),
                                  l2 + h1 * (cz - l2)),
                                 (2, l3 + h2 * (cx - l3), l4 + h2 * (cy - l4),
                                  l5 + h2 * (cz - l5)))
                    for k, mx_, my_, mz_ in means:
                        qx_ = (mx_ - gx) / self._jx
                        qy_ = (my_ - gy) / self._jy
                        qz_ = (mz_ - gz) / self._jz
                        smp[k] = lam * smp[k] + amx * qx_ + amy * qy_ + amz * qz_
                        spp[k] = lam * spp[k] + qx_ * qx_ + qy_ * qy_ + qz_ * qz_
                        res = smm - smp[k] * smp[k] / spp[k]
                        if res < best:
                            best, k_best = res, k
                e = smp[k_best] / spp[k_best]
                self._eff = lo if e < lo else (1.0 if e > 1.0 else e)
                if _LAG_SCALES[k_best] != self._lag_scale:
                    self._set_lag(_LAG_SCALES[k_best])
        self._wpx, self._wpy, self._wpz = wx, wy, wz
        self._w_seen = True

    def _through_rate_lag(
        self, dt: float, lm: list[float]
    ) -> tuple[tuple[float, float, float], tuple[float, float, float],
               tuple[float, float, float]]:
        """Advance the three candidate torque models (nominal ``_ta``, 1.5x and 2x ``lm``,
        already advanced to the end of the interval) through the measured rates' first-order
        lag (:meth:`set_rate_lag`); returns each one's mean over the interval, N*m."""
        if dt != self._rate_lag_dt:
            self._rate_lag_dt = dt
            self._rate_lag_f = dt / (self._rate_lag + dt)
        f = self._rate_lag_f
        h = 0.5 * f
        s0, s1, s2, s3, s4, s5, s6, s7, s8 = self._rate_lag_models
        l0, l1, l2, l3, l4, l5 = lm
        # unrolled (this runs every step on the sensor path): each model's state s moves by
        # f (s_in - s); the interval's mean is s + f/2 (s_in - s)
        d0, d1, d2 = self._tax - s0, self._tay - s1, self._taz - s2
        d3, d4, d5 = l0 - s3, l1 - s4, l2 - s5
        d6, d7, d8 = l3 - s6, l4 - s7, l5 - s8
        self._rate_lag_models = (s0 + f * d0, s1 + f * d1, s2 + f * d2, s3 + f * d3,
                                 s4 + f * d4, s5 + f * d5, s6 + f * d6, s7 + f * d7,
                                 s8 + f * d8)
        return ((s0 + h * d0, s1 + h * d1, s2 + h * d2), (s3 + h * d3, s4 + h * d4, s5 + h * d5),
                (s6 + h * d6, s7 + h * d7, s8 + h * d8))

    def set_saturated(self, saturated: bool, achieved_torque: Vec3 | None = None) -> None:
        """Report the mixer's result for the last demand: ``saturated`` freezes the integrator;
        ``achieved_torque`` (N*m, body; the mixer's ``torque``), if given, replaces the demand
        as the input of the rotor-lag model, so the prediction follows what the rotors were
        actually asked for."""
        self._saturated = saturated
        if achieved_torque is not None and saturated:
            self._tcx = achieved_torque[0] - self._jx * self._ix
            self._tcy = achieved_torque[1] - self._jy * self._iy
            self._tcz = achieved_torque[2] - self._jz * self._iz

    @property
    def integral_torque(self) -> Vec3:
        """Current integral term as a body torque, N*m (the disturbance estimate)."""
        return (self._ix * self._jx, self._iy * self._jy, self._iz * self._jz)

    def update(
        self,
        q: Quat,
        w_body: Vec3,
        q_target: Quat,
        dt: float,
        w_ff: Vec3 = _ZERO3,
    ) -> AttitudeOutput:
        """One step of the law.

        Args:
            q: current attitude ``q_A`` (body->world; either sign; normalized here).
            w_body: body rates, rad/s, FRD.
            q_target: target attitude ``q_B`` (either sign; normalized here).
            dt: time since the last update, s (>= 0; the caller clamps it). Used only by the
                integrator.
            w_ff: feed-forward body rate, rad/s, added to the rate setpoint.

        Raises:
            ValueError: if a quaternion is zero or not finite, or ``dt`` is negative/not finite.
        """
        qw, qx, qy, qz = q
        n = _sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        if not 1e-12 < n < _INF:
            raise ValueError(f"attitude quaternion is zero or not finite: {q}")
        qw, qx, qy, qz = qw / n, qx / n, qy / n, qz / n
        tw, tx, ty, tz = q_target
        # the target's scale cancels in atan2 and in the axis: only check it
        if not 1e-24 < tw * tw + tx * tx + ty * ty + tz * tz < _INF:
            raise ValueError(f"target quaternion is zero or not finite: {q_target}")
        if not 0.0 <= dt < _INF:
            raise ValueError(f"dt must be finite and >= 0, got {dt}")
        fx, fy, fz = w_ff
        if fx or fy or fz or self._tg_in is not None:
            # a moving target: carried forward between setpoints (see _moving_target)
            if not _INF > abs(fx) + abs(fy) + abs(fz):
                raise ValueError(f"feed-forward rate not finite: {w_ff}")
            if fx or fy or fz:
                (tw, tx, ty, tz), aff = self._moving_target(q_target, w_ff, dt)
            else:
                self._track_reset()
                aff = _ZERO3
        else:
            aff = _ZERO3
        wx, wy, wz = w_body
        # actuator-lag compensation: estimate the torque the rotors deliver now (first-order
        # lag of what was asked) and steer on the rate that torque is carrying the body to
        jx, jy, jz = self._jx, self._jy, self._jz
        hx, hy, hz = jx * wx, jy * wy, jz * wz
        gx, gy, gz = wy * hz - wz * hy, wz * hx - wx * hz, wx * hy - wy * hx
        lag = self._lag
        if lag > 0.0:
            f = dt / (lag + dt)
            self._tex += f * (self._tcx - self._tex)
            self._tey += f * (self._tcy - self._tey)
            self._tez += f * (self._tcz - self._tez)
            px = wx + lag * (self._tex - gx) / jx
            py = wy + lag * (self._tey - gy) / jy
            pz = wz + lag * (self._tez - gz) / jz
        else:
            px, py, pz = wx, wy, wz

        # difference q_ab = q_B * conj(q_A), shortest path
        dw = tw * qw + tx * qx + ty * qy + tz * qz
        dx = -tw * qx + tx * qw - ty * qz + tz * qy
        dy = -tw * qy + tx * qz + ty * qw - tz * qx
        dz = -tw * qz - tx * qy + ty * qx + tz * qw
        if dw <= 0.0:
            dw, dx, dy, dz = canonical((dw, dx, dy, dz))
        s = _sqrt(dx * dx + dy * dy + dz * dz)
        if s > 1e-15 * (s + abs(dw)):
            phi = 2.0 * _atan2(s, dw)
            vx, vy, vz = dx / s, dy / s, dz / s
            # v_b = conj(q) v q  (rotate by the inverse)
            t_x = 2.0 * (-qy * vz + qz * vy)
            t_y = 2.0 * (-qz * vx + qx * vz)
            t_z = 2.0 * (-qx * vy + qy * vx)
            bx = vx + qw * t_x + (-qy * t_z + qz * t_y)
            by = vy + qw * t_y + (-qz * t_x + qx * t_z)
            bz = vz + qw * t_z + (-qx * t_y + qy * t_x)
            # acceleration capacity about v_b (_Capacity.about, unrolled over the rotors)
            (x0, x1, x2, x3), (y0, y1, y2, y3), (z0, z1, z2, z3), up, dn = self._cap_rows
            a_full = _INF
            c = x0 * bx + y0 * by + z0 * bz
            if c > 1e-15:
                a_full = up[0] / c
            elif c < -1e-15:
                a_full = -dn[0] / c
            c = x1 * bx + y1 * by + z1 * bz
            if c > 1e-15:
                c = up[1] / c
                if c < a_full:
                    a_full = c
            elif c < -1e-15:
                c = -dn[1] / c
                if c < a_full:
                    a_full = c
            c = x2 * bx + y2 * by + z2 * bz
            if c > 1e-15:
                c = up[2] / c
                if c < a_full:
                    a_full = c
            elif c < -1e-15:
                c = -dn[2] / c
                if c < a_full:
                    a_full = c
            c = x3 * bx + y3 * by + z3 * bz
            if c > 1e-15:
                c = up[3] / c
                if c < a_full:
                    a_full = c
            elif c < -1e-15:
                c = -dn[3] / c
                if c < a_full:
                    a_full = c
        else:
            phi = 0.0
            vx = vy = vz = bx = by = bz = 0.0
            a_full = _INF

        if dt > 0.0:
            if self._adapt_min < 1.0:
                self._learn(wx, wy, wz, gx, gy, gz, dt)
            elif self._entry_k > 0.0:
                self._phys_lag(dt)

        # along-track speed profile (braking curve) and its slope d(w_sp)/d(phi)
        w_par = px * bx + py * by + pz * bz
        if phi > 0.0:
            a = (self._margin + self._margin_dz * bz * bz) * self._eff * a_full
            kang = self._k_ang
            phi_lin = a / (kang * kang)
            # predicted remaining angle: where the body is once its rate has caught up with
            # the lag-free rate w_p (ATT_PHI_PRED * the lag horizon ahead); steering the curve
            # on it damps the approach for any rotor lag (see the module docstring)
            phi_p = phi - self._phi_lead * ((wx - fx) * bx + (wy - fy) * by + (wz - fz) * bz)
            if phi_p <= phi_lin:
                w_sp = kang * phi_p
                slope = kang
            else:
                w_sp = _sqrt(2.0 * a * (phi_p - 0.5 * phi_lin))
                slope = a / w_sp
            # rate limit: the lesser of ATT_RATE_MAX and the gyroscopic cap (ATT_GYRO_MARGIN),
            # evaluated only when the curve is above the cap's lower bound over all axes
            r_max = self._rate_max
            if w_sp > self._gyro_floor:
                w_g = self._gyro_rate(bx, by, bz)
                if w_g < r_max:
                    r_max = w_g
            w_c = w_sp
            if w_sp >= r_max:
                w_sp = r_max
                slope = 0.0
        else:
            w_sp = slope = w_c = 0.0

        sx, sy, sz = w_sp * bx + fx, w_sp * by + fy, w_sp * bz + fz
        if fx or fy or fz:
            # with a feed-forward the setpoint still obeys ATT_RATE_MAX (as a magnitude)
            sn = _sqrt(sx * sx + sy * sy + sz * sz)
            if sn > self._rate_max:
                k_s = self._rate_max / sn
                sx, sy, sz = sx * k_s, sy * k_s, sz * k_s
        ex, ey, ez = sx - px, sy - py, sz - pz
        e_par = ex * bx + ey * by + ez * bz
        kr = self._k_rate
        # along track: feedback plus the curve's deceleration d(w_sp)/dt = -slope * phi_dot
        # (relative to a moving target: the remaining angle closes at w_par - w_ff . v_b)
        w_rel = w_par - (fx * bx + fy * by + fz * bz)
        a_par = kr * e_par - slope * (w_rel if w_rel > 0.0 else 0.0)
        # entry to the rate limit (ATT_RATE_ENTRY, see the module docstring): while the curve
        # is clamped at the rate limit with room to spare above the passively predicted rate
        # w_par (so the brake is not affected), steer on the rate the body reaches when the
        # torque (modelled at the physical mean rotor lag) is reversed rather than left to fade
        ke = self._entry_k
        if ke > 0.0 and slope == 0.0 and w_par > 0.0 and w_c >= w_par + 0.5 * lag * a_full:
            x = ((self._tax - gx) / jx * bx + (self._tay - gy) / jy * by
                 + (self._taz - gz) / jz * bz) / a_full
            if x > 0.0:
                w_m = wx * bx + wy * by + wz * bz
                a_par = kr * (
                    w_sp + fx * bx + fy * by + fz * bz - w_m
                    - self._tau_phys * a_full * _log1p(ke * x) / ke
                )
        clamped = False
        if a_par > a_full:
            a_par, clamped = a_full, True
        elif a_par < -a_full:
            a_par, clamped = -a_full, True
        # across track (and everything at zero rotation): drive the off-axis rate to zero
        ax = kr * (ex - e_par * bx) + a_par * bx
        ay = kr * (ey - e_par * by) + a_par * by
        az = kr * (ez - e_par * bz) + a_par * bz

        # integral on the rate error, with anti-windup
        if (
            dt > 0.0
            and phi < self._int_zone
            and not clamped
            and not self._saturated
            and self._k_i > 0.0
        ):
            # integrand: the feedback acceleration over k_rate, i.e. the rate error net of the
            # curve's feed-forward. Along a nominal approach it integrates to zero (no
            # overshoot from the integrator); at rest it is k_ang * phi * v_b.
            ki_dt = self._k_i * dt / kr
            lx, ly, lz = self._ilim
            ix = self._ix + ki_dt * ax
            iy = self._iy + ki_dt * ay
            iz = self._iz + ki_dt * az
            self._ix = lx if ix > lx else (-lx if ix < -lx else ix)
            self._iy = ly if iy > ly else (-ly if iy < -ly else iy)
            self._iz = lz if iz > lz else (-lz if iz < -lz else iz)
        i_x, i_y, i_z = self._ix, self._iy, self._iz
        ax += i_x + aff[0]
        ay += i_y + aff[1]
        az += i_z + aff[2]

        # torque = J alpha + w x (J w)
        tqx, tqy, tqz = jx * ax + gx, jy * ay + gy, jz * az + gz
        # the lag model sees the command without the integral, which only cancels the
        # (unmodelled) disturbance: at rest under a constant disturbance it predicts w exactly
        self._tcx = tqx - jx * i_x
        self._tcy = tqy - jy * i_y
        self._tcz = tqz - jz * i_z
        return _fast_output(
            (tqx, tqy, tqz),
            phi,
            (vx, vy, vz),
            (bx, by, bz),
            (sx, sy, sz),
            (qw, qx, qy, qz, wx, wy, wz, bx, by, bz),
        )


def max_axis_torques(params: AttitudeParams) -> Vec3:
    """The law's torque per unit of normalized torque (ACTUATOR_CONTROL_TARGET), N*m per body
    axis: the largest torque about x, y, z with the collective at hover (airframe estimates)."""
    return (
        accel_capacity(params, (1.0, 0.0, 0.0)) * params.ixx,
        accel_capacity(params, (0.0, 1.0, 0.0)) * params.iyy,
        accel_capacity(params, (0.0, 0.0, 1.0)) * params.izz,
    )
