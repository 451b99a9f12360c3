"""PX4 v1.16.1's multicopter chain end to end (``ATT_CONTROLLER = 1``), pure: gyro pipeline,
attitude control, rate control, yaw-torque low pass, control allocation, motor output.

One :meth:`Px4Chain.update` is one PX4 cycle, in PX4's order:

1. ``VehicleAngularVelocity`` (:class:`GyroPipeline`): per axis the raw gyro through the
   notches ``IMU_GYRO_NF0/NF1`` (off by default), then the 2nd-order ``LowPassFilter2p`` at
   ``IMU_GYRO_CUTOFF`` (40 Hz): that filtered rate feeds P, I and D. The angular acceleration
   is the difference of the *filtered* rate over the sample interval through a 1st-order
   ``AlphaFilter`` at ``IMU_DGYRO_CUTOFF`` (30 Hz). Filters are designed for the sample rate
   (the mean of the intervals) and reset when it moves by more than 1 %, as PX4 does.
2. ``mc_att_control`` (:class:`fc.control.px4.attitude.AttitudeControl`): the rate setpoint.
3. ``mc_rate_control``: the saturation flags the allocator last published are applied, then
   :class:`fc.control.px4.rate.RateControl` (dt clamped to [0.125 ms, 20 ms] as PX4), then
   the yaw torque through an ``AlphaFilter`` at ``MC_YAW_TQ_CUTOFF`` (2 Hz).
4. ``control_allocator`` (:class:`fc.control.px4.allocation.SequentialDesaturation`):
   ``(torque, thrust (0, 0, -collective))`` to motor commands, clipped to [0, 1]; its status
   (unallocated torque -> PX4's positive/negative saturation flags, none when the torque was
   achieved) is published at most every 5 ms, and the rate controller reads it next cycle.
5. Motor output (PX4's ``FunctionMotors``): ``THR_MDL_FAC`` (0: the command as allocated).

Collective: PX4's normalized thrust is the motor command at zero torque. The project's wire
convention is a fraction of the maximum total thrust; :func:`collective_command` converts with
the vehicle's motor model (the value PX4's hover-thrust estimate learns at hover), so both laws
fly at the same rotor speeds.

What is not modelled: PX4 runs the attitude loop at the estimator's rate and the rate loop at
the gyro rate (``IMU_GYRO_RATEMAX`` 400 Hz); here both run at the caller's control rate. Within
one cycle PX4's rate loop runs first (``mc_rate_control`` on the gyro sample, before
``mc_att_control`` gets EKF2's attitude of that sample): ``ATT_PX4_ORDER = 1`` flies the rate
loop on the previous cycle's rate setpoint as PX4 does (measured against the firmware,
docs/CONTROL.md); the default 0 keeps both in one cycle. No
battery scaling (``MC_BAT_SCALE_EN`` 0), no slew limits (``CA_R*_SLEW`` 0), no land detector
(``landed`` is the caller's).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from fc.control.px4.allocation import AllocationResult, SequentialDesaturation
from fc.control.px4.attitude import AttitudeControl
from fc.control.px4.rate import RateControl
from fc.estimation.gyro_filters import AlphaFilter, LowPassFilter2p, NotchFilter
from fc.params.table import AttitudeParams
from geometry.quaternion import Quat, Vec3

__all__ = ["ChainOutput", "GyroPipeline", "Px4Chain", "collective_command"]

_STATUS_INTERVAL_S = 0.005  # ControlAllocator publishes its status at most every 5 ms
_RATE_DT_MIN, _RATE_DT_MAX = 0.000125, 0.02  # MulticopterRateControl's dt guard
_GYRO_DT_MIN, _GYRO_DT_MAX = 0.00002, 0.02  # VehicleAngularVelocity's interval guard
_FLT_EPSILON = 1.1920929e-07


def collective_command(params: AttitudeParams, thrust_fraction: float) -> float:
    """PX4's normalized collective for a thrust of ``thrust_fraction`` of the maximum total
    thrust, on the vehicle's motor model (``omega = w_idle + (w_max - w_idle) u``,
    ``T ~ omega^2``), through the inverse of ``THR_MDL_FAC``'s output curve; in [0, 1]."""
    f = min(max(thrust_fraction, 0.0), 1.0)
    span = params.omega_max - params.omega_idle
    u = (math.sqrt(f) * params.omega_max - params.omega_idle) / span
    u = min(max(u, 0.0), 1.0)
    a = params.px4_thr_mdl_fac
    return a * u * u + (1.0 - a) * u if a > _FLT_EPSILON else u


def _thrust_model(u: float, a: float) -> float:
    """PX4 FunctionMotors::updateValues: ``rel_thrust = a x^2 + (1 - a) x`` solved for ``x``."""
    if not (_FLT_EPSILON < a <= 1.0):
        return u
    b = 1.0 - a
    t1 = b / (2.0 * a)
    t2 = b * b / (4.0 * a * a)
    if u > _FLT_EPSILON:
        return -t1 + math.sqrt(t2 + u / a)
    if u < -_FLT_EPSILON:
        return t1 - math.sqrt(t2 - u / a)
    return u


class GyroPipeline:
    """PX4's ``VehicleAngularVelocity`` filtering (no calibration or bias: the caller's gyro is
    the calibrated one). :meth:`update` takes one raw sample and its interval and returns
    ``(rate, angular_acceleration)``, rad/s and rad/s^2, body FRD."""

    def __init__(self, params: AttitudeParams) -> None:
        self.params = params
        self.sample_rate_hz = 0.0
        self._dt_mean = 0.0
        self._lp = [LowPassFilter2p() for _ in range(3)]
        self._nf0 = [NotchFilter() for _ in range(3)]
        self._nf1 = [NotchFilter() for _ in range(3)]
        self._acc = [AlphaFilter() for _ in range(3)]
        self._prev = [0.0, 0.0, 0.0]
        self._last_acc: Vec3 = (0.0, 0.0, 0.0)

    def reset(self) -> None:
        """Forget the sample rate: the next sample redesigns and restarts every filter."""
        self.sample_rate_hz = 0.0
        self._dt_mean = 0.0
        self._last_acc = (0.0, 0.0, 0.0)

    def _reset_filters(self, raw: Vec3) -> None:
        """PX4's ResetFilters at ``sample_rate_hz``, on the raw sample."""
        p, fs = self.params, self.sample_rate_hz
        for i in range(3):
            self._lp[i].set_cutoff_frequency(fs, p.px4_gyro_cutoff_hz)
            self._lp[i].reset(raw[i])
            self._nf0[i].set_parameters(fs, p.px4_gyro_nf0_frq_hz, p.px4_gyro_nf0_bw_hz)
            self._nf0[i].reset()
            self._nf1[i].set_parameters(fs, p.px4_gyro_nf1_frq_hz, p.px4_gyro_nf1_bw_hz)
            self._nf1[i].reset()
            acc = self._acc[i]
            if p.px4_dgyro_cutoff_hz > 0.0 and acc.set_cutoff_freq(fs, p.px4_dgyro_cutoff_hz):
                acc.reset(self._last_acc[i])
            else:
                acc.set_alpha(1.0)  # disabled
            self._prev[i] = raw[i]

    def update(self, gyro: Vec3, dt: float) -> tuple[Vec3, Vec3]:
        dt_c = min(max(dt, _GYRO_DT_MIN), _GYRO_DT_MAX)
        if self.sample_rate_hz <= 0.0:
            self._dt_mean = dt_c
            self.sample_rate_hz = 1.0 / dt_c
            self._reset_filters(gyro)
        else:
            self._dt_mean += 0.02 * (dt_c - self._dt_mean)  # the sensor's mean rate
            fs = 1.0 / self._dt_mean
            if abs(fs - self.sample_rate_hz) > 0.01 * fs:
                self.sample_rate_hz = fs
                self._reset_filters(gyro)
        inv_dt = 1.0 / dt_c
        rate = [0.0, 0.0, 0.0]
        acc = [0.0, 0.0, 0.0]
        for i in range(3):
            x = gyro[i]
            if self._nf0[i].notch_freq_hz > 0.0:
                x = self._nf0[i].apply(x)
            if self._nf1[i].notch_freq_hz > 0.0:
                x = self._nf1[i].apply(x)
            x = self._lp[i].apply(x)
            rate[i] = x
            acc[i] = self._acc[i].update((x - self._prev[i]) * inv_dt)
            self._prev[i] = x
        a: Vec3 = (acc[0], acc[1], acc[2])
        self._last_acc = a
        return (rate[0], rate[1], rate[2]), a


@dataclass(frozen=True)
class ChainOutput:
    """One cycle of the chain. ``motors`` [0, 1] PX4 order (what goes to the ESCs);
    ``torque_sp`` normalized roll/pitch/yaw torque (after the yaw low pass); ``thrust_sp``
    normalized collective; ``rate_sp`` and ``rate`` (filtered) rad/s; ``angular_accel``
    rad/s^2; ``allocation`` the allocator's result."""

    motors: tuple[float, float, float, float]
    torque_sp: Vec3
    thrust_sp: float
    rate_sp: Vec3
    rate: Vec3
    angular_accel: Vec3
    allocation: AllocationResult

    @property
    def saturated(self) -> bool:
        return not self.allocation.torque_achieved


class Px4Chain:
    """PX4 v1.16.1's multicopter chain; see the module docstring. Pure: the caller gives the
    attitude, the raw gyro, the target, the interval and the collective each cycle."""

    def __init__(self, params: AttitudeParams) -> None:
        self.params = params
        self.gyro = GyroPipeline(params)
        self.attitude = AttitudeControl(params)
        self.rate = RateControl(params)
        self.allocator = SequentialDesaturation(params)
        if self.allocator.n != 4:
            raise ValueError("the chain drives a quadrotor (4 rotors)")
        self._yaw_lpf = AlphaFilter()
        self._yaw_lpf.set_cutoff(params.px4_yaw_tq_cutoff_hz)
        self._t = 0.0
        self._t_status = -math.inf
        self._pending: tuple[tuple[bool, bool, bool], tuple[bool, bool, bool]] | None = None
        self._rate_sp_prev: Vec3 | None = None  # ATT_PX4_ORDER 1: the setpoint of last cycle

    def reset(self) -> None:
        """Disarm/arm: integrator, filters, the yaw low pass and the allocator status cleared."""
        self.gyro.reset()
        self.rate.reset_integral()
        self.rate.set_saturation_status((False,) * 3, (False,) * 3)  # type: ignore[arg-type]
        self._yaw_lpf.reset(0.0)
        self._t = 0.0
        self._t_status = -math.inf
        self._pending = None
        self._rate_sp_prev = None

    @property
    def integral(self) -> Vec3:
        """The rate integrator, normalized torque."""
        i = self.rate.integral
        return (i[0], i[1], i[2])

    def update(
        self,
        q: Quat,
        gyro: Vec3,
        q_target: Quat,
        dt: float,
        collective: float,
        yawspeed_sp: float = math.nan,
        landed: bool = False,
    ) -> ChainOutput:
        """One PX4 cycle.

        Args:
            q: attitude estimate (body->world, either sign; normalized here).
            gyro: raw body rates, rad/s, FRD (filtered here, as PX4 filters its gyro).
            q_target: attitude setpoint (either sign; normalized here).
            dt: time since the last cycle, s.
            collective: PX4's normalized collective thrust in [0, 1]
                (:func:`collective_command` converts a fraction of max thrust).
            yawspeed_sp: yaw-rate feed-forward about world z, rad/s (NaN: none).
            landed: PX4's land-detector state (no integration while landed).

        Raises:
            ValueError: on a zero or non-finite quaternion, a non-finite gyro, ``dt`` < 0 or
                not finite.
        """
        q = _unit(q, "attitude")
        qt = _unit(q_target, "target")
        if not (math.isfinite(dt) and dt >= 0.0):
            raise ValueError(f"dt must be finite and >= 0, got {dt}")
        if not all(math.isfinite(g) for g in gyro):
            raise ValueError(f"gyro sample not finite: {gyro}")
        rate, accel = self.gyro.update(gyro, dt)
        rate_sp = self.attitude.update(q, qt, yawspeed_sp)
        if self.params.px4_module_order:
            # PX4's order: mc_rate_control ran on this gyro sample before mc_att_control had
            # EKF2's attitude of it, so the rate loop flies the previous cycle's setpoint
            rate_sp, self._rate_sp_prev = (self._rate_sp_prev or rate_sp), rate_sp
        if self._pending is not None:
            self.rate.set_saturation_status(*self._pending)
            self._pending = None
        dt_r = min(max(dt, _RATE_DT_MIN), _RATE_DT_MAX)
        tq = self.rate.update(rate, rate_sp, accel, dt_r, landed)
        tz = self._yaw_lpf.update_dt(tq[2], dt_r)
        torque: Vec3 = (
            tq[0] if math.isfinite(tq[0]) else 0.0,
            tq[1] if math.isfinite(tq[1]) else 0.0,
            tz if math.isfinite(tz) else 0.0,
        )
        thrust = min(max(collective, 0.0), 1.0) if math.isfinite(collective) else 0.0
        res = self.allocator.allocate((torque[0], torque[1], torque[2], 0.0, 0.0, -thrust))
        self._t += dt
        if self._t - self._t_status >= _STATUS_INTERVAL_S - 1e-9:
            self._t_status = self._t
            un = res.unallocated
            if res.torque_achieved:
                flags = ((False, False, False), (False, False, False))
            else:
                flags = (
                    (un[0] > _FLT_EPSILON, un[1] > _FLT_EPSILON, un[2] > _FLT_EPSILON),
                    (un[0] < -_FLT_EPSILON, un[1] < -_FLT_EPSILON, un[2] < -_FLT_EPSILON),
                )
            self._pending = flags
        a = self.params.px4_thr_mdl_fac
        m = res.motors
        motors = (
            _thrust_model(m[0], a), _thrust_model(m[1], a),
            _thrust_model(m[2], a), _thrust_model(m[3], a),
        )
        return ChainOutput(motors, torque, thrust, rate_sp, rate, accel, res)


def _unit(q: Quat, what: str) -> Quat:
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not 1e-12 < n < math.inf:
        raise ValueError(f"{what} quaternion is zero or not finite: {q}")
    return (w / n, x / n, y / n, z / n)
