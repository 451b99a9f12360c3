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
_DIAG = (np.arange(9), np.arange(9))
_DIAG3 = (np.arange(3), np.arange(3))
#: the magnetic heading corrects heading and gyro bias only, never tilt or accelerometer bias
#: the heading needs the tilt: no magnetometer fusion while the tilt is this uncertain (rad^2)
_MAG_TILT_VAR_MAX = math.radians(5.0) ** 2
_HEADING_ONLY = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
#: ... and the gyro bias as well while gravity is fused in the same window (the tilt is known,
#: so a heading residual is not a tilt error in disguise)
_HEADING_AND_BIAS = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])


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
        self.P = self._initial_covariance()
        self.status = FusionStatus()
        self.fusions = 0
        self.accel_rejections = 0
        self.mag_rejections = 0
        self.numeric_resets = 0
        self.alignments = 0  # exact re-alignments of tilt or heading (start, clipped gyro)
        self.clipped_samples = 0
        self._realign = False  # a clipped gyro: align tilt and heading at the next chance
        self.mag_strength_ref: float | None = None  # gauss, from the first reading
        self.mag_inclination_ref: float | None = None  # rad, once the tilt is known
        self._clear_window()
        self._t_window = 0.0
        self._fuse_period = self.p.predict_us * 1e-6

    def _initial_covariance(self) -> np.ndarray:
        p = self.p
        return np.diag([self._sigma0 ** 2] * 3 + [p.gbias_init ** 2] * 3
                       + [p.abias_init ** 2] * 3)

    def _clear_window(self) -> None:
        self._fx = self._fy = self._fz = 0.0
        self._r = [0.0] * 9
        self._na = 0
        self._clipped = False
        self._mx = self._my = self._mz = 0.0
        self._nm = 0
        self._dt_sum = 0.0
        self._n_r = 0
        self._rot = 0.0  # rad turned about the world vertical in the window (scale factor)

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
        self.P = self._initial_covariance()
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
        bg = self.bg
        wx = gyro[0] - bg[0]
        wy = gyro[1] - bg[1]
        wz = gyro[2] - bg[2]
        qw, qx, qy, qz = self.q
        # q * exp(w dt): exact rotation of angle |w| dt about w
        ax, ay, az = wx * dt, wy * dt, wz * dt
        a2 = ax * ax + ay * ay + az * az
        if a2 > 1e-12:
            a = math.sqrt(a2)
            s = math.sin(0.5 * a) / a
            c = math.cos(0.5 * a)
        else:  # series: sin(a/2)/a = 1/2 - a^2/48
            s = 0.5 - a2 / 48.0
            c = 1.0 - a2 / 8.0
        dx, dy, dz = ax * s, ay * s, az * s
        nw = qw * c - qx * dx - qy * dy - qz * dz
        nx = qw * dx + qx * c + qy * dz - qz * dy
        ny = qw * dy - qx * dz + qy * c + qz * dx
        nz = qw * dz + qx * dy - qy * dx + qz * c
        k = 1.0 / math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
        qw, qx, qy, qz = nw * k, nx * k, ny * k, nz * k
        self.q = (qw, qx, qy, qz)
        # rotation matrix of the new attitude (body -> world)
        xx, yy, zz = qx * qx, qy * qy, qz * qz
        xy, xz, yz = qx * qy, qx * qz, qy * qz
        wx_, wy_, wz_ = qw * qx, qw * qy, qw * qz
        r00, r01, r02 = 1 - 2 * (yy + zz), 2 * (xy - wz_), 2 * (xz + wy_)
        r10, r11, r12 = 2 * (xy + wz_), 1 - 2 * (xx + zz), 2 * (yz - wx_)
        r20, r21, r22 = 2 * (xz - wy_), 2 * (yz + wx_), 1 - 2 * (xx + yy)
        # the turn about the world vertical: a gyro scale-factor error becomes heading error
        d = r20 * ax + r21 * ay + r22 * az
        self._rot += d if d > 0.0 else -d
        r = self._r
        r[0] += r00
        r[1] += r01
        r[2] += r02
        r[3] += r10
        r[4] += r11
        r[5] += r12
        r[6] += r20
        r[7] += r21
        r[8] += r22
        if accel is not None:
            f0, f1, f2 = accel
            self._fx += r00 * f0 + r01 * f1 + r02 * f2
            self._fy += r10 * f0 + r11 * f1 + r12 * f2
            self._fz += r20 * f0 + r21 * f1 + r22 * f2
            self._na += 1
            if accel_clipped:
                self._clipped = True
        if mag is not None:
            m0, m1, m2 = mag
            self._mx += r00 * m0 + r01 * m1 + r02 * m2
            self._my += r10 * m0 + r11 * m1 + r12 * m2
            self._mz += r20 * m0 + r21 * m1 + r22 * m2
            self._nm += 1
        self._dt_sum += dt
        self._t_window += dt
        self._n_r += 1
        if self._t_window >= self._fuse_period - 1e-9:
            self._t_window = 0.0
            self._fuse()
            return True
        return False

    # -- every fusion period -----------------------------------------------------------------
    def _fuse(self) -> None:
        p = self.p
        n_r = self._n_r
        T = self._dt_sum
        if n_r == 0 or T <= 0.0:
            self._clear_window()
            return
        q_before, bg_before, ba_before = self.q, list(self.bg), list(self.ba)
        P = self.P
        rs = self._r
        k = 1.0 / n_r
        Rmean = np.array(rs).reshape(3, 3) * k
        # covariance prediction over the window: d_theta += A d_bg, A = -sum(R_i) dt
        A = Rmean * (-T)
        P[0:3, :] += A @ P[3:6, :]
        P[:, 0:3] += P[:, 3:6] @ A.T
        q_g = p.gyr_noise ** 2 * T
        q_bg = p.gyr_b_noise ** 2 * T
        q_ba = p.acc_b_noise ** 2 * T
        # the gyro's scale-factor error: a heading uncertainty proportional to the angle turned
        # about the vertical (0.5 % of a 180 deg yaw step is 0.9 deg)
        q_h = q_g + (p.gyr_scale * self._rot) ** 2
        P[_DIAG] += np.array([q_g, q_g, q_h, q_bg, q_bg, q_bg, q_ba, q_ba, q_ba])
        st = FusionStatus()
        grav: tuple[np.ndarray, np.ndarray, np.ndarray, tuple[float, float, float],
                    float] | None = None  # (H, P H^T, H P H^T, innovation, noise variance)
        mag_meas: tuple[np.ndarray, float, float] | None = None
        align: tuple[float, float, float] | None = None  # bias-corrected mean specific force
        yaw_turn: float | None = None
        g = GRAVITY
        # gravity: z = mean(R_i f_i) against (0, 0, -g) + R_mean b_a
        if self._na > 0:
            na = self._na
            zx, zy, zz = self._fx / na, self._fy / na, self._fz / na
            ba = self.ba
            rm = Rmean.tolist()
            y = (zx - (rm[0][0] * ba[0] + rm[0][1] * ba[1] + rm[0][2] * ba[2]),
                 zy - (rm[1][0] * ba[0] + rm[1][1] * ba[1] + rm[1][2] * ba[2]),
                 zz + g - (rm[2][0] * ba[0] + rm[2][1] * ba[1] + rm[2][2] * ba[2]))
            # magnitude of the bias-corrected specific force: g when only gravity is felt
            zn = math.sqrt(y[0] * y[0] + y[1] * y[1] + (y[2] - g) ** 2)
            r_acc = (p.acc_noise_sample ** 2) / na + (p.grav_noise * g) ** 2
            H = np.zeros((3, 9))
            H[0, 1] = g  # [g_f]x with g_f = (0, 0, -g)
            H[1, 0] = -g
            H[:, 6:9] = Rmean
            PHt = P @ H.T
            S = H @ PHt
            S_diag = S.diagonal() + r_acc
            # the vertical component sees a tilt error only to second order (g theta^2 / 2):
            # without this term a large error (a bad start) would never pass the gate
            tilt_var = P[0, 0] + P[1, 1]
            S_diag[2] += 0.5 * (g * tilt_var) ** 2
            gate = p.grav_gate
            tilt_unknown = tilt_var > _MAG_TILT_VAR_MAX
            if self._realign and not self._clipped and abs(zn - g) <= p.acc_rej:
                st.accel_reason = "gyro clipped: realigned"
                align = (y[0], y[1], y[2] - g)
                self._realign = False
                P[2, :] = 0.0
                P[:, 2] = 0.0
                P[2, 2] = 1.0  # heading unknown: the magnetometer aligns it next
            elif self._clipped:
                st.accel_reason = "accel clipping"
            elif abs(zn - g) > p.acc_rej:
                st.accel_reason = f"accel {zn:.1f} m/s^2, not g"
            elif (y[0] * y[0] > gate * gate * S_diag[0] or y[1] * y[1] > gate * gate * S_diag[1]
                  or y[2] * y[2] > gate * gate * S_diag[2]):
                st.accel_reason = "gravity gate"
            else:
                st.accel_used = True
                if tilt_unknown:
                    # aligning: turn the estimate so that the measured gravity is vertical,
                    # exactly (a linear update from a large error leaves a residual that the
                    # accelerometer bias would then absorb); the bias is learned afterwards
                    align = (y[0], y[1], y[2] - g)
                else:
                    grav = (H, PHt, S, y, r_acc)
        # magnetic heading
        if self._nm > 0:
            nm = self._nm
            mx, my, mz = self._mx / nm, self._my / nm, self._mz / nm
            h2 = mx * mx + my * my
            strength = math.sqrt(h2 + mz * mz)
            inc = math.atan2(mz, math.sqrt(h2))
            tilt_known = P[0, 0] + P[1, 1] <= _MAG_TILT_VAR_MAX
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
                # (`_HEADING_ONLY`, covariance in Joseph form): a heading error is never
                # explained as a tilt (with a compensating accelerometer bias the two are
                # indistinguishable at rest), as PX4's heading fusion keeps mag off tilt.
                hm = np.zeros(9)
                hm[0] = mx * mz / h2
                hm[1] = my * mz / h2
                hm[2] = -1.0
                r_mag = (p.mag_noise ** 2) / (h2 * nm) + p.head_noise ** 2
                s_m = float(hm @ P @ hm) + r_mag
                if yh * yh > p.mag_gate * p.mag_gate * s_m:
                    st.mag_reason = f"heading off {math.degrees(yh):.0f} deg"
                elif P[2, 2] > _MAG_TILT_VAR_MAX:
                    # heading unknown (a start without magnetometer, a clipped gyro): align it
                    # exactly, as the tilt is aligned to gravity
                    st.mag_used = True
                    yaw_turn = -yh
                else:
                    st.mag_used = True
                    mag_meas = (hm, yh, r_mag)
        if align is not None:
            self.alignments += 1
            self._align_tilt(align, P)
            mag_meas = yaw_turn = None  # their innovation was taken before the turn
        if yaw_turn is not None:
            self.alignments += 1
            half = 0.5 * yaw_turn
            self.q = _left_turn((math.cos(half), 0.0, 0.0, math.sin(half)), self.q)
            P[2, :] = 0.0
            P[:, 2] = 0.0
            P[2, 2] = (p.mag_noise / math.sqrt(h2)) ** 2 + p.head_noise ** 2
            mag_meas = None
        if grav is not None or mag_meas is not None:
            # gravity (a 3-vector), then the heading, both innovations taken at the same
            # linearization point: dx accumulates, P shrinks per observation
            dx = np.zeros(9)
            if grav is not None:
                H, PHt, S, y, r_acc = grav
                S[_DIAG3] += r_acc
                K = np.linalg.solve(S, PHt.T).T
                dx = K @ np.array(y)
                P -= K @ PHt.T
            if mag_meas is not None:
                h, y0, r = mag_meas
                ph = P @ h
                s_ = float(h @ ph) + r
                kk = ph * (_HEADING_AND_BIAS if st.accel_used else _HEADING_ONLY) / s_
                dx += kk * (y0 - float(h @ dx))
                # Joseph form for a gain that is not the optimal one
                kp = np.outer(kk, ph)
                P += s_ * np.outer(kk, kk) - kp - kp.T
            self._apply(dx)
        P += P.T
        P *= 0.5
        self.status = st
        self.fusions += 1
        if not st.accel_used and self._na > 0:
            self.accel_rejections += 1
        if not st.mag_used and self._nm > 0:
            self.mag_rejections += 1
        q = self.q
        if not (math.isfinite(q[0] + q[1] + q[2] + q[3]) and math.isfinite(sum(self.bg))
                and math.isfinite(sum(self.ba)) and math.isfinite(float(P.sum()))
                and P[0, 0] > 0.0 and P[1, 1] > 0.0 and P[2, 2] > 0.0):
            self.q, self.bg, self.ba = q_before, bg_before, ba_before
            self.P = self._initial_covariance()
            self.numeric_resets += 1
        self._clear_window()

    def _align_tilt(self, f_world: Vec3, P: np.ndarray) -> None:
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
            P[i, :] = 0.0
            P[:, i] = 0.0
            P[i, i] = var

    def _apply(self, dx: np.ndarray) -> None:
        """Inject the error estimate: q <- exp(d_theta) * q, biases += d_b (clamped)."""
        tx, ty, tz = float(dx[0]), float(dx[1]), float(dx[2])
        a = math.sqrt(tx * tx + ty * ty + tz * tz)
        if a > 1e-12:
            s = math.sin(0.5 * a) / a
            self.q = _left_turn((math.cos(0.5 * a), tx * s, ty * s, tz * s), self.q)
        lg, la = self.p.gyr_b_lim, self.p.abl_lim
        for i in range(3):
            self.bg[i] = min(lg, max(-lg, self.bg[i] + float(dx[3 + i])))
            self.ba[i] = min(la, max(-la, self.ba[i] + float(dx[6 + i])))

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
