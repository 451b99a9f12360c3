"""Step analysis of one or more flight logs, and its reports: table, CSV, JSON, PNG plots, HTML.

The analysis core (:func:`analyze`) is pure on a :class:`analysis.flightlog.FlightLog`; the
writers take the results. Units in reports are human (degrees, deg/s, seconds), as everywhere
at the edge. Plots use matplotlib's Agg backend (no display), imported only when plotting.
"""

from __future__ import annotations

import base64
import csv
import html
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from analysis.flightlog import FlightLog
from analysis.steps import (
    SETTLE_BAND_DEG,
    SETTLE_BAND_PCT,
    StepMetrics,
    angle_deg,
    sign_continuous,
    step_metrics,
)

Array = NDArray[np.float64]

try:  # the bounds module is written alongside; the analysis works without it
    from analysis.bounds import StepBound, step_bound
except ImportError:  # pragma: no cover - only while analysis/bounds.py is absent
    StepBound = Any  # type: ignore[misc,assignment]
    step_bound = None  # type: ignore[assignment]


@dataclass(frozen=True)
class StepBounds:
    """Time-optimal reference of one step (s): the band time along the optimum (what settling
    to the band can at best achieve) for the 2-degree and the 5 % band, and the full time."""

    band_s: float
    band_5pct_s: float
    total_s: float
    alpha_max: float
    rate_limit_binds: bool


@dataclass(frozen=True)
class LogAnalysis:
    """The result of :func:`analyze` for one log."""

    label: str
    flight: FlightLog
    steps: list[StepMetrics]
    bounds: list[StepBounds | None]
    notes: tuple[str, ...] = field(default=())
    vehicle_name: str | None = None
    #: parameters whose value in the log differs from the flight controller's default:
    #: name -> (default, value); None when the log holds no parameters
    params_changed: dict[str, tuple[float | None, float]] | None = None
    rate_max_rad_s: float = math.inf

    @property
    def passed(self) -> bool:
        """Every step settled within the band (and there was at least one)."""
        return bool(self.steps) and all(s.settling_time_s is not None for s in self.steps)

    @property
    def path(self) -> Path:
        return self.flight.path


def _band_time(b: Any) -> float:
    band = getattr(b, "band_s", None)
    return float(band if band is not None else b.rate_limited_band_s)


def analyze(
    flight: FlightLog,
    label: str,
    *,
    vehicle: Any | None = None,
    rate_max_rad_s: float = math.inf,
    band_deg: float = SETTLE_BAND_DEG,
    min_step_deg: float = 0.5,
    params: dict[str, float] | None = None,
) -> LogAnalysis:
    """Step metrics of ``flight`` and, when a vehicle is given (and analysis.bounds is
    available), the time-optimal bound of every step (rate limit ``rate_max_rad_s``).
    ``params``: the flight controller's parameters when the caller knows them (the launcher
    does); default: the PARAM_VALUEs in the log, if a ground station asked for them."""
    steps = step_metrics(
        flight.t, flight.q, flight.t_target, flight.q_target, flight.w, flight.t_motors,
        flight.motors, t_stops=flight.t_disarm, min_change_deg=min_step_deg, band_deg=band_deg,
    )
    notes: list[str] = []
    bounds: list[StepBounds | None] = []
    if vehicle is not None and step_bound is None:
        notes.append("time-optimal bounds unavailable (analysis.bounds not importable)")
    for s in steps:
        if vehicle is None or step_bound is None:
            bounds.append(None)
            continue
        try:
            b = step_bound(vehicle, s.q_start, s.q_goal, rate_max_rad_s, band_deg)
            b5 = step_bound(
                vehicle, s.q_start, s.q_goal, rate_max_rad_s,
                max(SETTLE_BAND_PCT / 100.0 * s.step_deg, 1e-9),
            )
        except ValueError as exc:
            notes.append(f"step at {s.t_start_s:.2f} s: no bound ({exc})")
            bounds.append(None)
            continue
        bounds.append(
            StepBounds(
                band_s=_band_time(b), band_5pct_s=_band_time(b5), total_s=float(b.rate_limited_s),
                alpha_max=float(b.alpha_max),
                rate_limit_binds=bool(getattr(b, "rate_limit_binds", False)),
            )
        )
    if flight.motors is None:
        notes.append("no motor outputs (HIL_ACTUATOR_CONTROLS or SERVO_OUTPUT_RAW): "
                     "no saturation time")
    st = flight.data.stats
    if st.bad_bytes_skipped or st.truncated_tail_bytes:
        notes.append(
            f"skipped {st.bad_bytes_skipped} bad bytes in {st.bad_regions} regions "
            f"({st.crc_failures} CRC failures) and {st.truncated_tail_bytes} truncated tail "
            "bytes; every valid record was read"
        )
    if st.unknown_message_ids:
        ids = ", ".join(str(k) for k in sorted(st.unknown_ids))
        notes.append(f"{st.unknown_message_ids} records of message IDs not in the dialect "
                     f"({ids}) ignored")
    if not steps:
        notes.append("no attitude steps found (ATTITUDE_TARGET never changed)")
    return LogAnalysis(
        label=label, flight=flight, steps=steps, bounds=bounds, notes=tuple(notes),
        vehicle_name=getattr(vehicle, "name", None) if vehicle is not None else None,
        params_changed=params_changed(params if params is not None else flight.params),
        rate_max_rad_s=rate_max_rad_s,
    )


def params_changed(
    params: dict[str, float] | None,
) -> dict[str, tuple[float | None, float]] | None:
    """The parameters of ``params`` whose value differs from the flight controller's default
    (name -> (default, value); default None for a name our flight controller does not have).
    None when ``params`` is None (the log holds none)."""
    if params is None:
        return None
    try:
        from fc.params.store import ParamStore

        defaults = ParamStore(None).values()
    except Exception:  # pragma: no cover - the flight controller's package is absent
        defaults = {}
    out: dict[str, tuple[float | None, float]] = {}
    for name, value in sorted(params.items()):
        d = defaults.get(name)
        if d is None or not math.isclose(d, value, rel_tol=1e-6, abs_tol=1e-9):
            out[name] = (d, value)
    return out


def euler_deg_of(q: Sequence[float]) -> tuple[float, float, float]:
    """ZYX Euler angles (roll, pitch, yaw), degrees, of one unit quaternion (w, x, y, z)."""
    w, x, y, z = (float(v) for v in q)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return math.degrees(roll), math.degrees(pitch), math.degrees(yaw)


def target_text(q: Sequence[float]) -> str:
    """A target as ``r 60 p 0 y -30`` (ZYX Euler angles, whole degrees)."""
    r, p, y = (round(v) + 0 for v in euler_deg_of(q))
    return f"r {r} p {p} y {y}"


AXIS_NAME_TOL_DEG = 15.0


def step_axis_name(q_from: Sequence[float], q_to: Sequence[float]) -> str:
    """The axis of the rotation from ``q_from`` to ``q_to`` as seen in the body at the start
    (``conj(q_from) * q_to``, shortest way): ``roll+``, ``pitch-``, ``yaw+``, ... within
    :data:`AXIS_NAME_TOL_DEG` of a body axis, else the unit vector (FRD) as ``[+.28 -.48 -.83]``;
    ``-`` for no rotation."""
    a = [float(v) for v in q_from]
    b = [float(v) for v in q_to]
    w = a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]
    x = a[0] * b[1] - a[1] * b[0] - a[2] * b[3] + a[3] * b[2]
    y = a[0] * b[2] + a[1] * b[3] - a[2] * b[0] - a[3] * b[1]
    z = a[0] * b[3] - a[1] * b[2] + a[2] * b[1] - a[3] * b[0]
    if w < 0:
        x, y, z = -x, -y, -z
    n = math.sqrt(x * x + y * y + z * z)
    if n < 1e-9:
        return "-"
    v = (x / n, y / n, z / n)
    k = max(range(3), key=lambda i: abs(v[i]))
    if abs(v[k]) >= math.cos(math.radians(AXIS_NAME_TOL_DEG)):
        return ("roll", "pitch", "yaw")[k] + ("+" if v[k] > 0 else "-")

    def short(c: float) -> str:
        return f"{c:+.2f}".replace("0.", ".")

    return "[" + " ".join(short(c) for c in v) + "]"


def _ratio(x: float | None, ref: float | None) -> float | None:
    if x is None or ref is None or not ref > 0 or not math.isfinite(ref):
        return None
    return x / ref


def _clean(v: Any) -> Any:
    """JSON-safe: non-finite floats -> None, recursively."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    return v


def step_rows(a: LogAnalysis, log_index: int = 0) -> list[dict[str, Any]]:
    """One dict per step: the metrics plus ``log``, ``step``, the bound and the ratios."""
    rows = []
    for i, (s, b) in enumerate(zip(a.steps, a.bounds, strict=True), 1):
        d: dict[str, Any] = {"log": a.label, "log_index": log_index, "step": i}
        d.update(s.as_dict())
        d["bound_settling_s"] = b.band_s if b else None
        d["bound_settling_5pct_s"] = b.band_5pct_s if b else None
        d["bound_total_s"] = b.total_s if b else None
        d["bound_alpha_max_dps2"] = math.degrees(b.alpha_max) if b else None
        d["settling_ratio"] = _ratio(s.settling_time_s, b.band_s if b else None)
        d["settling_5pct_ratio"] = _ratio(s.settling_time_5pct_s, b.band_5pct_s if b else None)
        d["axis"] = step_axis_name(s.q_start, s.q_goal)
        d["target"] = target_text(s.q_goal)
        d["pass"] = s.settling_time_s is not None
        rows.append(_clean(d))
    return rows


def log_summary(a: LogAnalysis, log_index: int = 0) -> dict[str, Any]:
    f = a.flight
    st = f.data.stats
    ratios = [r["settling_ratio"] for r in step_rows(a) if r["settling_ratio"] is not None]
    return _clean({
        "log": a.label,
        "log_index": log_index,
        "path": str(f.path),
        "attitude_source": f.attitude_source,
        "target_source": f.target_source,
        "motor_source": f.motor_source or None,
        "duration_s": f.duration_s,
        "attitude_samples": int(len(f.t)),
        "steps": len(a.steps),
        "settled_steps": sum(s.settling_time_s is not None for s in a.steps),
        "median_settling_ratio": float(np.median(ratios)) if ratios else None,
        "records_ok": st.records_ok,
        "bad_bytes_skipped": st.bad_bytes_skipped,
        "bad_regions": st.bad_regions,
        "crc_failures": st.crc_failures,
        "truncated_tail_bytes": st.truncated_tail_bytes,
        "unknown_message_ids": st.unknown_message_ids,
        "notes": list(a.notes),
        "passed": a.passed,
        "vehicle": a.vehicle_name,
        "params_changed": (
            None if a.params_changed is None
            else {k: {"default": d, "value": v} for k, (d, v) in a.params_changed.items()}
        ),
    })


def to_json_obj(analyses: Sequence[LogAnalysis], **extra: Any) -> dict[str, Any]:
    """One object: ``logs`` (a summary per log), ``steps`` (every step of every log, with its
    ``log`` label), plus ``extra``."""
    obj: dict[str, Any] = {
        "band_deg": SETTLE_BAND_DEG,
        "logs": [log_summary(a, i) for i, a in enumerate(analyses)],
        "steps": [r for i, a in enumerate(analyses) for r in step_rows(a, i)],
    }
    obj.update(_clean(extra))
    return obj


CSV_FIELDS = (
    "log", "step", "axis", "target", "pass", "t_start_s", "step_deg", "path_deg", "rise_time_s",
    "settling_time_s", "settling_time_5pct_s", "bound_settling_s", "settling_ratio",
    "settling_5pct_ratio",
    "bound_total_s", "overshoot_deg", "final_error_deg", "rms_error_deg",
    "max_great_circle_deviation_deg", "peak_rate_dps", "peak_roll_rate_dps",
    "peak_pitch_rate_dps", "peak_yaw_rate_dps", "saturation_time_s", "window_s", "samples",
    "sample_period_s", "axis_x", "axis_y", "axis_z",
)


def write_csv(analyses: Sequence[LogAnalysis], path: str | Path) -> None:
    """One row per step of every log (columns :data:`CSV_FIELDS`; empty = none)."""
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(CSV_FIELDS), extrasaction="ignore")
        w.writeheader()
        for i, a in enumerate(analyses):
            for r in step_rows(a, i):
                pr = r.get("peak_rates_dps") or [None, None, None]
                r["peak_roll_rate_dps"], r["peak_pitch_rate_dps"], r["peak_yaw_rate_dps"] = pr
                r["axis_x"], r["axis_y"], r["axis_z"] = r["axis_world"]
                w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in CSV_FIELDS})


# --------------------------------------------------------------------------------------------
# Table

_COLUMNS: tuple[tuple[str, str, int, int], ...] = (
    # key, header, width, decimals (-1: text)
    ("axis", "axis", 16, -1),
    ("target", "target deg", 16, -1),
    ("t_start_s", "t0 s", 7, 2),
    ("step_deg", "step deg", 8, 1),
    ("rise_time_s", "rise s", 6, 3),
    ("settling_time_s", "settle s", 8, 3),
    ("settling_time_5pct_s", "set5% s", 7, 3),
    ("bound_settling_s", "bound s", 7, 3),
    ("settling_ratio", "ratio", 5, 2),
    ("overshoot_deg", "over deg", 8, 2),
    ("final_error_deg", "final deg", 9, 2),
    ("rms_error_deg", "rms deg", 7, 2),
    ("max_great_circle_deviation_deg", "gc dev", 6, 2),
    ("peak_rate_dps", "peak dps", 8, 0),
    ("saturation_time_s", "sat s", 6, 3),
    ("pass", "pass", 4, -1),
)

COLUMN_LEGEND: tuple[tuple[str, str], ...] = (
    ("#", "step number, in time order; a step begins at every change of the target "
          "(ATTITUDE_TARGET)"),
    ("axis", "axis of the step's rotation seen in the body at its start: roll/pitch/yaw and "
             f"its sign when within {AXIS_NAME_TOL_DEG:g} deg of a body axis, else the unit "
             "vector [x y z] (FRD)"),
    ("target deg", "the new target as ZYX Euler angles: r roll, p pitch, y yaw, degrees"),
    ("t0 s", "when the target changed, s on the vehicle's clock"),
    ("step deg", "rotation from the attitude at t0 to the target (shortest path), degrees"),
    ("rise s", "time from 10 % to 90 % of the way along the step"),
    ("settle s", f"time from t0 until the error stays within {SETTLE_BAND_DEG:g} deg "
                 "(never: not before the next step)"),
    ("set5% s", f"the same with a band of {SETTLE_BAND_PCT:g} % of the step"),
    ("bound s", f"the time-optimal time to the {SETTLE_BAND_DEG:g}-deg band with the vehicle's "
                "torque and body-rate limits (no controller can settle sooner)"),
    ("ratio", "settle / bound: 1.00 is the physical limit"),
    ("over deg", "overshoot: how far the attitude passes the target along the step axis"),
    ("final deg", "error at the end of the step's window"),
    ("rms deg", "RMS error over the step's window (it includes the transition)"),
    ("gc dev", "largest deviation from the great circle from start to target, degrees "
               "(0 for a perfect SLERP)"),
    ("peak dps", "largest body-rate magnitude, deg/s"),
    ("sat s", "time with any motor command at 0 or 1 (saturated)"),
    ("pass", f"ok when the step settled within {SETTLE_BAND_DEG:g} deg, else FAIL"),
)
"""Every column of the step table, explained (the terminal's footnote, the HTML legend)."""


def _cell(r: dict[str, Any], key: str, width: int, nd: int) -> str:
    v = r.get(key)
    if key == "pass":
        text = "ok" if v else "FAIL"
        return f"{text:>{width}}"
    if nd < 0:
        return f"{str(v if v is not None else '-'):<{width}}"
    if v is None:
        text = "never" if key.startswith("settling_time") else "-"
    else:
        text = f"{v:.{nd}f}"
    return f"{text:>{width}}"


def format_report(analyses: Sequence[LogAnalysis]) -> str:
    """The terminal table: one block per log with its sources and notes; with two or more
    logs, a comparison table (rows grouped by step number, a ``log`` column) and a summary."""
    out: list[str] = []
    multi = len(analyses) > 1
    for i, a in enumerate(analyses):
        s = log_summary(a, i)
        out.append(
            f"[{a.label}] {a.path}: {s['duration_s']:.1f} s, {s['steps']} steps, "
            f"{s['settled_steps']} settled within {SETTLE_BAND_DEG:g} deg"
        )
        out.append(f"  attitude: {s['attitude_source']}; target: {s['target_source']}; "
                   f"motors: {s['motor_source'] or 'none'}")
        out.append(f"  vehicle: {a.vehicle_name or 'unknown'}; "
                   f"rate limit for the bound: {_rate_text(a.rate_max_rad_s)}")
        out.append(f"  parameters: {params_text(a.params_changed)}")
        for n in a.notes:
            out.append(f"  note: {n}")
        out.append(f"  result: {pass_text(a)}")
    out.append("")
    lw = max((len(a.label) for a in analyses), default=3) if multi else 0
    header = f"{'#':>3} " + (f"{'log':<{lw}} " if multi else "") + " ".join(
        f"{h:>{w}}" for _, h, w, _ in _COLUMNS
    )
    out.append(header)
    out.append("-" * len(header))
    per_log = [step_rows(a, i) for i, a in enumerate(analyses)]
    n_max = max((len(r) for r in per_log), default=0)
    for k in range(n_max):
        for a, rows in zip(analyses, per_log, strict=True):
            if k >= len(rows):
                continue
            r = rows[k]
            out.append(
                f"{k + 1:>3} " + (f"{a.label:<{lw}} " if multi else "")
                + " ".join(_cell(r, key, w, nd) for key, _, w, nd in _COLUMNS)
            )
        if multi and k + 1 < n_max:
            out.append("")
    if not n_max:
        out.append("(no steps)")
    out.append("")
    out.append("columns:")
    hw = max(len(h) for h, _ in COLUMN_LEGEND)
    for h, text in COLUMN_LEGEND:
        out.append(f"  {h:<{hw}}  {text}")
    if multi:
        out.append("")
        out.append("summary per log:")
        for i, a in enumerate(analyses):
            s = log_summary(a, i)
            settle = [x.settling_time_s for x in a.steps if x.settling_time_s is not None]
            mr = s["median_settling_ratio"]
            out.append(
                f"  {a.label:<{lw}}  {s['steps']} steps, {s['settled_steps']} settled, "
                f"mean settle {np.mean(settle) if settle else float('nan'):.3f} s, "
                f"median ratio {('-' if mr is None else f'{mr:.2f}')}"
            )
    return "\n".join(out)


def _rate_text(rate_max_rad_s: float) -> str:
    if not math.isfinite(rate_max_rad_s):
        return "none"
    return f"{math.degrees(rate_max_rad_s):.0f} deg/s"


def params_text(changed: dict[str, tuple[float | None, float]] | None) -> str:
    """The parameters that differ from the defaults, as ``NAME value (default d)``."""
    if changed is None:
        return "not in the log (no ground station asked for them)"
    if not changed:
        return "all at their defaults"
    parts = []
    for k, (d, v) in changed.items():
        parts.append(f"{k} {v:g} (default {d:g})" if d is not None else f"{k} {v:g} (not ours)")
    return ", ".join(parts)


def pass_text(a: LogAnalysis) -> str:
    n_ok = sum(s.settling_time_s is not None for s in a.steps)
    verdict = "PASS" if a.passed else "FAIL"
    return (f"{verdict}: {n_ok} of {len(a.steps)} steps settled within {SETTLE_BAND_DEG:g} deg")


# --------------------------------------------------------------------------------------------
# Series for plots


def euler_deg(q: Array) -> Array:
    """ZYX Euler angles (roll, pitch, yaw) in degrees of (N, 4) quaternions, each in [-180, 180]."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.degrees(np.stack([roll, pitch, yaw], axis=1))


def target_at(f: FlightLog, t: Array) -> Array:
    """The target in force at times ``t`` (zero-order hold; the first target before it)."""
    i = np.clip(np.searchsorted(f.t_target, t, side="right") - 1, 0, len(f.t_target) - 1)
    out: Array = f.q_target[i]
    return out


def error_series_deg(f: FlightLog) -> Array:
    """Angle between the attitude and the target in force, degrees, at ``f.t``."""
    return angle_deg(f.q, target_at(f, f.t))


def normalized_step(s: StepMetrics, f: FlightLog) -> tuple[Array, Array]:
    """(time from the step start s, progress along the step axis / path) for the overlay."""
    i0 = max(int(np.searchsorted(f.t, s.t_start_s, side="right")) - 1, 0)
    i1 = int(np.searchsorted(f.t, s.t_start_s + s.window_s, side="right"))
    qs = sign_continuous(f.q[i0:i1])
    start = np.asarray(s.q_start)
    if len(qs) and np.dot(qs[0], start) < 0:
        qs = -qs
    ax = np.asarray(s.axis_world)
    cw = np.array([1.0, -1.0, -1.0, -1.0])
    sc = start * cw
    # rel = q * conj(start)
    rw = qs[:, 0] * sc[0] - qs[:, 1:] @ sc[1:]
    rv = (qs[:, 0:1] * sc[1:] + sc[0] * qs[:, 1:] + np.cross(qs[:, 1:], sc[1:]))
    prog = np.degrees(2.0 * np.arctan2(rv @ ax, rw))
    return f.t[i0:i1] - s.t_start_s, prog / max(s.path_deg, 1e-9)


def _decimate(n: int, limit: int = 20_000) -> slice:
    return slice(None, None, max(1, n // limit))


# --------------------------------------------------------------------------------------------
# Plots


def optimal_progress(t: Array, angle_rad: float, alpha: float, rate_max: float) -> Array:
    """Progress (0..1) along a rest-to-rest rotation by ``angle_rad`` on the time-optimal
    profile at times ``t`` (s from the start): accelerate at ``alpha`` (rad/s^2), cruise at
    ``rate_max`` (rad/s) if reached, brake at ``alpha`` (the lag-free bound of
    analysis.bounds)."""
    t = np.asarray(t, dtype=float)
    if not angle_rad > 0 or not alpha > 0:
        return np.ones_like(t)
    w = min(rate_max, math.sqrt(alpha * angle_rad))
    t1 = w / alpha
    d1 = 0.5 * w * w / alpha
    total = 2.0 * t1 + (angle_rad - 2.0 * d1) / w
    tc = np.clip(t, 0.0, total)
    p = np.where(
        tc < t1, 0.5 * alpha * tc**2,
        np.where(tc < total - t1, d1 + w * (tc - t1), angle_rad - 0.5 * alpha * (total - tc) ** 2),
    )
    out: Array = p / angle_rad
    return out


def make_plots(
    analyses: Sequence[LogAnalysis], outdir: str | Path, can_logs: Sequence[Any] = ()
) -> list[Path]:
    """Write PNGs to ``outdir`` (created): attitude.png (attitude and target as Euler angles),
    error.png (log scale, the 2-degree band shaded), rates.png (body rates, the rate setpoint
    and the rate limit), motors.png (one colour per motor), torque.png (torque demand per
    axis), steps.png (each step overlaid, normalized, one colour per step, with its
    time-optimal bound dashed) and, for CAN logs, can.png. With several logs, each log has
    its colour (line styles tell the series apart). Returns the paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    written: list[Path] = []

    def save(fig: Any, name: str) -> None:
        p = out / name
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # crowded legends: layout as is
            fig.tight_layout()
        fig.savefig(p, dpi=90)
        plt.close(fig)
        written.append(p)

    multi = len(analyses) > 1
    styles = ("-", "--", "-.", ":")

    def series_color(k_log: int, j: int) -> Any:
        """One colour per series for one log; one colour per log (styles differ) for several."""
        return colors[(k_log if multi else j) % len(colors)]

    def prefix(a: LogAnalysis) -> str:
        return f"{a.label} " if multi else ""

    if analyses:
        fig, axs = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
        for k, a in enumerate(analyses):
            f = a.flight
            sl = _decimate(len(f.t))
            e = euler_deg(f.q)
            et = euler_deg(target_at(f, f.t))
            for j, name in enumerate(("roll", "pitch", "yaw")):
                axs[j].plot(f.t[sl], e[sl, j], color=series_color(k, 0), lw=1.0,
                            label=f"{prefix(a)}attitude")
                axs[j].plot(f.t[sl], et[sl, j], color=series_color(k, 1), lw=1.0, ls="--",
                            label=f"{prefix(a)}target")
                axs[j].set_ylabel(f"{name} deg")
        axs[0].legend(fontsize=7, loc="upper right")
        axs[-1].set_xlabel("time s (vehicle clock)")
        axs[0].set_title("attitude and target (ZYX Euler angles)")
        save(fig, "attitude.png")

        fig, ax = plt.subplots(figsize=(10, 4))
        for k, a in enumerate(analyses):
            f = a.flight
            sl = _decimate(len(f.t))
            err = np.maximum(error_series_deg(f)[sl], 1e-3)
            ax.plot(f.t[sl], err, color=colors[k % len(colors)], lw=1.0,
                    label=a.label if multi else "error to the target")
        ax.set_yscale("log")
        ax.set_ylim(1e-2, 200)
        ax.axhspan(1e-2, SETTLE_BAND_DEG, color="tab:green", alpha=0.12,
                   label=f"within the {SETTLE_BAND_DEG:g}-deg band")
        ax.axhline(SETTLE_BAND_DEG, color="tab:green", ls="--", lw=0.9)
        ax.set_xlabel("time s")
        ax.set_ylabel("error deg (log scale)")
        ax.set_title("attitude error angle to the target")
        ax.legend(fontsize=7, loc="upper right")
        save(fig, "error.png")

        fig, axs = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
        limit_drawn = False
        for k, a in enumerate(analyses):
            f = a.flight
            if f.w is None:
                continue
            sl = _decimate(len(f.t))
            for j, name in enumerate(("roll rate p", "pitch rate q", "yaw rate r")):
                axs[j].plot(f.t[sl], np.degrees(f.w[sl, j]), color=series_color(k, 0),
                            lw=1.0, label=f"{prefix(a)}body rate")
                if f.w_sp is not None:
                    axs[j].step(f.t_target, np.degrees(f.w_sp[:, j]), where="post",
                                color=series_color(k, 1), lw=0.9, ls="--",
                                label=f"{prefix(a)}rate setpoint (ATTITUDE_TARGET)")
                axs[j].set_ylabel(f"{name} dps")
            if math.isfinite(a.rate_max_rad_s) and not limit_drawn:
                lim = math.degrees(a.rate_max_rad_s)
                for j in range(3):
                    axs[j].axhline(lim, color="tab:red", ls=":", lw=1.0,
                                   label=f"rate limit +-{lim:.0f}" if j == 0 else None)
                    axs[j].axhline(-lim, color="tab:red", ls=":", lw=1.0)
                limit_drawn = True
        axs[0].legend(fontsize=7, loc="upper right")
        axs[-1].set_xlabel("time s")
        axs[0].set_title("body rates (FRD), the law's rate setpoint and the rate limit")
        save(fig, "rates.png")

        fig, ax = plt.subplots(figsize=(10, 4))
        any_motor = False
        for k, a in enumerate(analyses):
            f = a.flight
            if f.t_motors is None or f.motors is None:
                continue
            any_motor = True
            sl = _decimate(len(f.t_motors))
            for j in range(f.motors.shape[1]):
                ax.plot(f.t_motors[sl], f.motors[sl, j],
                        color=colors[j % len(colors)],
                        ls=styles[k % 4] if multi else "-", lw=0.8,
                        label=f"{prefix(a)}motor {j + 1}")
        if not any_motor:
            ax.text(0.5, 0.5, "no motor outputs in the log", ha="center", transform=ax.transAxes)
        ax.set_ylim(-0.05, 1.05)
        ax.set_xlabel("time s")
        ax.set_ylabel("command 0..1")
        ax.set_title("motor commands (PX4 quad-X order: 1 front-right, 2 rear-left, "
                     "3 front-left, 4 rear-right)")
        ax.legend(fontsize=6, ncol=4, loc="lower right")
        save(fig, "motors.png")

        fig, ax = plt.subplots(figsize=(10, 4))
        any_torque = False
        for k, a in enumerate(analyses):
            f = a.flight
            if f.t_torque is None or f.torque is None:
                continue
            any_torque = True
            sl = _decimate(len(f.t_torque))
            for j, name in enumerate(("roll", "pitch", "yaw")):
                ax.plot(f.t_torque[sl], f.torque[sl, j], color=colors[j % len(colors)],
                        ls=styles[k % 4] if multi else "-", lw=0.8, label=f"{prefix(a)}{name}")
        if not any_torque:
            ax.text(0.5, 0.5, "no torque demand in the log (ACTUATOR_CONTROL_TARGET)",
                    ha="center", transform=ax.transAxes)
        ax.set_ylim(-1.05, 1.05)
        ax.set_xlabel("time s")
        ax.set_ylabel("fraction of the axis's max")
        ax.set_title("torque demand (ACTUATOR_CONTROL_TARGET)")
        ax.legend(fontsize=7, ncol=3, loc="lower right")
        save(fig, "torque.png")

        fig, ax = plt.subplots(figsize=(10, 5))
        cmap = plt.get_cmap("tab10" if sum(len(a.steps) for a in analyses) <= 10 else "tab20")
        step_colors = [cmap(i) for i in range(cmap.N)]
        bound_labelled = False
        for k, a in enumerate(analyses):
            for n, (s, b) in enumerate(zip(a.steps, a.bounds, strict=True)):
                c = colors[k % len(colors)] if multi else step_colors[n % len(step_colors)]
                tt, pp = normalized_step(s, a.flight)
                if multi:
                    label = a.label if n == 0 else None
                elif len(a.steps) <= 12:
                    label = (f"{n + 1}: {step_axis_name(s.q_start, s.q_goal)} "
                             f"{s.step_deg:.0f} deg @ {s.t_start_s:.1f} s")
                else:
                    label = f"{len(a.steps)} steps" if n == 0 else None
                ax.plot(tt, pp, color=c, lw=1.0, alpha=0.9, label=label)
                if b is not None and len(tt):
                    tb = np.linspace(0.0, float(tt[-1]), 400)
                    ob = optimal_progress(tb, math.radians(s.path_deg), b.alpha_max,
                                          a.rate_max_rad_s)
                    ax.plot(tb, ob, color=c, lw=0.9, ls="--", alpha=0.9,
                            label=None if bound_labelled else "dashed: time-optimal bound")
                    bound_labelled = True
        ax.axhline(1.0, color="gray", lw=0.8)
        ax.axhspan(0.95, 1.05, color="gray", alpha=0.1)
        ax.set_xlim(left=0.0)
        ax.set_xlabel("time since the step s")
        ax.set_ylabel("progress along the step / step")
        ax.set_title("every step overlaid, normalized, with its time-optimal bound "
                     "(grey band: 5 %)")
        ax.legend(fontsize=7, loc="lower right")
        save(fig, "steps.png")

    for k, cl in enumerate(can_logs):
        fig, axs = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
        for j in range(cl.commands.shape[1] if cl.commands.ndim == 2 else 0):
            sl = _decimate(len(cl.t_command))
            axs[0].plot(cl.t_command[sl], cl.commands[sl, j], lw=0.8, label=f"cmd[{j}]")
        axs[0].set_ylabel("RawCommand 0..1")
        axs[0].legend(fontsize=7, ncol=4)
        for idx, es in cl.esc.items():
            axs[1].plot(es.t, es.rpm, lw=0.9, label=f"ESC {idx}")
        axs[1].set_ylabel("rpm")
        axs[1].set_xlabel("time s (CAN log clock)")
        axs[1].legend(fontsize=7, ncol=4)
        axs[0].set_title(f"DroneCAN ESC traffic: {cl.path.name}")
        save(fig, f"can{'' if k == 0 else k + 1}.png")
    return written


# --------------------------------------------------------------------------------------------
# HTML


def write_html(
    analyses: Sequence[LogAnalysis],
    path: str | Path,
    images: Sequence[Path],
    can_texts: Sequence[str] = (),
) -> None:
    """One self-contained HTML file: the logs' sources and notes, the step table and the
    plots embedded as base64 PNG data URIs (no external references)."""
    e = html.escape
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'><title>Attitude step analysis</title>",
        "<style>body{font-family:sans-serif;margin:1.5em}table{border-collapse:collapse;"
        "font-size:0.85em}td,th{border:1px solid #bbb;padding:2px 6px;text-align:right}"
        "th{background:#eee}td.l{text-align:left;white-space:nowrap}pre{background:#f6f6f6;padding:0.5em}"
        "img{max-width:100%}.pass{color:#1b5e20;font-weight:bold}.fail{color:#b71c1c;"
        "font-weight:bold}dl.legend{display:grid;grid-template-columns:max-content auto;"
        "gap:2px 12px;font-size:0.85em}dl.legend dt{font-weight:bold}dl.legend dd{margin:0}"
        "</style></head><body>",
        "<h1>Attitude step analysis</h1>",
    ]
    multi = len(analyses) > 1
    for i, a in enumerate(analyses):
        s = log_summary(a, i)
        verdict = "pass" if a.passed else "fail"
        parts.append(
            f"<h3>{e(a.label)}: <span class='{verdict}'>{e(pass_text(a))}</span></h3>"
            f"<p>{e(str(a.path))}: {s['duration_s']:.1f} s, {s['steps']} steps, "
            f"{s['settled_steps']} settled. Attitude: {e(s['attitude_source'])}; target: "
            f"{e(s['target_source'])}; motors: {e(s['motor_source'] or 'none')}.<br>"
            f"Vehicle: {e(a.vehicle_name or 'unknown')}; rate limit for the bound: "
            f"{e(_rate_text(a.rate_max_rad_s))}.<br>"
            f"Parameters that differ from the defaults: {e(params_text(a.params_changed))}.</p>"
        )
        if a.notes:
            parts.append("<ul>" + "".join(f"<li>{e(n)}</li>" for n in a.notes) + "</ul>")
    cols = ([("log", "log", 0, 0)] if multi else []) + [("step", "#", 0, 0), *_COLUMNS]
    parts.append("<h2>Steps</h2><table><tr>" + "".join(f"<th>{e(h)}</th>" for _, h, _, _ in cols)
                 + "</tr>")
    for i, a in enumerate(analyses):
        for r in step_rows(a, i):
            cells = [f"<td class='l'>{e(str(r['log']))}</td>"] if multi else []
            cells.append(f"<td>{r['step']}</td>")
            for k, _, _, nd in _COLUMNS:
                text = e(_cell(r, k, 0, nd).strip())
                cls = " class='l'" if nd < 0 and k != "pass" else ""
                if k == "pass":
                    cls = " class='pass'" if r.get("pass") else " class='fail'"
                cells.append(f"<td{cls}>{text}</td>")
            parts.append("<tr>" + "".join(cells) + "</tr>")
    parts.append("</table>")
    parts.append("<h3>Columns</h3><dl class='legend'>" + "".join(
        f"<dt>{e(h)}</dt><dd>{e(text)}</dd>" for h, text in COLUMN_LEGEND) + "</dl>")
    for text in can_texts:
        parts.append(f"<h2>CAN</h2><pre>{e(text)}</pre>")
    if images:
        parts.append("<h2>Plots</h2>")
    for img in images:
        data = base64.b64encode(Path(img).read_bytes()).decode("ascii")
        parts.append(
            f"<h3>{e(Path(img).stem)}</h3><img alt='{e(Path(img).stem)}' "
            f"src='data:image/png;base64,{data}'>"
        )
    parts.append("</body></html>")
    Path(path).write_text("\n".join(parts), encoding="utf-8")

