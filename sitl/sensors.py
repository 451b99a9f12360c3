"""Simulated IMU, magnetometer and barometer, and their HIL_SENSOR stream (docs/PROTOCOL.md).

Defaults come from a current consumer MEMS IMU, TDK InvenSense **ICM-42688-P** (datasheet
DS-000347): gyro noise density 0.0028 deg/s/rtHz, zero-rate offset +-0.5 deg/s, sensitivity
tolerance +-0.5 %, cross-axis sensitivity +-1.25 %, full scale +-2000 deg/s in 16 bits; accel
noise density 70 ug/rtHz, zero-g offset +-20 mg, sensitivity tolerance +-0.5 %, cross-axis
+-1 %, full scale +-16 g in 16 bits (2048 LSB/g). The bias random walks, the magnetometer and the
barometer are not from that datasheet: they are typical consumer values, stated as such in
docs/ESTIMATION.md.

What each sensor reads (body FRD, SI inside; HIL_SENSOR units only at the encoder):

- gyro: ``S_g (w_true) + b_g + n_g``, ``S = (I + diag(scale)) (I + M)`` with ``M`` a small
  off-diagonal misalignment; ``b_g`` turn-on bias plus random walk; ``n_g`` white with one-sided
  density ``N``: each sample has standard deviation ``N * sqrt(rate / 2)``; then range
  saturation and quantization to the LSB.
- accel: the same chain on the specific force ``f = R^T (a_world - g_world)`` (m/s^2): it reads
  ``(0, 0, -g)`` at rest level, zero in free fall, the centripetal and thrust accelerations in
  flight. ``a_world`` is the mean acceleration over the physics step (velocity difference).
- optional rotor vibration: per rotor a sinusoid at the rotor's own rotation angle, amplitude
  scaled by ``(omega / omega_ref)^2``, on accel and gyro (so a notch filter has a tone to find).
- magnetometer: ``R^T m_world + hard_iron + noise`` (gauss), ``m_world`` from the home field's
  total intensity, inclination and declination.
- barometer: ISA pressure at the altitude (home AMSL minus NED z) plus noise and a random-walk
  drift (Pa); ``pressure_alt`` is the ISA altitude of the measured pressure.

Every random number comes from one ``numpy.random.Generator`` (drawn in blocks for speed), so a
run is reproducible by seed. `SensorModel.sample` is called after every physics step by the
simulator core; it returns a sample at the IMU rate and None in between.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from protocol.tomlfile import read_toml
from sitl.vehicle import GRAVITY, Vehicle

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

#: HIL_SENSOR ``fields_updated`` bits (PX4 SimulatorMavlink.hpp SensorSource).
FIELDS_ACCEL = 0b111
FIELDS_GYRO = 0b111000
FIELDS_MAG = 0b111000000
FIELDS_BARO = 0b1101000000000  # abs_pressure (bit 9), pressure_alt (11), temperature (12)
FIELDS_DIFF_PRESS = 0b10000000000

#: ISA sea-level pressure (Pa), temperature (K), lapse rate (K/m); exponent g*M/(R*L).
ISA_P0 = 101_325.0
ISA_T0 = 288.15
ISA_LAPSE = 0.0065
ISA_EXP = 5.255_877


class SensorError(ValueError):
    """An invalid ``[sensors]`` table (the message names the file and the field)."""


@dataclass(frozen=True)
class SensorSpec:
    """The sensor models of one vehicle (``[sensors]`` in its TOML file). SI units unless the
    name says otherwise; defaults: ICM-42688-P (module docstring) and typical mag/baro.

    Attributes:
        imu_rate_hz: IMU output data rate (gyro and accel together), Hz; must divide the
            simulator's physics rate.
        gyro_noise_dps_rthz: gyro white-noise density (one-sided), deg/s/rtHz.
        gyro_bias_dps: turn-on bias, each axis uniform in +-this, deg/s.
        gyro_bias_rw_dps_rts: bias random walk, deg/s/rt(s).
        gyro_scale: scale-factor error, each axis uniform in +-this (fraction).
        gyro_misalignment: cross-axis sensitivity, each off-diagonal uniform in +-this.
        gyro_range_dps: full scale, deg/s (readings saturate there).
        gyro_lsb_dps: quantization step, deg/s (0: none).
        accel_noise_ug_rthz: accel white-noise density (one-sided), ug/rtHz (1 ug = 1e-6 g).
        accel_bias_mg: turn-on bias, each axis uniform in +-this, mg.
        accel_bias_rw_mg_rts: bias random walk, mg/rt(s).
        accel_scale, accel_misalignment: as for the gyro.
        accel_range_g: full scale, g.
        accel_lsb_mg: quantization step, mg (0: none).
        vibration_accel: rotor vibration amplitude per rotor at ``vibration_omega_ref``, m/s^2.
        vibration_gyro: the same on the gyro, rad/s.
        vibration_omega_ref: rotor speed the amplitudes refer to, rad/s.
        mag_rate_hz: magnetometer output rate, Hz (divides imu_rate_hz).
        mag_field_gauss: home field total intensity, gauss.
        mag_inclination_deg: home field inclination (down positive), deg.
        mag_declination_deg: home field declination (east positive), deg.
        mag_noise_gauss: white noise per sample, gauss (standard deviation).
        mag_hard_iron_gauss: hard-iron offset in body axes, gauss.
        baro_rate_hz: barometer output rate, Hz (divides imu_rate_hz).
        baro_noise_pa: white noise per sample, Pa.
        baro_drift_pa_rts: random-walk drift, Pa/rt(s).
        temperature_c: sensor temperature, deg C.
    """

    imu_rate_hz: int = 1000
    gyro_noise_dps_rthz: float = 0.0028
    gyro_bias_dps: float = 0.5
    gyro_bias_rw_dps_rts: float = 0.001
    gyro_scale: float = 0.005
    gyro_misalignment: float = 0.0125
    gyro_range_dps: float = 2000.0
    gyro_lsb_dps: float = 2000.0 / 32768.0
    accel_noise_ug_rthz: float = 70.0
    accel_bias_mg: float = 20.0
    accel_bias_rw_mg_rts: float = 0.01
    accel_scale: float = 0.005
    accel_misalignment: float = 0.01
    accel_range_g: float = 16.0
    accel_lsb_mg: float = 1000.0 / 2048.0
    vibration_accel: float = 0.0
    vibration_gyro: float = 0.0
    vibration_omega_ref: float = 600.0
    mag_rate_hz: int = 100
    mag_field_gauss: float = 0.482
    mag_inclination_deg: float = 63.6
    mag_declination_deg: float = 3.2
    mag_noise_gauss: float = 0.002
    mag_hard_iron_gauss: Vec3 = (0.0, 0.0, 0.0)
    baro_rate_hz: int = 50
    baro_noise_pa: float = 2.0
    baro_drift_pa_rts: float = 0.1
    temperature_c: float = 25.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "mag_hard_iron_gauss":
                if not (isinstance(v, tuple) and len(v) == 3
                        and all(isinstance(c, (int, float)) and math.isfinite(c) for c in v)):
                    raise SensorError(f"field '{f.name}': needs three finite numbers (gauss)")
                continue
            if f.name.endswith("_hz"):
                if not (isinstance(v, int) and not isinstance(v, bool) and v > 0):
                    raise SensorError(f"field '{f.name}': must be a positive integer (Hz), "
                                      f"got {v!r}")
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise SensorError(f"field '{f.name}': must be a finite number, got {v!r}")
            if v < 0 and f.name not in ("mag_inclination_deg", "mag_declination_deg",
                                        "temperature_c"):
                raise SensorError(f"field '{f.name}': must be >= 0, got {v!r}")
        for name in ("gyro_range_dps", "accel_range_g", "mag_field_gauss",
                     "vibration_omega_ref"):
            if getattr(self, name) <= 0:
                raise SensorError(f"field '{name}': must be > 0")
        if not -90.0 <= self.mag_inclination_deg <= 90.0:
            raise SensorError("field 'mag_inclination_deg': must be within [-90, 90] deg")
        for name in ("mag_rate_hz", "baro_rate_hz"):
            if self.imu_rate_hz % getattr(self, name):
                raise SensorError(f"field '{name}': must divide imu_rate_hz "
                                  f"({self.imu_rate_hz} Hz)")
        if max(self.gyro_scale, self.accel_scale, self.gyro_misalignment,
               self.accel_misalignment) > 0.2:
            raise SensorError("scale and misalignment errors must be <= 0.2 (fractions)")

    @property
    def mag_world(self) -> Vec3:
        """The home field in NED, gauss."""
        inc = math.radians(self.mag_inclination_deg)
        dec = math.radians(self.mag_declination_deg)
        h = self.mag_field_gauss * math.cos(inc)
        return (h * math.cos(dec), h * math.sin(dec), self.mag_field_gauss * math.sin(inc))


def load_sensor_spec(path: str | Path) -> SensorSpec:
    """The ``[sensors]`` table of a vehicle TOML file (defaults for what it leaves out; the
    defaults alone when there is no table).

    Raises:
        SensorError: unreadable file, unknown field or invalid value (names file and field).
    """
    p = Path(path)
    data = read_toml(p, SensorError, "vehicle file")
    table = data.get("sensors", {})
    return sensor_spec_from_dict(table, source=str(p))


def sensor_spec_from_dict(table: Any, *, source: str = "<dict>") -> SensorSpec:
    """A validated `SensorSpec` from a parsed ``[sensors]`` table.

    Raises:
        SensorError: naming ``source`` and the unknown or invalid field.
    """
    if not isinstance(table, dict):
        raise SensorError(f"{source}: [sensors] must be a table")
    known = {f.name for f in fields(SensorSpec)}
    unknown = sorted(set(table) - known)
    if unknown:
        raise SensorError(f"{source}: [sensors]: unknown field(s) {', '.join(unknown)} "
                          f"(known: {', '.join(sorted(known))})")
    kwargs = dict(table)
    if "mag_hard_iron_gauss" in kwargs:
        v = kwargs["mag_hard_iron_gauss"]
        kwargs["mag_hard_iron_gauss"] = tuple(v) if isinstance(v, list) else v
    try:
        return SensorSpec(**kwargs)
    except SensorError as exc:
        raise SensorError(f"{source}: [sensors]: {exc}") from None


class SensorSample(NamedTuple):
    """One HIL_SENSOR's worth of readings (SI: m/s^2, rad/s, gauss, Pa, m, deg C)."""

    time_us: int
    accel: Vec3
    gyro: Vec3
    mag: Vec3
    abs_pressure_pa: float
    pressure_alt_m: float
    temperature_c: float
    fields_updated: int


#: ``SensorSample(*fields)`` without the generated ``__new__``'s argument handling
_new_sample = tuple.__new__


def isa_pressure(altitude_m: float) -> float:
    """ISA pressure (Pa) at a geopotential altitude AMSL (m), troposphere."""
    return ISA_P0 * (1.0 - ISA_LAPSE * altitude_m / ISA_T0) ** ISA_EXP


def isa_altitude(pressure_pa: float) -> float:
    """Inverse of `isa_pressure`: altitude AMSL (m) of a pressure (Pa > 0)."""
    return ISA_T0 / ISA_LAPSE * (1.0 - (pressure_pa / ISA_P0) ** (1.0 / ISA_EXP))


#: 1.5 * 2**52: ``(x + _ROUND) - _ROUND`` is ``x`` rounded to the nearest integer, ties to
#: even, for ``|x| < 2**51`` (IEEE double addition rounds to nearest even): the same value as
#: ``float(round(x))``, without the call (the quantizers' ``|x|`` is at most about 2**15)
_ROUND = 6755399441055744.0


def _rot_inv(q: Quat, v: Vec3) -> Vec3:
    """``R(q)^T v``: a world (NED) vector in body axes."""
    w, x, y, z = q
    vx, vy, vz = v
    return (
        (1 - 2 * (y * y + z * z)) * vx + 2 * (x * y + w * z) * vy + 2 * (x * z - w * y) * vz,
        2 * (x * y - w * z) * vx + (1 - 2 * (x * x + z * z)) * vy + 2 * (y * z + w * x) * vz,
        2 * (x * z + w * y) * vx + 2 * (y * z - w * x) * vy + (1 - 2 * (x * x + y * y)) * vz,
    )


def _error_matrix(rng: np.random.Generator, scale: float, mis: float) -> np.ndarray:
    """``(I + diag(s)) (I + M)``: scale factor and axis misalignment, drawn uniformly."""
    s = rng.uniform(-scale, scale, 3)
    m = rng.uniform(-mis, mis, (3, 3))
    np.fill_diagonal(m, 0.0)
    return np.diag(1.0 + s) @ (np.eye(3) + m)


class SensorModel:
    """The sensors of one vehicle, bound to a generator; `sample` after every physics step.

    Args:
        spec: the sensor description.
        vehicle: the vehicle (rotor count for the vibration model).
        physics_rate_hz: the simulator's physics rate; ``spec.imu_rate_hz`` must divide it.
        rng: the generator every random number comes from.
        home_alt_m: altitude AMSL of the NED origin, m.

    Raises:
        SensorError: the IMU rate does not divide the physics rate.
    """

    BLOCK = 2048  # samples of noise drawn at once

    def __init__(self, spec: SensorSpec, vehicle: Vehicle, physics_rate_hz: int,
                 rng: np.random.Generator, home_alt_m: float = 488.0) -> None:
        if physics_rate_hz % spec.imu_rate_hz:
            raise SensorError(f"[sensors] imu_rate_hz {spec.imu_rate_hz} must divide the "
                              f"physics rate ({physics_rate_hz} Hz)")
        self.spec = spec
        self.rng = rng
        self.home_alt_m = home_alt_m
        self._every = physics_rate_hz // spec.imu_rate_hz
        self._mag_every = spec.imu_rate_hz // spec.mag_rate_hz
        self._baro_every = spec.imu_rate_hz // spec.baro_rate_hz
        self._phys_dt = 1.0 / physics_rate_hz
        dt = 1.0 / spec.imu_rate_hz
        self._dt = dt
        d2r = math.pi / 180.0
        g = GRAVITY
        # the draw order is part of the seed's meaning: turn-on errors first, then the noise
        gb = rng.uniform(-1, 1, 3) * spec.gyro_bias_dps * d2r
        ab = rng.uniform(-1, 1, 3) * spec.accel_bias_mg * 1e-3 * g
        self.gyro_bias: Vec3 = (float(gb[0]), float(gb[1]), float(gb[2]))
        self.accel_bias: Vec3 = (float(ab[0]), float(ab[1]), float(ab[2]))
        self.gyro_matrix = _error_matrix(rng, spec.gyro_scale, spec.gyro_misalignment)
        self.accel_matrix = _error_matrix(rng, spec.accel_scale, spec.accel_misalignment)
        self._gm = tuple(tuple(float(c) for c in row) for row in self.gyro_matrix)
        self._am = tuple(tuple(float(c) for c in row) for row in self.accel_matrix)
        self._phase = [float(p) for p in rng.uniform(0, 2 * math.pi, vehicle.rotor_count)]
        axes = rng.normal(size=(vehicle.rotor_count, 2, 3))
        axes /= np.linalg.norm(axes, axis=2, keepdims=True)
        self._vib_axes = [(tuple(float(c) for c in a[0]), tuple(float(c) for c in a[1]))
                          for a in axes]
        self._gb = list(self.gyro_bias)
        self._ab = list(self.accel_bias)
        self._baro_drift = 0.0
        # per-sample scales of the standard normals
        self._sg = spec.gyro_noise_dps_rthz * d2r * math.sqrt(spec.imu_rate_hz / 2.0)
        self._sa = spec.accel_noise_ug_rthz * 1e-6 * g * math.sqrt(spec.imu_rate_hz / 2.0)
        self._sgw = spec.gyro_bias_rw_dps_rts * d2r * math.sqrt(dt)
        self._saw = spec.accel_bias_rw_mg_rts * 1e-3 * g * math.sqrt(dt)
        self._g_range = spec.gyro_range_dps * d2r
        self._a_range = spec.accel_range_g * g
        self._g_lsb = spec.gyro_lsb_dps * d2r
        self._a_lsb = spec.accel_lsb_mg * 1e-3 * g
        self._mag_world = spec.mag_world
        self._inv_phys_dt = 1.0 / self._phys_dt
        self._temperature = spec.temperature_c
        # the per-sample constants in one tuple (one unpack in `sample`)
        self._k = (self._gm, self._am, self._g_range, self._a_range, self._g_lsb, self._a_lsb)
        self._noise: list[list[float]] = []
        self._next: list[list[float]] | None = None  # the next block, drawn by `prefetch`
        self._i = self.BLOCK
        self._count = 0  # physics steps seen
        self._n = 0  # IMU samples made
        self._v_prev: Vec3 | None = None
        self._vibrating = bool(spec.vibration_accel or spec.vibration_gyro)
        self._mag: Vec3 = (0.0, 0.0, 0.0)
        self._baro: tuple[float, float] = (isa_pressure(home_alt_m), home_alt_m)
        self.last: SensorSample | None = None

    def _draw_block(self) -> list[list[float]]:
        """The next `BLOCK` samples' additive terms, one row each: the gyro and accel biases in
        effect at the sample (``gb0..2, ab0..2``), their white noise (``sg n0..2, sa n3..5``),
        the magnetometer's (``s_m n12..14``) and the barometer's two normals (``n15, n16``).

        The same numbers as drawing 17 normals per sample and walking the biases one sample
        at a time: numpy's elementwise products are the same IEEE products, and
        ``add.accumulate`` adds in sequence (``b_k = b_(k-1) + s_w n_(k-1)``), so every value
        is bit-identical; it only moves that arithmetic out of the per-sample path."""
        n = self.rng.standard_normal((self.BLOCK, 17))
        B = self.BLOCK
        out = np.empty((B, 17))
        walk = np.empty((B + 1, 6))
        walk[0, :3] = self._gb
        walk[0, 3:] = self._ab
        walk[1:, :3] = self._sgw * n[:, 6:9]
        walk[1:, 3:] = self._saw * n[:, 9:12]
        np.add.accumulate(walk, axis=0, out=walk)
        out[:, 0:3] = walk[:B, :3]
        out[:, 3:6] = walk[:B, 3:]
        out[:, 6:9] = self._sg * n[:, 0:3]
        out[:, 9:12] = self._sa * n[:, 3:6]
        out[:, 12:15] = self.spec.mag_noise_gauss * n[:, 12:15]
        out[:, 15:17] = n[:, 15:17]
        self._gb = [float(c) for c in walk[B, :3]]  # the biases after the block
        self._ab = [float(c) for c in walk[B, 3:]]
        rows: list[list[float]] = out.tolist()
        return rows

    @property
    def biases_now(self) -> tuple[Vec3, Vec3]:
        """The gyro (rad/s) and accel (m/s^2) biases the next sample gets (turn-on plus the
        random walk so far)."""
        if self._i < self.BLOCK:
            r = self._noise[self._i]
        elif self._next is not None:  # the block used up, the next one drawn
            r = self._next[0]
        else:  # no block drawn yet, or the last one used up
            r = [*self._gb, *self._ab]
        return (r[0], r[1], r[2]), (r[3], r[4], r[5])

    def prefetch(self, within: int = 64) -> None:
        """Draw the next block of noise now if the current one ends within ``within`` samples
        (the simulator calls this after a period's datagram has gone out, while the flight
        controller works: a block costs milliseconds, which would otherwise land inside one
        period). The same numbers in the same order as drawing it when needed."""
        if self._next is None and self.BLOCK - self._i <= within:
            self._next = self._draw_block()

    def reset_velocity(self, velocity: Vec3) -> None:
        """Start the acceleration estimate from this velocity (m/s NED)."""
        self._v_prev = velocity

    def sample(self, time_us: int, q: Quat, w_body: Vec3, velocity: Vec3, position: Vec3,
               rotor_speed: tuple[float, ...]) -> SensorSample | None:
        """Readings after one physics step ending at ``time_us`` (the true state then).

        Returns a sample every ``physics_rate / imu_rate`` calls (the first call included),
        else None. The acceleration is the velocity change over the last physics step.
        """
        vp = self._v_prev
        self._v_prev = velocity
        k = self._count
        self._count = k + 1
        if k % self._every:
            return None
        # f = R^T (a - g): _rot_inv inlined, the same expressions
        qw, qx, qy, qz = q
        if vp is None:
            vx = vy = 0.0
            vz = -GRAVITY
        else:
            inv = self._inv_phys_dt
            vx = (velocity[0] - vp[0]) * inv
            vy = (velocity[1] - vp[1]) * inv
            vz = (velocity[2] - vp[2]) * inv - GRAVITY
        f0 = ((1 - 2 * (qy * qy + qz * qz)) * vx + 2 * (qx * qy + qw * qz) * vy
              + 2 * (qx * qz - qw * qy) * vz)
        f1 = (2 * (qx * qy - qw * qz) * vx + (1 - 2 * (qx * qx + qz * qz)) * vy
              + 2 * (qy * qz + qw * qx) * vz)
        f2 = (2 * (qx * qz + qw * qy) * vx + 2 * (qy * qz - qw * qx) * vy
              + (1 - 2 * (qx * qx + qy * qy)) * vz)
        i = self._i
        if i >= self.BLOCK:
            nxt, self._next = self._next, None
            self._noise = nxt if nxt is not None else self._draw_block()
            i = 0
        n = self._noise[i]
        self._i = i + 1
        if self._vibrating:
            (f0, f1, f2), (w0, w1, w2) = self._vibrate((f0, f1, f2), w_body, rotor_speed)
        else:
            w0, w1, w2 = w_body
        ((m00, m01, m02), (m10, m11, m12), (m20, m21, m22)), \
            ((c00, c01, c02), (c10, c11, c12), (c20, c21, c22)), gr, ar, glsb, alsb = self._k
        # scale and misalignment, bias, noise (bias and noise from the block, _draw_block)
        g0 = m00 * w0 + m01 * w1 + m02 * w2 + n[0] + n[6]
        g1 = m10 * w0 + m11 * w1 + m12 * w2 + n[1] + n[7]
        g2 = m20 * w0 + m21 * w1 + m22 * w2 + n[2] + n[8]
        a0 = c00 * f0 + c01 * f1 + c02 * f2 + n[3] + n[9]
        a1 = c10 * f0 + c11 * f1 + c12 * f2 + n[4] + n[10]
        a2 = c20 * f0 + c21 * f1 + c22 * f2 + n[5] + n[11]
        # saturation at +-range, then the LSB
        g0 = gr if g0 > gr else -gr if g0 < -gr else g0
        g1 = gr if g1 > gr else -gr if g1 < -gr else g1
        g2 = gr if g2 > gr else -gr if g2 < -gr else g2
        a0 = ar if a0 > ar else -ar if a0 < -ar else a0
        a1 = ar if a1 > ar else -ar if a1 < -ar else a1
        a2 = ar if a2 > ar else -ar if a2 < -ar else a2
        if glsb > 0.0:  # round half to even, as round(); see _ROUND
            g0 = ((g0 / glsb + _ROUND) - _ROUND) * glsb
            g1 = ((g1 / glsb + _ROUND) - _ROUND) * glsb
            g2 = ((g2 / glsb + _ROUND) - _ROUND) * glsb
        if alsb > 0.0:
            a0 = ((a0 / alsb + _ROUND) - _ROUND) * alsb
            a1 = ((a1 / alsb + _ROUND) - _ROUND) * alsb
            a2 = ((a2 / alsb + _ROUND) - _ROUND) * alsb
        fields_updated = FIELDS_ACCEL | FIELDS_GYRO
        m = self._n
        self._n = m + 1
        if m % self._mag_every == 0:
            mb = _rot_inv(q, self._mag_world)
            hi = self.spec.mag_hard_iron_gauss
            self._mag = (mb[0] + hi[0] + n[12], mb[1] + hi[1] + n[13], mb[2] + hi[2] + n[14])
            fields_updated |= FIELDS_MAG
        if m % self._baro_every == 0:
            spec = self.spec
            dt_b = self._baro_every * self._dt
            self._baro_drift += spec.baro_drift_pa_rts * math.sqrt(dt_b) * n[15]
            alt = self.home_alt_m - position[2]
            p = isa_pressure(alt) + self._baro_drift + spec.baro_noise_pa * n[16]
            self._baro = (p, isa_altitude(p))
            fields_updated |= FIELDS_BARO
        baro = self._baro
        s_ = _new_sample(SensorSample, (time_us, (a0, a1, a2), (g0, g1, g2), self._mag, baro[0],
                                        baro[1], self._temperature, fields_updated))
        self.last = s_
        return s_

    def _vibrate(self, f: Vec3, w: Vec3, rotor_speed: tuple[float, ...]) -> tuple[Vec3, Vec3]:
        """Add each rotor's vibration at its rotation angle (phase advanced by omega * dt)."""
        spec = self.spec
        dt = self._dt
        fx, fy, fz = f
        wx, wy, wz = w
        ref2 = 1.0 / (spec.vibration_omega_ref * spec.vibration_omega_ref)
        for i, om in enumerate(rotor_speed):
            ph = (self._phase[i] + om * dt) % (2.0 * math.pi)
            self._phase[i] = ph
            s = math.sin(ph) * om * om * ref2
            ax, gx = self._vib_axes[i]
            ka, kg = spec.vibration_accel * s, spec.vibration_gyro * s
            fx += ka * ax[0]
            fy += ka * ax[1]
            fz += ka * ax[2]
            wx += kg * gx[0]
            wy += kg * gx[1]
            wz += kg * gx[2]
        return (fx, fy, fz), (wx, wy, wz)


def sensor_model_for(vehicle_path: str | Path | None, vehicle: Vehicle, physics_rate_hz: int,
                     seed: int) -> SensorModel:
    """A `SensorModel` from a vehicle file's ``[sensors]`` (None: the default vehicle's file,
    sitl/vehicles/iris.toml; the SensorSpec defaults for what the table leaves out), on
    ``numpy.random.default_rng([seed, 15])`` (its own stream, apart from disturbances).

    Raises:
        SensorError: invalid table or rates.
    """
    from sitl.vehicle import VEHICLES_DIR

    path = VEHICLES_DIR / "iris.toml" if vehicle_path is None else _vehicle_file(vehicle_path)
    spec = load_sensor_spec(path)
    return SensorModel(spec, vehicle, physics_rate_hz, np.random.default_rng([seed, 15]))


def _vehicle_file(path: str | Path) -> Path:
    from sitl.vehicle import VEHICLES_DIR

    p = Path(path)
    if not p.exists() and p.suffix == "" and (VEHICLES_DIR / f"{p.name}.toml").exists():
        p = VEHICLES_DIR / f"{p.name}.toml"
    return p


# ---------------------------------------------------------------------------------------------
# HIL_SENSOR on the wire


class SensorEncoder:
    """Packs the sensor path's telemetry: the previous period's ground truth (when due), one
    HIL_SENSOR per IMU sample of the period, then SYSTEM_TIME (``time_boot_ms`` = t_k: the
    period's clock tick, which the flight controller answers with HIL_ACTUATOR_CONTROLS); the
    HEARTBEAT when due.

    The ground truth (HIL_STATE_QUATERNION, for the flight controller's log only: it never steers
    on it) is packed by `after_send`, after the period's datagram has gone out, while the flight
    controller works on it, and rides at the head of the next period's datagram: its packing is
    off the lockstep's critical path. It carries its own ``time_usec``; the last period's truth of
    a run is not sent.

    Args:
        codec: the simulator's codec.
        epoch_us: added to the simulation time in SYSTEM_TIME's ``time_unix_usec``.
    """

    def __init__(self, codec: Any, epoch_us: int = 0) -> None:
        from protocol.mavlink import FastPacker, mavlink

        self._hs = FastPacker(codec, mavlink.MAVLink_hil_sensor_message).pack
        self._st = FastPacker(codec, mavlink.MAVLink_system_time_message).pack
        self.epoch_us = epoch_us
        self._late: bytes | None = None  # the last period's truth, packed after its send
        self._late_us = -1  # its time, us

    def hil_sensor(self, s: SensorSample, sensor_id: int = 0) -> bytes:
        """HIL_SENSOR in PX4's units: m/s^2, rad/s, gauss, hPa, m, deg C."""
        a, g, m = s.accel, s.gyro, s.mag
        # wire order: time_usec, xacc..zacc, xgyro..zgyro, xmag..zmag, abs_pressure,
        # diff_pressure, pressure_alt, temperature, fields_updated, id
        return self._hs(
            s.time_us, a[0], a[1], a[2], g[0], g[1], g[2], m[0], m[1], m[2],
            s.abs_pressure_pa * 0.01, 0.0, s.pressure_alt_m, s.temperature_c,
            s.fields_updated, sensor_id,
        )

    def tick(self, time_us: int) -> bytes:
        """SYSTEM_TIME for the period ``t_k`` (us)."""
        return self._st(self.epoch_us + time_us, (time_us // 1000) & 0xFFFFFFFF)

    def encode(self, core: Any, encoder: Any,
               heartbeat: bool = True) -> tuple[list[bytes], list[bytes]]:
        """The period's packets as (bundle, others): the bundle (the truth `after_send` packed
        last, if not sent yet; HIL_SENSOR for each sample of ``core.sensor_samples``; then the
        SYSTEM_TIME tick) goes out as one datagram, the others (the HEARTBEAT when due) one per
        datagram. ``encoder`` is the simulator's TelemetryEncoder, ``core`` its SimulatorCore."""
        hil = self.hil_sensor
        late = self._late
        if late is not None:  # before the samples: the FC logs it, never steers on it
            self._late = None
            bundle = [late]
            bundle += [hil(s) for s in core.sensor_samples]
        else:
            bundle = [hil(s) for s in core.sensor_samples]
        # the telemetry itself (its truth) is computed in after_send, off the critical path
        bundle.append(self.tick(core.time_us))
        others = []
        if heartbeat and core.heartbeat_due():
            others.append(encoder.heartbeat())
        return bundle, others

    def after_send(self, core: Any, encoder: Any) -> None:
        """After the period's datagram has gone out: pack its ground truth (when due, once per
        period, a resend included) for the head of the next datagram, and draw the sensor
        model's next block of noise when the current one is nearly used
        (`SensorModel.prefetch`)."""
        tel = core.telemetry()
        if tel.truth is not None and tel.time_us != self._late_us:
            self._late = encoder.truth(tel.truth, tel.time_us)
            self._late_us = tel.time_us
        sensors = getattr(core, "sensors", None)
        if sensors is not None:  # the next block of noise, before it is needed
            sensors.prefetch()
