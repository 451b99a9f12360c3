"""The vectorised control loop against the scalar law and mixer, and the campaign's pieces that
need no engine: spec validation, per-run sampling, chunk invariance, online metrics."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from analysis.campaign import (
    SpecError,
    StepMetricsAccumulator,
    fly_chunk,
    parse_spec,
    run_values,
)
from analysis.steps import step_metrics
from analysis.stepsim import params_for_vehicle
from fc.control.mixer import Mixer
from fc.control.slerp import SlerpAttitudeController
from fc.control.vector import VectorMixer, VectorSlerp
from fc.params.table import hover_thrust_fraction
from sitl.batch import BatchState, BatchVehicles, step_batch
from sitl.dynamics import initial_state
from sitl.vehicle import load_vehicle

DT, DT_PHYS = 0.002, 0.001


def _sample(n: int, seed: int, base_name: str):
    """``n`` perturbed airframes (the FC keeps the nominal estimates), random steps up to 180
    degrees, some parameter variety (rate limit, learning off, saturation mode)."""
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
        over = {"ATT_RATE_MAX": float(rng.choice([360.0, 720.0, 1400.0])),
                "MIX_SAT_MODE": float(i % 4)}
        if i % 5 == 0:
            over["ATT_ACC_ADAPT"] = 1.0
        if i % 3 == 1:  # the margin about yaw (ATT_YAW_MARGIN) on every road
            over["ATT_YAW_MARGIN"] = 0.95
        ps.append(params_for_vehicle(base, overrides=over))
        ax = rng.normal(size=3)
        ax /= np.linalg.norm(ax)
        a = math.radians(180.0 if i == 1 else rng.uniform(10.0, 180.0))
        goals.append((math.cos(a / 2), *(math.sin(a / 2) * ax)))
    return base, vs, ps, goals


def _start(vs, ps):
    states = []
    for v, p in zip(vs, ps, strict=True):
        m = Mixer(p).mix(hover_thrust_fraction(p), (0.0, 0.0, 0.0)).motors
        states.append(initial_state(v, (0.0, 0.0, -10.0), (1.0, 0.0, 0.0, 0.0),
                                    rotor_speed=[v.rotor_speed_for(u) for u in m],
                                    on_ground=False))
    return BatchState.from_states(states)


def _fly(road: str, vs, ps, goals, steps: int):
    """Fly on ``road`` ("scalar", "numpy" or "compiled") with the same physics; returns the
    attitude series (steps, 4, N), the rates and the motor commands."""
    n = len(vs)
    bv = BatchVehicles(vs, share=False)
    bs = _start(vs, ps)
    G = np.array(goals).T
    hov = np.array([hover_thrust_fraction(p) for p in ps])
    if road == "scalar":
        ctl = [SlerpAttitudeController(p) for p in ps]
        mx = [Mixer(p) for p in ps]
    elif road == "numpy":
        law, vmix = VectorSlerp(ps), VectorMixer(ps)
    else:
        from fc.control.vector_compiled import CompiledLawMixer

        lm = CompiledLawMixer(ps)
    qs, ws, ms = np.empty((steps, 4, n)), np.empty((steps, 3, n)), np.empty((steps, 4, n))
    for k in range(steps):
        y = bs.y
        qs[k], ws[k] = y[6:10], y[10:13]
        if road == "scalar":
            m = np.empty((4, n))
            for i in range(n):
                o = ctl[i].update(tuple(y[6:10, i]), tuple(y[10:13, i]), goals[i], DT)
                mo = mx[i].mix(float(hov[i]), o.torque)
                ctl[i].set_saturated(mo.saturated, mo.torque)
                m[:, i] = mo.motors
        elif road == "numpy":
            tq = law.update(y[6:10], y[10:13], G, DT)
            m, ach, sat = vmix.mix(hov, tq)
            law.set_saturated(sat, ach)
        else:
            m = lm.step(y[6:10], y[10:13], G, hov, DT)
        ms[k] = m
        for _ in range(2):
            bs = step_batch(bv, bs, m.T, DT_PHYS, stand=True, kernel="numpy")
    return qs, ws, ms


def _settling(qs, goals):
    t = np.arange(qs.shape[0]) * DT
    out = []
    for i, g in enumerate(goals):
        m = step_metrics(t, qs[:, :, i], np.array([0.0]), np.array([g]),
                         include_initial=True)[0]
        out.append(math.inf if m.settling_time_s is None else m.settling_time_s)
    return np.array(out)


@pytest.fixture(scope="module")
def flights():
    """Iris and racer samples flown by the scalar classes and by the numpy road."""
    res = {}
    for name, seed in (("iris", 1), ("racer", 2)):
        base, vs, ps, goals = _sample(10, seed, name)
        res[name] = (vs, ps, goals, _fly("scalar", vs, ps, goals, 400),
                     _fly("numpy", vs, ps, goals, 400))
    return res


@pytest.mark.parametrize("name", ["iris", "racer"])
def test_numpy_road_matches_scalar_law(flights, name):
    vs, ps, goals, (qa, _, ma), (qb, _, mb) = flights[name]
    # attitudes within 1e-9 rad (the angle between two close unit quaternions of the same
    # sign is 4 asin(|qa - qb| / 2), about 2 |qa - qb|)
    sign = np.where(np.sum(qa * qb, axis=1) < 0.0, -1.0, 1.0)[:, None, :]
    gap = np.linalg.norm(qa - sign * qb, axis=1)
    assert float(np.max(4.0 * np.arcsin(np.minimum(gap / 2.0, 1.0)))) < 1e-9
    sa, sb = _settling(qa, goals), _settling(qb, goals)
    assert np.all(np.isfinite(sa) == np.isfinite(sb))
    fin = np.isfinite(sa)
    assert fin.sum() >= 5  # the sample flies real steps (most settle within 0.8 s)
    assert np.all(np.abs(sa[fin] - sb[fin]) < 1e-3)
    # the sample exercised the saturated mixer (motors at a limit) and big steps
    assert np.any((ma <= 1e-9) | (ma >= 1.0 - 1e-9))


def test_compiled_road_is_bit_identical_to_numpy_road(flights):
    pytest.importorskip("numba")
    vs, ps, goals, _, (qb, wb, mb) = flights["racer"]
    qc, wc, mc = _fly("compiled", vs, ps, goals, 400)
    assert np.array_equal(mb, mc)
    assert np.array_equal(qb, qc)


def test_vector_law_refuses_bad_quaternions_naming_the_vehicle():
    base, vs, ps, goals = _sample(3, 5, "iris")
    law = VectorSlerp(ps)
    q = np.array([[1.0, 0.0, 0.0, 0.0]] * 3).T
    q[:, 2] = 0.0
    with pytest.raises(ValueError, match="vehicle 2"):
        law.update(q, np.zeros((3, 3)), np.array(goals).T, DT)
    with pytest.raises(ValueError, match="not there yet"):
        VectorSlerp([params_for_vehicle(base, overrides={"ATT_CONTROLLER": 1})])


# ------------------------------------------------------------------------------- metrics


@pytest.mark.parametrize("road", ["numpy", "compiled"])
def test_online_metrics_equal_step_metrics(road):
    base, vs, ps, goals = _sample(8, 3, "iris")
    goals[0] = (math.cos(math.radians(176) / 2), 0.0, math.sin(math.radians(176) / 2), 0.0)
    qs, ws, _ = _fly("numpy", vs, ps, goals, 300)
    acc = StepMetricsAccumulator(qs[0].copy(), np.array(goals).T, DT)
    if road == "compiled":
        pytest.importorskip("numba")
        assert acc.use_compiled()
    for k in range(qs.shape[0]):
        acc.sample(qs[k], ws[k])
    r = acc.result()
    t = np.arange(qs.shape[0]) * DT
    for i, g in enumerate(goals):
        m = step_metrics(t, qs[:, :, i], np.array([0.0]), np.array([g]), w=ws[:, :, i],
                         include_initial=True)[0]
        assert bool(r["settled"][i]) == (m.settling_time_s is not None)
        if m.settling_time_s is not None:
            assert r["settling_time_s"][i] == pytest.approx(m.settling_time_s, abs=1e-9)
        assert r["overshoot_deg"][i] == pytest.approx(m.overshoot_deg, abs=1e-7)
        assert r["great_circle_deviation_deg"][i] == pytest.approx(
            m.max_great_circle_deviation_deg, abs=1e-6)
        assert r["peak_rate_dps"][i] == pytest.approx(m.peak_rate_dps, rel=1e-12)
        assert r["final_error_deg"][i] == pytest.approx(m.final_error_deg, abs=1e-9)
        assert r["step_deg"][i] == pytest.approx(m.step_deg, abs=1e-9)
    assert 0 < int(np.sum(r["settled"])) < 8 or np.all(r["settled"])


# ------------------------------------------------------------------------------- the spec

SPEC = {
    "campaign": {"runs": 9, "seed": 11, "duration_s": 0.3, "kernel": "numpy"},
    "vehicle": {"base": "iris", "inertia_scale": {"dist": "uniform", "low": 0.7, "high": 1.3},
                "tau_scale": {"dist": "loguniform", "low": 0.5, "high": 2.0},
                "kf_scale": {"dist": "normal", "mean": 1.0, "std": 0.05},
                "com_offset_x_m": {"dist": "normal", "mean": 0.0, "std": 0.01},
                "weak_motor": "random",
                "weak_motor_scale": {"dist": "uniform", "low": 0.8, "high": 1.0}},
    "disturbance": {"gyro_noise_std_dps": 0.5,
                    "torque_y_nm": {"dist": "normal", "mean": 0.0, "std": 0.05}},
    "step": {"axis": "random", "angle_deg": {"dist": "uniform", "low": 10, "high": 180}},
    "params": {"ATT_RATE_MAX": [360, 720]},
}


def _with(path: str, value):
    import copy

    d = copy.deepcopy(SPEC)
    t, _, k = path.partition(".")
    if value is None:
        del d[t][k]
    else:
        d.setdefault(t, {})[k] = value
    return d


@pytest.mark.parametrize(
    "path,value,words",
    [
        ("vehicle.mass_scal", 1.0, ["[vehicle] mass_scal", "unknown key"]),
        ("vehicle.tau_scale", {"dist": "gauss", "mean": 1, "std": 0.1},
         ["[vehicle] tau_scale.dist", "gauss"]),
        ("vehicle.tau_scale", {"dist": "loguniform", "low": 0.0, "high": 2.0},
         ["tau_scale.low", "loguniform"]),
        ("vehicle.inertia_scale", {"dist": "uniform", "low": 1.3, "high": 0.7},
         ["inertia_scale", "low"]),
        ("vehicle.kf_scale", {"dist": "normal", "mean": 1.0}, ["kf_scale.std", "missing"]),
        ("vehicle.mass_scale", -1.0, ["mass_scale", "outside"]),
        ("step.angle_deg", {"dist": "uniform", "low": 10, "high": 270}, ["angle_deg", "180"]),
        ("step.axis", "sideways", ["[step] axis"]),
        ("campaign.runs", 0, ["[campaign] runs"]),
        ("campaign.controller", "pid", ["[campaign] controller", "slerp, px4", "'pid'"]),
        ("params.ATT_CONTROLLER", 1, ["[params] ATT_CONTROLLER", "[campaign] controller"]),
        ("campaign.dt_phys_s", 0.0015, ["dt_phys_s"]),
        ("params.ATT_RATE_MAX", [360, 99999], ["ATT_RATE_MAX"]),
        ("params.NOPE", 1.0, ["NOPE"]),
        ("campaign.duration", 3.0, ["[campaign] duration", "unknown key"]),
    ],
)
def test_bad_specs_are_refused_naming_the_key(path, value, words):
    with pytest.raises(SpecError) as e:
        parse_spec(_with(path, value), "spec.toml")
    msg = str(e.value)
    assert msg.startswith("spec.toml: ")
    for w in words:
        assert w in msg


def test_run_values_depend_on_seed_and_run_only():
    a = parse_spec(SPEC)
    b = parse_spec(_with("campaign.runs", 5000))
    c = parse_spec(_with("campaign.seed", 12))
    for i in (0, 3, 8):
        va = run_values(a, i)
        assert va == run_values(b, i)
        assert va != run_values(c, i)
        assert set(va) >= set(a.sampled_fields) | {"axis_x", "axis_y", "axis_z", "weak_motor"}
    assert run_values(a, 0) != run_values(a, 1)


def test_grid_and_columns():
    s = parse_spec(SPEC)
    out = fly_chunk(s, 0, 2)
    assert list(out["run"]) == [0, 0, 1, 1] and list(out["point"]) == [0, 1, 0, 1]
    assert list(out["ATT_RATE_MAX"]) == [360.0, 720.0, 360.0, 720.0]
    for f in s.sampled_fields:  # the same airframe for both grid points
        assert out[f][0] == out[f][1]
    assert np.allclose(out["step_angle_deg"], out["angle_deg"])


@pytest.mark.parametrize("kernel", ["numpy", "compiled"])
def test_chunks_of_any_size_give_identical_rows(kernel):
    if kernel == "compiled":
        pytest.importorskip("numba")
    s = parse_spec(SPEC)
    whole = fly_chunk(s, 0, 9, kernel=kernel)
    parts = [fly_chunk(s, a, b, kernel=kernel) for a, b in ((0, 1), (1, 5), (5, 9))]
    for k, v in whole.items():
        joined = np.concatenate([p[k] for p in parts])
        if v.dtype == object:
            assert list(v) == list(joined)
        else:
            assert np.array_equal(v, joined, equal_nan=True), k


def test_fly_batch_vector_matches_fly_batch():
    """The step sets of tools/sweep_gains.py on the vectorised law: the scalar fly_batch's
    results to rounding, robustness cases (noise, bias, disturbance, slow motors) included."""
    from analysis.campaign import fly_batch_vector
    from analysis.stepsim import CASES, StepJob, fly_batch
    from geometry import quaternion as qm

    v = load_vehicle("iris")
    goals = [qm.from_axis_angle((1, 0, 0), math.radians(90)),
             qm.from_axis_angle((0.3, -0.5, 0.8), math.radians(150))]
    jobs = []
    for c in (None, CASES[0], CASES[4], CASES[5], CASES[6]):
        p = params_for_vehicle(v)  # the case perturbs the plant (analysis.stepsim.sim_vehicle)
        jobs += [StepJob(v, p, qm.IDENTITY, g, c or CASES[0].__class__(), seed=3) for g in goals]
    a = fly_batch(jobs, 0.6)
    b = fly_batch_vector(jobs, 0.6)
    for x, y in zip(a, b, strict=True):
        assert float(np.max(np.abs(x.q - y.q))) < 1e-9
        if math.isfinite(x.settling_s):
            assert abs(x.settling_s - y.settling_s) < 1e-3
        else:
            assert not math.isfinite(y.settling_s)
        assert x.metrics.overshoot_deg == pytest.approx(y.metrics.overshoot_deg, abs=1e-6)


def test_rotor_lag_learning_matches_scalar_law_on_and_off():
    """Rotor-lag learning (fitted with the effectiveness) on both roads as in the scalar law,
    switched per vehicle as the scalar ``learn_lag``: slow-rotor plants learn a longer lag
    where it is on and keep the nominal one where it is off; the roads agree with the scalar
    law (and the compiled road with the numpy one, bit for bit)."""
    base, vs, ps, goals = _sample(6, 7, "iris")
    vs = [dataclasses.replace(v, tau_up=base.tau_up * 2.0, tau_down=base.tau_down * 2.0)
          for v in vs]
    ps = [dataclasses.replace(p, accel_adapt_min=0.5) for p in ps]
    on = [i % 2 == 0 for i in range(6)]
    n, steps = len(vs), 150
    G = np.array(goals).T
    hov = np.array([hover_thrust_fraction(p) for p in ps])
    ctl = [SlerpAttitudeController(p) for p in ps]
    for c, o in zip(ctl, on, strict=True):
        c.learn_lag = o
    mx = [Mixer(p) for p in ps]
    law, vmix = VectorSlerp(ps, learn_lag=on), VectorMixer(ps)
    roads = ["scalar", "numpy"]
    try:
        from fc.control.vector_compiled import CompiledLawMixer

        lm = CompiledLawMixer(ps, learn_lag=on)
        roads.append("compiled")
    except (ImportError, ValueError):
        lm = None
    bv = BatchVehicles(vs, share=False)
    states = {r: _start(vs, ps) for r in roads}
    for _ in range(steps):
        ms = {}
        y = states["scalar"].y
        m = np.empty((4, n))
        for i in range(n):
            o = ctl[i].update(tuple(y[6:10, i]), tuple(y[10:13, i]), goals[i], DT)
            mo = mx[i].mix(float(hov[i]), o.torque)
            ctl[i].set_saturated(mo.saturated, mo.torque)
            m[:, i] = mo.motors
        ms["scalar"] = m
        y = states["numpy"].y
        tq = law.update(y[6:10], y[10:13], G, DT)
        ms["numpy"], ach, sat = vmix.mix(hov, tq)
        law.set_saturated(sat, ach)
        if lm is not None:
            y = states["compiled"].y
            ms["compiled"] = lm.step(y[6:10], y[10:13], G, hov, DT)
            assert np.array_equal(ms["compiled"], ms["numpy"])
        for r in roads:
            for _ in range(2):
                states[r] = step_batch(bv, states[r], ms[r].T, DT_PHYS, stand=True,
                                       kernel="numpy")
    scalar_scale = np.array([c._lag_scale for c in ctl])
    assert np.array_equal(law.lag_scale, scalar_scale)
    assert np.all(scalar_scale[~np.array(on)] == 1.0)
    assert np.any(scalar_scale[np.array(on)] > 1.0)  # the slow rotors were learned
    assert np.allclose(law.effectiveness, [c.effectiveness for c in ctl], rtol=0, atol=1e-12)
    assert float(np.max(np.abs(states["scalar"].y[6:10] - states["numpy"].y[6:10]))) < 1e-9
    if lm is not None:
        assert np.array_equal(lm.lag_scale, law.lag_scale)
        assert np.array_equal(states["compiled"].y, states["numpy"].y)


def test_vector_roads_refuse_a_feed_forward_rate_naming_the_vehicle():
    base, vs, ps, goals = _sample(3, 5, "iris")
    law = VectorSlerp(ps)
    q = np.array([[1.0, 0.0, 0.0, 0.0]] * 3).T
    ff = np.zeros((3, 3))
    law.update(q, np.zeros((3, 3)), np.array(goals).T, DT, ff)  # zero: fine
    ff[2, 1] = 0.3
    with pytest.raises(ValueError, match="vehicle 1.*moving target"):
        law.update(q, np.zeros((3, 3)), np.array(goals).T, DT, ff)
    with pytest.raises(ValueError, match="learn_lag"):
        VectorSlerp(ps, learn_lag=[True, False])


def test_stand_stepper_is_step_batch_bit_for_bit():
    """sitl.batch.StandStepper (the campaigns' physics loop) against step_batch on the stand,
    compiled road, one thread, and against the kernel integrating the translation too (what
    step_batch did before the stand skipped it) with the stand applied afterwards: the same
    bits, step after step; a caller's state is left untouched."""
    pytest.importorskip("numba")
    import sitl.batch as sb
    from sitl.batch import StandStepper

    base, vs, ps, goals = _sample(6, 9, "iris")
    bv = BatchVehicles(vs, share=False)
    bs = _start(vs, ps)
    rng = np.random.default_rng(4)
    torque = rng.normal(0.0, 0.05, (6, 3))
    st = StandStepper(bv, DT_PHYS, torque)
    kern, P = sb._numba_kernel(), sb._param_rows(bv, DT_PHYS)
    y = bs.y
    full = bs.y.copy()
    for k in range(40):
        u = rng.uniform(0.0, 1.0, (4, 6))
        m = 2 if k % 3 else 1
        y = st.step(y, u, m)
        if k == 0:
            assert np.array_equal(_start(vs, ps).y, bs.y)  # a caller's state is not modified
        for _ in range(m):
            bs = step_batch(bv, bs, u.T, DT_PHYS, stand=True, external_torque_body=torque,
                            kernel="compiled", threads=1)
            out = np.empty_like(full)
            kern(full, u, sb._ONE, sb._ZERO, np.ascontiguousarray(torque.T), sb._ZERO, P,
                 DT_PHYS, 0, 6, out, False)
            out[0:3], out[3:6] = full[0:3], 0.0
            full = out
        assert np.array_equal(y, bs.y)
        assert np.array_equal(y, full)
    assert not np.array_equal(y[6:10], _start(vs, ps).y[6:10])  # it really rotated
