"""The sensor path's per-sample fast paths give the same bits as their plain forms.

- sitl/sensors.py `SensorModel.sample` (biases and noise from a block, quantization by the
  1.5 * 2**52 addition) against the model written plainly here: one row of 17 normals per sample
  from the same generator, the biases walked one sample at a time, ``round()``.
- fc/estimation/fc_link.py `SensorPath.on_datagram` on a bundle (HIL_SENSOR unpacked inline)
  against the same packets one per datagram (the FastUnpacker path), bad packets included.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from fc.core import FlightCore
from fc.estimation.fc_link import SensorPath
from fc.params.table import default_params
from protocol.mavlink import MavCodec, crc16, mavlink
from sitl.process import SimConfig, SimulatorCore, TelemetryEncoder
from sitl.sensors import (
    _ROUND,
    FIELDS_ACCEL,
    FIELDS_BARO,
    FIELDS_GYRO,
    FIELDS_MAG,
    SensorEncoder,
    SensorModel,
    SensorSpec,
    isa_altitude,
    isa_pressure,
)
from sitl.vehicle import GRAVITY, default_vehicle

VEHICLE = default_vehicle()


def _rot_inv(q, v):
    w, x, y, z = q
    vx, vy, vz = v
    return (
        (1 - 2 * (y * y + z * z)) * vx + 2 * (x * y + w * z) * vy + 2 * (x * z - w * y) * vz,
        2 * (x * y - w * z) * vx + (1 - 2 * (x * x + z * z)) * vy + 2 * (y * z + w * x) * vz,
        2 * (x * z + w * y) * vx + 2 * (y * z - w * x) * vy + (1 - 2 * (x * x + y * y)) * vz,
    )


class PlainModel:
    """The sensor chain of sitl/sensors.py's docstring, one sample at a time, from the turn-on
    errors of a `SensorModel` built on the same seed (its constructor draws them first)."""

    def __init__(self, spec: SensorSpec, seed: int) -> None:
        m = SensorModel(spec, VEHICLE, 1000, np.random.default_rng(seed))
        self.m, self.spec, self.rng = m, spec, m.rng
        self.gb, self.ab = list(m.gyro_bias), list(m.accel_bias)
        self.phase = list(m._phase)
        self.rows: list[list[float]] = []
        self.v_prev = None
        self.n = 0
        self.drift = 0.0
        self.mag = (0.0, 0.0, 0.0)
        self.baro = (isa_pressure(m.home_alt_m), m.home_alt_m)

    def sample(self, t_us, q, w, v, p, rotors):
        spec, m = self.spec, self.m
        d2r, rate = math.pi / 180.0, spec.imu_rate_hz
        dt = 1.0 / rate
        if not self.rows:
            self.rows = self.rng.standard_normal((m.BLOCK, 17)).tolist()[::-1]
        n = self.rows.pop()
        vp, self.v_prev = self.v_prev, v
        a = (0.0, 0.0, 0.0) if vp is None else tuple((v[i] - vp[i]) * (1.0 / 0.001)
                                                      for i in range(3))
        f = _rot_inv(q, (a[0], a[1], a[2] - GRAVITY))
        if spec.vibration_accel or spec.vibration_gyro:
            f, w = list(f), list(w)
            for i, om in enumerate(rotors):
                self.phase[i] = ph = (self.phase[i] + om * dt) % (2.0 * math.pi)
                s = math.sin(ph) * om * om * (1.0 / (spec.vibration_omega_ref ** 2))
                ax, gx = m._vib_axes[i]
                for j in range(3):
                    f[j] += spec.vibration_accel * s * ax[j]
                    w[j] += spec.vibration_gyro * s * gx[j]
        sg = spec.gyro_noise_dps_rthz * d2r * math.sqrt(rate / 2.0)
        sa = spec.accel_noise_ug_rthz * 1e-6 * GRAVITY * math.sqrt(rate / 2.0)
        gr, ar = spec.gyro_range_dps * d2r, spec.accel_range_g * GRAVITY
        glsb, alsb = spec.gyro_lsb_dps * d2r, spec.accel_lsb_mg * 1e-3 * GRAVITY
        gm, am = m._gm, m._am
        gyro, accel = [], []
        for i in range(3):
            g = gm[i][0] * w[0] + gm[i][1] * w[1] + gm[i][2] * w[2] + self.gb[i] + sg * n[i]
            x = am[i][0] * f[0] + am[i][1] * f[1] + am[i][2] * f[2] + self.ab[i] + sa * n[3 + i]
            g, x = min(max(g, -gr), gr), min(max(x, -ar), ar)
            gyro.append(round(g / glsb) * glsb if glsb > 0.0 else g)
            accel.append(round(x / alsb) * alsb if alsb > 0.0 else x)
        for i in range(3):
            self.gb[i] += spec.gyro_bias_rw_dps_rts * d2r * math.sqrt(dt) * n[6 + i]
            self.ab[i] += spec.accel_bias_rw_mg_rts * 1e-3 * GRAVITY * math.sqrt(dt) * n[9 + i]
        fields = FIELDS_ACCEL | FIELDS_GYRO
        k, self.n = self.n, self.n + 1
        if k % (rate // spec.mag_rate_hz) == 0:
            mb = _rot_inv(q, spec.mag_world)
            hi, s = spec.mag_hard_iron_gauss, spec.mag_noise_gauss
            self.mag = tuple(mb[i] + hi[i] + s * n[12 + i] for i in range(3))
            fields |= FIELDS_MAG
        if k % (rate // spec.baro_rate_hz) == 0:
            every = rate // spec.baro_rate_hz
            self.drift += spec.baro_drift_pa_rts * math.sqrt(every * dt) * n[15]
            pa = isa_pressure(m.home_alt_m - p[2]) + self.drift + spec.baro_noise_pa * n[16]
            self.baro = (pa, isa_altitude(pa))
            fields |= FIELDS_BARO
        return (t_us, tuple(accel), tuple(gyro), self.mag, self.baro[0], self.baro[1],
                spec.temperature_c, fields)


def _trajectory(k: int):
    t = k * 1e-3
    a = 1.3 * math.sin(3 * t)
    q = (math.cos(a / 2), math.sin(a / 2) * 0.6, math.sin(a / 2) * 0.8, 0.0)
    w = (40 * math.cos(7 * t), -30 * math.sin(5 * t), 2.0 * math.cos(t))  # saturates at times
    v = (math.sin(t), 0.3 * t, -0.5 * math.cos(2 * t))
    return q, w, v, (t, 0.0, -10.0 * t), (500.0 + k % 7, 510.0, 520.0, 530.0)


def test_sample_is_the_plain_model_bit_for_bit() -> None:
    unquantized = replace(SensorSpec(), gyro_lsb_dps=0.0, accel_lsb_mg=0.0)  # every last bit
    for spec in (SensorSpec(), unquantized,
                 replace(unquantized, vibration_accel=0.3, vibration_gyro=0.03, gyro_scale=0.02,
                         accel_misalignment=0.05)):
        fast = SensorModel(spec, VEHICLE, 1000, np.random.default_rng(7))
        plain = PlainModel(spec, 7)
        saturated = 0
        for k in range(2 * SensorModel.BLOCK + 300):  # across two block boundaries
            q, w, v, p, rotors = _trajectory(k)
            s = fast.sample(k * 1000, q, w, v, p, rotors)
            assert s is not None
            assert tuple(s) == plain.sample(k * 1000, q, w, v, p, rotors), k
            saturated += abs(s.gyro[0]) >= math.radians(spec.gyro_range_dps)
            if k % 97 == 0 or k % SensorModel.BLOCK in (0, SensorModel.BLOCK - 1):
                assert fast.biases_now == (tuple(plain.gb), tuple(plain.ab)), k
        assert saturated > 0  # the clamp ran


@given(st.floats(min_value=-(2.0**51), max_value=2.0**51, allow_nan=False))
def test_round_by_addition_is_round(x: float) -> None:
    assert (x + _ROUND) - _ROUND == float(round(x))


@given(st.integers(min_value=-(2**40), max_value=2**40))
def test_round_by_addition_ties_to_even(k: int) -> None:
    x = k + 0.5
    assert (x + _ROUND) - _ROUND == float(round(x))
    assert ((-x) + _ROUND) - _ROUND == float(round(-x))


def _bundles(periods: int) -> list[list[bytes]]:
    core = SimulatorCore(VEHICLE, SimConfig(lockstep=True, stand=True, truth_divider=1))
    codec = MavCodec(1, 51)
    enc, senc = TelemetryEncoder(codec), SensorEncoder(codec)
    core.attach_sensors(SensorModel(SensorSpec(), VEHICLE, 1000, np.random.default_rng(3)))
    out = []
    for _ in range(periods):
        core.on_actuator(core.time_us, (0.5,) * 4, 128)
        core.advance_period()
        out.append(senc.encode(core, enc, heartbeat=False)[0])
    return out


def _damage(bundles: list[list[bytes]]) -> list[list[bytes]]:
    """A bad CRC, another sensor id and a foreign component here and there."""
    out = []
    other_id = SensorEncoder(MavCodec(1, 51))
    foreign = SensorEncoder(MavCodec(1, 77))
    from sitl.sensors import SensorSample
    def corrupt(b: list[bytes], msg_id: int) -> None:
        i = next(i for i, p in enumerate(b) if p[7] == msg_id)
        p = bytearray(b[i])
        p[-1] ^= 0x5A
        b[i] = bytes(p)

    for k, b in enumerate(bundles):
        b = list(b)
        if k % 17 == 5:
            corrupt(b, 107)  # a HIL_SENSOR's CRC
        if k % 29 == 11:
            corrupt(b, 2)  # the tick's (SYSTEM_TIME): that period does not tick
        if k % 31 == 13:
            b.append(foreign.tick(b"".join(b)[-1]))  # a tick from another component
        if k % 37 == 19:  # a HIL_SENSOR with an empty payload (MAVLink 2 keeps one byte)
            body = bytes((253, 0, 0, 0, 0, 1, 51, 107, 0, 0))
            crc = crc16(body[1:] + bytes([mavlink.MAVLink_hil_sensor_message.crc_extra]))
            b.insert(1, body + bytes((crc & 0xFF, crc >> 8)))
        if k % 23 == 7:
            s = SensorSample(k, (0.0, 0.0, -9.8), (0.0,) * 3, (0.2, 0.0, 0.4), 95000.0, 500.0,
                             25.0, FIELDS_ACCEL | FIELDS_GYRO)
            b.insert(1, other_id.hil_sensor(s, sensor_id=1))
            b.insert(2, foreign.hil_sensor(s))
        out.append(b)
    return out


def _run(datagrams_per_period) -> tuple:
    core = FlightCore(default_params())
    codec = MavCodec(1, 1)
    path = SensorPath(codec, core)
    logged: list[bytes] = []
    answers, results = [], []
    for datagrams in datagrams_per_period:
        for d in datagrams:
            r = path.on_datagram(d, logged.append)
            if r is None:  # not consumed: fc/process.py's generic decoder logs it
                logged.append(d)
            results.append(r)
        answers.append(path.answer)
    st_ = path.input.stats
    return (answers, logged, path.foreign_ids, codec.stats.packets_ok, st_.samples,
            st_.duplicates, path.input.ekf.q, path.input.rates, results, path.bad_packets)


def test_bundle_decodes_as_its_packets_one_by_one() -> None:
    bundles = _damage(_bundles(400))
    together = _run([[b"".join(b)] for b in bundles])
    apart = _run(bundles)
    assert together[:8] == apart[:8]  # answers, log, counters, the estimate, the rates
    assert together[4] > 700  # the samples were used
    assert together[2] > 0  # foreign sensor ids were seen
    assert len(together[1]) == sum(len(b) for b in bundles)  # every packet logged once
    # the bundle ticks once per period; packets alone: the tick's datagram says True
    lost = [k % 29 == 11 for k in range(len(bundles))]
    assert together[8] == [not x for x in lost]  # one tick per period, but the bad ones
    assert together[9] == sum((k % 17 == 5) + (k % 29 == 11) + (k % 31 == 13) + (k % 37 == 19)
                              for k in range(len(bundles)))  # the bad packets, each counted


def test_prefetch_draws_the_same_numbers() -> None:
    spec = replace(SensorSpec(), gyro_lsb_dps=0.0, accel_lsb_mg=0.0)
    plain = SensorModel(spec, VEHICLE, 1000, np.random.default_rng(11))
    early = SensorModel(spec, VEHICLE, 1000, np.random.default_rng(11))
    prefetched = 0
    for k in range(2 * SensorModel.BLOCK + 500):
        q, w, v, p, rotors = _trajectory(k)
        if k % 2 == 0:  # the simulator prefetches after every period's send (two samples)
            had = early._next is not None
            early.prefetch(within=10)
            prefetched += early._next is not None and not had
        assert early.biases_now == plain.biases_now, k
        assert early.sample(k * 1000, q, w, v, p, rotors) == plain.sample(
            k * 1000, q, w, v, p, rotors), k
    assert prefetched == 3  # every block (the first one too) came from prefetch


def test_heartbeat_due_is_the_telemetrys_flag() -> None:
    for rate in (500, 200, 250):
        core = SimulatorCore(VEHICLE, SimConfig(lockstep=True, stand=True, rate_hz=rate))
        due = []
        for _ in range(3 * rate + 7):
            assert core.heartbeat_due() == core.telemetry().heartbeat
            due.append(core.heartbeat_due())
            core.on_actuator(core.time_us, (0.0,) * 4, 0)
            core.advance_period()
        assert sum(due) == 4  # t = 0, 1, 2, 3 s
