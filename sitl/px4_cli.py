"""``python -m sitl --px4``: the simulator as PX4 v1.16.1's simulator (docs/PX4_SITL.md).

Builds a `SimulatorCore` whose period is the HIL_SENSOR period, attaches the vehicle file's
sensors (IMU at that rate), the GPS receiver and the home position, and runs `Px4Link` on TCP
4560 + instance. Errors are one line on stderr (exit 2 for bad flags or files, 1 if the port
cannot be opened), never a traceback.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import os
import signal
import sys
from types import FrameType

log = logging.getLogger("sitl.px4")

PROG = "python -m sitl"


def add_px4_arguments(p: argparse.ArgumentParser) -> None:
    """The ``--px4`` flag group of ``python -m sitl``."""
    g = p.add_argument_group(
        "PX4 SITL link (PX4's simulator_mavlink over TCP; docs/PX4_SITL.md)")
    g.add_argument("--px4", action="store_true",
                   help="be PX4's simulator: listen on TCP 4560+N (N = --instance) for PX4 "
                        "SITL (PX4_SIM_MODEL=none_iris), send HIL_SENSOR/HIL_GPS/"
                        "HIL_STATE_QUATERNION, take HIL_ACTUATOR_CONTROLS; lockstep with "
                        "PX4's clock unless --px4-realtime. Uses --instance, --vehicle, "
                        "--stand, --altitude, --attitude, --rates, --physics-rate, --scenario, "
                        "--seed, --duration, --speed, --tlog; ignores --rate, --link, "
                        "--lockstep and the CAN flags")
    g.add_argument("--px4-imu-rate", type=int, default=250, metavar="HZ",
                   help="HIL_SENSOR rate = the lockstep period, Hz (default %(default)d, what "
                        "PX4's px4-rc.simulator sets IMU_INTEG_RATE to); divides "
                        "--physics-rate")
    g.add_argument("--px4-realtime", action="store_true",
                   help="real time at --speed instead of lockstep (PX4 still follows our "
                        "time_usec)")
    g.add_argument("--px4-timeout-ms", type=float, default=250.0, metavar="MS",
                   help="lockstep: wall-clock wait for PX4's answer before advancing without "
                        "it (counted), ms (default %(default)g)")
    g.add_argument("--px4-connect-timeout", type=float, default=None, metavar="S",
                   help="exit 1 if PX4 has not connected within S s of wall clock (default: "
                        "wait)")
    g.add_argument("--px4-gate", type=int, default=None, metavar="PORT",
                   help="simulation-time gate for a scenario driver on UDP 127.0.0.1:PORT: hold "
                        "at --px4-gate-at, report 'AT <t_us>', run on to the time of each "
                        "'GO <t_us>' it receives (deterministic command timing; "
                        "docs/PX4_SITL.md)")
    g.add_argument("--px4-gate-at", type=float, default=0.2, metavar="S",
                   help="the gate's first hold, s of simulated time (default %(default)g)")
    g.add_argument("--px4-build", default=None, metavar="DIR",
                   help="PX4 build directory (default $PX4_BUILD_DIR): when its source tree "
                        "is there, the magnetometer reads PX4's own world magnetic model at "
                        "the home position; otherwise the vehicle file's [sensors] field")


def _fail(message: str, code: int = 2) -> int:
    print(f"{PROG}: error: {message}", file=sys.stderr)  # noqa: T201 - CLI entry point
    return code


def _divisor_at_most(n: int, k: int) -> int:
    return max(d for d in range(1, min(n, k) + 1) if n % d == 0)


def run_px4(args: argparse.Namespace) -> int:
    """Run the PX4 link from parsed ``python -m sitl`` arguments; the exit status."""
    import numpy as np

    from sitl.gps import GpsError, GpsModel, load_gps_spec, load_home
    from sitl.process import ConfigError, SimConfig, SimulatorCore
    from sitl.px4_link import PX4_SIM_PORT, Px4Link, Px4LinkError
    from sitl.px4_params import (
        Px4ParamError,
        find_mag_tables,
        load_mag_tables,
        px4_magnetic_field,
    )
    from sitl.sensors import SensorError, SensorModel, load_sensor_spec
    from sitl.startup import StartupError, load_start_inputs, open_tlog
    from sitl.vehicle import VEHICLES_DIR

    try:
        vehicle, environment = load_start_inputs(args)
    except StartupError as exc:
        return _fail(exc.message, exc.code)
    path = VEHICLES_DIR / "iris.toml" if args.vehicle is None else args.vehicle
    if args.vehicle is not None and not os.path.exists(path):
        path = VEHICLES_DIR / f"{args.vehicle}.toml"
    rate = args.px4_imu_rate
    if rate <= 0 or args.physics_rate % rate:
        return _fail(f"--px4-imu-rate {rate} Hz must be positive and divide --physics-rate "
                     f"{args.physics_rate} Hz")
    if not (math.isfinite(args.px4_timeout_ms) and args.px4_timeout_ms > 0):
        return _fail("--px4-timeout-ms must be positive")
    try:
        home = load_home(path)
        gps_spec = load_gps_spec(path)
        spec = load_sensor_spec(path)
    except (GpsError, SensorError) as exc:
        return _fail(f"--vehicle: {exc}")
    mag_note = "the vehicle file's [sensors] field"
    build = args.px4_build or os.environ.get("PX4_BUILD_DIR")
    tables = find_mag_tables(build)
    if tables is not None:
        try:
            decl, incl, strength = px4_magnetic_field(load_mag_tables(tables), home.lat_deg,
                                                      home.lon_deg)
        except Px4ParamError as exc:
            return _fail(f"--px4-build: {exc}")
        spec = dataclasses.replace(spec, mag_declination_deg=decl, mag_inclination_deg=incl,
                                   mag_field_gauss=strength)
        mag_note = (f"PX4's world magnetic model at home: {strength:.4f} G, inclination "
                    f"{incl:.2f} deg, declination {decl:.2f} deg")
    try:
        spec = dataclasses.replace(
            spec, imu_rate_hz=rate, mag_rate_hz=_divisor_at_most(rate, spec.mag_rate_hz),
            baro_rate_hz=_divisor_at_most(rate, spec.baro_rate_hz))
        config = SimConfig(
            physics_rate_hz=args.physics_rate, rate_hz=rate, truth_divider=1,
            lockstep=not args.px4_realtime, esc_timeout_s=args.esc_timeout_ms / 1000.0,
            stand=args.stand, altitude_m=args.altitude,
            attitude_rad=tuple(math.radians(a) for a in args.attitude),  # type: ignore[arg-type]
            rates_rad_s=tuple(math.radians(r) for r in args.rates),  # type: ignore[arg-type]
        )
    except (ConfigError, SensorError) as exc:
        return _fail(str(exc))
    core: SimulatorCore  # bound below, before the first record
    try:
            tlog = open_tlog(args, config.lockstep, lambda: core.time_s)
    except StartupError as exc:
        return _fail(exc.message, exc.code)
    core = SimulatorCore(vehicle, config, environment)
    try:
        core.attach_sensors(SensorModel(spec, vehicle, config.physics_rate_hz,
                                        np.random.default_rng([args.seed, 15]),
                                        home_alt_m=home.alt_m))
        gps = GpsModel(gps_spec, home, np.random.default_rng([args.seed, 19]))
        link = Px4Link(
            core, gps, port=PX4_SIM_PORT + args.instance, lockstep=not args.px4_realtime,
            speed=args.speed, lockstep_timeout_s=args.px4_timeout_ms / 1000.0,
            duration_s=args.duration, connect_timeout_s=args.px4_connect_timeout, tlog=tlog,
            gate_port=args.px4_gate, gate_at_s=args.px4_gate_at)
    except (SensorError, Px4LinkError) as exc:
        return _fail(str(exc))
    try:
        link.open()
    except Px4LinkError as exc:
        return _fail(str(exc), 1)

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        link.request_stop(signal.Signals(signum).name)

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    log.info("waiting for PX4 on TCP 127.0.0.1:%d, %s, vehicle %s, %s, HIL_SENSOR %d Hz, "
             "GPS %d Hz, home %.6f %.6f %.1f m, magnetometer: %s", link.port,
             f"real time x{args.speed:g}" if args.px4_realtime else "lockstep",
             vehicle.name, "test stand" if config.stand else "free flight", rate,
             gps_spec.rate_hz, home.lat_deg, home.lon_deg, home.alt_m, mag_note)
    try:
        reason = link.run()
    finally:
        link.close()
    log.info("%s; %s", reason, link.summary())
    if link.stats.first_actuator_s is None and "did not connect" in reason:
        print(f"{PROG}: error: {reason}", file=sys.stderr)  # noqa: T201 - CLI entry point
        return 1
    return 0
