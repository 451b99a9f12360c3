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
        acc = M[i, 0] * x0 if nz[i][0] else None
        for j in (1, 2):
            if nz[i][j]:
                if acc is None:
                    acc = M[i, j] * xs[j]
                else:
                    acc += M[i, j] * xs[j]
        assert acc is not None  # the diagonal of a positive-definite tensor is non-zero
        out.append(acc)
    return out[0], out[1], out[2]


def _axpy(a: float, x: F64, y: F64) -> F64:
    """``y + a * x`` with one temporary."""
    t = x * a
    t += y
    return t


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

    # Rotor wrench at the three stage times at once: S is (3 stages, 4 rotors, N).
    S = np.stack((o, om_mid, om_end))
    S *= S
    thrust = S.sum(axis=1)
    thrust *= params.kf_m
    tqx = (params.ax * S).sum(axis=1)
    tqy = (params.ay * S).sum(axis=1)
    tqz = (params.az * S).sum(axis=1)
    if TQ is not None:
        tqx += TQ[0]
        tqy += TQ[1]
        tqz += TQ[2]
    Ta, Tb, Tc = thrust
    txa, txb, txc = tqx
    tya, tyb, tyc = tqy
    tza, tzb, tzc = tqz

    J, Jnz, I, Inz, ca = params.J, params._jnz, params.I, params._inz, params.ca
    damp = bool(np.any(ca != 0.0))

    def rot(
        qw: F64, qx: F64, qy: F64, qz: F64, wx: F64, wy: F64, wz: F64, tx: F64, ty: F64, tz: F64
    ) -> tuple[F64, F64, F64, F64, F64, F64, F64]:
        hx, hy, hz = _matvec(J, Jnz, wx, wy, wz)
        # m = tau - w x (J w) - c w, built in place on fresh temporaries
        mx = wz * hy
        mx -= wy * hz
        mx += tx
        my = wx * hz
        my -= wz * hx
        my += ty
        mz = wy * hx
        mz -= wx * hy
        mz += tz
        if damp:
            mx -= ca * wx
            my -= ca * wy
            mz -= ca * wz
        dwx, dwy, dwz = _matvec(I, Inz, mx, my, mz)
        # q_dot = 0.5 q (0, w), with the 0.5 folded into half rates
        hwx = 0.5 * wx
        hwy = 0.5 * wy
        hwz = 0.5 * wz
        dqw = qx * hwx
        dqw += qy * hwy
        dqw += qz * hwz
        np.negative(dqw, out=dqw)
        dqx = qw * hwx
        dqx += qy * hwz
        dqx -= qz * hwy
        dqy = qw * hwy
        dqy -= qx * hwz
        dqy += qz * hwx
        dqz = qw * hwz
        dqz += qx * hwy
        dqz -= qy * hwx
        return dqw, dqx, dqy, dqz, dwx, dwy, dwz

    qw, qx, qy, qz = y[6], y[7], y[8], y[9]
    wx, wy, wz = y[10], y[11], y[12]
    k1 = rot(qw, qx, qy, qz, wx, wy, wz, txa, tya, tza)
    b2 = (_axpy(h2, k1[0], qw), _axpy(h2, k1[1], qx), _axpy(h2, k1[2], qy), _axpy(h2, k1[3], qz))
    k2 = rot(*b2, _axpy(h2, k1[4], wx), _axpy(h2, k1[5], wy), _axpy(h2, k1[6], wz), txb, tyb, tzb)
    b3 = (_axpy(h2, k2[0], qw), _axpy(h2, k2[1], qx), _axpy(h2, k2[2], qy), _axpy(h2, k2[3], qz))
    k3 = rot(*b3, _axpy(h2, k2[4], wx), _axpy(h2, k2[5], wy), _axpy(h2, k2[6], wz), txb, tyb, tzb)
    b4 = (_axpy(h, k3[0], qw), _axpy(h, k3[1], qx), _axpy(h, k3[2], qy), _axpy(h, k3[3], qz))
    k4 = rot(*b4, _axpy(h, k3[4], wx), _axpy(h, k3[5], wy), _axpy(h, k3[6], wz), txc, tyc, tzc)

    out = np.empty_like(y)
    for r, base in enumerate((qw, qx, qy, qz, wx, wy, wz)):
        acc_r = k2[r] + k3[r]
        acc_r *= 2.0
        acc_r += k1[r]
        acc_r += k4[r]
        acc_r *= h6
        np.add(base, acc_r, out=out[6 + r])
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
        nT2 = -2.0 * T
        a_x = bx * bz
        a_x += bw * by
        a_x *= nT2
        a_y = by * bz
        a_y -= bw * bx
        a_y *= nT2
        a_z = bw * bw
        a_z -= bx * bx
        a_z -= by * by
        a_z += bz * bz
        a_z *= T
        np.negative(a_z, out=a_z)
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
    v2 = (_axpy(h2, a1[0], ux), _axpy(h2, a1[1], uy), _axpy(h2, a1[2], uz))
    a2 = acc(Tb, *b2, *v2)
    v3 = (_axpy(h2, a2[0], ux), _axpy(h2, a2[1], uy), _axpy(h2, a2[2], uz))
    a3 = acc(Tb, *b3, *v3)
    v4 = (_axpy(h, a3[0], ux), _axpy(h, a3[1], uy), _axpy(h, a3[2], uz))
    a4 = acc(Tc, *b4, *v4)
    vel0 = (ux, uy, uz)
    for r in range(3):
        acc_r = v2[r] + v3[r]
        acc_r *= 2.0
        acc_r += vel0[r]
        acc_r += v4[r]
        acc_r *= h6
        np.add(y[r], acc_r, out=out[r])
        acc_r = a2[r] + a3[r]
        acc_r *= 2.0
        acc_r += a1[r]
        acc_r += a4[r]
        acc_r *= h6
        np.add(vel0[r], acc_r, out=out[3 + r])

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
