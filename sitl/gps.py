"""A small GNSS receiver model and the home position, for PX4's HIL_GPS (docs/PX4_SITL.md).

What the receiver reports (`GpsModel.fix`), at ``rate_hz`` of simulation time, describing the
true state ``latency_ms`` earlier:

- position: truth + white noise (``pos_noise_*``) + a first-order Gauss-Markov error
  (``pos_bias_*`` standard deviation, correlation time ``bias_tau_s``), the slowly wandering
  offset real receivers show; NED metres turned into lat/lon/alt about the home position with
  PX4's own projection (azimuthal equidistant, earth radius 6,371,000 m, as
  ``MapProjection::reproject`` in PX4 v1.16.1's lib/geo), altitude AMSL = home alt - down;
- velocity: truth + white noise (``vel_noise_*``), NED; ground speed and course over ground
  from it (course 65535 = unknown while the ground speed is below 0.2 m/s, as receivers do);
- eph/epv: the model's own 1-sigma position error, so the estimator weighs it honestly;
- fix type 3 (3-D) and a constant number of satellites.

Every random number comes from one ``numpy.random.Generator``; a run is reproducible by seed.
The home position and the receiver are optional tables of the vehicle file::

    [home]                 # default: PX4's SITL home (Zurich), 47.397742 N 8.545594 E, 488 m
    lat_deg = 47.397742
    lon_deg = 8.545594
    alt_m = 488.0
    [gps]                  # every field optional (defaults below)
    rate_hz = 10
    latency_ms = 10.0
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from protocol.tomlfile import read_toml

Vec3 = tuple[float, float, float]

#: PX4's earth radius for local projections (lib/geo/geo.h CONSTANTS_RADIUS_OF_EARTH), m.
PX4_EARTH_RADIUS_M = 6_371_000.0


class GpsError(ValueError):
    """An invalid ``[home]`` or ``[gps]`` table (the message names the file and field)."""


@dataclass(frozen=True)
class Home:
    """The NED origin: latitude and longitude (deg, WGS-84), altitude AMSL (m)."""

    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_m: float = 488.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise GpsError(f"field '{f.name}': must be a finite number, got {v!r}")
        if not -90.0 < self.lat_deg < 90.0:
            raise GpsError(f"field 'lat_deg': must be within (-90, 90) deg, got {self.lat_deg}")
        if not -180.0 <= self.lon_deg <= 180.0:
            raise GpsError(f"field 'lon_deg': must be within [-180, 180] deg, got {self.lon_deg}")


@dataclass(frozen=True)
class GpsSpec:
    """The receiver (``[gps]`` of the vehicle file). SI unless the name says otherwise.

    Attributes:
        rate_hz: fixes per simulated second.
        latency_ms: age of the state a fix describes when it is sent, ms (PX4's
            ``EKF2_GPS_DELAY`` is set to it, docs/PX4_SITL.md).
        pos_noise_h_m, pos_noise_v_m: white position noise per fix, m (1 sigma per axis).
        pos_bias_h_m, pos_bias_v_m: Gauss-Markov position error, m (1 sigma, steady state).
        bias_tau_s: its correlation time, s.
        vel_noise_h_m_s, vel_noise_v_m_s: white velocity noise, m/s (1 sigma per axis).
        satellites: satellites reported as used.
        fix_type: GPS_FIX_TYPE reported (3 = 3-D fix).
    """

    rate_hz: int = 10
    latency_ms: float = 10.0
    pos_noise_h_m: float = 0.05
    pos_noise_v_m: float = 0.1
    pos_bias_h_m: float = 0.3
    pos_bias_v_m: float = 0.5
    bias_tau_s: float = 60.0
    vel_noise_h_m_s: float = 0.03
    vel_noise_v_m_s: float = 0.05
    satellites: int = 12
    fix_type: int = 3

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("rate_hz", "satellites", "fix_type"):
                if not (isinstance(v, int) and not isinstance(v, bool) and v >= 0):
                    raise GpsError(f"field '{f.name}': must be an integer >= 0, got {v!r}")
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v < 0:
                raise GpsError(f"field '{f.name}': must be a finite number >= 0, got {v!r}")
        if self.rate_hz <= 0:
            raise GpsError("field 'rate_hz': must be > 0")
        if self.bias_tau_s <= 0:
            raise GpsError("field 'bias_tau_s': must be > 0")
        if self.satellites > 255 or self.fix_type > 8:
            raise GpsError("fields 'satellites' <= 255 and 'fix_type' <= 8 (GPS_FIX_TYPE)")

    @property
    def eph_m(self) -> float:
        """Reported horizontal accuracy: the model's 1-sigma position error, m."""
        return math.hypot(self.pos_noise_h_m, self.pos_bias_h_m)

    @property
    def epv_m(self) -> float:
        """Reported vertical accuracy, m."""
        return math.hypot(self.pos_noise_v_m, self.pos_bias_v_m)


def _table_from(path: str | Path, name: str) -> dict[str, Any]:
    p = Path(path)
    data = read_toml(p, GpsError, "vehicle file")
    table = data.get(name, {})
    if not isinstance(table, dict):
        raise GpsError(f"{p}: [{name}] must be a table")
    return table


def _build(cls: Any, table: dict[str, Any], source: str, name: str) -> Any:
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(table) - known)
    if unknown:
        raise GpsError(f"{source}: [{name}]: unknown field(s) {', '.join(unknown)} "
                       f"(known: {', '.join(sorted(known))})")
    try:
        return cls(**table)
    except GpsError as exc:
        raise GpsError(f"{source}: [{name}]: {exc}") from None


def home_from_dict(table: dict[str, Any], *, source: str = "<dict>") -> Home:
    """A validated `Home` from a parsed ``[home]`` table (defaults for what it leaves out)."""
    return _build(Home, table, source, "home")  # type: ignore[no-any-return]


def gps_spec_from_dict(table: dict[str, Any], *, source: str = "<dict>") -> GpsSpec:
    """A validated `GpsSpec` from a parsed ``[gps]`` table."""
    return _build(GpsSpec, table, source, "gps")  # type: ignore[no-any-return]


def load_home(path: str | Path) -> Home:
    """The ``[home]`` table of a vehicle file (PX4's SITL home without one).

    Raises:
        GpsError: unreadable file, unknown field or invalid value.
    """
    return home_from_dict(_table_from(path, "home"), source=str(path))


def load_gps_spec(path: str | Path) -> GpsSpec:
    """The ``[gps]`` table of a vehicle file (defaults without one).

    Raises:
        GpsError: unreadable file, unknown field or invalid value.
    """
    return gps_spec_from_dict(_table_from(path, "gps"), source=str(path))


def ned_to_geodetic(home: Home, north: float, east: float) -> tuple[float, float]:
    """Latitude and longitude (deg) of a point ``north``/``east`` metres from home, by PX4's
    azimuthal equidistant projection (the inverse of what its estimator uses)."""
    lat0 = math.radians(home.lat_deg)
    lon0 = math.radians(home.lon_deg)
    x = north / PX4_EARTH_RADIUS_M
    y = east / PX4_EARTH_RADIUS_M
    c = math.hypot(x, y)
    if c == 0.0:
        return home.lat_deg, home.lon_deg
    s, co = math.sin(c), math.cos(c)
    sl, cl = math.sin(lat0), math.cos(lat0)
    lat = math.asin(co * sl + x * s * cl / c)
    lon = lon0 + math.atan2(y * s, c * cl * co - x * sl * s)
    return math.degrees(lat), math.degrees(lon)


class GpsFix(NamedTuple):
    """One HIL_GPS's worth, in its wire units (degE7, mm, cm, cm/s, cdeg)."""

    time_us: int  # simulation time the fix is sent
    lat_e7: int
    lon_e7: int
    alt_mm: int
    eph_cm: int
    epv_cm: int
    vel_cm_s: int
    vn_cm_s: int
    ve_cm_s: int
    vd_cm_s: int
    cog_cdeg: int
    fix_type: int
    satellites: int


def _clamp(x: float, lo: int, hi: int) -> int:
    return lo if x <= lo else hi if x >= hi else int(round(x))


class GpsModel:
    """The receiver, bound to a generator. Feed it the true state every period (`observe`);
    `fix` returns a fix when one is due, describing the state ``latency_ms`` earlier.

    Args:
        spec: the receiver.
        home: the NED origin.
        rng: the generator every random number comes from.
    """

    def __init__(self, spec: GpsSpec, home: Home, rng: np.random.Generator) -> None:
        self.spec = spec
        self.home = home
        self.rng = rng
        self._interval_us = 1_000_000 // spec.rate_hz
        self._latency_us = int(round(spec.latency_ms * 1000.0))
        self._history: deque[tuple[int, Vec3, Vec3]] = deque()
        self._next_us = 0
        # the Gauss-Markov error starts in its steady state
        self._bias = [float(b) for b in rng.standard_normal(3)]
        self._bias = [self._bias[0] * spec.pos_bias_h_m, self._bias[1] * spec.pos_bias_h_m,
                      self._bias[2] * spec.pos_bias_v_m]
        self.fixes = 0

    def observe(self, time_us: int, position: Vec3, velocity: Vec3) -> None:
        """The true state at ``time_us`` (m, m/s NED)."""
        h = self._history
        h.append((time_us, position, velocity))
        keep = time_us - self._latency_us
        while len(h) > 1 and h[1][0] <= keep:
            h.popleft()

    def fix(self, time_us: int) -> GpsFix | None:
        """The fix due at ``time_us`` (None when none is due or no state is old enough)."""
        if time_us < self._next_us or not self._history:
            return None
        self._next_us = time_us - time_us % self._interval_us + self._interval_us
        want = time_us - self._latency_us
        t_s, pos, vel = self._history[0]
        for item in self._history:
            if item[0] <= want:
                t_s, pos, vel = item
            else:
                break
        spec = self.spec
        n = self.rng.standard_normal(9)
        dt = self._interval_us * 1e-6
        a = math.exp(-dt / spec.bias_tau_s)
        k = math.sqrt(1.0 - a * a)
        b = self._bias
        b[0] = a * b[0] + k * spec.pos_bias_h_m * n[0]
        b[1] = a * b[1] + k * spec.pos_bias_h_m * n[1]
        b[2] = a * b[2] + k * spec.pos_bias_v_m * n[2]
        north = pos[0] + b[0] + spec.pos_noise_h_m * n[3]
        east = pos[1] + b[1] + spec.pos_noise_h_m * n[4]
        down = pos[2] + b[2] + spec.pos_noise_v_m * n[5]
        vn = vel[0] + spec.vel_noise_h_m_s * n[6]
        ve = vel[1] + spec.vel_noise_h_m_s * n[7]
        vd = vel[2] + spec.vel_noise_v_m_s * n[8]
        lat, lon = ned_to_geodetic(self.home, north, east)
        ground = math.hypot(vn, ve)
        cog = 65535
        if ground >= 0.2:
            cog = int(round(math.degrees(math.atan2(ve, vn)) % 360.0 * 100.0)) % 36000
        self.fixes += 1
        return GpsFix(
            time_us,
            _clamp(lat * 1e7, -900_000_000, 900_000_000),
            _clamp(lon * 1e7, -1_800_000_000, 1_800_000_000),
            _clamp((self.home.alt_m - down) * 1000.0, -(2**31), 2**31 - 1),
            _clamp(spec.eph_m * 100.0, 0, 65534),
            _clamp(spec.epv_m * 100.0, 0, 65534),
            _clamp(ground * 100.0, 0, 65534),
            _clamp(vn * 100.0, -32768, 32767),
            _clamp(ve * 100.0, -32768, 32767),
            _clamp(vd * 100.0, -32768, 32767),
            cog,
            spec.fix_type,
            spec.satellites,
        )
