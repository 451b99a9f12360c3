"""All of the flight controller's parameters behind one name table, with persistence.

Three typed tables are joined: the attitude law's (`fc.params.table.ATTITUDE_PARAMS`, gains, limits,
airframe estimates), the process's own (`FC_PARAMS`: timeouts, pre-arm limits) and the onboard
estimator's (`fc.estimation.params.ESTIMATOR_PARAMS`: EKF2_* and the sensor path's checks). A
name both the attitude and the estimator table carry (PX4's ``IMU_GYRO_*`` gyro filters: one
parameter in PX4, used by the PX4 chain and by the sensor path's control rates) is listed once,
as the attitude table's, and setting it sets both. Values
persist in MAVProxy's ``.parm`` format (``NAME VALUE`` per line, ``#`` comments), written
atomically (temporary file, fsync, rename), so a crash mid-save leaves the old file intact.
"""

from __future__ import annotations

import logging
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fc.core import FcConfig
from fc.estimation.params import ESTIMATOR_PARAMS, EstimatorParams
from fc.params.table import (
    ATTITUDE_PARAMS,
    AttitudeParams,
    ParamError,
    ParamSpec,
    check_table_specs,
    params_from_mapping,
    table_with,
    with_param,
)

log = logging.getLogger(__name__)

FC_PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec(
        "COM_OF_LOSS_T",
        "setpoint_timeout_s",
        0.5,
        0.05,
        10.0,
        "s",
        "OFFBOARD setpoint loss timeout: back to STABILIZED level after this long",
    ),
    ParamSpec(
        "COM_TEL_LOSS_T",
        "telemetry_timeout_s",
        0.3,
        0.05,
        5.0,
        "s",
        "Simulator telemetry loss (wall clock): motors off and disarm after this long",
    ),
    ParamSpec(
        "COM_TEL_LOSS_LS",
        "telemetry_timeout_lockstep_s",
        3.0,
        0.05,
        60.0,
        "s",
        "Simulator telemetry loss in lockstep (wall clock; a stall costs no simulated time "
        "there): motors off and disarm after this long",
    ),
    ParamSpec(
        "COM_ARM_TILT",
        "arm_max_tilt_deg",
        30.0,
        1.0,
        180.0,
        "deg",
        "Pre-arm check: largest tilt at which arming is allowed",
    ),
    ParamSpec(
        "MPC_THR_TILT",
        "thrust_tilt_max_deg",
        60.0,
        0.0,
        85.0,
        "deg",
        "Hover thrust is compensated for tilt up to this angle",
    ),
    ParamSpec(
        "FC_DT_MIN",
        "dt_min_s",
        0.0005,
        0.0001,
        0.01,
        "s",
        "Lower clamp of the control period taken from telemetry timestamps",
    ),
    ParamSpec(
        "FC_DT_MAX",
        "dt_max_s",
        0.02,
        0.001,
        0.1,
        "s",
        "Upper clamp of the control period taken from telemetry timestamps",
    ),
    # -- sticks, altitude, take-off and landing (fc/core.py, fc/control/altitude.py): PX4's
    # names, defaults and ranges (v1.16.1)
    ParamSpec("MPC_MAN_TILT_MAX", "man_tilt_max_deg", 35.0, 1.0, 90.0, "deg",
              "Tilt at full roll/pitch stick (STABILIZED, ALTCTL)"),
    ParamSpec("MPC_MAN_Y_MAX", "man_yaw_max_dps", 150.0, 0.0, 400.0, "deg/s",
              "Yaw rate at full yaw stick"),
    ParamSpec("COM_RC_LOSS_T", "rc_loss_timeout_s", 0.5, 0.0, 35.0, "s",
              "Manual control (MANUAL_CONTROL) loss timeout: LAND (HOLD level on the stand)"),
    ParamSpec("MPC_Z_VEL_MAX_UP", "z_vel_max_up", 3.0, 0.5, 8.0, "m/s",
              "Largest climb rate (ALTCTL full stick, altitude loop)"),
    ParamSpec("MPC_Z_VEL_MAX_DN", "z_vel_max_dn", 1.5, 0.5, 4.0, "m/s",
              "Largest descent rate (ALTCTL full stick, altitude loop)"),
    ParamSpec("MPC_HOLD_DZ", "hold_dz", 0.1, 0.0, 1.0, "",
              "Stick dead zone around the centre (yaw, ALTCTL thrust)"),
    ParamSpec("MPC_Z_P", "z_p", 1.0, 0.1, 1.5, "1/s", "Altitude loop gain"),
    ParamSpec("MPC_Z_VEL_P_ACC", "z_vel_p_acc", 4.0, 2.0, 15.0, "1/s", "Climb-rate loop P gain"),
    ParamSpec("MPC_Z_VEL_I_ACC", "z_vel_i_acc", 2.0, 0.2, 3.0, "1/s^2",
              "Climb-rate loop I gain"),
    ParamSpec("MPC_THR_MIN", "thr_min", 0.12, 0.05, 0.5, "",
              "Least collective of the altitude loop"),
    ParamSpec("MPC_TKO_SPEED", "takeoff_speed", 1.5, 1.0, 5.0, "m/s", "Take-off climb rate"),
    ParamSpec("MIS_TAKEOFF_ALT", "takeoff_alt_m", 2.5, 0.0, 80.0, "m",
              "Take-off height when MAV_CMD_NAV_TAKEOFF gives no altitude (param7 NaN)"),
    ParamSpec("MPC_LAND_SPEED", "land_speed", 0.7, 0.6, 4.0, "m/s",
              "Landing descent rate (below MPC_LAND_ALT2 over home)"),
    ParamSpec("MPC_LAND_ALT1", "land_alt1_m", 10.0, 0.0, 122.0, "m",
              "Above this height over home, land at MPC_Z_VEL_MAX_DN"),
    ParamSpec("MPC_LAND_ALT2", "land_alt2_m", 5.0, 0.0, 122.0, "m",
              "Below this height over home, land at MPC_LAND_SPEED"),
    ParamSpec("LNDMC_TRIG_TIME", "land_trig_time_s", 1.0, 0.1, 10.0, "s",
              "Land detector: still on low thrust this long while landing = landed, disarm"),
    ParamSpec("LNDMC_Z_VEL_MAX", "land_z_vel_max", 0.25, 0.1, 1.0, "m/s",
              "Land detector: largest vertical speed that counts as still"),
)

check_table_specs(FcConfig, FC_PARAMS)


@dataclass(frozen=True)
class ParamEntry:
    spec: ParamSpec
    value: float
    index: int


class ParamStore:
    """Name-indexed view over the attitude and process parameter tables.

    Args:
        path: the ``.parm`` file to load at start and save after every accepted change, or None
            for no persistence.
    """

    def __init__(self, path: Path | None = None) -> None:
        self.path = path
        self.attitude: AttitudeParams = params_from_mapping({})
        self.config = FcConfig()
        self.estimator = EstimatorParams()
        att_names = {s.name for s in ATTITUDE_PARAMS}
        #: estimator names the attitude table carries too (set together, listed once)
        self._shared = {s.name for s in ESTIMATOR_PARAMS if s.name in att_names}
        own_est = tuple(s for s in ESTIMATOR_PARAMS if s.name not in att_names)
        self.specs: tuple[ParamSpec, ...] = tuple(ATTITUDE_PARAMS) + FC_PARAMS + own_est
        self.names = [s.name for s in self.specs]
        self._index = {s.name: i for i, s in enumerate(self.specs)}
        self._fc_names = {s.name for s in FC_PARAMS}
        self._est_names = {s.name for s in own_est}
        # the shared ones start from the attitude table's values
        for name in self._shared:
            self.estimator = table_with(self.estimator, ESTIMATOR_PARAMS, name,
                                        self.value(name))

    # -- reading -----------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.specs)

    def spec(self, name: str) -> ParamSpec | None:
        i = self._index.get(name)
        return None if i is None else self.specs[i]

    def value(self, name: str) -> float:
        spec = self.specs[self._index[name]]
        obj: Any = (self.config if name in self._fc_names else
                    self.estimator if name in self._est_names else self.attitude)
        return float(getattr(obj, spec.field))

    def entry(self, key: str | int) -> ParamEntry | None:
        """By name or by index; None when there is no such parameter."""
        if isinstance(key, int):
            if not 0 <= key < len(self.specs):
                return None
            i = key
        else:
            found = self._index.get(key)
            if found is None:
                return None
            i = found
        spec = self.specs[i]
        return ParamEntry(spec, self.value(spec.name), i)

    def values(self) -> dict[str, float]:
        return {n: self.value(n) for n in self.names}

    # -- writing -----------------------------------------------------------------------------
    def set(self, name: str, value: float) -> None:
        """Set one parameter (validated); raises ParamError and changes nothing if refused."""
        spec = self.spec(name)
        if spec is None:
            raise ParamError(f"unknown parameter {name!r}")
        if name in self._fc_names:
            self.config = table_with(self.config, FC_PARAMS, name, value)
        elif name in self._est_names:
            self.estimator = table_with(self.estimator, ESTIMATOR_PARAMS, name, value)
        elif name in self._shared:  # both or neither
            attitude = with_param(self.attitude, name, value)
            self.estimator = table_with(self.estimator, ESTIMATOR_PARAMS, name,
                                        float(getattr(attitude, spec.field)))
            self.attitude = attitude
        else:
            self.attitude = with_param(self.attitude, name, value)

    def set_many(self, values: dict[str, float], source: str) -> list[str]:
        """Apply several values; refused ones are skipped and returned as messages."""
        problems = []
        for name, v in values.items():
            try:
                self.set(name, v)
            except ParamError as exc:
                problems.append(f"{source}: {exc}")
        return problems

    # -- files -------------------------------------------------------------------------------
    def load(self) -> list[str]:
        """Load ``path`` if it exists. Returns the problems found (each refused line).

        Temporary files of a save that was killed before its rename (``NAME.*.tmp`` beside the
        file) are removed: the file itself is always the last complete save."""
        if self.path is None:
            return []
        for stale in self.path.parent.glob(self.path.name + ".*.tmp"):
            try:
                stale.unlink()
            except OSError as exc:
                log.warning("cannot remove %s: %s", stale, exc.strerror)
        if not self.path.exists():
            return []
        values, problems = read_parm(self.path)
        return problems + self.set_many(values, str(self.path))

    def save(self) -> None:
        """Write every value to ``path`` atomically (no-op without a path)."""
        if self.path is not None:
            write_parm(self.path, self.values())


def parse_parm_value(text: str) -> float:
    """A ``.parm`` value: a decimal number, or ``0x...`` hexadecimal as MAVProxy accepts.

    Raises:
        ValueError: not a number.
    """
    if text.lower().startswith("0x"):
        return float(int(text[2:], 16))
    return float(text)


def read_parm(path: Path) -> tuple[dict[str, float], list[str]]:
    """Read a MAVProxy ``.parm`` file: ``NAME VALUE`` (space, tab or comma separated; ``#``
    starts a comment; ``0x`` hexadecimal values as MAVProxy reads them).

    Raises:
        ParamError: the file cannot be read.
    """
    values: dict[str, float] = {}
    problems: list[str] = []
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise ParamError(f"cannot read parameter file {path}: {exc.strerror}") from None
    for n, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != 2:
            problems.append(f"{path}:{n}: expected 'NAME VALUE', got {line!r}")
            continue
        try:
            values[parts[0]] = parse_parm_value(parts[1])
        except ValueError:
            problems.append(f"{path}:{n}: bad value {parts[1]!r} for {parts[0]}")
    return values, problems


def write_parm(path: Path, values: dict[str, float]) -> None:
    """Write ``values`` as a ``.parm`` file atomically (temp file + fsync + rename + fsync of
    the folder), so a crash at any moment leaves either the old file or the new one, whole.
    An existing file's permissions are kept (a new one gets 0644).

    Raises:
        OSError: the folder or the file cannot be written (the old file is left as it was).
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [f"{name:<16} {value:.9g}\n" for name, value in sorted(values.items())]
    try:
        mode = path.stat().st_mode & 0o777
    except OSError:
        mode = 0o644
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=str(path.parent))
    try:
        os.fchmod(fd, mode)  # mkstemp makes 0600
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write("# slerp-sitl flight controller parameters (MAVProxy .parm format)\n")
            f.writelines(lines)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def _fsync_dir(folder: Path) -> None:
    """Make a rename in ``folder`` durable (best effort where folders cannot be opened)."""
    try:
        dfd = os.open(str(folder), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dfd)
    except OSError:
        pass
    finally:
        os.close(dfd)
