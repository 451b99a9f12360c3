"""The real-time pair (simulator core + flight core) over an emulated lossy link, in-process.

A discrete-event model of what `tools/lossy_proxy.py` does between `python -m sitl` (real time)
and `python -m fc`, with no sockets and no clock: deterministic by seed and much faster than
real processes, so the link-delay compensation (fc/link/latency.py) can be checked in a unit test.

- The simulator runs one period every 2 ms of (simulation = wall) time and sends telemetry of
  the new period right after it; it holds the newest-stamped command it has received
  (`SimulatorCore.on_actuator`), and a period uses the command held at its start.
- Each datagram, each direction: dropped with ``loss``, else delayed by ``base_s`` plus a
  uniform ``0..jitter_s`` (plus ``reorder_s`` with ``reorder``), duplicated with ``dup`` (the
  copy a further uniform ``0..max(jitter_s, 1 ms)`` later): the proxy's fault model.
- The flight controller answers a sample at once (``compute_s`` later), as `fc/process.py`
  does: a repeated sample gets the same answer again; an older one is dropped.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fc.core import FlightCore
from fc.link.latency import LatencyConfig
from fc.params.store import ParamStore
from geometry import quaternion as qm
from sitl.process import SimConfig, SimulatorCore
from sitl.vehicle import default_vehicle

PERIOD_S = 0.002
ARMED = 128


@dataclass(frozen=True)
class LinkFaults:
    """Per-datagram faults (fractions; seconds), as tools/lossy_proxy.py draws them."""

    loss: float = 0.0
    dup: float = 0.0
    reorder: float = 0.0
    reorder_s: float = 0.005
    jitter_s: float = 0.0
    base_s: float = 0.0001  # loopback + process wake-up


@dataclass
class LoopResult:
    t: list[float] = field(default_factory=list)  # period times, s
    error_deg: list[float] = field(default_factory=list)  # true attitude to target
    step_times: list[float] = field(default_factory=list)
    used: int = 0  # samples that ran a control step
    horizons: list[float] = field(default_factory=list)  # compensator horizon per step, s

    def settling(self, band_deg: float = 2.0) -> list[float | None]:
        """Per step: time from the step until the error stays within ``band_deg`` up to the
        next step (None: still outside at the window's end)."""
        t = np.asarray(self.t)
        e = np.asarray(self.error_deg)
        out: list[float | None] = []
        ends = [*self.step_times[1:], math.inf]
        for t0, t1 in zip(self.step_times, ends, strict=True):
            m = (t >= t0) & (t < t1)
            tw, ew = t[m], e[m]
            if len(ew) == 0 or ew[-1] > band_deg:
                out.append(None)
                continue
            out_idx = np.flatnonzero(ew > band_deg)
            out.append(0.0 if len(out_idx) == 0 else float(tw[out_idx[-1] + 1] - t0))
        return out


def fly(
    faults: LinkFaults,
    steps: list[tuple[float, qm.Quat]],
    duration_s: float,
    *,
    seed: int = 0,
    compensate: bool = True,
    latency: LatencyConfig | None = None,
    compute_s: float = 0.0002,
    arm_at_s: float = 0.2,
    stalls: tuple[tuple[float, float], ...] = (),
    fc_stalls: tuple[tuple[float, float], ...] = (),
) -> LoopResult:
    """Fly ``steps`` (time s, target) on the stand through the emulated link.

    ``stalls``: ``(t_sim, duration)`` pairs, s: the simulator process stops for ``duration`` of
    wall-clock time before the period at ``t_sim`` (no periods, no telemetry) and then carries
    on from where it was, as a real-time simulator that re-anchors its clock after a stall of
    the machine does: from then on simulation time runs ``duration`` behind the wall clock.
    ``fc_stalls``: ``(t_wall, duration)`` pairs, s: the flight controller stops instead; the
    telemetry that arrives meanwhile waits in its socket and is read in one burst afterwards
    (``compute_s`` apart).
    """
    rng = np.random.default_rng(seed)
    store = ParamStore(None)
    core = FlightCore(store.attitude, store.config)
    if compensate:
        core.enable_link_delay(latency)
    sim = SimulatorCore(default_vehicle(), SimConfig(stand=True))
    events: list[tuple[float, int, int, Any]] = []  # (time, seq, kind, payload)
    seq = [0]
    TEL, CMD = 0, 1

    def push(t: float, kind: int, payload: Any) -> None:
        seq[0] += 1
        heapq.heappush(events, (t, seq[0], kind, payload))

    def send(t: float, kind: int, payload: Any) -> None:
        u_loss, u_dup, u_reo, u_jit, u_jit2 = rng.random(5)
        if u_loss < faults.loss:
            return
        delay = faults.base_s + u_jit * faults.jitter_s
        if u_reo < faults.reorder:
            delay += faults.reorder_s
        push(t + delay, kind, payload)
        if u_dup < faults.dup:
            push(t + delay + u_jit2 * max(faults.jitter_s, 0.001), kind, payload)

    res = LoopResult(step_times=[t for t, _ in steps])
    targets = list(steps)
    target = goal = qm.IDENTITY
    sched = list(steps)
    last: tuple[int, Any] | None = None
    armed_done = False
    n_periods = int(round(duration_s / PERIOD_S))
    burst: dict[float, float] = {}  # end of an FC stall: wall time of the next queued read
    for k in range(n_periods + 1):
        t_k = k * PERIOD_S
        w_k = t_k + sum(d for t_s, d in stalls if t_s <= t_k)  # wall clock of this period
        # deliver everything that arrives before this period starts
        while events and events[0][0] < w_k:
            t_ev = events[0][0]
            wake = next((a + d for a, d in fc_stalls if a <= t_ev < a + d), None)
            if wake is not None and events[0][2] == TEL:
                if w_k < wake:
                    break
                t_burst = burst.get(wake, wake)
                burst[wake] = t_burst + compute_s
                _, _, kind, payload = heapq.heappop(events)
                t_ev = t_burst
            else:
                t_ev, _, kind, payload = heapq.heappop(events)
            if kind == CMD:
                stamp, controls, mode = payload
                sim.on_actuator(stamp, controls, mode)
                continue
            t_ms, q, w = payload
            if last is not None and last[0] == t_ms:
                send(t_ev + compute_s, CMD, last[1])
                continue
            if last is not None and t_ms < last[0]:
                continue
            t_sim = t_ms * 1e-3
            while targets and targets[0][0] <= t_sim:
                target = targets.pop(0)[1]
                core.set_target(target, 0.52, t_sim=t_sim, t_wall=t_ev)
            if not armed_done and t_sim >= arm_at_s:
                armed_done = True
                core.set_target(target, 0.52, t_sim=t_sim, t_wall=t_ev)
                core.arm(t_ev)
            step = core.on_attitude(t_sim, q, w, t_ev)
            res.used += 1
            if core.link_delay is not None and core.link_delay.last is not None:
                res.horizons.append(core.link_delay.last.horizon)
            cmd = (t_ms * 1000, step.motors, ARMED if core.armed else 0)
            last = (t_ms, cmd)
            send(t_ev + compute_s, CMD, cmd)
        if k > 0:
            sim.advance_period()
        tel = sim.telemetry()
        while sched and sched[0][0] <= t_k:
            goal = sched.pop(0)[1]
        res.t.append(t_k)
        res.error_deg.append(math.degrees(qm.angle_between(sim.state.q, goal)))
        send(w_k, TEL, (tel.time_us // 1000, tuple(tel.q), tuple(tel.rates)))
    return res
