"""Vehicle files: the shipped vehicles load with the published figures; bad files name the field."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from sitl.dynamics import rotor_wrench
from sitl.vehicle import (
    GRAVITY,
    VEHICLES_DIR,
    Vehicle,
    VehicleError,
    default_vehicle,
    hover_command,
    inverse_inertia,
    load_vehicle,
    max_total_thrust,
    thrust_to_weight,
)

IRIS_TEXT = (VEHICLES_DIR / "iris.toml").read_text()


def test_iris_is_the_px4_gazebo_iris() -> None:
    v = default_vehicle()
    assert v.name == "iris" and v.mass == 1.5
    assert np.allclose(v.inertia, np.diag([0.029125, 0.029125, 0.055225]))
    assert v.rotor_positions == (
        (0.13, 0.22, 0.0),
        (-0.13, -0.20, 0.0),
        (0.13, -0.22, 0.0),
        (-0.13, 0.20, 0.0),
    )
    assert v.rotor_directions == (1, 1, -1, -1)
    assert v.k_f == 5.84e-6 and v.k_m == pytest.approx(0.06 * 5.84e-6, rel=1e-12)
    assert (v.omega_idle, v.omega_max) == (100.0, 1100.0)
    assert v.rotor_speed_for(0.5) == 600.0
    assert (v.tau_up, v.tau_down) == (0.0125, 0.025)


def test_hover_and_max_thrust_are_consistent_with_the_rotor_model() -> None:
    for v in (default_vehicle(), load_vehicle("racer")):
        thrust, torque = rotor_wrench(v, (v.rotor_speed_for(hover_command(v)),) * 4)
        assert thrust == pytest.approx(v.mass * GRAVITY, rel=1e-12)
        assert np.allclose(torque, 0.0, atol=1e-12)
        assert max_total_thrust(v) == pytest.approx(rotor_wrench(v, (v.omega_max,) * 4)[0])
    # the wire's collective-thrust fraction that hovers the Iris (DESIGN.md: about 0.52)
    iris = default_vehicle()
    assert iris.mass * GRAVITY / max_total_thrust(iris) == pytest.approx(0.52, abs=0.01)


def test_racer_differs_a_lot_from_the_iris() -> None:
    iris, racer = default_vehicle(), load_vehicle(VEHICLES_DIR / "racer.toml")
    assert 6.0 <= thrust_to_weight(racer) <= 8.0
    assert thrust_to_weight(iris) < 2.5
    assert np.trace(np.array(iris.inertia)) / np.trace(np.array(racer.inertia)) > 10
    assert racer.tau_up < iris.tau_up and racer.tau_down < iris.tau_down
    assert racer.inertia[0][2] != 0.0  # a full tensor


def test_inverse_inertia() -> None:
    v = load_vehicle("racer")
    assert np.allclose(np.array(inverse_inertia(v)) @ np.array(v.inertia), np.eye(3), atol=1e-9)


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    ("old", "new", "field"),
    [
        ("mass = 1.5", "", "mass"),
        ("mass = 1.5", "mass = -1.5", "mass"),
        ("mass = 1.5", "mass = 'heavy'", "mass"),
        ("k_f = 5.84e-6", "", "motor.k_f"),
        ("tau_up = 0.0125", "tau_up = 0.0", "motor.tau_up"),
        ("omega_idle = 100.0", "omega_idle = 2000.0", "motor.omega_idle"),
        ("moment_constant = 0.06", "", "motor.k_m"),
        ("moment_constant = 0.06", "moment_constant = 0.06\nk_m = 1e-7", "motor.k_m"),
        ("linear = 0.25", "linear = -0.25", "drag.linear"),
        ("linear = 0.25", "linaer = 0.25", "drag.linaer"),
        ("[0.0,      0.0,      0.055225]", "[0.0, 0.0, -0.055225]", "inertia"),
        ("[0.0,      0.0,      0.055225]", "[0.5, 0.0, 0.055225]", "inertia"),
        ("[0.0,      0.0,      0.055225]", "[0.0, 0.0]", "inertia"),
        ('direction = "ccw"', 'direction = "sideways"', "rotor[0].direction"),
        ("position = [0.13, 0.22, 0.0]", "position = [0.13, 0.22]", "rotor[0].position"),
        ('name = "iris"', 'name = "iris"\nwingspan = 3', "wingspan"),
    ],
)
def test_bad_fields_are_named_with_the_file(tmp_path: Path, old: str, new: str, field: str):
    assert old in IRIS_TEXT
    p = _write(tmp_path, IRIS_TEXT.replace(old, new, 1))
    with pytest.raises(VehicleError) as e:
        load_vehicle(p)
    assert f"'{field}'" in str(e.value)
    assert str(p) in str(e.value)


def test_rotor_count_and_file_errors(tmp_path: Path) -> None:
    three = IRIS_TEXT[: IRIS_TEXT.rindex("[[rotor]]")]
    with pytest.raises(VehicleError, match="rotor"):
        load_vehicle(_write(tmp_path, three))
    with pytest.raises(VehicleError, match="not found"):
        load_vehicle(tmp_path / "missing.toml")
    with pytest.raises(VehicleError, match="TOML"):
        load_vehicle(_write(tmp_path, "mass = = 1"))
    with pytest.raises(VehicleError, match="inertia"):
        dataclasses.replace(default_vehicle(), inertia=((1, 0, 0), (0, 1, 0), (0, 0, 0)))


def test_vehicle_is_frozen() -> None:
    v = default_vehicle()
    with pytest.raises(dataclasses.FrozenInstanceError):
        v.mass = 2.0  # type: ignore[misc]
    assert isinstance(v, Vehicle)
    assert 0.2 < v.arm_length < 0.3
