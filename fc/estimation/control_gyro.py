"""Gyro filtering for control on the sensor path, as PX4's vehicle_angular_velocity does it:
a 2nd-order low pass at ``IMU_GYRO_CUTOFF`` (PX4 v1.16.1 default 40 Hz) and an optional notch
at ``IMU_GYRO_NF0_FRQ`` / ``IMU_GYRO_NF0_BW`` (default off), per axis at the gyro's sample
rate. The filters are issue 14's (fc/estimation/gyro_filters.py, PX4 mathlib's
LowPassFilter2p and NotchFilter); this module only wires three of each into the hook
`fc.estimation.sensor_input.SensorInput.control_gyro_filter`.
"""

from __future__ import annotations

import math

from fc.estimation.gyro_filters import LowPassFilter2p, NotchFilter

Vec3 = tuple[float, float, float]


def _biquad_delay(b: tuple[float, float, float], a: tuple[float, float]) -> float:
    """Group delay at zero frequency of ``(b0 + b1 z^-1 + b2 z^-2) / (1 + a1 z^-1 + a2
    z^-2)``, in samples: ``sum(k b_k) / sum(b_k) - sum(k a_k) / sum(a_k)``."""
    sb = b[0] + b[1] + b[2]
    sa = 1.0 + a[0] + a[1]
    return (b[1] + 2.0 * b[2]) / sb - (a[0] + 2.0 * a[1]) / sa


def control_gyro_delay_s(sample_rate_hz: float, cutoff_hz: float, notch_hz: float = 0.0,
                         notch_bw_hz: float = 20.0) -> float:
    """The low-frequency lag (group delay at 0 Hz, s) of the control-rate filters as
    :class:`ControlGyroFilter` designs them at ``sample_rate_hz``: what the rates a
    controller steers on trail the true ones by, for a slow manoeuvre (the 40 Hz low pass
    at 1 kHz: 5.6 ms, about ``sqrt(2) / (2 pi f_c)``). A filter that is off (or that PX4
    would refuse, e.g. a cutoff above Nyquist) adds nothing."""
    total = 0.0
    if sample_rate_hz <= 0.0:
        return 0.0
    if cutoff_hz > 0.0:
        lp = LowPassFilter2p(sample_rate_hz, cutoff_hz)
        if lp.cutoff_freq_hz > 0.0:
            total += _biquad_delay(*lp.coefficients)
    if notch_hz > 0.0:
        nf = NotchFilter()
        if nf.set_parameters(sample_rate_hz, notch_hz, notch_bw_hz):
            total += _biquad_delay(*nf.coefficients)
    return total / sample_rate_hz


class ControlGyroFilter:
    """``(rates rad/s, dt s) -> filtered rates``; designed for the first sample's rate.

    Args:
        cutoff_hz: low-pass cutoff, Hz (0: no low pass).
        notch_hz: notch centre, Hz (0: no notch).
        notch_bw_hz: notch bandwidth, Hz.
    """

    def __init__(self, cutoff_hz: float, notch_hz: float = 0.0, notch_bw_hz: float = 20.0) -> None:
        self.cutoff_hz = cutoff_hz
        self.notch_hz = notch_hz
        self.notch_bw_hz = notch_bw_hz
        self._lp = [LowPassFilter2p() for _ in range(3)]
        self._nf = [NotchFilter() for _ in range(3)]
        self._fs = 0.0
        self._use_notch = False
        #: the filters' low-frequency lag, s (`control_gyro_delay_s`); 0 until designed
        self.delay_s = 0.0
        # the low pass alone (the default), inlined: its coefficients and the three axes'
        # states (d1, d2 each), the same arithmetic as LowPassFilter2p.apply
        self._lp_c: tuple[float, float, float, float, float] | None = None
        self._lp_d = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    def _design(self, dt: float, w: Vec3) -> None:
        self._fs = fs = 1.0 / dt
        for i in range(3):
            if self.cutoff_hz > 0.0:
                self._lp[i].set_cutoff_frequency(fs, self.cutoff_hz)
                self._lp[i].reset(w[i])
            self._use_notch = self.notch_hz > 0.0 and self._nf[i].set_parameters(
                fs, self.notch_hz, self.notch_bw_hz)
            if self._use_notch:
                self._nf[i].reset(w[i])
        lp0 = self._lp[0]
        if not self._use_notch and lp0.cutoff_freq_hz > 0.0:
            (b0, b1, b2), (a1, a2) = lp0.coefficients
            self._lp_c = (b0, b1, b2, a1, a2)
            k = 1.0 + a1 + a2  # steady state on the first sample, as LowPassFilter2p.reset
            xs = [v if math.isfinite(v) else 0.0 for v in w]
            d = [x / k if abs(k) > 1.1920929e-07 and math.isfinite(x / k) else x for x in xs]
            # ... and reset's own apply of that sample (then __call__ applies it again)
            e = [x - di * a1 - di * a2 for x, di in zip(xs, d, strict=True)]
            self._lp_d = (e[0], d[0], e[1], d[1], e[2], d[2])
        else:
            self._lp_c = None
        self.delay_s = control_gyro_delay_s(fs, self.cutoff_hz,
                                            self.notch_hz if self._use_notch else 0.0,
                                            self.notch_bw_hz)

    def __call__(self, w: Vec3, dt: float) -> Vec3:
        if self._fs == 0.0 and dt > 0.0:
            self._design(dt, w)
        x, y, z = w
        c = self._lp_c
        if c is not None:
            b0, b1, b2, a1, a2 = c
            x1, x2, y1, y2, z1, z2 = self._lp_d
            dx = x - x1 * a1 - x2 * a2
            dy = y - y1 * a1 - y2 * a2
            dz = z - z1 * a1 - z2 * a2
            self._lp_d = (dx, x1, dy, y1, dz, z1)
            return (dx * b0 + x1 * b1 + x2 * b2, dy * b0 + y1 * b1 + y2 * b2,
                    dz * b0 + z1 * b1 + z2 * b2)
        if self._use_notch:
            nf = self._nf
            x, y, z = nf[0].apply(x), nf[1].apply(y), nf[2].apply(z)
        lp = self._lp
        return (lp[0].apply(x), lp[1].apply(y), lp[2].apply(z))
