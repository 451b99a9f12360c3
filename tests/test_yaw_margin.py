"""ATT_YAW_MARGIN, the braking-curve margin about body yaw (fc/control/slerp.py): it plans the
yaw steps with more of the (slow, torque-limited) yaw authority and leaves roll and pitch
alone; tools/yaw_step_probe.py's emulation of it is the parameter."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest

from analysis.stepsim import fly_step, params_for_vehicle
from geometry import quaternion as qm
from sitl.vehicle import load_vehicle

ROOT = Path(__file__).resolve().parents[1]
DEG = math.pi / 180.0


@pytest.fixture(scope="module")
def iris():
    return load_vehicle("iris")


def _fly(iris, goal, **over):
    p = params_for_vehicle(iris, overrides={"ATT_RATE_MAX": 220.0, **over})
    return fly_step(iris, p, qm.IDENTITY, goal, 1.2)


def test_the_margin_equal_to_att_acc_margin_is_the_law_without_it(iris):
    goal = qm.from_axis_angle((0.3, -0.5, 0.8), 40 * DEG)
    off = _fly(iris, goal, ATT_YAW_MARGIN=0.0)
    same = _fly(iris, goal, ATT_YAW_MARGIN=params_for_vehicle(iris).accel_margin)
    assert (off.motors == same.motors).all()


def test_a_yaw_step_brakes_later_and_settles_sooner_without_overshoot(iris):
    goal = qm.from_axis_angle((0.0, 0.0, 1.0), 30 * DEG)
    base = _fly(iris, goal, ATT_YAW_MARGIN=0.0)
    more = _fly(iris, goal, ATT_YAW_MARGIN=0.95)
    assert math.isfinite(base.settling_s) and more.settling_s < base.settling_s - 0.005
    assert more.overshoot_frac < 0.02
    assert more.metrics.max_great_circle_deviation_deg < 0.3


def test_roll_and_pitch_steps_do_not_see_it(iris):
    for axis in ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)):
        goal = qm.from_axis_angle(axis, 30 * DEG)
        a = _fly(iris, goal, ATT_YAW_MARGIN=0.0)
        b = _fly(iris, goal, ATT_YAW_MARGIN=1.0)
        assert b.settling_s == pytest.approx(a.settling_s, abs=2e-4)


def test_the_probe_emulation_is_the_parameter(iris):
    sys.path.insert(0, str(ROOT / "tools"))
    import yaw_step_probe as probe

    goal = qm.from_axis_angle((0.3, -0.5, 0.8), 60 * DEG)
    real = _fly(iris, goal, ATT_YAW_MARGIN=0.95)
    with probe.yaw_margin_law(0.95):
        emu = _fly(iris, goal, ATT_YAW_MARGIN=0.0)
    ref = _fly(iris, goal, ATT_YAW_MARGIN=0.0)
    assert emu.settling_s == pytest.approx(real.settling_s, abs=1e-6)
    assert abs(emu.settling_s - ref.settling_s) > 1e-3  # the emulation did something
    assert probe.parse_variant("ATT_ACC_MARGIN=0.9,yaw_margin=0.95") == (
        {"ATT_ACC_MARGIN": 0.9}, 0.95)
    for bad in ("yaw_margin=1.5", "ATT_ACC_MARGIN", "yaw_margin=x"):
        with pytest.raises(ValueError):
            probe.parse_variant(bad)
