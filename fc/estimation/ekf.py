"""Attitude estimator: a multiplicative EKF on attitude, gyro bias and accelerometer bias.

State: ``q`` (body -> NED, Hamilton scalar first), gyro bias ``b_g`` (rad/s, body FRD) and
accelerometer bias ``b_a`` (m/s^2, body FRD). Error state (9): the attitude error ``d_theta``
as a small rotation in the *world* frame (``q_true = exp(d_theta) * q``), ``d_b_g``, ``d_b_a``.

Two rates, so that it fits the flight controller's loop:

- every IMU sample (`update_imu`, plain floats): ``q <- q * exp((gyro - b_g) dt)``, and the
  window sums the fusion needs: ``sum R_i f_i`` (specific force rotated to the world with the
  attitude of its own sample), ``sum R_i``, and the same for the magnetometer;
- every ``EKF2_PREDICT_US`` (`_fuse`, numpy 9x9): covariance prediction over the window
  (world-frame error: ``d_theta' = -R d_b_g``, so ``Phi_theta,bg = -sum R_i dt`` and the gyro
  noise is isotropic), then the gravity observation and the magnetic heading.

Gravity observation (the window mean, in the world frame): ``z = mean(R_i f_i)`` predicts
``(0, 0, -g) + R_mean b_a``; ``H = [[g_f]x, 0, R_mean]`` with ``g_f = (0, 0, -g)``. It is
rejected (and counted, and the caller told) when the accelerometer clipped in the window, when
``| |z| - g |`` exceeds ``ATT_ACC_REJ`` (the body accelerates: thrust or free fall, not gravity),
or when an innovation component exceeds ``EKF2_GRAV_GATE`` standard deviations. While rejected
the attitude is carried by the gyro alone and its covariance grows.

Magnetic heading: ``m_w = mean(R_i m_i)``; the innovation is the heading of its horizontal part
minus ``EKF2_MAG_DECL``; ``H_theta = (mN mD / h^2, mE mD / h^2, -1)``. Rejected as a magnetic
disturbance when the field strength or inclination leave the reference (learned at start-up)
by more than ``EKF2_MAG_CHK_STR`` / ``EKF2_MAG_CHK_INC``, or the innovation leaves
``EKF2_MAG_GATE`` standard deviations.

Observability, stated once (docs/ESTIMATION.md has the numbers): while the body holds one
attitude, a horizontal accelerometer bias ``b`` and a tilt of ``b / g`` give the same readings;
rotation through several attitudes separates them, and then ``b_a`` is learned.

The estimator never returns a NaN attitude: inputs are checked by the caller
(fc/estimation/sensor_input.py) and a non-finite result of a fusion is discarded (the state
before it kept, the covariance reset to its initial value, counted in ``numeric_resets``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fc.estimation.params import EstimatorParams

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

GRAVITY = 9.80665
#: the heading needs the tilt: no magnetometer fusion while the tilt is this uncertain (rad^2)
_MAG_TILT_VAR_MAX = math.radians(5.0) ** 2
#: an empty window (see AttitudeEkf._clear_window)
_EMPTY_WINDOW = (0.0,) * 9 + (0.0, 0.0, 0.0, 0, 0.0, 0.0, 0.0, 0, 0.0, 0, 0.0)
#: series of cos(a/2) = 1 - a^2/8 + a^4/384 - a^6/46080 and sin(a/2)/a = 1/2 - a^2/48 +
#: a^4/3840 - a^6/645120
_C4, _C6 = 1.0 / 384.0, 1.0 / 46080.0
_S2, _S4, _S6 = 1.0 / 48.0, 1.0 / 3840.0, 1.0 / 645120.0


@dataclass
class FusionStatus:
    """What the last fusion did (for events and logs)."""

    accel_used: bool = False
    accel_reason: str = ""  # why it was rejected ("" when used)
    mag_used: bool = False
    mag_reason: str = ""


def tilt_from_accel(f: Vec3) -> tuple[float, float]:
    """(roll, pitch), rad, of a body at rest whose accelerometer reads ``f`` (FRD, m/s^2)."""
    return math.atan2(-f[1], -f[2]), math.atan2(f[0], math.hypot(f[1], f[2]))


def attitude_from_accel_mag(f: Vec3, m: Vec3, declination_rad: float) -> Quat:
    """The attitude (body -> NED) of a body at rest from one accelerometer and one
    magnetometer reading (body FRD); yaw from the horizontal field and the declination."""
    roll, pitch = tilt_from_accel(f)
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    # R_tilt = Ry(pitch) Rx(roll): body -> a level frame with the body's heading
    mx = cp * m[0] + sp * sr * m[1] + sp * cr * m[2]
    my = cr * m[1] - sr * m[2]
    yaw = declination_rad - math.atan2(my, mx)
    return _from_euler(roll, pitch, yaw)


def _from_euler(roll: float, pitch: float, yaw: float) -> Quat:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def _quad(P: list[list[float]], a: float, b: float, c: float) -> float:
    """``v^T P[6:9, 6:9] v`` for ``v = (a, b, c)`` (the accelerometer-bias block)."""
    p6, p7, p8 = P[6], P[7], P[8]
    return (a * a * p6[6] + b * b * p7[7] + c * c * p8[8]
            + 2.0 * (a * b * p6[7] + a * c * p6[8] + b * c * p7[8]))


def _left_turn(dq: Quat, q: Quat) -> Quat:
    """``dq * q`` (a world-frame turn of ``q``), normalized."""
    aw, ax, ay, az = dq
    bw, bx, by, bz = q
    w = aw * bw - ax * bx - ay * by - az * bz
    x = aw * bx + ax * bw + ay * bz - az * by
    y = aw * by - ax * bz + ay * bw + az * bx
    z = aw * bz + ax * by - ay * bx + az * bw
    k = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
    return (w * k, x * k, y * k, z * k)


class AttitudeEkf:
    """The estimator (module docstring). Pure: no clock, no socket; time comes as ``dt``.

    Args:
        params: the tuning (PX4 names, fc/estimation/params.py).
        q0: initial attitude (body -> NED); None: set by `initialize` from the first readings.
        gyro_bias0: initial gyro bias, rad/s.
        accel_bias0: initial accelerometer bias, m/s^2.
        attitude_sigma0: initial 1-sigma attitude uncertainty, rad (each axis).
    """

    def __init__(self, params: EstimatorParams | None = None, q0: Quat | None = None,
                 gyro_bias0: Vec3 = (0.0, 0.0, 0.0), accel_bias0: Vec3 = (0.0, 0.0, 0.0),
                 attitude_sigma0: float = 0.05) -> None:
        self.p = params or EstimatorParams()
        self.q: Quat = q0 if q0 is not None else (1.0, 0.0, 0.0, 0.0)
        self.initialized = q0 is not None
        self.bg = list(gyro_bias0)
        self.ba = list(accel_bias0)
        self._sigma0 = attitude_sigma0
        self._P = self._initial_covariance()
        self.status = FusionStatus()
        self.fusions = 0
        self.accel_rejections = 0
        self.mag_rejections = 0
        self.numeric_resets = 0
        self.alignments = 0  # exact re-alignments of tilt or heading (start, clipped gyro)
        self.clipped_samples = 0
        self._realign = False  # a clipped gyro: align tilt and heading at the next chance
        self._g_prev: Vec3 | None = None  # the previous gyro sample (trapezoid)
        self.mag_strength_ref: float | None = None  # gauss, from the first reading
        self.mag_inclination_ref: float | None = None  # rad, once the tilt is known
        self._clear_window()
        self._t_window = 0.0
        self._fuse_period = self.p.predict_us * 1e-6
        self._fuse_due = self._fuse_period - 1e-9

    def set_params(self, params: EstimatorParams) -> None:
        """New tuning in flight (a PARAM_SET): the state and covariance are kept; the next
        fusion uses the new values (a new ``EKF2_PREDICT_US`` from the next window)."""
        self.p = params
        self._fuse_period = params.predict_us * 1e-6
        self._fuse_due = self._fuse_period - 1e-9

    def _initial_covariance(self) -> list[list[float]]:
        p = self.p
        d = [self._sigma0 ** 2] * 3 + [p.gbias_init ** 2] * 3 + [p.abias_init ** 2] * 3
        return [[d[i] if i == j else 0.0 for j in range(9)] for i in range(9)]

    @property
    def P(self) -> np.ndarray:
        """The error-state covariance (9x9: attitude rad^2 in the world frame, gyro bias,
        accelerometer bias), a copy."""
        return np.array(self._P)

    def _clear_window(self) -> None:
        # the window sums, one tuple (the per-sample step unpacks and repacks it: cheaper than
        # twenty attribute updates): sum R_i (9, row-major), sum R_i f_i, accel samples,
        # sum R_i m_i, mag samples, sum dt, samples, rad turned about the world vertical
        self._w = _EMPTY_WINDOW
        self._clipped = False

    # -- start-up ----------------------------------------------------------------------------
    def initialize(self, accel: Vec3, mag: Vec3 | None) -> None:
        """Attitude from one accelerometer (and magnetometer) reading at rest; the reference
        field strength and inclination for the disturbance checks from the same reading."""
        decl = math.radians(self.p.mag_decl_deg)
        if mag is None:
            r, pch = tilt_from_accel(accel)
            self.q = _from_euler(r, pch, 0.0)
        else:
            self.q = attitude_from_accel_mag(accel, mag, decl)
            self._learn_mag_ref(mag)
        self.initialized = True
        self._P = self._initial_covariance()
        self._clear_window()

    def _learn_mag_ref(self, mag: Vec3) -> None:
        s = math.sqrt(mag[0] ** 2 + mag[1] ** 2 + mag[2] ** 2)
        if s > 0.0:
            self.mag_strength_ref = s  # the inclination waits for a known tilt (`_fuse`)

    def _to_world(self, v: Vec3) -> Vec3:
        w, x, y, z = self.q
        a, b, c = v
        return (
            (1 - 2 * (y * y + z * z)) * a + 2 * (x * y - w * z) * b + 2 * (x * z + w * y) * c,
            2 * (x * y + w * z) * a + (1 - 2 * (x * x + z * z)) * b + 2 * (y * z - w * x) * c,
            2 * (x * z - w * y) * a + 2 * (y * z + w * x) * b + (1 - 2 * (x * x + y * y)) * c,
        )

    # -- every IMU sample --------------------------------------------------------------------
    def update_imu(self, gyro: Vec3, accel: Vec3 | None, dt: float, mag: Vec3 | None = None,
                   accel_clipped: bool = False, gyro_clipped: bool = False) -> bool:
        """One IMU sample (finite values, checked by the caller): gyro rad/s, accel m/s^2,
        optional magnetometer gauss, all body FRD; ``dt`` s since the previous sample.
        ``accel`` None: the accelerometer sample is missing (gyro only).

        ``gyro_clipped``: the gyro sat at its full scale; the true rate may have been anything
        beyond, so the next fusion whose accelerometer reads about g aligns tilt and heading
        afresh (the gate would refuse the truth after a large unseen rotation).

        Returns True when a fusion ran with this sample (see ``status``).
        """
        if gyro_clipped:
            # the true rate may have been anything beyond full scale: the attitude is not
            # known any more; the next fusion aligns tilt (and then heading) afresh
            self.clipped_samples += 1
            self._realign = True
            # the window so far was seen with an attitude error that the unseen rotation has
            # changed: start a fresh one after the clipped samples
            T = self._t_window
            self._clear_window()
            self._t_window = T
        b0, b1, b2 = self.bg
        g0, g1, g2 = gyro
        hp = self._g_prev
        self._g_prev = gyro
        if hp is not None:
            # the rate over the interval: the mean of its two end samples (trapezoid, second
            # order for a sampled rate; the end sample alone leads the attitude while the body
            # accelerates, by half the rate change times the interval: 0.36 deg on a 720 deg/s
            # step at 1 kHz, given back while it brakes)
            g0, g1, g2 = 0.5 * (g0 + hp[0]), 0.5 * (g1 + hp[1]), 0.5 * (g2 + hp[2])
        ax = (g0 - b0) * dt
        ay = (g1 - b1) * dt
        az = (g2 - b2) * dt
        # q * exp(w dt): the rotation of angle a = |w| dt about w; cos(a/2) and sin(a/2)/a by
        # their series below 0.1 rad (error < 1e-15; a 1 kHz gyro's full scale is 0.035 rad)
        a2 = ax * ax + ay * ay + az * az
        if a2 < 0.01:
            c = 1.0 - a2 * (0.125 - a2 * (_C4 - a2 * _C6))
            s = 0.5 - a2 * (_S2 - a2 * (_S4 - a2 * _S6))
        else:
            a = math.sqrt(a2)
            s = math.sin(0.5 * a) / a
            c = math.cos(0.5 * a)
        dx, dy, dz = ax * s, ay * s, az * s
        qw, qx, qy, qz = self.q
        # unit times unit: the norm drifts by round-off only; renormalized at each fusion
        nw = qw * c - qx * dx - qy * dy - qz * dz
        nx = qw * dx + qx * c + qy * dz - qz * dy
        ny = qw * dy - qx * dz + qy * c + qz * dx
        nz = qw * dz + qx * dy - qy * dx + qz * c
        self.q = (nw, nx, ny, nz)
        # rotation matrix of the new attitude (body -> world)
        x2, y2, z2 = nx + nx, ny + ny, nz + nz
        xx, yy, zz = nx * x2, ny * y2, nz * z2
        xy, xz, yz = nx * y2, nx * z2, ny * z2
        wx, wy, wz = nw * x2, nw * y2, nw * z2
        r00, r01, r02 = 1.0 - (yy + zz), xy - wz, xz + wy
        r10, r11, r12 = xy + wz, 1.0 - (xx + zz), yz - wx
        r20, r21, r22 = xz - wy, yz + wx, 1.0 - (xx + yy)
        (s00, s01, s02, s10, s11, s12, s20, s21, s22, fx, fy, fz, na, mx, my, mz, nm, t_sum, n_r,
         rot) = self._w
        # the turn about the world vertical: a gyro scale-factor error becomes heading error
        d = r20 * ax + r21 * ay + r22 * az
        rot += d if d > 0.0 else -d
        if accel is not None:
            f0, f1, f2 = accel
            fx += r00 * f0 + r01 * f1 + r02 * f2
            fy += r10 * f0 + r11 * f1 + r12 * f2
            fz += r20 * f0 + r21 * f1 + r22 * f2
            na += 1
            if accel_clipped:
                self._clipped = True
        if mag is not None:
            m0, m1, m2 = mag
            mx += r00 * m0 + r01 * m1 + r02 * m2
            my += r10 * m0 + r11 * m1 + r12 * m2
            mz += r20 * m0 + r21 * m1 + r22 * m2
            nm += 1
        self._w = (s00 + r00, s01 + r01, s02 + r02, s10 + r10, s11 + r11, s12 + r12,
                   s20 + r20, s21 + r21, s22 + r22, fx, fy, fz, na, mx, my, mz, nm, t_sum + dt,
                   n_r + 1, rot)
        t = self._t_window + dt
        if t >= self._fuse_due:
            self._t_window = 0.0
            self._fuse()
            return True
        self._t_window = t
        return False

    # -- every fusion period -----------------------------------------------------------------
    def _fuse(self) -> None:
        # plain floats on a 9x9 list of rows (P), the observations' sparsity written out: a
        # fusion is about 1,500 float operations, cheaper than ~30 numpy calls on 3x3 and 9x9
        # arrays (each a microsecond or more of call overhead) and no allocation of arrays
        p = self.p
        (r00, r01, r02, r10, r11, r12, r20, r21, r22, fx, fy, fz, n_a, mx, my, mz, n_m, T, n_r,
         rot) = self._w
        if n_r == 0 or T <= 0.0:
            self._clear_window()
            return
        qw, qx, qy, qz = self.q
        k = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        self.q = (qw * k, qx * k, qy * k, qz * k)
        q_before, bg_before, ba_before = self.q, list(self.bg), list(self.ba)
        P = self._P
        k = 1.0 / n_r
        # the window's mean rotation matrix (rows)
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = (
            r00 * k, r01 * k, r02 * k, r10 * k, r11 * k, r12 * k, r20 * k, r21 * k, r22 * k)
        # covariance prediction over the window: d_theta += A d_bg, A = -sum(R_i) dt, i.e.
        # P <- Phi P Phi^T with Phi = [[I, A, 0], [0, I, 0], [0, 0, I]]: rows 0-2 first, then
        # columns 0-2 of the result
        a00, a01, a02 = -T * r00, -T * r01, -T * r02
        a10, a11, a12 = -T * r10, -T * r11, -T * r12
        a20, a21, a22 = -T * r20, -T * r21, -T * r22
        P3, P4, P5 = P[3], P[4], P[5]
        P0, P1, P2 = P[0], P[1], P[2]
        for j in range(9):
            u, v, w = P3[j], P4[j], P5[j]
            P0[j] += a00 * u + a01 * v + a02 * w
            P1[j] += a10 * u + a11 * v + a12 * w
            P2[j] += a20 * u + a21 * v + a22 * w
        for row in P:
            u, v, w = row[3], row[4], row[5]
            row[0] += a00 * u + a01 * v + a02 * w
            row[1] += a10 * u + a11 * v + a12 * w
            row[2] += a20 * u + a21 * v + a22 * w
        q_g = p.gyr_noise ** 2 * T
        q_bg = p.gyr_b_noise ** 2 * T
        q_ba = p.acc_b_noise ** 2 * T
        # the gyro's scale-factor error: a heading uncertainty proportional to the angle turned
        # about the vertical (0.5 % of a 180 deg yaw step is 0.9 deg)
        q_h = q_g + (p.gyr_scale * rot) ** 2
        P0[0] += q_g
        P1[1] += q_g
        P2[2] += q_h
        P3[3] += q_bg
        P4[4] += q_bg
        P5[5] += q_bg
        P[6][6] += q_ba
        P[7][7] += q_ba
        P[8][8] += q_ba
        st = FusionStatus()
        grav = False  # the gravity observation passed and is fused linearly
        mag_meas: tuple[float, float, float, float] | None = None  # (h0, h1, y, r)
        align: tuple[float, float, float] | None = None  # bias-corrected mean specific force
        yaw_turn: float | None = None
        g = GRAVITY
        y0 = y1 = y2 = r_acc = 0.0
        h2 = 0.0
        # gravity: z = mean(R_i f_i) against (0, 0, -g) + R_mean b_a
        if n_a > 0:
            na = n_a
            b0, b1, b2 = self.ba
            y0 = fx / na - (r00 * b0 + r01 * b1 + r02 * b2)
            y1 = fy / na - (r10 * b0 + r11 * b1 + r12 * b2)
            y2 = fz / na + g - (r20 * b0 + r21 * b1 + r22 * b2)
            # magnitude of the bias-corrected specific force: g when only gravity is felt
            zn = math.sqrt(y0 * y0 + y1 * y1 + (y2 - g) ** 2)
            r_acc = (p.acc_noise_sample ** 2) / na + (p.grav_noise * g) ** 2
            # H = [[g_f]x, 0, R_mean] with g_f = (0, 0, -g): row 0 = (0, g, 0, 0,0,0, R row 0),
            # row 1 = (-g, 0, 0, 0,0,0, R row 1), row 2 = (0, 0, 0, 0,0,0, R row 2); its
            # innovation variance's diagonal, for the gates
            s00 = (g * g * P1[1] + 2.0 * g * (r00 * P1[6] + r01 * P1[7] + r02 * P1[8])
                   + _quad(P, r00, r01, r02))
            s11 = (g * g * P0[0] - 2.0 * g * (r10 * P0[6] + r11 * P0[7] + r12 * P0[8])
                   + _quad(P, r10, r11, r12))
            s22 = _quad(P, r20, r21, r22)
            # the vertical component sees a tilt error only to second order (g theta^2 / 2):
            # without this term a large error (a bad start) would never pass the gate
            tilt_var = P0[0] + P1[1]
            gg = p.grav_gate * p.grav_gate
            tilt_unknown = tilt_var > _MAG_TILT_VAR_MAX
            if self._realign and not self._clipped and abs(zn - g) <= p.acc_rej:
                st.accel_reason = "gyro clipped: realigned"
                align = (y0, y1, y2 - g)
                self._realign = False
                for row in P:
                    row[2] = 0.0
                P2[:] = [0.0] * 9
                P2[2] = 1.0  # heading unknown: the magnetometer aligns it next
            elif self._clipped:
                st.accel_reason = "accel clipping"
            elif abs(zn - g) > p.acc_rej:
                st.accel_reason = f"accel {zn:.1f} m/s^2, not g"
            elif (y0 * y0 > gg * (s00 + r_acc) or y1 * y1 > gg * (s11 + r_acc)
                  or y2 * y2 > gg * (s22 + r_acc + 0.5 * (g * tilt_var) ** 2)):
                st.accel_reason = "gravity gate"
            else:
                st.accel_used = True
                if tilt_unknown:
                    # aligning: turn the estimate so that the measured gravity is vertical,
                    # exactly (a linear update from a large error leaves a residual that the
                    # accelerometer bias would then absorb); the bias is learned afterwards
                    align = (y0, y1, y2 - g)
                else:
                    grav = True
        # magnetic heading
        if n_m > 0:
            nm = n_m
            mx, my, mz = mx / nm, my / nm, mz / nm
            h2 = mx * mx + my * my
            strength = math.sqrt(h2 + mz * mz)
            inc = math.atan2(mz, math.sqrt(h2))
            tilt_known = P0[0] + P1[1] <= _MAG_TILT_VAR_MAX
            if self.mag_strength_ref is None:
                self.mag_strength_ref = strength
            if self.mag_inclination_ref is None and tilt_known and st.accel_used:
                self.mag_inclination_ref = inc
            ref_s = self.mag_strength_ref
            ref_i = inc if self.mag_inclination_ref is None else self.mag_inclination_ref
            if not tilt_known:
                st.mag_reason = "tilt not known yet"
            elif h2 < 1e-8:
                st.mag_reason = "no horizontal field"
            elif abs(strength - ref_s) > p.mag_chk_str:
                st.mag_reason = f"field {strength:.2f} G, not {ref_s:.2f}"
            elif abs(inc - ref_i) > math.radians(p.mag_chk_inc_deg):
                st.mag_reason = (f"inclination {math.degrees(inc):.0f} deg, not "
                                 f"{math.degrees(ref_i):.0f}")
            else:
                yh = math.atan2(my, mx) - math.radians(p.mag_decl_deg)
                yh = (yh + math.pi) % (2.0 * math.pi) - math.pi
                # the full sensitivity, tilt terms (mN mD / h^2, mE mD / h^2) included: a tilt
                # error shifts the measured heading by about tan(inclination) times itself,
                # and S must know it. The gain on tilt and accelerometer bias is then cut
                # (heading-only gain, covariance in Joseph form): a heading error is never
                # explained as a tilt (with a compensating accelerometer bias the two are
                # indistinguishable at rest), as PX4's heading fusion keeps mag off tilt.
                # h = (mN mD / h^2, mE mD / h^2, -1, 0, ...)
                hm0 = mx * mz / h2
                hm1 = my * mz / h2
                r_mag = (p.mag_noise ** 2) / (h2 * nm) + p.head_noise ** 2
                s_m = (hm0 * hm0 * P0[0] + hm1 * hm1 * P1[1] + P2[2]
                       + 2.0 * (hm0 * hm1 * P0[1] - hm0 * P0[2] - hm1 * P1[2]) + r_mag)
                if yh * yh > p.mag_gate * p.mag_gate * s_m:
                    st.mag_reason = f"heading off {math.degrees(yh):.0f} deg"
                elif P2[2] > _MAG_TILT_VAR_MAX:
                    # heading unknown (a start without magnetometer, a clipped gyro): align it
                    # exactly, as the tilt is aligned to gravity
                    st.mag_used = True
                    yaw_turn = -yh
                else:
                    st.mag_used = True
                    mag_meas = (hm0, hm1, yh, r_mag)
        if align is not None:
            self.alignments += 1
            self._align_tilt(align, P)
            mag_meas = yaw_turn = None  # their innovation was taken before the turn
        if yaw_turn is not None:
            self.alignments += 1
            half = 0.5 * yaw_turn
            self.q = _left_turn((math.cos(half), 0.0, 0.0, math.sin(half)), self.q)
            for row in P:
                row[2] = 0.0
            P2[:] = [0.0] * 9
            P2[2] = (p.mag_noise / math.sqrt(h2)) ** 2 + p.head_noise ** 2
            mag_meas = None
        if grav or mag_meas is not None:
            # gravity (a 3-vector), then the heading, both innovations taken at the same
            # linearization point: dx accumulates, P shrinks per observation
            dx = [0.0] * 9
            if grav:
                # PHt = P H^T (9x3), column by column from H's sparsity
                c0 = [g * row[1] + r00 * row[6] + r01 * row[7] + r02 * row[8] for row in P]
                c1 = [-g * row[0] + r10 * row[6] + r11 * row[7] + r12 * row[8] for row in P]
                c2 = [r20 * row[6] + r21 * row[7] + r22 * row[8] for row in P]
                # S = H P H^T + r_acc I (symmetric 3x3): H row . PHt column
                s00 = g * c0[1] + r00 * c0[6] + r01 * c0[7] + r02 * c0[8] + r_acc
                s01 = g * c1[1] + r00 * c1[6] + r01 * c1[7] + r02 * c1[8]
                s02 = g * c2[1] + r00 * c2[6] + r01 * c2[7] + r02 * c2[8]
                s11 = -g * c1[0] + r10 * c1[6] + r11 * c1[7] + r12 * c1[8] + r_acc
                s12 = -g * c2[0] + r10 * c2[6] + r11 * c2[7] + r12 * c2[8]
                s22 = r20 * c2[6] + r21 * c2[7] + r22 * c2[8] + r_acc
                # S^-1 by cofactors (S is positive definite: r_acc > 0)
                i00 = s11 * s22 - s12 * s12
                i01 = s02 * s12 - s01 * s22
                i02 = s01 * s12 - s02 * s11
                det = s00 * i00 + s01 * i01 + s02 * i02
                inv = 1.0 / det
                i00 *= inv
                i01 *= inv
                i02 *= inv
                i11 = (s00 * s22 - s02 * s02) * inv
                i12 = (s02 * s01 - s00 * s12) * inv
                i22 = (s00 * s11 - s01 * s01) * inv
                # K = PHt S^-1; dx = K y; P -= K PHt^T
                e0 = i00 * y0 + i01 * y1 + i02 * y2  # S^-1 y
                e1 = i01 * y0 + i11 * y1 + i12 * y2
                e2 = i02 * y0 + i12 * y1 + i22 * y2
                k0 = [0.0] * 9
                k1 = [0.0] * 9
                k2 = [0.0] * 9
                for i in range(9):
                    u, v, w = c0[i], c1[i], c2[i]
                    dx[i] = u * e0 + v * e1 + w * e2
                    k0[i] = u * i00 + v * i01 + w * i02
                    k1[i] = u * i01 + v * i11 + w * i12
                    k2[i] = u * i02 + v * i12 + w * i22
                for i in range(9):
                    a, b, c = k0[i], k1[i], k2[i]
                    row = P[i]
                    for j in range(9):
                        row[j] -= a * c0[j] + b * c1[j] + c * c2[j]
            if mag_meas is not None:
                hm0, hm1, yh, r = mag_meas
                # ph = P h with h = (hm0, hm1, -1, 0, ...)
                ph = [hm0 * row[0] + hm1 * row[1] - row[2] for row in P]
                s_ = hm0 * ph[0] + hm1 * ph[1] - ph[2] + r
                # the gain, cut to heading (and the gyro bias when gravity was fused in the
                # same window: the tilt is known, so a heading residual is no tilt in disguise)
                idx = (2, 5) if st.accel_used else (2,)
                innov = yh - (hm0 * dx[0] + hm1 * dx[1] - dx[2])
                kk = {i: ph[i] / s_ for i in idx}
                for i, ki in kk.items():
                    dx[i] += ki * innov
                # Joseph form for a gain that is not the optimal one: P += s kk kk^T - kk ph^T
                # - ph kk^T (kk is zero off idx)
                for i, ki in kk.items():
                    row = P[i]
                    for j in range(9):
                        row[j] -= ki * ph[j]
                    for j in range(9):
                        P[j][i] -= ph[j] * ki
                    for i2, ki2 in kk.items():
                        P[i][i2] += s_ * ki * ki2
            self._apply(dx)
        # symmetrize
        for i in range(9):
            row = P[i]
            for j in range(i + 1, 9):
                m = 0.5 * (row[j] + P[j][i])
                row[j] = m
                P[j][i] = m
        self.status = st
        self.fusions += 1
        if not st.accel_used and n_a > 0:
            self.accel_rejections += 1
        if not st.mag_used and n_m > 0:
            self.mag_rejections += 1
        q = self.q
        total = sum(map(sum, P))
        if not (math.isfinite(q[0] + q[1] + q[2] + q[3]) and math.isfinite(sum(self.bg))
                and math.isfinite(sum(self.ba)) and math.isfinite(total)
                and P0[0] > 0.0 and P1[1] > 0.0 and P2[2] > 0.0):
            self.q, self.bg, self.ba = q_before, bg_before, ba_before
            self._P = self._initial_covariance()
            self.numeric_resets += 1
        self._clear_window()

    def _align_tilt(self, f_world: Vec3, P: list[list[float]]) -> None:
        """Turn the estimate (about a horizontal axis) so that ``f_world`` (the mean specific
        force in the estimated world frame, bias removed) points straight up, as ``(0, 0,
        -g)``; the tilt uncertainty becomes what one accelerometer reading leaves (its
        bias), correlations cleared."""
        fx, fy, fz = f_world
        n = math.sqrt(fx * fx + fy * fy + fz * fz)
        if n <= 0.0:
            return
        ux, uy, uz = fx / n, fy / n, fz / n  # where -z (up) is seen now
        # rotation taking u to (0, 0, -1): axis u x (0, 0, -1) = (-uy, ux, 0)
        sin_a = math.hypot(ux, uy)
        ang = math.atan2(sin_a, -uz)
        if sin_a > 1e-12:
            ax, ay = -uy / sin_a, ux / sin_a
            h = 0.5 * ang
            sh = math.sin(h)
            self.q = _left_turn((math.cos(h), ax * sh, ay * sh, 0.0), self.q)
        var = (self.p.abias_init / GRAVITY) ** 2
        for i in (0, 1):
            for row in P:
                row[i] = 0.0
            P[i][:] = [0.0] * 9
            P[i][i] = var

    def _apply(self, dx: list[float]) -> None:
        """Inject the error estimate: q <- exp(d_theta) * q, biases += d_b (clamped)."""
        tx, ty, tz = dx[0], dx[1], dx[2]
        a = math.sqrt(tx * tx + ty * ty + tz * tz)
        if a > 1e-12:
            s = math.sin(0.5 * a) / a
            self.q = _left_turn((math.cos(0.5 * a), tx * s, ty * s, tz * s), self.q)
        lg, la = self.p.gyr_b_lim, self.p.abl_lim
        bg, ba = self.bg, self.ba
        for i in range(3):
            bg[i] = min(lg, max(-lg, bg[i] + dx[3 + i]))
            ba[i] = min(la, max(-la, ba[i] + dx[6 + i]))

    # -- outputs -----------------------------------------------------------------------------
    def rates(self, gyro: Vec3) -> Vec3:
        """Body rates for control: the gyro minus the estimated bias, rad/s FRD."""
        bg = self.bg
        return (gyro[0] - bg[0], gyro[1] - bg[1], gyro[2] - bg[2])

    @property
    def attitude_sigma(self) -> Vec3:
        """1-sigma attitude uncertainty about world N, E, D, rad."""
        d = np.sqrt(np.clip(np.diag(self.P)[0:3], 0.0, None))
        return (float(d[0]), float(d[1]), float(d[2]))
