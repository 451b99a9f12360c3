"""Physics tests for sitl.dynamics: conservation laws, analytic solutions, an independent
integrator, ground contact and the test stand. Nothing here compares the step with itself."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sitl.dynamics import (
    State,
    angular_momentum_world,
    initial_state,
    kinetic_energy,
    make_stepper,
    rotate,
    rotor_wrench,
    step,
)
from sitl.vehicle import GRAVITY, Vehicle, default_vehicle, hover_command, load_vehicle

DT = 0.001


def _bare(v: Vehicle, inertia: tuple[tuple[float, float, float], ...] | None = None) -> Vehicle:
    """The vehicle without aerodynamic drag (and optionally another inertia tensor)."""
    return dataclasses.replace(
        v, drag_linear=0.0, drag_angular=0.0, inertia=inertia if inertia else v.inertia
    )


FULL_TENSOR = ((0.021, 0.002, -0.003), (0.002, 0.034, 0.0015), (-0.003, 0.0015, 0.052))


def _run(v: Vehicle, s: State, cmds, n: int, dt: float = DT, **kw) -> State:
    f = make_stepper(v, dt)
    armed = kw.get("armed", True)
    stand = kw.get("stand", False)
    force = kw.get("external_force_world", (0.0, 0.0, 0.0))
    torque = kw.get("external_torque_body", (0.0, 0.0, 0.0))
    wind = kw.get("wind_world", (0.0, 0.0, 0.0))
    for _ in range(n):
        s = f(s, cmds, armed, stand, force, torque, wind)
    return s


# ------------------------------------------------------------------------- rigid body


@pytest.mark.parametrize("stand", [True, False])
def test_torque_free_tumbling_conserves_energy_and_world_angular_momentum(stand: bool) -> None:
    v = _bare(default_vehicle(), FULL_TENSOR)
    s0 = initial_state(v, (0.0, 0.0, -1000.0), w_body=(2.0, -3.0, 1.5), rotor_speed=0.0)
    e0 = kinetic_energy(v, s0) - 0.5 * v.mass * 0.0
    l0 = np.array(angular_momentum_world(v, s0))
    s = s0
    f = make_stepper(v, DT)
    worst_e = worst_l = 0.0
    for _ in range(10):  # 10 s, checked every second
        for _ in range(1000):
            s = f(s, (0.0,) * 4, False, stand, (0, 0, 0), (0, 0, 0), (0, 0, 0))
        rot_e = kinetic_energy(v, dataclasses.replace(s, velocity=(0.0, 0.0, 0.0)))
        worst_e = max(worst_e, abs(rot_e - e0) / e0)
        worst_l = max(worst_l, float(np.linalg.norm(angular_momentum_world(v, s) - l0)))
    assert worst_e < 1e-6
    assert worst_l / np.linalg.norm(l0) < 1e-6
    assert abs(s.time - 10.0) < 1e-9
    # it really tumbled: the body rates changed a lot
    assert np.linalg.norm(np.subtract(s.w_body, s0.w_body)) > 0.5


def _spin_deviation(axis: int, seconds: float = 8.0) -> float:
    """Spin about a principal axis with a 1e-3 rad/s nudge; largest off-axis rate seen."""
    J = ((0.01, 0.0, 0.0), (0.0, 0.02, 0.0), (0.0, 0.0, 0.03))
    v = _bare(default_vehicle(), J)
    w = [1e-3, 1e-3, 1e-3]
    w[axis] = 5.0
    s = initial_state(v, w_body=tuple(w), rotor_speed=0.0)
    f = make_stepper(v, DT)
    worst = 0.0
    for _ in range(int(seconds / DT)):
        s = f(s, (0.0,) * 4, False, True, (0, 0, 0), (0, 0, 0), (0, 0, 0))
        off = math.sqrt(sum(s.w_body[i] ** 2 for i in range(3) if i != axis))
        worst = max(worst, off)
    return worst


def test_intermediate_axis_is_unstable_major_and_minor_are_not() -> None:
    assert _spin_deviation(1) > 1.0  # the nudge grows to the size of the spin (a flip)
    assert _spin_deviation(0) < 0.01
    assert _spin_deviation(2) < 0.01


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_single_axis_torque_step_matches_j_alpha(axis: int) -> None:
    v = _bare(default_vehicle())  # diagonal inertia: rates stay on the axis
    tau = [0.0, 0.0, 0.0]
    tau[axis] = 0.05
    s = initial_state(v, rotor_speed=0.0)
    t = 0.5
    s = _run(
        v, s, (0,) * 4, int(round(t / DT)), armed=False, stand=True, external_torque_body=tuple(tau)
    )
    alpha = tau[axis] / v.inertia[axis][axis]
    assert s.w_body[axis] == pytest.approx(alpha * t, rel=1e-9)
    angle = 0.5 * alpha * t * t
    expect_q = [math.cos(angle / 2), 0.0, 0.0, 0.0]
    expect_q[1 + axis] = math.sin(angle / 2)
    assert np.allclose(s.q, expect_q, atol=1e-9)


def test_full_tensor_torque_step_initial_acceleration_is_j_inverse_tau() -> None:
    v = load_vehicle("racer")
    tau = np.array([0.01, -0.02, 0.005])
    s = initial_state(v, rotor_speed=0.0)
    h = 1e-5
    s1 = step(v, s, (0,) * 4, h, armed=False, stand=True, external_torque_body=tuple(tau))
    alpha = np.array(s1.w_body) / h
    J = np.array(v.inertia)
    np.testing.assert_allclose(J @ alpha, tau, rtol=1e-6, atol=1e-12)


def test_rotor_torque_signs_follow_px4_quad_x() -> None:
    v = default_vehicle()
    # rotor 1: front-right, CCW -> lifts the right and the front, reaction torque +z
    thrust, (tx, ty, tz) = rotor_wrench(v, (800.0, 0.0, 0.0, 0.0))
    assert thrust > 0 and tx < 0 and ty > 0 and tz > 0
    # rotor 3: front-left, CW
    _, (tx, ty, tz) = rotor_wrench(v, (0.0, 0.0, 800.0, 0.0))
    assert tx > 0 and ty > 0 and tz < 0
    # CCW pair faster than the CW pair: body yaws positive (nose right in FRD)
    s = initial_state(v, (0, 0, -10), rotor_speed=0.0)
    s = _run(v, s, (0.7, 0.7, 0.6, 0.6), 200, stand=True)
    assert s.w_body[2] > 0
    # front and rear arms differ in y (0.22 / 0.20 m), so the CCW diagonal also rolls a bit,
    # but the x positions are symmetric: no pitch torque
    _, (_, ty, _) = rotor_wrench(v, s.rotor_speed)
    assert abs(ty) < 1e-12


# ----------------------------------------------------------------------------- motors


def test_motor_lag_matches_its_exponential_up_down_and_disarmed() -> None:
    v = default_vehicle()
    s = initial_state(v, rotor_speed=v.omega_idle)
    t = 0.04
    s = _run(v, s, (1.0, 0.25, 1.0, 0.0), int(round(t / DT)), stand=True)
    w_max = v.omega_max
    w_q = v.omega_idle + 0.25 * (v.omega_max - v.omega_idle)
    expect_up = w_max + (v.omega_idle - w_max) * math.exp(-t / v.tau_up)
    expect_q = w_q + (v.omega_idle - w_q) * math.exp(-t / v.tau_up)
    assert s.rotor_speed[0] == pytest.approx(expect_up, rel=1e-12)
    assert s.rotor_speed[1] == pytest.approx(expect_q, rel=1e-12)
    assert s.rotor_speed[3] == pytest.approx(v.omega_idle, rel=1e-12)
    # spin down toward idle with tau_down
    w0 = s.rotor_speed[0]
    s = _run(v, s, (0.0,) * 4, int(round(t / DT)), stand=True)
    assert s.rotor_speed[0] == pytest.approx(
        v.omega_idle + (w0 - v.omega_idle) * math.exp(-t / v.tau_down), rel=1e-12
    )
    # disarmed: targets 0, commands ignored
    w0 = s.rotor_speed[0]
    s = _run(v, s, (1.0,) * 4, int(round(t / DT)), stand=True, armed=False)
    assert s.rotor_speed[0] == pytest.approx(w0 * math.exp(-t / v.tau_down), rel=1e-12)


def test_commands_are_clamped() -> None:
    v = default_vehicle()
    s = initial_state(v, rotor_speed=v.omega_max)
    s = _run(v, s, (5.0, 1.0, -3.0, 0.0), 500, stand=True)
    assert s.rotor_speed[0] == pytest.approx(s.rotor_speed[1], rel=1e-12)
    assert s.rotor_speed[2] == pytest.approx(s.rotor_speed[3], rel=1e-12)


# ------------------------------------------------------------------------------ hover


@pytest.mark.parametrize("name", ["iris", "racer"])
def test_hover_command_holds_position(name: str) -> None:
    v = load_vehicle(name)
    u = hover_command(v)
    omega = v.rotor_speed_for(u)
    thrust, torque = rotor_wrench(v, (omega,) * 4)
    assert thrust == pytest.approx(v.mass * GRAVITY, rel=1e-12)
    s = initial_state(v, (1.0, 2.0, -10.0), rotor_speed=omega)
    s = _run(v, s, (u,) * 4, 5000)
    assert np.allclose(s.position, (1.0, 2.0, -10.0), atol=1e-6)
    assert np.allclose(s.velocity, 0.0, atol=1e-6)
    assert np.allclose(s.q, (1, 0, 0, 0), atol=1e-9)
    # and it is a balance point: a little more climbs, a little less sinks
    up = _run(v, initial_state(v, (0, 0, -10.0), rotor_speed=omega), (u + 0.02,) * 4, 1000)
    dn = _run(v, initial_state(v, (0, 0, -10.0), rotor_speed=omega), (u - 0.02,) * 4, 1000)
    assert up.position[2] < -10.05 and dn.position[2] > -9.95


def test_tilted_thrust_accelerates_horizontally_the_right_way() -> None:
    v = _bare(default_vehicle())
    u = hover_command(v)
    pitch = math.radians(-10.0)  # nose down: thrust tilts forward (+x north at zero yaw)
    q = (math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0)
    s = initial_state(v, (0, 0, -50), q, rotor_speed=v.rotor_speed_for(u))
    s = _run(v, s, (u,) * 4, 500)
    assert s.velocity[0] > 0.5
    ax = s.velocity[0] / 0.5
    assert ax == pytest.approx(GRAVITY * math.sin(-pitch), rel=1e-6)


# ----------------------------------------------------------- independent integration


def _reference_rhs(v: Vehicle, y: np.ndarray, target: np.ndarray, F, tau_ext, wind) -> np.ndarray:
    """Straightforward numpy right-hand side: state p, v, q, w, omega (17 values)."""
    p, vel, q, w, om = y[0:3], y[3:6], y[6:10], y[10:13], y[13:17]
    J = np.array(v.inertia)
    qw, qx, qy, qz = q / np.linalg.norm(q)
    R = np.array(
        [
            [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)],
            [2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)],
            [2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)],
        ]
    )
    thrusts = v.k_f * om**2
    force_b = np.array([0.0, 0.0, -thrusts.sum()])
    torque_b = np.zeros(3)
    for r, d, f, o in zip(v.rotor_positions, v.rotor_directions, thrusts, om, strict=True):
        torque_b += np.cross(np.array(r), np.array([0.0, 0.0, -f]))
        torque_b[2] += d * v.k_m * o * o
    acc = np.array([0.0, 0.0, GRAVITY]) + (R @ force_b - v.drag_linear * (vel - wind) + F) / v.mass
    wdot = np.linalg.solve(J, torque_b + tau_ext - v.drag_angular * w - np.cross(w, J @ w))
    qdot = 0.5 * np.array(
        [
            -q[1] * w[0] - q[2] * w[1] - q[3] * w[2],
            q[0] * w[0] + q[2] * w[2] - q[3] * w[1],
            q[0] * w[1] - q[1] * w[2] + q[3] * w[0],
            q[0] * w[2] + q[1] * w[1] - q[2] * w[0],
        ]
    )
    tau_m = np.where(target >= om, v.tau_up, v.tau_down)
    omdot = (target - om) / tau_m
    _ = p
    return np.concatenate([vel, acc, qdot, wdot, omdot])


def test_agrees_with_independent_integration_at_a_tenth_of_the_step() -> None:
    v = load_vehicle("racer")  # full inertia tensor, drag, fast motors
    rng = np.random.default_rng(7)
    u_h = hover_command(v)
    q0 = np.array([0.9, 0.1, -0.2, 0.3])
    q0 /= np.linalg.norm(q0)
    s = initial_state(
        v, (0, 0, -100), tuple(q0), (1.0, -2.0, 0.5), rotor_speed=v.rotor_speed_for(u_h)
    )
    y = np.concatenate([s.position, s.velocity, s.q, s.w_body, s.rotor_speed])
    F = np.array([0.3, -0.2, 0.1])
    tau = np.array([0.002, -0.001, 0.0005])
    wind = np.array([2.0, -1.0, 0.5])
    span = v.omega_max - v.omega_idle
    h = DT / 10
    for _seg in range(30):  # 30 segments of 10 ms with new commands: 0.3 s
        cmds = tuple(float(c) for c in np.clip(u_h + rng.normal(0, 0.08, 4), 0, 1))
        target = v.omega_idle + span * np.array(cmds)
        for _ in range(10):
            s = step(
                v,
                s,
                cmds,
                DT,
                external_force_world=tuple(F),
                external_torque_body=tuple(tau),
                wind_world=tuple(wind),
            )
        for _ in range(100):
            k1 = _reference_rhs(v, y, target, F, tau, wind)
            k2 = _reference_rhs(v, y + 0.5 * h * k1, target, F, tau, wind)
            k3 = _reference_rhs(v, y + 0.5 * h * k2, target, F, tau, wind)
            k4 = _reference_rhs(v, y + h * k3, target, F, tau, wind)
            y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            y[6:10] /= np.linalg.norm(y[6:10])
    assert not s.on_ground
    np.testing.assert_allclose(s.position, y[0:3], atol=1e-7)
    np.testing.assert_allclose(s.velocity, y[3:6], atol=1e-7)
    np.testing.assert_allclose(s.q, y[6:10], atol=1e-7)
    np.testing.assert_allclose(s.w_body, y[10:13], atol=1e-6)
    np.testing.assert_allclose(s.rotor_speed, y[13:17], rtol=1e-6)
    # the test is not trivial: the vehicle moved and turned
    assert np.linalg.norm(np.subtract(s.w_body, (1.0, -2.0, 0.5))) > 1.0


# ----------------------------------------------------------------------------- ground


def test_rests_on_ground_without_sinking_bouncing_or_drifting() -> None:
    v = default_vehicle()
    q0 = (math.cos(0.3), 0.0, 0.0, math.sin(0.3))  # some yaw
    s = initial_state(v, (3.0, -4.0, 0.0), q0, rotor_speed=0.0)
    assert s.on_ground
    u = hover_command(v) - 0.05  # spinning, but below the weight
    f = make_stepper(v, DT)
    for _ in range(3000):
        s = f(s, (u,) * 4, True, False, (0.5, -0.3, 0.0), (0, 0, 0), (4.0, 2.0, 0.0))
        assert s.on_ground
        assert s.position == (3.0, -4.0, 0.0)
        assert s.velocity == (0.0, 0.0, 0.0)
    assert s.q == q0


def test_lifts_off_when_thrust_exceeds_weight_and_lands_without_bounce() -> None:
    v = default_vehicle()
    s = initial_state(v, rotor_speed=0.0)
    f = make_stepper(v, DT)
    lifted_at = None
    for i in range(1000):
        s = f(s, (0.9,) * 4, True, False, (0, 0, 0), (0, 0, 0), (0, 0, 0))
        if not s.on_ground and lifted_at is None:
            lifted_at = i
    assert lifted_at is not None
    # thrust first exceeds weight when the rotors pass the hover speed
    omega_h = v.rotor_speed_for(hover_command(v))
    s_check = initial_state(v, rotor_speed=0.0)
    for _ in range(lifted_at):
        s_check = f(s_check, (0.9,) * 4, True, False, (0, 0, 0), (0, 0, 0), (0, 0, 0))
    assert s_check.rotor_speed[0] <= omega_h * 1.01
    assert s.position[2] < -0.5 and s.velocity[2] < 0
    # cut the motors: it falls back, lands, and stays on the plane
    landed = False
    for _ in range(5000):
        s = f(s, (0.0,) * 4, False, False, (0, 0, 0), (0, 0, 0), (0, 0, 0))
        if s.on_ground:
            landed = True
        if landed:
            assert s.on_ground and s.position[2] == 0.0 and s.velocity == (0.0, 0.0, 0.0)
    assert landed


def test_free_fall_from_height_lands_at_the_analytic_time() -> None:
    v = _bare(default_vehicle())
    s = initial_state(v, (0, 0, -5.0), rotor_speed=0.0)
    f = make_stepper(v, DT)
    n = 0
    while not s.on_ground:
        s = f(s, (0.0,) * 4, False, False, (0, 0, 0), (0, 0, 0), (0, 0, 0))
        n += 1
    assert n * DT == pytest.approx(math.sqrt(2 * 5.0 / GRAVITY), abs=1.5 * DT)


# ------------------------------------------------------------------------------ stand


def test_stand_pins_the_centre_of_mass_and_lets_it_rotate() -> None:
    v = default_vehicle()
    s = initial_state(v, (1.0, 2.0, -0.5), rotor_speed=v.omega_idle)
    s = _run(v, s, (1.0, 1.0, 1.0, 1.0), 1000, stand=True, wind_world=(5.0, 0.0, 0.0))
    assert s.position == (1.0, 2.0, -0.5) and s.velocity == (0.0, 0.0, 0.0)
    assert not s.on_ground
    # differential thrust: left rotors (2, 3) faster -> rolls right (positive roll)
    s = initial_state(v, (0.0, 0.0, 0.0), rotor_speed=v.omega_idle, on_ground=False)
    s = _run(v, s, (0.3, 0.6, 0.6, 0.3), 300, stand=True)
    assert s.position == (0.0, 0.0, 0.0)
    assert s.w_body[0] > 0.1
    # even at z >= 0 the stand never reports ground contact
    assert not s.on_ground


def test_stand_angular_response_matches_rotor_torque_over_inertia() -> None:
    v = _bare(default_vehicle())
    omegas = (700.0, 600.0, 600.0, 700.0)  # right pair faster -> negative roll torque
    s = initial_state(v, rotor_speed=omegas, on_ground=False)
    # hold the rotors at constant speed: commands that ask for exactly these speeds
    cmds = tuple((o - v.omega_idle) / (v.omega_max - v.omega_idle) for o in omegas)
    _, torque = rotor_wrench(v, omegas)
    t = 0.2
    s = _run(v, s, cmds, int(round(t / DT)), stand=True)
    assert s.w_body[0] == pytest.approx(torque[0] / v.inertia[0][0] * t, rel=1e-9)
    assert abs(s.w_body[1]) < 1e-12 and abs(s.w_body[2]) < 1e-12


# ------------------------------------------------------------------------------- misc


def test_step_rejects_bad_dt_and_quaternion_stays_unit() -> None:
    v = default_vehicle()
    s = initial_state(v, (0, 0, -10), w_body=(3.0, 2.0, -4.0))
    with pytest.raises(ValueError, match="dt"):
        step(v, s, (0,) * 4, 0.0)
    s = _run(v, s, (0.2,) * 4, 2000)
    assert abs(math.sqrt(sum(c * c for c in s.q)) - 1.0) < 1e-14
    assert s.time == pytest.approx(2.0)


def test_rotate_matches_quaternion_sandwich() -> None:
    from geometry import quaternion as qm

    q = qm.normalize((0.3, -0.5, 0.2, 0.7))
    vb = (0.4, -1.2, 2.0)
    full = qm.mul(qm.mul(q, (0.0, *vb)), qm.conj(q))
    assert np.allclose(rotate(q, vb), full[1:], atol=1e-14)


# ------------------------------------------------------------------ disturbances, noise


def _noisy_run(seed: int) -> list[tuple]:
    from sitl.disturbance import Disturbances, Scenario

    sc = Scenario.from_dict(
        {
            "torque_random_std": 0.01,
            "force_random_std": 0.2,
            "wind_world": [2.0, 0.0, 0.0],
            "wind_gust_std": 1.0,
            "gyro_noise_std": 0.01,
            "gyro_bias_std": 0.02,
            "attitude_noise_std": 0.01,
        }
    )
    dist = Disturbances.seeded(sc, seed)
    v = default_vehicle()
    u = hover_command(v)
    s = initial_state(v, (0, 0, -10), rotor_speed=v.rotor_speed_for(u))
    out = []
    for _ in range(200):
        d = dist.sample(s.time)
        s = step(
            v,
            s,
            (u,) * 4,
            DT,
            external_force_world=d.force_world,
            external_torque_body=d.torque_body,
            wind_world=d.wind_world,
        )
        out.append((s.position, s.q, *dist.measure(s)))
    return out


def test_noise_and_disturbances_reproducible_by_seed() -> None:
    a, b, c = _noisy_run(42), _noisy_run(42), _noisy_run(43)
    assert a == b
    assert a != c


def test_sensor_noise_statistics_and_bias() -> None:
    from sitl.disturbance import Scenario, draw_gyro_bias, measure

    sc = Scenario(gyro_noise_std=0.01, gyro_bias=(0.1, 0.0, -0.1), attitude_noise_std=0.02)
    rng = np.random.default_rng(0)
    v = default_vehicle()
    q0 = (math.cos(0.4), 0.0, math.sin(0.4), 0.0)
    s = initial_state(v, q=q0, w_body=(1.0, 2.0, 3.0), on_ground=False)
    bias = draw_gyro_bias(sc, rng)
    assert bias == (0.1, 0.0, -0.1)  # no random part requested
    ws, angles = [], []
    for _ in range(4000):
        qm_, wm = measure(sc, s, rng, bias)
        assert abs(sum(c * c for c in qm_) - 1.0) < 1e-12
        ws.append(wm)
        # body-frame error rotation conj(q0) * qm: angle per axis ~ N(0, std)
        from geometry import quaternion as qm

        e = qm.mul(qm.conj(q0), qm_)
        angles.append([2 * c for c in e[1:]])
    ws_a = np.array(ws)
    np.testing.assert_allclose(ws_a.mean(0), (1.1, 2.0, 2.9), atol=1e-3)
    np.testing.assert_allclose(ws_a.std(0), 0.01, rtol=0.1)
    np.testing.assert_allclose(np.array(angles).std(0), 0.02, rtol=0.1)


def test_torque_step_from_scenario_matches_j_alpha_after_its_time() -> None:
    from sitl.disturbance import Disturbances, Scenario

    sc = Scenario(torque_step_body=(0.0, 0.04, 0.0), torque_step_time=0.1)
    dist = Disturbances(sc, np.random.default_rng(0))
    v = _bare(default_vehicle())
    s = initial_state(v, rotor_speed=0.0, on_ground=False)
    for _ in range(300):
        d = dist.sample(s.time)
        s = step(v, s, (0,) * 4, DT, armed=False, stand=True, external_torque_body=d.torque_body)
    # steps starting at t >= 0.1 s carry the torque: 0.2 s of it
    assert s.w_body[1] == pytest.approx(0.04 / v.inertia[1][1] * 0.2, rel=1e-6)


def test_scenario_errors_name_the_field(tmp_path) -> None:
    from sitl.disturbance import Scenario, ScenarioError, load_scenario

    with pytest.raises(ScenarioError, match="wind_gusts"):
        Scenario.from_dict({"wind_gusts": 1.0})
    with pytest.raises(ScenarioError, match="gyro_noise_std"):
        Scenario.from_dict({"gyro_noise_std": -1.0})
    with pytest.raises(ScenarioError, match="wind_world"):
        Scenario.from_dict({"wind_world": [1.0, 2.0]})
    p = tmp_path / "s.toml"
    p.write_text("[disturbance]\nwind_world = [1.0, 0.0, 0.0]\ntorque_step_time = 'soon'\n")
    with pytest.raises(ScenarioError, match="torque_step_time"):
        load_scenario(p)
    p.write_text("[disturbance]\nwind_world = [1.0, 0.0, 0.0]\n")
    assert load_scenario(p).wind_world == (1.0, 0.0, 0.0)
    assert Scenario().is_quiet
