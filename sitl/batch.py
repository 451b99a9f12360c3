"""The dynamics of :mod:`sitl.dynamics` vectorized over N vehicles (numpy, structure of arrays).

Each vehicle has its own parameters (:class:`BatchVehicles`), commands, arming, stand flag and
disturbances. The model, the frames (world NED, body FRD, ``q`` body -> world, scalar first)
and the units (SI) are exactly those of :func:`sitl.dynamics.step`; a batch step agrees with N
single-vehicle steps to rounding (tests check 1e-9). For Monte Carlo runs and gain sweeps.

State layout: one component-major array ``y`` of shape ``(17, N)`` (rows: position x, y, z;
velocity x, y, z; q w, x, y, z; body rates x, y, z; rotor speeds 1..4), so every row is a
contiguous vector of N values; the ``(N, k)`` properties are views of it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sitl.dynamics import State
from sitl.vehicle import GRAVITY, Vehicle, inverse_inertia

F64 = NDArray[np.float64]

_P = slice(0, 3)
_V = slice(3, 6)
_Q = slice(6, 10)
_W = slice(10, 13)
_R = slice(13, 17)
ROWS = 17


class BatchVehicles:
    """Per-vehicle parameters as arrays of length N (rows for the 3x3 tensors).

    Build with :meth:`from_vehicles`. Immutable after construction; constants that depend on
    ``dt`` are cached per ``dt``.
    """

    def __init__(self, vehicles: Sequence[Vehicle]) -> None:
        if not vehicles:
            raise ValueError("need at least one vehicle")
        for v in vehicles:
            if v.rotor_count != 4:
                raise ValueError(f"{v.name}: the batch models quadrotors (4 rotors)")
        self.vehicles: tuple[Vehicle, ...] = tuple(vehicles)
        self.n = len(vehicles)

        def arr(f: Any) -> F64:
            return np.array([f(v) for v in vehicles], dtype=np.float64)

        self.mass = arr(lambda v: v.mass)
        self.kf_m = arr(lambda v: v.k_f / v.mass)
        self.cl_m = arr(lambda v: v.drag_linear / v.mass)
        self.ca = arr(lambda v: v.drag_angular)
        self.inv_m = 1.0 / self.mass
        self.J = np.array([v.inertia for v in vehicles], dtype=np.float64).transpose(1, 2, 0)
        self.I = np.array([inverse_inertia(v) for v in vehicles], dtype=np.float64).transpose(
            1, 2, 0
        )
        pos = np.array([v.rotor_positions for v in vehicles], dtype=np.float64)  # (N, 4, 3)
        dirs = np.array([v.rotor_directions for v in vehicles], dtype=np.float64)  # (N, 4)
        kf = np.array([v.k_f for v in vehicles])[:, None]
        km = np.array([v.k_m for v in vehicles])[:, None]
        # torque per omega^2, (4 rotors, N) each
        self.ax = np.ascontiguousarray((-pos[:, :, 1] * kf).T)
        self.ay = np.ascontiguousarray((pos[:, :, 0] * kf).T)
        self.az = np.ascontiguousarray((dirs * km).T)
        self.idle = arr(lambda v: v.omega_idle)
        self.span = arr(lambda v: v.omega_max - v.omega_idle)
        self.tau_up = arr(lambda v: v.tau_up)
        self.tau_down = arr(lambda v: v.tau_down)
        # Which inertia entries are non-zero anywhere in the batch (zero columns are skipped).
        self._jnz = [[bool(np.any(self.J[i, j] != 0.0)) for j in range(3)] for i in range(3)]
        self._inz = [[bool(np.any(self.I[i, j] != 0.0)) for j in range(3)] for i in range(3)]
        self._dt_cache: dict[float, tuple[F64, F64, F64, F64]] = {}

    @classmethod
    def from_vehicles(cls, vehicles: Sequence[Vehicle]) -> BatchVehicles:
        """Parameters for ``vehicles`` (one per batch slot)."""
        return cls(vehicles)

    @classmethod
    def replicate(cls, vehicle: Vehicle, n: int) -> BatchVehicles:
        """``n`` copies of one vehicle."""
        return cls([vehicle] * n)

    def lag_factors(self, dt: float) -> tuple[F64, F64, F64, F64]:
        """``exp(-dt/2/tau)`` and ``exp(-dt/tau)`` for up and down: (eh_up, ef_up, eh_dn, ef_dn)."""
        c = self._dt_cache.get(dt)
        if c is None:
            c = (
                np.exp(-0.5 * dt / self.tau_up),
                np.exp(-dt / self.tau_up),
                np.exp(-0.5 * dt / self.tau_down),
                np.exp(-dt / self.tau_down),
            )
            self._dt_cache[dt] = c
        return c


@dataclass(frozen=True)
class BatchState:
    """States of N vehicles.

    Attributes:
        y: ``(17, N)`` float64, component-major (see module docstring). Treat as read-only.
        on_ground: ``(N,)`` bool, resting on the ground plane.
        time: simulation time, s (common to the batch).
    """

    y: F64
    on_ground: NDArray[np.bool_]
    time: float = 0.0

    @property
    def n(self) -> int:
        """Number of vehicles."""
        return int(self.y.shape[1])

    @property
    def position(self) -> F64:
        """``(N, 3)`` m, world NED (a view)."""
        return self.y[_P].T

    @property
    def velocity(self) -> F64:
        """``(N, 3)`` m/s, world NED (a view)."""
        return self.y[_V].T

    @property
    def q(self) -> F64:
        """``(N, 4)`` attitude body -> world, ``(w, x, y, z)`` (a view)."""
        return self.y[_Q].T

    @property
    def w_body(self) -> F64:
        """``(N, 3)`` body rates, rad/s, FRD (a view)."""
        return self.y[_W].T

    @property
    def rotor_speed(self) -> F64:
        """``(N, 4)`` rotor speeds, rad/s (a view)."""
        return self.y[_R].T

    @classmethod
    def from_states(cls, states: Sequence[State]) -> BatchState:
        """Stack single-vehicle states (their times must agree)."""
        y = np.empty((ROWS, len(states)))
        for i, s in enumerate(states):
            y[:, i] = (*s.position, *s.velocity, *s.q, *s.w_body, *s.rotor_speed)
        t = states[0].time
        return cls(y, np.array([s.on_ground for s in states], dtype=bool), t)

    def state(self, i: int) -> State:
        """Vehicle ``i`` as a single-vehicle :class:`State`."""
        c = [float(x) for x in self.y[:, i]]
        return State(
            position=(c[0], c[1], c[2]),
            velocity=(c[3], c[4], c[5]),
            q=(c[6], c[7], c[8], c[9]),
            w_body=(c[10], c[11], c[12]),
            rotor_speed=(c[13], c[14], c[15], c[16]),
            on_ground=bool(self.on_ground[i]),
            time=self.time,
        )


def _rows(x: ArrayLike | None, n: int, k: int) -> F64 | None:
    """A per-vehicle vector input ((k,) shared or (N, k)) as component-major rows (k, N)."""
    if x is None:
        return None
    a = np.asarray(x, dtype=np.float64)
    if a.shape == (k,):
        if not np.any(a):
            return None
        return np.repeat(a[:, None], n, axis=1)
    if a.shape != (n, k):
        raise ValueError(f"expected shape ({k},) or ({n}, {k}), got {a.shape}")
    if not np.any(a):
        return None
    return np.ascontiguousarray(a.T)


def _matvec(M: F64, nz: list[list[bool]], x0: F64, x1: F64, x2: F64) -> tuple[F64, F64, F64]:
    """Per-vehicle ``M @ x`` with ``M`` ``(3, 3, N)``, skipping entries zero batch-wide."""
    xs = (x0, x1, x2)
    out = []
    for i in range(3):
        acc = M[i, i] * xs[i]
        for j in range(3):
            if j != i and nz[i][j]:
                acc += M[i, j] * xs[j]
        out.append(acc)
    return out[0], out[1], out[2]


def step_batch(
    params: BatchVehicles,
    state: BatchState,
    motor_commands: ArrayLike,
    dt: float,
    *,
    armed: bool | ArrayLike = True,
    stand: bool | ArrayLike = False,
    external_force_world: ArrayLike | None = None,
    external_torque_body: ArrayLike | None = None,
    wind_world: ArrayLike | None = None,
) -> BatchState:
    """Advance all N vehicles by ``dt`` s; the model of :func:`sitl.dynamics.step`.

    Args:
        params: per-vehicle parameters (N slots).
        state: current batch state.
        motor_commands: ``(N, 4)`` (or ``(4,)`` for all) normalized commands, clamped to [0, 1].
        dt: step, s.
        armed: bool or ``(N,)`` bool; disarmed rotors spin down to 0, commands ignored.
        stand: bool or ``(N,)`` bool: attitude test stand (centre of mass pinned, no ground).
        external_force_world: ``(3,)`` or ``(N, 3)`` N, world NED.
        external_torque_body: ``(3,)`` or ``(N, 3)`` N*m, body FRD.
        wind_world: ``(3,)`` or ``(N, 3)`` m/s, world NED.

    Raises:
        ValueError: on a non-positive ``dt`` or mismatched shapes.
    """
    if not (math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
    n = params.n
    y = state.y
    if y.shape != (ROWS, n):
        raise ValueError(f"state has shape {y.shape}, expected ({ROWS}, {n})")
    h = float(dt)
    h2 = 0.5 * h
    h6 = h / 6.0

    # ---- motors ----
    u = np.asarray(motor_commands, dtype=np.float64)
    if u.shape == (4,):
        u = np.broadcast_to(u[:, None], (4, n))
    elif u.shape == (n, 4):
        u = u.T
    else:
        raise ValueError(f"motor_commands must be (4,) or ({n}, 4), got {u.shape}")
    target = params.idle + params.span * np.clip(u, 0.0, 1.0)
    if armed is not True:
        arm = np.asarray(armed, dtype=bool)
        target = np.where(arm, target, 0.0)
    o = y[_R]
    e = o - target
    up = e <= 0.0
    eh_up, ef_up, eh_dn, ef_dn = params.lag_factors(h)
    om_mid = target + e * np.where(up, eh_up, eh_dn)
    om_end = target + e * np.where(up, ef_up, ef_dn)

    F = _rows(external_force_world, n, 3)
    TQ = _rows(external_torque_body, n, 3)
    WD = _rows(wind_world, n, 3)
    ax, ay, az = params.ax, params.ay, params.az

    def wrench(om: F64) -> tuple[F64, F64, F64, F64]:
        s = om * om
        T = params.kf_m * (s[0] + s[1] + s[2] + s[3])
        tx = ax[0] * s[0] + ax[1] * s[1] + ax[2] * s[2] + ax[3] * s[3]
        ty = ay[0] * s[0] + ay[1] * s[1] + ay[2] * s[2] + ay[3] * s[3]
        tz = az[0] * s[0] + az[1] * s[1] + az[2] * s[2] + az[3] * s[3]
        if TQ is not None:
            tx += TQ[0]
            ty += TQ[1]
            tz += TQ[2]
        return T, tx, ty, tz

    Ta, txa, tya, tza = wrench(o)
    Tb, txb, tyb, tzb = wrench(om_mid)
    Tc, txc, tyc, tzc = wrench(om_end)

    J, Jnz, I, Inz, ca = params.J, params._jnz, params.I, params._inz, params.ca
    damp = bool(np.any(ca != 0.0))

    def rot(
        qw: F64, qx: F64, qy: F64, qz: F64, wx: F64, wy: F64, wz: F64, tx: F64, ty: F64, tz: F64
    ) -> tuple[F64, F64, F64, F64, F64, F64, F64]:
        hx, hy, hz = _matvec(J, Jnz, wx, wy, wz)
        mx = tx - (wy * hz - wz * hy)
        my = ty - (wz * hx - wx * hz)
        mz = tz - (wx * hy - wy * hx)
        if damp:
            mx -= ca * wx
            my -= ca * wy
            mz -= ca * wz
        dwx, dwy, dwz = _matvec(I, Inz, mx, my, mz)
        dqw = -0.5 * (qx * wx + qy * wy + qz * wz)
        dqx = 0.5 * (qw * wx + qy * wz - qz * wy)
        dqy = 0.5 * (qw * wy - qx * wz + qz * wx)
        dqz = 0.5 * (qw * wz + qx * wy - qy * wx)
        return dqw, dqx, dqy, dqz, dwx, dwy, dwz

    qw, qx, qy, qz = y[6], y[7], y[8], y[9]
    wx, wy, wz = y[10], y[11], y[12]
    k1 = rot(qw, qx, qy, qz, wx, wy, wz, txa, tya, tza)
    b2 = (qw + h2 * k1[0], qx + h2 * k1[1], qy + h2 * k1[2], qz + h2 * k1[3])
    k2 = rot(*b2, wx + h2 * k1[4], wy + h2 * k1[5], wz + h2 * k1[6], txb, tyb, tzb)
    b3 = (qw + h2 * k2[0], qx + h2 * k2[1], qy + h2 * k2[2], qz + h2 * k2[3])
    k3 = rot(*b3, wx + h2 * k2[4], wy + h2 * k2[5], wz + h2 * k2[6], txb, tyb, tzb)
    b4 = (qw + h * k3[0], qx + h * k3[1], qy + h * k3[2], qz + h * k3[3])
    k4 = rot(*b4, wx + h * k3[4], wy + h * k3[5], wz + h * k3[6], txc, tyc, tzc)

    out = np.empty_like(y)
    for r, base in enumerate((qw, qx, qy, qz, wx, wy, wz)):
        out[6 + r] = base + h6 * (k1[r] + 2.0 * (k2[r] + k3[r]) + k4[r])
    qn = out[_Q]
    qn *= 1.0 / np.sqrt(qn[0] * qn[0] + qn[1] * qn[1] + qn[2] * qn[2] + qn[3] * qn[3])
    out[_R] = om_end

    # ---- translation ----
    ux, uy, uz = y[3], y[4], y[5]
    cl = params.cl_m
    drag = bool(np.any(cl != 0.0))
    if F is not None:
        gx = F[0] * params.inv_m
        gy = F[1] * params.inv_m
        gz = F[2] * params.inv_m + GRAVITY
    else:
        gx = gy = None
        gz = GRAVITY

    def acc(
        T: F64, bw: F64, bx: F64, by: F64, bz: F64, vx: F64, vy: F64, vz: F64
    ) -> tuple[F64, F64, F64]:
        a_x = -T * 2.0 * (bx * bz + bw * by)
        a_y = -T * 2.0 * (by * bz - bw * bx)
        a_z = -T * (bw * bw - bx * bx - by * by + bz * bz)
        if drag:
            if WD is not None:
                a_x -= cl * (vx - WD[0])
                a_y -= cl * (vy - WD[1])
                a_z -= cl * (vz - WD[2])
            else:
                a_x -= cl * vx
                a_y -= cl * vy
                a_z -= cl * vz
        if gx is not None:
            a_x += gx
            a_y += gy
        a_z += gz
        return a_x, a_y, a_z

    a1 = acc(Ta, qw, qx, qy, qz, ux, uy, uz)
    v2 = (ux + h2 * a1[0], uy + h2 * a1[1], uz + h2 * a1[2])
    a2 = acc(Tb, *b2, *v2)
    v3 = (ux + h2 * a2[0], uy + h2 * a2[1], uz + h2 * a2[2])
    a3 = acc(Tb, *b3, *v3)
    v4 = (ux + h * a3[0], uy + h * a3[1], uz + h * a3[2])
    a4 = acc(Tc, *b4, *v4)
    vel0 = (ux, uy, uz)
    for r in range(3):
        out[r] = y[r] + h6 * (vel0[r] + 2.0 * (v2[r] + v3[r]) + v4[r])
        out[3 + r] = vel0[r] + h6 * (a1[r] + 2.0 * (a2[r] + a3[r]) + a4[r])

    # ---- stand and ground ----
    on_ground = np.zeros(n, dtype=bool)
    if stand is not False:
        st = np.broadcast_to(np.asarray(stand, dtype=bool), (n,))
        if st.any():
            out[0:3, st] = y[0:3, st]
            out[3:6, st] = 0.0
        free = ~st
    else:
        free = None
    contact = out[2] >= 0.0
    if free is not None:
        contact &= free
    if contact.any():
        out[0:2, contact] = y[0:2, contact]  # no slip: x, y held over the step
        out[2, contact] = 0.0
        out[3:6, contact] = 0.0
        out[10:13, contact] = 0.0
        held = contact & state.on_ground
        if held.any():
            out[6:10, held] = y[6:10, held]
        on_ground = contact
    return BatchState(out, on_ground, state.time + h)
