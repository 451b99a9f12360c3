"""The simulated sensors (sitl/sensors.py): what they read, their noise, their wire format."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import welch

from geometry import quaternion as qm
from protocol.mavlink import MavCodec, mavlink
from sitl.process import SimConfig, SimulatorCore, TelemetryEncoder
from sitl.sensors import (
    FIELDS_ACCEL,
    FIELDS_BARO,
    FIELDS_GYRO,
    FIELDS_MAG,
    SensorEncoder,
    SensorError,
    SensorModel,
    SensorSpec,
    isa_altitude,
    isa_pressure,
    load_sensor_spec,
)
from sitl.vehicle import GRAVITY, default_vehicle, load_vehicle

VEHICLE = default_vehicle()
#: noiseless, bias-free, perfectly aligned, unquantized: the physics alone
IDEAL = dataclasses.replace(
    SensorSpec(), gyro_noise_dps_rthz=0, gyro_bias_dps=0, gyro_bias_rw_dps_rts=0, gyro_scale=0,
    gyro_misalignment=0, gyro_lsb_dps=0, accel_noise_ug_rthz=0, accel_bias_mg=0,
    accel_bias_rw_mg_rts=0, accel_scale=0, accel_misalignment=0, accel_lsb_mg=0,
    mag_noise_gauss=0, baro_noise_pa=0, baro_drift_pa_rts=0)


def model(spec: SensorSpec = IDEAL, seed: int = 3, rate: int = 1000) -> SensorModel:
    return SensorModel(spec, VEHICLE, rate, np.random.default_rng(seed))


def fly(core: SimulatorCore, periods: int, command: float = 0.0, armed: bool = False) -> list:
    out = list(core.sensor_samples)
    for _ in range(periods):
        core.on_actuator(core.time_us, (command,) * 4, 128 if armed else 0)
        core.advance_period()
        out.extend(core.sensor_samples)
    return out


def test_accelerometer_reads_minus_g_at_rest_and_gravity_rotated_when_tilted() -> None:
    ground = SimulatorCore(VEHICLE, SimConfig(lockstep=True))  # resting on the ground
    ground.attach_sensors(model())
    for s in fly(ground, 50):
        assert s.accel == pytest.approx((0.0, 0.0, -GRAVITY), abs=1e-9)
        assert s.gyro == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    att = (math.radians(30), math.radians(-20), math.radians(70))
    stand = SimulatorCore(VEHICLE, SimConfig(lockstep=True, stand=True, attitude_rad=att))
    stand.attach_sensors(model())
    q = qm.from_euler(*att)
    expect = qm.rotate_inverse(q, (0.0, 0.0, -GRAVITY))
    for s in fly(stand, 20):
        assert s.accel == pytest.approx(expect, abs=1e-9)
        assert math.hypot(*s.accel) == pytest.approx(GRAVITY)


def test_accelerometer_reads_zero_in_free_fall() -> None:
    core = SimulatorCore(VEHICLE, SimConfig(lockstep=True, altitude_m=100.0))
    core.attach_sensors(model())
    samples = fly(core, 100)  # 0.2 s, rotors off: falling
    assert core.state.velocity[2] > 1.5
    for s in samples[2:]:
        # only the air drag on the falling body (linear drag * v / m) is felt
        v = 9.81 * s.time_us * 1e-6
        assert abs(s.accel[2]) <= VEHICLE.drag_linear * v / VEHICLE.mass + 1e-6
        assert abs(s.accel[0]) < 1e-9 and abs(s.accel[1]) < 1e-9


def test_accelerometer_reads_the_centripetal_acceleration_of_a_constant_rate_turn() -> None:
    m = model()
    speed, rate = 12.0, math.radians(30.0)  # m/s, rad/s: 6.3 m/s^2 toward the centre
    m.reset_velocity((speed, 0.0, 0.0))
    dt = 0.001
    for k in range(1, 400):
        t = k * dt
        # heading along the velocity, level, yawing at `rate`: body x forward, centre on +y
        v = (speed * math.cos(rate * t), speed * math.sin(rate * t), 0.0)
        q = qm.from_euler(0.0, 0.0, rate * t)
        s = m.sample(k * 1000, q, (0.0, 0.0, rate), v, (0.0, 0.0, -50.0), (0.0,) * 4)
        assert s is not None
        # the mean acceleration over the step points to the centre at mid-step: in body axes
        # of the step's end it lies half a step ahead of the body's heading
        a = speed * rate
        assert s.accel[0] == pytest.approx(a * math.sin(rate * dt / 2), abs=1e-6)
        assert s.accel[1] == pytest.approx(a * math.cos(rate * dt / 2), rel=1e-6)
        assert s.accel[2] == pytest.approx(-GRAVITY)
        assert s.gyro == pytest.approx((0.0, 0.0, rate))


def _allan(x: np.ndarray, m: int, dt: float) -> float:
    """Overlapping Allan deviation of rate samples ``x`` at tau = m dt."""
    theta = np.cumsum(x) * dt
    d = theta[2 * m:] - 2 * theta[m:-m] + theta[:-2 * m]
    return float(np.sqrt(np.mean(d ** 2) / (2 * (m * dt) ** 2)))


def test_white_noise_matches_the_stated_densities_psd_and_allan_deviation() -> None:
    spec = dataclasses.replace(IDEAL, gyro_noise_dps_rthz=0.0028, accel_noise_ug_rthz=70.0)
    m = model(spec, seed=11)
    n = 120_000  # 120 s at 1 kHz
    gyro = np.empty((n, 3))
    acc = np.empty((n, 3))
    for k in range(n):
        s = m.sample(k * 1000, qm.IDENTITY, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                     (0.0,) * 4)
        assert s is not None
        gyro[k] = s.gyro
        acc[k] = s.accel
    fs = 1000.0
    n_g = math.radians(0.0028)  # rad/s/rtHz
    n_a = 70e-6 * GRAVITY  # m/s^2/rtHz
    for x, dens in ((gyro, n_g), (acc - acc.mean(axis=0), n_a)):
        for axis in range(3):
            _f, pxx = welch(x[:, axis], fs=fs, nperseg=4096)  # one-sided PSD
            assert math.sqrt(float(np.median(pxx[5:-5]))) == pytest.approx(dens, rel=0.08)
            for m_ in (10, 100, 1000):  # tau 0.01, 0.1, 1 s: white noise gives N / sqrt(2 tau)
                tau = m_ / fs
                assert _allan(x[:, axis], m_, 1 / fs) == pytest.approx(
                    dens / math.sqrt(2 * tau), rel=0.12)


def test_bias_random_walk_grows_as_stated() -> None:
    spec = dataclasses.replace(IDEAL, gyro_bias_rw_dps_rts=0.01)
    runs = []
    for seed in range(40):
        m = model(spec, seed=seed)
        for k in range(2000):  # 2 s
            m.sample(k * 1000, qm.IDENTITY, (0.0,) * 3, (0.0,) * 3, (0.0,) * 3, (0.0,) * 4)
        runs.append(m.biases_now[0][0])
    # after T seconds the walk has standard deviation K sqrt(T)
    assert float(np.std(runs)) == pytest.approx(math.radians(0.01) * math.sqrt(2.0), rel=0.35)


def test_turn_on_errors_saturation_and_quantization() -> None:
    spec = SensorSpec()
    biases = np.array([model(spec, seed=k).gyro_bias for k in range(200)])
    assert np.all(np.abs(biases) <= math.radians(spec.gyro_bias_dps))
    assert np.std(biases) > 0.4 * math.radians(spec.gyro_bias_dps)  # uniform in +-tol
    m = model(spec)
    s = m.sample(0, qm.IDENTITY, (math.radians(5000), -100.0, 0.3), (0.0,) * 3, (0.0,) * 3,
                 (0.0,) * 4)
    assert s is not None
    lim = math.radians(spec.gyro_range_dps)
    assert s.gyro[0] == pytest.approx(lim) and s.gyro[1] == pytest.approx(-lim)
    lsb = math.radians(spec.gyro_lsb_dps)
    for c in s.gyro:
        assert abs(c / lsb - round(c / lsb)) < 1e-6
    lsb_a = spec.accel_lsb_mg * 1e-3 * GRAVITY
    for c in s.accel:
        assert abs(c / lsb_a - round(c / lsb_a)) < 1e-6


def test_magnetometer_and_barometer() -> None:
    spec = dataclasses.replace(IDEAL, mag_hard_iron_gauss=(0.01, -0.02, 0.03))
    att = (0.2, -0.1, 1.0)
    core = SimulatorCore(VEHICLE, SimConfig(lockstep=True, stand=True, attitude_rad=att))
    core.attach_sensors(model(spec))
    samples = fly(core, 60)
    q = qm.from_euler(*att)
    expect = np.array(qm.rotate_inverse(q, spec.mag_world)) + np.array(spec.mag_hard_iron_gauss)
    mags = [s for s in samples if s.fields_updated & FIELDS_MAG]
    baros = [s for s in samples if s.fields_updated & FIELDS_BARO]
    assert len(mags) == pytest.approx(len(samples) / 10, abs=1)  # 100 Hz of 1 kHz
    assert len(baros) == pytest.approx(len(samples) / 20, abs=1)  # 50 Hz
    assert all(s.fields_updated & (FIELDS_ACCEL | FIELDS_GYRO) for s in samples)
    for s in mags:
        assert np.allclose(s.mag, expect, atol=1e-12)
    # the field's inclination and declination as given
    mw = spec.mag_world
    assert math.degrees(math.atan2(mw[2], math.hypot(mw[0], mw[1]))) == pytest.approx(63.6)
    assert math.degrees(math.atan2(mw[1], mw[0])) == pytest.approx(3.2)
    assert baros[0].abs_pressure_pa == pytest.approx(isa_pressure(488.0))
    assert baros[0].pressure_alt_m == pytest.approx(488.0)
    assert isa_altitude(isa_pressure(1234.5)) == pytest.approx(1234.5)
    assert isa_pressure(0.0) == pytest.approx(101_325.0)


def test_same_seed_same_stream_other_seed_another() -> None:
    def stream(seed: int) -> list:
        m = model(SensorSpec(), seed=seed)
        return [m.sample(k * 1000, qm.IDENTITY, (0.1, 0.0, 0.0), (0.0,) * 3, (0.0,) * 3,
                         (500.0,) * 4) for k in range(50)]
    assert stream(5) == stream(5)
    assert stream(5) != stream(6)


def test_hil_sensor_on_the_wire_in_px4_units() -> None:
    core = SimulatorCore(VEHICLE, SimConfig(lockstep=True, stand=True, truth_divider=1))
    core.attach_sensors(model(SensorSpec()))
    fly(core, 5)
    codec = MavCodec(1, 51)
    senc, tenc = SensorEncoder(codec), TelemetryEncoder(codec)
    bundle, others = senc.encode(core, tenc)
    rx = MavCodec(1, 1)
    msgs = rx.decode(b"".join(bundle))
    types = [m.get_type() for m in msgs]
    assert types == ["HIL_SENSOR", "HIL_SENSOR", "SYSTEM_TIME"]
    assert [m.get_type() for m in rx.decode(b"".join(others))] == []  # no heartbeat due
    for m, s in zip(msgs[:2], core.sensor_samples, strict=True):
        assert m.time_usec == s.time_us
        assert (m.xacc, m.yacc, m.zacc) == pytest.approx(s.accel, abs=1e-5)  # float32
        assert (m.xgyro, m.ygyro, m.zgyro) == pytest.approx(s.gyro, abs=1e-6)
        assert (m.xmag, m.ymag, m.zmag) == pytest.approx(s.mag, abs=1e-6)
        assert m.abs_pressure == pytest.approx(s.abs_pressure_pa / 100.0)  # hPa
        assert m.pressure_alt == pytest.approx(s.pressure_alt_m)
        assert m.fields_updated == s.fields_updated and m.id == 0
    assert msgs[-1].time_boot_ms == core.time_us // 1000
    assert msgs[1].time_usec == core.time_us  # the last sample is the tick's instant
    assert mavlink.MAVLINK_MSG_ID_HIL_SENSOR == msgs[0].get_msgId()
    # the period's truth is packed after the send and heads the next period's datagram
    t_k = core.time_us
    senc.after_send(core, tenc)
    senc.after_send(core, tenc)  # a resend's: packed once
    assert rx.decode(b"".join(senc.encode(core, tenc)[0]))[0].time_usec == t_k  # a resend
    senc.after_send(core, tenc)
    fly(core, 1)
    nxt = [m.get_type() for m in rx.decode(b"".join(senc.encode(core, tenc)[0]))]
    assert nxt == ["HIL_SENSOR", "HIL_SENSOR", "SYSTEM_TIME"]  # sent with the resend already
    senc.after_send(core, tenc)
    t_k1 = core.time_us
    fly(core, 1)
    nxt_msgs = rx.decode(b"".join(senc.encode(core, tenc)[0]))
    assert [m.get_type() for m in nxt_msgs] == ["HIL_STATE_QUATERNION", "HIL_SENSOR",
                                                "HIL_SENSOR", "SYSTEM_TIME"]
    assert nxt_msgs[0].time_usec == t_k1 and nxt_msgs[-1].time_boot_ms == core.time_us // 1000


def test_sensors_table_in_the_vehicle_file(tmp_path: Path) -> None:
    text = (Path(__file__).resolve().parent.parent / "sitl" / "vehicles" / "iris.toml").read_text()
    base = text[:text.index("[sensors]")]  # the vehicle without its own table
    f = tmp_path / "v.toml"
    f.write_text(base + "\n[sensors]\nimu_rate_hz = 500\ngyro_noise_dps_rthz = 0.01\n")
    load_vehicle(f)  # the vehicle loader accepts the table
    spec = load_sensor_spec(f)
    assert spec.imu_rate_hz == 500 and spec.gyro_noise_dps_rthz == 0.01
    assert spec.accel_noise_ug_rthz == SensorSpec().accel_noise_ug_rthz
    f.write_text(base + "\n[sensors]\ngyro_noize = 1\n")
    with pytest.raises(SensorError, match="unknown field.*gyro_noize"):
        load_sensor_spec(f)
    f.write_text(base + "\n[sensors]\nmag_rate_hz = 300\n")
    with pytest.raises(SensorError, match="mag_rate_hz.*divide"):
        load_sensor_spec(f)
    f.write_text(base + "\n[sensors]\naccel_bias_mg = -1\n")
    with pytest.raises(SensorError, match="accel_bias_mg.*>= 0"):
        load_sensor_spec(f)
    with pytest.raises(SensorError, match="must divide the physics rate"):
        SensorModel(SensorSpec(imu_rate_hz=300, mag_rate_hz=100, baro_rate_hz=50), VEHICLE,
                    1000, np.random.default_rng(0))


def test_rotor_vibration_is_a_tone_at_the_rotor_speed_that_the_notch_removes() -> None:
    from fc.estimation.control_gyro import ControlGyroFilter

    spec = dataclasses.replace(IDEAL, vibration_gyro=0.2, vibration_accel=2.0)
    m = model(spec, seed=2)
    omega = 700.0  # rad/s on every rotor: 111.4 Hz
    n = 8192
    gyro = np.empty((n, 3))
    acc = np.empty((n, 3))
    for k in range(n):
        s = m.sample(k * 1000, qm.IDENTITY, (0.0,) * 3, (0.0,) * 3, (0.0,) * 3, (omega,) * 4)
        assert s is not None
        gyro[k], acc[k] = s.gyro, s.accel
    f_rotor = omega / (2 * math.pi)
    for x in (gyro, acc - acc.mean(axis=0)):
        f, pxx = welch(x[:, int(np.argmax(np.std(x, axis=0)))], fs=1000.0, nperseg=2048)
        assert abs(f[int(np.argmax(pxx))] - f_rotor) < 1.0  # the tone is at the rotor speed
    # the amplitude follows omega^2: at the reference speed the sinusoid has the stated size
    ax = int(np.argmax(np.std(gyro, axis=0)))
    assert float(np.std(gyro[:, ax])) < 4 * 0.2 * (omega / spec.vibration_omega_ref) ** 2
    # PX4's notch at the rotor frequency (IMU_GYRO_NF0_FRQ) takes the tone out
    filt = ControlGyroFilter(cutoff_hz=0.0, notch_hz=f_rotor, notch_bw_hz=20.0)
    out = np.array([filt(tuple(g), 0.001) for g in gyro])
    assert float(np.std(out[2000:, ax])) < 0.05 * float(np.std(gyro[2000:, ax]))
