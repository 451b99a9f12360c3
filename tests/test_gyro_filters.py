"""PX4 mathlib's gyro filters (fc/estimation/gyro_filters.py): the measured frequency response
(sines through the filter, gain and phase fitted at steady state) against the analytic response
of the designed filter, and the design properties PX4 relies on."""

from __future__ import annotations

import cmath
import math

import numpy as np
import pytest

from fc.estimation.gyro_filters import AlphaFilter, LowPassFilter2p, NotchFilter

FS = 500.0  # Hz, the control rate of this project's loop


def measured_response(step, f_hz: float, fs: float = FS, n_settle: int = 3000,
                      n_fit: int = 2000) -> complex:
    """Complex gain of ``step`` (one sample in, one out) at ``f_hz``: drive a unit sine, drop
    the transient, fit ``out = A sin + B cos`` by least squares."""
    t = np.arange(n_settle + n_fit) / fs
    x = np.sin(2 * math.pi * f_hz * t)
    y = np.array([step(float(v)) for v in x])[n_settle:]
    ph = 2 * math.pi * f_hz * t[n_settle:]
    m = np.column_stack([np.sin(ph), np.cos(ph)])
    (a, b), *_ = np.linalg.lstsq(m, y, rcond=None)
    return complex(a, b)  # out = Re{H} sin + Im{H} cos  <=>  out = |H| sin(ph + arg H)


FREQS = (0.5, 5.0, 20.0, 40.0, 80.0, 150.0, 230.0)


@pytest.mark.parametrize("fc", [20.0, 40.0, 100.0])
def test_lowpass2p_measured_response_matches_the_analytic_one(fc):
    for f in FREQS:
        lp = LowPassFilter2p(FS, fc)
        h = measured_response(lp.apply, f)
        expect = lp.frequency_response(f)
        assert abs(h - expect) < 1e-6, (f, h, expect)


@pytest.mark.parametrize("fc", [10.0, 40.0, 120.0])
def test_lowpass2p_is_a_butterworth_with_minus_3db_at_the_cutoff(fc):
    lp = LowPassFilter2p(FS, fc)
    assert lp.magnitude_response(fc) == pytest.approx(1 / math.sqrt(2), rel=1e-9)
    assert lp.magnitude_response(0.0) == pytest.approx(1.0, rel=1e-12)
    # 2nd order: -12 dB/octave well above the cutoff (bilinear: warped frequencies)
    ohm_c = math.tan(math.pi * fc / FS)
    f_hi = min(4 * fc, 0.45 * FS)
    ohm = math.tan(math.pi * f_hi / FS) / ohm_c
    assert lp.magnitude_response(f_hi) == pytest.approx(1 / math.sqrt(1 + ohm**4), rel=1e-9)
    # phase at the cutoff of a 2nd-order Butterworth: -90 deg
    assert math.degrees(cmath.phase(lp.frequency_response(fc))) == pytest.approx(-90.0, abs=1e-6)


def test_lowpass2p_reset_starts_at_steady_state_and_bad_settings_pass_through():
    lp = LowPassFilter2p(FS, 40.0)
    assert lp.reset(2.5) == pytest.approx(2.5)
    assert all(lp.apply(2.5) == pytest.approx(2.5) for _ in range(50))
    for fs, fc in ((FS, 0.0), (FS, 250.0), (0.0, 40.0), (FS, math.nan)):
        off = LowPassFilter2p(fs, fc)
        assert off.cutoff_freq_hz == 0.0
        assert [off.apply(v) for v in (1.0, -3.0, 7.5)] == [1.0, -3.0, 7.5]


@pytest.mark.parametrize(("f0", "bw"), [(60.0, 20.0), (120.0, 30.0)])
def test_notch_measured_response_matches_analytic_and_stops_its_band(f0, bw):
    for f in (*FREQS, f0):
        nf = NotchFilter()
        assert nf.set_parameters(FS, f0, bw)
        h = measured_response(nf.apply, f)
        assert abs(h - nf.frequency_response(f)) < 1e-6, f
    nf = NotchFilter()
    nf.set_parameters(FS, f0, bw)
    assert nf.magnitude_response(f0) < 1e-9
    assert nf.magnitude_response(0.0) == pytest.approx(1.0, rel=1e-12)
    assert nf.magnitude_response(FS / 2) == pytest.approx(1.0, rel=1e-9)
    # the -3 dB edges are bw apart in the pre-warped frequency
    gains = [(f, nf.magnitude_response(f)) for f in np.linspace(1.0, FS / 2 - 1.0, 20000)]
    band = [f for f, g in gains if g < 1 / math.sqrt(2)]
    lo, hi = band[0], band[-1]
    assert lo < f0 < hi
    assert hi - lo == pytest.approx(bw, rel=0.05)


def test_notch_starts_at_steady_state_and_invalid_disables():
    nf = NotchFilter()
    nf.set_parameters(FS, 80.0, 20.0)
    assert all(nf.apply(1.5) == pytest.approx(1.5) for _ in range(20))  # no start transient
    assert not nf.set_parameters(FS, 0.0, 20.0)  # IMU_GYRO_NF0_FRQ = 0: off
    assert nf.notch_freq_hz == 0.0
    assert [nf.apply(v) for v in (1.0, 2.0, -4.0)] == [1.0, 2.0, -4.0]


@pytest.mark.parametrize("fc", [2.0, 30.0, 100.0])
def test_alpha_filter_measured_response_matches_analytic(fc):
    af = AlphaFilter()
    assert af.set_cutoff_freq(FS, fc)
    tau = 1 / (2 * math.pi * fc)
    assert af.alpha == pytest.approx((1 / FS) / (1 / FS + tau))
    for f in FREQS:
        af.reset(0.0)
        h = measured_response(af.update, f)
        assert abs(h - af.frequency_response(f, FS)) < 1e-6, f
    # near the continuous 1st-order response well below Nyquist
    af.reset(0.0)
    h = af.frequency_response(fc / 4, FS)
    cont = 1 / (1 + 1j * (fc / 4) / fc)
    assert abs(h - cont) < 0.02 + 2 * math.pi * fc / FS


def test_alpha_filter_with_dt_is_the_same_filter_and_invalid_rejected():
    a, b = AlphaFilter(), AlphaFilter()
    a.set_cutoff_freq(FS, 2.0)
    b.set_cutoff(2.0)  # PX4's MC_YAW_TQ_CUTOFF use: tau set once, dt per sample
    xs = np.random.default_rng(3).normal(size=200)
    assert [a.update(float(x)) for x in xs] == pytest.approx(
        [b.update_dt(float(x), 1 / FS) for x in xs], rel=1e-12)
    c = AlphaFilter()
    assert not c.set_cutoff_freq(FS, 300.0)
    assert not c.set_cutoff_freq(FS, 0.0)
    c.set_alpha(1.0)
    assert c.update(4.0) == 4.0
