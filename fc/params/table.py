"""Typed parameter tables: one frozen dataclass + one tuple of :class:`ParamSpec` per table.

Every parameter has a MAVLink name (``param_id``, at most 16 upper-case characters, PX4-like),
the dataclass field it lives in, a default, an inclusive ``[min, max]`` range, the unit it is
stored in and a description. Values are validated when a table is built (``__post_init__``),
so a table that exists is a valid one; every way in (``with_param``, a mapping, a TOML file)
goes through the same checks and raises :class:`ParamError` naming the parameter and its range.

The machinery (:func:`validate_table`, :func:`table_values`, :func:`table_with`,
:func:`table_from_mapping`, :func:`load_table_toml`) is generic over any frozen dataclass and
its spec tuple, so the flight-controller process can declare its own table (failsafe timeouts
and so on) with the same code. :class:`AttitudeParams` is the table of the attitude law and
mixer: gains, limits and the airframe estimates; its defaults are the Iris-class vehicle.

Units: SI inside, except where the field name carries the unit (``rate_max_dps`` in deg/s,
``int_zone_deg`` in deg), matching what a ground station shows.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from os import PathLike
from typing import Any, TypeVar

from protocol.tomlfile import read_toml

__all__ = [
    "ATTITUDE_PARAMS",
    "GRAVITY",
    "AttitudeParams",
    "ParamError",
    "ParamSpec",
    "check_table_specs",
    "default_params",
    "hover_thrust_fraction",
    "load_params_toml",
    "load_table_toml",
    "param_values",
    "params_from_mapping",
    "spec_by_name",
    "table_from_mapping",
    "table_values",
    "table_with",
    "validate_table",
    "validate_value",
    "with_param",
]

GRAVITY = 9.80665  # m/s^2, standard gravity

T = TypeVar("T")


class ParamError(ValueError):
    """A parameter is unknown, not a finite number, out of range, or not an integer when it
    must be one. The message names the parameter and its allowed range."""


@dataclass(frozen=True)
class ParamSpec:
    """One row of a parameter table.

    ``name`` is the MAVLink ``param_id`` (<= 16 chars, upper case), ``field`` the dataclass
    attribute, ``unit`` the human unit the value is stored in. ``min``/``max`` are inclusive.
    """

    name: str
    field: str
    default: float
    min: float
    max: float
    unit: str
    description: str
    is_int: bool = False

    def describe_range(self) -> str:
        unit = f" {self.unit}" if self.unit else ""
        kind = "integer " if self.is_int else ""
        return f"{kind}in [{self.min:g}, {self.max:g}]{unit}"


def validate_value(spec: ParamSpec, value: Any) -> float | int:
    """Check one value against its spec; return it as ``int`` (for ``is_int``) or ``float``.

    Raises:
        ParamError: if the value is not a real number (bools are refused too), is NaN or
            infinite, lies outside ``[min, max]``, or is not integral for an integer parameter.
    """
    # real numbers only (numpy scalars register as numbers.Real); no bools, no strings
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ParamError(
            f"{spec.name}: {value!r} is not a number; must be {spec.describe_range()}"
        )
    x = float(value)
    if not math.isfinite(x):
        raise ParamError(f"{spec.name}: {x} is not finite; must be {spec.describe_range()}")
    if x < spec.min or x > spec.max:
        raise ParamError(f"{spec.name} = {x:g} is out of range; must be {spec.describe_range()}")
    if spec.is_int:
        if x != math.floor(x):
            raise ParamError(
                f"{spec.name} = {x:g} is not an integer; must be {spec.describe_range()}"
            )
        return int(x)
    return x


def spec_by_name(specs: tuple[ParamSpec, ...], name: str) -> ParamSpec:
    """The spec called ``name`` (exact MAVLink name, case-insensitive).

    Raises:
        ParamError: if no such parameter exists.
    """
    key = name.strip().upper()
    for s in specs:
        if s.name == key:
            return s
    raise ParamError(f"unknown parameter {name!r}")


def check_table_specs(cls: type, specs: tuple[ParamSpec, ...]) -> None:
    """Check that ``specs`` describes dataclass ``cls`` exactly: one spec per field, unique
    names <= 16 upper-case characters, defaults inside their ranges and equal to the field
    defaults. Call once at import time of the module declaring a table.

    Raises:
        ValueError: describing the first inconsistency (a programming error, not user input).
    """
    fields = {f.name: f for f in dataclasses.fields(cls)}
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise ValueError(f"duplicate parameter names in {cls.__name__}")
    covered = [s.field for s in specs]
    if sorted(covered) != sorted(fields):
        raise ValueError(f"specs of {cls.__name__} do not match its fields one to one")
    for s in specs:
        if len(s.name) > 16 or s.name != s.name.upper() or not s.name:
            raise ValueError(f"bad MAVLink parameter name {s.name!r}")
        if not s.min <= s.default <= s.max:
            raise ValueError(f"default of {s.name} outside its range")
        f = fields[s.field]
        if f.default is not dataclasses.MISSING and f.default != s.default:
            raise ValueError(f"default of {s.name} differs from field {cls.__name__}.{s.field}")


def validate_table(obj: Any, specs: tuple[ParamSpec, ...]) -> None:
    """Validate every field of frozen dataclass instance ``obj`` against ``specs``.

    Raises:
        ParamError: naming the first bad parameter and its range.
    """
    for s in specs:
        validate_value(s, getattr(obj, s.field))


def table_values(obj: Any, specs: tuple[ParamSpec, ...]) -> dict[str, float]:
    """The table as ``{MAVLink name: value}`` in spec order."""
    return {s.name: getattr(obj, s.field) for s in specs}


def table_with(obj: T, specs: tuple[ParamSpec, ...], name: str, value: Any) -> T:
    """A copy of ``obj`` with parameter ``name`` set to ``value`` (validated).

    Raises:
        ParamError: unknown name, non-finite, out of range, non-integral for an integer
            parameter, or a cross-parameter check of the table fails.
    """
    s = spec_by_name(specs, name)
    v = validate_value(s, value)
    return _replace(obj, {s.field: v})


def table_from_mapping(
    cls: Callable[..., T], specs: tuple[ParamSpec, ...], values: Mapping[str, Any], base: T | None
) -> T:
    """Build a table from ``{MAVLink name: value}`` over ``base`` (or the defaults).

    Raises:
        ParamError: on the first bad name or value (all names are checked before any value).
    """
    updates: dict[str, float | int] = {}
    resolved = [(spec_by_name(specs, str(k)), v) for k, v in values.items()]
    for s, v in resolved:
        updates[s.field] = validate_value(s, v)
    if base is None:
        base = cls(**{s.field: (int(s.default) if s.is_int else s.default) for s in specs})
    return _replace(base, updates)


def load_table_toml(
    path: str | PathLike[str],
    cls: Callable[..., T],
    specs: tuple[ParamSpec, ...],
    base: T | None = None,
) -> T:
    """Load a TOML file whose top-level keys are MAVLink parameter names.

    Raises:
        ParamError: if the file is missing or unreadable, is not valid TOML, holds a non-number
            (a table, a string, ...), an unknown name, or a bad value. The message names the
            file and the parameter.
    """
    data = read_toml(path, ParamError, "parameter file")
    try:
        return table_from_mapping(cls, specs, data, base)
    except ParamError as e:
        raise ParamError(f"{path}: {e}") from None


def _replace(obj: T, updates: Mapping[str, Any]) -> T:
    try:
        return dataclasses.replace(obj, **updates)  # type: ignore[type-var]
    except ParamError:
        raise
    except (TypeError, ValueError) as e:  # pragma: no cover - cross checks raise ParamError
        raise ParamError(str(e)) from None


# --------------------------------------------------------------------------------------------
# The attitude-law / mixer table


@dataclass(frozen=True)
class AttitudeParams:
    """Gains, limits and airframe estimates of the attitude law and the mixer.

    Defaults are the Iris-class quad-X (PX4 SITL Iris). Body frame FRD; rotor positions in m
    in PX4 motor order (1 front-right CCW, 2 rear-left CCW, 3 front-left CW, 4 rear-right CW).
    Motor model: ``thrust = k_f * omega^2``, ``omega = omega_idle + (omega_max - omega_idle)*u``
    for the normalized command ``u`` in [0, 1]; reaction torque ``k_m * thrust`` (``k_m`` is the
    moment constant ``k_m/k_f`` in m), ``+z`` for CCW rotors.

    Raises (on construction):
        ParamError: if any field is outside its spec, or ``omega_idle >= omega_max``, or the
            rotor geometry cannot produce independent roll, pitch and yaw torques.
    """

    # airframe estimates
    mass_kg: float = 1.5
    ixx: float = 0.029125
    iyy: float = 0.029125
    izz: float = 0.055225
    rotor1_x: float = 0.13
    rotor1_y: float = 0.22
    rotor2_x: float = -0.13
    rotor2_y: float = -0.20
    rotor3_x: float = 0.13
    rotor3_y: float = -0.22
    rotor4_x: float = -0.13
    rotor4_y: float = 0.20
    k_f: float = 5.84e-6
    k_m: float = 0.06
    omega_idle: float = 100.0
    omega_max: float = 1100.0
    motor_tau_up: float = 0.0125
    motor_tau_down: float = 0.025
    # law: limits and gains
    rate_max_dps: float = 220.0
    accel_margin: float = 0.85
    yaw_margin: float = 0.92
    accel_adapt_min: float = 0.5
    lag_comp: float = 1.0
    phi_pred: float = 0.55
    rate_entry: float = 1.0
    gyro_margin: float = 0.25
    angle_gain: float = 70.0
    rate_gain: float = 250.0
    rate_int_gain: float = 2000.0
    int_limit: float = 0.5
    int_zone_deg: float = 15.0
    # mixer
    mixer_sat_mode: int = 0
    controller: int = 0
    # PX4 v1.16.1 attitude and rate control (ATT_CONTROLLER = 1, fc/control/px4/): PX4 defaults
    px4_roll_p: float = 6.5
    px4_pitch_p: float = 6.5
    px4_yaw_p: float = 2.8
    px4_yaw_weight: float = 0.4
    px4_rollrate_max_dps: float = 220.0
    px4_pitchrate_max_dps: float = 220.0
    px4_yawrate_max_dps: float = 200.0
    px4_rollrate_p: float = 0.15
    px4_rollrate_i: float = 0.2
    px4_rollrate_d: float = 0.003
    px4_pitchrate_p: float = 0.15
    px4_pitchrate_i: float = 0.2
    px4_pitchrate_d: float = 0.003
    px4_yawrate_p: float = 0.2
    px4_yawrate_i: float = 0.1
    px4_yawrate_d: float = 0.0
    px4_rr_int_lim: float = 0.3
    px4_pr_int_lim: float = 0.3
    px4_yr_int_lim: float = 0.3
    px4_dgyro_cutoff_hz: float = 30.0
    # PX4 v1.16.1 chain beyond the cascade (issue 14: gyro pipeline, rate K/FF, yaw torque low
    # pass, control allocation); PX4's names and defaults, fc/control/px4/
    px4_rollrate_k: float = 1.0
    px4_pitchrate_k: float = 1.0
    px4_yawrate_k: float = 1.0
    px4_rollrate_ff: float = 0.0
    px4_pitchrate_ff: float = 0.0
    px4_yawrate_ff: float = 0.0
    px4_yaw_tq_cutoff_hz: float = 2.0
    px4_gyro_cutoff_hz: float = 40.0
    px4_gyro_nf0_frq_hz: float = 0.0
    px4_gyro_nf0_bw_hz: float = 20.0
    px4_gyro_nf1_frq_hz: float = 0.0
    px4_gyro_nf1_bw_hz: float = 20.0
    px4_mc_airmode: int = 0
    px4_thr_mdl_fac: float = 0.0
    px4_ca_rotor0_ct: float = 6.5
    px4_ca_rotor1_ct: float = 6.5
    px4_ca_rotor2_ct: float = 6.5
    px4_ca_rotor3_ct: float = 6.5
    # PX4's module order in one cycle (docs/CONTROL.md "PX4 v1.16.1's firmware"): 1 = the rate
    # loop uses the previous cycle's rate setpoint, as mc_rate_control (on the gyro sample)
    # runs before mc_att_control (on EKF2's attitude of the same sample); 0 = one cycle
    px4_module_order: int = 0

    def __post_init__(self) -> None:
        validate_table(self, ATTITUDE_PARAMS)
        if self.omega_idle >= self.omega_max:
            raise ParamError(
                f"MOT_W_IDLE ({self.omega_idle:g} rad/s) must be below "
                f"MOT_W_MAX ({self.omega_max:g} rad/s)"
            )
        if abs(_allocation_det(self)) < 1e-9:
            raise ParamError(
                "VEH_R*_X/VEH_R*_Y, MOT_K_M: rotor geometry gives no independent "
                "roll/pitch/yaw authority"
            )

    @property
    def rotor_positions(self) -> tuple[tuple[float, float], ...]:
        """``((x1, y1), .., (x4, y4))`` in m, FRD, PX4 motor order."""
        return (
            (self.rotor1_x, self.rotor1_y),
            (self.rotor2_x, self.rotor2_y),
            (self.rotor3_x, self.rotor3_y),
            (self.rotor4_x, self.rotor4_y),
        )

    @property
    def rate_max(self) -> float:
        """Body-rate limit in rad/s."""
        return math.radians(self.rate_max_dps)


# Rotation sense of each rotor in PX4 quad-X order: +1 CCW seen from above (+z reaction torque).
ROTOR_SPIN: tuple[int, int, int, int] = (1, 1, -1, -1)


def _allocation_det(p: AttitudeParams) -> float:
    rows = [
        [1.0, 1.0, 1.0, 1.0],
        [-y for _, y in p.rotor_positions],
        [x for x, _ in p.rotor_positions],
        [s * p.k_m for s in ROTOR_SPIN],
    ]
    # 4x4 determinant by Laplace on the first row (runs once per table)
    def det3(m: list[list[float]]) -> float:
        return (
            m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
        )

    total = 0.0
    for j in range(4):
        minor = [[rows[i][k] for k in range(4) if k != j] for i in range(1, 4)]
        total += (-1) ** j * rows[0][j] * det3(minor)
    return total


def _spec(
    name: str, field: str, lo: float, hi: float, unit: str, desc: str, is_int: bool = False
) -> ParamSpec:
    default = AttitudeParams.__dataclass_fields__[field].default
    return ParamSpec(name, field, float(default), lo, hi, unit, desc, is_int)  # type: ignore[arg-type]


ATTITUDE_PARAMS: tuple[ParamSpec, ...] = (
    _spec("VEH_MASS", "mass_kg", 0.05, 50.0, "kg", "Vehicle mass estimate"),
    _spec("VEH_IXX", "ixx", 1e-5, 10.0, "kg*m^2", "Inertia about body x (roll)"),
    _spec("VEH_IYY", "iyy", 1e-5, 10.0, "kg*m^2", "Inertia about body y (pitch)"),
    _spec("VEH_IZZ", "izz", 1e-5, 10.0, "kg*m^2", "Inertia about body z (yaw)"),
    _spec("VEH_R1_X", "rotor1_x", -2.0, 2.0, "m", "Rotor 1 (front-right, CCW) x, FRD"),
    _spec("VEH_R1_Y", "rotor1_y", -2.0, 2.0, "m", "Rotor 1 (front-right, CCW) y, FRD"),
    _spec("VEH_R2_X", "rotor2_x", -2.0, 2.0, "m", "Rotor 2 (rear-left, CCW) x, FRD"),
    _spec("VEH_R2_Y", "rotor2_y", -2.0, 2.0, "m", "Rotor 2 (rear-left, CCW) y, FRD"),
    _spec("VEH_R3_X", "rotor3_x", -2.0, 2.0, "m", "Rotor 3 (front-left, CW) x, FRD"),
    _spec("VEH_R3_Y", "rotor3_y", -2.0, 2.0, "m", "Rotor 3 (front-left, CW) y, FRD"),
    _spec("VEH_R4_X", "rotor4_x", -2.0, 2.0, "m", "Rotor 4 (rear-right, CW) x, FRD"),
    _spec("VEH_R4_Y", "rotor4_y", -2.0, 2.0, "m", "Rotor 4 (rear-right, CW) y, FRD"),
    _spec("MOT_K_F", "k_f", 1e-9, 1e-2, "N/(rad/s)^2", "Rotor thrust coefficient"),
    _spec("MOT_K_M", "k_m", 0.0, 1.0, "m", "Rotor moment constant k_m/k_f"),
    _spec("MOT_W_IDLE", "omega_idle", 0.0, 5000.0, "rad/s", "Rotor speed at command 0"),
    _spec("MOT_W_MAX", "omega_max", 1.0, 10000.0, "rad/s", "Rotor speed at command 1"),
    _spec("MOT_TAU_UP", "motor_tau_up", 0.0, 1.0, "s", "Rotor speed lag, spinning up"),
    _spec("MOT_TAU_DN", "motor_tau_down", 0.0, 1.0, "s", "Rotor speed lag, spinning down"),
    _spec("ATT_RATE_MAX", "rate_max_dps", 1.0, 3000.0, "deg/s", "Body-rate limit of the law"),
    _spec(
        "ATT_ACC_MARGIN", "accel_margin", 0.05, 1.0, "",
        "Fraction of the torque-limited angular acceleration the braking curve plans with",
    ),
    _spec(
        "ATT_YAW_MARGIN", "yaw_margin", 0.0, 1.0, "",
        "Braking-curve margin about body yaw: the curve plans with ATT_ACC_MARGIN + "
        "(ATT_YAW_MARGIN - ATT_ACC_MARGIN) * b_z^2 (b the body step axis); 0 = ATT_ACC_MARGIN",
    ),
    _spec(
        "ATT_ACC_ADAPT", "accel_adapt_min", 0.1, 1.0, "",
        "Lowest torque effectiveness the law may learn (measured/modelled acceleration); "
        "1 = no learning",
    ),
    _spec(
        "ATT_LAG_COMP", "lag_comp", 0.0, 2.0, "",
        "Rotor-lag compensation: fraction of the mean of MOT_TAU_UP/DN the law predicts over",
    ),
    _spec(
        "ATT_PHI_PRED", "phi_pred", 0.0, 3.0, "",
        "Angle prediction: the braking curve is evaluated this many lag horizons "
        "(ATT_LAG_COMP * mean rotor lag) ahead on the measured rate; 0 = off",
    ),
    _spec(
        "ATT_RATE_ENTRY", "rate_entry", 0.0, 20.0, "",
        "Entry to the rate limit: the predicted rate counts on reversing the rotor torque "
        "(T*a*ln(1+k*x)/k instead of T*alpha, x = alpha/a); 0 = off (passive fade)",
    ),
    _spec(
        "ATT_GYRO_MARGIN", "gyro_margin", 0.0, 1.0, "",
        "Gyroscopic rate cap: the along-track rate is capped where the gyroscopic torque "
        "s^2 (a x J a) about the step axis a takes this fraction of the torque available in "
        "its direction (inf for a principal axis); 0 = off",
    ),
    _spec("ATT_ANG_K", "angle_gain", 0.1, 100.0, "1/s", "Angle gain near the target"),
    _spec("ATT_RATE_K", "rate_gain", 0.1, 500.0, "1/s", "Body-rate loop gain"),
    _spec("ATT_RATE_I", "rate_int_gain", 0.0, 5000.0, "1/s^2", "Body-rate integral gain"),
    _spec("ATT_INT_LIM", "int_limit", 0.0, 10.0, "N*m", "Integral torque limit per axis"),
    _spec(
        "ATT_INT_ZONE", "int_zone_deg", 0.0, 180.0, "deg",
        "Integrate only while the remaining angle is below this",
    ),
    _spec(
        "MIX_SAT_MODE", "mixer_sat_mode", 0, 3, "",
        "Mixer saturation order: roll/pitch always first; bit0 = thrust may also rise, "
        "bit1 = give up thrust before yaw. 0 = PX4 default (yaw first, reduce thrust only)",
        True,
    ),
    _spec(
        "ATT_CONTROLLER", "controller", 0, 1, "",
        "Attitude law: 0 = SLERP law, 1 = PX4 v1.16.1 chain (MC_*, IMU_*, CA_* parameters)", True,
    ),
    # PX4 mc_att_control / mc_rate_control, same names and units as PX4 (rate PID outputs are
    # normalized torque: 1 = the mixer's full torque about that axis at hover collective)
    _spec("MC_ROLL_P", "px4_roll_p", 0.0, 12.0, "1/s", "PX4 cascade: roll angle P"),
    _spec("MC_PITCH_P", "px4_pitch_p", 0.0, 12.0, "1/s", "PX4 cascade: pitch angle P"),
    _spec("MC_YAW_P", "px4_yaw_p", 0.0, 5.0, "1/s", "PX4 cascade: yaw angle P"),
    _spec("MC_YAW_WEIGHT", "px4_yaw_weight", 0.0, 1.0, "", "PX4 cascade: yaw weight"),
    _spec("MC_ROLLRATE_MAX", "px4_rollrate_max_dps", 0.0, 1800.0, "deg/s",
          "PX4 cascade: roll rate limit"),
    _spec("MC_PITCHRATE_MAX", "px4_pitchrate_max_dps", 0.0, 1800.0, "deg/s",
          "PX4 cascade: pitch rate limit"),
    _spec("MC_YAWRATE_MAX", "px4_yawrate_max_dps", 0.0, 1800.0, "deg/s",
          "PX4 cascade: yaw rate limit"),
    _spec("MC_ROLLRATE_P", "px4_rollrate_p", 0.0, 1.0, "1/(rad/s)", "PX4 cascade: roll rate P"),
    _spec("MC_ROLLRATE_I", "px4_rollrate_i", 0.0, 10.0, "1/rad", "PX4 cascade: roll rate I"),
    _spec("MC_ROLLRATE_D", "px4_rollrate_d", 0.0, 0.1, "s/rad", "PX4 cascade: roll rate D"),
    _spec("MC_PITCHRATE_P", "px4_pitchrate_p", 0.0, 1.0, "1/(rad/s)",
          "PX4 cascade: pitch rate P"),
    _spec("MC_PITCHRATE_I", "px4_pitchrate_i", 0.0, 10.0, "1/rad", "PX4 cascade: pitch rate I"),
    _spec("MC_PITCHRATE_D", "px4_pitchrate_d", 0.0, 0.1, "s/rad", "PX4 cascade: pitch rate D"),
    _spec("MC_YAWRATE_P", "px4_yawrate_p", 0.0, 1.0, "1/(rad/s)", "PX4 cascade: yaw rate P"),
    _spec("MC_YAWRATE_I", "px4_yawrate_i", 0.0, 10.0, "1/rad", "PX4 cascade: yaw rate I"),
    _spec("MC_YAWRATE_D", "px4_yawrate_d", 0.0, 0.1, "s/rad", "PX4 cascade: yaw rate D"),
    _spec("MC_RR_INT_LIM", "px4_rr_int_lim", 0.0, 1.0, "",
          "PX4 cascade: roll rate integrator limit (normalized torque)"),
    _spec("MC_PR_INT_LIM", "px4_pr_int_lim", 0.0, 1.0, "",
          "PX4 cascade: pitch rate integrator limit (normalized torque)"),
    _spec("MC_YR_INT_LIM", "px4_yr_int_lim", 0.0, 1.0, "",
          "PX4 cascade: yaw rate integrator limit (normalized torque)"),
    _spec("IMU_DGYRO_CUTOFF", "px4_dgyro_cutoff_hz", 0.0, 1000.0, "Hz",
          "PX4 cascade: low-pass cutoff of the differentiated gyro (D term); 0 = none"),
    # PX4 v1.16.1 chain beyond the cascade (fc/control/px4/): PX4's names, defaults and ranges
    _spec("MC_ROLLRATE_K", "px4_rollrate_k", 0.01, 5.0, "", "PX4: roll rate controller gain K"),
    _spec("MC_PITCHRATE_K", "px4_pitchrate_k", 0.01, 5.0, "",
          "PX4: pitch rate controller gain K"),
    _spec("MC_YAWRATE_K", "px4_yawrate_k", 0.01, 5.0, "", "PX4: yaw rate controller gain K"),
    _spec("MC_ROLLRATE_FF", "px4_rollrate_ff", 0.0, 10.0, "", "PX4: roll rate feed-forward"),
    _spec("MC_PITCHRATE_FF", "px4_pitchrate_ff", 0.0, 10.0, "", "PX4: pitch rate feed-forward"),
    _spec("MC_YAWRATE_FF", "px4_yawrate_ff", 0.0, 10.0, "", "PX4: yaw rate feed-forward"),
    _spec("MC_YAW_TQ_CUTOFF", "px4_yaw_tq_cutoff_hz", 0.0, 10.0, "Hz",
          "PX4: low pass on the yaw torque setpoint; 0 = none"),
    _spec("IMU_GYRO_CUTOFF", "px4_gyro_cutoff_hz", 0.0, 1000.0, "Hz",
          "PX4: gyro low pass (2nd order) feeding P, I and D; 0 = none"),
    _spec("IMU_GYRO_NF0_FRQ", "px4_gyro_nf0_frq_hz", 0.0, 1000.0, "Hz",
          "PX4: gyro notch 0 frequency; 0 = off"),
    _spec("IMU_GYRO_NF0_BW", "px4_gyro_nf0_bw_hz", 0.0, 100.0, "Hz",
          "PX4: gyro notch 0 bandwidth"),
    _spec("IMU_GYRO_NF1_FRQ", "px4_gyro_nf1_frq_hz", 0.0, 1000.0, "Hz",
          "PX4: gyro notch 1 frequency; 0 = off"),
    _spec("IMU_GYRO_NF1_BW", "px4_gyro_nf1_bw_hz", 0.0, 100.0, "Hz",
          "PX4: gyro notch 1 bandwidth"),
    _spec("MC_AIRMODE", "px4_mc_airmode", 0, 2, "",
          "PX4 allocator: 0 = off, 1 = roll/pitch, 2 = roll/pitch/yaw", True),
    _spec("THR_MDL_FAC", "px4_thr_mdl_fac", 0.0, 1.0, "",
          "PX4: thrust model factor at the motor output; 0 = command as allocated"),
    _spec("CA_ROTOR0_CT", "px4_ca_rotor0_ct", 0.0, 100.0, "", "PX4: rotor 1 thrust coefficient"),
    _spec("CA_ROTOR1_CT", "px4_ca_rotor1_ct", 0.0, 100.0, "", "PX4: rotor 2 thrust coefficient"),
    _spec("CA_ROTOR2_CT", "px4_ca_rotor2_ct", 0.0, 100.0, "", "PX4: rotor 3 thrust coefficient"),
    _spec("CA_ROTOR3_CT", "px4_ca_rotor3_ct", 0.0, 100.0, "", "PX4: rotor 4 thrust coefficient"),
    _spec("ATT_PX4_ORDER", "px4_module_order", 0, 1, "",
          "PX4 chain: 1 = PX4's module order (rate loop on the previous cycle's rate "
          "setpoint); 0 = attitude and rate in one cycle", True),
)

check_table_specs(AttitudeParams, ATTITUDE_PARAMS)


def default_params() -> AttitudeParams:
    """The Iris-class defaults."""
    return AttitudeParams()


def param_values(p: AttitudeParams) -> dict[str, float]:
    """``{MAVLink name: value}`` of every attitude parameter, in table order."""
    return table_values(p, ATTITUDE_PARAMS)


def with_param(p: AttitudeParams, name: str, value: float) -> AttitudeParams:
    """A copy of ``p`` with one parameter changed. Raises :class:`ParamError`."""
    return table_with(p, ATTITUDE_PARAMS, name, value)


def params_from_mapping(
    values: Mapping[str, float], base: AttitudeParams | None = None
) -> AttitudeParams:
    """``base`` (default: the defaults) with the given ``{MAVLink name: value}`` applied.

    Raises:
        ParamError: on an unknown name or a bad value.
    """
    return table_from_mapping(AttitudeParams, ATTITUDE_PARAMS, values, base)


def load_params_toml(
    path: str | PathLike[str], base: AttitudeParams | None = None
) -> AttitudeParams:
    """Load ``NAME = value`` pairs from a TOML file over ``base`` (or the defaults).

    Raises:
        ParamError: missing file, bad TOML, unknown name or bad value (message names them).
    """
    return load_table_toml(path, AttitudeParams, ATTITUDE_PARAMS, base)


def max_total_thrust(p: AttitudeParams) -> float:
    """Total thrust with every rotor at ``omega_max``, N."""
    return 4.0 * p.k_f * p.omega_max * p.omega_max


def hover_thrust_fraction(p: AttitudeParams) -> float:
    """Collective that hovers the vehicle, as a fraction of max total thrust: ``m g / T_max``."""
    return p.mass_kg * GRAVITY / max_total_thrust(p)
