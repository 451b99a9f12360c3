"""Disturbances and sensor noise, drawn from an explicit ``numpy.random.Generator``.

Kept out of the pure step: the simulator asks :class:`Disturbances` for the external force,
torque and wind of each physics step (:meth:`Disturbances.sample`) and passes them to
:func:`sitl.dynamics.step`; it reports :meth:`Disturbances.measure` instead of the true
attitude and rates. The same seed gives the same run.

Frames and units: force N world NED, torque N*m body FRD, wind m/s world NED, rates rad/s body
FRD, attitude noise rad (a small rotation about a random body axis, per axis std). In a TOML
scenario table the same names are used (SI units; angles in rad, rates in rad/s)::

    [disturbance]
    torque_body = [0.0, 0.0, 0.0]          # N*m, constant
    torque_step_body = [0.05, 0.0, 0.0]    # N*m, added from torque_step_time on
    torque_step_time = 2.0                 # s
    torque_random_std = 0.0                # N*m, white per physics step, per axis
    force_world = [0.0, 0.0, 0.0]          # N
    force_step_world = [0.0, 0.0, 0.0]     # N
    force_step_time = 0.0                  # s
    force_random_std = 0.0                 # N
    wind_world = [3.0, 0.0, 0.0]           # m/s, mean wind
    wind_gust_std = 0.5                    # m/s, white per physics step, per axis
    gyro_noise_std = 0.003                 # rad/s, white per measurement, per axis
    gyro_bias = [0.0, 0.0, 0.0]            # rad/s, fixed part of the bias
    gyro_bias_std = 0.0                    # rad/s, bias drawn once per run, per axis
    attitude_noise_std = 0.001             # rad, per axis, per measurement
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from protocol.tomlfile import read_toml
from sitl.dynamics import State

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
ZERO3: Vec3 = (0.0, 0.0, 0.0)


class ScenarioError(ValueError):
    """A disturbance scenario table is invalid; the message names the field."""


@dataclass(frozen=True)
class Scenario:
    """Disturbance and sensor-noise scenario (SI units; see the module docstring)."""

    torque_body: Vec3 = ZERO3
    torque_step_body: Vec3 = ZERO3
    torque_step_time: float = 0.0
    torque_random_std: float = 0.0
    force_world: Vec3 = ZERO3
    force_step_world: Vec3 = ZERO3
    force_step_time: float = 0.0
    force_random_std: float = 0.0
    wind_world: Vec3 = ZERO3
    wind_gust_std: float = 0.0
    gyro_noise_std: float = 0.0
    gyro_bias: Vec3 = ZERO3
    gyro_bias_std: float = 0.0
    attitude_noise_std: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            x = getattr(self, f.name)
            if f.name.endswith(("_std",)) and not (_finite(x) and x >= 0.0):
                raise ScenarioError(f"field '{f.name}': must be a number >= 0, got {x!r}")
            if f.name.endswith("_time") and not _finite(x):
                raise ScenarioError(f"field '{f.name}': must be a finite number (s), got {x!r}")
            if isinstance(x, tuple) and not (len(x) == 3 and all(_finite(c) for c in x)):
                raise ScenarioError(f"field '{f.name}': must be 3 finite numbers, got {x!r}")

    @classmethod
    def from_dict(cls, table: Mapping[str, Any], *, source: str = "<dict>") -> Scenario:
        """Build from a TOML-style table (unknown keys and bad values name the field).

        Raises:
            ScenarioError: naming ``source`` and the field.
        """
        known = {f.name: f for f in fields(cls)}
        kw: dict[str, Any] = {}
        for key, val in table.items():
            if key not in known:
                raise ScenarioError(f"{source}: field '{key}': unknown disturbance field")
            if isinstance(val, list):
                if not (len(val) == 3 and all(_finite(c) for c in val)):
                    raise ScenarioError(f"{source}: field '{key}': need 3 finite numbers")
                kw[key] = (float(val[0]), float(val[1]), float(val[2]))
            elif _finite(val):
                kw[key] = float(val)
            else:
                raise ScenarioError(f"{source}: field '{key}': must be a number, got {val!r}")
        try:
            return cls(**kw)
        except (TypeError, ScenarioError) as e:
            raise ScenarioError(f"{source}: {e}") from None

    @property
    def is_quiet(self) -> bool:
        """True when the scenario disturbs nothing and adds no noise."""
        return self == Scenario()


def load_scenario(path: str | Path, table: str = "disturbance") -> Scenario:
    """Load ``[table]`` from a TOML file (the whole file if it has no such table).

    Raises:
        ScenarioError: missing file, bad TOML or a bad field (named).
    """
    data = read_toml(path, ScenarioError, "scenario")
    sub = data.get(table, data)
    if not isinstance(sub, dict):
        raise ScenarioError(f"{path}: field '{table}': must be a table")
    return Scenario.from_dict(sub, source=str(path))


@dataclass(frozen=True)
class Disturbance:
    """External inputs for one physics step (pass to :func:`sitl.dynamics.step`)."""

    force_world: Vec3
    torque_body: Vec3
    wind_world: Vec3


def _finite(x: object) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def _v3(a: Any) -> Vec3:
    return (float(a[0]), float(a[1]), float(a[2]))


def sample_disturbance(scenario: Scenario, time: float, rng: np.random.Generator) -> Disturbance:
    """External force, torque and wind at simulation time ``time`` (s), one physics step.

    Random parts are drawn from ``rng`` only when their std is non-zero, so a quiet scenario
    consumes no random numbers.
    """
    s = scenario
    tq = list(s.torque_body)
    if time >= s.torque_step_time:
        tq = [a + b for a, b in zip(tq, s.torque_step_body, strict=True)]
    if s.torque_random_std > 0.0:
        tq = [a + b for a, b in zip(tq, rng.normal(0.0, s.torque_random_std, 3), strict=True)]
    fw = list(s.force_world)
    if time >= s.force_step_time:
        fw = [a + b for a, b in zip(fw, s.force_step_world, strict=True)]
    if s.force_random_std > 0.0:
        fw = [a + b for a, b in zip(fw, rng.normal(0.0, s.force_random_std, 3), strict=True)]
    wind = list(s.wind_world)
    if s.wind_gust_std > 0.0:
        wind = [a + b for a, b in zip(wind, rng.normal(0.0, s.wind_gust_std, 3), strict=True)]
    return Disturbance(_v3(fw), _v3(tq), _v3(wind))


def draw_gyro_bias(scenario: Scenario, rng: np.random.Generator) -> Vec3:
    """The run's gyro bias, rad/s body FRD: the fixed part plus a draw of ``gyro_bias_std``."""
    b = scenario.gyro_bias
    if scenario.gyro_bias_std > 0.0:
        d = rng.normal(0.0, scenario.gyro_bias_std, 3)
        return (b[0] + float(d[0]), b[1] + float(d[1]), b[2] + float(d[2]))
    return b


def measure(
    scenario: Scenario,
    state: State,
    rng: np.random.Generator,
    gyro_bias: Vec3 = ZERO3,
) -> tuple[Quat, Vec3]:
    """Sensor reading ``(q_measured, w_measured)`` of the true ``state``.

    ``w_measured = w_body + gyro_bias + N(0, gyro_noise_std)`` (rad/s, FRD);
    ``q_measured = q * exp(0.5 * n)`` with ``n ~ N(0, attitude_noise_std)`` per body axis (rad):
    the true attitude followed by a small body-frame rotation. ``q_measured`` is unit norm with
    ``w >= 0`` kept the same sign as the true ``q``.
    """
    w = state.w_body
    wm = (w[0] + gyro_bias[0], w[1] + gyro_bias[1], w[2] + gyro_bias[2])
    if scenario.gyro_noise_std > 0.0:
        n = rng.normal(0.0, scenario.gyro_noise_std, 3)
        wm = (wm[0] + float(n[0]), wm[1] + float(n[1]), wm[2] + float(n[2]))
    q = state.q
    if scenario.attitude_noise_std > 0.0:
        r = rng.normal(0.0, scenario.attitude_noise_std, 3)
        ang = math.sqrt(float(r @ r))
        if ang > 0.0:
            s = math.sin(0.5 * ang) / ang
            d = (math.cos(0.5 * ang), float(r[0]) * s, float(r[1]) * s, float(r[2]) * s)
            qw, qx, qy, qz = q
            dw, dx, dy, dz = d
            q = (
                qw * dw - qx * dx - qy * dy - qz * dz,
                qw * dx + qx * dw + qy * dz - qz * dy,
                qw * dy - qx * dz + qy * dw + qz * dx,
                qw * dz + qx * dy - qy * dx + qz * dw,
            )
            nrm = math.sqrt(sum(c * c for c in q))
            q = (q[0] / nrm, q[1] / nrm, q[2] / nrm, q[3] / nrm)
    return q, wm


class Disturbances:
    """A scenario bound to its generator: what the simulator process holds for one run.

    Args:
        scenario: what to apply.
        rng: the run's generator (``numpy.random.default_rng(seed)``); the gyro bias is drawn
            from it once, here.
    """

    def __init__(self, scenario: Scenario, rng: np.random.Generator) -> None:
        self.scenario = scenario
        self.rng = rng
        self.gyro_bias = draw_gyro_bias(scenario, rng)

    @classmethod
    def seeded(cls, scenario: Scenario, seed: int) -> Disturbances:
        """Bind ``scenario`` to ``numpy.random.default_rng(seed)``."""
        return cls(scenario, np.random.default_rng(seed))

    def sample(self, time: float) -> Disturbance:
        """External inputs for the physics step starting at ``time`` (s)."""
        return sample_disturbance(self.scenario, time, self.rng)

    def measure(self, state: State) -> tuple[Quat, Vec3]:
        """Noisy ``(q, w_body)`` reading of ``state``."""
        return measure(self.scenario, state, self.rng, self.gyro_bias)


def sample_disturbance_batch(
    scenarios: list[Scenario], time: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-vehicle ``(force_world, torque_body, wind_world)`` as ``(N, 3)`` arrays for the batch.

    Each vehicle's random parts are drawn in turn from the one ``rng`` (reproducible by seed).
    """
    n = len(scenarios)
    f = np.empty((n, 3))
    t = np.empty((n, 3))
    w = np.empty((n, 3))
    for i, sc in enumerate(scenarios):
        d = sample_disturbance(sc, time, rng)
        f[i], t[i], w[i] = d.force_world, d.torque_body, d.wind_world
    return f, t, w
