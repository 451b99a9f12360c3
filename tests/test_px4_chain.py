"""PX4 v1.16.1's multicopter chain (fc/control/px4/): the allocation's mix columns (the check
values of issue 14 for this project's Iris, and a symmetric quad X), the sequential
desaturation against PX4's rules, the attitude and rate rules, the gyro pipeline, and the chain
flown closed loop on the simulator's dynamics (analysis/stepsim.py) and in the FlightCore."""

from __future__ import annotations

import math

import numpy as np
import pytest

from analysis.stepsim import fly_step, params_for_vehicle
from fc.control.px4.allocation import (
    PITCH,
    ROLL,
    THRUST_Z,
    YAW,
    Rotor,
    SequentialDesaturation,
    effectiveness_matrix,
    normalized_mix,
)
from fc.control.px4.attitude import AttitudeControl
from fc.control.px4.chain import GyroPipeline, Px4Chain, collective_command
from fc.control.px4.rate import RateControl
from fc.core import FlightCore
from fc.params.table import default_params, hover_thrust_fraction, with_param
from geometry import quaternion as qm
from sitl.vehicle import load_vehicle

P = with_param(default_params(), "ATT_CONTROLLER", 1)
DEG = math.pi / 180.0
IRIS = load_vehicle("iris")


# -- allocation --------------------------------------------------------------------------------
def test_iris_mix_columns_are_pxs_check_values():
    """Issue 14's values, from PX4's allocator compiled and fed this Iris (rotors at x +-0.13,
    y 0.22/0.20, km 0.06), PX4 motor order."""
    a = SequentialDesaturation(P)
    expect = {
        ROLL: (-0.4377, 0.4377, 0.4377, -0.4377),
        PITCH: (0.7071, -0.7071, 0.7071, -0.7071),
        YAW: (0.9091, 1.0, -0.9091, -1.0),
        THRUST_Z: (-1.0, -1.0, -1.0, -1.0),
    }
    for axis, col in expect.items():
        assert a.column(axis) == pytest.approx(col, abs=5e-5), axis


def test_symmetric_quad_x_mix_and_the_normalization_rule():
    arm = 0.2
    s = arm / math.sqrt(2)
    rotors = tuple(Rotor((x * s, y * s, 0.0), km=k * 0.05)
                   for x, y, k in ((1, 1, 1), (-1, -1, 1), (1, -1, -1), (-1, 1, -1)))
    e = effectiveness_matrix(rotors)
    mix, scale = normalized_mix(e)
    h = math.sqrt(0.5)
    assert mix[:, ROLL] == pytest.approx([-h, h, h, -h])
    assert mix[:, PITCH] == pytest.approx([h, -h, h, -h])
    assert mix[:, YAW] == pytest.approx([1, 1, -1, -1])
    assert mix[:, THRUST_Z] == pytest.approx([-1, -1, -1, -1])
    # the rule itself: E (mix * scale) = identity on the controllable axes
    raw = mix * scale
    ctrl = [ROLL, PITCH, YAW, THRUST_Z]
    assert (e @ raw)[np.ix_(ctrl, ctrl)] == pytest.approx(np.eye(4), abs=1e-12)
    # roll and pitch share one scale (the larger), yaw scaled by its largest entry
    assert scale[ROLL] == scale[PITCH]
    assert np.max(mix[:, YAW]) == pytest.approx(1.0)


def test_asymmetric_iris_roll_and_pitch_share_the_larger_scale():
    a = SequentialDesaturation(P)
    raw = np.linalg.pinv(a.effectiveness)
    norms = [math.sqrt(float(raw[:, j] @ raw[:, j]) / 2.0) for j in (ROLL, PITCH)]
    assert a.scale[ROLL] == pytest.approx(max(norms))
    assert a.scale[PITCH] == pytest.approx(max(norms))
    # the pitch column (short arm in x) has the larger raw norm: pitch is normalized to 0.7071
    assert norms[PITCH] > norms[ROLL]


def _alloc(a, roll, pitch, yaw, thrust):
    return a.allocate((roll, pitch, yaw, 0.0, 0.0, -thrust))


def test_feasible_demand_is_allocated_exactly():
    a = SequentialDesaturation(P)
    r = _alloc(a, 0.2, -0.15, 0.1, 0.5)
    assert r.torque_achieved
    assert r.allocated[:3] == pytest.approx((0.2, -0.15, 0.1), abs=1e-12)
    assert -r.allocated[5] == pytest.approx(0.5)


def test_saturating_yaw_keeps_roll_pitch_and_thrust_gives_up_yaw():
    a = SequentialDesaturation(P)
    r = _alloc(a, 0.3, 0.2, 1.0, 0.5)
    assert not r.torque_achieved
    assert r.allocated[ROLL] == pytest.approx(0.3, abs=1e-9)
    assert r.allocated[PITCH] == pytest.approx(0.2, abs=1e-9)
    assert -r.allocated[THRUST_Z] == pytest.approx(0.5, abs=1e-9)
    assert 0.0 < r.allocated[YAW] < 0.5
    assert r.unallocated[YAW] > 0.0  # the rate controller is told: positive yaw saturated
    assert all(0.0 <= m <= 1.0 for m in r.motors)


def test_airmode_off_never_raises_thrust_and_reduces_it_at_the_top():
    a = SequentialDesaturation(P)
    low = _alloc(a, 0.5, 0.0, 0.0, 0.1)  # near idle: roll cut, thrust NOT raised (airmode 0)
    assert -low.allocated[THRUST_Z] <= 0.1 + 1e-12
    assert low.allocated[ROLL] < 0.5
    high = _alloc(a, 0.5, 0.0, 0.0, 0.95)  # near the top: thrust reduced, roll kept
    assert high.allocated[ROLL] == pytest.approx(0.5, abs=1e-9)
    assert -high.allocated[THRUST_Z] < 0.95
    air = SequentialDesaturation(with_param(P, "MC_AIRMODE", 1))
    lift = _alloc(air, 0.5, 0.0, 0.0, 0.1)  # airmode: thrust raised to keep the roll
    assert lift.allocated[ROLL] == pytest.approx(0.5, abs=1e-9)
    assert -lift.allocated[THRUST_Z] > 0.1


def test_bad_allocation_input_raises():
    a = SequentialDesaturation(P)
    with pytest.raises(ValueError, match="6 finite"):
        a.allocate((0.0, math.nan, 0.0, 0.0, 0.0, -0.5))


# -- attitude and rate ----------------------------------------------------------------------
def test_small_angle_rate_setpoint_is_p_times_the_error_and_limited():
    att = AttitudeControl(P)
    e = 1e-3
    assert att.update(qm.IDENTITY, qm.from_axis_angle((1, 0, 0), e))[0] == pytest.approx(
        P.px4_roll_p * e, rel=1e-3)
    # yaw: the weight is compensated in the gain (PX4: MC_YAW_P / MC_YAW_WEIGHT * weight)
    assert att.update(qm.IDENTITY, qm.from_axis_angle((0, 0, 1), e))[2] == pytest.approx(
        P.px4_yaw_p * e, rel=1e-3)
    lim = (P.px4_rollrate_max_dps * DEG, P.px4_pitchrate_max_dps * DEG,
           P.px4_yawrate_max_dps * DEG)
    for qt in (qm.from_axis_angle((1, 1, 1), 170 * DEG), qm.from_euler(2.0, -1.0, 3.0)):
        sp = att.update(qm.IDENTITY, qt, 50.0)
        assert all(abs(s) <= m + 1e-12 for s, m in zip(sp, lim, strict=True))


def test_yaw_weight_zero_leaves_tilt_only_and_yawspeed_is_world_z():
    att0 = AttitudeControl(with_param(P, "MC_YAW_WEIGHT", 0.0))
    q = qm.from_euler(0.1, -0.1, 0.2)
    assert att0.update(q, qm.mul(q, qm.from_axis_angle((0, 0, 1), 0.7))) == pytest.approx(
        (0.0, 0.0, 0.0), abs=1e-12)
    att = AttitudeControl(P)
    tilted = qm.from_axis_angle((1, 0, 0), 0.5)
    base = att.update(tilted, tilted)
    ff = att.update(tilted, tilted, 0.3)  # 0.3 rad/s about world z, seen in the body
    zb = qm.rotate(qm.conj(tilted), (0.0, 0.0, 1.0))
    assert tuple(f - b for f, b in zip(ff, base, strict=True)) == pytest.approx(
        tuple(0.3 * c for c in zb))


def test_rate_control_pid_ff_and_anti_windup():
    p = with_param(with_param(P, "MC_ROLLRATE_FF", 0.1), "MC_ROLLRATE_K", 2.0)
    rc = RateControl(p)
    t = rc.update((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (3.0, 0.0, 0.0), 0.002)
    assert t[0] == pytest.approx(2.0 * p.px4_rollrate_p * 1.0 - 2.0 * p.px4_rollrate_d * 3.0
                                 + 0.1 * 1.0)
    i0 = rc.integral[0]
    assert i0 > 0.0
    rc.set_saturation_status((True, False, False), (False, False, False))
    rc.update((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.002)
    assert rc.integral[0] == i0  # positive saturation: no further positive integration
    rc.update((0.0, 0.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.002)
    assert rc.integral[0] < i0  # the other way still integrates
    lim = RateControl(with_param(P, "MC_RR_INT_LIM", 0.05))
    for _ in range(5000):
        lim.update((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.002)
    assert lim.integral[0] == pytest.approx(0.05)
    land = RateControl(P)
    land.update((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.002, landed=True)
    assert land.integral == [0.0, 0.0, 0.0]


def test_gyro_pipeline_lowpasses_the_rate_and_differentiates_the_filtered_rate():
    g = GyroPipeline(P)
    dt = 0.002
    out = [g.update((0.5, -0.2, 0.1), dt) for _ in range(50)]
    assert out[-1][0] == pytest.approx((0.5, -0.2, 0.1))  # starts at steady state
    assert out[-1][1] == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    slope = 10.0  # rad/s^2 ramp on roll: the derivative settles at the slope
    w = 0.5
    for _ in range(400):
        w += slope * dt
        rate, acc = g.update((w, -0.2, 0.1), dt)
    assert acc[0] == pytest.approx(slope, rel=1e-6)
    # the filtered rate lags the ramp by the Butterworth's group delay at DC: sqrt(2)/(2 pi fc)
    lag = math.sqrt(2) / (2 * math.pi * P.px4_gyro_cutoff_hz)
    assert (w - rate[0]) / slope == pytest.approx(lag, rel=0.05)


def test_collective_command_hovers_on_the_motor_model():
    h = hover_thrust_fraction(P)
    u = collective_command(P, h)
    omega = P.omega_idle + (P.omega_max - P.omega_idle) * u
    assert 4 * P.k_f * omega**2 == pytest.approx(P.mass_kg * 9.80665)


# -- the chain, closed loop -------------------------------------------------------------------
def test_q_sign_does_not_change_the_chain():
    a, b = Px4Chain(P), Px4Chain(P)
    qt = qm.from_euler(0.4, -0.2, 1.0)
    for k in range(20):
        q = qm.from_euler(0.01 * k, 0.2, 0.3)
        oa = a.update(q, (0.1, 0.2, 0.3), qt, 0.002, 0.6)
        ob = b.update(tuple(-c for c in q), (0.1, 0.2, 0.3), tuple(-c for c in qt), 0.002, 0.6)
        assert ob.motors == pytest.approx(oa.motors, abs=1e-12)


@pytest.mark.parametrize(("axis", "deg"), [((1, 0, 0), 90), ((0, 1, 0), 60),
                                           ((0, 0, 1), 90), ((0.5, -0.5, 1.0), 90)])
def test_chain_flies_steps_on_the_simulator(axis, deg):
    p = params_for_vehicle(IRIS, overrides={"ATT_CONTROLLER": 1})
    r = fly_step(IRIS, p, qm.IDENTITY, qm.from_axis_angle(axis, deg * DEG), 3.0)
    assert r.metrics.settling_time_s is not None  # entered the 2-deg band and stayed
    assert r.metrics.final_error_deg < 2.0  # PX4 closes the last yaw degrees slowly here
    assert r.metrics.overshoot_deg < 0.1 * deg
    assert r.settling_s >= r.bound.band_s  # never beats the physical limit
    assert np.all((r.motors >= 0.0) & (r.motors <= 1.0))


def test_flight_core_drives_the_motors_through_the_chain():
    core = FlightCore(P)
    assert isinstance(core.controller, Px4Chain)
    core.on_attitude(0.0, qm.IDENTITY, (0.0, 0.0, 0.0), 0.0)
    ok, why = core.arm(0.0)
    assert ok, why
    core.set_target(qm.from_axis_angle((1, 0, 0), 0.3), t_sim=0.0, t_wall=0.0)
    step = None
    for k in range(1, 6):
        step = core.on_attitude(0.002 * k, qm.IDENTITY, (0.0, 0.0, 0.0), 0.002 * k)
    assert step is not None and step.mix is None
    m = step.motors
    # positive roll: the left rotors (2 rear-left, 3 front-left) above the right ones
    assert m[1] > m[0] and m[2] > m[3]
    # zero pitch and yaw demand: the pitch pairs balance; the mean is PX4's hover collective
    assert m[0] + m[2] == pytest.approx(m[1] + m[3], abs=1e-9)
    assert sum(m) / 4 == pytest.approx(collective_command(P, core.hover), abs=1e-9)


def test_px4_chain_flies_the_sitl_end_to_end(tmp_path):
    """Real processes (tools/sitl_launch.py: the simulator and the FC over MAVLink/UDP, in
    lockstep), ATT_CONTROLLER = 1: every step of a short scenario settles."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    scen = tmp_path / "px4.toml"
    scen.write_text(
        'name = "px4 chain"\nthrust = 0.52\nsettle_s = 1.5\n'
        "[[event]]\nt = 0.1\narm = true\n"
        "[[event]]\nt = 0.3\neuler_deg = [30, 0, 0]\n"
        "[[event]]\nt = 1.8\neuler_deg = [0, -30, 0]\n"
        "[[event]]\nt = 3.3\ndisarm = true\n"
    )
    res = subprocess.run(
        [sys.executable, str(root / "tools" / "sitl_launch.py"), "--scenario", str(scen),
         "--json", "--can", "none", "--log-dir", str(tmp_path), "--param", "ATT_CONTROLLER=1"],
        capture_output=True, text=True, timeout=120, cwd=str(root))
    assert res.returncode == 0, res.stderr[-3000:]
    report = json.loads(res.stdout)
    assert report["settled"] is True, report
    assert len(report["steps"]) == 2
    for step in report["steps"]:
        assert step["final_error_deg"] < 2.0
