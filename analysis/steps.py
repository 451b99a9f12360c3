"""Attitude step-response metrics on plain numpy arrays (pure; no file or plotting here).

Inputs are time series: the attitude ``q`` (N, 4) at times ``t`` (s), and the commanded target
``q_target`` (M, 4) at times ``t_target``. A *step* starts at every change of the target; its
window runs to the next change, the next stop (a disarm, ``t_stops``) or the end of the data.
The first target of a log is not a step (the log does not say when it was commanded) unless
``include_initial`` asks for it.

Per step (angles in degrees, times in seconds from the step start ``t_start_s``):

- ``step_deg``: rotation (shortest path) from the attitude at the step start to the new target;
- ``path_deg``: the angle the vehicle had to travel along the way it took: ``step_deg``, or
  ``360 - step_deg`` when a near-180-degree step went round the other way;
- ``rise_time_s``: 10 % to 90 % of the way along the step (progress along the step axis);
- ``settling_time_s``: from which on the error stays within 2 degrees (None: not within the
  window); ``settling_time_5pct_s``: the same with a band of 5 % of the step;
- ``overshoot_deg``: how far the progress along the step axis passes the target;
- ``final_error_deg`` (last sample of the window) and ``rms_error_deg`` over the window;
- ``max_great_circle_deviation_deg``: the largest distance (as an attitude angle) between the
  attitude and the great circle through the start attitude and the target: the seed's
  across-track component, zero for a perfect SLERP;
- ``peak_rate_dps`` (body-rate magnitude) and ``peak_rates_dps`` (per body axis, FRD);
- ``saturation_time_s``: time with any motor at its limit (when motor outputs are given).

Crossing times (rise, settling) are interpolated linearly between samples. Progress along the
step axis is the signed rotation angle about it of ``q(t) * conj(q_start)`` on a sign-continuous
quaternion path, so it runs on past 180 degrees instead of wrapping.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from geometry import quaternion_batch as qb

Array = NDArray[np.float64]

SETTLE_BAND_DEG = 2.0
SETTLE_BAND_PCT = 5.0
TARGET_CHANGE_DEG = 0.05
NEAR_HALF_TURN_DEG = 170.0
"""Steps at least this large may legitimately go round either way (the two paths differ by at
most 20 degrees): the direction is taken from the data."""
MOTOR_LIMIT_EPS = 1e-3


@dataclass(frozen=True)
class StepMetrics:
    """Metrics of one attitude step (see the module docstring; degrees, seconds)."""

    t_start_s: float
    step_deg: float
    rise_time_s: float | None
    settling_time_s: float | None
    settling_time_5pct_s: float | None
    overshoot_deg: float
    final_error_deg: float
    rms_error_deg: float
    max_great_circle_deviation_deg: float
    peak_rate_dps: float | None
    saturation_time_s: float | None
    window_s: float
    axis_world: tuple[float, float, float]
    path_deg: float = 0.0
    peak_rates_dps: tuple[float, float, float] | None = None
    q_start: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    q_goal: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    samples: int = 0
    sample_period_s: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON-ready values (tuples become lists; None stays None)."""
        d = asdict(self)
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        return d


# --------------------------------------------------------------------------------------------
# Quaternion helpers on arrays


def angle_deg(q_a: Array, q_b: Array) -> Array:
    """Rotation angle between attitudes (rows), degrees, shortest path, in [0, 180]."""
    c = np.abs(np.sum(q_a * q_b, axis=-1))
    return np.degrees(2.0 * np.arccos(np.clip(c, 0.0, 1.0)))


def sign_continuous(q: Array) -> Array:
    """``q`` with rows negated where needed so that consecutive rows have a non-negative dot
    product (the same attitudes, a continuous path on the 3-sphere)."""
    q = np.asarray(q, dtype=float)
    if len(q) < 2:
        return q.copy()
    flips = np.sum(q[1:] * q[:-1], axis=1) < 0
    sign = np.concatenate([[1.0], np.where(np.cumsum(flips) % 2 == 1, -1.0, 1.0)])
    return q * sign[:, None]


def find_target_changes(
    t_target: Array, q_target: Array, min_change_deg: float = TARGET_CHANGE_DEG
) -> list[int]:
    """Indices into the target series where the target differs by more than
    ``min_change_deg`` from the target at the previous change (index 0 always included)."""
    if len(t_target) == 0:
        return []
    q_target = np.asarray(q_target, dtype=float)
    cand = (np.flatnonzero(np.any(q_target[1:] != q_target[:-1], axis=1)) + 1).tolist()
    cos_lim = math.cos(math.radians(min_change_deg) / 2.0)
    rows = q_target.tolist()
    idx = [0]
    ref = rows[0]
    for i in cand:
        r = rows[i]
        if abs(ref[0] * r[0] + ref[1] * r[1] + ref[2] * r[2] + ref[3] * r[3]) < cos_lim:
            idx.append(i)
            ref = r
    return idx


# --------------------------------------------------------------------------------------------
# Metrics


def step_metrics(
    t: Array,
    q: Array,
    t_target: Array,
    q_target: Array,
    w: Array | None = None,
    t_motors: Array | None = None,
    motors: Array | None = None,
    t_end: float | None = None,
    include_initial: bool = False,
    *,
    t_stops: Array | None = None,
    min_change_deg: float = TARGET_CHANGE_DEG,
    band_deg: float = SETTLE_BAND_DEG,
) -> list[StepMetrics]:
    """Metrics of every target step.

    Args:
        t, q: attitude samples, s (increasing) and (N, 4) unit quaternions (w, x, y, z),
            body->world; either sign.
        t_target, q_target: the commanded target, as logged (ATTITUDE_TARGET), s and (M, 4).
        w: body rates (N, 3) rad/s (FRD) at ``t``, optional.
        t_motors, motors: motor commands (K, 4) in [0, 1], optional.
        t_end: end of the last window (default: the last attitude sample).
        include_initial: also report the first target (usually not a step).
        t_stops: times (s) that end a window, e.g. disarms; optional.
        min_change_deg: smaller target changes are not steps.
        band_deg: settling band, degrees.

    A step whose start has no attitude sample at or before it, or whose window holds fewer
    than two samples, is left out.
    """
    t = np.asarray(t, dtype=float)
    q = sign_continuous(np.asarray(q, dtype=float))
    t_target = np.asarray(t_target, dtype=float)
    q_target = np.asarray(q_target, dtype=float)
    if len(t) < 2 or len(t_target) == 0:
        return []
    changes = find_target_changes(t_target, q_target, min_change_deg)
    if not include_initial:
        changes = changes[1:]
    end_all = float(t[-1]) if t_end is None else float(t_end)
    stops = np.sort(np.asarray(t_stops, dtype=float)) if t_stops is not None else np.zeros(0)
    period = float(np.median(np.diff(t)))
    w_arr = None if w is None else np.asarray(w, dtype=float)
    out: list[StepMetrics] = []
    for n, ci in enumerate(changes):
        t0 = float(t_target[ci])
        t1 = float(t_target[changes[n + 1]]) if n + 1 < len(changes) else end_all
        later = stops[stops > t0]
        if len(later):
            t1 = min(t1, float(later[0]))
        i0 = int(np.searchsorted(t, t0, side="right")) - 1
        i1 = int(np.searchsorted(t, t1, side="right"))
        if i0 < 0 or i1 - i0 < 2 or t[i0] < t0 - 3.0 * period:
            continue  # no attitude at the step start
        ts = t[i0:i1] - t0
        qs = q[i0:i1]
        m = _one_step(ts, qs, q_target[ci], band_deg)
        peak = peaks = None
        if w_arr is not None:
            ws = w_arr[i0:i1]
            peak = float(np.degrees(np.max(np.linalg.norm(ws, axis=1))))
            px, py, pz = np.degrees(np.max(np.abs(ws), axis=0)).tolist()
            peaks = (px, py, pz)
        out.append(
            StepMetrics(
                t_start_s=t0,
                peak_rate_dps=peak,
                peak_rates_dps=peaks,
                saturation_time_s=_saturation_time(t_motors, motors, t0, t1),
                window_s=t1 - t0,
                samples=len(ts),
                sample_period_s=period,
                **m,
            )
        )
    return out


def _saturation_time(
    t_motors: Array | None, motors: Array | None, t0: float, t1: float
) -> float | None:
    """Seconds in ``[t0, t1)`` with any motor command at 0 or 1 (each sample holds until the
    next one, at most three median periods)."""
    if t_motors is None or motors is None or len(t_motors) < 2:
        return None
    tm = np.asarray(t_motors, dtype=float)
    mm = np.asarray(motors, dtype=float)
    dt_med = float(np.median(np.diff(tm)))
    dt = np.minimum(np.diff(np.concatenate([tm, [tm[-1] + dt_med]])), 3.0 * dt_med)
    sel = (tm >= t0) & (tm < t1)
    if not sel.any():
        return None
    at_limit = np.any((mm[sel] >= 1.0 - MOTOR_LIMIT_EPS) | (mm[sel] <= MOTOR_LIMIT_EPS), axis=1)
    # the last sample of the window holds only until t1
    dts = np.minimum(dt[sel], np.maximum(t1 - tm[sel], 0.0))
    return float(np.sum(dts[at_limit]))


def _first_crossing(ts: Array, y: Array, level: float) -> float | None:
    """First time ``y`` reaches ``level`` (rising), interpolated; None if never."""
    hit = np.flatnonzero(y >= level)
    if not len(hit):
        return None
    i = int(hit[0])
    if i == 0:
        return float(max(ts[0], 0.0))
    y0, y1 = float(y[i - 1]), float(y[i])
    f = (level - y0) / (y1 - y0) if y1 != y0 else 1.0
    return float(max(ts[i - 1] + f * (ts[i] - ts[i - 1]), 0.0))


def _settling(ts: Array, err: Array, band: float) -> float | None:
    """Time from which ``err`` stays within ``band`` to the end of the window, interpolated
    between the last sample outside and the next; None if the last sample is outside."""
    outside = np.flatnonzero(err > band)
    if not len(outside):
        return 0.0
    j = int(outside[-1])
    if j == len(err) - 1:
        return None
    e0, e1 = float(err[j]), float(err[j + 1])
    f = (e0 - band) / (e0 - e1) if e0 != e1 else 1.0
    return float(max(ts[j] + f * (ts[j + 1] - ts[j]), 0.0))


def _one_step(ts: Array, qs: Array, goal: Array, band_deg: float) -> dict[str, Any]:
    """Metrics of one window: ``ts`` from the step start (first sample at or before 0), ``qs``
    sign-continuous attitudes, ``goal`` the target."""
    start = qs[0]
    goal = np.asarray(goal, dtype=float)
    goal = goal / np.linalg.norm(goal)
    if np.dot(goal, start) < 0:
        goal = -goal
    err = angle_deg(qs, goal[None, :])
    # step axis (world frame) and angle of q_goal * conj(q_start), shortest path
    d = qb.mul(goal[None, :], qb.conj(start[None, :]))[0]
    s = float(np.linalg.norm(d[1:]))
    step_deg = math.degrees(2.0 * math.atan2(s, abs(float(d[0]))))
    axis = d[1:] / s if s > 1e-12 else np.array([1.0, 0.0, 0.0])
    if d[0] < 0:
        axis = -axis
    # progress: signed rotation angle about the axis of q(t) * conj(q_start); qs is continuous
    # and starts at q_start, so rel starts at identity and the angle runs past 180 degrees
    rel = qb.mul(qs, qb.conj(start[None, :]))
    progress = np.degrees(2.0 * np.arctan2(rel[:, 1:] @ axis, rel[:, 0]))
    path_deg = step_deg
    if step_deg >= NEAR_HALF_TURN_DEG and -float(progress.min()) > float(progress.max()):
        # went round the other way: the same great circle, travelled the long way
        axis = -axis
        progress = -progress
        path_deg = 360.0 - step_deg
    # great-circle deviation: distance of q from the plane span{start, q_step} in R^4
    q_step = qb.mul(np.concatenate([[0.0], axis])[None, :], start[None, :])[0]
    proj = np.outer(qs @ start, start) + np.outer(qs @ q_step, q_step)
    off = np.linalg.norm(qs - proj, axis=1)
    gc_dev = float(np.degrees(2.0 * np.arcsin(np.clip(off.max(), 0.0, 1.0))))

    rise = None
    overshoot = 0.0
    if path_deg > 1e-6:
        frac = progress / path_deg
        t10 = _first_crossing(ts, frac, 0.1)
        t90 = _first_crossing(ts, frac, 0.9)
        if t10 is not None and t90 is not None:
            rise = t90 - t10
        overshoot = float(max(0.0, float(progress.max()) - path_deg))
    # RMS over time (trapezoid), from the step start on: independent of the sample rate
    inside = ts >= 0.0
    t_in, e_in = (ts[inside], err[inside]) if inside.sum() >= 2 else (ts, err)
    span = float(t_in[-1] - t_in[0])
    if span > 0:
        e2 = e_in**2
        ms = float(np.sum(0.5 * (e2[1:] + e2[:-1]) * np.diff(t_in))) / span
    else:
        ms = float(np.mean(e_in**2))
    return dict(
        step_deg=step_deg,
        path_deg=path_deg,
        rise_time_s=rise,
        settling_time_s=_settling(ts, err, band_deg),
        settling_time_5pct_s=_settling(ts, err, max(SETTLE_BAND_PCT / 100.0 * step_deg, 1e-9)),
        overshoot_deg=overshoot,
        final_error_deg=float(err[-1]),
        rms_error_deg=math.sqrt(ms),
        max_great_circle_deviation_deg=gc_dev,
        axis_world=(float(axis[0]), float(axis[1]), float(axis[2])),
        q_start=tuple(float(x) for x in start),
        q_goal=tuple(float(x) for x in goal),
    )
