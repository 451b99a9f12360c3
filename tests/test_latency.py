"""Link-delay compensation (fc/link/latency.py): the age estimate, the predictor against a
brute-force integration, the derating, and closed loops over an emulated lossy, jittery link
(tests/lossy_loop.py: the real simulator core and flight core, no sockets)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fc.core import FlightCore
from fc.link.latency import (
    CommandPredictor,
    LatencyConfig,
    LinkClock,
    derating,
    scale_torque,
)
from fc.params.store import ParamStore
from fc.process import FcOptions, FlightController
from geometry import quaternion as qm
from protocol.mavlink import parse_endpoint
from tests.lossy_loop import LinkFaults, fly

P = 0.002  # sample period, s
DEG = math.pi / 180.0
J = (0.029125, 0.029125, 0.055225)


def _feed(clock: LinkClock, delays: np.ndarray, *, speed: float = 1.0, t0_wall: float = 100.0,
          t0_sim: float = 0.0) -> list[float | None]:
    """Samples every period; sample k arrives ``delays[k]`` (s) after it was sent."""
    return [clock.observe(t0_sim + k * P, t0_wall + k * P / speed + d)
            for k, d in enumerate(delays)]


# -- the age estimate ---------------------------------------------------------------------------
def test_age_is_the_delay_beyond_the_least_one() -> None:
    rng = np.random.default_rng(1)
    delays = 0.0003 + rng.uniform(0.0, 0.02, 3000)  # 0.3 ms floor, 20 ms jitter
    clock = LinkClock()
    ages = _feed(clock, delays)
    # trusted after two blocks of the rate check, then within the jitter's own floor
    first = next(i for i, a in enumerate(ages) if a is not None)
    assert first * P <= 2.5 * clock.config.block_s
    later = np.array([a for a in ages[1000:]], dtype=float)
    truth = delays[1000:] - 0.0003
    assert np.max(np.abs(later - truth)) < 0.001
    assert clock.rate_ok and abs(clock.rate_error) < 0.005


def test_a_constant_delay_has_age_zero() -> None:
    clock = LinkClock()
    ages = _feed(clock, np.full(500, 0.01))
    assert all(a is None or a == pytest.approx(0.0, abs=1e-12) for a in ages)
    assert clock.uplink_age == pytest.approx(0.0, abs=1e-9)  # a clean periodic link: nothing


@pytest.mark.parametrize("speed", [2.0, 0.5, 1.05])
def test_no_age_when_the_simulator_clock_is_not_at_wall_speed(speed: float) -> None:
    rng = np.random.default_rng(2)
    clock = LinkClock()
    ages = _feed(clock, rng.uniform(0.0, 0.005, 2000), speed=speed)
    assert all(a is None for a in ages[200:])
    assert not clock.rate_ok


def test_clock_step_and_restart_restart_the_estimate() -> None:
    rng = np.random.default_rng(3)
    clock = LinkClock()
    d = rng.uniform(0.0, 0.01, 1000)
    _feed(clock, d)
    # the simulator stalls and re-anchors its clock: every later sample 0.2 s "later"
    ages = _feed(clock, d, t0_wall=100.2 + 1000 * P, t0_sim=1000 * P)
    assert clock.steps == 1
    good = np.array([a for a in ages[400:]], dtype=float)
    assert np.max(np.abs(good - (d[400:] - d[:].min()))) < 0.002
    # a restarted simulator: its clock goes back to zero
    ages = _feed(clock, d, t0_wall=500.0)
    assert clock.steps == 2 and ages[0] is None


def test_a_stalled_simulator_is_re_anchored_without_losing_the_link() -> None:
    """The simulator stops 0.1 s and carries on: from then on every sample arrives 0.1 s later
    on the wall clock. The age must not read 0.1 s for long, nor be withheld, nor inflate the
    link's mean age (all three made the loop ring after a stall on a jittery link)."""
    rng = np.random.default_rng(5)
    clock = LinkClock()
    d = rng.uniform(0.0, 0.02, 1000)
    _feed(clock, d)
    uplink_before = clock.uplink_age
    ages = _feed(clock, d, t0_wall=100.1 + 1000 * P, t0_sim=1000 * P)
    assert clock.steps == 1 and clock.rate_ok
    assert all(a is not None for a in ages)
    cfg = clock.config
    first_good = next(i for i, a in enumerate(ages) if a is not None and a < cfg.step_s)
    assert first_good <= 4 * cfg.step_samples  # re-anchored within a few samples
    settled = np.array(ages[first_good + 50:], dtype=float)
    assert np.max(np.abs(settled - (d[first_good + 50:] - d.min()))) < 0.003
    assert abs(clock.uplink_age - uplink_before) < 0.002


def test_a_backlog_read_at_once_is_old_not_a_clock_step() -> None:
    """The flight controller stalls 0.1 s and then reads its queue in one burst: those samples
    really are old (their age is right), and the fresh ones after them have their usual age."""
    rng = np.random.default_rng(6)
    clock = LinkClock()
    _feed(clock, rng.uniform(0.0, 0.002, 1000))
    t_sim0, t_wall0 = 1000 * P, 100.0 + 1000 * P + 0.1  # 50 samples queued meanwhile
    backlog = [clock.observe(t_sim0 + k * P, t_wall0 + k * 1e-5) for k in range(50)]
    truth = [t_wall0 + k * 1e-5 - (100.0 + t_sim0 + k * P) for k in range(50)]
    assert clock.steps == 0
    assert np.max(np.abs(np.array(backlog, dtype=float) - truth)) < 0.003
    fresh = _feed(clock, np.full(100, 0.001), t0_wall=100.0, t0_sim=t_sim0 + 50 * P)
    assert clock.steps == 0 and max(a for a in fresh if a is not None) < 0.003


def test_uplink_age_grows_with_jitter_and_loss() -> None:
    rng = np.random.default_rng(4)
    clean, lossy = LinkClock(), LinkClock()
    _feed(clean, np.full(2000, 0.0002))
    # 30 % loss: the FC sees only 70 % of the samples (the clock never sees lost ones)
    keep = rng.random(2000) > 0.3
    for k in np.flatnonzero(keep):
        lossy.observe(k * P, 100.0 + k * P + rng.uniform(0.0, 0.02))
    assert clean.uplink_age < 1e-6
    assert 0.004 < lossy.uplink_age < 0.02


# -- the predictor ------------------------------------------------------------------------------
def _brute(q: qm.Quat, w: qm.Vec3, x0: np.ndarray, sched: list[tuple[float, np.ndarray]],
           t0: float, horizon: float, tau: float, h: float = 1e-5) -> tuple[qm.Quat, np.ndarray]:
    """Lag filter and rigid rotation (no gyroscopic term) by small Euler steps."""
    x = x0.copy()
    wv = np.array(w, dtype=float)
    t = t0
    u = np.zeros(3)
    for ta, ua in sched:
        if ta <= t0:
            u = ua
    while t < t0 + horizon - 1e-12:
        for ta, ua in sched:
            if t0 < ta <= t + 1e-12:
                u = ua
        step = min(h, t0 + horizon - t)
        x = x + (u - x) * (step / tau)
        mid = wv + 0.5 * x * step
        q = qm.integrate(q, (float(mid[0]), float(mid[1]), float(mid[2])), step)
        wv = wv + x * step
        t += step
    return q, wv


def test_prediction_without_commands_is_constant_rate_rotation() -> None:
    pred = CommandPredictor(J, 0.02)
    q = qm.from_euler(0.3, -0.2, 1.0)
    w = (1.0, -2.0, 0.5)
    qp, wp = pred.predict(1.0, q, w, 0.03, 0.01)
    assert wp == pytest.approx(w)
    assert qm.angle_between(qp, qm.integrate(q, w, 0.03)) < 1e-12


def test_prediction_matches_a_brute_force_integration() -> None:
    rng = np.random.default_rng(5)
    tau, uplink = 0.019, 0.008
    pred = CommandPredictor(J, tau)
    zero = (0.0, 0.0, 0.0)
    sched = []
    t = 0.0
    for _ in range(40):  # commands sent at irregular times (as on a jittery link)
        a = rng.uniform(-200.0, 200.0, 3)
        # record takes torque; with w = 0 and no integral, torque / J is the acceleration
        pred.record(t, tuple(a * np.array(J)), zero, zero)
        sched.append((t + uplink, a))
        t += rng.uniform(0.001, 0.008)
    # the sample is at t_s; predict the state a horizon ahead through the commands in flight
    t_s = t - 0.004
    q = qm.from_euler(0.1, 0.2, -0.3)
    w = (0.5, -0.3, 0.2)
    # delivered acceleration at t_s (what the measured rate already shows): brute force too
    x = np.zeros(3)
    tt = sched[0][0]
    u = np.zeros(3)
    h = 1e-5
    while tt < t_s - 1e-12:
        for ta, ua in sched:
            if ta <= tt + 1e-12:
                u = ua
        step = min(h, t_s - tt)
        x = x + (u - x) * (step / tau)
        tt += step
    horizon = 0.012
    qp, wp = pred.predict(t_s, q, w, horizon, uplink)
    q_ref, w_ref = _brute(q, w, x, sched, t_s, horizon, tau)
    assert np.allclose(wp, w_ref, atol=2e-3 * max(1.0, float(np.max(np.abs(w_ref)))))
    assert qm.angle_between(qp, q_ref) < 2e-4


def test_predictor_reset_forgets_commands() -> None:
    pred = CommandPredictor(J, 0.02)
    pred.record(0.0, (1.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    pred.reset()
    _, wp = pred.predict(0.01, qm.IDENTITY, (0.0, 0.0, 0.0), 0.02, 0.0)
    assert wp == (0.0, 0.0, 0.0)


# -- derating -----------------------------------------------------------------------------------
def test_derating_is_one_on_a_clean_link_and_falls_with_jitter() -> None:
    cfg = LatencyConfig()
    assert derating(0.0, cfg) == 1.0
    assert derating(cfg.derate_dead_s, cfg) == 1.0
    values = [derating(a, cfg) for a in np.linspace(0.0, 0.1, 50)]
    assert all(b <= a for a, b in zip(values, values[1:], strict=False))
    assert values[-1] == cfg.derate_min


def test_scale_torque_keeps_the_gyroscopic_and_integral_terms() -> None:
    w = (3.0, -2.0, 1.0)
    integral = (0.01, -0.02, 0.03)
    tau = (0.4, -0.1, 0.2)
    assert scale_torque(tau, integral, w, J, 1.0) == pytest.approx(tau)
    jw = np.array(J) * np.array(w)
    gyro = np.cross(np.array(w), jw)
    assert scale_torque(tau, integral, w, J, 0.0) == pytest.approx(tuple(gyro + integral))
    half = np.array(scale_torque(tau, integral, w, J, 0.5))
    assert half == pytest.approx(0.5 * (np.array(tau) + gyro + integral))


@pytest.mark.parametrize("bad", [{"window_s": 0.0}, {"derate_min": 0.0}, {"lead_s": math.inf},
                                 {"rate_tol": -1.0}])
def test_config_is_validated(bad: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        LatencyConfig(**bad)


# -- the flight core and the process ---------------------------------------------------------
def test_on_a_clean_periodic_link_the_compensation_changes_nothing() -> None:
    store = ParamStore(None)
    plain = FlightCore(store.attitude, store.config)
    comp = FlightCore(store.attitude, store.config)
    comp.enable_link_delay()
    target = qm.from_euler(20 * DEG, 0.0, 0.0)
    for core in (plain, comp):
        core.set_target(target, 0.52, t_sim=0.0, t_wall=10.0)
    rng = np.random.default_rng(6)
    for k in range(600):
        q = qm.from_euler(*(rng.normal(0.0, 0.05, 3)))
        w = tuple(rng.normal(0.0, 0.5, 3))
        t_sim, t_wall = k * P, 10.0 + k * P + 0.0003  # a constant delay
        if k == 100:
            assert plain.arm(t_wall)[0] and comp.arm(t_wall)[0]
        a = plain.on_attitude(t_sim, q, w, t_wall)
        b = comp.on_attitude(t_sim, q, w, t_wall)
        assert a.motors == b.motors
    assert comp.link_delay is not None and comp.link_delay.last is not None
    assert comp.link_delay.last.horizon == 0.0 and comp.link_delay.last.derate == 1.0


@pytest.mark.parametrize("lockstep", [True, False])
def test_process_compensates_in_real_time_only(lockstep: bool) -> None:
    fc = FlightController(FcOptions(sim=parse_endpoint("udpout:127.0.0.1:4560"), gcs=[],
                                    lockstep=lockstep))
    assert (fc.core.link_delay is None) == lockstep
    fc.core.set_params(fc.store.attitude)  # a parameter change keeps the setting
    assert (fc.core.link_delay is None) == lockstep


# -- closed loop over the emulated link -----------------------------------------------------
STEPS = [(0.5, qm.from_euler(30 * DEG, 0.0, 0.0)), (2.5, qm.from_euler(0.0, -30 * DEG, 0.0)),
         (4.5, qm.IDENTITY)]
JITTERY = LinkFaults(loss=0.3, dup=0.05, reorder=0.05, jitter_s=0.02)


def _ringing(res_t: list[float], err: list[float]) -> float:
    """Largest error from 1 s after each step to the next step, deg."""
    t, e = np.asarray(res_t), np.asarray(err)
    ends = [s for s, _ in STEPS[1:]] + [t[-1] + 1.0]
    return max(float(e[(t > s + 1.0) & (t < end)].max()) for (s, _), end in zip(STEPS, ends,
                                                                                  strict=True))


def test_clean_emulated_link_settles_as_without_compensation() -> None:
    a = fly(LinkFaults(), STEPS, 6.0, compensate=False).settling()
    b = fly(LinkFaults(), STEPS, 6.0, compensate=True).settling()
    assert all(x is not None for x in a)
    assert b == pytest.approx(a, rel=0.01)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lossy_jittery_emulated_link_every_step_settles(seed: int) -> None:
    comp = fly(JITTERY, STEPS, 6.0, seed=seed)
    settle = comp.settling()
    assert all(s is not None for s in settle), settle
    assert _ringing(comp.t, comp.error_deg) < 2.0
    plain = fly(JITTERY, STEPS, 6.0, seed=seed, compensate=False)
    # the same link without compensation rings (this is what the module is for)
    assert _ringing(plain.t, plain.error_deg) > _ringing(comp.t, comp.error_deg)


def test_a_simulator_stall_does_not_upset_the_hold_on_a_jittery_link() -> None:
    """Holding 30 deg of roll over the jittery link, the simulator stalls (50, 100, 200 ms) and
    re-anchors its clock. The hold stays within about the band; before the clock re-anchored
    (it withheld the age and let the stall inflate the link's mean age) the same runs swung
    out by up to 17 deg (median 2.9)."""
    steps = [(0.5, qm.from_axis_angle((1.0, 0.0, 0.0), 30.0 * DEG))]
    worst = []
    for stall in (0.05, 0.1, 0.2):
        for seed in range(6):
            r = fly(JITTERY, steps, 2.5, seed=seed, stalls=((1.5, stall),))
            t, e = np.asarray(r.t), np.asarray(r.error_deg)
            worst.append(float(e[t > 1.5].max()))
    assert float(np.median(worst)) < 1.5, worst
    assert max(worst) < 4.0, worst
