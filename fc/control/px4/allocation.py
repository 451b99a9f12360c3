"""PX4 v1.16.1's multicopter control allocation (pure): effectiveness from the rotor geometry,
its pseudo-inverse normalized as PX4 normalizes it, and the sequential desaturation.

What PX4 does (file and function names are PX4's):

1. ``ActuatorEffectivenessRotors::computeEffectivenessMatrix``: for rotor ``i`` at position
   ``p`` (body FRD, m) with unit thrust axis ``a`` (default ``(0, 0, -1)``), thrust coefficient
   ``ct`` (``CA_ROTORn_CT``) and moment ratio ``km`` (``CA_ROTORn_KM``, positive for a CCW
   rotor): column ``i`` is the moment ``ct * (p x a) - ct * km * a`` over the thrust ``ct * a``
   (rows: roll, pitch, yaw torque; thrust x, y, z). ``ControlAllocator`` then zeroes every row
   whose entries are all <= 0.05 in magnitude (no authority: thrust x and y here).
2. ``ControlAllocationPseudoInverse::updatePseudoInverse``: ``mix = pinv(E)`` (``geninv``),
   then ``updateControlAllocationMatrixScale`` with ``normalize_rpy`` (set for multicopters by
   ``ActuatorEffectivenessMultirotor``): roll and pitch share ONE scale, the larger over the
   two of ``sqrt(|mix column|^2 / (n / 2))`` (``n`` the rotors with a non-zero entry); yaw is
   scaled by its largest entry; each thrust axis by the mean magnitude of its non-zero entries.
   ``normalizeControlAllocationMatrix`` divides the columns by these scales and zeroes entries
   below 1e-3. So a normalized command of 1 is not a fixed torque: it is whatever these mix
   columns deliver.
3. ``ControlAllocationSequentialDesaturation::allocate`` with ``MC_AIRMODE`` (0 by default:
   ``mixAirmodeDisabled``): mix roll, pitch and thrust; desaturate along the thrust column
   (thrust may only be reduced), then along the roll column, then the pitch column; add yaw
   and desaturate along the yaw column with the upper limits raised by 15 % of the range
   (``MINIMUM_YAW_MARGIN``), then along the thrust column again (reduce only). Each
   ``desaturateActuators`` moves by the gain that balances the worst overshoot above and below
   (``k_min + k_max``), then by half the gain left (actuators whose entry in the direction is
   below 0.2 do not vote). Airmode 1 (roll/pitch) and 2 (roll/pitch/yaw) are PX4's too.
4. ``ControlAllocator``: the result is clipped to the actuator range ``[0, 1]``; the allocated
   control is ``(E u) .* scale``; the unallocated torque ``sp - allocated`` feeds the rate
   controller's anti-windup (published at most every 5 ms).

Indices here: controls ``(roll, pitch, yaw, thrust_x, thrust_y, thrust_z)`` (normalized;
thrust_z is ``-collective``); actuators in PX4 motor order. Trim and linearization point are 0
for multicopter rotors, so they are left out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fc.params.table import ROTOR_SPIN, AttitudeParams, ParamError

__all__ = [
    "AllocationResult",
    "Rotor",
    "SequentialDesaturation",
    "effectiveness_matrix",
    "normalized_mix",
    "rotors_from_params",
]

F64 = NDArray[np.float64]
N_AXES = 6
ROLL, PITCH, YAW, THRUST_X, THRUST_Y, THRUST_Z = range(6)
MINIMUM_YAW_MARGIN = 0.15  # PX4 ControlAllocationSequentialDesaturation (constant, not a param)
_WEAK_ROW = 0.05  # ControlAllocator: a row with no entry above this is zeroed
_SMALL_MIX = 1e-3  # normalizeControlAllocationMatrix: entries below this become 0
_WEAK_DESAT = 0.2  # computeDesaturationGain: weaker actuators do not vote
_FLT_EPSILON = 1.1920929e-07


@dataclass(frozen=True)
class Rotor:
    """One rotor as PX4's ``CA_ROTORn_*`` describe it: ``position`` body FRD (m), thrust
    ``axis`` (normalized by the effectiveness), ``ct`` thrust coefficient, ``km`` moment ratio
    (positive: CCW rotor, reaction torque about the thrust axis' opposite, i.e. body +z)."""

    position: tuple[float, float, float]
    axis: tuple[float, float, float] = (0.0, 0.0, -1.0)
    ct: float = 6.5
    km: float = 0.05


def rotors_from_params(p: AttitudeParams) -> tuple[Rotor, ...]:
    """The vehicle's own rotors from the parameter table: positions ``VEH_Rn_X/Y`` (z 0),
    axis up, ``CA_ROTORn_CT``, and ``km = +-MOT_K_M`` by rotation sense (PX4 order)."""
    cts = (p.px4_ca_rotor0_ct, p.px4_ca_rotor1_ct, p.px4_ca_rotor2_ct, p.px4_ca_rotor3_ct)
    return tuple(
        Rotor((x, y, 0.0), (0.0, 0.0, -1.0), ct, s * p.k_m)
        for (x, y), ct, s in zip(p.rotor_positions, cts, ROTOR_SPIN, strict=True)
    )


def effectiveness_matrix(rotors: tuple[Rotor, ...]) -> F64:
    """PX4's effectiveness (6 x n): moment ``ct (p x a) - ct km a`` over thrust ``ct a``, with
    ControlAllocator's weak rows (all entries <= 0.05) zeroed. A rotor with a zero axis or
    ``|ct|`` below float epsilon gets a zero column, as in PX4."""
    e = np.zeros((N_AXES, len(rotors)))
    for i, r in enumerate(rotors):
        a = np.asarray(r.axis, dtype=float)
        n = float(np.linalg.norm(a))
        if n <= _FLT_EPSILON or abs(r.ct) < _FLT_EPSILON:
            continue
        a = a / n
        p = np.asarray(r.position, dtype=float)
        e[0:3, i] = r.ct * np.cross(p, a) - r.ct * r.km * a
        e[3:6, i] = r.ct * a
    for row in range(N_AXES):
        if np.all(np.abs(e[row]) <= _WEAK_ROW):
            e[row] = 0.0
    return e


def normalized_mix(effectiveness: F64, normalize_rpy: bool = True) -> tuple[F64, F64]:
    """``(mix, scale)``: ``mix`` (n x 6) is ``pinv(E)`` with its columns divided by ``scale``
    (6,), PX4's ``updateControlAllocationMatrixScale`` + ``normalizeControlAllocationMatrix``.
    ``mix @ c`` gives the actuator setpoints for the normalized control ``c``."""
    mix: F64 = np.asarray(np.linalg.pinv(effectiveness), dtype=np.float64)
    scale = np.ones(N_AXES)
    if normalize_rpy:
        def col_scale(j: int) -> float:
            nz = int(np.sum(np.abs(mix[:, j]) > _SMALL_MIX))
            return math.sqrt(float(mix[:, j] @ mix[:, j]) / (nz / 2.0)) if nz > 0 else 1.0

        scale[ROLL] = scale[PITCH] = max(col_scale(ROLL), col_scale(PITCH))
        scale[YAW] = float(np.max(mix[:, YAW]))
    scale[THRUST_Z] = 1.0
    for axis in (2, 1, 0):  # z first: x and y fall back on z's scale
        col = np.abs(mix[:, 3 + axis])
        nz = int(np.sum(col > _FLT_EPSILON))
        scale[3 + axis] = float(np.sum(col)) / nz if nz > 0 else scale[THRUST_Z]
    out = mix.copy()
    if scale[ROLL] > _FLT_EPSILON:
        out[:, ROLL] /= scale[ROLL]
        out[:, PITCH] /= scale[PITCH]
    if scale[YAW] > _FLT_EPSILON:
        out[:, YAW] /= scale[YAW]
    if scale[THRUST_X] > _FLT_EPSILON:
        out[:, 3:6] /= scale[3:6]
    out[np.abs(out) < _SMALL_MIX] = 0.0
    return out, scale


@dataclass(frozen=True)
class AllocationResult:
    """One allocation: ``motors`` in [0, 1] (PX4 order, after the clip), the ``allocated``
    normalized control (6), the ``unallocated`` torque ``sp - allocated`` (roll, pitch, yaw)
    and ``torque_achieved`` (PX4's ``|unallocated torque|^2 < 1e-6``)."""

    motors: tuple[float, ...]
    allocated: tuple[float, ...]
    unallocated: tuple[float, float, float]
    torque_achieved: bool


class SequentialDesaturation:
    """PX4's ``ControlAllocationSequentialDesaturation`` on this vehicle's rotors; see the module
    docstring. Stateless between calls (PX4 keeps only the previous setpoint, for the slew
    limits, which are off by default)."""

    def __init__(self, params: AttitudeParams, rotors: tuple[Rotor, ...] | None = None) -> None:
        rs = rotors if rotors is not None else rotors_from_params(params)
        self.effectiveness = effectiveness_matrix(rs)
        self.mix, self.scale = normalized_mix(self.effectiveness, normalize_rpy=True)
        self.n = len(rs)
        if self.n == 0 or not np.any(self.mix[:, THRUST_Z]):
            raise ParamError("rotor geometry gives the allocator no thrust (CA_ROTORn_CT = 0?)")
        self.airmode = params.px4_mc_airmode
        # columns as float tuples: the allocation runs on plain floats (n = 4)
        self._cols = [tuple(float(v) for v in self.mix[:, j]) for j in range(N_AXES)]
        self._eff = [tuple(float(v) for v in self.effectiveness[r]) for r in range(N_AXES)]
        self._scale = tuple(float(s) for s in self.scale)

    def column(self, axis: int) -> tuple[float, ...]:
        """Motor command per unit of normalized control ``axis`` (PX4 order)."""
        return self._cols[axis]

    # -- PX4's building blocks ---------------------------------------------------------------
    def _gain(self, vec: tuple[float, ...], u: list[float], hi: float) -> float:
        """computeDesaturationGain: ``k_min + k_max`` over the actuators out of [0, hi]."""
        k_min = k_max = 0.0
        for i in range(self.n):
            v = vec[i]
            if abs(v) < _WEAK_DESAT:
                continue
            if u[i] < 0.0:
                k = -u[i] / v
                k_min = min(k_min, k)
                k_max = max(k_max, k)
            if u[i] > hi:
                k = (hi - u[i]) / v
                k_min = min(k_min, k)
                k_max = max(k_max, k)
        return k_min + k_max

    def _desaturate(self, u: list[float], vec: tuple[float, ...], increase_only: bool = False,
                    hi: float = 1.0) -> None:
        """desaturateActuators: move along ``vec`` by the balancing gain, then half the rest.
        ``increase_only``: only a positive gain (for the thrust column: only less thrust)."""
        g = self._gain(vec, u, hi)
        if increase_only and g < 0.0:
            return
        for i in range(self.n):
            u[i] += g * vec[i]
        g = 0.5 * self._gain(vec, u, hi)
        for i in range(self.n):
            u[i] += g * vec[i]

    def _mix_yaw(self, u: list[float], yaw: float) -> None:
        cy, cz = self._cols[YAW], self._cols[THRUST_Z]
        for i in range(self.n):
            u[i] += cy[i] * yaw
        self._desaturate(u, cy, hi=1.0 + MINIMUM_YAW_MARGIN)  # max raised by 15 % of [0, 1]
        self._desaturate(u, cz, increase_only=True)

    # -- allocate ----------------------------------------------------------------------------
    def setpoints(self, control: tuple[float, ...]) -> list[float]:
        """The desaturated actuator setpoints for the normalized ``control`` (6), before the
        clip to [0, 1]."""
        c = self._cols
        u = [0.0] * self.n
        for j in (ROLL, PITCH, THRUST_X, THRUST_Y, THRUST_Z):
            cj, v = c[j], control[j]
            if v != 0.0:
                for i in range(self.n):
                    u[i] += cj[i] * v
        if self.airmode == 2:
            for i in range(self.n):
                u[i] += c[YAW][i] * control[YAW]
            self._desaturate(u, c[THRUST_Z])
            self._desaturate(u, c[YAW])
        elif self.airmode == 1:
            self._desaturate(u, c[THRUST_Z])
            self._mix_yaw(u, control[YAW])
        else:
            self._desaturate(u, c[THRUST_Z], increase_only=True)
            self._desaturate(u, c[ROLL])
            self._desaturate(u, c[PITCH])
            self._mix_yaw(u, control[YAW])
        return u

    def allocate(self, control: tuple[float, ...]) -> AllocationResult:
        """Allocate the normalized ``control`` ``(roll, pitch, yaw, thrust_x, thrust_y,
        thrust_z)``; clip to [0, 1]; the allocated and unallocated control as PX4 reports it.

        Raises:
            ValueError: if ``control`` has not 6 finite entries.
        """
        if len(control) != N_AXES or not all(math.isfinite(v) for v in control):
            raise ValueError(f"allocation input must be 6 finite numbers, got {control}")
        u = self.setpoints(control)
        motors = tuple(0.0 if v < 0.0 else (1.0 if v > 1.0 else v) for v in u)
        alloc = tuple(
            sum(e[i] * motors[i] for i in range(self.n)) * s
            for e, s in zip(self._eff, self._scale, strict=True)
        )
        un = (control[0] - alloc[0], control[1] - alloc[1], control[2] - alloc[2])
        achieved = un[0] * un[0] + un[1] * un[1] + un[2] * un[2] < 1e-6
        return AllocationResult(motors, alloc, un, achieved)
