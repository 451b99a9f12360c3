"""The simulator side of PX4's simulator_mavlink (sitl/px4_link.py, docs/PX4_SITL.md), against a
fake PX4 written with pymavlink over a real TCP socket, and the pure helpers (GPS model, PX4
parameters from the vehicle file, PX4's magnetic tables)."""

from __future__ import annotations

import dataclasses
import math
import socket
import threading
import time

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from protocol.mavlink import MavCodec
from sitl.gps import GpsError, GpsModel, GpsSpec, Home, gps_spec_from_dict, ned_to_geodetic
from sitl.process import SimConfig, SimulatorCore
from sitl.px4_link import Px4Encoder, Px4Link, Px4LinkError
from sitl.px4_params import (
    Px4ParamError,
    Px4Rotor,
    hover_command,
    motor_order,
    parse_mag_tables,
    px4_magnetic_field,
    px4_param_env,
    px4_params,
    rotors_from_params,
    thrust_model_factor,
)
from sitl.sensors import GRAVITY, SensorModel, SensorSpec, isa_pressure
from sitl.vehicle import default_vehicle, load_vehicle

RATE = 250


def make_link(*, stand: bool = False, duration_s: float | None = 1.0, motor_map=None,
              lockstep: bool = True, seed: int = 1, timeout_s: float = 2.0) -> Px4Link:
    v = default_vehicle()
    core = SimulatorCore(v, SimConfig(rate_hz=RATE, truth_divider=1, lockstep=lockstep,
                                      stand=stand))
    spec = SensorSpec(imu_rate_hz=RATE, mag_rate_hz=50, baro_rate_hz=50)
    core.attach_sensors(SensorModel(spec, v, 1000, np.random.default_rng([seed, 15])))
    gps = GpsModel(GpsSpec(), Home(), np.random.default_rng([seed, 19]))
    return Px4Link(core, gps, port=0, duration_s=duration_s, motor_map=motor_map,
                   lockstep=lockstep, lockstep_timeout_s=timeout_s,
                   connect_timeout_s=10.0).open()


class FakePx4:
    """PX4's side as its SimulatorMavlink does it: TCP client, answers each HIL_SENSOR (id 0)
    with one HIL_ACTUATOR_CONTROLS stamped with that sensor time (its lockstep clock)."""

    def __init__(self, port: int) -> None:
        self.conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=1,
                                               source_component=1)
        self.msgs: list = []

    def recv(self, timeout: float = 2.0):
        m = self.conn.recv_match(blocking=True, timeout=timeout)
        if m is not None and m.get_type() != "BAD_DATA":
            self.msgs.append(m)
        return m

    def answer(self, time_usec: int, controls=(0.0, 0.0, 0.0, 0.0), mode: int = 1) -> None:
        self.conn.mav.hil_actuator_controls_send(time_usec, list(controls) + [0.0] * 12,
                                                 mode, 1)

    def close(self) -> None:
        self.conn.close()


def run_in_thread(link: Px4Link) -> threading.Thread:
    th = threading.Thread(target=link.run, daemon=True)
    th.start()
    return th


def fly(link: Px4Link, controls=(0.0, 0.0, 0.0, 0.0), mode: int = 1, wall_s: float = 20.0,
        on_sensor=None) -> FakePx4:
    th = run_in_thread(link)
    px4 = FakePx4(link.local_address[1])
    deadline = time.monotonic() + wall_s
    try:
        while th.is_alive() and time.monotonic() < deadline:
            m = px4.recv(0.2)
            if m is not None and m.get_type() == "HIL_SENSOR":
                c, md = (controls, mode) if on_sensor is None else on_sensor(m)
                px4.answer(m.time_usec, c, md)
        th.join(5)
        while px4.recv(0.3) is not None:  # what the run sent before it ended
            pass
    finally:
        link.request_stop("test over")
        th.join(5)
        px4.close()
        link.close()
    return px4


# ----------------------------------------------------------------------------- wire, units


def test_frames_are_byte_exact_with_pymavlink() -> None:
    codec = MavCodec(1, 51)
    enc = Px4Encoder(codec)
    ref = mavlink.MAVLink(None, srcSystem=1, srcComponent=51)
    gps = GpsModel(GpsSpec(), Home(), np.random.default_rng(3))
    gps.observe(0, (1.0, -2.0, -3.0), (0.5, 0.2, -0.1))
    fix = gps.fix(0)
    assert fix is not None
    ref.seq = codec.mav.seq
    got = enc.hil_gps(fix, 1000)
    want = mavlink.MAVLink_hil_gps_message(
        time_usec=1000 + fix.time_us, fix_type=fix.fix_type, lat=fix.lat_e7, lon=fix.lon_e7,
        alt=fix.alt_mm, eph=fix.eph_cm, epv=fix.epv_cm, vel=fix.vel_cm_s, vn=fix.vn_cm_s,
        ve=fix.ve_cm_s, vd=fix.vd_cm_s, cog=fix.cog_cdeg, satellites_visible=fix.satellites,
        id=0, yaw=0).pack(ref)
    assert got == want
    (m,) = MavCodec(9, 9).decode(got)
    assert m.get_type() == "HIL_GPS" and m.fix_type == 3 and m.satellites_visible == 12


def test_hil_sensor_units_at_rest() -> None:
    """What PX4's update_sensors reads: m/s^2 (specific force, -g on z at rest), rad/s, gauss,
    hPa (x100 to Pa there), deg C; id 0 (the lockstep clock)."""
    link = make_link(duration_s=0.2)
    px4 = fly(link)
    sensors = [m for m in px4.msgs if m.get_type() == "HIL_SENSOR"]
    assert len(sensors) >= 40
    z = np.mean([m.zacc for m in sensors])
    spec = link.core.sensors.spec
    # turn-on bias and scale error of the (raw, default) part bound the reading
    assert abs(z + GRAVITY) < spec.accel_bias_mg * 1e-3 * GRAVITY + 2 * spec.accel_scale * GRAVITY
    assert all(m.id == 0 for m in sensors)
    assert max(abs(m.xgyro) for m in sensors) < math.radians(1.0)
    mag = np.mean([[m.xmag, m.ymag, m.zmag] for m in sensors], axis=0)
    assert abs(np.linalg.norm(mag) - spec.mag_field_gauss) < 0.01
    inc = math.degrees(math.atan2(mag[2], math.hypot(mag[0], mag[1])))
    assert abs(inc - spec.mag_inclination_deg) < 1.0
    p = np.mean([m.abs_pressure for m in sensors])
    assert abs(p * 100.0 - isa_pressure(488.0)) < 10.0
    assert any(m.fields_updated & 0b1101000000000 == 0b1101000000000 for m in sensors)
    assert all(m.fields_updated & 0b111111 == 0b111111 for m in sensors)


def test_hil_gps_fields_and_rate() -> None:
    link = make_link(duration_s=1.0)
    px4 = fly(link)
    fixes = [m for m in px4.msgs if m.get_type() == "HIL_GPS"]
    assert len(fixes) == 10  # 10 Hz over 1 s
    home = Home()
    for m in fixes:
        assert m.fix_type == 3 and m.satellites_visible == 12
        assert abs(m.lat / 1e7 - home.lat_deg) < 2e-5 and abs(m.lon / 1e7 - home.lon_deg) < 3e-5
        assert abs(m.alt / 1000.0 - home.alt_m) < 3.0
        assert m.eph == round(GpsSpec().eph_m * 100) and m.cog == 65535
    # PX4 copies time_usec into time_utc_usec: a UTC time, advancing with simulation time
    dts = np.diff([m.time_usec for m in fixes[1:]])
    assert set(dts.tolist()) == {100_000}
    assert all(m.time_usec % 100_000 == 0 for m in fixes[1:])


def test_gps_model_latency_and_noise() -> None:
    spec = GpsSpec(latency_ms=20.0, pos_noise_h_m=0.0, pos_bias_h_m=0.0, pos_noise_v_m=0.0,
                   pos_bias_v_m=0.0, vel_noise_h_m_s=0.0, vel_noise_v_m_s=0.0)
    gps = GpsModel(spec, Home(), np.random.default_rng(0))
    # moving north at 1 m/s: the fix at 100 ms shows the position of 80 ms
    for k in range(0, 101, 4):
        t = k * 1000
        gps.observe(t, (t * 1e-6, 0.0, 0.0), (1.0, 0.0, 0.0))
    f = gps.fix(100_000)
    lat, _ = ned_to_geodetic(Home(), 0.08, 0.0)
    assert f is not None and f.lat_e7 == round(lat * 1e7)
    assert f.vn_cm_s == 100 and f.cog_cdeg == 0
    # noise: the Gauss-Markov error has the stated standard deviation over many fixes
    g2 = GpsModel(GpsSpec(), Home(), np.random.default_rng(1))
    norths = []
    for k in range(20000):
        t = k * 100_000
        g2.observe(t, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        fx = g2.fix(t)
        norths.append((fx.lat_e7 / 1e7 - Home().lat_deg) * math.pi / 180 * 6_371_000.0)
    assert 0.2 < np.std(norths) < 0.45


def test_gps_spec_rejects_bad_fields() -> None:
    with pytest.raises(GpsError, match="unknown field"):
        gps_spec_from_dict({"rate": 5}, source="v.toml")
    with pytest.raises(GpsError, match="rate_hz"):
        GpsSpec(rate_hz=0)
    with pytest.raises(GpsError, match="lat_deg"):
        Home(lat_deg=95.0)


def test_ned_to_geodetic_inverts_px4_projection() -> None:
    """PX4's MapProjection::project (azimuthal equidistant, R = 6371 km) of our reprojection
    gives the metres back."""
    home = Home()
    lat0, lon0 = math.radians(home.lat_deg), math.radians(home.lon_deg)
    for n, e in ((120.0, -35.0), (-3.0, 800.0), (0.0, 0.0)):
        lat, lon = (math.radians(x) for x in ned_to_geodetic(home, n, e))
        cos_d = math.sin(lat0) * math.sin(lat) + math.cos(lat0) * math.cos(lat) * math.cos(
            lon - lon0)
        c = math.acos(min(1.0, cos_d))
        k = c / math.sin(c) if c > 0 else 1.0
        x = k * (math.cos(lat0) * math.sin(lat) - math.sin(lat0) * math.cos(lat) * math.cos(
            lon - lon0)) * 6_371_000.0
        y = k * math.cos(lat) * math.sin(lon - lon0) * 6_371_000.0
        assert abs(x - n) < 1e-6 and abs(y - e) < 1e-6


# ----------------------------------------------------------------------------- lockstep


def test_lockstep_waits_for_each_answer() -> None:
    """One HIL_SENSOR per answer: the simulator never sends the next sample before the answer
    for the last one, every sample is one period later, and time never skips."""
    link = make_link(duration_s=0.5)
    th = run_in_thread(link)
    px4 = FakePx4(link.local_address[1])
    times: list[int] = []
    held = False
    try:
        while th.is_alive():
            m = px4.recv(0.5)
            if m is None or m.get_type() != "HIL_SENSOR":
                continue
            times.append(m.time_usec)
            if len(times) == 60 and not held:
                # hold the answer: nothing new may come meanwhile
                held = True
                assert px4.conn.recv_match(type="HIL_SENSOR", blocking=True,
                                           timeout=0.3) is None
            px4.answer(m.time_usec)
        th.join(5)
    finally:
        link.request_stop()
        th.join(5)
        px4.close()
        link.close()
    assert np.all(np.diff(times) == 4000)
    assert times[-1] == 500_000 - 4000 or times[-1] == 500_000
    # after the first answer, every period was answered in step, none timed out
    assert link.stats.lockstep_timeouts == 0
    assert link.stats.actuator_current >= link.stats.periods - 30


def test_lockstep_advances_after_timeout_when_px4_stays_silent() -> None:
    link = make_link(duration_s=0.2, timeout_s=0.05)
    answered = {"n": 0}

    def on_sensor(m):
        answered["n"] += 1
        return (0.0,) * 4, 1

    th = run_in_thread(link)
    px4 = FakePx4(link.local_address[1])
    try:
        # answer the first 5 samples, then go silent
        while th.is_alive():
            m = px4.recv(0.5)
            if m is not None and m.get_type() == "HIL_SENSOR" and answered["n"] < 5:
                on_sensor(m)
                px4.answer(m.time_usec)
        th.join(10)
    finally:
        link.request_stop()
        th.join(5)
        px4.close()
        link.close()
    assert link.core.time_us >= 200_000
    assert link.stats.lockstep_timeouts > 0


def test_armed_flag_and_motor_order() -> None:
    """mode & 128 arms; controls[i] drives our rotor motor_map[i]; disarmed stops the rotors."""
    link = make_link(stand=True, duration_s=0.6, motor_map=(2, 0, 3, 1))
    seen = {}

    def on_sensor(m):
        t = m.time_usec
        if t < 300_000:
            return (0.1, 0.2, 0.3, 0.4), 129  # armed
        if "armed_cmd" not in seen:
            seen["armed_cmd"] = link.core.command
            seen["armed_w"] = link.core.state.rotor_speed
        return (0.9, 0.9, 0.9, 0.9), 1  # disarmed: values ignored

    fly(link, on_sensor=on_sensor)
    assert seen["armed_cmd"] == pytest.approx((0.2, 0.4, 0.1, 0.3))  # float32 on the wire
    v = default_vehicle()
    w = seen["armed_w"]
    for j, u in enumerate(seen["armed_cmd"]):
        assert abs(w[j] - v.rotor_speed_for(u)) < 5.0
    assert link.core.armed is False
    assert max(link.core.state.rotor_speed) < 50.0  # spinning down to a stop


def test_truth_at_the_interval_px4_asks_for() -> None:
    link = make_link(duration_s=0.4)
    th = run_in_thread(link)
    px4 = FakePx4(link.local_address[1])
    try:
        # as SimulatorMavlink::request_hil_state_quaternion: 5000 us
        px4.conn.mav.command_long_send(0, 0, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                       mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, 5000,
                                       0, 0, 0, 0, 0)
        while th.is_alive():
            m = px4.recv(0.5)
            if m is not None and m.get_type() == "HIL_SENSOR":
                px4.answer(m.time_usec)
        th.join(5)
    finally:
        link.request_stop()
        th.join(5)
        px4.close()
        link.close()
    truth = [m for m in px4.msgs if m.get_type() == "HIL_STATE_QUATERNION"]
    assert len(truth) > 20
    dts = set(np.diff([m.time_usec for m in truth]).tolist())
    assert dts <= {4000, 8000} and 8000 in dts  # every 5 ms, on the 4-ms grid
    assert abs(truth[-1].lat / 1e7 - Home().lat_deg) < 1e-6
    assert abs(truth[-1].zacc + 1000) < 5  # mG, at rest on the ground


def test_closed_loop_hover_through_the_link() -> None:
    """A fake PX4 that holds the hover command from the first answer on: free flight climbs
    off the ground at more than hover and stays level (motor order and thrust consistent)."""
    v = default_vehicle()
    u = hover_command(v) + 0.05
    link = make_link(duration_s=1.5)
    fly(link, controls=(u,) * 4, mode=129)
    s = link.core.state
    assert s.position[2] < -0.2  # climbing (NED up is negative)
    assert abs(s.q[1]) < 1e-6 and abs(s.q[2]) < 1e-6


def test_bad_bytes_are_counted_not_fatal() -> None:
    link = make_link(duration_s=0.1)
    assert link.handle_bytes(b"\xfd\x05garbage" * 10) is False
    link.close()


def test_link_refuses_a_busy_port_and_mismatched_rates() -> None:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    port = s.getsockname()[1]
    v = default_vehicle()
    core = SimulatorCore(v, SimConfig(rate_hz=RATE, truth_divider=1, lockstep=True))
    core.attach_sensors(SensorModel(SensorSpec(imu_rate_hz=RATE, mag_rate_hz=50,
                                               baro_rate_hz=50), v, 1000,
                                    np.random.default_rng(0)))
    link = Px4Link(core, GpsModel(GpsSpec(), Home(), np.random.default_rng(0)), port=port)
    with pytest.raises(Px4LinkError, match="cannot listen"):
        link.open()
    s.close()
    core2 = SimulatorCore(v, SimConfig(rate_hz=RATE, truth_divider=1, lockstep=True))
    core2.attach_sensors(SensorModel(SensorSpec(), v, 1000, np.random.default_rng(0)))
    with pytest.raises(Px4LinkError, match="IMU rate"):
        Px4Link(core2, GpsModel(GpsSpec(), Home(), np.random.default_rng(0)))


def test_same_seed_same_sensor_stream() -> None:
    """Determinism on our side: the same seed and the same answers give the same bytes."""
    streams = []
    for _ in range(2):
        link = make_link(duration_s=0.3, seed=7)
        px4 = fly(link, controls=(0.3, 0.3, 0.3, 0.3), mode=129)
        streams.append([(m.get_type(), m.get_msgbuf()) for m in px4.msgs
                        if m.get_type() in ("HIL_SENSOR", "HIL_GPS")])
    # the first answer may come a few real-time periods in; compare from the same time on
    assert len(streams[0]) > 50
    common = min(len(streams[0]), len(streams[1]))
    assert streams[0][-common // 2:] == streams[1][-common // 2:] or \
        streams[0][:common] == streams[1][:common]


# ----------------------------------------------------------------------------- parameters


def test_px4_params_from_the_vehicle_file() -> None:
    v = default_vehicle()
    p = px4_params(v)
    assert p["CA_ROTOR_COUNT"] == 4 and p["CA_AIRFRAME"] == 0
    for i, (pos, d) in enumerate(zip(v.rotor_positions, v.rotor_directions, strict=True)):
        assert p[f"CA_ROTOR{i}_PX"] == pytest.approx(pos[0])
        assert p[f"CA_ROTOR{i}_PY"] == pytest.approx(pos[1])
        # PX4: KM > 0 for a CCW rotor (airframe 10016 rotor 0, front right: +0.05)
        assert math.copysign(1, p[f"CA_ROTOR{i}_KM"]) == d
        assert abs(p[f"CA_ROTOR{i}_KM"]) == pytest.approx(v.k_m / v.k_f)
        assert p[f"CA_ROTOR{i}_CT"] == pytest.approx(v.k_f * v.omega_max**2, rel=1e-5)
    # hover: PX4's thrust curve at the hover command gives the weight
    f, u = p["THR_MDL_FAC"], hover_command(v)
    assert p["MPC_THR_HOVER"] == pytest.approx((1 - f) * u + f * u * u, abs=1e-3)
    w = (v.omega_idle + (v.omega_max - v.omega_idle) * u)
    assert 4 * v.k_f * w * w == pytest.approx(v.mass * GRAVITY)
    lin = px4_params(v, thrust_model="linear")
    assert lin["THR_MDL_FAC"] == 0 and lin["MPC_THR_HOVER"] == pytest.approx(u, abs=1e-3)
    assert p["EKF2_GPS_DELAY"] == GpsSpec().latency_ms
    with pytest.raises(Px4ParamError):
        px4_params(v, thrust_model="quadratic")


def test_thrust_model_factor_is_the_least_squares_fit() -> None:
    v = default_vehicle()
    f = thrust_model_factor(v)
    u = np.linspace(0, 1, 20001)
    g = ((v.omega_idle + (v.omega_max - v.omega_idle) * u) / v.omega_max) ** 2

    def err(ff: float) -> float:
        return float(np.mean(((1 - ff) * u + ff * u * u - g) ** 2))

    assert err(f) <= err(f + 0.01) and err(f) <= err(f - 0.01)
    assert 0.0 < f < 1.0


def test_param_env_and_motor_order() -> None:
    v = load_vehicle("racer")
    p = px4_params(v)
    env = px4_param_env(p)
    assert env["PX4_PARAM_CA_ROTOR_COUNT"] == "4"
    assert float(env["PX4_PARAM_CA_ROTOR2_KM"]) == p["CA_ROTOR2_KM"]
    with pytest.raises(Px4ParamError):
        px4_param_env({"bad name": 1})
    assert motor_order(v, rotors_from_params(p)) == (0, 1, 2, 3)
    # PX4 listing the same rotors in another order: each output finds its rotor
    rs = rotors_from_params(p)
    shuffled = [rs[3], rs[0], rs[2], rs[1]]
    assert motor_order(v, shuffled) == (3, 0, 2, 1)
    with pytest.raises(Px4ParamError, match="no rotor"):
        motor_order(v, [Px4Rotor(r.px, r.py, -r.km) for r in rs])  # spins reversed


def test_mag_table_lookup_is_bilinear() -> None:
    """PX4's table format (a 10-degree grid of scaled integers) read from text we write here:
    exact on grid points, linear between them."""
    rows, cols = 19, 37

    def tab(name: str, f) -> str:
        body = ",\n".join("{" + ", ".join(str(f(i, j)) for j in range(cols)) + "}"
                          for i in range(rows))
        return f"static constexpr const int16_t {name}[{rows}][{cols}] {{\n{body},\n}};\n"

    text = (
        "static constexpr float SAMPLING_RES = 10;\n"
        "static constexpr float SAMPLING_MIN_LAT = -90;\n"
        "static constexpr float SAMPLING_MIN_LON = -180;\n"
        + tab("declination_table", lambda i, j: 100 * i + j)
        + "static constexpr float WMM_DECLINATION_SCALE_TO_DEGREES = 0.01f;\n"
        + tab("inclination_table", lambda i, j: 10 * i)
        + "static constexpr float WMM_INCLINATION_SCALE_TO_DEGREES = 0.5f;\n"
        + tab("totalintensity_table", lambda i, j: 1000 + j)
        + "static constexpr float WMM_TOTALINTENSITY_SCALE_TO_NANOTESLA = 20.0f;\n"
    )
    t = parse_mag_tables(text)
    d, i, s = px4_magnetic_field(t, 40.0, 10.0)  # grid point i=13, j=19
    assert d == pytest.approx((1300 + 19) * 0.01)
    assert i == pytest.approx(130 * 0.5)
    assert s == pytest.approx((1000 + 19) * 20.0 * 1e-5)
    d2, _, _ = px4_magnetic_field(t, 45.0, 15.0)
    assert d2 == pytest.approx((1350 + 19.5) * 0.01)
    with pytest.raises(Px4ParamError, match="inclination_table"):
        parse_mag_tables(text.replace("inclination_table", "x_table"))


def test_sensor_spec_rates_for_px4() -> None:
    spec = dataclasses.replace(SensorSpec(), imu_rate_hz=250, mag_rate_hz=50, baro_rate_hz=50)
    assert spec.imu_rate_hz == 250


# ----------------------------------------------------------------------------- CLI, process


def _sitl(*args: str, timeout: float = 30.0):
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "sitl", "--px4", *args], capture_output=True,
                          text=True, timeout=timeout)


def test_cli_errors_are_one_line() -> None:
    r = _sitl("--px4-imu-rate", "300")
    assert r.returncode == 2 and "--px4-imu-rate 300 Hz" in r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    s = socket.socket()
    s.bind(("127.0.0.1", 4560 + 9))
    s.listen(1)
    try:
        r = _sitl("-i", "9")
        assert r.returncode == 1 and "cannot listen on TCP 127.0.0.1:4569" in r.stderr
    finally:
        s.close()
    r = _sitl("-i", "9", "--px4-connect-timeout", "0.3")
    assert r.returncode == 1 and "did not connect" in r.stderr


def test_px4_process_says_what_is_missing(tmp_path, monkeypatch) -> None:
    from sitl.px4_process import Px4NotFound, Px4Sitl, find_px4_binary, px4_env

    monkeypatch.delenv("PX4_BUILD_DIR", raising=False)
    with pytest.raises(Px4NotFound, match="PX4_BUILD_DIR"):
        find_px4_binary()
    with pytest.raises(Px4NotFound, match="no executable bin/px4"):
        Px4Sitl(tmp_path, instance=5, workdir=tmp_path / "wd").start()
    (tmp_path / "bin").mkdir()
    (tmp_path / "bin" / "px4").write_text("#!/bin/sh\n")
    (tmp_path / "bin" / "px4").chmod(0o755)
    with pytest.raises(Px4NotFound, match="rcS"):
        find_px4_binary(tmp_path)
    env = px4_env(3, {"PX4_PARAM_CA_ROTOR_COUNT": "4"},
                  base={"PATH": "/bin", "PX4_PARAM_OLD": "1", "PX4_SIM_MODEL": "x"})
    assert env == {"PATH": "/bin", "PX4_SIM_MODEL": "none_iris", "HEADLESS": "1",
                   "PX4_PARAM_CA_ROTOR_COUNT": "4"}


def test_gate_holds_simulation_time_until_told() -> None:
    """The simulation-time gate: held at 40 ms (PX4's answer for 36 ms in, nothing newer
    sent), 'AT 40000' to the driver, on to exactly the time of each GO."""
    v = default_vehicle()
    core = SimulatorCore(v, SimConfig(rate_hz=RATE, truth_divider=1, lockstep=True))
    core.attach_sensors(SensorModel(SensorSpec(imu_rate_hz=RATE, mag_rate_hz=50,
                                               baro_rate_hz=50), v, 1000,
                                    np.random.default_rng(0)))
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    gate_port = probe.getsockname()[1]
    probe.close()
    link = Px4Link(core, GpsModel(GpsSpec(), Home(), np.random.default_rng(0)), port=0,
                   duration_s=0.2, gate_port=gate_port, gate_at_s=0.04,
                   connect_timeout_s=10).open()
    th = run_in_thread(link)
    px4 = FakePx4(link.local_address[1])
    drv = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    drv.settimeout(0.05)
    sensor_times: list[int] = []
    ats: list[int] = []

    def pump(until: float) -> None:
        end = time.monotonic() + until
        while time.monotonic() < end:
            m = px4.recv(0.02)
            if m is not None and m.get_type() == "HIL_SENSOR":
                sensor_times.append(m.time_usec)
                px4.answer(m.time_usec)

    try:
        for go in (None, 120_000):
            if go is not None:
                drv.sendto(f"GO {go}".encode(), ("127.0.0.1", gate_port))
            else:
                drv.sendto(b"HELLO", ("127.0.0.1", gate_port))
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                pump(0.05)
                try:
                    data, _ = drv.recvfrom(64)
                except TimeoutError:
                    if go is None:
                        drv.sendto(b"HELLO", ("127.0.0.1", gate_port))
                    continue
                ats.append(int(data.split()[1]))
                if ats[-1] == (go or 40_000):
                    break
            pump(0.2)  # held: nothing newer may come
            assert max(sensor_times) == (go or 40_000) - 4000
        drv.sendto(b"GO 400000", ("127.0.0.1", gate_port))
        deadline = time.monotonic() + 10
        while th.is_alive() and time.monotonic() < deadline:
            pump(0.05)
    finally:
        link.request_stop()
        th.join(5)
        px4.close()
        drv.close()
        link.close()
    assert 40_000 in ats and 120_000 in ats
    assert link.holds == 2 and link.core.time_us == 200_000


def test_actuator_fast_path_equals_the_stream_parser() -> None:
    """One whole HIL_ACTUATOR_CONTROLS per chunk takes the fast path; the same bytes split
    across chunks go through pymavlink's stream parser: the same command either way."""
    mav = mavlink.MAVLink(None, srcSystem=4, srcComponent=1)
    pkt = mav.hil_actuator_controls_encode(0, [0.11, 0.22, 0.33, 0.44] + [0.0] * 12, 129,
                                           1).pack(mav)
    a, b = make_link(), make_link()
    try:
        assert a.handle_bytes(pkt) is True
        assert b.handle_bytes(pkt[:7]) is False and b.handle_bytes(pkt[7:]) is True
        assert a.core.command == b.core.command == pytest.approx((0.11, 0.22, 0.33, 0.44))
        assert a.core.armed and b.core.armed
        # two packets in one chunk: the parser path, both counted
        assert a.handle_bytes(pkt + pkt) is True
        assert a.stats.actuator_msgs == 3
    finally:
        a.close()
        b.close()


def test_real_time_runs_without_answers_and_holds_the_newest_command() -> None:
    """--px4-realtime: the clock does not wait for PX4 (a silent PX4 costs no timeouts), and
    the newest actuator message is held."""
    link = make_link(duration_s=1.0, lockstep=False)
    link.speed = 2.0
    th = run_in_thread(link)
    px4 = FakePx4(link.local_address[1])
    try:
        sent = False
        while th.is_alive():
            m = px4.recv(0.2)
            if m is not None and m.get_type() == "HIL_SENSOR" and not sent:
                px4.answer(m.time_usec, (0.2, 0.2, 0.2, 0.2), 129)
                sent = True
        th.join(5)
    finally:
        link.request_stop()
        th.join(5)
        px4.close()
        link.close()
    assert link.core.time_us >= 1_000_000 and link.stats.lockstep_timeouts == 0
    assert sent and link.core.armed and link.core.command == pytest.approx((0.2,) * 4)
