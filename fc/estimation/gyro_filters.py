"""Gyro filters as PX4 v1.16.1's mathlib has them (``src/lib/mathlib/math/filter/``): the
2nd-order Butterworth low pass ``LowPassFilter2p``, the 2nd-order ``NotchFilter`` and the
1st-order ``AlphaFilter``. Pure (no clock, no I/O); one instance filters one scalar channel
(PX4 keeps one per axis), in float64 where PX4 computes in float32.

Behaviour kept from PX4 (it matters when a parameter is 0 or out of range, or a filter starts):

- invalid settings (sample rate <= 0, cutoff <= 0 or at/above Nyquist, not finite) *disable*
  the filter: it passes its input through unchanged (PX4 never raises);
- :meth:`LowPassFilter2p.reset` puts the filter at steady state on a sample and returns the
  filtered sample; a notch starts at steady state on its first sample;
- :class:`AlphaFilter` is ``y += alpha * (x - y)`` with ``alpha = dt / (dt + tau)``,
  ``tau = 1 / (2 pi f_c)``; it starts at 0 unless reset.

Each filter also gives its exact discrete frequency response (:meth:`frequency_response`,
complex gain at a frequency in Hz), which the tests hold the measured response to.

Units: frequencies in Hz, intervals in s; samples in whatever unit the caller filters.
"""

from __future__ import annotations

import cmath
import math

__all__ = ["AlphaFilter", "LowPassFilter2p", "NotchFilter"]

_FLT_EPSILON = 1.1920929e-07  # PX4's FLT_EPSILON (float32), used where PX4 compares with it


def _finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


def _biquad_response(b: tuple[float, float, float], a: tuple[float, float], f_hz: float,
                     fs_hz: float) -> complex:
    """``(b0 + b1 z^-1 + b2 z^-2) / (1 + a1 z^-1 + a2 z^-2)`` at ``z = exp(j 2 pi f / fs)``."""
    if fs_hz <= 0.0:
        return complex(b[0])  # disabled: b = (1, 0, 0), a = (0, 0)
    zi = cmath.exp(-2j * math.pi * f_hz / fs_hz)
    return (b[0] + b[1] * zi + b[2] * zi * zi) / (1.0 + a[0] * zi + a[1] * zi * zi)


class LowPassFilter2p:
    """PX4's ``math::LowPassFilter2p``: 2nd-order Butterworth low pass by the bilinear
    transform with pre-warping (so the gain at the cutoff is exactly -3 dB), direct form II.

    Construct disabled (pass-through) or with ``(sample_freq_hz, cutoff_freq_hz)``.
    """

    __slots__ = ("_a1", "_a2", "_b0", "_b1", "_b2", "_cutoff", "_d1", "_d2", "_fs")

    def __init__(self, sample_freq_hz: float = 0.0, cutoff_freq_hz: float = 0.0) -> None:
        self.disable()
        if sample_freq_hz > 0.0 or cutoff_freq_hz > 0.0:
            self.set_cutoff_frequency(sample_freq_hz, cutoff_freq_hz)

    @property
    def cutoff_freq_hz(self) -> float:
        """Cutoff in Hz (0 when disabled)."""
        return self._cutoff

    @property
    def sample_freq_hz(self) -> float:
        """Sample rate in Hz (0 when disabled)."""
        return self._fs

    @property
    def coefficients(self) -> tuple[tuple[float, float, float], tuple[float, float]]:
        """``((b0, b1, b2), (a1, a2))``, normalized so ``a0 = 1``."""
        return (self._b0, self._b1, self._b2), (self._a1, self._a2)

    def set_cutoff_frequency(self, sample_freq_hz: float, cutoff_freq_hz: float) -> None:
        """Design for ``cutoff_freq_hz`` at ``sample_freq_hz``; clears the state. An invalid
        pair (either <= 0, cutoff >= Nyquist, not finite) disables the filter, as in PX4."""
        fs, fc = sample_freq_hz, cutoff_freq_hz
        if fs <= 0.0 or fc <= 0.0 or fc >= fs / 2.0 or not _finite(fs, fc):
            self.disable()
            return
        self._d1 = self._d2 = 0.0
        self._cutoff = max(fc, fs * 0.001)
        self._fs = fs
        ohm = math.tan(math.pi * self._cutoff / fs)
        k = 2.0 * math.cos(math.pi / 4.0) * ohm
        c = 1.0 + k + ohm * ohm
        self._b0 = ohm * ohm / c
        self._b1 = 2.0 * self._b0
        self._b2 = self._b0
        self._a1 = 2.0 * (ohm * ohm - 1.0) / c
        self._a2 = (1.0 - k + ohm * ohm) / c
        if not _finite(self._b0, self._b1, self._b2, self._a1, self._a2):
            self.disable()

    def disable(self) -> None:
        """Pass-through: ``b = (1, 0, 0)``, ``a = (0, 0)``, state cleared."""
        self._fs = self._cutoff = 0.0
        self._d1 = self._d2 = 0.0
        self._b0, self._b1, self._b2 = 1.0, 0.0, 0.0
        self._a1 = self._a2 = 0.0

    def apply(self, sample: float) -> float:
        """Filter one sample; returns the output."""
        d0 = sample - self._d1 * self._a1 - self._d2 * self._a2
        out = d0 * self._b0 + self._d1 * self._b1 + self._d2 * self._b2
        self._d2 = self._d1
        self._d1 = d0
        return out

    def reset(self, sample: float) -> float:
        """Put the filter at steady state on ``sample`` (0 if not finite) and return the
        filtered sample (which is ``sample``)."""
        x = sample if math.isfinite(sample) else 0.0
        k = 1.0 + self._a1 + self._a2
        if abs(k) > _FLT_EPSILON:
            self._d1 = self._d2 = x / k
            if not math.isfinite(self._d1):
                self._d1 = self._d2 = x
        else:
            self._d1 = self._d2 = x
        return self.apply(x)

    def frequency_response(self, f_hz: float) -> complex:
        """Complex gain at ``f_hz`` (exact for the discrete filter)."""
        return _biquad_response((self._b0, self._b1, self._b2), (self._a1, self._a2), f_hz,
                                self._fs)

    def magnitude_response(self, f_hz: float) -> float:
        """``|H|`` at ``f_hz`` (PX4's ``getMagnitudeResponse``)."""
        return abs(self.frequency_response(f_hz))


class NotchFilter:
    """PX4's ``math::NotchFilter``: 2nd-order notch at ``notch_freq_hz`` with stop band
    ``bandwidth_hz`` (bilinear, pre-warped), direct form I; starts at steady state on its first
    sample. Disabled (pass-through) until :meth:`set_parameters` succeeds."""

    __slots__ = ("_a1", "_a2", "_b0", "_b1", "_b2", "_bw", "_f0", "_fs", "_init",
                 "_x1", "_x2", "_y1", "_y2")

    def __init__(self) -> None:
        self._bw = self._f0 = self._fs = 0.0
        self._b0 = self._b1 = self._b2 = self._a1 = self._a2 = 0.0
        self.disable()

    @property
    def notch_freq_hz(self) -> float:
        """Notch frequency in Hz (0 when disabled)."""
        return self._f0

    @property
    def bandwidth_hz(self) -> float:
        """Stop-band width in Hz (0 when disabled)."""
        return self._bw

    @property
    def initialized(self) -> bool:
        """Whether the state has been set (by the first sample or :meth:`reset`)."""
        return self._init

    @property
    def coefficients(self) -> tuple[tuple[float, float, float], tuple[float, float]]:
        """``((b0, b1, b2), (a1, a2))``, normalized so ``a0 = 1``."""
        return (self._b0, self._b1, self._b2), (self._a1, self._a2)

    def set_parameters(self, sample_freq_hz: float, notch_freq_hz: float,
                       bandwidth_hz: float) -> bool:
        """Design the notch. Returns False (and disables the filter, as PX4) on an invalid set:
        any value <= 0, the notch at/above Nyquist, or not finite. As in PX4, a change of the
        notch frequency alone keeps the state unless it moves by more than the bandwidth; a
        change of bandwidth or sample rate by more than 1 % restarts the filter."""
        fs, f0, bw = sample_freq_hz, notch_freq_hz, bandwidth_hz
        if fs <= 0.0 or f0 <= 0.0 or bw <= 0.0 or f0 >= fs / 2.0 or not _finite(fs, f0, bw):
            self.disable()
            return False
        f_min = fs * 0.001
        f0_new = max(f0, f_min)
        bw_new = max(bw, f_min)
        fs_diff = abs(fs - self._fs)
        bw_diff = abs(bw_new - self._bw)
        if fs_diff <= _FLT_EPSILON and bw_diff <= _FLT_EPSILON:
            f0_diff = abs(f0_new - self._f0)
            if f0_diff > _FLT_EPSILON:
                self._f0 = f0_new
                beta = -math.cos(2.0 * math.pi * f0_new / self._fs)
                self._b1 = 2.0 * beta * self._b0
                self._a1 = self._b1
                if f0_diff > self._bw:
                    self._init = False
            return True
        self._fs, self._f0, self._bw = fs, f0_new, bw_new
        alpha = math.tan(math.pi * bw_new / fs)
        beta = -math.cos(2.0 * math.pi * f0_new / fs)
        a0_inv = 1.0 / (alpha + 1.0)
        self._b0 = a0_inv
        self._b1 = 2.0 * beta * a0_inv
        self._b2 = a0_inv
        self._a1 = self._b1
        self._a2 = (1.0 - alpha) * a0_inv
        if not _finite(self._b0, self._b1, self._b2, self._a2):
            self.disable()
            return False
        if bw_diff > 0.01 * self._bw or fs_diff > 0.01 * self._fs:
            self._init = False
        return True

    def disable(self) -> None:
        """Pass-through, not initialized."""
        self._f0 = self._bw = self._fs = 0.0
        self._b0, self._b1, self._b2 = 1.0, 0.0, 0.0
        self._a1 = self._a2 = 0.0
        self._x1 = self._x2 = self._y1 = self._y2 = 0.0
        self._init = False

    def reset(self, sample: float | None = None) -> None:
        """``reset()``: restart on the next sample. ``reset(x)``: steady state on ``x`` now
        (0 if not finite)."""
        if sample is None:
            self._init = False
            return
        x = sample if math.isfinite(sample) else 0.0
        self._x1 = self._x2 = x
        y = x * (self._b0 + self._b1 + self._b2) / (1.0 + self._a1 + self._a2)
        self._y1 = self._y2 = y if math.isfinite(y) else 0.0
        self._init = True

    def apply(self, sample: float) -> float:
        """Filter one sample; returns the output."""
        if not self._init:
            self.reset(sample)
        out = (self._b0 * sample + self._b1 * self._x1 + self._b2 * self._x2
               - self._a1 * self._y1 - self._a2 * self._y2)
        self._x2 = self._x1
        self._x1 = sample
        self._y2 = self._y1
        self._y1 = out
        return out

    def frequency_response(self, f_hz: float) -> complex:
        """Complex gain at ``f_hz`` (exact for the discrete filter)."""
        return _biquad_response((self._b0, self._b1, self._b2), (self._a1, self._a2), f_hz,
                                self._fs)

    def magnitude_response(self, f_hz: float) -> float:
        """``|H|`` at ``f_hz`` (PX4's ``getMagnitudeResponse``)."""
        return abs(self.frequency_response(f_hz))


class AlphaFilter:
    """PX4's ``AlphaFilter<float>``: ``y += alpha * (x - y)``, a 1st-order low pass with time
    constant ``tau`` at sample interval ``dt`` when ``alpha = dt / (dt + tau)``.

    Two ways to run it, as in PX4: a fixed rate (:meth:`set_cutoff_freq` with the sample rate,
    then :meth:`update`), or a time constant set once (:meth:`set_cutoff`, or the constructor)
    and :meth:`update_dt` with each sample's interval. State starts at 0.
    """

    __slots__ = ("_alpha", "_state", "_tau")

    def __init__(self, time_constant_s: float = 0.0) -> None:
        self._tau = time_constant_s
        self._alpha = 0.0
        self._state = 0.0

    @property
    def alpha(self) -> float:
        return self._alpha

    @property
    def state(self) -> float:
        """The last output."""
        return self._state

    @property
    def time_constant_s(self) -> float:
        return self._tau

    @property
    def cutoff_freq_hz(self) -> float:
        """``1 / (2 pi tau)`` (inf for tau = 0, as PX4's division gives)."""
        return 1.0 / (2.0 * math.pi * self._tau) if self._tau > 0.0 else math.inf

    def set_parameters(self, sample_interval_s: float, time_constant_s: float) -> None:
        """``alpha = dt / (dt + tau)`` (kept unchanged if ``dt + tau`` is not positive)."""
        den = time_constant_s + sample_interval_s
        if den > _FLT_EPSILON:
            self._alpha = sample_interval_s / den
        self._tau = time_constant_s

    def set_cutoff_freq(self, sample_freq_hz: float, cutoff_freq_hz: float) -> bool:
        """Fixed-rate design; False (nothing changed) on an invalid pair, as PX4: either <= 0,
        cutoff >= Nyquist, not finite. (PX4 then typically sets alpha 1: pass-through.)"""
        fs, fc = sample_freq_hz, cutoff_freq_hz
        if fs <= 0.0 or fc <= 0.0 or fc >= fs / 2.0 or not _finite(fs, fc):
            return False
        self.set_parameters(1.0 / fs, 1.0 / (2.0 * math.pi * fc))
        return True

    def set_cutoff(self, cutoff_freq_hz: float) -> None:
        """PX4's one-argument ``setCutoffFreq``: ``tau = 1 / (2 pi f_c)`` (0 for ``f_c`` <= 0:
        pass-through once :meth:`update_dt` runs); alpha follows on the next
        :meth:`update_dt`."""
        self._tau = 1.0 / (2.0 * math.pi * cutoff_freq_hz) if cutoff_freq_hz > _FLT_EPSILON \
            else 0.0

    def set_alpha(self, alpha: float) -> None:
        self._alpha = alpha

    def reset(self, sample: float) -> None:
        """Set the state (the output) to ``sample``."""
        self._state = sample

    def update(self, sample: float) -> float:
        """One sample at the designed rate; returns the output."""
        self._state = self._state + self._alpha * (sample - self._state)
        return self._state

    def update_dt(self, sample: float, dt_s: float) -> float:
        """One sample ``dt_s`` after the last (alpha from the time constant); the output."""
        self.set_parameters(dt_s, self._tau)
        return self.update(sample)

    def frequency_response(self, f_hz: float, sample_freq_hz: float) -> complex:
        """Complex gain at ``f_hz`` when run at ``sample_freq_hz`` with the current alpha:
        ``alpha / (1 - (1 - alpha) z^-1)``."""
        zi = cmath.exp(-2j * math.pi * f_hz / sample_freq_hz)
        return self._alpha / (1.0 - (1.0 - self._alpha) * zi)
