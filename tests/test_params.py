"""Typed parameter tables: defaults, validation, TOML loading, and the generic machinery."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from fc.params import table as fp
from fc.params.table import (
    ATTITUDE_PARAMS,
    GRAVITY,
    AttitudeParams,
    ParamError,
    ParamSpec,
    default_params,
    hover_thrust_fraction,
    load_params_toml,
    param_values,
    params_from_mapping,
    with_param,
)

DEFAULT_TOML = Path(__file__).resolve().parents[1] / "fc" / "params" / "default_params.toml"


def test_table_covers_every_field_once_with_mavlink_names():
    fields = {f.name for f in dataclasses.fields(AttitudeParams)}
    assert {s.field for s in ATTITUDE_PARAMS} == fields
    assert len(ATTITUDE_PARAMS) == len(fields)
    names = [s.name for s in ATTITUDE_PARAMS]
    assert len(set(names)) == len(names)
    for s in ATTITUDE_PARAMS:
        assert len(s.name) <= 16 and s.name == s.name.upper()
        assert s.min <= s.default <= s.max
        assert s.description
        assert getattr(default_params(), s.field) == s.default
    for required in ("VEH_MASS", "VEH_IXX", "MOT_K_F", "MOT_W_MAX", "ATT_RATE_MAX",
                     "ATT_CONTROLLER", "MIX_SAT_MODE"):
        assert required in names


def test_hover_fraction_is_weight_over_max_thrust():
    p = default_params()
    expect = p.mass_kg * GRAVITY / (4 * p.k_f * p.omega_max**2)
    assert hover_thrust_fraction(p) == pytest.approx(expect)
    assert 0.0 < hover_thrust_fraction(p) < 1.0  # the default vehicle can hover
    heavier = with_param(p, "VEH_MASS", 2 * p.mass_kg)
    assert hover_thrust_fraction(heavier) == pytest.approx(2 * hover_thrust_fraction(p))


def test_values_round_trip_through_a_mapping():
    p = with_param(default_params(), "ATT_RATE_MAX", 720.0)
    values = param_values(p)
    assert list(values) == [s.name for s in ATTITUDE_PARAMS]
    assert params_from_mapping(values) == p
    assert params_from_mapping({}) == default_params()
    assert params_from_mapping({"ATT_ANG_K": 7.0}, base=p).rate_max_dps == 720.0


@pytest.mark.parametrize(
    ("name", "value", "fragment"),
    [
        ("ATT_RATE_MAX", 1e6, "out of range"),
        ("ATT_RATE_MAX", -1.0, "out of range"),
        ("VEH_MASS", math.nan, "not finite"),
        ("VEH_IXX", math.inf, "not finite"),
        ("MIX_SAT_MODE", 1.5, "not an integer"),
        ("ATT_CONTROLLER", 2, "out of range"),
        ("ATT_ANG_K", "fast", "not a number"),
        ("ATT_ANG_K", True, "not a number"),
        ("ATT_ANG_K", "3.5", "not a number"),
    ],
)
def test_bad_values_are_refused_naming_the_parameter_and_range(name, value, fragment):
    with pytest.raises(ParamError) as e:
        with_param(default_params(), name, value)
    msg = str(e.value)
    assert name in msg and fragment in msg
    spec = fp.spec_by_name(ATTITUDE_PARAMS, name)
    if fragment != "not a number":
        assert f"{spec.min:g}" in msg and f"{spec.max:g}" in msg


def test_unknown_name_and_cross_checks():
    with pytest.raises(ParamError, match="unknown parameter"):
        with_param(default_params(), "NO_SUCH_PARAM", 1.0)
    with pytest.raises(ParamError, match="MOT_W_IDLE"):
        params_from_mapping({"MOT_W_IDLE": 1200.0})
    with pytest.raises(ParamError, match="VEH_R"):
        params_from_mapping({f"VEH_R{i}_X": 0.0 for i in range(1, 5)})
    # direct construction validates too
    with pytest.raises(ParamError, match="VEH_MASS"):
        AttitudeParams(mass_kg=-1.0)
    assert with_param(default_params(), "MIX_SAT_MODE", 2.0).mixer_sat_mode == 2
    assert with_param(default_params(), "ATT_ANG_K", np.float32(7.5)).angle_gain == 7.5  # type: ignore[arg-type]
    assert isinstance(with_param(default_params(), "MIX_SAT_MODE", 2.0).mixer_sat_mode, int)


def test_default_toml_file_is_the_defaults():
    assert load_params_toml(DEFAULT_TOML) == default_params()


def test_toml_errors_are_clear(tmp_path):
    with pytest.raises(ParamError, match="not found"):
        load_params_toml(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("ATT_RATE_MAX = = 3\n")
    with pytest.raises(ParamError, match="not valid TOML"):
        load_params_toml(bad)
    rng = tmp_path / "range.toml"
    rng.write_text("ATT_RATE_MAX = 99999.0\n")
    with pytest.raises(ParamError, match="ATT_RATE_MAX") as e:
        load_params_toml(rng)
    assert str(rng) in str(e.value)
    unk = tmp_path / "unknown.toml"
    unk.write_text("ATT_RATE_MAXX = 100.0\n")
    with pytest.raises(ParamError, match="unknown parameter"):
        load_params_toml(unk)
    ok = tmp_path / "ok.toml"
    ok.write_text("ATT_RATE_MAX = 720\nMIX_SAT_MODE = 1\n")
    p = load_params_toml(ok)
    assert p.rate_max_dps == 720.0 and p.mixer_sat_mode == 1
    assert p.rate_max == pytest.approx(math.radians(720.0))


# --- the machinery is generic: a second table, as the flight-controller process declares ---


@dataclass(frozen=True)
class _Failsafe:
    link_timeout_s: float = 0.5
    retries: int = 3

    def __post_init__(self) -> None:
        fp.validate_table(self, _FAILSAFE)


_FAILSAFE = (
    ParamSpec("COM_OF_LOSS_T", "link_timeout_s", 0.5, 0.01, 60.0, "s", "Setpoint loss timeout"),
    ParamSpec("COM_RETRIES", "retries", 3, 0, 10, "", "Retries", is_int=True),
)


def test_generic_table_machinery(tmp_path):
    fp.check_table_specs(_Failsafe, _FAILSAFE)
    t = fp.table_with(_Failsafe(), _FAILSAFE, "COM_OF_LOSS_T", 2.0)
    assert t.link_timeout_s == 2.0
    assert fp.table_values(t, _FAILSAFE) == {"COM_OF_LOSS_T": 2.0, "COM_RETRIES": 3}
    with pytest.raises(ParamError, match="COM_RETRIES"):
        fp.table_from_mapping(_Failsafe, _FAILSAFE, {"COM_RETRIES": 11}, None)
    with pytest.raises(ParamError, match="COM_OF_LOSS_T"):
        _Failsafe(link_timeout_s=0.0)
    f = tmp_path / "fs.toml"
    f.write_text("COM_RETRIES = 5\n")
    assert fp.load_table_toml(f, _Failsafe, _FAILSAFE).retries == 5
    with pytest.raises(ValueError):
        fp.check_table_specs(_Failsafe, _FAILSAFE[:1])
