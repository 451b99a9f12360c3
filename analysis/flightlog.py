"""From a tlog to the time series the step metrics need.

Times are the messages' own clocks (``time_boot_ms`` / ``time_usec``: simulation time for our
logs, the vehicle's boot time for any other MAVLink vehicle), never the tlog's wall stamps.

Sources, best first:

- attitude: ATTITUDE_QUATERNION (the simulator's stream, component 51, when the log is our
  flight controller's own; otherwise the (system, component) that sent the most), else
  ATTITUDE (Euler angles, converted);
- target: ATTITUDE_TARGET (the vehicle's report of the commanded setpoint);
- motors: HIL_ACTUATOR_CONTROLS (controls 0..3, 0..1), else SERVO_OUTPUT_RAW (PWM 1000..2000
  mapped to 0..1); optional;
- armed state: HIL_ACTUATOR_CONTROLS ``mode``, else the vehicle's HEARTBEAT ``base_mode``
  (placed in time by the attitude record nearest in the file); optional;
- ground truth: HIL_STATE_QUATERNION (our simulator only); optional;
- rate setpoint: ATTITUDE_TARGET's body rates (the law's rate setpoint while armed, as PX4
  streams it; older logs of ours and other vehicles may carry the feed-forward there);
- torque demand: ACTUATOR_CONTROL_TARGET controls 0..2 (fraction of each axis's maximum
  torque, -1..1); optional;
- parameters: PARAM_VALUE, the last value of each name (our flight controller logs all of them
  at the start; other logs hold those a ground station asked for); optional.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from protocol.tlog import MessageArrays, TlogData, read_tlog

Array = NDArray[np.float64]

SIM_COMPONENT_ID = 51
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_TYPE_GCS = 6

MESSAGE_TYPES = (
    "ATTITUDE_QUATERNION",
    "ATTITUDE",
    "ATTITUDE_TARGET",
    "HIL_ACTUATOR_CONTROLS",
    "SERVO_OUTPUT_RAW",
    "HIL_STATE_QUATERNION",
    "HEARTBEAT",
    "ACTUATOR_CONTROL_TARGET",
    "PARAM_VALUE",
)
"""What :func:`load_flight` decodes (every record is still checked and counted)."""


class FlightLogError(ValueError):
    """The log cannot be analysed; the message says what is missing."""


@dataclass(frozen=True)
class FlightLog:
    """The series of one log; times in s on the vehicle's clock, SI units, q body->world."""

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
    t_disarm: Array | None = None  # s, armed -> disarmed transitions
    motor_source: str = ""
    target_source: str = ""
    w_sp: Array | None = None  # (M, 3) rate setpoint rad/s at t_target (ATTITUDE_TARGET)
    t_torque: Array | None = None
    torque: Array | None = None  # (L, 3) torque demand, fraction of each axis's max, -1..1
    params: dict[str, float] | None = None  # PARAM_VALUE by name (last value)
    #: the estimator path (docs/ESTIMATION.md): the attitude series is the simulator's ground
    #: truth, and the flight controller's own ATTITUDE_QUATERNION (its estimate) is kept here
    t_estimate: Array | None = None
    q_estimate: Array | None = None

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0]) if len(self.t) else 0.0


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


def _best_source(
    compid: NDArray[np.uint8], sysid: NDArray[np.uint8], prefer: int | None = SIM_COMPONENT_ID
) -> NDArray[np.bool_]:
    """Rows of the single (sysid, compid) stream to use: component ``prefer`` if present,
    else the stream with the most rows."""
    if prefer is not None and np.any(compid == prefer):
        return np.asarray(compid == prefer)
    keys = sysid.astype(np.int64) * 256 + compid
    values, counts = np.unique(keys, return_counts=True)
    return np.asarray(keys == values[np.argmax(counts)])


def _describe(m: MessageArrays, sel: NDArray[np.bool_]) -> str:
    return f"{m.name} from system {int(m.sysid[sel][0])} component {int(m.compid[sel][0])}"


def _sorted_unique(t: Array, *cols: NDArray[Any]) -> tuple[NDArray[Any], ...]:
    """Sort by time and drop repeated stamps (lockstep resends), keeping the last in the file
    (a new target sent at the same stamp as the old one wins)."""
    order = np.argsort(t, kind="stable")
    t = t[order]
    if len(t):
        keep = np.concatenate([np.diff(t) > 0, [True]])
    else:
        keep = np.zeros(0, bool)
    return (t[keep], *(c[order][keep] for c in cols))


def _unit_rows(t: Array, q: Array, *cols: NDArray[Any]) -> tuple[NDArray[Any], ...]:
    """Keep finite, (nearly) unit quaternion rows with finite stamps; normalise them."""
    norms = np.linalg.norm(q, axis=1)
    good = np.isfinite(norms) & (np.abs(norms - 1.0) < 0.05) & np.isfinite(t)
    return (t[good], q[good] / norms[good, None], *(c[good] for c in cols))


def _missing(p: Path, data: TlogData, what: str) -> FlightLogError:
    present = ", ".join(data.available_types) or "none"
    return FlightLogError(f"{p}: {what} (message types in the log: {present})")


def load_flight(
    path: str | Path,
    progress: Callable[[int, int], None] | None = None,
    *,
    prefer_component: int | None = SIM_COMPONENT_ID,
) -> FlightLog:
    """Read a tlog and pick the attitude, target and motor series.

    ``progress(bytes_done, bytes_total)`` is passed to the reader. ``prefer_component``: the
    component whose ATTITUDE_QUATERNION stream is used when present (default: our
    simulator's, 51); None takes the largest stream.

    Raises:
        TlogError: the file is missing, empty or holds no valid MAVLink.
        FlightLogError: a message the analysis needs is absent (named in the message).
    """
    p = Path(path)
    data = read_tlog(p, MESSAGE_TYPES, progress)
    aq = data.get("ATTITUDE_QUATERNION")
    att = data.get("ATTITUDE")
    at = data.get("ATTITUDE_TARGET")
    if (aq is None or not len(aq)) and (att is None or not len(att)):
        if at is None or not len(at):
            raise _missing(
                p, data, "no ATTITUDE_QUATERNION or ATTITUDE and no ATTITUDE_TARGET messages: "
                "neither the attitude nor the target is in this log"
            )
        raise _missing(
            p, data, "no ATTITUDE_QUATERNION or ATTITUDE messages: the attitude is not in this log"
        )
    if at is None or not len(at):
        raise _missing(p, data, "no ATTITUDE_TARGET messages: cannot find the steps")

    w: Array
    src: MessageArrays
    if aq is not None and len(aq):
        src = aq
        sel = _best_source(aq.compid, aq.sysid, prefer_component)
        t = aq["time_boot_ms"][sel].astype(float) * 1e-3
        q = np.stack([aq[k][sel] for k in ("q1", "q2", "q3", "q4")], axis=1).astype(float)
        source = _describe(aq, sel)
    else:
        assert att is not None
        src = att
        sel = _best_source(att.compid, att.sysid, None)
        t = att["time_boot_ms"][sel].astype(float) * 1e-3
        r, pch, y = (att[k][sel].astype(float) for k in ("roll", "pitch", "yaw"))
        q = _euler_to_q(r, pch, y)
        source = _describe(att, sel) + " (Euler angles)"
    w = np.stack([src[k][sel] for k in ("rollspeed", "pitchspeed", "yawspeed")], axis=1)
    rec = src.record_index[sel]
    t, q, w, rec = _unit_rows(t, q, w.astype(float), rec)
    t, q, w, rec = _sorted_unique(t, q, w, rec)
    if not len(t):
        raise FlightLogError(f"{p}: no valid attitude samples in the {source} messages")

    tsel = _best_source(at.compid, at.sysid, None)
    t_target = at["time_boot_ms"][tsel].astype(float) * 1e-3
    q_target = np.asarray(at["q"][tsel], dtype=float)
    thrust = np.asarray(at["thrust"][tsel], dtype=float)
    w_sp = np.stack(
        [at[k][tsel] for k in ("body_roll_rate", "body_pitch_rate", "body_yaw_rate")], axis=1
    ).astype(float)
    t_target, q_target, thrust, w_sp = _unit_rows(t_target, q_target, thrust, w_sp)
    t_target, q_target, thrust, w_sp = _sorted_unique(t_target, q_target, thrust, w_sp)
    if not len(t_target):
        raise FlightLogError(f"{p}: no valid target quaternion in the ATTITUDE_TARGET messages")

    t_m: Array | None = None
    motors: Array | None = None
    motor_source = ""
    t_disarm: Array | None = None
    hil = data.get("HIL_ACTUATOR_CONTROLS")
    if hil is not None and len(hil):
        t_m = hil["time_usec"].astype(float) * 1e-6
        armed = (hil["mode"].astype(np.int64) & MAV_MODE_FLAG_SAFETY_ARMED) != 0
        motors = np.asarray(hil["controls"][:, :4], dtype=float)
        t_m, motors, armed = _sorted_unique(t_m, motors, armed)
        t_disarm = t_m[1:][armed[:-1] & ~armed[1:]]
        motor_source = "HIL_ACTUATOR_CONTROLS"
    else:
        so = data.get("SERVO_OUTPUT_RAW")
        if so is not None and len(so):
            t_m = so["time_usec"].astype(float) * 1e-6
            pwm = np.stack([so[f"servo{i}_raw"] for i in range(1, 5)], axis=1).astype(float)
            motors = np.clip((pwm - 1000.0) / 1000.0, 0.0, 1.0)
            t_m, motors = _sorted_unique(t_m, motors)
            motor_source = "SERVO_OUTPUT_RAW"
        t_disarm = _heartbeat_disarms(data, rec, t)

    t_tr = q_tr = w_tr = None
    hs = data.get("HIL_STATE_QUATERNION")
    if hs is not None and len(hs):
        t_tr = hs["time_usec"].astype(float) * 1e-6
        q_tr = np.asarray(hs["attitude_quaternion"], dtype=float)
        w_tr = np.stack([hs[k] for k in ("rollspeed", "pitchspeed", "yawspeed")], axis=1)
        t_tr, q_tr, w_tr = _unit_rows(t_tr, q_tr, w_tr.astype(float))
        t_tr, q_tr, w_tr = _sorted_unique(t_tr, q_tr, w_tr)

    t_tq = tq = None
    act = data.get("ACTUATOR_CONTROL_TARGET")
    if act is not None and len(act):
        asel = _best_source(act.compid, act.sysid, None)
        t_tq = act["time_usec"][asel].astype(float) * 1e-6
        tq = np.asarray(act["controls"][asel][:, :3], dtype=float)
        t_tq, tq = _sorted_unique(t_tq, tq)

    if not math.isfinite(float(t[-1])):
        raise FlightLogError(f"{p}: attitude timestamps are not finite")
    t_est = q_est = None
    if (prefer_component == SIM_COMPONENT_ID and aq is not None and len(aq)
            and not np.any(aq.compid == SIM_COMPONENT_ID) and t_tr is not None
            and q_tr is not None and w_tr is not None and len(t_tr) > 1):
        # our estimator path: the simulator sent no attitude, only HIL_SENSOR and the truth.
        # Steps are judged on what the vehicle did (the truth); the estimate is kept beside it
        t_est, q_est = t, q
        t, q, w = t_tr, q_tr, w_tr
        source = (f"HIL_STATE_QUATERNION (ground truth; the flight controller's estimate: "
                  f"{source})")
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
        t_disarm=t_disarm,
        motor_source=motor_source,
        target_source=_describe(at, tsel),
        w_sp=w_sp,
        t_torque=t_tq,
        torque=tq,
        params=_params(data),
        t_estimate=t_est,
        q_estimate=q_est,
    )


_INT_PARAM_TYPES = {1: "<B", 2: "<b", 3: "<H", 4: "<h", 5: "<I", 6: "<i"}  # MAV_PARAM_TYPE


def _params(data: TlogData) -> dict[str, float] | None:
    """PARAM_VALUE by name, the last of each; integers decoded bytewise (their bits in the
    float field, as PX4 and our flight controller send them)."""
    pv = data.get("PARAM_VALUE")
    if pv is None or not len(pv):
        return None
    out: dict[str, float] = {}
    order = np.argsort(pv.record_index, kind="stable")
    for i in order:
        name = str(pv["param_id"][i])
        value = float(pv["param_value"][i])
        fmt = _INT_PARAM_TYPES.get(int(pv["param_type"][i]))
        if fmt is not None:
            raw = struct.pack("<f", np.float32(value))
            value = float(struct.unpack(fmt, raw[: struct.calcsize(fmt)])[0])
        out[name] = value
    return out


def _heartbeat_disarms(data: TlogData, att_rec: NDArray[np.int64], t_att: Array) -> Array | None:
    """Disarm times from the vehicle's HEARTBEAT (component 1 or the first non-GCS sender),
    placed on the vehicle clock by the attitude record nearest in the file."""
    hb = data.get("HEARTBEAT")
    if hb is None or not len(hb) or not len(att_rec):
        return None
    vehicle = (hb["type"] != MAV_TYPE_GCS) & (hb.compid != SIM_COMPONENT_ID)
    if not vehicle.any():
        return None
    sel = _best_source(hb.compid[vehicle], hb.sysid[vehicle], 1)
    rec = hb.record_index[vehicle][sel]
    armed = (hb["base_mode"][vehicle][sel].astype(np.int64) & MAV_MODE_FLAG_SAFETY_ARMED) != 0
    order = np.argsort(rec, kind="stable")
    rec, armed = rec[order], armed[order]
    drops = np.flatnonzero(armed[:-1] & ~armed[1:]) + 1
    if not len(drops):
        return np.zeros(0)
    by_rec = np.argsort(att_rec, kind="stable")
    pos = np.searchsorted(att_rec[by_rec], rec[drops])
    pos = np.clip(pos, 0, len(att_rec) - 1)
    return np.sort(t_att[by_rec][pos])
