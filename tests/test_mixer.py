"""Mixer: motor model inversion, PX4 quad-X signs, and prioritized desaturation at every limit."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fc.control.mixer import FEASIBLE_TOL_N, Mixer, MixerOutput
from fc.params.table import AttitudeParams, default_params, hover_thrust_fraction, with_param

P = default_params()
HOVER = hover_thrust_fraction(P)


def forward(p: AttitudeParams, motors) -> tuple[float, tuple[float, float, float]]:
    """Independent forward model: commands -> (collective fraction, body torque)."""
    spin = (1, 1, -1, -1)  # CCW, CCW, CW, CW
    pos = p.rotor_positions
    thrusts = []
    for u in motors:
        om = p.omega_idle + (p.omega_max - p.omega_idle) * u
        thrusts.append(p.k_f * om * om)
    tx = sum(-y * t for (_, y), t in zip(pos, thrusts, strict=True))
    ty = sum(x * t for (x, _), t in zip(pos, thrusts, strict=True))
    tz = sum(s * p.k_m * t for s, t in zip(spin, thrusts, strict=True))
    return sum(thrusts) / (4 * p.k_f * p.omega_max**2), (tx, ty, tz)


def check_consistent(p: AttitudeParams, out: MixerOutput) -> None:
    assert all(0.0 <= u <= 1.0 for u in out.motors)
    thrust, torque = forward(p, out.motors)
    assert abs(thrust - out.thrust) < 1e-9
    assert all(abs(a - b) < 1e-7 for a, b in zip(torque, out.torque, strict=True))


def test_hover_is_symmetric_and_exact():
    out = Mixer(P).mix(HOVER, (0.0, 0.0, 0.0))
    assert not out.saturated
    assert max(out.motors) - min(out.motors) < 1e-12
    check_consistent(P, out)
    assert abs(out.thrust - HOVER) < 1e-12


def test_px4_quad_x_signs():
    m = Mixer(P)
    base = m.mix(HOVER, (0.0, 0.0, 0.0)).motors
    d = 0.2
    roll = m.mix(HOVER, (d, 0.0, 0.0)).motors  # right side down: left rotors (2, 3) speed up
    assert roll[1] > base[1] and roll[2] > base[2] and roll[0] < base[0] and roll[3] < base[3]
    pitch = m.mix(HOVER, (0.0, d, 0.0)).motors  # nose up: front rotors (1, 3) speed up
    assert pitch[0] > base[0] and pitch[2] > base[2] and pitch[1] < base[1] and pitch[3] < base[3]
    yaw = m.mix(HOVER, (0.0, 0.0, 0.05)).motors  # +z reaction from CCW rotors (1, 2)
    assert yaw[0] > base[0] and yaw[1] > base[1] and yaw[2] < base[2] and yaw[3] < base[3]


@given(
    st.floats(0.2, 0.8), st.floats(-0.5, 0.5), st.floats(-0.5, 0.5), st.floats(-0.1, 0.1)
)
def test_unsaturated_inverts_the_motor_model_exactly(thrust, tx, ty, tz):
    out = Mixer(P).mix(thrust, (tx, ty, tz))
    if out.saturated:
        return
    check_consistent(P, out)
    assert abs(out.thrust - thrust) < 1e-9
    assert all(abs(a - b) < 1e-9 for a, b in zip(out.torque, (tx, ty, tz), strict=True))


@settings(max_examples=300, deadline=None)
@given(
    st.floats(-0.5, 1.5), st.floats(-6.0, 6.0), st.floats(-6.0, 6.0), st.floats(-2.0, 2.0),
    st.sampled_from([0, 1, 2, 3]),
)
def test_saturation_priorities_hold_past_every_limit(thrust, tx, ty, tz, mode):
    p = with_param(P, "MIX_SAT_MODE", mode)
    out = Mixer(p).mix(thrust, (tx, ty, tz))
    check_consistent(p, out)
    ax, ay, az = out.torque
    req = min(max(thrust, 0.0), 1.0)
    # roll/pitch: exact unless reported reduced, and always in the requested ratio
    if not out.roll_pitch_reduced:
        assert abs(ax - tx) < 1e-7 and abs(ay - ty) < 1e-7
    assert abs(ax * ty - ay * tx) < 1e-6 * (1 + abs(tx) + abs(ty)) ** 2
    assert ax * tx >= -1e-9 and ay * ty >= -1e-9
    assert abs(ax) <= abs(tx) + 1e-7 and abs(ay) <= abs(ty) + 1e-7
    # yaw: exact unless reported reduced, never reversed or amplified
    if not out.yaw_reduced:
        assert abs(az - tz) < 1e-7
    else:
        assert az * tz >= -1e-9 and abs(az) <= abs(tz) + 1e-9
    # thrust: flags match what happened
    assert out.thrust_reduced == (out.thrust < req - 1e-9)
    assert out.thrust_raised == (out.thrust > req + 1e-9)
    if not mode & 1:
        # only ever reduced, except when the request is below the idle floor
        idle_floor = (p.omega_idle / p.omega_max) ** 2
        assert out.thrust <= max(req, idle_floor) + 1e-9
    # giving anything up is saturation, and happens only when the request is infeasible
    gave_up = out.yaw_reduced or out.thrust_reduced or out.roll_pitch_reduced or out.thrust_raised
    assert out.saturated == gave_up
    assert out.saturated == (not feasible(p, req, (tx, ty, tz)))
    if out.yaw_reduced and not mode & 2:
        # yaw given up first: it is the most that fits at the thrust and roll/pitch kept
        more = az + 1e-3 * math.copysign(1.0, tz)
        assert not feasible(p, out.thrust, (ax, ay, more))


def feasible(p: AttitudeParams, thrust: float, torque) -> bool:
    """Independent check: do the exact rotor thrusts for (thrust, torque) lie in range?"""
    spin = (1, 1, -1, -1)
    m = np.array([
        [1.0] * 4,
        [-y for _, y in p.rotor_positions],
        [x for x, _ in p.rotor_positions],
        [s * p.k_m for s in spin],
    ])
    t = np.linalg.solve(m, np.array([thrust * 4 * p.k_f * p.omega_max**2, *torque]))
    lo, hi = p.k_f * p.omega_idle**2, p.k_f * p.omega_max**2
    return bool(np.all(t >= lo - FEASIBLE_TOL_N) and np.all(t <= hi + FEASIBLE_TOL_N))


def test_pure_thrust_limits():
    m = Mixer(P)
    full = m.mix(1.0, (0.0, 0.0, 0.0))
    assert all(abs(u - 1.0) < 1e-12 for u in full.motors) and not full.saturated
    over = m.mix(1.7, (0.0, 0.0, 0.0))  # past the top: clipped to the top
    assert over.motors == full.motors
    off = m.mix(0.0, (0.0, 0.0, 0.0))  # below the idle floor: rotors idle, thrust raised
    assert all(abs(u) < 1e-12 for u in off.motors)
    assert off.thrust_raised and off.saturated
    with pytest.raises(ValueError):
        m.mix(math.nan, (0.0, 0.0, 0.0))
    with pytest.raises(ValueError):
        m.mix(0.5, (0.0, math.inf, 0.0))


def test_px4_default_gives_up_yaw_then_reduces_thrust_for_roll():
    m = Mixer(P)
    # big yaw on top of a hard roll at hover: roll kept, yaw reduced, thrust unchanged
    out = m.mix(HOVER, (2.0, 0.0, 0.8))
    assert out.yaw_reduced and not out.roll_pitch_reduced and not out.thrust_reduced
    assert abs(out.torque[0] - 2.0) < 1e-9 and 0.0 < out.torque[2] < 0.8
    # roll past what hover thrust allows near full throttle: thrust reduced to keep roll
    out = m.mix(0.95, (1.5, 0.0, 0.0))
    assert out.thrust_reduced and not out.roll_pitch_reduced
    assert abs(out.torque[0] - 1.5) < 1e-9
    # more roll than any thrust level allows: roll scaled down, nothing else distorted
    out = m.mix(HOVER, (9.0, 0.0, 0.0))
    assert out.roll_pitch_reduced
    assert abs(out.torque[1]) < 1e-9 and abs(out.torque[2]) < 1e-9


def test_reduce_only_loses_roll_at_low_thrust_and_airmode_keeps_it():
    low = 0.05
    px4 = Mixer(P).mix(low, (0.5, 0.0, 0.0))
    assert px4.roll_pitch_reduced and not px4.thrust_raised
    air = Mixer(with_param(P, "MIX_SAT_MODE", 1)).mix(low, (0.5, 0.0, 0.0))
    assert not air.roll_pitch_reduced and air.thrust_raised
    assert abs(air.torque[0] - 0.5) < 1e-9


def test_thrust_before_yaw_mode_keeps_more_yaw():
    req = (2.0, 0.0, 0.8)
    yaw_first = Mixer(P).mix(HOVER, req)
    thrust_first = Mixer(with_param(P, "MIX_SAT_MODE", 2)).mix(HOVER, req)
    assert thrust_first.torque[2] > yaw_first.torque[2] + 1e-3
    assert thrust_first.thrust < yaw_first.thrust
    assert abs(thrust_first.torque[0] - 2.0) < 1e-9


@pytest.mark.parametrize("torque", [(0.1, 0.0, 0.0), (9.0, 0.0, 0.9)])
def test_outputs_are_normal_frozen_dataclasses(torque):
    import dataclasses

    out = Mixer(P).mix(HOVER, torque)
    rebuilt = MixerOutput(**{f.name: getattr(out, f.name) for f in dataclasses.fields(out)})
    assert out == rebuilt and repr(out) == repr(rebuilt) and hash(out) == hash(rebuilt)
    with pytest.raises(dataclasses.FrozenInstanceError):
        out.thrust = 0.0  # type: ignore[misc]
