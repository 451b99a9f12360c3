"""From a tlog to the time series the step metrics need.

Times are the messages' own clocks (``time_boot_ms`` / ``time_usec``: simulation time for our
logs, the vehicle's boot time for any other MAVLink vehicle), never the tlog's wall stamps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from protocol.tlog import TlogData, read_tlog

Array = NDArray[np.float64]

SIM_COMPONENT_ID = 51


class FlightLogError(ValueError):
    """The log cannot be analysed; the message says what is missing."""


@dataclass(frozen=True)
class FlightLog:
    path: Path
    t: Array  # s
    q: Array  # (N, 4) attitude, body->world
    w: Array | None  # (N, 3) body rates rad/s
    t_target: Array
    q_target: Array  # (M, 4)
    thrust_target: Array | None
    t_motors: Array | None
    motors: Array | None  # (K, 4) in [0, 1]
    t_truth: Array | None
    q_truth: Array | None
    w_truth: Array | None
    attitude_source: str
    data: TlogData


def _euler_to_q(roll: Array, pitch: Array, yaw: Array) -> Array:
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    return np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=1,
    )


def _best_source(compid: NDArray[np.uint8], sysid: NDArray[np.uint8]) -> NDArray[np.bool_]:
    """Rows of the single (sysid, compid) stream to use: the simulator's, else the largest."""
    if np.any(compid == SIM_COMPONENT_ID):
        return np.asarray(compid == SIM_COMPONENT_ID)
    keys = sysid.astype(np.int64) * 256 + compid
    values, counts = np.unique(keys, return_counts=True)
    return np.asarray(keys == values[np.argmax(counts)])


def _sorted_unique(t: Array, *cols: Array) -> tuple[Array, ...]:
    """Sort by time and drop repeated stamps (lockstep resends), keeping the first."""
    order = np.argsort(t, kind="stable")
    t = t[order]
    keep = np.concatenate([[True], np.diff(t) > 0]) if len(t) else np.zeros(0, bool)
    return (t[keep], *(c[order][keep] for c in cols))


def load_flight(path: str | Path) -> FlightLog:
    """Read a tlog and pick the attitude, target and motor series.

    Raises:
        TlogError: the file is missing, empty or holds no valid MAVLink.
        FlightLogError: a message the analysis needs is absent (named in the message).
    """
    p = Path(path)
    data = read_tlog(p)
    aq = data.get("ATTITUDE_QUATERNION")
    source = ""
    w: Array | None
    if aq is not None and len(aq):
        sel = _best_source(aq.compid, aq.sysid)
        t = aq["time_boot_ms"][sel].astype(float) * 1e-3
        q = np.stack([aq[k][sel] for k in ("q1", "q2", "q3", "q4")], axis=1).astype(float)
        w = np.stack([aq[k][sel] for k in ("rollspeed", "pitchspeed", "yawspeed")], axis=1)
        w = w.astype(float)
        source = f"ATTITUDE_QUATERNION from component {int(aq.compid[sel][0])}"
    else:
        att = data.get("ATTITUDE")
        if att is None or not len(att):
            raise FlightLogError(
                f"{p}: no ATTITUDE_QUATERNION or ATTITUDE messages: the attitude is not in this log"
            )
        sel = _best_source(att.compid, att.sysid)
        t = att["time_boot_ms"][sel].astype(float) * 1e-3
        r, pch, y = (att[k][sel].astype(float) for k in ("roll", "pitch", "yaw"))
        q = _euler_to_q(r, pch, y)
        w = np.stack([att[k][sel] for k in ("rollspeed", "pitchspeed", "yawspeed")], axis=1)
        w = w.astype(float)
        source = "ATTITUDE (Euler angles)"
    t, q, w = _sorted_unique(t, q, w)
    norms = np.linalg.norm(q, axis=1)
    good = np.isfinite(norms) & (np.abs(norms - 1.0) < 0.05)
    t, q, w = t[good], q[good] / norms[good, None], w[good]

    at = data.get("ATTITUDE_TARGET")
    if at is None or not len(at):
        raise FlightLogError(f"{p}: no ATTITUDE_TARGET messages: cannot find the steps")
    sel = _best_source(at.compid, at.sysid)
    t_target = at["time_boot_ms"][sel].astype(float) * 1e-3
    q_target = np.asarray(at["q"][sel], dtype=float)
    thrust = np.asarray(at["thrust"][sel], dtype=float)
    t_target, q_target, thrust = _sorted_unique(t_target, q_target, thrust)

    t_m: Array | None = None
    motors: Array | None = None
    hil = data.get("HIL_ACTUATOR_CONTROLS")
    if hil is not None and len(hil):
        t_m = hil["time_usec"].astype(float) * 1e-6
        motors = np.asarray(hil["controls"][:, :4], dtype=float)
        t_m, motors = _sorted_unique(t_m, motors)
    else:
        so = data.get("SERVO_OUTPUT_RAW")
        if so is not None and len(so):
            t_m = so["time_usec"].astype(float) * 1e-6
            pwm = np.stack([so[f"servo{i}_raw"] for i in range(1, 5)], axis=1).astype(float)
            motors = np.clip((pwm - 1000.0) / 1000.0, 0.0, 1.0)
            t_m, motors = _sorted_unique(t_m, motors)

    t_tr = q_tr = w_tr = None
    hs = data.get("HIL_STATE_QUATERNION")
    if hs is not None and len(hs):
        t_tr = hs["time_usec"].astype(float) * 1e-6
        q_tr = np.asarray(hs["attitude_quaternion"], dtype=float)
        w_tr = np.stack([hs[k] for k in ("rollspeed", "pitchspeed", "yawspeed")], axis=1)
        t_tr, q_tr, w_tr = _sorted_unique(t_tr, q_tr, w_tr.astype(float))

    if not len(t):
        raise FlightLogError(f"{p}: no valid attitude samples")
    if not math.isfinite(float(t[-1])):
        raise FlightLogError(f"{p}: attitude timestamps are not finite")
    return FlightLog(
        path=p,
        t=t,
        q=q,
        w=w,
        t_target=t_target,
        q_target=q_target,
        thrust_target=thrust,
        t_motors=t_m,
        motors=motors,
        t_truth=t_tr,
        q_truth=q_tr,
        w_truth=w_tr,
        attitude_source=source,
        data=data,
    )
