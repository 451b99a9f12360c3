"""Link-delay compensation for the real-time attitude loop (pure: no clock, no socket).

In real time the telemetry the flight controller steers on is already old when it arrives
(downlink delay), and the command it answers with takes effect later still (uplink delay, then
the simulator's next period). Through a jittery link that is 0 to 40 ms of round trip, enough
to make the near time-optimal braking of the SLERP law ring. This module gives the law the state
it will have when the new command takes effect (a Smith predictor):

1. :class:`LinkClock` estimates each sample's age. ``offset = t_wall - t_sim``; the least
   offset over a sliding window is the offset of a sample that came with (almost) no delay,
   so ``age = offset - min(offset)``. That holds only while the simulation clock runs at wall
   speed: the clock rate is checked from the minima of successive blocks, and the estimate is
   withheld while the rate is off by more than a tolerance (``sitl --speed`` other than 1) or
   right after a clock step (a simulator restart or stall). It also keeps a filtered mean age,
   the estimate of the (unmeasurable) uplink delay on a symmetric link.
2. :class:`CommandPredictor` keeps the commanded body accelerations (net of the integral term,
   which only cancels the disturbance, and of the gyroscopic term), stamped with the
   simulation time they were sent at on the FC's estimate of the simulator's clock. It assumes
   each is applied ``uplink`` seconds later and reaches the body through a first-order rotor
   lag, and integrates the measured rate and attitude over the horizon ``age + uplink``
   (exactly, per piecewise-constant command segment).
3. :class:`LinkDelayCompensator` ties them together for :class:`fc.core.FlightCore`.

Lockstep has no transport delay in simulation time: the process does not create a compensator
there, and the law gets the measured state unchanged. Reordered and duplicated telemetry never
gets here: the process drops any sample older than the newest it has answered.

Frames and units: quaternions body->world (Hamilton, scalar first), rates and accelerations in
body FRD, rad/s and rad/s^2; times in seconds.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from geometry.quaternion import Quat, Vec3, from_rotation_vector, mul, normalize

__all__ = [
    "CommandPredictor",
    "derating",
    "scale_torque",
    "LatencyConfig",
    "LinkClock",
    "LinkDelayCompensator",
    "Prediction",
]


@dataclass(frozen=True)
class LatencyConfig:
    """Settings of the link-delay compensation.

    ``window_s``: sliding window (s of simulation time) of the least offset. ``block_s``: the
    clock-rate check compares the least offsets of blocks this long. ``rate_tol``: the largest
    accepted clock-rate error (fraction); the age is withheld above it (an age bias of up to
    ``rate_tol * window_s``). ``noise_s``: allowance for the error of a block's least offset in
    the rate check. ``step_s``: a clock step (the simulator stalled and re-anchored its clock)
    is ``step_samples`` or more samples in a row older than this, spanning at least half of it
    in simulation time and arriving over at least half as much wall-clock time (a backlog read
    at once is old, not a step), or a block minimum this much above the previous one; the least
    offsets are then re-anchored on the samples after the step, while the clock rate and the
    link's mean age carry on. ``mean_tau_s``: time constant of the mean age.
    ``uplink_factor``: the command delay is taken as this times the mean age (1: a symmetric
    link). ``lead_s``: a constant added to the horizon. ``max_horizon_s``: cap of the horizon.
    ``min_horizon_s``: below this no prediction is made. ``history_s``: commands are kept this
    long.
    """

    window_s: float = 1.0
    block_s: float = 0.1
    rate_tol: float = 0.01
    noise_s: float = 0.002
    step_s: float = 0.02
    step_samples: int = 4
    mean_tau_s: float = 0.3
    uplink_factor: float = 1.0
    lead_s: float = 0.0
    max_horizon_s: float = 0.05
    min_horizon_s: float = 0.0002
    history_s: float = 0.2
    derate_dead_s: float = 0.001
    derate_scale_s: float = 0.004
    derate_min: float = 0.3

    def __post_init__(self) -> None:
        for name in ("window_s", "block_s", "mean_tau_s", "history_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0")
        for name in ("rate_tol", "noise_s", "step_s", "uplink_factor", "max_horizon_s",
                     "min_horizon_s", "derate_dead_s", "derate_scale_s"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name} must be >= 0")
        if not math.isfinite(self.lead_s):
            raise ValueError("lead_s must be finite")
        if not 0.0 < self.derate_min <= 1.0:
            raise ValueError("derate_min must be in (0, 1]")
        if not self.step_samples >= 1:
            raise ValueError("step_samples must be >= 1")


def derating(uplink_age: float, config: LatencyConfig) -> float:
    """Fraction of the law's authority to steer with (1: full) for an expected command age
    beyond a clean link's ``uplink_age`` (s): ``1 / (1 + (uplink_age - dead) / scale)``
    above the dead band, never below ``derate_min``."""
    x = uplink_age - config.derate_dead_s
    if x <= 0.0:
        return 1.0
    if config.derate_scale_s <= 0.0:
        return config.derate_min
    g = 1.0 / (1.0 + x / config.derate_scale_s)
    return g if g > config.derate_min else config.derate_min


def scale_torque(
    torque: Vec3, integral_torque: Vec3, w_body: Vec3, inertia: Vec3, factor: float
) -> Vec3:
    """The law's torque demand (N*m, body) with its feedback part scaled by ``factor``; the
    gyroscopic term ``w x (J w)`` and the integral term (the disturbance estimate) are kept."""
    jx, jy, jz = inertia
    wx, wy, wz = w_body
    hx, hy, hz = jx * wx, jy * wy, jz * wz
    gx, gy, gz = wy * hz - wz * hy, wz * hx - wx * hz, wx * hy - wy * hx
    ix, iy, iz = integral_torque
    return (
        gx + ix + factor * (torque[0] - gx - ix),
        gy + iy + factor * (torque[1] - gy - iy),
        gz + iz + factor * (torque[2] - gz - iz),
    )


def _push_least(win: deque[tuple[float, float]], t_sim: float, off: float) -> None:
    """Append ``(t_sim, off)`` to a sliding-minimum window (offsets rising from the front):
    drop the samples it makes irrelevant, so ``win[0]`` is the least offset."""
    while win and win[-1][1] >= off:
        win.pop()
    win.append((t_sim, off))


class LinkClock:
    """Age of telemetry samples from their simulation time and their wall-clock arrival.

    Feed every sample the control step uses, in order of simulation time, to :meth:`observe`.
    """

    def __init__(self, config: LatencyConfig | None = None) -> None:
        self.config = config or LatencyConfig()
        self.steps = 0  # clock steps seen (restarts, stalls)
        self.reset()

    def reset(self) -> None:
        """Forget everything (a new simulator clock)."""
        self._window: deque[tuple[float, float]] = deque()  # (t_sim, offset), offsets rising
        self._blocks: deque[tuple[float, float]] = deque()  # (block start t_sim, least offset)
        self._block_start = -math.inf
        self._block_min = math.inf
        self._last_t_sim = -math.inf
        self.rate_ok = False
        self.rate_error = math.nan  # d(offset)/d(t_sim): 1/speed - 1
        self.mean_age = 0.0
        self.age = 0.0
        self._prev: tuple[float, float] | None = None  # (t_wall, age) of the last sample
        self._acc = self._wsum = 0.0
        self._late: list[tuple[float, float]] = []  # samples in a row older than step_s
        self._before_late = (0.0, 0.0, 0.0)  # mean-age state before the first of them
        self._last_t_sim_used: float | None = None
        self.period = math.inf  # least simulation-time gap between samples, s

    def observe(self, t_sim: float, t_wall: float) -> float | None:
        """Take one sample (simulation time and wall-clock arrival, s). Returns its age (s,
        >= 0), or None while the estimate is not trusted (warming up, clock rate off)."""
        cfg = self.config
        if t_sim < self._last_t_sim:
            self.reset()  # the simulator's clock started again
            self.steps += 1
        self._last_t_sim = t_sim
        off = t_wall - t_sim
        if t_sim >= self._block_start + cfg.block_s:
            self._close_block(t_sim)
        if off < self._block_min:
            self._block_min = off
        win = self._window
        _push_least(win, t_sim, off)
        horizon = t_sim - cfg.window_s
        while win[0][0] < horizon:
            win.popleft()
        age = off - win[0][1]
        if age > cfg.step_s and self.rate_ok:
            if not self._late:
                self._before_late = (self._acc, self._wsum, self.mean_age)
            late = self._late
            late.append((t_sim, off))
            # a step, not a backlog: the late samples keep arriving at the pace they were
            # taken (a flight controller that stalled reads its queue in one burst instead)
            span_sim = t_sim - late[0][0]
            span_wall = span_sim + off - late[0][1]
            if (len(late) >= cfg.step_samples and span_sim >= 0.5 * cfg.step_s
                    and span_wall >= 0.5 * span_sim):
                age = self._re_anchor()
        else:
            self._late.clear()
        self.age = age
        if not self.rate_ok:
            return None
        prev = self._prev
        if prev is not None:
            # the freshest sample's age, averaged over time: between two arrivals it grows
            # linearly from the previous sample's age at arrival (a trapezoid per interval)
            dt = t_wall - prev[0]
            if dt > 0.0:
                seg = (prev[1] + 0.5 * dt) * dt
                k = dt / cfg.mean_tau_s
                decay = 1.0 - k if k < 1.0 else 0.0
                self._acc = self._acc * decay + seg
                self._wsum = self._wsum * decay + dt
                self.mean_age = self._acc / self._wsum
        self._prev = (t_wall, age)
        if self._last_t_sim_used is not None:
            gap = t_sim - self._last_t_sim_used
            if 0.0 < gap < self.period:
                self.period = gap
        self._last_t_sim_used = t_sim
        return age

    @property
    def uplink_age(self) -> float:
        """Expected age of the command the simulator is flying, beyond what a clean link
        gives (s): on a symmetric link, the time-averaged age of the freshest sample here less
        the half sample period that a clean link has too."""
        a = self.mean_age - 0.5 * self.period if math.isfinite(self.period) else 0.0
        return a if a > 0.0 else 0.0

    def _re_anchor(self) -> float:
        """A clock step: the simulator stalled and carried on, so every sample from the first
        late one on is offset by the stall. Rebuild the least offsets from those samples only
        (the clock rate and the link's mean age carry on) and return the newest one's age."""
        self.steps += 1
        win: deque[tuple[float, float]] = deque()
        for t, off in self._late:
            _push_least(win, t, off)
        self._window = win
        self._blocks.clear()
        self._block_start = self._late[0][0]
        self._block_min = win[0][1]
        # the stall is no age of the link: forget what the late samples added to the mean
        self._acc, self._wsum, self.mean_age = self._before_late
        self._prev = None
        self._late.clear()
        return win[-1][1] - win[0][1]

    def _close_block(self, t_sim: float) -> None:
        cfg = self.config
        blocks = self._blocks
        if math.isfinite(self._block_min):
            if blocks and self._block_min > blocks[-1][1] + cfg.step_s:
                # a clock step the per-sample test did not see (loss): the old least offsets
                # no longer apply; the clock rate and the link are what they were
                self.steps += 1
                blocks.clear()
                self._window = deque(w for w in self._window if w[0] >= self._block_start)
                self._prev = None
            blocks.append((self._block_start, self._block_min))
            while len(blocks) > 1 and blocks[0][0] < t_sim - cfg.window_s - cfg.block_s:
                blocks.popleft()
            if len(blocks) >= 2:
                span = blocks[-1][0] - blocks[0][0]
                self.rate_error = (blocks[-1][1] - blocks[0][1]) / span
                ok = abs(self.rate_error) * span <= cfg.rate_tol * span + cfg.noise_s
                if ok and not self.rate_ok:
                    self.mean_age = 0.0
                    self._prev = None
                    self._acc = self._wsum = 0.0
                self.rate_ok = ok
        self._block_start = t_sim
        self._block_min = math.inf


class CommandPredictor:
    """Where the body will be once a command sent now takes effect.

    Args:
        inertia: ``(Ixx, Iyy, Izz)``, kg*m^2 (the law's estimate).
        rotor_lag_s: first-order lag from command to delivered torque, s (the mean rotor time
            constant).
        history_s: commands older than this (s) are forgotten.
    """

    def __init__(self, inertia: Vec3, rotor_lag_s: float, history_s: float = 0.2) -> None:
        if not all(j > 0.0 for j in inertia):
            raise ValueError("inertia must be > 0")
        if not rotor_lag_s >= 0.0:
            raise ValueError("rotor_lag_s must be >= 0")
        self.inertia = inertia
        self.tau = rotor_lag_s
        self.history_s = history_s
        self.reset()

    def reset(self) -> None:
        """No commands (disarmed, or the law reset): nothing pending, delivered acceleration 0."""
        self._pending: deque[tuple[float, float, float, float]] = deque()  # (t_sent, a)
        self._u: Vec3 = (0.0, 0.0, 0.0)  # applied command, rad/s^2
        self._x: Vec3 = (0.0, 0.0, 0.0)  # delivered (lagged) acceleration, rad/s^2
        self._t = -math.inf  # time of _x (simulation time)

    def record(self, t_sent: float, torque: Vec3, integral_torque: Vec3, w_body: Vec3) -> None:
        """A command sent at simulation time ``t_sent`` (s, the FC's estimate of the
        simulator's clock): achieved torque demand and the law's integral term (N*m, body),
        at body rate ``w_body`` (rad/s). Stored as the net body acceleration it asks for."""
        jx, jy, jz = self.inertia
        wx, wy, wz = w_body
        hx, hy, hz = jx * wx, jy * wy, jz * wz
        gx, gy, gz = wy * hz - wz * hy, wz * hx - wx * hz, wx * hy - wy * hx
        self._pending.append((
            t_sent,
            (torque[0] - integral_torque[0] - gx) / jx,
            (torque[1] - integral_torque[1] - gy) / jy,
            (torque[2] - integral_torque[2] - gz) / jz,
        ))
        if len(self._pending) > 1 and self._pending[0][0] < t_sent - self.history_s:
            self._pending.popleft()

    def _segment(
        self, x: Vec3, u: Vec3, dt: float
    ) -> tuple[Vec3, Vec3, Vec3]:
        """Delivered acceleration after ``dt`` at constant input ``u`` from ``x``; its integral
        (the rate change) and double integral (the rotation from the change of rate)."""
        tau = self.tau
        if tau <= 0.0:
            return u, (u[0] * dt, u[1] * dt, u[2] * dt), (
                0.5 * u[0] * dt * dt, 0.5 * u[1] * dt * dt, 0.5 * u[2] * dt * dt)
        e = math.exp(-dt / tau)
        c1 = tau * (1.0 - e)
        c2 = tau * (dt - c1)
        h = 0.5 * dt * dt
        d0, d1, d2 = x[0] - u[0], x[1] - u[1], x[2] - u[2]
        return (
            (u[0] + d0 * e, u[1] + d1 * e, u[2] + d2 * e),
            (u[0] * dt + d0 * c1, u[1] * dt + d1 * c1, u[2] * dt + d2 * c1),
            (u[0] * h + d0 * c2, u[1] * h + d1 * c2, u[2] * h + d2 * c2),
        )

    def predict(
        self, t_sim: float, q: Quat, w_body: Vec3, horizon: float, uplink: float
    ) -> tuple[Quat, Vec3]:
        """The attitude and body rate ``horizon`` seconds after the sample at ``t_sim``
        (``q``, ``w_body``), each recorded command taking effect ``uplink`` s after it was
        sent. The delivered acceleration up to ``t_sim`` is kept (it is what the measured rate
        already shows); only its effect after ``t_sim`` is added."""
        pend = self._pending
        x, u, t = self._x, self._u, self._t
        # advance the delivered acceleration to the sample's time (commands already applied)
        while pend and pend[0][0] + uplink <= t_sim:
            ta, ax, ay, az = pend.popleft()
            ta += uplink
            if ta > t:
                if math.isfinite(t):
                    x = self._segment(x, u, ta - t)[0]
                t = ta
            u = (ax, ay, az)
        if math.isfinite(t) and t_sim > t:
            x = self._segment(x, u, t_sim - t)[0]
        if t_sim > t:
            t = t_sim
        self._x, self._u, self._t = x, u, t
        if horizon <= 0.0:
            return q, w_body
        # integrate over the horizon through the commands still in flight
        t_end = t_sim + horizon
        wx, wy, wz = w_body
        rx = ry = rz = 0.0  # rotation vector, body
        for ta, ax, ay, az in pend:
            ta += uplink
            if ta >= t_end:
                break
            dt = ta - t
            if dt > 0.0:
                x, (vx, vy, vz), (sx, sy, sz) = self._segment(x, u, dt)
                rx += wx * dt + sx
                ry += wy * dt + sy
                rz += wz * dt + sz
                wx, wy, wz = wx + vx, wy + vy, wz + vz
                t = ta
            u = (ax, ay, az)
        dt = t_end - t
        if dt > 0.0:
            x, (vx, vy, vz), (sx, sy, sz) = self._segment(x, u, dt)
            rx += wx * dt + sx
            ry += wy * dt + sy
            rz += wz * dt + sz
            wx, wy, wz = wx + vx, wy + vy, wz + vz
        return normalize(mul(q, from_rotation_vector((rx, ry, rz)))), (wx, wy, wz)


@dataclass(frozen=True)
class Prediction:
    """One compensated sample: the state given to the law, the sample's age and how far ahead
    the state is (s), and the fraction of the law's authority to use (:func:`derating`)."""

    q: Quat
    w_body: Vec3
    age: float
    horizon: float
    derate: float = 1.0


class LinkDelayCompensator:
    """:class:`LinkClock` plus :class:`CommandPredictor`, as the flight core uses them.

    Per telemetry sample: :meth:`predict` (always, armed or not: it keeps the clock estimate
    warm) and, after the law ran, :meth:`record` with what was sent.
    """

    def __init__(
        self, inertia: Vec3, rotor_lag_s: float, config: LatencyConfig | None = None
    ) -> None:
        self.config = config or LatencyConfig()
        self.clock = LinkClock(self.config)
        self.predictor = CommandPredictor(inertia, rotor_lag_s, self.config.history_s)
        self._offset = 0.0
        self.last: Prediction | None = None

    def reset_commands(self) -> None:
        """Forget the commands (arming, disarming, a law reset); keep the clock estimate."""
        self.predictor.reset()

    def predict(self, t_sim: float, t_wall: float, q: Quat, w_body: Vec3) -> Prediction:
        """The state to steer on for the sample ``(q, w_body)`` taken at ``t_sim`` (s) and
        received at ``t_wall`` (s): predicted to when a command sent now takes effect, or the
        sample itself while the age is unknown."""
        cfg = self.config
        age = self.clock.observe(t_sim, t_wall)
        if age is None:
            self._offset = t_wall - t_sim
            self.predictor.reset()
            p = Prediction(q, w_body, 0.0, 0.0, 1.0)
        else:
            self._offset = t_wall - t_sim - age  # the zero-delay offset
            uplink = cfg.uplink_factor * self.clock.uplink_age + cfg.lead_s
            if uplink < 0.0:
                uplink = 0.0
            horizon = age + uplink
            if horizon > cfg.max_horizon_s:
                horizon = cfg.max_horizon_s
            if horizon < cfg.min_horizon_s:
                horizon = 0.0
            qp, wp = self.predictor.predict(t_sim, q, w_body, horizon, uplink)
            p = Prediction(qp, wp, age, horizon, derating(self.clock.uplink_age, cfg))
        self.last = p
        return p

    def record(self, t_wall: float, torque: Vec3, integral_torque: Vec3, w_body: Vec3) -> None:
        """The command just sent (at ``t_wall``): achieved torque and the law's integral term
        (N*m), at the body rate the law steered on (rad/s)."""
        if self.clock.rate_ok:
            self.predictor.record(t_wall - self._offset, torque, integral_torque, w_body)
