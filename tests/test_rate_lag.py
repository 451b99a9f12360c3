"""The SLERP law on filtered rates (the sensor path's 40 Hz gyro low pass): its torque and
rotor-lag learning must not read the filter's lag as rotor lag (fc/control/slerp.py
``set_rate_lag``; fc/estimation/control_gyro.py ``control_gyro_delay_s``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from analysis.steps import step_metrics
from analysis.stepsim import Case, params_for_vehicle, sim_vehicle
from fc.control.mixer import Mixer
from fc.control.slerp import SlerpAttitudeController
from fc.estimation.control_gyro import ControlGyroFilter, control_gyro_delay_s
from fc.params.table import default_params, hover_thrust_fraction
from geometry import quaternion as qm
from sitl.dynamics import initial_state, make_stepper
from sitl.vehicle import load_vehicle

IRIS = load_vehicle("iris")
GOAL = qm.from_axis_angle((1, 0, 0), math.radians(30))


def _roll(cutoff_hz: float, tell: bool, motor_lag_scale: float = 1.0,
          seconds: float = 0.6) -> tuple[float, float, float, list[float]]:
    """Fly the 30-deg roll on the simulator's dynamics (physics 1 kHz, law 500 Hz) with the
    gyro through the control low pass at 1 kHz (0: the true rates), the law told the filter's
    lag or not. Returns (settling s, overshoot fraction, effectiveness, lag multiples seen)."""
    p = params_for_vehicle(IRIS)
    v = sim_vehicle(IRIS, Case(motor_lag_scale=motor_lag_scale))
    ctl, mixer = SlerpAttitudeController(p), Mixer(p)
    filt = ControlGyroFilter(cutoff_hz) if cutoff_hz > 0.0 else None
    if filt is not None and tell:
        ctl.set_rate_lag(control_gyro_delay_s(1000.0, cutoff_hz))
    hover = hover_thrust_fraction(p)
    w0 = [v.rotor_speed_for(u) for u in mixer.mix(hover, (0.0, 0.0, 0.0)).motors]
    state = initial_state(v, (0.0, 0.0, -10.0), qm.IDENTITY, rotor_speed=w0, on_ground=False)
    step = make_stepper(v, 0.001)
    z = (0.0, 0.0, 0.0)
    w_meas = state.w_body
    ts, qs, scales = [], [], []
    for k in range(round(seconds / 0.002)):
        ts.append(0.002 * k)
        qs.append(state.q)
        mo = mixer.mix(hover, ctl.update(state.q, w_meas, GOAL, 0.002).torque)
        ctl.set_saturated(mo.saturated, mo.torque)
        scales.append(ctl._lag_scale)
        for _ in range(2):
            state = step(state, mo.motors, True, True, z, z, z)
            w_meas = filt(state.w_body, 0.001) if filt is not None else state.w_body
    g = np.asarray(GOAL)
    m = step_metrics(np.array(ts), np.array(qs), np.array([0.0]), g[None, :],
                     include_initial=True)[0]
    settle = math.inf if m.settling_time_s is None else m.settling_time_s
    return settle, m.overshoot_deg / m.step_deg, ctl.effectiveness, scales


def test_the_filter_lag_is_its_group_delay():
    """A ramp through the control filters comes out late by exactly the computed lag (the
    group delay at 0 Hz), about sqrt(2) / (2 pi f_c) for the low pass alone."""
    for fs, fc, nf in ((1000.0, 40.0, 0.0), (1000.0, 40.0, 120.0), (500.0, 80.0, 0.0)):
        f = ControlGyroFilter(fc, nf, 20.0)
        dt = 1.0 / fs
        out = (0.0, 0.0, 0.0)
        n = int(0.5 * fs)
        for k in range(n):
            t = k * dt
            out = f((t, 2.0 * t, -t), dt)
        t_last = (n - 1) * dt
        lag = control_gyro_delay_s(fs, fc, nf, 20.0)
        assert f.delay_s == pytest.approx(lag)
        assert t_last - out[0] == pytest.approx(lag, rel=1e-6)
        assert 2.0 * t_last - out[1] == pytest.approx(2.0 * lag, rel=1e-6)
        if nf == 0.0 and fc < 0.05 * fs:  # far below Nyquist: the analog Butterworth's
            assert lag == pytest.approx(math.sqrt(2.0) / (2.0 * math.pi * fc), rel=0.01)
    assert control_gyro_delay_s(1000.0, 0.0) == 0.0
    assert control_gyro_delay_s(1000.0, 600.0) == 0.0  # above Nyquist: PX4 turns it off


def test_filtered_rates_are_not_learned_as_rotor_lag():
    truth_s, truth_os, _, truth_scales = _roll(0.0, False)
    blind_s, _, blind_eff, blind_scales = _roll(40.0, False)
    told_s, told_os, told_eff, told_scales = _roll(40.0, True)
    assert set(truth_scales) == {1.0}
    # not told: the filtered rates look like slow, weak rotors and the step is slower
    assert max(blind_scales) > 1.0 or blind_eff < 0.9
    assert blind_s > 1.04 * truth_s
    # told: the nominal model wins at the end, and the roll settles as on the true rates
    assert told_scales[-1] == 1.0 and told_eff == pytest.approx(1.0, abs=0.05)
    assert told_s <= 1.03 * truth_s
    assert told_os <= 0.02 and truth_os <= 0.02


def test_slow_rotors_are_still_learned_through_the_filter():
    _, _, eff, scales = _roll(40.0, True, motor_lag_scale=2.0, seconds=0.15)
    assert scales[-1] > 1.0 and eff == pytest.approx(1.0, abs=0.05)


def test_no_rate_lag_leaves_the_law_exactly_as_it_was():
    p = default_params()
    a, b = SlerpAttitudeController(p), SlerpAttitudeController(p)
    b.set_rate_lag(0.0)
    q, w = qm.IDENTITY, (0.0, 0.0, 0.0)
    for _ in range(200):
        oa = a.update(q, w, GOAL, 0.002)
        ob = b.update(q, w, GOAL, 0.002)
        assert oa.torque == ob.torque
        w = (w[0] + 0.002 * oa.torque[0] / p.ixx, w[1], w[2])
        q = qm.integrate(q, w, 0.002)
    with pytest.raises(ValueError, match="rate lag"):
        a.set_rate_lag(-0.001)
    with pytest.raises(ValueError, match="rate lag"):
        a.set_rate_lag(math.nan)


def test_the_core_keeps_the_rate_lag_across_a_parameter_change():
    from fc.core import FlightCore

    core = FlightCore(default_params())
    assert isinstance(core.controller, SlerpAttitudeController)
    assert core.controller.rate_lag_s == 0.0
    core.set_rate_lag(0.0056)
    core.set_params(default_params())  # the law is rebuilt: the lag stays
    assert isinstance(core.controller, SlerpAttitudeController)
    assert core.controller.rate_lag_s == 0.0056


@pytest.mark.parametrize("cutoff_hz, notch_hz", [(40.0, 0.0), (90.0, 0.0), (40.0, 120.0)])
def test_the_control_filter_is_pxs_filters_bit_for_bit(cutoff_hz: float, notch_hz: float) -> None:
    """The control-rate filter (its low pass inlined on the default path) gives exactly what
    PX4's LowPassFilter2p (after NotchFilter) gives, from the steady start on the first
    sample."""
    from fc.estimation.gyro_filters import LowPassFilter2p, NotchFilter

    rng = np.random.default_rng(2)
    xs = rng.normal(scale=2.0, size=(2000, 3)).tolist()
    f = ControlGyroFilter(cutoff_hz, notch_hz, 20.0)
    lp = [LowPassFilter2p(1000.0, cutoff_hz) for _ in range(3)]
    nf = [NotchFilter() for _ in range(3)]
    for k, x in enumerate(xs):
        got = f((x[0], x[1], x[2]), 0.001)
        want = []
        for i in range(3):
            v = x[i]
            if notch_hz > 0.0:
                if k == 0:
                    nf[i].set_parameters(1000.0, notch_hz, 20.0)
                    nf[i].reset(v)
                v = nf[i].apply(v)
            if k == 0:
                lp[i].reset(x[i])
            want.append(lp[i].apply(v))
        assert got == tuple(want)
