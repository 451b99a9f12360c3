"""The estimator's fusion in plain floats (fc/estimation/ekf.py ``_fuse``) against the same
equations in matrix form (numpy): covariance prediction ``Phi P Phi^T + Q``, the gravity
observation's Kalman update ``K = P H^T (H P H^T + R)^-1``, the heading observation with its
gain cut to heading (and gyro bias) in Joseph form. Random windows, attitudes and covariances."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fc.estimation.ekf import GRAVITY, AttitudeEkf
from fc.estimation.params import EstimatorParams
from geometry import quaternion as qm


def _rot(q: tuple[float, float, float, float]) -> np.ndarray:
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _reference(P: np.ndarray, R: np.ndarray, T: float, z: np.ndarray, ba: np.ndarray,
               m_w: np.ndarray, n_a: int, n_m: int, p: EstimatorParams
               ) -> tuple[np.ndarray, np.ndarray]:
    """(dx, P after) of one window in matrix form (the estimator's equations)."""
    g = GRAVITY
    phi = np.eye(9)
    phi[0:3, 3:6] = -T * R
    P = phi @ P @ phi.T
    q_g, q_bg, q_ba = p.gyr_noise ** 2 * T, p.gyr_b_noise ** 2 * T, p.acc_b_noise ** 2 * T
    P += np.diag([q_g] * 3 + [q_bg] * 3 + [q_ba] * 3)
    y = z - (np.array([0.0, 0.0, -g]) + R @ ba)
    H = np.zeros((3, 9))
    H[0, 1], H[1, 0] = g, -g
    H[:, 6:9] = R
    r_acc = p.acc_noise_sample ** 2 / n_a + (p.grav_noise * g) ** 2
    S = H @ P @ H.T + r_acc * np.eye(3)
    K = P @ H.T @ np.linalg.inv(S)
    dx = K @ y
    P = P - K @ H @ P
    h2 = m_w[0] ** 2 + m_w[1] ** 2
    yh = math.atan2(m_w[1], m_w[0]) - math.radians(p.mag_decl_deg)
    yh = (yh + math.pi) % (2 * math.pi) - math.pi
    h = np.zeros(9)
    h[0], h[1], h[2] = m_w[0] * m_w[2] / h2, m_w[1] * m_w[2] / h2, -1.0
    r = p.mag_noise ** 2 / (h2 * n_m) + p.head_noise ** 2
    s = h @ P @ h + r
    mask = np.zeros(9)
    mask[2] = mask[5] = 1.0  # heading and its gyro bias (gravity fused in the same window)
    k = mask * (P @ h) / s
    dx = dx + k * (yh - h @ dx)
    A = np.eye(9) - np.outer(k, h)
    P = A @ P @ A.T + r * np.outer(k, k)
    return dx, 0.5 * (P + P.T)


@pytest.mark.parametrize("seed", range(6))
def test_scalar_fusion_equals_the_matrix_equations(seed: int) -> None:
    rng = np.random.default_rng(seed)
    # gates and limits wide open: this is about the arithmetic, not the rejections
    p = EstimatorParams(grav_gate=100.0, mag_gate=100.0, acc_rej=10.0, mag_chk_str=1.0,
                        mag_chk_inc_deg=90.0, gyr_b_lim=0.4, abl_lim=0.8)
    q = qm.normalize(tuple(rng.normal(size=4)))
    # a random positive definite covariance with the tilt and heading known (< 5 deg)
    L = rng.normal(size=(9, 9)) * np.array([0.01] * 3 + [0.005] * 3 + [0.02] * 3)[:, None]
    P0 = L @ L.T + np.diag([1e-5] * 3 + [1e-6] * 3 + [1e-5] * 3)
    ba0 = rng.normal(scale=0.01, size=3)
    R = _rot(q)
    # one window of 40 samples at rest (one attitude), gravity and field slightly off
    f_body = R.T @ (np.array([0.0, 0.0, -GRAVITY]) + rng.normal(scale=0.05, size=3))
    m_body = R.T @ (np.array([0.21, 0.01, 0.43]) + rng.normal(scale=0.01, size=3))
    ekf = AttitudeEkf(p, q0=q)
    ekf._P = P0.tolist()
    ekf.ba = list(ba0)
    ekf.mag_strength_ref = float(np.linalg.norm(m_body))
    ekf.mag_inclination_ref = math.radians(63.6)
    dt = 0.001
    fused = [ekf.update_imu((0.0, 0.0, 0.0), tuple(f_body), dt,
                            tuple(m_body) if i % 10 == 0 else None) for i in range(40)]
    assert fused == [False] * 39 + [True]
    assert ekf.status.accel_used and ekf.status.mag_used
    dx, P_ref = _reference(P0, R, 40 * dt, R @ f_body, ba0, R @ m_body, 40, 4, p)
    # the attitude turned by exp(d_theta) in the world frame, the biases moved by d_b
    tw, *tv = qm.mul(ekf.q, qm.conj(q))
    v = np.array(tv) * (1.0 if tw >= 0.0 else -1.0)
    n = float(np.linalg.norm(v))
    rv = v / n * 2.0 * math.atan2(n, abs(tw))
    assert rv == pytest.approx(dx[0:3], rel=1e-7, abs=1e-12)
    assert ekf.bg == pytest.approx(dx[3:6], rel=1e-7, abs=1e-12)
    assert ekf.ba == pytest.approx(ba0 + dx[6:9], rel=1e-7, abs=1e-12)
    assert ekf.P == pytest.approx(P_ref, rel=1e-6, abs=1e-14)
    assert np.all(np.linalg.eigvalsh(ekf.P) > 0.0)


@pytest.mark.parametrize("alpha", [50.0, 250.0, -400.0])  # rad/s^2
def test_gyro_samples_are_integrated_to_second_order(alpha: float) -> None:
    """A body spun up from rest at constant angular acceleration about an oblique axis,
    sampled at 1 kHz (each sample the rate at its instant, as the simulator's gyro): the
    estimator's attitude turns by alpha t^2 / 2 to round-off, where integrating each sample's
    rate over the interval before it would lead by alpha t dt / 2."""
    axis = np.array([0.6, -0.48, 0.64])
    dt, n = 0.001, 100
    ekf = AttitudeEkf(q0=qm.IDENTITY)
    ekf.update_imu((0.0, 0.0, 0.0), None, dt)  # the sample at t = 0: at rest
    for k in range(1, n + 1):
        w = alpha * k * dt * axis
        ekf.update_imu((float(w[0]), float(w[1]), float(w[2])), None, dt)
    t = n * dt
    angle = 0.5 * alpha * t * t
    want = qm.from_axis_angle(tuple(axis), angle)
    err = 2.0 * math.acos(min(1.0, abs(sum(a * b for a, b in zip(ekf.q, want, strict=True)))))
    lead = abs(0.5 * alpha * t * dt)  # the end-sample rule's error at t
    assert err < 1e-3 * lead
