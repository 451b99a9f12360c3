"""``python -m sitl``: the quadrotor simulator process (wire contract: docs/PROTOCOL.md).

Exit status: 0 after SIGINT/SIGTERM or ``--duration``; 2 for a bad flag, vehicle or scenario
file; 1 if the link cannot be opened. Errors are one line on stderr, never a traceback.
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
from collections.abc import Sequence
from types import FrameType
from typing import Any

from sitl.startup import StartupError, load_start_inputs, open_tlog

PROG = "python -m sitl"


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> Any:  # one line, no usage dump
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _triple(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected three comma-separated numbers, got {text!r}")
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected three numbers, got {text!r}") from None
    if not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"values must be finite, got {text!r}")
    return vals[0], vals[1], vals[2]


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return v


def _nonneg_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return v


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}")
    return v


def _window(text: str) -> tuple[float, float]:
    start, sep, end = text.partition(":")
    try:
        a, b = float(start), float(end)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START:END in s, got {text!r}") from None
    if not sep or not (0 <= a < b and math.isfinite(b)):
        raise argparse.ArgumentTypeError(f"expected 0 <= START < END, got {text!r}")
    return a, b


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog=PROG,
        description=(
            "Quadrotor SITL simulator. Speaks MAVLink 2 over UDP with the flight controller: "
            "takes HIL_ACTUATOR_CONTROLS, returns ATTITUDE_QUATERNION every control period, "
            "HIL_STATE_QUATERNION (ground truth) and a 1 Hz HEARTBEAT. Sends nothing until it "
            "first hears from the flight controller (system 1, component 1), then sends to the "
            "address it last heard from. Contract: docs/PROTOCOL.md."
        ),
        epilog=(
            "Negative values need '=': --attitude=-10,0,0. Frames: NED world, FRD body. "
            "Exit 0 on SIGINT/SIGTERM or --duration, 2 on bad flags or files, 1 if the link "
            "cannot be opened."
        ),
    )
    g = p.add_argument_group("link and clock")
    g.add_argument("--link", default=None, metavar="CONN",
                   help="udpin:HOST:PORT (bind and answer the FC) or udpout:HOST:PORT (send to "
                        "the FC, announcing with a 1 Hz HEARTBEAT until it answers); "
                        "default udpin:127.0.0.1:4560+N (N = --instance)")
    g.add_argument("-i", "--instance", type=int, default=0, metavar="N",
                   help="instance N as PX4 SITL numbers them: port 4560+N, serving the flight "
                        "controller of system 1+N (default 0)")
    g.add_argument("--lockstep", action="store_true",
                   help="advance one control period per HIL_ACTUATOR_CONTROLS whose time_usec "
                        "matches the current telemetry time (on the millisecond); default: "
                        "real time")
    g.add_argument("--cpu", type=int, metavar="N",
                   help="pin the process to the N-th CPU it may use (lockstep: the launcher pins "
                        "the simulator and the flight controller to different CPUs)")
    g.add_argument("--lockstep-spin-us", type=_nonneg_float, default=0.0, metavar="US",
                   help="lockstep: poll this long for the flight controller's answer before "
                        "sleeping, us (default 0 = never, polite on a shared machine; "
                        "sitl_launch.py --fast uses 500; off with a CAN hub): saves the "
                        "wake-up latency, holds a CPU while waiting")
    g.add_argument("--lockstep-resend-ms", type=_positive_float, default=50.0, metavar="MS",
                   help="lockstep: resend the current telemetry after this much wall-clock "
                        "silence, ms (default %(default)g)")
    g.add_argument("--speed", type=_positive_float, default=1.0, metavar="FACTOR",
                   help="real time: simulated seconds per wall-clock second (default "
                        "%(default)g)")
    g.add_argument("--esc-timeout-ms", type=_positive_float, default=100.0, metavar="MS",
                   help="rotors stop after this much simulated time without an actuator "
                        "message, ms (default %(default)g)")
    g.add_argument("--physics-rate", type=_positive_int, default=1000, metavar="HZ",
                   help="physics steps per simulated second, Hz (default %(default)d)")
    g.add_argument("--rate", type=_positive_int, default=500, metavar="HZ",
                   help="control/telemetry rate, Hz; must divide --physics-rate (default "
                        "%(default)d)")
    g.add_argument("--truth-divider", type=_positive_int, default=10, metavar="N",
                   help="send HIL_STATE_QUATERNION every N control periods (default "
                        "%(default)d)")
    g.add_argument("--duration", type=_nonneg_float, default=None, metavar="S",
                   help="exit 0 after this many simulated seconds (default: run until "
                        "SIGINT/SIGTERM)")
    v = p.add_argument_group("vehicle and initial conditions")
    v.add_argument("--vehicle", default=None, metavar="FILE",
                   help="vehicle TOML file, or a name in sitl/vehicles (default: the Iris-class "
                        "vehicle, sitl/vehicles/iris.toml)")
    v.add_argument("--stand", action="store_true",
                   help="attitude test stand: centre of mass pinned, free to rotate")
    v.add_argument("--altitude", type=_nonneg_float, default=0.0, metavar="M",
                   help="free flight: start height above the ground, m; 0 = resting on the "
                        "ground (default %(default)g)")
    v.add_argument("--attitude", type=_triple, default=(0.0, 0.0, 0.0),
                   metavar="ROLL,PITCH,YAW",
                   help="initial attitude, ZYX Euler angles in deg (default 0,0,0)")
    v.add_argument("--rates", type=_triple, default=(0.0, 0.0, 0.0), metavar="P,Q,R",
                   help="initial body rates (FRD), deg/s (default 0,0,0)")
    c = p.add_argument_group("CAN (DroneCAN ESC nodes 21..24, sitl/can_escs.py)")
    c.add_argument("--can", default="none", metavar="INTERFACE:CHANNEL|none",
                   help="CAN bus for the simulated ESC nodes, e.g. socketcan:vcan0 or "
                        "remote:ws://127.0.0.1:PORT/ (default %(default)s)")
    c.add_argument("--actuators", choices=("mavlink", "can", "auto"), default="mavlink",
                   help="motor command source: HIL_ACTUATOR_CONTROLS, DroneCAN RawCommand, or "
                        "CAN while its commands are fresh and MAVLink otherwise (default "
                        "%(default)s); in lockstep HIL_ACTUATOR_CONTROLS paces time in every mode")
    c.add_argument("--cut-mavlink-actuators-at", type=_nonneg_float, default=None, metavar="S",
                   help="test hook: ignore the MAVLink motor values from this simulation time "
                        "on (the messages still pace lockstep)")
    c.add_argument("--cut-can-actuators", type=_window, default=None, metavar="START:END",
                   help="test hook: ignore DroneCAN RawCommands between these simulation "
                        "times, s (auto fails over to MAVLink and back)")
    c.add_argument("--can-log", default=None, metavar="FILE",
                   help="log the simulator's CAN frames to this .asc or .blf file")
    v.add_argument("--sensors", action="store_true",
                   help="the sensor path: send HIL_SENSOR at the IMU rate (the vehicle file's "
                        "[sensors], sitl/sensors.py) and a SYSTEM_TIME tick per period instead "
                        "of ATTITUDE_QUATERNION (the FC's --attitude-source estimator)")
    d = p.add_argument_group("disturbances and logging")
    d.add_argument("--scenario", default=None, metavar="FILE",
                   help="disturbance scenario TOML (external force/torque, wind, sensor noise "
                        "and bias); default: none, perfect sensors")
    d.add_argument("--seed", type=int, default=0, metavar="N",
                   help="seed of the random generator for disturbances and noise (default "
                        "%(default)d)")
    d.add_argument("--tlog", default=None, metavar="FILE",
                   help="write the simulator's side of the link to a .tlog (lockstep: stamped "
                        "with the run's start plus the simulated time, as the flight "
                        "controller's tlog)")
    d.add_argument("--tlog-wall-clock", action="store_true",
                   help="lockstep: stamp --tlog records with the wall clock instead")
    d.add_argument("-q", "--quiet", action="store_true",
                   help="only warnings and errors (no summary line)")
    d.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    from sitl.px4_cli import add_px4_arguments

    add_px4_arguments(p)  # --px4: PX4 SITL's simulator_mavlink over TCP (sitl/px4_link.py)
    return p


def _fail(message: str, code: int = 2) -> int:
    print(f"{PROG}: error: {message}", file=sys.stderr)
    return code


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING if args.quiet else logging.INFO,
        format="%(name)s: %(levelname)s: %(message)s",
        stream=sys.stderr,
    )
    from protocol.affinity import pin_to_cpu

    why = pin_to_cpu(args.cpu)
    if why:
        logging.getLogger("sitl").warning("%s; running unpinned", why)
    log = logging.getLogger("sitl")
    if args.px4:
        from sitl.px4_cli import run_px4

        return run_px4(args)

    try:
        return _run_udp(args, log)
    except StartupError as exc:
        return _fail(exc.message, exc.code)


def _run_udp(args: argparse.Namespace, log: logging.Logger) -> int:
    from protocol.canbus import bus_has_relay_process
    from protocol.mavlink import LinkError, parse_endpoint
    from sitl.process import ConfigError, SimConfig, SimulatorCore, SimulatorProcess

    vehicle, environment = load_start_inputs(args)
    try:
        endpoint = parse_endpoint(args.link or f"udpin:127.0.0.1:{4560 + args.instance}")
    except LinkError as exc:
        return _fail(f"--link: {exc}")
    try:
        config = SimConfig(
            physics_rate_hz=args.physics_rate,
            rate_hz=args.rate,
            truth_divider=args.truth_divider,
            lockstep=args.lockstep,
            esc_timeout_s=args.esc_timeout_ms / 1000.0,
            stand=args.stand,
            altitude_m=args.altitude,
            attitude_rad=tuple(math.radians(a) for a in args.attitude),  # type: ignore[arg-type]
            rates_rad_s=tuple(math.radians(r) for r in args.rates),  # type: ignore[arg-type]
        )
    except ConfigError as exc:
        return _fail(str(exc))
    core: SimulatorCore  # bound below, before the first record
    tlog = open_tlog(args, args.lockstep, lambda: core.time_s)
    try:
        core = SimulatorCore(vehicle, config, environment)
        if args.sensors:
            from sitl.sensors import SensorError, sensor_model_for

            try:
                core.attach_sensors(sensor_model_for(args.vehicle, vehicle,
                                                     config.physics_rate_hz, args.seed))
            except SensorError as exc:
                return _fail(f"--sensors: {exc}")
        proc = SimulatorProcess(
            core,
            endpoint,
            speed=args.speed,
            lockstep_resend_s=args.lockstep_resend_ms / 1000.0,
            # spinning only pays in a two-party hand-over: a CAN hub is a third process that
            # needs the CPU a spinning wait would take from it (the UDP loopback bus is not)
            lockstep_spin_s=(
                0.0 if bus_has_relay_process(args.can) else args.lockstep_spin_us / 1e6
            ),
            duration_s=args.duration,
            tlog=tlog,
            fc_identity=(1 + args.instance, 1),
        )
    except (ConfigError, ValueError) as exc:
        return _fail(str(exc))
    if args.actuators != "mavlink" and args.can.strip().lower() == "none":
        return _fail(f"--actuators {args.actuators} needs a CAN bus (--can INTERFACE:CHANNEL)")
    if (args.actuators != "mavlink" or args.cut_mavlink_actuators_at is not None
            or args.cut_can_actuators is not None):
        from sitl.can_escs import ActuatorSelector

        core.select_command = ActuatorSelector(
            args.actuators, config.esc_timeout_s, args.cut_mavlink_actuators_at,
            args.cut_can_actuators,
        ).select
    can_escs = None
    if args.can.strip().lower() != "none":
        from protocol.canbus import parse_can_spec
        from sitl.can_escs import CanEscs

        try:
            parse_can_spec(args.can)
            can_escs = CanEscs(args.can, vehicle, log_path=args.can_log)
        except ValueError as exc:
            return _fail(f"--can: {exc}")
    try:
        proc.open()
    except LinkError as exc:
        return _fail(f"--link: {exc}", 1)
    if can_escs is not None:
        try:
            can_escs.open()
        except (ValueError, OSError) as exc:
            proc.close()
            return _fail(f"--can: {exc}", 1)
        proc.attach_can(can_escs)

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        proc.request_stop(signal.Signals(signum).name)

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    host, port = proc.local_address
    log.info(
        "%s on %s (bound %s:%d), %s, vehicle %s, %s, physics %d Hz, telemetry %d Hz",
        "listening" if endpoint.mode == "in" else "talking to the FC",
        args.link or f"udpin:127.0.0.1:{4560 + args.instance}", host, port,
        "lockstep" if config.lockstep else f"real time x{args.speed:g}",
        vehicle.name, "test stand" if config.stand else "free flight",
        config.physics_rate_hz, config.rate_hz,
    )
    try:
        proc.run()
    finally:
        proc.close()
        if can_escs is not None:
            can_escs.close()
    log.info("%s", proc.summary())
    return 0


if __name__ == "__main__":
    sys.exit(main())
