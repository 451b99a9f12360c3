#!/usr/bin/env python3
"""Launch the SITL: the simulator and the flight controller as two processes.

With no arguments: flies the default demo (scenarios/default.toml) in lockstep on the attitude
test stand, prints a table per step, writes the tlog under logs/ and exits 0 only if every step
settled within 2 degrees. With ``--gcs``: starts both in real time and stays up for ground
stations (QGroundControl/MAVProxy on UDP 14550, MAVSDK on 14540) until Ctrl-C.

Exit codes: 0 success (with ``--gcs``: stopped by Ctrl-C, its normal end); 1 a step did not
settle (or the analysis failed); 2 bad arguments or files; 3 a child process died or failed;
4 timed out; 130 a scenario interrupted (Ctrl-C).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from fc.scenario import Scenario, ScenarioError, load_scenario  # noqa: E402
from protocol.tlog import TlogError, new_log_path  # noqa: E402
from tools.log_limits import LogLimits, enforce  # noqa: E402
from tools.procs import free_udp_port  # noqa: E402

EXIT_OK, EXIT_NOT_SETTLED, EXIT_USAGE, EXIT_CHILD, EXIT_TIMEOUT, EXIT_INTERRUPTED = (
    0,
    1,
    2,
    3,
    4,
    130,
)


FAST_SPIN_US = 500
"""--fast: how long each lockstep process polls for the other's answer before sleeping, us."""


class Child:
    """A child process whose stderr is relayed with a prefix; watches for a marker line."""

    def __init__(self, name: str, argv: list[str], quiet: bool, marker: str | None = None):
        self.name = name
        self.argv = argv
        self.quiet = quiet
        self.marker = marker
        self.seen_marker = threading.Event()
        self.lines: list[str] = []
        self.proc: subprocess.Popen[str] | None = None

    def start(self) -> None:
        env = dict(os.environ)
        env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
        self.proc = subprocess.Popen(
            self.argv,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            cwd=str(ROOT),
            start_new_session=True,
        )
        threading.Thread(target=self._relay, daemon=True).start()

    def _relay(self) -> None:
        assert self.proc is not None and self.proc.stderr is not None
        for line in self.proc.stderr:
            line = line.rstrip("\n")
            self.lines.append(line)
            if self.marker and self.marker in line:
                self.seen_marker.set()
            if not self.quiet:
                print(f"[{self.name}] {line}", file=sys.stderr, flush=True)

    def poll(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def terminate(self) -> None:
        """Ask the child to exit (SIGTERM to its group) without waiting; :meth:`stop` waits."""
        if self.proc is not None and self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGTERM)

    def stop(self, timeout: float = 5.0) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        return self.proc.returncode


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description="Start the SITL simulator and the flight controller; fly a scenario or "
        "stay up for ground stations.",
    )
    p.add_argument(
        "--scenario",
        type=Path,
        default=ROOT / "scenarios" / "default.toml",
        help="scenario TOML to fly (default: scenarios/default.toml)",
    )
    p.add_argument(
        "--gcs",
        action="store_true",
        help="no scenario: stay up for ground stations until Ctrl-C (real time)",
    )
    p.add_argument(
        "--autopilot",
        choices=("generic", "px4"),
        default="px4",
        help="autopilot type in the flight controller's HEARTBEAT (default px4, what "
        "MAVProxy and QGroundControl name the modes for; generic shows numbers)",
    )
    p.add_argument("--vehicle", help="vehicle TOML file or name (default: the Iris-class)")
    p.add_argument(
        "--free-flight",
        action="store_true",
        help="fly free instead of on the attitude test stand: a scenario starts at --altitude "
        "(default 50 m); with --gcs it starts on the ground, for a ground station to arm and "
        "take off",
    )
    p.add_argument(
        "--altitude",
        type=float,
        default=None,
        help="free-flight start height, m (default 50 with a scenario, 0 = on the ground with "
        "--gcs); a start in the air with --gcs is armed and holds (HOLD)",
    )
    p.add_argument(
        "-i",
        "--instance",
        type=int,
        default=None,
        metavar="N",
        help="instance N as PX4 SITL numbers them: system ID 1+N, simulator port 4560+N, "
        "ground station 14550 from 18570+N, offboard API 14540+N from 14580+N, its own log "
        "(default: 0 with --gcs; a scenario run uses free ports unless given)",
    )
    p.add_argument(
        "--log-max-runs",
        type=int,
        default=100,
        metavar="N",
        help="keep at most N runs in --log-dir, the oldest deleted first, as PX4's "
        "SDLOG_DIRS_MAX (0 = no count limit; default %(default)s)",
    )
    p.add_argument(
        "--log-max-mb",
        type=float,
        default=1000.0,
        metavar="MB",
        help="keep the runs in --log-dir under this many MB, oldest deleted first (0 = no size "
        "limit; default %(default)g); as PX4, old runs also go while the disk has under "
        "300 MB free",
    )
    clock = p.add_mutually_exclusive_group()
    clock.add_argument(
        "--lockstep", action="store_true", default=None, help="lockstep (default for scenarios)"
    )
    clock.add_argument("--realtime", action="store_true", help="real time (default with --gcs)")
    p.add_argument("--speed", type=float, default=1.0, help="real-time speed factor (default 1)")
    p.add_argument("--seed", type=int, default=0, help="seed for noise and disturbances")
    p.add_argument("--sim-rate", type=int, default=None, metavar="HZ",
                   help="the simulator's control rate, Hz (default its own, 500; PX4 SITL "
                   "runs its loops at 250, the comparison with it uses 250)")
    p.add_argument("--disturbance", type=Path, help="simulator disturbance/noise TOML")
    p.add_argument(
        "--duration",
        type=float,
        help="stop after this many simulated seconds (default: the scenario's length)",
    )
    p.add_argument(
        "--log-dir", type=Path, default=ROOT / "logs", help="where the tlog goes (default logs/)"
    )
    p.add_argument(
        "--sim-port",
        type=int,
        default=0,
        help="simulator UDP port (default: a free port; 4560 with --gcs)",
    )
    p.add_argument(
        "--gcs-port",
        action="append",
        metavar="PORT[:LOCAL]",
        help="ground-station endpoint for the FC (default 14550 and 14540, sent from "
        "127.0.0.1:18570 and :14580 with --gcs, from any free port otherwise)",
    )
    p.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="flight-controller parameter; repeatable",
    )
    p.add_argument(
        "--params",
        default="none",
        help="FC parameter file to load and save (default none: defaults)",
    )
    p.add_argument(
        "--can",
        default="auto",
        help="CAN bus for DroneCAN ESC commands: 'auto' (socketcan:vcan0 if present, else the "
        "hub-less UDP loopback bus udploop:127.0.0.1:BASE on a free base), 'hub' (a "
        "python-can-remote hub on 127.0.0.1, stopped on exit), INTERFACE:CHANNEL, or 'none' "
        "(default %(default)s); the CAN log goes next to the tlog (.asc)",
    )
    p.add_argument(
        "--actuators",
        choices=("mavlink", "can", "auto"),
        default="mavlink",
        help="the simulator's motor command source (default %(default)s): MAVLink "
        "HIL_ACTUATOR_CONTROLS, DroneCAN RawCommand, or CAN while fresh and MAVLink otherwise",
    )
    p.add_argument(
        "--cut-mavlink-actuators-at",
        type=float,
        default=None,
        metavar="S",
        help="test hook: the simulator ignores MAVLink motor values from this simulated time "
        "on (HIL_ACTUATOR_CONTROLS still paces lockstep)",
    )
    p.add_argument(
        "--cut-can-actuators",
        metavar="START:END",
        help="test hook: the simulator ignores DroneCAN RawCommands between these simulated "
        "times, s",
    )
    p.add_argument(
        "--fast",
        action="store_true",
        help="lockstep: pin the simulator and the flight controller to CPUs 0 and 1 and let "
        "each spin-wait up to 500 us for the other's answer (holds two CPUs; off by default "
        "so a shared machine stays usable; on this project's 2-core VM it measured slower "
        "than the default: docs/BENCHMARKS.md)",
    )
    p.add_argument(
        "--no-pin",
        action="store_true",
        help="with --fast: spin-wait but do not pin the processes to CPUs",
    )
    p.add_argument("--json", action="store_true", help="print the step table as JSON on stdout")
    p.add_argument(
        "--timeout",
        type=float,
        default=None,
        help="wall-clock limit in s (default: generous, from the scenario length)",
    )
    p.add_argument(
        "--attitude-source",
        choices=("truth", "estimator"),
        default="truth",
        help="what the FC steers on: the simulator's attitude (truth, default) or its onboard "
        "estimator on the simulated IMU, magnetometer and barometer (HIL_SENSOR)",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="relay the children's logs")
    p.add_argument(
        "--view-wait",
        type=float,
        default=10.0,
        metavar="S",
        help="with --view and a scenario: start the flight when the page is first open, at "
        "most S seconds after the address is printed (default %(default)g; 0: at once)",
    )
    p.add_argument(
        "--no-progress",
        action="store_true",
        help="no step lines (scenario) or status line (--gcs) on stderr while it runs",
    )
    p.add_argument(
        "--view",
        nargs="?",
        type=int,
        const=0,
        default=None,
        metavar="PORT",
        help="serve a live view of the flight on http://127.0.0.1:PORT/ (default: a free "
        "port; the address is printed): the vehicle in 3-D, its target, rates, motors",
    )
    from tools.px4_fly import add_arguments as add_px4_arguments

    add_px4_arguments(p)  # --px4 BUILD_DIR: PX4 SITL flies instead (tools/px4_fly.py)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    scenario = None
    if not args.gcs:
        try:
            scenario = load_scenario(args.scenario)
        except ScenarioError as exc:
            print(f"sitl_launch: {exc}", file=sys.stderr)
            return EXIT_USAGE
    # the simulator's files too, so that a bad one is one message now, not a failed link later
    from fc.__main__ import parse_param_item
    from fc.airframe import AirframeError, read_airframe
    from sitl.disturbance import ScenarioError as DisturbanceError
    from sitl.disturbance import load_scenario as load_disturbance
    from sitl.vehicle import VehicleError, load_vehicle

    try:
        if args.vehicle:
            load_vehicle(args.vehicle)
            read_airframe(args.vehicle)  # what the flight controller will read of it
        if args.disturbance:
            load_disturbance(str(args.disturbance))
    except (VehicleError, AirframeError, DisturbanceError, OSError) as exc:
        print(f"sitl_launch: {exc}", file=sys.stderr)
        return EXIT_USAGE
    # the flight controller's own table and message, before anything starts
    overrides: dict[str, float] = {}
    for item in args.param:
        problem = parse_param_item(item, overrides)
        if problem:
            print(f"sitl_launch: {problem}", file=sys.stderr)
            return EXIT_USAGE
    if args.instance is not None and not 0 <= args.instance <= 254:
        print(f"sitl_launch: --instance must be 0..254, got {args.instance}", file=sys.stderr)
        return EXIT_USAGE
    if args.altitude is not None and not (math.isfinite(args.altitude) and args.altitude >= 0):
        print(f"sitl_launch: --altitude must be >= 0 m, got {args.altitude}", file=sys.stderr)
        return EXIT_USAGE
    if args.altitude is not None and not args.free_flight:
        print("sitl_launch: --altitude needs --free-flight (the test stand pins the vehicle)",
              file=sys.stderr)
        return EXIT_USAGE
    try:
        limits = LogLimits(args.log_max_runs, args.log_max_mb)
    except ValueError as exc:
        print(f"sitl_launch: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.px4 is not None:
        from tools.px4_fly import run as run_px4

        return run_px4(args, scenario)
    lockstep = (
        (not args.gcs) if args.lockstep is None and not args.realtime else bool(args.lockstep)
    )
    if args.speed <= 0:
        print("sitl_launch: --speed must be > 0", file=sys.stderr)
        return EXIT_USAGE
    # PX4 SITL's fixed ports only when people connect (or an instance is asked for); a
    # scenario run must not collide with another run (or a test) on the same machine.
    n = args.instance if args.instance is not None else (0 if args.gcs else None)
    sim_port = args.sim_port or (4560 + n if n is not None else free_udp_port())
    default_gcs = (
        [f"14550:{18570 + n}", f"{14540 + n}:{14580 + n}"] if n is not None
        else ["14550:0", "14540:0"]
    )
    gcs_ports = args.gcs_port or default_gcs
    try:
        args.log_dir.mkdir(parents=True, exist_ok=True)
        for old in enforce(args.log_dir, limits):
            print(f"sitl_launch: deleted old log {old.name} (--log-max-runs "
                  f"{limits.max_runs}, --log-max-mb {limits.max_mb:g})", file=sys.stderr)
        tlog = new_log_path(args.log_dir, "fc" if not n else f"fc_i{n}")
    except OSError as exc:
        print(f"sitl_launch: cannot create the log directory: {exc}", file=sys.stderr)
        return EXIT_USAGE
    args.instance_n = n

    if args.can == "none" and args.actuators != "mavlink":
        print(f"sitl_launch: --actuators {args.actuators} needs CAN (--can auto or a spec)",
              file=sys.stderr)
        return EXIT_USAGE
    hub = None
    can_spec = "none"
    if args.can != "none":
        from protocol.canbus import CanBusError, default_can_spec, parse_can_spec, start_hub

        try:
            if args.can == "auto":
                can_spec = default_can_spec()
            elif args.can == "hub":
                hub = start_hub()
                can_spec = hub.spec
            else:
                parse_can_spec(args.can)
                can_spec = args.can
        except ValueError as exc:
            print(f"sitl_launch: --can: {exc}", file=sys.stderr)
            return EXIT_USAGE
        except CanBusError as exc:
            print(f"sitl_launch: {exc}", file=sys.stderr)
            return EXIT_CHILD
    try:
        return _run(args, scenario, lockstep, sim_port, gcs_ports, tlog, can_spec)
    finally:
        if hub is not None:
            hub.stop()  # on every exit path, exceptions and Ctrl-C included
        if getattr(args, "failed_start", True):
            # no log from a start that failed (nothing flew)
            for f in (tlog, tlog.with_suffix(".asc")):
                try:
                    f.unlink()
                except OSError:
                    pass


def _run(
    args: argparse.Namespace,
    scenario: Scenario | None,
    lockstep: bool,
    sim_port: int,
    gcs_ports: list[str],
    tlog: Path,
    can_spec: str,
) -> int:
    py = sys.executable

    sim_argv = [py, "-m", "sitl", "--link", f"udpin:127.0.0.1:{sim_port}", "--seed", str(args.seed)]
    pin = args.fast and not args.no_pin and len(os.sched_getaffinity(0)) >= 2
    if lockstep:
        sim_argv.append("--lockstep")
        if args.fast:
            sim_argv += ["--lockstep-spin-us", str(FAST_SPIN_US)]
        if pin:
            # the two processes hand over every period: one CPU each, no migrations
            sim_argv += ["--cpu", "0"]
    else:
        sim_argv += ["--speed", str(args.speed)]
    if args.sim_rate is not None:
        sim_argv += ["--rate", str(args.sim_rate)]
    altitude = args.altitude
    if args.free_flight:
        if altitude is None:
            altitude = 0.0 if args.gcs else 50.0
        sim_argv += ["--altitude", str(altitude)]
    else:
        sim_argv.append("--stand")
    if args.vehicle:
        sim_argv += ["--vehicle", args.vehicle]
    n = args.instance_n
    if n:
        sim_argv += ["--instance", str(n)]
    if args.disturbance:
        sim_argv += ["--scenario", str(args.disturbance)]
    if can_spec != "none":
        sim_argv += ["--can", can_spec, "--actuators", args.actuators]
    if args.cut_mavlink_actuators_at is not None:
        sim_argv += ["--cut-mavlink-actuators-at", str(args.cut_mavlink_actuators_at)]
    if args.cut_can_actuators is not None:
        sim_argv += ["--cut-can-actuators", args.cut_can_actuators]
    if args.attitude_source == "estimator":
        # HIL_SENSOR at the IMU rate (sitl/sensors.py); the truth every period, for the log
        sim_argv += ["--sensors", "--truth-divider", "1"]

    fc_argv = [
        py,
        "-m",
        "fc",
        "--sim",
        f"udpout:127.0.0.1:{sim_port}",
        "--tlog",
        str(tlog),
        "--params",
        args.params,
    ]
    for g in gcs_ports:
        fc_argv += ["--gcs", g]
    if n:
        fc_argv += ["--instance", str(n)]
    if args.vehicle:
        # the same vehicle file: the flight controller's airframe estimates come from it
        fc_argv += ["--vehicle", args.vehicle]
    if args.free_flight and altitude:
        # a start in the air is armed at once and holds (HOLD: level, heading and altitude;
        # a scenario's steps are flown in it), so it never falls before anyone arms it
        fc_argv.append("--start-armed")
    if lockstep:
        fc_argv.append("--lockstep")
        if args.fast:
            fc_argv += ["--lockstep-spin-us", str(FAST_SPIN_US)]
        if pin:
            fc_argv += ["--cpu", "1"]
    if scenario is not None:
        fc_argv += ["--scenario", str(args.scenario)]
    for item in args.param:
        fc_argv += ["--param", item]
    fc_argv += ["--autopilot", args.autopilot]
    if args.attitude_source != "truth":
        fc_argv += ["--attitude-source", args.attitude_source]
    if can_spec != "none":
        fc_argv += ["--can", can_spec, "--can-log", str(tlog.with_suffix(".asc"))]

    quiet = not args.verbose
    view = progress = None
    try:
        view, progress = _start_view_and_progress(args, scenario, tlog, lockstep)
    except OSError as exc:
        print(f"sitl_launch: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        if view is not None and scenario is not None and args.view_wait > 0:
            # a lockstep demo is over in seconds: let the page be there from the start
            print(f"sitl_launch: the flight starts when the page is open (at most "
                  f"{args.view_wait:g} s)", file=sys.stderr, flush=True)
            try:
                view.page_polled.wait(args.view_wait)
            except KeyboardInterrupt:
                print("sitl_launch: interrupted (Ctrl-C) before the flight", file=sys.stderr)
                return EXIT_INTERRUPTED
        code = _fly(args, scenario, lockstep, sim_port, gcs_ports, tlog, sim_argv, fc_argv,
                    quiet, progress)
        if view is not None and scenario is not None and code != EXIT_INTERRUPTED and (
            sys.stdin.isatty()
        ):
            view.to_replay()
            print(f"sitl_launch: the flight is over; {view.url} replays it (time slider) "
                  "until Ctrl-C", file=sys.stderr, flush=True)
            from view.server import serve_until_interrupted

            try:
                serve_until_interrupted()
            except KeyboardInterrupt:
                print("sitl_launch: view closed", file=sys.stderr)
        return code
    finally:
        if view is not None:
            view.stop()


def _fly(
    args: argparse.Namespace,
    scenario: Scenario | None,
    lockstep: bool,
    sim_port: int,
    gcs_ports: list[str],
    tlog: Path,
    sim_argv: list[str],
    fc_argv: list[str],
    quiet: bool,
    progress: Any,
) -> int:
    sim = Child("sitl", sim_argv, quiet, marker="heard from the flight controller")
    fc = Child("fc", fc_argv, quiet)
    interrupted = threading.Event()

    why = ["Ctrl-C"]

    def on_signal(sig: int, _frame: object) -> None:
        why[0] = "Ctrl-C" if sig == signal.SIGINT else signal.Signals(sig).name
        interrupted.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    code = EXIT_OK
    flown = False
    started = time.monotonic()
    try:
        sim.start()
        # no head start for the simulator: the flight controller says hello at 10 Hz until the
        # simulator answers, so it links within 0.1 s of the simulator binding its port
        fc.start()
        if scenario is not None:
            _preload_analysis()
        link_deadline = time.monotonic() + 20.0
        while not sim.seen_marker.wait(0.05):
            dead = [c for c in (sim, fc) if c.poll() is not None]
            if dead or time.monotonic() > link_deadline or interrupted.is_set():
                if interrupted.is_set():
                    print(f"sitl_launch: interrupted ({why[0]}) before the link was up; "
                          "stopped", file=sys.stderr)
                    return EXIT_OK if args.gcs else EXIT_INTERRUPTED
                why = (
                    ", ".join(f"{c.name} exited with {c.poll()}" for c in dead)
                    or "timed out after 20 s"
                )
                print(
                    f"sitl_launch: the simulator and the flight controller did not link ({why})",
                    file=sys.stderr,
                )
                _dump(sim, fc)
                return EXIT_CHILD
        args.failed_start = False
        if args.gcs:
            print(
                f"sitl_launch: linked; simulator on 127.0.0.1:{sim_port}, flight controller "
                f"sends to UDP {', '.join(g.split(':')[0] for g in gcs_ports)}; "
                f"tlog {tlog}. Ctrl-C stops.",
                file=sys.stderr,
            )
        sim_s = scenario.duration_s if scenario else (args.duration or 0.0)
        limit = args.timeout or (120.0 + 4.0 * sim_s / (args.speed if not lockstep else 1.0))
        while True:
            if interrupted.wait(0.05):
                progress.end_line()
                print(
                    f"sitl_launch: interrupted ({why[0]}): stopping the flight controller and the "
                    f"simulator; the tlog so far is {tlog}",
                    file=sys.stderr,
                    flush=True,
                )
                # --gcs runs until Ctrl-C: that is its normal end; a scenario was cut short
                code = EXIT_OK if args.gcs else EXIT_INTERRUPTED
                break
            progress.tick()
            if fc.poll() is not None:
                if fc.poll() != 0:
                    print(
                        f"sitl_launch: flight controller exited with {fc.poll()}", file=sys.stderr
                    )
                    _dump(sim, fc)
                    code = EXIT_CHILD
                break
            if sim.poll() is not None:
                print(f"sitl_launch: simulator exited with {sim.poll()}", file=sys.stderr)
                _dump(sim, fc)
                code = EXIT_CHILD
                break
            if not args.gcs and time.monotonic() - started > limit:
                print(f"sitl_launch: timed out after {limit:.0f} s", file=sys.stderr)
                code = EXIT_TIMEOUT
                break
            if args.gcs and args.duration and time.monotonic() - started > args.duration:
                break
        flown = code == EXIT_OK and scenario is not None
    finally:
        fc.stop()
        # after a flight the simulator exits while the report is made (from the FC's tlog)
        sim.terminate()
        if not flown:
            sim.stop()
    try:
        if code == EXIT_OK:
            progress.finish()
        else:
            progress.end_line()
        if interrupted.is_set():
            print("sitl_launch: stopped", file=sys.stderr)
        wall = time.monotonic() - started
        if code != EXIT_OK or scenario is None:
            return code
        return report(tlog, scenario.name, wall, args.json, args.vehicle, args.param,
                      args.params)
    finally:
        sim.stop()


def _preload_analysis() -> None:
    """Import the analysis that :func:`report` runs after the flight, in a thread while the
    two processes fly (it waits on them most of the time), so the report need not import it
    then. Any import error is left for :func:`report` to meet and explain."""
    def work() -> None:
        with contextlib.suppress(Exception):
            import analysis.flight_record
            import analysis.flightlog
            import analysis.report  # noqa: F401

    threading.Thread(target=work, name="preload-analysis", daemon=True).start()


def _start_view_and_progress(
    args: argparse.Namespace, scenario: Scenario | None, tlog: Path, lockstep: bool = False
) -> tuple[Any, Any]:
    """The live view (with --view) and the console progress, both following the tlog.

    Raises:
        OSError: the view's port cannot be bound (the message says which).
    """
    from view.console import ConsoleProgress

    view = None
    if args.view is not None:
        from fc.params.table import default_params
        from view.server import ViewServer

        rate_max_dps = default_params().rate_max_dps
        for item in args.param:
            key, _, value = item.partition("=")
            if key.strip().upper() == "ATT_RATE_MAX":
                rate_max_dps = float(value)
        title = scenario.name if scenario is not None else "ground-station mode (--gcs)"
        view = ViewServer(tlog, follow=True, port=args.view, rate_max_dps=rate_max_dps,
                          title=title).start()
        view.lockstep = lockstep  # the page keeps its refresh within a CPU budget then
        print(f"sitl_launch: live view on {view.url} (open it in a browser)", file=sys.stderr,
              flush=True)
        progress = ConsoleProgress(tlog, args.gcs, sys.stderr, view.model, view.lock)
    else:
        progress = ConsoleProgress(tlog, args.gcs, sys.stderr)
    if args.no_progress:
        progress.enabled = False
    return view, progress


def _dump(*children: Child) -> None:
    for c in children:
        for line in c.lines[-15:]:
            print(f"[{c.name}] {line}", file=sys.stderr)


def _flown_params(items: list[str], params_file: str) -> dict[str, float] | None:
    """The flight controller's parameters as the launcher gave them: the defaults, the file
    (``--params``, unless none) and the ``--param`` items; None if they cannot be known."""
    from fc.params.store import ParamStore

    try:
        store = ParamStore(None if params_file == "none" else Path(params_file))
        if params_file != "none" and store.load():
            return None  # a bad file: the flight controller refused it anyway
        for item in items:
            key, _, value = item.partition("=")
            store.set(key.strip().upper(), float(value))
    except (OSError, ValueError):
        return None
    return store.values()


def report(
    tlog: Path, name: str, wall_s: float, as_json: bool, vehicle: str | None, params: list[str],
    params_file: str = "none", rate_max_dps: float | None = None, fc_params: bool = True,
) -> int:
    """Analyse the run's tlog (steps, metrics, time-optimal bounds) and print the table.

    The bound is the recorded vehicle's (the flight's record at the head of the tlog, with its
    ATT_RATE_MAX); a step the vehicle did not fly (disarmed, or a mode that does not fly the
    scenario's targets) is reported as not flown and fails the run."""
    # imported here, not at the top: the children start without waiting for the analysis code
    from analysis.flight_record import RecordError, read_flight_record, vehicle_for
    from analysis.flightlog import FlightLogError, load_flight
    from analysis.report import analyze, format_report, to_json_obj
    from fc.params.table import default_params
    from sitl.vehicle import VehicleError, default_vehicle, load_vehicle

    try:
        flight = load_flight(tlog)
        record = read_flight_record(tlog)
        if record.vehicle is not None:
            veh = load_vehicle(vehicle_for(record.vehicle))
        else:
            veh = load_vehicle(vehicle) if vehicle else default_vehicle()
    except (TlogError, FlightLogError, VehicleError, RecordError) as exc:
        print(f"sitl_launch: cannot analyse {tlog}: {exc}", file=sys.stderr)
        return EXIT_NOT_SETTLED
    if rate_max_dps is None:  # given: another autopilot's limit (PX4's MC_ROLLRATE_MAX)
        rate_max_dps = record.params.get("ATT_RATE_MAX", default_params().rate_max_dps)
    result = analyze(flight, name, vehicle=veh, rate_max_rad_s=math.radians(rate_max_dps),
                     params=(record.params or _flown_params(params, params_file)) if fc_params
                     else None)  # not ours (PX4): the PARAM_VALUEs in the log
    steps = result.steps
    # the flight controller's own word first; the motors' armed flag for older logs
    not_flown = record.not_flown or _steps_not_flown(flight, [s.t_start_s for s in steps])
    sim_s = float(flight.t[-1] - flight.t[0]) if len(flight.t) else 0.0
    settled = (
        all(s.settling_time_s is not None for s in steps) and len(steps) > 0 and not not_flown
    )
    from analysis.estimation import estimator_error

    est = estimator_error(flight)  # the estimator path: its estimate against the truth
    if as_json:
        extra = {} if est is None else {"estimator": est.as_dict()}
        obj = to_json_obj(
            [result], scenario=name, tlog=str(tlog), sim_time_s=sim_s, wall_time_s=wall_s,
            settled=settled, **extra,
        )
        obj["vehicle"] = veh.name
        obj["not_flown"] = not_flown
        print(json.dumps(obj, indent=1))
    else:
        print(
            f"{name}: {len(steps)} steps, {sim_s:.1f} s simulated in {wall_s:.1f} s wall "
            f"({sim_s / max(wall_s, 1e-9):.1f}x real time, including start-up); "
            f"vehicle {veh.name}\n"
        )
        print(format_report([result]))
        if est is not None:
            print(f"\n{est.text()}")
        print(f"\ntlog: {tlog}")
        for text in not_flown:
            print(f"NOT FLOWN: {text}")
        print("every step settled within 2 degrees" if settled else "NOT every step settled")
    return EXIT_OK if settled else EXIT_NOT_SETTLED


def _steps_not_flown(flight: object, t_starts: list[float]) -> list[str]:
    """Steps that began while the motors were disarmed (HIL_ACTUATOR_CONTROLS' armed flag at
    the step's start): commanded, but nothing flew them."""
    import numpy as np

    t_m = getattr(flight, "t_motors", None)
    data = getattr(flight, "data", None)
    hil = data.get("HIL_ACTUATOR_CONTROLS") if data is not None else None
    if t_m is None or hil is None or not len(hil):
        return []
    t = hil["time_usec"].astype(float) * 1e-6
    armed = (hil["mode"].astype(np.int64) & 128) != 0
    order = np.argsort(t, kind="stable")
    t, armed = t[order], armed[order]
    out = []
    for i, t0 in enumerate(t_starts):
        k = int(np.searchsorted(t, t0 + 1e-6))
        if k >= len(t) or not armed[min(k, len(t) - 1)]:
            out.append(f"step {i + 1} at {t0:.2f} s: not flown (disarmed)")
    return out


if __name__ == "__main__":
    try:
        sys.exit(main())
    except BrokenPipeError:  # the table piped into `head` and the like
        sys.stderr.close()
        sys.exit(EXIT_OK)
