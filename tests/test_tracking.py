"""Moving targets and disturbance rejection (analysis/tracking.py) on the simulator's dynamics:
the SLERP law carries a streamed setpoint forward by its rate and feeds its rate change forward
(fc/control/slerp.py ``_moving_target``); PX4's chain takes only the yaw rate, as PX4 does."""

from __future__ import annotations

import math

import pytest

from analysis.stepsim import params_for_vehicle
from analysis.tracking import TRACKS, fly_disturbance, fly_track, reference_rate
from fc.control.slerp import SlerpAttitudeController
from fc.params.table import default_params
from geometry import quaternion as qm
from sitl.vehicle import load_vehicle

IRIS = load_vehicle("iris")
LIM = {"ATT_RATE_MAX": 720.0, "MC_ROLLRATE_MAX": 720.0, "MC_PITCHRATE_MAX": 720.0,
       "MC_YAWRATE_MAX": 720.0}


def test_reference_rate_of_a_roll_sine_is_its_derivative():
    q = TRACKS["roll sine 30 deg 1 Hz @ 100 Hz"].q
    for t in (0.0, 0.1, 0.37):
        w = reference_rate(q, t)
        expect = math.radians(30) * 2 * math.pi * math.cos(2 * math.pi * t)
        assert w == pytest.approx((expect, 0.0, 0.0), abs=1e-6)


@pytest.mark.parametrize("name", ["roll sine 30 deg 1 Hz @ 100 Hz",
                                  "coordinated turn 30 deg bank @ 100 Hz"])
def test_slerp_law_tracks_streamed_targets_at_half_px4s_error_or_better(name):
    s = fly_track(IRIS, params_for_vehicle(IRIS, overrides={**LIM, "ATT_CONTROLLER": 0}), name)
    p = fly_track(IRIS, params_for_vehicle(IRIS, overrides={**LIM, "ATT_CONTROLLER": 1}), name)
    assert s.rms_deg <= 0.5 * p.rms_deg, (s, p)
    assert s.max_deg < 1.0


def test_a_held_setpoint_is_carried_forward_by_its_rate():
    """Between two setpoints the law steers on the last one advanced by its rate: a target held
    while it announces a yaw rate asks for the same torque as the advanced target would."""
    p = default_params()
    w = (0.0, 0.0, 0.5)
    q0 = qm.IDENTITY
    held, fresh = SlerpAttitudeController(p), SlerpAttitudeController(p)
    held.update(q0, w, q0, 0.002, w)
    fresh.update(q0, w, q0, 0.002, w)
    # 10 ms later: 'held' gets the old setpoint again, 'fresh' the advanced one (new setpoint)
    for k in range(1, 6):
        dt = 0.002
        q_adv = qm.from_axis_angle((0, 0, 1), 0.5 * dt * k)
        a = held.update(q0, w, q0, dt, w)
        b = fresh.update(q0, w, q_adv, dt, (0.0, 0.0, 0.5 + 1e-12 * k))
    assert a.angle_remaining == pytest.approx(b.angle_remaining, rel=1e-6)
    assert a.torque == pytest.approx(b.torque, rel=1e-3, abs=1e-6)


def test_step_torque_is_rejected_faster_and_smaller_than_px4():
    s = fly_disturbance(IRIS, params_for_vehicle(IRIS, overrides={"ATT_CONTROLLER": 0}), 0)
    p = fly_disturbance(IRIS, params_for_vehicle(IRIS, overrides={"ATT_CONTROLLER": 1}), 0)
    assert s.peak_deg <= 0.5 * p.peak_deg
    assert math.isfinite(s.recover_s) and math.isfinite(p.recover_s)
    assert s.recover_s <= 0.5 * p.recover_s


def _lag_learned(motor_lag_scale: float, learn: bool = True) -> tuple[float, float]:
    """Fly a 30-deg roll for 0.15 s with the SLERP law on a plant whose rotor lag is scaled;
    return the law's learned lag multiple and effectiveness."""
    from analysis.stepsim import Case, sim_vehicle
    from fc.control.mixer import Mixer
    from fc.params.table import hover_thrust_fraction
    from sitl.dynamics import initial_state, make_stepper

    p = params_for_vehicle(IRIS)
    v = sim_vehicle(IRIS, Case(motor_lag_scale=motor_lag_scale))
    ctl, mixer = SlerpAttitudeController(p), Mixer(p)
    ctl.learn_lag = learn
    hover = hover_thrust_fraction(p)
    w0 = [v.rotor_speed_for(u) for u in mixer.mix(hover, (0.0, 0.0, 0.0)).motors]
    state = initial_state(v, (0.0, 0.0, -10.0), qm.IDENTITY, rotor_speed=w0, on_ground=False)
    step = make_stepper(v, 0.001)
    goal = qm.from_axis_angle((1, 0, 0), math.radians(30))
    z = (0.0, 0.0, 0.0)
    for _ in range(75):
        mo = mixer.mix(hover, ctl.update(state.q, state.w_body, goal, 0.002).torque)
        ctl.set_saturated(mo.saturated, mo.torque)
        for _ in range(2):
            state = step(state, mo.motors, True, True, z, z, z)
    return ctl._lag_scale, ctl.effectiveness


def test_rotor_lag_is_learned_with_the_effectiveness():
    scale, eff = _lag_learned(1.0)
    assert scale == 1.0 and eff == pytest.approx(1.0, abs=0.05)
    scale, eff = _lag_learned(2.0)
    assert scale > 1.0 and eff == pytest.approx(1.0, abs=0.05)  # slow rotors, not weak ones
    scale, eff = _lag_learned(2.0, learn=False)
    assert scale == 1.0 and eff < 0.9  # fitted alone, the lag reads as lost authority


def test_flight_core_turns_lag_learning_off_on_a_compensated_link():
    from fc.core import FlightCore

    core = FlightCore(default_params())
    assert isinstance(core.controller, SlerpAttitudeController) and core.controller.learn_lag
    core.enable_link_delay()
    assert not core.controller.learn_lag
    core.set_params(default_params())  # the law is rebuilt: the setting stays
    assert not core.controller.learn_lag
