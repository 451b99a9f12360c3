"""The vehicle file as PX4 v1.16.1 must see it: parameters, motor order, magnetic field.

Pure functions (no PX4 needed to run them; docs/PX4_SITL.md):

- `px4_params(vehicle, gps)`: ``{name: value}`` for PX4's control allocator (``CA_*``), its
  thrust model (``THR_MDL_FAC``), the hover thrust (``MPC_THR_HOVER``) and the GPS delay the
  estimator assumes (``EKF2_GPS_DELAY``), all computed from the vehicle file.
- `px4_param_env(params)`: the same as ``PX4_PARAM_<NAME>`` environment variables, which
  PX4 v1.16.1's ROMFS/px4fmu_common/init.d-posix/rcS applies with ``param set`` after it
  loads the saved parameters and before the airframe's ``param set-default`` lines, so they
  win over the none_iris airframe (10016) on every start.
- `motor_order(vehicle, rotors)`: which of our rotors each PX4 motor output drives, matched by
  position and spin (the identity once `px4_params` is applied: our vehicle files list rotors
  in PX4's quad-X order, and airframe 10016 maps outputs 1..4 to motors 1..4,
  ``PWM_MAIN_FUNCn = 100 + n``).
- `px4_magnetic_field(tables, lat, lon)`: declination, inclination and strength as PX4's own
  world magnetic model gives them (its lib/world_magnetic_model/geo_magnetic_tables.hpp, read
  from a PX4 source tree, bilinear on its 10-degree grid as geo_mag_declination.cpp does), so
  the simulated magnetometer agrees with what EKF2 expects at the home position.

Sign conventions checked against PX4: ``CA_ROTORn_KM`` is positive for a CCW rotor (airframe
10016: rotors 0 and 1, front-right and rear-left, ``KM = +0.05``), which is our
``direction = +1``; ``KM`` is the reaction torque per newton of thrust (our
``moment_constant``, m); ``CA_ROTORn_CT`` the rotor's thrust at full command (N).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from sitl.gps import GpsSpec
from sitl.vehicle import GRAVITY, Vehicle

ParamValue = int | float


class Px4ParamError(ValueError):
    """The vehicle cannot be expressed in PX4's parameters, or a PX4 file is unreadable."""


def thrust_model_factor(vehicle: Vehicle) -> float:
    """PX4's ``THR_MDL_FAC`` that best fits our motor: the least-squares ``f`` in [0, 1] of
    ``(1 - f) u + f u^2`` against our normalized thrust ``(omega(u) / omega_max)^2`` over
    ``u`` in [0, 1] (closed form; ``omega(u) = omega_idle + (omega_max - omega_idle) u``)."""
    a = vehicle.omega_idle / vehicle.omega_max
    b = 1.0 - a
    # g(u) = (a + b u)^2; h(u) = u^2 - u; f = <g - u, h> / <h, h> on [0, 1]
    # <u^n, h> = 1/(n+3) - 1/(n+2);  <h, h> = 1/30
    def ip(n: int) -> float:
        return 1.0 / (n + 3) - 1.0 / (n + 2)

    num = a * a * ip(0) + 2 * a * b * ip(1) + b * b * ip(2) - ip(1)
    f = num / (1.0 / 30.0)
    return min(1.0, max(0.0, f))


def hover_command(vehicle: Vehicle) -> float:
    """Motor command (0..1) at which the rotors together carry the vehicle's weight."""
    n = vehicle.rotor_count
    omega = math.sqrt(vehicle.mass * GRAVITY / (n * vehicle.k_f))
    return (omega - vehicle.omega_idle) / (vehicle.omega_max - vehicle.omega_idle)


def px4_params(vehicle: Vehicle, gps: GpsSpec | None = None, *,
               thrust_model: str = "fit") -> dict[str, ParamValue]:
    """PX4 parameters describing ``vehicle`` (and the receiver ``gps``, default `GpsSpec`).

    Args:
        vehicle: the simulated airframe.
        gps: its GPS receiver (``EKF2_GPS_DELAY`` = its latency).
        thrust_model: ``"fit"``: ``THR_MDL_FAC`` fitted to our motor (`thrust_model_factor`)
            and ``MPC_THR_HOVER`` in that thrust scale; ``"linear"``: ``THR_MDL_FAC = 0`` (the
            allocator's output goes to the motor as it is, as the Python PX4 chain defaults)
            and ``MPC_THR_HOVER`` = the hover command.

    Raises:
        Px4ParamError: the hover thrust falls outside PX4's range for ``MPC_THR_HOVER``
            (0.1..0.8) or ``thrust_model`` is unknown.
    """
    if thrust_model not in ("fit", "linear"):
        raise Px4ParamError(f"thrust_model must be 'fit' or 'linear', got {thrust_model!r}")
    gps = gps or GpsSpec()
    p: dict[str, ParamValue] = {"CA_AIRFRAME": 0, "CA_ROTOR_COUNT": vehicle.rotor_count}
    ct = vehicle.k_f * vehicle.omega_max**2
    for i, (pos, d) in enumerate(zip(vehicle.rotor_positions, vehicle.rotor_directions,
                                     strict=True)):
        p[f"CA_ROTOR{i}_PX"] = round(pos[0], 6)
        p[f"CA_ROTOR{i}_PY"] = round(pos[1], 6)
        p[f"CA_ROTOR{i}_PZ"] = round(pos[2], 6)
        p[f"CA_ROTOR{i}_KM"] = round(d * vehicle.moment_constant, 6)
        p[f"CA_ROTOR{i}_CT"] = round(ct, 6)
    u_h = hover_command(vehicle)
    f = thrust_model_factor(vehicle) if thrust_model == "fit" else 0.0
    hover = (1.0 - f) * u_h + f * u_h * u_h
    if not 0.1 <= hover <= 0.8:
        raise Px4ParamError(f"{vehicle.name}: hover thrust {hover:.3f} is outside PX4's "
                            f"MPC_THR_HOVER range 0.1..0.8")
    p["THR_MDL_FAC"] = round(f, 4)
    p["MPC_THR_HOVER"] = round(hover, 4)
    p["EKF2_GPS_DELAY"] = round(gps.latency_ms, 3)
    return p


def px4_param_env(params: Mapping[str, ParamValue]) -> dict[str, str]:
    """``PX4_PARAM_<NAME>=<value>`` environment variables for PX4's rcS (see module doc)."""
    out = {}
    for name, value in params.items():
        if not re.fullmatch(r"[A-Z0-9_]{1,16}", name):
            raise Px4ParamError(f"not a PX4 parameter name: {name!r}")
        out[f"PX4_PARAM_{name}"] = str(value) if isinstance(value, int) else repr(float(value))
    return out


@dataclass(frozen=True)
class Px4Rotor:
    """One rotor as PX4's ``CA_ROTORn_PX/PY`` and ``KM`` describe it."""

    px: float
    py: float
    km: float


def rotors_from_params(params: Mapping[str, ParamValue]) -> list[Px4Rotor]:
    """PX4's rotor list from ``CA_ROTOR_COUNT`` and ``CA_ROTORn_PX/PY/KM``.

    Raises:
        Px4ParamError: a rotor's parameter is missing.
    """
    try:
        n = int(params["CA_ROTOR_COUNT"])
        return [Px4Rotor(float(params[f"CA_ROTOR{i}_PX"]), float(params[f"CA_ROTOR{i}_PY"]),
                         float(params[f"CA_ROTOR{i}_KM"])) for i in range(n)]
    except KeyError as exc:
        raise Px4ParamError(f"missing PX4 parameter {exc.args[0]}") from None


def motor_order(vehicle: Vehicle, rotors: Sequence[Px4Rotor]) -> tuple[int, ...]:
    """For each PX4 motor output ``i`` (rotor ``i`` of ``rotors``), the index of our rotor it
    drives: the nearest of our rotors in the horizontal plane with the same spin.

    Raises:
        Px4ParamError: counts differ, or the match is not one-to-one, or a rotor lies more
            than 5 cm from every rotor of ours with its spin (PX4 flies another airframe).
    """
    if len(rotors) != vehicle.rotor_count:
        raise Px4ParamError(f"PX4 has {len(rotors)} rotors, the vehicle {vehicle.rotor_count}")
    out = []
    for i, r in enumerate(rotors):
        spin = 1 if r.km > 0 else -1
        best, dist = -1, math.inf
        for j, (pos, d) in enumerate(zip(vehicle.rotor_positions, vehicle.rotor_directions,
                                         strict=True)):
            if d != spin:
                continue
            e = math.hypot(pos[0] - r.px, pos[1] - r.py)
            if e < dist:
                best, dist = j, e
        if best < 0 or dist > 0.05:
            raise Px4ParamError(f"PX4 rotor {i} at ({r.px}, {r.py}) m, "
                                f"{'CCW' if spin > 0 else 'CW'}: no rotor of "
                                f"{vehicle.name} within 5 cm with that spin")
        out.append(best)
    if len(set(out)) != len(out):
        raise Px4ParamError(f"PX4 rotors map onto {vehicle.name}'s rotors twice: {out}")
    return tuple(out)


# ---------------------------------------------------------------------------------------------
# PX4's world magnetic model tables

WMM_TABLES = Path("src/lib/world_magnetic_model/geo_magnetic_tables.hpp")


@dataclass(frozen=True)
class MagTables:
    """PX4's lookup tables (as scaled integers) and their scales, from its header."""

    res: float
    min_lat: float
    min_lon: float
    declination: tuple[tuple[int, ...], ...]
    inclination: tuple[tuple[int, ...], ...]
    intensity: tuple[tuple[int, ...], ...]
    decl_scale_deg: float
    incl_scale_deg: float
    intensity_scale_nt: float


def parse_mag_tables(text: str) -> MagTables:
    """Read PX4's geo_magnetic_tables.hpp.

    Raises:
        Px4ParamError: a table or constant is missing or ragged.
    """

    def const(name: str) -> float:
        m = re.search(rf"\b{name}\s*=\s*([-+0-9.eE]+)f?\s*;", text)
        if not m:
            raise Px4ParamError(f"PX4 magnetic tables: constant {name} not found")
        return float(m.group(1))

    def table(name: str) -> tuple[tuple[int, ...], ...]:
        m = re.search(rf"\b{name}\s*\[\s*(\d+)\s*\]\s*\[\s*(\d+)\s*\]\s*\{{(.*?)\n\s*\}};",
                      text, re.S)
        if not m:
            raise Px4ParamError(f"PX4 magnetic tables: {name} not found")
        rows_n, cols_n = int(m.group(1)), int(m.group(2))
        body = re.sub(r"//[^\n]*|/\*.*?\*/", "", m.group(3), flags=re.S)
        rows = re.findall(r"\{([^{}]*)\}", body)
        data = tuple(tuple(int(x) for x in r.split(",") if x.strip()) for r in rows)
        if len(data) != rows_n or any(len(r) != cols_n for r in data):
            raise Px4ParamError(f"PX4 magnetic tables: {name} is not {rows_n}x{cols_n}")
        return data

    return MagTables(
        const("SAMPLING_RES"), const("SAMPLING_MIN_LAT"), const("SAMPLING_MIN_LON"),
        table("declination_table"), table("inclination_table"), table("totalintensity_table"),
        const("WMM_DECLINATION_SCALE_TO_DEGREES"), const("WMM_INCLINATION_SCALE_TO_DEGREES"),
        const("WMM_TOTALINTENSITY_SCALE_TO_NANOTESLA"),
    )


def _lookup(t: MagTables, data: tuple[tuple[int, ...], ...], lat: float, lon: float) -> float:
    res = t.res
    max_lat = t.min_lat + res * (len(data) - 1)
    max_lon = t.min_lon + res * (len(data[0]) - 1)
    lat = min(max(lat, t.min_lat), max_lat)
    if lon > max_lon:
        lon -= 360.0
    if lon < t.min_lon:
        lon += 360.0
    lat0 = math.floor(lat / res) * res
    lon0 = math.floor(lon / res) * res
    lat0c = min(max(lat0, t.min_lat), max_lat - res)
    lon0c = min(max(lon0, t.min_lon), max_lon - res)
    i = int((lat0c - t.min_lat) / res)
    j = int((lon0c - t.min_lon) / res)
    sw, se = data[i][j], data[i][j + 1]
    nw, ne = data[i + 1][j], data[i + 1][j + 1]
    a = min(max((lat - lat0c) / res, 0.0), 1.0)
    b = min(max((lon - lon0c) / res, 0.0), 1.0)
    lo = b * (se - sw) + sw
    hi = b * (ne - nw) + nw
    return a * (hi - lo) + lo


def px4_magnetic_field(t: MagTables, lat_deg: float, lon_deg: float) -> tuple[float, float,
                                                                               float]:
    """(declination deg east, inclination deg down, strength gauss) at a position, as PX4's
    ``get_mag_declination_degrees`` / ``..._inclination_...`` / ``..._strength_gauss``."""
    return (
        _lookup(t, t.declination, lat_deg, lon_deg) * t.decl_scale_deg,
        _lookup(t, t.inclination, lat_deg, lon_deg) * t.incl_scale_deg,
        _lookup(t, t.intensity, lat_deg, lon_deg) * t.intensity_scale_nt * 1e-5,
    )


def find_mag_tables(build_dir: str | Path | None) -> Path | None:
    """PX4's table header for a build directory (``SRC/build/px4_sitl_default`` -> ``SRC/``
    + `WMM_TABLES`), or None when it is not there."""
    if build_dir is None:
        return None
    b = Path(build_dir).resolve()
    for root in (b, *b.parents[:3]):
        p = root / WMM_TABLES
        if p.is_file():
            return p
    return None


def load_mag_tables(path: str | Path) -> MagTables:
    """`parse_mag_tables` of a file.

    Raises:
        Px4ParamError: unreadable or not PX4's tables.
    """
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise Px4ParamError(f"{path}: cannot read: {exc}") from None
    try:
        return parse_mag_tables(text)
    except Px4ParamError as exc:
        raise Px4ParamError(f"{path}: {exc}") from None
