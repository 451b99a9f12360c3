"""Moving targets and disturbance rejection, flown in-process like :mod:`analysis.stepsim`
(controller at 500 Hz, the simulator's RK4 dynamics at 1 kHz on the stand, rotor lag,
collective at hover; either controller through :func:`analysis.stepsim.make_drive`).

Moving targets (:data:`TRACKS`): a reference attitude ``q_ref(t)`` streamed as an offboard
program sends it, sampled and held at the stream rate (50-250 Hz), each setpoint carrying the
reference's body rate at that instant as feed-forward (the SLERP law takes the whole body
rate; PX4's chain the yaw rate, as PX4's offboard path does). The error is the angle between
the vehicle and the *current* reference, its RMS taken after :data:`SETTLE_S` (the start
transient: the vehicle starts at rest on ``q_ref(0)``).

Disturbance rejection (:func:`fly_disturbance`): hold level; a step torque of
:data:`DISTURBANCE_NM` N*m about one body axis from :data:`ONSET_S` on; the peak angle error and
the time from the onset until the error is back within 2 deg for good (0 if it never leaves).

Units SI inside; angles reported in deg. Quaternions body->world ``(w, x, y, z)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from analysis.stepsim import make_drive
from fc.params.table import AttitudeParams
from geometry import quaternion as qm
from geometry.quaternion import Quat, Vec3
from sitl.dynamics import initial_state, make_stepper
from sitl.vehicle import Vehicle

__all__ = [
    "DISTURBANCE_NM",
    "TRACKS",
    "DisturbanceResult",
    "Track",
    "TrackResult",
    "fly_disturbance",
    "fly_track",
    "reference_rate",
]

DEG = math.pi / 180.0
SETTLE_S = 1.0
DISTURBANCE_NM = 0.5
ONSET_S = 0.5
BAND_DEG = 2.0


@dataclass(frozen=True)
class Track:
    """A reference ``q(t)`` (s -> unit quaternion), streamed at ``rate_hz`` for
    ``duration_s``."""

    q: Callable[[float], Quat]
    rate_hz: float
    duration_s: float


def _roll_sine(freq: float) -> Callable[[float], Quat]:
    w = 2 * math.pi * freq
    return lambda t: qm.from_axis_angle((1.0, 0.0, 0.0), 30 * DEG * math.sin(w * t))


def _smoothstep(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * x * (10.0 + x * (-15.0 + 6.0 * x))


_TURN_V, _TURN_BANK, _TURN_IN = 10.0, 30 * DEG, 1.0
_TURN_S = np.linspace(0.0, _TURN_IN, 2001)
_TURN_R = np.array([9.80665 * math.tan(_TURN_BANK * _smoothstep(x / _TURN_IN)) / _TURN_V
                    for x in _TURN_S])
_TURN_PSI = np.concatenate([[0.0], np.cumsum(0.5 * (_TURN_R[1:] + _TURN_R[:-1])
                                             * np.diff(_TURN_S))])


def _turn(t: float) -> Quat:
    """Coordinated turn at 10 m/s: bank in to 30 deg over 1 s (quintic), hold, with the yaw rate
    of a level turn ``g tan(phi) / V`` all the way (the bank-in's yaw integrated once on a
    0.5 ms grid, exact after)."""
    phi = _TURN_BANK * _smoothstep(t / _TURN_IN)
    if t < _TURN_IN:
        psi = float(np.interp(t, _TURN_S, _TURN_PSI))
    else:
        psi = float(_TURN_PSI[-1]) + float(_TURN_R[-1]) * (t - _TURN_IN)
    return qm.mul(qm.from_axis_angle((0.0, 0.0, 1.0), psi),
                  qm.from_axis_angle((1.0, 0.0, 0.0), phi))


_RNG = np.random.default_rng(2024)
_SMOOTH = [(float(_RNG.uniform(0.15, 0.8)), float(_RNG.uniform(0, 2 * math.pi)),
            float(_RNG.uniform(10, 25))) for _ in range(9)]


def _smooth_random(t: float) -> Quat:
    """Roll, pitch and yaw each a sum of three seeded sines (0.15-0.8 Hz, 10-25 deg), faded in
    over the first second so it starts at rest."""
    fade = _smoothstep(t)
    e = []
    for k in range(3):
        a = 0.0
        for f, ph, amp in _SMOOTH[3 * k:3 * k + 3]:
            a += amp * DEG * (math.sin(2 * math.pi * f * t + ph) - math.sin(ph))
        e.append(fade * a)
    return qm.from_euler(e[0], e[1], e[2])


TRACKS: dict[str, Track] = {
    "roll sine 30 deg 0.5 Hz @ 50 Hz": Track(_roll_sine(0.5), 50.0, 5.0),
    "roll sine 30 deg 1 Hz @ 100 Hz": Track(_roll_sine(1.0), 100.0, 4.0),
    "roll sine 30 deg 2 Hz @ 250 Hz": Track(_roll_sine(2.0), 250.0, 3.5),
    "coordinated turn 30 deg bank @ 100 Hz": Track(_turn, 100.0, 5.0),
    "smooth random attitude @ 100 Hz": Track(_smooth_random, 100.0, 6.0),
}


def reference_rate(q: Callable[[float], Quat], t: float, h: float = 1e-4) -> Vec3:
    """Body rate of the reference at ``t`` (rad/s): ``2 vec(conj(q) q_dot)``, central
    difference."""
    a, b = q(t - h), q(t + h)
    if sum(x * y for x, y in zip(a, b, strict=True)) < 0.0:
        b = (-b[0], -b[1], -b[2], -b[3])
    qc = q(t)
    if sum(x * y for x, y in zip(qc, a, strict=True)) < 0.0:
        a, b = (-a[0], -a[1], -a[2], -a[3]), (-b[0], -b[1], -b[2], -b[3])
    qd = tuple((y - x) / (2 * h) for x, y in zip(a, b, strict=True))
    w = qm.mul(qm.conj(qc), qd)  # type: ignore[arg-type]
    return (2.0 * w[1], 2.0 * w[2], 2.0 * w[3])


@dataclass(frozen=True)
class TrackResult:
    """``rms_deg`` and ``max_deg`` of the angle to the current reference after the start
    transient."""

    rms_deg: float
    max_deg: float


def fly_track(vehicle: Vehicle, params: AttitudeParams, name: str, *,
              dt_ctrl: float = 0.002, dt_phys: float = 0.001) -> TrackResult:
    """Fly track ``name`` of :data:`TRACKS` with the controller ``params`` selects.

    Raises:
        KeyError: on an unknown track name.
    """
    tr = TRACKS[name]
    drive, hover_motors = make_drive(params)
    w_hover = [vehicle.rotor_speed_for(u) for u in hover_motors]
    state = initial_state(vehicle, (0.0, 0.0, -10.0), tr.q(0.0), rotor_speed=w_hover,
                          on_ground=False)
    step = make_stepper(vehicle, dt_phys)
    n_sub = max(1, round(dt_ctrl / dt_phys))
    n = round(tr.duration_s / dt_ctrl)
    period = 1.0 / tr.rate_hz
    zero = (0.0, 0.0, 0.0)
    t_next = 0.0
    sp_q, sp_w = tr.q(0.0), reference_rate(tr.q, 0.0)
    errs = []
    for k in range(n):
        t = k * dt_ctrl
        if t >= t_next - 1e-12:  # a new setpoint arrives
            sp_q, sp_w = tr.q(t), reference_rate(tr.q, t)
            t_next += period
        motors = drive(state.q, state.w_body, sp_q, dt_ctrl, sp_w)
        if t >= SETTLE_S:
            errs.append(qm.angle_between(state.q, tr.q(t)))
        for _ in range(n_sub):
            state = step(state, motors, True, True, zero, zero, zero)
    e = np.degrees(np.asarray(errs))
    return TrackResult(float(np.sqrt(np.mean(e * e))), float(np.max(e)))


@dataclass(frozen=True)
class DisturbanceResult:
    """``peak_deg``: the largest angle from level after the onset; ``recover_s``: from the
    onset until the angle is within 2 deg for good (0: never left; inf: not back)."""

    peak_deg: float
    recover_s: float


def fly_disturbance(vehicle: Vehicle, params: AttitudeParams, axis: int, *,
                    torque_nm: float = DISTURBANCE_NM, duration_s: float = 3.0,
                    dt_ctrl: float = 0.002, dt_phys: float = 0.001) -> DisturbanceResult:
    """Hold level and take a ``torque_nm`` step about body ``axis`` (0 x, 1 y, 2 z) at
    :data:`ONSET_S`.

    Raises:
        ValueError: if ``axis`` is not 0, 1 or 2.
    """
    if axis not in (0, 1, 2):
        raise ValueError(f"axis must be 0, 1 or 2, got {axis!r}")
    drive, hover_motors = make_drive(params)
    w_hover = [vehicle.rotor_speed_for(u) for u in hover_motors]
    state = initial_state(vehicle, (0.0, 0.0, -10.0), qm.IDENTITY, rotor_speed=w_hover,
                          on_ground=False)
    step = make_stepper(vehicle, dt_phys)
    n_sub = max(1, round(dt_ctrl / dt_phys))
    zero = (0.0, 0.0, 0.0)
    tq = [0.0, 0.0, 0.0]
    tq[axis] = torque_nm
    dist = (tq[0], tq[1], tq[2])
    ts, angs = [], []
    for k in range(round(duration_s / dt_ctrl)):
        t = k * dt_ctrl
        motors = drive(state.q, state.w_body, qm.IDENTITY, dt_ctrl)
        if t >= ONSET_S:
            ts.append(t - ONSET_S)
            angs.append(math.degrees(qm.angle_between(state.q, qm.IDENTITY)))
        for _ in range(n_sub):
            state = step(state, motors, True, True, zero, dist if t >= ONSET_S else zero, zero)
    a = np.asarray(angs)
    out = np.nonzero(a > BAND_DEG)[0]
    if out.size == 0:
        rec = 0.0
    elif out[-1] == a.size - 1:
        rec = math.inf
    else:
        rec = ts[int(out[-1]) + 1]
    return DisturbanceResult(float(a.max()), rec)
