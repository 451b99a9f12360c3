"""The estimator's parameters (fc/estimation/params.py: EKF2_* and the sensor path's) in the
ground station's parameter list: PARAM_REQUEST_LIST / PARAM_SET through fc/params/store.py and
fc/link/gcs.py (real codec, bytes both ways), taking effect in the flight controller's sensor
path (fc/estimation/fc_link.py) at its next tick; ``.parm`` persistence."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from fc.estimation.control_gyro import control_gyro_delay_s
from fc.estimation.fc_link import SensorPath
from fc.estimation.params import ESTIMATOR_PARAMS, EstimatorParams
from fc.link.gcs import decode_param_value
from fc.params.store import ParamStore
from fc.params.table import ATTITUDE_PARAMS
from protocol.mavlink import MavCodec
from sitl.process import SimConfig, SimulatorCore
from sitl.sensors import SensorEncoder, SensorModel, SensorSpec
from sitl.vehicle import default_vehicle
from tests.test_fc_gcs import Bench, of_type, texts


class Sim:
    """The simulator's core at rest on the stand with its sensors, packing what it sends on
    the estimator path (HIL_SENSOR per IMU sample, then the SYSTEM_TIME tick)."""

    def __init__(self) -> None:
        self.core = SimulatorCore(default_vehicle(), SimConfig(lockstep=True, stand=True))
        self.core.attach_sensors(SensorModel(SensorSpec(), default_vehicle(), 1000,
                                             np.random.default_rng(3)))
        self.enc = SensorEncoder(MavCodec(1, 51))

    def period(self) -> bytes:
        self.core.advance_period()
        out = [self.enc.hil_sensor(s) for s in self.core.sensor_samples]
        return b"".join(out + [self.enc.tick(self.core.time_us)])


def _fly(path: SensorPath, sim: Sim, periods: int) -> None:
    for _ in range(periods):
        assert path.on_datagram(sim.period(), lambda p: None) is True


def _set(b: Bench, name: str, value: float, ptype: int = mavlink.MAV_PARAM_TYPE_REAL32
         ) -> list[object]:
    return [m for m, _ in b.send(mavlink.MAVLink_param_set_message(
        1, 1, name.encode(), value, ptype))]


def test_every_estimator_parameter_is_listed_once_with_its_default() -> None:
    b = Bench()
    out = of_type(b.send(mavlink.MAVLink_param_request_list_message(1, 1)), "PARAM_VALUE")
    listed = [m.param_id for m in out]
    assert len(listed) == len(set(listed)) == len(b.store)
    defaults = EstimatorParams()
    for spec in ESTIMATOR_PARAMS:
        (m,) = [m for m in out if m.param_id == spec.name]
        got = decode_param_value(m.param_value, m.param_type, spec.is_int)
        assert got == pytest.approx(getattr(defaults, spec.field), rel=1e-6), spec.name
    # the gyro filters PX4 has once are one parameter here too (the PX4 chain's and ours)
    shared = {s.name for s in ESTIMATOR_PARAMS} & {s.name for s in ATTITUDE_PARAMS}
    assert "IMU_GYRO_CUTOFF" in shared
    assert all(listed.count(n) == 1 for n in shared)


def test_param_set_reaches_the_estimator_at_the_next_tick() -> None:
    b = Bench()
    path = SensorPath(MavCodec(1, 1), b.core, store=b.store)
    sim = Sim()
    _fly(path, sim, 100)  # 0.2 s: 5 fusions of 40 ms
    fusions = path.input.ekf.fusions
    assert fusions == 5
    (bits,) = struct.unpack("<f", struct.pack("<i", 20000))  # an int travels bytewise
    (pv,) = [m for m in _set(b, "EKF2_PREDICT_US", bits, mavlink.MAV_PARAM_TYPE_INT32)
             if m.get_type() == "PARAM_VALUE"]  # type: ignore[attr-defined]
    assert decode_param_value(pv.param_value, pv.param_type, True) == 20000  # type: ignore
    assert b.store.estimator.predict_us == 20000 and b.saved == 1
    _fly(path, sim, 100)  # the next 0.2 s fuse every 20 ms
    assert path.input.params.predict_us == 20000
    assert 9 <= path.input.ekf.fusions - fusions <= 11
    _set(b, "EKF2_GRAV_GATE", 7.0)
    _fly(path, sim, 1)
    assert path.input.ekf.p.grav_gate == pytest.approx(7.0)
    assert path.input.fault is None  # the estimate was kept, not restarted


def test_the_shared_gyro_cutoff_sets_both_filters() -> None:
    b = Bench()
    path = SensorPath(MavCodec(1, 1), b.core, store=b.store)
    sim = Sim()
    _fly(path, sim, 10)
    assert b.core.rate_lag_s == pytest.approx(control_gyro_delay_s(1000.0, 40.0))
    _set(b, "IMU_GYRO_CUTOFF", 80.0)
    assert b.store.attitude.px4_gyro_cutoff_hz == 80.0  # PX4's chain
    assert b.store.estimator.gyro_cutoff_hz == 80.0  # the sensor path's control rates
    _fly(path, sim, 10)
    assert b.core.rate_lag_s == pytest.approx(control_gyro_delay_s(1000.0, 80.0))
    # refused by either table: neither changes
    out = _set(b, "IMU_GYRO_CUTOFF", -5.0)
    assert texts(out) and b.store.estimator.gyro_cutoff_hz == 80.0
    assert b.store.attitude.px4_gyro_cutoff_hz == 80.0


def test_out_of_range_is_refused_with_the_old_value() -> None:
    b = Bench()
    out = _set(b, "EKF2_GRAV_GATE", 0.5)  # the gate's range is [1, 100] SD
    (pv,) = [m for m in out if m.get_type() == "PARAM_VALUE"]  # type: ignore[attr-defined]
    assert struct.pack("<f", pv.param_value) == struct.pack("<f", 4.0)  # type: ignore
    assert any("EKF2_GRAV_GATE" in t for t in texts(out))
    assert b.store.estimator.grav_gate == 4.0 and b.saved == 0


def test_estimator_parameters_persist_in_the_parm_file(tmp_path: Path) -> None:
    f = tmp_path / "fc.parm"
    s = ParamStore(f)
    s.set("EKF2_MAG_GATE", 5.0)
    s.set("IMU_GYRO_CUTOFF", 60.0)
    s.save()
    again = ParamStore(f)
    assert again.load() == []
    assert again.estimator.mag_gate == 5.0
    assert again.estimator.gyro_cutoff_hz == 60.0 == again.attitude.px4_gyro_cutoff_hz
    f.write_text(f.read_text() + "EKF2_HEAD_NOISE 5\n")  # its range is [0, 1] rad
    bad = ParamStore(f)
    problems = bad.load()
    assert any("EKF2_HEAD_NOISE" in p for p in problems)
    # the bad line refused (the default kept), the good ones applied
    assert bad.estimator.head_noise == EstimatorParams().head_noise
    assert bad.estimator.mag_gate == 5.0


def test_px4s_chain_gets_the_rates_unfiltered_the_slerp_law_filtered() -> None:
    """PX4's chain filters the rates itself (its GyroPipeline, as on the truth path): on the
    sensor path it must get them before the control filters, or it would filter twice."""
    from fc.control.px4.chain import Px4Chain
    from fc.params.table import with_param

    for controller in (0, 1):
        b = Bench()
        b.core.set_params(with_param(b.store.attitude, "ATT_CONTROLLER", controller))
        assert isinstance(b.core.controller, Px4Chain) == (controller == 1)
        path = SensorPath(MavCodec(1, 1), b.core, store=b.store)
        sim = Sim()
        sim.core.on_actuator(0, (0.8, 0.2, 0.8, 0.2), 128)  # spin it: rates that change
        for _ in range(20):
            assert path.on_datagram(sim.period(), lambda p: None) is True
            want = path.input.rates_raw if controller == 1 else path.input.rates
            assert path.answer[2] == want
        assert path.input.rates != path.input.rates_raw
