"""``python -m fc``: the flight-controller process.

With no flags it connects to the simulator at 127.0.0.1:4560 and serves ground stations as PX4
SITL does: it sends to UDP 14550 (QGroundControl, MAVProxy) from 127.0.0.1:18570 and to UDP
14540 (MAVSDK, offboard APIs) from 127.0.0.1:14580, and answers whoever talks to it.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

from fc.params.table import ParamError
from fc.scenario import ScenarioError, load_scenario
from protocol.canbus import bus_has_relay_process
from protocol.mavlink import Endpoint, LinkError, parse_endpoint

#: --autopilot: the HEARTBEAT's MAV_AUTOPILOT value
AUTOPILOT_TYPES = {"generic": mavlink.MAV_AUTOPILOT_GENERIC, "px4": mavlink.MAV_AUTOPILOT_PX4}

EXIT_OK = 0
EXIT_RUNTIME = 1
EXIT_USAGE = 2


def _gcs_spec(text: str) -> tuple[Endpoint, list[tuple[str, int]]]:
    """``TARGET_PORT[:LOCAL_PORT]`` on 127.0.0.1, or ``udpin:HOST:PORT`` (listen only)."""
    if text.startswith(("udpin:", "udp:", "udpout:")):
        ep = parse_endpoint(text)
        return ep, []
    parts = text.split(":")
    try:
        target = int(parts[0])
        local = int(parts[1]) if len(parts) > 1 else 0
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"bad --gcs {text!r}: expected TARGET_PORT[:LOCAL_PORT] or udpin:HOST:PORT"
        ) from None
    if len(parts) > 2 or not (0 < target < 65536 and 0 <= local < 65536):
        raise argparse.ArgumentTypeError(f"bad --gcs {text!r}: ports must be 1..65535")
    return Endpoint("in", "127.0.0.1", local), [("127.0.0.1", target)]


def _spin_us(text: str) -> float:
    """--lockstep-spin-us: a number of microseconds in [0, 100000]."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and 0.0 <= v <= 100_000.0):
        raise argparse.ArgumentTypeError(f"must be in [0, 100000] us, got {text!r}")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m fc",
        description="Quadrotor flight controller with the SLERP attitude law (MAVLink 2).",
    )
    p.add_argument(
        "--sim",
        default=None,
        help="simulator link, a pymavlink UDP connection string (default "
        "udpout:127.0.0.1:4560+N, N = --instance)",
    )
    p.add_argument(
        "--gcs",
        action="append",
        metavar="PORT[:LOCAL]|udpin:HOST:PORT",
        help="ground-station endpoint: send to 127.0.0.1:PORT from LOCAL (0 = any), or "
        "listen on udpin:HOST:PORT and answer whoever talks; repeatable "
        "(default: 14550:18570 and 14540:14580). Binding a non-loopback HOST "
        "exposes the vehicle to that network.",
    )
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="mark actuator messages with the lockstep flag (use with sitl --lockstep)",
    )
    p.add_argument(
        "--cpu",
        type=int,
        metavar="N",
        help="pin the process to the N-th CPU it may use (see sitl --cpu)",
    )
    p.add_argument(
        "--lockstep-spin-us",
        type=_spin_us,
        default=0.0,
        help="lockstep: poll this long for the simulator's answer before sleeping, us "
        "(default 0 = never, polite on a shared machine; sitl_launch.py --fast uses 500; off "
        "with a CAN hub): saves the wake-up latency, holds a CPU while waiting",
    )
    p.add_argument("--sysid", type=int, default=None,
                   help="MAVLink system ID 1..255 (default 1 + --instance)")
    p.add_argument(
        "-i", "--instance", type=int, default=0, metavar="N",
        help="instance N as PX4 SITL numbers them: system ID 1+N, simulator 4560+N, ground "
        "station 14550 from 18570+N, offboard API 14540+N from 14580+N (default 0); explicit "
        "--sim, --gcs and --sysid win",
    )
    p.add_argument(
        "--vehicle", metavar="FILE|NAME",
        help="vehicle TOML (or a name in sitl/vehicles), the one the simulator flies: the "
        "airframe estimates (VEH_*, MOT_*) come from it, over the parameter file; --param "
        "still overrides (default: the table's Iris-class values)",
    )
    p.add_argument(
        "--start-armed", action="store_true",
        help="a start in the air: arm at the first telemetry and hold (HOLD: level, heading "
        "and altitude)",
    )
    p.add_argument(
        "--autopilot",
        choices=("generic", "px4"),
        default="px4",
        help="autopilot type in the HEARTBEAT (default px4: MAVProxy then shows integer "
        "parameters as integers and names PX4's modes, QGroundControl uses its PX4 plugin; "
        "generic: both show only numbers for the modes; docs/FLIGHT_CONTROLLER.md)",
    )
    p.add_argument("--log-dir", default="logs", help="directory for the tlog (default %(default)s)")
    p.add_argument("--tlog", help="tlog file path (default: a new timestamped file in --log-dir)")
    p.add_argument("--no-tlog", action="store_true", help="do not write a tlog")
    p.add_argument(
        "--tlog-wall-clock",
        action="store_true",
        help="lockstep: stamp tlog records with the wall clock (default: the run's start plus "
        "the simulated time, so standard tools show the flight's own time axis)",
    )
    p.add_argument(
        "--params",
        default="fc.parm",
        help="parameter file (MAVProxy .parm), loaded at start and saved on every "
        "change; 'none' = defaults, nothing saved (default %(default)s)",
    )
    p.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="set a parameter at start (after the file); repeatable",
    )
    p.add_argument(
        "--signing-key",
        type=Path,
        help="MAVLink 2 signing key file (32 raw bytes, 64 hex chars, or a passphrase)",
    )
    p.add_argument(
        "--scenario", type=Path, help="fly this scenario TOML on simulation time, then exit"
    )
    p.add_argument("--stay", action="store_true", help="keep running after the scenario ends")
    p.add_argument(
        "--esc-status",
        action="store_true",
        help="stream MAVLink ESC_STATUS (291) from the CAN ESCs at 10 Hz; off by default: "
        "pymavlink's bundled dialects lack it, so its tools show it as UNKNOWN_291",
    )
    p.add_argument(
        "--gcs-packet-per-datagram",
        action="store_true",
        help="send each ground-station MAVLink packet in a datagram of its own (default: one "
        "datagram per control period carrying all its packets, see fc/link/bundle.py)",
    )
    p.add_argument(
        "--attitude-source",
        choices=("truth", "estimator"),
        default="truth",
        help="steer on the simulator's ATTITUDE_QUATERNION (truth, default) or on the onboard "
        "estimator fed by HIL_SENSOR (estimator: run the simulator with --sensors)",
    )
    p.add_argument(
        "--can",
        default="none",
        help="CAN bus INTERFACE:CHANNEL for DroneCAN ESC commands, or 'none'",
    )
    p.add_argument(
        "--can-node-id",
        type=int,
        default=10,
        help="our DroneCAN node ID (1..127; default %(default)s)",
    )
    p.add_argument("--can-log", type=Path, help="log CAN traffic to this .asc or .blf file")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    p.add_argument("-q", "--quiet", action="store_true", help="warnings only")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.DEBUG if args.verbose else logging.WARNING if args.quiet else logging.INFO
    logging.basicConfig(level=level, format="fc: %(message)s", stream=sys.stderr)
    from protocol.affinity import pin_to_cpu

    why = pin_to_cpu(args.cpu)
    if why:
        logging.warning("%s; running unpinned", why)

    from fc.process import FcOptions, FlightController, install_signal_handlers, load_signing_key
    from protocol.tlog import new_log_path

    n = args.instance
    if not 0 <= n <= 254:
        print(f"fc: --instance must be 0..254, got {n}", file=sys.stderr)
        return EXIT_USAGE
    sysid = args.sysid if args.sysid is not None else 1 + n
    try:
        sim = parse_endpoint(args.sim or f"udpout:127.0.0.1:{4560 + n}")
        gcs = [_gcs_spec(g) for g in (args.gcs or [f"14550:{18570 + n}",
                                                    f"{14540 + n}:{14580 + n}"])]
    except (LinkError, argparse.ArgumentTypeError) as exc:
        print(f"fc: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if not 1 <= sysid <= 255:
        print("fc: --sysid must be 1..255", file=sys.stderr)
        return EXIT_USAGE
    overrides: dict[str, float] = {}
    for item in args.param:
        problem = parse_param_item(item, overrides)
        if problem:
            print(f"fc: {problem}", file=sys.stderr)
            return EXIT_USAGE
    vehicle = None
    if args.vehicle is not None:
        from fc.airframe import AirframeError, read_airframe

        try:
            vehicle = read_airframe(args.vehicle)
        except AirframeError as exc:
            print(f"fc: --vehicle: {exc}", file=sys.stderr)
            return EXIT_USAGE
    scenario = None
    signing_key = None
    try:
        if args.scenario is not None:
            scenario = load_scenario(args.scenario)
        if args.signing_key is not None:
            signing_key = load_signing_key(args.signing_key)
    except (ScenarioError, ValueError) as exc:
        print(f"fc: {exc}", file=sys.stderr)
        return EXIT_USAGE
    tlog_path = None
    if not args.no_tlog:
        tlog_path = Path(args.tlog) if args.tlog else new_log_path(Path(args.log_dir), "fc")
    params_path = None if args.params == "none" else Path(args.params)
    opts = FcOptions(
        sim=sim,
        gcs=gcs,
        system_id=sysid,
        vehicle=vehicle,
        param_overrides=overrides,
        start_armed=args.start_armed,
        autopilot=AUTOPILOT_TYPES[args.autopilot],
        lockstep=args.lockstep,
        tlog_path=tlog_path,
        params_path=params_path,
        signing_key=signing_key,
        scenario=scenario,
        exit_after_scenario=not args.stay,
        esc_status=args.esc_status,
        tlog_wall_clock=args.tlog_wall_clock,
        attitude_source=args.attitude_source,
        gcs_bundle=not args.gcs_packet_per_datagram,
        # as the simulator: no spinning when a CAN hub (a third process) shares the CPUs
        spin_wait_s=0.0 if bus_has_relay_process(args.can) else args.lockstep_spin_us / 1e6,
    )
    fc = FlightController(opts)
    can_port = None
    try:
        if args.can != "none":
            from fc.link.can_output import CanOutput

            can_port = CanOutput(args.can, node_id=args.can_node_id, log_path=args.can_log)
            can_port.open()
            opts.extra_outputs.append(can_port.send_motors)
            fc.can = can_port
        fc.start()
    except (LinkError, ParamError, OSError, ValueError) as exc:
        print(f"fc: {exc}", file=sys.stderr)
        fc.close()
        if can_port is not None:
            can_port.close()
        if tlog_path is not None and not args.tlog:
            _remove_empty(tlog_path)  # no tlog from a start that failed
        return EXIT_RUNTIME
    install_signal_handlers(fc)
    try:
        code = fc.run()
    finally:
        fc.close()
        if can_port is not None:
            can_port.close()
    s, g = fc.codec_sim.stats, fc.codec_gcs.stats
    print(
        f"fc: {fc.steps} control steps, sim packets ok {s.packets_ok} bad {s.packets_bad}, "
        f"gcs packets ok {g.packets_ok} bad {g.packets_bad}"
        + (f", tlog {tlog_path}" if tlog_path else ""),
        file=sys.stderr,
    )
    return code


def parse_param_item(item: str, into: dict[str, float]) -> str | None:
    """``NAME=VALUE`` checked against the flight controller's own parameter table (the same
    message the process gives); adds it to ``into``, or returns the problem."""
    from fc.params.store import ParamStore

    name, sep, value = item.partition("=")
    if not sep:
        return f"--param {item!r}: expected NAME=VALUE"
    key = name.strip().upper()
    try:
        number = float(value)
    except ValueError:
        return f"--param {item!r}: {value.strip()!r} is not a number"
    try:
        ParamStore(None).set(key, number)
    except ParamError as exc:
        return f"--param {item!r}: {exc}"
    into[key] = number
    return None


def _remove_empty(path: Path) -> None:
    """Remove the log of a start that failed (it holds at most the flight's record)."""
    try:
        path.unlink()
    except OSError:
        pass


if __name__ == "__main__":
    sys.exit(main())
