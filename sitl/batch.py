"""The dynamics of :mod:`sitl.dynamics` vectorized over N vehicles (numpy, structure of arrays).

Each vehicle has its own parameters (:class:`BatchVehicles`), commands, arming, stand flag and
disturbances. The model, the frames (world NED, body FRD, ``q`` body -> world, scalar first)
and the units (SI) are exactly those of :func:`sitl.dynamics.step`; a batch step agrees with N
single-vehicle steps to rounding (tests check 1e-9). For Monte Carlo runs and gain sweeps.

State layout: one component-major array ``y`` of shape ``(17, N)`` (rows: position x, y, z;
velocity x, y, z; q w, x, y, z; body rates x, y, z; rotor speeds 1..4), so every row is a
contiguous vector of N values; the ``(N, k)`` properties are views of it.

How the step is kept cheap (about 110 numpy calls per step whatever N is, about 300 passes
over rows of N floats; figures in docs/BENCHMARKS.md "Physics step rate"):

- Every intermediate lives in work buffers allocated once per :class:`BatchVehicles` (and per
  thread) and written with ``out=``; only the returned state is a new array.
- A parameter that every vehicle shares is held as one float, not a row. When the batch shares
  a rotor layout, the rotor wrench at all three stage times is one ``matmul``; with shared time
  constants the motor lag of both times is another.
- Each RK4 stage forms the products ``q_i w_j``, ``w_i w_j`` and ``q_i q_j`` elementwise; ``q_dot``,
  ``w_dot`` (the gyroscopic term is a quadratic form in ``w`` when the inertia is shared) and
  the thrust direction ``R(q) e_z`` are then small matmuls over those rows, which BLAS does far
  faster than the equivalent chain of elementwise passes.
- The motor lag factor is picked without a branch (``np.where`` on a random mask is slow).
- Translation is linear in the velocity once the four stage thrust vectors are known, so the
  RK4 of ``(p, v)`` is applied in closed form: coefficients of ``v`` and of each stage's force
  are precomputed per ``dt`` (the same RK4, summed in another order).
"""

from __future__ import annotations

import dataclasses
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sitl.dynamics import State
from sitl.vehicle import GRAVITY, Vehicle, inverse_inertia

F64 = NDArray[np.float64]
Param = float | F64
"""A per-vehicle parameter: one float when the whole batch shares it, else an ``(N,)`` row."""

_P = slice(0, 3)
_V = slice(3, 6)
_Q = slice(6, 10)
_W = slice(10, 13)
_R = slice(13, 17)
ROWS = 17


def _shared(a: F64) -> Param:
    """``a`` (``(N,)``) as one float when every vehicle has the same value, else ``a`` itself."""
    return float(a[0]) if bool(np.all(a == a[0])) else a


@dataclass(frozen=True)
class _DtConstants:
    """Constants of one ``dt`` (floats when shared by the batch, else ``(N,)`` rows)."""

    eh_up: Param  # exp(-dt/2/tau_up)
    ef_up: Param  # exp(-dt/tau_up)
    eh_dn: Param
    ef_dn: Param
    # Translation RK4 in closed form: v' = f_i - c v at the four stages (f_i the non-drag
    # acceleration), so v_new = alpha v + sum beta_i f_i and p_new = p + gamma v + sum delta_i f_i.
    alpha: Param
    gamma: Param
    beta: F64  # (4,) or (4, N)
    delta: F64  # (4,) or (4, N); delta[3] == 0
    beta_sum: Param
    delta_sum: Param
    coef: F64 | None  # (2, 4) = -[beta; delta] when the drag is shared (for one matmul)
    lag: F64 | None  # (2, 3) [[eh_up, eh_dn, 1], [ef_up, ef_dn, 1]] when tau is shared
    rk4: F64  # (1, 4): RK4 weights h/6, h/3, h/3, h/6


def _linear_rk4(c: Param, h: float) -> tuple[F64, F64]:
    """Coefficients of RK4 on ``v' = f_i - c v``, ``p' = v`` over ``(v, f_1, .., f_4)``.

    Returns ``(vn, dp)``, each ``(5,)`` (shared ``c``) or ``(5, N)``: ``v_new = vn . (v, f)`` and
    ``p_new - p = dp . (v, f)``. It runs the very recurrence of :func:`sitl.dynamics.step` on the
    basis vectors, so it is that RK4, not an approximation of it.
    """
    cc = np.asarray(c, dtype=np.float64)
    e = np.eye(5).reshape((5, 5) + (1,) * cc.ndim)
    h2 = 0.5 * h
    h6 = h / 6.0
    v1 = e[0]
    a1 = e[1] - cc * v1
    v2 = v1 + h2 * a1
    a2 = e[2] - cc * v2
    v3 = v1 + h2 * a2
    a3 = e[3] - cc * v3
    v4 = v1 + h * a3
    a4 = e[4] - cc * v4
    vn = v1 + h6 * (a1 + 2.0 * (a2 + a3) + a4)
    dp = h6 * (v1 + 2.0 * (v2 + v3) + v4)
    shape = (5,) + cc.shape
    return np.broadcast_to(vn, shape).copy(), np.broadcast_to(dp, shape).copy()


def _rate_map(J: F64, Jinv: F64, ca: float) -> F64:
    """``(3, 9)`` ``M`` with ``w_dot - J^-1 tau = M @ (wx^2, wy^2, wz^2, wx wy, wx wz, wy wz, w)``.

    That is ``-J^-1 (w x J w) - ca J^-1 w``: the gyroscopic term is a quadratic form in ``w``.
    """
    eps = np.zeros((3, 3, 3))
    eps[0, 1, 2] = eps[1, 2, 0] = eps[2, 0, 1] = 1.0
    eps[0, 2, 1] = eps[2, 1, 0] = eps[1, 0, 2] = -1.0
    # (w x J w)_i = sum_jl C[i, j, l] w_j w_l with C[i, j, l] = sum_k eps[i, j, k] J[k, l]
    C = np.einsum("ijk,kl->ijl", eps, J)
    pairs = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
    Cs = np.array(
        [[C[i, j, l] + (C[i, l, j] if j != l else 0.0) for j, l in pairs] for i in range(3)]
    )
    return np.ascontiguousarray(np.hstack((-Jinv @ Cs, -ca * Jinv)))


def _qdot_map() -> F64:
    """``(4, 12)`` ``B`` with ``q_dot = B @ (q_i w_j for i in w, x, y, z for j in x, y, z)``."""
    B = np.zeros((4, 12))
    for i in range(4):
        for j in range(3):
            a = np.zeros(4)
            a[i] = 1.0
            b = np.zeros(4)
            b[1 + j] = 1.0
            # 0.5 * a * b (Hamilton, scalar first)
            B[:, 3 * i + j] = 0.5 * np.array(
                [
                    a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
                    a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
                    a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
                    a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
                ]
            )
    return B


_QDOT = _qdot_map()
# R(q) e_z (unnormalized q, as sitl.dynamics) from (ww, xx, yy, zz, xz, yz, wy, wx)
_THRUST_DIR = np.array(
    [
        [0.0, 0.0, 0.0, 0.0, 2.0, 0.0, 2.0, 0.0],
        [0.0, 0.0, 0.0, 0.0, 0.0, 2.0, 0.0, -2.0],
        [1.0, -1.0, -1.0, 1.0, 0.0, 0.0, 0.0, 0.0],
    ]
)


class _Work:
    """Work buffers for one batch size (reused across steps; one set per thread)."""

    def __init__(self, n: int) -> None:
        e = np.empty
        # speed minus target split into its <= 0 and > 0 parts, then the target itself
        self.en = e((3, 4, n))
        self.om = e((2, 4, n))  # rotor speeds at t0 + h/2 and t0 + h
        self.sq = e((3, 4, n))  # omega^2 at the three stage times
        self.wr = e((3, 4, n))  # (thrust per kg, torque x, y, z) at the three stage times
        self.itau = e((3, 3, n))  # J^-1 torque at the three stage times (shared inertia)
        # Stage products and state: q_i w_j (12), wx^2 wy^2 wz^2 wx.wy wx.wz wy.wz (6), then
        # the stage state itself, w (3) and q (4): the derivative is a matmul of these rows.
        self.pr1 = e((25, n))  # stage 1; its state rows are (w, q) at t0
        self.pr = e((25, n))  # stages 2..4
        self.qq = e((8, n))  # ww xx yy zz xz yz wy wx of the stage quaternion
        self.inc = e((7, n))  # RK4 increment of (w, q)
        self.kk = e((28, n))  # the four stage derivatives, each (w_dot, q_dot)
        self.td = e((4, 3, n))  # thrust acceleration T R(q) e_z at the four stages (sign +)
        self.vp = e((2, 3 * n))
        self.t3 = e((3, n))
        self.t4 = e((4, n))
        self.big = e((3, 4, n))  # per-vehicle rotor layout path


def _matvec_into(M: F64, nz: list[list[bool]], x: F64, out: F64, tmp: F64) -> None:
    """``out[i] = sum_j M[i, j] * x[j]`` per vehicle, ``M`` ``(3, 3, N)``; skips zero entries."""
    for i in range(3):
        first = True
        for j in range(3):
            if not nz[i][j]:
                continue
            if first:
                np.multiply(M[i, j], x[j], out=out[i])
                first = False
            else:
                np.multiply(M[i, j], x[j], out=tmp)
                out[i] += tmp
        if first:  # cannot happen for a positive-definite tensor; kept total
            out[i] = 0.0


class BatchVehicles:
    """Per-vehicle parameters as arrays of length N (rows for the 3x3 tensors).

    Build with :meth:`from_vehicles`. Immutable after construction; constants that depend on
    ``dt`` are cached per ``dt``. Work buffers for :func:`step_batch` are kept here, one set per
    thread, so steps with the same parameters in different threads do not share them.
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

        # ---- what the batch shares (one float or one small matrix instead of N columns) ----
        self._kf_m_s = _shared(self.kf_m)
        self._cl_m_s = _shared(self.cl_m)
        self._inv_m_s = _shared(self.inv_m)
        self._ca_s = _shared(self.ca)
        self._idle_s = _shared(self.idle)
        self._span_s = _shared(self.span)
        self._tau_up_s = _shared(self.tau_up)
        self._tau_dn_s = _shared(self.tau_down)
        self._damp = bool(np.any(self.ca != 0.0))
        self._drag = bool(np.any(self.cl_m != 0.0))
        # Rotor layout shared: rows (thrust per kg [or 1 per rotor], torque x, y, z) x 4 rotors.
        self._mix: F64 | None = None
        if all(bool(np.all(a == a[:, :1])) for a in (self.ax, self.ay, self.az)):
            k = self._kf_m_s if isinstance(self._kf_m_s, float) else 1.0
            self._mix = np.array(
                [[k] * 4, self.ax[:, 0], self.ay[:, 0], self.az[:, 0]], dtype=np.float64
            )
        # Inertia and angular drag shared: J^-1 (3, 3) and the rate-derivative map (3, 9).
        self._Im: F64 | None = None
        self._Mw: F64 | None = None
        if (
            bool(np.all(self.J == self.J[:, :, :1]))
            and bool(np.all(self.I == self.I[:, :, :1]))
            and isinstance(self._ca_s, float)
        ):
            self._Im = np.ascontiguousarray(self.I[:, :, 0])
            self._Mw = _rate_map(self.J[:, :, 0], self._Im, self._ca_s)
        self._consts: dict[float, _DtConstants] = {}
        self._local = threading.local()

    def __getstate__(self) -> dict[str, Any]:
        d = self.__dict__.copy()
        del d["_local"]  # work buffers are per process and thread
        return d

    def __setstate__(self, d: dict[str, Any]) -> None:
        self.__dict__.update(d)
        self._local = threading.local()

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

    def _dt_constants(self, dt: float) -> _DtConstants:
        """Everything :func:`step_batch` needs that depends on ``dt`` only (cached)."""
        c = self._consts.get(dt)
        if c is not None:
            return c

        def lag(tau: Param, f: float) -> Param:
            if isinstance(tau, float):
                return math.exp(-f * dt / tau)  # as sitl.dynamics computes it
            return np.exp(-f * dt / tau)

        vn, dp = _linear_rk4(self._cl_m_s, dt)
        shared = isinstance(self._cl_m_s, float)
        beta, delta = vn[1:5], dp[1:5]

        def one(a: F64) -> Param:
            return float(a) if shared else a

        c = _DtConstants(
            eh_up=lag(self._tau_up_s, 0.5),
            ef_up=lag(self._tau_up_s, 1.0),
            eh_dn=lag(self._tau_dn_s, 0.5),
            ef_dn=lag(self._tau_dn_s, 1.0),
            alpha=one(vn[0]),
            gamma=one(dp[0]),
            beta=beta,
            delta=delta,
            beta_sum=one(beta.sum(axis=0)),
            delta_sum=one(delta.sum(axis=0)),
            coef=-np.stack((beta, delta)) if shared else None,
            lag=None,
            rk4=np.array([[dt / 6.0, dt / 3.0, dt / 3.0, dt / 6.0]]),
        )
        if isinstance(c.eh_up, float) and isinstance(c.eh_dn, float):
            lag_m = np.array([[c.eh_up, c.eh_dn, 1.0], [c.ef_up, c.ef_dn, 1.0]])
            c = dataclasses.replace(c, lag=lag_m)
        self._consts[dt] = c
        return c

    def _work(self) -> _Work:
        w: _Work | None = getattr(self._local, "work", None)
        if w is None:
            w = _Work(self.n)
            self._local.work = w
        return w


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
    """A per-vehicle vector input ((k,) shared or (N, k)) as component-major rows.

    ``(k, N)``, or ``(k, 1)`` for a shared value (it broadcasts); ``None`` when all zero.
    """
    if x is None:
        return None
    a = np.asarray(x, dtype=np.float64)
    if a.shape == (k,):
        if not np.any(a):
            return None
        return a[:, None].copy()
    if a.shape != (n, k):
        raise ValueError(f"expected shape ({k},) or ({n}, {k}), got {a.shape}")
    if not np.any(a):
        return None
    return np.ascontiguousarray(a.T)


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

    Returns:
        The new state (a new array; ``state`` is not modified).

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
    u = np.asarray(motor_commands, dtype=np.float64)
    if u.shape == (4,):
        u = u[:, None]
    elif u.shape == (n, 4):
        u = u.T
    else:
        raise ValueError(f"motor_commands must be (4,) or ({n}, 4), got {u.shape}")
    F = _rows(external_force_world, n, 3)
    TQ = _rows(external_torque_body, n, 3)
    WD = _rows(wind_world, n, 3)
    all_stand = stand is True or bool(np.all(np.asarray(stand, dtype=bool)))
    if stand is not False and stand is not True:
        st = np.broadcast_to(np.asarray(stand, dtype=bool), (n,))
    else:
        st = None

    c = params._dt_constants(h)
    w = params._work()
    out = np.empty_like(y)
    t3, t4 = w.t3, w.t4

    # ---- motors: exact first-order lag; speeds at t0, t0 + h/2, t0 + h ----
    # The lag factor depends on the sign of (speed - target); splitting that difference into
    # its <= 0 and > 0 parts (one of them exactly 0) applies both factors without a branch.
    en, om = w.en, w.om
    tg = en[2]
    np.clip(u, 0.0, 1.0, out=tg)
    tg *= params._span_s
    tg += params._idle_s
    if armed is not True:
        tg *= np.asarray(armed, dtype=bool)  # disarmed: target 0
    o = y[_R]
    np.subtract(o, tg, out=en[1])
    np.minimum(en[1], 0.0, out=en[0])
    en[1] -= en[0]
    if c.lag is not None:  # om = target + (speed - target) * factor, for both times at once
        np.matmul(c.lag, en.reshape(3, 4 * n), out=om.reshape(2, 4 * n))
    else:
        for r, (fu, fd) in enumerate(((c.eh_up, c.eh_dn), (c.ef_up, c.ef_dn))):
            np.multiply(en[0], fu, out=om[r])
            np.multiply(en[1], fd, out=t4)
            om[r] += t4
        om += tg
    out[_R] = om[1]

    # ---- rotor wrench at the three stage times: wr[s] = (thrust/kg, torque x, y, z) ----
    sq, wr = w.sq, w.wr
    np.multiply(o, o, out=sq[0])
    np.multiply(om, om, out=sq[1:3])
    if params._mix is not None:
        np.matmul(params._mix, sq, out=wr)
        if not isinstance(params._kf_m_s, float):
            wr[:, 0] *= params.kf_m
    else:
        np.sum(sq, axis=1, out=wr[:, 0])
        wr[:, 0] *= params.kf_m
        for j, a in enumerate((params.ax, params.ay, params.az)):
            np.multiply(sq, a, out=w.big)
            np.sum(w.big, axis=1, out=wr[:, 1 + j])
    if TQ is not None:
        wr[:, 1:4] += TQ
    Mw = params._Mw
    if Mw is not None:
        assert params._Im is not None
        np.matmul(params._Im, wr[:, 1:4], out=w.itau)
    translate = not all_stand

    # ---- rotation RK4 on (q, w), with the stage thrust vectors for the translation ----
    # Each stage: products q_i w_j and w_i w_j (elementwise), then q_dot and w_dot as small
    # matmuls over those rows; the stage thrust direction likewise from the products q_i q_j.
    qq, kk, td = w.qq, w.kk, w.td
    base = w.pr1[18:25]  # (w, q) at t0
    base[0:3] = y[_W]
    base[3:7] = y[_Q]
    xs = w.pr[18:25]  # stage state (w, q) of stages 2..4
    stage_torque = (0, 1, 1, 2)  # which wrench time each RK4 stage uses
    for s in range(4):
        pr = w.pr1 if s == 0 else w.pr
        W, Q = pr[18:21], pr[21:25]
        k = kk[7 * s : 7 * s + 7]
        ts = stage_torque[s]
        for i in range(4):
            np.multiply(W, Q[i], out=pr[3 * i : 3 * i + 3])
        np.multiply(W, W, out=pr[12:15])
        np.multiply(W[1:3], W[0], out=pr[15:17])
        np.multiply(W[1], W[2], out=pr[17])
        if Mw is not None:
            np.matmul(Mw, pr[12:21], out=k[0:3])
            k[0:3] += w.itau[ts]
        else:
            _rate_dot_general(params, W, wr[ts, 1:4], k[0:3], t3, t4)
        np.matmul(_QDOT, pr[0:12], out=k[3:7])
        if translate:
            np.multiply(Q, Q, out=qq[0:4])
            np.multiply(Q[1:3], Q[3], out=qq[4:6])  # xz, yz
            np.multiply(Q[2:0:-1], Q[0], out=qq[6:8])  # wy, wx
            np.matmul(_THRUST_DIR, qq, out=td[s])
            td[s] *= wr[ts, 0]
        if s < 3:
            np.multiply(k, h if s == 2 else h2, out=xs)
            xs += base
    inc = w.inc
    np.matmul(c.rk4, kk.reshape(4, 7 * n), out=inc.reshape(1, 7 * n))
    np.add(y[_Q], inc[3:7], out=out[_Q])
    np.add(y[_W], inc[0:3], out=out[_W])
    qn = out[_Q]
    np.multiply(qn, qn, out=t4)
    nrm = np.sum(t4, axis=0, out=t3[0])
    np.sqrt(nrm, out=nrm)
    np.divide(1.0, nrm, out=nrm)
    qn *= nrm

    # ---- translation: RK4 of the linear v' = f_i - c v in closed form ----
    v0 = y[_V]
    if translate:
        vp = w.vp
        tdf = w.td.reshape(4, 3 * n)
        if c.coef is not None:
            np.matmul(c.coef, tdf, out=vp)
        else:
            for r, cf in enumerate((c.beta, c.delta)):
                np.multiply(tdf[0].reshape(3, n), cf[0], out=vp[r].reshape(3, n))
                for i in range(1, 4 - r):
                    np.multiply(w.td[i], cf[i], out=t3)
                    vp[r].reshape(3, n)[...] += t3
                np.negative(vp[r], out=vp[r])
        vpv = vp.reshape(2, 3, n)
        vn, pn = out[_V], out[_P]
        np.multiply(v0, c.alpha, out=vn)
        vn += vpv[0]
        np.multiply(v0, c.gamma, out=pn)
        pn += vpv[1]
        pn += y[_P]
        # constant accelerations: gravity, external force, drag of the wind
        gc: F64 | None = None
        if F is not None:
            gc = F * params._inv_m_s
        if WD is not None and params._drag:
            wdc = WD * params._cl_m_s
            gc = wdc if gc is None else gc + wdc
        if gc is None:
            vn[2] += c.beta_sum * GRAVITY
            pn[2] += c.delta_sum * GRAVITY
        else:
            gc = np.array(np.broadcast_to(gc, (3, n)))
            gc[2] += GRAVITY
            vn += gc * c.beta_sum
            pn += gc * c.delta_sum
    else:
        out[_P] = y[_P]
        out[_V] = 0.0

    # ---- stand and ground ----
    on_ground = np.zeros(n, dtype=bool)
    free: NDArray[np.bool_] | None = None
    if st is not None:
        if st.any():
            out[0:3, st] = y[0:3, st]
            out[3:6, st] = 0.0
        free = ~st
    if all_stand:
        return BatchState(out, on_ground, state.time + h)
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


def _rate_dot_general(params: BatchVehicles, W: F64, tau: F64, out: F64, t3: F64, t4: F64) -> None:
    """``out = J^-1 (tau - w x J w - ca w)`` with per-vehicle inertia (rows ``(3, N)``)."""
    hj = t4[0:3]
    _matvec_into(params.J, params._jnz, W, hj, t4[3])
    m = t3
    np.multiply(W[1], hj[2], out=m[0])
    np.multiply(W[2], hj[1], out=t4[3])
    m[0] -= t4[3]
    np.multiply(W[2], hj[0], out=m[1])
    np.multiply(W[0], hj[2], out=t4[3])
    m[1] -= t4[3]
    np.multiply(W[0], hj[1], out=m[2])
    np.multiply(W[1], hj[0], out=t4[3])
    m[2] -= t4[3]
    np.subtract(tau, m, out=m)
    if params._damp:
        np.multiply(W, params._ca_s, out=hj)
        m -= hj
    _matvec_into(params.I, params._inz, m, out, t4[3])
