"""The PX4-style cascade (fc/control/px4/attitude.py): PX4's structure, limits and
closed-loop flight (tests/closed_loop.py: rigid body, rotor lag, the real mixer in the loop)."""

from __future__ import annotations

import math
from typing import Any

import pytest

from fc.control.px4.attitude import Px4AttitudeController, max_axis_torques
from fc.control.slerp import accel_capacity
from fc.core import FlightCore
from fc.params.table import default_params, with_param
from geometry import quaternion as qm
from tests.closed_loop import simulate

P = with_param(default_params(), "ATT_CONTROLLER", 1)
DEG = math.pi / 180.0


def px4(p=P) -> Any:
    """The cascade as the closed-loop integrator's controller (it is typed for the SLERP law;
    the interface is the same)."""
    return Px4AttitudeController(p)


def neg(q) -> tuple[float, float, float, float]:
    return (-q[0], -q[1], -q[2], -q[3])


def test_flight_core_picks_the_law_by_att_controller():
    assert isinstance(FlightCore(P).controller, Px4AttitudeController)
    assert not isinstance(FlightCore(default_params()).controller, Px4AttitudeController)


def test_normalized_torque_one_is_the_axis_authority_at_hover():
    tau = max_axis_torques(P)
    assert tau[0] == pytest.approx(accel_capacity(P, (1.0, 0.0, 0.0)) * P.ixx)
    ctl = Px4AttitudeController(P)
    # a rate error of 1/P_rate (normalized output 1) on roll, nothing else
    out = ctl.update(qm.IDENTITY, (-1.0 / P.px4_rollrate_p, 0.0, 0.0), qm.IDENTITY, 0.0)
    assert out.torque[0] == pytest.approx(tau[0])
    assert out.torque[1:] == pytest.approx((0.0, 0.0))


@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (0.4, -0.3, 0.8)])
def test_converges_from_large_steps(axis):
    qt = qm.from_axis_angle(axis, 120 * DEG)
    tr = simulate(P, qm.IDENTITY, qt, 6.0, controller=px4())
    # PX4's yaw loop is slow on this airframe (MC_YAWRATE_P 0.2): converging, not settled
    assert max(tr.angle_to_target[-100:]) < 1.5 * DEG
    assert tr.angle_to_target[-1] < 0.5 * max(tr.angle_to_target[-1500:])


def test_q_sign_does_not_matter():
    qt = qm.from_euler(0.4, -0.2, 1.0)
    tr = simulate(P, qm.IDENTITY, qt, 4.0, negate_every_step=True,
                  controller=px4())
    assert tr.angle_to_target[-1] < 0.5 * DEG
    a, b = Px4AttitudeController(P), Px4AttitudeController(P)
    q = qm.from_euler(0.1, 0.2, 0.3)
    oa = a.update(q, (0.1, 0.2, 0.3), qt, 0.002)
    ob = b.update(neg(q), (0.1, 0.2, 0.3), neg(qt), 0.002)
    assert ob.torque == pytest.approx(oa.torque)


def test_rate_setpoint_respects_the_per_axis_limits():
    ctl = Px4AttitudeController(P)
    lim = (P.px4_rollrate_max_dps * DEG, P.px4_pitchrate_max_dps * DEG,
           P.px4_yawrate_max_dps * DEG)
    for qt in (qm.from_axis_angle((1, 1, 1), 170 * DEG), qm.from_axis_angle((0, 0, 1), 179 * DEG),
               qm.from_euler(2.0, -1.0, 3.0)):
        sp = ctl.rate_setpoint(qm.IDENTITY, qt, (0.0, 0.0, 50.0))
        assert all(abs(s) <= m + 1e-12 for s, m in zip(sp, lim, strict=True))
    # closed loop: the flown rates stay near the limits (PX4 has no hard rate clamp; the loop
    # tracks the clamped setpoint)
    tr = simulate(P, qm.IDENTITY, qm.from_axis_angle((1, 0, 0), 180 * DEG), 2.0,
                  controller=px4())
    assert max(abs(w[0]) for w in tr.w) < 1.15 * lim[0]


def test_small_angle_rate_setpoint_is_p_times_the_error():
    ctl = Px4AttitudeController(P)
    e = 1e-3
    sp = ctl.rate_setpoint(qm.IDENTITY, qm.from_axis_angle((1, 0, 0), e))
    assert sp[0] == pytest.approx(P.px4_roll_p * e, rel=1e-3)
    # yaw: the weight is compensated in the gain (PX4: MC_YAW_P / MC_YAW_WEIGHT * weight)
    sp = ctl.rate_setpoint(qm.IDENTITY, qm.from_axis_angle((0, 0, 1), e))
    assert sp[2] == pytest.approx(P.px4_yaw_p * e, rel=1e-3)


def test_yaw_weight_puts_tilt_first():
    """PX4's split: the yaw part of the error is scaled by the weight (angle-wise) and the
    gain divided by it; weight 0 leaves the tilt-only (reduced) target; weight 1 is the plain
    full-attitude P law. Closed loop at the default weight the tilt closes first."""
    psi = 100 * DEG
    yaw_only = qm.from_axis_angle((0, 0, 1), psi)
    for w in (1.0, 0.4, 0.1):
        p = with_param(P, "MC_YAW_WEIGHT", w)
        sp = Px4AttitudeController(p).rate_setpoint(qm.IDENTITY, yaw_only)
        assert sp[2] == pytest.approx(min(2 * math.sin(w * psi / 2) * P.px4_yaw_p / w,
                                          P.px4_yawrate_max_dps * DEG))
    qt = qm.mul(qm.from_axis_angle((0, 0, 1), 90 * DEG), qm.from_axis_angle((1, 0, 0), 60 * DEG))
    q = qm.from_euler(0.1, -0.1, 0.2)
    sp0 = Px4AttitudeController(with_param(P, "MC_YAW_WEIGHT", 0.0)).rate_setpoint(q, qt)
    # tilt only: the rate is about an axis orthogonal to the body z axis
    assert sp0[2] == pytest.approx(0.0, abs=1e-9)
    assert Px4AttitudeController(with_param(P, "MC_YAW_WEIGHT", 0.0)).rate_setpoint(
        q, qm.mul(q, qm.from_axis_angle((0, 0, 1), 0.7))) == pytest.approx((0.0, 0.0, 0.0))
    p1 = with_param(with_param(P, "MC_YAW_WEIGHT", 1.0), "MC_ROLLRATE_MAX", 1800.0)
    p1 = with_param(with_param(p1, "MC_PITCHRATE_MAX", 1800.0), "MC_YAWRATE_MAX", 1800.0)
    qe = qm.canonical(qm.mul(qm.conj(q), qt))
    k = (P.px4_roll_p, P.px4_pitch_p, P.px4_yaw_p)
    assert Px4AttitudeController(p1).rate_setpoint(q, qt) == pytest.approx(
        tuple(2 * qe[i + 1] * k[i] for i in range(3)))
    # closed loop at the default weight: tilt error goes below 5 deg before the yaw error
    tr = simulate(P, qm.IDENTITY, qt, 4.0, controller=px4())
    z_t = qm.rotate(qt, (0, 0, 1))

    def tilt(q):
        z = qm.rotate(q, (0, 0, 1))
        return math.acos(max(-1.0, min(1.0, sum(a * b for a, b in zip(z, z_t, strict=True)))))

    t_tilt = next(t for t, q in zip(tr.t, tr.q, strict=True) if tilt(q) < 5 * DEG)
    t_all = next(t for t, a in zip(tr.t, tr.angle_to_target, strict=True) if a < 5 * DEG)
    assert t_tilt < t_all


def test_integrator_limits_and_saturation_flags():
    p = with_param(P, "MC_RR_INT_LIM", 0.1)
    ctl = Px4AttitudeController(p)
    for _ in range(2000):  # a constant rate error integrates to the limit, no further
        ctl.update(qm.IDENTITY, (-0.5, 0.0, 0.0), qm.IDENTITY, 0.002)
    assert ctl.integral_torque[0] == pytest.approx(0.1 * ctl.torque_scale[0])
    # positive saturation on roll: the integrator may only decrease on that axis
    ctl.reset()
    out = ctl.update(qm.IDENTITY, (-0.5, 0.0, 0.0), qm.IDENTITY, 0.002)
    i0 = ctl.integral_torque[0]
    ctl.set_saturated(True, (out.torque[0] * 0.5, out.torque[1], out.torque[2]))
    ctl.update(qm.IDENTITY, (-0.5, 0.0, 0.0), qm.IDENTITY, 0.002)
    assert ctl.integral_torque[0] == pytest.approx(i0)
    ctl.set_saturated(False)
    ctl.update(qm.IDENTITY, (-0.5, 0.0, 0.0), qm.IDENTITY, 0.002)
    assert ctl.integral_torque[0] > i0


def test_constant_disturbance_is_integrated_out():
    qt = qm.from_euler(0.2, -0.1, 0.5)
    tr = simulate(P, qm.IDENTITY, qt, 8.0, disturbance=(0.1, -0.08, 0.02),
                  controller=px4())
    assert max(tr.angle_to_target[-100:]) < 0.2 * DEG


def test_d_term_acts_on_the_measured_acceleration():
    p = with_param(with_param(P, "MC_ROLLRATE_P", 0.0), "MC_ROLLRATE_I", 0.0)
    ctl = Px4AttitudeController(with_param(p, "IMU_DGYRO_CUTOFF", 0.0))
    ctl.update(qm.IDENTITY, (0.0, 0.0, 0.0), qm.IDENTITY, 0.002)
    out = ctl.update(qm.IDENTITY, (0.01, 0.0, 0.0), qm.IDENTITY, 0.002)
    expect = -p.px4_rollrate_d * (0.01 / 0.002) * ctl.torque_scale[0]
    assert out.torque[0] == pytest.approx(expect)


def test_bad_inputs_raise():
    ctl = Px4AttitudeController(P)
    with pytest.raises(ValueError):
        ctl.update((0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), qm.IDENTITY, 0.002)
    with pytest.raises(ValueError):
        ctl.update(qm.IDENTITY, (0.0, 0.0, 0.0), qm.IDENTITY, -1.0)
