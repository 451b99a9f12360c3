"""Gyro filtering for control on the sensor path, as PX4's vehicle_angular_velocity does it:
a 2nd-order low pass at ``IMU_GYRO_CUTOFF`` (PX4 v1.16.1 default 40 Hz) and an optional notch
at ``IMU_GYRO_NF0_FRQ`` / ``IMU_GYRO_NF0_BW`` (default off), per axis at the gyro's sample
rate. The filters are issue 14's (fc/estimation/gyro_filters.py, PX4 mathlib's
LowPassFilter2p and NotchFilter); this module only wires three of each into the hook
`fc.estimation.sensor_input.SensorInput.control_gyro_filter`.
"""

from __future__ import annotations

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
        self.delay_s = control_gyro_delay_s(fs, self.cutoff_hz,
                                            self.notch_hz if self._use_notch else 0.0,
                                            self.notch_bw_hz)

    def __call__(self, w: Vec3, dt: float) -> Vec3:
        if self._fs == 0.0 and dt > 0.0:
            self._design(dt, w)
        x, y, z = w
        if self._use_notch:
            nf = self._nf
            x, y, z = nf[0].apply(x), nf[1].apply(y), nf[2].apply(z)
        lp = self._lp
        return (lp[0].apply(x), lp[1].apply(y), lp[2].apply(z))
