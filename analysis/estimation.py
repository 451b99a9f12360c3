"""The estimator's error in a flight log: the flight controller's ATTITUDE_QUATERNION (its
estimate, on the estimator path) against the simulator's HIL_STATE_QUATERNION (ground truth),
matched on the simulation clock."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from analysis.flightlog import FlightLog


@dataclass(frozen=True)
class EstimatorError:
    """Attitude error of the estimate against the truth, deg (total rotation angle)."""

    samples: int
    rms_deg: float
    p95_deg: float
    max_deg: float
    tilt_rms_deg: float  # the angle between the estimated and the true body z axes

    def text(self) -> str:
        return (f"estimator: attitude error against the ground truth: RMS {self.rms_deg:.3f} "
                f"deg, 95 % {self.p95_deg:.3f}, max {self.max_deg:.3f} (tilt RMS "
                f"{self.tilt_rms_deg:.3f}), {self.samples} samples")

    def as_dict(self) -> dict[str, float | int]:
        return {"samples": self.samples, "rms_deg": self.rms_deg, "p95_deg": self.p95_deg,
                "max_deg": self.max_deg, "tilt_rms_deg": self.tilt_rms_deg}


def _z_axis(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q.T
    return np.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], axis=1)


def estimator_error(flight: FlightLog, tolerance_s: float = 0.0015,
                    skip_s: float = 0.0) -> EstimatorError | None:
    """The error where an estimate and a truth sample are within ``tolerance_s`` of each other
    (after ``skip_s`` from the first estimate); None when the log has no estimate or truth."""
    if flight.t_estimate is None or flight.q_estimate is None:
        return None
    t_e, q_e, t_t, q_t = flight.t_estimate, flight.q_estimate, flight.t, flight.q
    if not len(t_e) or len(t_t) < 2:
        return None
    idx = np.clip(np.searchsorted(t_t, t_e), 1, len(t_t) - 1)
    near = np.where(np.abs(t_t[idx - 1] - t_e) < np.abs(t_t[idx] - t_e), idx - 1, idx)
    ok = (np.abs(t_t[near] - t_e) <= tolerance_s) & (t_e >= t_e[0] + skip_s)
    if not np.any(ok):
        return None
    qe, qt = q_e[ok], q_t[near[ok]]
    d = np.abs(np.sum(qe * qt, axis=1))
    err = np.degrees(2.0 * np.arccos(np.clip(d, 0.0, 1.0)))
    tilt = np.degrees(np.arccos(np.clip(np.sum(_z_axis(qe) * _z_axis(qt), axis=1), -1, 1)))
    return EstimatorError(int(ok.sum()), float(np.sqrt(np.mean(err ** 2))),
                          float(np.percentile(err, 95)), float(err.max()),
                          float(np.sqrt(np.mean(tilt ** 2))))
