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

Large batches (N >= :data:`NUMBA_MIN_N`) take another road when numba is installed (the optional
extra ``fast``; ``SITL_BATCH_NUMBA=0`` turns it off): a compiled kernel, :func:`_kernel_py`,
that is the scalar code of :func:`sitl.dynamics.make_stepper` run per vehicle in one pass and
without the GIL, on column blocks in parallel threads (about 3x the numpy path's rate on one
core, and the second core adds about 40%). Both roads agree with single-vehicle runs to 1e-9;
the thread split changes no bit of the result.
"""

from __future__ import annotations

import dataclasses
import math
import os
import threading
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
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

MIN_THREAD_COLUMNS = 4096
"""Fewest vehicles per thread when ``step_batch`` picks the thread count itself."""
MAX_AUTO_THREADS = 8


def _usable_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on every platform
        return os.cpu_count() or 1


def _thread_count(n: int, threads: int | None, compiled: bool) -> int:
    """Column blocks for a batch of ``n`` (``threads`` as given to :func:`step_batch`).

    By default only the compiled kernel is split: it runs without the GIL, whereas the numpy
    path (about 110 short numpy calls per block) hands the GIL over at every call, and two
    threads measured slower than one here (3.2 M against 3.9 M vehicle-steps/s at N = 10,000).
    """
    if threads is None:
        if not compiled:
            return 1
        return max(1, min(_usable_cpus(), MAX_AUTO_THREADS, n // MIN_THREAD_COLUMNS))
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads!r}")
    return min(int(threads), n)


_pool: ThreadPoolExecutor | None = None
_pool_lock = threading.Lock()


def _executor(workers: int) -> ThreadPoolExecutor:
    """A process-wide pool of at least ``workers`` threads (grown on demand, never shrunk)."""
    global _pool
    with _pool_lock:
        if _pool is None or _pool._max_workers < workers:
            old = _pool
            _pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="step_batch")
            if old is not None:
                old.shutdown(wait=False)
        return _pool


def _cols(x: Any, sl: slice, n: int) -> Any:
    """Columns ``sl`` of a per-vehicle input (last axis ``n``); shared inputs as they are."""
    if isinstance(x, np.ndarray) and x.ndim >= 1 and x.shape[-1] == n and n > 1:
        return x[..., sl]
    return x


def _shared(a: F64, share: bool = True) -> Param:
    """``a`` (``(N,)``) as one float when every vehicle has the same value, else ``a`` itself."""
    return float(a[0]) if share and bool(np.all(a == a[0])) else a


def _exp_rows(x: F64) -> F64:
    """``exp`` of each value by the C library's ``exp``, as :mod:`sitl.dynamics` computes it.

    numpy's ``exp`` picks a SIMD implementation by CPU, which may differ in the last bit.
    """
    return np.array([math.exp(v) for v in np.asarray(x, dtype=np.float64).ravel()]).reshape(
        np.shape(x)
    )


class _RowMap:
    """``out = M @ x`` over rows of vehicles, as a fixed sequence of elementwise operations.

    A BLAS ``matmul`` sums each column in an order that depends on the number of columns (its
    kernels treat the last columns of a block another way, with or without FMA), so a vehicle's
    result would change in the last bit with the batch it shares a call with: with the thread
    split, a campaign's chunk size, the CPU. Here each output row is its nonzero terms in
    ascending column order, each product and sum rounded once (IEEE), whatever ``N`` is.
    ``x`` is ``(m, ...)``, ``out`` ``(k, ...)`` (rows on the first axis, not aliasing ``x``),
    ``tmp`` shaped like one row.
    """

    __slots__ = ("rows",)

    def __init__(self, M: F64) -> None:
        M = np.asarray(M, dtype=np.float64)
        self.rows = tuple(
            tuple((j, float(M[i, j])) for j in range(M.shape[1]) if M[i, j] != 0.0)
            for i in range(M.shape[0])
        )

    def apply(self, x: F64, out: F64, tmp: F64) -> None:
        for i, terms in enumerate(self.rows):
            o = out[i]
            if not terms:
                o[...] = 0.0
                continue
            j0, c0 = terms[0]
            np.multiply(x[j0], c0, out=o)
            for j, c in terms[1:]:
                if c == 1.0:
                    o += x[j]
                elif c == -1.0:
                    o -= x[j]
                else:
                    np.multiply(x[j], c, out=tmp)
                    o += tmp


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
    coef: _RowMap | None  # (2, 4) = -[beta; delta] when the drag is shared
    lag: _RowMap | None  # (2, 3) [[eh_up, eh_dn, 1], [ef_up, ef_dn, 1]] when tau is shared
    rk4: _RowMap  # (1, 4): RK4 weights h/6, h/3, h/3, h/6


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
    Summed in plain Python floats in a fixed order (no BLAS), so every machine gets the same bits.
    """
    Jl = [[float(J[i, j]) for j in range(3)] for i in range(3)]
    Il = [[float(Jinv[i, j]) for j in range(3)] for i in range(3)]
    # (w x J w)_i = sum_jl C[i][j][l] w_j w_l with C[i][j][l] = eps[i, j, k] J[k][l]
    perm = {(0, 1, 2): 1.0, (1, 2, 0): 1.0, (2, 0, 1): 1.0,
            (0, 2, 1): -1.0, (2, 1, 0): -1.0, (1, 0, 2): -1.0}
    C = [[[sum(perm.get((i, j, k), 0.0) * Jl[k][l] for k in range(3)) for l in range(3)]
          for j in range(3)] for i in range(3)]
    pairs = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
    Cs = [[C[i][j][l] + (C[i][l][j] if j != l else 0.0) for j, l in pairs] for i in range(3)]
    quad = [[-sum(Il[i][k] * Cs[k][p] for k in range(3)) for p in range(6)] for i in range(3)]
    return np.array([quad[i] + [-ca * Il[i][j] for j in range(3)] for i in range(3)])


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


_QDOT = _RowMap(_qdot_map())
# R(q) e_z (unnormalized q, as sitl.dynamics) from (ww, xx, yy, zz, xz, yz, wy, wx)
_THRUST_DIR = _RowMap(
    np.array(
        [
            [0.0, 0.0, 0.0, 0.0, 2.0, 0.0, 2.0, 0.0],
            [0.0, 0.0, 0.0, 0.0, 0.0, 2.0, 0.0, -2.0],
            [1.0, -1.0, -1.0, 1.0, 0.0, 0.0, 0.0, 0.0],
        ]
    )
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
        self.t1 = e(n)
        self.t3 = e((3, n))
        self.t4 = e((4, n))
        self.t7 = e(7 * n)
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


_PER_VEHICLE = (
    "mass",
    "kf_m",
    "cl_m",
    "ca",
    "inv_m",
    "J",
    "I",
    "ax",
    "ay",
    "az",
    "idle",
    "span",
    "tau_up",
    "tau_down",
    "_kf_m_s",
    "_cl_m_s",
    "_inv_m_s",
    "_ca_s",
    "_idle_s",
    "_span_s",
    "_tau_up_s",
    "_tau_dn_s",
)
"""Attributes of :class:`BatchVehicles` whose last axis is the vehicle (when arrays)."""


def _slice_consts(c: _DtConstants, sl: slice) -> _DtConstants:
    """The constants of columns ``sl`` (per-vehicle rows sliced, shared values kept)."""

    def cut(x: Any) -> Any:
        return x[..., sl] if isinstance(x, np.ndarray) else x

    per = c.coef is None  # beta, delta are (4, N) rows when the drag is per vehicle
    return dataclasses.replace(
        c,
        eh_up=cut(c.eh_up),
        ef_up=cut(c.ef_up),
        eh_dn=cut(c.eh_dn),
        ef_dn=cut(c.ef_dn),
        alpha=cut(c.alpha),
        gamma=cut(c.gamma),
        beta=cut(c.beta) if per else c.beta,
        delta=cut(c.delta) if per else c.delta,
        beta_sum=cut(c.beta_sum),
        delta_sum=cut(c.delta_sum),
    )


class BatchVehicles:
    """Per-vehicle parameters as arrays of length N (rows for the 3x3 tensors).

    Build with :meth:`from_vehicles`. Immutable after construction; constants that depend on
    ``dt`` are cached per ``dt``. Work buffers for :func:`step_batch` are kept here, one set per
    thread, so steps with the same parameters in different threads do not share them.
    """

    def __init__(self, vehicles: Sequence[Vehicle], share: bool = True) -> None:
        """``share``: a parameter equal in every vehicle is held as one float (and a shared
        rotor layout or inertia as one small matrix), which is faster. The shared roads round
        differently from the per-vehicle ones, so with ``share`` a vehicle's last bits can
        depend on which other vehicles are in its batch (a batch of one shares everything).
        ``share=False`` keeps every vehicle on the per-vehicle road: its result then depends
        only on its own inputs, whatever batch or chunk it flies in (what campaigns need).
        """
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
        self._kf_m_s = _shared(self.kf_m, share)
        self._cl_m_s = _shared(self.cl_m, share)
        self._inv_m_s = _shared(self.inv_m, share)
        self._ca_s = _shared(self.ca, share)
        self._idle_s = _shared(self.idle, share)
        self._span_s = _shared(self.span, share)
        self._tau_up_s = _shared(self.tau_up, share)
        self._tau_dn_s = _shared(self.tau_down, share)
        self._damp = bool(np.any(self.ca != 0.0))
        self._drag = bool(np.any(self.cl_m != 0.0))
        # Rotor layout shared: rows (thrust per kg [or 1 per rotor], torque x, y, z) x 4 rotors.
        self._mix: _RowMap | None = None
        if share and all(bool(np.all(a == a[:, :1])) for a in (self.ax, self.ay, self.az)):
            k = self._kf_m_s if isinstance(self._kf_m_s, float) else 1.0
            self._mix = _RowMap(
                np.array([[k] * 4, self.ax[:, 0], self.ay[:, 0], self.az[:, 0]], dtype=np.float64)
            )
        # Inertia and angular drag shared: J^-1 (3, 3) and the rate-derivative map (3, 9).
        self._Im: _RowMap | None = None
        self._Mw: _RowMap | None = None
        if (
            share
            and bool(np.all(self.J == self.J[:, :, :1]))
            and bool(np.all(self.I == self.I[:, :, :1]))
            and isinstance(self._ca_s, float)
        ):
            Im = np.ascontiguousarray(self.I[:, :, 0])
            self._Im = _RowMap(Im)
            self._Mw = _RowMap(_rate_map(self.J[:, :, 0], Im, self._ca_s))
        self._consts: dict[float, _DtConstants] = {}
        self._part_cache: dict[int, list[tuple[slice, BatchVehicles]]] = {}
        self._krows: dict[float, F64] = {}  # constants of the compiled kernel, per dt
        self._local = threading.local()

    def __getstate__(self) -> dict[str, Any]:
        d = self.__dict__.copy()
        del d["_local"]  # work buffers are per process and thread
        d["_part_cache"] = {}
        return d

    def __setstate__(self, d: dict[str, Any]) -> None:
        self.__dict__.update(d)
        self._local = threading.local()

    @classmethod
    def from_vehicles(cls, vehicles: Sequence[Vehicle], share: bool = True) -> BatchVehicles:
        """Parameters for ``vehicles`` (one per batch slot); ``share`` as in the constructor."""
        return cls(vehicles, share)

    @classmethod
    def replicate(cls, vehicle: Vehicle, n: int, share: bool = True) -> BatchVehicles:
        """``n`` copies of one vehicle."""
        return cls([vehicle] * n, share)

    def lag_factors(self, dt: float) -> tuple[F64, F64, F64, F64]:
        """``exp(-dt/2/tau)`` and ``exp(-dt/tau)`` for up and down: (eh_up, ef_up, eh_dn, ef_dn)."""
        c = self._dt_cache.get(dt)
        if c is None:
            c = (
                _exp_rows(-0.5 * dt / self.tau_up),
                _exp_rows(-dt / self.tau_up),
                _exp_rows(-0.5 * dt / self.tau_down),
                _exp_rows(-dt / self.tau_down),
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
            return _exp_rows(-f * dt / tau)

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
            coef=_RowMap(-np.stack((beta, delta))) if shared else None,
            lag=None,
            rk4=_RowMap(np.array([[dt / 6.0, dt / 3.0, dt / 3.0, dt / 6.0]])),
        )
        if isinstance(c.eh_up, float) and isinstance(c.eh_dn, float):
            lag_m = np.array([[c.eh_up, c.eh_dn, 1.0], [c.ef_up, c.ef_dn, 1.0]])
            c = dataclasses.replace(c, lag=_RowMap(lag_m))
        self._consts[dt] = c
        return c

    def _parts(self, k: int) -> list[tuple[slice, BatchVehicles]]:
        """The batch as ``k`` column blocks: ``(columns, parameters of those vehicles)``.

        A block shares every decision of this batch (shared floats, matrices, skipped inertia
        entries), so its columns are computed exactly as they would be here.
        """
        if k <= 1:
            return [(slice(0, self.n), self)]
        got = self._part_cache.get(k)
        if got is None:
            edges = [self.n * i // k for i in range(k + 1)]
            got = [
                (slice(a, b), self._block(a, b)) for a, b in zip(edges[:-1], edges[1:], strict=True)
            ]
            self._part_cache[k] = got
        return got

    def _block(self, a: int, b: int) -> BatchVehicles:
        blk = object.__new__(BatchVehicles)
        d = self.__dict__.copy()
        for name in _PER_VEHICLE:
            v = d[name]
            if isinstance(v, np.ndarray):
                d[name] = v[..., a:b]
        d["vehicles"] = self.vehicles[a:b]
        d["n"] = b - a
        d["_dt_cache"] = {}
        d["_consts"] = {}
        d["_part_cache"] = {}
        d["_local"] = threading.local()
        blk.__dict__.update(d)
        return blk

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
    threads: int | None = None,
    kernel: str = "auto",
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
        threads: split the batch into this many column blocks stepped in parallel threads.
            ``None``: with the compiled kernel (numba installed, N >= :data:`NUMBA_MIN_N`), one
            block per usable CPU, each of at least :data:`MIN_THREAD_COLUMNS` vehicles; on the
            numpy path, one block (see :func:`_thread_count`). The result does not depend on
            it, bit for bit (every column is computed by the same operations in the same order).
        kernel: ``"auto"`` (the compiled kernel when numba is installed and N >=
            :data:`NUMBA_MIN_N`, else the numpy path), ``"numpy"`` or ``"compiled"``. The two
            roads agree to about 1e-12, not bit for bit: work split into chunks of different
            sizes gives identical results only on one road, so campaigns name it.

    Returns:
        The new state (a new array; ``state`` is not modified).

    Raises:
        ValueError: on a non-positive ``dt``, mismatched shapes, an unknown ``kernel``, or
            ``kernel="compiled"`` without numba.
    """
    if kernel not in ("auto", "numpy", "compiled"):
        raise ValueError(f"kernel must be 'auto', 'numpy' or 'compiled', got {kernel!r}")
    if not (math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
    n = params.n
    y = state.y
    if y.shape != (ROWS, n):
        raise ValueError(f"state has shape {y.shape}, expected ({ROWS}, {n})")
    h = float(dt)
    u = np.asarray(motor_commands, dtype=np.float64)
    if u.shape == (4,):
        u = u[:, None]
    elif u.shape == (n, 4):
        u = u.T
    else:
        raise ValueError(f"motor_commands must be (4,) or ({n}, 4), got {u.shape}")
    if armed is not True:
        armed = np.broadcast_to(np.asarray(armed, dtype=bool), (n,))
    F = _rows(external_force_world, n, 3)
    TQ = _rows(external_torque_body, n, 3)
    WD = _rows(wind_world, n, 3)
    all_stand = stand is True or bool(np.all(np.asarray(stand, dtype=bool)))
    if stand is not False and stand is not True:
        st = np.broadcast_to(np.asarray(stand, dtype=bool), (n,))
    else:
        st = None

    kern = None
    if kernel == "compiled" or (kernel == "auto" and n >= NUMBA_MIN_N):
        kern = _numba_kernel()
        if kern is None and kernel == "compiled":
            raise ValueError("kernel='compiled' needs numba (pip install -e '.[fast]')")
    if kern is not None:
        out, on_ground = _step_compiled(
            kern, params, state, u, F, TQ, WD, armed, st, all_stand, h, threads
        )
        return BatchState(out, on_ground, state.time + h)
    c = params._dt_constants(h)
    out = np.empty_like(y)
    on_ground = np.zeros(n, dtype=bool)
    parts = params._parts(_thread_count(n, threads, compiled=False))
    if len(parts) == 1:
        _step_cols(
            params, c, y, state.on_ground, u, F, TQ, WD, armed, st, all_stand, h, out, on_ground
        )
        return BatchState(out, on_ground, state.time + h)

    def run(part: tuple[slice, BatchVehicles]) -> None:
        sl, pp = part
        _step_cols(
            pp,
            _slice_consts(c, sl),
            y[:, sl],
            state.on_ground[sl],
            _cols(u, sl, n),
            _cols(F, sl, n),
            _cols(TQ, sl, n),
            _cols(WD, sl, n),
            _cols(armed, sl, n),
            None if st is None else st[sl],
            all_stand,
            h,
            out[:, sl],
            on_ground[sl],
        )

    futures = [_executor(len(parts) - 1).submit(run, part) for part in parts[1:]]
    run(parts[0])  # this thread takes the first part
    for f in futures:
        f.result()
    return BatchState(out, on_ground, state.time + h)


def _step_cols(
    params: BatchVehicles,
    c: _DtConstants,
    y: F64,
    og_prev: NDArray[np.bool_],
    u: F64,
    F: F64 | None,
    TQ: F64 | None,
    WD: F64 | None,
    armed: Any,
    st: NDArray[np.bool_] | None,
    all_stand: bool,
    h: float,
    out: F64,
    on_ground: NDArray[np.bool_],
) -> None:
    """One step of the vehicles of ``params`` (columns of ``y``) into ``out`` and ``on_ground``.

    ``y``, ``out`` (``(17, n)``) and ``on_ground`` may be column views of larger arrays; the
    inputs are rows ``(k, n)`` or ``(k, 1)`` (shared); ``c`` holds the constants of ``params``.
    """
    n = params.n
    h2 = 0.5 * h
    w = params._work()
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
        c.lag.apply(en, om, t4)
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
        params._mix.apply(sq.swapaxes(0, 1), wr.swapaxes(0, 1), t3)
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
        params._Im.apply(wr[:, 1:4].swapaxes(0, 1), w.itau.swapaxes(0, 1), t3)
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
            Mw.apply(pr[12:21], k[0:3], w.t1)
            k[0:3] += w.itau[ts]
        else:
            _rate_dot_general(params, W, wr[ts, 1:4], k[0:3], t3, t4)
        _QDOT.apply(pr[0:12], k[3:7], w.t1)
        if translate:
            np.multiply(Q, Q, out=qq[0:4])
            np.multiply(Q[1:3], Q[3], out=qq[4:6])  # xz, yz
            np.multiply(Q[2:0:-1], Q[0], out=qq[6:8])  # wy, wx
            _THRUST_DIR.apply(qq, td[s], w.t1)
            td[s] *= wr[ts, 0]
        if s < 3:
            np.multiply(k, h if s == 2 else h2, out=xs)
            xs += base
    inc = w.inc
    c.rk4.apply(kk.reshape(4, 7 * n), inc.reshape(1, 7 * n), w.t7)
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
            c.coef.apply(tdf, vp, w.t3.reshape(3 * n))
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

    _stand_and_ground(y, out, og_prev, st, all_stand, on_ground)


def _stand_and_ground(
    y: F64,
    out: F64,
    og_prev: NDArray[np.bool_],
    st: NDArray[np.bool_] | None,
    all_stand: bool,
    on_ground: NDArray[np.bool_],
) -> None:
    """The stand (centre of mass pinned) and the ground contact, applied to ``out`` in place."""
    free: NDArray[np.bool_] | None = None
    if st is not None:
        if st.any():
            out[0:3, st] = y[0:3, st]
            out[3:6, st] = 0.0
        free = ~st
    if all_stand:
        return
    contact = out[2] >= 0.0
    if free is not None:
        contact &= free
    if contact.any():
        out[0:2, contact] = y[0:2, contact]  # no slip: x, y held over the step
        out[2, contact] = 0.0
        out[3:6, contact] = 0.0
        out[10:13, contact] = 0.0
        held = contact & og_prev
        if held.any():
            out[6:10, held] = y[6:10, held]
        on_ground[...] = contact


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


# ---------------------------------------------------------------------------------------------
# Optional compiled kernel (numba): the same model, one fused pass per vehicle, without the GIL.
# ---------------------------------------------------------------------------------------------

_ZERO = np.zeros((3, 1))
_ONE = np.ones((1, 1))


def _step_compiled(
    kern: Any,
    params: BatchVehicles,
    state: BatchState,
    u: F64,
    F: F64 | None,
    TQ: F64 | None,
    WD: F64 | None,
    armed: Any,
    st: NDArray[np.bool_] | None,
    all_stand: bool,
    h: float,
    threads: int | None,
) -> tuple[F64, NDArray[np.bool_]]:
    """:func:`step_batch` by the compiled kernel, in column blocks on parallel threads."""
    n = params.n
    P = params._krows.get(h)
    if P is None:
        P = params._krows[h] = _param_rows(params, h)
    y = np.ascontiguousarray(state.y, dtype=np.float64)
    uu = np.ascontiguousarray(u, dtype=np.float64)
    arm = _ONE if armed is True else np.ascontiguousarray(np.asarray(armed, dtype=np.float64)[None])
    Fk = _ZERO if F is None else F
    Tk = _ZERO if TQ is None else TQ
    Wk = _ZERO if WD is None else WD
    out = np.empty_like(y)
    k = _thread_count(n, threads, compiled=True)
    if k == 1:
        kern(y, uu, arm, Fk, Tk, Wk, P, h, 0, n, out, all_stand)
    else:
        edges = [n * i // k for i in range(k + 1)]
        pool = _executor(k - 1)
        futures = [
            pool.submit(kern, y, uu, arm, Fk, Tk, Wk, P, h, edges[i], edges[i + 1], out,
                        all_stand)
            for i in range(1, k)
        ]
        kern(y, uu, arm, Fk, Tk, Wk, P, h, edges[0], edges[1], out, all_stand)
        for f in futures:
            f.result()
    if all_stand:
        out[_P] = y[_P]
        out[_V] = 0.0
    on_ground = np.zeros(n, dtype=bool)
    _stand_and_ground(y, out, state.on_ground, st, all_stand, on_ground)
    return out, on_ground


NUMBA_MIN_N = 256
"""Smallest batch that ``step_batch`` hands to the compiled kernel when numba is installed."""

_KERNEL: Any = None
_KERNEL_TRIED = False
_kernel_lock = threading.Lock()


def _numba_kernel() -> Any:
    """The compiled :func:`_kernel_py` (``nogil``, cached on disk), or ``None`` without numba.

    ``SITL_BATCH_NUMBA=0`` in the environment turns it off.
    """
    global _KERNEL, _KERNEL_TRIED
    if _KERNEL_TRIED:
        return _KERNEL
    with _kernel_lock:
        if not _KERNEL_TRIED:
            if os.environ.get("SITL_BATCH_NUMBA", "1") != "0":
                try:
                    import numba  # type: ignore[import-not-found, import-untyped, unused-ignore]
                except ImportError:
                    pass
                else:
                    _KERNEL = numba.njit(nogil=True, cache=True, error_model="numpy")(_kernel_py)
            _KERNEL_TRIED = True
    return _KERNEL


def _param_rows(params: BatchVehicles, dt: float) -> F64:
    """``(40, N)`` per-vehicle constants of :func:`_kernel_py` for ``dt`` (see its docstring)."""
    n = params.n
    h2 = 0.5 * dt

    def lag(tau: F64, x: float) -> F64:
        return np.array([math.exp(-x / t) for t in tau], dtype=np.float64)

    rows = [
        params.kf_m,
        params.cl_m,
        params.ca,
        params.inv_m,
        *params.J.reshape(9, n),
        *params.I.reshape(9, n),
        *params.ax,
        *params.ay,
        *params.az,
        params.idle,
        params.span,
        lag(params.tau_up, h2),
        lag(params.tau_up, dt),
        lag(params.tau_down, h2),
        lag(params.tau_down, dt),
    ]
    return np.ascontiguousarray(np.array(rows, dtype=np.float64))


def _kernel_py(
    y: F64, u: F64, arm: F64, F: F64, TQ: F64, WD: F64, P: F64, h: float, lo: int, hi: int,
    out: F64, stand: bool,
) -> None:
    """Columns ``lo:hi`` of one step into ``out``: :func:`sitl.dynamics.make_stepper`'s code.

    Inputs are rows ``(k, N)`` or ``(k, 1)`` (shared): ``u`` commands, ``arm`` 1.0 / 0.0,
    ``F`` N world, ``TQ`` N m body, ``WD`` m/s world. ``P`` is :func:`_param_rows`. The
    translation is integrated unless ``stand`` (every vehicle on the stand: the position is
    held and the velocity 0, what the stand applies afterwards anyway, so the translation's
    quarter of the arithmetic is skipped); the stand and the ground are applied afterwards.
    """
    h2 = 0.5 * h
    h6 = h / 6.0
    g = GRAVITY
    for i in range(lo, hi):
        iu = i if u.shape[1] > 1 else 0
        ia = i if arm.shape[1] > 1 else 0
        jf = i if F.shape[1] > 1 else 0
        jt = i if TQ.shape[1] > 1 else 0
        jw = i if WD.shape[1] > 1 else 0
        kf_m = P[0, i]
        cl_m = P[1, i]
        ca = P[2, i]
        inv_m = P[3, i]
        J00, J01, J02, J10, J11, J12, J20, J21, J22 = (
            P[4, i],
            P[5, i],
            P[6, i],
            P[7, i],
            P[8, i],
            P[9, i],
            P[10, i],
            P[11, i],
            P[12, i],
        )
        I00, I01, I02, I10, I11, I12, I20, I21, I22 = (
            P[13, i],
            P[14, i],
            P[15, i],
            P[16, i],
            P[17, i],
            P[18, i],
            P[19, i],
            P[20, i],
            P[21, i],
        )
        ax1, ax2, ax3, ax4 = P[22, i], P[23, i], P[24, i], P[25, i]
        ay1, ay2, ay3, ay4 = P[26, i], P[27, i], P[28, i], P[29, i]
        az1, az2, az3, az4 = P[30, i], P[31, i], P[32, i], P[33, i]
        idle = P[34, i]
        span = P[35, i]
        eh_up, ef_up, eh_dn, ef_dn = P[36, i], P[37, i], P[38, i], P[39, i]

        # ---- motors ----
        o1, o2, o3, o4 = y[13, i], y[14, i], y[15, i], y[16, i]
        if arm[0, ia] != 0.0:
            u1, u2, u3, u4 = u[0, iu], u[1, iu], u[2, iu], u[3, iu]
            t1 = idle + span * (0.0 if u1 < 0.0 else 1.0 if u1 > 1.0 else u1)
            t2 = idle + span * (0.0 if u2 < 0.0 else 1.0 if u2 > 1.0 else u2)
            t3 = idle + span * (0.0 if u3 < 0.0 else 1.0 if u3 > 1.0 else u3)
            t4 = idle + span * (0.0 if u4 < 0.0 else 1.0 if u4 > 1.0 else u4)
        else:
            t1 = t2 = t3 = t4 = 0.0
        e1 = o1 - t1
        e2 = o2 - t2
        e3 = o3 - t3
        e4 = o4 - t4
        if e1 <= 0.0:
            m1 = t1 + e1 * eh_up
            n1 = t1 + e1 * ef_up
        else:
            m1 = t1 + e1 * eh_dn
            n1 = t1 + e1 * ef_dn
        if e2 <= 0.0:
            m2 = t2 + e2 * eh_up
            n2 = t2 + e2 * ef_up
        else:
            m2 = t2 + e2 * eh_dn
            n2 = t2 + e2 * ef_dn
        if e3 <= 0.0:
            m3 = t3 + e3 * eh_up
            n3 = t3 + e3 * ef_up
        else:
            m3 = t3 + e3 * eh_dn
            n3 = t3 + e3 * ef_dn
        if e4 <= 0.0:
            m4 = t4 + e4 * eh_up
            n4 = t4 + e4 * ef_up
        else:
            m4 = t4 + e4 * eh_dn
            n4 = t4 + e4 * ef_dn
        fx, fy, fz = F[0, jf], F[1, jf], F[2, jf]
        tqx, tqy, tqz = TQ[0, jt], TQ[1, jt], TQ[2, jt]
        s1, s2, s3, s4 = o1 * o1, o2 * o2, o3 * o3, o4 * o4
        Ta = kf_m * (s1 + s2 + s3 + s4)
        txa = ax1 * s1 + ax2 * s2 + ax3 * s3 + ax4 * s4 + tqx
        tya = ay1 * s1 + ay2 * s2 + ay3 * s3 + ay4 * s4 + tqy
        tza = az1 * s1 + az2 * s2 + az3 * s3 + az4 * s4 + tqz
        s1, s2, s3, s4 = m1 * m1, m2 * m2, m3 * m3, m4 * m4
        Tb = kf_m * (s1 + s2 + s3 + s4)
        txb = ax1 * s1 + ax2 * s2 + ax3 * s3 + ax4 * s4 + tqx
        tyb = ay1 * s1 + ay2 * s2 + ay3 * s3 + ay4 * s4 + tqy
        tzb = az1 * s1 + az2 * s2 + az3 * s3 + az4 * s4 + tqz
        s1, s2, s3, s4 = n1 * n1, n2 * n2, n3 * n3, n4 * n4
        Tc = kf_m * (s1 + s2 + s3 + s4)
        txc = ax1 * s1 + ax2 * s2 + ax3 * s3 + ax4 * s4 + tqx
        tyc = ay1 * s1 + ay2 * s2 + ay3 * s3 + ay4 * s4 + tqy
        tzc = az1 * s1 + az2 * s2 + az3 * s3 + az4 * s4 + tqz

        qw, qx, qy, qz = y[6, i], y[7, i], y[8, i], y[9, i]
        wx, wy, wz = y[10, i], y[11, i], y[12, i]

        # ---- rotation: RK4 on (q, w); stage k1 ----
        hx = J00 * wx + J01 * wy + J02 * wz
        hy = J10 * wx + J11 * wy + J12 * wz
        hz = J20 * wx + J21 * wy + J22 * wz
        mx = txa - (wy * hz - wz * hy) - ca * wx
        my = tya - (wz * hx - wx * hz) - ca * wy
        mz = tza - (wx * hy - wy * hx) - ca * wz
        k1wx = I00 * mx + I01 * my + I02 * mz
        k1wy = I10 * mx + I11 * my + I12 * mz
        k1wz = I20 * mx + I21 * my + I22 * mz
        k1qw = -0.5 * (qx * wx + qy * wy + qz * wz)
        k1qx = 0.5 * (qw * wx + qy * wz - qz * wy)
        k1qy = 0.5 * (qw * wy - qx * wz + qz * wx)
        k1qz = 0.5 * (qw * wz + qx * wy - qy * wx)
        # stage 2 at y + h/2 k1
        bw = qw + h2 * k1qw
        bx = qx + h2 * k1qx
        by = qy + h2 * k1qy
        bz = qz + h2 * k1qz
        vx_ = wx + h2 * k1wx
        vy_ = wy + h2 * k1wy
        vz_ = wz + h2 * k1wz
        hx = J00 * vx_ + J01 * vy_ + J02 * vz_
        hy = J10 * vx_ + J11 * vy_ + J12 * vz_
        hz = J20 * vx_ + J21 * vy_ + J22 * vz_
        mx = txb - (vy_ * hz - vz_ * hy) - ca * vx_
        my = tyb - (vz_ * hx - vx_ * hz) - ca * vy_
        mz = tzb - (vx_ * hy - vy_ * hx) - ca * vz_
        k2wx = I00 * mx + I01 * my + I02 * mz
        k2wy = I10 * mx + I11 * my + I12 * mz
        k2wz = I20 * mx + I21 * my + I22 * mz
        k2qw = -0.5 * (bx * vx_ + by * vy_ + bz * vz_)
        k2qx = 0.5 * (bw * vx_ + by * vz_ - bz * vy_)
        k2qy = 0.5 * (bw * vy_ - bx * vz_ + bz * vx_)
        k2qz = 0.5 * (bw * vz_ + bx * vy_ - by * vx_)
        b2w, b2x, b2y, b2z = bw, bx, by, bz
        # stage 3 at y + h/2 k2
        bw = qw + h2 * k2qw
        bx = qx + h2 * k2qx
        by = qy + h2 * k2qy
        bz = qz + h2 * k2qz
        vx_ = wx + h2 * k2wx
        vy_ = wy + h2 * k2wy
        vz_ = wz + h2 * k2wz
        hx = J00 * vx_ + J01 * vy_ + J02 * vz_
        hy = J10 * vx_ + J11 * vy_ + J12 * vz_
        hz = J20 * vx_ + J21 * vy_ + J22 * vz_
        mx = txb - (vy_ * hz - vz_ * hy) - ca * vx_
        my = tyb - (vz_ * hx - vx_ * hz) - ca * vy_
        mz = tzb - (vx_ * hy - vy_ * hx) - ca * vz_
        k3wx = I00 * mx + I01 * my + I02 * mz
        k3wy = I10 * mx + I11 * my + I12 * mz
        k3wz = I20 * mx + I21 * my + I22 * mz
        k3qw = -0.5 * (bx * vx_ + by * vy_ + bz * vz_)
        k3qx = 0.5 * (bw * vx_ + by * vz_ - bz * vy_)
        k3qy = 0.5 * (bw * vy_ - bx * vz_ + bz * vx_)
        k3qz = 0.5 * (bw * vz_ + bx * vy_ - by * vx_)
        b3w, b3x, b3y, b3z = bw, bx, by, bz
        # stage 4 at y + h k3
        bw = qw + h * k3qw
        bx = qx + h * k3qx
        by = qy + h * k3qy
        bz = qz + h * k3qz
        vx_ = wx + h * k3wx
        vy_ = wy + h * k3wy
        vz_ = wz + h * k3wz
        hx = J00 * vx_ + J01 * vy_ + J02 * vz_
        hy = J10 * vx_ + J11 * vy_ + J12 * vz_
        hz = J20 * vx_ + J21 * vy_ + J22 * vz_
        mx = txc - (vy_ * hz - vz_ * hy) - ca * vx_
        my = tyc - (vz_ * hx - vx_ * hz) - ca * vy_
        mz = tzc - (vx_ * hy - vy_ * hx) - ca * vz_
        k4wx = I00 * mx + I01 * my + I02 * mz
        k4wy = I10 * mx + I11 * my + I12 * mz
        k4wz = I20 * mx + I21 * my + I22 * mz
        k4qw = -0.5 * (bx * vx_ + by * vy_ + bz * vz_)
        k4qx = 0.5 * (bw * vx_ + by * vz_ - bz * vy_)
        k4qy = 0.5 * (bw * vy_ - bx * vz_ + bz * vx_)
        k4qz = 0.5 * (bw * vz_ + bx * vy_ - by * vx_)

        nqw = qw + h6 * (k1qw + 2.0 * (k2qw + k3qw) + k4qw)
        nqx = qx + h6 * (k1qx + 2.0 * (k2qx + k3qx) + k4qx)
        nqy = qy + h6 * (k1qy + 2.0 * (k2qy + k3qy) + k4qy)
        nqz = qz + h6 * (k1qz + 2.0 * (k2qz + k3qz) + k4qz)
        nrm = 1.0 / math.sqrt(nqw * nqw + nqx * nqx + nqy * nqy + nqz * nqz)
        out[6, i] = nqw * nrm
        out[7, i] = nqx * nrm
        out[8, i] = nqy * nrm
        out[9, i] = nqz * nrm
        out[10, i] = wx + h6 * (k1wx + 2.0 * (k2wx + k3wx) + k4wx)
        out[11, i] = wy + h6 * (k1wy + 2.0 * (k2wy + k3wy) + k4wy)
        out[12, i] = wz + h6 * (k1wz + 2.0 * (k2wz + k3wz) + k4wz)
        out[13, i] = n1
        out[14, i] = n2
        out[15, i] = n3
        out[16, i] = n4
        if stand:
            out[0, i] = y[0, i]
            out[1, i] = y[1, i]
            out[2, i] = y[2, i]
            out[3, i] = 0.0
            out[4, i] = 0.0
            out[5, i] = 0.0
            continue

        # ---- translation: RK4 on (p, v); the attitude at each stage is the rotation stage's ----
        px, py, pz = y[0, i], y[1, i], y[2, i]
        ux, uy, uz = y[3, i], y[4, i], y[5, i]
        wdx, wdy, wdz = WD[0, jw], WD[1, jw], WD[2, jw]
        gx = fx * inv_m
        gy = fy * inv_m
        gz = fz * inv_m + g
        a1x = -Ta * 2.0 * (qx * qz + qw * qy) - cl_m * (ux - wdx) + gx
        a1y = -Ta * 2.0 * (qy * qz - qw * qx) - cl_m * (uy - wdy) + gy
        a1z = -Ta * (qw * qw - qx * qx - qy * qy + qz * qz) - cl_m * (uz - wdz) + gz
        v2x = ux + h2 * a1x
        v2y = uy + h2 * a1y
        v2z = uz + h2 * a1z
        a2x = -Tb * 2.0 * (b2x * b2z + b2w * b2y) - cl_m * (v2x - wdx) + gx
        a2y = -Tb * 2.0 * (b2y * b2z - b2w * b2x) - cl_m * (v2y - wdy) + gy
        a2z = -Tb * (b2w * b2w - b2x * b2x - b2y * b2y + b2z * b2z) - cl_m * (v2z - wdz) + gz
        v3x = ux + h2 * a2x
        v3y = uy + h2 * a2y
        v3z = uz + h2 * a2z
        a3x = -Tb * 2.0 * (b3x * b3z + b3w * b3y) - cl_m * (v3x - wdx) + gx
        a3y = -Tb * 2.0 * (b3y * b3z - b3w * b3x) - cl_m * (v3y - wdy) + gy
        a3z = -Tb * (b3w * b3w - b3x * b3x - b3y * b3y + b3z * b3z) - cl_m * (v3z - wdz) + gz
        v4x = ux + h * a3x
        v4y = uy + h * a3y
        v4z = uz + h * a3z
        a4x = -Tc * 2.0 * (bx * bz + bw * by) - cl_m * (v4x - wdx) + gx
        a4y = -Tc * 2.0 * (by * bz - bw * bx) - cl_m * (v4y - wdy) + gy
        a4z = -Tc * (bw * bw - bx * bx - by * by + bz * bz) - cl_m * (v4z - wdz) + gz
        out[0, i] = px + h6 * (ux + 2.0 * (v2x + v3x) + v4x)
        out[1, i] = py + h6 * (uy + 2.0 * (v2y + v3y) + v4y)
        out[2, i] = pz + h6 * (uz + 2.0 * (v2z + v3z) + v4z)
        out[3, i] = ux + h6 * (a1x + 2.0 * (a2x + a3x) + a4x)
        out[4, i] = uy + h6 * (a1y + 2.0 * (a2y + a3y) + a4y)
        out[5, i] = uz + h6 * (a1z + 2.0 * (a2z + a3z) + a4z)


class StandStepper:
    """:func:`step_batch` on the test stand (``stand=True``, every vehicle armed, one constant
    body torque per vehicle, no force or wind) by the compiled kernel in one thread, for loops
    that step the same batch many times (campaigns): the checks, the kernel's constants and the
    torque rows are prepared once, and :meth:`step` runs ``n`` steps into two buffers it reuses
    (no allocation). The same bits as ``step_batch(..., stand=True, kernel="compiled",
    threads=1)`` step after step (tested).

    Raises:
        ValueError: without numba, on a non-positive ``dt`` or a torque of the wrong shape.
    """

    def __init__(self, params: BatchVehicles, dt: float,
                 external_torque_body: ArrayLike | None = None) -> None:
        kern = _numba_kernel()
        if kern is None:
            raise ValueError("StandStepper needs numba (pip install -e '.[fast]')")
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
        self._kern = kern
        self.n = params.n
        self.h = float(dt)
        P = params._krows.get(self.h)
        if P is None:
            P = params._krows[self.h] = _param_rows(params, self.h)
        self._P = P
        tq = _rows(external_torque_body, self.n, 3)
        self._tq = _ZERO if tq is None else np.ascontiguousarray(tq)
        self._buf = [np.empty((ROWS, self.n)), np.empty((ROWS, self.n))]

    def step(self, y: F64, u: F64, n: int) -> F64:
        """``n`` steps from the state rows ``y`` ``(ROWS, N)`` under the commands ``u``
        ``(4, N)``; returns the state rows after them: one of this stepper's two buffers, valid
        until the next call (which may write over it when it is that call's ``y``; any other
        ``y`` is not modified)."""
        uu = np.ascontiguousarray(u, dtype=np.float64)
        cur = np.ascontiguousarray(y, dtype=np.float64)
        for k in range(n):
            out = self._buf[k % 2] if cur is not self._buf[k % 2] else self._buf[(k + 1) % 2]
            self._kern(cur, uu, _ONE, _ZERO, self._tq, _ZERO, self._P, self.h, 0, self.n, out,
                       True)
            cur = out
        return cur
