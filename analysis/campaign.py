"""Monte Carlo campaigns of attitude steps: the spec (TOML), the runs it describes, and one
chunk of them flown at once (pure computation; the engines that spread chunks over processes
or machines are in ``tools/campaign.py``, the report in :mod:`analysis.campaign_report`).

A campaign flies ``runs`` airframes sampled around a base vehicle, each through one attitude
step on the test stand (centre of mass pinned, free rotation, as :mod:`analysis.stepsim`), with
the law and the mixer of every vehicle stepped together (:mod:`fc.control.vector`) and the
physics of all of them in :func:`sitl.batch.step_batch`. Every run flies every grid point of
``[params]`` (the same airframe, step and noise: paired comparisons). The spec format, with
every key, is in docs/CAMPAIGNS.md; ``scenarios/campaigns/iris.toml`` is an example.

Determinism: run ``i``'s values come from ``numpy.random.SeedSequence(seed, spawn_key=(i,))``
alone (the sampled fields in alphabetical order of their names, then the step axis, then the
angle) and its sensor noise from ``spawn_key=(i, 1)``; the physics is built with
``share=False`` and stepped on a named kernel, and the law is elementwise, so a run's row is
the same bits whatever chunk it flies in, on whatever engine or worker count.

Units: SI inside; the spec and the table use the units their names carry (``_deg``, ``_dps``,
``_nm``, ``_m``, ``_s``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from analysis.steps import SETTLE_BAND_DEG
from fc.control.vector import VectorMixer, VectorSlerp
from fc.params.table import AttitudeParams, ParamError, hover_thrust_fraction
from protocol.tomlfile import read_toml
from sitl.batch import BatchState, BatchVehicles, StandStepper, step_batch
from sitl.dynamics import initial_state
from sitl.vehicle import Vehicle, VehicleError, load_vehicle

__all__ = [
    "METRICS",
    "CampaignSpec",
    "Dist",
    "SpecError",
    "fly_chunk",
    "load_spec",
    "parse_spec",
    "run_values",
]

F64 = NDArray[np.float64]


class SpecError(ValueError):
    """A campaign spec is unreadable or invalid; the message names the key."""


# ------------------------------------------------------------------------------- the spec


@dataclass(frozen=True)
class Dist:
    """A sampled value: ``uniform(low, high)``, ``normal(mean, std)`` or ``loguniform(low,
    high)`` (uniform in the logarithm; ``0 < low``), or a fixed ``value`` (``kind="fixed"``)."""

    kind: str
    a: float
    b: float = 0.0

    def draw(self, rng: np.random.Generator) -> float:
        """One value: ``low + (high - low) u``, ``mean + std z`` or ``exp(log low + (log high -
        log low) u)`` with ``u = rng.random()``, ``z = rng.standard_normal()``."""
        if self.kind == "fixed":
            return self.a
        if self.kind == "uniform":
            return self.a + (self.b - self.a) * rng.random()
        if self.kind == "normal":
            return self.a + self.b * rng.standard_normal()
        la, lb = math.log(self.a), math.log(self.b)
        return math.exp(la + (lb - la) * rng.random())

    @property
    def sampled(self) -> bool:
        return self.kind != "fixed"

    def support(self) -> tuple[float, float]:
        """Smallest and largest value it can take (a normal's: +-6 std, for range checks)."""
        if self.kind == "fixed":
            return self.a, self.a
        if self.kind == "normal":
            return self.a - 6.0 * self.b, self.a + 6.0 * self.b
        return self.a, self.b


# name: (lowest allowed, highest allowed, what it is). Limits are what the model can fly,
# not what is plausible: a value outside is refused before anything runs.
VEHICLE_FIELDS: dict[str, tuple[float, float, str]] = {
    "mass_scale": (0.2, 5.0, "true mass over the base vehicle's (the collective follows it)"),
    "inertia_scale": (0.1, 10.0, "all three principal inertias, times"),
    "inertia_scale_x": (0.1, 10.0, "roll inertia, times (on top of inertia_scale)"),
    "inertia_scale_y": (0.1, 10.0, "pitch inertia, times"),
    "inertia_scale_z": (0.1, 10.0, "yaw inertia, times"),
    "kf_scale": (0.2, 5.0, "rotor thrust coefficient, times"),
    "km_scale": (0.0, 10.0, "rotor drag-torque coefficient, times"),
    "tau_scale": (0.05, 20.0, "rotor lag (up and down), times"),
    "tau_up_scale": (0.05, 20.0, "rotor lag speeding up, times (on top of tau_scale)"),
    "tau_down_scale": (0.05, 20.0, "rotor lag slowing down, times"),
    "com_offset_x_m": (-0.2, 0.2, "centre of mass ahead of the rotor centre, m (body x)"),
    "com_offset_y_m": (-0.2, 0.2, "centre of mass right of the rotor centre, m (body y)"),
    "weak_motor_scale": (0.05, 1.0, "the weak motor reaches this fraction of its speed span"),
}
DISTURBANCE_FIELDS: dict[str, tuple[float, float, str]] = {
    "torque_x_nm": (-10.0, 10.0, "constant body torque, N m (FRD x)"),
    "torque_y_nm": (-10.0, 10.0, "constant body torque, N m (FRD y)"),
    "torque_z_nm": (-10.0, 10.0, "constant body torque, N m (FRD z)"),
    "gyro_noise_std_dps": (0.0, 100.0, "white gyro noise per control sample, deg/s"),
    "gyro_bias_x_dps": (-100.0, 100.0, "gyro bias, deg/s (FRD x)"),
    "gyro_bias_y_dps": (-100.0, 100.0, "gyro bias, deg/s (FRD y)"),
    "gyro_bias_z_dps": (-100.0, 100.0, "gyro bias, deg/s (FRD z)"),
}
STEP_FIELDS: dict[str, tuple[float, float, str]] = {
    "angle_deg": (0.0, 180.0, "step angle, deg (shortest path)"),
}
CONTROLLERS = ("slerp", "px4")
AXES = {"roll": (1.0, 0.0, 0.0), "pitch": (0.0, 1.0, 0.0), "yaw": (0.0, 0.0, 1.0)}
_CAMPAIGN_KEYS = {"runs", "seed", "duration_s", "controller", "dt_ctrl_s", "dt_phys_s",
                  "kernel", "chunk_runs", "pass_settling_s", "name"}
_TABLES = {"campaign", "vehicle", "step", "params", "disturbance"}
MAX_RUNS = 100_000_000


@dataclass(frozen=True)
class CampaignSpec:
    """A parsed, validated campaign (see the module docstring and docs/CAMPAIGNS.md).

    ``vehicle``/``disturbance``/``step``: ``{name: Dist}`` (fixed values included);
    ``axis``: ``"random"`` or a unit vector; ``grid``: the ``[params]`` points, each a
    ``{MAVLink name: value}``; ``grid_keys`` the names that vary (columns of the table).
    """

    name: str
    runs: int
    seed: int
    duration_s: float
    controller: str
    dt_ctrl_s: float
    dt_phys_s: float
    kernel: str
    chunk_runs: int
    pass_settling_s: float
    base: str
    base_vehicle: Vehicle
    vehicle: Mapping[str, Dist]
    disturbance: Mapping[str, Dist]
    weak_motor: int | str
    axis: str | tuple[float, float, float]
    step: Mapping[str, Dist]
    grid: tuple[Mapping[str, float], ...]
    grid_keys: tuple[str, ...]
    raw: Mapping[str, Any]

    @property
    def sampled_fields(self) -> tuple[str, ...]:
        """Names of every value drawn per run (vehicle, disturbance, step), in draw order."""
        d = {**self.vehicle, **self.disturbance, **self.step}
        return tuple(sorted(k for k, v in d.items() if v.sampled))

    @property
    def points(self) -> int:
        return len(self.grid)

    def digest(self) -> str:
        """A hash of what the results depend on (to refuse resuming another campaign)."""
        text = json.dumps(self.raw, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def _num(x: Any, key: str) -> float:
    if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
        raise SpecError(f"{key}: must be a finite number, got {x!r}")
    return float(x)


def _dist(x: Any, key: str, lo: float, hi: float) -> Dist:
    """A value or ``{dist = ..., ...}`` checked against the field's range ``[lo, hi]``."""
    if isinstance(x, dict):
        kind = x.get("dist")
        shapes = {"uniform": ("low", "high"), "loguniform": ("low", "high"),
                  "normal": ("mean", "std")}
        if kind not in shapes:
            raise SpecError(
                f"{key}.dist: must be one of {', '.join(sorted(shapes))}, got {kind!r}"
            )
        need = shapes[kind]
        extra = set(x) - {"dist", *need}
        if extra:
            raise SpecError(f"{key}: unknown key(s) {sorted(extra)} for dist = {kind!r} "
                            f"(it takes {need[0]} and {need[1]})")
        for n in need:
            if n not in x:
                raise SpecError(f"{key}.{n}: missing (dist = {kind!r} takes {' and '.join(need)})")
        a, b = _num(x[need[0]], f"{key}.{need[0]}"), _num(x[need[1]], f"{key}.{need[1]}")
        if kind == "normal":
            if b < 0.0:
                raise SpecError(f"{key}.std: must be >= 0, got {b}")
        elif not a <= b:
            raise SpecError(f"{key}: low ({a}) must not exceed high ({b})")
        if kind == "loguniform" and a <= 0.0:
            raise SpecError(f"{key}.low: loguniform needs low > 0, got {a}")
        d = Dist(kind, a, b)
    else:
        d = Dist("fixed", _num(x, key))
    s_lo, s_hi = d.support()
    if s_lo < lo or s_hi > hi:
        what = "value" if d.kind == "fixed" else f"{d.kind} range [{s_lo:g}, {s_hi:g}]"
        raise SpecError(f"{key}: {what} outside what the model can fly, [{lo:g}, {hi:g}]")
    return d


def _fields(
    table: Mapping[str, Any], allowed: Mapping[str, tuple[float, float, str]], where: str,
    skip: set[str],
) -> dict[str, Dist]:
    out = {}
    for k, v in table.items():
        if k in skip:
            continue
        if k not in allowed:
            raise SpecError(
                f"[{where}] {k}: unknown key (known: {', '.join(sorted(set(allowed) | skip))})"
            )
        lo, hi, _ = allowed[k]
        out[k] = _dist(v, f"[{where}] {k}", lo, hi)
    return out


def parse_spec(data: Mapping[str, Any], source: str = "<spec>") -> CampaignSpec:
    """Validate a parsed TOML campaign.

    Raises:
        SpecError: on an unknown table or key, a bad distribution or an impossible value; the
            message names ``source`` and the key.
    """
    try:
        return _parse(data)
    except SpecError as e:
        raise SpecError(f"{source}: {e}") from None


def _parse(data: Mapping[str, Any]) -> CampaignSpec:
    for t in data:
        if t not in _TABLES:
            raise SpecError(f"[{t}]: unknown table (known: {', '.join(sorted(_TABLES))})")
        if not isinstance(data[t], dict):
            raise SpecError(f"{t}: must be a table ([{t}])")
    c = data.get("campaign")
    if c is None:
        raise SpecError("[campaign]: missing")
    for k in c:
        if k not in _CAMPAIGN_KEYS:
            raise SpecError(
                f"[campaign] {k}: unknown key (known: {', '.join(sorted(_CAMPAIGN_KEYS))})"
            )
    for k in ("runs", "seed", "duration_s"):
        if k not in c:
            raise SpecError(f"[campaign] {k}: missing")
    runs, seed = c["runs"], c["seed"]
    if isinstance(runs, bool) or not isinstance(runs, int) or not 1 <= runs <= MAX_RUNS:
        raise SpecError(f"[campaign] runs: must be an integer in [1, {MAX_RUNS}], got {runs!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise SpecError(f"[campaign] seed: must be an integer >= 0, got {seed!r}")
    duration = _num(c["duration_s"], "[campaign] duration_s")
    dt_ctrl = _num(c.get("dt_ctrl_s", 0.002), "[campaign] dt_ctrl_s")
    dt_phys = _num(c.get("dt_phys_s", 0.001), "[campaign] dt_phys_s")
    if not 0.0001 <= dt_ctrl <= 0.05:
        raise SpecError(f"[campaign] dt_ctrl_s: must be in [0.0001, 0.05] s, got {dt_ctrl}")
    n_sub = round(dt_ctrl / dt_phys) if dt_phys > 0 else 0
    if not (dt_phys > 0 and n_sub >= 1 and abs(n_sub * dt_phys - dt_ctrl) < 1e-12):
        raise SpecError(
            f"[campaign] dt_phys_s: must divide dt_ctrl_s ({dt_ctrl}) a whole number of times, "
            f"got {dt_phys}"
        )
    if not 2 * dt_ctrl <= duration <= 120.0:
        raise SpecError(f"[campaign] duration_s: must be in [{2 * dt_ctrl}, 120] s, got {duration}")
    controller = c.get("controller", "slerp")
    if controller not in CONTROLLERS:
        raise SpecError(
            f"[campaign] controller: must be one of {', '.join(CONTROLLERS)}, got {controller!r}"
        )
    kernel = c.get("kernel", "auto")
    if kernel not in ("auto", "numpy", "compiled"):
        raise SpecError(f"[campaign] kernel: must be 'auto', 'numpy' or 'compiled', got {kernel!r}")
    chunk = c.get("chunk_runs", 0)
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 0:
        raise SpecError(
            f"[campaign] chunk_runs: must be an integer >= 0 (0: automatic), got {chunk!r}"
        )
    pass_s = _num(c.get("pass_settling_s", duration), "[campaign] pass_settling_s")
    if pass_s <= 0.0:
        raise SpecError(f"[campaign] pass_settling_s: must be > 0, got {pass_s}")
    name = c.get("name", "campaign")
    if not isinstance(name, str):
        raise SpecError(f"[campaign] name: must be a string, got {name!r}")

    v = data.get("vehicle", {})
    base = v.get("base", "iris")
    if not isinstance(base, str):
        raise SpecError(f"[vehicle] base: must be a vehicle name or file, got {base!r}")
    try:
        base_vehicle = load_vehicle(base)
    except VehicleError as e:
        raise SpecError(f"[vehicle] base: {e}") from None
    weak = v.get("weak_motor", 0)
    if weak != "random" and (isinstance(weak, bool) or weak not in (0, 1, 2, 3, 4)):
        raise SpecError(f"[vehicle] weak_motor: must be 1..4, 'random' or 0 (none), got {weak!r}")
    vehicle = _fields(v, VEHICLE_FIELDS, "vehicle", {"base", "weak_motor"})
    if weak == 0 and "weak_motor_scale" in vehicle:
        raise SpecError("[vehicle] weak_motor_scale: given without weak_motor (1..4 or 'random')")
    disturbance = _fields(data.get("disturbance", {}), DISTURBANCE_FIELDS, "disturbance", set())

    s = data.get("step", {})
    axis_raw = s.get("axis", "random")
    axis: str | tuple[float, float, float]
    if axis_raw == "random":
        axis = "random"
    elif isinstance(axis_raw, str) and axis_raw in AXES:
        axis = AXES[axis_raw]
    elif isinstance(axis_raw, list) and len(axis_raw) == 3:
        a = [_num(x, "[step] axis") for x in axis_raw]
        nrm = math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
        if nrm < 1e-9:
            raise SpecError("[step] axis: must not be the zero vector")
        axis = (a[0] / nrm, a[1] / nrm, a[2] / nrm)
    else:
        raise SpecError(
            f"[step] axis: must be 'random', 'roll', 'pitch', 'yaw' or [x, y, z], got {axis_raw!r}"
        )
    if "angle_deg" not in s:
        raise SpecError("[step] angle_deg: missing")
    step = _fields(s, STEP_FIELDS, "step", {"axis"})

    p = data.get("params", {})
    lists = {}
    fixed: dict[str, float] = {}
    for k, val in p.items():
        if isinstance(val, list):
            if not val:
                raise SpecError(f"[params] {k}: an empty list (a grid needs at least one value)")
            lists[k] = [_num(x, f"[params] {k}") for x in val]
        else:
            fixed[k] = _num(val, f"[params] {k}")
    if "ATT_CONTROLLER" in p:
        raise SpecError("[params] ATT_CONTROLLER: set [campaign] controller instead")
    grid: list[dict[str, float]] = [dict(fixed)]
    for k, vals in lists.items():
        grid = [{**g, k: x} for g in grid for x in vals]
    if len(grid) > 10_000:
        raise SpecError(f"[params]: the grid has {len(grid)} points (at most 10000)")
    for g in grid:  # each point must make a valid parameter table
        try:
            _fc_params(base_vehicle, _with_controller(g, controller))
        except ParamError as e:
            raise SpecError(f"[params] {e}") from None
    return CampaignSpec(
        name=name, runs=runs, seed=seed, duration_s=duration, controller=controller,
        dt_ctrl_s=dt_ctrl, dt_phys_s=dt_phys, kernel=kernel, chunk_runs=chunk,
        pass_settling_s=pass_s, base=base, base_vehicle=base_vehicle, vehicle=vehicle,
        disturbance=disturbance, weak_motor=weak, axis=axis, step=step, grid=tuple(grid),
        grid_keys=tuple(lists), raw=json.loads(json.dumps(dict(data), default=str)),
    )


def load_spec(path: str | Path) -> CampaignSpec:
    """Read and validate a campaign TOML file.

    Raises:
        SpecError: unreadable file, bad TOML, or an invalid spec (naming the file and the key).
    """
    p = Path(path)
    data = read_toml(p, SpecError, "campaign spec")
    return parse_spec(data, str(p))


def spec_from_json(raw: Mapping[str, Any]) -> CampaignSpec:
    """The spec again from its :attr:`CampaignSpec.raw` (what workers receive)."""
    return parse_spec(raw)


# ------------------------------------------------------------------------------- the runs


def _fc_params(base: Vehicle, overrides: Mapping[str, float]) -> AttitudeParams:
    """The flight controller's table: the *nominal* airframe's estimates, and the point's
    parameters (import here: analysis.stepsim is the one place that maps a vehicle to them)."""
    from analysis.stepsim import params_for_vehicle

    return params_for_vehicle(base, overrides=dict(overrides))


def _with_controller(point: Mapping[str, float], controller: str) -> dict[str, float]:
    """A grid point's FC parameters with ``ATT_CONTROLLER`` set by the spec's controller."""
    return {**point, "ATT_CONTROLLER": float(CONTROLLERS.index(controller))}


def run_values(spec: CampaignSpec, run: int) -> dict[str, float]:
    """Every value of run ``run`` (sampled and fixed), by spec name, plus ``axis_x/y/z`` and,
    with ``weak_motor = "random"``, ``weak_motor``: drawn from ``(seed, run)`` alone."""
    rng = np.random.default_rng(np.random.SeedSequence(spec.seed, spawn_key=(run,)))
    allf = {**spec.vehicle, **spec.disturbance, **spec.step}
    vals = {k: d.a for k, d in allf.items() if not d.sampled}
    for k in spec.sampled_fields:
        vals[k] = allf[k].draw(rng)
    if spec.axis == "random":  # isotropic: a normalized standard normal vector
        x, y, z = (float(c) for c in rng.standard_normal(3))
        n = math.sqrt(x * x + y * y + z * z)
        ax = (x / n, y / n, z / n)
    else:
        ax = spec.axis  # type: ignore[assignment]
    vals["axis_x"], vals["axis_y"], vals["axis_z"] = ax
    if spec.weak_motor == "random":
        vals["weak_motor"] = float(min(4, 1 + int(4.0 * rng.random())))
    elif spec.weak_motor:
        vals["weak_motor"] = float(spec.weak_motor)
    return vals


def _plant(base: Vehicle, v: Mapping[str, float]) -> Vehicle:
    """The true airframe of one run (see ``VEHICLE_FIELDS``)."""
    m = v.get("mass_scale", 1.0)
    s = v.get("inertia_scale", 1.0)
    sx = s * v.get("inertia_scale_x", 1.0)
    sy = s * v.get("inertia_scale_y", 1.0)
    sz = s * v.get("inertia_scale_z", 1.0)
    sc = (sx, sy, sz)
    J = tuple(tuple(base.inertia[i][j] * math.sqrt(sc[i] * sc[j]) for j in range(3))
              for i in range(3))
    ts = v.get("tau_scale", 1.0)
    ox, oy = v.get("com_offset_x_m", 0.0), v.get("com_offset_y_m", 0.0)
    kf = v.get("kf_scale", 1.0)
    # every scale was range-checked by the spec, so the plant is valid by construction: skip
    # the Vehicle validator (a tenth of a millisecond a run)
    return _replace_unchecked(
        base,
        mass=base.mass * m,
        inertia=J,  # type: ignore[arg-type]
        k_f=base.k_f * kf,
        k_m=base.k_m * kf * v.get("km_scale", 1.0),
        tau_up=base.tau_up * ts * v.get("tau_up_scale", 1.0),
        tau_down=base.tau_down * ts * v.get("tau_down_scale", 1.0),
        rotor_positions=tuple((p[0] - ox, p[1] - oy, p[2]) for p in base.rotor_positions),
    )


def _replace_unchecked(v: Vehicle, **fields: Any) -> Vehicle:
    out = object.__new__(Vehicle)
    for f in dataclasses.fields(Vehicle):
        object.__setattr__(out, f.name, fields.get(f.name, getattr(v, f.name)))
    return out


# ------------------------------------------------------------------------------- metrics


METRICS = ("settled", "settling_time_s", "overshoot_deg", "great_circle_deviation_deg",
           "peak_rate_dps", "final_error_deg")
"""The per-run metrics, as :func:`analysis.steps.step_metrics` defines them (``settled``: the
error ends inside the 2-degree band and stays; ``settling_time_s`` NaN when not settled)."""

_DEG = 180.0 / math.pi


class StepMetricsAccumulator:
    """The metrics of :func:`analysis.steps.step_metrics` (step from rest at ``t = 0``,
    samples at the control rate, the first included) computed sample by sample for N
    vehicles, without keeping the time series. Same definitions, elementwise arithmetic."""

    def __init__(self, q0: F64, goal: F64, dt: float, band_deg: float = SETTLE_BAND_DEG) -> None:
        """``q0`` ``(4, N)`` start attitudes, ``goal`` ``(4, N)`` targets, ``dt`` s."""
        self.dt = dt
        self.band = band_deg
        n = q0.shape[1]
        st = q0 / np.sqrt(q0[0] * q0[0] + q0[1] * q0[1] + q0[2] * q0[2] + q0[3] * q0[3])
        g = goal / np.sqrt(goal[0] ** 2 + goal[1] ** 2 + goal[2] ** 2 + goal[3] ** 2)
        sdot = g[0] * st[0] + g[1] * st[1] + g[2] * st[2] + g[3] * st[3]
        g = np.where(sdot < 0.0, -g, g)
        self.start, self.goal = st, g
        # d = goal * conj(start): the step axis (world) and angle
        sw, sx, sy, sz = st[0], -st[1], -st[2], -st[3]
        gw, gx, gy, gz = g
        dw = gw * sw - gx * sx - gy * sy - gz * sz
        dx = gw * sx + gx * sw + gy * sz - gz * sy
        dy = gw * sy - gx * sz + gy * sw + gz * sx
        dz = gw * sz + gx * sy - gy * sx + gz * sw
        s = np.sqrt(dx * dx + dy * dy + dz * dz)
        self.step_deg = np.degrees(2.0 * np.arctan2(s, np.abs(dw)))
        ok = s > 1e-12
        with np.errstate(divide="ignore", invalid="ignore"):
            ax = np.where(ok, dx / s, 1.0), np.where(ok, dy / s, 0.0), np.where(ok, dz / s, 0.0)
        sg = np.where(dw < 0.0, -1.0, 1.0)
        self.axis = (ax[0] * sg, ax[1] * sg, ax[2] * sg)
        # q_step = (0, axis) * start
        a0, a1, a2 = self.axis
        self.q_step = np.array([
            -a0 * st[1] - a1 * st[2] - a2 * st[3],
            a0 * st[0] + a1 * st[3] - a2 * st[2],
            -a0 * st[3] + a1 * st[0] + a2 * st[1],
            a0 * st[2] - a1 * st[1] + a2 * st[0],
        ])
        self.k = 0
        self.prev = st.copy()
        self.sign = np.ones(n)
        self.p_max = np.full(n, -np.inf)
        self.p_min = np.full(n, np.inf)
        self.off_max = np.zeros(n)
        self.peak = np.zeros(n)
        self.last_out = np.full(n, -1, dtype=np.int64)  # last sample outside the band
        self.e_out = np.zeros(n)  # the error there
        self.e_next = np.zeros(n)  # and at the sample after it
        self.err = np.zeros(n)
        self._kern: Any = None
        self._G = self._A = np.zeros((0, 0))

    def use_compiled(self) -> bool:
        """Sample on the compiled kernel from now on (numba; the same arithmetic per vehicle,
        with the C library's acos/atan2 for numpy's). Returns whether it is available."""
        from fc.control.vector_compiled import _A_ROWS, compiled_metrics

        kern = compiled_metrics()
        if kern is None:
            return False
        n = self.start.shape[1]
        G = np.empty((n, 15))
        G[:, 0:4] = self.start.T
        G[:, 4:8] = self.goal.T
        G[:, 8], G[:, 9], G[:, 10] = self.axis
        G[:, 11:15] = self.q_step.T
        A = np.zeros((n, _A_ROWS))
        A[:, 0] = 1.0
        A[:, 1:5] = self.start.T
        A[:, 5], A[:, 6] = -np.inf, np.inf
        A[:, 9] = -1.0
        self._kern, self._G, self._A = kern, G, A
        return True

    def sample(self, q: F64, w: F64) -> None:
        """Add the sample at ``t = k dt`` (``k`` counts calls): ``q`` ``(4, N)``, ``w``
        ``(3, N)`` rad/s (true state)."""
        if self._kern is not None:
            self._kern(np.ascontiguousarray(q), np.ascontiguousarray(w), self.k, self._G,
                       self._A, float(self.band), 0, self._G.shape[0])
            self.k += 1
            return
        p = self.prev
        flip = q[0] * p[0] + q[1] * p[1] + q[2] * p[2] + q[3] * p[3] < 0.0
        if self.k > 0:
            self.sign = np.where(flip, -self.sign, self.sign)
        self.prev = q
        qc = q * self.sign
        g = self.goal
        c = np.abs(qc[0] * g[0] + qc[1] * g[1] + qc[2] * g[2] + qc[3] * g[3])
        err = np.degrees(2.0 * np.arccos(np.clip(c, 0.0, 1.0)))
        st = self.start
        # rel = qc * conj(start); progress = 2 atan2(rel_v . axis, rel_w)
        sw, sx, sy, sz = st[0], -st[1], -st[2], -st[3]
        aw, ax, ay, az = qc
        rw = aw * sw - ax * sx - ay * sy - az * sz
        rx = aw * sx + ax * sw + ay * sz - az * sy
        ry = aw * sy - ax * sz + ay * sw + az * sx
        rz = aw * sz + ax * sy - ay * sx + az * sw
        a0, a1, a2 = self.axis
        prog = np.degrees(2.0 * np.arctan2(rx * a0 + ry * a1 + rz * a2, rw))
        self.p_max = np.maximum(self.p_max, prog)
        self.p_min = np.minimum(self.p_min, prog)
        # distance from the plane span{start, q_step}
        qs = self.q_step
        u = qc[0] * st[0] + qc[1] * st[1] + qc[2] * st[2] + qc[3] * st[3]
        v = qc[0] * qs[0] + qc[1] * qs[1] + qc[2] * qs[2] + qc[3] * qs[3]
        o = [qc[i] - u * st[i] - v * qs[i] for i in range(4)]
        off = np.sqrt(o[0] * o[0] + o[1] * o[1] + o[2] * o[2] + o[3] * o[3])
        self.off_max = np.maximum(self.off_max, off)
        self.peak = np.maximum(self.peak, np.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]))
        # settling: remember the last sample outside the band and the error just after it
        just_after = self.last_out == self.k - 1
        self.e_next = np.where(just_after, err, self.e_next)
        outside = err > self.band
        self.last_out = np.where(outside, self.k, self.last_out)
        self.e_out = np.where(outside, err, self.e_out)
        self.err = err
        self.k += 1

    def result(self) -> dict[str, F64]:
        """The metrics (see :data:`METRICS`) after the last sample, ``(N,)`` each."""
        if self._kern is not None:  # the compiled road's state, in this object's names
            A = self._A
            self.p_max, self.p_min, self.off_max = A[:, 5], A[:, 6], A[:, 7]
            self.peak, self.last_out = A[:, 8], A[:, 9].astype(np.int64)
            self.e_out, self.e_next, self.err = A[:, 10], A[:, 11], A[:, 12]
        n_s = self.k
        step = self.step_deg
        near = step >= 170.0
        other = near & (-self.p_min > self.p_max)
        path = np.where(other, 360.0 - step, step)
        pmax = np.where(other, -self.p_min, self.p_max)
        over = np.where(path > 1e-6, np.maximum(0.0, pmax - path), 0.0)
        j = self.last_out
        settled = j < n_s - 1
        e0, e1 = self.e_out, self.e_next
        with np.errstate(divide="ignore", invalid="ignore"):
            f = np.where(e0 != e1, (e0 - self.band) / (e0 - e1), 1.0)
        tj = j.astype(np.float64) * self.dt
        tj1 = (j + 1).astype(np.float64) * self.dt
        ts = np.maximum(tj + f * (tj1 - tj), 0.0)
        ts = np.where(j < 0, 0.0, ts)
        gc = np.degrees(2.0 * np.arcsin(np.clip(self.off_max, 0.0, 1.0)))
        return {
            "settled": settled,
            "settling_time_s": np.where(settled, ts, np.nan),
            "overshoot_deg": over,
            "great_circle_deviation_deg": gc,
            "peak_rate_dps": self.peak * _DEG,
            "final_error_deg": self.err,
            "step_deg": step,
        }


# ------------------------------------------------------------------------------- flying


def resolve_kernel(kernel: str) -> str:
    """``"auto"`` as ``"compiled"`` when numba is importable, else ``"numpy"`` (decided once,
    by the driver: every chunk of a campaign must fly on the same road)."""
    if kernel != "auto":
        return kernel
    from sitl.batch import _numba_kernel

    return "compiled" if _numba_kernel() is not None else "numpy"


@dataclass(frozen=True)
class _Slots:
    """The vehicles of one chunk: (run, grid point) pairs in run-major order."""

    runs: NDArray[np.int64]
    points: NDArray[np.int64]
    values: list[dict[str, float]]


def _slots(spec: CampaignSpec, start: int, stop: int) -> _Slots:
    runs, points, values = [], [], []
    for r in range(start, stop):
        v = run_values(spec, r)
        for k in range(spec.points):
            runs.append(r)
            points.append(k)
            values.append(v)
    return _Slots(np.array(runs, dtype=np.int64), np.array(points, dtype=np.int64), values)


def fly_chunk(
    spec: CampaignSpec, start: int, stop: int, *, kernel: str | None = None
) -> dict[str, NDArray[Any]]:
    """Fly runs ``start .. stop-1`` (every grid point of each) together; returns the table
    rows as columns (``run``, ``point``, the sampled and grid values, the step, the metrics,
    ``pass``). ``kernel``: the physics road (default: the spec's, resolved here).

    Raises:
        ValueError: on an empty or out-of-range run range.
    """
    if not 0 <= start < stop <= spec.runs:
        raise ValueError(f"runs {start}..{stop} outside the campaign's 0..{spec.runs}")
    kern = resolve_kernel(kernel or spec.kernel)
    sl = _slots(spec, start, stop)
    n = len(sl.runs)
    base = spec.base_vehicle
    params = [_fc_params(base, _with_controller(g, spec.controller)) for g in spec.grid]
    ps = [params[k] for k in sl.points]
    plants = [_plant(base, v) for v in sl.values]
    px4 = spec.controller == "px4"
    compiled: Any = None
    chain: Any = None
    if px4:
        from fc.control.px4.vector import VectorPx4Chain

        if kern == "compiled":
            from fc.control.px4.vector_compiled import CompiledPx4Chain

            chain = CompiledPx4Chain(ps)
        else:
            chain = VectorPx4Chain(ps)
    elif kern == "compiled":
        from fc.control.vector_compiled import CompiledLawMixer

        compiled = CompiledLawMixer(ps)
    else:
        law = VectorSlerp(ps)
        mix = VectorMixer(ps)

    def col(name: str, default: float = 0.0) -> F64:
        return np.array([v.get(name, default) for v in sl.values], dtype=np.float64)

    # collective: what holds the true weight (an altitude loop's steady state), as a
    # fraction of the FC's estimated maximum thrust
    hov = np.array([hover_thrust_fraction(p) for p in params])[sl.points]
    thrust = hov * col("mass_scale", 1.0) / col("kf_scale", 1.0)
    # the weak motor: its commands reach only weak_motor_scale of the speed span
    weak = np.ones((4, n))
    wm = col("weak_motor", 0.0).astype(np.int64)
    ws = col("weak_motor_scale", 1.0)
    for i in range(n):
        if wm[i]:
            weak[wm[i] - 1, i] = ws[i]
    # start at rest, level, rotors at the speeds the collective asks for
    states = []
    if px4:  # PX4's normalized collective for that thrust; every motor at it, as stepsim
        from fc.control.px4.vector import vector_collective

        collective = vector_collective(ps, thrust)
        hover_motors = np.repeat(collective[None, :], 4, axis=0)
    else:
        hover_motors = VectorMixer(ps).mix(thrust, np.zeros((3, n)))[0]
    for i, p in enumerate(plants):
        w0 = [p.rotor_speed_for(float(hover_motors[r, i] * weak[r, i])) for r in range(4)]
        states.append(initial_state(p, (0.0, 0.0, -10.0), (1.0, 0.0, 0.0, 0.0), rotor_speed=w0,
                                    on_ground=False))
    bs = BatchState.from_states(states)
    bv = BatchVehicles(plants, share=False)
    ax = np.array([col("axis_x"), col("axis_y"), col("axis_z")])
    half = np.radians(col("angle_deg")) * 0.5
    goal = np.vstack([np.cos(half), np.sin(half) * ax])
    torque = np.stack([col("torque_x_nm"), col("torque_y_nm"), col("torque_z_nm")], axis=1)
    rad = math.pi / 180.0
    bias = np.array([col("gyro_bias_x_dps"), col("gyro_bias_y_dps"), col("gyro_bias_z_dps")]) * rad
    noise_std = col("gyro_noise_std_dps") * rad
    noisy = bool(np.any(noise_std > 0.0))
    biased = bool(np.any(bias != 0.0))
    rngs = {}
    if noisy:
        for r in np.unique(sl.runs):
            rngs[int(r)] = np.random.default_rng(np.random.SeedSequence(spec.seed,
                                                                        spawn_key=(int(r), 1)))
    dt, h = spec.dt_ctrl_s, spec.dt_phys_s
    n_sub = round(dt / h)
    n_ctrl = round(spec.duration_s / dt)
    acc = StepMetricsAccumulator(bs.y[6:10].copy(), goal, dt)
    if kern == "compiled":
        acc.use_compiled()
    block = 250
    noise = np.zeros((block, 3, n))
    stepper = StandStepper(bv, h, torque) if kern == "compiled" else None
    y = bs.y
    for k in range(n_ctrl):
        acc.sample(y[6:10], y[10:13])
        w_m = y[10:13]
        if biased:
            w_m = w_m + bias
        if noisy:
            if k % block == 0:  # each run's stream in blocks; the grid points share it
                m_b = min(block, n_ctrl - k)
                draws = {r: g.normal(0.0, 1.0, (m_b, 3)) for r, g in rngs.items()}
                stack = np.stack([draws[int(r)] for r in sl.runs], axis=2)  # (m_b, 3, n)
                noise[:m_b] = stack * noise_std
            w_m = w_m + noise[k % block]
        if chain is not None:
            motors = chain.update(y[6:10], w_m, goal, dt, collective)
        elif compiled is not None:
            motors = compiled.step(y[6:10], w_m, goal, thrust, dt)
        else:
            tq = law.update(y[6:10], w_m, goal, dt)
            motors, achieved, sat = mix.mix(thrust, tq)
            law.set_saturated(sat, achieved)
        if stepper is not None:  # step_batch(..., kernel="compiled", threads=1), bit for bit
            y = stepper.step(y, motors * weak, n_sub)
        else:
            u = (motors * weak).T
            for _ in range(n_sub):
                bs = step_batch(bv, bs, u, h, stand=True, external_torque_body=torque,
                                kernel=kern, threads=1)
            y = bs.y
    res = acc.result()
    out: dict[str, NDArray[Any]] = {"run": sl.runs, "point": sl.points}
    for f in spec.sampled_fields:
        out[f] = col(f)
    if spec.weak_motor == "random":
        out["weak_motor"] = wm
    for key in spec.grid_keys:
        out[key] = np.array([spec.grid[k][key] for k in sl.points], dtype=np.float64)
    out["controller"] = np.array([spec.controller] * n, dtype=object)
    out["step_axis_x"], out["step_axis_y"], out["step_axis_z"] = ax[0], ax[1], ax[2]
    out["step_angle_deg"] = col("angle_deg")
    for m_name in METRICS:
        out[m_name] = res[m_name]
    ok = res["settled"].astype(bool) & (np.nan_to_num(res["settling_time_s"], nan=np.inf)
                           <= spec.pass_settling_s)
    out["pass"] = ok
    return out


def chunk_edges(spec: CampaignSpec, chunk_runs: int) -> list[tuple[int, int]]:
    """The run ranges ``[(start, stop), ...]`` of chunks of ``chunk_runs`` runs."""
    c = max(1, int(chunk_runs))
    return [(a, min(a + c, spec.runs)) for a in range(0, spec.runs, c)]


def default_chunk_runs(spec: CampaignSpec, workers: int) -> int:
    """Runs per chunk: about 2,000 vehicles (runs x grid points) per chunk, where the
    vectorised step has paid off its per-call overhead, but at least 4 chunks per worker so
    that the work balances and a lost chunk is a small loss."""
    if spec.chunk_runs:
        return spec.chunk_runs
    per = max(1, 2000 // spec.points)
    return max(1, min(per, math.ceil(spec.runs / (4 * max(1, workers)))))


def table_columns(spec: CampaignSpec) -> list[str]:
    """The column order of results.parquet."""
    cols = ["run", "point", *spec.sampled_fields]
    if spec.weak_motor == "random":
        cols.append("weak_motor")
    cols += [*spec.grid_keys, "controller", "step_axis_x", "step_axis_y", "step_axis_z",
             "step_angle_deg", *METRICS, "pass"]
    return cols


def _ordered(cols: Sequence[str], d: Mapping[str, Any]) -> dict[str, Any]:
    return {c: d[c] for c in cols}


_SPEC_CACHE: dict[str, CampaignSpec] = {}


def run_chunk_task(
    raw: Mapping[str, Any], kernel: str, start: int, stop: int,
    kill: tuple[str, int] | None = None,
) -> dict[str, NDArray[Any]]:
    """What an engine's worker runs for one chunk: the spec from its raw tables (parsed once
    per process), then :func:`fly_chunk` on the driver's ``kernel``.

    ``kill=(marker, start_run)``: fault injection for the engines' tests: the first worker to
    take the chunk starting at ``start_run`` creates ``marker`` and kills its own process
    (``os._exit``), so the engine must run the chunk again elsewhere.
    """
    if kill is not None and start == kill[1]:
        import os

        try:
            fd = os.open(kill[0], os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            pass
        else:
            os.close(fd)
            os._exit(3)
    key = json.dumps(raw, sort_keys=True, default=str)
    spec = _SPEC_CACHE.get(key)
    if spec is None:
        spec = _SPEC_CACHE[key] = parse_spec(raw)
    return fly_chunk(spec, start, stop, kernel=kernel)


# ------------------------------------------------------------------------------- step sets


def fly_batch_vector(jobs: Sequence[Any], duration: float, *, dt_ctrl: float = 0.002,
                     dt_phys: float = 0.001, kernel: str = "numpy") -> list[Any]:
    """:func:`analysis.stepsim.fly_batch` on the vectorised law: the same jobs
    (:class:`analysis.stepsim.StepJob`: true vehicle, controller parameters, start, goal,
    robustness case, sensor seed), the same physics, sensors and disturbances, the same
    :class:`analysis.stepsim.StepResult` per job; the law and mixer of all jobs stepped together
    (``kernel``: ``"numpy"`` or ``"compiled"``) instead of one Python object each. The law is
    the scalar one to the last bit, so the results are fly_batch's to rounding. Jobs whose
    parameters select PX4's chain (ATT_CONTROLLER 1) fly on the vectorised chain
    (:mod:`fc.control.px4.vector`), the scalar chain to the last bit too; a mixed list flies
    each law's jobs together.
    """
    from analysis.stepsim import _IRIS_IXX, batch_results, sim_vehicle
    from sitl.disturbance import Scenario, draw_gyro_bias, measure

    laws = {j.params.controller for j in jobs}
    if len(laws) > 1:  # each law's jobs fly together; the results in the jobs' order
        out: list[Any] = [None] * len(jobs)
        for law_id in sorted(laws):
            idx = [i for i, j in enumerate(jobs) if j.params.controller == law_id]
            part = fly_batch_vector([jobs[i] for i in idx], duration, dt_ctrl=dt_ctrl,
                                    dt_phys=dt_phys, kernel=kernel)
            for i, r in zip(idx, part, strict=True):
                out[i] = r
        return out
    n = len(jobs)
    sims = [sim_vehicle(j.vehicle, j.case) for j in jobs]
    bv = BatchVehicles(sims, share=False)
    ps = [j.params for j in jobs]
    hov = np.array([hover_thrust_fraction(p) for p in ps])
    chain: Any = None
    lm: Any = None
    if laws == {1}:  # PX4's chain at the collective of analysis.stepsim.make_drive
        from fc.control.px4.vector import VectorPx4Chain, vector_collective

        if kernel == "compiled":
            from fc.control.px4.vector_compiled import CompiledPx4Chain

            chain = CompiledPx4Chain(ps)
        else:
            chain = VectorPx4Chain(ps)
        coll = vector_collective(ps, hov)
        hm = np.repeat(coll[None, :], 4, axis=0)
    else:
        vmix = VectorMixer(ps)
        if kernel == "compiled":
            from fc.control.vector_compiled import CompiledLawMixer

            lm = CompiledLawMixer(ps)
        else:
            law = VectorSlerp(ps)
        hm = vmix.mix(hov, np.zeros((3, n)))[0]
    rngs = [np.random.default_rng(j.seed) for j in jobs]
    scens = [Scenario(gyro_noise_std=j.case.gyro_noise_std, gyro_bias=j.case.gyro_bias)
             for j in jobs]
    biases = [draw_gyro_bias(sc, r) for sc, r in zip(scens, rngs, strict=True)]
    noisy = [i for i, j in enumerate(jobs) if j.case.gyro_noise_std > 0.0 or any(biases[i])]
    bs = BatchState.from_states([
        initial_state(sv, (0.0, 0.0, -10.0), j.q0,
                      rotor_speed=[sv.rotor_speed_for(float(hm[r, i])) for r in range(4)],
                      on_ground=False)
        for i, (j, sv) in enumerate(zip(jobs, sims, strict=True))
    ])
    torque = np.array([[c * j.vehicle.inertia[0][0] / _IRIS_IXX for c in j.case.torque_body]
                       for j in jobs])
    goal = np.array([j.q_goal for j in jobs], dtype=np.float64).T
    n_sub = max(1, round(dt_ctrl / dt_phys))
    n_ctrl = round(duration / dt_ctrl)
    ts = np.arange(n_ctrl, dtype=np.float64) * dt_ctrl
    qs, ws, ms = np.empty((n_ctrl, n, 4)), np.empty((n_ctrl, n, 3)), np.empty((n_ctrl, n, 4))
    for k in range(n_ctrl):
        y = bs.y
        qs[k], ws[k] = y[6:10].T, y[10:13].T
        q_m, w_m = y[6:10], y[10:13]
        if noisy:
            q_m, w_m = q_m.copy(), w_m.copy()
            for i in noisy:
                q_n, w_n = measure(scens[i], bs.state(i), rngs[i], biases[i])
                q_m[:, i], w_m[:, i] = q_n, w_n
        if chain is not None:
            m = chain.update(q_m, w_m, goal, dt_ctrl, coll)
        elif lm is not None:
            m = lm.step(q_m, w_m, goal, hov, dt_ctrl)
        else:
            tq = law.update(q_m, w_m, goal, dt_ctrl)
            m, ach, sat = vmix.mix(hov, tq)
            law.set_saturated(sat, ach)
        ms[k] = m.T
        for _ in range(n_sub):
            bs = step_batch(bv, bs, m.T, dt_phys, stand=True, external_torque_body=torque,
                            kernel="numpy")
    return batch_results(list(jobs), ts, qs, ws, ms)
