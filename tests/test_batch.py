"""sitl.batch agrees with N separate single-vehicle runs (own parameters, inputs, disturbances)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import sitl.batch as batch_mod
from sitl.batch import BatchState, BatchVehicles, step_batch
from sitl.dynamics import initial_state, make_stepper
from sitl.vehicle import default_vehicle, hover_command, load_vehicle

DT = 0.001


def _fleet(rng: np.random.Generator, n: int):
    base = [default_vehicle(), load_vehicle("racer")]
    out = []
    for i in range(n):
        b = base[i % 2]
        J = np.array(b.inertia) * rng.uniform(0.8, 1.2)
        J[0, 2] = J[2, 0] = rng.normal(0, 0.02) * J[0, 0]  # full tensors
        out.append(
            dataclasses.replace(
                b,
                mass=b.mass * rng.uniform(0.8, 1.2),
                inertia=tuple((float(r[0]), float(r[1]), float(r[2])) for r in J),
                drag_linear=b.drag_linear * rng.uniform(0.5, 1.5),
                tau_up=b.tau_up * rng.uniform(0.8, 1.2),
            )
        )
    return out


def test_batch_matches_single_runs_with_own_parameters_commands_and_disturbances() -> None:
    rng = np.random.default_rng(1)
    n = 12
    vehicles = _fleet(rng, n)
    states = []
    for i, v in enumerate(vehicles):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        z = {3: 0.0, 5: -1.0}.get(i, -20.0)  # one starts on the ground, one low
        states.append(
            initial_state(
                v,
                (rng.normal(), rng.normal(), z),
                tuple(q),
                tuple(rng.normal(0, 1, 3)),
                rotor_speed=v.rotor_speed_for(hover_command(v)),
            )
        )
    armed = np.ones(n, dtype=bool)
    armed[5] = False  # this one falls
    stand = np.zeros(n, dtype=bool)
    stand[7] = True
    force = rng.normal(0, 0.5, (n, 3))
    torque = rng.normal(0, 0.01, (n, 3))
    wind = rng.normal(0, 3, (n, 3))
    params = BatchVehicles.from_vehicles(vehicles)
    batch = BatchState.from_states(states)
    steppers = [make_stepper(v, DT) for v in vehicles]
    hovers = np.array([hover_command(v) for v in vehicles])
    for k in range(600):
        cmds = np.clip(hovers[:, None] + rng.normal(0, 0.05, (n, 4)), 0, 1)
        if k > 300:
            cmds[3] = 1.0  # the grounded one takes off
        batch = step_batch(
            params,
            batch,
            cmds,
            DT,
            armed=armed,
            stand=stand,
            external_force_world=force,
            external_torque_body=torque,
            wind_world=wind,
        )
        for i in range(n):
            states[i] = steppers[i](
                states[i],
                tuple(cmds[i]),
                bool(armed[i]),
                bool(stand[i]),
                tuple(force[i]),
                tuple(torque[i]),
                tuple(wind[i]),
            )
    for i in range(n):
        s, b = states[i], batch.state(i)
        for name in ("position", "velocity", "q", "w_body", "rotor_speed"):
            np.testing.assert_allclose(
                getattr(b, name), getattr(s, name), rtol=0, atol=1e-9, err_msg=f"vehicle {i} {name}"
            )
        assert b.on_ground == s.on_ground
        assert b.time == pytest.approx(s.time)
    # the scenario exercised what it meant to
    assert not states[3].on_ground  # took off
    assert states[5].on_ground  # fell and landed
    assert states[7].position == pytest.approx(batch.state(7).position)


def test_shared_inputs_broadcast_and_views_are_n_by_k() -> None:
    v = default_vehicle()
    n = 5
    params = BatchVehicles.replicate(v, n)
    s = BatchState.from_states([initial_state(v, (0, 0, -5), rotor_speed=0.0)] * n)
    u = hover_command(v)
    s = step_batch(params, s, (u, u, u, u), DT, wind_world=(1.0, 0.0, 0.0))
    assert s.position.shape == (n, 3) and s.q.shape == (n, 4) and s.rotor_speed.shape == (n, 4)
    assert np.all(s.velocity[:, 0] > 0)  # pushed by the wind
    with pytest.raises(ValueError):
        step_batch(params, s, np.zeros((n + 1, 4)), DT)
    with pytest.raises(ValueError, match="dt"):
        step_batch(params, s, (0, 0, 0, 0), -1.0)


def test_batch_conserves_angular_momentum_torque_free() -> None:
    v = dataclasses.replace(
        default_vehicle(),
        drag_angular=0.0,
        inertia=((0.02, 0.001, 0.0), (0.001, 0.03, 0.0), (0.0, 0.0, 0.05)),
    )
    n = 4
    rng = np.random.default_rng(3)
    states = [initial_state(v, (0, 0, -1000), w_body=tuple(rng.normal(0, 2, 3))) for _ in range(n)]
    params = BatchVehicles.replicate(v, n)
    b = BatchState.from_states(states)

    def L(bs: BatchState) -> np.ndarray:
        J = np.array(v.inertia)
        out = []
        for i in range(n):
            qw, qx, qy, qz = bs.q[i]
            R = np.array(
                [
                    [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)],
                    [2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)],
                    [2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)],
                ]
            )
            out.append(R @ J @ bs.w_body[i])
        return np.array(out)

    l0 = L(b)
    for _ in range(2000):
        b = step_batch(params, b, (0, 0, 0, 0), DT, armed=False, stand=True)
    assert np.max(np.abs(L(b) - l0)) / np.max(np.abs(l0)) < 1e-7
    assert math.isclose(b.time, 2.0)


def _need_kernel() -> None:
    if batch_mod._numba_kernel() is None:
        pytest.skip("the compiled kernel needs numba (extra 'fast')")


def _mixed_run(
    n: int,
    steps: int,
    threads: int,
    seed: int = 5,
    shared: bool = False,
    cols: slice = slice(None),
    share: bool = True,
    kernel: str = "auto",
):
    """A batch with own parameters (or one shared vehicle), ground, stand, disturbances.

    Every input is drawn for all ``n`` vehicles; ``cols`` flies only those columns of it, so a
    chunk of the batch sees exactly the inputs it has in the whole.
    """
    rng = np.random.default_rng(seed)
    vehicles = [default_vehicle()] * n if shared else _fleet(rng, n)
    states = []
    for i, v in enumerate(vehicles):
        q = rng.normal(size=4)
        z = 0.0 if i % 7 == 3 else -0.01 if i % 7 == 5 else -20.0
        states.append(
            initial_state(
                v,
                (rng.normal(), rng.normal(), z),
                tuple(q / np.linalg.norm(q)),
                tuple(rng.normal(0, 1, 3)),
                rotor_speed=v.rotor_speed_for(hover_command(v)),
            )
        )
    armed = rng.uniform(size=n) > 0.1
    stand = rng.uniform(size=n) < 0.1
    force = rng.normal(0, 0.5, (n, 3))
    torque = rng.normal(0, 0.01, (n, 3))
    wind = rng.normal(0, 3, (n, 3))
    params = BatchVehicles.from_vehicles(vehicles[cols], share=share)
    b = BatchState.from_states(states[cols])
    hovers = np.array([hover_command(v) for v in vehicles])
    for _ in range(steps):
        cmds = np.clip(hovers[:, None] + rng.normal(0, 0.3, (n, 4)), 0, 1)
        b = step_batch(
            params,
            b,
            cmds[cols],
            DT,
            armed=armed[cols],
            stand=stand[cols],
            external_force_world=force[cols],
            external_torque_body=torque[cols],
            wind_world=wind[cols],
            threads=threads,
            kernel=kernel,
        )
    return b


@pytest.mark.parametrize("compiled", [False, True])
@pytest.mark.parametrize("shared", [False, True])
def test_thread_split_gives_identical_results(
    monkeypatch: pytest.MonkeyPatch, compiled: bool, shared: bool
) -> None:
    if compiled:
        _need_kernel()
    monkeypatch.setattr(batch_mod, "NUMBA_MIN_N", 1 if compiled else 1 << 62)
    n = 301  # odd, so the blocks differ in size
    one = _mixed_run(n, 60, threads=1, shared=shared)
    assert one.on_ground.any() and not one.on_ground.all()
    for k in (2, 3):
        split = _mixed_run(n, 60, threads=k, shared=shared)
        assert np.array_equal(split.y, one.y)  # bit for bit, not merely close
        assert np.array_equal(split.on_ground, one.on_ground)


@pytest.mark.parametrize("kernel", ["numpy", "compiled"])
@pytest.mark.parametrize("shared", [False, True])
def test_chunks_of_a_batch_give_identical_results(kernel: str, shared: bool) -> None:
    """A campaign splits its vehicles into chunks of any size, a chunk of one included: with
    ``share=False`` and a named kernel, no bit may depend on the chunk."""
    if kernel == "compiled":
        _need_kernel()
    n = 301
    whole = _mixed_run(n, 60, threads=1, shared=shared, share=False, kernel=kernel)
    parts = [slice(0, 1), slice(1, 38), slice(38, 203), slice(203, n)]
    ys = [
        _mixed_run(n, 60, threads=1, shared=shared, cols=c, share=False, kernel=kernel).y
        for c in parts
    ]
    assert np.array_equal(np.concatenate(ys, axis=1), whole.y)


def test_shared_roads_agree_with_per_vehicle_roads() -> None:
    """``share`` only changes rounding: the shared floats and matrices give the same flight."""
    n = 301
    for shared in (False, True):
        fast = _mixed_run(n, 60, threads=1, shared=shared, kernel="numpy")
        plain = _mixed_run(n, 60, threads=1, shared=shared, share=False, kernel="numpy")
        np.testing.assert_allclose(fast.y, plain.y, rtol=0, atol=1e-9)


def test_unknown_kernel_is_refused() -> None:
    v = default_vehicle()
    params = BatchVehicles.replicate(v, 2)
    state = BatchState.from_states([initial_state(v)] * 2)
    with pytest.raises(ValueError, match="kernel"):
        step_batch(params, state, np.full(4, 0.5), DT, kernel="gpu")


def test_compiled_kernel_matches_numpy_path(monkeypatch: pytest.MonkeyPatch) -> None:
    _need_kernel()
    n = 64
    monkeypatch.setattr(batch_mod, "NUMBA_MIN_N", 1)
    compiled = _mixed_run(n, 300, threads=2)
    monkeypatch.setattr(batch_mod, "NUMBA_MIN_N", 1 << 62)
    plain = _mixed_run(n, 300, threads=1)
    np.testing.assert_allclose(compiled.y, plain.y, rtol=0, atol=1e-9)
    assert np.array_equal(compiled.on_ground, plain.on_ground)


def test_compiled_kernel_matches_single_runs(monkeypatch: pytest.MonkeyPatch) -> None:
    """The first test of this file again, through the compiled kernel when numba is there."""
    _need_kernel()
    monkeypatch.setattr(batch_mod, "NUMBA_MIN_N", 1)
    test_batch_matches_single_runs_with_own_parameters_commands_and_disturbances()
