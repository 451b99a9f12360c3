"""The vehicle file as the flight controller reads it: its airframe estimates.

The simulator and the flight controller are handed the same vehicle TOML (``sitl/vehicles/``,
format in ``sitl/vehicle.py``): the simulator flies its physics, the flight controller takes
its airframe estimates from it (PX4 does the same with an airframe file setting parameters):
``VEH_MASS``, ``VEH_IXX/IYY/IZZ`` (the diagonal of the inertia tensor: the law has no
products of inertia), ``VEH_R1_X`` .. ``VEH_R4_Y`` (rotor positions), ``MOT_K_F``, ``MOT_K_M``
(the moment constant ``k_m / k_f``), ``MOT_W_IDLE``, ``MOT_W_MAX``, ``MOT_TAU_UP``,
``MOT_TAU_DN``. A parameter given on purpose (``--param``, a PARAM_SET) still overrides them.

The two processes meet only on the wire and in this file format, so the flight controller
reads the fields it needs here instead of importing the simulator; tests check the values
against ``sitl.vehicle.load_vehicle`` for every shipped vehicle.

The flight's record (`VehicleRecord`): the vehicle's name, the SHA-256 of its file and where
it was read; the flight controller writes it to the start of its tlog as a STATUSTEXT (split
the MAVLink 2 way) followed by every parameter as PARAM_VALUE, so log analysis knows which
vehicle flew with which parameters (`parse_record_text`).
"""

from __future__ import annotations

import hashlib
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocol.tomlfile import parse_toml, read_file_bytes

#: the vehicle files shipped with the simulator
VEHICLES_DIR = Path(__file__).resolve().parent.parent / "sitl" / "vehicles"
#: PX4 quad-X spin directions (+1 CCW) the mixer assumes, rotors 1..4
PX4_SPIN = (1, 1, -1, -1)
RECORD_PREFIX = "Vehicle "


class AirframeError(ValueError):
    """The vehicle file is missing, unreadable or lacks a field the flight controller needs
    (the message names the file and the field)."""


@dataclass(frozen=True)
class VehicleRecord:
    """Which vehicle file: its name, where it was read and its SHA-256 (hex)."""

    name: str
    path: str
    sha256: str
    values: dict[str, float] = field(default_factory=dict, compare=False)

    def text(self) -> str:
        """The record as one line (a STATUSTEXT at the start of the tlog)."""
        return f"{RECORD_PREFIX}{self.name} sha256 {self.sha256} file {self.path}"


_RECORD_RE = re.compile(
    r"^" + RECORD_PREFIX + r"(?P<name>\S+) sha256 (?P<sha>[0-9a-f]{64}) file (?P<path>.+)$"
)


def parse_record_text(text: str) -> VehicleRecord | None:
    """The record written by `VehicleRecord.text` (None if ``text`` is not one)."""
    m = _RECORD_RE.match(text.strip())
    if m is None:
        return None
    return VehicleRecord(m["name"], m["path"], m["sha"])


def resolve_vehicle_path(spec: str | Path) -> Path:
    """A vehicle file path, or a bare name (``racer``) looked up in `VEHICLES_DIR`, as
    ``sitl.vehicle.load_vehicle`` does."""
    p = Path(spec)
    if not p.exists() and p.suffix == "" and (VEHICLES_DIR / f"{p.name}.toml").exists():
        return VEHICLES_DIR / f"{p.name}.toml"
    return p


def file_sha256(path: Path) -> str:
    """SHA-256 of the file's bytes (hex). Raises OSError."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _num(table: dict[str, Any], key: str, where: str) -> float:
    v = table.get(key)
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise AirframeError(f"{where}: field '{key}' must be a finite number, got {v!r}")
    return float(v)


def read_airframe(spec: str | Path) -> VehicleRecord:
    """The airframe estimates of a vehicle file (``{parameter name: value}``) and its record.

    Raises:
        AirframeError: missing or unreadable file, bad TOML, a missing field, or rotors that
            do not spin in PX4's quad-X order (the mixer assumes it).
    """
    path = resolve_vehicle_path(spec)
    src = str(path)
    raw = read_file_bytes(path, AirframeError, "vehicle file")
    data = parse_toml(raw, path, AirframeError)
    name = data.get("name", path.stem)
    if not isinstance(name, str) or not name or any(c.isspace() for c in name):
        raise AirframeError(f"{src}: field 'name' must be a non-empty word, got {name!r}")
    values: dict[str, float] = {"VEH_MASS": _num(data, "mass", src)}
    inertia = data.get("inertia")
    if not (isinstance(inertia, list) and len(inertia) == 3
            and all(isinstance(r, list) and len(r) == 3 for r in inertia)):
        raise AirframeError(f"{src}: field 'inertia' must be a 3x3 array (kg*m^2)")
    for i, axis in enumerate(("IXX", "IYY", "IZZ")):
        values[f"VEH_{axis}"] = _num({"inertia": inertia[i][i]}, "inertia", src)
    rotors = data.get("rotor")
    if not (isinstance(rotors, list) and len(rotors) == 4
            and all(isinstance(r, dict) for r in rotors)):
        raise AirframeError(f"{src}: field 'rotor' must be four [[rotor]] tables")
    for i, r in enumerate(rotors):
        pos = r.get("position")
        if not (isinstance(pos, list) and len(pos) == 3):
            raise AirframeError(f"{src}: field 'rotor[{i}].position' must be [x, y, z] (m)")
        values[f"VEH_R{i + 1}_X"] = _num({"x": pos[0]}, "x", f"{src}: rotor[{i}].position")
        values[f"VEH_R{i + 1}_Y"] = _num({"y": pos[1]}, "y", f"{src}: rotor[{i}].position")
        d = r.get("direction")
        spin = {"ccw": 1, "cw": -1}.get(d.lower(), 0) if isinstance(d, str) else d
        if spin != PX4_SPIN[i]:
            want = "ccw" if PX4_SPIN[i] > 0 else "cw"
            raise AirframeError(
                f"{src}: field 'rotor[{i}].direction' is {d!r}; the flight controller's mixer "
                f"flies PX4 quad-X order (1, 2 ccw; 3, 4 cw): rotor {i + 1} must be {want!r}"
            )
    motor = data.get("motor")
    if not isinstance(motor, dict):
        raise AirframeError(f"{src}: field 'motor' missing (a [motor] table)")
    where = f"{src}: motor"
    k_f = _num(motor, "k_f", where)
    values["MOT_K_F"] = k_f
    if "moment_constant" in motor:
        values["MOT_K_M"] = _num(motor, "moment_constant", where)
    else:
        values["MOT_K_M"] = _num(motor, "k_m", where) / k_f if k_f else math.nan
    values["MOT_W_IDLE"] = _num(motor, "omega_idle", where)
    values["MOT_W_MAX"] = _num(motor, "omega_max", where)
    values["MOT_TAU_UP"] = _num(motor, "tau_up", where)
    values["MOT_TAU_DN"] = _num(motor, "tau_down", where)
    return VehicleRecord(name, src, hashlib.sha256(raw).hexdigest(), values)


def airframe_values(spec: str | Path) -> dict[str, float]:
    """Just the ``{parameter name: value}`` of `read_airframe`."""
    return read_airframe(spec).values
