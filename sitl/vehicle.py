"""Quadrotor vehicle description: a typed, frozen dataclass loaded from TOML and validated.

Frames and units (see DESIGN.md): body frame FRD (x forward, y right, z down), SI throughout.
Rotors are listed in PX4 quad-X order (1 front-right CCW, 2 rear-left CCW, 3 front-left CW,
4 rear-right CW). Rotor ``i`` spinning at ``omega_i`` (rad/s) produces a thrust
``k_f * omega_i**2`` (N) along ``-z`` body and a reaction torque ``direction_i * k_m * omega_i**2``
(N*m) about ``+z`` body, where ``direction_i`` is ``+1`` for a CCW rotor (seen from above) and
``-1`` for CW. While armed, a normalized command ``u`` in [0, 1] asks for a rotor speed
``omega_idle + (omega_max - omega_idle) * u``; the motor follows with a first-order lag whose time
constant is ``tau_up`` when speeding up and ``tau_down`` when slowing down.

TOML layout (``sitl/vehicles/iris.toml`` is the reference)::

    name = "iris"
    mass = 1.5                      # kg
    inertia = [[Ixx, Ixy, Ixz], [Ixy, Iyy, Iyz], [Ixz, Iyz, Izz]]   # kg*m^2, FRD, about CoM
    [motor]
    k_f = 5.84e-6                   # N/(rad/s)^2
    moment_constant = 0.06          # m; k_m = moment_constant * k_f  (or give k_m directly)
    omega_idle = 100.0              # rad/s
    omega_max = 1100.0              # rad/s
    tau_up = 0.0125                 # s
    tau_down = 0.025                # s
    [drag]
    linear = 0.1                    # N/(m/s)
    angular = 0.003                 # N*m/(rad/s)
    [[rotor]]                       # four of these, PX4 order
    position = [0.13, 0.22, 0.0]    # m, FRD
    direction = "ccw"               # "ccw" / "cw" (or +1 / -1)
    [battery]                       # optional (sitl/battery.py): without it, no battery
    cells = 3
    ...
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from protocol.tomlfile import read_toml
from sitl.battery import Battery, BatteryError, battery_from_dict

GRAVITY = 9.80665
"""Standard gravity, m/s^2 (acts along +z NED)."""

VEHICLES_DIR: Path = Path(__file__).resolve().parent / "vehicles"
"""Folder holding the vehicle files shipped with the package."""

Vec3 = tuple[float, float, float]
Matrix3 = tuple[tuple[float, float, float], ...]


class VehicleError(ValueError):
    """A vehicle file or vehicle description is missing, unreadable or invalid.

    The message names the file (when there is one) and the offending field.
    """


@dataclass(frozen=True)
class Vehicle:
    """Physical parameters of a quadrotor (SI units, body frame FRD).

    Attributes:
        name: human-readable vehicle name.
        mass: kg.
        inertia: 3x3 inertia tensor about the centre of mass, kg*m^2, body FRD (symmetric,
            positive definite; products of inertia allowed).
        rotor_positions: one ``(x, y, z)`` per rotor, m, body FRD, PX4 order.
        rotor_directions: ``+1`` CCW seen from above (reaction torque ``+z`` FRD), ``-1`` CW.
        k_f: thrust coefficient, N/(rad/s)^2: thrust = k_f * omega^2.
        k_m: drag-torque coefficient, N*m/(rad/s)^2: torque = k_m * omega^2.
        omega_idle: rotor speed at command 0 while armed, rad/s.
        omega_max: rotor speed at command 1, rad/s.
        tau_up: motor time constant when speeding up, s.
        tau_down: motor time constant when slowing down, s.
        drag_linear: linear aerodynamic drag on air-relative velocity, N/(m/s).
        drag_angular: rotational drag on body rates, N*m/(rad/s).
    """

    name: str
    mass: float
    inertia: Matrix3
    rotor_positions: tuple[Vec3, ...]
    rotor_directions: tuple[int, ...]
    k_f: float
    k_m: float
    omega_idle: float
    omega_max: float
    tau_up: float
    tau_down: float
    drag_linear: float = 0.0
    drag_angular: float = 0.0
    #: the pack (sitl/battery.py), or None: no battery simulated, reported absent
    battery: Battery | None = None

    def __post_init__(self) -> None:
        _validate(self, "<Vehicle>")

    @property
    def rotor_count(self) -> int:
        """Number of rotors (4 for the quadrotors this project flies)."""
        return len(self.rotor_positions)

    @property
    def arm_length(self) -> float:
        """Mean horizontal distance of the rotors from the centre of mass, m (for docs/reports)."""
        return sum(math.hypot(p[0], p[1]) for p in self.rotor_positions) / self.rotor_count

    @property
    def moment_constant(self) -> float:
        """``k_m / k_f``, m: reaction torque per newton of thrust."""
        return self.k_m / self.k_f

    def rotor_speed_for(self, command: float) -> float:
        """Rotor speed target (rad/s) for a normalized command ``u`` (clamped to [0, 1]), armed."""
        u = min(1.0, max(0.0, command))
        return self.omega_idle + (self.omega_max - self.omega_idle) * u


def hover_command(v: Vehicle) -> float:
    """Normalized command ``u`` (equal on all rotors) whose total thrust equals the weight.

    Raises:
        VehicleError: if the vehicle cannot hover (weight above maximum thrust, or below the
            thrust at idle so that even command 0 climbs).
    """
    omega = math.sqrt(v.mass * GRAVITY / (v.rotor_count * v.k_f))
    u = (omega - v.omega_idle) / (v.omega_max - v.omega_idle)
    if not 0.0 <= u <= 1.0:
        raise VehicleError(f"{v.name}: cannot hover (hover command would be {u:.3f})")
    return u


def max_total_thrust(v: Vehicle) -> float:
    """Total thrust at command 1 on every rotor, N."""
    return v.rotor_count * v.k_f * v.omega_max * v.omega_max


def thrust_to_weight(v: Vehicle) -> float:
    """Maximum total thrust divided by weight (dimensionless)."""
    return max_total_thrust(v) / (v.mass * GRAVITY)


def default_vehicle() -> Vehicle:
    """The Iris-class default vehicle (``sitl/vehicles/iris.toml``)."""
    return load_vehicle(VEHICLES_DIR / "iris.toml")


def load_vehicle(path: str | Path) -> Vehicle:
    """Load and validate a vehicle TOML file (layout in the module docstring).

    A bare name such as ``"racer"`` is looked up in :data:`VEHICLES_DIR`.

    Raises:
        VehicleError: missing or unreadable file, bad TOML, or a missing, unknown or invalid
            field; the message names the file and the field.
    """
    p = Path(path)
    if not p.exists() and p.suffix == "" and (VEHICLES_DIR / f"{p.name}.toml").exists():
        p = VEHICLES_DIR / f"{p.name}.toml"
    src = str(p)
    data = read_toml(p, VehicleError, "vehicle file")
    return vehicle_from_dict(data, source=src, default_name=p.stem)


def vehicle_from_dict(
    data: dict[str, Any], *, source: str = "<dict>", default_name: str = "vehicle"
) -> Vehicle:
    """Build a validated :class:`Vehicle` from a parsed TOML table (layout in module docstring).

    Raises:
        VehicleError: naming ``source`` and the missing, unknown or invalid field.
    """

    def err(field: str, msg: str) -> VehicleError:
        return VehicleError(f"{source}: field '{field}': {msg}")

    _check_keys(data, {"name", "mass", "inertia", "motor", "drag", "rotor", "battery",
                       "sensors", "home", "gps"}, "", err)  # [sensors]: sitl/sensors.py;
    # [home], [gps]: sitl/gps.py (the PX4 link's HIL_GPS)
    battery = None
    if "battery" in data:
        try:
            battery = battery_from_dict(data["battery"])
        except BatteryError as exc:
            raise VehicleError(f"{source}: {exc}") from None
    name = data.get("name", default_name)
    if not isinstance(name, str) or not name:
        raise err("name", "must be a non-empty string")
    mass = _number(data, "mass", "", err)

    if "inertia" not in data:
        raise err("inertia", "missing")
    rows = data["inertia"]
    if not (isinstance(rows, list) and len(rows) == 3):
        raise err("inertia", "must be a 3x3 array of numbers (kg*m^2)")
    inertia: list[tuple[float, float, float]] = []
    for r in rows:
        if not (isinstance(r, list) and len(r) == 3 and all(_is_num(c) for c in r)):
            raise err("inertia", "must be a 3x3 array of numbers (kg*m^2)")
        inertia.append((float(r[0]), float(r[1]), float(r[2])))

    motor = _table(data, "motor", err)
    _check_keys(
        motor,
        {"k_f", "k_m", "moment_constant", "omega_idle", "omega_max", "tau_up", "tau_down"},
        "motor.",
        err,
    )
    k_f = _number(motor, "k_f", "motor.", err)
    if ("k_m" in motor) == ("moment_constant" in motor):
        raise err("motor.k_m", "give exactly one of motor.k_m or motor.moment_constant")
    if "k_m" in motor:
        k_m = _number(motor, "k_m", "motor.", err)
    else:
        k_m = _number(motor, "moment_constant", "motor.", err) * k_f

    drag = data.get("drag", {})
    if not isinstance(drag, dict):
        raise err("drag", "must be a table")
    _check_keys(drag, {"linear", "angular"}, "drag.", err)

    rotors = data.get("rotor")
    if rotors is None:
        raise err("rotor", "missing (need four [[rotor]] tables)")
    if not isinstance(rotors, list) or not all(isinstance(r, dict) for r in rotors):
        raise err("rotor", "must be an array of tables ([[rotor]])")
    positions: list[Vec3] = []
    directions: list[int] = []
    for i, r in enumerate(rotors):
        where = f"rotor[{i}]."
        _check_keys(r, {"position", "direction"}, where, err)
        pos = r.get("position")
        if pos is None:
            raise err(where + "position", "missing")
        if not (isinstance(pos, list) and len(pos) == 3 and all(_is_num(c) for c in pos)):
            raise err(where + "position", "must be [x, y, z] in metres (body FRD)")
        positions.append((float(pos[0]), float(pos[1]), float(pos[2])))
        d = r.get("direction")
        if d is None:
            raise err(where + "direction", "missing")
        if isinstance(d, str) and d.lower() in ("ccw", "cw"):
            directions.append(1 if d.lower() == "ccw" else -1)
        elif isinstance(d, int) and not isinstance(d, bool) and d in (1, -1):
            directions.append(d)
        else:
            raise err(where + "direction", f"must be 'ccw', 'cw', +1 or -1, got {d!r}")

    fields = dict(
        name=name,
        mass=mass,
        inertia=tuple(inertia),
        rotor_positions=tuple(positions),
        rotor_directions=tuple(directions),
        k_f=k_f,
        k_m=k_m,
        omega_idle=_number(motor, "omega_idle", "motor.", err),
        omega_max=_number(motor, "omega_max", "motor.", err),
        tau_up=_number(motor, "tau_up", "motor.", err),
        tau_down=_number(motor, "tau_down", "motor.", err),
        drag_linear=_number(drag, "linear", "drag.", err, default=0.0),
        drag_angular=_number(drag, "angular", "drag.", err, default=0.0),
        battery=battery,
    )
    # Map dataclass field names back to TOML field names for the validator's messages.
    toml_names = {
        "k_f": "motor.k_f",
        "k_m": "motor.k_m" if "k_m" in motor else "motor.moment_constant",
        "omega_idle": "motor.omega_idle",
        "omega_max": "motor.omega_max",
        "tau_up": "motor.tau_up",
        "tau_down": "motor.tau_down",
        "drag_linear": "drag.linear",
        "drag_angular": "drag.angular",
        "rotor_positions": "rotor",
        "rotor_directions": "rotor",
    }
    try:
        return Vehicle(**fields)  # type: ignore[arg-type]
    except _FieldError as e:
        raise err(toml_names.get(e.field, e.field), e.msg) from None


# --------------------------------------------------------------------------------------------
# validation


class _FieldError(VehicleError):
    def __init__(self, field: str, msg: str, source: str) -> None:
        super().__init__(f"{source}: field '{field}': {msg}")
        self.field = field
        self.msg = msg


def _is_num(x: object) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def _check_keys(table: dict[str, Any], allowed: set[str], prefix: str, err: Any) -> None:
    for key in table:
        if key not in allowed:
            raise err(prefix + key, f"unknown field (allowed: {', '.join(sorted(allowed))})")


def _table(data: dict[str, Any], key: str, err: Any) -> dict[str, Any]:
    if key not in data:
        raise err(key, "missing table")
    t = data[key]
    if not isinstance(t, dict):
        raise err(key, "must be a table")
    return t


def _number(
    table: dict[str, Any], key: str, prefix: str, err: Any, default: float | None = None
) -> float:
    if key not in table:
        if default is not None:
            return default
        raise err(prefix + key, "missing")
    x = table[key]
    if not _is_num(x):
        raise err(prefix + key, f"must be a finite number, got {x!r}")
    return float(x)


def _validate(v: Vehicle, source: str) -> None:
    def bad(field: str, msg: str) -> _FieldError:
        return _FieldError(field, msg, source)

    for f in (
        "mass",
        "k_f",
        "k_m",
        "omega_idle",
        "omega_max",
        "tau_up",
        "tau_down",
        "drag_linear",
        "drag_angular",
    ):
        x = getattr(v, f)
        if not _is_num(x):
            raise bad(f, f"must be a finite number, got {x!r}")
    for f in ("mass", "k_f", "omega_max", "tau_up", "tau_down"):
        if getattr(v, f) <= 0.0:
            raise bad(f, f"must be > 0, got {getattr(v, f)!r}")
    for f in ("k_m", "omega_idle", "drag_linear", "drag_angular"):
        if getattr(v, f) < 0.0:
            raise bad(f, f"must be >= 0, got {getattr(v, f)!r}")
    if v.omega_idle >= v.omega_max:
        raise bad("omega_idle", f"must be below omega_max ({v.omega_max}), got {v.omega_idle}")

    J = v.inertia
    if len(J) != 3 or any(len(r) != 3 for r in J) or not all(_is_num(c) for r in J for c in r):
        raise bad("inertia", "must be a 3x3 matrix of finite numbers (kg*m^2)")
    scale = max(abs(c) for r in J for c in r)
    for i in range(3):
        for j in range(i + 1, 3):
            if abs(J[i][j] - J[j][i]) > 1e-12 * max(scale, 1e-300):
                raise bad("inertia", f"must be symmetric (element [{i}][{j}] != [{j}][{i}])")
    # Sylvester's criterion: leading principal minors positive.
    m1 = J[0][0]
    m2 = J[0][0] * J[1][1] - J[0][1] * J[1][0]
    m3 = _det3(J)
    if not (m1 > 0.0 and m2 > 0.0 and m3 > 0.0):
        raise bad("inertia", "must be positive definite")

    n = len(v.rotor_positions)
    if n != 4:
        raise bad("rotor_positions", f"need exactly 4 rotors (PX4 quad-X order), got {n}")
    if len(v.rotor_directions) != n:
        raise bad(
            "rotor_directions", f"need one direction per rotor ({n}), got {len(v.rotor_directions)}"
        )
    for i, p in enumerate(v.rotor_positions):
        if len(p) != 3 or not all(_is_num(c) for c in p):
            raise bad("rotor_positions", f"rotor {i}: position must be 3 finite numbers (m)")
    for i, d in enumerate(v.rotor_directions):
        if d not in (1, -1):
            raise bad("rotor_directions", f"rotor {i}: must be +1 (CCW) or -1 (CW), got {d!r}")


def _det3(J: Matrix3) -> float:
    return (
        J[0][0] * (J[1][1] * J[2][2] - J[1][2] * J[2][1])
        - J[0][1] * (J[1][0] * J[2][2] - J[1][2] * J[2][0])
        + J[0][2] * (J[1][0] * J[2][1] - J[1][1] * J[2][0])
    )


def inverse_inertia(v: Vehicle) -> Matrix3:
    """Inverse of the inertia tensor, 1/(kg*m^2) (adjugate / determinant)."""
    J = v.inertia
    d = _det3(J)
    a, b, c = J[0]
    e, f, g = J[1]
    h, i, k = J[2]
    return (
        ((f * k - g * i) / d, (c * i - b * k) / d, (b * g - c * f) / d),
        ((g * h - e * k) / d, (a * k - c * h) / d, (c * e - a * g) / d),
        ((e * i - f * h) / d, (b * h - a * i) / d, (a * f - b * e) / d),
    )
