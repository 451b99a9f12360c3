"""One time-aligned table from a flight log, for the tools users already like (pandas,
PlotJuggler, spreadsheets): CSV and Parquet.

Rows: the attitude samples (the analysis's attitude stream, every control period for our
logs), time ``t_s`` on the vehicle's clock. Every other series is held from its last sample
(zero-order hold; empty / null before its first): the target, the rate setpoint, the motor
commands, the torque demand, and, when the log has ground truth (HIL_STATE_QUATERNION), the
truth and the estimator's error (the angle between the attitude the flight controller used and
the truth). Every other (system, component) stream of ATTITUDE_QUATERNION (an instance of the
same message) keeps columns of its own, ``att_s{sys}c{comp}_*``. Units are in the names
(SI, or ``_deg`` for the Euler angles and angle errors).

Parameters (PARAM_VALUE in the log) are kept beside the table: in Parquet as the schema's
metadata (``slerp_sitl.params``: JSON name -> value), with CSV in ``<stem>.params.csv`` (name,
value, default). Parquet needs pyarrow (the ``export`` extra); CSV needs nothing.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from analysis.flightlog import SIM_COMPONENT_ID, FlightLog
from analysis.report import euler_deg, params_changed, target_at
from analysis.steps import angle_deg

Array = NDArray[np.float64]


class ExportError(ValueError):
    """The table cannot be written (unknown format, pyarrow missing); the message says why."""


def _zoh(t_src: Array | None, values: Array | None, t: Array) -> Array | None:
    """``values`` (rows at ``t_src``) held until the next sample, at times ``t``; NaN before
    the first sample."""
    if t_src is None or values is None or not len(t_src):
        return None
    v = np.asarray(values, dtype=float)
    i = np.searchsorted(t_src, t, side="right") - 1
    out = v[np.clip(i, 0, len(v) - 1)].astype(float)
    out[i < 0] = np.nan
    return out


def aligned_table(f: FlightLog) -> dict[str, Array]:
    """The columns (see the module doc), in order, each as long as ``f.t``."""
    t = f.t
    cols: dict[str, Array] = {"t_s": t}
    for j, k in enumerate("wxyz"):
        cols[f"q_{k}"] = f.q[:, j]
    e = euler_deg(f.q)
    for j, k in enumerate(("roll", "pitch", "yaw")):
        cols[f"{k}_deg"] = e[:, j]
    if f.w is not None:
        for j, k in enumerate("pqr"):
            cols[f"{k}_rad_s"] = f.w[:, j]
    qt = target_at(f, t)
    qt[t < f.t_target[0]] = np.nan
    for j, k in enumerate("wxyz"):
        cols[f"target_q_{k}"] = qt[:, j]
    et = euler_deg(np.nan_to_num(qt))
    et[np.isnan(qt[:, 0])] = np.nan
    for j, k in enumerate(("roll", "pitch", "yaw")):
        cols[f"target_{k}_deg"] = et[:, j]
    err = angle_deg(f.q, np.nan_to_num(qt))
    err[np.isnan(qt[:, 0])] = np.nan
    cols["error_deg"] = err
    thrust = _zoh(f.t_target, f.thrust_target, t)
    if thrust is not None:
        cols["thrust_target"] = thrust
    sp = _zoh(f.t_target, f.w_sp, t)
    if sp is not None:
        for j, k in enumerate("pqr"):
            cols[f"rate_sp_{k}_rad_s"] = sp[:, j]
    m = _zoh(f.t_motors, f.motors, t)
    if m is not None:
        for j in range(m.shape[1]):
            cols[f"motor_{j + 1}"] = m[:, j]
    tq = _zoh(f.t_torque, f.torque, t)
    if tq is not None:
        for j, k in enumerate("xyz"):
            cols[f"torque_{k}"] = tq[:, j]  # fraction of the axis's maximum, -1..1
    truth = _zoh(f.t_truth, f.q_truth, t)
    if truth is not None:
        for j, k in enumerate("wxyz"):
            cols[f"truth_q_{k}"] = truth[:, j]
        est = angle_deg(f.q, np.nan_to_num(truth))
        est[np.isnan(truth[:, 0])] = np.nan
        cols["estimator_error_deg"] = est
    aq = f.data.get("ATTITUDE_QUATERNION")
    if aq is not None and len(aq):
        keys = sorted({(int(s), int(c)) for s, c in zip(aq.sysid, aq.compid, strict=True)})
        used = f.attitude_source
        for s, c in keys:
            if f"system {s} component {c}" in used:
                continue
            sel = (aq.sysid == s) & (aq.compid == c)
            ts = aq["time_boot_ms"][sel].astype(float) * 1e-3
            order = np.argsort(ts, kind="stable")
            qs = np.stack([aq[k][sel] for k in ("q1", "q2", "q3", "q4")], axis=1)[order]
            held = _zoh(ts[order], qs, t)
            assert held is not None
            name = f"att_s{s}c{c}" + ("_sim" if c == SIM_COMPONENT_ID else "")
            for j, k in enumerate("wxyz"):
                cols[f"{name}_q_{k}"] = held[:, j]
    return cols


def write_table(f: FlightLog, path: str | Path) -> list[Path]:
    """Write the table to ``path``: ``.csv`` or ``.parquet`` by its suffix. Returns the files
    written (with CSV, the parameters' file too when the log has parameters).

    Raises:
        ExportError: another suffix, or Parquet without pyarrow.
        OSError: the file cannot be written.
    """
    p = Path(path)
    cols = aligned_table(f)
    params = f.params or {}
    suffix = p.suffix.lower()
    if suffix == ".csv":
        names = list(cols)
        data = np.column_stack([cols[n] for n in names])
        with open(p, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(names)
            for row in data:
                w.writerow(["" if not math.isfinite(v) else repr(float(v)) for v in row])
        written = [p]
        if params:
            changed = params_changed(params) or {}
            pp = p.with_name(p.stem + ".params.csv")
            with open(pp, "w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(["name", "value", "default"])
                for name, value in sorted(params.items()):
                    d = changed.get(name, (value, value))[0]
                    w.writerow([name, repr(value), "" if d is None else repr(d)])
            written.append(pp)
        return written
    if suffix == ".parquet":
        try:
            import pyarrow as pa
            import pyarrow.parquet as pq
        except ImportError:
            raise ExportError(
                "Parquet needs pyarrow (the export extra): .venv/bin/pip install pyarrow, or "
                "give a .csv name"
            ) from None
        table = pa.table(
            {k: pa.array(v, type=pa.float64(), from_pandas=True) for k, v in cols.items()}
        )
        meta = {
            b"slerp_sitl.params": json.dumps(params, sort_keys=True).encode(),
            b"slerp_sitl.source": str(f.path).encode(),
            b"slerp_sitl.attitude_source": f.attitude_source.encode(),
        }
        table = table.replace_schema_metadata({**(table.schema.metadata or {}), **meta})
        pq.write_table(table, p)
        return [p]
    raise ExportError(f"--export {p}: the name must end in .csv or .parquet")
