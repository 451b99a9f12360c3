"""The vectorised PX4 chain (fc/control/px4/vector.py, vector_compiled.py) against the scalar
chain (fc/control/px4/chain.py): closed-loop flights on perturbed airframes, every airmode, the
allocator on saturating commands, and the campaign's ``controller = "px4"``."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from analysis.stepsim import params_for_vehicle
from fc.control.px4.allocation import SequentialDesaturation
from fc.control.px4.chain import Px4Chain, collective_command
from fc.control.px4.vector import VectorAllocator, VectorPx4Chain
from fc.params.table import hover_thrust_fraction
from sitl.batch import BatchState, BatchVehicles, step_batch
from sitl.dynamics import initial_state
from sitl.vehicle import load_vehicle

DT, DT_PHYS = 0.002, 0.001


def _sample(n: int, seed: int, base_name: str):
    """``n`` perturbed airframes, random steps up to 180 deg (the exact 180 included), PX4
    parameter variety: every MC_AIRMODE, rate limits, notches on, THR_MDL_FAC, weak yaw."""
    rng = np.random.default_rng(seed)
    base = load_vehicle(base_name)
    vs, ps, goals = [], [], []
    for i in range(n):
        s = (rng.uniform(0.6, 1.4), rng.uniform(0.6, 1.4), rng.uniform(0.6, 1.4))
        J = tuple(tuple(base.inertia[r][c] * math.sqrt(s[r] * s[c]) for c in range(3))
                  for r in range(3))
        ts = rng.uniform(0.5, 2.0)
        vs.append(dataclasses.replace(base, inertia=J, tau_up=base.tau_up * ts,
                                      tau_down=base.tau_down * ts,
                                      k_f=base.k_f * rng.normal(1.0, 0.05)))
        r = float(rng.choice([220.0, 720.0, 1400.0]))
        over = {"ATT_CONTROLLER": 1.0, "MC_AIRMODE": float(i % 3), "MC_ROLLRATE_MAX": r,
                "MC_PITCHRATE_MAX": r, "MC_YAWRATE_MAX": r}
        if i % 4 == 1:
            over |= {"IMU_GYRO_NF0_FRQ": 60.0, "IMU_GYRO_NF0_BW": 15.0}
        if i % 4 == 2:
            over |= {"THR_MDL_FAC": 0.3, "IMU_DGYRO_CUTOFF": 0.0}
        if i % 4 == 3:
            over |= {"MC_YAW_WEIGHT": 0.0, "MC_ROLLRATE_P": 0.6}  # saturates hard
        ps.append(params_for_vehicle(base, overrides=over))
        ax = rng.normal(size=3)
        ax /= np.linalg.norm(ax)
        a = math.radians(180.0 if i == 1 else rng.uniform(10.0, 180.0))
        goals.append((math.cos(a / 2), *(math.sin(a / 2) * ax)))
    return vs, ps, goals


def _fly(road: str, vs, ps, goals, steps: int, noise: float = 0.0):
    """Fly on ``road`` ("scalar", "numpy", "compiled") with the same physics and the same gyro
    noise; returns attitudes (steps, 4, N), motor commands and the final integrators."""
    n = len(vs)
    bv = BatchVehicles(vs, share=False)
    coll = [collective_command(p, hover_thrust_fraction(p)) for p in ps]
    states = [initial_state(v, (0.0, 0.0, -10.0), (1.0, 0.0, 0.0, 0.0),
                            rotor_speed=[v.rotor_speed_for(c)] * 4, on_ground=False)
              for v, c in zip(vs, coll, strict=True)]
    bs = BatchState.from_states(states)
    G = np.array(goals).T
    if road == "scalar":
        chains = [Px4Chain(p) for p in ps]
    elif road == "numpy":
        vc = VectorPx4Chain(ps)
    else:
        from fc.control.px4.vector_compiled import CompiledPx4Chain

        vc = CompiledPx4Chain(ps)
    rng = np.random.default_rng(5)
    qs, ms = np.empty((steps, 4, n)), np.empty((steps, 4, n))
    for k in range(steps):
        y = bs.y
        qs[k] = y[6:10]
        w = y[10:13] + noise * rng.standard_normal((3, n))
        if road == "scalar":
            m = np.empty((4, n))
            for i in range(n):
                m[:, i] = chains[i].update(tuple(y[6:10, i]), tuple(w[:, i]), goals[i], DT,
                                           coll[i]).motors
        else:
            m = vc.update(y[6:10], w, G, DT, np.array(coll))
        ms[k] = m
        for _ in range(2):
            bs = step_batch(bv, bs, m.T, DT_PHYS, stand=True, kernel="numpy")
    integ = (np.array([c.integral for c in chains]).T if road == "scalar" else vc.integral)
    return qs, ms, integ


def _settling(qs, goals):
    from analysis.steps import step_metrics

    t = np.arange(qs.shape[0]) * DT
    out = []
    for i, g in enumerate(goals):
        m = step_metrics(t, qs[:, :, i], np.array([0.0]), np.array([g]),
                         include_initial=True)[0]
        out.append(math.inf if m.settling_time_s is None else m.settling_time_s)
    return np.array(out)


@pytest.fixture(scope="module")
def flights():
    """8 Iris and 8 racer airframes in one batch, with gyro noise, on both roads."""
    vi, pi, gi = _sample(8, 3, "iris")
    vr, pr, gr = _sample(8, 4, "racer")
    vs, ps, goals = vi + vr, pi + pr, gi + gr
    return (vs, ps, goals, _fly("scalar", vs, ps, goals, 600, 0.005),
            _fly("numpy", vs, ps, goals, 600, 0.005))


def test_numpy_road_is_the_scalar_chain_bit_for_bit(flights):
    vs, ps, goals, (qa, ma, ia), (qb, mb, ib) = flights
    assert np.array_equal(ma, mb)
    assert np.array_equal(qa, qb)
    assert np.array_equal(ia, ib)
    # what the issue asks, stated as such: attitudes within 1e-9 rad, settling within 1 ms
    sa, sb = _settling(qa, goals), _settling(qb, goals)
    assert np.array_equal(np.isfinite(sa), np.isfinite(sb))
    assert np.all(np.abs(sa[np.isfinite(sa)] - sb[np.isfinite(sb)]) < 1e-3)
    assert np.isfinite(sa).sum() >= 6  # real steps that settle
    # the sample saturated the allocator (a motor at a limit) on every airmode
    sat = np.any((ma <= 1e-12) | (ma >= 1.0 - 1e-12), axis=(0, 1))
    modes = np.array([p.px4_mc_airmode for p in ps])
    assert all(sat[modes == m].any() for m in (0, 1, 2))


def test_compiled_road_is_bit_identical_to_numpy_road(flights):
    pytest.importorskip("numba")
    vs, ps, goals, _, (qb, mb, ib) = flights
    qc, mc, ic = _fly("compiled", vs, ps, goals, 600, 0.005)
    assert np.array_equal(mb, mc)
    assert np.array_equal(qb, qc)
    assert np.array_equal(ib, ic)


_CTRL = st.floats(-3.0, 3.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(_CTRL, _CTRL, _CTRL, st.floats(0.0, 1.2), st.integers(0, 2)),
                min_size=1, max_size=12))
def test_allocator_matches_scalar_desaturation_on_saturating_commands(rows):
    """Torques up to 3x the normalized range (every vehicle its own branch of every
    desaturation: thrust only reduced or not, roll/pitch/yaw pushed out, all at once)."""
    v = load_vehicle("iris")
    by_mode = {m: params_for_vehicle(v, overrides={"ATT_CONTROLLER": 1.0, "MC_AIRMODE": m})
               for m in (0, 1, 2)}
    ps = [by_mode[r[4]] for r in rows]
    ctrl = np.array([[r[0], r[1], r[2], 0.0, 0.0, -r[3]] for r in rows]).T
    m, un, ach = VectorAllocator(ps).allocate(ctrl)
    for i, p in enumerate(ps):
        ref = SequentialDesaturation(p).allocate(tuple(float(c) for c in ctrl[:, i]))
        assert tuple(m[:, i]) == ref.motors
        assert tuple(un[:, i]) == ref.unallocated
        assert bool(ach[i]) == ref.torque_achieved


def test_vector_chain_refuses_bad_input_naming_the_vehicle():
    v = load_vehicle("iris")
    p = params_for_vehicle(v, overrides={"ATT_CONTROLLER": 1.0})
    vc = VectorPx4Chain([p, p])
    q = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    with pytest.raises(ValueError, match="vehicle 1"):
        vc.update(q, np.zeros((3, 2)), np.array([1.0, 0, 0, 0])[:, None], DT, np.ones(2) * 0.5)
    with pytest.raises(ValueError, match="ATT_CONTROLLER"):
        VectorPx4Chain([params_for_vehicle(v)])
    with pytest.raises(ValueError, match="finite"):
        vc.update(np.eye(4)[:, :2] * 0 + np.array([[1.0], [0], [0], [0]]),
                  np.full((3, 2), np.nan), np.array([1.0, 0, 0, 0])[:, None], DT, 0.5)


def test_reset_restarts_as_the_scalar_chain():
    """After a flight, reset() and a second flight: still the scalar chain's (its reset keeps
    the acceleration filters' state, as GyroPipeline.reset does)."""
    v = load_vehicle("iris")
    p = params_for_vehicle(v, overrides={"ATT_CONTROLLER": 1.0, "IMU_DGYRO_CUTOFF": 0.0})
    ch, vc = Px4Chain(p), VectorPx4Chain([p])
    rng = np.random.default_rng(2)
    goal = (math.cos(0.6), math.sin(0.6), 0.0, 0.0)
    for k in range(300):
        if k == 150:
            ch.reset()
            vc.reset()
        g = tuple(float(x) for x in rng.normal(0.0, 2.0, 3))
        a = ch.update((1.0, 0.0, 0.0, 0.0), g, goal, DT, 0.4).motors
        b = vc.update(np.array([[1.0], [0.0], [0.0], [0.0]]), np.array(g)[:, None],
                      np.array(goal)[:, None], DT, np.array([0.4]))
        assert a == tuple(b[:, 0])


def test_px4_campaign_chunks_of_any_size_and_both_roads():
    """``controller = "px4"`` in a campaign spec: rows independent of the chunking (bit for
    bit, on the compiled road when numba is there), and the two roads' rows equal to rounding
    (the chain is bit for bit, above; the campaign's two physics kernels differ by rounding,
    1e-13 here, as for the SLERP law)."""
    from analysis.campaign import fly_chunk, parse_spec
    from tests.test_campaign_vector import SPEC

    s = parse_spec({**SPEC, "campaign": {**SPEC["campaign"], "controller": "px4",
                                         "duration_s": 1.0}})
    try:
        import numba  # noqa: F401

        road = "compiled"
    except ImportError:
        road = "numpy"
    whole = fly_chunk(s, 0, 6, kernel=road)
    parts = [fly_chunk(s, a, b, kernel=road) for a, b in ((0, 1), (1, 6))]
    for k, v in whole.items():
        joined = np.concatenate([p[k] for p in parts])
        if v.dtype == object:
            assert list(v) == list(joined)
        else:
            assert np.array_equal(v, joined, equal_nan=True), k
    assert set(whole["controller"]) == {"px4"}
    assert whole["settled"].any()  # real steps that settle
    if road == "compiled":
        other = fly_chunk(s, 0, 6, kernel="numpy")
        for k, v in whole.items():
            if v.dtype.kind == "f":
                assert np.allclose(v, other[k], rtol=0.0, atol=1e-9, equal_nan=True), k
            else:
                assert list(v) == list(other[k]), k


def test_fly_batch_vector_is_fly_batch_for_both_laws():
    """analysis.campaign.fly_batch_vector on a mixed list (SLERP and PX4 jobs, robustness
    cases with noise, bias, disturbance and slow motors): analysis.stepsim.fly_batch's flights
    exactly (what tools/compare_controllers.py's tables rest on)."""
    from analysis.campaign import fly_batch_vector
    from analysis.stepsim import CASES, StepJob, fly_batch
    from geometry import quaternion as qm

    v = load_vehicle("iris")
    goals = [qm.from_axis_angle((1, 0, 0), math.radians(90)),
             qm.from_axis_angle((0.3, -0.5, 0.8), math.radians(150))]
    jobs = []
    for c in (CASES[0], CASES[4], CASES[5]):  # inertia +30 %; gyro noise and bias; a torque
        for law in (1, 0):
            p = params_for_vehicle(v, overrides={"ATT_CONTROLLER": law})
            jobs += [StepJob(v, p, qm.IDENTITY, g, c, seed=3) for g in goals]
    a, b = fly_batch(jobs, 0.5), fly_batch_vector(jobs, 0.5)
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x.q, y.q)
        assert np.array_equal(x.motors, y.motors)
    assert any(np.ptp(r.motors) > 0.5 for r in a)  # real steps, both laws
