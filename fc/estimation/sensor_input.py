"""The flight controller's sensor path: HIL_SENSOR in, checked, into the estimator; at each
period tick the attitude and body rates the controller steers on.

`SensorInput` is pure (no socket, no clock): the process hands it each HIL_SENSOR's fields
(PX4 units: m/s^2, rad/s, gauss) and each tick's simulation time. It

- drops and reports bad samples: NaN or infinite values, a time that does not advance
  (duplicates from a lockstep resend are dropped silently);
- flags saturated readings (within 1 % of the ICM-42688-P-class full scale PX4's simulator
  uses: +-2000 deg/s, +-16 g): a clipped gyro sample is still integrated (the best there is)
  and reported; a clipped accelerometer sample keeps its window out of the gravity fusion;
- notices dropouts (a gap in ``time_usec`` longer than 1.5 nominal periods: reported, the
  prediction bridges it) and a frozen sensor (``SENS_IMU_FROZEN`` identical consecutive
  gyro-and-accel samples: a fault);
- declares the stream stale when a tick finds no valid sample within ``COM_IMU_LOSS_T`` of
  simulation time, or the sensor frozen: `fault` is set (the process then disarms, as for a
  dead link, and refuses to arm) until fresh samples arrive, when the estimator starts again
  from the accelerometer and magnetometer;
- reports the estimator's rejections (accelerometer not seeing gravity, magnetic disturbance)
  as events on their transitions, not once per fusion.

The attitude it returns is never NaN: the estimator discards non-finite fusions, and without
an initialized estimate `tick` returns None.

Gyro filtering for control: `control_gyro_filter`, a callable ``(rates rad/s, dt s) -> rates``
applied to the bias-corrected gyro at each sample; by default fc/estimation/control_gyro.py
(PX4's IMU_GYRO_CUTOFF low pass and IMU_GYRO_NF0 notch, on issue 14's filters).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

from fc.estimation.ekf import AttitudeEkf, Quat, Vec3
from fc.estimation.params import EstimatorParams

GYRO_CLIP = math.radians(2000.0) * 0.99  # rad/s
ACCEL_CLIP = 16.0 * 9.80665 * 0.99  # m/s^2
FIELDS_ACCEL = 0b111
FIELDS_GYRO = 0b111000
FIELDS_MAG = 0b111000000
SEVERITY_CRITICAL = 2
SEVERITY_WARNING = 4
SEVERITY_INFO = 6
REPORT_AFTER_S = 0.5  # s of continuous rejection before an event says so


@dataclass
class SensorStats:
    """Counters of the sensor path."""

    samples: int = 0  # valid IMU samples given to the estimator
    duplicates: int = 0  # time did not advance (lockstep resends)
    non_finite: int = 0  # NaN or inf in a field that was marked updated
    gyro_clipped: int = 0
    accel_clipped: int = 0
    gaps: int = 0  # dropouts bridged by the prediction
    stale: int = 0  # times the stream was declared stale or frozen
    no_gyro: int = 0  # HIL_SENSOR without the gyro bits (nothing to integrate)
    events: list[tuple[int, str]] = field(default_factory=list)


class SensorInput:
    """HIL_SENSOR samples -> estimator -> (q, rates) at each tick (module docstring).

    Args:
        params: estimator and sensor-path tuning.
        imu_period_s: nominal IMU period, s (for dropout detection; learned if None).
    """

    def __init__(self, params: EstimatorParams | None = None,
                 imu_period_s: float | None = None) -> None:
        self.params = params or EstimatorParams()
        self.ekf = AttitudeEkf(self.params)
        self.stats = SensorStats()
        self.imu_period_s = imu_period_s
        self.fault: str | None = "no IMU data yet"
        self.control_gyro_filter: Callable[[Vec3, float], Vec3] | None = None
        self._build_filter()
        self.rates: Vec3 = (0.0, 0.0, 0.0)
        #: the last sample's bias-corrected rates before the control filters, rad/s (for a
        #: controller with its own gyro pipeline: PX4's chain)
        self.rates_raw: Vec3 = (0.0, 0.0, 0.0)
        self._last_us: int | None = None  # time of the last valid sample
        self._last_raw: tuple[float, ...] | None = None
        self._same = 0
        self._mag: Vec3 | None = None
        self._acc_rej_s = self._mag_rej_s = 0.0  # how long each has been rejected
        self._acc_told = self._mag_told = False
        self._frozen = False

    def _build_filter(self) -> None:
        p = self.params
        self.control_gyro_filter = None
        if p.gyro_cutoff_hz > 0.0 or p.gyro_nf0_hz > 0.0:
            from fc.estimation.control_gyro import ControlGyroFilter

            self.control_gyro_filter = ControlGyroFilter(p.gyro_cutoff_hz, p.gyro_nf0_hz,
                                                         p.gyro_nf0_bw_hz)

    def set_params(self, params: EstimatorParams) -> None:
        """New tuning in flight (the ground station's PARAM_SET): the estimate is kept; the
        control-rate filters are rebuilt if theirs changed (designed on the next sample)."""
        old, self.params = self.params, params
        self.ekf.set_params(params)
        if (params.gyro_cutoff_hz, params.gyro_nf0_hz, params.gyro_nf0_bw_hz) != (
                old.gyro_cutoff_hz, old.gyro_nf0_hz, old.gyro_nf0_bw_hz):
            self._build_filter()

    def _say(self, severity: int, text: str) -> None:
        self.stats.events.append((severity, text))

    def take_events(self) -> list[tuple[int, str]]:
        out, self.stats.events = self.stats.events, []
        return out

    # -- samples -----------------------------------------------------------------------------
    def on_hil_sensor(self, time_usec: int, accel: Vec3, gyro: Vec3, mag: Vec3,
                      fields_updated: int) -> None:
        """One HIL_SENSOR (id 0): time us, accel m/s^2, gyro rad/s, mag gauss, FRD."""
        st = self.stats
        last = self._last_us
        if last is not None and time_usec <= last:
            st.duplicates += 1
            return
        if not fields_updated & FIELDS_GYRO:
            st.no_gyro += 1
            return
        has_acc = bool(fields_updated & FIELDS_ACCEL)
        has_mag = bool(fields_updated & FIELDS_MAG)
        g0, g1, g2 = gyro
        bad = not math.isfinite(g0 + g1 + g2)
        if has_acc and not math.isfinite(accel[0] + accel[1] + accel[2]):
            bad = True
        if bad:
            st.non_finite += 1
            if st.non_finite == 1 or st.non_finite % 1000 == 0:
                self._say(SEVERITY_WARNING, f"IMU NaN/inf sample dropped ({st.non_finite})")
            return
        if has_mag and not math.isfinite(mag[0] + mag[1] + mag[2]):
            st.non_finite += 1
            has_mag = False
        # frozen: a real sensor's noise never repeats the same six readings for long
        raw = (g0, g1, g2, accel[0], accel[1], accel[2]) if has_acc else (g0, g1, g2)
        if raw == self._last_raw:
            self._same += 1
            if self._same + 1 >= self.params.frozen_samples and not self._frozen:
                self._frozen = True
                self._declare_stale(f"IMU frozen ({self._same + 1} samples)")
            return
        self._last_raw = raw
        if self._frozen:
            self._frozen = False
        self._same = 0
        # dropouts
        if last is None:
            dt = self.imu_period_s or 0.001
        else:
            dt = (time_usec - last) * 1e-6
            nominal = self.imu_period_s
            if nominal is None:
                self.imu_period_s = nominal = dt
            elif dt > 1.5 * nominal:
                st.gaps += 1
                if st.gaps == 1 or st.gaps % 100 == 0:
                    self._say(SEVERITY_WARNING, f"IMU dropout: {dt * 1000:.0f} ms gap ({st.gaps})")
        self._last_us = time_usec
        # |x| >= clip, as chained comparisons (the values are finite here; no calls)
        gc, ac = GYRO_CLIP, -GYRO_CLIP
        clipped_g = not (ac < g0 < gc and ac < g1 < gc and ac < g2 < gc)
        if has_acc:
            a0, a1, a2 = accel
            gc, ac = ACCEL_CLIP, -ACCEL_CLIP
            clipped_a = not (ac < a0 < gc and ac < a1 < gc and ac < a2 < gc)
        else:
            clipped_a = False
        if clipped_g:
            st.gyro_clipped += 1
            if st.gyro_clipped == 1 or st.gyro_clipped % 1000 == 0:
                self._say(SEVERITY_WARNING, f"Gyro saturated ({st.gyro_clipped} samples)")
        if clipped_a:
            st.accel_clipped += 1
            if st.accel_clipped == 1 or st.accel_clipped % 1000 == 0:
                self._say(SEVERITY_WARNING, f"Accel saturated ({st.accel_clipped} samples)")
        m = mag if has_mag else None
        if m is not None:
            self._mag = m
        ekf = self.ekf
        if self.fault is not None:
            # (re)start: attitude from this sample, once the accelerometer reads about g
            if not has_acc or clipped_a:
                return
            n = math.sqrt(accel[0] ** 2 + accel[1] ** 2 + accel[2] ** 2)
            if abs(n - 9.80665) > 3.0:
                return
            if self.ekf.initialized:  # after a fault: start over, keep nothing stale
                self.ekf = ekf = AttitudeEkf(self.params)
            ekf.initialize(accel, self._mag)
            was = self.fault
            self.fault = None
            self._say(SEVERITY_INFO, "EKF: attitude initialized" if was == "no IMU data yet"
                      else "IMU back: EKF restarted")
        st.samples += 1
        fused = ekf.update_imu(gyro, accel if has_acc else None, dt, m, clipped_a, clipped_g)
        b0, b1, b2 = ekf.bg  # ekf.rates(gyro), inlined
        self.rates_raw = w = (g0 - b0, g1 - b1, g2 - b2)
        f = self.control_gyro_filter
        self.rates = f(w, dt) if f is not None else w
        if fused:
            self._report(ekf)

    def _report(self, ekf: AttitudeEkf) -> None:
        """Events on lasting changes only: a rejection is announced once it has lasted
        `REPORT_AFTER_S` of fusions (a manoeuvre's brief rejections stay quiet, counted in the
        estimator), and its end only if it was announced."""
        s = ekf.status
        period = self.params.predict_us * 1e-6
        self._acc_rej_s = self._acc_rej_s + period if s.accel_reason else 0.0
        if s.accel_reason and self._acc_rej_s >= REPORT_AFTER_S and not self._acc_told:
            self._acc_told = True
            self._say(SEVERITY_INFO, f"EKF: accel rejected: {s.accel_reason}")
        elif not s.accel_reason and self._acc_told:
            self._acc_told = False
            self._say(SEVERITY_INFO, "EKF: accel used again")
        self._mag_rej_s = self._mag_rej_s + period if s.mag_reason else 0.0
        if s.mag_reason and self._mag_rej_s >= REPORT_AFTER_S and not self._mag_told:
            self._mag_told = True
            self._say(SEVERITY_WARNING, f"EKF: mag rejected: {s.mag_reason}")
        elif not s.mag_reason and self._mag_told:
            self._mag_told = False
            self._say(SEVERITY_INFO, "EKF: mag used again")

    def _declare_stale(self, why: str) -> None:
        if self.fault is None:
            self.fault = why
            self.stats.stale += 1
            self._say(SEVERITY_CRITICAL, f"Sensor failure: {why}")

    # -- the period tick ---------------------------------------------------------------------
    def tick(self, time_us: int) -> tuple[Quat, Vec3] | None:
        """The attitude (body -> NED) and control rates (rad/s FRD) at the tick of simulation
        time ``time_us``; None while the estimate is invalid (see `fault`)."""
        last = self._last_us
        if self.fault is None and (last is None or
                                   time_us - last > self.params.imu_loss_s * 1e6):
            age = math.inf if last is None else (time_us - last) * 1e-3
            self._declare_stale(f"IMU stale ({age:.0f} ms)")
        if self.fault is not None:
            return None
        return self.ekf.q, self.rates
