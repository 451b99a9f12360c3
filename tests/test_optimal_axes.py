"""The lag-aware time-optimal step about any axis (analysis.optimal_axes): it reproduces the
roll/pitch optimum of analysis.optimal, its commands fly the same trajectory through the real
simulator step, and it lies between the lag-free bound and the flown SLERP law.

The solves here are small steps (tens of ms of motion, a few seconds of IPOPT each). The large
steps of the comparison (minutes each) run with OPTIMAL_LONG=1."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from analysis.bounds import step_bound
from analysis.optimal import OptimalStepError, time_optimal_step
from analysis.optimal_axes import (
    AXES_STEPS,
    OptimalRotation,
    axes_step_goal,
    bang_guess,
    flown_guess,
    random_axis,
    replay_guess,
    time_optimal_rotation,
)
from analysis.stepsim import fly_step, params_for_vehicle
from geometry import quaternion as qm
from sitl.vehicle import GRAVITY, load_vehicle

ROOT = Path(__file__).resolve().parents[1]
DEG = math.pi / 180.0
RATE = 220.0
BAND = 2.0 * DEG
long_solve = pytest.mark.skipif(not os.environ.get("OPTIMAL_LONG"),
                                reason="a long IPOPT solve: set OPTIMAL_LONG=1")


@pytest.fixture(scope="module")
def iris():
    return load_vehicle("iris")


@pytest.fixture(scope="module")
def off_axis(iris) -> tuple[tuple[float, float, float, float], OptimalRotation]:
    """A 10-deg step about the comparison's random axis A (roll, pitch and yaw at once)."""
    goal = qm.from_axis_angle(random_axis(0), 10.0 * DEG)
    return goal, time_optimal_rotation(iris, goal, RATE * DEG, flown_guess(iris, goal, RATE))


def _flown(iris, goal) -> float:
    p = params_for_vehicle(iris, overrides={"ATT_RATE_MAX": RATE})
    return fly_step(iris, p, qm.IDENTITY, goal, 1.5).settling_s


def test_a_roll_step_reproduces_the_single_axis_optimum(iris):
    goal = qm.from_axis_angle((1.0, 0.0, 0.0), 10.0 * DEG)
    one = time_optimal_step(iris, "roll", 10.0 * DEG, RATE * DEG)
    full = time_optimal_rotation(iris, goal, RATE * DEG, flown_guess(iris, goal, RATE))
    # the full problem contains the pair-split one (each rotor free, any path): never slower,
    # and the roll optimum is (close to) its optimum too
    assert full.band_time_s <= one.band_time_s + 1e-5
    assert full.band_time_s >= 0.99 * one.band_time_s
    assert np.max(np.abs(full.w[:, 1:])) < 0.1 * np.max(full.w[:, 0])  # still a roll


def test_the_simulator_flies_the_optimum(iris, off_axis):
    goal, o = off_axis
    # the smoothed lag switch is the model's only difference from the simulator
    assert o.replay_error_rad < 0.05 * DEG
    g = np.asarray(o.q_goal)
    ang = 2.0 * np.arccos(np.clip(np.abs(o.replay_q @ g), 0.0, 1.0))
    assert np.all(ang[o.band_index:] < BAND + 0.05 * DEG)
    assert ang[o.band_index - 5] > BAND  # it was outside the band shortly before
    assert qm.angle_between(tuple(o.replay_q[-1]), goal) < BAND


def test_the_optimum_lies_between_the_bound_and_the_flown_law(iris, off_axis):
    goal, o = off_axis
    bound = step_bound(iris, qm.IDENTITY, goal, rate_max=RATE * DEG).band_s
    assert bound < o.band_time_s < _flown(iris, goal)
    assert o.band_time_s - bound > 0.25 * min(iris.tau_up, iris.tau_down)  # the lag costs


def test_the_optimum_keeps_its_constraints(iris, off_axis):
    _, o = off_axis  # IPOPT may stop at its iteration limit: feasible to its tolerance
    assert o.status in ("converged", "converged (acceptable)", "iteration limit")
    assert np.max(np.linalg.norm(o.w, axis=1)) <= RATE * DEG * (1 + 1e-4)
    assert np.all(o.angle_to_goal[o.band_index:] <= BAND + 1e-3 * DEG)
    assert np.max(np.abs(o.w[-1])) < 1e-4
    assert o.t[o.band_index] == pytest.approx(o.band_time_s)
    w_h2 = iris.mass * GRAVITY / (4 * iris.k_f)
    for u in o.commands:  # collective held: commanded thrust = weight at every period
        w = [iris.rotor_speed_for(float(c)) for c in u]
        assert sum(x * x for x in w) == pytest.approx(4 * w_h2, rel=1e-4)


@long_solve
def test_a_box_limit_is_never_slower_than_the_norm(iris, off_axis):
    goal, o = off_axis
    box = time_optimal_rotation(iris, goal, RATE * DEG, flown_guess(iris, goal, RATE),
                                rate_limit="box")
    assert box.band_time_s <= o.band_time_s + 1e-5
    assert np.max(np.abs(box.w)) <= RATE * DEG * (1 + 1e-6)


def test_replay_of_the_guess_is_the_flown_law(iris):
    goal = qm.from_axis_angle((0.0, 0.0, 1.0), 10.0 * DEG)
    g = flown_guess(iris, goal, RATE)
    p = params_for_vehicle(iris, overrides={"ATT_RATE_MAX": RATE})
    r = fly_step(iris, p, qm.IDENTITY, goal, 1.0)
    n = min(len(r.q), g.x.shape[1])
    assert np.max(np.abs(g.x[0:4, :n].T - r.q[:n])) < 1e-9  # the same simulator, same commands
    b = bang_guess(iris, goal, RATE * DEG)
    assert b.x.shape == (11, len(b.commands) + 1)
    again = replay_guess(iris, b.commands, b.band_time_s, b.band_index, 0.002, "again")
    assert np.array_equal(again.x, b.x)


def test_the_steps_are_the_comparisons():
    sys.path.insert(0, str(ROOT / "tools"))
    import compare_controllers as cc

    theirs = {s.name: s.goal for s in cc.steps() if s.category not in ("roll", "pitch")}
    assert set(theirs) == set(AXES_STEPS)
    for name, goal in theirs.items():
        assert qm.angle_between(goal, axes_step_goal(name)) < 1e-6


@pytest.mark.parametrize("kwargs, match", [
    ({"collective": "up"}, "collective"),
    ({"rate_limit": "cube"}, "rate_limit"),
    ({"rate_max": -1.0}, "rate_max"),
    ({"dt_ctrl": 0.0}, "dt_ctrl"),
    ({"q_goal": qm.from_axis_angle((0.0, 0.0, 1.0), 1.0 * DEG)}, "band"),
    ({"great_circle_rad": -0.1}, "great_circle_rad"),
    ({"great_circle_rad": math.inf}, "great_circle_rad"),
])
def test_bad_arguments_are_refused(iris, kwargs, match):
    goal = qm.from_axis_angle((0.0, 0.0, 1.0), 10.0 * DEG)
    g = bang_guess(iris, goal, RATE * DEG)
    args = {"q_goal": goal, "rate_max": RATE * DEG, **kwargs}
    with pytest.raises(OptimalStepError, match=match):
        time_optimal_rotation(iris, guess=g, **args)
    with pytest.raises(OptimalStepError, match="no step"):
        axes_step_goal("yaw 7")


def test_a_path_held_near_the_great_circle_stays_there_between_free_and_flown(iris, off_axis):
    goal, free = off_axis
    tol = 0.3 * DEG
    gc = time_optimal_rotation(iris, goal, RATE * DEG, flown_guess(iris, goal, RATE),
                               great_circle_rad=tol)
    # held at every period (to IPOPT's tolerance; each of the two across-track components
    # within tol, so at most sqrt(2) tol off), where the free optimum went further off
    assert np.max(gc.great_circle_dev[1:]) <= math.sqrt(2.0) * tol * (1 + 1e-3) + 1e-6
    assert np.max(free.great_circle_dev) > tol
    # the constraint only removes paths: never faster than the free optimum; the flown law
    # (within 0.3 deg of the great circle) is one of the paths it keeps
    assert free.band_time_s - 1e-5 <= gc.band_time_s < _flown(iris, goal)
    assert gc.replay_error_rad < 0.05 * DEG


@long_solve
def test_a_free_collective_is_never_slower(iris, off_axis):
    goal, o = off_axis
    free = time_optimal_rotation(iris, goal, RATE * DEG, flown_guess(iris, goal, RATE),
                                 collective="free")
    assert free.band_time_s <= o.band_time_s + 1e-5


@long_solve
def test_a_large_yaw_lies_between_the_bound_and_the_flown_law(iris):
    goal = axes_step_goal("yaw 90")
    o = time_optimal_rotation(iris, goal, RATE * DEG, flown_guess(iris, goal, RATE))
    bound = step_bound(iris, qm.IDENTITY, goal, rate_max=RATE * DEG).band_s
    assert bound < o.band_time_s < _flown(iris, goal)
    assert o.replay_error_rad < 0.1 * DEG


@long_solve
def test_a_combined_step_leaves_the_great_circle_and_beats_the_eigen_axis_bound(iris):
    # the eigen-axis bound is no bound for a free path: the strong roll torque does part of
    # the yaw (docs/CONTROL.md, "The limit about any axis")
    goal = axes_step_goal("roll 60 + yaw 90")
    o = time_optimal_rotation(iris, goal, RATE * DEG, flown_guess(iris, goal, RATE))
    bound = step_bound(iris, qm.IDENTITY, goal, rate_max=RATE * DEG).band_s
    assert o.band_time_s < bound < _flown(iris, goal)
    assert np.max(o.great_circle_dev) > 5.0 * DEG
    assert o.replay_error_rad < 0.1 * DEG


def _tool(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "tools/optimal_limit.py", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("args, message", [
    (("--axes", "--steps", "yaw 7"), "bad --steps"),
    (("--axes", "--rates", "fast"), "bad --rates"),
    (("--axes", "--start", "middle"), "bad --start"),
    (("--axes", "--steps", "yaw 30", "--great-circle", "200"), "bad --great-circle"),
    (("--axes", "--refly"), "needs an existing --json"),
])
def test_the_tool_refuses_bad_axes_arguments(args, message):
    r = _tool(*args)
    assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr


def test_the_optima_file_is_read_with_its_fill_rule(tmp_path):
    import json

    from analysis.optimal_axes import load_axes_optima, optimum_key

    f = tmp_path / "optima.json"
    f.write_text(json.dumps({"optima": {
        optimum_key("yaw 30", 720): {"band_time_s": 0.32, "peak_rate_dps": 150.0},
        optimum_key("yaw 90", 220): {"band_time_s": 0.61, "peak_rate_dps": 220.0},
        optimum_key("yaw 60", 220): {"band_time_s": float("nan"), "status": "failed"},
    }}))
    got = load_axes_optima(f)
    # 720's optimum never reached 720 deg/s: the same trajectory is optimal at 1000
    assert got[("yaw 30", 720)] == got[("yaw 30", 1000)] == 0.32
    # 220's rode its limit: nothing is said about the higher limits
    assert ("yaw 90", 720) not in got and got[("yaw 90", 220)] == 0.61
    assert ("yaw 60", 220) not in got
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(OptimalStepError, match="cannot read"):
        load_axes_optima(bad)
    with pytest.raises(OptimalStepError, match="cannot read"):
        load_axes_optima(tmp_path / "missing.json")


def test_the_tool_renders_a_kept_file(tmp_path):
    import json

    from analysis.optimal_axes import optimum_key

    rec = {"band_time_s": 0.6, "bound_s": 0.58, "slerp_s": 0.66, "px4_s": 2.0,
           "gc_dev_deg": 5.0, "peak_rate_dps": 220.0, "status": "converged",
           "replay_error_deg": 0.01}
    f = tmp_path / "o.json"
    f.write_text(json.dumps({"optima": {optimum_key("yaw 90", 220): rec,
                                        optimum_key("yaw 30", 220): {**rec, "slerp_s": 0.62}}}))
    r = _tool("--axes", "--render", str(f))
    assert r.returncode == 0, r.stderr
    row = next(line for line in r.stdout.splitlines() if "| yaw 90 |" in line)
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert float(cells[7]) == pytest.approx(0.66 / 0.6, abs=1e-3) and cells[8] == "NO"
    assert "1/2 within 5 %" in r.stdout
    bad = tmp_path / "bad.json"
    bad.write_text("[]")
    r = _tool("--axes", "--render", str(bad))
    assert r.returncode == 2 and "cannot read" in r.stderr and "Traceback" not in r.stderr


def test_the_targets_table_says_met_open_or_infeasible(tmp_path):
    import json

    from analysis.optimal_axes import optimum_key

    sys.path.insert(0, str(ROOT / "tools"))
    from optimal_limit import target_verdict

    assert target_verdict(1.04, 1.0, 1.02, 0.98) == "met"
    assert target_verdict(1.08, 1.0, 1.02, 0.98) == "open"  # a great-circle law could
    assert target_verdict(1.08, 1.0, 1.06, 0.98) == "infeasible"  # none can
    assert target_verdict(1.08, 1.0, math.nan, 1.07) == "infeasible"  # the bound says so
    assert target_verdict(1.08, 1.0, math.nan, 1.02) == "open"
    rec = {"band_time_s": 0.6, "bound_s": 0.58, "slerp_s": 0.66, "px4_s": 2.0,
           "gc_dev_deg": 5.0, "peak_rate_dps": 220.0, "status": "converged",
           "replay_error_deg": 0.01}
    f = tmp_path / "o.json"
    f.write_text(json.dumps({"optima": {
        optimum_key("yaw 90", 220): {**rec, "gc_band_time_s": 0.61, "gc_limit_deg": 0.3,
                                     "gc_status": "converged", "gc_replay_error_deg": 0.02},
        optimum_key("axis C 90", 220): {**rec, "gc_band_time_s": 0.65, "gc_limit_deg": 0.3},
        optimum_key("yaw 30", 220): {**rec, "slerp_s": 0.62}}}))
    r = _tool("--axes", "--render", str(f))
    assert r.returncode == 0, r.stderr
    rows = {c[1]: c for c in ([x.strip() for x in line.strip("|").split("|")]
                              for line in r.stdout.split("within 0.3 deg")[1].splitlines()
                              if line.startswith("| 220 |"))}
    assert rows["yaw 90"][9] == "open" and float(rows["yaw 90"][4]) == pytest.approx(0.61 / 0.6,
                                                                                     abs=1e-3)
    assert rows["axis C 90"][9] == "infeasible" and rows["yaw 30"][9] == "met"
    assert "met 1, open 1, infeasible 1 of 3." in r.stdout


def test_compare_targets_count_roll_pitch_and_the_other_steps_apart():
    """tools/compare_controllers.py with --axes-optimum: the roll/pitch row counts roll and
    pitch only, the next row the yaw, random-axis and combined steps."""
    from types import SimpleNamespace

    sys.path.insert(0, str(ROOT / "tools"))
    import compare_controllers as cc

    from analysis.stepsim import CASES

    def res(t):
        return SimpleNamespace(settling_s=t)

    rows, opt = [], {}
    for r in cc.RATES:
        for case in ["nominal"] + [c.name for c in CASES]:
            names = [s for s in cc.steps()] if case == "nominal" else [
                s for s in cc.steps() if s.name in cc.ROBUST_STEPS]
            for s in names:
                rows.append(cc.Row("SLERP", r, case, s.name, s.category, res(1.0)))
                rows.append(cc.Row("PX4", r, case, s.name, s.category, res(2.0)))
        for s in cc.steps():
            if s.category in ("roll", "pitch"):
                opt[(s.category, float(s.angle), r)] = 0.99  # all within 5 %
    tr = SimpleNamespace(rms_deg=1.0)
    tracks = {(law, r, t): tr for law in (0, 1) for r in cc.RATES for t in cc.TRACKS}
    d = SimpleNamespace(peak_deg=1.0, recover_s=1.0)
    dist = {(law, r, ax): d for law in (0, 1) for r in cc.RATES for ax in (0, 1, 2)}
    results = cc.Results(rows, opt, tracks, dist, 0.0)
    others = [s for s in cc.steps() if s.category not in ("roll", "pitch")]
    old = dict(cc.AXES_OPTIMA)
    try:
        cc.AXES_OPTIMA.clear()
        cc.AXES_OPTIMA.update({(s.name, r): 0.5 for s in others for r in cc.RATES})
        table = cc.targets_table(results)
    finally:
        cc.AXES_OPTIMA.clear()
        cc.AXES_OPTIMA.update(old)
    n_rp = sum(1 for s in cc.steps() if s.category in ("roll", "pitch")) * len(cc.RATES)
    rp = next(line for line in table.splitlines() if "roll/pitch" in line)
    ax = next(line for line in table.splitlines() if "yaw / random-axis" in line)
    assert f"{n_rp}/{n_rp} within" in rp and "| yes |" in rp
    assert f"0/{len(others) * len(cc.RATES)} within" in ax and "| NO |" in ax
