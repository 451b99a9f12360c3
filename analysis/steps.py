"""Attitude step-response metrics on plain numpy arrays (pure; no file or plotting here).

Inputs are time series: the attitude ``q`` (N, 4) at times ``t`` (s), and the commanded target
``q_target`` (M, 4) at times ``t_target``. A *step* starts at every change of the target; its
window runs to the next change (or the end of the data).

Per step (angles in degrees, times in seconds from the step start):

- ``step_deg``: rotation from the attitude at the step start to the new target;
- ``rise_time_s``: 10 % to 90 % of the way along the step (progress along the step axis);
- ``settling_time_s``: from which on the error stays within 2 degrees (None: never);
- ``settling_time_5pct_s``: the same with a band of 5 % of the step;
- ``overshoot_deg``: how far the progress along the step axis passes the target;
- ``final_error_deg`` and ``rms_error_deg`` over the window;
- ``max_great_circle_deviation_deg``: the largest distance (as an attitude angle) between the
  attitude and the great circle through the start attitude and the target: the seed's
  across-track component, zero for a perfect SLERP;
- ``peak_rate_dps``: largest body-rate magnitude; ``saturation_time_s``: time with any motor at
  its limit (when motor outputs are given).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

SETTLE_BAND_DEG = 2.0
TARGET_CHANGE_DEG = 0.05


@dataclass(frozen=True)
class StepMetrics:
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

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _qmul(a: Array, b: Array) -> Array:
    """Row-wise Hamilton product of (N, 4) arrays (or broadcastable)."""
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def _conj(q: Array) -> Array:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def angle_deg(q_a: Array, q_b: Array) -> Array:
    """Rotation angle between attitudes (rows), degrees, shortest path."""
    c = np.abs(np.sum(q_a * q_b, axis=-1))
    return np.degrees(2.0 * np.arccos(np.clip(c, 0.0, 1.0)))


def find_target_changes(
    t_target: Array, q_target: Array, min_change_deg: float = TARGET_CHANGE_DEG
) -> list[int]:
    """Indices into the target series where the target differs from the previous one."""
    if len(t_target) == 0:
        return []
    idx = [0]
    ref = q_target[0]
    for i in range(1, len(q_target)):
        if angle_deg(ref[None, :], q_target[i][None, :])[0] > min_change_deg:
            idx.append(i)
            ref = q_target[i]
    return idx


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
) -> list[StepMetrics]:
    """Metrics of every target step.

    Args:
        t, q: attitude samples, s and (N, 4) unit quaternions (w, x, y, z).
        t_target, q_target: the commanded target, as logged (ATTITUDE_TARGET), s and (M, 4).
        w: body rates (N, 3) rad/s at ``t``, optional.
        t_motors, motors: motor commands (K, 4) in [0, 1], optional.
        t_end: end of the last window (default: the last attitude sample).
        include_initial: also report the first target (usually level at start, no step).
    """
    t = np.asarray(t, dtype=float)
    q = np.asarray(q, dtype=float)
    t_target = np.asarray(t_target, dtype=float)
    q_target = np.asarray(q_target, dtype=float)
    if len(t) == 0 or len(t_target) == 0:
        return []
    changes = find_target_changes(t_target, q_target)
    if not include_initial:
        changes = changes[1:]
    end_all = float(t[-1]) if t_end is None else t_end
    out: list[StepMetrics] = []
    for n, ci in enumerate(changes):
        t0 = float(t_target[ci])
        t1 = float(t_target[changes[n + 1]]) if n + 1 < len(changes) else end_all
        sel = (t >= t0) & (t <= t1)
        if sel.sum() < 2:
            continue
        ts = t[sel] - t0
        qs = q[sel]
        goal = q_target[ci]
        start = qs[0]
        m = _one_step(ts, qs, start, goal)
        peak = None
        if w is not None:
            ws = np.asarray(w, dtype=float)[sel]
            peak = float(np.degrees(np.max(np.linalg.norm(ws, axis=1))))
        sat = None
        if t_motors is not None and motors is not None and len(t_motors) > 1:
            tm = np.asarray(t_motors, dtype=float)
            mm = np.asarray(motors, dtype=float)
            msel = (tm >= t0) & (tm < t1)
            if msel.any():
                at_limit = np.any((mm[msel] >= 0.999) | (mm[msel] <= 0.001), axis=1)
                dt_m = float(np.median(np.diff(tm)))
                sat = float(at_limit.sum() * dt_m)
        out.append(
            StepMetrics(
                t_start_s=t0, peak_rate_dps=peak, saturation_time_s=sat, window_s=t1 - t0, **m
            )
        )
    return out


def _one_step(ts: Array, qs: Array, start: Array, goal: Array) -> dict[str, Any]:
    # Align signs with the start so that the path is continuous on the 3-sphere.
    if np.dot(goal, start) < 0:
        goal = -goal
    signs = np.where(np.sum(qs * start, axis=1) < 0, -1.0, 1.0)
    qs = qs * signs[:, None]
    err = angle_deg(qs, goal[None, :])
    # step axis and angle (world frame) of q_goal * conj(q_start)
    d = _qmul(goal[None, :], _conj(start[None, :]))[0]
    if d[0] < 0:
        d = -d
    s = float(np.linalg.norm(d[1:]))
    step_rad = 2.0 * math.atan2(s, d[0])
    step_deg = math.degrees(step_rad)
    axis = d[1:] / s if s > 1e-12 else np.array([1.0, 0.0, 0.0])
    # progress along the axis: the rotation vector of q(t) * conj(q_start), projected
    rel = _qmul(qs, _conj(start[None, :]))
    rel = rel * np.where(rel[:, 0] < 0, -1.0, 1.0)[:, None]
    vn = np.linalg.norm(rel[:, 1:], axis=1)
    ang = 2.0 * np.arctan2(vn, rel[:, 0])
    with np.errstate(invalid="ignore", divide="ignore"):
        unit = np.where(vn[:, None] > 1e-12, rel[:, 1:] / np.maximum(vn, 1e-300)[:, None], 0.0)
    progress = np.degrees(ang * (unit @ axis))
    # great-circle deviation: distance of q from the plane span{start, q_step} in R^4
    q_step = _qmul(np.concatenate([[0.0], axis])[None, :], start[None, :])[0]
    proj = np.outer(qs @ start, start) + np.outer(qs @ q_step, q_step)
    off = np.linalg.norm(qs - proj, axis=1)
    gc_dev = float(np.degrees(2.0 * np.arcsin(np.clip(off.max(), 0.0, 1.0))))

    rise = None
    if step_deg > 1e-6:
        frac = progress / step_deg
        i10 = np.flatnonzero(frac >= 0.1)
        i90 = np.flatnonzero(frac >= 0.9)
        if len(i10) and len(i90):
            rise = float(ts[i90[0]] - ts[i10[0]])

    def settle(band: float) -> float | None:
        outside = np.flatnonzero(err > band)
        if len(outside) == 0:
            return 0.0
        last = outside[-1]
        if last == len(err) - 1:
            return None
        return float(ts[last + 1])

    return dict(
        step_deg=step_deg,
        rise_time_s=rise,
        settling_time_s=settle(SETTLE_BAND_DEG),
        settling_time_5pct_s=settle(max(0.05 * step_deg, 1e-9)),
        overshoot_deg=float(max(0.0, progress.max() - step_deg)) if step_deg > 1e-6 else 0.0,
        final_error_deg=float(err[-1]),
        rms_error_deg=float(np.sqrt(np.mean(err**2))),
        max_great_circle_deviation_deg=gc_dev,
        axis_world=(float(axis[0]), float(axis[1]), float(axis[2])),
    )


def format_table(steps: list[StepMetrics], title: str = "") -> str:
    """A readable fixed-width table of step metrics."""

    def f(x: float | None, nd: int = 3) -> str:
        return "never" if x is None else f"{x:.{nd}f}"

    lines = []
    if title:
        lines.append(title)
    header = (
        f"{'#':>2} {'t0 s':>7} {'step deg':>8} {'rise s':>7} {'settle s':>8} {'overshoot':>9}"
        f" {'final deg':>9} {'gc dev':>7} {'peak dps':>8}"
    )
    lines.append(header)
    lines.append("-" * len(header))
    for i, s in enumerate(steps, 1):
        lines.append(
            f"{i:>2} {s.t_start_s:>7.2f} {s.step_deg:>8.1f} {f(s.rise_time_s):>7} "
            f"{f(s.settling_time_s):>8} {s.overshoot_deg:>8.2f}d {s.final_error_deg:>9.2f}"
            f" {s.max_great_circle_deviation_deg:>7.2f} "
            f"{(f(s.peak_rate_dps, 0) if s.peak_rate_dps is not None else '-'):>8}"
        )
    return "\n".join(lines)
