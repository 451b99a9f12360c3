"""The lag-aware time-optimal step (analysis.optimal): a valid limit lies between the lag-free
bound and what a real controller flies, and its trajectory is one the real simulator flies."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest

from analysis.bounds import step_bound
from analysis.optimal import (
    OptimalStep,
    OptimalStepError,
    split_rotors,
    time_optimal_step,
)
from analysis.stepsim import fly_step, params_for_vehicle
from geometry import quaternion as qm
from sitl.dynamics import initial_state, make_stepper
from sitl.vehicle import GRAVITY, load_vehicle

ROOT = Path(__file__).resolve().parents[1]
DEG = math.pi / 180.0
STEP = 30.0 * DEG
RATE = 220.0 * DEG


@pytest.fixture(scope="module")
def iris():
    return load_vehicle("iris")


@pytest.fixture(scope="module")
def hover_opt(iris) -> OptimalStep:
    return time_optimal_step(iris, "roll", STEP, RATE, collective="hover")


@pytest.fixture(scope="module")
def free_opt(iris) -> OptimalStep:
    return time_optimal_step(iris, "roll", STEP, RATE, collective="free")


def replay(vehicle, opt: OptimalStep):
    """Fly the optimum's commands through the simulator's own RK4 step (2 per period)."""
    w = [opt.rotor_speed[0, 0]] * vehicle.rotor_count
    s = initial_state(vehicle, (0.0, 0.0, -10.0), qm.IDENTITY, rotor_speed=w, on_ground=False)
    zero = (0.0, 0.0, 0.0)
    angles, rates, cross = [0.0], [0.0], 0.0
    for k in range(len(opt.commands)):
        step = make_stepper(vehicle, float(opt.t[k + 1] - opt.t[k]) / 2.0)
        u = opt.motor_commands(k, vehicle.rotor_count)
        for _ in range(2):
            s = step(s, u, True, True, zero, zero, zero)
        axis_q = s.q[1 + opt.split.axis]
        angles.append(2.0 * math.atan2(axis_q, s.q[0]))
        rates.append(s.w_body[opt.split.axis])
        cross = max(cross, *(abs(s.w_body[j]) for j in range(3) if j != opt.split.axis))
    return angles, rates, cross


def test_rotor_split_follows_the_geometry(iris):
    roll = split_rotors(iris, "roll")
    assert all(iris.rotor_positions[i][1] < 0 for i in roll.positive)  # left rotors roll right
    assert all(iris.rotor_positions[i][1] > 0 for i in roll.negative)
    pitch = split_rotors(iris, "pitch")
    assert all(iris.rotor_positions[i][0] > 0 for i in pitch.positive)  # front rotors pitch up
    assert roll.inertia == iris.inertia[0][0] and pitch.inertia == iris.inertia[1][1]
    with pytest.raises(OptimalStepError, match="axis"):
        split_rotors(iris, "yaw")
    with pytest.raises(OptimalStepError, match="products"):
        split_rotors(load_vehicle("racer"), "roll")  # the racer has an Ixz product


def test_optimum_lies_between_the_lag_free_bound_and_the_flown_law(iris, hover_opt):
    goal = qm.from_axis_angle((1.0, 0.0, 0.0), STEP)
    lag_free = step_bound(iris, qm.IDENTITY, goal, rate_max=RATE).rate_limited_band_s
    params = params_for_vehicle(iris, overrides={"ATT_RATE_MAX": 220.0})
    flown = fly_step(iris, params, qm.IDENTITY, goal, 1.0).settling_s
    assert lag_free < hover_opt.band_time_s < flown
    # the rotor lag costs at least a few ms: the optimum is not just the lag-free bound
    assert hover_opt.band_time_s - lag_free > 0.25 * min(iris.tau_up, iris.tau_down)


def test_optimum_keeps_its_constraints(iris, hover_opt):
    o = hover_opt
    band = 2.0 * DEG
    assert max(o.rate) <= RATE * (1 + 1e-6)
    assert max(o.angle) <= STEP + 1e-6
    assert min(o.angle[o.band_index:]) >= STEP - band - 1e-6
    assert abs(o.rate[-1]) < 1e-6
    assert o.t[o.band_index] == pytest.approx(o.band_time_s)
    # collective held: the commanded thrust of all rotors is the weight at every period
    w_h2 = iris.mass * GRAVITY / (iris.rotor_count * iris.k_f)
    for k in range(len(o.commands)):
        w = [iris.rotor_speed_for(u) for u in o.motor_commands(k, iris.rotor_count)]
        assert sum(x * x for x in w) == pytest.approx(iris.rotor_count * w_h2, rel=1e-6)


@pytest.mark.parametrize("which", ["hover_opt", "free_opt"])
def test_the_simulator_flies_the_optimum(iris, which, request):
    o: OptimalStep = request.getfixturevalue(which)
    angles, rates, cross = replay(iris, o)
    # the smoothed lag switch is the model's only difference from the simulator
    assert max(abs(a - b) for a, b in zip(angles, o.angle, strict=True)) < 0.05 * DEG
    assert max(rates) < RATE + 0.1 * DEG
    assert angles[o.band_index] > STEP - 2.0 * DEG - 0.05 * DEG
    assert cross < 1e-6  # the pairs' cross torques cancel: it stays a pure roll


def test_a_free_collective_is_never_slower(hover_opt, free_opt):
    assert free_opt.band_time_s <= hover_opt.band_time_s + 1e-5
    assert free_opt.collective == "free" and hover_opt.collective == "hover"


@pytest.mark.parametrize("kwargs, match", [
    ({"collective": "up"}, "collective"),
    ({"angle_rad": float("nan")}, "angle_rad"),
    ({"angle_rad": 4.0}, "angle_rad"),
    ({"angle_rad": 1.0 * DEG}, "angle_rad"),
    ({"rate_max": -1.0}, "rate_max"),
    ({"dt_ctrl": 0.0}, "dt_ctrl"),
])
def test_bad_arguments_are_refused(iris, kwargs, match):
    args = {"angle_rad": STEP, "rate_max": RATE, **kwargs}
    with pytest.raises(OptimalStepError, match=match):
        time_optimal_step(iris, "roll", **args)


def _tool(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "tools/optimal_limit.py", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)


def test_the_tool_prints_the_comparison():
    r = _tool("--steps", "roll:30", "--collective", "hover", "--jobs", "1")
    assert r.returncode == 0, r.stderr
    row = next(line for line in r.stdout.splitlines() if line.startswith("| roll 30 "))
    cells = [c.strip() for c in row.strip("|").split("|")]
    lag_free, optimum, slerp = float(cells[1]), float(cells[2]), float(cells[3])
    assert lag_free < optimum < slerp


@pytest.mark.parametrize("args, message", [
    (("--steps", "yaw:30"), "bad --steps"),
    (("--steps", "roll"), "bad --steps"),
    (("--collective", "up"), "bad --collective"),
    (("--vehicle", "nosuch"), "nosuch"),
])
def test_the_tool_refuses_bad_arguments(args, message):
    r = _tool(*args)
    assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr
